//! Quality presets: `--quality fast|balanced|best` on `svdeblur restore` and the `quality` input
//! of the service's restoration processes. Each preset is a configuration that `svdeblur bench
//! accuracy` measures (its "Presets" rows) and that lies on the Pareto front of RMSE against
//! time on the reference natural scene (`docs/accuracy-vs-time.md`; a test checks the committed
//! results). The expected time of a job comes from the frame-size measurements of `svdeblur
//! bench scale` (`docs/scaling.csv`): the default preset's time against pixels is a line fitted
//! to them ([`BALANCED_TIME`]; the small-frame figure of the accuracy run overstates large
//! frames about five times), the other presets cost their measured ratio to the default, and the
//! channels are restored in turn. A preset is applied to the choices of a run in one place,
//! `pipeline::choices`.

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
    /// 2-core machine of `docs/accuracy-vs-time.md`. Only its ratio to the default's enters the
    /// expected time ([`Preset::ratio_to_balanced`]): a 512 x 512 frame does not show how time
    /// grows with pixels.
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

/// A wall time linear in pixels: `fixed_seconds + seconds_per_megapixel * megapixels`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeModel {
    pub fixed_seconds: f64,
    pub seconds_per_megapixel: f64,
}

/// The default preset's (`balanced`) job wall time for one channel against megapixels (the PSF
/// stage, the TV restoration and writing the job's files),
/// fitted to the frame-size measurements committed in `docs/scaling.csv` (`svdeblur bench scale
/// --out docs`, 2-core machine of `docs/scaling.md`): the rows with `channels` 1, status
/// `measured`, a `tv_seconds`, the kernel run at every frame size (`kernel_target` 39,
/// `scaling::MAIN_KERNEL`) and at least `scaling::TIME_MODEL_MIN_MP`: 4, 16, 20 and 100 MP
/// (smaller frames are expected high). Each row's time is `psf_seconds +
/// tv_seconds + outputs_seconds`, its size `width * height / 1e6`; the line is the least-squares fit in relative
/// error ([`TimeModel::fit`], through the origin if the free fit would cross zero), rounded
/// to 3 decimals. The committed run: within 2.8 % of every one of those rows. `bench scale` prints
/// this constant, fitted to the run it made, to paste here; a test checks it against the
/// committed CSV.
pub const BALANCED_TIME: TimeModel = TimeModel {
    fixed_seconds: 0.661,
    seconds_per_megapixel: 0.655,
};

impl TimeModel {
    /// Seconds for a frame of `megapixels`.
    pub fn seconds(&self, megapixels: f64) -> f64 {
        self.fixed_seconds + self.seconds_per_megapixel * megapixels
    }

    /// The line through `points` (megapixels, seconds) with the least sum of squared relative
    /// errors; through the origin if that line would give a negative time at zero pixels.
    /// `None` without two different frame sizes of positive time.
    pub fn fit(points: &[(f64, f64)]) -> Option<TimeModel> {
        let points: Vec<(f64, f64)> = points
            .iter()
            .copied()
            .filter(|&(p, t)| p.is_finite() && t.is_finite() && p > 0.0 && t > 0.0)
            .collect();
        let sum = |f: &dyn Fn(f64, f64) -> f64| -> f64 {
            points.iter().map(|&(p, t)| f(p, t) / (t * t)).sum()
        };
        let (w, wp, wt, wpp, wpt) = (
            sum(&|_, _| 1.0),
            sum(&|p, _| p),
            sum(&|_, t| t),
            sum(&|p, _| p * p),
            sum(&|p, t| p * t),
        );
        let det = w * wpp - wp * wp;
        if points.len() < 2 || det <= 1e-12 * w * wpp {
            return None;
        }
        let slope = (w * wpt - wp * wt) / det;
        let fixed = (wt - slope * wp) / w;
        Some(if fixed >= 0.0 {
            TimeModel {
                fixed_seconds: fixed,
                seconds_per_megapixel: slope,
            }
        } else {
            TimeModel {
                fixed_seconds: 0.0,
                seconds_per_megapixel: wpt / wpp,
            }
        })
    }

    /// The model rounded as [`BALANCED_TIME`] holds it.
    pub fn rounded(&self) -> TimeModel {
        let r = |v: f64| (v * 1000.0).round() / 1000.0;
        TimeModel {
            fixed_seconds: r(self.fixed_seconds),
            seconds_per_megapixel: r(self.seconds_per_megapixel),
        }
    }

    /// The Rust source of [`BALANCED_TIME`] for this model, to paste into `src/presets.rs`.
    pub fn source(&self) -> String {
        let r = self.rounded();
        format!(
            "pub const BALANCED_TIME: TimeModel = TimeModel {{\n    fixed_seconds: {:.3},\n    \
             seconds_per_megapixel: {:.3},\n}};",
            r.fixed_seconds, r.seconds_per_megapixel
        )
    }
}

impl Preset {
    /// The preset's time over the default's, as `svdeblur bench accuracy` measured them on the
    /// reference natural scene.
    pub fn ratio_to_balanced(&self) -> f64 {
        self.seconds_per_megapixel / Quality::Balanced.preset().seconds_per_megapixel
    }

