//! Total-variation restoration, Eq. (7): `min_u 1/2 ||z - H u||^2 + lambda sum |grad u|`, by
//! the reweighted quadratic scheme of Eq. (8), for any blur operator `H` (the PSF grid's
//! [`SvConv`](crate::operator::SvConv) or every pixel's own PSF,
//! [`PixelPsf`](crate::operator::PixelPsf)). `|grad u|` is smoothed to
//! `sqrt(|grad u|^2 + eps^2)`; each outer step fixes the weights `1 / sqrt(|grad u_k|^2 + eps^2)`
//! from the current estimate and solves `(H* H + lambda D* W D) u = H* z` by conjugate
//! gradients, warm-started from the current estimate; from the second step on the solve starts
//! from the residual the previous one ended with, corrected for the new weights by the gradient
//! term alone ([`Residual::Carried`]), so only the first step spends an operator pair on its
//! starting residual. The system is composed from `H` and the gradient `D` ([`step_system`]:
//! `Gram(H)` with `lambda GradientGram(D, W)` added in one pass). A preconditioner, if the
//! caller passes one ([`StepPreconditioner`]), is told each step's typical weight; the circulant
//! system of the grid's mean PSF ([`MeanPsfCirculant`]) is the one the pipeline offers. Stops
//! when the estimate changes by less than `tol` (relative) between outer steps, or at the step
//! cap.
//!
//! The defaults ([`TvOptions::default`]) spend the operator applications on the inner solves:
//! a few reweighting steps of 8 CG iterations each, each solve run to its cap rather than
//! stopped at a loose residual, and a smoothing `eps` of 0.5 % of full scale. Measured on the
//! reference scenes (docs/accuracy-vs-time.md), stopping each solve early regularised the
//! estimate more than lambda did and left it far from the minimiser (many short solves of 4
//! iterations stopped at a residual of 1e-3: interior RMSE 0.066 on the natural scene; 4 solves
//! of 8 iterations: 0.057 for 20 % more applications); a larger `eps` conditions the steps
//! better without blurring what the noise-derived lambda keeps.
//!
//! Two rules adapt the steps to the scene, both measured on the reference scenes:
//! - **The smoothing follows the estimate.** From the second step on, `eps` is the median of
//!   `|grad u|` over the current estimate, kept within `[epsilon_min, epsilon]`. A textured
//!   scene (median about 1e-2 of full scale) keeps the upper bound, which conditions its steps;
//!   a sparse scene (a starfield: median about 1e-3) gets the lower one, which keeps its points
//!   sharp (starfield interior RMSE 0.0043 -> 0.0042 at 4 steps, 0.0043 -> 0.0039 at 15).
//! - **A roughening estimate stops the reweighting.** Each step fixes the weights from the
//!   previous estimate. With a weight too small for the noise each step lowers the weight
//!   where the noise made gradients, and the amplified noise raises `|grad u|` over a large
//!   share of the frame from step to step. So from the third step on, a step that raises the
//!   upper decile (90th percentile) of `|grad u|` more than `roughening` (15 %) above the
//!   largest of the earlier estimates' is undone and the reweighting stops
//!   ([`TvStop::Roughening`]): the estimate returned is the previous step's. The statistic
//!   is measured on the reference scenes (docs/accuracy-vs-time.md):
//!   - not the mean: sharpened points and edges raise the mean `|grad u|` where they are, as
//!     a sound restoration does (a mean-based rule stopped a starfield test scene after 2
//!     steps at RMSE 0.069 against 0.011 run on);
//!   - not the median: on a sparse scene the noise is amplified into spikes over a minority
//!     of the pixels while the flat majority flattens further (the starfield at lambda x
//!     0.25: from step 2 to 4 the median falls 3.6e-3 -> 3.0e-3 while the upper decile rises
//!     1.57e-2 -> 2.04e-2), so a median rule let it run on to interior RMSE 0.0100 against
//!     0.0085 when stopped at step 2;
//!   - the threshold: the upper decile of a sound restoration still rises while its edges
//!     sharpen (natural scene at lambda x 0.25: +13.5 % at step 3, and the estimate still
//!     improves, 0.068 -> 0.063 at step 4), the starfield's amplified noise raises it +17 % at
//!     lambda x 0.25 and +44 % at x 0.1 (0.022 after 4 steps, 0.014 when stopped).
//!
//! The same scheme minimises `1/2 ||z - H u||^2 + lambda' sum |grad u|^alpha` with `alpha < 1`
//! (a hyper-Laplacian prior, [`PriorShape::HyperLaplacian`]): the weights become
//! `alpha (|grad u|^2 + eps^2)^((alpha - 2) / 2)`. The objective is not convex, so the first
//! step is TV's (from the blurred start) and the later steps reweight with the prior's weights
//! from that estimate; `lambda'` is set so that the prior's weight equals TV's at the RMS
//! gradient of the TV estimate (`lambda' = lambda g_rms^(1 - alpha) / alpha`), which keeps the
//! noise-derived `lambda` meaningful and scales with the data as `lambda` does.

use std::sync::Mutex;

use rayon::prelude::*;

use crate::operator::{
    dot, fast_len, reduce, reuse_buffer, Domain, Fft2, Gradient, GradientGram, Gram,
    LinearOperator, Planner, Timed, Work,
};
use crate::progress::{CancelFlag, Progress};
use crate::psf::PsfGrid;
use crate::Result;

use super::cg::{pcg_from, CgOptions, CgWork, Residual};
use super::{check_finite, Solution, TvStop};

/// Parameters of the TV solver.
#[derive(Debug, Clone, Copy)]
pub struct TvOptions {
    pub lambda: f64,
    /// Smoothing of `|grad u|` (image units per pixel): the first step's, and the largest.
    pub epsilon: f64,
    /// The smallest smoothing: from the second step on `eps` is the estimate's median
    /// `|grad u|` within `[epsilon_min, epsilon]`.
    pub epsilon_min: f64,
    /// From the third step on, the relative rise of the upper decile of `|grad u|` above the
    /// largest of the earlier estimates' that undoes the step and stops the reweighting.
    pub roughening: f64,
    /// Cap on reweighting steps.
    pub max_outer: usize,
    /// CG iterations per reweighting step (cap) and their relative residual target.
    pub cg_iterations: usize,
    pub cg_tol: f64,
    /// Relative change of the estimate below which the reweighting stops.
    pub tol: f64,
    /// The regulariser's shape.
    pub prior: PriorShape,
}

/// `phi` of the regulariser `lambda sum phi(|grad u|)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PriorShape {
    /// `phi(t) = t`.
    Tv,
    /// `phi(t) = t^alpha`, `0 < alpha < 1` (alpha = 1 is TV).
    HyperLaplacian { alpha: f64 },
}

impl PriorShape {
    /// The exponent alpha of `phi(t) = t^alpha`.
    pub fn alpha(self) -> f64 {
        match self {
            PriorShape::Tv => 1.0,
            PriorShape::HyperLaplacian { alpha } => alpha,
        }
    }
}

