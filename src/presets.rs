//! Quality presets: `--quality fast|balanced|best` on `svdeblur restore` and the `quality` input
//! of the service's restoration processes. Each preset is a configuration that `svdeblur bench
//! accuracy` measures (its "Presets" rows) and that lies on the Pareto front of RMSE against
//! time on the reference natural scene (`docs/accuracy-vs-time.md`; a test checks the committed
//! results). The expected time scales that measurement with the frame's pixels and channels.
//! A preset is applied to the choices of a run in one place, `pipeline::choices`.

use serde::{Deserialize, Serialize};

use crate::pipeline::Method;

/// How much accuracy to buy with time.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    Serialize,
    Deserialize,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Quality {
    /// A preview: the cheapest restoration that still removes most of the blur.
    Fast,
    /// The default restoration: TV on the grid chosen for PSF tolerance 0.45.
    Balanced,
    /// The most accurate configuration measured, at several times the cost.
    Best,
}

/// What a preset runs, and what it was measured to cost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Preset {
    pub quality: Quality,
    /// The PSF tolerance the grid is chosen for (`psf::refine`): the grid follows the blur,
    /// coarse for a gentle translation, fine for a fast roll.
    pub tolerance: f64,
    pub method: Method,
    /// TV reweighting steps or RL iterations.
    pub iterations: usize,
    /// PSF and restoration wall time per megapixel and channel, measured by `svdeblur bench
    /// accuracy` on the reference natural scene (512 x 512, blur up to about 100 px) on the
    /// 2-core machine of `docs/accuracy-vs-time.md`.
    pub seconds_per_megapixel: f64,
}

impl Quality {
    pub const ALL: [Quality; 3] = [Quality::Fast, Quality::Balanced, Quality::Best];

    pub fn as_str(self) -> &'static str {
        match self {
            Quality::Fast => "fast",
            Quality::Balanced => "balanced",
            Quality::Best => "best",
        }
    }

    pub fn preset(self) -> Preset {
        let (tolerance, method, iterations, seconds_per_megapixel) = match self {
            Quality::Fast => (0.6, Method::Tv, 2, 1.62),
            Quality::Balanced => (crate::pipeline::DEFAULT_PSF_TOLERANCE, Method::Tv, 4, 4.83),
            Quality::Best => (0.3, Method::Tv, 8, 10.88),
        };
        Preset {
            quality: self,
            tolerance,
            method,
            iterations,
            seconds_per_megapixel,
        }
    }
}

impl Preset {
    /// Expected wall time for a `width` x `height` frame of `channels` channels on the
    /// reference machine (time grows linearly with pixels; the channels are restored in turn).
    pub fn expected_seconds(&self, width: usize, height: usize, channels: usize) -> f64 {
        self.seconds_per_megapixel * (width * height) as f64 / 1e6 * channels.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_buy_accuracy_with_time() {
        let [fast, balanced, best] = Quality::ALL.map(Quality::preset);
        assert!(fast.seconds_per_megapixel < balanced.seconds_per_megapixel);
        assert!(balanced.seconds_per_megapixel < best.seconds_per_megapixel);
        assert_eq!(balanced.tolerance, crate::pipeline::DEFAULT_PSF_TOLERANCE);
        // Finer grids for more accuracy.
        assert!(fast.tolerance > balanced.tolerance && balanced.tolerance > best.tolerance);
        // Linear in pixels and channels.
        let one = best.expected_seconds(1000, 1000, 1);
        assert!((one - best.seconds_per_megapixel).abs() < 1e-9);
        assert!((best.expected_seconds(2000, 1000, 3) - 6.0 * one).abs() < 1e-9);
    }
}
