//! [`SqliteStore`]: the [`Store`] of one service node, a SQLite file (the default). Every SQL
//! statement of this backend is in this file, its schema in `migrations/sqlite/`; typed row
//! fields are stored and read through [`codec`].
//!
//! SQLite runs in WAL mode with `synchronous = FULL`: a committed upload or job survives kill -9
//! and power loss, and readers (job polling) never wait for the writer. The job claim is one
//! `UPDATE ... WHERE seq = (SELECT ...) RETURNING`, atomic because SQLite serialises writers.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteRow,
    SqliteSynchronous,
};

use super::codec;
use super::rows::JOB_COLUMNS;
use super::{
    BlobHold, BlobLock, BlobRef, CalibrationRow, CaptureDeletion, CaptureRow, Created,
    IdempotencyKey, Inserted, JobFilter, JobResponse, JobRow, LockMode, NewJob, Outcome,
    QueueWakes, ResultRow, Store, StoreError, StoredResponse,
};

/// `strftime` of the current UTC time with milliseconds, RFC 3339.
const NOW: &str = "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')";

/// SQLite's primary result codes the service answers differently (sqlite3.h).
const SQLITE_BUSY: &str = "5";
const SQLITE_LOCKED: &str = "6";
const SQLITE_FULL: &str = "13";

/// What a SQLite error code (`code`, `message`) means to a handler: `None` for anything but a
/// full disk or a busy database. Extended codes keep the primary code in their low byte.
pub(super) fn classify(code: Option<&str>, message: &str) -> Option<StoreError> {
    let primary = code
        .and_then(|c| c.parse::<i64>().ok())
        .map(|c| (c & 0xff).to_string());
    match primary.as_deref() {
        Some(SQLITE_FULL) => Some(StoreError::StorageFull(String::new())),
        _ if message.contains("full") => Some(StoreError::StorageFull(String::new())),
        Some(SQLITE_BUSY | SQLITE_LOCKED) => Some(StoreError::Unavailable(String::new())),
        _ => None,
    }
}

super::rows::row_decoders!(SqliteRow);

/// The unexpired response recorded for one key of a station and endpoint; the fourth parameter
/// is the lifetime modifier ([`SqliteStore::key_lifetime`]).
const IDEMPOTENCY_RECORD: &str = "SELECT fingerprint, status, location, body FROM idempotency \
     WHERE station = ? AND scope = ? AND key = ? \
     AND created_at >= strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ?)";

/// How long an idempotency record lives unless [`SqliteStore::with_idempotency_ttl`] says.
const DEFAULT_KEY_TTL: Duration = Duration::from_secs(24 * 3600);

/// The job list's filter ([`JobFilter`]), parameters ?2 to ?7: statuses and process ids as
/// JSON arrays (NULL: any), the creation bounds as timestamps in the stored form (which sorts
/// as text), the duration bounds in seconds, a job's duration being from `started_at` to
/// `finished_at` or now, none before it has started.
const JOB_FILTER: &str = "(?2 IS NULL OR status IN (SELECT value FROM json_each(?2))) \
     AND (?3 IS NULL OR process IN (SELECT value FROM json_each(?3))) \
     AND (?4 IS NULL OR created_at >= ?4) \
     AND (?5 IS NULL OR created_at <= ?5) \
     AND ((?6 IS NULL AND ?7 IS NULL) OR (started_at IS NOT NULL AND status <> 'accepted' \
         AND (?6 IS NULL OR (julianday(COALESCE(finished_at, strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))) - julianday(started_at)) * 86400.0 >= ?6) \
         AND (?7 IS NULL OR (julianday(COALESCE(finished_at, strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))) - julianday(started_at)) * 86400.0 <= ?7)))";

fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// The database of one service node: a SQLite file.
#[derive(Clone)]
pub struct SqliteStore {
    pool: SqlitePool,
    key_ttl: Duration,
    /// The blob lock: one process uses a SQLite file, so it is in process.
    blob_lock: Arc<tokio::sync::RwLock<()>>,
}

/// A hold on [`SqliteStore`]'s in-process blob lock.
struct SqliteBlobHold {
    _shared: Option<tokio::sync::OwnedRwLockReadGuard<()>>,
    _exclusive: Option<tokio::sync::OwnedRwLockWriteGuard<()>>,
}