    /// Expected wall time for a `width` x `height` frame of `channels` channels on the
    /// reference machine: [`BALANCED_TIME`] at the frame's pixels, times the preset's
    /// [`ratio_to_balanced`](Self::ratio_to_balanced), times the channels (restored in turn).
    pub fn expected_seconds(&self, width: usize, height: usize, channels: usize) -> f64 {
        BALANCED_TIME.seconds((width * height) as f64 / 1e6)
            * self.ratio_to_balanced()
            * channels.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scaling;

    #[test]
    fn presets_buy_accuracy_with_time() {
        let [fast, balanced, best] = Quality::ALL.map(Quality::preset);
        assert!(fast.seconds_per_megapixel < balanced.seconds_per_megapixel);
        assert!(balanced.seconds_per_megapixel < best.seconds_per_megapixel);
        assert_eq!(balanced.tolerance, crate::pipeline::DEFAULT_PSF_TOLERANCE);
        // Finer grids for more accuracy.
        assert!(fast.tolerance > balanced.tolerance && balanced.tolerance > best.tolerance);
        // The order holds for the expected times, at every frame size.
        for (w, h) in [(512, 512), (4472, 4472), (10_000, 10_000)] {
            let t = [fast, balanced, best].map(|p| p.expected_seconds(w, h, 1));
            assert!(t[0] < t[1] && t[1] < t[2], "{w} x {h}: {t:?}");
        }
        assert_eq!(balanced.ratio_to_balanced(), 1.0);
        // The default preset's time is the frame-size model's; the channels multiply it, and it
        // grows with the pixels by the model's slope.
        let one = balanced.expected_seconds(1000, 1000, 1);
        assert!((one - BALANCED_TIME.seconds(1.0)).abs() < 1e-9);
        assert!((balanced.expected_seconds(1000, 1000, 3) - 3.0 * one).abs() < 1e-9);
        let slope = balanced.expected_seconds(2000, 1000, 1) - one;
        assert!((slope - BALANCED_TIME.seconds_per_megapixel).abs() < 1e-9);
        let ratio = best.expected_seconds(3000, 2000, 3) / balanced.expected_seconds(3000, 2000, 3);
        assert!((ratio - best.seconds_per_megapixel / balanced.seconds_per_megapixel).abs() < 1e-9);
    }

    #[test]
    fn the_fit_recovers_a_line_and_never_goes_below_zero() {
        let line = TimeModel {
            fixed_seconds: 0.7,
            seconds_per_megapixel: 1.9,
        };
        let points: Vec<(f64, f64)> = [1.0, 4.0, 20.0, 100.0]
            .iter()
            .map(|&p| (p, line.seconds(p)))
            .collect();
        let fit = TimeModel::fit(&points).unwrap();
        assert!((fit.fixed_seconds - 0.7).abs() < 1e-9, "{fit:?}");
        assert!((fit.seconds_per_megapixel - 1.9).abs() < 1e-9, "{fit:?}");
        // Points whose free line would be negative at zero pixels: a line through the origin.
        let steep = [(1.0, 0.5), (10.0, 20.0)];
        let fit = TimeModel::fit(&steep).unwrap();
        assert_eq!(fit.fixed_seconds, 0.0);
        assert!(fit.seconds_per_megapixel > 0.5 && fit.seconds_per_megapixel < 2.0);
        assert!(TimeModel::fit(&[(4.0, 8.0)]).is_none());
        assert!(TimeModel::fit(&[(4.0, 8.0), (4.0, 9.0)]).is_none());
        assert!(BALANCED_TIME.source().contains(&format!(
            "seconds_per_megapixel: {:.3}",
            BALANCED_TIME.seconds_per_megapixel
        )));
    }

    /// The rows of the committed `docs/scaling.csv`.
    fn committed_scaling_rows() -> Vec<scaling::Row> {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/scaling.csv");
        csv::Reader::from_path(path)
            .unwrap_or_else(|e| panic!("{path}: {e}"))
            .deserialize()
            .map(|r| r.unwrap_or_else(|e| panic!("{path}: {e}")))
            .collect()
    }

    /// Regenerating docs/scaling.* without pasting what `bench scale` printed fails here.
    #[test]
    fn the_default_time_is_the_committed_frame_size_run() {
        let rows = committed_scaling_rows();
        let (kernel, points) = scaling::default_time_points(&rows);
        assert_eq!(kernel, scaling::MAIN_KERNEL);
        let sizes: Vec<f64> = points.iter().map(|p| p.0.round()).collect();
        assert!(sizes.contains(&20.0), "no 20 MP row in {points:?}");
        let fit = TimeModel::fit(&points).expect("a fit");
        assert_eq!(
            fit.rounded(),
            BALANCED_TIME,
            "docs/scaling.csv gives this constant for src/presets.rs:\n{}",
            fit.source()
        );
        // Within 20 % of every default-kernel gray row from 4 MP up.
        let balanced = Quality::Balanced.preset();
        let large: Vec<&scaling::Row> = rows
            .iter()
            .filter(|r| r.channels == 1 && r.kernel_target == kernel && r.megapixels >= 4.0)
            .filter(|r| r.tv_seconds.is_some())
            .collect();
        assert!(large.len() >= 3, "{large:?}");
        for row in large {
            let measured = row.psf_seconds.unwrap_or(0.0)
                + row.tv_seconds.unwrap_or(0.0)
                + row.outputs_seconds.unwrap_or(0.0);
            let expected = balanced.expected_seconds(row.width, row.height, 1);
            assert!(
                (expected / measured - 1.0).abs() <= 0.2,
                "{} x {}: expected {expected:.1} s, measured {measured:.1} s",
                row.width,
                row.height
            );
        }
    }
}
