//! The command line: one subcommand per job the engine does. Each subcommand parses its files
//! with the shared readers in `io::formats`, takes its choices as the service's processes do
//! (`pipeline::choices`: the same names, presets and bounds) and calls `pipeline`, ending in the
//! same outputs step, so the CLI and the service give the same results. Errors print the file,
//! line or field and exit non-zero, before any work when the command line is at fault.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

use crate::io::formats::{self, Capture};
use crate::io::image::{self, ImageLimits, SampleDepth};
use crate::operator::Boundary;
use crate::pipeline::choices::{Choices, Invalid, PsfChoices, RestoreChoices};
use crate::pipeline::outputs::{self, Destination};
use crate::pipeline::{self, Measurements};
use crate::progress::{BarProgress, CancelFlag, SubProgress};
use crate::{Error, Result};

#[derive(Parser)]
#[command(
    name = "svdeblur",
    version,
    about = "Restore images blurred by spatially-variant platform motion, from PSD streams"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Compute the spatially-variant PSF grid from a PSD stream and calibration.
    Psf(PsfArgs),
    /// Restore a blurred image from its PSD stream and calibration (TV or Richardson-Lucy).
    Restore(RestoreArgs),
    /// Apply the blur of a PSF grid to a sharp image (the forward model H, Eq. 15).
    Blur(BlurArgs),
    /// Run the restoration service (HTTP API, job queue, workers).
    Serve(crate::service::config::ServeArgs),
    /// Manage the service's station tokens.
    Token {
        #[command(subcommand)]
        action: TokenCommand,
    },
    /// Simulate a scene file (blurred.png, truth.png, psd.csv, calibration.json, capture.json,
    /// manifest.json), or run a study (`simulate tracking-study --out DIR`).
    Simulate(SimulateArgs),
    /// Talk to a running service as a ground station: upload, run, wait, download.
    Client {
        #[command(subcommand)]
        action: ClientCommand,
    },
    /// Simulate the example natural-image scene and restore it through an in-process service,
    /// exactly as a client would; writes blurred | restored | truth side by side.
    Demo {
        /// Output directory (the simulation, the results, demo.png, the service's data).
        #[arg(long, default_value = "demo")]
        out: PathBuf,
    },
    /// Benchmarks of the engine as a whole.
    Bench {
        #[command(subcommand)]
        action: BenchCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// What accuracy costs in time: simulates the reference scenes, restores them under the
    /// paper's Table 2 configurations and sweeps of grid size, iterations, lambda, composition
    /// and model; writes accuracy-vs-time.{md,csv,json,png} and accuracy-vs-time-psf-cost.csv
    /// (`--out docs` regenerates docs/accuracy-vs-time.md).
    Accuracy {
        /// The reduced sweep (under 2 minutes on 2 cores) instead of the full one.
        #[arg(long)]
        quick: bool,
        /// Scene files to run instead of the built-in reference scenes
        /// (examples/scenes/accuracy/{natural,starfield}.toml); paths inside a scene file are
        /// resolved against its folder.
        #[arg(long = "scene")]
        scenes: Vec<PathBuf>,
        /// Output directory.
        #[arg(long, default_value = "accuracy")]
        out: PathBuf,
        /// Run nothing: re-draw OUT/accuracy-vs-time.png from the results in
        /// OUT/accuracy-vs-time.json (`--out docs --replot` for the committed run).
        #[arg(long, conflicts_with_all = ["quick", "scenes"])]
        replot: bool,
    },
    /// The scale-out path on this machine: a throwaway PostgreSQL server, two API nodes and
    /// `--workers` worker nodes of this binary; measures claim throughput (with the database
    /// statements per job), polling latency over both API nodes while the workers compute,
    /// event delivery latency and result sizes; writes scale-out.{json,md}.
    ScaleOut {
        /// Worker nodes (each runs one job at a time).
        #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u64).range(1..=16))]
        workers: u64,
        /// Reduced counts (under a minute) instead of the full run.
        #[arg(long)]
        quick: bool,
        /// Output directory.
        #[arg(long, default_value = "scale-out")]
        out: PathBuf,
    },
    /// What the cost grows with, from 1 to 100 MP: synthetic gray and RGB captures blurred by
    /// a vibrating roll; times the PSF stage, one operator pair and the default TV restoration
    /// with each configuration's peak memory (each in a child process), at several kernel
    /// sizes on the small frames, with the PyLops peer at 4 MP; frames over the memory limit
    /// are recorded as refused. Writes scaling.{md,csv,png} (`--out docs` regenerates
    /// docs/scaling.md).
    Scale {
        /// 1 and 4 MP, one kernel, one run of each stage, no peer (about 2 minutes).
        #[arg(long)]
        quick: bool,
        /// Frame sizes in megapixels, comma-separated (default 1,4,16,20,100).
        #[arg(long)]
        sizes: Option<String>,
        /// Leave out frames larger than this many megapixels.
        #[arg(long)]
        max_mp: Option<f64>,
        /// Kernel sizes for every frame, comma-separated (default 15,39,101 up to 4 MP and 39
        /// above).
        #[arg(long)]
        kernels: Option<String>,
        /// Runs of each stage (default 3 up to 4 MP, 1 above; the median is reported).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=20))]
        repeats: Option<u64>,
        /// A TV restoration predicted to take longer than this many seconds (from the same
        /// kernel's largest measured frame) is recorded as not run.
        #[arg(long, default_value_t = crate::scaling::DEFAULT_TV_BUDGET_S)]
        tv_budget_s: f64,
        /// Do not run the PyLops peer.
        #[arg(long)]
        no_peer: bool,
        /// Output directory.
        #[arg(long, default_value = "docs")]
        out: PathBuf,
    },
    /// One large capture through the service, as a station sends it: a 20 MP 16-bit gray
    /// capture (`bench scale`'s, built in a child) uploaded to `svdeblur serve` started on a
    /// loopback port (SQLite store in a temporary folder), a `restore-tv` job with `quality`
    /// balanced, its results downloaded; times each phase, compares the job's expectedSeconds
    /// with its run and reads the server's peak resident memory. Writes
    /// service-bench.{md,json}.
    Service {
        /// A 1 MP capture (well under a minute) instead of 20 MP.
        #[arg(long)]
        quick: bool,
        /// The capture's size in megapixels (a square frame), instead of 20 (or 1 with
        /// `--quick`).
        #[arg(long)]
        megapixels: Option<f64>,
        /// Output directory.
        #[arg(long, default_value = "service-bench")]
        out: PathBuf,
    },
    /// One configuration of `bench scale`, in this process: its JSON measurement on stdout.
    #[command(hide = true)]
    ScaleChild {
        #[arg(long)]
        spec: String,
    },
}

