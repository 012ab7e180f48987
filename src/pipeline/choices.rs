//! What a caller chooses for one run, in the one vocabulary `svdeblur psf` / `svdeblur restore`
//! (flags) and the service's processes (execute inputs) share: [`PsfChoices`] and
//! [`RestoreChoices`] derive the clap flags, the serde inputs and the OpenAPI schemas from the
//! same fields, so a name, a meaning, an enum value or a default cannot differ between the two.
//! [`Choices::resolve`] is the one place a quality preset meets explicit choices and every bound
//! is enforced, for the CLI and the service alike.

use clap::ValueEnum;
use serde::{Deserialize, Serialize};
use utoipa::openapi::schema::{ObjectBuilder, Schema, Type};
use utoipa::openapi::RefOr;

use super::{
    Method, Prior, PsfOptions, RestoreOptions, DEFAULT_ALPHA, DEFAULT_GRID, DEFAULT_LR_PIXEL_TILE,
    DEFAULT_PSF_TOLERANCE,
};
use crate::io::image::SampleDepth;
use crate::motion::{Composition, MotionModel};
use crate::operator::Boundary;
use crate::presets::{Preset, Quality};
use crate::sensor::BackgroundMode;

/// Largest PSF grid per side anyone may ask for (a grid of G x G kernels is held in memory).
pub const MAX_GRID: usize = 64;

/// The most TV reweighting steps and RL iterations one run may take (a shared service must
/// not let one job hold a worker for days; TV settles in 4-15 steps, RL in tens to hundreds).
pub const MAX_TV_ITERATIONS: usize = 100;
pub const MAX_RL_ITERATIONS: usize = 10_000;
/// The largest block side of pixel-wise RL (Fig. 11's neighbourhoods).
pub const MAX_TILE: usize = 1024;
/// The largest TV weight (images in [0, 1] flatten to their mean far below it).
pub const MAX_LAMBDA: f64 = 1e6;

/// The PSF tolerance's bounds: the share of a PSF's weight the interpolation may misplace.
pub const MIN_PSF_TOLERANCE: f64 = 1e-3;
pub const MAX_PSF_TOLERANCE: f64 = 1.0;

/// The hyper-Laplacian exponent's bounds (1 is TV; below about 0.3 the prior is so far from
/// convex that the reweighting stalls on the first estimate's edges).
pub const MIN_ALPHA: f64 = 0.3;
pub const MAX_ALPHA: f64 = 1.0;

fn default_alpha() -> f64 {
    DEFAULT_ALPHA
}

fn default_psf_tolerance() -> f64 {
    DEFAULT_PSF_TOLERANCE
}

fn default_tile() -> usize {
    DEFAULT_LR_PIXEL_TILE
}

/// How the motion and the PSF grid are computed (`psf` and `restore` flags, every process's
/// inputs). Absent choices take the defaults of `PsfOptions`.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, clap::Args, utoipa::ToSchema,
)]
#[serde(deny_unknown_fields)]
pub struct PsfChoices {
    /// PSF grid points per side, G x G PSFs (Eq. 9-11), fixed; default: chosen from the blur
    /// for `psf_tolerance`.
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 64)]
    pub grid: Option<usize>,
    /// The grid chosen from the blur: the largest share of a PSF's weight that the bilinear
    /// interpolation of Eq. (9)-(11) may misplace midway between grid points (half the L1
    /// distance to the exact PSF, 0.001 to 1); the grid is refined until it holds or the
    /// memory limit stops it. Exclusive with `grid`; default 0.45 unless `grid` or a quality
    /// is given.
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0.001, maximum = 1, default = default_psf_tolerance)]
    pub psf_tolerance: Option<f64>,
    /// Per-instant motion model (section 4); default affine.
    #[arg(long, value_enum)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(inline, default = MotionModel::default)]
    pub model: Option<MotionModel>,
    /// direct: fit each instant against exposure start; recursive: compose consecutive fits
    /// (the paper); default direct.
    #[arg(long, value_enum)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(inline, default = Composition::default)]
    pub composition: Option<Composition>,
    /// Background light on the PSDs: compensated from the sum (the calibration's
    /// feature_sum_v), from the image around each PSD (active_area_px; needs the image), auto
    /// (whichever the calibration allows) or none; default auto.
    #[arg(long, value_enum)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(inline, default = BackgroundMode::default)]
    pub background: Option<BackgroundMode>,
}

