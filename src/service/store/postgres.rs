//! [`PostgresStore`]: the [`Store`] of several service nodes sharing one PostgreSQL database
//! (`--database postgres://...`). Every SQL statement of this backend is in this file, its
//! schema in `migrations/postgres/`; typed row fields are stored and read through [`codec`],
//! as SQLite's are, so both backends hold the same rows.
//!
//! What changes with several nodes: a job is claimed in a transaction that locks the next row
//! with `SELECT ... FOR UPDATE SKIP LOCKED` (concurrent claims on any node take different
//! jobs, none waits on another's lock); a running job's lease and heartbeats are the
//! database's clock (`heartbeat_at`), so nodes whose clocks differ agree on when a lease ran
//! out; a queued or re-queued job sends `NOTIFY` on [`QUEUE_CHANNEL`] with its commit, which
//! [`Store::queue_wakes`] turns into wakes for every node's idle workers. Times the API shows
//! are written by the database too, as RFC 3339 text, the form SQLite writes.

use std::time::Duration;

use sqlx::pool::PoolConnection;
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions, PgRow};
use sqlx::Postgres;

use super::codec;
use super::rows::JOB_COLUMNS;
use super::{
    BlobHold, BlobLock, BlobRef, CalibrationRow, CaptureDeletion, CaptureRow, Created,
    IdempotencyKey, Inserted, JobFilter, JobResponse, JobRow, LockMode, NewJob, Outcome,
    QueueWakes, ResultRow, Store, StoreError, StoredResponse,
};

/// The current UTC time with milliseconds, RFC 3339 (as SQLite's `strftime` writes it).
const NOW: &str =
    r#"to_char(clock_timestamp() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"')"#;

/// The time `$N` milliseconds ago in the form of [`NOW`] (text times compare in time order).
fn ago(param: &str) -> String {
    format!(
        r#"to_char((clock_timestamp() - {param}::float8 * interval '1 millisecond') AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"')"#
    )
}

/// The channel a queued job is announced on.
pub const QUEUE_CHANNEL: &str = "svdeblur_jobs";

/// SQLSTATE codes (PostgreSQL's errcodes appendix) the service answers differently.
const DISK_FULL: &str = "53100";
const FOREIGN_KEY_VIOLATION: &str = "23503";
/// The first key of the transaction lock a station's job inserts take (the second is the
/// station's hash): two 32-bit keys, a key space apart from every single 64-bit key.
const STATION_INSERT_LOCK: i32 = 0x5356_4a01;

/// What a PostgreSQL error (SQLSTATE `code`) means to a handler: a full disk; a server that
/// cannot take the work now (connection exceptions, insufficient resources, shutdown, a lost
/// serialization or deadlock race, a lock not available); `None` for anything else.
pub(super) fn classify(code: &str, _message: &str) -> Option<StoreError> {
    let unavailable = code.starts_with("08")
        || code.starts_with("53")
        || code.starts_with("57P")
        || matches!(code, "40001" | "40P01" | "55P03" | "55006");
    if code == DISK_FULL {
        Some(StoreError::StorageFull(String::new()))
    } else if unavailable {
        Some(StoreError::Unavailable(String::new()))
    } else {
        None
    }
}

/// Whether `e` is a foreign key violation (a row naming a capture that is gone).
fn is_foreign_key_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(db) if db.code().as_deref() == Some(FOREIGN_KEY_VIOLATION))
}

super::rows::row_decoders!(PgRow);

/// How long an idempotency record lives unless [`PostgresStore::with_idempotency_ttl`] says.
const DEFAULT_KEY_TTL: Duration = Duration::from_secs(24 * 3600);

/// Connections one node keeps open at most (its handlers, workers and sweeps share them).
const POOL_SIZE: u32 = 10;

/// The key of the blob lock, a session-level advisory lock ("svdblobs" in ASCII).
const BLOB_LOCK_KEY: i64 = 0x7376_6462_6c6f_6273;

/// Connections one node holds the blob lock on at once, at most: a pool of their own, so
/// holders waiting for their rows' queries never starve those queries of connections.
const LOCK_POOL_SIZE: u32 = 16;

/// The database of several nodes: a PostgreSQL server.
#[derive(Clone)]
pub struct PostgresStore {
    pool: PgPool,
    /// The connections the blob lock is held on (each holds it at most once).
    lock_pool: PgPool,
    key_ttl: Duration,
}

