//! The server's life: open the store, re-queue the jobs a crash interrupted, sweep blob files
//! no row knows, start the workers, serve the routes (with a periodic maintenance sweep), and on
//! SIGINT/SIGTERM stop accepting, let running jobs finish within the grace period and re-queue
//! the rest.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{watch, Semaphore};

use super::auth::OpenMode;
use super::blobs::{Blobs, ORPHAN_AGE};
use super::config::ServeArgs;
use super::state::AppState;
use super::store::{SqliteStore, Store};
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
    std::fs::create_dir_all(&args.data_dir)?;
    let store: Arc<dyn Store> = Arc::new(
        SqliteStore::open(&args.database_path())
            .await?
            .with_idempotency_ttl(Duration::from_secs(args.idempotency_seconds)),
    );
    let blobs = Blobs::open(&args.data_dir, store.clone())?;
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
    let workers = Workers::start(
        store.clone(),
        blobs.clone(),
        WorkerConfig {
            workers: args.workers,
            compute_threads: args.compute_threads,
            lease: Duration::from_secs(args.lease_seconds),
            limits: args.image_limits(),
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
    let app = super::routes::router(state).into_make_service_with_connect_info::<SocketAddr>();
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
