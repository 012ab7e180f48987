//! The job queue's consumers. `workers` async tasks each claim a job from the [`Store`] (highest
//! priority, then FIFO), hand its computation to a bounded rayon pool — never the async
//! runtime's threads, so polling stays fast while every worker is busy — and meanwhile renew the
//! job's lease and copy its progress into the row twice a second. A job that no longer belongs to
//! its worker (dismissed, or taken over) has its [`CancelFlag`] set and stops within one solver
//! iteration. Errors and panics fail the job with a message; the server never dies with a job.
//!
//! Delivery is at-least-once: a job interrupted by a crash is re-queued at the next start and
//! re-run from its inputs; outputs are content-addressed, so a re-run gives the same results.
//! Outputs are hashed on the compute pool but enter the blob store only with the job's end, under
//! the shared blob lock (see [`finish_with_outputs`]); a dropped result leaves no file behind.
//! A job with a callback `subscriber` is announced when it starts and when it ends (see
//! [`callbacks`](super::callbacks)); the notifications go out in the background.
//! [`run_process`] is the one place a process id becomes pipeline calls.

use std::collections::{BTreeMap, HashMap};
use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Deserialize;
use serde_json::{json, Map, Value};
use tokio::sync::{oneshot, watch, Notify, RwLock};
use tokio::task::JoinSet;

use super::app::remove_unrecorded;
use super::blobs::{BlobStore, PendingBlob};
use super::callbacks::{Event, Notifier, Subscriber};
use super::processes::{JobInputs, ProcessId};
use super::routes::jobs::results_document;
use super::routes::StatusInfo;
use super::store::{
    CalibrationRow, CaptureRow, JobRow, JobStatus, Outcome, ResultRow, Store, StoreError,
};
use crate::io::formats::{self, Capture};
use crate::io::image::{self, ImageLimits, SampleDepth};
use crate::pipeline::{self, Measurements};
use crate::progress::{CancelFlag, Progress};
use crate::{Error, Result};

/// How often a running job's progress and lease are written.
const HEARTBEAT: Duration = Duration::from_millis(500);
/// How often an idle worker looks for jobs queued by another node.
const IDLE_POLL: Duration = Duration::from_secs(1);

/// The capture metadata as stored: exposure window (with the fields the client added), free-form
/// tags, and the server's window tolerance when the capture was accepted (so a job applies the
/// rule its upload was checked with).
#[derive(Debug, Clone, Deserialize)]
pub struct StoredMeta {
    pub capture: Capture,
    #[serde(default)]
    pub window_tolerance_s: Option<f64>,
}

/// Count and total seconds of finished jobs, per process (for metrics).
#[derive(Debug, Clone, Copy, Default)]
pub struct DurationStats {
    pub count: u64,
    pub sum_seconds: f64,
}

struct Inner {
    store: Arc<dyn Store>,
    blobs: BlobStore,
    /// The blob lock of [`AppState`](super::app::AppState): held shared while outputs are
    /// committed and recorded.
    blob_lock: Arc<RwLock<()>>,
    notifier: Notifier,
    compute: rayon::ThreadPool,
    lease: Duration,
    limits: ImageLimits,
    node: String,
    wake: Notify,
    running: Mutex<HashMap<String, CancelFlag>>,
    durations: Mutex<BTreeMap<String, DurationStats>>,
    stop_claiming: watch::Sender<bool>,
    /// Set when shutdown cancels running jobs: they go back to the queue, not to 'dismissed'.
    requeue_cancelled: AtomicBool,
}

/// The worker pool of one node.
#[derive(Clone)]
pub struct Workers {
    inner: Arc<Inner>,
    tasks: Arc<tokio::sync::Mutex<JoinSet<()>>>,
}

/// Worker settings.
pub struct WorkerConfig {
    pub workers: usize,
    pub compute_threads: usize,
    pub lease: Duration,
    pub limits: ImageLimits,
}

