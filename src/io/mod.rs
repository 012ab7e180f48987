//! Reading and writing the project's files. `formats` holds the interchange formats (CSV PSD
//! stream, calibration JSON, capture JSON, `.npy` PSF grid) with one reader and one writer each,
//! shared by the CLI, the simulator and the service; `image` reads and writes PNG and TIFF, and
//! `metadata` carries what an image file says beyond its pixels from input to output.

pub mod formats;
pub mod image;
pub mod metadata;