impl Default for TvOptions {
    fn default() -> Self {
        TvOptions {
            lambda: 1e-3,
            epsilon: 5e-3,
            epsilon_min: 2e-3,
            roughening: 0.15,
            max_outer: 4,
            cg_iterations: 8,
            cg_tol: 1e-4,
            tol: 1e-4,
            prior: PriorShape::Tv,
        }
    }
}

/// The quadratic system of one step of Eq. (8), `H* H + lambda D* W D`, with `W`'s diagonal
/// (one weight per pixel, shared by the x and y differences) in `b`: `Gram(H)` and the TV
/// term added into its result in one pass ([`GradientGram::add_to`]), which also forms the
/// `p . A p` conjugate gradients asks for. The same values as `Sum(Gram(H), lambda,
/// GradientGram)`, without its frame of scratch.
pub struct StepSystem<'a> {
    pub a: Gram<'a>,
    pub b: GradientGram,
    lambda: f32,
}

impl LinearOperator for StepSystem<'_> {
    fn domain_len(&self) -> usize {
        self.a.domain_len()
    }

    fn range_len(&self) -> usize {
        self.a.range_len()
    }

    fn apply(&self, x: &[f32], y: &mut [f32]) {
        self.a.apply(x, y);
        self.b.add_to(x, y, self.lambda, false);
    }

    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        self.apply(y, x)
    }

    fn apply_dot(&self, x: &[f32], y: &mut [f32]) -> f64 {
        self.a.apply(x, y);
        self.b.add_to(x, y, self.lambda, true)
    }
}

/// [`StepSystem`] from `h` and the gradient `d` on its domain, with the weights all 1 (set them
/// with `system.b.weights_mut()`).
pub fn step_system<'a>(h: &'a dyn LinearOperator, d: &'a Gradient, lambda: f32) -> StepSystem<'a> {
    step_system_in(h, d, lambda, Vec::new(), vec![1.0; d.domain_len()])
}

/// [`step_system`] with `H p` formed in `blurred` ([`Gram::with_scratch`]) and the weights in
/// `weights` ([`GradientGram::with_weights`]: what it holds where it holds the domain).
fn step_system_in<'a>(
    h: &'a dyn LinearOperator,
    d: &'a Gradient,
    lambda: f32,
    blurred: Vec<f32>,
    weights: Vec<f32>,
) -> StepSystem<'a> {
    assert_eq!(
        d.domain_len(),
        h.domain_len(),
        "tv: the gradient must be on the blur's domain"
    );
    StepSystem {
        a: Gram::with_scratch(h, blurred),
        b: GradientGram::with_weights(*d, weights),
        lambda,
    }
}

/// A preconditioner `M ~ (H* H + lambda D* W D)^-1` of the steps of Eq. (8) (symmetric positive
/// definite), told before each step's CG solve the weight `lambda w` of a typical pixel.
pub trait StepPreconditioner: LinearOperator {
    fn set_weight(&mut self, lambda_w: f64);
}

/// `(|F h_mean|^2 + lambda w |F D|^2)^-1` on an FFT grid covering the domain, applied by
/// zero-padding, filtering and cropping (symmetric positive definite): the step system with the
/// PSF grid's mean PSF everywhere and one typical weight, which is circulant.
pub struct MeanPsfCirculant {
    fft: std::sync::Arc<Fft2>,
    width: usize,
    height: usize,
    /// `|F h_mean|^2` and `|F D|^2`, layout `[kx][y]`.
    h2: Vec<f32>,
    d2: Vec<f32>,
    inverse: Vec<f32>,
    work: Mutex<Work>,
}

impl MeanPsfCirculant {
    /// The preconditioner for estimates on `domain` from the mean of `grid`'s PSFs.
    pub fn new(grid: &PsfGrid, domain: &Domain) -> Self {
        let k = grid.k;
        let n = grid.gx() * grid.gy();
        let mut mean = vec![0.0f32; k * k];
        for kern in grid.kernels.chunks(k * k) {
            mean.iter_mut()
                .zip(kern)
                .for_each(|(m, &v)| *m += v / n as f32);
        }
        let (width, height) = domain.size();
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
        MeanPsfCirculant {
            fft,
            width,
            height,
            h2,
            d2,
            inverse,
            work: Mutex::new(work),
        }
    }
}

impl StepPreconditioner for MeanPsfCirculant {
    /// Sets the regularisation weight `lambda * w_typical` of the approximated system.
    fn set_weight(&mut self, reg: f64) {
        let scale = 1.0 / (self.fft.nx * self.fft.ny) as f64;
        for ((inv, &h2), &d2) in self.inverse.iter_mut().zip(&self.h2).zip(&self.d2) {
            // The floor keeps frequencies the mean PSF removes from dominating the step.
            *inv = (scale / (h2 as f64 + reg * d2 as f64 + 1e-4)) as f32;
        }
    }
}

