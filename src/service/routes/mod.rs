//! The HTTP handlers, one module per resource, and the response documents they share
//! (links, OGC `statusInfo`). Handlers validate, call the [`Store`](super::store::Store) and the
//! workers, and answer problems for every error.

pub mod calibrations;
pub mod captures;
pub mod jobs;
pub mod ops;
pub mod processes;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use super::problem::Problem;
use super::store::{IdempotencyKey, Inserted, JobRow, JobStatus, StoredResponse};

/// A link (OGC API Common).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Link {
    pub href: String,
    pub rel: String,
    #[serde(rename = "type", skip_serializing_if = "Option::is_none")]
    pub media_type: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub title: Option<String>,
}

impl Link {
    pub fn new(href: impl Into<String>, rel: &str, media_type: Option<&str>) -> Self {
        Link {
            href: href.into(),
            rel: rel.to_string(),
            media_type: media_type.map(str::to_string),
            title: None,
        }
    }
}

/// OGC API - Processes `statusInfo`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StatusInfo {
    #[serde(rename = "processID")]
    pub process_id: String,
    /// Always "process".
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(rename = "jobID")]
    pub job_id: String,
    pub status: JobStatus,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// Percent done, 0-100.
    pub progress: u8,
    /// What the job is doing (extension).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    pub priority: i64,
    pub attempts: i64,
    pub created: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub started: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finished: Option<String>,
    pub updated: String,
    /// The quality preset the job runs (extension; restore-tv's `quality` input).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quality: Option<crate::presets::Quality>,
    /// The preset's expected wall time in seconds for the capture's frame on the reference
    /// machine of docs/accuracy-vs-time.md (extension).
    #[serde(rename = "expectedSeconds", skip_serializing_if = "Option::is_none")]
    pub expected_seconds: Option<f64>,
    pub links: Vec<Link>,
}

/// A job's progress fraction as the whole percent `statusInfo` reports.
pub fn percent(progress: f64) -> u8 {
    (progress.clamp(0.0, 1.0) * 100.0).round() as u8
}

impl From<&JobRow> for StatusInfo {
    fn from(j: &JobRow) -> Self {
        let base = format!("/jobs/{}", j.id);
        // Rows are written by `execute` from validated inputs; an old row without the fields
        // simply has no preset.
        let preset: Option<crate::service::processes::JobInputs> =
            serde_json::from_str(&j.inputs).ok();
        let expected = preset
            .as_ref()
            .and_then(|i| Some((i.quality?, i.expected_seconds?)));
        let mut links = vec![
            Link::new(&base, "self", Some("application/json")),
            Link::new(
                format!("{base}/events"),
                "monitor",
                Some("text/event-stream"),
            ),
        ];
        if j.status == JobStatus::Successful {
            links.push(Link::new(
                format!("{base}/results"),
                "http://www.opengis.net/def/rel/ogc/1.0/results",
                Some("application/json"),
            ));
        }
        StatusInfo {
            process_id: j.process.clone(),
            kind: "process".into(),
            job_id: j.id.clone(),
            status: j.status,
            message: j.message.clone().or_else(|| {
                expected.map(|(q, secs)| {
                    format!(
                        "quality {}: expected about {secs:.2} s on the reference machine",
                        q.as_str()
                    )
                })
            }),
            progress: percent(j.progress),
            stage: j.stage.clone(),
            priority: j.priority,
            attempts: j.attempts,
            created: j.created_at.clone(),
            started: j.started_at.clone(),
            finished: j.finished_at.clone(),
            updated: j.updated_at.clone(),
            quality: expected.map(|e| e.0),
            expected_seconds: expected.map(|e| e.1),
            links,
        }
    }
}

/// The `Idempotency-Key` header of a request, if any, for `scope`; `fingerprint` identifies
/// the request it is used with.
pub fn idempotency_key(
    headers: &HeaderMap,
    scope: &'static str,
    fingerprint: String,
) -> Result<Option<IdempotencyKey>, Problem> {
    let Some(v) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let key = v
        .to_str()
        .ok()
        .map(|s| s.trim().trim_matches('"'))
        .filter(|s| !s.is_empty() && s.len() <= 255)
        .ok_or_else(|| {
            Problem::bad_request(
                "invalid-idempotency-key",
                "Idempotency-Key must be 1-255 visible ASCII characters",
            )
            .at("Idempotency-Key", "header")
        })?;
    Ok(Some(IdempotencyKey {
        scope,
        key: key.to_string(),
        fingerprint,
    }))
}

/// The first response given for an idempotency key, again — if the key is reused with the
/// same request; a different request under a used key is refused (422).
pub fn replay_or_conflict(
    stored: StoredResponse,
    key: &IdempotencyKey,
) -> Result<Response, Problem> {
    if stored.fingerprint != key.fingerprint {
        return Err(Problem::unprocessable(
            "idempotency-key-reused",
            "this Idempotency-Key was used with a different request",
        )
        .at("Idempotency-Key", "header"));
    }
    let status = StatusCode::from_u16(stored.status as u16).unwrap_or(StatusCode::OK);
    Ok((
        status,
        [
            ("content-type", "application/json".to_string()),
            ("location", stored.location),
            ("idempotent-replayed", "true".to_string()),
        ],
        stored.body,
    )
        .into_response())
}

/// The answer to an insert guarded by an idempotency key: the 201 of the new resource at
/// `location` with its JSON `body`, or the first response given for the key.
pub fn created_or_replay(
    inserted: Inserted,
    key: Option<&IdempotencyKey>,
    location: String,
    body: String,
) -> Result<Response, Problem> {
    match (inserted, key) {
        (Inserted::Replay(first), Some(key)) => replay_or_conflict(first, key),
        (Inserted::Replay(_), None) => Err(Problem::internal(
            "the store replayed a response for a request without an Idempotency-Key",
        )),
        (Inserted::New(()), _) => Ok((
            StatusCode::CREATED,
            [
                (header::LOCATION, location),
                (header::CONTENT_TYPE, "application/json".into()),
            ],
            body,
        )
            .into_response()),
    }
}

/// A body read whole, at most `limit` bytes.
pub fn body_bytes(body: Result<Bytes, BytesRejection>, limit: u64) -> Result<Bytes, Problem> {
    let bytes = body.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            Problem::too_large("body", limit)
        } else {
            Problem::bad_request("invalid-body", r.body_text()).at("body", "bytes")
        }
    })?;
    if bytes.len() as u64 > limit {
        return Err(Problem::too_large("body", limit));
    }
    Ok(bytes)
}
