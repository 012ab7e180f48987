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
//! A job's outputs enter the blob store only with its end ([`Blobs::finish_job`]), so a dropped
//! result leaves no file behind. A job with a callback `subscriber` is announced when it starts
//! and when it ends (see [`callbacks`](super::callbacks)); the notifications go out in the
//! background.

use std::collections::{BTreeMap, HashMap};
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, watch, Notify};
use tokio::task::JoinSet;

use super::blobs::{Blobs, PendingBlob};
use super::callbacks::{Event, Notifier, Subscriber};
use super::documents::{results_document, status_document};
use super::run::{self, Loaded};
use super::store::{JobRow, JobStatus, Outcome, Store};
use crate::io::image::ImageLimits;
use crate::progress::{CancelFlag, LatestProgress};
use crate::{Error, Result};

/// How often a running job's progress and lease are written.
const HEARTBEAT: Duration = Duration::from_millis(500);
/// How often an idle worker looks for jobs queued by another node.
const IDLE_POLL: Duration = Duration::from_secs(1);

/// Count and total seconds of finished jobs, per process (for metrics).
#[derive(Debug, Clone, Copy, Default)]
pub struct DurationStats {
    pub count: u64,
    pub sum_seconds: f64,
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
            let secs = started.elapsed().as_secs_f64();
            {
                let mut d = inner.durations.lock().expect("durations");
                let s = d.entry(job.process.id().to_string()).or_default();
                s.count += 1;
                s.sum_seconds += secs;
            }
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
