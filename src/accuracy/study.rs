//! The configurations of the accuracy benchmark and their runner: each reference scene is
//! simulated once (exact warp-and-integrate blur, read noise, PSD noise), then every
//! configuration computes its PSFs from the simulated PSD stream and restores, timed by stage,
//! with its peak memory, and is scored against the truth. Presets are resolved as for the CLI
//! and the service (`pipeline::choices`), each restoration's figures come from its report as
//! the outputs step writes it, and it is scored as its output file holds it.

use std::collections::HashMap;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::metrics::{interior_rmse, psnr, rmse, ssim, PeakMemory};
use crate::io::image::Image;
use crate::motion::{Composition, MotionModel};
use crate::pipeline::choices::Choices;
use crate::pipeline::outputs::{self, Report};
use crate::pipeline::{
    self, Measurements, Method, PsfOptions, PsfStage, RestoreOptions, DEFAULT_GRID,
    DEFAULT_LR_ITERATIONS,
};
use crate::presets::Quality;
use crate::progress::{CancelFlag, NoProgress};
use crate::psf::raster::{kernel_radius, rasterize};
use crate::restore::tv::TvOptions;
use crate::simulate::{LoadedScene, Simulation};
use crate::{restore, Result};

/// What a configuration belongs to in the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Group {
    /// The rows of the paper's Table 2.
    Table2,
    Grid,
    Iterations,
    Lambda,
    Composition,
    Model,
    /// How the Eq. (8) solves are accelerated.
    Solver,
    /// The PSF grid chosen for a tolerance on its interpolation error.
    Tolerance,
    /// The regulariser and the forward model of TV: TV or the hyper-Laplacian prior, over the
    /// grid or every pixel's own PSF.
    Prior,
    /// The quality presets of [`crate::presets`].
    Presets,
    /// The sensor extensions, each on a variant of the scene that needs it
    /// ([`SensorVariant`]): handled, and (full run) ignored.
    Sensors,
}

impl Group {
    /// The sweeps, in the report's order (`--quick` leaves out composition and model).
    pub const SWEEPS: [Group; 9] = [
        Group::Grid,
        Group::Tolerance,
        Group::Prior,
        Group::Iterations,
        Group::Lambda,
        Group::Solver,
        Group::Composition,
        Group::Model,
        Group::Sensors,
    ];

    pub fn title(self) -> &'static str {
        match self {
            Group::Table2 => "Table 2",
            Group::Grid => "Grid size G",
            Group::Iterations => "Iterations",
            Group::Lambda => "TV weight lambda",
            Group::Composition => "PSF composition",
            Group::Model => "Motion model",
            Group::Solver => "TV solver",
            Group::Tolerance => "PSF tolerance",
            Group::Prior => "Prior and per-pixel PSF",
            Group::Presets => "Quality presets",
            Group::Sensors => "Sensor extensions",
        }
    }
}

/// A variant of a reference scene that needs a sensor extension (README "Sensor extensions").
/// Its rows are scored against the variant's own truth and blurred image, and are not on the
/// Pareto front (another scene); their PSF time against the Table 2 TV row is the extension's
/// cost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SensorVariant {
    /// Background light of 25 % of each feature's on every PSD, and on the image.
    Background,
    /// The last PSD replaced by a 3 x 3 array of tiles a third of its side (the same area).
    Array,
    /// That PSD as one tile of the array alone, its spot clipped by the tile.
    OneTile,
    /// A radial lens distortion of 5 px at the frame's corners.
    Lens,
}

