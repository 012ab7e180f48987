//! Richardson-Lucy, Eq. (20): `u_{i+1} = u_i H*(z / H u_i) / H* 1`. The division by `H* 1`
//! (1 wherever a source pixel's PSF lies inside the frame, since PSFs sum to 1) keeps the
//! margin of the enlarged domain consistent. Two ways, as in section 7:
//! - [`lucy`] over any operator: the bilinear grid (Eq. 15, 19), or every pixel's own PSF
//!   exactly ([`PixelPsf`](crate::operator::PixelPsf), Eq. 5 from the dwell points), which is
//!   what pixel-by-pixel RL runs by default;
//! - [`lucy_pixelwise`], Fig. 11: a pixel's own PSF rasterised from the motion, a neighbourhood
//!   deconvolved space-invariantly with it ([`Convolution`]), the centre kept. `tile` pixels
//!   share one neighbourhood and the PSF of their centre (`tile = 1` is Fig. 11 exactly, at one
//!   neighbourhood deconvolution per pixel; larger tiles trade PSF resolution for time). The
//!   neighbourhoods' transforms come from one planner per run: most neighbourhoods have one size.
//!
//! Safe everywhere: the data are clamped to be non-negative, a ratio whose denominator is not
//! positive leaves the pixel unchanged, as do margin pixels that hardly reach the frame, and
//! any non-finite value is an [`Error::Numerics`].

use std::sync::Mutex;

use rayon::prelude::*;

use crate::motion::DwellPoint;
use crate::operator::{Boundary, ConvPath, Convolution, LinearOperator, Planner, Timed};
use crate::progress::{CancelFlag, Progress};
use crate::psf::raster::{kernel_radius, rasterize};
use crate::{Error, Result};

use super::Solution;

/// Denominators below this leave the estimate unchanged.
const TINY: f32 = 1e-12;

/// Domain pixels that put less than this share of their light into the frame (the far margin
/// of the enlarged domain) are not updated: their `H* 1` is at the level of FFT rounding, so
/// the ratio in Eq. (20) would be noise.
const MIN_VISIBLE: f32 = 1e-2;