/// Where the service is and how to reach it.
#[derive(Args)]
struct ServerArgs {
    /// The service's base URL.
    #[arg(long, env = "SVDEBLUR_SERVER", default_value = "http://127.0.0.1:8080")]
    server: String,
    /// Station bearer token (from `svdeblur token create`); none for an open loopback service.
    #[arg(long, env = "SVDEBLUR_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Attempts per request on connection errors and 502/503/504 (exponential backoff).
    #[arg(long, default_value_t = crate::client::Backoff::default().attempts)]
    attempts: u32,
    /// Seconds the link may stay silent (waiting for an answer, an upload included, or for the
    /// next piece of one) before the attempt fails and is retried.
    #[arg(long, env = "SVDEBLUR_TIMEOUT_SECONDS", value_parser = clap::value_parser!(u64).range(1..),
        default_value_t = crate::client::Backoff::default().timeout.as_secs())]
    timeout_seconds: u64,
}

impl ServerArgs {
    fn client(&self) -> Result<crate::client::Client> {
        crate::client::Client::new(
            &self.server,
            self.token.clone(),
            crate::client::Backoff {
                attempts: self.attempts,
                timeout: std::time::Duration::from_secs(self.timeout_seconds),
                ..Default::default()
            },
        )
    }
}

#[derive(Subcommand)]
enum ClientCommand {
    /// Exit 0 when the service answers `GET /healthz` (the Docker HEALTHCHECK).
    Health {
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Store (or reuse) the calibration, upload the capture, start a job; with --wait or --out,
    /// wait for it with a progress bar and download its results and provenance.
    Submit(SubmitArgs),
    /// Print a job's status (JSON).
    Status {
        job: String,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Download a successful job's results and provenance.
    Fetch {
        job: String,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        server: ServerArgs,
    },
}

#[derive(Args)]
struct SubmitArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Blurred image (PNG or TIFF).
    #[arg(long)]
    image: PathBuf,
    /// PSD stream (CSV).
    #[arg(long)]
    psd: PathBuf,
    /// Calibration JSON file (stored first), or the id of a stored calibration (reused).
    #[arg(long)]
    calibration: String,
    /// Capture metadata with the exposure window (JSON); default: the whole stream.
    #[arg(long)]
    capture: Option<PathBuf>,
    /// Process to run (`GET /processes` lists them).
    #[arg(long, default_value = "restore-tv")]
    process: String,
    /// Extra process inputs as a JSON object, e.g. '{"grid": 5}'.
    #[arg(long)]
    inputs: Option<String>,
    /// Wait until the job is final.
    #[arg(long)]
    wait: bool,
    /// Wait, then download the results and provenance into this directory.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Subcommand)]
enum TokenCommand {
    /// Store a token chosen by the operator (e.g. from a deployment's environment) for a
    /// station; adding it again changes nothing.
    Add {
        /// Station name.
        #[arg(long)]
        station: String,
        /// The token (at least 32 characters, e.g. `openssl rand -hex 32`).
        #[arg(long, env = "SVDEBLUR_STATION_TOKEN", hide_env_values = true)]
        token: String,
        #[command(flatten)]
        database: crate::service::config::DatabaseArgs,
    },
    /// Create a bearer token for a ground station: printed once, only its hash is stored.
    Create {
        /// Station name (its captures and jobs are visible to its tokens only).
        #[arg(long)]
        station: String,
        #[command(flatten)]
        database: crate::service::config::DatabaseArgs,
    },
    /// Delete every token of a station: a running server refuses them from the next request.
    Revoke {
        /// Station name.
        #[arg(long)]
        station: String,
        #[command(flatten)]
        database: crate::service::config::DatabaseArgs,
    },
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct SimulateArgs {
    #[command(subcommand)]
    study: Option<SimulateStudy>,
    /// Scene file (TOML; see docs/scene-format.md).
    #[arg(required = true)]
    scene: Option<PathBuf>,
    /// Output directory.
    #[arg(long, required = true)]
    out: Option<PathBuf>,
}

#[derive(Subcommand)]
enum SimulateStudy {
    /// PSD tracking error against background level and the skew toward the sensor centre
    /// (paper Fig. 4 and 5): tracking_study.csv, tracking_paths.csv, tracking_study.png.
    TrackingStudy {
        #[arg(long)]
        out: PathBuf,
    },
}

/// The inputs every PSF-based command reads.
#[derive(Args, Clone)]
pub struct MeasurementArgs {
    /// PSD sample stream (CSV: t, <id>.x, <id>.y[, <id>.sum] or <id>.i1..i4).
    #[arg(long)]
    pub psd: PathBuf,
    /// Rig calibration record (JSON).
    #[arg(long)]
    pub calibration: PathBuf,
    /// Capture metadata with the exposure window (JSON); default: the whole stream.
    #[arg(long)]
    pub capture: Option<PathBuf>,
    /// How far (seconds) the exposure window may overhang the stream's first or last sample,
    /// for a capture that gives no `window_tolerance_s`; default 1.5 median sample periods.
    #[arg(long, value_parser = parse_tolerance)]
    pub window_tolerance_s: Option<f64>,
}

/// A window tolerance from the command line: finite seconds >= 0.
pub fn parse_tolerance(text: &str) -> std::result::Result<f64, String> {
    let v: f64 = text
        .parse()
        .map_err(|_| format!("'{text}' is not a number of seconds"))?;
    crate::sensor::window::check_tolerance(v)
}

impl MeasurementArgs {
    pub fn load(&self) -> Result<Measurements> {
        let calibration = formats::read_calibration_file(&self.calibration)?;
        self.load_with(calibration)
    }

    /// [`Self::load`] with the calibration already read (to check the run against it first).
    pub fn load_with(&self, calibration: crate::sensor::Calibration) -> Result<Measurements> {
        let stream = formats::read_psd_csv_file(&self.psd, &calibration)?;
        let capture = match &self.capture {
            Some(p) => formats::read_capture_file(p)?,
            None => Capture::default(),
        };
        Ok(Measurements {
            stream,
            calibration,
            capture,
            window_tolerance_s: self.window_tolerance_s,
        })
    }
}

/// A choice the command line cannot use: an error naming its flag.
fn invalid_flag(e: Invalid) -> Error {
    // The input's name as a flag: `psf_tolerance` is `--psf-tolerance`.
    Error::input(
        "command line",
        format!("--{}", e.field.replace('_', "-")),
        e.message,
    )
}

/// An error naming the flag `flag` (with its dashes).
fn flag_error(flag: &str, message: String) -> Error {
    Error::input("command line", flag, message)
}

/// Refuses, before any work, an image output `path` (`flag`) no writer can write at `depth`
/// or whose folder is missing or not writable.
fn check_image_out(flag: &str, path: &std::path::Path, depth: Option<SampleDepth>) -> Result<()> {
    image::check_writable_as(path, depth).map_err(|m| flag_error(flag, m))?;
    outputs::check_file(path).map_err(|m| flag_error(flag, m))
}

/// Refuses, before any work, a file output `path` (`flag`) that cannot be written.
fn check_file_out(flag: &str, path: &std::path::Path) -> Result<()> {
    outputs::check_file(path).map_err(|m| flag_error(flag, m))
}

/// Refuses, before any work, an output folder (`flag`) that cannot be created or written.
fn check_dir_out(flag: &str, dir: &std::path::Path) -> Result<()> {
    outputs::check_dir(dir).map_err(|m| flag_error(flag, m))
}

/// Refuses, before the PSD stream is read, a run whose memory estimate is over the limit
/// (`pipeline::budget`), naming the flag that drives it.
fn check_budget(
    calibration: &crate::sensor::Calibration,
    channels: usize,
    grid: usize,
    restore: Option<&pipeline::RestoreOptions>,
) -> Result<()> {
    let (w, h) = (
        calibration.image.width as usize,
        calibration.image.height as usize,
    );
    pipeline::budget::check_frame(w, h, channels, grid, restore)
        .map_err(|e| flag_error(&format!("--{}", e.field), e.message))
}

/// The word a person types for a choice (its clap and serde name: `tv`, `lr-pixel`).
fn flag_name<T: clap::ValueEnum>(value: &T) -> String {
    value
        .to_possible_value()
        .map(|v| v.get_name().to_string())
        .unwrap_or_default()
}

/// The word a report uses for a value (its serde name: `affine`, `sum`).
fn serde_name<T: serde::Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(_) => String::new(),
    }
}

#[derive(Args)]
struct PsfArgs {
    #[command(flatten)]
    measurements: MeasurementArgs,
    #[command(flatten)]
    psf: PsfChoices,
    /// Blurred image: sets the frame size check and is the background of the overlay PNG.
    #[arg(long)]
    image: Option<PathBuf>,
    /// Output directory (psf_grid.npy, psf_grid.json, psf_overlay.png with --image).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct RestoreArgs {
    #[command(flatten)]
    measurements: MeasurementArgs,
    #[command(flatten)]
    psf: PsfChoices,
    /// Blurred image (PNG or TIFF, gray or RGB, 8/16-bit or float TIFF).
    #[arg(long)]
    image: PathBuf,
    /// Restoration method (default tv).
    #[arg(long, value_enum)]
    method: Option<pipeline::Method>,
    /// A measured point of the accuracy-vs-time front (docs/accuracy-vs-time.md): sets the
    /// method, grid and iterations.
    #[arg(long, value_enum, conflicts_with_all = ["method", "grid", "iterations"])]
    quality: Option<crate::presets::Quality>,
    #[command(flatten)]
    restore: RestoreChoices,
    /// Restored image; the input's depth unless --depth (f32 needs a .tif path).
    #[arg(long)]
    out: PathBuf,
    /// Report (JSON): stage timings, PSF memory, iterations, residual, clipping, warnings,
    /// the PSF grid's summary and the motion report.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Also write the PSF grid (psf_grid.npy, psf_grid.json) and the overlay
    /// (psf_overlay.png) into this directory, as `psf` does.
    #[arg(long)]
    psf_grid: Option<PathBuf>,
}

#[derive(Args)]
struct BlurArgs {
    /// Sharp image (its size must match the PSF grid's frame).
    #[arg(long)]
    image: PathBuf,
    /// Directory with psf_grid.npy and psf_grid.json (as written by `psf`).
    #[arg(long)]
    psf_grid: PathBuf,
    /// Blurred image; the input's depth unless --depth (f32 needs a .tif path).
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_enum)]
    depth: Option<SampleDepth>,
}