impl Workers {
    /// Starts `config.workers` claiming tasks on the current runtime.
    pub fn start(
        store: Arc<dyn Store>,
        blobs: BlobStore,
        blob_lock: Arc<RwLock<()>>,
        config: WorkerConfig,
    ) -> std::io::Result<Self> {
        let compute = rayon::ThreadPoolBuilder::new()
            .num_threads(config.compute_threads)
            .thread_name(|i| format!("svdeblur-compute-{i}"))
            .build()
            .map_err(std::io::Error::other)?;
        let notifier = Notifier::new().map_err(std::io::Error::other)?;
        let inner = Arc::new(Inner {
            store,
            blobs,
            blob_lock,
            notifier,
            compute,
            lease: config.lease,
            limits: config.limits,
            node: uuid::Uuid::new_v4().to_string(),
            wake: Notify::new(),
            running: Mutex::new(HashMap::new()),
            durations: Mutex::new(BTreeMap::new()),
            stop_claiming: watch::channel(false).0,
            requeue_cancelled: AtomicBool::new(false),
        });
        let mut tasks = JoinSet::new();
        for i in 0..config.workers {
            tasks.spawn(worker_loop(inner.clone(), format!("{}/{i}", inner.node)));
        }
        Ok(Workers {
            inner,
            tasks: Arc::new(tokio::sync::Mutex::new(tasks)),
        })
    }

    /// A job was queued: wake an idle worker.
    pub fn wake(&self) {
        self.inner.wake.notify_one();
    }

    /// Stops job `id` if it runs on this node (its row is already 'dismissed').
    pub fn cancel(&self, id: &str) {
        if let Some(flag) = self.inner.running.lock().expect("running map").get(id) {
            flag.cancel();
        }
    }

    pub fn running(&self) -> usize {
        self.inner.running.lock().expect("running map").len()
    }

    pub fn durations(&self) -> BTreeMap<String, DurationStats> {
        self.inner.durations.lock().expect("durations").clone()
    }

    /// Graceful stop: claim nothing more, give running jobs `grace` to finish, then cancel them
    /// and put them back in the queue.
    pub async fn shutdown(&self, grace: Duration) {
        self.inner.stop_claiming.send_replace(true);
        self.inner.wake.notify_waiters();
        let mut tasks = self.tasks.lock().await;
        let all_done = async { while tasks.join_next().await.is_some() {} };
        if tokio::time::timeout(grace, all_done).await.is_err() {
            tracing::warn!(
                running = self.running(),
                "shutdown grace period over: re-queueing the running jobs"
            );
            self.inner.requeue_cancelled.store(true, Ordering::SeqCst);
            for flag in self.inner.running.lock().expect("running map").values() {
                flag.cancel();
            }
            while tasks.join_next().await.is_some() {}
        }
    }
}

async fn worker_loop(inner: Arc<Inner>, worker: String) {
    let mut stop = inner.stop_claiming.subscribe();
    loop {
        if *stop.borrow() {
            return;
        }
        match inner.store.claim_job(&worker, inner.lease).await {
            Ok(Some(job)) => run_claimed(&inner, &worker, job).await,
            Ok(None) => {
                tokio::select! {
                    _ = inner.wake.notified() => {}
                    _ = tokio::time::sleep(IDLE_POLL) => {}
                    _ = stop.changed() => {}
                }
            }
            Err(e) => {
                tracing::error!(%worker, "claiming a job failed: {e}");
                tokio::time::sleep(IDLE_POLL).await;
            }
        }
    }
}

/// Latest progress of a running job, written by the compute thread, read by the heartbeat.
#[derive(Default)]
struct SharedProgress(Mutex<(f64, String)>);

impl Progress for SharedProgress {
    fn update(&self, fraction: f64, stage: &str) {
        let mut p = self.0.lock().expect("progress");
        p.0 = fraction.clamp(0.0, 1.0);
        p.1.clear();
        p.1.push_str(stage);
    }
}

/// What one job's computation produced: its output files are hashed but not yet in the store.
struct JobOutput {
    results: Vec<ResultRow>,
    provenance: Value,
    pending: Vec<PendingBlob>,
}