#[async_trait::async_trait]
impl BlobHold for SqliteBlobHold {
    async fn release(self: Box<Self>) {}
}

impl SqliteStore {
    /// Opens (creating it if needed) `path` and applies the migrations in `migrations/sqlite/`.
    pub async fn open(path: &Path) -> Result<Self, StoreError> {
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
        sqlx::migrate!("./migrations/sqlite").run(&pool).await?;
        Ok(SqliteStore {
            pool,
            key_ttl: DEFAULT_KEY_TTL,
            blob_lock: Arc::new(tokio::sync::RwLock::new(())),
        })
    }

    /// Sets how long an idempotency record lives (a day by default).
    pub fn with_idempotency_ttl(mut self, ttl: Duration) -> Self {
        self.key_ttl = ttl;
        self
    }

    /// The `strftime` modifier of the oldest live idempotency record's time.
    fn key_lifetime(&self) -> String {
        format!("-{:.3} seconds", self.key_ttl.as_secs_f64())
    }

    /// Records a blob in `tx` (a blob stored before keeps its first record).
    async fn insert_blob(
        tx: &mut sqlx::SqliteConnection,
        sha256: &str,
        size: i64,
    ) -> Result<(), sqlx::Error> {
        sqlx::query(&format!(
            "INSERT INTO blobs (sha256, size, created_at) VALUES (?, ?, {NOW}) ON CONFLICT DO NOTHING"
        ))
        .bind(sha256)
        .bind(size)
        .execute(tx)
        .await?;
        Ok(())
    }

    /// Records `key` in `tx` for the resource `target` (an expired record of the key is
    /// replaced); `Some(first response)` when another request won the race.
    async fn claim_key(
        &self,
        tx: &mut sqlx::SqliteConnection,
        station: &str,
        key: Option<&IdempotencyKey>,
        target: &str,
        response: Created<'_>,
    ) -> Result<Option<StoredResponse>, sqlx::Error> {
        let Some(key) = key else { return Ok(None) };
        let lifetime = self.key_lifetime();
        sqlx::query(
            "DELETE FROM idempotency WHERE station = ? AND scope = ? AND key = ? \
             AND created_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ?)",
        )
        .bind(station)
        .bind(key.scope)
        .bind(&key.key)
        .bind(&lifetime)
        .execute(&mut *tx)
        .await?;
        let done = sqlx::query(&format!(
            "INSERT INTO idempotency (station, scope, key, fingerprint, status, location, body, target, created_at) \
             VALUES (?, ?, ?, ?, 201, ?, ?, ?, {NOW}) ON CONFLICT DO NOTHING"
        ))
        .bind(station)
        .bind(key.scope)
        .bind(&key.key)
        .bind(&key.fingerprint)
        .bind(response.location)
        .bind(response.body)
        .bind(target)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() == 1 {
            return Ok(None);
        }
        sqlx::query_as(IDEMPOTENCY_RECORD)
            .bind(station)
            .bind(key.scope)
            .bind(&key.key)
            .bind(&lifetime)
            .fetch_one(&mut *tx)
            .await
            .map(Some)
    }

    /// Deletes in `tx` the idempotency records of the resources `targets` selects (SQL with
    /// one parameter, `arg`).
    async fn forget_keys(
        tx: &mut sqlx::SqliteConnection,
        targets: &str,
        arg: &str,
    ) -> Result<(), sqlx::Error> {
        sqlx::query(&format!(
            "DELETE FROM idempotency WHERE target IN ({targets})"
        ))
        .bind(arg)
        .execute(tx)
        .await?;
        Ok(())
    }
}

#[async_trait::async_trait]
impl Store for SqliteStore {
    async fn close(&self) {
        self.pool.close().await;
    }

