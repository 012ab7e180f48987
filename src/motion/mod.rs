//! Image motion during the exposure (paper section 4): an affine map per instant (Eq. 6) fitted
//! from the PSD feature positions with fallbacks (`fit`), composed over the exposure directly or
//! recursively and compressed into dwell points for PSF rasterisation (`trajectory`).

pub mod fit;
pub mod trajectory;

pub use crate::geometry::Affine;
pub use fit::{FitKind, MotionModel};
pub use trajectory::{Composition, DwellPoint, MotionReport, SensorOptions, Trajectory};
