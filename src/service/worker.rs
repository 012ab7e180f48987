//! The job queue's consumers: claiming, leases, heartbeats, cancellation and shutdown.
//! `workers` async tasks each claim a job from the [`Store`] (highest priority, then FIFO), hand
//! its computation ([`run::execute`]) to a bounded rayon pool — never the async runtime's
//! threads, so polling stays fast while every worker is busy — and meanwhile renew the job's
//! lease and copy its progress into the row twice a second. A job that no longer belongs to its
//! worker (dismissed, or taken over) has its [`CancelFlag`] set and stops within one solver
//! iteration. Errors and panics fail the job with a message; the server never dies with a job.
//!
//! Delivery is at-least-once: a job interrupted by a crash is re-queued at the next start and
//! re-run from its inputs; outputs are content-addressed, so a re-run gives the same results.
//! Idle workers wait for a wake: from this node's routes when they queue a job, from the store
//! when any node does (PostgreSQL's `LISTEN`/`NOTIFY`, [`Store::queue_wakes`]), and at the
//! latest after [`IDLE_POLL`], the fallback when the signal is lost.
//! A job's outputs enter the blob store only with its end ([`Blobs::finish_job`]), so a dropped
//! result leaves no file behind. A job with a callback `subscriber` is announced when it starts
//! and when it ends (see [`callbacks`](super::callbacks)); the notifications go out in the
//! background.

use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use tokio::sync::{oneshot, watch, Notify};
use tokio::task::JoinSet;

use super::blobs::{Blobs, PendingBlob};
use super::callbacks::{Event, Notifier, Subscriber};
use super::documents::{results_document, status_document};
use super::metrics::Metrics;
use super::run::{self, Loaded};
use super::store::{JobRow, JobStatus, Outcome, Store};
use crate::io::image::ImageLimits;
use crate::progress::{CancelFlag, LatestProgress};
use crate::{Error, Result};

/// How often a running job's progress and lease are written.
const HEARTBEAT: Duration = Duration::from_millis(500);
/// How often an idle worker looks for jobs queued by another node without a wake.
const IDLE_POLL: Duration = Duration::from_secs(1);
/// How long a job whose inputs the blob store did not give waits before it runs again.
const BLOB_STORE_RETRY: Duration = Duration::from_secs(30);
/// Attempts of a job whose outputs do not fit on a full disk before it fails.
pub const FULL_DISK_ATTEMPTS: i64 = 6;
/// The longest wait between two attempts on a full disk.
const FULL_DISK_MAX_WAIT: Duration = Duration::from_secs(3600);

/// The wait before attempt `attempt + 1` of a job that found the disk full at `attempt`
/// (1-based): `first`, doubling, at most [`FULL_DISK_MAX_WAIT`].
fn full_disk_wait(first: Duration, attempt: i64) -> Duration {
    let doublings = u32::try_from(attempt.saturating_sub(1).clamp(0, 20)).unwrap_or(20);
    first
        .saturating_mul(2u32.saturating_pow(doublings))
        .min(FULL_DISK_MAX_WAIT)
}

struct Inner {
    store: Arc<dyn Store>,
    blobs: Blobs,
    notifier: Notifier,
    compute: rayon::ThreadPool,
    lease: Duration,
    limits: ImageLimits,
    base_url: String,
    node: String,
    wake: Notify,
    running: Mutex<HashMap<String, CancelFlag>>,
    metrics: Arc<Metrics>,
    full_disk_retry: Duration,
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
    /// Where finished jobs are counted.
    pub metrics: Arc<Metrics>,
    /// The first wait of a job whose outputs did not fit on a full disk.
    pub full_disk_retry: Duration,
    /// The base of the hrefs in callback documents (`--public-url`, else the bound address;
    /// empty: relative hrefs).
    pub base_url: String,
}