/// A hold on the blob lock: the advisory lock of [`BLOB_LOCK_KEY`] on one connection of the
/// lock pool. Released, the connection goes back to the pool unlocked; dropped without a
/// successful unlock (a cancelled wait, a failed query, a guard dropped by an error path),
/// the connection is detached from the pool and closed, and the server ends its session and
/// every lock of it: no connection returns to the pool locked.
struct PgBlobHold {
    conn: Option<PoolConnection<Postgres>>,
    mode: LockMode,
}

impl PgBlobHold {
    /// Closes the connection instead of returning it to the pool.
    fn discard(&mut self) {
        if let Some(conn) = self.conn.take() {
            let conn = conn.detach();
            match tokio::runtime::Handle::try_current() {
                Ok(runtime) => {
                    runtime.spawn(async move {
                        let _ = sqlx::Connection::close(conn).await;
                    });
                }
                // Dropping the connection closes its socket: the session ends all the same.
                Err(_) => drop(conn),
            }
        }
    }
}

impl Drop for PgBlobHold {
    fn drop(&mut self) {
        self.discard();
    }
}

#[async_trait::async_trait]
impl BlobHold for PgBlobHold {
    async fn release(mut self: Box<Self>) {
        let unlock = match self.mode {
            LockMode::Shared => "SELECT pg_advisory_unlock_shared($1)",
            LockMode::Exclusive => "SELECT pg_advisory_unlock($1)",
        };
        if let Some(conn) = self.conn.as_deref_mut() {
            let unlocked: Result<bool, _> = sqlx::query_scalar(unlock)
                .bind(BLOB_LOCK_KEY)
                .fetch_one(conn)
                .await;
            match unlocked {
                // Back to the pool, holding nothing.
                Ok(true) => drop(self.conn.take()),
                Ok(false) => tracing::error!("the blob lock was not held by its connection"),
                Err(e) => {
                    tracing::warn!("releasing the blob lock failed (closing its connection): {e}")
                }
            }
        }
        // Whatever is left is closed by the drop.
    }
}

/// The job list's filter after `station = $1` (see `JobFilter`): the status and process lists
/// as arrays (empty: any), the creation bounds as timestamps in the stored form (which sorts as
/// text), the duration bounds in seconds, a job's duration being from `started_at` to
/// `finished_at` or now, none before it has started.
const JOB_FILTER: &str = "(cardinality($2::text[]) = 0 OR status = ANY($2)) \
     AND (cardinality($3::text[]) = 0 OR process = ANY($3)) \
     AND ($4::text IS NULL OR created_at >= $4) \
     AND ($5::text IS NULL OR created_at <= $5) \
     AND (($6::float8 IS NULL AND $7::float8 IS NULL) OR (started_at IS NOT NULL AND status <> 'accepted' \
         AND ($6::float8 IS NULL OR extract(epoch FROM COALESCE(finished_at::timestamptz, clock_timestamp()) - started_at::timestamptz) >= $6) \
         AND ($7::float8 IS NULL OR extract(epoch FROM COALESCE(finished_at::timestamptz, clock_timestamp()) - started_at::timestamptz) <= $7)))";

