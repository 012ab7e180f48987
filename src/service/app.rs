//! The application: shared state, the router, and the server's life — open the store, re-queue
//! jobs a crash interrupted, sweep blob files no row knows, start the workers, serve (with a
//! periodic maintenance sweep), and on SIGINT/SIGTERM stop accepting, let running jobs finish
//! within the grace period and re-queue the rest.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::DefaultBodyLimit;
use axum::extract::Request;
use axum::http::{header, HeaderValue};
use axum::middleware::Next;
use axum::response::Response;
use axum::routing::{get, post};
use axum::Router;
use tokio::sync::{watch, RwLock, Semaphore};
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;
use utoipa_swagger_ui::SwaggerUi;

use super::auth::OpenMode;
use super::blobs::BlobStore;
use super::config::ServeArgs;
use super::jobs::{WorkerConfig, Workers};
use super::problem::{panic_response, problem_errors};
use super::routes::{calibrations, captures, jobs, ops, processes};
use super::store::{SqliteStore, Store};

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    /// The database, behind its interface (one SQLite file today).
    pub store: Arc<dyn Store>,
    pub blobs: BlobStore,
    pub workers: Workers,
    pub config: Arc<ServeArgs>,
    /// While no token exists, every request is the anonymous station (loopback only).
    pub open: Arc<OpenMode>,
    /// Bounds how many uploads are decoded for validation at once (memory).
    pub validation: Arc<Semaphore>,
    /// Held (shared) while an upload or a worker commits blobs and records them, (exclusive)
    /// while blobs are deleted; see [`finish_with_outputs`](super::jobs::finish_with_outputs).
    pub blob_lock: Arc<RwLock<()>>,
    /// Turns true when the server is shutting down (ends event streams).
    pub shutdown: watch::Receiver<bool>,
}

