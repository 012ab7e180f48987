//! Reading and writing the project's files. `formats` holds the interchange formats (CSV PSD
//! stream, calibration JSON, capture JSON, `.npy` PSF grid) with one reader and one writer each,
//! shared by the CLI, the simulator and the service; `image` reads and writes PNG and TIFF.

pub mod formats;
pub mod image;