fn run_psf(args: &PsfArgs) -> Result<()> {
    let options = Choices::for_psf(args.psf)
        .resolve()
        .map_err(invalid_flag)?
        .psf;
    check_dir_out("--out", &args.out)?;
    let img = match &args.image {
        Some(p) => Some(image::read_image(p, &ImageLimits::default())?),
        None => None,
    };
    let calibration = formats::read_calibration_file(&args.measurements.calibration)?;
    check_budget(&calibration, 1, options.least_grid(), None)?;
    let inputs = args.measurements.load_with(calibration)?;
    let (w, h) = match &img {
        Some(i) => (i.width, i.height),
        None => (
            inputs.calibration.image.width as usize,
            inputs.calibration.image.height as usize,
        ),
    };
    let bar = BarProgress::new();
    let stage = match &img {
        Some(img) => {
            pipeline::compute_psf_with_image(&inputs, img, &options, &bar, &CancelFlag::new())?
        }
        None => pipeline::compute_psf(&inputs, w, h, &options, &bar, &CancelFlag::new())?,
    };
    let run = outputs::Run {
        measurements: &inputs,
        image: img.as_ref(),
        stage: &stage,
        restoration: None,
        depth: None,
    };
    let destination = Destination {
        psf_dir: Some(args.out.clone()),
        ..Default::default()
    };
    let written = outputs::write(run, &destination, &bar)?;
    bar.finish();
    let s = stage.summary();
    let report = &stage.trajectory.report;
    eprintln!(
        "PSF grid {} x {}, kernels {k} x {k}, {:.1} kB, max extent {:.1} px, {} dwell points, {:.3} s",
        s.gx,
        s.gy,
        s.memory_bytes as f64 / 1000.0,
        s.max_extent_px,
        stage.dwell.len(),
        stage.seconds,
        k = s.k
    );
    print_grid_choice(&stage.choice);
    print_motion(report, inputs.stream.channels.len());
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    print_written(&written);
    Ok(())
}

