//! Total-variation restoration, Eq. (7): `min_u 1/2 ||z - H u||^2 + lambda sum |grad u|`, by
//! the reweighted quadratic scheme of Eq. (8). `|grad u|` is smoothed to
//! `sqrt(|grad u|^2 + eps^2)`; each outer step fixes the weights `1 / sqrt(|grad u_k|^2 + eps^2)`
//! from the current estimate and solves
//! `(H* H + lambda D* W D) u = H* z` by conjugate gradients, warm-started from the current
//! estimate; optionally preconditioned by the same system with the grid's mean PSF and a typical
//! weight, which is circulant and inverted by FFT. Stops when the estimate changes by less than
//! `tol` (relative) between outer steps, or at the step cap.

use std::sync::Mutex;

use crate::operator::{dot, fast_len, Fft2, Gradient, LinearOperator, Planner, SvConv, Work};
use crate::progress::{CancelFlag, Progress};
use crate::psf::PsfGrid;
use crate::Result;

use super::{check_finite, Solution};

/// Parameters of the TV solver.
#[derive(Debug, Clone, Copy)]
pub struct TvOptions {
    pub lambda: f64,
    /// Smoothing of `|grad u|` (image units per pixel).
    pub epsilon: f64,
    /// Cap on reweighting steps.
    pub max_outer: usize,
    /// CG iterations per reweighting step (cap) and their relative residual target.
    pub cg_iterations: usize,
    pub cg_tol: f64,
    /// Relative change of the estimate below which the reweighting stops.
    pub tol: f64,
    /// Use the circulant mean-PSF preconditioner.
    pub precondition: bool,
}

impl Default for TvOptions {
    fn default() -> Self {
        TvOptions {
            lambda: 1e-3,
            epsilon: 2e-3,
            max_outer: 6,
            cg_iterations: 4,
            cg_tol: 1e-3,
            tol: 2e-3,
            // Opt-in: the mean-PSF circulant preconditioner costs accuracy on the natural
            // reference scene and gains a little on the starfield (docs/accuracy-vs-time.md,
            // group "TV solver").
            precondition: false,
        }
    }
}

/// The quadratic system of one step of Eq. (8): `H* H + lambda D* W D`.
struct System<'a> {
    h: &'a SvConv,
    grad: Gradient,
    lambda: f32,
    weights: Vec<f32>,
    scratch: Mutex<(Vec<f32>, Vec<f32>, Vec<f32>)>,
}

impl LinearOperator for System<'_> {
    fn domain_len(&self) -> usize {
        self.h.domain_len()
    }

    fn range_len(&self) -> usize {
        self.h.domain_len()
    }

    fn apply(&self, x: &[f32], y: &mut [f32]) {
        let mut guard = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        let (hx, g, dtg) = &mut *guard;
        self.h.apply(x, hx);
        self.h.adjoint(hx, y);
        self.grad.apply(x, g);
        let (gx, gy) = g.split_at_mut(self.weights.len());
        for ((x, y), &w) in gx.iter_mut().zip(gy.iter_mut()).zip(&self.weights) {
            *x *= w;
            *y *= w;
        }
        self.grad.adjoint(g, dtg);
        for (y, &d) in y.iter_mut().zip(dtg.iter()) {
            *y += self.lambda * d;
        }
    }

    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        self.apply(y, x)
    }
}

/// `(|F h_mean|^2 + lambda w_mean |F D|^2)^-1` on an FFT grid covering the domain, applied by
/// zero-padding, filtering and cropping (symmetric positive definite).
struct Circulant {
    fft: std::sync::Arc<Fft2>,
    width: usize,
    height: usize,
    /// `|F h_mean|^2` and `|F D|^2`, layout `[kx][y]`.
    h2: Vec<f32>,
    d2: Vec<f32>,
    inverse: Vec<f32>,
    work: Mutex<Work>,
}

