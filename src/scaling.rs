//! `svdeblur bench scale`: what the cost of a restoration grows with, from 1 to 100 MP (the
//! frames of airborne cameras), measured on synthetic captures this module builds itself.
//!
//! Each configuration (frame size, gray or RGB, kernel size) runs in a child process of the same
//! binary ([`run_child`], behind a hidden subcommand), so its peak resident memory is its own and
//! not the largest of the run so far. The child builds the capture: the noise-free PSD stream of
//! a gentle vibrating roll (`simulate::motion` profiles about the frame centre, plus a small
//! vibration of translation) on the three-PSD test rig of `simulate::fixtures`, with the roll's
//! amplitude chosen so the PSF kernels come out at the asked size; then it times, through the
//! pipeline steps the CLI and the service call, the PSF stage (`pipeline::compute_psf`), builds
//! a sharp textured starfield, blurs it with the operator of those PSFs and adds read noise, and
//! times one operator pair (H then H* on one plane, as the TV solver's domain holds it) and the
//! default TV restoration (`pipeline::restore`; a frame the budget tiles is restored in tiles
//! there, as for the CLI and the service, and its row's note says so). A run whose memory
//! estimate (`pipeline::budget`, the tiled path's where the frame is tiled) is over the limit
//! is recorded as refused, with the estimate, and not run; a TV restoration predicted (from the same kernel's largest measured frame, linear in
//! samples) to take longer than the TV budget is recorded as not run, with the prediction.
//!
//! The PyLops peer (`benches/peers/pylops_sv.py`, `NonStationaryConvolve2D`) runs on the PSF
//! grid of the 4 MP gray configuration, exported by its child, in the same run; its forward plus
//! adjoint against our operator pair is the ratio the report states. The results go to
//! `scaling.md`, `scaling.csv` and `scaling.png` ([`write`]).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::accuracy::metrics::PeakMemory;
use crate::accuracy::report::Machine;
use crate::charts::{self, Canvas, Entry, Figure, Layout, Mark, Rect, BLUE, GRAY, GREEN, INK};
use crate::geometry::Affine;
use crate::io::formats::Capture;
use crate::io::image::{write_image, Image, SampleDepth};
use crate::operator::{Boundary, LinearOperator, SvConv};
use crate::pipeline::{self, budget, Measurements, PsfOptions, RestoreOptions};
use crate::presets::TimeModel;
use crate::progress::{CancelFlag, NoProgress};
use crate::simulate::motion::{Motion, MotionSpec, Term};
use crate::{Error, Result};

pub const PAGE: &str = "scaling.md";
pub const CSV: &str = "scaling.csv";
pub const PLOT: &str = "scaling.png";

/// The frame sizes of the full run, in megapixels.
pub const FULL_SIZES_MP: [f64; 5] = [1.0, 4.0, 16.0, 20.0, 100.0];
/// The frame sizes of `--quick`.
pub const QUICK_SIZES_MP: [f64; 2] = [1.0, 4.0];
/// The kernel sizes run at frames up to [`KERNEL_SWEEP_MAX_MP`]: gentle, moderate, heavy.
pub const KERNELS: [usize; 3] = [15, 39, 101];
/// The kernel run at every frame size (the time and memory against pixels).
pub const MAIN_KERNEL: usize = 39;
/// The kernel of `--quick`.
pub const QUICK_KERNEL: usize = 15;
/// Frames up to this size run every kernel of [`KERNELS`].
pub const KERNEL_SWEEP_MAX_MP: f64 = 4.0;
/// The frame the PyLops peer runs on.
pub const PEER_MP: f64 = 4.0;
/// Frames up to this size repeat each stage [`SMALL_REPEATS`] times by default, larger ones once.
pub const SMALL_MAX_MP: f64 = 4.0;
pub const SMALL_REPEATS: usize = 3;
/// The default TV budget: a restoration predicted to take longer is not run.
pub const DEFAULT_TV_BUDGET_S: f64 = 420.0;
/// Largest frame `--sizes` takes, in megapixels (a side of about 32,000 px).
pub const MAX_SIZE_MP: f64 = 1000.0;

/// Exposure of the synthetic capture, seconds, and its PSD sample rate.
const EXPOSURE_S: f64 = 1.0;
const SAMPLE_RATE_HZ: f64 = 15_000.0;
/// Camera read noise of the synthetic capture (full scale 1).
const READ_NOISE: f64 = 0.005;
const SEED: u64 = 2012;

/// What to run.
#[derive(Debug, Clone)]
pub struct Settings {
    pub out: PathBuf,
    pub quick: bool,
    /// Frame sizes in megapixels; `None`: the full or quick list.
    pub sizes: Option<Vec<f64>>,
    /// Leave out frames larger than this (megapixels).
    pub max_mp: Option<f64>,
    /// Kernel sizes for every frame; `None`: [`KERNELS`] up to [`KERNEL_SWEEP_MAX_MP`] and
    /// [`MAIN_KERNEL`] above (`--quick`: [`QUICK_KERNEL`]).
    pub kernels: Option<Vec<usize>>,
    /// Runs of each stage; `None`: [`SMALL_REPEATS`] up to [`SMALL_MAX_MP`], 1 above.
    pub repeats: Option<usize>,
    pub tv_budget_s: f64,
    /// Run the PyLops peer (never in `--quick`).
    pub peer: bool,
}

/// Parses a list of frame sizes in megapixels (`1,4,16`): each finite, above 0 and at most
/// [`MAX_SIZE_MP`]; duplicates are dropped and the list sorted.
pub fn parse_sizes(text: &str) -> std::result::Result<Vec<f64>, String> {
    let mut sizes = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let v: f64 = part
            .parse()
            .map_err(|_| format!("'{part}' is not a number of megapixels"))?;
        if !(v.is_finite() && v > 0.0 && v <= MAX_SIZE_MP) {
            return Err(format!(
                "'{part}': a frame size must be above 0 and at most {MAX_SIZE_MP} MP"
            ));
        }
        sizes.push(v);
    }
    if sizes.is_empty() {
        return Err("give at least one frame size in megapixels".into());
    }
    sizes.sort_by(f64::total_cmp);
    sizes.dedup();
    Ok(sizes)
}

/// Parses a list of kernel sizes (`15,39`): odd, from 5 to 401.
pub fn parse_kernels(text: &str) -> std::result::Result<Vec<usize>, String> {
    let mut kernels = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let k: usize = part
            .parse()
            .map_err(|_| format!("'{part}' is not a kernel size"))?;
        if k.is_multiple_of(2) || !(5..=401).contains(&k) {
            return Err(format!("'{part}': a kernel size is odd, from 5 to 401"));
        }
        kernels.push(k);
    }
    if kernels.is_empty() {
        return Err("give at least one kernel size".into());
    }
    kernels.sort_unstable();
    kernels.dedup();
    Ok(kernels)
}

/// The square frame of `mp` megapixels (at least 16 px a side).
pub fn frame_for(mp: f64) -> (usize, usize) {
    let side = ((mp * 1e6).sqrt().round() as usize).max(16);
    (side, side)
}

/// One configuration, as the parent hands it to a child process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spec {
    /// The nominal size, megapixels.
    pub megapixels: f64,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// The kernel size the motion is scaled for.
    pub kernel: usize,
    pub repeats: usize,
    pub run_tv: bool,
    /// Export the PSF grid here (`psf_grid.npy`, `psf_grid.json`) for the peer.
    pub export_grid: Option<PathBuf>,
    /// Write the capture's files here instead of timing the operator pair and TV: its
    /// calibration, PSD stream, capture metadata and 16-bit blurred frame ([`capture_files`]),
    /// as a station uploads them (`bench service`).
    #[serde(default)]
    pub export_capture: Option<PathBuf>,
}

/// What a child measured (its JSON on stdout).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Measured {
    /// The kernel size the PSF stage came out with, and the grid's points per side.
    pub k: usize,
    pub grid: usize,
    pub dwell_points: usize,
    pub psf_seconds: Vec<f64>,
    pub pair_seconds: Vec<f64>,
    pub tv_seconds: Vec<f64>,
    /// Writing the outputs of the restoration as a service job does (`pipeline::outputs`:
    /// PSF grid files, the PSF overlay on the blurred frame, the restored image, the report).
    #[serde(default)]
    pub outputs_seconds: Vec<f64>,
    pub tv_operator_pairs: Option<usize>,
    /// The wall time of the TV restoration's operator applications, timed inside the solver
    /// (`RestoreReport::operator_seconds`), per repeat.
    #[serde(default)]
    pub tv_operator_seconds: Vec<f64>,
    pub psf_peak_bytes: Option<u64>,
    pub pair_peak_bytes: Option<u64>,
    pub tv_peak_bytes: Option<u64>,
    /// The memory estimate of the restoration (`pipeline::budget`), with the measured kernel.
    pub estimate_bytes: u64,
    /// The budget's refusal: the restoration was not run.
    pub refused: Option<String>,
    /// The tiles the restoration ran in (`pipeline::tiles`), if it was tiled.
    #[serde(default)]
    pub tiles: Option<String>,
}