/// How the grid was chosen, in words: its interpolation error, and for a tolerance the grids
/// measured on the way.
fn print_grid_choice(choice: &crate::psf::refine::GridChoice) {
    let e = &choice.error;
    let chosen = match choice.tolerance {
        None => format!("grid {g} x {g} as given", g = e.grid),
        Some(t) => format!(
            "grid {g} x {g} chosen for the PSF tolerance {t} ({}; grids measured: {})",
            if choice.met {
                "met"
            } else {
                "not met: the largest grid allowed"
            },
            choice
                .tried
                .iter()
                .map(|t| t.grid.to_string())
                .collect::<Vec<_>>()
                .join(", "),
            g = e.grid
        ),
    };
    eprintln!(
        "{chosen}: interpolation misplaces at most {:.4} (mean {:.4}) of a PSF's weight midway between grid points, {} test points, {:.3} s",
        e.max, e.mean, e.test_points, choice.seconds
    );
}

/// The motion report in words: invalid samples, the instants fitted by each model, the
/// background of each PSD.
fn print_motion(report: &crate::motion::MotionReport, channels: usize) {
    let fits = report
        .fits
        .iter()
        .map(|(kind, n)| format!("{n} {}", serde_name(kind)))
        .collect::<Vec<_>>()
        .join(", ");
    eprintln!(
        "{} of {} samples invalid; instants fitted: {fits}; {} interpolated instants",
        report.validity.total_invalid(),
        report.validity.samples * channels,
        report.interpolated
    );
    for (id, b) in &report.background {
        if let Some(f) = b.fraction {
            eprintln!(
                "PSD '{id}': background {:.1} % of the feature's light, compensated: {}",
                100.0 * f,
                serde_name(&b.method)
            );
        }
    }
}

