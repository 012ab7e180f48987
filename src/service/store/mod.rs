//! The service's only door to its database: the [`Store`] trait, the typed rows it speaks in
//! and [`StoreError`]. Handlers and workers hold an `Arc<dyn Store>` and never see SQL or a
//! stored string: a job's process, inputs and subscriber and a capture's metadata are typed
//! here and turned into their stored text, and back, by [`codec`] alone. Two backends keep
//! their SQL in their own file of `store/`, call the same codec and are checked by the same
//! [`contract`] tests: [`SqliteStore`] (one node, the default) and [`PostgresStore`] (several
//! API and worker nodes on one database; the claim is `FOR UPDATE SKIP LOCKED`, idle workers
//! are woken by `LISTEN`/`NOTIFY`). [`Database`] is the choice between them (`--database`).
//! The store also holds the blob lock ([`Store::blob_lock`]): the blob store's invariant must
//! hold for every node on the database, so the lock is the database's.

pub mod codec;
mod postgres;
mod rows;
mod sqlite;

#[cfg(test)]
pub(crate) mod contract;

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub use postgres::PostgresStore;
pub use sqlite::SqliteStore;

use super::callbacks::Subscriber;
use super::processes::{JobInputs, ProcessId};
use crate::io::formats::Capture;

/// The state of a job (OGC API - Processes `statusCode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Accepted,
    Running,
    Successful,
    Failed,
    Dismissed,
}

impl JobStatus {
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Accepted,
        JobStatus::Running,
        JobStatus::Successful,
        JobStatus::Failed,
        JobStatus::Dismissed,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Accepted => "accepted",
            JobStatus::Running => "running",
            JobStatus::Successful => "successful",
            JobStatus::Failed => "failed",
            JobStatus::Dismissed => "dismissed",
        }
    }

    /// Whether the job can change no more.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobStatus::Successful | JobStatus::Failed | JobStatus::Dismissed
        )
    }
}

impl FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        JobStatus::ALL
            .into_iter()
            .find(|j| j.as_str() == s)
            .ok_or_else(|| {
                format!(
                    "unknown job status '{s}' (accepted, running, successful, failed, dismissed)"
                )
            })
    }
}

/// Why a store operation failed, in the terms a handler answers with: a full disk is a 507,
/// an unreachable or overloaded database a 503, a job on an unknown capture a 422, anything
/// else a 500. Backends map their own
/// errors onto these.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database could not grow: nothing of the failed write was kept.
    #[error("database: the disk is full: {0}")]
    StorageFull(String),
    /// The database cannot be reached or is too busy right now; the same call may succeed later.
    #[error("database unavailable: {0}")]
    Unavailable(String),
    /// A new job names a capture the station does not have (deleted since it was looked up).
    #[error("no capture '{0}'")]
    UnknownCapture(String),
    /// A new job would take its station over its limit of unfinished (queued and running)
    /// jobs ([`NewJob::max_unfinished`]); nothing was stored.
    #[error("station '{station}' has {limit} unfinished jobs, its limit")]
    StationFull { station: String, limit: i64 },
    /// Anything else (a bug, a corrupt row, a failed migration).
    #[error("database: {0}")]
    Other(String),
}

/// The one mapping of the SQL library's errors: a database's own error by its engine's codes
/// (each backend's `classify`), a lost or exhausted connection as unavailable.
impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> Self {
        let kind = match &e {
            sqlx::Error::Database(db) => {
                match db.try_downcast_ref::<sqlx::postgres::PgDatabaseError>() {
                    Some(pg) => postgres::classify(pg.code(), pg.message()),
                    None => sqlite::classify(db.code().as_deref(), db.message()),
                }
            }
            sqlx::Error::PoolTimedOut
            | sqlx::Error::PoolClosed
            | sqlx::Error::Io(_)
            | sqlx::Error::Tls(_)
            | sqlx::Error::WorkerCrashed => Some(StoreError::Unavailable(String::new())),
            _ => None,
        };
        match kind {
            Some(StoreError::StorageFull(_)) => StoreError::StorageFull(e.to_string()),
            Some(StoreError::Unavailable(_)) => StoreError::Unavailable(e.to_string()),
            _ => StoreError::Other(e.to_string()),
        }
    }
}