/// How a configuration ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Status {
    /// Every stage asked for ran.
    Measured,
    /// Over the memory limit: the restoration's estimate is recorded, nothing was run after
    /// the check.
    Refused,
    /// The child process failed (the note says how).
    Failed,
}

/// One row of the results (one line of `scaling.csv`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub megapixels: f64,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub kernel_target: usize,
    /// The kernel size the PSF stage chose from the motion (none when refused before).
    pub kernel: Option<usize>,
    pub grid: Option<usize>,
    pub status: Status,
    pub repeats: usize,
    pub psf_seconds: Option<f64>,
    pub pair_seconds: Option<f64>,
    pub tv_seconds: Option<f64>,
    #[serde(default)]
    pub outputs_seconds: Option<f64>,
    pub tv_operator_pairs: Option<usize>,
    #[serde(default)]
    pub tv_operator_seconds: Option<f64>,
    pub psf_peak_bytes: Option<u64>,
    pub pair_peak_bytes: Option<u64>,
    pub tv_peak_bytes: Option<u64>,
    /// The largest of the stages' peaks.
    pub peak_bytes: Option<u64>,
    pub estimate_bytes: u64,
    pub note: String,
}

/// The CSV's columns, in order.
pub const CSV_COLUMNS: [&str; 21] = [
    "megapixels",
    "width",
    "height",
    "channels",
    "kernel_target",
    "kernel",
    "grid",
    "status",
    "repeats",
    "psf_seconds",
    "pair_seconds",
    "tv_seconds",
    "outputs_seconds",
    "tv_operator_pairs",
    "tv_operator_seconds",
    "psf_peak_bytes",
    "pair_peak_bytes",
    "tv_peak_bytes",
    "peak_bytes",
    "estimate_bytes",
    "note",
];

/// The median of `v` (`None` when empty).
pub fn median(v: &[f64]) -> Option<f64> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f64::total_cmp);
    let n = s.len();
    Some(if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    })
}

impl Row {
    fn base(spec: &Spec, status: Status, estimate_bytes: u64, note: String) -> Self {
        Row {
            megapixels: spec.megapixels,
            width: spec.width,
            height: spec.height,
            channels: spec.channels,
            kernel_target: spec.kernel,
            kernel: None,
            grid: None,
            status,
            repeats: spec.repeats,
            psf_seconds: None,
            pair_seconds: None,
            tv_seconds: None,
            outputs_seconds: None,
            tv_operator_pairs: None,
            tv_operator_seconds: None,
            psf_peak_bytes: None,
            pair_peak_bytes: None,
            tv_peak_bytes: None,
            peak_bytes: None,
            estimate_bytes,
            note,
        }
    }

    /// A configuration refused before its child ran: the estimate and the budget's message.
    pub fn refused(spec: &Spec, estimate_bytes: u64, message: &str) -> Self {
        Row::base(
            spec,
            Status::Refused,
            estimate_bytes,
            format!("refused by the memory budget: {message}"),
        )
    }

    /// A configuration whose child failed.
    pub fn failed(spec: &Spec, estimate_bytes: u64, message: String) -> Self {
        Row::base(spec, Status::Failed, estimate_bytes, message)
    }

    /// The row of what a child measured; `note` says why TV did not run if it did not.
    pub fn of(spec: &Spec, m: &Measured, note: String) -> Self {
        let refused = m.refused.is_some();
        let note = match (&m.refused, &m.tiles) {
            (Some(message), _) => format!("refused by the memory budget: {message}"),
            (None, Some(tiles)) if note.is_empty() => tiles.clone(),
            (None, Some(tiles)) => format!("{tiles}; {note}"),
            (None, None) => note,
        };
        Row {
            kernel: Some(m.k),
            grid: Some(m.grid),
            psf_seconds: median(&m.psf_seconds),
            pair_seconds: median(&m.pair_seconds),
            tv_seconds: median(&m.tv_seconds),
            outputs_seconds: median(&m.outputs_seconds),
            tv_operator_pairs: m.tv_operator_pairs,
            tv_operator_seconds: median(&m.tv_operator_seconds),
            psf_peak_bytes: m.psf_peak_bytes,
            pair_peak_bytes: m.pair_peak_bytes,
            tv_peak_bytes: m.tv_peak_bytes,
            peak_bytes: [m.psf_peak_bytes, m.pair_peak_bytes, m.tv_peak_bytes]
                .into_iter()
                .flatten()
                .max(),
            ..Row::base(
                spec,
                if refused {
                    Status::Refused
                } else {
                    Status::Measured
                },
                m.estimate_bytes,
                note,
            )
        }
    }

    fn samples(&self) -> f64 {
        (self.width * self.height * self.channels) as f64
    }
}

/// The PyLops peer's result, or why it did not run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum PeerResult {
    Ran(Peer),
    Skipped(String),
}

/// The PyLops peer on the PSF grid of one configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Peer {
    pub width: usize,
    pub height: usize,
    pub k: usize,
    pub grid: usize,
    pub forward_seconds: f64,
    pub adjoint_seconds: f64,
    pub repeats: usize,
    pub dottest: bool,
    /// Our operator pair on the same grid (median, the TV solver's enlarged domain).
    pub ours_pair_seconds: f64,
    pub versions: String,
    pub load: String,
}

impl Peer {
    /// PyLops' forward plus adjoint over our pair.
    pub fn ratio(&self) -> f64 {
        (self.forward_seconds + self.adjoint_seconds) / self.ours_pair_seconds
    }
}

/// A whole run's results.
#[derive(Debug, Clone)]
pub struct Results {
    pub rows: Vec<Row>,
    pub peer: PeerResult,
    pub machine: Machine,
    pub load_end: Option<f64>,
    pub command: String,
    pub seconds: f64,
}

/// The configurations of a run, smallest frame first (so a TV prediction has a smaller frame to
/// go by): per size, per kernel, gray then RGB.
pub fn plan(settings: &Settings) -> Vec<Spec> {
    let sizes: Vec<f64> = match &settings.sizes {
        Some(s) => s.clone(),
        None if settings.quick => QUICK_SIZES_MP.to_vec(),
        None => FULL_SIZES_MP.to_vec(),
    };
    let mut out = Vec::new();
    for mp in sizes
        .into_iter()
        .filter(|&mp| settings.max_mp.is_none_or(|m| mp <= m))
    {
        let kernels: Vec<usize> = match &settings.kernels {
            Some(k) => k.clone(),
            None if settings.quick => vec![QUICK_KERNEL],
            None if mp <= KERNEL_SWEEP_MAX_MP => KERNELS.to_vec(),
            None => vec![MAIN_KERNEL],
        };
        let repeats =
            settings
                .repeats
                .unwrap_or(if mp <= SMALL_MAX_MP { SMALL_REPEATS } else { 1 });
        let (width, height) = frame_for(mp);
        for &kernel in &kernels {
            for channels in [1, 3] {
                out.push(Spec {
                    megapixels: mp,
                    width,
                    height,
                    channels,
                    kernel,
                    repeats: repeats.max(1),
                    run_tv: true,
                    export_grid: None,
                    export_capture: None,
                });
            }
        }
    }
    out
}

/// The kernel the time and memory against pixels are drawn for: [`MAIN_KERNEL`] if it ran,
/// else the most common target.
pub fn main_kernel(rows: &[Row]) -> usize {
    if rows.iter().any(|r| r.kernel_target == MAIN_KERNEL) {
        return MAIN_KERNEL;
    }
    let mut best = (0, 0);
    for r in rows {
        let n = rows
            .iter()
            .filter(|q| q.kernel_target == r.kernel_target)
            .count();
        if n > best.1 {
            best = (r.kernel_target, n);
        }
    }
    best.0
}

/// The smallest frame the default preset's expected time is fitted to, megapixels: below it a
/// job's time is not linear in pixels with the large frames' slope (1 MP costs about as much per
/// pixel as 4 MP, 16 MP and up about two thirds of that), and a line through both misses 4 MP
/// by over 20 %. Smaller frames are expected a little high (1 MP about twice its time, a few
/// seconds).
pub const TIME_MODEL_MIN_MP: f64 = 4.0;