/// Richardson-Lucy over `h` for `iterations` steps from the positive start `u0` (domain).
pub fn lucy(
    h: &dyn LinearOperator,
    z: &[f32],
    u0: Vec<f32>,
    iterations: usize,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Solution> {
    let timed = Timed::new(h);
    let h: &dyn LinearOperator = &timed;
    let z: Vec<f32> = z.iter().map(|&v| v.max(0.0)).collect();
    let mut u: Vec<f32> = u0.into_iter().map(|v| v.max(0.0)).collect();
    let mut norm = vec![0.0f32; h.domain_len()];
    h.adjoint(&vec![1.0; h.range_len()], &mut norm);
    let mut hu = vec![0.0f32; h.range_len()];
    let mut back = vec![0.0f32; h.domain_len()];
    let mut solution = Solution::default();
    for it in 0..iterations {
        cancel.check()?;
        progress.update(it as f64 / iterations.max(1) as f64, "lucy");
        h.apply(&u, &mut hu);
        hu.par_iter_mut().zip(&z).for_each(|(d, &z)| {
            *d = if *d > TINY { z / *d } else { 1.0 };
        });
        h.adjoint(&hu, &mut back);
        let (change, total) = u
            .par_iter_mut()
            .zip(&back)
            .zip(&norm)
            .map(|((u, &b), &n)| {
                let old = *u;
                if n > MIN_VISIBLE {
                    // Rounding can make the correlation of a non-negative ratio dip below 0.
                    *u = (old * b / n).max(0.0);
                }
                (((*u - old) as f64).powi(2), (*u as f64).powi(2))
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        if !(change.is_finite() && total.is_finite()) {
            return Err(Error::Numerics(format!(
                "lucy: non-finite estimate at iteration {}",
                it + 1
            )));
        }
        solution.iterations = it + 1;
        solution.operator_pairs = it + 1;
        solution.rel_change = (change / total.max(f64::MIN_POSITIVE)).sqrt();
    }
    progress.update(1.0, "lucy");
    solution.u = u;
    solution.operator_seconds = timed.seconds();
    Ok(solution)
}

/// Pixel-by-pixel Richardson-Lucy (Fig. 11) of the `width` x `height` frame `z`: for each
/// `tile` x `tile` block, the PSF of its centre pixel is rasterised from `dwell`, the block's
/// neighbourhood (the block grown by the PSF radius) is deconvolved with it on an enlarged
/// domain, and the block is kept. Returns the frame (not an enlarged domain).
pub fn lucy_pixelwise(
    dwell: &[DwellPoint],
    z: &[f32],
    width: usize,
    height: usize,
    tile: usize,
    iterations: usize,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Solution> {
    let tile = tile.max(1);
    let r = kernel_radius(dwell, width as f64, height as f64);
    let k = 2 * r + 1;
    let (tx, ty) = (width.div_ceil(tile), height.div_ceil(tile));
    let done = std::sync::atomic::AtomicUsize::new(0);
    let planner = Mutex::new(Planner::default());
    let tiles: Vec<(usize, usize)> = (0..ty).flat_map(|j| (0..tx).map(move |i| (i, j))).collect();
    let started = std::time::Instant::now();
    let blocks = tiles
        .par_iter()
        .map(|&(i, j)| -> Result<((f64, f64), Vec<f32>)> {
            cancel.check()?;
            let block_started = std::time::Instant::now();
            let (x0, y0) = (i * tile, j * tile);
            let (bw, bh) = (tile.min(width - x0), tile.min(height - y0));
            // Neighbourhood: the block grown by the PSF radius, clipped to the frame.
            let (nx0, ny0) = (x0.saturating_sub(r), y0.saturating_sub(r));
            let (nx1, ny1) = ((x0 + bw + r).min(width), (y0 + bh + r).min(height));
            let (nw, nh) = (nx1 - nx0, ny1 - ny0);
            let mut kernel = vec![0.0f32; k * k];
            let centre = [
                x0 as f64 + (bw - 1) as f64 / 2.0,
                y0 as f64 + (bh - 1) as f64 / 2.0,
            ];
            rasterize(dwell, centre, k, &mut kernel);
            let h = Convolution::with_plan(
                &kernel,
                k,
                nw,
                nh,
                Boundary::Enlarged,
                ConvPath::Auto,
                |nx, ny| {
                    planner
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .plan(nx, ny)
                },
            );
            let local: Vec<f32> = (ny0..ny1)
                .flat_map(|y| z[y * width + nx0..y * width + nx1].iter().copied())
                .collect();
            let sol = lucy(
                &h,
                &local,
                h.domain().extend(&local),
                iterations,
                &crate::progress::NoProgress,
                cancel,
            )?;
            let u = h.domain().crop(&sol.u);
            let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            progress.update(n as f64 / tiles.len() as f64, "lucy-pixel");
            let block: Vec<f32> = (0..bh)
                .flat_map(|y| u[(y0 - ny0 + y) * nw + x0 - nx0..][..bw].iter().copied())
                .collect();
            let seconds = block_started.elapsed().as_secs_f64();
            Ok(((sol.operator_seconds, seconds), block))
        })
        .collect::<Result<Vec<_>>>()?;
    // The blocks run in parallel: the operator's share of their summed time, of the wall time.
    let (operator, busy) = blocks
        .iter()
        .fold((0.0, 0.0), |(o, b), ((op, all), _)| (o + op, b + all));
    let operator_seconds = started.elapsed().as_secs_f64() * operator / busy.max(f64::MIN_POSITIVE);
    let mut out = vec![0.0f32; width * height];
    for (&(i, j), (_, block)) in tiles.iter().zip(&blocks) {
        let (x0, y0) = (i * tile, j * tile);
        let bw = tile.min(width - x0);
        for (y, row) in block.chunks(bw).enumerate() {
            out[(y0 + y) * width + x0..][..bw].copy_from_slice(row);
        }
    }
    Ok(Solution {
        u: out,
        iterations,
        inner_iterations: 0,
        operator_pairs: iterations * tiles.len(),
        operator_seconds,
        rel_change: f64::NAN,
        cg_residual: None,
        prior_weight: None,
        stop: None,
        smoothing: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accuracy::metrics::rmse;
    use crate::geometry::Affine;
    use crate::operator::SvConv;
    use crate::progress::NoProgress;
    use crate::psf::PsfGrid;

    fn star_field(w: usize, h: usize) -> Vec<f32> {
        let mut u = vec![0.01f32; w * h];
        for (x, y) in [(10, 12), (30, 8), (22, 25), (40, 30), (5, 33)] {
            u[y * w + x] = 1.0;
        }
        u
    }

    #[test]
    fn grid_lucy_sharpens_stars_and_never_produces_nan() {
        let (w, h) = (48, 40);
        let k = 5;
        let mut kern = vec![0.0f32; k * k];
        for x in 0..k {
            kern[2 * k + x] = 1.0 / k as f32;
        }
        let grid = PsfGrid {
            width: w,
            height: h,
            grid_x: vec![(w - 1) as f64 / 2.0],
            grid_y: vec![(h - 1) as f64 / 2.0],
            k,
            kernels: kern,
        };
        let op = SvConv::new(&grid, Boundary::Frame);
        let truth = star_field(w, h);
        let mut z = vec![0.0; w * h];
        op.apply(&truth, &mut z);
        let sol = lucy(&op, &z, z.clone(), 200, &NoProgress, &CancelFlag::new()).unwrap();
        // The star at (22, 25) gets most of its light back (blurred peak: 0.2).
        assert!(sol.u[25 * w + 22] > 0.6, "{}", sol.u[25 * w + 22]);
        assert!(sol.u.iter().all(|v| v.is_finite() && *v >= 0.0));
        // All-zero data and a zero start: every ratio is 0/0-guarded.
        let zero = lucy(
            &op,
            &vec![0.0; w * h],
            vec![0.0; w * h],
            3,
            &NoProgress,
            &CancelFlag::new(),
        )
        .unwrap();
        assert!(zero.u.iter().all(|v| *v == 0.0));
    }

    /// A 2 x 2 grid of 3 x 3 kernels whose spectra stay positive (centre weight >= 0.5), so the
    /// SV operator is invertible and the noise-free data have one maximum-likelihood answer.
    fn invertible_grid(w: usize, h: usize) -> PsfGrid {
        let kernels = [0.5f32, 0.6, 0.7, 0.8]
            .iter()
            .flat_map(|&c| (0..9).map(move |i| if i == 4 { c } else { (1.0 - c) / 8.0 }))
            .collect();
        PsfGrid {
            width: w,
            height: h,
            grid_x: crate::psf::grid::grid_positions(2, w),
            grid_y: crate::psf::grid::grid_positions(2, h),
            k: 3,
            kernels,
        }
    }

    /// The Poisson negative log-likelihood RL maximises, up to a constant: KL(z || H u).
    fn kl(op: &SvConv, z: &[f32], u: &[f32]) -> f64 {
        let mut hu = vec![0.0f32; z.len()];
        op.apply(u, &mut hu);
        z.iter()
            .zip(&hu)
            .map(|(&z, &m)| {
                let (z, m) = (z as f64, (m as f64).max(1e-30));
                if z > 0.0 {
                    z * (z / m).ln() - z + m
                } else {
                    m
                }
            })
            .sum()
    }

    #[test]
    fn lucy_converges_to_the_known_answer_with_falling_likelihood_distance() {
        // Noise-free data of a smooth positive scene through an invertible SV blur: the EM
        // iterations of Eq. (20) never raise KL(z || H u) and approach the scene itself.
        let (w, h) = (40, 32);
        let op = SvConv::new(&invertible_grid(w, h), Boundary::Frame);
        let truth: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                0.2 + 0.3 * (x / 5.0).sin().powi(2)
                    + 0.4 * ((x - 20.0).hypot(y - 16.0) < 8.0) as u8 as f32
            })
            .collect();
        let mut z = vec![0.0; w * h];
        op.apply(&truth, &mut z);
        let mut u = z.clone();
        let mut previous = kl(&op, &z, &u);
        for it in 0..300 {
            u = lucy(&op, &z, u, 1, &NoProgress, &CancelFlag::new())
                .unwrap()
                .u;
            let now = kl(&op, &z, &u);
            assert!(
                now <= previous * (1.0 + 1e-5) + 1e-9,
                "iteration {it}: {previous} -> {now}"
            );
            previous = now;
        }
        let (before, after) = (rmse(&z, &truth), rmse(&u, &truth));
        eprintln!("blurred {before:.5}, after 300 RL iterations {after:.5}, KL {previous:.3e}");
        assert!(after < 0.01 * before, "{before} -> {after}");
    }

    #[test]
    fn pixelwise_lucy_matches_grid_lucy_for_a_translation() {
        // Uniform motion: every pixel's PSF is the same, so each neighbourhood's deconvolution
        // agrees with the whole-frame one away from the neighbourhood edges.
        let (w, h) = (40, 36);
        let dwell: Vec<DwellPoint> = (0..5)
            .map(|i| DwellPoint {
                weight: 0.2,
                transform: Affine::translation(i as f64, 0.0),
            })
            .collect();
        let grid = PsfGrid::from_dwell(&dwell, w, h, 1, 1);
        let op = SvConv::new(&grid, Boundary::Enlarged);
        let truth = op.extend(&star_field(w, h));
        let mut z = vec![0.0; w * h];
        op.apply(&truth, &mut z);
        let whole = lucy(&op, &z, op.extend(&z), 20, &NoProgress, &CancelFlag::new()).unwrap();
        let whole = op.crop(&whole.u);
        let pix = lucy_pixelwise(&dwell, &z, w, h, 8, 20, &NoProgress, &CancelFlag::new()).unwrap();
        assert_eq!(pix.u.len(), w * h);
        let centre = 18 * w + 20;
        assert!((pix.u[centre] - whole[centre]).abs() < 0.05 * whole[centre].abs().max(0.05));
        assert!(pix.u.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn pixelwise_lucy_converges_to_the_known_answer() {
        // An invertible blur (centre weight 0.8, a tenth one pixel right and one down) of a
        // smooth positive scene on the enlarged domain, noise-free, through every pixel's own
        // PSF: each neighbourhood's model is exact (the PSF's reach is its margin), so the kept
        // blocks approach the scene itself.
        let (w, h) = (40, 32);
        let dwell = [(0.8, 0.0, 0.0), (0.1, 1.0, 0.0), (0.1, 0.0, 1.0)]
            .map(|(weight, dx, dy)| DwellPoint {
                weight,
                transform: Affine::translation(dx, dy),
            })
            .to_vec();
        let op = crate::operator::PixelPsf::new(&dwell, w, h, Boundary::Enlarged);
        let domain = *op.domain();
        let (dw, dh) = domain.size();
        let truth: Vec<f32> = (0..dw * dh)
            .map(|i| {
                let (x, y) = ((i % dw) as f32, (i / dw) as f32);
                0.2 + 0.3 * (x / 5.0).sin().powi(2) + 0.3 * (y / 7.0).cos().powi(2)
            })
            .collect();
        let mut z = vec![0.0; w * h];
        op.apply(&truth, &mut z);
        let truth = domain.crop(&truth);
        let sol =
            lucy_pixelwise(&dwell, &z, w, h, 8, 300, &NoProgress, &CancelFlag::new()).unwrap();
        // Within the frame grown inwards by the PSF's reach: a frame-edge neighbourhood's
        // margin outside the frame is seen by few observed pixels, and RL leaves it near its
        // start.
        let m = 2 * domain.pad;
        let inner = |v: &[f32]| -> Vec<f32> {
            (m..h - m)
                .flat_map(|y| v[y * w + m..y * w + w - m].iter().copied())
                .collect()
        };
        let (before, after) = (rmse(&z, &truth), rmse(&sol.u, &truth));
        let (inner_before, inner_after) = (
            rmse(&inner(&z), &inner(&truth)),
            rmse(&inner(&sol.u), &inner(&truth)),
        );
        eprintln!(
            "pixel-wise RL after 300 iterations: frame {before:.5} -> {after:.5}, inside \
             {inner_before:.5} -> {inner_after:.5}"
        );
        assert!(after < 0.2 * before, "{before} -> {after}");
        assert!(
            inner_after < 0.01 * inner_before,
            "{inner_before} -> {inner_after}"
        );
    }
}