/// How a restoration runs (`restore` flags, the restoration processes' inputs). Absent choices
/// take the defaults of `RestoreOptions`.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, clap::Args, utoipa::ToSchema,
)]
#[serde(deny_unknown_fields)]
pub struct RestoreChoices {
    /// TV: cap on reweighting steps (1 to 100); RL: iterations (1 to 10000); default 6 for
    /// TV, 30 for RL.
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 10000)]
    pub iterations: Option<usize>,
    /// TV weight, 0 to 1e6 (default: from the estimated noise level).
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0, maximum = 1000000)]
    pub lambda: Option<f64>,
    /// Domain of the estimate: the frame enlarged by the PSF radius, or the frame itself;
    /// default enlarged.
    #[arg(long, value_enum)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(inline, default = Boundary::default)]
    pub boundary: Option<Boundary>,
    /// lr-pixel: 1 = every pixel its own PSF, exactly, over the whole frame; N > 1 = Fig. 11's
    /// neighbourhoods, N x N pixels sharing one and the PSF of their centre (N up to 1024);
    /// default 1.
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1, maximum = 1024, default = default_tile)]
    pub tile: Option<usize>,
    /// TV: precondition conjugate gradients with the circulant system of the mean PSF.
    #[arg(long)]
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub precondition: bool,
    /// tv and tv-pixel: the regulariser, tv (|grad u|, Eq. 7) or hyper-laplacian
    /// (|grad u|^alpha, sharper edges; its weight derived from lambda); default tv.
    #[arg(long, value_enum)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(inline, default = Prior::default)]
    pub prior: Option<Prior>,
    /// hyper-laplacian: the exponent alpha (0.3 to 1); default 0.7.
    #[arg(long)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0.3, maximum = 1, default = default_alpha)]
    pub alpha: Option<f64>,
    /// Sample depth of the restored image; default the input's (f32 needs a TIFF file).
    #[arg(long, value_enum)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(inline)]
    pub depth: Option<SampleDepth>,
}

/// Everything chosen for one run: the method (`--method`, or the process), a preset, and the
/// PSF and restoration choices.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Choices {
    /// `None`: the preset's, or TV.
    pub method: Option<Method>,
    pub quality: Option<Quality>,
    pub psf: PsfChoices,
    pub restore: RestoreChoices,
}

/// A choice that cannot be used: `field` is its name (flag without `--`, input name), `message`
/// says why, to follow the name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Invalid {
    pub field: &'static str,
    pub message: String,
}

/// The options a run uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resolved {
    pub psf: PsfOptions,
    pub restore: RestoreOptions,
    /// The restored image's depth; `None`: the input's.
    pub depth: Option<SampleDepth>,
    /// The preset that chose the method, the grid and the iterations.
    pub preset: Option<Preset>,
}

fn invalid(field: &'static str, message: impl Into<String>) -> Invalid {
    Invalid {
        field,
        message: message.into(),
    }
}

/// The pairs of choices that cannot both be given, each refused by [`Choices::resolve`] naming
/// one of them: a quality preset chooses the grid, the iterations and the tolerance, and a
/// tolerance chooses the grid. (The API definition states them, so a client is told before it
/// asks; a test checks each is refused.)
pub const EXCLUSIVE: [(&str, &str); 4] = [
    ("grid", "psf_tolerance"),
    ("quality", "grid"),
    ("quality", "iterations"),
    ("quality", "psf_tolerance"),
];

impl Choices {
    /// The PSF choices alone (`svdeblur psf`, the `psf` process).
    pub fn for_psf(psf: PsfChoices) -> Self {
        Choices {
            psf,
            ..Default::default()
        }
    }

