//! `svdeblur bench service`: one large capture through the running service, as a ground
//! station sends it, with the server's own memory. It exists to check, at the frame sizes of
//! airborne cameras (20 MP by default), what `bench scale` measures inside one process against
//! what a station sees: the upload, the job's queue and run, the download, the job's
//! `expectedSeconds` against its actual run, and the server's peak resident memory.
//!
//! The capture is `bench scale`'s synthetic one (gray, 16-bit, blurred by the gentle vibrating
//! roll with kernels of about [`scaling::MAIN_KERNEL`] px), built and written to files by a
//! child process of this binary (`bench scale-child` with `export_capture`). The server is this
//! binary's `serve` on a loopback port with its SQLite store and blobs in a temporary folder
//! ([`LocalServer`]); the station is the project's client ([`crate::client::Client`]: the
//! calibration and capture uploads, a `restore-tv` job with `quality` `balanced`, polling until
//! it is final, the download of its results and provenance). The server's peak resident memory
//! (`VmHWM` of its `/proc/PID/status`) is reset before each phase, so each phase's peak is its
//! own. Writes `service-bench.json` and `service-bench.md` to `--out`, with the machine and its
//! load before and after.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};

use crate::accuracy::metrics::PeakMemory;
use crate::accuracy::report::Machine;
use crate::client::{Backoff, Client};
use crate::pipeline::budget;
use crate::presets::Quality;
use crate::progress::NoProgress;
use crate::scaling::{self, Spec};
use crate::service::local::LocalServer;
use crate::{Error, Result};

pub const JSON: &str = "service-bench.json";
pub const PAGE: &str = "service-bench.md";
/// The frame of the full run, in megapixels.
pub const FULL_MP: f64 = 20.0;
/// The frame of `--quick`.
pub const QUICK_MP: f64 = 1.0;
/// The process the job runs and its preset: the default restoration.
pub const PROCESS: &str = "restore-tv";
pub const QUALITY: Quality = Quality::Balanced;
/// The longest a request's link may stay silent (a 20 MP upload is answered once stored).
const LINK_TIMEOUT: Duration = Duration::from_secs(600);

/// What to run.
#[derive(Debug, Clone)]
pub struct Settings {
    pub out: PathBuf,
    pub quick: bool,
    /// The frame in megapixels; `None`: [`FULL_MP`], or [`QUICK_MP`] with `quick`.
    pub megapixels: Option<f64>,
}

impl Settings {
    pub fn megapixels(&self) -> f64 {
        self.megapixels
            .unwrap_or(if self.quick { QUICK_MP } else { FULL_MP })
    }
}

/// The capture uploaded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureInfo {
    pub megapixels: f64,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub bits: u32,
    /// The kernel size the motion was scaled for, and what the PSF stage made of it.
    pub kernel_target: usize,
    pub kernel: usize,
    pub image_bytes: u64,
    pub psd_bytes: u64,
    /// Seconds the child took to build and write it (not part of the service's time).
    pub build_seconds: f64,
}

/// One phase's wall time, bytes moved and the server's peak resident memory during it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Phase {
    pub seconds: f64,
    pub bytes: u64,
    pub server_peak_bytes: u64,
}

/// The job: its expected time against what it took.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub process: String,
    pub quality: String,
    /// The job status's `expectedSeconds`.
    pub expected_seconds: f64,
    /// From `created` to `started`, and from `started` to `finished` (the server's clock).
    pub queue_seconds: f64,
    pub run_seconds: f64,
    /// `expected_seconds / run_seconds - 1`.
    pub expected_error: f64,
    /// From the execute request to the client's seeing it final (it polls every 250 ms).
    pub client_seconds: f64,
    /// The PSF grid (points per side), the TV solver's operator pairs and the time inside
    /// them (the provenance's solver timing `solver_operator`).
    pub grid: usize,
    pub operator_pairs: usize,
    #[serde(default)]
    pub operator_seconds: f64,
    /// The run's steps from its provenance (`load_s`, `psf_s`, `restore_write_s`, `store_s`,
    /// ...), seconds.
    pub timings_s: BTreeMap<String, f64>,
    /// The restoration's own stages from its report (the provenance's `solver.timings`),
    /// seconds.
    pub solver_timings_s: BTreeMap<String, f64>,
    /// The memory budget's estimate of the restoration (`pipeline::budget`), for the
    /// capture's kernel on `bench scale`'s 15 x 15 grid ([`scaling::estimate_for`]; the job
    /// chooses its grid from the blur, `grid`).
    pub estimate_bytes: u64,
    pub server_peak_bytes: u64,
}