impl LinearOperator for MeanPsfCirculant {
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

/// The weights of one reweighting step and what they derive from.
struct Reweighted {
    /// The weight at the RMS gradient, relative to `lambda` (the typical weight the circulant
    /// preconditioner uses: the mean weight is dominated by flat regions and over-smooths the
    /// approximation).
    typical: f64,
}

/// Eq. (8) weights `alpha (|grad u|^2 + eps^2)^((alpha - 2) / 2)` for `phi(t) = t^alpha`
/// (`1 / sqrt(|grad u|^2 + eps^2)` for TV, alpha = 1) into `w`, scaled by `scale` (the ratio of
/// the step's weight to `lambda`). One pass over the estimate's rows: each row's `|grad u|^2`
/// ([`Gradient::squared_row`]) is formed in its row of `w` and weighed there.
fn irls_weights(
    grad: &Gradient,
    u: &[f32],
    eps: f64,
    alpha: f64,
    scale: f64,
    w: &mut [f32],
) -> Reweighted {
    let n = w.len();
    let eps2 = (eps * eps) as f32;
    // Each row writes its weights and returns its sum of |grad u|^2 (in row order, so the same
    // on any number of threads). Generic in the weight function, so that it inlines.
    fn weigh(
        grad: &Gradient,
        u: &[f32],
        w: &mut [f32],
        eps2: f32,
        weight: impl Fn(f32) -> f32 + Sync,
    ) -> f64 {
        let sums: Vec<f64> = w
            .par_chunks_mut(grad.width)
            .enumerate()
            .map(|(y, w)| {
                grad.squared_row(u, y, w);
                let sum = reduce::sum4(0..w.len(), |i| w[i] as f64);
                for w in w.iter_mut() {
                    *w = weight(*w + eps2);
                }
                sum
            })
            .collect();
        sums.iter().sum()
    }
    let sum2 = if alpha == 1.0 {
        let scale = scale as f32;
        weigh(grad, u, w, eps2, |m2| scale / m2.sqrt())
    } else {
        let (power, coefficient) = (((alpha - 2.0) / 2.0) as f32, (scale * alpha) as f32);
        weigh(grad, u, w, eps2, |m2| coefficient * m2.powf(power))
    };
    let rms2 = sum2 / n as f64 + eps * eps;
    Reweighted {
        typical: scale * alpha * rms2.powf((alpha - 2.0) / 2.0),
    }
}

/// The RMS of `sqrt(|grad u|^2 + eps^2)`, each row's `|grad u|^2` formed in a row of scratch.
fn rms_gradient(grad: &Gradient, u: &[f32], eps: f64) -> f64 {
    let n = grad.domain_len();
    let sums: Vec<f64> = (0..grad.height)
        .into_par_iter()
        .map_init(
            || vec![0.0f32; grad.width],
            |row, y| {
                grad.squared_row(u, y, row);
                reduce::sum4(0..row.len(), |i| row[i] as f64)
            },
        )
        .collect();
    (sums.iter().sum::<f64>() / n as f64 + eps * eps).sqrt()
}

/// Writes `|grad u|` into `m` (a frame of the gradient's domain), row by row in one pass.
fn gradient_magnitudes(grad: &Gradient, u: &[f32], m: &mut [f32]) {
    m.par_chunks_mut(grad.width)
        .enumerate()
        .for_each(|(y, row)| {
            grad.squared_row(u, y, row);
            row.iter_mut().for_each(|v| *v = v.sqrt());
        });
}

/// The rank of the `q` quantile among `len > 0` values, `0 <= q <= 1`: `round((len - 1) q)`.
fn rank_of(len: usize, q: f64) -> usize {
    ((len - 1) as f64 * q).round() as usize
}

/// A key of `v` whose unsigned order is [`f32::total_cmp`]'s.
fn order_key(v: f32) -> u32 {
    let bits = v.to_bits();
    if bits >> 31 == 1 {
        !bits
    } else {
        bits | 1 << 31
    }
}

/// The values of `ranks` (in [`f32::total_cmp`] order) among `values` (not empty), in parallel
/// passes rather than one thread's selection over the frame: a histogram of the keys' top 16
/// bits ([`order_key`]) finds the bin each rank falls in, and each value is selected among its
/// bin's values alone (at 20 MP about a hundredth of the frame). The same values as
/// `select_nth_unstable` on the whole.
fn order_statistics<const N: usize>(values: &[f32], ranks: [usize; N]) -> [f32; N] {
    const BINS: usize = 1 << 16;
    const CHUNK: usize = 1 << 20;
    let bin = |v: f32| (order_key(v) >> 16) as usize;
    let histogram = values
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut h = vec![0u64; BINS];
            for &v in chunk {
                h[bin(v)] += 1;
            }
            h
        })
        .reduce(
            || vec![0u64; BINS],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                a
            },
        );
    ranks.map(|rank| {
        let (mut below, mut at) = (0u64, BINS - 1);
        for (b, &count) in histogram.iter().enumerate() {
            if below + count > rank as u64 {
                at = b;
                break;
            }
            below += count;
        }
        let mut inside: Vec<f32> = values
            .par_iter()
            .copied()
            .filter(|&v| bin(v) == at)
            .collect();
        *inside
            .select_nth_unstable_by(rank - below as usize, |a, b| a.total_cmp(b))
            .1
    })
}

/// The median of `values` (the upper one of an even count) and their `q` quantile, each the
/// value of rank [`rank_of`] (0 when empty).
fn median_and_quantile(values: &[f32], q: f64) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 0.0);
    }
    let n = values.len();
    let [m, q] = order_statistics(values, [rank_of(n, 0.5), rank_of(n, q)]);
    (m as f64, q as f64)
}

/// The share of pixels above which the roughening statistic lies: its upper decile.
const ROUGHENING_QUANTILE: f64 = 0.9;

/// Carries a step's residual `r = b - (H* H + lambda D* W D) u` over a change of the weights
/// `W` to the next step's: `old_term` holds `D* W D u` of the old weights (taken before the
/// change), `term` is scratch; `r += lambda (D* W_old D u - D* W_new D u)`. The blur is not
/// applied, which saves the pair each later CG solve would spend on its first residual.
fn reweigh_residual(
    d: &GradientGram,
    lambda: f32,
    u: &[f32],
    r: &mut [f32],
    old_term: &[f32],
    term: &mut [f32],
) {
    d.apply(u, term);
    r.par_iter_mut()
        .zip(old_term.par_iter().zip(term.par_iter()))
        .for_each(|(r, (&old, &new))| *r += lambda * (old - new));
}

/// The vectors a TV solve works in besides its estimate: the right-hand side `H* z`, a frame of
/// scratch (`|grad u|`, the gradient term), the previous estimate, conjugate gradients' vectors, the
/// step system's `H p` and its weights; about eight frames of the domain. A caller restoring
/// channels or tiles one after another keeps one [`TvWork`] for all of them
/// ([`restore_tv_in`]), so that every solve after the first works in memory already mapped:
/// at 20 MP a frame mapped afresh costs about 20 000 page faults, and one freed is unmapped.
#[derive(Default)]
pub struct TvWork {
    rhs: Vec<f32>,
    g: Vec<f32>,
    previous: Vec<f32>,
    cg: CgWork,
    blurred: Vec<f32>,
    weights: Vec<f32>,
}

impl TvWork {
    /// The step system's `H p` vector, free between solves, as `n` values (a caller's scratch
    /// of the blur's range, so that it need not map a frame of its own).
    pub fn range_scratch(&mut self, n: usize) -> &mut [f32] {
        self.blurred = reuse_buffer(std::mem::take(&mut self.blurred), n);
        &mut self.blurred
    }
}