/// The measurements the default preset's expected time is fitted to
/// (`presets::BALANCED_TIME`): the kernel of [`main_kernel`] and, for each gray row of it from
/// [`TIME_MODEL_MIN_MP`] up that measured TV, its megapixels (`width * height / 1e6`) and `psf_seconds + tv_seconds +
/// outputs_seconds`: what a job of the default preset takes.
pub fn default_time_points(rows: &[Row]) -> (usize, Vec<(f64, f64)>) {
    let kernel = main_kernel(rows);
    let points = rows
        .iter()
        .filter(|r| r.channels == 1 && r.kernel_target == kernel && r.status == Status::Measured)
        .filter(|r| r.megapixels >= TIME_MODEL_MIN_MP)
        .filter_map(|r| {
            let seconds = r.psf_seconds? + r.tv_seconds? + r.outputs_seconds?;
            Some(((r.width * r.height) as f64 / 1e6, seconds))
        })
        .collect();
    (kernel, points)
}

/// The default preset's time model fitted to `rows` ([`default_time_points`]) in words: the
/// kernel, the constant for `src/presets.rs` and the largest error on the rows; `None` without
/// two frame sizes.
pub fn default_time_fit(rows: &[Row]) -> Option<(usize, TimeModel, f64)> {
    let (kernel, points) = default_time_points(rows);
    let model = TimeModel::fit(&points)?.rounded();
    let worst = points
        .iter()
        .map(|&(p, t)| (model.seconds(p) / t - 1.0).abs())
        .fold(0.0, f64::max);
    Some((kernel, model, worst))
}

/// The TV time of `spec` predicted from the largest measured frame of the same kernel target
/// (linear in samples), and that frame's size.
fn predicted_tv(rows: &[Row], spec: &Spec) -> Option<(f64, f64)> {
    let samples = (spec.width * spec.height * spec.channels) as f64;
    rows.iter()
        .filter(|r| r.kernel_target == spec.kernel && r.tv_seconds.is_some())
        .max_by(|a, b| a.samples().total_cmp(&b.samples()))
        .map(|r| {
            (
                r.tv_seconds.unwrap_or(0.0) * samples / r.samples(),
                r.megapixels,
            )
        })
}

/// The memory estimate of the restoration of `spec`, with the kernel it asks for.
pub fn estimate_for(spec: &Spec) -> budget::Estimate {
    budget::estimate(
        spec.width,
        spec.height,
        spec.channels,
        pipeline::DEFAULT_GRID,
        spec.kernel,
        Some(&RestoreOptions::default()),
    )
}

/// Runs the benchmark: every configuration in a child of `binary`, then the peer, then writes
/// the results into `settings.out`; prints each row as it comes.
pub fn run(settings: &Settings, binary: &Path, command: String) -> Result<Results> {
    let started = Instant::now();
    crate::pipeline::outputs::check_dir(&settings.out)
        .map_err(|m| Error::input("command line", "--out", m))?;
    let machine = Machine::detect();
    let mut specs = plan(settings);
    let staging = tempfile::tempdir().map_err(|e| Error::io("creating a temporary folder", e))?;
    let want_peer = settings.peer && !settings.quick;
    let peer_kernel = main_kernel_of(&specs);
    let peer_at = specs.iter().position(|s| {
        want_peer && s.megapixels == PEER_MP && s.channels == 1 && s.kernel == peer_kernel
    });
    if let Some(i) = peer_at {
        specs[i].export_grid = Some(staging.path().join("peer-grid"));
    }
    eprintln!("{} configurations", specs.len());
    let mut rows: Vec<Row> = Vec::new();
    for mut spec in specs.clone() {
        let estimate = estimate_for(&spec);
        let label = format!(
            "{} MP ({} x {}), {}, k ~ {}",
            charts::number(spec.megapixels),
            spec.width,
            spec.height,
            if spec.channels == 1 { "gray" } else { "RGB" },
            spec.kernel
        );
        if let Err(e) = budget::check(
            estimate,
            pipeline::DEFAULT_GRID,
            spec.kernel,
            budget::max_memory_bytes(),
        ) {
            eprintln!("  {label}: refused ({})", e.message);
            rows.push(Row::refused(&spec, estimate.total(), &e.message));
            continue;
        }
        let mut note = String::new();
        if let Some((seconds, from)) = predicted_tv(&rows, &spec) {
            if seconds > settings.tv_budget_s {
                spec.run_tv = false;
                note = format!(
                    "TV not run: predicted {seconds:.0} s from the {} MP run (linear in samples), over the TV budget of {:.0} s",
                    charts::number(from),
                    settings.tv_budget_s
                );
            }
        }
        let row = match run_in_child(binary, &spec) {
            Ok(m) => Row::of(&spec, &m, note),
            Err(message) => Row::failed(&spec, estimate.total(), message),
        };
        eprintln!("  {label}: {}", describe(&row));
        rows.push(row);
    }
    let peer = match peer_at {
        None if !settings.peer => PeerResult::Skipped("not run (--no-peer)".into()),
        None if settings.quick => PeerResult::Skipped("not run in --quick".into()),
        None => PeerResult::Skipped(format!(
            "not run: no {} MP gray configuration with k ~ {peer_kernel} in this run",
            charts::number(PEER_MP)
        )),
        Some(i) => {
            let spec = &specs[i];
            let ours = rows
                .iter()
                .find(|r| {
                    r.megapixels == spec.megapixels
                        && r.channels == 1
                        && r.kernel_target == spec.kernel
                })
                .and_then(|r| r.pair_seconds);
            match (ours, spec.export_grid.as_deref()) {
                (Some(ours), Some(dir)) if dir.join("psf_grid.npy").exists() => {
                    run_peer(dir, spec.repeats, ours)
                }
                _ => PeerResult::Skipped(
                    "not run: the configuration it compares with did not measure".into(),
                ),
            }
        }
    };
    match &peer {
        PeerResult::Ran(p) => eprintln!(
            "  PyLops NonStationaryConvolve2D, {} x {}, k = {}: forward {:.2} s + adjoint {:.2} s against our pair {:.2} s: {:.1}x",
            p.width, p.height, p.k, p.forward_seconds, p.adjoint_seconds, p.ours_pair_seconds, p.ratio()
        ),
        PeerResult::Skipped(why) => eprintln!("  PyLops peer {why}"),
    }
    let results = Results {
        rows,
        peer,
        machine,
        load_end: Machine::detect().load_average,
        command,
        seconds: started.elapsed().as_secs_f64(),
    };
    write(&settings.out, &results)?;
    eprintln!(
        "wrote {} ({PAGE}, {CSV}, {PLOT}) in {:.0} s",
        settings.out.display(),
        results.seconds
    );
    match default_time_fit(&results.rows) {
        Some((kernel, model, worst)) => eprintln!(
            "the default preset's expected time from this run (gray, k ~ {kernel}, PSF + TV + outputs; \
             within {:.1} % of every row), for src/presets.rs:\n{}",
            100.0 * worst,
            model.source()
        ),
        None => eprintln!("too few gray TV rows for the default preset's expected time"),
    }
    Ok(results)
}

fn main_kernel_of(specs: &[Spec]) -> usize {
    if specs.iter().any(|s| s.kernel == MAIN_KERNEL) {
        MAIN_KERNEL
    } else {
        specs.first().map_or(MAIN_KERNEL, |s| s.kernel)
    }
}

/// A row in words, for the progress lines.
fn describe(row: &Row) -> String {
    let s = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2} s"));
    match row.status {
        Status::Measured => format!(
            "k = {}, PSF {}, H+H* {}, TV {}, outputs {}, peak {}{}",
            row.kernel.unwrap_or(0),
            s(row.psf_seconds),
            s(row.pair_seconds),
            s(row.tv_seconds),
            s(row.outputs_seconds),
            row.peak_bytes.map_or("-".into(), megabytes),
            if row.note.is_empty() {
                String::new()
            } else {
                format!(" ({})", row.note)
            }
        ),
        Status::Refused | Status::Failed => row.note.clone(),
    }
}

/// Runs `spec` in a child process of `binary` (`bench scale-child`) and reads its JSON.
pub fn run_in_child(binary: &Path, spec: &Spec) -> std::result::Result<Measured, String> {
    let json = serde_json::to_string(spec).expect("a spec serialises");
    let output = Command::new(binary)
        .args(["bench", "scale-child", "--spec", &json])
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|e| format!("could not start {}: {e}", binary.display()))?;
    if !output.status.success() {
        return Err(format!(
            "the child process failed ({}): see its error above",
            output.status
        ));
    }
    serde_json::from_slice(&output.stdout)
        .map_err(|e| format!("the child's answer is not a measurement: {e}"))
}

// ---------------------------------------------------------------------------------------------
// The child: one configuration.

/// The motion of the synthetic capture: a vibrating roll about the frame centre and a smaller
/// vibration of translation, scaled by `scale`.
fn roll(width: usize, height: usize, scale: f64) -> Motion {
    let spec = MotionSpec {
        center_px: None,
        translation: vec![Term::Vibration {
            amplitude: [0.25 * scale, 0.15 * scale],
            frequency_hz: 1.3,
            phase_deg: 0.0,
        }],
        rotation_deg: vec![Term::Vibration {
            // Degrees per unit of scale: about a pixel at the corners of a 1 MP frame.
            amplitude: 0.06 * scale,
            frequency_hz: 0.7,
            phase_deg: 0.0,
        }],
        scale: Vec::new(),
        trajectory: None,
    };
    Motion::Profiles {
        center: [width as f64 / 2.0, height as f64 / 2.0],
        spec,
    }
}

