//! The rig's sensors: PSD sample streams (`stream`), what one PSD measures and when a sample is
//! valid (`psd`, paper Eq. 1-2 and section 2), one track per sensor with PSD arrays aggregated
//! (`readings`, Eq. 21), background light and its compensation (`background`, Fig. 4-5), the
//! volts-to-pixels calibration (`calibration`, Appendix A, Eq. A1), the lens's radial
//! distortion (`distortion`); and the exposure window checked against the stream (`window`).

pub mod background;
pub mod calibration;
pub mod distortion;
pub mod psd;
pub mod readings;
pub mod stream;
pub mod window;

pub use background::{BackgroundMode, PsdBackground};
pub use calibration::{Calibration, ImageSize, PsdCalibration};
pub use distortion::RadialDistortion;
pub use psd::InvalidReason;
pub use readings::{Readings, Track};
pub use stream::{PsdChannel, PsdStream};