impl From<sqlx::migrate::MigrateError> for StoreError {
    fn from(e: sqlx::migrate::MigrateError) -> Self {
        match e {
            sqlx::migrate::MigrateError::Execute(e) => match StoreError::from(e) {
                StoreError::Other(m) => StoreError::Other(format!("applying the migrations: {m}")),
                reachable => reachable,
            },
            e => StoreError::Other(format!("applying the migrations: {e}")),
        }
    }
}

/// Which database the service uses (`--database`, `SVDEBLUR_DATABASE_URL`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Database {
    /// A SQLite file: one node.
    Sqlite(PathBuf),
    /// A PostgreSQL server (`postgres://` URL): any number of nodes.
    Postgres(String),
}

impl Database {
    /// The database a `--database` value names: none, the SQLite file `default` (the data
    /// directory's); `sqlite://PATH` a SQLite file; `postgres://...` or `postgresql://...` a
    /// PostgreSQL server. `Err` says what is accepted.
    pub fn from_url(url: Option<&str>, default: &Path) -> Result<Self, String> {
        let Some(url) = url.map(str::trim).filter(|u| !u.is_empty()) else {
            return Ok(Database::Sqlite(default.to_path_buf()));
        };
        if let Some(path) = url
            .strip_prefix("sqlite://")
            .or_else(|| url.strip_prefix("sqlite:"))
        {
            if path.is_empty() || path.contains('?') {
                return Err(format!(
                    "'{url}': a SQLite URL is sqlite://PATH (a file path, no options)"
                ));
            }
            return Ok(Database::Sqlite(PathBuf::from(path)));
        }
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            return Ok(Database::Postgres(url.to_string()));
        }
        Err(format!(
            "'{}': not a database URL (sqlite://PATH, postgres://USER@HOST:PORT/DATABASE)",
            redact(url)
        ))
    }

    /// Connects (creating a SQLite file and its folder if needed), applies the engine's
    /// migrations and sets how long an idempotency record lives.
    pub async fn open(&self, key_ttl: Duration) -> Result<Arc<dyn Store>, StoreError> {
        Ok(match self {
            Database::Sqlite(path) => {
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir).map_err(|e| {
                        StoreError::Other(format!("creating {}: {e}", dir.display()))
                    })?;
                }
                Arc::new(SqliteStore::open(path).await?.with_idempotency_ttl(key_ttl))
            }
            Database::Postgres(url) => Arc::new(
                PostgresStore::connect(url)
                    .await?
                    .with_idempotency_ttl(key_ttl),
            ),
        })
    }
}

/// What a log may say of a database: a SQLite path, or a URL without its password.
impl std::fmt::Display for Database {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Database::Sqlite(path) => write!(f, "SQLite {}", path.display()),
            Database::Postgres(url) => write!(f, "PostgreSQL {}", redact(url)),
        }
    }
}

/// `url` with the password of its user part replaced by `***`.
fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let authority_end = rest.find('/').unwrap_or(rest.len());
    match rest[..authority_end].rfind('@') {
        Some(at) => match rest[..at].split_once(':') {
            Some((user, _)) => format!("{scheme}://{user}:***{}", &rest[at..]),
            None => url.to_string(),
        },
        None => url.to_string(),
    }
}

/// Wakes, one per job queued (or put back) by any node, for idle workers; several may merge.
pub type QueueWakes = futures_util::stream::BoxStream<'static, ()>;

#[derive(Debug, Clone)]
pub struct CalibrationRow {
    pub id: String,
    pub station: String,
    pub sha256: String,
    pub document: String,
    pub created_at: String,
}

#[derive(Debug, Clone)]
pub struct CaptureRow {
    pub id: String,
    pub station: String,
    pub calibration_id: String,
    pub image_sha256: String,
    pub image_name: String,
    pub psd_sha256: String,
    pub width: i64,
    pub height: i64,
    /// Colour channels of the image (1 gray, 3 RGB).
    pub channels: i64,
    pub samples: i64,
    pub meta: CaptureMeta,
    pub created_at: String,
}

