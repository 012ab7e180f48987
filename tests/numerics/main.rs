//! Numerical tests that span modules, one test binary: the PSD -> motion -> PSF pipeline on
//! known motions, the simulator's effects, restoration quality judged on exact
//! warp-and-integrate blur, and the hard cases that must stay finite or fail clearly.

mod hard_cases;
mod hard_cases_restore;
mod psf_pipeline;
mod restore_quality;
mod sensor_extensions;
mod simulate_scenes;
mod tiled_restore;