/// An error answered before the request body was read whole (a refused upload) leaves the
/// connection unusable: tell the client not to reuse it.
async fn close_after_refused_body(request: Request, next: Next) -> Response {
    let has_body = request.headers().contains_key(header::CONTENT_LENGTH)
        || request.headers().contains_key(header::TRANSFER_ENCODING);
    let mut response = next.run(request).await;
    let status = response.status();
    if has_body && (status.is_client_error() || status.is_server_error()) {
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
}

/// The routes.
pub fn router(state: AppState) -> Router {
    let json_limit = DefaultBodyLimit::max(state.config.max_json_bytes as usize);
    let upload_limit = DefaultBodyLimit::max(state.config.max_body_bytes as usize);
    Router::new()
        .route("/", get(ops::landing))
        .route("/conformance", get(ops::conformance))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route(
            "/calibrations",
            post(calibrations::create).layer(json_limit),
        )
        .route("/calibrations/{id}", get(calibrations::get))
        .route("/captures", post(captures::create).layer(upload_limit))
        .route(
            "/captures/{id}",
            get(captures::get).delete(captures::delete),
        )
        .route("/processes", get(processes::list))
        .route("/processes/{id}", get(processes::get))
        .route(
            "/processes/{id}/execution",
            post(processes::execute).layer(json_limit),
        )
        .route("/jobs", get(jobs::list))
        .route("/jobs/{id}", get(jobs::get).delete(jobs::dismiss))
        .route("/jobs/{id}/results", get(jobs::results))
        .route("/jobs/{id}/results/{name}", get(jobs::result_file))
        .route("/jobs/{id}/provenance", get(jobs::provenance))
        .route("/jobs/{id}/events", get(jobs::events))
        .route(super::openapi::OAS30_PATH, get(super::openapi::document_30))
        .merge(SwaggerUi::new("/swagger-ui").url("/openapi.json", super::openapi::document()))
        .layer(axum::middleware::from_fn(problem_errors))
        .layer(axum::middleware::from_fn(close_after_refused_body))
        .layer(CatchPanicLayer::custom(panic_response))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// Resolves on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

/// Blob files no row knows are deleted once they are this old: a file younger may belong to
/// a write of another node (a shared store) still on its way to its row.
const ORPHAN_AGE: Duration = Duration::from_secs(3600);

/// The maintenance sweep: finished jobs past the retention age (`None`: kept) and expired
/// idempotency records are deleted, then the blobs nothing refers to and the orphan files.
async fn sweep(state: &AppState, retention: Option<Duration>) {
    if let Some(age) = retention {
        match state.store.purge_finished(age).await {
            Ok(n) if n > 0 => tracing::info!(jobs = n, "retention: finished jobs deleted"),
            Ok(_) => {}
            Err(e) => tracing::error!("retention: deleting jobs failed: {e}"),
        }
    }
    match state.store.purge_expired_keys().await {
        Ok(n) if n > 0 => tracing::info!(keys = n, "expired idempotency records deleted"),
        Ok(_) => {}
        Err(e) => tracing::error!("deleting expired idempotency records failed: {e}"),
    }
    collect_blobs(state).await;
    sweep_orphans(state).await;
}

/// Deletes the blob files older than [`ORPHAN_AGE`] that no row knows (left by a crash or a
/// full disk between an output's commit and its record, or by a dropped result).
/// The listing needs no lock: a candidate that gets its row meanwhile is known by the time the
/// check runs under the lock.
async fn sweep_orphans(state: &AppState) {
    let blobs = state.blobs.clone();
    let old = tokio::task::spawn_blocking(move || blobs.files_older_than(ORPHAN_AGE))
        .await
        .unwrap_or_else(|e| Err(std::io::Error::other(e)));
    match old {
        Ok(hashes) => {
            let _exclusive = state.blob_lock.write().await;
            remove_unrecorded(state.store.as_ref(), &state.blobs, hashes).await
        }
        Err(e) => tracing::error!("listing the blob files failed: {e}"),
    }
}

/// Deletes the files of those of `hashes` that have no blob row. The caller holds the blob
/// lock exclusively (no write is between a file's commit and its row).
pub async fn remove_unrecorded(store: &dyn Store, blobs: &BlobStore, hashes: Vec<String>) {
    if hashes.is_empty() {
        return;
    }
    match store.unknown_blobs(&hashes).await {
        Ok(unknown) => {
            remove_files(blobs, &unknown);
            if !unknown.is_empty() {
                tracing::info!(blobs = unknown.len(), "blob files no row knows deleted");
            }
        }
        Err(e) => tracing::error!("checking blob files against the store failed: {e}"),
    }
}

/// Deletes blob files, logging (not returning) failures.
fn remove_files(blobs: &BlobStore, hashes: &[String]) {
    for h in hashes {
        if let Err(e) = blobs.remove(h) {
            tracing::error!(blob = %h, "deleting a blob failed: {e}");
        }
    }
}

/// Deletes the blobs no capture or job result refers to any more (after a retention sweep, a
/// capture deletion or a dismissal).
pub async fn collect_blobs(state: &AppState) {
    let _exclusive = state.blob_lock.write().await;
    match state.store.take_unreferenced_blobs().await {
        Ok(hashes) => {
            remove_files(&state.blobs, &hashes);
            if !hashes.is_empty() {
                tracing::info!(blobs = hashes.len(), "unreferenced blobs deleted");
            }
        }
        Err(e) => tracing::error!("finding unreferenced blobs failed: {e}"),
    }
}

/// Runs the service until SIGINT/SIGTERM.
pub async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let listener = tokio::net::TcpListener::bind(args.bind).await?;
    run(args, listener, shutdown_signal()).await
}

/// Runs the service on `listener` until `stop` resolves (`svdeblur demo` stops its in-process
/// service itself).
pub async fn run(
    args: ServeArgs,
    listener: tokio::net::TcpListener,
    stop: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.data_dir)?;
    let store: Arc<dyn Store> = Arc::new(
        SqliteStore::open(&args.database_path())
            .await?
            .with_idempotency_ttl(Duration::from_secs(args.idempotency_seconds)),
    );
    let blobs = BlobStore::open(&args.data_dir)?;
    let open = store.token_count().await? == 0;
    if open {
        anyhow::ensure!(
            listener.local_addr()?.ip().is_loopback(),
            "no station token exists, and the service runs open only on a loopback address: \
             create one with `svdeblur token create --station NAME --data-dir {}` or bind to 127.0.0.1",
            args.data_dir.display()
        );
        tracing::warn!(
            "no station token exists: serving OPEN (no authentication) on loopback only"
        );
    }
    let requeued = store.requeue_interrupted().await?;
    if requeued > 0 {
        tracing::warn!(
            jobs = requeued,
            "re-queued jobs interrupted by the last stop"
        );
    }
    let blob_lock = Arc::new(RwLock::new(()));
    let workers = Workers::start(
        store.clone(),
        blobs.clone(),
        blob_lock.clone(),
        WorkerConfig {
            workers: args.workers,
            compute_threads: args.compute_threads,
            lease: Duration::from_secs(args.lease_seconds),
            limits: args.image_limits(),
        },
    )?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let grace = Duration::from_secs(args.shutdown_grace_seconds);
    let retention = Some(Duration::from_secs(args.retention_seconds)).filter(|r| !r.is_zero());
    // The sweep runs four times in the shortest lifetime it enforces (at least every second).
    let idempotency = Duration::from_secs(args.idempotency_seconds);
    let shortest = retention
        .map_or(idempotency, |r| r.min(idempotency))
        .min(ORPHAN_AGE);
    let every = (shortest / 4).max(Duration::from_secs(1));
    let addr = listener.local_addr()?;
    let state = AppState {
        store: store.clone(),
        blobs,
        workers: workers.clone(),
        config: Arc::new(args),
        open: Arc::new(OpenMode::new(open)),
        validation: Arc::new(Semaphore::new(1)),
        blob_lock,
        shutdown: stop_rx.clone(),
    };
    // The first sweep runs before the address is announced: files orphaned by the last run
    // are gone before the first request.
    sweep(&state, retention).await;
    {
        let (state, mut stop) = (state.clone(), stop_rx.clone());
        tokio::spawn(async move {
            loop {
                tokio::select! { _ = tokio::time::sleep(every) => {}, _ = stop.changed() => return }
                sweep(&state, retention).await;
            }
        });
    }
    tracing::info!(%addr, workers = state.config.workers, "listening");
    // The one line on stdout: scripts and tests read the bound address from it.
    println!("listening on http://{addr}");
    let draining = {
        let workers = workers.clone();
        let mut stop = stop_rx;
        tokio::spawn(async move {
            let _ = stop.changed().await;
            workers.shutdown(grace).await;
        })
    };
    axum::serve(listener, router(state))
        .with_graceful_shutdown(async move {
            stop.await;
            tracing::info!("shutting down: no new requests; running jobs get {grace:?}");
            stop_tx.send_replace(true);
        })
        .await?;
    draining.await?;
    store.close().await;
    tracing::info!("stopped");
    Ok(())
}