    /// Applies the preset, checks every bound and fills in the defaults. A preset chooses the
    /// method, the grid and the iterations: choosing one of them too is refused, naming it
    /// (the preset's own method may be named).
    pub fn resolve(&self) -> Result<Resolved, Invalid> {
        let preset = self.quality.map(Quality::preset);
        let (psf, restore) = (self.psf, self.restore);
        if let Some(p) = &preset {
            let q = p.quality.as_str();
            if self.method.is_some_and(|m| m != p.method) {
                return Err(invalid(
                    "method",
                    format!("is chosen by quality {q}: give the method or the quality, not both"),
                ));
            }
            if psf.grid.is_some() {
                return Err(invalid(
                    "grid",
                    format!("is chosen by quality {q}: give the grid or the quality, not both"),
                ));
            }
            if restore.iterations.is_some() {
                return Err(invalid(
                    "iterations",
                    format!(
                        "are chosen by quality {q}: give the iterations or the quality, not both"
                    ),
                ));
            }
        }
        if let Some(t) = psf.psf_tolerance {
            if psf.grid.is_some() {
                return Err(invalid(
                    "psf_tolerance",
                    "chooses the grid: give the grid or the tolerance, not both",
                ));
            }
            if let Some(p) = &preset {
                return Err(invalid(
                    "psf_tolerance",
                    format!(
                        "is chosen by quality {}: give the tolerance or the quality, not both",
                        p.quality.as_str()
                    ),
                ));
            }
            if !(MIN_PSF_TOLERANCE..=MAX_PSF_TOLERANCE).contains(&t) {
                return Err(invalid(
                    "psf_tolerance",
                    format!("must be in {MIN_PSF_TOLERANCE}..={MAX_PSF_TOLERANCE}, not {t}"),
                ));
            }
        }
        // A fixed grid, or the grid chosen from the blur for the preset's tolerance, the one
        // given, or the default one.
        let tolerance = match psf.grid {
            Some(_) => None,
            None => Some(
                preset
                    .map(|p| p.tolerance)
                    .or(psf.psf_tolerance)
                    .unwrap_or(DEFAULT_PSF_TOLERANCE),
            ),
        };
        let grid = psf.grid.unwrap_or(DEFAULT_GRID);
        if !(1..=MAX_GRID).contains(&grid) {
            return Err(invalid(
                "grid",
                format!("must be in 1..={MAX_GRID}, not {grid}"),
            ));
        }
        let iterations = preset.map(|p| p.iterations).or(restore.iterations);
        if iterations == Some(0) {
            return Err(invalid("iterations", "must be at least 1"));
        }
        if let Some(t) = restore.tile {
            if !(1..=MAX_TILE).contains(&t) {
                return Err(invalid(
                    "tile",
                    format!("must be in 1..={MAX_TILE}, not {t}"),
                ));
            }
        }
        if let Some(l) = restore.lambda {
            if !(l.is_finite() && (0.0..=MAX_LAMBDA).contains(&l)) {
                return Err(invalid(
                    "lambda",
                    format!("must be finite and in 0..={MAX_LAMBDA:e}, not {l}"),
                ));
            }
        }
        let method = preset.map(|p| p.method).or(self.method).unwrap_or_default();
        if let Some(n) = iterations {
            let (most, what) = if method.is_tv() {
                (MAX_TV_ITERATIONS, "reweighting steps")
            } else {
                (MAX_RL_ITERATIONS, "iterations")
            };
            if n > most {
                return Err(invalid(
                    "iterations",
                    format!(
                        "must be at most {most} for {} ({what}), not {n}",
                        method.as_str()
                    ),
                ));
            }
        }
        if let Some(prior) = restore.prior {
            if !method.is_tv() && prior != Prior::Tv {
                return Err(invalid(
                    "prior",
                    format!(
                        "applies to the tv and tv-pixel methods, not {}",
                        method.as_str()
                    ),
                ));
            }
        }
        if let Some(a) = restore.alpha {
            if restore.prior != Some(Prior::HyperLaplacian) {
                return Err(invalid(
                    "alpha",
                    "is the hyper-laplacian prior's exponent: choose prior hyper-laplacian with it",
                ));
            }
            if !(MIN_ALPHA..=MAX_ALPHA).contains(&a) {
                return Err(invalid(
                    "alpha",
                    format!("must be in {MIN_ALPHA}..={MAX_ALPHA}, not {a}"),
                ));
            }
        }
        let psf_defaults = PsfOptions::default();
        let defaults = RestoreOptions::default();
        Ok(Resolved {
            psf: PsfOptions {
                grid,
                model: psf.model.unwrap_or(psf_defaults.model),
                composition: psf.composition.unwrap_or(psf_defaults.composition),
                background: psf.background.unwrap_or(psf_defaults.background),
                tolerance,
            },
            restore: RestoreOptions {
                method,
                iterations,
                lambda: restore.lambda,
                boundary: restore.boundary.unwrap_or(defaults.boundary),
                tile: restore.tile.unwrap_or(defaults.tile),
                precondition: restore.precondition,
                prior: restore.prior.unwrap_or(defaults.prior),
                alpha: restore.alpha.unwrap_or(defaults.alpha),
            },
            depth: restore.depth,
            preset,
        })
    }
}

