//! Plane geometry shared by the calibration (Appendix A) and the motion fit (section 4):
//! the affine map of Eq. (6) and least-squares fits of one 2-D point set onto another.

pub mod affine;
pub mod pointfit;

pub use affine::Affine;
