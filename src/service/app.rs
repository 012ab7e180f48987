//! The server's life, for any `--role`: open the store (`--database`), re-queue the jobs a crash
//! interrupted (on a database of its own; on a shared one their lease brings them back), sweep
//! blob files no row knows, start the workers (none on an API node), serve the routes (on a
//! worker node only health, readiness and metrics; request heads checked first, see `head`) with
//! a periodic maintenance sweep, and on SIGINT/SIGTERM stop accepting, let running jobs finish
//! within the grace period and re-queue the rest.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::serve::ListenerExt;
use tokio::sync::{watch, Semaphore};

use super::auth::OpenMode;
use super::blobs::{Blobs, ORPHAN_AGE};
use super::config::{Role, ServeArgs};
use super::metrics::Metrics;
use super::state::AppState;
use super::store::Store;
use super::worker::{WorkerConfig, Workers};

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
    state.blobs.collect().await;
    state.blobs.sweep_orphans(ORPHAN_AGE).await;
}

/// The routes of a worker node: health, readiness and metrics; anything else is a 404 problem.
fn worker_router(state: AppState) -> axum::Router {
    use super::routes::ops;
    use axum::routing::get;
    axum::Router::new()
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .layer(axum::middleware::from_fn(super::problem::problem_errors))
        .with_state(state)
}

/// The base of the hrefs in the documents POSTed to callback subscribers, which no request
/// names a host for: `--public-url`, else the address listened on when it is a concrete one,
/// else nothing (relative hrefs).
fn callback_base(args: &ServeArgs, addr: SocketAddr) -> String {
    match &args.public_url {
        Some(url) => url.as_str().to_string(),
        None if addr.ip().is_unspecified() => String::new(),
        None => format!("http://{addr}"),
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
    if !crate::pipeline::budget::set_max_memory_bytes(args.max_memory_bytes)
        && crate::pipeline::budget::max_memory_bytes() != args.max_memory_bytes
    {
        tracing::warn!(
            "--max-memory-bytes {} ignored: this process's limit is already {}",
            args.max_memory_bytes,
            crate::pipeline::budget::max_memory_bytes()
        );
    }
    if let Some(token) = &args.metrics_token {
        anyhow::ensure!(
            token.len() >= super::MIN_TOKEN_LEN && token.bytes().all(|b| b.is_ascii_graphic()),
            "--metrics-token: a token must be at least {} visible ASCII characters (e.g. `openssl rand -hex 32`)",
            super::MIN_TOKEN_LEN
        );
    }
    anyhow::ensure!(
        args.role != Role::Worker || args.workers > 0,
        "--role worker with --workers 0 would do nothing: give --workers 1 or more"
    );
    std::fs::create_dir_all(&args.data_dir)?;
    let database = args.database()?;
    // A malformed --blobs is refused before the database is opened.
    let location = args.blobs()?;
    let store: Arc<dyn Store> = database
        .open(Duration::from_secs(args.idempotency_seconds))
        .await
        .map_err(|e| anyhow::anyhow!("opening the database ({database}): {e}"))?;
    tracing::info!(%database, "database open");
    let blobs = Blobs::open_location(&args.data_dir, &location, store.clone())
        .await
        .map_err(|e| anyhow::anyhow!(e))?;
    tracing::info!(blobs = %location, "blob store open");
    let open = store.token_count().await? == 0;
    // A worker node serves no station's data: open mode does not concern it.
    if open && args.role != Role::Worker {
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
    if store.is_shared() {
        // A running job may be another node's: a stopped node's jobs come back by their lease.
        tracing::info!(
            "the database is shared: jobs of a stopped node are taken back by their lease"
        );
    } else {
        let requeued = store.requeue_interrupted().await?;
        if requeued > 0 {
            tracing::warn!(
                jobs = requeued,
                "re-queued jobs interrupted by the last stop"
            );
        }
    }
    let metrics = Arc::new(Metrics::new());
    let workers = Workers::start(
        store.clone(),
        blobs.clone(),
        WorkerConfig {
            workers: args.node_workers(),
            compute_threads: args.compute_threads,
            lease: Duration::from_secs(args.lease_seconds),
            limits: args.image_limits(),
            metrics: metrics.clone(),
            full_disk_retry: Duration::from_secs(args.full_disk_retry_seconds),
            base_url: callback_base(&args, listener.local_addr()?),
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
        metrics,
        config: Arc::new(args),
        open: Arc::new(OpenMode::new(open)),
        validation: Arc::new(Semaphore::new(1)),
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
    if let Some(bind) = state.config.metrics_bind {
        let scraper = tokio::net::TcpListener::bind(bind)
            .await
            .map_err(|e| anyhow::anyhow!("--metrics-bind {bind}: {e}"))?;
        let metrics_addr = scraper.local_addr()?;
        let mut stop = stop_rx.clone();
        let router = super::routes::ops::scraper_router(state.clone());
        tokio::spawn(async move {
            let scraper = super::head::CheckedListener(scraper);
            let serving = axum::serve(scraper, router).with_graceful_shutdown(async move {
                let _ = stop.changed().await;
            });
            if let Err(e) = serving.await {
                tracing::error!("the metrics address stopped: {e}");
            }
        });
        tracing::info!(%metrics_addr, "metrics listening");
    }
    tracing::info!(%addr, role = ?state.config.role, workers = state.config.node_workers(), "listening");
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
    let router = match state.config.role {
        Role::All | Role::Api => super::routes::router(state),
        Role::Worker => worker_router(state),
    };
    let app = router.into_make_service_with_connect_info::<SocketAddr>();
    // Request heads are checked before hyper reads them (`head`), so that a head refused for
    // its size or form is answered with a problem document too; `tap_io` keeps the peer's
    // address as the connection info.
    let listener = super::head::CheckedListener(listener).tap_io(|_| {});
    axum::serve(listener, app)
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
