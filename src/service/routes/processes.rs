//! OGC processes: `GET /processes`, `GET /processes/{id}` and
//! `POST /processes/{id}/execution`, which validates the inputs and the optional callback
//! `subscriber`, stores the capture the request gives by reference or inline if it gives one
//! (`routes::inputs`), queues a job and answers 201 with `Location: /jobs/{jobId}` and its
//! `statusInfo` (execution is always asynchronous).

use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing;
use axum::Router;
use serde::Deserialize;
use serde_json::{json, Map, Value};
use sha2::{Digest, Sha256};
use utoipa::ToSchema;

use super::base::BaseUrl;
use super::{idempotency_key, replay_or_conflict};
use crate::service::auth::Station;
use crate::service::callbacks::Subscriber;
use crate::service::config::ServeArgs;
use crate::service::datetime;
use crate::service::documents::{Link, StatusInfo};
use crate::service::problem::{Json, Path, Problem};
use crate::service::processes::{self, CaptureSource, ProcessId};
use crate::service::state::AppState;
use crate::service::store::{codec, Inserted, JobFilter, JobRow, JobStatus, NewJob, StoreError};

/// The process routes (execute request bodies up to `--max-json-bytes`).
pub fn router(config: &ServeArgs) -> Router<AppState> {
    Router::new()
        .route("/processes", routing::get(list))
        .route("/processes/{id}", routing::get(self::get))
        .route(
            "/processes/{id}/execution",
            super::limited(routing::post(execute), config.max_json_bytes),
        )
}

/// An OGC process list or description.
#[derive(ToSchema)]
#[schema(value_type = Object)]
pub struct ProcessDocument(pub Value);

/// An execute request.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ExecuteRequest {
    /// Input name -> value, e.g. `{"capture": "<id>", "grid": 15}`, or the capture's files
    /// themselves: `{"image": {"href": ...}, "psd": {"href": ...}, "calibration": {"value":
    /// {...}}}`; each process takes some of these (its description lists which).
    #[schema(schema_with = processes::all_inputs_schema)]
    pub inputs: Map<String, Value>,
    /// Ignored: every output is returned by reference.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub outputs: Option<Value>,
    /// Ignored: results are returned as a document.
    #[serde(default)]
    pub response: Option<String>,
    /// Queue priority (higher first; FIFO within a priority), -100 to 100. Extension.
    #[serde(default, deserialize_with = "integral")]
    #[schema(minimum = -100, maximum = 100)]
    pub priority: i64,
    /// Callback URIs (OGC `callback`): the statusInfo is POSTed to `inProgressUri` when the
    /// job starts, the results document to `successUri` when it succeeds, the statusInfo to
    /// `failedUri` when it fails.
    #[serde(default)]
    #[schema(value_type = Option<Subscriber>)]
    pub subscriber: Option<Value>,
}

/// The bounds of an execute request's `priority`.
pub const PRIORITY_BOUNDS: std::ops::RangeInclusive<i64> = -100..=100;

/// An integer as JSON Schema counts one: `3` or `3.0` (any number without a fractional part;
/// one beyond the i64 range saturates, and the bounds refuse it by name).
fn integral<'de, D: serde::Deserializer<'de>>(d: D) -> Result<i64, D::Error> {
    let n = serde_json::Number::deserialize(d)?;
    if let Some(i) = n.as_i64() {
        return Ok(i);
    }
    match n.as_f64() {
        Some(f) if f.is_finite() && f.fract() == 0.0 => Ok(f as i64),
        _ => Err(serde::de::Error::custom(format!("{n} is not an integer"))),
    }
}

/// `value` as JSON text with every object's keys in order, so that the same request spelt
/// with its keys in another order has the same fingerprint.
fn canonical_json(value: &Value) -> String {
    match value {
        Value::Object(o) => {
            let mut entries: Vec<(&String, &Value)> = o.iter().collect();
            entries.sort_by(|a, b| a.0.cmp(b.0));
            let inner: Vec<String> = entries
                .into_iter()
                .map(|(k, v)| format!("{}:{}", Value::from(k.as_str()), canonical_json(v)))
                .collect();
            format!("{{{}}}", inner.join(","))
        }
        Value::Array(a) => {
            let inner: Vec<String> = a.iter().map(canonical_json).collect();
            format!("[{}]", inner.join(","))
        }
        other => other.to_string(),
    }
}

