//! One job end to end: inputs -> motion -> PSF grid (-> operator -> solver -> outputs), with
//! progress and cancellation. The CLI, the service and the benchmarks all call this module, so
//! a result does not depend on how it was asked for: [`choices`] turns what a caller chose
//! (flags, execute inputs, a preset) into the options, [`compute_psf`] and [`restore`] compute,
//! and [`outputs`] writes the files, the report and the provenance.

pub mod budget;
pub mod choices;
pub mod outputs;
pub mod tiles;

use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::io::formats::Capture;
use crate::io::image::Image;
use crate::motion::{
    Composition, DwellPoint, MotionModel, MotionReport, SensorOptions, Trajectory,
};
use crate::operator::pixel_psf::PIXEL_PSF_DWELL_TOLERANCE_PX;
use crate::operator::{Boundary, Domain, Gradient, LinearOperator, PixelPsf, SvConv};
use crate::progress::{CancelFlag, Progress, SubProgress};
use crate::psf::grid::GridSummary;
use crate::psf::refine::{self, GridChoice};
use crate::psf::PsfGrid;
use crate::restore::tv::{self, MeanPsfCirculant, StepPreconditioner, TvOptions};
use crate::restore::{self, lucy, Solution, TvStop};
use crate::sensor::background::{BackgroundMode, FrameView};
use crate::sensor::{Calibration, PsdStream};
use crate::{Error, Result};

/// Grid size of a run that fixes neither the grid nor a tolerance in the low-level options
/// ([`PsfOptions::default`]): the paper's 15 x 15. The choices of the CLI and the service
/// choose the grid from the blur instead ([`DEFAULT_PSF_TOLERANCE`]).
pub const DEFAULT_GRID: usize = 15;

/// The PSF tolerance of a run that chooses neither a grid, a tolerance nor a preset (the
/// balanced preset's): the grid is refined until the bilinear interpolation misplaces at most
/// this share of a PSF's weight midway between grid points. On the reference scenes it gives
/// 14 x 14 for the natural scene's pan and 27 x 27 for the fast roll (docs/accuracy-vs-time.md).
pub const DEFAULT_PSF_TOLERANCE: f64 = 0.45;

/// Dwell tolerance of the PSF grid: the largest spread of one dwell point, in pixels, anywhere
/// on the frame, of the path the grid's PSFs are rasterised from.
pub const GRID_DWELL_TOLERANCE_PX: f64 = 0.25;

/// How the PSFs are computed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PsfOptions {
    pub grid: usize,
    pub model: MotionModel,
    pub composition: Composition,
    /// Background compensation of the PSD readings (`sensor::background`).
    #[serde(default)]
    pub background: BackgroundMode,
    /// The grid chosen from the blur: the largest interpolation error allowed midway between
    /// grid points (`psf::refine`); `None`: the fixed `grid`.
    #[serde(default)]
    pub tolerance: Option<f64>,
}

impl Default for PsfOptions {
    fn default() -> Self {
        PsfOptions {
            grid: DEFAULT_GRID,
            model: MotionModel::Affine,
            composition: Composition::Direct,
            background: BackgroundMode::Auto,
            tolerance: None,
        }
    }
}

impl PsfOptions {
    /// The least grid the run will hold, for a memory check before the blur is known: the
    /// fixed grid, or 1 when a tolerance chooses it (refined up to what the limit allows).
    pub fn least_grid(&self) -> usize {
        match self.tolerance {
            Some(_) => 1,
            None => self.grid,
        }
    }
}

/// The measured inputs of one capture.
#[derive(Debug, Clone)]
pub struct Measurements {
    pub stream: PsdStream,
    pub calibration: Calibration,
    pub capture: Capture,
    /// The window tolerance in seconds for a capture that gives none (the CLI's
    /// `--window-tolerance-s`, the server's setting); `None`: the default rule.
    pub window_tolerance_s: Option<f64>,
}

impl Measurements {
    /// Measurements with the default window tolerance.
    pub fn new(stream: PsdStream, calibration: Calibration, capture: Capture) -> Self {
        Measurements {
            stream,
            calibration,
            capture,
            window_tolerance_s: None,
        }
    }
}

/// The motion and PSF grid of one capture.
#[derive(Debug, Clone)]
pub struct PsfStage {
    pub trajectory: Trajectory,
    pub dwell: Vec<DwellPoint>,
    pub grid: PsfGrid,
    /// How the grid was chosen and its measured interpolation error.
    pub choice: GridChoice,
    pub seconds: f64,
}

impl PsfStage {
    /// The stage of a grid built elsewhere (a fixed grid of `trajectory`'s `dwell` points),
    /// its interpolation error measured.
    pub fn new(
        trajectory: Trajectory,
        dwell: Vec<DwellPoint>,
        grid: PsfGrid,
        seconds: f64,
    ) -> Self {
        let choice = refine::measured(&grid, &dwell, trajectory.distortion.as_ref());
        PsfStage {
            trajectory,
            dwell,
            grid,
            choice,
            seconds,
        }
    }