impl SensorVariant {
    /// The variant of `loaded`.
    pub fn scene(self, loaded: &LoadedScene) -> LoadedScene {
        use crate::simulate::scene::{Background, PsdArraySpec, SpotLeavesArea};
        let mut out = loaded.clone();
        let rig = &mut out.scene.rig;
        match self {
            SensorVariant::Background => {
                let first = rig.sensors()[0].clone();
                let (area, _) = first.area_and_scale();
                out.scene.effects.background = Some(Background {
                    level: 0.25 * first.feature_flux() / (area * area),
                });
            }
            SensorVariant::Array | SensorVariant::OneTile => {
                let Some(mut last) = rig.psds.pop() else {
                    return out;
                };
                let (area, _) = last.area_and_scale();
                let tile = area / 3.0;
                last.active_area_px = Some(tile);
                last.scale_px_per_v = None;
                if self == SensorVariant::OneTile {
                    let leaves = out
                        .scene
                        .effects
                        .spot_leaves_area
                        .get_or_insert_with(|| SpotLeavesArea { psds: Some(vec![]) });
                    if let Some(list) = leaves.psds.as_mut() {
                        list.push(last.id.clone());
                    }
                    rig.psds.push(last);
                } else {
                    rig.psd_arrays.push(PsdArraySpec {
                        id: last.id.clone(),
                        position_px: last.position_px,
                        tiles: [3, 3],
                        active_area_px: Some(tile),
                        scale_px_per_v: None,
                        mounting_angle_deg: last.mounting_angle_deg,
                        l_mm: last.l_mm,
                        range_v: last.range_v,
                        sum_valid_v: last.sum_valid_v,
                        sum_v: last.sum_v,
                        feature_peak: last.feature_peak,
                        feature_sigma_px: last.feature_sigma_px,
                    });
                }
            }
            SensorVariant::Lens => {
                let (w, h) = (rig.width as f64, rig.height as f64);
                let center = [(w - 1.0) / 2.0, (h - 1.0) / 2.0];
                let focal = w.max(h);
                // 5 px at the corners: r_d = r_u (1 + k1 (r_u / f)^2) with r_d - r_u = 5.
                let rd = center[0].hypot(center[1]);
                let ru = rd - LENS_CORNER_SHIFT_PX;
                rig.distortion = Some(crate::sensor::RadialDistortion {
                    k1: LENS_CORNER_SHIFT_PX / (ru * (ru / focal).powi(2)),
                    k2: 0.0,
                    k3: 0.0,
                    center_px: center,
                    focal_px: focal,
                });
            }
        }
        out
    }
}

/// The lens variant's distortion at the frame's corners.
pub const LENS_CORNER_SHIFT_PX: f64 = 5.0;

/// One way to restore a scene; `restore: None` is the blurred image itself.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub group: Group,
    pub label: String,
    pub psf: PsfOptions,
    pub restore: Option<RestoreOptions>,
    /// TV: the weight as a multiple of the automatic one ([`pipeline::automatic_lambda`]).
    pub lambda_factor: f64,
    /// Run on this variant of the scene instead of the scene itself.
    pub variant: Option<SensorVariant>,
    /// Compute the PSFs without the calibration's lens model (the lens ignored).
    pub ignore_lens: bool,
}

impl Config {
    fn new(group: Group, label: impl Into<String>, method: Method, grid: usize) -> Self {
        Config {
            group,
            label: label.into(),
            psf: PsfOptions {
                grid,
                ..PsfOptions::default()
            },
            restore: Some(RestoreOptions {
                method,
                ..RestoreOptions::default()
            }),
            lambda_factor: 1.0,
            variant: None,
            ignore_lens: false,
        }
    }

    fn on(mut self, variant: SensorVariant) -> Self {
        self.variant = Some(variant);
        self
    }

    fn prior(mut self, alpha: f64) -> Self {
        if let Some(r) = self.restore.as_mut() {
            r.prior = pipeline::Prior::HyperLaplacian;
            r.alpha = alpha;
        }
        self
    }

    fn tolerance(mut self, t: f64) -> Self {
        self.psf.tolerance = Some(t);
        self
    }

    fn iterations(mut self, n: usize) -> Self {
        if let Some(r) = self.restore.as_mut() {
            r.iterations = Some(n);
        }
        self
    }

