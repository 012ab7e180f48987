//! The service's only door to its database: every SQL statement, and the job claim, live here
//! behind the methods of [`Store`]. Handlers and workers speak in rows and outcomes, never in SQL,
//! so a PostgreSQL backend (several API and worker nodes; the claim becomes
//! `FOR UPDATE SKIP LOCKED`) can replace this file without touching them.
//!
//! SQLite runs in WAL mode with `synchronous = FULL`: a committed upload or job survives kill -9
//! and power loss, and readers (job polling) never wait for the writer.

use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{FromRow, Row};
use utoipa::ToSchema;

/// `strftime` of the current UTC time with milliseconds, RFC 3339.
const NOW: &str = "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')";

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

#[derive(Debug, Clone, FromRow)]
pub struct CalibrationRow {
    pub id: String,
    pub station: String,
    pub sha256: String,
    pub document: String,
    pub created_at: String,
}

#[derive(Debug, Clone, FromRow)]
pub struct CaptureRow {
    pub id: String,
    pub station: String,
    pub calibration_id: String,
    pub image_sha256: String,
    pub image_name: String,
    pub psd_sha256: String,
    pub width: i64,
    pub height: i64,
    pub samples: i64,
    pub meta: String,
    pub created_at: String,
}

#[derive(Debug, Clone)]
pub struct JobRow {
    pub id: String,
    pub station: String,
    pub process: String,
    pub inputs: String,
    pub capture_id: String,
    pub priority: i64,
    pub status: JobStatus,
    pub progress: f64,
    pub stage: Option<String>,
    pub message: Option<String>,
    pub attempts: i64,
    pub provenance: Option<String>,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub updated_at: String,
}

impl<'r> FromRow<'r, sqlx::sqlite::SqliteRow> for JobRow {
    fn from_row(row: &'r sqlx::sqlite::SqliteRow) -> sqlx::Result<Self> {
        let status: String = row.try_get("status")?;
        Ok(JobRow {
            id: row.try_get("id")?,
            station: row.try_get("station")?,
            process: row.try_get("process")?,
            inputs: row.try_get("inputs")?,
            capture_id: row.try_get("capture_id")?,
            priority: row.try_get("priority")?,
            status: status
                .parse()
                .map_err(|e: String| sqlx::Error::Decode(e.into()))?,
            progress: row.try_get("progress")?,
            stage: row.try_get("stage")?,
            message: row.try_get("message")?,
            attempts: row.try_get("attempts")?,
            provenance: row.try_get("provenance")?,
            created_at: row.try_get("created_at")?,
            started_at: row.try_get("started_at")?,
            finished_at: row.try_get("finished_at")?,
            updated_at: row.try_get("updated_at")?,
        })
    }
}

const JOB_COLUMNS: &str = "id, station, process, inputs, capture_id, priority, status, progress, \
     stage, message, attempts, provenance, created_at, started_at, finished_at, updated_at";

/// One output file of a job.
#[derive(Debug, Clone, FromRow)]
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
    pub scope: &'static str,
    pub key: String,
    pub fingerprint: String,
}

/// The response recorded for an idempotency key.
#[derive(Debug, Clone, FromRow)]
pub struct StoredResponse {
    pub fingerprint: String,
    pub status: i64,
    pub location: String,
    pub body: String,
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
    pub process: String,
    pub inputs: String,
    pub capture_id: String,
    pub priority: i64,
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
        provenance: String,
    },
    Failed {
        message: String,
    },
}

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// The database of one service node.
#[derive(Clone)]
pub struct Store {
    pool: SqlitePool,
}