    /// The grid's numbers with how it was chosen.
    pub fn summary(&self) -> GridSummary {
        GridSummary {
            choice: Some(self.choice.clone()),
            ..self.grid.summary()
        }
    }

    /// What `psf_grid.json` records beside the geometry: model, composition, sample validity
    /// and fallback counts, the derived calibration and the grid's memory.
    pub fn metadata(
        &self,
        calibration: &Calibration,
    ) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        let report: &MotionReport = &self.trajectory.report;
        m.insert(
            "motion".into(),
            serde_json::to_value(report).expect("report serialises"),
        );
        m.insert(
            "calibration".into(),
            serde_json::to_value(calibration).expect("calibration serialises"),
        );
        m.insert(
            "summary".into(),
            serde_json::to_value(self.summary()).expect("summary serialises"),
        );
        m.insert("dwell_points".into(), self.dwell.len().into());
        m
    }
}

/// Motion and PSF grid for a `width` x `height` frame (section 4 and 6). The frame must match the
/// calibration's image size. Without the image, background can be compensated from the sum only
/// (see [`compute_psf_with_image`]).
pub fn compute_psf(
    inputs: &Measurements,
    width: usize,
    height: usize,
    options: &PsfOptions,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<PsfStage> {
    psf_stage(inputs, width, height, None, options, progress, cancel)
}

/// [`compute_psf`] for the blurred `image` of the capture, which also serves background
/// measured in the image around the PSDs (`background` `image`, or `auto` without a
/// feature-only sum in the calibration).
pub fn compute_psf_with_image(
    inputs: &Measurements,
    image: &crate::io::image::Image,
    options: &PsfOptions,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<PsfStage> {
    let wants_image = match options.background {
        BackgroundMode::Image => true,
        BackgroundMode::Auto => inputs
            .calibration
            .psds
            .iter()
            .any(|p| p.feature_sum_v.is_none() && p.active_area_px.is_some()),
        BackgroundMode::Sum | BackgroundMode::None => false,
    };
    let luma = wants_image.then(|| image.luminance());
    psf_stage(
        inputs,
        image.width,
        image.height,
        luma.as_deref(),
        options,
        progress,
        cancel,
    )
}

fn psf_stage(
    inputs: &Measurements,
    width: usize,
    height: usize,
    luma: Option<&[f32]>,
    options: &PsfOptions,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<PsfStage> {
    let started = Instant::now();
    let cal_size = inputs.calibration.image;
    if (cal_size.width as usize, cal_size.height as usize) != (width, height) {
        return Err(Error::input(
            "image",
            "size",
            format!(
                "the image is {width} x {height} but the calibration is for {} x {}",
                cal_size.width, cal_size.height
            ),
        ));
    }
    if options.grid == 0 {
        return Err(Error::input(
            "options",
            "grid",
            "the grid needs at least one point per side",
        ));
    }
    progress.update(0.0, "motion");
    let window =
        inputs
            .capture
            .exposure_window(&inputs.stream, inputs.window_tolerance_s, "capture")?;
    let mut trajectory = Trajectory::from_sensors(
        &inputs.stream,
        &inputs.calibration,
        Some(window.window),
        options.model,
        options.composition,
        SensorOptions {
            background: options.background,
            frame: luma.map(|luma| FrameView {
                luma,
                width,
                height,
            }),
        },
    )?;
    // What the inputs said that was clamped or not used comes first: every report that carries
    // the motion report's warnings (report.json, psf_grid.json, the job provenance) names it.
    let mut warnings = window.warnings;
    warnings.extend(inputs.capture.warnings());
    warnings.extend(inputs.calibration.warnings());
    warnings.append(&mut trajectory.report.warnings);
    trajectory.report.warnings = warnings;
    cancel.check()?;
    progress.update(0.5, "psf");
    let dwell = trajectory.dwell_points(width as f64, height as f64, GRID_DWELL_TOLERANCE_PX);
    // The kernel size is known now: the grid's memory is checked before it is allocated.
    let k = 2 * crate::psf::raster::kernel_radius_through(
        &dwell,
        trajectory.distortion.as_ref(),
        width as f64,
        height as f64,
    ) + 1;
    let lens = trajectory.distortion.as_ref();
    let (grid, choice) = match options.tolerance {
        None => {
            budget::check_grid(options.grid, k)?;
            refine::fixed(&dwell, lens, width, height, options.grid)
        }
        Some(tolerance) => {
            // Refined up to the largest grid the memory limit allows.
            let cap = (1..=choices::MAX_GRID)
                .rev()
                .find(|&g| budget::check_grid(g, k).is_ok())
                .ok_or_else(|| budget::check_grid(1, k).unwrap_err())?;
            let (grid, choice) = refine::for_tolerance(&dwell, lens, width, height, tolerance, cap);
            if !choice.met {
                trajectory.report.warnings.push(format!(
                    "the PSF tolerance {tolerance} is not met: the largest grid allowed ({cap} x {cap}, by the grid limit and the memory limit) misplaces {:.4} of a PSF's weight between its points",
                    choice.error.max
                ));
            }
            (grid, choice)
        }
    };
    progress.update(1.0, "psf");
    Ok(PsfStage {
        trajectory,
        dwell,
        grid,
        choice,
        seconds: started.elapsed().as_secs_f64(),
    })
}

// ---------------------------------------------------------------------------------------------
// Restoration stage (section 7): the blur operator (over the PSF grid, or every pixel's own PSF),
// then TV or Richardson-Lucy on it.

/// Restoration algorithm (section 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Total variation, Eq. (7)-(8).
    #[default]
    Tv,
    /// Richardson-Lucy over the bilinear grid, Eq. (20) with (15), (19).
    Lr,
    /// Richardson-Lucy pixel by pixel (Fig. 11).
    LrPixel,
    /// Total variation over every pixel's own PSF, Eq. (5), by the same solver as `tv`.
    TvPixel,
}

impl Method {
    /// Whether the method is the regularised solver of Eq. (7)-(8) (its weight, prior and
    /// preconditioner apply).
    pub fn is_tv(self) -> bool {
        matches!(self, Method::Tv | Method::TvPixel)
    }

    /// The word a person types and a report prints (the flag value and the serde name).
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Tv => "tv",
            Method::Lr => "lr",
            Method::LrPixel => "lr-pixel",
            Method::TvPixel => "tv-pixel",
        }
    }
}