/// Where each output file went.
fn print_written(written: &outputs::Written) {
    for (file, path) in &written.files {
        eprintln!("wrote {} ({})", path.display(), file.title);
    }
}

fn run_simulate(args: &SimulateArgs) -> Result<()> {
    if let Some(SimulateStudy::TrackingStudy { out }) = &args.study {
        check_dir_out("--out", out)?;
        let study = crate::simulate::study::tracking_study();
        study.write(out)?;
        for r in &study.levels {
            eprintln!(
                "background {:>4.1} %: rms error {:7.2} um, max {:7.2} um, scale {:.4} (formula {:.4}); compensated from the sum: rms {:.2} um, max {:.2} um",
                r.background_pct,
                r.rms_error_um,
                r.max_error_um,
                r.mean_scale,
                r.predicted_scale,
                r.rms_error_compensated_um,
                r.max_error_compensated_um
            );
        }
        return Ok(());
    }
    let (Some(scene), Some(out)) = (&args.scene, &args.out) else {
        return Err(Error::input(
            "command line",
            "simulate",
            "give SCENE.toml and --out DIR, or a study",
        ));
    };
    check_dir_out("--out", out)?;
    let loaded = crate::simulate::LoadedScene::load(scene)?;
    let sim = crate::simulate::simulate(&loaded)?;
    let manifest = crate::simulate::write_outputs(&sim, out)?;
    eprintln!(
        "{} x {} frame, {} time steps, {} PSD samples x {} PSDs, blur extent {:.1}-{:.1} px, effects: [{}]",
        manifest.frame[0],
        manifest.frame[1],
        manifest.time_steps,
        manifest.samples,
        manifest.psds.len(),
        manifest.blur_extent.min_px,
        manifest.blur_extent.max_px,
        manifest
            .effects
            .iter()
            .map(|e| e.name)
            .collect::<Vec<_>>()
            .join(", ")
    );
    eprintln!(
        "{} of {} PSD samples invalid; wrote {}",
        manifest.validity.total_invalid(),
        manifest.samples * manifest.psds.len(),
        out.display()
    );
    Ok(())
}