    async fn check_writable(&self) -> Result<(), StoreError> {
        sqlx::query(&format!(
            "INSERT INTO health (id, checked_at) VALUES (1, {NOW}) \
             ON CONFLICT (id) DO UPDATE SET checked_at = excluded.checked_at"
        ))
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn now(&self) -> Result<String, StoreError> {
        Ok(sqlx::query_scalar(&format!("SELECT {NOW}"))
            .fetch_one(&self.pool)
            .await?)
    }

    // ---- tokens ----

    async fn insert_token(&self, hash: &str, station: &str) -> Result<(), StoreError> {
        sqlx::query(&format!(
            "INSERT INTO tokens (hash, station, created_at) VALUES (?, ?, {NOW})"
        ))
        .bind(hash)
        .bind(station)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn station_for_token(&self, hash: &str) -> Result<Option<String>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT station FROM tokens WHERE hash = ?")
                .bind(hash)
                .fetch_optional(&self.pool)
                .await?,
        )
    }

    async fn token_count(&self) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar("SELECT COUNT(*) FROM tokens")
            .fetch_one(&self.pool)
            .await?)
    }

    async fn revoke_tokens(&self, station: &str) -> Result<u64, StoreError> {
        let done = sqlx::query("DELETE FROM tokens WHERE station = ?")
            .bind(station)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected())
    }

    // ---- nodes ----

    /// A SQLite file has one node.
    fn is_shared(&self) -> bool {
        false
    }

    /// The node's routes wake its workers in process.
    async fn queue_wakes(&self) -> Result<Option<QueueWakes>, StoreError> {
        Ok(None)
    }

    // ---- idempotency ----

    async fn idempotent_response(
        &self,
        station: &str,
        key: &IdempotencyKey,
    ) -> Result<Option<StoredResponse>, StoreError> {
        Ok(sqlx::query_as(IDEMPOTENCY_RECORD)
            .bind(station)
            .bind(key.scope)
            .bind(&key.key)
            .bind(self.key_lifetime())
            .fetch_optional(&self.pool)
            .await?)
    }

    // ---- calibrations ----

    async fn insert_calibration(
        &self,
        row: &CalibrationRow,
        key: Option<&IdempotencyKey>,
        response: Created<'_>,
    ) -> Result<Inserted, StoreError> {
        let mut tx = self.pool.begin().await?;
        if let Some(first) = self
            .claim_key(&mut tx, &row.station, key, &row.id, response)
            .await?
        {
            tx.rollback().await?;
            return Ok(Inserted::Replay(first));
        }
        sqlx::query(
            "INSERT INTO calibrations (id, station, sha256, document, created_at) \
             VALUES (?, ?, ?, ?, ?)",
        )
        .bind(&row.id)
        .bind(&row.station)
        .bind(&row.sha256)
        .bind(&row.document)
        .bind(&row.created_at)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Inserted::New(()))
    }

    async fn calibration(
        &self,
        station: &str,
        id: &str,
    ) -> Result<Option<CalibrationRow>, StoreError> {
        Ok(
            sqlx::query_as("SELECT * FROM calibrations WHERE id = ? AND station = ?")
                .bind(id)
                .bind(station)
                .fetch_optional(&self.pool)
                .await?,
        )
    }

    // ---- captures ----

    async fn insert_capture(
        &self,
        row: &CaptureRow,
        blobs: &[BlobRef],
        key: Option<&IdempotencyKey>,
        response: Created<'_>,
    ) -> Result<Inserted, StoreError> {
        let mut tx = self.pool.begin().await?;
        if let Some(first) = self
            .claim_key(&mut tx, &row.station, key, &row.id, response)
            .await?
        {
            tx.rollback().await?;
            return Ok(Inserted::Replay(first));
        }
        for b in blobs {
            Self::insert_blob(&mut tx, &b.sha256, b.size as i64).await?;
        }
        sqlx::query(
            "INSERT INTO captures (id, station, calibration_id, image_sha256, image_name, psd_sha256, \
             width, height, channels, samples, meta, created_at) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(&row.id)
        .bind(&row.station)
        .bind(&row.calibration_id)
        .bind(&row.image_sha256)
        .bind(&row.image_name)
        .bind(&row.psd_sha256)
        .bind(row.width)
        .bind(row.height)
        .bind(row.channels)
        .bind(row.samples)
        .bind(codec::encode_meta(&row.meta))
        .bind(&row.created_at)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Inserted::New(()))
    }

    async fn capture(&self, station: &str, id: &str) -> Result<Option<CaptureRow>, StoreError> {
        Ok(
            sqlx::query_as("SELECT * FROM captures WHERE id = ? AND station = ?")
                .bind(id)
                .bind(station)
                .fetch_optional(&self.pool)
                .await?,
        )
    }

    async fn delete_capture(&self, station: &str, id: &str) -> Result<CaptureDeletion, StoreError> {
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
        Self::forget_keys(&mut tx, "?", id).await?;
        // Finished jobs keep their results and provenance but lose the link to the capture
        // (`jobs.capture_id` is `ON DELETE SET NULL`).
        sqlx::query("DELETE FROM captures WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(CaptureDeletion::Deleted)
    }

    // ---- jobs ----

    async fn insert_job(
        &self,
        job: &NewJob,
        key: Option<&IdempotencyKey>,
        respond: JobResponse<'_>,
    ) -> Result<Inserted<(String, String)>, StoreError> {
        let mut tx = self.pool.begin().await?;
        // The capture and the station's limit are checked by the insert itself, under the
        // write lock: a deletion racing the request either happened before (no row: unknown
        // capture) or waits for the job, and no other insert runs between count and insert.
        let row: Option<Raw> = sqlx::query_as(&format!(
            "INSERT INTO jobs (id, station, process, inputs, capture_id, priority, subscriber, \
             status, created_at, updated_at) SELECT ?1, ?2, ?3, ?4, ?5, ?6, ?7, 'accepted', {NOW}, {NOW} \
             WHERE EXISTS (SELECT 1 FROM captures WHERE id = ?5 AND station = ?2) \
             AND (?8 IS NULL OR (SELECT count(*) FROM jobs WHERE station = ?2 \
                 AND status IN ('accepted', 'running')) < ?8) \
             RETURNING {JOB_COLUMNS}"
        ))
        .bind(&job.id)
        .bind(&job.station)
        .bind(codec::encode_process(job.process))
        .bind(codec::encode_inputs(&job.inputs))
        .bind(&job.capture_id)
        .bind(job.priority)
        .bind(job.subscriber.as_ref().map(codec::encode_subscriber))
        .bind(job.max_unfinished)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            let capture_known: bool = sqlx::query_scalar(
                "SELECT EXISTS (SELECT 1 FROM captures WHERE id = ? AND station = ?)",
            )
            .bind(&job.capture_id)
            .bind(&job.station)
            .fetch_one(&mut *tx)
            .await?;
            tx.rollback().await?;
            return Err(match (capture_known, job.max_unfinished) {
                (true, Some(limit)) => StoreError::StationFull {
                    station: job.station.clone(),
                    limit,
                },
                _ => StoreError::UnknownCapture(job.capture_id.clone()),
            });
        };
        let row = row.decode()?;
        let (location, body) = respond(&row);
        let response = Created {
            location: &location,
            body: &body,
        };
        if let Some(first) = self
            .claim_key(&mut tx, &job.station, key, &job.id, response)
            .await?
        {
            tx.rollback().await?;
            return Ok(Inserted::Replay(first));
        }
        tx.commit().await?;
        Ok(Inserted::New((location, body)))
    }

    async fn job(&self, station: &str, id: &str) -> Result<Option<JobRow>, StoreError> {
        let row: Option<Raw> = sqlx::query_as(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = ? AND station = ?"
        ))
        .bind(id)
        .bind(station)
        .fetch_optional(&self.pool)
        .await?;
        row.map(Raw::decode).transpose()
    }

    async fn list_jobs(
        &self,
        station: &str,
        filter: &JobFilter,
        limit: i64,
        offset: i64,
    ) -> Result<Vec<JobRow>, StoreError> {
        let any_of = |names: Vec<&str>| {
            (!names.is_empty()).then(|| serde_json::Value::from(names).to_string())
        };
        let rows: Vec<Raw> = sqlx::query_as(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE station = ?1 AND {JOB_FILTER} \
             ORDER BY seq DESC LIMIT ?8 OFFSET ?9"
        ))
        .bind(station)
        .bind(any_of(filter.status.iter().map(|s| s.as_str()).collect()))
        .bind(any_of(filter.process.iter().map(String::as_str).collect()))
        .bind(filter.created_from.as_deref())
        .bind(filter.created_to.as_deref())
        .bind(filter.min_duration_s)
        .bind(filter.max_duration_s)
        .bind(limit)
        .bind(offset)
        .fetch_all(&self.pool)
        .await?;
        decode_all(rows)
    }

    async fn job_results(&self, id: &str) -> Result<Vec<ResultRow>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT name, sha256, media_type, size FROM job_results WHERE job_id = ? ORDER BY name",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?)
    }

    async fn claim_job(&self, worker: &str, lease: Duration) -> Result<Option<JobRow>, StoreError> {
        loop {
            let now = now_ms();
            let stale = now - lease.as_millis() as i64;
            // One writer at a time (the UPDATE takes the write lock first): the choice, the
            // claim and the station's new turn are one step.
            let mut tx = self.pool.begin().await?;
            let raw: Option<Raw> = sqlx::query_as(&format!(
                "UPDATE jobs SET status = 'running', worker = ?1, heartbeat_ms = ?2, attempts = attempts + 1, \
                 progress = 0, stage = 'claimed', message = NULL, started_at = {NOW}, updated_at = {NOW}, \
                 not_before_ms = NULL \
                 WHERE seq = (SELECT j.seq FROM jobs j LEFT JOIN station_turns t ON t.station = j.station \
                     WHERE (j.status = 'accepted' AND (j.not_before_ms IS NULL OR j.not_before_ms <= ?2)) \
                     OR (j.status = 'running' AND j.heartbeat_ms < ?3) \
                     ORDER BY (SELECT count(*) FROM jobs r WHERE r.station = j.station \
                         AND r.status = 'running' AND r.heartbeat_ms >= ?3), \
                     coalesce(t.turn, 0), \
                     (SELECT min(q.seq) FROM jobs q WHERE q.station = j.station AND q.status = 'accepted'), \
                     j.priority DESC, j.seq LIMIT 1) \
                 RETURNING {JOB_COLUMNS}"
            ))
            .bind(worker)
            .bind(now)
            .bind(stale)
            .fetch_optional(&mut *tx)
            .await?;
            let Some(Raw(raw)) = raw else {
                tx.commit().await?;
                return Ok(None);
            };
            sqlx::query(
                "INSERT INTO station_turns (station, turn) \
                 VALUES (?1, (SELECT coalesce(max(turn), 0) + 1 FROM station_turns)) \
                 ON CONFLICT (station) DO UPDATE SET turn = excluded.turn",
            )
            .bind(&raw.station)
            .execute(&mut *tx)
            .await?;
            tx.commit().await?;
            let id = raw.id.clone();
            match codec::decode_job(raw) {
                Ok(row) => return Ok(Some(row)),
                Err(e) => {
                    tracing::error!(job = %id, "{e}: the job is failed");
                    let failed = Outcome::Failed {
                        message: e.to_string(),
                    };
                    self.finish_job(&id, worker, &failed).await?;
                }
            }
        }
    }

    async fn unfinished_jobs(&self, station: &str) -> Result<i64, StoreError> {
        Ok(sqlx::query_scalar(
            "SELECT count(*) FROM jobs WHERE station = ? AND status IN ('accepted', 'running')",
        )
        .bind(station)
        .fetch_one(&self.pool)
        .await?)
    }

    async fn heartbeat(
        &self,
        id: &str,
        worker: &str,
        progress: f64,
        stage: &str,
    ) -> Result<bool, StoreError> {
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

    async fn finish_job(
        &self,
        id: &str,
        worker: &str,
        outcome: &Outcome,
    ) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin().await?;
        let (status, message, provenance, progress) = match outcome {
            Outcome::Successful { provenance, .. } => (
                "successful",
                None,
                Some(codec::encode_provenance(provenance)),
                1.0,
            ),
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
                Self::insert_blob(&mut tx, &r.sha256, r.size).await?;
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

    async fn requeue_job(&self, id: &str, worker: &str) -> Result<bool, StoreError> {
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

    async fn defer_job(
        &self,
        id: &str,
        worker: &str,
        delay: Duration,
        message: &str,
    ) -> Result<bool, StoreError> {
        let not_before =
            now_ms().saturating_add(i64::try_from(delay.as_millis()).unwrap_or(i64::MAX));
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'accepted', worker = NULL, heartbeat_ms = NULL, stage = 'waiting', \
             progress = 0, message = ?, not_before_ms = ?, updated_at = {NOW} \
             WHERE id = ? AND worker = ? AND status = 'running'"
        ))
        .bind(message)
        .bind(not_before)
        .bind(id)
        .bind(worker)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn requeue_interrupted(&self) -> Result<u64, StoreError> {
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'accepted', worker = NULL, heartbeat_ms = NULL, stage = 'requeued', \
             progress = 0, updated_at = {NOW} WHERE status = 'running'"
        ))
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected())
    }

    async fn dismiss_job(&self, station: &str, id: &str) -> Result<Option<JobRow>, StoreError> {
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
        Self::forget_keys(&mut tx, "?", id).await?;
        let row: Raw = sqlx::query_as(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = ?"))
            .bind(id)
            .fetch_one(&mut *tx)
            .await?;
        tx.commit().await?;
        row.decode().map(Some)
    }

    async fn job_counts(&self) -> Result<Vec<(String, i64)>, StoreError> {
        Ok(
            sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status")
                .fetch_all(&self.pool)
                .await?,
        )
    }

    // ---- retention ----

    async fn purge_finished(&self, age: Duration) -> Result<u64, StoreError> {
        let modifier = format!("-{} seconds", age.as_secs());
        let mut tx = self.pool.begin().await?;
        let old = "SELECT id FROM jobs WHERE status IN ('successful', 'failed', 'dismissed') \
                   AND finished_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ?)";
        sqlx::query(&format!("DELETE FROM job_results WHERE job_id IN ({old})"))
            .bind(&modifier)
            .execute(&mut *tx)
            .await?;
        Self::forget_keys(&mut tx, old, &modifier).await?;
        let done = sqlx::query(&format!("DELETE FROM jobs WHERE id IN ({old})"))
            .bind(&modifier)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected())
    }

    async fn take_unreferenced_blobs(&self) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar(
            "DELETE FROM blobs WHERE sha256 NOT IN (SELECT image_sha256 FROM captures) \
             AND sha256 NOT IN (SELECT psd_sha256 FROM captures) \
             AND sha256 NOT IN (SELECT sha256 FROM job_results) RETURNING sha256",
        )
        .fetch_all(&self.pool)
        .await?)
    }

    async fn purge_expired_keys(&self) -> Result<u64, StoreError> {
        let done = sqlx::query(
            "DELETE FROM idempotency WHERE created_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ?)",
        )
        .bind(self.key_lifetime())
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected())
    }

    async fn blob_lock(&self, mode: LockMode) -> Result<BlobLock, StoreError> {
        let lock = self.blob_lock.clone();
        Ok(BlobLock::new(match mode {
            LockMode::Shared => SqliteBlobHold {
                _shared: Some(lock.read_owned().await),
                _exclusive: None,
            },
            LockMode::Exclusive => SqliteBlobHold {
                _shared: None,
                _exclusive: Some(lock.write_owned().await),
            },
        }))
    }

    async fn unknown_blobs(&self, hashes: &[String]) -> Result<Vec<String>, StoreError> {
        let list = serde_json::to_string(hashes).expect("hashes serialise");
        Ok(sqlx::query_scalar(
            "SELECT value FROM json_each(?) WHERE value NOT IN (SELECT sha256 FROM blobs)",
        )
        .bind(list)
        .fetch_all(&self.pool)
        .await?)
    }
}