/// The largest displacement (either axis) of the frame's corners over the exposure.
fn corner_reach(motion: &Motion, width: usize, height: usize) -> f64 {
    let (w, h) = (width as f64, height as f64);
    let corners = [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]];
    (0..=400)
        .map(|i| motion.at(EXPOSURE_S * i as f64 / 400.0))
        .flat_map(|m: Affine| {
            corners.map(|p| {
                let q = m.apply(p);
                (q[0] - p[0]).abs().max((q[1] - p[1]).abs())
            })
        })
        .fold(0.0, f64::max)
}

/// The roll whose kernels come out at about `kernel` px: the kernel's half-width is the largest
/// displacement, rounded up, plus one (`psf::raster::kernel_radius`).
fn roll_for_kernel(width: usize, height: usize, kernel: usize) -> Motion {
    let target = (kernel.saturating_sub(3) as f64 / 2.0 - 0.3).max(0.5);
    let mut scale = 1.0;
    for _ in 0..4 {
        let reach = corner_reach(&roll(width, height, scale), width, height);
        scale *= target / reach.max(1e-9);
    }
    roll(width, height, scale)
}

/// The measured inputs of the synthetic capture: the test rig's PSDs and the noise-free stream
/// of the roll.
fn capture(width: usize, height: usize, kernel: usize) -> Measurements {
    let rig = crate::simulate::fixtures::rig::rig(width, height);
    let motion = roll_for_kernel(width, height, kernel);
    let (stream, _) = rig.stream(EXPOSURE_S, SAMPLE_RATE_HZ, |s| motion.at(s * EXPOSURE_S));
    Measurements::new(
        stream,
        rig.calibration,
        Capture {
            exposure_start_s: Some(0.0),
            exposure_end_s: Some(EXPOSURE_S),
            ..Default::default()
        },
    )
}

/// A cheap hash of three integers to [0, 1).
fn hash01(a: u64, b: u64, c: u64) -> f32 {
    let mut z = a
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(b.wrapping_mul(0xBF58_476D_1CE4_E5B9))
        .wrapping_add(c.wrapping_mul(0x94D0_49BB_1331_11EB));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 24) as f32
}

/// The sharp scene: a smooth background, blocks of 48 px of random brightness and stars, one
/// plane per channel (the channels differ in their mix).
pub fn sharp_scene(width: usize, height: usize, channels: usize) -> Vec<Vec<f32>> {
    use rayon::prelude::*;
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let stars: Vec<(f64, f64, f32)> = (0..(width * height / 2000).max(1))
        .map(|_| {
            (
                rng.random_range(0.0..width as f64),
                rng.random_range(0.0..height as f64),
                rng.random_range(0.1f32..0.6),
            )
        })
        .collect();
    (0..channels)
        .map(|c| {
            let mut plane = vec![0.0f32; width * height];
            plane
                .par_chunks_mut(width)
                .enumerate()
                .for_each(|(y, row)| {
                    for (x, v) in row.iter_mut().enumerate() {
                        let smooth = 0.12
                            * ((0.011 * x as f32 + c as f32).sin()
                                * (0.007 * y as f32 - 0.5 * c as f32).cos());
                        let block = hash01((x / 48) as u64, (y / 48) as u64, c as u64);
                        *v = 0.22 + smooth + 0.18 * block;
                    }
                });
            for &(sx, sy, flux) in &stars {
                let gain = 1.0 - 0.25 * c as f32;
                let (cx, cy) = (sx.floor() as isize, sy.floor() as isize);
                for dy in -3..=3isize {
                    for dx in -3..=3isize {
                        let (x, y) = (cx + dx, cy + dy);
                        if x < 0 || y < 0 || x >= width as isize || y >= height as isize {
                            continue;
                        }
                        let r2 = (x as f64 - sx).powi(2) + (y as f64 - sy).powi(2);
                        plane[y as usize * width + x as usize] +=
                            gain * flux * (-(r2 / 2.0) as f32).exp();
                    }
                }
            }
            plane
        })
        .collect()
}

/// The blurred frame: the sharp scene through the operator of `grid` (zero outside the
/// frame), plus read noise.
fn blurred(width: usize, height: usize, channels: usize, grid: &crate::psf::PsfGrid) -> Image {
    let op = SvConv::new(grid, Boundary::Frame);
    let mut rng = ChaCha8Rng::seed_from_u64(SEED + 1);
    let planes = sharp_scene(width, height, channels)
        .into_iter()
        .map(|truth| {
            let mut z = vec![0.0f32; op.range_len()];
            op.apply(&truth, &mut z);
            drop(truth);
            crate::simulate::effects::read_noise(&mut z, READ_NOISE, &mut rng);
            z
        })
        .collect();
    Image::new(width, height, planes, SampleDepth::U16)
}