/// What a capture upload's `meta` part holds besides the calibration id.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CaptureMeta {
    /// The exposure window (read by `io::formats`).
    #[serde(default)]
    pub capture: Capture,
    /// The station's own tags, kept as given.
    #[serde(default)]
    pub tags: serde_json::Map<String, serde_json::Value>,
    /// The server's window tolerance when the capture was accepted, so a job applies the rule
    /// its upload was checked with (`None`: no setting, or a row from before it existed).
    #[serde(default)]
    pub window_tolerance_s: Option<f64>,
    /// Where each input of a capture given in an execute request came from (`image`, `psd`,
    /// `calibration`, `meta` -> its href, or `inline`); empty for an upload.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub origins: std::collections::BTreeMap<String, String>,
}

#[derive(Debug, Clone)]
pub struct JobRow {
    pub id: String,
    pub station: String,
    pub process: ProcessId,
    pub inputs: JobInputs,
    /// `None` once the capture was deleted (a finished job outlives it).
    pub capture_id: Option<String>,
    pub priority: i64,
    pub status: JobStatus,
    pub progress: f64,
    pub stage: Option<String>,
    pub message: Option<String>,
    pub attempts: i64,
    /// The provenance document of a successful job, as it was written (rows written by an
    /// earlier version keep their form: the document is served, never rebuilt).
    pub provenance: Option<serde_json::Value>,
    /// The OGC callback URIs given at execution.
    pub subscriber: Option<Subscriber>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub updated_at: String,
}

/// One output file of a job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResultRow {
    pub name: String,
    pub sha256: String,
    pub media_type: String,
    pub size: i64,
}

/// A stored blob a new row refers to.
#[derive(Debug, Clone)]
pub struct BlobRef {
    pub sha256: String,
    pub size: u64,
}

/// An idempotency key with the request it was first used for.
#[derive(Debug, Clone)]
pub struct IdempotencyKey {
    /// The endpoint the key is used on (keys of different endpoints never collide).
    pub scope: &'static str,
    pub key: String,
    pub fingerprint: String,
}

/// The response recorded for an idempotency key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredResponse {
    pub fingerprint: String,
    pub status: i64,
    pub location: String,
    pub body: String,
}

/// The response an insert guarded by an idempotency key records (and replays): always a 201.
#[derive(Debug, Clone, Copy)]
pub struct Created<'a> {
    pub location: &'a str,
    pub body: &'a str,
}

/// What an insert guarded by an idempotency key did.
#[derive(Debug)]
pub enum Inserted<T = ()> {
    /// Stored now.
    New(T),
    /// The key was already used: the first response, not stored again.
    Replay(StoredResponse),
}

/// A new job.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: String,
    pub station: String,
    pub process: ProcessId,
    pub inputs: JobInputs,
    pub capture_id: String,
    /// Orders only this station's own jobs (see [`Store::claim_job`]).
    pub priority: i64,
    /// The OGC callback URIs.
    pub subscriber: Option<Subscriber>,
    /// The most unfinished (queued and running) jobs its station may have, this one included;
    /// checked atomically with the insert. `None`: no limit.
    pub max_unfinished: Option<i64>,
}

/// What `DELETE /captures/{id}` found.
#[derive(Debug, PartialEq, Eq)]
pub enum CaptureDeletion {
    Deleted,
    NotFound,
    /// Jobs that have not finished still use it.
    InUse(i64),
}

/// The final state a worker records.
#[derive(Debug, Clone)]
pub enum Outcome {
    Successful {
        results: Vec<ResultRow>,
        /// The provenance document (`provenance::JobProvenance`).
        provenance: serde_json::Value,
    },
    Failed {
        message: String,
    },
}

/// Gives the response to record for a job from its stored row: `(location, body)`.
pub type JobResponse<'a> = &'a (dyn Fn(&JobRow) -> (String, String) + Sync);

