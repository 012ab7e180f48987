//! `svdeblur serve` settings: command-line flags, each also read from an `SVDEBLUR_*` environment
//! variable (a flag wins). Limits are checked before anything is decoded.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;

use crate::io::image::ImageLimits;

/// How `svdeblur serve` writes its log (standard error).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Lines for a person.
    #[default]
    Text,
    /// One JSON object per event (timestamp, level, target, message, fields, spans), for a
    /// log collector.
    Json,
}

/// Flags of `svdeblur serve`.
#[derive(Args, Debug, Clone)]
pub struct ServeArgs {
    /// Address to listen on (port 0 picks a free port; the address is logged).
    #[arg(long, env = "SVDEBLUR_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,
    /// Directory of the SQLite database and the blob store (created on first start).
    #[arg(long, env = "SVDEBLUR_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// Jobs run at once.
    #[arg(long, env = "SVDEBLUR_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Threads of the compute (rayon) pool shared by the running jobs; 0: one per core.
    #[arg(long, env = "SVDEBLUR_COMPUTE_THREADS", default_value_t = 0)]
    pub compute_threads: usize,
    /// Largest request body in bytes (a whole multipart upload); a larger `Content-Length` is
    /// refused (413) from the headers, before `100 Continue`.
    #[arg(long, env = "SVDEBLUR_MAX_BODY_BYTES", default_value_t = 512 * 1024 * 1024)]
    pub max_body_bytes: u64,
    /// Largest image part in bytes.
    #[arg(long, env = "SVDEBLUR_MAX_IMAGE_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_image_bytes: u64,
    /// Largest PSD stream part in bytes.
    #[arg(long, env = "SVDEBLUR_MAX_PSD_BYTES", default_value_t = 128 * 1024 * 1024)]
    pub max_psd_bytes: u64,
    /// Largest JSON body or `meta` part in bytes.
    #[arg(long, env = "SVDEBLUR_MAX_JSON_BYTES", default_value_t = 1024 * 1024)]
    pub max_json_bytes: u64,
    /// A request body that sends nothing for this many seconds while it is read is cut
    /// (answered 408, connection closed).
    #[arg(long, env = "SVDEBLUR_BODY_IDLE_TIMEOUT_SECONDS", default_value_t = 30,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub body_idle_timeout_seconds: u64,
    /// Memory one job may be estimated to need (`pipeline::budget`, the limit `svdeblur psf`
    /// and `restore` read from the same variable); a job over it is refused (400).
    #[arg(long, env = "SVDEBLUR_MAX_MEMORY_BYTES",
        default_value_t = crate::pipeline::budget::DEFAULT_MAX_MEMORY_BYTES,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub max_memory_bytes: u64,
    /// Largest image in pixels (width x height), checked from the header.
    #[arg(long, env = "SVDEBLUR_MAX_PIXELS", default_value_t = 64_000_000)]
    pub max_pixels: u64,
    /// Largest image side in pixels, checked from the header.
    #[arg(long, env = "SVDEBLUR_MAX_SIDE", default_value_t = 32_768)]
    pub max_side: u32,
    /// A running job whose worker has not reported for this many seconds may be taken over.
    #[arg(long, env = "SVDEBLUR_LEASE_SECONDS", default_value_t = 60)]
    pub lease_seconds: u64,
    /// A job whose outputs did not fit on a full disk waits this many seconds in the queue
    /// before it runs again, doubling at each further attempt (at most an hour); after
    /// `worker::FULL_DISK_ATTEMPTS` attempts it fails.
    #[arg(long, env = "SVDEBLUR_FULL_DISK_RETRY_SECONDS", default_value_t = 30,
        value_parser = clap::value_parser!(u64).range(1..=3600))]
    pub full_disk_retry_seconds: u64,
    /// On shutdown, how long running jobs may take to finish before they are re-queued.
    #[arg(long, env = "SVDEBLUR_SHUTDOWN_GRACE_SECONDS", default_value_t = 30)]
    pub shutdown_grace_seconds: u64,
    /// Delete finished jobs (and blobs nothing else uses) this many seconds after they
    /// finished; 0 keeps everything.
    #[arg(long, env = "SVDEBLUR_RETENTION_SECONDS", default_value_t = 0)]
    pub retention_seconds: u64,
    /// An `Idempotency-Key` is remembered this many seconds (less if what it created is
    /// deleted, dismissed or purged); a retry after that is a new request.
    #[arg(long, env = "SVDEBLUR_IDEMPOTENCY_SECONDS", default_value_t = 24 * 3600,
        value_parser = clap::value_parser!(u64).range(1..))]
    pub idempotency_seconds: u64,
    /// How far (seconds) an exposure window may overhang the stream's first or last sample, for
    /// captures whose `meta` gives no `window_tolerance_s`; default 1.5 median sample periods.
    #[arg(long, env = "SVDEBLUR_WINDOW_TOLERANCE_S", value_parser = crate::cli::parse_tolerance)]
    pub window_tolerance_s: Option<f64>,
    /// Bearer token that reading `/metrics` needs (at least 32 visible ASCII characters). The
    /// metrics are the whole service's, so a station's token does not open them. With neither
    /// this nor `--metrics-bind`, `/metrics` is served only while the service runs open.
    #[arg(long, env = "SVDEBLUR_METRICS_TOKEN", hide_env_values = true)]
    pub metrics_token: Option<String>,
    /// A second address serving `/metrics` (and `/healthz`) for the scraper, with no token
    /// unless `--metrics-token` is set; the main address then answers 404 at `/metrics`.
    #[arg(long, env = "SVDEBLUR_METRICS_BIND")]
    pub metrics_bind: Option<SocketAddr>,
    /// Log format on standard error (the level from `RUST_LOG`, default info).
    #[arg(long, env = "SVDEBLUR_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// `/readyz` fails when the data directory's file system has less free space than this.
    #[arg(long, env = "SVDEBLUR_MIN_FREE_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub min_free_bytes: u64,
}

impl ServeArgs {
    pub fn image_limits(&self) -> ImageLimits {
        ImageLimits {
            max_pixels: self.max_pixels,
            max_side: self.max_side,
        }
    }

    /// The SQLite file.
    pub fn database_path(&self) -> PathBuf {
        database_file(&self.data_dir)
    }
}

/// The SQLite file of a data directory.
pub fn database_file(data_dir: &std::path::Path) -> PathBuf {
    data_dir.join("svdeblur.sqlite")
}