/// The whole report (`service-bench.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub command: String,
    pub quick: bool,
    pub machine: MachineInfo,
    pub capture: CaptureInfo,
    /// The server's resident memory once started, before any request.
    pub server_idle_bytes: u64,
    /// Whether the server's peak could be reset before each phase (else each phase's peak is
    /// the peak so far).
    pub peak_reset: bool,
    /// The calibration and capture uploads.
    pub upload: Phase,
    pub job: Job,
    /// The results and provenance.
    pub download: Phase,
    /// The largest of the phases' peaks: the server's peak resident memory over the run.
    pub server_peak_bytes: u64,
    pub seconds: f64,
}

/// The machine and its load.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MachineInfo {
    pub cpu: String,
    pub cores: usize,
    pub memory_gib: f64,
    pub git_commit: String,
    pub crate_version: String,
    /// `/proc/loadavg`'s 1, 5 and 15 minute averages before and after the run.
    pub load_before: [f64; 3],
    pub load_after: [f64; 3],
}

/// Checks the settings before any work: the frame's size, that the server's image limit and
/// memory budget take it, and the output folder.
pub fn check(settings: &Settings) -> std::result::Result<Spec, Error> {
    let mp = settings.megapixels();
    let spec = spec_for(mp).map_err(|m| Error::input("command line", "--megapixels", m))?;
    // The server is started with its default image limits.
    let limits = crate::io::image::ImageLimits::default();
    if (spec.width * spec.height) as u64 > limits.max_pixels
        || spec.width.max(spec.height) > limits.max_side as usize
    {
        return Err(Error::input(
            "command line",
            "--megapixels",
            format!(
                "a {} x {} frame is over the server's image limit ({} pixels, {} per side)",
                spec.width, spec.height, limits.max_pixels, limits.max_side
            ),
        ));
    }
    let estimate = scaling::estimate_for(&spec);
    budget::check(
        estimate,
        crate::pipeline::DEFAULT_GRID,
        spec.kernel,
        budget::max_memory_bytes(),
    )
    .map_err(|e| Error::input("command line", "--megapixels", e.message))?;
    crate::pipeline::outputs::check_dir(&settings.out)
        .map_err(|m| Error::input("command line", "--out", m))?;
    Ok(spec)
}

/// The child's configuration for a gray frame of `mp` megapixels.
fn spec_for(mp: f64) -> std::result::Result<Spec, String> {
    let text = mp.to_string();
    let sizes = scaling::parse_sizes(&text)?;
    let (width, height) = scaling::frame_for(sizes[0]);
    Ok(Spec {
        megapixels: mp,
        width,
        height,
        channels: 1,
        kernel: scaling::MAIN_KERNEL,
        repeats: 1,
        run_tv: false,
        export_grid: None,
        export_capture: None,
    })
}

fn io_error(path: &Path, e: std::io::Error) -> Error {
    Error::io(format!("writing {}", path.display()), e)
}

fn file_size(path: &Path) -> u64 {
    std::fs::metadata(path).map_or(0, |m| m.len())
}