/// Runs one configuration in this process (the hidden `bench scale-child`): the capture, the
/// PSF stage, the memory check, the blurred frame, one operator pair and the TV restoration,
/// each timed `spec.repeats` times, each stage's peak resident memory its own (the peak is
/// reset before it).
pub fn run_child(spec: &Spec) -> Result<Measured> {
    let (w, h) = (spec.width, spec.height);
    let cancel = CancelFlag::new();
    let inputs = capture(w, h, spec.kernel);
    let options = PsfOptions::default();
    let mut m = Measured::default();
    PeakMemory::reset();
    let mut stage = None;
    for _ in 0..spec.repeats {
        let t = Instant::now();
        let s = pipeline::compute_psf(&inputs, w, h, &options, &NoProgress, &cancel)?;
        m.psf_seconds.push(t.elapsed().as_secs_f64());
        stage = Some(s);
    }
    m.psf_peak_bytes = PeakMemory::peak_bytes();
    let stage = stage.expect("at least one repeat");
    crate::simulate::fixtures::assert_normalised(&stage.grid);
    (m.k, m.grid, m.dwell_points) = (stage.grid.k, stage.grid.gx(), stage.dwell.len());
    if let Some(dir) = &spec.export_grid {
        crate::io::formats::write_psf_grid(&stage.grid, dir, Default::default())?;
    }
    let restore = RestoreOptions::default();
    let g = stage.grid.gx().max(stage.grid.gy());
    let estimate = budget::estimate(w, h, spec.channels, g, stage.grid.k, Some(&restore));
    m.estimate_bytes = estimate.total();
    if let Err(e) = budget::check(estimate, g, stage.grid.k, budget::max_memory_bytes()) {
        m.refused = Some(e.message);
        return Ok(m);
    }
    let image = blurred(w, h, spec.channels, &stage.grid);
    if let Some(dir) = &spec.export_capture {
        write_capture(dir, &inputs, &image)?;
        return Ok(m);
    }

    PeakMemory::reset();
    {
        let op = SvConv::new(&stage.grid, restore.boundary);
        let u = op.domain().extend(&image.channels[0]);
        let (mut y, mut x) = (vec![0.0f32; op.range_len()], vec![0.0f32; op.domain_len()]);
        for _ in 0..spec.repeats {
            let t = Instant::now();
            op.apply(&u, &mut y);
            op.adjoint(&y, &mut x);
            m.pair_seconds.push(t.elapsed().as_secs_f64());
        }
        crate::restore::check_finite(&x, "operator pair")?;
    }
    m.pair_peak_bytes = PeakMemory::peak_bytes();

    if spec.run_tv {
        for _ in 0..spec.repeats {
            PeakMemory::reset();
            let t = Instant::now();
            let restored = pipeline::restore(&image, &stage, &restore, &NoProgress, &cancel)?;
            m.tv_seconds.push(t.elapsed().as_secs_f64());
            m.tv_peak_bytes = m.tv_peak_bytes.max(PeakMemory::peak_bytes());
            m.tv_operator_pairs = Some(restored.report.operator_pairs);
            m.tv_operator_seconds
                .push(restored.report.operator_seconds());
            m.tiles = restored.report.tiles.as_ref().map(|t| {
                format!(
                    "restored in {} x {} tiles overlapping by {} px",
                    t.tiles_x, t.tiles_y, t.overlap_px
                )
            });
            // The job's files, as the service writes them, into a folder removed after.
            let dir =
                tempfile::tempdir().map_err(|e| io_error(Path::new("a temporary folder"), e))?;
            let run = pipeline::outputs::Run {
                measurements: &inputs,
                image: Some(&image),
                stage: &stage,
                restoration: Some(restored),
                depth: None,
            };
            let t = Instant::now();
            pipeline::outputs::write(
                run,
                &pipeline::outputs::Destination::in_dir(dir.path()),
                &NoProgress,
            )?;
            m.outputs_seconds.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(m)
}

/// Where [`run_child`] writes an exported capture in `dir`: the calibration JSON, and the
/// station's files of the capture (16-bit TIFF, PSD stream CSV, capture metadata JSON).
pub fn capture_files(dir: &Path) -> (PathBuf, crate::client::CaptureFiles) {
    (
        dir.join("calibration.json"),
        crate::client::CaptureFiles {
            image: dir.join("blurred.tiff"),
            psd: dir.join("psd.csv"),
            capture: Some(dir.join("capture.json")),
        },
    )
}

/// Writes the synthetic capture's files into `dir` ([`capture_files`]).
fn write_capture(dir: &Path, inputs: &Measurements, image: &Image) -> Result<()> {
    use crate::io::formats;
    std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
    let (calibration, files) = capture_files(dir);
    let write =
        |path: &Path, text: String| std::fs::write(path, text).map_err(|e| io_error(path, e));
    write(
        &calibration,
        formats::calibration_to_json(&inputs.calibration),
    )?;
    if let Some(path) = &files.capture {
        write(path, formats::capture_to_json(&inputs.capture))?;
    }
    let psd = std::fs::File::create(&files.psd).map_err(|e| io_error(&files.psd, e))?;
    let mut psd = std::io::BufWriter::new(psd);
    formats::write_psd_csv(&inputs.stream, &mut psd)?;
    std::io::Write::flush(&mut psd).map_err(|e| io_error(&files.psd, e))?;
    write_image(image, &files.image, SampleDepth::U16).map(|_| ())
}

// ---------------------------------------------------------------------------------------------
// The PyLops peer.

/// Where the peer's script is: under the working folder, or the crate's.
fn peer_script() -> Option<PathBuf> {
    let rel = Path::new("benches/peers/pylops_sv.py");
    [
        PathBuf::from("."),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")),
    ]
    .into_iter()
    .map(|base| base.join(rel))
    .find(|p| p.exists())
}

/// The peer's Python: the venv `compare_operator.sh` uses (`PEERS_VENV`, default
/// `/tmp/peers-venv`), set up from `requirements.txt` as that script does if missing.
fn peer_python(script: &Path) -> std::result::Result<PathBuf, String> {
    let venv = PathBuf::from(std::env::var("PEERS_VENV").unwrap_or("/tmp/peers-venv".into()));
    let python = venv.join("bin/python");
    if python.exists() {
        return Ok(python);
    }
    let requirements = script.with_file_name("requirements.txt");
    let ok = |c: &mut Command| c.status().map(|s| s.success()).unwrap_or(false);
    if !ok(Command::new("python3").arg("-m").arg("venv").arg(&venv)) {
        return Err(format!("could not create the venv {}", venv.display()));
    }
    if !ok(Command::new(venv.join("bin/pip"))
        .args(["install", "-q", "-r"])
        .arg(&requirements))
    {
        return Err(format!(
            "could not install {} into {}",
            requirements.display(),
            venv.display()
        ));
    }
    Ok(python)
}

/// Runs the peer on the PSF grid in `grid_dir`, `repeats` timed calls, against our pair time.
fn run_peer(grid_dir: &Path, repeats: usize, ours_pair_seconds: f64) -> PeerResult {
    let Some(script) = peer_script() else {
        return PeerResult::Skipped(
            "skipped: benches/peers/pylops_sv.py not found (run from the repository)".into(),
        );
    };
    let python = match peer_python(&script) {
        Ok(p) => p,
        Err(why) => return PeerResult::Skipped(format!("skipped: {why}")),
    };
    eprintln!("  PyLops peer on the exported PSF grid ({repeats} repeats)...");
    let output = Command::new(&python)
        .arg(&script)
        .arg("--psf-grid")
        .arg(grid_dir)
        .args(["--no-rl", "--no-check", "--repeats", &repeats.to_string()])
        .stderr(std::process::Stdio::inherit())
        .output();
    let output = match output {
        Ok(o) if o.status.success() => o,
        Ok(o) => return PeerResult::Skipped(format!("skipped: the peer failed ({})", o.status)),
        Err(e) => return PeerResult::Skipped(format!("skipped: could not start the peer: {e}")),
    };
    match parse_peer(&output.stdout, ours_pair_seconds) {
        Ok(p) => PeerResult::Ran(p),
        Err(why) => PeerResult::Skipped(format!("skipped: {why}")),
    }
}

/// The peer's JSON (one size) as a [`Peer`].
fn parse_peer(json: &[u8], ours_pair_seconds: f64) -> std::result::Result<Peer, String> {
    let v: serde_json::Value =
        serde_json::from_slice(json).map_err(|e| format!("the peer's output is not JSON: {e}"))?;
    let (key, size) = v["sizes"]
        .as_object()
        .and_then(|m| m.iter().next())
        .ok_or("the peer measured no size")?;
    let ms = |p: &str| {
        size[p]["median_ms"]
            .as_f64()
            .ok_or(format!("no {p} median"))
    };
    let image = &v["problem"]["image"];
    let versions = &v["versions"];
    let load = &v["machine"];
    Ok(Peer {
        width: image[1].as_u64().unwrap_or(0) as usize,
        height: image[0].as_u64().unwrap_or(0) as usize,
        k: key.parse().map_err(|_| "the peer's size is not a number")?,
        grid: v["problem"]["grid"][0].as_u64().unwrap_or(0) as usize,
        forward_seconds: ms("forward")? / 1e3,
        adjoint_seconds: ms("adjoint")? / 1e3,
        repeats: size["forward"]["n"].as_u64().unwrap_or(0) as usize,
        dottest: v["dottest"].as_bool().unwrap_or(false),
        ours_pair_seconds,
        versions: format!(
            "PyLops {}, numba {} ({} threads), numpy {}, Python {}",
            versions["pylops"].as_str().unwrap_or("?"),
            versions["numba"].as_str().unwrap_or("?"),
            v["numba_threads"],
            versions["numpy"].as_str().unwrap_or("?"),
            versions["python"].as_str().unwrap_or("?"),
        ),
        load: format!(
            "load average {} at its start, {} at its end",
            load["loadavg_start"], load["loadavg_end"]
        ),
    })
}

// ---------------------------------------------------------------------------------------------
// Outputs.

fn megabytes(bytes: u64) -> String {
    let b = bytes as f64;
    if b >= 1e9 {
        format!("{:.2} GB", b / 1e9)
    } else {
        format!("{:.0} MB", b / 1e6)
    }
}

fn io_error(path: &Path, e: impl Into<std::io::Error>) -> Error {
    Error::io(format!("writing {}", path.display()), e.into())
}

/// The rows as CSV, one line per configuration, columns [`CSV_COLUMNS`].
pub fn csv_text(rows: &[Row]) -> Result<String> {
    let mut writer = csv::Writer::from_writer(Vec::new());
    for row in rows {
        writer
            .serialize(row)
            .map_err(|e| io_error(Path::new(CSV), e))?;
    }
    let bytes = writer
        .into_inner()
        .map_err(|e| io_error(Path::new(CSV), e.into_error()))?;
    Ok(String::from_utf8(bytes).expect("CSV of UTF-8 fields"))
}

/// The section splitting each default-kernel TV restoration's time between its operator
/// applications (timed inside the solver) and the rest of the solver (the conjugate gradients'
/// vector operations, the TV weights and gradient term, the noise estimate and the residual),
/// with the pairs times the separately timed pair as a cross-check and the job's output
/// writing beside it; `profile.md` (a profiler's breakdown, by hand) splits the operator
/// further.
fn where_the_time_goes(out: &mut String, rows: &[Row]) {
    let kernel = main_kernel(rows);
    let measured: Vec<&Row> = rows
        .iter()
        .filter(|r| r.kernel_target == kernel && r.status == Status::Measured)
        .filter(|r| r.channels == 1)
        .filter(|r| r.tv_seconds.is_some() && r.tv_operator_seconds.is_some())
        .collect();
    if measured.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "\n## Where the time goes\n\n\
         The gray TV restorations at k ~ {kernel}: the time inside the operator's applications \
         (H and H*, timed by the solver as it applies them), against the rest of the \
         restoration (the conjugate gradients' vectors, the TV weights and gradient term, the \
         noise estimate, the residual), and the job's files. Beside them, the pairs the solver \
         applied times the pair timed on its own above: a cross-check of the operator's time, \
         as close as the two measurements' load allows (a tiled restoration's pairs are of its \
         tiles, smaller than the frame the pair was timed on). Within the operator, \
         `profile.md` (a profiler's samples, by hand) splits the FFTs from the operator's own \
         loops.\n\n\
         | frame | TV | operator, in the solver | rest of the restoration | pairs x pair | outputs |\n\
         |---|---:|---:|---:|---:|---:|"
    );
    for r in measured {
        let tv = r.tv_seconds.unwrap_or(0.0);
        let operator = r.tv_operator_seconds.unwrap_or(0.0);
        let share = |v: f64| format!("{v:.2} s ({:.0} %)", 100.0 * v / tv.max(f64::MIN_POSITIVE));
        let cross_check = match (r.tv_operator_pairs, r.pair_seconds) {
            (Some(n), Some(pair)) if !r.note.contains("tiles") => {
                format!("{n} x {pair:.3} s = {:.2} s", n as f64 * pair)
            }
            (Some(n), _) => format!("{n} pairs of tiles"),
            _ => "-".into(),
        };
        let _ = writeln!(
            out,
            "| {} MP | {tv:.2} s | {} | {} | {cross_check} | {} |",
            charts::number(r.megapixels),
            share(operator),
            share((tv - operator).max(0.0)),
            r.outputs_seconds
                .map_or("-".into(), |v| format!("{v:.2} s")),
        );
    }
}

/// The report page.
pub fn markdown(results: &Results) -> String {
    let m = &results.machine;
    let load = |l: Option<f64>| l.map_or("unknown".into(), |l| format!("{l:.2}"));
    let mut out = String::new();
    let _ = writeln!(
        out,
        "# What the cost grows with: 1 to 100 MP\n\n\
         `{}` (`svdeblur bench scale`; {} in {:.0} s). Synthetic captures built by the benchmark: \
         a textured starfield, gray or RGB, blurred by a gentle vibrating roll about the frame \
         centre (plus a smaller vibration of translation) whose amplitude is chosen per frame so \
         the PSF kernels come out at the size in the table; the PSD stream is the three-PSD test \
         rig's, noise-free; the blurred frame is the sharp one through the operator of the \
         computed PSFs plus read noise of 0.005. The PSF stage (`pipeline::compute_psf`, 15 x 15 \
         grid), one operator pair (H then H* on one plane, over the TV solver's enlarged domain) \
         and the default TV restoration (`pipeline::restore`, all channels) are timed as the CLI \
         and the service run them: the median of the repeats. Each configuration runs in its \
         own child process; its peak resident memory (`VmHWM`, reset before each stage) is the \
         largest of its stages, the input frame included.\n",
        results.command,
        if results.command.contains("--quick") {
            "the reduced run"
        } else {
            "the full run"
        },
        results.seconds
    );
    let _ = writeln!(
        out,
        "Machine: {} ({} threads), {:.0} GiB RAM; load average {} at the start, {} at the end \
         (other builds share the machine: times are inflated by the load). Measured at commit \
         `{}` (svdeblur {}); later commits change these numbers. Memory limit (`pipeline::budget`): {}.\n",
        m.cpu,
        m.cores,
        m.memory_gib,
        load(m.load_average),
        load(results.load_end),
        m.git_commit,
        m.crate_version,
        megabytes(budget::max_memory_bytes()),
    );
    let _ = writeln!(
        out,
        "| frame | channels | kernel | status | repeats | PSF stage | H + H* | TV | outputs | TV operator pairs | peak memory (PSF / pair / TV) | estimate | note |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    let s = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3} s"));
    let mb = |v: Option<u64>| v.map_or("-".into(), megabytes);
    for r in &results.rows {
        let _ =
            writeln!(
            out,
            "| {} MP ({} x {}) | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} / {} / {} | {} | {} |",
            charts::number(r.megapixels),
            r.width,
            r.height,
            if r.channels == 1 { "gray" } else { "RGB" },
            r.kernel.map_or(format!("~{} (asked)", r.kernel_target), |k| format!("{k} x {k}")),
            serde_json::to_value(r.status)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default(),
            r.repeats,
            s(r.psf_seconds),
            s(r.pair_seconds),
            s(r.tv_seconds),
            s(r.outputs_seconds),
            r.tv_operator_pairs.map_or("-".into(), |n| n.to_string()),
            mb(r.psf_peak_bytes),
            mb(r.pair_peak_bytes),
            mb(r.tv_peak_bytes),
            megabytes(r.estimate_bytes),
            r.note.replace('|', "/"),
        );
    }
    where_the_time_goes(&mut out, &results.rows);
    let _ = writeln!(out, "\n## Peer: PyLops `NonStationaryConvolve2D`\n");
    match &results.peer {
        PeerResult::Ran(p) => {
            let _ = writeln!(
                out,
                "In the same run, on the same machine, on the PSF grid of the {} x {} gray \
                 configuration ({g} x {g} grid of {k} x {k} kernels, exported by its child; the \
                 grid positions rounded to a spacing exact in binary, as PyLops asks): \
                 `benches/peers/pylops_sv.py --psf-grid` (numba, 2 threads, zero outside the \
                 frame), median of {} calls; {}; dot test {}; {}.\n\n\
                 | operator | forward | adjoint | pair |\n|---|---|---|---|\n\
                 | PyLops `NonStationaryConvolve2D` | {:.3} s | {:.3} s | {:.3} s |\n\
                 | svdeblur `SvConv` (H then H*, enlarged domain) | | | {:.3} s |\n\n\
                 Ratio (PyLops pair / svdeblur pair): **{:.1}x**. PyLops sums k x k products per \
                 pixel; svdeblur multiplies spectra of the grid's windows, so the ratio grows \
                 with the kernel. Our pair covers the enlarged domain (more pixels than PyLops' \
                 frame).",
                p.width,
                p.height,
                p.repeats,
                p.versions,
                if p.dottest { "passed" } else { "FAILED" },
                p.load,
                p.forward_seconds,
                p.adjoint_seconds,
                p.forward_seconds + p.adjoint_seconds,
                p.ours_pair_seconds,
                p.ratio(),
                g = p.grid,
                k = p.k,
            );
        }
        PeerResult::Skipped(why) => {
            let _ = writeln!(out, "The peer was {why}.");
        }
    }
    if let Some((kernel, model, worst)) = default_time_fit(&results.rows) {
        let _ = writeln!(
            out,
            "\n## The default preset's expected time\n\n\
             `psf_seconds + tv_seconds + outputs_seconds` (a job: the PSF stage, the \
             restoration and writing its files) of the gray rows with k ~ {kernel} from {} MP up, \
             against megapixels, \
             fitted by least squares in relative error: {:.3} s + {:.3} s per MP, within \
             {:.1} % of every one of those rows. `src/presets.rs` holds it as `BALANCED_TIME` \
             (the `expectedSeconds` of the `balanced` preset; the others scale it by their \
             measured ratio, the channels multiply it); a test checks it is this CSV's.",
            charts::number(TIME_MODEL_MIN_MP),
            model.fixed_seconds,
            model.seconds_per_megapixel,
            100.0 * worst
        );
    }
    let _ = writeln!(
        out,
        "\n![time and peak memory against pixels and kernel size]({PLOT})\n\n\
         Columns of `{CSV}`: {}. Times in seconds (medians), memory in bytes; empty where a \
         stage did not run.",
        CSV_COLUMNS.join(", ")
    );
    out
}

