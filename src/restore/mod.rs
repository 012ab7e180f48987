//! The restorations of section 7: total variation by reweighted conjugate gradients (`tv`,
//! Eq. 7-8, with `cg`) and Richardson-Lucy (`lucy`, Eq. 20) over the bilinear grid and pixel by
//! pixel, plus the noise-level estimate that sets the TV weight when none is given.

pub mod cg;
pub mod lucy;
pub mod tv;

use rayon::prelude::*;

use crate::{Error, Result};

/// A solver's estimate and what it took.
#[derive(Debug, Clone, Default)]
pub struct Solution {
    /// The estimate on the operator's domain.
    pub u: Vec<f32>,
    /// Outer iterations (TV reweighting steps, RL iterations).
    pub iterations: usize,
    /// CG iterations summed over the TV steps (0 for RL).
    pub inner_iterations: usize,
    /// Applications of `H` together with `H*`.
    pub operator_pairs: usize,
    /// Wall time of the applications of `H` and `H*` (for pixel-wise Richardson-Lucy, whose
    /// blocks run in parallel: the operator's share of the blocks' time, of the wall time).
    pub operator_seconds: f64,
    /// Relative change of the estimate over the last iteration.
    pub rel_change: f64,
    /// `||b - A x|| / ||b||` of the last CG solve (TV; None for RL). A system CG cannot
    /// solve to its tolerance within the cap (a PSF with spectral zeros and a tiny weight) stops
    /// at the cap: this says how far it got.
    pub cg_residual: Option<f64>,
    /// The weight of the regulariser in its last step, where the solver derives it (the
    /// hyper-Laplacian prior's, matched to TV's weight at the estimate's RMS gradient).
    pub prior_weight: Option<f64>,
    /// Why TV's reweighting stopped (None for RL).
    pub stop: Option<TvStop>,
    /// TV: the smoothing `eps` of `|grad u|` in the last step (image units).
    pub smoothing: Option<f64>,
}

/// Why TV's reweighting stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TvStop {
    /// The estimate changed by less than the tolerance over a step.
    Converged,
    /// The step cap was reached.
    StepCap,
    /// A step roughened the estimate (the upper decile of its `|grad u|` rose): the step was
    /// undone, and the estimate is the previous step's. The weight is likely too small for the
    /// noise.
    Roughening,
}

/// `Err(Error::Numerics)` naming `stage` and the first element that is NaN or infinite. The
/// frame is scanned in parallel blocks, each counted without a branch per value (so that it
/// vectorises; a solver checks its estimate after every step), and only the first block with
/// a bad value is searched for it.
pub fn check_finite(v: &[f32], stage: &str) -> Result<()> {
    use crate::operator::reduce::BLOCK;
    let bad_block = v
        .par_chunks(BLOCK)
        .position_first(|block| block.iter().filter(|x| !x.is_finite()).count() > 0);
    let first = bad_block.and_then(|b| {
        let at = b * BLOCK;
        v[at..].iter().position(|x| !x.is_finite()).map(|i| at + i)
    });
    match first {
        None => Ok(()),
        Some(i) => Err(Error::Numerics(format!(
            "{stage}: non-finite value at element {i}"
        ))),
    }
}

/// Full scale of a channel: 1 for data within the unit range (every integer depth decodes
/// there), the largest magnitude for float data beyond it. Parameters stated in absolute units
/// for [0, 1] images (the TV smoothing and the floor of its weight) are taken as multiples of
/// it, so that scaling a float image scales its restoration by the same factor.
pub fn full_scale(z: &[f32]) -> f64 {
    z.par_iter()
        .filter(|v| v.is_finite())
        .map(|&v| v.abs() as f64)
        .reduce(|| 1.0, f64::max)
}

/// Noise standard deviation of a `width` x `height` image from the median absolute finest
/// diagonal Haar coefficient (Donoho's estimator, `median |d| / 0.6745`); blur leaves that
/// band to the noise.
pub fn noise_sigma(z: &[f32], width: usize, height: usize) -> f64 {
    // The coefficients of the row pairs in parallel, in order.
    let mut d: Vec<f64> = (0..height.saturating_sub(1))
        .into_par_iter()
        .step_by(2)
        .flat_map_iter(|y| {
            (0..width.saturating_sub(1))
                .step_by(2)
                .filter_map(move |x| {
                    let i = y * width + x;
                    let v = (z[i] - z[i + 1] - z[i + width] + z[i + width + 1]) as f64 / 2.0;
                    v.is_finite().then_some(v.abs())
                })
        })
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *m / 0.6745
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn noise_estimate_recovers_sigma_on_a_smooth_image() {
        let (w, h) = (200, 150);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let noise = Normal::new(0.0, 0.01).unwrap();
        let z: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                0.5 + 0.3 * (x / 40.0).sin() * (y / 30.0).cos() + noise.sample(&mut rng) as f32
            })
            .collect();
        let s = noise_sigma(&z, w, h);
        assert!((s - 0.01).abs() < 0.001, "{s}");
        assert!(check_finite(&z, "x").is_ok());
        let mut bad = z;
        bad[5] = f32::INFINITY;
        bad[w * h - 3] = f32::NAN;
        let message = check_finite(&bad, "stage").unwrap_err().to_string();
        // The first bad element, wherever the parallel scan found one.
        assert!(
            message.contains("stage") && message.contains("element 5"),
            "{message}"
        );
    }
}
