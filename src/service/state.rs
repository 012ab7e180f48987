//! The application state every handler reaches: the store, the blob store, the node's workers and metrics,
//! the settings, open mode, the upload validation bound and the shutdown signal. Built once by
//! [`app::run`](super::app::run) and cloned into each request.

use std::sync::Arc;

use tokio::sync::{watch, Semaphore};

use super::auth::OpenMode;
use super::blobs::Blobs;
use super::config::ServeArgs;
use super::metrics::Metrics;
use super::store::Store;
use super::worker::Workers;

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    /// The database, behind its interface (one SQLite file today).
    pub store: Arc<dyn Store>,
    /// The blob files, their lock and their garbage collection.
    pub blobs: Blobs,
    pub workers: Workers,
    /// This node's Prometheus metrics (workers and the HTTP layer record into them).
    pub metrics: Arc<Metrics>,
    pub config: Arc<ServeArgs>,
    /// While no token exists, every request is the anonymous station (loopback only).
    pub open: Arc<OpenMode>,
    /// Bounds how many uploads are decoded for validation at once (memory).
    pub validation: Arc<Semaphore>,
    /// Turns true when the server is shutting down (ends event streams).
    pub shutdown: watch::Receiver<bool>,
}