fn millis(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

impl PostgresStore {
    /// Connects to `url` (`postgres://USER[:PASSWORD]@HOST[:PORT]/DATABASE[?OPTIONS]`) and
    /// applies the migrations in `migrations/postgres/` (sqlx takes an advisory lock, so nodes
    /// starting together apply them once).
    pub async fn connect(url: &str) -> Result<Self, StoreError> {
        let options: PgConnectOptions = url
            .parse()
            .map_err(|e| StoreError::Other(format!("--database: not a PostgreSQL URL: {e}")))?;
        let pool = PgPoolOptions::new()
            .max_connections(POOL_SIZE)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options.clone())
            .await?;
        sqlx::migrate!("./migrations/postgres").run(&pool).await?;
        // Holders wait on each other in the database, not for a connection: a long wait here
        // means as many commits or deletions are in progress on this node.
        let lock_pool = PgPoolOptions::new()
            .max_connections(LOCK_POOL_SIZE)
            .min_connections(0)
            .idle_timeout(Duration::from_secs(60))
            .acquire_timeout(Duration::from_secs(600))
            .connect_lazy_with(options);
        Ok(PostgresStore {
            pool,
            lock_pool,
            key_ttl: DEFAULT_KEY_TTL,
        })
    }

    /// Sets how long an idempotency record lives (a day by default).
    pub fn with_idempotency_ttl(mut self, ttl: Duration) -> Self {
        self.key_ttl = ttl;
        self
    }

    /// Records a blob in `tx` (a blob stored before keeps its first record).
    async fn insert_blob(
        tx: &mut sqlx::PgConnection,
        sha256: &str,
        size: i64,
    ) -> Result<(), sqlx::Error> {
        sqlx::query(&format!(
            "INSERT INTO blobs (sha256, size, created_at) VALUES ($1, $2, {NOW}) ON CONFLICT DO NOTHING"
        ))
        .bind(sha256)
        .bind(size)
        .execute(tx)
        .await?;
        Ok(())
    }

    /// The unexpired response recorded for `key` of `station`.
    async fn key_record(
        &self,
        conn: &mut sqlx::PgConnection,
        station: &str,
        key: &IdempotencyKey,
    ) -> Result<Option<StoredResponse>, sqlx::Error> {
        sqlx::query_as(&format!(
            "SELECT fingerprint, status, location, body FROM idempotency \
             WHERE station = $1 AND scope = $2 AND key = $3 AND created_at >= {}",
            ago("$4")
        ))
        .bind(station)
        .bind(key.scope)
        .bind(&key.key)
        .bind(millis(self.key_ttl))
        .fetch_optional(conn)
        .await
    }

    /// Records `key` in `tx` for the resource `target` (an expired record of the key is
    /// replaced); `Some(first response)` when another request won the race (its insert
    /// waits for the winner's commit on the primary key, then sees its row).
    async fn claim_key(
        &self,
        tx: &mut sqlx::PgConnection,
        station: &str,
        key: Option<&IdempotencyKey>,
        target: &str,
        response: Created<'_>,
    ) -> Result<Option<StoredResponse>, sqlx::Error> {
        let Some(key) = key else { return Ok(None) };
        sqlx::query(&format!(
            "DELETE FROM idempotency WHERE station = $1 AND scope = $2 AND key = $3 \
             AND created_at < {}",
            ago("$4")
        ))
        .bind(station)
        .bind(key.scope)
        .bind(&key.key)
        .bind(millis(self.key_ttl))
        .execute(&mut *tx)
        .await?;
        let done = sqlx::query(&format!(
            "INSERT INTO idempotency (station, scope, key, fingerprint, status, location, body, target, created_at) \
             VALUES ($1, $2, $3, $4, 201, $5, $6, $7, {NOW}) ON CONFLICT DO NOTHING"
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
        match self.key_record(tx, station, key).await? {
            Some(first) => Ok(Some(first)),
            None => Err(sqlx::Error::RowNotFound),
        }
    }

    /// Deletes in `tx` the idempotency records of the resource `target`.
    async fn forget_keys(tx: &mut sqlx::PgConnection, target: &str) -> Result<(), sqlx::Error> {
        sqlx::query("DELETE FROM idempotency WHERE target = $1")
            .bind(target)
            .execute(tx)
            .await?;
        Ok(())
    }

    /// Announces, with `tx`'s commit, that a job can be claimed.
    async fn announce(tx: &mut sqlx::PgConnection) -> Result<(), sqlx::Error> {
        sqlx::query("SELECT pg_notify($1, '')")
            .bind(QUEUE_CHANNEL)
            .execute(tx)
            .await?;
        Ok(())
    }
}

#[async_trait::async_trait]
impl Store for PostgresStore {
    async fn close(&self) {
        self.pool.close().await;
        self.lock_pool.close().await;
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
            "INSERT INTO tokens (hash, station, created_at) VALUES ($1, $2, {NOW})"
        ))
        .bind(hash)
        .bind(station)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn station_for_token(&self, hash: &str) -> Result<Option<String>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT station FROM tokens WHERE hash = $1")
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
        let done = sqlx::query("DELETE FROM tokens WHERE station = $1")
            .bind(station)
            .execute(&self.pool)
            .await?;
        Ok(done.rows_affected())
    }

    // ---- nodes ----

    /// Any number of nodes may use the server.
    fn is_shared(&self) -> bool {
        true
    }

    /// `LISTEN` on [`QUEUE_CHANNEL`] on a connection of its own, in a task that lives while
    /// the stream does. A lost connection is re-established at the next wait (notifications
    /// sent meanwhile are lost, so it wakes once then: the claim finds what was queued).
    async fn queue_wakes(&self) -> Result<Option<QueueWakes>, StoreError> {
        let mut listener = PgListener::connect_with(&self.pool).await?;
        listener.listen(QUEUE_CHANNEL).await?;
        let (tx, rx) = tokio::sync::mpsc::channel::<()>(1);
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    _ = tx.closed() => return,
                    got = listener.recv() => {
                        if let Err(e) = got {
                            tracing::warn!("listening for queued jobs: {e}; reconnecting");
                            tokio::time::sleep(Duration::from_secs(1)).await;
                        }
                        // Full: a wake is already waiting, which covers this one too.
                        let _ = tx.try_send(());
                    }
                }
            }
        });
        let wakes =
            futures_util::stream::unfold(
                rx,
                |mut rx| async move { rx.recv().await.map(|()| ((), rx)) },
            );
        Ok(Some(Box::pin(wakes)))
    }

    // ---- idempotency ----

    async fn idempotent_response(
        &self,
        station: &str,
        key: &IdempotencyKey,
    ) -> Result<Option<StoredResponse>, StoreError> {
        let mut conn = self.pool.acquire().await?;
        Ok(self.key_record(&mut conn, station, key).await?)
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
             VALUES ($1, $2, $3, $4, $5)",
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
        Ok(sqlx::query_as(
            "SELECT id, station, sha256, document, created_at FROM calibrations \
             WHERE id = $1 AND station = $2",
        )
        .bind(id)
        .bind(station)
        .fetch_optional(&self.pool)
        .await?)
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
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)",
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
        Ok(sqlx::query_as(
            "SELECT id, station, calibration_id, image_sha256, image_name, psd_sha256, width, \
             height, channels, samples, meta, created_at FROM captures WHERE id = $1 AND station = $2",
        )
        .bind(id)
        .bind(station)
        .fetch_optional(&self.pool)
        .await?)
    }

    async fn delete_capture(&self, station: &str, id: &str) -> Result<CaptureDeletion, StoreError> {
        let mut tx = self.pool.begin().await?;
        // The row lock waits for job inserts naming the capture (their foreign key check holds
        // a share lock on it) and makes later ones wait for this transaction: the count below
        // sees every job that will ever name the capture, and a job inserted after the
        // deletion fails its foreign key (an unknown capture).
        let exists: Option<i32> =
            sqlx::query_scalar("SELECT 1 FROM captures WHERE id = $1 AND station = $2 FOR UPDATE")
                .bind(id)
                .bind(station)
                .fetch_optional(&mut *tx)
                .await?;
        if exists.is_none() {
            return Ok(CaptureDeletion::NotFound);
        }
        let busy: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE capture_id = $1 AND status IN ('accepted', 'running')",
        )
        .bind(id)
        .fetch_one(&mut *tx)
        .await?;
        if busy > 0 {
            return Ok(CaptureDeletion::InUse(busy));
        }
        Self::forget_keys(&mut tx, id).await?;
        // Finished jobs keep their results and provenance but lose the link to the capture
        // (`jobs.capture_id` is `ON DELETE SET NULL`).
        sqlx::query("DELETE FROM captures WHERE id = $1")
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
        let unknown = || StoreError::UnknownCapture(job.capture_id.clone());
        let mut tx = self.pool.begin().await?;
        if let Some(limit) = job.max_unfinished {
            // Inserts of one station take turns (until their commit), so no two both count
            // the station under its limit; other stations' inserts do not wait.
            sqlx::query("SELECT pg_advisory_xact_lock($1, hashtext($2))")
                .bind(STATION_INSERT_LOCK)
                .bind(&job.station)
                .execute(&mut *tx)
                .await?;
            let unfinished: i64 = sqlx::query_scalar(
                "SELECT count(*) FROM jobs WHERE station = $1 AND status IN ('accepted', 'running')",
            )
            .bind(&job.station)
            .fetch_one(&mut *tx)
            .await?;
            if unfinished >= limit {
                let capture_known: bool = sqlx::query_scalar(
                    "SELECT EXISTS (SELECT 1 FROM captures WHERE id = $1 AND station = $2)",
                )
                .bind(&job.capture_id)
                .bind(&job.station)
                .fetch_one(&mut *tx)
                .await?;
                tx.rollback().await?;
                return Err(if capture_known {
                    StoreError::StationFull {
                        station: job.station.clone(),
                        limit,
                    }
                } else {
                    unknown()
                });
            }
        }
        // The capture is checked by the insert (of this station's captures) and by its foreign
        // key, which waits for a deletion in progress (see `delete_capture`).
        let row: Option<Raw> = sqlx::query_as(&format!(
            "INSERT INTO jobs (id, station, process, inputs, capture_id, priority, subscriber, \
             status, created_at, updated_at) SELECT $1, $2, $3, $4, $5, $6, $7, 'accepted', {NOW}, {NOW} \
             WHERE EXISTS (SELECT 1 FROM captures WHERE id = $5 AND station = $2) \
             RETURNING {JOB_COLUMNS}"
        ))
        .bind(&job.id)
        .bind(&job.station)
        .bind(codec::encode_process(job.process))
        .bind(codec::encode_inputs(&job.inputs))
        .bind(&job.capture_id)
        .bind(job.priority)
        .bind(job.subscriber.as_ref().map(codec::encode_subscriber))
        .fetch_optional(&mut *tx)
        .await
        .map_err(|e| {
            if is_foreign_key_violation(&e) {
                unknown()
            } else {
                e.into()
            }
        })?;
        let Some(row) = row else {
            tx.rollback().await?;
            return Err(unknown());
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
        Self::announce(&mut tx).await?;
        tx.commit().await?;
        Ok(Inserted::New((location, body)))
    }

    async fn job(&self, station: &str, id: &str) -> Result<Option<JobRow>, StoreError> {
        let row: Option<Raw> = sqlx::query_as(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1 AND station = $2"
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
        // Each list is bound as an array; an empty one is any.
        let status: Vec<String> = filter
            .status
            .iter()
            .map(|s| s.as_str().to_string())
            .collect();
        let rows: Vec<Raw> = sqlx::query_as(&format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE station = $1 AND {JOB_FILTER} \
             ORDER BY seq DESC LIMIT $8 OFFSET $9"
        ))
        .bind(station)
        .bind(status)
        .bind(&filter.process)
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
            "SELECT name, sha256, media_type, size FROM job_results WHERE job_id = $1 ORDER BY name",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?)
    }

    async fn claim_job(&self, worker: &str, lease: Duration) -> Result<Option<JobRow>, StoreError> {
        loop {
            let mut tx = self.pool.begin().await?;
            // The next claimable row, locked; rows another claim holds are skipped, not waited
            // for. A lease ran out by the database's clock.
            // Fair between stations (see `Store::claim_job`): fewest live running jobs, then
            // the oldest turn, then priority and age within the station.
            let seq: Option<(i64, String)> = sqlx::query_as(
                "SELECT j.seq, j.station FROM jobs j LEFT JOIN station_turns t ON t.station = j.station \
                 WHERE (j.status = 'accepted' AND (j.not_before IS NULL OR j.not_before <= clock_timestamp())) \
                 OR (j.status = 'running' AND j.heartbeat_at < clock_timestamp() - $1::float8 * interval '1 millisecond') \
                 ORDER BY (SELECT count(*) FROM jobs r WHERE r.station = j.station AND r.status = 'running' \
                     AND r.heartbeat_at >= clock_timestamp() - $1::float8 * interval '1 millisecond'), \
                 coalesce(t.turn, 0), \
                 (SELECT min(q.seq) FROM jobs q WHERE q.station = j.station AND q.status = 'accepted'), \
                 j.priority DESC, j.seq LIMIT 1 FOR UPDATE OF j SKIP LOCKED",
            )
            .bind(millis(lease))
            .fetch_optional(&mut *tx)
            .await?;
            let Some((seq, station)) = seq else {
                tx.commit().await?;
                return Ok(None);
            };
            sqlx::query(
                "INSERT INTO station_turns (station, turn) VALUES ($1, nextval('station_turn')) \
                 ON CONFLICT (station) DO UPDATE SET turn = EXCLUDED.turn",
            )
            .bind(&station)
            .execute(&mut *tx)
            .await?;
            let Raw(raw) = sqlx::query_as(&format!(
                "UPDATE jobs SET status = 'running', worker = $1, heartbeat_at = clock_timestamp(), \
                 attempts = attempts + 1, progress = 0, stage = 'claimed', message = NULL, \
                 started_at = {NOW}, updated_at = {NOW}, not_before = NULL WHERE seq = $2 RETURNING {JOB_COLUMNS}"
            ))
            .bind(worker)
            .bind(seq)
            .fetch_one(&mut *tx)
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
            "SELECT count(*) FROM jobs WHERE station = $1 AND status IN ('accepted', 'running')",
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
            "UPDATE jobs SET progress = $1, stage = $2, heartbeat_at = clock_timestamp(), updated_at = {NOW} \
             WHERE id = $3 AND worker = $4 AND status = 'running'"
        ))
        .bind(progress)
        .bind(stage)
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
            "UPDATE jobs SET status = $1, message = $2, provenance = $3, \
             progress = CASE WHEN $4 > 0 THEN $4 ELSE progress END, \
             stage = $1, finished_at = {NOW}, updated_at = {NOW} \
             WHERE id = $5 AND worker = $6 AND status = 'running'"
        ))
        .bind(status)
        .bind(message)
        .bind(provenance)
        .bind(progress)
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
                    "INSERT INTO job_results (job_id, name, sha256, media_type, size) VALUES ($1, $2, $3, $4, $5) \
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
        let mut tx = self.pool.begin().await?;
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'accepted', worker = NULL, heartbeat_at = NULL, stage = 'requeued', \
             progress = 0, updated_at = {NOW} WHERE id = $1 AND worker = $2 AND status = 'running'"
        ))
        .bind(id)
        .bind(worker)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() == 1 {
            Self::announce(&mut tx).await?;
        }
        tx.commit().await?;
        Ok(done.rows_affected() == 1)
    }

    async fn defer_job(
        &self,
        id: &str,
        worker: &str,
        delay: Duration,
        message: &str,
    ) -> Result<bool, StoreError> {
        // No NOTIFY: nothing can claim it before its time; the workers' polling finds it then.
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'accepted', worker = NULL, heartbeat_at = NULL, stage = 'waiting', \
             progress = 0, message = $1, \
             not_before = clock_timestamp() + $2::float8 * interval '1 millisecond', updated_at = {NOW} \
             WHERE id = $3 AND worker = $4 AND status = 'running'"
        ))
        .bind(message)
        .bind(millis(delay))
        .bind(id)
        .bind(worker)
        .execute(&self.pool)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn requeue_interrupted(&self) -> Result<u64, StoreError> {
        let mut tx = self.pool.begin().await?;
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'accepted', worker = NULL, heartbeat_at = NULL, stage = 'requeued', \
             progress = 0, updated_at = {NOW} WHERE status = 'running'"
        ))
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() > 0 {
            Self::announce(&mut tx).await?;
        }
        tx.commit().await?;
        Ok(done.rows_affected())
    }

    async fn dismiss_job(&self, station: &str, id: &str) -> Result<Option<JobRow>, StoreError> {
        let mut tx = self.pool.begin().await?;
        let done = sqlx::query(&format!(
            "UPDATE jobs SET status = 'dismissed', stage = 'dismissed', worker = NULL, \
             finished_at = COALESCE(finished_at, {NOW}), updated_at = {NOW} WHERE id = $1 AND station = $2"
        ))
        .bind(id)
        .bind(station)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() == 0 {
            return Ok(None);
        }
        sqlx::query("DELETE FROM job_results WHERE job_id = $1")
            .bind(id)
            .execute(&mut *tx)
            .await?;
        Self::forget_keys(&mut tx, id).await?;
        let row: Raw = sqlx::query_as(&format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"))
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
        let age = millis(age);
        let mut tx = self.pool.begin().await?;
        let old = format!(
            "SELECT id FROM jobs WHERE status IN ('successful', 'failed', 'dismissed') \
             AND finished_at < {}",
            ago("$1")
        );
        sqlx::query(&format!("DELETE FROM job_results WHERE job_id IN ({old})"))
            .bind(age)
            .execute(&mut *tx)
            .await?;
        sqlx::query(&format!("DELETE FROM idempotency WHERE target IN ({old})"))
            .bind(age)
            .execute(&mut *tx)
            .await?;
        let done = sqlx::query(&format!("DELETE FROM jobs WHERE id IN ({old})"))
            .bind(age)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(done.rows_affected())
    }

    async fn purge_expired_keys(&self) -> Result<u64, StoreError> {
        let done = sqlx::query(&format!(
            "DELETE FROM idempotency WHERE created_at < {}",
            ago("$1")
        ))
        .bind(millis(self.key_ttl))
        .execute(&self.pool)
        .await?;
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

    async fn blob_lock(&self, mode: LockMode) -> Result<BlobLock, StoreError> {
        // The hold owns the connection before the lock is asked for: a wait that is cancelled
        // or fails closes the connection, which may have been granted the lock meanwhile.
        let mut hold = PgBlobHold {
            conn: Some(self.lock_pool.acquire().await?),
            mode,
        };
        let lock = match mode {
            LockMode::Shared => "SELECT pg_advisory_lock_shared($1)",
            LockMode::Exclusive => "SELECT pg_advisory_lock($1)",
        };
        let conn = hold
            .conn
            .as_deref_mut()
            .expect("the hold has its connection");
        sqlx::query(lock).bind(BLOB_LOCK_KEY).execute(conn).await?;
        Ok(BlobLock::new(hold))
    }

    async fn unknown_blobs(&self, hashes: &[String]) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar(
            "SELECT h FROM unnest($1::text[]) WITH ORDINALITY AS u (h, n) \
             WHERE NOT EXISTS (SELECT 1 FROM blobs WHERE sha256 = u.h) ORDER BY n",
        )
        .bind(hashes)
        .fetch_all(&self.pool)
        .await?)
    }
}