/// Which jobs a job list holds (the OGC job-list parameters); every part empty or `None` is
/// any. Backends apply all of it in the query, so pagination counts only matching jobs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobFilter {
    /// In one of these statuses.
    pub status: Vec<JobStatus>,
    /// Of one of these process ids (known or not).
    pub process: Vec<String>,
    /// Created at or after this instant, in the store's timestamp form
    /// (`YYYY-MM-DDTHH:MM:SS.sssZ`, UTC; `service::datetime` writes it).
    pub created_from: Option<String>,
    /// Created at or before this instant (same form).
    pub created_to: Option<String>,
    /// Run for at least this many seconds: from `started` to `finished`, or to now while
    /// running. A job that has not started has no duration and passes no duration bound.
    pub min_duration_s: Option<f64>,
    /// Run for at most this many seconds (as `min_duration_s`).
    pub max_duration_s: Option<f64>,
}

/// The database of the service. Every method is one atomic step: what it writes is committed
/// whole or not at all before it returns.
#[async_trait::async_trait]
pub trait Store: Send + Sync {
    /// Closes every connection (a file database checkpoints its log).
    async fn close(&self);

    /// A write that touches the database: readiness.
    async fn check_writable(&self) -> Result<(), StoreError>;

    /// The current time as the store writes it (RFC 3339 UTC with milliseconds).
    async fn now(&self) -> Result<String, StoreError>;

    // ---- tokens ----

    async fn insert_token(&self, hash: &str, station: &str) -> Result<(), StoreError>;
    async fn station_for_token(&self, hash: &str) -> Result<Option<String>, StoreError>;
    async fn token_count(&self) -> Result<i64, StoreError>;
    /// Deletes every token of `station`; returns how many. A revoked token is unknown to the
    /// next request.
    async fn revoke_tokens(&self, station: &str) -> Result<u64, StoreError>;

    // ---- nodes ----

    /// Whether other nodes may use this database at the same time. Then a job found running
    /// at start may be another node's: only its lease (`claim_job`) takes it back, never
    /// `requeue_interrupted`.
    fn is_shared(&self) -> bool;

    /// A stream that yields when any node queues a job or puts one back, so idle workers
    /// claim at once instead of at their next poll; `None` when the store has no such signal
    /// (one node: its routes wake its workers in process). Polling stays the fallback.
    async fn queue_wakes(&self) -> Result<Option<QueueWakes>, StoreError>;

    // ---- idempotency ----

    /// The response first given for `key` of `station`, if it was used before and its record
    /// has not expired. A record lives for the store's configured lifetime, and goes sooner
    /// with the resource it created (capture deleted, job dismissed or purged).
    async fn idempotent_response(
        &self,
        station: &str,
        key: &IdempotencyKey,
    ) -> Result<Option<StoredResponse>, StoreError>;

    // ---- calibrations ----

    /// Stores a calibration with its idempotency record (`response` is what a replay returns).
    async fn insert_calibration(
        &self,
        row: &CalibrationRow,
        key: Option<&IdempotencyKey>,
        response: Created<'_>,
    ) -> Result<Inserted, StoreError>;

    async fn calibration(
        &self,
        station: &str,
        id: &str,
    ) -> Result<Option<CalibrationRow>, StoreError>;

    // ---- captures ----

    /// Stores a capture and the blobs it refers to with its idempotency record.
    async fn insert_capture(
        &self,
        row: &CaptureRow,
        blobs: &[BlobRef],
        key: Option<&IdempotencyKey>,
        response: Created<'_>,
    ) -> Result<Inserted, StoreError>;

    async fn capture(&self, station: &str, id: &str) -> Result<Option<CaptureRow>, StoreError>;

    /// Deletes a capture no unfinished job uses, and its idempotency records; its finished jobs
    /// stay, results and provenance, without the capture (the caller then collects the blobs
    /// nothing refers to).
    async fn delete_capture(&self, station: &str, id: &str) -> Result<CaptureDeletion, StoreError>;

    // ---- jobs ----

    /// Queues a job with its idempotency record; `respond` gives the response to record from
    /// the stored row, and is what a new job returns. [`StoreError::UnknownCapture`] when the
    /// station has no such capture, [`StoreError::StationFull`] when the job would take the
    /// station over `job.max_unfinished` (both checked in the same transaction as the insert).
    async fn insert_job(
        &self,
        job: &NewJob,
        key: Option<&IdempotencyKey>,
        respond: JobResponse<'_>,
    ) -> Result<Inserted<(String, String)>, StoreError>;

    async fn job(&self, station: &str, id: &str) -> Result<Option<JobRow>, StoreError>;

