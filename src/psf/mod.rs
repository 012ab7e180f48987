//! Point spread functions from the motion: `raster` turns the path of one pixel into a kernel
//! (Fig. 7), `grid` holds kernels on a G x G grid and interpolates between them (Eq. 9-11),
//! `refine` measures that interpolation's error and chooses the grid for a tolerance on it.

pub mod grid;
pub mod overlay;
pub mod raster;
pub mod refine;

pub use grid::PsfGrid;
pub use raster::{kernel_radius, kernel_radius_through, rasterize, rasterize_through};