/// Time and memory against megapixels for the main kernel (log-log: TV, operator pair and
/// PSF stage, gray and RGB; peak memory and the estimates of refused frames), and TV and pair
/// time against kernel size at each frame that ran several kernels.
pub fn plot(rows: &[Row]) -> Result<Figure> {
    const PANEL_W: u32 = 560;
    const LEGEND_W: u32 = 270;
    const HEIGHT: u32 = 560;
    let mut canvas = Canvas::new(PANEL_W * 3 + LEGEND_W, HEIGHT);
    let mut layout = Layout::default();
    let fail = charts::failed(PLOT);
    let main = main_kernel(rows);
    let chan = |c: usize| if c == 1 { Mark::Circle } else { Mark::Diamond };
    let chan_name = |c: usize| if c == 1 { "gray" } else { "RGB" };
    type Series = (RGBColor, Mark, Vec<(f64, f64)>);
    let positive = |v: f64| v.is_finite() && v > 0.0;
    {
        let root = canvas.area();
        let (panels, _) = root.split_horizontally(PANEL_W * 3);
        let cells = panels.split_evenly((1, 3));
        let on_main: Vec<&Row> = rows.iter().filter(|r| r.kernel_target == main).collect();
        let mut time_series: Vec<Series> = Vec::new();
        let mut memory_series: Vec<Series> = Vec::new();
        for c in [1, 3] {
            let of = |f: &dyn Fn(&Row) -> Option<f64>| -> Vec<(f64, f64)> {
                on_main
                    .iter()
                    .filter(|r| r.channels == c)
                    .filter_map(|r| f(r).map(|v| (r.megapixels, v)))
                    .filter(|&(_, v)| positive(v))
                    .collect()
            };
            time_series.push((BLUE, chan(c), of(&|r| r.tv_seconds)));
            time_series.push((charts::ORANGE, chan(c), of(&|r| r.pair_seconds)));
            time_series.push((GREEN, chan(c), of(&|r| r.psf_seconds)));
            memory_series.push((BLUE, chan(c), of(&|r| r.peak_bytes.map(|b| b as f64 / 1e9))));
            memory_series.push((GRAY, chan(c), of(&|r| Some(r.estimate_bytes as f64 / 1e9))));
        }
        let mut kernel_series: Vec<Series> = Vec::new();
        let mut kernel_labels: Vec<(String, (f64, f64))> = Vec::new();
        let mut sizes: Vec<f64> = rows.iter().map(|r| r.megapixels).collect();
        sizes.sort_by(f64::total_cmp);
        sizes.dedup();
        for &mp in &sizes {
            for c in [1, 3] {
                let at: Vec<&Row> = rows
                    .iter()
                    .filter(|r| r.megapixels == mp && r.channels == c && r.kernel.is_some())
                    .collect();
                if at.len() < 2 {
                    continue;
                }
                for (colour, f) in [
                    (BLUE, (|r: &Row| r.tv_seconds) as fn(&Row) -> Option<f64>),
                    (charts::ORANGE, |r: &Row| r.pair_seconds),
                ] {
                    let mut pts: Vec<(f64, f64)> = at
                        .iter()
                        .filter_map(|r| Some((r.kernel? as f64, f(r)?)))
                        .filter(|&(_, v)| positive(v))
                        .collect();
                    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                    if let Some(&last) = pts.last() {
                        kernel_labels
                            .push((format!("{} MP {}", charts::number(mp), chan_name(c)), last));
                    }
                    kernel_series.push((colour, chan(c), pts));
                }
            }
        }
        let panels: [(&str, &str, &str, &Vec<Series>); 3] = [
            (
                "time against frame size",
                "frame (MP, log scale)",
                "seconds (log scale)",
                &time_series,
            ),
            (
                "peak memory against frame size",
                "frame (MP, log scale)",
                "GB (log scale)",
                &memory_series,
            ),
            (
                "time against kernel size",
                "kernel side (px, log scale)",
                "seconds (log scale)",
                &kernel_series,
            ),
        ];
        for (i, ((title, xd, yd, series), cell)) in panels.iter().zip(&cells).enumerate() {
            let pts = series.iter().flat_map(|s| s.2.iter().copied());
            let (x0, x1, y0, y1) = pts.fold(
                (f64::INFINITY, 0.0f64, f64::INFINITY, 0.0f64),
                |(a, b, c, d), (x, y)| (a.min(x), b.max(x), c.min(y), d.max(y)),
            );
            let (x0, x1) = if x0.is_finite() {
                (x0 / 1.5, x1 * 1.5)
            } else {
                (0.1, 10.0)
            };
            let (y0, y1) = if y0.is_finite() {
                (y0 / 2.0, y1 * 2.0)
            } else {
                (0.01, 1.0)
            };
            let (xt, yt) = (charts::log_ticks(x0, x1), charts::log_ticks(y0, y1));
            let title = if i < 2 {
                format!("{title}, k ~ {main}")
            } else {
                title.to_string()
            };
            let mut chart = ChartBuilder::on(cell)
                .caption(title, charts::font(19.0))
                .margin(14)
                .x_label_area_size(52)
                .y_label_area_size(64)
                .build_cartesian_2d(
                    (x0..x1).log_scale().with_key_points(xt.clone()),
                    (y0..y1).log_scale().with_key_points(yt),
                )
                .map_err(&fail)?;
            chart
                .configure_mesh()
                .bold_line_style(RGBColor(228, 228, 228))
                .light_line_style(WHITE)
                .axis_style(INK)
                .label_style(charts::font(13.0))
                .axis_desc_style(charts::font(15.0))
                .x_label_formatter(&|v| charts::number(*v))
                .y_label_formatter(&|v| charts::number(*v))
                .x_desc(*xd)
                .y_desc(*yd)
                .draw()
                .map_err(&fail)?;
            let plot_rect = Rect::of_area(chart.plotting_area());
            layout.plots.push(plot_rect);
            layout.x_ticks.push(
                xt.iter()
                    .map(|&v| (v, chart.backend_coord(&(v, y0)).0))
                    .collect(),
            );
            for (colour, mark, pts) in series.iter() {
                chart
                    .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
                    .map_err(&fail)?;
                for &p in pts {
                    let at = chart.backend_coord(&p);
                    charts::mark(&root, *mark, at, 5, colour)?;
                    layout.points.push((i, format!("{p:?}"), at));
                }
            }
            if i == 2 {
                let mut taken: Vec<Rect> = layout
                    .points
                    .iter()
                    .filter(|p| p.0 == i)
                    .map(|p| Rect::new(p.2 .0 - 6, p.2 .1 - 6, 13, 13))
                    .collect();
                for (text, p) in &kernel_labels {
                    let at = chart.backend_coord(p);
                    let drawn = charts::label_point(
                        &root,
                        at,
                        text,
                        12.0,
                        plot_rect.grown(-2),
                        &mut taken,
                    )?;
                    layout.texts.push((text.clone(), drawn));
                }
            }
        }
        let entries = vec![
            Entry {
                label: "TV restoration".into(),
                colour: BLUE,
                mark: Mark::Line,
            },
            Entry {
                label: "one H + H* pair".into(),
                colour: charts::ORANGE,
                mark: Mark::Line,
            },
            Entry {
                label: "PSF stage".into(),
                colour: GREEN,
                mark: Mark::Line,
            },
            Entry {
                label: "peak memory (measured)".into(),
                colour: BLUE,
                mark: Mark::Line,
            },
            Entry {
                label: "memory estimate (budget)".into(),
                colour: GRAY,
                mark: Mark::Line,
            },
            Entry {
                label: "gray".into(),
                colour: INK,
                mark: Mark::Circle,
            },
            Entry {
                label: "RGB".into(),
                colour: INK,
                mark: Mark::Diamond,
            },
        ];
        let x = (PANEL_W * 3) as i32 + 8;
        charts::legend(&root, (x, 60), "series", &entries, &mut layout)?;
    }
    Ok(Figure {
        image: canvas.into_image(),
        layout,
    })
}

