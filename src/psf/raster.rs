//! Rasterising the path of one pixel into its PSF: the displacement `M(t)(p) - p` at each dwell
//! point is splatted bilinearly (sub-pixel) with the dwell weight, so the kernel is the
//! dwell-time density of the path (Fig. 7). Index `[k/2][k/2]` is zero displacement, rows are y.
//! Through a lens with radial distortion `D` (the maps then act on undistorted coordinates,
//! `U = D^-1`), pixel `p`'s path is `D(M(t)(U(p))) - p`.

use crate::motion::DwellPoint;
use crate::sensor::RadialDistortion;

/// Displacements of pixel `p` at every dwell point, through `lens` when given.
fn displacements<'a>(
    dwell: &'a [DwellPoint],
    lens: Option<&'a RadialDistortion>,
    p: [f64; 2],
) -> impl Iterator<Item = (f64, [f64; 2])> + 'a {
    let pu = lens.map_or(p, |d| d.undistort(p));
    dwell.iter().map(move |d| {
        let v = match lens {
            None => d.transform.displacement(p),
            Some(lens) => {
                let q = lens.distort(d.transform.apply(pu));
                [q[0] - p[0], q[1] - p[1]]
            }
        };
        (d.weight, v)
    })
}

/// [`kernel_radius`] through `lens`: without distortion the largest displacement is at a
/// corner; through the lens the frame's border is sampled (32 points a side), where the radial
/// term is largest.
pub fn kernel_radius_through(
    dwell: &[DwellPoint],
    lens: Option<&RadialDistortion>,
    width: f64,
    height: f64,
) -> usize {
    let Some(lens) = lens else {
        return kernel_radius(dwell, width, height);
    };
    const PER_SIDE: usize = 32;
    let mut border = Vec::with_capacity(4 * PER_SIDE + 4);
    for i in 0..=PER_SIDE {
        let s = i as f64 / PER_SIDE as f64;
        border.extend([
            [s * width, 0.0],
            [s * width, height],
            [0.0, s * height],
            [width, s * height],
        ]);
    }
    let max = border
        .iter()
        .flat_map(|&p| displacements(dwell, Some(lens), p))
        .map(|(_, v)| v[0].abs().max(v[1].abs()))
        .fold(0.0, f64::max);
    (max - 1e-6).max(0.0).ceil() as usize + 1
}

/// Half-width of the kernel that holds every pixel's path on a `width` x `height` frame: the
/// largest displacement over the dwell points (largest at a frame corner, maps being affine),
/// plus one pixel for the bilinear splat.
pub fn kernel_radius(dwell: &[DwellPoint], width: f64, height: f64) -> usize {
    let corners = [[0.0, 0.0], [width, 0.0], [0.0, height], [width, height]];
    let max = dwell
        .iter()
        .flat_map(|d| corners.iter().map(move |&p| d.transform.displacement(p)))
        .map(|v| v[0].abs().max(v[1].abs()))
        .fold(0.0, f64::max);
    // Round-off in the fitted maps must not grow a static PSF.
    (max - 1e-6).max(0.0).ceil() as usize + 1
}

/// Writes the PSF of source pixel `p` into `out` (`k * k`, k odd), normalised to sum 1.
/// Displacements beyond the kernel (only if `k` is smaller than [`kernel_radius`] asks) are
/// dropped before normalising.
pub fn rasterize(dwell: &[DwellPoint], p: [f64; 2], k: usize, out: &mut [f32]) {
    rasterize_through(dwell, None, p, k, out);
}

/// [`rasterize`] through `lens`: the PSF of image pixel `p` when the dwell points' maps act on
/// undistorted coordinates.
pub fn rasterize_through(
    dwell: &[DwellPoint],
    lens: Option<&RadialDistortion>,
    p: [f64; 2],
    k: usize,
    out: &mut [f32],
) {
    debug_assert!(k % 2 == 1 && out.len() == k * k);
    out.iter_mut().for_each(|v| *v = 0.0);
    let r = (k / 2) as f64;
    let limit = (k - 1) as f64;
    for (weight, v) in displacements(dwell, lens, p) {
        let (x, y) = (v[0] + r, v[1] + r);
        if !(x >= 0.0 && y >= 0.0 && x <= limit && y <= limit) {
            continue;
        }
        let (x0, y0) = (
            x.floor().min(limit - 1.0).max(0.0),
            y.floor().min(limit - 1.0).max(0.0),
        );
        let (fx, fy) = (x - x0, y - y0);
        let (ix, iy) = (x0 as usize, y0 as usize);
        let w = weight;
        let base = iy * k + ix;
        if k == 1 {
            out[0] += w as f32;
            continue;
        }
        out[base] += (w * (1.0 - fx) * (1.0 - fy)) as f32;
        out[base + 1] += (w * fx * (1.0 - fy)) as f32;
        out[base + k] += (w * (1.0 - fx) * fy) as f32;
        out[base + k + 1] += (w * fx * fy) as f32;
    }
    let sum: f64 = out.iter().map(|&v| v as f64).sum();
    if sum > 0.0 {
        let inv = (1.0 / sum) as f32;
        out.iter_mut().for_each(|v| *v *= inv);
    } else {
        // Nothing landed inside: the best available answer is no blur at all.
        out[(k / 2) * k + k / 2] = 1.0;
    }
}