impl Circulant {
    fn new(grid: &PsfGrid, width: usize, height: usize) -> Self {
        let k = grid.k;
        let n = grid.gx() * grid.gy();
        let mut mean = vec![0.0f32; k * k];
        for kern in grid.kernels.chunks(k * k) {
            mean.iter_mut()
                .zip(kern)
                .for_each(|(m, &v)| *m += v / n as f32);
        }
        let fft = Planner::default().plan(fast_len(width), fast_len(height));
        let (nx, ny) = (fft.nx, fft.ny);
        let mut work = Work::default();
        fft.forward_kernel(&mut work, &mean, k, 1.0);
        let h2: Vec<f32> = work.spec.iter().map(|c| c.norm_sqr()).collect();
        let mut d2 = vec![0.0f32; h2.len()];
        for kx in 0..fft.ncx() {
            let cx = 2.0 - 2.0 * (2.0 * std::f64::consts::PI * kx as f64 / nx as f64).cos();
            for y in 0..ny {
                let cy = 2.0 - 2.0 * (2.0 * std::f64::consts::PI * y as f64 / ny as f64).cos();
                d2[kx * ny + y] = (cx + cy) as f32;
            }
        }
        let inverse = vec![0.0; h2.len()];
        Circulant {
            fft,
            width,
            height,
            h2,
            d2,
            inverse,
            work: Mutex::new(work),
        }
    }

    /// Sets the regularisation weight `lambda * w_mean` of the approximated system.
    fn set_weight(&mut self, reg: f64) {
        let scale = 1.0 / (self.fft.nx * self.fft.ny) as f64;
        for ((inv, &h2), &d2) in self.inverse.iter_mut().zip(&self.h2).zip(&self.d2) {
            // The floor keeps frequencies the mean PSF removes from dominating the step.
            *inv = (scale / (h2 as f64 + reg * d2 as f64 + 1e-4)) as f32;
        }
    }
}

impl LinearOperator for Circulant {
    fn domain_len(&self) -> usize {
        self.width * self.height
    }

    fn range_len(&self) -> usize {
        self.width * self.height
    }

    fn apply(&self, x: &[f32], y: &mut [f32]) {
        let mut work = self.work.lock().unwrap_or_else(|e| e.into_inner());
        let w = self.width;
        self.fft.forward(&mut work, |j, row| {
            if j >= self.height {
                return false;
            }
            row[..w].copy_from_slice(&x[j * w..(j + 1) * w]);
            true
        });
        work.spec
            .iter_mut()
            .zip(&self.inverse)
            .for_each(|(s, &g)| *s *= g);
        self.fft.inverse(&mut work, 0..self.height, |j, row| {
            y[j * w..(j + 1) * w].copy_from_slice(&row[..w]);
        });
    }

    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        self.apply(y, x)
    }
}

/// Eq. (8) weights `1 / sqrt(|grad u|^2 + eps^2)`; returns the weight of the RMS gradient,
/// the typical weight the circulant preconditioner uses (the mean weight is dominated by flat
/// regions and over-smooths the approximation).
fn irls_weights(grad: &Gradient, u: &[f32], eps: f64, g: &mut [f32], w: &mut [f32]) -> f64 {
    grad.apply(u, g);
    let n = w.len();
    let eps2 = (eps * eps) as f32;
    let mut sum2 = 0.0f64;
    for i in 0..n {
        let m2 = g[i] * g[i] + g[i + n] * g[i + n];
        sum2 += m2 as f64;
        w[i] = 1.0 / (m2 + eps2).sqrt();
    }
    1.0 / (sum2 / n as f64 + eps * eps).sqrt()
}