/// The regulariser of the TV methods: `lambda sum phi(|grad u|)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Prior {
    /// `phi(t) = t`, Eq. (7).
    #[default]
    Tv,
    /// `phi(t) = t^alpha`, alpha below 1: the heavy-tailed gradients of natural images, edges
    /// kept sharper than TV keeps them ([`tv::PriorShape::HyperLaplacian`]).
    HyperLaplacian,
}

/// Default exponent of the hyper-Laplacian prior.
pub const DEFAULT_ALPHA: f64 = 0.7;

/// Default Richardson-Lucy iterations (both variants).
pub const DEFAULT_LR_ITERATIONS: usize = 30;
/// Default pixel-wise RL block. 1: every pixel its own PSF, Eq. (20) over the exact per-pixel
/// operator of Eq. (5) ([`PixelPsf`](crate::operator::PixelPsf)) on the whole frame. N > 1:
/// Fig. 11's scheme with N x N blocks sharing one neighbourhood deconvolution and the PSF of
/// their centre ([`lucy_pixelwise`](crate::restore::lucy::lucy_pixelwise)).
pub const DEFAULT_LR_PIXEL_TILE: usize = 1;

/// How to restore.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RestoreOptions {
    pub method: Method,
    /// TV: cap on reweighting steps; RL: iterations. Default per method.
    pub iterations: Option<usize>,
    /// TV weight; default from the estimated noise level and the PSF grid's interpolation
    /// error ([`automatic_lambda`]).
    pub lambda: Option<f64>,
    pub boundary: Boundary,
    /// Block size of pixel-wise RL ([`DEFAULT_LR_PIXEL_TILE`]: 1 is the exact per-pixel
    /// operator, N > 1 Fig. 11's neighbourhoods of N x N blocks).
    pub tile: usize,
    /// TV: precondition each Eq. (8) solve with the circulant system of the grid's mean PSF
    /// ([`MeanPsfCirculant`]). Opt-in: it costs accuracy on the natural reference scene and gains
    /// a little on the starfield (docs/accuracy-vs-time.md, group "TV solver").
    pub precondition: bool,
    /// TV methods: the regulariser.
    #[serde(default)]
    pub prior: Prior,
    /// Hyper-Laplacian prior: the exponent alpha ([`DEFAULT_ALPHA`]).
    #[serde(default = "default_alpha")]
    pub alpha: f64,
}

fn default_alpha() -> f64 {
    DEFAULT_ALPHA
}

impl Default for RestoreOptions {
    fn default() -> Self {
        RestoreOptions {
            method: Method::Tv,
            iterations: None,
            lambda: None,
            boundary: Boundary::Enlarged,
            tile: DEFAULT_LR_PIXEL_TILE,
            precondition: false,
            prior: Prior::Tv,
            alpha: DEFAULT_ALPHA,
        }
    }
}

