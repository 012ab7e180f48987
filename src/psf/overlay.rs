//! The PSF overlay of the paper's Fig. 9 and 10: each grid PSF's trace drawn in colour at its
//! grid point over a gray copy of the image, so a user can see the blur across the frame.

use super::PsfGrid;
use crate::io::image::{Image, SampleDepth};

/// Renders the overlay as an 8-bit RGB image. Each kernel is scaled to its own maximum and
/// painted in red-yellow, centred on its grid point (zero displacement at the grid point).
pub fn render(luminance: Option<&[f32]>, grid: &PsfGrid) -> Image {
    let (w, h, k) = (grid.width, grid.height, grid.k);
    let base: Vec<f32> = match luminance {
        Some(l) => {
            let max = l.iter().copied().fold(f32::MIN, f32::max).max(1e-12);
            l.iter().map(|v| 0.6 * (v / max).clamp(0.0, 1.0)).collect()
        }
        None => vec![0.0; w * h],
    };
    let mut r = base.clone();
    let mut g = base.clone();
    let mut b = base;
    let rad = grid.radius() as isize;
    for iy in 0..grid.gy() {
        for ix in 0..grid.gx() {
            let kern = grid.kernel(iy, ix);
            let max = kern.iter().copied().fold(0.0f32, f32::max);
            if max <= 0.0 {
                continue;
            }
            let (cx, cy) = (
                grid.grid_x[ix].round() as isize,
                grid.grid_y[iy].round() as isize,
            );
            for (j, &v) in kern.iter().enumerate() {
                let a = (v / max).sqrt();
                if a < 0.02 {
                    continue;
                }
                let (x, y) = (cx + (j % k) as isize - rad, cy + (j / k) as isize - rad);
                if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
                    continue;
                }
                let p = y as usize * w + x as usize;
                r[p] = r[p].max(a);
                g[p] = g[p].max(a * a * 0.9);
                b[p] *= 1.0 - a;
            }
        }
    }
    Image {
        width: w,
        height: h,
        channels: vec![r, g, b],
        depth: SampleDepth::U8,
        metadata: Default::default(),
    }
}