    /// What is computed, without the group and label, and with default iterations spelt out:
    /// configurations listed in two groups run once.
    fn key(&self) -> String {
        let restore = self.restore.map(|mut r| {
            r.iterations = Some(r.iterations.unwrap_or(match r.method {
                Method::Tv | Method::TvPixel => TvOptions::default().max_outer,
                Method::Lr | Method::LrPixel => DEFAULT_LR_ITERATIONS,
            }));
            r
        });
        format!(
            "{:?} {restore:?} {} {:?} {}",
            self.psf, self.lambda_factor, self.variant, self.ignore_lens
        )
    }
}

/// The configurations of a run: the Table 2 rows, then the sweeps. `quick` keeps the Table 2
/// rows and the end points of each sweep.
pub fn configurations(quick: bool) -> Vec<Config> {
    use Method::{Lr, LrPixel, Tv, TvPixel};
    let g = DEFAULT_GRID;
    let mut list = vec![
        Config {
            group: Group::Table2,
            label: "blurred image".into(),
            psf: PsfOptions::default(),
            restore: None,
            lambda_factor: 1.0,
            variant: None,
            ignore_lens: false,
        },
        Config::new(Group::Table2, "every pixel + RL", LrPixel, g),
        Config::new(Group::Table2, "bilinear grid + RL", Lr, g),
        Config::new(Group::Table2, "bilinear grid + TV", Tv, g),
    ];
    let grids: &[usize] = if quick {
        &[1, 5, 15]
    } else {
        &[1, 3, 5, 9, 15, 25]
    };
    for &n in grids {
        list.push(Config::new(Group::Grid, format!("TV, G = {n}"), Tv, n));
    }
    for &n in if quick {
        &[1, 15][..]
    } else {
        &[1, 5, 15, 25][..]
    } {
        list.push(Config::new(Group::Grid, format!("RL, G = {n}"), Lr, n));
    }
    // The grid chosen from the blur, and the prior and the per-pixel PSF (`--quick`: the
    // cheaper rows only; the per-pixel operator costs several grid restorations).
    let tolerances: &[f64] = if quick {
        &[0.45, 0.3]
    } else {
        &[0.6, 0.45, 0.3, 0.2, 0.15]
    };
    for &t in tolerances {
        list.push(
            Config::new(Group::Tolerance, format!("TV, PSF tolerance {t}"), Tv, g).tolerance(t),
        );
    }
    let alphas: &[f64] = if quick {
        &[pipeline::DEFAULT_ALPHA]
    } else {
        &[0.5, 0.6, 0.7, 0.8]
    };
    for &a in alphas {
        list.push(
            Config::new(
                Group::Prior,
                format!("hyper-Laplacian alpha {a}, grid"),
                Tv,
                g,
            )
            .prior(a),
        );
    }
    if !quick {
        list.push(Config::new(
            Group::Prior,
            "TV, every pixel's own PSF",
            TvPixel,
            g,
        ));
        list.push(
            Config::new(
                Group::Prior,
                format!(
                    "hyper-Laplacian alpha {}, every pixel's own PSF",
                    pipeline::DEFAULT_ALPHA
                ),
                TvPixel,
                g,
            )
            .prior(pipeline::DEFAULT_ALPHA),
        );
        list.push(
            Config::new(
                Group::Prior,
                "TV, PSF tolerance 0.3 and hyper-Laplacian",
                Tv,
                g,
            )
            .tolerance(0.3)
            .prior(pipeline::DEFAULT_ALPHA),
        );
    }
    let tv_max = TvOptions::default().max_outer;
    let tv_steps: &[usize] = if quick { &[2] } else { &[1, 2, 4, 10, 15] };
    for &n in tv_steps.iter().chain([tv_max].iter()) {
        list.push(
            Config::new(
                Group::Iterations,
                format!("TV, {n} reweighting steps"),
                Tv,
                g,
            )
            .iterations(n),
        );
    }
    let lr_steps: &[usize] = if quick { &[10] } else { &[10, 60, 100] };
    for &n in lr_steps.iter().chain([DEFAULT_LR_ITERATIONS].iter()) {
        list.push(
            Config::new(Group::Iterations, format!("RL, {n} iterations"), Lr, g).iterations(n),
        );
    }
    let factors: &[f64] = if quick {
        &[1.0, 4.0]
    } else {
        &[0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 10.0]
    };
    for &f in factors {
        let mut c = Config::new(Group::Lambda, format!("TV, lambda x {f}"), Tv, g);
        c.lambda_factor = f;
        list.push(c);
    }
    for precondition in [false, true] {
        let label = if precondition {
            "TV, circulant mean-PSF preconditioner"
        } else {
            "TV, plain conjugate gradients"
        };
        let mut c = Config::new(Group::Solver, label, Tv, g);
        if let Some(r) = c.restore.as_mut() {
            r.precondition = precondition;
        }
        list.push(c);
    }
    if !quick {
        for composition in [Composition::Direct, Composition::Recursive] {
            let mut c = Config::new(Group::Composition, format!("TV, {composition:?}"), Tv, g);
            c.psf.composition = composition;
            list.push(c);
        }
        for model in [MotionModel::Affine, MotionModel::Rigid] {
            let mut c = Config::new(Group::Model, format!("TV, {model:?}"), Tv, g);
            c.psf.model = model;
            list.push(c);
        }
    }
    for quality in Quality::ALL {
        let resolved = Choices {
            quality: Some(quality),
            ..Default::default()
        }
        .resolve()
        .expect("a preset alone is valid");
        list.push(Config {
            group: Group::Presets,
            label: format!("preset {}", quality.as_str()),
            psf: resolved.psf,
            restore: Some(resolved.restore),
            lambda_factor: 1.0,
            variant: None,
            ignore_lens: false,
        });
    }
    // The sensor extensions handled (what they cost: PSF time against the Table 2 TV row)
    // and, in the full run, ignored (what they buy).
    use SensorVariant::{Array, Background, Lens, OneTile};
    let sensors = |label: &str, variant| Config::new(Group::Sensors, label, Tv, g).on(variant);
    list.push(sensors("TV, background 25 %, compensated", Background));
    if !quick {
        let mut c = sensors("TV, background 25 %, not compensated", Background);
        c.psf.background = crate::sensor::BackgroundMode::None;
        list.push(c);
    }
    list.push(sensors("TV, 3 x 3 PSD array (Eq. 21)", Array));
    if !quick {
        list.push(sensors("TV, one tile of the array alone", OneTile));
    }
    list.push(sensors(
        "TV, lens 5 px at the corners, through the model",
        Lens,
    ));
    if !quick {
        let mut c = sensors("TV, lens 5 px at the corners, ignored", Lens);
        c.ignore_lens = true;
        list.push(c);
    }
    list
}