async fn run_claimed(inner: &Arc<Inner>, worker: &str, job: JobRow) {
    let started = Instant::now();
    tracing::info!(job = %job.id, process = %job.process, attempt = job.attempts, "job started");
    let subscriber = Subscriber::from_row(&job.id, job.subscriber.as_deref());
    if let Some(s) = &subscriber {
        inner
            .notifier
            .notify(&job.id, s, Event::InProgress, status_document(&job));
    }
    let capture_id = job.capture_id.as_deref().unwrap_or_default();
    let loaded = async {
        let capture = inner.store.capture(&job.station, capture_id).await?;
        let calibration = match &capture {
            Some(c) => {
                inner
                    .store
                    .calibration(&job.station, &c.calibration_id)
                    .await?
            }
            None => None,
        };
        Ok::<_, StoreError>((capture, calibration))
    }
    .await;
    let (capture, calibration) = match loaded {
        Ok((Some(c), Some(k))) => (c, k),
        Ok(_) => {
            let outcome = Outcome::Failed {
                message: format!("capture '{capture_id}' or its calibration no longer exists"),
            };
            record(inner, worker, &job, outcome, Vec::new(), started).await;
            return;
        }
        Err(e) => {
            tracing::error!(job = %job.id, "loading the job's capture failed: {e}; re-queueing");
            let _ = inner.store.requeue_job(&job.id, worker).await;
            return;
        }
    };

    let cancel = CancelFlag::new();
    {
        // Registered under the lock `shutdown` cancels under: a job that reaches this point
        // after the grace period ran out starts cancelled instead of running to its end.
        let mut running = inner.running.lock().expect("running map");
        if inner.requeue_cancelled.load(Ordering::SeqCst) {
            cancel.cancel();
        }
        running.insert(job.id.clone(), cancel.clone());
    }
    let progress = Arc::new(SharedProgress::default());
    let (tx, mut rx) = oneshot::channel();
    {
        let (inner2, job2, progress2, cancel2) =
            (inner.clone(), job.clone(), progress.clone(), cancel.clone());
        inner.compute.spawn(move || {
            let r = std::panic::catch_unwind(AssertUnwindSafe(|| {
                execute(
                    &inner2,
                    &job2,
                    &capture,
                    &calibration,
                    progress2.as_ref(),
                    &cancel2,
                )
            }));
            let _ = tx.send(r);
        });
    }
    let mut tick = tokio::time::interval(HEARTBEAT);
    let result = loop {
        tokio::select! {
            r = &mut rx => break r,
            _ = tick.tick() => {
                let (fraction, stage) = progress.0.lock().expect("progress").clone();
                let stage = if stage.is_empty() { "starting".to_string() } else { stage };
                match inner.store.heartbeat(&job.id, worker, fraction, &stage).await {
                    Ok(true) => {}
                    Ok(false) => cancel.cancel(),
                    Err(e) => tracing::warn!(job = %job.id, "heartbeat failed: {e}"),
                }
            }
        }
    };
    inner.running.lock().expect("running map").remove(&job.id);
    let mut pending = Vec::new();
    let outcome = match result {
        Ok(Ok(Ok(out))) => {
            pending = out.pending;
            Outcome::Successful {
                results: out.results,
                provenance: out.provenance.to_string(),
            }
        }
        Ok(Ok(Err(Error::Cancelled))) => {
            if inner.requeue_cancelled.load(Ordering::SeqCst) {
                let _ = inner.store.requeue_job(&job.id, worker).await;
                tracing::info!(job = %job.id, "job re-queued at shutdown");
            } else {
                tracing::info!(job = %job.id, "job stopped: dismissed or taken over");
            }
            return;
        }
        Ok(Ok(Err(e))) => Outcome::Failed {
            message: e.to_string(),
        },
        Ok(Err(panic)) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Outcome::Failed {
                message: format!("internal error: the computation panicked: {what}"),
            }
        }
        Err(_) => Outcome::Failed {
            message: "internal error: the compute pool dropped the job".into(),
        },
    };
    record(inner, worker, &job, outcome, pending, started).await;
}

/// A job's statusInfo as JSON (what `inProgressUri` and `failedUri` receive).
fn status_document(job: &JobRow) -> Value {
    serde_json::to_value(StatusInfo::from(job)).expect("status serialises")
}