impl Workers {
    /// Starts `config.workers` claiming tasks on the current runtime.
    pub fn start(store: Arc<dyn Store>, blobs: Blobs, config: WorkerConfig) -> Result<Self> {
        let compute = rayon::ThreadPoolBuilder::new()
            .num_threads(config.compute_threads)
            .thread_name(|i| format!("svdeblur-compute-{i}"))
            .build()
            .map_err(|e| Error::service("starting the compute pool", e))?;
        let notifier =
            Notifier::new().map_err(|e| Error::service("starting the callback client", e))?;
        let inner = Arc::new(Inner {
            store,
            blobs,
            notifier,
            compute,
            lease: config.lease,
            limits: config.limits,
            base_url: config.base_url,
            node: uuid::Uuid::new_v4().to_string(),
            wake: Notify::new(),
            running: Mutex::new(HashMap::new()),
            metrics: config.metrics,
            full_disk_retry: config.full_disk_retry,
            stop_claiming: watch::channel(false).0,
            requeue_cancelled: AtomicBool::new(false),
        });
        let mut tasks = JoinSet::new();
        for i in 0..config.workers {
            tasks.spawn(worker_loop(inner.clone(), format!("{}/{i}", inner.node)));
        }
        if config.workers > 0 {
            tokio::spawn(follow_queue(inner.clone()));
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

/// Wakes an idle worker at each job the store says was queued, until claiming stops.
async fn follow_queue(inner: Arc<Inner>) {
    let mut stop = inner.stop_claiming.subscribe();
    let mut wakes = match inner.store.queue_wakes().await {
        Ok(Some(wakes)) => wakes,
        Ok(None) => return,
        Err(e) => {
            tracing::warn!(
                "listening for queued jobs failed: {e}; idle workers poll every {IDLE_POLL:?}"
            );
            return;
        }
    };
    loop {
        if *stop.borrow() {
            return;
        }
        tokio::select! {
            wake = wakes.next() => match wake {
                Some(()) => inner.wake.notify_one(),
                None => return,
            },
            _ = stop.changed() => return,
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

async fn run_claimed(inner: &Arc<Inner>, worker: &str, job: JobRow) {
    let started = Instant::now();
    tracing::info!(job = %job.id, process = %job.process.id(), attempt = job.attempts, "job started");
    if let Some(s) = &job.subscriber {
        inner.notifier.notify(
            &job.id,
            s,
            Event::InProgress,
            status_document(&job, &inner.base_url),
        );
    }
    let data = match run::load(inner.store.as_ref(), &job).await {
        Loaded::Ready(data) => data,
        Loaded::Gone(message) => {
            let outcome = Outcome::Failed { message };
            record(inner, worker, &job, outcome, Vec::new(), started).await;
            return;
        }
        Loaded::Unavailable(e) => {
            tracing::error!(job = %job.id, "loading the job's capture failed: {e}; re-queueing");
            let _ = inner.store.requeue_job(&job.id, worker).await;
            return;
        }
    };
    // The inputs as local files (an object store's are downloaded into the read cache). A
    // blob that is gone fails the job where it is opened; a store that does not answer puts
    // the job back for a while.
    for sha256 in [&data.capture.psd_sha256, &data.capture.image_sha256] {
        match inner.blobs.fetch(sha256).await {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                tracing::error!(job = %job.id, blob = %sha256, "fetching an input failed: {e}; re-queueing");
                let message =
                    format!("the blob store did not answer ({e}): the job waits in the queue");
                if let Err(e) = inner
                    .store
                    .defer_job(&job.id, worker, BLOB_STORE_RETRY, &message)
                    .await
                {
                    tracing::error!(job = %job.id, "re-queueing the job failed: {e}");
                }
                return;
            }
            _ => {}
        }
    }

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
    let progress = Arc::new(LatestProgress::default());
    let (tx, mut rx) = oneshot::channel();
    {
        let (inner2, job2, progress2, cancel2) =
            (inner.clone(), job.clone(), progress.clone(), cancel.clone());
        inner.compute.spawn(move || {
            let r = std::panic::catch_unwind(AssertUnwindSafe(|| {
                run::execute(
                    inner2.blobs.files(),
                    &inner2.limits,
                    &job2,
                    &data,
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
                let (fraction, stage) = progress.get();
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
                provenance: out.provenance,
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
        Ok(Ok(Err(e))) if e.is_storage_full() => {
            tracing::warn!(job = %job.id, attempt = job.attempts, "the disk is full: {e}");
            if job.attempts < FULL_DISK_ATTEMPTS {
                let wait = full_disk_wait(inner.full_disk_retry, job.attempts);
                let message = format!(
                    "the server's disk was full (attempt {} of {FULL_DISK_ATTEMPTS}): the job \
                     waits {} s in the queue and runs again",
                    job.attempts,
                    wait.as_secs()
                );
                match inner.store.defer_job(&job.id, worker, wait, &message).await {
                    Ok(_) => {}
                    Err(e) => tracing::error!(job = %job.id, "re-queueing the job failed: {e}"),
                }
                return;
            }
            Outcome::Failed {
                message: format!(
                    "the server's disk stayed full through {FULL_DISK_ATTEMPTS} attempts: the \
                     job's outputs could not be stored"
                ),
            }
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
        JobStatus::Successful => match inner.store.job_results(&job.id).await {
            Ok(results) => (
                Event::Success,
                results_document(&row, &results, &inner.base_url),
            ),
            Err(e) => {
                tracing::error!(job = %job.id, "building the results callback failed: {e}");
                return;
            }
        },
        JobStatus::Failed => (Event::Failed, status_document(&row, &inner.base_url)),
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
    let (outcome, finished) = inner
        .blobs
        .finish_job(&job.id, worker, outcome, pending)
        .await;
    match finished {
        Ok(true) => {
            let elapsed = started.elapsed();
            let secs = elapsed.as_secs_f64();
            let status = match outcome {
                Outcome::Successful { .. } => JobStatus::Successful,
                Outcome::Failed { .. } => JobStatus::Failed,
            };
            inner
                .metrics
                .job_finished(job.process.id(), status, elapsed);
            if let Some(s) = &job.subscriber {
                notify_end(inner, job, s).await;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_disk_waits_double_up_to_an_hour() {
        let first = Duration::from_secs(30);
        let waits: Vec<u64> = (1..=FULL_DISK_ATTEMPTS)
            .map(|a| full_disk_wait(first, a).as_secs())
            .collect();
        assert_eq!(waits, [30, 60, 120, 240, 480, 960]);
        assert_eq!(full_disk_wait(first, 40), FULL_DISK_MAX_WAIT);
        assert_eq!(full_disk_wait(first, 0), first);
    }
}