fn process_or_404(id: &str) -> Result<ProcessId, Problem> {
    ProcessId::parse(id).ok_or_else(|| Problem::no_such_process(id))
}

/// The processes offered.
#[utoipa::path(get, path = "/processes", operation_id = "getProcesses", tag = "processes",
    responses((status = 200, body = ProcessDocument)))]
pub async fn list(base: BaseUrl) -> Json<Value> {
    Json(json!({
        "processes": ProcessId::ALL.map(|p| processes::summary(p, &base.0)),
        "links": [Link::new(base.href("/processes"), "self", Some("application/json"))],
    }))
}

/// One process with its inputs and outputs.
#[utoipa::path(get, path = "/processes/{id}", operation_id = "getProcessDescription", tag = "processes",
    params(("id" = String, Path, description = "psf, restore-tv, restore-lr, restore-lr-pixel or restore-tv-pixel")),
    responses((status = 200, body = ProcessDocument), (status = 404, body = Problem, content_type = "application/problem+json")))]
pub async fn get(Path(id): Path<String>, base: BaseUrl) -> Result<Json<Value>, Problem> {
    Ok(Json(processes::description(process_or_404(&id)?, &base.0)))
}

/// Execute a process (asynchronously): queues a job.
#[utoipa::path(post, path = "/processes/{id}/execution", operation_id = "execute", tag = "processes",
    params(
        ("id" = String, Path, description = "process id"),
        ("Prefer" = Option<String>, Header, description = "respond-async (the only mode)"),
        ("Idempotency-Key" = Option<String>, Header, description = "a retry with the same key and body returns the first response"),
    ),
    request_body = ExecuteRequest,
    responses(
        (status = 201, description = "job queued; Location: /jobs/{jobId}", body = StatusInfo),
        (status = 400, description = "unknown or invalid input or subscriber URI, a job whose memory estimate is over the limit, or an input given by reference or inline that was refused (scheme, address, remote status, timeout, size) or is invalid (names the input and its pointer, e.g. inputs.image.href)", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "no such process", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "body over --max-json-bytes (a Content-Length over it is refused from the headers)", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "the body is not declared application/json", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "unknown capture; an input given by reference or inline that cannot be fetched or is not a valid file (names the input: inputs.image.href, ...); or Idempotency-Key reused with another body", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "the station already has --station-max-jobs unfinished (queued or running) jobs; nothing was stored. Retry-After: seconds to wait (the median run time of its last finished jobs)", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "seconds to wait before retrying"))),
    ),
    security(("bearer" = [])))]