/// Sends the end-of-job callback of a job `record` finished: the results document to
/// `successUri`, or the statusInfo to `failedUri`, as the job's row now has them.
async fn notify_end(inner: &Inner, job: &JobRow, subscriber: &Subscriber) {
    let row = match inner.store.job(&job.station, &job.id).await {
        Ok(Some(row)) => row,
        Ok(None) => return,
        Err(e) => {
            tracing::error!(job = %job.id, "reading the finished job for its callback failed: {e}");
            return;
        }
    };
    let (event, body) = match row.status {
        JobStatus::Successful => {
            let results = inner.store.job_results(&job.id).await;
            match results
                .map_err(|e| e.to_string())
                .and_then(|r| results_document(&row, &r).map_err(|e| e.to_string()))
            {
                Ok(doc) => (Event::Success, doc),
                Err(e) => {
                    tracing::error!(job = %job.id, "building the results callback failed: {e}");
                    return;
                }
            }
        }
        JobStatus::Failed => (Event::Failed, status_document(&row)),
        _ => return,
    };
    inner.notifier.notify(&job.id, subscriber, event, body);
}

/// Records a job's end with its `pending` outputs, then counts, announces and logs it.
async fn record(
    inner: &Inner,
    worker: &str,
    job: &JobRow,
    outcome: Outcome,
    pending: Vec<PendingBlob>,
    started: Instant,
) {
    let (outcome, finished) = finish_with_outputs(
        inner.store.as_ref(),
        &inner.blobs,
        &inner.blob_lock,
        &job.id,
        worker,
        outcome,
        pending,
    )
    .await;
    match finished {
        Ok(true) => {
            let secs = started.elapsed().as_secs_f64();
            {
                let mut d = inner.durations.lock().expect("durations");
                let s = d.entry(job.process.clone()).or_default();
                s.count += 1;
                s.sum_seconds += secs;
            }
            if let Some(s) = Subscriber::from_row(&job.id, job.subscriber.as_deref()) {
                notify_end(inner, job, &s).await;
            }
            match outcome {
                Outcome::Successful { .. } => tracing::info!(job = %job.id, secs, "job successful"),
                Outcome::Failed { message } => {
                    tracing::warn!(job = %job.id, secs, "job failed: {message}")
                }
            }
        }
        Ok(false) => {
            tracing::info!(job = %job.id, "job result dropped: the job was dismissed or taken over")
        }
        Err(e) => tracing::error!(job = %job.id, "recording the job's end failed: {e}"),
    }
}

/// Moves a job's `pending` outputs into the blob store and records its end (an output that
/// cannot be stored fails the job); returns the outcome recorded and whether it was.
///
/// The invariant that keeps a result from pointing at a deleted file: a blob file without a
/// row appears only under the shared blob lock, and the rows referring to it are committed
/// before the lock is released, while deletions (of unreferenced rows and their files, and of
/// files without a row) hold the lock exclusively. So `commit` finding a file already there and
/// keeping it is safe: no deletion can run until `finish_job` has referenced it. When the end
/// is not recorded (dismissed, taken over, database error), the outputs no row knows are
/// deleted, again under the exclusive lock.
pub(crate) async fn finish_with_outputs(
    store: &dyn Store,
    blobs: &BlobStore,
    blob_lock: &RwLock<()>,
    id: &str,
    worker: &str,
    outcome: Outcome,
    pending: Vec<PendingBlob>,
) -> (Outcome, std::result::Result<bool, StoreError>) {
    let hashes: Vec<String> = pending.iter().map(|p| p.sha256.clone()).collect();
    let (outcome, finished) = {
        let _shared = blob_lock.read().await;
        let committed = {
            let blobs = blobs.clone();
            tokio::task::spawn_blocking(move || {
                pending.into_iter().try_for_each(|p| blobs.commit(p))
            })
            .await
            .unwrap_or_else(|e| Err(std::io::Error::other(e)))
        };
        let outcome = match committed {
            Ok(()) => outcome,
            Err(e) => Outcome::Failed {
                message: format!("storing the results: {e}"),
            },
        };
        let finished = store.finish_job(id, worker, &outcome).await;
        (outcome, finished)
    };
    let kept = matches!(
        (&outcome, &finished),
        (Outcome::Successful { .. }, Ok(true))
    );
    if !kept && !hashes.is_empty() {
        let _exclusive = blob_lock.write().await;
        remove_unrecorded(store, blobs, hashes).await;
    }
    (outcome, finished)
}