/// The TV weight for a noise level `sigma` of an image of full scale `scale` (1 for images in
/// [0, 1], see [`restore::full_scale`](crate::restore::full_scale)), with a floor that still
/// regularises noise-free data against PSF error. Both terms scale with the data, as the TV
/// objective's minimiser does only if the weight does.
pub fn lambda_from_noise(sigma: f64, scale: f64) -> f64 {
    (0.1 * sigma).max(2e-4 * scale)
}

/// How much the TV weight grows with the PSF grid's interpolation error beyond the default
/// tolerance: `1 + MODEL_ERROR_GAIN x` at `x = 1` (every PSF's weight misplaced).
pub const MODEL_ERROR_GAIN: f64 = 1.5;

/// The factor on the noise-derived TV weight for a model whose PSFs misplace the share
/// `psf_error` of their weight (the grid's largest interpolation error, `psf::refine`; `None`:
/// every pixel's own PSF, exact). What the grid misplaces is error in the data the model cannot
/// explain; TV fits it with artefacts as it fits noise, so a coarser grid needs a larger
/// weight. Within the default tolerance the factor is 1 (the reference scenes' grids there
/// restore best at the noise's weight); beyond it the factor grows with the square of the
/// excess `x = (e - t) / (1 - t)`: `1 + MODEL_ERROR_GAIN x^2`. Measured on the reference scenes'
/// grid sweeps (docs/accuracy-vs-time.md): a 3 x 3 grid of the starfield (e = 0.82) restores
/// best at about twice the noise's weight, a 5 x 5 (e = 0.73) at 1 to 1.3 times.
pub fn model_error_factor(psf_error: Option<f64>) -> f64 {
    let t = DEFAULT_PSF_TOLERANCE;
    match psf_error {
        Some(e) if e > t => {
            let x = ((e - t) / (1.0 - t)).min(1.0);
            1.0 + MODEL_ERROR_GAIN * x * x
        }
        _ => 1.0,
    }
}

/// The PSF interpolation error a method's model carries: the grid's largest, for the methods
/// on the grid; `None` for every pixel's own PSF.
pub fn model_psf_error(options: &RestoreOptions, stage: &PsfStage) -> Option<f64> {
    (dispatch(options).0 == ModelKind::Grid).then_some(stage.choice.error.max)
}

/// The automatic TV weight of a channel of noise level `sigma` and full scale `scale` restored
/// through a model of PSF interpolation error `psf_error` ([`model_psf_error`]).
pub fn automatic_lambda(sigma: f64, scale: f64, psf_error: Option<f64>) -> f64 {
    lambda_from_noise(sigma, scale) * model_error_factor(psf_error)
}

/// The timing of choosing or measuring the PSF grid: part of the `psf` stage's, so left out
/// of sums over the stages.
pub const PSF_GRID_CHOICE_STAGE: &str = "psf_grid_choice";

/// The timing of the solver's operator applications (`H` and `H*`, timed as the solver makes
/// them, summed over channels and tiles): part of the solver's stage, like the grid choice is
/// of the PSF stage's.
pub const SOLVER_OPERATOR_STAGE: &str = "solver_operator";

/// Wall time of one stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageTiming {
    pub stage: String,
    pub seconds: f64,
}

impl StageTiming {
    /// Whether the stage's time is its own (not part of another stage's).
    pub fn is_own(&self) -> bool {
        self.stage != PSF_GRID_CHOICE_STAGE && self.stage != SOLVER_OPERATOR_STAGE
    }
}