/// Writes `scaling.md`, `scaling.csv` and `scaling.png` into `dir`.
pub fn write(dir: &Path, results: &Results) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
    let csv_path = dir.join(CSV);
    std::fs::write(&csv_path, csv_text(&results.rows)?).map_err(|e| io_error(&csv_path, e))?;
    let page = dir.join(PAGE);
    std::fs::write(&page, markdown(results)).map_err(|e| io_error(&page, e))?;
    write_image(
        &plot(&results.rows)?.image,
        &dir.join(PLOT),
        SampleDepth::U8,
    )
    .map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(mp: f64, channels: usize, kernel: usize) -> Spec {
        let (width, height) = frame_for(mp);
        Spec {
            megapixels: mp,
            width,
            height,
            channels,
            kernel,
            repeats: 3,
            run_tv: true,
            export_grid: None,
            export_capture: None,
        }
    }

    fn measured(tv: f64) -> Measured {
        Measured {
            k: 41,
            grid: 15,
            dwell_points: 300,
            psf_seconds: vec![0.03, 0.01, 0.02],
            pair_seconds: vec![0.2, 0.4, 0.3],
            tv_seconds: vec![tv, tv * 2.0, tv / 2.0],
            outputs_seconds: vec![0.1, 0.3, 0.2],
            tv_operator_pairs: Some(27),
            tv_operator_seconds: vec![0.9 * tv, 1.8 * tv, 0.45 * tv],
            psf_peak_bytes: Some(50_000_000),
            pair_peak_bytes: Some(300_000_000),
            tv_peak_bytes: Some(900_000_000),
            estimate_bytes: 1_200_000_000,
            refused: None,
            tiles: None,
        }
    }

    fn results(rows: Vec<Row>, peer: PeerResult) -> Results {
        Results {
            rows,
            peer,
            machine: Machine::detect(),
            load_end: Some(2.5),
            command: "svdeblur bench scale".into(),
            seconds: 12.0,
        }
    }

    #[test]
    fn sizes_parse_sorted_and_bounded() {
        assert_eq!(parse_sizes("16, 1,4,4").unwrap(), vec![1.0, 4.0, 16.0]);
        assert_eq!(parse_sizes("0.06").unwrap(), vec![0.06]);
        for bad in ["", "0", "-1", "abc", "1e9", "nan", "inf"] {
            assert!(parse_sizes(bad).is_err(), "{bad}");
        }
        assert_eq!(parse_kernels("39,15").unwrap(), vec![15, 39]);
        for bad in ["14", "3", "403", "x", ""] {
            assert!(parse_kernels(bad).is_err(), "{bad}");
        }
        assert_eq!(frame_for(1.0), (1000, 1000));
        assert_eq!(frame_for(100.0), (10_000, 10_000));
        assert_eq!(frame_for(0.06), (245, 245));
    }

    #[test]
    fn the_plan_sweeps_kernels_on_small_frames_and_limits_by_size() {
        let full = Settings {
            out: "x".into(),
            quick: false,
            sizes: None,
            max_mp: None,
            kernels: None,
            repeats: None,
            tv_budget_s: DEFAULT_TV_BUDGET_S,
            peer: true,
        };
        let plan_full = plan(&full);
        // 1 and 4 MP: three kernels, gray and RGB; 16, 20, 100 MP: the main kernel.
        assert_eq!(plan_full.len(), 2 * 3 * 2 + 3 * 2);
        assert!(plan_full
            .iter()
            .filter(|s| s.megapixels > 4.0)
            .all(|s| s.kernel == MAIN_KERNEL && s.repeats == 1));
        assert!(plan_full
            .iter()
            .filter(|s| s.megapixels <= 4.0)
            .all(|s| s.repeats == SMALL_REPEATS));
        let mp: Vec<f64> = plan_full.iter().map(|s| s.megapixels).collect();
        assert!(mp.windows(2).all(|w| w[0] <= w[1]));
        let limited = plan(&Settings {
            max_mp: Some(16.0),
            ..full.clone()
        });
        assert!(limited.iter().all(|s| s.megapixels <= 16.0));
        assert!(limited.iter().any(|s| s.megapixels == 16.0));
        let quick = plan(&Settings {
            quick: true,
            ..full.clone()
        });
        assert_eq!(quick.len(), 4);
        assert!(quick
            .iter()
            .all(|s| s.kernel == QUICK_KERNEL && s.megapixels <= 4.0));
    }

    #[test]
    fn a_refused_row_keeps_the_estimate_and_the_reason_and_no_times() {
        let s = spec(100.0, 3, 101);
        let e = estimate_for(&s);
        let err = budget::check(e, 15, 101, 1_000_000_000).unwrap_err();
        let row = Row::refused(&s, e.total(), &err.message);
        assert_eq!(row.status, Status::Refused);
        assert_eq!(row.estimate_bytes, e.total());
        assert!(row.note.contains("over the limit"), "{}", row.note);
        assert!(row.tv_seconds.is_none() && row.peak_bytes.is_none() && row.kernel.is_none());
        let csv = csv_text(std::slice::from_ref(&row)).unwrap();
        let line = csv.lines().nth(1).unwrap();
        assert!(line.contains(",refused,"), "{line}");
        assert!(line.contains(&e.total().to_string()), "{line}");
        let page = markdown(&results(vec![row], PeerResult::Skipped("not run".into())));
        assert!(page.contains("| refused |"), "{page}");
        assert!(page.contains(&megabytes(e.total())), "{page}");
    }

    #[test]
    fn csv_and_page_hold_the_medians_of_each_row_and_the_peer_ratio() {
        let rows = vec![
            Row::of(&spec(1.0, 1, 39), &measured(2.0), String::new()),
            Row::of(&spec(4.0, 3, 39), &measured(8.0), "TV not run".into()),
        ];
        assert_eq!(rows[0].tv_seconds, Some(2.0));
        assert_eq!(rows[0].pair_seconds, Some(0.3));
        assert_eq!(rows[0].psf_seconds, Some(0.02));
        assert_eq!(rows[0].peak_bytes, Some(900_000_000));
        let csv = csv_text(&rows).unwrap();
        let mut reader = csv::Reader::from_reader(csv.as_bytes());
        let header: Vec<String> = reader.headers().unwrap().iter().map(String::from).collect();
        assert_eq!(header, CSV_COLUMNS);
        let back: Vec<Row> = reader.deserialize().map(|r| r.unwrap()).collect();
        assert_eq!(back, rows);
        let peer = Peer {
            width: 2000,
            height: 2000,
            k: 39,
            grid: 15,
            forward_seconds: 12.0,
            adjoint_seconds: 8.0,
            repeats: 3,
            dottest: true,
            ours_pair_seconds: 0.4,
            versions: "PyLops 2.8.0".into(),
            load: "load 3".into(),
        };
        assert_eq!(peer.ratio(), 50.0);
        let page = markdown(&results(rows, PeerResult::Ran(peer)));
        assert!(page.contains("**50.0x**"), "{page}");
        assert!(page.contains("| 1 MP (1000 x 1000) | gray | 41 x 41 | measured | 3 | 0.020 s | 0.300 s | 2.000 s | 0.200 s | 27 |"), "{page}");
        // The split of the restoration's time: the operator's median 1.8 s of the 2 s, and
        // 27 pairs of the separately timed 0.3 s beside it.
        assert!(page.contains("## Where the time goes"), "{page}");
        assert!(
            page.contains(
                "| 1 MP | 2.00 s | 1.80 s (90 %) | 0.20 s (10 %) | 27 x 0.300 s = 8.10 s | 0.20 s |"
            ),
            "{page}"
        );
        assert!(page.contains("TV not run"), "{page}");
        assert!(page.contains("Measured at commit"), "{page}");
        assert!(page.contains("at the end"), "{page}");
    }

    #[test]
    fn the_tv_prediction_scales_the_largest_measured_frame_of_the_kernel() {
        let rows = vec![
            Row::of(&spec(1.0, 1, 39), &measured(2.0), String::new()),
            Row::of(&spec(4.0, 1, 39), &measured(10.0), String::new()),
            Row::of(&spec(4.0, 1, 101), &measured(50.0), String::new()),
        ];
        let (t, from) = predicted_tv(&rows, &spec(16.0, 3, 39)).unwrap();
        assert_eq!(from, 4.0);
        assert!((t - 10.0 * 12.0).abs() < 1e-9, "{t}");
        assert!(predicted_tv(&rows, &spec(16.0, 1, 15)).is_none());
    }

    #[test]
    fn the_peer_json_reads_into_the_ratio() {
        let json = br#"{"sizes": {"39": {"forward": {"median_ms": 1200.0, "n": 3},
            "adjoint": {"median_ms": 800.0, "n": 3}}}, "problem": {"image": [2000, 2000],
            "grid": [15, 15]}, "versions": {"pylops": "2.8.0", "numba": "0.68.1",
            "numpy": "2.4.6", "python": "3.11.7"}, "numba_threads": 2, "dottest": true,
            "machine": {"loadavg_start": [3.1, 2.0, 1.0], "loadavg_end": [3.5, 2.1, 1.0]}}"#;
        let p = parse_peer(json, 0.5).unwrap();
        assert_eq!(
            (p.width, p.height, p.k, p.grid, p.repeats),
            (2000, 2000, 39, 15, 3)
        );
        assert!((p.ratio() - 4.0).abs() < 1e-12);
        assert!(p.dottest && p.versions.contains("2.8.0"));
        assert!(parse_peer(b"not json", 1.0).is_err());
    }

    /// The roll is scaled so the PSF stage's kernels come out at the size asked for, and the
    /// child measures every stage of a small frame.
    #[test]
    fn a_small_child_run_measures_each_stage_at_the_asked_kernel() {
        let mut s = spec(0.03, 1, 15);
        s.repeats = 1;
        let m = run_child(&s).unwrap();
        assert!((13..=17).contains(&m.k), "k = {}", m.k);
        assert_eq!(m.grid, 15);
        for v in [
            &m.psf_seconds,
            &m.pair_seconds,
            &m.tv_seconds,
            &m.outputs_seconds,
        ] {
            assert_eq!(v.len(), 1);
            assert!(v[0] > 0.0);
        }
        assert!(m.tv_operator_pairs.unwrap() > 0);
        // The operator's time inside the restoration is part of it.
        assert_eq!(m.tv_operator_seconds.len(), 1);
        assert!(m.tv_operator_seconds[0] > 0.0 && m.tv_operator_seconds[0] < m.tv_seconds[0]);
        assert!(m.tv_peak_bytes.unwrap() > 0 && m.estimate_bytes > 0);
        assert!(m.refused.is_none());
    }

    #[test]
    fn the_plot_marks_every_measured_point() {
        let rows = vec![
            Row::of(&spec(1.0, 1, 39), &measured(2.0), String::new()),
            Row::of(&spec(4.0, 1, 39), &measured(8.0), String::new()),
            Row::of(&spec(1.0, 1, 15), &measured(1.0), String::new()),
        ];
        let fig = plot(&rows).unwrap();
        assert_eq!(fig.layout.plots.len(), 3);
        // Time panel: TV, pair, PSF at two sizes; memory: peak and estimate at two sizes;
        // kernels: TV and pair at two kernels of 1 MP.
        let per_panel = |i: usize| fig.layout.points.iter().filter(|p| p.0 == i).count();
        assert_eq!((per_panel(0), per_panel(1), per_panel(2)), (6, 4, 4));
        for (i, _, p) in &fig.layout.points {
            assert!(fig.layout.plots[*i].grown(6).contains(*p), "{p:?}");
        }
    }
}
