//! The scene simulator: exact warp-and-integrate rendering of a blurred frame and the PSD stream
//! the rig would record for the same motion (`render`).

pub mod render;