/// Restores one channel `z` (frame) with the blur `h` from the start `u0` (on `h`'s domain,
/// which `grad` is the gradient over), preconditioned by `preconditioner` if given.
pub fn restore_tv(
    h: &dyn LinearOperator,
    grad: &Gradient,
    z: &[f32],
    u0: Vec<f32>,
    options: &TvOptions,
    preconditioner: Option<&mut dyn StepPreconditioner>,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Solution> {
    let mut work = TvWork::default();
    restore_tv_in(
        &mut work,
        h,
        grad,
        z,
        u0,
        options,
        preconditioner,
        progress,
        cancel,
    )
}

/// [`restore_tv`] in the vectors of `work`, which it leaves there for the next solve.
pub fn restore_tv_in(
    work: &mut TvWork,
    h: &dyn LinearOperator,
    grad: &Gradient,
    z: &[f32],
    u0: Vec<f32>,
    options: &TvOptions,
    mut preconditioner: Option<&mut dyn StepPreconditioner>,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Solution> {
    let n = h.domain_len();
    assert_eq!(u0.len(), n, "tv: the start must be on the blur's domain");
    let timed = Timed::new(h);
    let h: &dyn LinearOperator = &timed;
    if let Some(p) = preconditioner.as_deref() {
        assert_eq!(p.domain_len(), n, "tv: the preconditioner's domain");
    }
    let TvWork {
        rhs,
        g,
        previous,
        cg: cg_work,
        blurred,
        weights,
    } = work;
    *rhs = reuse_buffer(std::mem::take(rhs), n);
    h.adjoint(z, rhs);
    check_finite(rhs, "tv: H* z")?;
    let rhs = &*rhs;
    let lambda = options.lambda as f32;
    let mut system = step_system_in(
        h,
        grad,
        lambda,
        std::mem::take(blurred),
        std::mem::take(weights),
    );
    let cg_options = CgOptions {
        max_iter: options.cg_iterations,
        rel_tol: options.cg_tol,
    };
    let mut u = u0;
    *g = reuse_buffer(std::mem::take(g), n);
    let g = &mut *g;
    previous.clear();
    previous.extend_from_slice(&u);
    let mut solution = Solution::default();
    // The prior's weight relative to lambda: TV's in the first step, then the prior's, matched
    // to TV at the RMS gradient of the first step's estimate.
    let alpha = options.prior.alpha();
    let mut prior_scale: Option<f64> = None;
    let mut epsilon = options.epsilon;
    // The largest upper decile of |grad u| of the estimates so far, and the last step's
    // relative change.
    let mut roughness: Option<f64> = None;
    let mut previous_change = f64::INFINITY;
    solution.stop = Some(TvStop::StepCap);
    // Whether `cg_work` holds the residual of the last solve, carried into the next (the first
    // solve computes its own: one operator pair).
    let mut carried = false;
    for outer in 0..options.max_outer {
        cancel.check()?;
        progress.update(outer as f64 / options.max_outer as f64, "tv");
        let (step_alpha, scale) = match prior_scale {
            Some(s) => (alpha, s),
            None => (1.0, 1.0),
        };
        solution.smoothing = Some(epsilon);
        // The residual the last solve ended with is of the old weights: its gradient term
        // `lambda D* W D u` before the weights change, subtracted again after.
        if carried {
            let (_, old_term) = cg_work.residual_and_spare();
            system.b.apply(&u, old_term);
        }
        let weights = irls_weights(grad, &u, epsilon, step_alpha, scale, system.b.weights_mut());
        if let Some(p) = preconditioner.as_deref_mut() {
            p.set_weight(options.lambda * weights.typical);
        }
        if carried {
            let (r, old_term) = cg_work.residual_and_spare();
            reweigh_residual(&system.b, lambda, &u, r, old_term, g);
        }
        let stage = format!("tv step {}", outer + 1);
        let start = if carried {
            Residual::Carried
        } else {
            Residual::Computed
        };
        let cg = pcg_from(
            &system,
            preconditioner.as_deref().map(|p| p as &dyn LinearOperator),
            rhs,
            &mut u,
            &cg_options,
            &stage,
            cancel,
            cg_work,
            start,
        )?;
        check_finite(&u, &stage)?;
        solution.iterations = outer + 1;
        solution.inner_iterations += cg.iterations;
        solution.cg_residual = Some(cg.rel_residual);
        solution.operator_pairs += cg.iterations + usize::from(start == Residual::Computed);
        carried = true;
        let diff = reduce::sum_blocks(n, |r| {
            reduce::sum4(r, |i| ((u[i] - previous[i]) as f64).powi(2))
        });
        solution.rel_change = (diff / dot(&u, &u).max(f64::MIN_POSITIVE)).sqrt();
        let switching = alpha != 1.0 && prior_scale.is_none();
        if switching {
            // From the TV estimate on, the prior's weights: lambda' / lambda =
            // g_rms^(1 - alpha) / alpha, g_rms of this estimate.
            let g_rms = rms_gradient(grad, &u, epsilon);
            prior_scale = Some(g_rms.powf(1.0 - alpha) / alpha);
            solution.prior_weight = Some(options.lambda * g_rms.powf(1.0 - alpha) / alpha);
        }
        gradient_magnitudes(grad, &u, g);
        let n_mag = g.len();
        // The typical pixel's |grad u| sets the smoothing; its upper decile watches for
        // amplified noise, which raises it over a large share of the frame where sharpened
        // points and edges raise it only where they are.
        let (typical, upper) = median_and_quantile(&g[..n_mag], ROUGHENING_QUANTILE);
        if let Some(last) = roughness {
            let floor = (0.1 * options.epsilon_min).max(last);
            if outer >= 2 && !switching && upper > floor * (1.0 + options.roughening) {
                // The step amplified the noise: back to the previous estimate.
                u.copy_from_slice(previous);
                solution.iterations = outer;
                solution.rel_change = previous_change;
                solution.stop = Some(TvStop::Roughening);
                break;
            }
        }
        roughness = Some(roughness.map_or(upper, |r| r.max(upper)));
        if solution.rel_change < options.tol && !switching {
            solution.stop = Some(TvStop::Converged);
            break;
        }
        // The next step's smoothing: the median |grad u|, bounded. TV's only: the
        // hyper-Laplacian weights grow as eps^(alpha - 2) on flat ground and already favour
        // sparse gradients (starfield at alpha 0.5: interior RMSE 0.0044 -> 0.0047 with the
        // smaller smoothing).
        if alpha == 1.0 {
            epsilon = typical.clamp(options.epsilon_min, options.epsilon);
        }
        previous_change = solution.rel_change;
        previous.copy_from_slice(&u);
    }
    progress.update(1.0, "tv");
    *blurred = system.a.into_scratch();
    *weights = system.b.into_weights();
    solution.u = u;
    solution.operator_seconds = timed.seconds();
    Ok(solution)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accuracy::metrics::rmse;
    use crate::geometry::Affine;
    use crate::motion::DwellPoint;
    use crate::operator::{dot_test, Boundary, PixelPsf, SvConv};
    use crate::progress::NoProgress;

    /// TV on `op` from `u0` without a preconditioner, progress or cancellation.
    fn tv_from(
        op: &dyn LinearOperator,
        domain: &Domain,
        z: &[f32],
        u0: Vec<f32>,
        o: &TvOptions,
    ) -> Solution {
        restore_tv(
            op,
            &Gradient::on(domain),
            z,
            u0,
            o,
            None,
            &NoProgress,
            &CancelFlag::new(),
        )
        .unwrap()
    }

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

    /// A curved, rotating path of `n` equal dwell points on a `w` x `h` frame.
    fn curved_path(w: usize, h: usize, n: usize) -> Vec<DwellPoint> {
        let centre = [w as f64 / 2.0, h as f64 / 2.0];
        (0..n)
            .map(|i| {
                let s = i as f64 / n as f64;
                DwellPoint {
                    weight: 1.0 / n as f64,
                    transform: Affine::similarity_about(
                        centre,
                        0.06 * s,
                        1.0,
                        [4.0 * s + 0.5 * (6.0 * s).sin(), -1.5 * s * s],
                    ),
                }
            })
            .collect()
    }

    #[test]
    fn step_system_and_preconditioner_are_self_adjoint() {
        // The composed system H* H + lambda D* W D passes the dot test on the PSF grid's
        // operator and on every pixel's own PSF, on both boundaries, with uneven weights.
        let (w, h) = (30, 20);
        let grid = box_grid(w, h, 5);
        let dwell = curved_path(w, h, 9);
        for boundary in [Boundary::Enlarged, Boundary::Frame] {
            let grid_op = SvConv::new(&grid, boundary);
            let pixel_op = PixelPsf::new(&dwell, w, h, boundary);
            let ops: [(&dyn LinearOperator, Domain); 2] = [
                (&grid_op, *grid_op.domain()),
                (&pixel_op, *pixel_op.domain()),
            ];
            for (i, (op, domain)) in ops.into_iter().enumerate() {
                let grad = Gradient::on(&domain);
                let mut system = step_system(op, &grad, 0.1);
                system
                    .b
                    .weights_mut()
                    .iter_mut()
                    .enumerate()
                    .for_each(|(j, v)| *v = 1.0 + (j % 7) as f32);
                let err = dot_test(&system, 1 + i as u64);
                assert!(err < 1e-5, "{boundary:?} operator {i}: {err}");
            }
        }
        let op = SvConv::new(&grid, Boundary::Enlarged);
        let mut c = MeanPsfCirculant::new(&grid, op.domain());
        c.set_weight(0.1);
        assert!(dot_test(&c, 2) < 1e-5);
    }

    #[test]
    fn step_system_is_the_normal_operator_of_the_tv_step() {
        // (H* H + lambda D* W D) x against its terms applied one by one.
        let (w, h) = (24, 18);
        let dwell = curved_path(w, h, 7);
        let op = PixelPsf::new(&dwell, w, h, Boundary::Enlarged);
        let grad = Gradient::on(op.domain());
        let n = op.domain_len();
        let weights: Vec<f32> = (0..n).map(|j| 0.5 + (j % 3) as f32).collect();
        let mut system = step_system(&op, &grad, 0.2);
        system.b.weights_mut().copy_from_slice(&weights);
        let x: Vec<f32> = (0..n).map(|j| ((j * 37) % 11) as f32 / 11.0).collect();
        let mut got = vec![0.0; n];
        system.apply(&x, &mut got);
        let mut hx = vec![0.0; op.range_len()];
        op.apply(&x, &mut hx);
        let mut expect = vec![0.0; n];
        op.adjoint(&hx, &mut expect);
        let mut g = vec![0.0; 2 * n];
        grad.apply(&x, &mut g);
        for (j, v) in g.iter_mut().enumerate() {
            *v *= weights[j % n];
        }
        let mut dtg = vec![0.0; n];
        grad.adjoint(&g, &mut dtg);
        for (e, d) in expect.iter_mut().zip(&dtg) {
            *e += 0.2 * d;
        }
        let worst = got
            .iter()
            .zip(&expect)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-6, "{worst}");
        // The same values to the bit as the sum of the two terms composed by `Sum`, and the
        // curvature it returns is x . A x.
        let mut gradient_term = GradientGram::new(grad);
        gradient_term.weights_mut().copy_from_slice(&weights);
        let sum = crate::operator::Sum::new(Gram::new(&op), 0.2, gradient_term);
        let mut composed = vec![0.0; n];
        sum.apply(&x, &mut composed);
        assert_eq!(got, composed);
        let mut again = vec![0.0; n];
        let curvature = system.apply_dot(&x, &mut again);
        assert_eq!(again, got);
        let reference = dot(&x, &got);
        assert!(
            (curvature - reference).abs() <= 1e-9 * reference.abs(),
            "{curvature}"
        );
    }

    /// `b - A u` for `A` the step system.
    fn residual(system: &StepSystem, b: &[f32], u: &[f32]) -> Vec<f32> {
        let mut au = vec![0.0; b.len()];
        system.apply(u, &mut au);
        b.iter().zip(&au).map(|(b, a)| b - a).collect()
    }

    #[test]
    fn weights_and_magnitudes_formed_row_by_row_are_the_gradient_planes_to_the_bit() {
        // The one-pass forms against Eq. (8)'s weights and |grad u| from the gradient's planes.
        let (w, h) = (37, 23);
        let grad = Gradient {
            width: w,
            height: h,
        };
        let n = w * h;
        let u: Vec<f32> = (0..n)
            .map(|i| ((i * 41) % 29) as f32 / 29.0 + if i % 11 == 0 { 0.7 } else { 0.0 })
            .collect();
        let mut g = vec![0.0; 2 * n];
        grad.apply(&u, &mut g);
        let (gx, gy) = g.split_at(n);
        let m2: Vec<f32> = (0..n).map(|i| gx[i] * gx[i] + gy[i] * gy[i]).collect();
        let (eps, scale) = (0.03f64, 1.7f64);
        let eps2 = (eps * eps) as f32;
        let mut weights = vec![0.0; n];
        let reweighted = irls_weights(&grad, &u, eps, 1.0, scale, &mut weights);
        let expect: Vec<f32> = m2
            .iter()
            .map(|&m| scale as f32 / (m + eps2).sqrt())
            .collect();
        assert_eq!(weights, expect);
        // The typical weight is the one at the RMS gradient.
        let rms2 = m2.iter().map(|&m| m as f64).sum::<f64>() / n as f64 + eps * eps;
        let typical = scale / rms2.sqrt();
        assert!((reweighted.typical - typical).abs() <= 1e-12 * typical);
        let alpha = 0.6;
        irls_weights(&grad, &u, eps, alpha, scale, &mut weights);
        let (power, coefficient) = (((alpha - 2.0) / 2.0) as f32, (scale * alpha) as f32);
        let expect: Vec<f32> = m2
            .iter()
            .map(|&m| coefficient * (m + eps2).powf(power))
            .collect();
        assert_eq!(weights, expect);
        let mut magnitudes = vec![0.0; n];
        gradient_magnitudes(&grad, &u, &mut magnitudes);
        let expect: Vec<f32> = m2.iter().map(|m| m.sqrt()).collect();
        assert_eq!(magnitudes, expect);
        let rms = rms_gradient(&grad, &u, eps);
        assert!((rms - rms2.sqrt()).abs() <= 1e-12 * rms);
    }

    #[test]
    fn solves_in_one_work_one_after_another_are_the_solves_each_in_its_own() {
        // The vectors kept from one channel's solve (and left over from another size) do not
        // leak into the next: the same estimates, to the bit, as solves in fresh work.
        let o = TvOptions {
            lambda: 0.003,
            ..TvOptions::default()
        };
        let mut work = TvWork::default();
        for (w, h) in [(40, 30), (40, 30), (24, 36), (40, 30)] {
            let (_, op, _, z) = blurred_blocks(w, h, Boundary::Enlarged);
            let grad = Gradient::on(op.domain());
            let start = op.domain().extend(&z);
            let fresh = tv_from(&op, op.domain(), &z, start.clone(), &o);
            let kept = restore_tv_in(
                &mut work,
                &op,
                &grad,
                &z,
                start,
                &o,
                None,
                &NoProgress,
                &CancelFlag::new(),
            )
            .unwrap();
            assert!(fresh.operator_pairs > 1);
            assert_eq!(kept.u, fresh.u, "{w} x {h}");
            assert_eq!(kept.operator_pairs, fresh.operator_pairs);
            assert_eq!(kept.stop, fresh.stop);
        }
    }

    #[test]
    fn a_residual_carried_over_new_weights_is_the_new_systems_residual() {
        // The residual of the old weights, corrected by the gradient term alone, against the
        // residual of the new system computed through the blur.
        let (w, h) = (40, 30);
        let (_, op, truth, z) = blurred_blocks(w, h, Boundary::Enlarged);
        let grad = Gradient::on(op.domain());
        let n = op.domain_len();
        let mut b = vec![0.0; n];
        op.adjoint(&z, &mut b);
        let lambda = 0.05;
        let mut system = step_system(&op, &grad, lambda);
        let mut g = vec![0.0; n];
        let u: Vec<f32> = truth
            .iter()
            .enumerate()
            .map(|(i, v)| v + 0.02 * ((i * 31 % 17) as f32 - 8.0) / 8.0)
            .collect();
        irls_weights(&grad, &u, 0.05, 1.0, 1.0, system.b.weights_mut());
        let mut r = residual(&system, &b, &u);
        let mut old_term = vec![0.0; n];
        system.b.apply(&u, &mut old_term);
        // New weights: another smoothing and the hyper-Laplacian's shape.
        irls_weights(&grad, &u, 0.01, 0.7, 2.0, system.b.weights_mut());
        reweigh_residual(&system.b, lambda, &u, &mut r, &old_term, &mut g);
        let expect = residual(&system, &b, &u);
        let scale = expect.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let worst = r
            .iter()
            .zip(&expect)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(scale > 0.0 && worst <= 1e-5 * scale, "{worst} of {scale}");
        // And the weights did change the residual: the carry is not a no-op.
        let before = residual(
            &{
                let mut s = step_system(&op, &grad, lambda);
                irls_weights(&grad, &u, 0.05, 1.0, 1.0, s.b.weights_mut());
                s
            },
            &b,
            &u,
        );
        let moved = before
            .iter()
            .zip(&expect)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(moved > 100.0 * worst, "{moved} against {worst}");
    }

    #[test]
    fn only_the_first_step_spends_a_pair_on_its_residual() {
        // Every step runs (tol 0, no roughening stop); the pairs are the CG iterations and
        // the first step's starting residual.
        let (w, h) = (40, 30);
        let (_, op, _, z) = blurred_blocks(w, h, Boundary::Enlarged);
        let options = TvOptions {
            lambda: 1e-3,
            tol: 0.0,
            roughening: f64::INFINITY,
            ..TvOptions::default()
        };
        let s = tv_from(&op, op.domain(), &z, op.extend(&z), &options);
        assert_eq!(s.iterations, options.max_outer);
        assert!(s.inner_iterations > options.max_outer, "{s:?}");
        assert_eq!(s.operator_pairs, s.inner_iterations + 1);
    }

    /// The blocky scene of a `w` x `h` frame on the domain of `boundary` and its noise-free
    /// blur by a 5 x 5 box grid: (grid, operator, truth on the operator's domain, blurred frame).
    fn blurred_blocks(
        w: usize,
        h: usize,
        boundary: Boundary,
    ) -> (PsfGrid, SvConv, Vec<f32>, Vec<f32>) {
        let grid = box_grid(w, h, 5);
        let op = SvConv::new(&grid, boundary);
        let truth = op.extend(&blocks(w, h));
        let mut z = vec![0.0; w * h];
        op.apply(&truth, &mut z);
        (grid, op, truth, z)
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
        prior_objective(h, z, u, options.lambda, 1.0, options.epsilon)
    }

    /// `1/2 ||z - H u||^2 + weight sum (|grad u|^2 + eps^2)^(alpha / 2)`.
    fn prior_objective(
        h: &SvConv,
        z: &[f32],
        u: &[f32],
        weight: f64,
        alpha: f64,
        epsilon: f64,
    ) -> f64 {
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
            .map(|(&a, &b)| ((a * a + b * b) as f64 + epsilon.powi(2)).powf(alpha / 2.0))
            .sum();
        0.5 * data + weight * tv
    }

    /// `v` with Gaussian noise of `sigma` (seeded).
    fn noisy(v: &[f32], sigma: f64, seed: u64) -> Vec<f32> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0, sigma).unwrap();
        v.iter()
            .map(|&x| x + normal.sample(&mut rng) as f32)
            .collect()
    }

    #[test]
    fn the_hyper_laplacian_prior_lowers_its_objective_and_recovers_blocks_closer_than_tv() {
        // A blocky scene (known answer, the sparse gradients a prior sharper than TV favours),
        // blurred by the SV operator, with noise. After TV's first step, every step of the
        // hyper-Laplacian weights lowers its own objective (each majorises it and touches it at
        // the current estimate: t^alpha is concave in t^2); the estimate is closer to the
        // truth than TV's with the same noise-derived lambda.
        let (w, h_) = (48, 40);
        let (_, op, truth, clean) = blurred_blocks(w, h_, Boundary::Frame);
        let z = noisy(&clean, 0.01, 5);
        let tv_options = TvOptions {
            lambda: crate::pipeline::lambda_from_noise(0.01, 1.0),
            max_outer: 10,
            cg_iterations: 30,
            tol: 0.0,
            ..TvOptions::default()
        };
        let alpha = 0.6;
        // The majorisation holds for a fixed smoothing: eps stays at its upper bound.
        let hl_options = TvOptions {
            prior: PriorShape::HyperLaplacian { alpha },
            epsilon_min: tv_options.epsilon,
            ..tv_options
        };
        let run = |o: &TvOptions| tv_from(&op, op.domain(), &z, z.clone(), o);
        let tv = run(&tv_options);
        let hl = run(&hl_options);
        assert!(tv.prior_weight.is_none());
        let weight = hl.prior_weight.expect("the prior's weight is reported");
        assert!(weight.is_finite() && weight > 0.0, "{weight}");
        let (blurred, tv_rmse, hl_rmse) =
            (rmse(&z, &truth), rmse(&tv.u, &truth), rmse(&hl.u, &truth));
        eprintln!("blurred {blurred:.4}, TV {tv_rmse:.4}, hyper-Laplacian {hl_rmse:.4}");
        assert!(
            hl_rmse < 0.9 * tv_rmse,
            "TV {tv_rmse} vs hyper-Laplacian {hl_rmse}"
        );
        assert!(hl_rmse < 0.3 * blurred, "{blurred} -> {hl_rmse}");
        let values: Vec<f64> = (2..=hl_options.max_outer)
            .map(|steps| {
                let u = run(&TvOptions {
                    max_outer: steps,
                    ..hl_options
                })
                .u;
                prior_objective(&op, &z, &u, weight, alpha, hl_options.epsilon)
            })
            .collect();
        eprintln!("hyper-Laplacian objective by step from 2: {values:?}");
        for pair in values.windows(2) {
            assert!(pair[1] <= pair[0] * (1.0 + 1e-5), "{values:?}");
        }
    }

    #[test]
    fn a_roughening_estimate_stops_the_reweighting_at_the_previous_step() {
        // Known answer: the blocky scene, blurred by the model, with noise. At a weight far
        // below the noise's, every step lowers the weights where the noise made gradients and
        // the estimate roughens: the rule undoes the step that roughens it and returns the
        // earlier estimate, which is closer to the truth than running all steps. At the
        // noise's weight the estimate does not roughen, and the rule changes nothing.
        let (w, h_) = (48, 40);
        let (_, op, truth, clean) = blurred_blocks(w, h_, Boundary::Frame);
        let z = noisy(&clean, 0.02, 7);
        let run = |o: &TvOptions| tv_from(&op, op.domain(), &z, z.clone(), o);
        let small = TvOptions {
            lambda: 0.05 * crate::pipeline::lambda_from_noise(0.02, 1.0),
            max_outer: 8,
            tol: 0.0,
            ..TvOptions::default()
        };
        let stopped = run(&small);
        let unchecked = run(&TvOptions {
            roughening: f64::INFINITY,
            ..small
        });
        let (e_stopped, e_unchecked) = (rmse(&stopped.u, &truth), rmse(&unchecked.u, &truth));
        eprintln!(
            "weight x 0.05: stopped after {} steps ({:?}): RMSE {e_stopped:.4}; all {} steps: {e_unchecked:.4}",
            stopped.iterations, stopped.stop, unchecked.iterations
        );
        assert_eq!(stopped.stop, Some(TvStop::Roughening));
        assert!(stopped.iterations >= 2 && stopped.iterations < small.max_outer);
        assert_eq!(unchecked.stop, Some(TvStop::StepCap));
        assert_eq!(unchecked.iterations, small.max_outer);
        assert!(
            e_stopped < 0.8 * e_unchecked,
            "{e_stopped} vs {e_unchecked}"
        );
        // The estimate returned is the previous step's: the same as stopping there.
        let earlier = run(&TvOptions {
            max_outer: stopped.iterations,
            roughening: f64::INFINITY,
            ..small
        });
        assert_eq!(earlier.u, stopped.u);

        let sound = TvOptions {
            lambda: crate::pipeline::lambda_from_noise(0.02, 1.0),
            ..small
        };
        let s = run(&sound);
        let s_unchecked = run(&TvOptions {
            roughening: f64::INFINITY,
            ..sound
        });
        assert_eq!(s.stop, Some(TvStop::StepCap));
        assert_eq!(s.u, s_unchecked.u);
    }

    /// A dark sky with `count` points of varied brightness (2 x 2 px), blurred by a box of
    /// `k`: a starfield's sparse gradients.
    fn blurred_points(w: usize, h: usize, k: usize, count: usize) -> (SvConv, Vec<f32>, Vec<f32>) {
        use rand::{Rng, SeedableRng};
        let grid = box_grid(w, h, k);
        let op = SvConv::new(&grid, Boundary::Frame);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut truth = vec![0.02f32; w * h];
        for _ in 0..count {
            let (x, y) = (rng.random_range(2..w - 3), rng.random_range(2..h - 3));
            let v = rng.random_range(0.2f32..0.9);
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                truth[(y + dy) * w + x + dx] = v;
            }
        }
        let mut clean = vec![0.0; w * h];
        op.apply(&truth, &mut clean);
        (op, truth, clean)
    }

    #[test]
    fn on_sparse_points_the_stop_lets_improving_steps_run_and_stops_the_one_that_worsens() {
        // Known answer: a dark sky with bright points, blurred by the model, with noise. The
        // reweighting sharpens the points step after step, which raises |grad u| where they
        // are: at a tenth of the noise's weight and above, the stop lets every step that
        // brings the estimate closer run; at a tenth the amplified noise worsens the estimate
        // from the third step on, and the stop returns the second step's, the closest.
        let (w, h_) = (96, 80);
        let (op, truth, clean) = blurred_points(w, h_, 7, 30);
        let z = noisy(&clean, 0.01, 5);
        let noise = crate::pipeline::lambda_from_noise(0.01, 1.0);
        let steps = 6;
        for factor in [0.1, 0.25, 0.5, 1.0] {
            let options = TvOptions {
                lambda: factor * noise,
                max_outer: steps,
                tol: 0.0,
                ..TvOptions::default()
            };
            let errors: Vec<f64> = (1..=steps)
                .map(|k| {
                    let o = TvOptions {
                        max_outer: k,
                        roughening: f64::INFINITY,
                        ..options
                    };
                    rmse(&tv_from(&op, op.domain(), &z, z.clone(), &o).u, &truth)
                })
                .collect();
            let ruled = tv_from(&op, op.domain(), &z, z.clone(), &options);
            eprintln!(
                "weight x {factor}: RMSE by step {errors:?}; the stop: {} steps ({:?})",
                ruled.iterations, ruled.stop
            );
            let improving = errors.windows(2).all(|p| p[1] < p[0]);
            if improving {
                assert_eq!(ruled.stop, Some(TvStop::StepCap), "weight x {factor}");
            } else {
                assert_eq!(ruled.stop, Some(TvStop::Roughening), "weight x {factor}");
                let best = errors.iter().copied().fold(f64::INFINITY, f64::min);
                assert_eq!(rmse(&ruled.u, &truth), best, "weight x {factor}");
            }
            assert_eq!(improving, factor > 0.1, "weight x {factor}: {errors:?}");
        }
    }

    #[test]
    fn the_smoothing_follows_the_estimates_median_gradient_within_its_bounds() {
        // A few bright points on a dark sky (a starfield's sparse gradients), blurred by the
        // model, with noise: its estimate's median |grad u| is far below the default
        // smoothing, so the later steps smooth by (about) the lower bound, and the result
        // differs from the fixed smoothing's. A textured scene keeps the upper bound: the same
        // estimate as with the smoothing fixed. (Whether the smaller smoothing restores a scene
        // better is measured on the reference scenes, docs/accuracy-vs-time.md.)
        let (w, h_) = (48, 40);
        let grid = box_grid(w, h_, 5);
        let op = SvConv::new(&grid, Boundary::Frame);
        let mut truth = vec![0.02f32; w * h_];
        for (x, y) in [(8, 7), (20, 30), (33, 12), (40, 33), (14, 20), (27, 5)] {
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                truth[(y + dy) * w + x + dx] = 0.9;
            }
        }
        let mut clean = vec![0.0; w * h_];
        op.apply(&truth, &mut clean);
        let z = noisy(&clean, 0.002, 3);
        let adaptive = TvOptions {
            lambda: 4.0 * crate::pipeline::lambda_from_noise(0.002, 1.0),
            max_outer: 10,
            tol: 0.0,
            ..TvOptions::default()
        };
        let fixed = TvOptions {
            epsilon_min: adaptive.epsilon,
            ..adaptive
        };
        let sparse = tv_from(&op, op.domain(), &z, z.clone(), &adaptive);
        let sparse_fixed = tv_from(&op, op.domain(), &z, z.clone(), &fixed);
        let last = sparse.smoothing.expect("TV reports its smoothing");
        eprintln!(
            "points: last smoothing {last:.2e}; RMSE {:.5}, fixed smoothing {:.5}",
            rmse(&sparse.u, &truth),
            rmse(&sparse_fixed.u, &truth)
        );
        assert!(
            last < 0.5 * adaptive.epsilon && last >= adaptive.epsilon_min,
            "{last}"
        );
        assert_eq!(sparse_fixed.smoothing, Some(adaptive.epsilon));
        assert_ne!(sparse.u, sparse_fixed.u);

        let (_, op_b, _, clean_b) = blurred_blocks(w, h_, Boundary::Frame);
        let texture: Vec<f32> = clean_b
            .iter()
            .enumerate()
            .map(|(i, v)| v + 0.1 * ((i % 7) as f32 / 7.0))
            .collect();
        let run_b = |o: &TvOptions| tv_from(&op_b, op_b.domain(), &texture, texture.clone(), o);
        let (textured, textured_fixed) = (run_b(&adaptive), run_b(&fixed));
        assert_eq!(textured.smoothing, Some(adaptive.epsilon));
        assert_eq!(textured.u, textured_fixed.u);
    }

    /// The `q` quantile of `values` by one selection over them all.
    fn selected(values: &[f32], q: f64) -> f64 {
        let (mut v, rank) = (values.to_vec(), rank_of(values.len(), q));
        *v.select_nth_unstable_by(rank, |a, b| a.total_cmp(b)).1 as f64
    }

    #[test]
    fn the_median_and_quantile_are_the_values_of_their_ranks() {
        assert_eq!(median_and_quantile(&[3.0, 1.0, 2.0], 0.9), (2.0, 3.0));
        assert_eq!(median_and_quantile(&[4.0, 1.0, 3.0, 2.0], 0.5), (3.0, 3.0));
        assert_eq!(median_and_quantile(&[], 0.9), (0.0, 0.0));
        // Many equal values, both signs and zeros of both signs, values one bin apart and
        // more values than one histogram's chunk: the same values as one selection.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [1, 2, 10, 101, 1000, 3 * (1 << 20) + 7] {
            let v: Vec<f32> = (0..n)
                .map(|i| match i % 5 {
                    0 => 0.25,
                    1 => -0.0,
                    2 => rng.random_range(-1.0f32..1.0),
                    3 => 1e-3 * rng.random_range(0.0f32..1.0),
                    _ => f32::from_bits(0x3e80_0000 + (i as u32 % 300)),
                })
                .collect();
            for q in [0.0, 0.1, 0.5, 0.9, 1.0] {
                let (m, upper) = median_and_quantile(&v, q);
                assert_eq!(m, selected(&v, 0.5), "{n} median");
                assert_eq!(upper, selected(&v, q), "{n} quantile {q}");
            }
        }
    }

    #[test]
    fn alpha_one_is_tv() {
        // The hyper-Laplacian weights at alpha = 1 are TV's: the same estimate.
        let (w, h_) = (30, 24);
        let (_, op, _, z) = blurred_blocks(w, h_, Boundary::Enlarged);
        let options = TvOptions {
            lambda: 1e-3,
            ..TvOptions::default()
        };
        let run = |o: &TvOptions| tv_from(&op, op.domain(), &z, op.extend(&z), o).u;
        let tv = run(&options);
        let one = run(&TvOptions {
            prior: PriorShape::HyperLaplacian { alpha: 1.0 },
            ..options
        });
        let worst = tv
            .iter()
            .zip(&one)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-5, "{worst}");
    }

    #[test]
    fn reweighting_steps_lower_the_objective_at_default_settings() {
        // Each step of Eq. (8) minimises (partly, by a few CG iterations from the current
        // estimate) a quadratic that majorises Eq. (7) and touches it there, so Eq. (7) never
        // rises; with the default step and CG caps the steps settle and the blocky scene
        // (known answer) comes back from its noise-free SV blur.
        let (w, h_) = (48, 40);
        let (_, op, truth, z) = blurred_blocks(w, h_, Boundary::Enlarged);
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
            last = tv_from(&op, op.domain(), &z, op.extend(&z), &o);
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
        // must come close to it (known answer), far closer than the blurred frame, with and
        // without the circulant preconditioner.
        let (w, h_) = (48, 40);
        let (grid, op, truth, z) = blurred_blocks(w, h_, Boundary::Frame);
        let options = TvOptions {
            lambda: 1e-4,
            max_outer: 30,
            cg_iterations: 30,
            tol: 1e-4,
            ..TvOptions::default()
        };
        let mut circulant = MeanPsfCirculant::new(&grid, op.domain());
        let preconditioners: [Option<&mut dyn StepPreconditioner>; 2] =
            [None, Some(&mut circulant)];
        for (i, pre) in preconditioners.into_iter().enumerate() {
            let sol = restore_tv(
                &op,
                &Gradient::on(op.domain()),
                &z,
                z.clone(),
                &options,
                pre,
                &NoProgress,
                &CancelFlag::new(),
            )
            .unwrap();
            let (before, after) = (rmse(&z, &truth), rmse(&sol.u, &truth));
            eprintln!("preconditioner {i}: blurred {before:.4}, TV {after:.4}");
            assert!(after < 0.25 * before, "{i}: {before} -> {after}");
        }
    }

    #[test]
    fn every_pixels_own_psf_recovers_the_scene_on_the_enlarged_domain() {
        // TV over PixelPsf: the blocky scene on the enlarged domain (light from the margin
        // enters the frame), blurred by the operator itself; the frame comes back from the
        // domain's crop, far closer than the blurred frame.
        let (w, h_) = (48, 40);
        let dwell = curved_path(w, h_, 9);
        let op = PixelPsf::new(&dwell, w, h_, Boundary::Enlarged);
        let domain = *op.domain();
        let truth = domain.extend(&blocks(w, h_));
        let mut z = vec![0.0; w * h_];
        op.apply(&truth, &mut z);
        let options = TvOptions {
            lambda: 1e-4,
            max_outer: 30,
            cg_iterations: 30,
            tol: 1e-4,
            ..TvOptions::default()
        };
        let sol = tv_from(&op, &domain, &z, domain.extend(&z), &options);
        let truth_frame = domain.crop(&truth);
        let (before, after) = (
            rmse(&z, &truth_frame),
            rmse(&domain.crop(&sol.u), &truth_frame),
        );
        eprintln!("blurred {before:.4}, TV on every pixel's PSF {after:.4}");
        assert!(after < 0.25 * before, "{before} -> {after}");
    }
}