    /// A station's jobs that pass `filter`, newest first, `limit` from `offset` (the filter is
    /// applied before the page is cut).
    async fn list_jobs(
        &self,
        station: &str,
        filter: &JobFilter,
        limit: i64,
        offset: i64,
    ) -> Result<Vec<JobRow>, StoreError>;

    /// A job's output files, by name.
    async fn job_results(&self, id: &str) -> Result<Vec<ResultRow>, StoreError>;

    /// Takes the next job for `worker`, fairly between stations: of the claimable jobs, those
    /// of the station with the fewest running jobs (live ones, heartbeating within `lease`),
    /// then of the station whose last claim is the oldest (a station never served first, see
    /// the `station_turns` table; among stations never served, the one whose oldest queued job
    /// is the oldest); within the station the highest priority, then the oldest.
    /// So `priority` orders only a station's own jobs, and stations with work take turns.
    /// Claimable are queued jobs and running ones whose worker stopped heartbeating `lease`
    /// ago (at-least-once). Exclusive: two concurrent claims never return the same job. A job whose row cannot be decoded (written by another
    /// version, or damaged) is never returned: it is failed with the reason, and the claim
    /// goes on to the next.
    async fn claim_job(&self, worker: &str, lease: Duration) -> Result<Option<JobRow>, StoreError>;

    /// How many of `station`'s jobs are unfinished (queued or running).
    async fn unfinished_jobs(&self, station: &str) -> Result<i64, StoreError>;

    /// Records progress and renews the lease; `false` when the job is no longer this worker's
    /// (dismissed, or reclaimed after a lost lease): the worker must stop it.
    async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        progress: f64,
        stage: &str,
    ) -> Result<bool, StoreError>;

    /// Records a running job's end (with its results); `false` if it was no longer this
    /// worker's, and then nothing is recorded.
    async fn finish_job(
        &self,
        id: &str,
        worker: &str,
        outcome: &Outcome,
    ) -> Result<bool, StoreError>;

    /// Puts a job this worker holds back in the queue (shutdown before it finished).
    async fn requeue_job(&self, id: &str, worker: &str) -> Result<bool, StoreError>;

    /// Puts a job this worker holds back in the queue with `message` saying why, not to be
    /// claimed before `delay` from now (its outputs did not fit on a full disk: it waits and
    /// runs again). Other jobs are claimed meanwhile. `false` if it was no longer this worker's.
    async fn defer_job(
        &self,
        id: &str,
        worker: &str,
        delay: Duration,
        message: &str,
    ) -> Result<bool, StoreError>;

    /// At the start of a single-node service every running job was interrupted (crash,
    /// kill -9): back to the queue. (Several nodes rely on the lease of `claim_job` instead.)
    async fn requeue_interrupted(&self) -> Result<u64, StoreError>;

    /// Dismisses a job (OGC dismiss): an unfinished one stops, a finished one loses its
    /// results; its idempotency records go. Returns the job as it is afterwards.
    async fn dismiss_job(&self, station: &str, id: &str) -> Result<Option<JobRow>, StoreError>;

    /// Number of jobs in each status (for metrics).
    async fn job_counts(&self) -> Result<Vec<(String, i64)>, StoreError>;

    // ---- retention ----

    /// Deletes jobs that finished more than `age` ago, with their results and idempotency
    /// records; returns how many.
    async fn purge_finished(&self, age: Duration) -> Result<u64, StoreError>;

    /// Deletes the expired idempotency records; returns how many.
    async fn purge_expired_keys(&self) -> Result<u64, StoreError>;

    /// Forgets blobs nothing refers to and returns their hashes (the caller deletes the files).
    async fn take_unreferenced_blobs(&self) -> Result<Vec<String>, StoreError>;

    /// Those of `hashes` that have no blob row (files on disk the store does not know).
    async fn unknown_blobs(&self, hashes: &[String]) -> Result<Vec<String>, StoreError>;

    // ---- the blob lock ----

    /// Takes the blob lock (see `service::blobs`) shared or exclusively, waiting for it, for
    /// every node on this database: SQLite (one node) holds it in process, PostgreSQL as a
    /// session-level advisory lock on a connection of its own. The lock is released by
    /// [`BlobLock::release`], or when the guard is dropped.
    async fn blob_lock(&self, mode: LockMode) -> Result<BlobLock, StoreError>;
}

