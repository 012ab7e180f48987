//! The scene simulator: exact warp-and-integrate rendering of a blurred frame and the PSD stream
//! the rig would record for the same motion (`render`), driven by a scene file (`scene`) that
//! declares the source, the rig, the motion (`motion`) and the effects to simulate, each absent
//! unless named (`effects`); `starfield` generates star sources, `run` runs a scene and writes
//! its outputs, `study` reproduces the paper's background tracking study (Fig. 4-5).

pub mod effects;
pub mod examples;
pub mod fixtures;
pub mod motion;
pub mod render;
pub mod run;
pub mod scene;
pub mod starfield;
pub mod study;

pub use run::{simulate, write_outputs, Simulation};
pub use scene::LoadedScene;