/// Runs the benchmark (see the module documentation) and writes its files.
pub fn run(settings: &Settings, command: String) -> Result<Report> {
    let started = Instant::now();
    let mut spec = check(settings)?;
    let binary =
        std::env::current_exe().map_err(|e| Error::io("finding this program's binary", e))?;
    let machine = Machine::detect();
    let load_before = crate::scale_out::load();
    let staging = tempfile::tempdir().map_err(|e| Error::io("creating a temporary folder", e))?;
    let capture_dir = staging.path().join("capture");
    spec.export_capture = Some(capture_dir.clone());
    eprintln!(
        "building the {} x {} 16-bit gray capture (k ~ {}) in a child process",
        spec.width, spec.height, spec.kernel
    );
    let t = Instant::now();
    let built = scaling::run_in_child(&binary, &spec)
        .map_err(|m| Error::service("building the capture", m))?;
    if let Some(refused) = built.refused {
        return Err(Error::service("building the capture", refused));
    }
    let (calibration, files) = scaling::capture_files(&capture_dir);
    let capture = CaptureInfo {
        megapixels: (spec.width * spec.height) as f64 / 1e6,
        width: spec.width,
        height: spec.height,
        channels: 1,
        bits: 16,
        kernel_target: spec.kernel,
        kernel: built.k,
        image_bytes: file_size(&files.image),
        psd_bytes: file_size(&files.psd),
        build_seconds: t.elapsed().as_secs_f64(),
    };
    eprintln!(
        "  {:.1} MB image, {:.1} MB PSD stream in {:.1} s",
        capture.image_bytes as f64 / 1e6,
        capture.psd_bytes as f64 / 1e6,
        capture.build_seconds
    );

    let mut server = LocalServer::start(&binary, &["--workers", "1"])?;
    let pid = server.pid().to_string();
    // Give the server a moment to settle before its idle size is read.
    std::thread::sleep(Duration::from_millis(300));
    let server_idle_bytes = PeakMemory::resident_bytes_of(&pid).unwrap_or(0);
    let client = Client::new(
        &server.address,
        None,
        Backoff {
            timeout: LINK_TIMEOUT,
            ..Backoff::default()
        },
    )?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))?;
    let results_dir = staging.path().join("results");
    let mut peak_reset = true;
    let mut phase_start = || {
        peak_reset &= PeakMemory::reset_process(&pid);
        Instant::now()
    };
    let peak = || PeakMemory::peak_bytes_of(&pid).unwrap_or(0);

    eprintln!(
        "uploading the calibration and the capture to {}",
        server.address
    );
    let t = phase_start();
    let capture_id = runtime.block_on(async {
        let calibration_id = client
            .calibration(&calibration.display().to_string())
            .await?;
        client.upload(&files, &calibration_id).await
    })?;
    let upload = Phase {
        seconds: t.elapsed().as_secs_f64(),
        bytes: capture.image_bytes
            + capture.psd_bytes
            + file_size(&calibration)
            + files.capture.as_deref().map_or(0, file_size),
        server_peak_bytes: peak(),
    };
    eprintln!("  {:.2} s", upload.seconds);

    eprintln!("running {PROCESS} with quality {}", QUALITY.as_str());
    let t = phase_start();
    let status = runtime.block_on(async {
        let mut inputs = Map::new();
        inputs.insert("quality".into(), json!(QUALITY.as_str()));
        let job = client.execute(PROCESS, &capture_id, inputs).await?;
        client.wait(&job, &NoProgress).await
    })?;
    let client_seconds = t.elapsed().as_secs_f64();
    let job_peak = peak();
    let job_id = status["jobID"].as_str().unwrap_or_default().to_string();

    eprintln!("downloading the results");
    let t = phase_start();
    let written = runtime.block_on(client.fetch(&job_id, &results_dir))?;
    let download = Phase {
        seconds: t.elapsed().as_secs_f64(),
        bytes: written.iter().map(|p| file_size(p)).sum(),
        server_peak_bytes: peak(),
    };
    let stopped = server.terminate();
    let provenance: Value = std::fs::read_to_string(results_dir.join("provenance.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null);
    let job = job_of(
        &status,
        &provenance,
        client_seconds,
        scaling::estimate_for(&spec).total(),
        job_peak,
    )?;
    if !stopped.unwrap_or(false) {
        eprintln!(
            "the server did not stop cleanly; its log:\n{}",
            server.log()
        );
    }
    let server_peak_bytes = [
        server_idle_bytes,
        upload.server_peak_bytes,
        job.server_peak_bytes,
        download.server_peak_bytes,
    ]
    .into_iter()
    .max()
    .unwrap_or(0);
    let report = Report {
        command,
        quick: settings.quick,
        machine: MachineInfo {
            cpu: machine.cpu,
            cores: machine.cores,
            memory_gib: machine.memory_gib,
            git_commit: machine.git_commit,
            crate_version: machine.crate_version,
            load_before,
            load_after: crate::scale_out::load(),
        },
        capture,
        server_idle_bytes,
        peak_reset,
        upload,
        job,
        download,
        server_peak_bytes,
        seconds: started.elapsed().as_secs_f64(),
    };
    write(&settings.out, &report)?;
    let page = markdown(&report);
    println!("{page}");
    eprintln!(
        "wrote {} and {}",
        settings.out.join(PAGE).display(),
        settings.out.join(JSON).display()
    );
    Ok(report)
}

/// The job's figures from its final status and its provenance.
fn job_of(
    status: &Value,
    provenance: &Value,
    client_seconds: f64,
    estimate_bytes: u64,
    server_peak_bytes: u64,
) -> Result<Job> {
    let what = "the job's status";
    let instant = |field: &str| {
        crate::scale_out::instant_ms(status, field)
            .ok_or_else(|| Error::service(what, format!("no '{field}' instant: {status}")))
    };
    let (created, started, finished) = (
        instant("created")?,
        instant("started")?,
        instant("finished")?,
    );
    let expected_seconds = status["expectedSeconds"]
        .as_f64()
        .ok_or_else(|| Error::service(what, format!("no expectedSeconds: {status}")))?;
    let run_seconds = (finished - started) / 1000.0;
    let timings_s = provenance["timings_s"]
        .as_object()
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_f64()?)))
                .collect()
        })
        .unwrap_or_default();
    let solver_timings_s: BTreeMap<String, f64> = provenance["solver"]["timings"]
        .as_array()
        .map(|stages| {
            stages
                .iter()
                .filter_map(|t| Some((t["stage"].as_str()?.to_string(), t["seconds"].as_f64()?)))
                .collect()
        })
        .unwrap_or_default();
    Ok(Job {
        process: PROCESS.into(),
        quality: status["quality"].as_str().unwrap_or_default().to_string(),
        expected_seconds,
        queue_seconds: (started - created) / 1000.0,
        run_seconds,
        expected_error: expected_seconds / run_seconds.max(1e-3) - 1.0,
        client_seconds,
        grid: provenance["psf_grid"]["gx"].as_u64().unwrap_or(0) as usize,
        operator_pairs: provenance["solver"]["operator_pairs"].as_u64().unwrap_or(0) as usize,
        operator_seconds: solver_timings_s
            .get(crate::pipeline::SOLVER_OPERATOR_STAGE)
            .copied()
            .unwrap_or(0.0),
        timings_s,
        solver_timings_s,
        estimate_bytes,
        server_peak_bytes,
    })
}