/// The schema of a choice enum: a string of one of its serde names, listed from its clap
/// variants, so neither the names nor their list is written twice.
fn value_enum_schema<T: ValueEnum + Serialize>() -> RefOr<Schema> {
    let names: Vec<serde_json::Value> = T::value_variants()
        .iter()
        .map(|v| serde_json::to_value(v).expect("a unit variant serialises"))
        .collect();
    ObjectBuilder::new()
        .schema_type(Type::String)
        .enum_values(Some(names))
        .into()
}

/// The enums of the choices, described by [`value_enum_schema`] (they are defined in their own
/// modules, which need not know about the API description).
macro_rules! value_enum_schemas {
    ($($t:ty),* $(,)?) => {$(
        impl utoipa::PartialSchema for $t {
            fn schema() -> RefOr<Schema> {
                value_enum_schema::<$t>()
            }
        }
        impl utoipa::ToSchema for $t {}
    )*};
}

value_enum_schemas!(
    Prior,
    MotionModel,
    Composition,
    BackgroundMode,
    Boundary,
    SampleDepth
);

#[cfg(test)]
mod tests {
    use super::*;

    fn names<T: ValueEnum + Serialize>() -> (Vec<String>, Vec<String>) {
        let serde = T::value_variants()
            .iter()
            .map(|v| {
                serde_json::to_value(v)
                    .unwrap()
                    .as_str()
                    .unwrap()
                    .to_string()
            })
            .collect();
        let clap = T::value_variants()
            .iter()
            .map(|v| v.to_possible_value().unwrap().get_name().to_string())
            .collect();
        (serde, clap)
    }

    /// A flag value of the CLI is the same word as the service's input value.
    #[test]
    fn flag_values_and_input_values_are_the_same_words() {
        for (serde, clap) in [
            names::<MotionModel>(),
            names::<Composition>(),
            names::<BackgroundMode>(),
            names::<Boundary>(),
            names::<SampleDepth>(),
            names::<Method>(),
            names::<Prior>(),
            names::<Quality>(),
        ] {
            assert_eq!(serde, clap);
        }
    }

    /// The method's word in reports and messages is its flag value and input value.
    #[test]
    fn method_words_are_the_flag_and_input_values() {
        let (serde, clap) = names::<Method>();
        let words: Vec<&str> = Method::value_variants()
            .iter()
            .map(|m| m.as_str())
            .collect();
        assert_eq!(words, serde);
        assert_eq!(words, clap);
    }

    #[test]
    fn a_preset_chooses_method_grid_and_iterations_and_nothing_else() {
        let fast = Quality::Fast.preset();
        let chosen = Choices {
            quality: Some(Quality::Fast),
            restore: RestoreChoices {
                lambda: Some(0.01),
                precondition: true,
                ..Default::default()
            },
            ..Default::default()
        }
        .resolve()
        .unwrap();
        assert_eq!(chosen.psf.tolerance, Some(fast.tolerance));
        assert_eq!(chosen.restore.method, fast.method);
        assert_eq!(chosen.restore.iterations, Some(fast.iterations));
        assert_eq!(chosen.restore.lambda, Some(0.01));
        assert!(chosen.restore.precondition);
        assert_eq!(chosen.preset, Some(fast));
        // The balanced preset is the default configuration with its iterations spelt out.
        let balanced = Choices {
            quality: Some(Quality::Balanced),
            ..Default::default()
        }
        .resolve()
        .unwrap();
        let default = Choices::default().resolve().unwrap();
        assert_eq!(balanced.psf, default.psf);
        assert_eq!(default.psf.tolerance, Some(DEFAULT_PSF_TOLERANCE));
        assert_eq!(
            Some(balanced.restore.iterations.unwrap()),
            Some(crate::restore::tv::TvOptions::default().max_outer)
        );
        assert_eq!(
            RestoreOptions {
                iterations: None,
                ..balanced.restore
            },
            default.restore
        );
        // A fixed grid is fixed: no tolerance chooses it.
        let fixed = Choices {
            psf: PsfChoices {
                grid: Some(7),
                ..Default::default()
            },
            ..Default::default()
        }
        .resolve()
        .unwrap();
        assert_eq!((fixed.psf.grid, fixed.psf.tolerance), (7, None));
    }