/// One configuration's result on one scene.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    pub scene: String,
    pub group: Group,
    pub label: String,
    /// `none` (the blurred image), `tv`, `lr`, `lr-pixel` or `tv-pixel`.
    pub method: String,
    /// The PSF grid used (per side): the fixed grid, or the one chosen for a tolerance.
    pub grid: usize,
    /// The grid's interpolation error: the largest share of a PSF's weight misplaced midway
    /// between grid points (`psf::refine`).
    #[serde(default)]
    pub psf_error: Option<f64>,
    pub iterations: Option<usize>,
    pub lambda: Option<f64>,
    pub composition: Composition,
    pub model: MotionModel,
    pub psf_seconds: f64,
    pub restore_seconds: f64,
    pub total_seconds: f64,
    /// Peak resident memory of the process while this configuration ran.
    pub peak_memory_bytes: Option<u64>,
    pub psf_memory_bytes: usize,
    pub rmse_interior: f64,
    pub rmse_full: f64,
    /// Interior RMSE over the blurred image's.
    pub rmse_ratio: f64,
    pub psnr_db: f64,
    pub ssim: f64,
    /// On the scene's Pareto front of RMSE (interior) against total time.
    pub pareto: bool,
}

/// Computing a PSF for every pixel against the grid (the paper's 12 h against 2 min).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PsfCost {
    pub scene: String,
    /// Side of the kernels that hold every pixel's path.
    pub kernel: usize,
    pub pixels: usize,
    pub dwell_points: usize,
    /// Wall time to rasterise every pixel's PSF (measured on `sampled_pixels`, scaled).
    pub every_pixel_seconds: f64,
    pub sampled_pixels: usize,
    /// Dense storage of every pixel's PSF (4-byte samples).
    pub every_pixel_bytes: u64,
    pub grid: usize,
    pub grid_seconds: f64,
    pub grid_bytes: usize,
}