pub async fn execute(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
    base: BaseUrl,
    headers: HeaderMap,
    Json(request): Json<ExecuteRequest>,
) -> Result<Response, Problem> {
    let process = process_or_404(&id)?;
    if !PRIORITY_BOUNDS.contains(&request.priority) {
        return Err(Problem::bad_request(
            "invalid-input",
            format!(
                "priority {} is outside {}..={}",
                request.priority,
                PRIORITY_BOUNDS.start(),
                PRIORITY_BOUNDS.end()
            ),
        )
        .at("body", "priority"));
    }
    let (mut inputs, source) = processes::parse_inputs(process, &request.inputs)?;
    let subscriber = request
        .subscriber
        .as_ref()
        .map(Subscriber::parse)
        .transpose()?;
    // The request as validated: a retry with the same inputs, however spelt, is the same.
    // (A request without a subscriber keeps the fingerprint it had before callbacks existed.)
    let mut request_text = format!(
        "{id}:{}:{}",
        request.priority,
        codec::encode_inputs(&inputs)
    );
    if let Some(s) = &subscriber {
        request_text.push_str(&format!(":{}", codec::encode_subscriber(s)));
    }
    // A capture given in the request: its hrefs and inline values, keys in order.
    if let CaptureSource::Given(given) = &source {
        let given = serde_json::to_value(given).expect("inputs serialise");
        request_text.push_str(&format!(":given:{}", canonical_json(&given)));
    }
    let fingerprint = hex::encode(Sha256::digest(request_text));
    let key = idempotency_key(&headers, "execution", fingerprint)?;
    if let Some(key) = &key {
        if let Some(first) = state.store.idempotent_response(&station, key).await? {
            return replay_or_conflict(first, key);
        }
    }
    // A station at its limit is told so before anything is fetched or stored; the insert
    // checks again, atomically.
    let limit = i64::from(state.config.station_max_jobs);
    if state.store.unfinished_jobs(&station).await? >= limit {
        return Err(station_full(&state, &station, limit).await);
    }
    let capture = match &source {
        CaptureSource::Stored(id) => match state.store.capture(&station, id).await? {
            Some(capture) => capture,
            None => return Err(Problem::unknown_capture(id)),
        },
        CaptureSource::Given(given) => {
            let capture =
                super::inputs::store_given_capture(&state, &station, &base, given).await?;
            inputs.capture = capture.id.clone();
            capture
        }
    };
    processes::check_budget(
        &inputs,
        capture.width as usize,
        capture.height as usize,
        capture.channels as usize,
    )
    .map_err(|p| match (&source, p.location.as_deref()) {
        // The frame of a capture given in the request is its image's.
        (CaptureSource::Given(_), Some("capture")) => Problem {
            location: Some("image.href".into()),
            detail: p.detail.replacen("inputs.capture", "inputs.image.href", 1),
            ..p
        },
        _ => p,
    })?;
    if let Some(quality) = inputs.quality {
        inputs.expected_seconds = Some(quality.preset().expected_seconds(
            capture.width as usize,
            capture.height as usize,
            capture.channels as usize,
        ));
    }
    let job = NewJob {
        id: uuid::Uuid::new_v4().to_string(),
        station,
        process,
        capture_id: inputs.capture.clone(),
        inputs,
        priority: request.priority,
        subscriber,
        max_unfinished: Some(limit),
    };
    let respond = |row: &JobRow| {
        let body = serde_json::to_string(&StatusInfo::of(row, &base.0)).expect("status serialises");
        (base.href(&format!("/jobs/{}", row.id)), body)
    };
    let inserted = match state.store.insert_job(&job, key.as_ref(), &respond).await {
        Err(StoreError::StationFull { .. }) => {
            // A retry of a request that was accepted meanwhile is still its replay.
            if let Some(key) = &key {
                if let Some(first) = state.store.idempotent_response(&job.station, key).await? {
                    return replay_or_conflict(first, key);
                }
            }
            return Err(station_full(&state, &job.station, limit).await);
        }
        inserted => inserted?,
    };
    let (location, body) = match inserted {
        Inserted::Replay(first) => {
            return replay_or_conflict(first, key.as_ref().expect("a replay has a key"))
        }
        Inserted::New(response) => response,
    };
    state.workers.wake();
    tracing::info!(job = %job.id, process = %job.process.id(), "job queued");
    let mut response = (
        StatusCode::CREATED,
        [
            (header::LOCATION, location),
            (header::CONTENT_TYPE, "application/json".into()),
        ],
        body,
    )
        .into_response();
    let async_asked = headers
        .get_all("prefer")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.contains("respond-async"));
    if async_asked {
        response.headers_mut().insert(
            "preference-applied",
            HeaderValue::from_static("respond-async"),
        );
    }
    Ok(response)
}

/// How long a station at its limit should wait, in seconds: the median run time of its last
/// finished jobs (a slot frees when one of its jobs ends), between 1 s and an hour; 10 s for a
/// station with no finished job yet.
async fn retry_after_seconds(state: &AppState, station: &str) -> u32 {
    let recent = JobFilter {
        status: vec![JobStatus::Successful, JobStatus::Failed],
        ..JobFilter::default()
    };
    let Ok(jobs) = state.store.list_jobs(station, &recent, 20, 0).await else {
        return NO_HISTORY_RETRY_S;
    };
    let mut seconds: Vec<f64> = jobs
        .iter()
        .filter_map(|j| {
            let started = datetime::parse(j.started_at.as_deref()?).ok()?;
            let finished = datetime::parse(j.finished_at.as_deref()?).ok()?;
            Some((finished.ms - started.ms) as f64 / 1000.0)
        })
        .collect();
    if seconds.is_empty() {
        return NO_HISTORY_RETRY_S;
    }
    seconds.sort_by(f64::total_cmp);
    let median = seconds[seconds.len() / 2];
    (median.ceil() as u32).clamp(1, 3600)
}

/// The wait a station at its limit is given before any of its jobs has finished.
const NO_HISTORY_RETRY_S: u32 = 10;

/// The 429 of a station at its limit of unfinished jobs.
async fn station_full(state: &AppState, station: &str, limit: i64) -> Problem {
    let retry = retry_after_seconds(state, station).await;
    tracing::info!(
        station,
        limit,
        retry_after_s = retry,
        "execute refused: the station is at its job limit"
    );
    Problem::station_full(limit, retry)
}