/// How [`Store::blob_lock`] takes the blob lock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LockMode {
    /// With other shared holders: committing blobs and writing their rows.
    Shared,
    /// Alone: deleting blobs.
    Exclusive,
}

/// A hold on the blob lock of a backend, released by [`BlobHold::release`] or on drop.
#[async_trait::async_trait]
pub(crate) trait BlobHold: Send {
    /// Releases the lock (a drop releases it too, if less cheaply).
    async fn release(self: Box<Self>);
}

/// A hold on the blob lock ([`Store::blob_lock`]): released by [`BlobLock::release`], or when
/// dropped (even mid-way, e.g. when the task holding it is cancelled).
pub struct BlobLock(Option<Box<dyn BlobHold>>);

impl BlobLock {
    pub(crate) fn new(hold: impl BlobHold + 'static) -> Self {
        BlobLock(Some(Box::new(hold)))
    }

    /// Releases the lock now.
    pub async fn release(mut self) {
        if let Some(hold) = self.0.take() {
            hold.release().await;
        }
    }
}

impl std::fmt::Debug for BlobLock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("BlobLock")
    }
}

#[cfg(test)]
mod tests {
    use super::{redact, Database};
    use std::path::{Path, PathBuf};

    /// `--database` values: none is the data directory's file; `sqlite://` and `postgres://`
    /// URLs; anything else is refused saying what is accepted, without the password.
    #[test]
    fn database_urls_name_the_engine() {
        let default = Path::new("data/svdeblur.sqlite");
        let pick = |url| Database::from_url(url, default);
        assert_eq!(pick(None), Ok(Database::Sqlite(default.into())));
        assert_eq!(pick(Some(" ")), Ok(Database::Sqlite(default.into())));
        assert_eq!(
            pick(Some("sqlite:///var/lib/s.db")),
            Ok(Database::Sqlite(PathBuf::from("/var/lib/s.db")))
        );
        assert_eq!(
            pick(Some("sqlite:rel/s.db")),
            Ok(Database::Sqlite(PathBuf::from("rel/s.db")))
        );
        for url in [
            "postgres://u@h:5432/d",
            "postgresql://u:p@h/d?sslmode=require",
        ] {
            assert_eq!(pick(Some(url)), Ok(Database::Postgres(url.into())));
        }
        let refused = pick(Some("mysql://root:secret@h/d")).unwrap_err();
        assert!(
            refused.contains("postgres://") && refused.contains("sqlite://"),
            "{refused}"
        );
        assert!(!refused.contains("secret"), "{refused}");
        assert!(pick(Some("sqlite://x.db?mode=ro")).is_err());
        assert_eq!(redact("postgres://u:pw@h:1/d"), "postgres://u:***@h:1/d");
        assert_eq!(redact("postgres://u@h/d"), "postgres://u@h/d");
        let shown = Database::Postgres("postgres://svc:hunter2@db/svdeblur".into()).to_string();
        assert_eq!(shown, "PostgreSQL postgres://svc:***@db/svdeblur");
    }

    /// Handlers and workers reach the database through [`super::Store`] only: no file of the
    /// service outside `store/` names the SQL library, so a second backend needs no change there.
    #[test]
    fn only_the_store_names_the_sql_library() {
        fn walk(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
            for entry in std::fs::read_dir(dir).expect("source directory") {
                let path = entry.expect("directory entry").path();
                if path.is_dir() {
                    if path.file_name() != Some("store".as_ref()) {
                        walk(&path, out);
                    }
                } else if path.extension() == Some("rs".as_ref()) {
                    out.push(path);
                }
            }
        }
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/service");
        let mut files = Vec::new();
        walk(&root, &mut files);
        assert!(files.iter().any(|f| f.ends_with("routes/jobs.rs")));
        assert!(files.iter().any(|f| f.ends_with("service/worker.rs")));
        for f in files {
            let text = std::fs::read_to_string(&f).expect("source file");
            assert!(
                !text.contains("sqlx"),
                "{} names sqlx: only src/service/store/ may",
                f.display()
            );
        }
    }
}