fn run_restore(args: &RestoreArgs) -> Result<()> {
    let choices = Choices {
        method: args.method,
        quality: args.quality,
        psf: args.psf,
        restore: args.restore,
    };
    let resolved = choices.resolve().map_err(invalid_flag)?;
    // Every output is checked before anything is read or computed.
    check_image_out("--out", &args.out, resolved.depth)?;
    if let Some(report) = &args.report {
        check_file_out("--report", report)?;
    }
    if let Some(dir) = &args.psf_grid {
        check_dir_out("--psf-grid", dir)?;
    }
    let img = image::read_image(&args.image, &ImageLimits::default())?;
    if resolved.depth.is_none() {
        // The input's depth, known now.
        check_image_out("--out", &args.out, Some(img.depth))?;
    }
    let calibration = formats::read_calibration_file(&args.measurements.calibration)?;
    check_budget(
        &calibration,
        img.channels.len(),
        resolved.psf.least_grid(),
        Some(&resolved.restore),
    )?;
    let inputs = args.measurements.load_with(calibration)?;
    if let Some(p) = &resolved.preset {
        eprintln!(
            "quality {}: {} on the grid chosen for PSF tolerance {}, {} iterations; expected about {:.0} s for {} x {} x {} on the reference machine",
            p.quality.as_str(),
            p.tolerance,
            flag_name(&p.method),
            p.iterations,
            p.expected_seconds(img.width, img.height, img.channels.len()),
            img.width,
            img.height,
            img.channels.len(),
        );
    }
    let bar = BarProgress::new();
    let cancel = CancelFlag::new();
    let stage = pipeline::compute_psf_with_image(
        &inputs,
        &img,
        &resolved.psf,
        &SubProgress {
            parent: &bar,
            start: 0.0,
            span: 0.05,
        },
        &cancel,
    )?;
    let sub = SubProgress {
        parent: &bar,
        start: 0.05,
        span: 0.95,
    };
    let restored = pipeline::restore(&img, &stage, &resolved.restore, &sub, &cancel)?;
    let run = outputs::Run {
        measurements: &inputs,
        image: Some(&img),
        stage: &stage,
        restoration: Some(restored),
        depth: resolved.depth,
    };
    let destination = Destination {
        psf_dir: args.psf_grid.clone(),
        restored: Some(args.out.clone()),
        report: args.report.clone(),
    };
    let written = outputs::write(run, &destination, &bar)?;
    bar.finish();
    print_grid_choice(&stage.choice);
    let report = &written
        .report
        .as_ref()
        .expect("a restoration has a report")
        .restore;
    let total: f64 = report
        .timings
        .iter()
        .filter(|t| t.is_own())
        .map(|t| t.seconds)
        .sum();
    let samples = report.width * report.height * report.channels;
    eprintln!(
        "{}: {} iterations, {} operator pairs ({:.2} s), residual {:.4}, {} of {samples} samples ({:.2} %) clipped when written, {total:.2} s",
        flag_name(&report.method),
        report.iterations,
        report.operator_pairs,
        report.operator_seconds(),
        report.final_residual,
        report.clipped_samples,
        100.0 * report.clipped_samples as f64 / samples.max(1) as f64,
    );
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    print_written(&written);
    Ok(())
}