/// The [`contract`](super::contract) on a fresh PostgreSQL database each, on the test
/// process's throwaway server ([`local_postgres`](crate::service::local_postgres)).
#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use futures_util::StreamExt;

    use super::super::contract;
    use super::*;
    use crate::service::local_postgres;

    async fn fresh_store() -> PostgresStore {
        let url = tokio::task::spawn_blocking(local_postgres::test_database)
            .await
            .unwrap()
            .unwrap_or_else(|e| panic!("{e}"));
        PostgresStore::connect(&url).await.unwrap()
    }

    async fn fresh() -> Arc<dyn Store> {
        Arc::new(fresh_store().await)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn claim_is_exclusive() {
        contract::claim_is_exclusive(fresh().await).await;
    }

    /// Claims from two stores (two nodes' pools) on one database never take the same job.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn claims_of_two_nodes_are_exclusive() {
        let url = tokio::task::spawn_blocking(local_postgres::test_database)
            .await
            .unwrap()
            .unwrap_or_else(|e| panic!("{e}"));
        let a: Arc<dyn Store> = Arc::new(PostgresStore::connect(&url).await.unwrap());
        let b: Arc<dyn Store> = Arc::new(PostgresStore::connect(&url).await.unwrap());
        let capture = contract::seed_capture(a.as_ref(), "cap").await;
        for i in 0..30 {
            contract::queue(a.as_ref(), &capture, &format!("job-{i:02}"), 0).await;
        }
        let mut claimers = tokio::task::JoinSet::new();
        for (w, store) in [a.clone(), b.clone(), a, b].into_iter().enumerate() {
            claimers.spawn(async move {
                let mut got = Vec::new();
                while let Some(job) = store
                    .claim_job(&format!("node-{w}"), Duration::from_secs(60))
                    .await
                    .unwrap()
                {
                    got.push(job.id);
                }
                got
            });
        }
        let mut all = Vec::new();
        while let Some(got) = claimers.join_next().await {
            all.extend(got.unwrap());
        }
        all.sort();
        let expected: Vec<String> = (0..30).map(|i| format!("job-{i:02}")).collect();
        assert_eq!(all, expected, "every job claimed exactly once");
    }

    /// The blob lock of two stores (two nodes) on one database: shared holds coexist, an
    /// exclusive hold waits for them and they for it; a guard dropped without its release
    /// (an error path) and a cancelled wait let the lock go all the same.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn blob_locks_of_two_nodes_exclude_each_other() {
        let url = tokio::task::spawn_blocking(local_postgres::test_database)
            .await
            .unwrap()
            .unwrap_or_else(|e| panic!("{e}"));
        let a = PostgresStore::connect(&url).await.unwrap();
        let b = PostgresStore::connect(&url).await.unwrap();
        let quiet = Duration::from_millis(300);
        let soon = Duration::from_secs(10);

        let shared_a = a.blob_lock(LockMode::Shared).await.unwrap();
        let shared_b = tokio::time::timeout(soon, b.blob_lock(LockMode::Shared))
            .await
            .expect("shared holds of two nodes coexist")
            .unwrap();
        assert!(
            tokio::time::timeout(quiet, a.blob_lock(LockMode::Exclusive))
                .await
                .is_err(),
            "an exclusive hold was granted beside shared ones"
        );
        shared_a.release().await;
        // Dropped, not released: its connection is closed, which ends the hold.
        drop(shared_b);
        let exclusive = tokio::time::timeout(soon, a.blob_lock(LockMode::Exclusive))
            .await
            .expect("the exclusive hold waits only for the holders")
            .unwrap();
        assert!(
            tokio::time::timeout(quiet, b.blob_lock(LockMode::Shared))
                .await
                .is_err(),
            "another node's shared hold was granted during an exclusive one"
        );
        drop(exclusive);
        let again = tokio::time::timeout(soon, b.blob_lock(LockMode::Exclusive))
            .await
            .expect("a dropped exclusive hold and a cancelled wait leave the lock free")
            .unwrap();
        again.release().await;
        // The released connections went back to the pool unlocked: both nodes get the lock.
        for store in [&a, &b, &a, &b] {
            tokio::time::timeout(soon, store.blob_lock(LockMode::Exclusive))
                .await
                .expect("a pooled connection holds no lock")
                .unwrap()
                .release()
                .await;
        }
    }

    #[tokio::test]
    async fn claim_order_is_priority_then_fifo() {
        contract::claim_order_is_priority_then_fifo(fresh().await).await;
    }

    #[tokio::test]
    async fn claims_take_turns_between_stations() {
        contract::claims_take_turns_between_stations(fresh().await).await;
    }

    #[tokio::test]
    async fn stations_are_held_to_their_limit() {
        contract::stations_are_held_to_their_limit(fresh().await).await;
    }

    #[tokio::test]
    async fn stale_and_interrupted_jobs_are_requeued() {
        contract::stale_and_interrupted_jobs_are_requeued(fresh().await).await;
    }

    #[tokio::test]
    async fn idempotency_records_round_trip() {
        contract::idempotency_records_round_trip(fresh().await).await;
    }

    #[tokio::test]
    async fn records_follow_their_resources() {
        contract::records_follow_their_resources(fresh().await).await;
    }

    #[tokio::test]
    async fn idempotency_records_expire() {
        let store = fresh_store()
            .await
            .with_idempotency_ttl(contract::SHORT_KEY_TTL);
        contract::idempotency_records_expire(Arc::new(store)).await;
    }

    #[tokio::test]
    async fn tokens_are_revoked_per_station() {
        contract::tokens_are_revoked_per_station(fresh().await).await;
    }

    #[tokio::test]
    async fn job_list_filters_before_paging() {
        contract::job_list_filters_before_paging(fresh().await).await;
    }

    #[tokio::test]
    async fn deferred_jobs_wait_their_turn() {
        contract::deferred_jobs_wait_their_turn(fresh().await).await;
    }

    /// A job queued through one store (node) wakes the listener of another within a second,
    /// and so does a job put back in the queue; a replayed insert sends nothing.
    #[tokio::test]
    async fn queued_jobs_wake_the_listeners_of_every_node() {
        let url = tokio::task::spawn_blocking(local_postgres::test_database)
            .await
            .unwrap()
            .unwrap_or_else(|e| panic!("{e}"));
        let api = PostgresStore::connect(&url).await.unwrap();
        let worker = PostgresStore::connect(&url).await.unwrap();
        let mut wakes = worker.queue_wakes().await.unwrap().expect("a wake stream");
        let soon = Duration::from_secs(5);
        let quiet = Duration::from_millis(300);
        assert!(
            tokio::time::timeout(quiet, wakes.next()).await.is_err(),
            "woken with nothing queued"
        );
        assert!(worker.is_shared());
        let capture = contract::seed_capture(&api, "cap").await;
        contract::queue(&api, &capture, "j1", 0).await;
        tokio::time::timeout(soon, wakes.next())
            .await
            .expect("the queued job woke the other node")
            .expect("the stream goes on");
        let claimed = worker
            .claim_job("w", Duration::from_secs(60))
            .await
            .unwrap()
            .unwrap();
        assert!(
            tokio::time::timeout(quiet, wakes.next()).await.is_err(),
            "a claim is no wake"
        );
        assert!(worker.requeue_job(&claimed.id, "w").await.unwrap());
        tokio::time::timeout(soon, wakes.next())
            .await
            .expect("the re-queued job woke the listener")
            .expect("the stream goes on");
    }

    /// A queued job whose row this version cannot read is failed by the claim, with the reason,
    /// and the next job is claimed instead.
    #[tokio::test]
    async fn an_unreadable_job_is_failed_not_claimed() {
        let store = fresh_store().await;
        let capture = contract::seed_capture(&store, "cap").await;
        contract::queue(&store, &capture, "good", 0).await;
        sqlx::query(
            "INSERT INTO jobs (id, station, process, inputs, capture_id, priority, status, \
             created_at, updated_at) VALUES ('bad', 'ground-1', 'sharpen', '{}', $1, 5, \
             'accepted', 't', 't')",
        )
        .bind(&capture)
        .execute(&store.pool)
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
                .fetch_one(&store.pool)
                .await
                .unwrap();
        assert_eq!(status, "failed");
        assert!(message.unwrap().contains("unknown process 'sharpen'"));
    }

    /// A server that does not answer is unavailable (503), not an internal error; SQLSTATEs
    /// map onto what handlers answer.
    #[tokio::test]
    async fn postgres_errors_map_to_what_handlers_answer() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let url = format!("postgres://nobody@127.0.0.1:{port}/none");
        match PostgresStore::connect(&url).await {
            Err(StoreError::Unavailable(_)) => {}
            Err(e) => panic!("a closed port: {e:?}"),
            Ok(_) => panic!("connected to a closed port"),
        }
        assert!(matches!(
            classify(DISK_FULL, "could not extend file"),
            Some(StoreError::StorageFull(_))
        ));
        for code in ["53300", "57P01", "08006", "40001"] {
            assert!(
                matches!(classify(code, ""), Some(StoreError::Unavailable(_))),
                "{code}"
            );
        }
        assert!(classify("23505", "duplicate key").is_none());
        match PostgresStore::connect("postgres://h:notaport/d").await {
            Err(StoreError::Other(m)) => assert!(m.contains("--database"), "{m}"),
            other => panic!("a bad URL: {:?}", other.err()),
        }
    }
}
