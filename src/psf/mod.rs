//! Point spread functions from the motion: `raster` turns the path of one pixel into a kernel
//! (Fig. 7), `grid` holds kernels on a G x G grid and interpolates between them (Eq. 9-11).

pub mod grid;
pub mod overlay;
pub mod raster;

pub use grid::PsfGrid;
pub use raster::{kernel_radius, kernel_radius_through, rasterize, rasterize_through};