fn run_blur(args: &BlurArgs) -> Result<()> {
    use crate::operator::{LinearOperator, SvConv};
    check_image_out("--out", &args.out, args.depth)?;
    let img = image::read_image(&args.image, &ImageLimits::default())?;
    if args.depth.is_none() {
        check_image_out("--out", &args.out, Some(img.depth))?;
    }
    let (grid, _) = formats::read_psf_grid(&args.psf_grid)?;
    if (grid.width, grid.height) != (img.width, img.height) {
        return Err(Error::input(
            args.image.display().to_string(),
            "size",
            format!(
                "the image is {} x {} but the PSF grid is for {} x {}",
                img.width, img.height, grid.width, grid.height
            ),
        ));
    }
    let op = SvConv::new(&grid, Boundary::Frame);
    let channels = img
        .channels
        .iter()
        .map(|c| {
            let mut z = vec![0.0; op.range_len()];
            op.apply(c, &mut z);
            z
        })
        .collect();
    let out = image::Image {
        channels,
        ..img.clone()
    };
    let written = image::write_image(&out, &args.out, args.depth.unwrap_or(img.depth))?;
    let clipped = written.clipped;
    for w in img.metadata.warnings.iter().chain(&written.warnings) {
        eprintln!("warning: {w}");
    }
    eprintln!(
        "blurred {} x {} with a {} x {} grid of {k} x {k} PSFs; {clipped} samples clipped; wrote {}",
        img.width,
        img.height,
        grid.gx(),
        grid.gy(),
        args.out.display(),
        k = grid.k
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run_scale(
    quick: bool,
    sizes: Option<&str>,
    max_mp: Option<f64>,
    kernels: Option<&str>,
    repeats: Option<u64>,
    tv_budget_s: f64,
    no_peer: bool,
    out: &std::path::Path,
) -> Result<()> {
    use crate::scaling;
    let sizes = sizes
        .map(scaling::parse_sizes)
        .transpose()
        .map_err(|m| flag_error("--sizes", m))?;
    let kernels = kernels
        .map(scaling::parse_kernels)
        .transpose()
        .map_err(|m| flag_error("--kernels", m))?;
    if max_mp.is_some_and(|m| !(m.is_finite() && m > 0.0)) {
        return Err(flag_error("--max-mp", "must be a positive number".into()));
    }
    if !(tv_budget_s.is_finite() && tv_budget_s >= 0.0) {
        return Err(flag_error(
            "--tv-budget-s",
            "must be a number of seconds >= 0".into(),
        ));
    }
    check_dir_out("--out", out)?;
    let binary = std::env::current_exe()
        .map_err(|e| Error::io("finding this program's path for its child processes", e))?;
    let command = command_line();
    let settings = scaling::Settings {
        out: out.to_path_buf(),
        quick,
        sizes,
        max_mp,
        kernels,
        repeats: repeats.map(|r| r as usize),
        tv_budget_s,
        peer: !no_peer,
    };
    scaling::run(&settings, &binary, command).map(|_| ())
}

/// How this program was run, as a report states it: `svdeblur` and its arguments.
fn command_line() -> String {
    std::iter::once("svdeblur".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ")
}

fn run_scale_child(spec: &str) -> Result<()> {
    let spec: crate::scaling::Spec = serde_json::from_str(spec)
        .map_err(|e| Error::input("command line", "--spec", e.to_string()))?;
    let measured = crate::scaling::run_child(&spec)?;
    println!(
        "{}",
        serde_json::to_string(&measured).expect("a measurement serialises")
    );
    Ok(())
}

fn client_runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))
}