/// What a restoration did, for `report.json` and the service.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RestoreReport {
    pub method: Method,
    pub boundary: Boundary,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// TV weight used (None for RL).
    pub lambda: Option<f64>,
    /// TV methods: the regulariser, and for the hyper-Laplacian prior its exponent and the
    /// weight it ran with (derived from `lambda`, last channel).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prior: Option<Prior>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prior_weight: Option<f64>,
    /// TV: whether CG ran with the circulant mean-PSF preconditioner.
    pub preconditioned: bool,
    /// Estimated noise standard deviation per channel.
    pub noise_sigma: Vec<f64>,
    /// Outer iterations of the last channel (TV reweighting steps, RL iterations).
    pub iterations: usize,
    /// TV: why each channel's reweighting stopped.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub tv_stop: Vec<TvStop>,
    /// TV: each channel's smoothing `eps` of `|grad u|` in its last step (image units).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub tv_smoothing: Vec<f64>,
    /// CG iterations summed over channels (TV).
    pub cg_iterations: usize,
    /// Applications of H with H*, summed over channels (their time: the `timings` stage
    /// [`SOLVER_OPERATOR_STAGE`], [`RestoreReport::operator_seconds`]).
    pub operator_pairs: usize,
    /// Relative change of the estimate in the last iteration (largest over channels).
    pub final_change: f64,
    /// `||z - H u|| / ||z||` over all channels.
    pub final_residual: f64,
    /// TV: relative residual `||b - A x|| / ||b||` of the last CG solve (largest over
    /// channels); above the CG tolerance when CG stopped at its iteration cap.
    pub cg_residual: Option<f64>,
    pub psf_memory_bytes: usize,
    /// Precomputed spectra and buffers of the solver's operator (the PSF grid's, or every
    /// pixel's own PSF for pixel-wise RL with blocks of 1).
    pub operator_memory_bytes: usize,
    /// Restored samples outside [0, 1] (clipped when written at an integer depth).
    pub out_of_range_samples: usize,
    /// Samples the writer clipped (filled by whoever writes the image).
    pub clipped_samples: usize,
    pub timings: Vec<StageTiming>,
    pub warnings: Vec<String>,
    /// The tiles the frame was restored in ([`tiles`]), absent when restored whole: the tile
    /// grid, the overlap and the cross-fade. A tiled run's `iterations` is the most any tile
    /// took, its CG iterations and operator pairs are summed over the tiles, `final_change` and
    /// `cg_residual` are the largest of any tile, `prior_weight` the last tile's, `tv_stop` a
    /// channel's `roughening` if any tile's was (else its last tile's), `tv_smoothing` the
    /// largest of its tiles', and
    /// `operator_memory_bytes` the largest of the tiles' and the whole frame's operator (which
    /// scores `final_residual` on the whole frame).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tiles: Option<tiles::TileLayout>,
}

impl RestoreReport {
    /// The wall time of the solver's operator applications (the [`SOLVER_OPERATOR_STAGE`]
    /// timing; 0 if absent).
    pub fn operator_seconds(&self) -> f64 {
        self.timings
            .iter()
            .filter(|t| t.stage == SOLVER_OPERATOR_STAGE)
            .map(|t| t.seconds)
            .sum()
    }
}

/// A restored frame (same size, channels and depth as the input) and its report.
#[derive(Debug, Clone)]
pub struct Restoration {
    pub image: Image,
    pub report: RestoreReport,
}

/// Restores `image` (gray or RGB; the channels share the PSFs) with the PSF stage of the same
/// capture: validate, check the memory estimate, build the operator, then per channel estimate
/// the noise and set the solver's parameters, solve and score the residual, and assemble the
/// report. A frame the memory budget tiles ([`budget::estimate_within`]) is restored in
/// overlapping tiles one after another ([`tiles`]), with the whole frame's noise estimate and
/// PSF grid.
pub fn restore(
    image: &Image,
    stage: &PsfStage,
    options: &RestoreOptions,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Restoration> {
    let (kind, solver) = dispatch(options);
    validate(image, stage, options, solver)?;
    let grid = &stage.grid;
    let limit = budget::max_memory_bytes();
    let estimate = budget::estimate_within(
        image.width,
        image.height,
        image.channels.len(),
        grid.gx().max(grid.gy()),
        grid.k,
        Some(options),
        limit,
    );
    budget::check(estimate, grid.gx().max(grid.gy()), grid.k, limit)
        .map_err(|e| Error::input("options", e.field, e.message))?;
    match estimate.tiles {
        Some(layout) => tiles::run(image, stage, options, solver, layout, progress, cancel),
        None => restore_whole(image, stage, options, kind, solver, progress, cancel),
    }
}

/// [`restore`] of the frame as one piece, after the checks.
fn restore_whole(
    image: &Image,
    stage: &PsfStage,
    options: &RestoreOptions,
    kind: ModelKind,
    solver: Solver,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Restoration> {
    let mut timings = psf_timings(stage);
    progress.update(0.0, "operator");
    let started = Instant::now();
    let model = Model::build(kind, stage, options.boundary);
    let mut preconditioner = (solver == Solver::Tv && options.precondition)
        .then(|| MeanPsfCirculant::new(&stage.grid, model.domain()));
    timings.push(StageTiming {
        stage: "operator".into(),
        seconds: started.elapsed().as_secs_f64(),
    });
    cancel.check()?;

    let nch = image.channels.len();
    let mut solving = std::time::Duration::ZERO;
    let mut channels = Vec::with_capacity(nch);
    let mut work = SolveWork::default();
    for (c, z) in image.channels.iter().enumerate() {
        let sub = SubProgress {
            parent: progress,
            start: c as f64 / nch as f64,
            span: 1.0 / nch as f64,
        };
        let started = Instant::now();
        let noise_sigma = restore::noise_sigma(z, image.width, image.height);
        let psf_error = model_psf_error(options, stage);
        let parameters = Parameters::of(solver, z, noise_sigma, psf_error, options);
        let pre = preconditioner
            .as_mut()
            .map(|p| p as &mut dyn StepPreconditioner);
        let solution = solve(&mut work, &model, &parameters, stage, z, pre, &sub, cancel)?;
        restore::check_finite(&solution.u, "restoration")?;
        solving += started.elapsed();
        let residual = score_residual(&mut work, &model, &solution.u, z);
        channels.push(ChannelResult {
            noise_sigma,
            lambda: parameters.lambda(),
            solution,
            residual,
        });
    }
    // Its frames are free before the restored frame is assembled.
    drop(work);
    timings.push(StageTiming {
        stage: options.method.as_str().to_string(),
        seconds: solving.as_secs_f64(),
    });
    progress.update(1.0, "done");
    Ok(assemble(
        image, stage, options, solver, &model, channels, timings,
    ))
}

/// The timings of the PSF stage a restoration's report starts with.
fn psf_timings(stage: &PsfStage) -> Vec<StageTiming> {
    vec![
        StageTiming {
            stage: "psf".into(),
            seconds: stage.seconds,
        },
        // Part of the PSF stage: choosing or measuring the grid.
        StageTiming {
            stage: PSF_GRID_CHOICE_STAGE.into(),
            seconds: stage.choice.seconds,
        },
    ]
}

/// Which forward model a solver runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ModelKind {
    /// Eq. (15) over the PSF grid ([`SvConv`]).
    Grid,
    /// Eq. (5) with every pixel's own PSF from the dwell points ([`PixelPsf`]).
    Pixel,
}

/// The solvers of section 7.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Solver {
    /// Reweighted TV, Eq. (7)-(8) ([`tv::restore_tv`]).
    Tv,
    /// Richardson-Lucy over the operator, Eq. (20) ([`lucy::lucy`]).
    Lucy,
    /// Fig. 11's neighbourhoods ([`lucy::lucy_pixelwise`]); the grid scores its residual.
    LucyPixelwise,
}