impl Store {
    /// Opens (creating it if needed) `path` and applies the migrations in `migrations/`.
    pub async fn open(path: &Path) -> Result<Self, sqlx::Error> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(10));
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(options)
            .await?;
        sqlx::migrate!("./migrations").run(&pool).await?;
        Ok(Store { pool })
    }

    /// Closes every connection (checkpointing the WAL).
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// A write that touches the database file: readiness.
    pub async fn check_writable(&self) -> Result<(), sqlx::Error> {
        sqlx::query(&format!(
            "INSERT INTO health (id, checked_at) VALUES (1, {NOW}) \
             ON CONFLICT (id) DO UPDATE SET checked_at = excluded.checked_at"
        ))
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    // ---- tokens ----

    pub async fn insert_token(&self, hash: &str, station: &str) -> Result<(), sqlx::Error> {
        sqlx::query(&format!(
            "INSERT INTO tokens (hash, station, created_at) VALUES (?, ?, {NOW})"
        ))
        .bind(hash)
        .bind(station)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    pub async fn station_for_token(&self, hash: &str) -> Result<Option<String>, sqlx::Error> {
        sqlx::query_scalar("SELECT station FROM tokens WHERE hash = ?")
            .bind(hash)
            .fetch_optional(&self.pool)
            .await
    }

    pub async fn token_count(&self) -> Result<i64, sqlx::Error> {
        sqlx::query_scalar("SELECT COUNT(*) FROM tokens")
            .fetch_one(&self.pool)
            .await
    }

    // ---- idempotency ----

    /// The response first given for `key`, if it was used before.
    pub async fn idempotent_response(
        &self,
        station: &str,
        key: &IdempotencyKey,
    ) -> Result<Option<StoredResponse>, sqlx::Error> {
        sqlx::query_as(
            "SELECT fingerprint, status, location, body FROM idempotency \
             WHERE station = ? AND scope = ? AND key = ?",
        )
        .bind(station)
        .bind(key.scope)
        .bind(&key.key)
        .fetch_optional(&self.pool)
        .await
    }

    /// Records `key` in `tx`; `Some(first response)` when another request won the race.
    async fn claim_key(
        tx: &mut sqlx::SqliteConnection,
        station: &str,
        key: Option<&IdempotencyKey>,
        status: u16,
        location: &str,
        body: &str,
    ) -> Result<Option<StoredResponse>, sqlx::Error> {
        let Some(key) = key else { return Ok(None) };
        let done = sqlx::query(&format!(
            "INSERT INTO idempotency (station, scope, key, fingerprint, status, location, body, created_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, {NOW}) ON CONFLICT DO NOTHING"
        ))
        .bind(station)
        .bind(key.scope)
        .bind(&key.key)
        .bind(&key.fingerprint)
        .bind(status as i64)
        .bind(location)
        .bind(body)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() == 1 {
            return Ok(None);
        }
        sqlx::query_as(
            "SELECT fingerprint, status, location, body FROM idempotency \
             WHERE station = ? AND scope = ? AND key = ?",
        )
        .bind(station)
        .bind(key.scope)
        .bind(&key.key)
        .fetch_one(&mut *tx)
        .await
        .map(Some)
    }

    // ---- calibrations ----

    pub async fn insert_calibration(&self, row: &CalibrationRow) -> Result<(), sqlx::Error> {
        sqlx::query(
            "INSERT INTO calibrations (id, station, sha256, document, created_at) \
             VALUES (?, ?, ?, ?, ?)",
        )
        .bind(&row.id)
        .bind(&row.station)
        .bind(&row.sha256)
        .bind(&row.document)
        .bind(&row.created_at)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    pub async fn calibration(
        &self,
        station: &str,
        id: &str,
    ) -> Result<Option<CalibrationRow>, sqlx::Error> {
        sqlx::query_as("SELECT * FROM calibrations WHERE id = ? AND station = ?")
            .bind(id)
            .bind(station)
            .fetch_optional(&self.pool)
            .await
    }

    /// The current time as the store writes it.
    pub async fn now(&self) -> Result<String, sqlx::Error> {
        sqlx::query_scalar(&format!("SELECT {NOW}"))
            .fetch_one(&self.pool)
            .await
    }

    // ---- captures ----

    /// Stores a capture and the blobs it refers to in one transaction, with its idempotency
    /// record (`status`, `location`, `body` are the response to replay).
    pub async fn insert_capture(
        &self,
        row: &CaptureRow,
        blobs: &[BlobRef],
        key: Option<&IdempotencyKey>,
        location: &str,
        body: &str,
    ) -> Result<Inserted, sqlx::Error> {
        let mut tx = self.pool.begin().await?;
        if let Some(first) =
            Self::claim_key(&mut tx, &row.station, key, 201, location, body).await?
        {
            tx.rollback().await?;
            return Ok(Inserted::Replay(first));
        }
        for b in blobs {
            sqlx::query(&format!(
                "INSERT INTO blobs (sha256, size, created_at) VALUES (?, ?, {NOW}) ON CONFLICT DO NOTHING"
            ))
            .bind(&b.sha256)
            .bind(b.size as i64)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query(
            "INSERT INTO captures (id, station, calibration_id, image_sha256, image_name, psd_sha256, \
             width, height, samples, meta, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&row.id)
        .bind(&row.station)
        .bind(&row.calibration_id)
        .bind(&row.image_sha256)
        .bind(&row.image_name)
        .bind(&row.psd_sha256)
        .bind(row.width)
        .bind(row.height)
        .bind(row.samples)
        .bind(&row.meta)
        .bind(&row.created_at)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Inserted::New(()))
    }

    pub async fn capture(
        &self,
        station: &str,
        id: &str,
    ) -> Result<Option<CaptureRow>, sqlx::Error> {
        sqlx::query_as("SELECT * FROM captures WHERE id = ? AND station = ?")
            .bind(id)
            .bind(station)
            .fetch_optional(&self.pool)
            .await
    }

    /// Deletes a capture no unfinished job uses, with its finished jobs (the caller then collects
    /// the blobs nothing refers to).
    pub async fn delete_capture(
        &self,
        station: &str,
        id: &str,
    ) -> Result<CaptureDeletion, sqlx::Error> {
        let mut tx = self.pool.begin().await?;
        // A write first: the transaction holds the write lock from its start (a read that
        // upgrades later could fail with SQLITE_BUSY under concurrent writers).
        let exists =
            sqlx::query("UPDATE captures SET station = station WHERE id = ? AND station = ?")
                .bind(id)
                .bind(station)
                .execute(&mut *tx)
                .await?
                .rows_affected();
        if exists == 0 {
            return Ok(CaptureDeletion::NotFound);
        }
        let busy: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE capture_id = ? AND status IN ('accepted', 'running')",
        )
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        if busy > 0 {
            return Ok(CaptureDeletion::InUse(busy));
        }
        // Finished jobs keep their results and provenance but lose the link to the capture.
        sqlx::query(
            "DELETE FROM job_results WHERE job_id IN (SELECT id FROM jobs WHERE capture_id = ?)",
        )
        .bind(id)
        .execute(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM jobs WHERE capture_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM captures WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(CaptureDeletion::Deleted)
    }

    // ---- jobs ----

    /// Queues a job with its idempotency record; `respond` gives the response to record
    /// (`location`, `body`) from the stored row, and is what a new job returns.
    pub async fn insert_job(
        &self,
        job: &NewJob,
        key: Option<&IdempotencyKey>,
        respond: impl FnOnce(&JobRow) -> (String, String),
    ) -> Result<Inserted<(String, String)>, sqlx::Error> {
        let mut tx = self.pool.begin().await?;
        let row: JobRow = sqlx::query_as(&format!(
            "INSERT INTO jobs (id, station, process, inputs, capture_id, priority, status, \
             created_at, updated_at) VALUES (?, ?, ?, ?, ?, ?, 'accepted', {NOW}, {NOW}) \
             RETURNING {JOB_COLUMNS}"
        ))
        .bind(&job.id)
        .bind(&job.station)
        .bind(&job.process)
        .bind(&job.inputs)
        .bind(&job.capture_id)
        .bind(job.priority)
        .fetch_one(&mut *tx)
        .await?;
        let (location, body) = respond(&row);
        if let Some(first) =
            Self::claim_key(&mut tx, &job.station, key, 201, &location, &body).await?
        {
            tx.rollback().await?;
            return Ok(Inserted::Replay(first));
        }
        tx.commit().await?;
        Ok(Inserted::New((location, body)))
    }

    pub async fn job(&self, station: &str, id: &str) -> Result<Option<JobRow>, sqlx::Error> {
        sqlx::query_as(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = ? AND station = ?"
        ))
        .bind(id)
        .bind(station)
        .fetch_optional(&self.pool)
        .await
    }

    /// A station's jobs, newest first, optionally of one status and one process.
    pub async fn list_jobs(
        &self,
        station: &str,
        status: Option<JobStatus>,
        process: Option<&str>,
        limit: i64,
        offset: i64,
    ) -> Result<Vec<JobRow>, sqlx::Error> {
        sqlx::query_as(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE station = ?1 AND (?2 IS NULL OR status = ?2) \
             AND (?3 IS NULL OR process = ?3) ORDER BY seq DESC LIMIT ?4 OFFSET ?5"
        ))
        .bind(station)
        .bind(status.map(JobStatus::as_str))
        .bind(process)
        .bind(limit)
        .bind(offset)
        .fetch_all(&self.pool)
        .await
    }

    pub async fn job_results(&self, id: &str) -> Result<Vec<ResultRow>, sqlx::Error> {
        sqlx::query_as(
            "SELECT name, sha256, media_type, size FROM job_results WHERE job_id = ? ORDER BY name",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await
    }

    /// Takes the next job: highest priority, then oldest; also one whose worker stopped
    /// heartbeating `lease` ago (at-least-once). Atomic: SQLite serialises writers.
    pub async fn claim_job(
        &self,
        worker: &str,
        lease: Duration,
    ) -> Result<Option<JobRow>, sqlx::Error> {
        let now = now_ms();
        sqlx::query_as(&format!(
            "UPDATE jobs SET status = 'running', worker = ?, heartbeat_ms = ?, attempts = attempts + 1, \
             progress = 0, stage = 'claimed', message = NULL, started_at = {NOW}, updated_at = {NOW} \
             WHERE seq = (SELECT seq FROM jobs WHERE status = 'accepted' \
                 OR (status = 'running' AND heartbeat_ms < ?) ORDER BY priority DESC, seq LIMIT 1) \
             RETURNING {JOB_COLUMNS}"
        ))
        .bind(worker)
        .bind(now)
        .bind(now - lease.as_millis() as i64)
        .fetch_optional(&self.pool)
        .await
    }

    /// Records progress and renews the lease; `false` when the job is no longer this worker's
    /// (dismissed, or reclaimed after a lost lease): the worker must stop it.
    pub async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        progress: f64,
        stage: &str,
    ) -> Result<bool, sqlx::Error> {
        let done = sqlx::query(&format!(
            "UPDATE jobs SET progress = ?, stage = ?, heartbeat_ms = ?, updated_at = {NOW} \
             WHERE id = ? AND worker = ? AND status = 'running'"
        ))
        .bind(progress)
        .bind(stage)
        .bind(now_ms())
        .bind(id)
        .bind(worker)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Records a running job's end; `false` if it was no longer this worker's.
    pub async fn finish_job(
        &self,
        id: &str,
        worker: &str,
        outcome: &Outcome,
    ) -> Result<bool, sqlx::Error> {
        let mut tx = self.pool.begin().await?;
        let (status, message, provenance, progress) = match outcome {
            Outcome::Successful { provenance, .. } => {
                ("successful", None, Some(provenance.as_str()), 1.0)
            }
            Outcome::Failed { message } => ("failed", Some(message.as_str()), None, 0.0),
        };
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = ?, message = ?, provenance = ?, progress = CASE WHEN ? > 0 THEN ? ELSE progress END, \
             stage = ?, finished_at = {NOW}, updated_at = {NOW} \
             WHERE id = ? AND worker = ? AND status = 'running'"
        ))
        .bind(status)
        .bind(message)
        .bind(provenance)
        .bind(progress)
        .bind(progress)
        .bind(status)
        .bind(id)
        .bind(worker)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() != 1 {
            tx.rollback().await?;
            return Ok(false);
        }
        if let Outcome::Successful { results, .. } = outcome {
            for r in results {
                sqlx::query(&format!(
                    "INSERT INTO blobs (sha256, size, created_at) VALUES (?, ?, {NOW}) ON CONFLICT DO NOTHING"
                ))
                .bind(&r.sha256)
                .bind(r.size)
                .execute(&mut *tx)
                .await?;
                sqlx::query(
                    "INSERT INTO job_results (job_id, name, sha256, media_type, size) VALUES (?, ?, ?, ?, ?) \
                     ON CONFLICT (job_id, name) DO UPDATE SET sha256 = excluded.sha256, \
                     media_type = excluded.media_type, size = excluded.size",
                )
                .bind(id)
                .bind(&r.name)
                .bind(&r.sha256)
                .bind(&r.media_type)
                .bind(r.size)
                .execute(&mut *tx)
                .await?;
            }
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Puts a job this worker holds back in the queue (shutdown before it finished).
    pub async fn requeue_job(&self, id: &str, worker: &str) -> Result<bool, sqlx::Error> {
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'accepted', worker = NULL, heartbeat_ms = NULL, stage = 'requeued', \
             progress = 0, updated_at = {NOW} WHERE id = ? AND worker = ? AND status = 'running'"
        ))
        .bind(id)
        .bind(worker)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// At start of a single-node service every running job was interrupted (crash, kill -9):
    /// back to the queue. (Several nodes would rely on the lease in [`Self::claim_job`] instead.)
    pub async fn requeue_interrupted(&self) -> Result<u64, sqlx::Error> {
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'accepted', worker = NULL, heartbeat_ms = NULL, stage = 'requeued', \
             progress = 0, updated_at = {NOW} WHERE status = 'running'"
        ))
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected())
    }

    /// Dismisses a job (OGC dismiss): an unfinished one stops, a finished one loses its results.
    /// Returns the job as it is afterwards.
    pub async fn dismiss_job(
        &self,
        station: &str,
        id: &str,
    ) -> Result<Option<JobRow>, sqlx::Error> {
        let mut tx = self.pool.begin().await?;
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'dismissed', stage = 'dismissed', worker = NULL, \
             finished_at = COALESCE(finished_at, {NOW}), updated_at = {NOW} WHERE id = ? AND station = ?"
        ))
        .bind(id)
        .bind(station)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() == 0 {
            return Ok(None);
        }
        sqlx::query("DELETE FROM job_results WHERE job_id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let row = sqlx::query_as(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?"))
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(Some(row))
    }

    /// Number of jobs in each status (for metrics).
    pub async fn job_counts(&self) -> Result<Vec<(String, i64)>, sqlx::Error> {
        sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status")
            .fetch_all(&self.pool)
            .await
    }

    // ---- retention ----

    /// Deletes jobs that finished more than `age` ago, with their results; returns how many.
    pub async fn purge_finished(&self, age: Duration) -> Result<u64, sqlx::Error> {
        let modifier = format!("-{} seconds", age.as_secs());
        let mut tx = self.pool.begin().await?;
        let old = "SELECT id FROM jobs WHERE status IN ('successful', 'failed', 'dismissed') \
                   AND finished_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ?)";
        sqlx::query(&format!("DELETE FROM job_results WHERE job_id IN ({old})"))
            .bind(&modifier)
            .execute(&mut *tx)
            .await?;
        let done = sqlx::query(&format!("DELETE FROM jobs WHERE id IN ({old})"))
            .bind(&modifier)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected())
    }

    /// Forgets blobs nothing refers to and returns their hashes (the caller deletes the files).
    pub async fn take_unreferenced_blobs(&self) -> Result<Vec<String>, sqlx::Error> {
        sqlx::query_scalar(
            "DELETE FROM blobs WHERE sha256 NOT IN (SELECT image_sha256 FROM captures) \
             AND sha256 NOT IN (SELECT psd_sha256 FROM captures) \
             AND sha256 NOT IN (SELECT sha256 FROM job_results) RETURNING sha256",
        )
        .fetch_all(&self.pool)
        .await
    }
}