fn run_client(action: &ClientCommand) -> Result<()> {
    let rt = client_runtime()?;
    match action {
        ClientCommand::Health { server } => rt.block_on(server.client()?.health()),
        ClientCommand::Status { job, server } => {
            let status = rt.block_on(server.client()?.status(job))?;
            println!(
                "{}",
                serde_json::to_string_pretty(&status).expect("JSON serialises")
            );
            Ok(())
        }
        ClientCommand::Fetch { job, out, server } => {
            for f in rt.block_on(server.client()?.fetch(job, out))? {
                eprintln!("wrote {}", f.display());
            }
            Ok(())
        }
        ClientCommand::Submit(a) => {
            let inputs = match &a.inputs {
                None => serde_json::Map::new(),
                Some(text) => match serde_json::from_str(text) {
                    Ok(serde_json::Value::Object(m)) => m,
                    Ok(other) => {
                        return Err(Error::input(
                            "--inputs",
                            "value",
                            format!("must be a JSON object, not {other}"),
                        ))
                    }
                    Err(e) => return Err(Error::input("--inputs", "value", e.to_string())),
                },
            };
            let files = crate::client::CaptureFiles {
                image: a.image.clone(),
                psd: a.psd.clone(),
                capture: a.capture.clone(),
            };
            let submission = crate::client::Submission {
                calibration: &a.calibration,
                files: &files,
                process: &a.process,
                inputs,
                wait: a.wait,
                out: a.out.as_deref(),
            };
            let bar = BarProgress::new();
            let job = rt.block_on(a.server.client()?.submit(&submission, &bar));
            bar.finish();
            println!("{}", job?);
            Ok(())
        }
    }
}

/// Entry point of the binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Psf(a) => run_psf(a),
        Command::Serve(a) => crate::service::serve_command(a.clone()),
        Command::Token {
            action: TokenCommand::Create { station, database },
        } => crate::service::create_token(database, station).map(|token| println!("{token}")),
        Command::Token {
            action:
                TokenCommand::Add {
                    station,
                    token,
                    database,
                },
        } => crate::service::add_token(database, station, token),
        Command::Token {
            action: TokenCommand::Revoke { station, database },
        } => crate::service::revoke_tokens(database, station)
            .map(|n| println!("revoked {n} token(s) of station '{station}'")),
        Command::Simulate(a) => run_simulate(a),
        Command::Restore(a) => run_restore(a),
        Command::Blur(a) => run_blur(a),
        Command::Client { action } => run_client(action),
        Command::Demo { out } => crate::demo::run(out),
        Command::Bench {
            action: BenchCommand::Accuracy {
                replot: true, out, ..
            },
        } => crate::accuracy::report::replot(out).map(|()| {
            println!(
                "wrote {}",
                out.join(crate::accuracy::report::PLOT).display()
            )
        }),
        Command::Bench {
            action: BenchCommand::Accuracy {
                quick, scenes, out, ..
            },
        } => crate::accuracy::run(scenes, *quick, out).map(|_| ()),
        Command::Bench {
            action:
                BenchCommand::ScaleOut {
                    workers,
                    quick,
                    out,
                },
        } => crate::scale_out::run(&crate::scale_out::Settings {
            workers: *workers as usize,
            quick: *quick,
            out: out.clone(),
        })
        .map(|_| ()),
        Command::Bench {
            action:
                BenchCommand::Scale {
                    quick,
                    sizes,
                    max_mp,
                    kernels,
                    repeats,
                    tv_budget_s,
                    no_peer,
                    out,
                },
        } => run_scale(
            *quick,
            sizes.as_deref(),
            *max_mp,
            kernels.as_deref(),
            *repeats,
            *tv_budget_s,
            *no_peer,
            out,
        ),
        Command::Bench {
            action:
                BenchCommand::Service {
                    quick,
                    megapixels,
                    out,
                },
        } => crate::service_bench::run(
            &crate::service_bench::Settings {
                out: out.clone(),
                quick: *quick,
                megapixels: *megapixels,
            },
            command_line(),
        )
        .map(|_| ()),
        Command::Bench {
            action: BenchCommand::ScaleChild { spec },
        } => run_scale_child(spec),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
