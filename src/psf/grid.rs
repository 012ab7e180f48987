//! PSFs on a regular grid over the frame and their bilinear interpolation (section 6,
//! Eq. 9-11): `h(s, t; x, y) = sum_i alpha_i(x, y) h_i(s, t)`, where the alpha_i are the
//! bilinear weights of the four grid points around `(x, y)`.

use rayon::prelude::*;
use serde::Serialize;

use super::raster::{kernel_radius_through, rasterize_through};
use crate::motion::DwellPoint;
use crate::sensor::RadialDistortion;

/// Kernels at grid points; all share one odd size `k` (zero displacement at `k/2`).
#[derive(Debug, Clone, PartialEq)]
pub struct PsfGrid {
    pub width: usize,
    pub height: usize,
    /// Pixel x of the grid's columns (increasing).
    pub grid_x: Vec<f64>,
    /// Pixel y of the grid's rows (increasing).
    pub grid_y: Vec<f64>,
    pub k: usize,
    /// `(gy, gx, ky, kx)` row-major, `grid_y.len() * grid_x.len() * k * k` values.
    pub kernels: Vec<f32>,
}

/// The grid's numbers for reports and provenance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GridSummary {
    pub gx: usize,
    pub gy: usize,
    pub k: usize,
    pub memory_bytes: usize,
    /// Largest extent (max - min displacement along x or y) of any grid PSF, in pixels.
    pub max_extent_px: f64,
    /// How the grid was chosen and its interpolation error (`refine`), where it was measured.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub choice: Option<super::refine::GridChoice>,
}

/// `n` positions spread evenly over `0 ..= len - 1` (the centre for one point).
pub fn grid_positions(n: usize, len: usize) -> Vec<f64> {
    let span = len.saturating_sub(1) as f64;
    if n <= 1 {
        return vec![span / 2.0];
    }
    (0..n).map(|i| span * i as f64 / (n - 1) as f64).collect()
}

/// Cell index and fraction of `v` along `nodes`, Eq. (10); clamped outside (constant
/// extrapolation, for the enlarged restoration domain).
fn locate(nodes: &[f64], v: f64) -> (usize, f64) {
    if nodes.len() == 1 {
        return (0, 0.0);
    }
    let cell = nodes.partition_point(|&n| n <= v).clamp(1, nodes.len() - 1) - 1;
    let t = ((v - nodes[cell]) / (nodes[cell + 1] - nodes[cell])).clamp(0.0, 1.0);
    (cell, t)
}

impl PsfGrid {
    /// Rasterises the PSF at every grid point of a `gx` x `gy` grid (each clamped to the frame
    /// size so a 1-pixel-wide frame gets one column), in parallel.
    pub fn from_dwell(
        dwell: &[DwellPoint],
        width: usize,
        height: usize,
        gx: usize,
        gy: usize,
    ) -> Self {
        Self::from_dwell_through(dwell, None, width, height, gx, gy)
    }

    /// [`Self::from_dwell`] through `lens`: each grid point's PSF is its path
    /// `D(M(t)(U(p))) - p` (`raster::rasterize_through`).
    pub fn from_dwell_through(
        dwell: &[DwellPoint],
        lens: Option<&RadialDistortion>,
        width: usize,
        height: usize,
        gx: usize,
        gy: usize,
    ) -> Self {
        let grid_x = grid_positions(gx.clamp(1, width.max(1)), width);
        let grid_y = grid_positions(gy.clamp(1, height.max(1)), height);
        let k = 2 * kernel_radius_through(dwell, lens, width as f64, height as f64) + 1;
        let mut kernels = vec![0.0f32; grid_x.len() * grid_y.len() * k * k];
        let nx = grid_x.len();
        kernels
            .par_chunks_mut(k * k)
            .enumerate()
            .for_each(|(i, out)| {
                rasterize_through(dwell, lens, [grid_x[i % nx], grid_y[i / nx]], k, out);
            });
        PsfGrid {
            width,
            height,
            grid_x,
            grid_y,
            k,
            kernels,
        }
    }

    pub fn gx(&self) -> usize {
        self.grid_x.len()
    }

    pub fn gy(&self) -> usize {
        self.grid_y.len()
    }

    /// Kernel radius `k / 2`.
    pub fn radius(&self) -> usize {
        self.k / 2
    }

    /// The kernel at grid row `iy`, column `ix`.
    pub fn kernel(&self, iy: usize, ix: usize) -> &[f32] {
        let kk = self.k * self.k;
        let i = iy * self.gx() + ix;
        &self.kernels[i * kk..(i + 1) * kk]
    }

    /// Eq. (9)-(11): the four grid points `(iy, ix)` around pixel `(x, y)` and their weights
    /// alpha_1..alpha_4 (top-left, top-right, bottom-left, bottom-right), summing to 1.
    pub fn weights_at(&self, x: f64, y: f64) -> [((usize, usize), f64); 4] {
        let (cx, tx) = locate(&self.grid_x, x);
        let (cy, ty) = locate(&self.grid_y, y);
        let (x2, y2) = ((cx + 1).min(self.gx() - 1), (cy + 1).min(self.gy() - 1));
        [
            ((cy, cx), (1.0 - ty) * (1.0 - tx)),
            ((cy, x2), (1.0 - ty) * tx),
            ((y2, cx), ty * (1.0 - tx)),
            ((y2, x2), ty * tx),
        ]
    }

    /// The interpolated PSF at pixel `(x, y)`, Eq. (9), written into `out` (`k * k`).
    pub fn interpolated(&self, x: f64, y: f64, out: &mut [f32]) {
        out.iter_mut().for_each(|v| *v = 0.0);
        for ((iy, ix), w) in self.weights_at(x, y) {
            if w == 0.0 {
                continue;
            }
            let w = w as f32;
            for (o, &h) in out.iter_mut().zip(self.kernel(iy, ix)) {
                *o += w * h;
            }
        }
    }

    /// Bytes the kernels occupy (float32).
    pub fn memory_bytes(&self) -> usize {
        self.kernels.len() * std::mem::size_of::<f32>()
    }

    pub fn summary(&self) -> GridSummary {
        let k = self.k;
        let r = self.radius() as f64;
        let mut max_extent: f64 = 0.0;
        for i in 0..self.gx() * self.gy() {
            let kern = &self.kernels[i * k * k..(i + 1) * k * k];
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for (j, &v) in kern.iter().enumerate() {
                if v > 1e-6 {
                    let (x, y) = ((j % k) as f64 - r, (j / k) as f64 - r);
                    x0 = x0.min(x);
                    x1 = x1.max(x);
                    y0 = y0.min(y);
                    y1 = y1.max(y);
                }
            }
            if x1 >= x0 {
                max_extent = max_extent.max(x1 - x0).max(y1 - y0);
            }
        }
        GridSummary {
            gx: self.gx(),
            gy: self.gy(),
            k,
            memory_bytes: self.memory_bytes(),
            max_extent_px: max_extent,
            choice: None,
        }
    }
}
