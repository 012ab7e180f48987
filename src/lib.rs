//! svdeblur: restoration of images blurred by spatially-variant platform motion.
//!
//! The method follows Olivas, Šorel & Ford, "Platform motion blur image restoration system"
//! (Applied Optics, 2012). Modules follow the data flow:
//! `sensor` (PSD samples, validity, calibration) -> `motion` (per-instant fit, trajectory)
//! -> `psf` (rasterise, grid, interpolation) -> `operator` -> `restore` -> `service`.
//! `io` holds the interchange formats shared by the CLI, the simulator and the service; `charts`
//! draws (through `plotters`, in an embedded font) the plots of the tracking study and the
//! accuracy benchmark, the demo's captions and the PSF overlay's insets. `scale_out` measures
//! the service's multi-node path (`svdeblur bench scale-out`), `scaling` what a restoration
//! costs from 1 to 100 MP (`svdeblur bench scale`), `service_bench` one large capture through
//! the running service with its memory (`svdeblur bench service`).

pub mod accuracy;
pub mod charts;
pub mod cli;
pub mod client;
pub mod demo;
pub mod error;
pub mod geometry;
pub mod io;
pub mod motion;
pub mod operator;
pub mod pipeline;
pub mod presets;
pub mod progress;
pub mod psf;
pub mod restore;
pub mod scale_out;
pub mod scaling;
pub mod sensor;
pub mod service;
pub mod service_bench;
pub mod simulate;

pub use error::{Error, Result};