    #[test]
    fn conflicts_and_bounds_name_the_choice() {
        let with = |f: fn(&mut Choices)| {
            let mut c = Choices::default();
            f(&mut c);
            c.resolve().unwrap_err().field
        };
        assert_eq!(
            with(|c| {
                c.quality = Some(Quality::Best);
                c.psf.grid = Some(5);
            }),
            "grid"
        );
        assert_eq!(
            with(|c| {
                c.quality = Some(Quality::Best);
                c.restore.iterations = Some(5);
            }),
            "iterations"
        );
        assert_eq!(
            with(|c| {
                c.quality = Some(Quality::Best);
                c.method = Some(Method::Lr);
            }),
            "method"
        );
        assert_eq!(with(|c| c.psf.grid = Some(0)), "grid");
        assert_eq!(with(|c| c.psf.grid = Some(MAX_GRID + 1)), "grid");
        assert_eq!(with(|c| c.restore.iterations = Some(0)), "iterations");
        assert_eq!(with(|c| c.restore.tile = Some(0)), "tile");
        assert_eq!(with(|c| c.restore.tile = Some(MAX_TILE + 1)), "tile");
        assert_eq!(
            with(|c| c.restore.lambda = Some(2.0 * MAX_LAMBDA)),
            "lambda"
        );
        assert_eq!(
            with(|c| c.restore.iterations = Some(MAX_TV_ITERATIONS + 1)),
            "iterations"
        );
        assert_eq!(
            with(|c| {
                c.method = Some(Method::Lr);
                c.restore.iterations = Some(1_000_000_000);
            }),
            "iterations"
        );
        // At the bounds: accepted.
        for f in [
            (|c: &mut Choices| c.restore.iterations = Some(MAX_TV_ITERATIONS)) as fn(&mut Choices),
            |c| {
                c.method = Some(Method::Lr);
                c.restore.iterations = Some(MAX_RL_ITERATIONS);
            },
            |c| c.restore.tile = Some(MAX_TILE),
            |c| c.restore.lambda = Some(MAX_LAMBDA),
        ] {
            let mut c = Choices::default();
            f(&mut c);
            assert!(c.resolve().is_ok(), "{c:?}");
        }
        assert_eq!(with(|c| c.restore.lambda = Some(-1.0)), "lambda");
        assert_eq!(with(|c| c.restore.lambda = Some(f64::NAN)), "lambda");
        assert_eq!(
            with(|c| {
                c.psf.grid = Some(9);
                c.psf.psf_tolerance = Some(0.1);
            }),
            "psf_tolerance"
        );
        assert_eq!(
            with(|c| {
                c.quality = Some(Quality::Fast);
                c.psf.psf_tolerance = Some(0.1);
            }),
            "psf_tolerance"
        );
        assert_eq!(with(|c| c.psf.psf_tolerance = Some(0.0)), "psf_tolerance");
        assert_eq!(
            with(|c| c.psf.psf_tolerance = Some(f64::NAN)),
            "psf_tolerance"
        );
        assert_eq!(
            with(|c| {
                c.method = Some(Method::Lr);
                c.restore.prior = Some(Prior::HyperLaplacian);
            }),
            "prior"
        );
        assert_eq!(with(|c| c.restore.alpha = Some(0.7)), "alpha");
        assert_eq!(
            with(|c| {
                c.restore.prior = Some(Prior::HyperLaplacian);
                c.restore.alpha = Some(1.5);
            }),
            "alpha"
        );
        // The preset's own method may be named.
        let tv = Choices {
            quality: Some(Quality::Fast),
            method: Some(Method::Tv),
            ..Default::default()
        };
        assert!(tv.resolve().is_ok());
    }

    /// The schemas state the bounds `resolve` enforces and the defaults it fills in.
    #[test]
    fn the_schemas_state_the_bounds_and_defaults() {
        use utoipa::PartialSchema;
        let psf = serde_json::to_value(PsfChoices::schema()).unwrap();
        let grid = &psf["properties"]["grid"];
        assert_eq!(grid["maximum"], MAX_GRID, "{grid}");
        assert!(grid.get("default").is_none(), "{grid}");
        assert_eq!(
            psf["properties"]["psf_tolerance"]["default"], DEFAULT_PSF_TOLERANCE,
            "{psf}"
        );
        let restore = serde_json::to_value(RestoreChoices::schema()).unwrap();
        assert_eq!(
            restore["properties"]["tile"]["default"],
            DEFAULT_LR_PIXEL_TILE
        );
        let text = psf.to_string();
        assert!(
            text.contains(r#""enum":["affine","rigid","similarity"]"#),
            "{text}"
        );
    }
}