/// The forward model and the solver of each method, one line per method.
fn dispatch(options: &RestoreOptions) -> (ModelKind, Solver) {
    match options.method {
        Method::Tv => (ModelKind::Grid, Solver::Tv),
        Method::Lr => (ModelKind::Grid, Solver::Lucy),
        Method::LrPixel if options.tile <= 1 => (ModelKind::Pixel, Solver::Lucy),
        Method::LrPixel => (ModelKind::Grid, Solver::LucyPixelwise),
        Method::TvPixel => (ModelKind::Pixel, Solver::Tv),
    }
}

/// Refuses what no solver can use, before any work: an image that does not match the PSFs, a
/// channel of the wrong length, a non-finite sample, a TV weight that is not finite and >= 0,
/// lr-pixel on a calibration with radial distortion.
fn validate(
    image: &Image,
    stage: &PsfStage,
    options: &RestoreOptions,
    solver: Solver,
) -> Result<()> {
    let grid = &stage.grid;
    let (w, h) = (image.width, image.height);
    if (grid.width, grid.height) != (w, h) {
        return Err(Error::input(
            "image",
            "size",
            format!(
                "the image is {w} x {h} but the PSFs are for {} x {}",
                grid.width, grid.height
            ),
        ));
    }
    if image.channels.is_empty() || image.channels.iter().any(|c| c.len() != w * h) {
        return Err(Error::input(
            "image",
            "channels",
            "every channel needs width x height samples",
        ));
    }
    for (c, plane) in image.channels.iter().enumerate() {
        if let Some(i) = plane.iter().position(|v| !v.is_finite()) {
            return Err(Error::input(
                "image",
                format!("channel {c}, pixel ({}, {})", i % w, i / w),
                "non-finite sample",
            ));
        }
    }
    if solver == Solver::Tv && options.lambda.is_some_and(|l| !(l.is_finite() && l >= 0.0)) {
        return Err(Error::input("options", "lambda", "must be finite and >= 0"));
    }
    if matches!(options.method, Method::LrPixel | Method::TvPixel)
        && stage.trajectory.distortion.is_some()
    {
        return Err(Error::input(
            "options",
            "method",
            format!("{} builds every pixel's PSF from the affine maps without the calibration's radial distortion; use tv or lr, whose PSF grid is mapped through it", options.method.as_str()),
        ));
    }
    Ok(())
}

/// The forward model `H` the solver runs on and its residual is scored against.
enum Model {
    Grid(SvConv),
    /// With the bytes of the dwell points it holds (its PSFs).
    Pixel {
        op: PixelPsf,
        dwell_bytes: usize,
    },
}

