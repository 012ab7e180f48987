//! The rig's sensors: PSD sample streams (`stream`), what one PSD measures and when a sample is
//! valid (`psd`, paper Eq. 1-2 and section 2), and the volts-to-pixels calibration (`calibration`,
//! Appendix A, Eq. A1); and the exposure window checked against the stream (`window`).

pub mod calibration;
pub mod psd;
pub mod stream;
pub mod window;

pub use calibration::{Calibration, ImageSize, PsdCalibration};
pub use psd::InvalidReason;
pub use stream::{PsdChannel, PsdStream};