/// One scene's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SceneResult {
    pub scene: String,
    pub frame: [usize; 2],
    pub max_blur_extent_px: f64,
    pub simulate_seconds: f64,
    pub rows: Vec<Row>,
    pub psf_cost: PsfCost,
}

/// The planes of `image` as its output file holds them at the input's `depth` (see
/// [`outputs::as_written`]).
fn as_written(image: &Image, depth: crate::io::image::SampleDepth) -> Result<Vec<Vec<f32>>> {
    Ok(outputs::as_written(image, depth)?.channels)
}

/// Scores of `planes` against `truth`, averaged over channels.
fn scores(planes: &[Vec<f32>], truth: &Image) -> (f64, f64, f64) {
    let (w, h) = (truth.width, truth.height);
    let n = planes.len() as f64;
    let (mut interior, mut full, mut s) = (0.0, 0.0, 0.0);
    for (p, t) in planes.iter().zip(&truth.channels) {
        interior += interior_rmse(p, t, w, h) / n;
        full += rmse(p, t) / n;
        s += ssim(p, t, w, h) / n;
    }
    (interior, full, s)
}

/// Time to rasterise every pixel's PSF of `stage` on a `width` x `height` frame; with
/// `stride > 1` only every `stride`-th pixel of every `stride`-th row is rasterised and the time
/// is scaled to the whole frame. Returns (seconds, pixels rasterised, kernel side).
fn every_pixel_psf_seconds(
    stage: &PsfStage,
    width: usize,
    height: usize,
    stride: usize,
) -> (f64, usize, usize) {
    let k = 2 * kernel_radius(&stage.dwell, width as f64, height as f64) + 1;
    let rows: Vec<usize> = (0..height).step_by(stride).collect();
    let started = Instant::now();
    let (total, count) = rows
        .par_iter()
        .map_init(
            || vec![0.0f32; k * k],
            |kernel, &y| {
                let mut sum = 0.0f64;
                let mut n = 0;
                for x in (0..width).step_by(stride) {
                    rasterize(&stage.dwell, [x as f64, y as f64], k, kernel);
                    sum += kernel.iter().map(|&v| f64::from(v)).sum::<f64>();
                    n += 1;
                }
                (sum, n)
            },
        )
        .reduce(|| (0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    let seconds = started.elapsed().as_secs_f64();
    // Every PSF sums to 1: anything else means the work was not done.
    debug_assert!((total - count as f64).abs() < 1e-3 * count as f64);
    let scale = (width * height) as f64 / count.max(1) as f64;
    (seconds * scale, count, k)
}

/// Runs every configuration on one simulated scene; `on_row` sees each result as it comes.
pub fn run_scene(
    loaded: &LoadedScene,
    configs: &[Config],
    quick: bool,
    on_row: &mut dyn FnMut(&Row),
) -> Result<SceneResult> {
    let started = Instant::now();
    let sim: Simulation = crate::simulate::simulate(loaded)?;
    let simulate_seconds = started.elapsed().as_secs_f64();
    let scene = std::path::Path::new(&loaded.name)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| loaded.name.clone());
    let (w, h) = (sim.blurred.width, sim.blurred.height);
    let inputs = Measurements {
        stream: sim.stream.clone(),
        calibration: sim.calibration.clone(),
        capture: sim.capture.clone(),
        window_tolerance_s: None,
    };
    let cancel = CancelFlag::new();
    let base = Scored::of(sim, inputs)?;
    let mut variants: HashMap<SensorVariant, Scored> = HashMap::new();

    // One untimed iteration of the first restoration: the first run pays for page faults and
    // the FFT planner's caches, which would otherwise inflate whichever configuration is first.
    if let Some(first) = configs.iter().find(|c| c.restore.is_some()) {
        let stage = pipeline::compute_psf_with_image(
            &base.inputs,
            &base.sim.blurred,
            &first.psf,
            &NoProgress,
            &cancel,
        )?;
        let options = RestoreOptions {
            iterations: Some(1),
            ..first.restore.expect("found with restore options")
        };
        pipeline::restore(&base.sim.blurred, &stage, &options, &NoProgress, &cancel)?;
    }
    let mut rows: Vec<Row> = Vec::new();
    let mut done: HashMap<String, Row> = HashMap::new();
    for config in configs {
        if let Some(previous) = done.get(&config.key()) {
            let row = Row {
                group: config.group,
                label: config.label.clone(),
                ..previous.clone()
            };
            on_row(&row);
            rows.push(row);
            continue;
        }
        let scored = match config.variant {
            None => &base,
            Some(v) => {
                if let std::collections::hash_map::Entry::Vacant(slot) = variants.entry(v) {
                    let variant_sim = crate::simulate::simulate(&v.scene(loaded))?;
                    let variant_inputs = Measurements::new(
                        variant_sim.stream.clone(),
                        variant_sim.calibration.clone(),
                        variant_sim.capture.clone(),
                    );
                    slot.insert(Scored::of(variant_sim, variant_inputs)?);
                }
                &variants[&v]
            }
        };
        let mut stripped;
        let inputs = if config.ignore_lens {
            stripped = scored.inputs.clone();
            stripped.calibration.distortion = None;
            &stripped
        } else {
            &scored.inputs
        };
        let sim = &scored.sim;
        PeakMemory::reset();
        let (planes, psf_seconds, restore_seconds, psf_memory, iterations, lambda, psf) =
            match &config.restore {
                None => (scored.blurred_planes.clone(), 0.0, 0.0, 0, None, None, None),
                Some(options) => {
                    let stage = pipeline::compute_psf_with_image(
                        inputs,
                        &sim.blurred,
                        &config.psf,
                        &NoProgress,
                        &cancel,
                    )?;
                    let mut options = *options;
                    if options.method.is_tv() {
                        // The automatic weight of this model, as the pipeline sets it.
                        let model = pipeline::model_error_factor(pipeline::model_psf_error(
                            &options, &stage,
                        ));
                        options.lambda = Some(scored.auto_lambda * model * config.lambda_factor);
                    }
                    let restored =
                        pipeline::restore(&sim.blurred, &stage, &options, &NoProgress, &cancel)?;
                    let report = Report::new(&stage, &restored.report);
                    (
                        as_written(&restored.image, sim.blurred.depth)?,
                        stage.seconds,
                        report.restore_seconds(),
                        report.restore.psf_memory_bytes,
                        Some(report.restore.iterations),
                        report.restore.lambda,
                        Some((stage.grid.gx(), stage.choice.error.max)),
                    )
                }
            };
        let peak = PeakMemory::peak_bytes();
        let (interior, full, s) = scores(&planes, &sim.truth);
        let row = Row {
            scene: scene.clone(),
            group: config.group,
            label: config.label.clone(),
            method: config.restore.map_or("none".into(), |r| {
                serde_json::to_value(r.method)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default()
            }),
            grid: psf.map_or(config.psf.grid, |(g, _)| g),
            psf_error: psf.map(|(_, e)| e),
            iterations,
            lambda,
            composition: config.psf.composition,
            model: config.psf.model,
            psf_seconds,
            restore_seconds,
            total_seconds: psf_seconds + restore_seconds,
            peak_memory_bytes: peak,
            psf_memory_bytes: psf_memory,
            rmse_interior: interior,
            rmse_full: full,
            rmse_ratio: interior / scored.blurred_interior,
            psnr_db: psnr(interior),
            ssim: s,
            pareto: false,
        };
        on_row(&row);
        done.insert(config.key(), row.clone());
        rows.push(row);
    }
    mark_pareto(&mut rows);

    let grid_options = PsfOptions::default();
    let stage = pipeline::compute_psf(&base.inputs, w, h, &grid_options, &NoProgress, &cancel)?;
    let (every_pixel_seconds, sampled_pixels, kernel) =
        every_pixel_psf_seconds(&stage, w, h, if quick { 8 } else { 1 });
    let psf_cost = PsfCost {
        scene: scene.clone(),
        kernel,
        pixels: w * h,
        dwell_points: stage.dwell.len(),
        every_pixel_seconds,
        sampled_pixels,
        every_pixel_bytes: (w * h * kernel * kernel * 4) as u64,
        grid: grid_options.grid,
        grid_seconds: stage.seconds,
        grid_bytes: stage.grid.memory_bytes(),
    };
    Ok(SceneResult {
        scene,
        frame: [w, h],
        max_blur_extent_px: base.sim.manifest.blur_extent.max_px,
        simulate_seconds,
        rows,
        psf_cost,
    })
}

/// A simulated scene with what its rows are scored against.
struct Scored {
    sim: Simulation,
    inputs: Measurements,
    blurred_planes: Vec<Vec<f32>>,
    blurred_interior: f64,
    /// The noise-derived TV weight of the blurred frame; each model scales it by its PSF
    /// error ([`pipeline::model_error_factor`]).
    auto_lambda: f64,
}

impl Scored {
    /// The blurred image is scored as its file holds it, like every restoration.
    fn of(sim: Simulation, inputs: Measurements) -> Result<Self> {
        let (w, h) = (sim.blurred.width, sim.blurred.height);
        let blurred_planes = as_written(&sim.blurred, sim.blurred.depth)?;
        let (blurred_interior, ..) = scores(&blurred_planes, &sim.truth);
        let z = &sim.blurred.channels[0];
        let auto_lambda =
            pipeline::lambda_from_noise(restore::noise_sigma(z, w, h), restore::full_scale(z));
        Ok(Scored {
            sim,
            inputs,
            blurred_planes,
            blurred_interior,
            auto_lambda,
        })
    }
}

/// RMSE differences below this share are within what the noise of one simulated scene and
/// one run decides: a configuration must be this much more accurate to dominate another.
pub const PARETO_RMSE_TOLERANCE: f64 = 0.01;

/// Marks, per scene, the restorations on the Pareto front of interior RMSE against total time:
/// those that no faster restoration beats by more than [`PARETO_RMSE_TOLERANCE`] in RMSE (the
/// blurred image is the reference, not a choice). The tolerance keeps a configuration whose twin
/// ran a little faster with an RMSE equal to three digits from falling off by chance.
pub fn mark_pareto(rows: &mut [Row]) {
    let on_scene = |r: &Row| r.method != "none" && r.group != Group::Sensors;
    let restored: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| on_scene(r))
        .map(|r| (r.total_seconds, r.rmse_interior))
        .collect();
    for r in rows.iter_mut() {
        r.pareto = on_scene(r)
            && !restored.iter().any(|&(seconds, rmse)| {
                seconds < r.total_seconds && rmse < r.rmse_interior * (1.0 - PARETO_RMSE_TOLERANCE)
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(label: &str, seconds: f64, rmse: f64) -> Row {
        Row {
            scene: "s".into(),
            group: Group::Grid,
            label: label.into(),
            method: "tv".into(),
            grid: 15,
            psf_error: None,
            iterations: None,
            lambda: None,
            composition: Composition::Direct,
            model: MotionModel::Affine,
            psf_seconds: 0.0,
            restore_seconds: seconds,
            total_seconds: seconds,
            peak_memory_bytes: None,
            psf_memory_bytes: 0,
            rmse_interior: rmse,
            rmse_full: rmse,
            rmse_ratio: 1.0,
            psnr_db: 0.0,
            ssim: 0.0,
            pareto: false,
        }
    }

    #[test]
    fn pareto_front_keeps_only_undominated_points() {
        let mut rows = vec![
            row("fast", 1.0, 0.08),
            row("dominated", 2.0, 0.09),
            row("better", 3.0, 0.05),
            row("slow and worse", 4.0, 0.06),
            row("best", 10.0, 0.04),
        ];
        let mut blurred = row("blurred", 0.0, 0.1);
        blurred.method = "none".into();
        rows.push(blurred);
        // The same run listed in another group, and a twin whose faster run is only a
        // rounding error better.
        rows.push(Row {
            group: Group::Table2,
            ..row("better again", 3.0, 0.05)
        });
        rows.push(row("twin of better", 2.9, 0.04999));
        mark_pareto(&mut rows);
        let front: Vec<&str> = rows
            .iter()
            .filter(|r| r.pareto)
            .map(|r| r.label.as_str())
            .collect();
        assert_eq!(
            front,
            ["fast", "better", "best", "better again", "twin of better"]
        );
    }

    #[test]
    fn default_iterations_name_the_same_run() {
        let tv = Config::new(Group::Table2, "a", Method::Tv, 15);
        let six = Config::new(Group::Iterations, "b", Method::Tv, 15)
            .iterations(TvOptions::default().max_outer);
        assert_eq!(tv.key(), six.key());
        assert_ne!(tv.key(), six.iterations(2).key());
        let rl = Config::new(Group::Table2, "c", Method::Lr, 15);
        assert_eq!(rl.key(), rl.clone().iterations(DEFAULT_LR_ITERATIONS).key());
    }

    #[test]
    fn configurations_cover_table_2_and_every_sweep() {
        for quick in [true, false] {
            let list = configurations(quick);
            let labels: Vec<&str> = list
                .iter()
                .filter(|c| c.group == Group::Table2)
                .map(|c| c.label.as_str())
                .collect();
            assert_eq!(
                labels,
                [
                    "blurred image",
                    "every pixel + RL",
                    "bilinear grid + RL",
                    "bilinear grid + TV"
                ]
            );
            let sweeps = Group::SWEEPS
                .into_iter()
                .filter(|g| !quick || !matches!(g, Group::Composition | Group::Model));
            for group in sweeps {
                // `--quick` runs one prior row, on the grid.
                let least = if quick && group == Group::Prior { 1 } else { 2 };
                assert!(list.iter().filter(|c| c.group == group).count() >= least);
            }
            let per_pixel = list
                .iter()
                .filter(|c| c.restore.is_some_and(|r| r.method == Method::TvPixel))
                .count();
            assert_eq!(per_pixel, if quick { 0 } else { 2 });
            assert_eq!(
                list.iter().filter(|c| c.group == Group::Presets).count(),
                Quality::ALL.len()
            );
        }
        let grids: Vec<usize> = configurations(false)
            .iter()
            .filter(|c| c.group == Group::Grid && c.restore.unwrap().method == Method::Tv)
            .map(|c| c.psf.grid)
            .collect();
        assert_eq!(grids, [1, 3, 5, 9, 15, 25]);
    }
}