impl Model {
    fn build(kind: ModelKind, stage: &PsfStage, boundary: Boundary) -> Self {
        let grid = &stage.grid;
        match kind {
            ModelKind::Grid => Model::Grid(SvConv::new(grid, boundary)),
            ModelKind::Pixel => {
                // The path merged to the per-pixel operator's coarser tolerance.
                let (w, h) = (grid.width, grid.height);
                let dwell =
                    stage
                        .trajectory
                        .dwell_points(w as f64, h as f64, PIXEL_PSF_DWELL_TOLERANCE_PX);
                Model::Pixel {
                    op: PixelPsf::new(&dwell, w, h, boundary),
                    dwell_bytes: std::mem::size_of_val(dwell.as_slice()),
                }
            }
        }
    }

    fn operator(&self) -> &dyn LinearOperator {
        match self {
            Model::Grid(op) => op,
            Model::Pixel { op, .. } => op,
        }
    }

    fn domain(&self) -> &Domain {
        match self {
            Model::Grid(op) => op.domain(),
            Model::Pixel { op, .. } => op.domain(),
        }
    }

    /// What the solver's PSFs occupy: the grid's kernels, or the per-pixel operator's dwell
    /// points.
    fn psf_memory_bytes(&self, grid: &PsfGrid) -> usize {
        match self {
            Model::Grid(_) => grid.memory_bytes(),
            Model::Pixel { dwell_bytes, .. } => *dwell_bytes,
        }
    }

    fn memory_bytes(&self) -> usize {
        match self {
            Model::Grid(op) => op.memory_bytes(),
            Model::Pixel { op, .. } => op.memory_bytes(),
        }
    }
}

/// A channel's solver and what it runs with.
enum Parameters {
    Tv(TvOptions),
    Lucy { iterations: usize },
    LucyPixelwise { iterations: usize, tile: usize },
}

impl Parameters {
    /// The parameters of `solver` for channel `z` of noise level `noise_sigma`: the defaults,
    /// what the options set, and for TV the weight from the noise level unless given and the
    /// smoothing of `|grad u|` in the channel's units.
    fn of(
        solver: Solver,
        z: &[f32],
        noise_sigma: f64,
        psf_error: Option<f64>,
        options: &RestoreOptions,
    ) -> Self {
        let iterations = options.iterations.unwrap_or(DEFAULT_LR_ITERATIONS);
        match solver {
            Solver::Tv => {
                let scale = restore::full_scale(z);
                let defaults = TvOptions::default();
                Parameters::Tv(TvOptions {
                    lambda: options
                        .lambda
                        .unwrap_or_else(|| automatic_lambda(noise_sigma, scale, psf_error)),
                    // The smoothing of |grad u| is in image units: a multiple of full scale.
                    epsilon: defaults.epsilon * scale,
                    epsilon_min: defaults.epsilon_min * scale,
                    max_outer: options.iterations.unwrap_or(defaults.max_outer),
                    prior: match options.prior {
                        Prior::Tv => tv::PriorShape::Tv,
                        Prior::HyperLaplacian => tv::PriorShape::HyperLaplacian {
                            alpha: options.alpha,
                        },
                    },
                    ..defaults
                })
            }
            Solver::Lucy => Parameters::Lucy { iterations },
            Solver::LucyPixelwise => Parameters::LucyPixelwise {
                iterations,
                tile: options.tile,
            },
        }
    }

    /// The TV weight (None for RL).
    fn lambda(&self) -> Option<f64> {
        match self {
            Parameters::Tv(o) => Some(o.lambda),
            _ => None,
        }
    }
}