/// Restores one channel `z` (frame) with operator `h`, from the start `u0` (domain).
pub fn restore_tv(
    h: &SvConv,
    grid: &PsfGrid,
    z: &[f32],
    u0: Vec<f32>,
    options: &TvOptions,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Solution> {
    let (dw, dh) = h.domain_size();
    let n = dw * dh;
    let grad = Gradient {
        width: dw,
        height: dh,
    };
    let mut rhs = vec![0.0f32; n];
    h.adjoint(z, &mut rhs);
    check_finite(&rhs, "tv: H* z")?;
    let mut system = System {
        h,
        grad,
        lambda: options.lambda as f32,
        weights: vec![0.0; n],
        scratch: Mutex::new((vec![0.0; h.range_len()], vec![0.0; 2 * n], vec![0.0; n])),
    };
    let mut pre = options.precondition.then(|| Circulant::new(grid, dw, dh));
    let mut u = u0;
    let mut g = vec![0.0f32; 2 * n];
    let mut previous = u.clone();
    let mut solution = Solution::default();
    for outer in 0..options.max_outer {
        cancel.check()?;
        progress.update(outer as f64 / options.max_outer as f64, "tv");
        let typical_w = irls_weights(&grad, &u, options.epsilon, &mut g, &mut system.weights);
        if let Some(p) = pre.as_mut() {
            p.set_weight(options.lambda * typical_w);
        }
        let cg = super::cg::pcg(
            &system,
            pre.as_ref().map(|p| p as &dyn LinearOperator),
            &rhs,
            &mut u,
            &super::cg::CgOptions {
                max_iter: options.cg_iterations,
                rel_tol: options.cg_tol,
            },
            &format!("tv step {}", outer + 1),
            cancel,
        )?;
        check_finite(&u, &format!("tv step {}", outer + 1))?;
        solution.iterations = outer + 1;
        solution.inner_iterations += cg.iterations;
        solution.cg_residual = Some(cg.rel_residual);
        solution.operator_pairs += cg.iterations + 1;
        let diff: f64 = u
            .iter()
            .zip(&previous)
            .map(|(&a, &b)| ((a - b) as f64).powi(2))
            .sum();
        solution.rel_change = (diff / dot(&u, &u).max(f64::MIN_POSITIVE)).sqrt();
        if solution.rel_change < options.tol {
            break;
        }
        previous.copy_from_slice(&u);
    }
    progress.update(1.0, "tv");
    solution.u = u;
    Ok(solution)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accuracy::metrics::rmse;
    use crate::operator::{dot_test, Boundary};
    use crate::progress::NoProgress;

    fn box_grid(w: usize, h: usize, k: usize) -> PsfGrid {
        let v = 1.0 / (k * k) as f32;
        PsfGrid {
            width: w,
            height: h,
            grid_x: crate::psf::grid::grid_positions(2, w),
            grid_y: crate::psf::grid::grid_positions(2, h),
            k,
            kernels: vec![v; 4 * k * k],
        }
    }

    #[test]
    fn system_and_preconditioner_are_self_adjoint() {
        let grid = box_grid(30, 20, 5);
        let h = SvConv::new(&grid, Boundary::Enlarged);
        let (dw, dh) = h.domain_size();
        let n = dw * dh;
        let system = System {
            h: &h,
            grad: Gradient {
                width: dw,
                height: dh,
            },
            lambda: 0.1,
            weights: (0..n).map(|i| 1.0 + (i % 7) as f32).collect(),
            scratch: Mutex::new((vec![0.0; 600], vec![0.0; 2 * n], vec![0.0; n])),
        };
        assert!(dot_test(&system, 1) < 1e-5);
        let mut c = Circulant::new(&grid, dw, dh);
        c.set_weight(0.1);
        assert!(dot_test(&c, 2) < 1e-5);
    }

    /// A blocky `w` x `h` scene: TV's favourite known answer.
    fn blocks(w: usize, h: usize) -> Vec<f32> {
        (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if (10..30).contains(&x) && (8..25).contains(&y) {
                    0.9
                } else if x > 35 {
                    0.5
                } else {
                    0.1
                }
            })
            .collect()
    }

    /// Eq. (7) with the smoothed norm: `1/2 ||z - H u||^2 + lambda sum sqrt(|grad u|^2 + eps^2)`.
    fn objective(h: &SvConv, z: &[f32], u: &[f32], options: &TvOptions) -> f64 {
        let (dw, dh) = h.domain_size();
        let mut hu = vec![0.0f32; z.len()];
        h.apply(u, &mut hu);
        let data: f64 = hu
            .iter()
            .zip(z)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum();
        let mut g = vec![0.0f32; 2 * dw * dh];
        Gradient {
            width: dw,
            height: dh,
        }
        .apply(u, &mut g);
        let (gx, gy) = g.split_at(dw * dh);
        let tv: f64 = gx
            .iter()
            .zip(gy)
            .map(|(&a, &b)| ((a * a + b * b) as f64 + options.epsilon.powi(2)).sqrt())
            .sum();
        0.5 * data + options.lambda * tv
    }

    #[test]
    fn reweighting_steps_lower_the_objective_at_default_settings() {
        // Each step of Eq. (8) minimises (partly, by a few CG iterations from the current
        // estimate) a quadratic that majorises Eq. (7) and touches it there, so Eq. (7) never
        // rises; with the default step and CG caps the steps settle and the blocky scene
        // (known answer) comes back from its noise-free SV blur.
        let (w, h_) = (48, 40);
        let grid = box_grid(w, h_, 5);
        let op = SvConv::new(&grid, Boundary::Enlarged);
        let truth = op.extend(&blocks(w, h_));
        let mut z = vec![0.0; w * h_];
        op.apply(&truth, &mut z);
        let options = TvOptions {
            lambda: 1e-4,
            tol: 0.0,
            ..TvOptions::default()
        };
        let mut values = vec![objective(&op, &z, &op.extend(&z), &options)];
        let mut last = Solution::default();
        for steps in 1..=options.max_outer {
            let o = TvOptions {
                max_outer: steps,
                ..options
            };
            last = restore_tv(
                &op,
                &grid,
                &z,
                op.extend(&z),
                &o,
                &NoProgress,
                &CancelFlag::new(),
            )
            .unwrap();
            values.push(objective(&op, &z, &last.u, &options));
        }
        eprintln!("objective by step: {values:?}");
        for (k, pair) in values.windows(2).enumerate() {
            assert!(
                pair[1] <= pair[0] * (1.0 + 1e-5),
                "step {}: {values:?}",
                k + 1
            );
        }
        // The last step gains little next to the first: the scheme settles.
        let n = values.len();
        assert!(
            values[n - 2] - values[n - 1] < 0.1 * (values[0] - values[1]),
            "{values:?}"
        );
        let truth_frame = op.crop(&truth);
        let (before, after) = (
            rmse(&z, &truth_frame),
            rmse(&op.crop(&last.u), &truth_frame),
        );
        eprintln!("blurred {before:.4}, TV at default caps {after:.4}");
        assert!(after < 0.5 * before, "{before} -> {after}");
    }

    #[test]
    fn piecewise_constant_scene_is_recovered() {
        // A blocky scene blurred by the model itself, without noise: TV with a small lambda
        // must come close to it (known answer), far closer than the blurred frame.
        let (w, h_) = (48, 40);
        let grid = box_grid(w, h_, 5);
        let op = SvConv::new(&grid, Boundary::Frame);
        let truth = blocks(w, h_);
        let mut z = vec![0.0; w * h_];
        op.apply(&truth, &mut z);
        let options = TvOptions {
            lambda: 1e-4,
            max_outer: 30,
            cg_iterations: 30,
            tol: 1e-4,
            ..TvOptions::default()
        };
        let sol = restore_tv(
            &op,
            &grid,
            &z,
            z.clone(),
            &options,
            &NoProgress,
            &CancelFlag::new(),
        )
        .unwrap();
        let (before, after) = (rmse(&z, &truth), rmse(&sol.u, &truth));
        assert!(after < 0.25 * before, "{before} -> {after}");
    }
}