/// The [`contract`](super::contract) on a fresh SQLite file each.
#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::super::contract;
    use super::*;

    async fn fresh() -> (tempfile::TempDir, Arc<dyn Store>) {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(&dir.path().join("svdeblur.db"))
            .await
            .unwrap();
        (dir, Arc::new(store))
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn claim_is_exclusive() {
        let (_dir, store) = fresh().await;
        contract::claim_is_exclusive(store).await;
    }

    #[tokio::test]
    async fn claim_order_is_priority_then_fifo() {
        let (_dir, store) = fresh().await;
        contract::claim_order_is_priority_then_fifo(store).await;
    }

    #[tokio::test]
    async fn claims_take_turns_between_stations() {
        let (_dir, store) = fresh().await;
        contract::claims_take_turns_between_stations(store).await;
    }

    #[tokio::test]
    async fn stations_are_held_to_their_limit() {
        let (_dir, store) = fresh().await;
        contract::stations_are_held_to_their_limit(store).await;
    }

    #[tokio::test]
    async fn job_list_filters_before_paging() {
        let (_dir, store) = fresh().await;
        contract::job_list_filters_before_paging(store).await;
    }

    #[tokio::test]
    async fn stale_and_interrupted_jobs_are_requeued() {
        let (_dir, store) = fresh().await;
        contract::stale_and_interrupted_jobs_are_requeued(store).await;
    }

    #[tokio::test]
    async fn deferred_jobs_wait_their_turn() {
        let (_dir, store) = fresh().await;
        contract::deferred_jobs_wait_their_turn(store).await;
    }

    #[tokio::test]
    async fn idempotency_records_round_trip() {
        let (_dir, store) = fresh().await;
        contract::idempotency_records_round_trip(store).await;
    }

    #[tokio::test]
    async fn records_follow_their_resources() {
        let (_dir, store) = fresh().await;
        contract::records_follow_their_resources(store).await;
    }

    #[tokio::test]
    async fn idempotency_records_expire() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(&dir.path().join("svdeblur.db"))
            .await
            .unwrap()
            .with_idempotency_ttl(contract::SHORT_KEY_TTL);
        contract::idempotency_records_expire(Arc::new(store)).await;
    }

    /// A database of the first schema with a finished job keeps the job and its results through
    /// the migration that lets jobs outlive their capture.
    #[tokio::test]
    async fn migrating_keeps_jobs_results_and_keys() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("svdeblur.db");
        let options = SqliteConnectOptions::new()
            .filename(&path)
            .create_if_missing(true)
            .foreign_keys(true);
        let pool = SqlitePool::connect_with(options).await.unwrap();
        let migrator = sqlx::migrate!("./migrations/sqlite");
        for m in migrator.iter().take(3) {
            sqlx::raw_sql(&m.sql).execute(&pool).await.unwrap();
        }
        sqlx::raw_sql(
            "INSERT INTO blobs VALUES ('b', 1, 't'); \
             INSERT INTO calibrations VALUES ('cal', 's', 'h', '{}', 't'); \
             INSERT INTO captures (id, station, calibration_id, image_sha256, image_name, \
                 psd_sha256, width, height, samples, meta, created_at) \
                 VALUES ('cap', 's', 'cal', 'b', 'i.png', 'b', 1, 1, 1, '{}', 't'); \
             INSERT INTO jobs (id, station, process, inputs, capture_id, status, created_at, \
                 updated_at) VALUES ('j', 's', 'psf', '{}', 'cap', 'successful', 't', 't'); \
             INSERT INTO job_results VALUES ('j', 'psf_grid.npy', 'b', 'x', 1); \
             INSERT INTO idempotency VALUES ('s', 'execution', 'k', 'f', 201, '/jobs/j', '{}', 't');",
        )
        .execute(&pool)
        .await
        .unwrap();
        // Mark the three applied, as sqlx would have.
        sqlx::raw_sql(
            "CREATE TABLE _sqlx_migrations (version BIGINT PRIMARY KEY, description TEXT NOT NULL, \
             installed_on TIMESTAMP NOT NULL DEFAULT CURRENT_TIMESTAMP, success BOOLEAN NOT NULL, \
             checksum BLOB NOT NULL, execution_time BIGINT NOT NULL)",
        )
        .execute(&pool)
        .await
        .unwrap();
        for m in migrator.iter().take(3) {
            sqlx::query(
                "INSERT INTO _sqlx_migrations (version, description, success, checksum, \
                 execution_time) VALUES (?, ?, 1, ?, 0)",
            )
            .bind(m.version)
            .bind(&*m.description)
            .bind(&*m.checksum)
            .execute(&pool)
            .await
            .unwrap();
        }
        pool.close().await;

        let store = SqliteStore::open(&path).await.unwrap();
        assert_eq!(store.job_results("j").await.unwrap().len(), 1);
        let job = store.job("s", "j").await.unwrap().unwrap();
        assert_eq!(job.capture_id.as_deref(), Some("cap"));
        let target: Option<String> =
            sqlx::query_scalar("SELECT target FROM idempotency WHERE key = 'k'")
                .fetch_one(&store.pool)
                .await
                .unwrap();
        assert_eq!(target.as_deref(), Some("j"));
    }

    /// A queued job whose row this version cannot read is failed by the claim, with the reason,
    /// and the next job is claimed instead.
    #[tokio::test]
    async fn an_unreadable_job_is_failed_not_claimed() {
        let (_dir, store) = fresh().await;
        let capture = contract::seed_capture(store.as_ref(), "cap").await;
        contract::queue(store.as_ref(), &capture, "good", 0).await;
        let sqlite = SqliteStore::open(&_dir.path().join("svdeblur.db"))
            .await
            .unwrap();
        sqlx::query(
            "INSERT INTO jobs (id, station, process, inputs, capture_id, priority, status, \
             created_at, updated_at) VALUES ('bad', 'ground-1', 'sharpen', '{}', ?, 5, \
             'accepted', 't', 't')",
        )
        .bind(&capture)
        .execute(&sqlite.pool)
        .await
        .unwrap();
        let claimed = store
            .claim_job("w", Duration::from_secs(60))
            .await
            .unwrap()
            .unwrap();
        assert_eq!(claimed.id, "good");
        let (status, message): (String, Option<String>) =
            sqlx::query_as("SELECT status, message FROM jobs WHERE id = 'bad'")
                .fetch_one(&sqlite.pool)
                .await
                .unwrap();
        assert_eq!(status, "failed");
        assert!(message.unwrap().contains("unknown process 'sharpen'"));
    }

    /// A database made by the version whose migrations lay directly in `migrations/` (a token
    /// of 'ground-old' stored by its `svdeblur token add`) opens with the migrations in
    /// `migrations/sqlite/`: sqlx checks each applied migration's version and checksum, and
    /// the files moved unchanged.
    #[tokio::test]
    async fn a_database_of_the_earlier_migration_layout_opens() {
        let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data/databases/five-sqlite-migrations.sqlite");
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("svdeblur.sqlite");
        std::fs::copy(&fixture, &path).unwrap();
        let store = SqliteStore::open(&path).await.unwrap();
        let hash =
            crate::service::auth::token_hash("0123456789abcdef0123456789abcdef0123456789abcdef");
        assert_eq!(
            store.station_for_token(&hash).await.unwrap().as_deref(),
            Some("ground-old")
        );
        let applied: Vec<(i64, Vec<u8>)> =
            sqlx::query_as("SELECT version, checksum FROM _sqlx_migrations ORDER BY version")
                .fetch_all(&store.pool)
                .await
                .unwrap();
        let migrator = sqlx::migrate!("./migrations/sqlite");
        let ours: Vec<(i64, Vec<u8>)> = migrator
            .iter()
            .map(|m| (m.version, m.checksum.to_vec()))
            .collect();
        assert_eq!(applied, ours);
    }

    #[tokio::test]
    async fn tokens_are_revoked_per_station() {
        let (_dir, store) = fresh().await;
        contract::tokens_are_revoked_per_station(store).await;
    }

    #[test]
    fn sqlite_errors_map_to_what_handlers_answer() {
        assert!(matches!(
            StoreError::from(sqlx::Error::PoolTimedOut),
            StoreError::Unavailable(_)
        ));
        assert!(matches!(
            StoreError::from(sqlx::Error::RowNotFound),
            StoreError::Other(_)
        ));
        assert!(matches!(
            classify(Some("13"), "database or disk is full"),
            Some(StoreError::StorageFull(_))
        ));
        // SQLITE_BUSY_SNAPSHOT (517) is a busy database.
        assert!(matches!(
            classify(Some("517"), "database is locked"),
            Some(StoreError::Unavailable(_))
        ));
        assert!(classify(Some("19"), "UNIQUE constraint failed").is_none());
    }
}