/// Seconds since `t`.
fn secs(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

/// Loads a job's inputs from the blob store, runs it and stores its outputs. Runs on the
/// compute pool.
fn execute(
    inner: &Inner,
    job: &JobRow,
    capture: &CaptureRow,
    calibration_row: &CalibrationRow,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<JobOutput> {
    let t_load = Instant::now();
    let bad_row = |what: &str, e: serde_json::Error| {
        Error::Numerics(format!("stored {what} unreadable: {e}"))
    };
    let process = ProcessId::parse(&job.process).ok_or_else(|| {
        Error::input(
            "job",
            "process",
            format!("unknown process '{}'", job.process),
        )
    })?;
    let inputs: JobInputs = serde_json::from_str(&job.inputs).map_err(|e| bad_row("inputs", e))?;
    let meta: StoredMeta =
        serde_json::from_str(&capture.meta).map_err(|e| bad_row("capture metadata", e))?;
    progress.update(0.0, "loading");
    let calibration = formats::parse_calibration(&calibration_row.document, "calibration")?;
    let psd_path = inner.blobs.path(&capture.psd_sha256);
    let psd_file = std::fs::File::open(&psd_path)
        .map_err(|e| Error::io(format!("opening {}", psd_path.display()), e))?;
    let stream = formats::read_psd_csv(std::io::BufReader::new(psd_file), "psd", &calibration)?;
    let image_path = inner.blobs.path(&capture.image_sha256);
    let bytes = std::fs::read(&image_path)
        .map_err(|e| Error::io(format!("reading {}", image_path.display()), e))?;
    let image = image::decode_image(&bytes, &capture.image_name, &inner.limits)?;
    drop(bytes);
    let measurements = Measurements {
        stream,
        calibration,
        capture: meta.capture,
        window_tolerance_s: meta.window_tolerance_s,
    };
    let load_s = secs(t_load);
    cancel.check()?;

    let scratch = inner
        .blobs
        .scratch_dir()
        .map_err(|e| Error::io("creating a job directory", e))?;
    let mut report = run_process(
        process,
        &measurements,
        &image,
        &inputs,
        scratch.path(),
        progress,
        cancel,
    )?;
    cancel.check()?;

    let t_store = Instant::now();
    progress.update(1.0, "storing results");
    let mut results = Vec::new();
    let mut pending = Vec::new();
    for (name, media_type, _) in process.outputs() {
        let path = scratch.path().join(name);
        let blob = inner
            .blobs
            .stage_file(&path)
            .map_err(|e| Error::io(format!("storing output {name}"), e))?;
        results.push(ResultRow {
            name: name.to_string(),
            sha256: blob.sha256.clone(),
            media_type: media_type.to_string(),
            size: blob.size as i64,
        });
        pending.push(blob);
    }
    report.timings.insert("load_s".into(), load_s.into());
    report
        .timings
        .insert("store_s".into(), secs(t_store).into());
    let outputs: Map<String, Value> = results
        .iter()
        .map(|r| (r.name.clone(), json!({"sha256": r.sha256, "size": r.size})))
        .collect();
    let provenance = json!({
        "job": job.id,
        "process": process.id(),
        "parameters": inputs,
        "attempt": job.attempts,
        "inputs": {
            "capture": capture.id,
            "image": {"sha256": capture.image_sha256, "name": capture.image_name,
                      "width": capture.width, "height": capture.height},
            "psd": {"sha256": capture.psd_sha256, "samples": capture.samples},
            "calibration": {"id": calibration_row.id, "sha256": calibration_row.sha256},
            "exposure": measurements.capture,
        },
        // Fields of the capture metadata and the calibration this program does not use.
        "extra": {
            "capture": measurements.capture.extra,
            "calibration": calibration_extra(&measurements.calibration),
        },
        "software": {
            "name": env!("CARGO_PKG_NAME"),
            "version": env!("CARGO_PKG_VERSION"),
            "git_commit": env!("SVDEBLUR_GIT_COMMIT"),
        },
        "timings_s": report.timings,
        "psf_grid": report.psf_grid,
        "motion": report.motion,
        "invalid_samples": report.invalid_samples,
        "fallbacks": report.fallbacks,
        "solver": report.solver,
        "warnings": report.warnings,
        "outputs": outputs,
    });
    Ok(JobOutput {
        results,
        provenance,
        pending,
    })
}

/// The calibration's unused fields: the top level's, and per PSD id those of its entry.
fn calibration_extra(calibration: &crate::sensor::Calibration) -> Value {
    let mut out = calibration.extra.clone();
    let psds: Map<String, Value> = calibration
        .psds
        .iter()
        .filter(|p| !p.extra.is_empty())
        .map(|p| (p.id.clone(), Value::Object(p.extra.clone())))
        .collect();
    if !psds.is_empty() {
        out.insert("psds".into(), Value::Object(psds));
    }
    Value::Object(out)
}

/// What [`run_process`] reports for the provenance.
#[derive(Debug, Default)]
pub struct ProcessReport {
    pub timings: Map<String, Value>,
    pub psf_grid: Value,
    pub motion: Value,
    pub invalid_samples: usize,
    /// Instants fitted with a simpler model or interpolated.
    pub fallbacks: Value,
    /// Solver diagnostics (restorations only).
    pub solver: Value,
    pub warnings: Vec<String>,
}

/// THE DISPATCH: runs `process` on loaded inputs and writes every file named in
/// `process.outputs()` into `dir`: the PSF stage for every process, then, for the
/// restorations, `pipeline::restore` (the same call the CLI makes), `restored.tiff` at the
/// input's depth and `report.json`.
pub fn run_process(
    process: ProcessId,
    measurements: &Measurements,
    image: &image::Image,
    inputs: &JobInputs,
    dir: &Path,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<ProcessReport> {
    let psf_share = if process.is_restoration() { 0.2 } else { 0.9 };
    let t_psf = Instant::now();
    let stage = pipeline::compute_psf(
        measurements,
        image.width,
        image.height,
        &inputs.psf,
        &crate::progress::SubProgress {
            parent: progress,
            start: 0.0,
            span: psf_share,
        },
        cancel,
    )?;
    let psf_s = secs(t_psf);
    cancel.check()?;
    let t_write = Instant::now();
    progress.update(psf_share, "writing psf grid");
    formats::write_psf_grid(&stage.grid, dir, stage.metadata(&measurements.calibration))?;
    let overlay = crate::psf::overlay::render(Some(&image.luminance()), &stage.grid);
    image::write_image(&overlay, &dir.join("psf_overlay.png"), SampleDepth::U8)?;
    let report = &stage.trajectory.report;
    let mut out = ProcessReport {
        psf_grid: serde_json::to_value(stage.summary()).expect("summary serialises"),
        motion: serde_json::to_value(report).expect("motion report serialises"),
        invalid_samples: report.validity.total_invalid(),
        fallbacks: json!({
            "fits": report.fits,
            "ill_conditioned": report.ill_conditioned,
            "interpolated": report.interpolated,
        }),
        warnings: report.warnings.clone(),
        ..Default::default()
    };
    out.timings.insert("psf_s".into(), psf_s.into());
    out.timings.insert("write_s".into(), secs(t_write).into());
    if !process.is_restoration() {
        return Ok(out);
    }
    let no_options = Map::new();
    let options =
        super::processes::restore_options(process, inputs.restore.as_ref().unwrap_or(&no_options))
            .map_err(|p| Error::input("inputs", "options", p.detail))?;
    let mut restoration = pipeline::restore(
        image,
        &stage,
        &options,
        &crate::progress::SubProgress {
            parent: progress,
            start: psf_share,
            span: 1.0 - psf_share,
        },
        cancel,
    )?;
    let t_write = Instant::now();
    let written = image::write_image(&restoration.image, &dir.join("restored.tiff"), image.depth)?;
    restoration.report.clipped_samples = written.clipped;
    restoration.report.warnings.extend(written.warnings);
    let solver = serde_json::to_value(&restoration.report).expect("restore report serialises");
    std::fs::write(
        dir.join("report.json"),
        serde_json::to_string_pretty(&solver).expect("json"),
    )
    .map_err(|e| Error::io("writing report.json", e))?;
    out.warnings
        .extend(restoration.report.warnings.iter().cloned());
    out.solver = solver;
    out.timings
        .insert("restore_write_s".into(), secs(t_write).into());
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::store::{contract, SqliteStore};

    /// Stages a file of `content` as a job output; returns it with its result row.
    fn output(blobs: &BlobStore, dir: &Path, content: &[u8]) -> (PendingBlob, ResultRow) {
        let path = dir.join(hex::encode(content));
        std::fs::write(&path, content).unwrap();
        let blob = blobs.stage_file(&path).unwrap();
        let row = ResultRow {
            name: hex::encode(content),
            sha256: blob.sha256.clone(),
            media_type: "application/octet-stream".into(),
            size: blob.size as i64,
        };
        (blob, row)
    }

    /// A result dropped because its job was dismissed at the end leaves none of its new output
    /// files behind, while an output identical to a blob another job's result refers to stays.
    #[tokio::test]
    async fn a_dropped_result_leaves_no_file_behind() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(&dir.path().join("db")).await.unwrap();
        let blobs = BlobStore::open(dir.path()).unwrap();
        let scratch = blobs.scratch_dir().unwrap();
        let lock = RwLock::new(());
        let capture = contract::seed_capture(&store, "cap").await;
        let lease = Duration::from_secs(60);
        let finish = |id: &'static str, pending: Vec<(PendingBlob, ResultRow)>| {
            let (pending, results): (Vec<_>, Vec<_>) = pending.into_iter().unzip();
            let outcome = Outcome::Successful {
                results,
                provenance: "{}".into(),
            };
            finish_with_outputs(&store, &blobs, &lock, id, "w", outcome, pending)
        };

        contract::queue(&store, &capture, "kept", 0).await;
        assert_eq!(
            store.claim_job("w", lease).await.unwrap().unwrap().id,
            "kept"
        );
        let shared = output(&blobs, scratch.path(), b"shared");
        let shared_file = blobs.path(&shared.0.sha256);
        let (_, done) = finish("kept", vec![shared]).await;
        assert!(done.unwrap());
        assert!(shared_file.exists());

        contract::queue(&store, &capture, "late", 0).await;
        assert_eq!(
            store.claim_job("w", lease).await.unwrap().unwrap().id,
            "late"
        );
        store
            .dismiss_job("ground-1", "late")
            .await
            .unwrap()
            .unwrap();
        let again = output(&blobs, scratch.path(), b"shared");
        let own = output(&blobs, scratch.path(), b"own");
        let own_file = blobs.path(&own.0.sha256);
        let (_, done) = finish("late", vec![again, own]).await;
        assert!(!done.unwrap(), "a dismissed job's result was recorded");
        assert!(!own_file.exists(), "the dropped result's file stayed");
        assert!(
            shared_file.exists(),
            "a blob a result refers to was deleted"
        );
    }

    /// Outputs are committed and recorded only under the shared blob lock: while a deletion
    /// holds it exclusively the job's end waits, so no deletion runs between an output's file
    /// and the row referring to it.
    #[tokio::test]
    async fn outputs_wait_for_a_deletion_holding_the_blob_lock() {
        let dir = tempfile::tempdir().unwrap();
        let store = Arc::new(SqliteStore::open(&dir.path().join("db")).await.unwrap());
        let blobs = BlobStore::open(dir.path()).unwrap();
        let scratch = blobs.scratch_dir().unwrap();
        let capture = contract::seed_capture(store.as_ref(), "cap").await;
        contract::queue(store.as_ref(), &capture, "j", 0).await;
        store.claim_job("w", Duration::from_secs(60)).await.unwrap();
        let (blob, row) = output(&blobs, scratch.path(), b"out");
        let file = blobs.path(&blob.sha256);
        let lock = Arc::new(RwLock::new(()));
        let deleting = lock.clone().write_owned().await;
        let end = {
            let (store, blobs, lock) = (store.clone(), blobs.clone(), lock.clone());
            tokio::spawn(async move {
                let outcome = Outcome::Successful {
                    results: vec![row],
                    provenance: "{}".into(),
                };
                let done = finish_with_outputs(
                    store.as_ref(),
                    &blobs,
                    &lock,
                    "j",
                    "w",
                    outcome,
                    vec![blob],
                );
                done.await.1
            })
        };
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(!file.exists(), "an output was committed during a deletion");
        let job = store.job("ground-1", "j").await.unwrap().unwrap();
        assert_eq!(job.status, JobStatus::Running);
        drop(deleting);
        assert!(end.await.unwrap().unwrap());
        assert!(file.exists());
    }
}
