//! How both engines read the store's rows: [`row_decoders!`] gives every row type its sqlx
//! `FromRow` for one engine's row type (`SqliteRow`, `PgRow`), so that the mapping of columns to
//! fields is written once; `sqlite.rs` and `postgres.rs` each invoke it with their row type, and
//! both select a job's columns as [`JOB_COLUMNS`] lists them.

/// The columns of a job row, in the order [`codec::RawJob`](super::codec::RawJob) has them.
pub const JOB_COLUMNS: &str =
    "id, station, process, inputs, capture_id, priority, status, progress, \
     stage, message, attempts, provenance, subscriber, created_at, started_at, finished_at, \
     updated_at";

/// Implements `FromRow<'_, $row>` for a row type read from the columns of its fields' names.
macro_rules! from_columns {
    ($row:ty, $t:ident { $($field:ident),* $(,)? }) => {
        impl<'r> sqlx::FromRow<'r, $row> for $t {
            fn from_row(row: &'r $row) -> sqlx::Result<Self> {
                use sqlx::Row as _;
                Ok($t { $($field: row.try_get(stringify!($field))?),* })
            }
        }
    };
}

/// Implements `FromRow<'_, $row>` for the calibration, result, stored-response and capture rows,
/// and defines in the calling module `Raw` (a job row as stored, which
/// [`codec::decode_job`](super::codec::decode_job) types), `Raw::decode` and `decode_all`.
macro_rules! row_decoders {
    ($row:ty) => {
        super::rows::from_columns!(
            $row,
            CalibrationRow {
                id,
                station,
                sha256,
                document,
                created_at
            }
        );
        super::rows::from_columns!(
            $row,
            ResultRow {
                name,
                sha256,
                media_type,
                size
            }
        );
        super::rows::from_columns!(
            $row,
            StoredResponse {
                fingerprint,
                status,
                location,
                body
            }
        );

        impl<'r> sqlx::FromRow<'r, $row> for CaptureRow {
            fn from_row(row: &'r $row) -> sqlx::Result<Self> {
                use sqlx::Row as _;
                let id: String = row.try_get("id")?;
                let meta: String = row.try_get("meta")?;
                let meta = $crate::service::store::codec::decode_meta(&id, &meta)
                    .map_err(|e| sqlx::Error::Decode(e.into()))?;
                Ok(CaptureRow {
                    id,
                    station: row.try_get("station")?,
                    calibration_id: row.try_get("calibration_id")?,
                    image_sha256: row.try_get("image_sha256")?,
                    image_name: row.try_get("image_name")?,
                    psd_sha256: row.try_get("psd_sha256")?,
                    width: row.try_get("width")?,
                    height: row.try_get("height")?,
                    channels: row.try_get("channels")?,
                    samples: row.try_get("samples")?,
                    meta,
                    created_at: row.try_get("created_at")?,
                })
            }
        }

        /// A job row as stored; `codec::decode_job` types it.
        struct Raw($crate::service::store::codec::RawJob);

        impl<'r> sqlx::FromRow<'r, $row> for Raw {
            fn from_row(row: &'r $row) -> sqlx::Result<Self> {
                use sqlx::Row as _;
                Ok(Raw($crate::service::store::codec::RawJob {
                    id: row.try_get("id")?,
                    station: row.try_get("station")?,
                    process: row.try_get("process")?,
                    inputs: row.try_get("inputs")?,
                    capture_id: row.try_get("capture_id")?,
                    priority: row.try_get("priority")?,
                    status: row.try_get("status")?,
                    progress: row.try_get("progress")?,
                    stage: row.try_get("stage")?,
                    message: row.try_get("message")?,
                    attempts: row.try_get("attempts")?,
                    provenance: row.try_get("provenance")?,
                    subscriber: row.try_get("subscriber")?,
                    created_at: row.try_get("created_at")?,
                    started_at: row.try_get("started_at")?,
                    finished_at: row.try_get("finished_at")?,
                    updated_at: row.try_get("updated_at")?,
                }))
            }
        }

        impl Raw {
            fn decode(self) -> Result<JobRow, StoreError> {
                $crate::service::store::codec::decode_job(self.0)
            }
        }

        fn decode_all(rows: Vec<Raw>) -> Result<Vec<JobRow>, StoreError> {
            rows.into_iter().map(Raw::decode).collect()
        }
    };
}

pub(super) use {from_columns, row_decoders};