/// Solves for channel `z`; the estimate is on the model's domain.
fn solve(
    work: &mut SolveWork,
    model: &Model,
    parameters: &Parameters,
    stage: &PsfStage,
    z: &[f32],
    preconditioner: Option<&mut dyn StepPreconditioner>,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Solution> {
    let (h, domain) = (model.operator(), model.domain());
    match *parameters {
        Parameters::Tv(ref tv_options) => tv::restore_tv_in(
            &mut work.tv,
            h,
            &Gradient::on(domain),
            z,
            domain.extend(z),
            tv_options,
            preconditioner,
            progress,
            cancel,
        ),
        Parameters::Lucy { iterations } => {
            lucy::lucy(h, z, domain.extend(z), iterations, progress, cancel)
        }
        Parameters::LucyPixelwise { iterations, tile } => {
            let (w, h) = (domain.width, domain.height);
            let mut sol =
                lucy::lucy_pixelwise(&stage.dwell, z, w, h, tile, iterations, progress, cancel)?;
            // From the frame onto the model's domain, for the residual.
            sol.u = domain.extend(&sol.u);
            Ok(sol)
        }
    }
}

/// The vectors the channels' (and tiles') solves and residuals are worked out in, kept from
/// one to the next so that each after the first works in memory already mapped.
#[derive(Default)]
struct SolveWork {
    tv: tv::TvWork,
}

/// `(||z - H u||^2, ||z||^2)` of channel `z` and its estimate `u`, against the model the solver
/// used (`H u` formed in `work`).
fn score_residual(work: &mut SolveWork, model: &Model, u: &[f32], z: &[f32]) -> (f64, f64) {
    let h = model.operator();
    let hu = work.tv.range_scratch(h.range_len());
    h.apply(u, hu);
    use crate::operator::reduce;
    let res2 = reduce::sum_blocks(hu.len(), |r| {
        reduce::sum4(r, |i| ((hu[i] - z[i]) as f64).powi(2))
    });
    (res2, crate::operator::dot(z, z))
}

/// One channel's restoration.
struct ChannelResult {
    noise_sigma: f64,
    lambda: Option<f64>,
    solution: Solution,
    /// `(||z - H u||^2, ||z||^2)`.
    residual: (f64, f64),
}

/// The restored frame and its report from the channels' results.
fn assemble(
    image: &Image,
    stage: &PsfStage,
    options: &RestoreOptions,
    solver: Solver,
    model: &Model,
    mut channels: Vec<ChannelResult>,
    mut timings: Vec<StageTiming>,
) -> Restoration {
    let (w, h, nch) = (image.width, image.height, channels.len());
    timings.push(StageTiming {
        stage: SOLVER_OPERATOR_STAGE.into(),
        seconds: channels.iter().map(|c| c.solution.operator_seconds).sum(),
    });
    let mut warnings = stage.trajectory.report.warnings.clone();
    // What reading the image left out (an alpha channel, unreadable metadata).
    warnings.extend(image.metadata.warnings.iter().cloned());
    // Each estimate cropped to the frame in its own memory.
    let planes: Vec<Vec<f32>> = channels
        .iter_mut()
        .map(|c| model.domain().crop_owned(std::mem::take(&mut c.solution.u)))
        .collect();
    let out_of_range = planes
        .par_iter()
        .map(|p| p.par_iter().filter(|v| !(0.0..=1.0).contains(*v)).count())
        .sum::<usize>();
    if out_of_range * 1000 > nch * w * h {
        let total = nch * w * h;
        warnings.push(format!(
            "{out_of_range} of the frame's {total} restored samples ({:.2} %) fall outside [0, 1], from ringing at edges and noise the deconvolution amplifies; an integer-depth image clips them (a float TIFF keeps them)",
            100.0 * out_of_range as f64 / total as f64
        ));
    }
    for (c, channel) in channels.iter().enumerate() {
        if channel.solution.stop == Some(TvStop::Roughening) {
            warnings.push(format!(
                "channel {c}: TV's reweighting stopped after step {}: the next step roughened the estimate (the upper decile of its gradient rose, as amplified noise makes it), so the earlier estimate is returned; the TV weight {:.3e} is likely too small for the noise",
                channel.solution.iterations,
                channel.lambda.unwrap_or(f64::NAN)
            ));
        }
    }
    let (res2, z2) = channels
        .iter()
        .fold((0.0, 0.0), |(r, z), c| (r + c.residual.0, z + c.residual.1));
    let last = channels.last().expect("validated: at least one channel");
    let report = RestoreReport {
        method: options.method,
        boundary: options.boundary,
        width: w,
        height: h,
        channels: nch,
        lambda: last.lambda,
        prior: (solver == Solver::Tv).then_some(options.prior),
        alpha: (solver == Solver::Tv && options.prior == Prior::HyperLaplacian)
            .then_some(options.alpha),
        prior_weight: last.solution.prior_weight,
        preconditioned: solver == Solver::Tv && options.precondition,
        noise_sigma: channels.iter().map(|c| c.noise_sigma).collect(),
        iterations: last.solution.iterations,
        tv_stop: channels.iter().filter_map(|c| c.solution.stop).collect(),
        tv_smoothing: channels
            .iter()
            .filter_map(|c| c.solution.smoothing)
            .collect(),
        cg_iterations: channels.iter().map(|c| c.solution.inner_iterations).sum(),
        operator_pairs: channels.iter().map(|c| c.solution.operator_pairs).sum(),
        final_change: channels
            .iter()
            .map(|c| c.solution.rel_change)
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max),
        final_residual: (res2 / z2.max(f64::MIN_POSITIVE)).sqrt(),
        cg_residual: channels
            .iter()
            .filter_map(|c| c.solution.cg_residual)
            .reduce(f64::max),
        psf_memory_bytes: model.psf_memory_bytes(&stage.grid),
        operator_memory_bytes: model.memory_bytes(),
        out_of_range_samples: out_of_range,
        clipped_samples: 0,
        timings,
        warnings,
        tiles: None,
    };
    Restoration {
        // The input's metadata goes with the restored frame (registered to the exposure start).
        image: Image {
            width: w,
            height: h,
            channels: planes,
            depth: image.depth,
            metadata: crate::io::image::Metadata {
                warnings: Vec::new(),
                ..image.metadata.clone()
            },
        },
        report,
    }
}