/// Writes [`JSON`] and [`PAGE`] into `dir`.
pub fn write(dir: &Path, report: &Report) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| io_error(dir, e))?;
    let json_path = dir.join(JSON);
    let text = serde_json::to_string_pretty(report).expect("the report serialises") + "\n";
    std::fs::write(&json_path, text).map_err(|e| io_error(&json_path, e))?;
    let page = dir.join(PAGE);
    std::fs::write(&page, markdown(report)).map_err(|e| io_error(&page, e))
}

/// `name 1.23 s, ...`.
fn seconds_list(m: &BTreeMap<String, f64>) -> String {
    m.iter()
        .map(|(k, v)| format!("{k} {v:.2} s"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn megabytes(bytes: u64) -> String {
    format!("{:.0} MB", bytes as f64 / 1e6)
}

/// The report page.
pub fn markdown(r: &Report) -> String {
    let m = &r.machine;
    let c = &r.capture;
    let j = &r.job;
    let mut out = String::new();
    let load = |l: [f64; 3]| format!("{:.2} {:.2} {:.2}", l[0], l[1], l[2]);
    let _ = writeln!(
        out,
        "# One {} MP capture through the service\n\n\
         `{}` (`svdeblur bench service`; {} in {:.0} s). A {} x {} 16-bit gray capture \
         (`bench scale`'s synthetic starfield, blurred by a gentle vibrating roll, kernels of \
         {k} x {k}; {} image, {} PSD stream), uploaded to `svdeblur serve` (one worker, SQLite \
         store and blobs in a temporary folder, loopback) by the project's client, a \
         `{}` job with `quality` `{}` run, and its results downloaded. The server's peak \
         resident memory (`VmHWM`) is {}.\n",
        crate::charts::number((c.megapixels * 10.0).round() / 10.0),
        r.command,
        if r.quick {
            "the reduced run"
        } else {
            "the full run"
        },
        r.seconds,
        c.width,
        c.height,
        megabytes(c.image_bytes),
        megabytes(c.psd_bytes),
        j.process,
        j.quality,
        if r.peak_reset {
            "reset before each phase, so each phase's peak is its own"
        } else {
            "the peak so far at the end of each phase (it could not be reset)"
        },
        k = c.kernel,
    );
    let _ = writeln!(
        out,
        "Machine: {} ({} threads), {:.0} GiB RAM; load average (1, 5, 15 min) {} before, {} \
         after: the machine is shared, so times are inflated by the load. Commit `{}` \
         (svdeblur {}).\n",
        m.cpu,
        m.cores,
        m.memory_gib,
        load(m.load_before),
        load(m.load_after),
        m.git_commit,
        m.crate_version,
    );
    let _ = writeln!(
        out,
        "| phase | wall time | bytes | server peak memory |\n|---|---:|---:|---:|\n\
         | server idle, after start | | | {} |\n\
         | upload (calibration + capture) | {:.2} s | {} | {} |\n\
         | job: queued (created to started) | {:.2} s | | |\n\
         | job: run (started to finished) | {:.2} s | | {} |\n\
         | job: execute request to final, as the client saw it | {:.2} s | | |\n\
         | download (results + provenance) | {:.2} s | {} | {} |\n",
        megabytes(r.server_idle_bytes),
        r.upload.seconds,
        megabytes(r.upload.bytes),
        megabytes(r.upload.server_peak_bytes),
        j.queue_seconds,
        j.run_seconds,
        megabytes(j.server_peak_bytes),
        j.client_seconds,
        r.download.seconds,
        megabytes(r.download.bytes),
        megabytes(r.download.server_peak_bytes),
    );
    let _ = writeln!(
        out,
        "Expected time: the job's `expectedSeconds` {:.1} s against its run of {:.1} s: {:+.1} %. \
         The run: {} x {} PSF grid, {} operator pairs taking {:.1} s; its steps (provenance `timings_s`): {}; \
         the restoration's stages: {}. \
         The memory budget's estimate of the restoration: {}; the server's peak over the run: \
         {}.",
        j.expected_seconds,
        j.run_seconds,
        100.0 * j.expected_error,
        j.grid,
        j.grid,
        j.operator_pairs,
        j.operator_seconds,
        seconds_list(&j.timings_s),
        seconds_list(&j.solver_timings_s),
        megabytes(j.estimate_bytes),
        megabytes(r.server_peak_bytes),
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_sizes_are_refused_before_any_work() {
        let out = tempfile::tempdir().unwrap();
        // 900 MP is within the memory budget (tiled) but over the server's image limit.
        for bad in [0.0, -1.0, f64::NAN, 1e9, 900.0] {
            let settings = Settings {
                out: out.path().join("x"),
                quick: false,
                megapixels: Some(bad),
            };
            let e = check(&settings).unwrap_err().to_string();
            assert!(e.contains("--megapixels"), "{bad}: {e}");
        }
        let quick = Settings {
            out: out.path().join("x"),
            quick: true,
            megapixels: None,
        };
        let spec = check(&quick).unwrap();
        assert_eq!((spec.width, spec.height, spec.channels), (1000, 1000, 1));
        assert!(!out.path().join("x").exists());
    }
}
