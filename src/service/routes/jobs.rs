//! Jobs (OGC job-list and dismiss): `GET /jobs`, `GET /jobs/{id}` (with `Retry-After` while not
//! final), `GET /jobs/{id}/results` and the result files, `GET /jobs/{id}/provenance`,
//! `DELETE /jobs/{id}` (stops a running job within one solver iteration) and
//! `GET /jobs/{id}/events` (server-sent progress events until the job is final), and
//! `GET /jobs/{id}/preview/{image}` (the blurred frame or the restored image as a small 8-bit
//! PNG a browser shows). `GET /jobs?f=html` and `GET /jobs/{id}?f=html` are the operator page
//! ([`super::page`]).

use std::convert::Infallible;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing;
use axum::Router;
use futures_util::Stream;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::io::AsyncReadExt;
use utoipa::{IntoParams, ToSchema};

use super::base::BaseUrl;
use super::page::page_or_api;
use crate::io::image::{encode_image, preview as preview_image, SampleDepth};
use crate::pipeline::outputs::RESTORED;
use crate::service::auth::Station;
use crate::service::datetime;
use crate::service::documents::{percent, results_document, Link, StatusInfo};
use crate::service::problem::{io_problem, Json, Path, Problem, Query};
use crate::service::processes::ProcessId;
use crate::service::state::AppState;
use crate::service::store::{JobFilter, JobRow, JobStatus};

/// How often the event stream looks at the job.
const EVENT_POLL: Duration = Duration::from_millis(250);
/// Seconds a client should wait before polling an unfinished job again.
const RETRY_AFTER_S: &str = "1";

/// The job routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route(
            "/jobs",
            routing::get(list).layer(axum::middleware::from_fn(page_or_api)),
        )
        .route(
            "/jobs/{id}",
            routing::get(self::get)
                .delete(dismiss)
                .layer(axum::middleware::from_fn(page_or_api)),
        )
        .route("/jobs/{id}/results", routing::get(results))
        .route("/jobs/{id}/results/{name}", routing::get(result_file))
        .route("/jobs/{id}/provenance", routing::get(provenance))
        .route("/jobs/{id}/events", routing::get(events))
        .route("/jobs/{id}/preview/{image}", routing::get(preview))
}

/// A page of jobs.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobList {
    pub jobs: Vec<StatusInfo>,
    pub links: Vec<Link>,
}

/// `GET /jobs` query. The list parameters are comma-separated (OGC: form style, explode=false).
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
pub struct JobQuery {
    /// Only jobs of these types: `process`, the one type of job here (another is a 400).
    #[serde(rename = "type")]
    #[param(rename = "type", style = Form, explode = false, value_type = Option<Vec<String>>)]
    pub kind: Option<String>,
    /// Only jobs in one of these statuses.
    #[param(style = Form, explode = false, value_type = Option<Vec<JobStatus>>)]
    pub status: Option<String>,
    /// Only jobs of one of these processes (an unknown process is a 400).
    #[serde(rename = "processID")]
    #[param(rename = "processID", style = Form, explode = false, value_type = Option<Vec<String>>)]
    pub process_id: Option<String>,
    /// Only jobs created at this RFC 3339 instant, or within this interval (`start/end`,
    /// either end `..` or empty for open, bounds included), e.g.
    /// `2026-12-18T00:00:00Z/..`; an interval that ends before it starts matches no job. (The
    /// pattern is a subset of what is accepted: any valid RFC 3339 date is.)
    #[param(value_type = Option<String>, pattern = r"^([1-9][0-9]{3}-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-]([01][0-9]|2[0-3]):[0-5][0-9])|([1-9][0-9]{3}-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-]([01][0-9]|2[0-3]):[0-5][0-9])|\.\.)?/([1-9][0-9]{3}-(0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-]([01][0-9]|2[0-3]):[0-5][0-9])|\.\.)?)$")]
    pub datetime: Option<String>,
    /// Only jobs that have run at least this many seconds (from `started` to `finished`, or
    /// to now while running; a job not yet started has no duration).
    #[serde(rename = "minDuration")]
    #[param(rename = "minDuration", value_type = Option<f64>, minimum = 0, maximum = 1e9)]
    pub min_duration: Option<String>,
    /// Only jobs that have run at most this many seconds (as `minDuration`; a `maxDuration`
    /// under `minDuration` matches no job).
    #[serde(rename = "maxDuration")]
    #[param(rename = "maxDuration", value_type = Option<f64>, minimum = 0, maximum = 1e9)]
    pub max_duration: Option<String>,
    /// Page size, 1-1000 (default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    /// Jobs to skip (newest first).
    #[param(minimum = 0)]
    pub offset: Option<i64>,
    /// Response format (OGC API `f`): `json`, or `html` for the operator page (served
    /// without a token: the page signs in itself).
    #[param(value_type = Option<Format>)]
    pub f: Option<String>,
}

/// The formats of the job list and of a job's status: `json`, or `html` for the operator page.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    Json,
    Html,
}

/// An `f` other than the page's (which the page middleware answers) must be `json`.
fn json_format(f: Option<&str>) -> Result<(), Problem> {
    match f {
        None | Some("json") => Ok(()),
        Some(other) => Err(Problem::bad_request(
            "invalid-query",
            format!("f must be json (or html for the operator page), not '{other}'"),
        )
        .at("query", "f")),
    }
}

/// `GET /jobs/{id}` query.
#[derive(Debug, Deserialize, IntoParams)]
pub struct StatusQuery {
    /// Response format (OGC API `f`): `json`, or `html` for the operator page (served
    /// without a token: the page signs in itself).
    #[param(value_type = Option<Format>)]
    pub f: Option<String>,
}

/// The values of a comma-separated list parameter; none when it is absent (an empty value is
/// one empty value, which no list parameter takes).
fn comma_list(v: Option<&str>) -> Vec<&str> {
    v.map(|s| s.split(',').collect()).unwrap_or_default()
}

/// Longest `datetime` value accepted (two RFC 3339 date-times with nanoseconds and offsets).
const MAX_DATETIME_LEN: usize = 80;
/// Largest duration bound, in seconds (about 31 years).
const MAX_DURATION_S: f64 = 1e9;

fn datetime_problem(detail: impl Into<String>) -> Problem {
    Problem::bad_request("invalid-query", detail).at("query", "datetime")
}

/// The `datetime` parameter as creation bounds in the store's form: an instant (both bounds
/// that instant) or an interval `start/end` with `..` or nothing for an open end.
fn created_bounds(v: &str) -> Result<(Option<String>, Option<String>), Problem> {
    if v.len() > MAX_DATETIME_LEN {
        return Err(datetime_problem(format!(
            "datetime is longer than {MAX_DATETIME_LEN} characters"
        )));
    }
    let bound = |s: &str| -> Result<Option<datetime::Instant>, Problem> {
        match s.trim() {
            "" | ".." => Ok(None),
            t => datetime::parse(t).map(Some).map_err(datetime_problem),
        }
    };
    let (from, to) = match v.split_once('/') {
        Some((a, b)) => (bound(a)?, bound(b)?),
        None => match bound(v)? {
            Some(t) => (Some(t), Some(t)),
            None => {
                return Err(datetime_problem(
                    "datetime must be an instant or an interval",
                ))
            }
        },
    };
    // An interval that ends before it starts holds no instant: it matches no job.
    // Stored stamps are whole milliseconds: a start between two rounds up, an end down.
    let from = from.map(|t| datetime::format_ms(t.ms + i64::from(!t.exact)));
    let to = to.map(|t| datetime::format_ms(t.ms));
    Ok((from, to))
}

/// A duration bound: seconds, finite, 0 to [`MAX_DURATION_S`].
fn duration_bound(v: Option<&str>, name: &str) -> Result<Option<f64>, Problem> {
    let Some(v) = v else { return Ok(None) };
    v.trim()
        .parse::<f64>()
        .ok()
        .filter(|s| s.is_finite() && (0.0..=MAX_DURATION_S).contains(s))
        .map(Some)
        .ok_or_else(|| {
            Problem::bad_request(
                "invalid-query",
                format!("{name} must be a number of seconds from 0 to {MAX_DURATION_S}, not '{v}'"),
            )
            .at("query", name)
        })
}

/// Percent-encodes everything but unreserved characters (RFC 3986) for a query value.
fn percent_encode(v: &str) -> String {
    v.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

async fn job_or_404(state: &AppState, station: &str, id: &str) -> Result<JobRow, Problem> {
    state
        .store
        .job(station, id)
        .await?
        .ok_or_else(|| Problem::no_such_job(id))
}

/// The jobs of the caller's station, newest first; with `f=html` (or a browser's
/// `Accept: text/html`) the operator page instead, which needs no token.
#[utoipa::path(get, path = "/jobs", operation_id = "getJobs", tag = "jobs", params(JobQuery),
    responses(
        (status = 200, description = "the job list, or the operator page (`f=html`)", content(
            (JobList = "application/json"),
            (String = "text/html"),
        )),
        (status = 400, body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "no or an unknown station token", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn list(
    State(state): State<AppState>,
    Station(station): Station,
    base: BaseUrl,
    Query(q): Query<JobQuery>,
) -> Result<Json<JobList>, Problem> {
    json_format(q.f.as_deref())?;
    let statuses = comma_list(q.status.as_deref())
        .into_iter()
        .map(str::parse::<JobStatus>)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| Problem::bad_request("invalid-query", e).at("query", "status"))?;
    let processes = comma_list(q.process_id.as_deref());
    if let Some(unknown) = processes.iter().find(|p| ProcessId::parse(p).is_none()) {
        return Err(Problem::bad_request(
            "invalid-query",
            format!(
                "no process '{unknown}' ({})",
                ProcessId::ALL.map(ProcessId::id).join(", ")
            ),
        )
        .at("query", "processID"));
    }
    let (created_from, created_to) = match q.datetime.as_deref() {
        Some(v) => created_bounds(v)?,
        None => (None, None),
    };
    let min_duration_s = duration_bound(q.min_duration.as_deref(), "minDuration")?;
    let max_duration_s = duration_bound(q.max_duration.as_deref(), "maxDuration")?;
    // minDuration over maxDuration matches no job, as a reversed interval does.
    let types = comma_list(q.kind.as_deref());
    if let Some(unknown) = types.iter().find(|t| **t != "process") {
        return Err(Problem::bad_request(
            "invalid-query",
            format!("no job type '{unknown}': every job here is a `process` job"),
        )
        .at("query", "type"));
    }
    let limit = q.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(Problem::bad_request(
            "invalid-query",
            format!("limit must be in 1..=1000, not {limit}"),
        )
        .at("query", "limit"));
    }
    let offset = q.offset.unwrap_or(0);
    if offset < 0 {
        return Err(
            Problem::bad_request("invalid-query", "offset must not be negative")
                .at("query", "offset"),
        );
    }
    let job_filter = JobFilter {
        status: statuses.clone(),
        process: processes.iter().map(|p| p.to_string()).collect(),
        created_from,
        created_to,
        min_duration_s,
        max_duration_s,
    };
    // /req/job-list/type-response: only jobs of a listed type, and all of these are processes.
    let rows = if types.is_empty() || types.contains(&"process") {
        state
            .store
            .list_jobs(&station, &job_filter, limit, offset)
            .await?
    } else {
        Vec::new()
    };
    let status_names: Vec<&str> = statuses.iter().map(|s| s.as_str()).collect();
    let mut filter = String::new();
    for (name, values) in [
        ("status", &status_names),
        ("processID", &processes),
        ("type", &types),
    ] {
        if !values.is_empty() {
            let encoded: Vec<String> = values.iter().map(|v| percent_encode(v)).collect();
            filter.push_str(&format!("&{name}={}", encoded.join(",")));
        }
    }
    for (name, value) in [
        ("datetime", q.datetime.as_deref()),
        ("minDuration", q.min_duration.as_deref()),
        ("maxDuration", q.max_duration.as_deref()),
    ] {
        if let Some(v) = value {
            filter.push_str(&format!("&{name}={}", percent_encode(v)));
        }
    }
    let mut links = vec![Link::new(
        base.href(&format!("/jobs?limit={limit}&offset={offset}{filter}")),
        "self",
        Some("application/json"),
    )];
    if rows.len() as i64 == limit {
        links.push(Link::new(
            base.href(&format!(
                "/jobs?limit={limit}&offset={}{filter}",
                offset + limit
            )),
            "next",
            Some("application/json"),
        ));
    }
    Ok(Json(JobList {
        jobs: rows.iter().map(|j| StatusInfo::of(j, &base.0)).collect(),
        links,
    }))
}

/// The status of a job; with `f=html` (or a browser's `Accept: text/html`) the operator
/// page of the job instead, which needs no token.
#[utoipa::path(get, path = "/jobs/{id}", operation_id = "getStatus", tag = "jobs",
    params(("id" = String, Path, description = "job id"), StatusQuery),
    responses(
        (status = 200, description = "status; Retry-After while not final. Or the job's operator page (`f=html`)", content(
            (StatusInfo = "application/json"),
            (String = "text/html"),
        )),
        (status = 400, description = "an `f` other than json or html", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "no or an unknown station token", body = Problem, content_type = "application/problem+json"),
        (status = 404, body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn get(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
    Query(q): Query<StatusQuery>,
    base: BaseUrl,
) -> Result<Response, Problem> {
    json_format(q.f.as_deref())?;
    let job = job_or_404(&state, &station, &id).await?;
    let mut response = Json(StatusInfo::of(&job, &base.0)).into_response();
    if !job.status.is_final() {
        response
            .headers_mut()
            .insert(header::RETRY_AFTER, HeaderValue::from_static(RETRY_AFTER_S));
    }
    Ok(response)
}

/// Why there are no results (yet).
fn no_results(job: &JobRow) -> Problem {
    match job.status {
        JobStatus::Failed => Problem::new(
            StatusCode::CONFLICT,
            "job-failed",
            format!(
                "job '{}' failed: {}",
                job.id,
                job.message.as_deref().unwrap_or("no message")
            ),
        ),
        JobStatus::Dismissed => Problem::new(
            StatusCode::GONE,
            "job-dismissed",
            format!("job '{}' was dismissed", job.id),
        ),
        _ => Problem::new(
            StatusCode::NOT_FOUND,
            "result-not-ready",
            format!(
                "job '{}' is {}; poll /jobs/{} until it is successful",
                job.id,
                job.status.as_str(),
                job.id
            ),
        ),
    }
}

/// Links to a successful job's outputs, and its provenance.
#[utoipa::path(get, path = "/jobs/{id}/results", operation_id = "getResults", tag = "jobs",
    params(("id" = String, Path, description = "job id")),
    responses(
        (status = 200, description = "output name -> link (href, type, sha256, size); `provenance` inline", body = Object),
        (status = 404, description = "no such job, or not finished", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "the job failed (the message says why)", body = Problem, content_type = "application/problem+json"),
        (status = 410, description = "the job was dismissed", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn results(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
    base: BaseUrl,
) -> Result<Json<Value>, Problem> {
    let job = job_or_404(&state, &station, &id).await?;
    if job.status != JobStatus::Successful {
        return Err(no_results(&job));
    }
    let results = state.store.job_results(&id).await?;
    Ok(Json(results_document(&job, &results, &base.0)))
}

/// One output file.
#[utoipa::path(get, path = "/jobs/{id}/results/{name}", operation_id = "getResultFile", tag = "jobs",
    params(("id" = String, Path, description = "job id"), ("name" = String, Path, description = "output name, e.g. psf_grid.npy")),
    responses(
        (status = 200, description = "the file, in its media type (the results document gives each); ETag is its SHA-256", content_type = "application/octet-stream"),
        (status = 404, description = "no such job or output, or the job is not finished", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "the job failed (the message says why)", body = Problem, content_type = "application/problem+json"),
        (status = 410, description = "the job was dismissed", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn result_file(
    State(state): State<AppState>,
    Station(station): Station,
    Path((id, name)): Path<(String, String)>,
) -> Result<Response, Problem> {
    let job = job_or_404(&state, &station, &id).await?;
    if job.status != JobStatus::Successful {
        return Err(no_results(&job));
    }
    let result = state
        .store
        .job_results(&id)
        .await?
        .into_iter()
        .find(|r| r.name == name)
        .ok_or_else(|| Problem::not_found("result", &name))?;
    let path = state
        .blobs
        .fetch(&result.sha256)
        .await
        .map_err(|e| io_problem("fetching a result", &e))?;
    let file = tokio::fs::File::open(path)
        .await
        .map_err(|e| io_problem("opening a result", &e))?;
    let stream = futures_util::stream::unfold(Some(file), |file| async move {
        let mut file = file?;
        let mut buf = vec![0u8; 1 << 16];
        match file.read(&mut buf).await {
            Ok(0) => None,
            Ok(n) => {
                buf.truncate(n);
                Some((Ok::<_, std::io::Error>(Bytes::from(buf)), Some(file)))
            }
            Err(e) => Some((Err(e), None)),
        }
    });
    Ok((
        [
            (header::CONTENT_TYPE, result.media_type),
            (header::CONTENT_LENGTH, result.size.to_string()),
            (header::ETAG, format!("\"{}\"", result.sha256)),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}

/// The provenance of a successful job: input hashes, process and parameters, software version
/// and commit, stage timings, PSF grid summary, invalid-sample and fallback counts, warnings.
#[utoipa::path(get, path = "/jobs/{id}/provenance", operation_id = "getProvenance", tag = "jobs",
    params(("id" = String, Path, description = "job id")),
    responses(
        (status = 200, body = Object),
        (status = 404, description = "no such job, or not finished", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "the job failed (the message says why)", body = Problem, content_type = "application/problem+json"),
        (status = 410, description = "the job was dismissed", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn provenance(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
) -> Result<Response, Problem> {
    let job = job_or_404(&state, &station, &id).await?;
    match (job.status, &job.provenance) {
        (JobStatus::Successful, Some(p)) => Ok(Json(p.clone()).into_response()),
        _ => Err(no_results(&job)),
    }
}

/// Dismiss a job: a queued or running one stops, a finished one loses its results.
#[utoipa::path(delete, path = "/jobs/{id}", operation_id = "dismiss", tag = "jobs",
    params(("id" = String, Path, description = "job id")),
    responses((status = 200, description = "dismissed", body = StatusInfo), (status = 404, body = Problem, content_type = "application/problem+json")),
    security(("bearer" = [])))]
pub async fn dismiss(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
    base: BaseUrl,
) -> Result<Json<StatusInfo>, Problem> {
    let job = state
        .store
        .dismiss_job(&station, &id)
        .await?
        .ok_or_else(|| Problem::no_such_job(&id))?;
    state.workers.cancel(&id);
    state.blobs.collect().await;
    tracing::info!(job = %id, "job dismissed");
    Ok(Json(StatusInfo::of(&job, &base.0)))
}

/// Server-sent events: a `status` event (statusInfo JSON) at every change, until final.
#[utoipa::path(get, path = "/jobs/{id}/events", operation_id = "getJobEvents", tag = "jobs",
    params(("id" = String, Path, description = "job id")),
    responses((status = 200, description = "event stream of statusInfo", content_type = "text/event-stream"), (status = 404, body = Problem, content_type = "application/problem+json")),
    security(("bearer" = [])))]
pub async fn events(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
    base: BaseUrl,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, Problem> {
    let first = job_or_404(&state, &station, &id).await?;
    struct Watch {
        state: AppState,
        station: String,
        id: String,
        base: String,
        last: Option<(JobStatus, u8, Option<String>)>,
        next: Option<JobRow>,
        done: bool,
        stop: tokio::sync::watch::Receiver<bool>,
    }
    let stop = state.shutdown.clone();
    let start = Watch {
        stop,
        state,
        station,
        id,
        base: base.0,
        last: None,
        next: Some(first),
        done: false,
    };
    let stream = futures_util::stream::unfold(start, |mut w| async move {
        loop {
            if w.done {
                return None;
            }
            let job = match w.next.take() {
                Some(j) => j,
                None => {
                    // Streams end when the server shuts down, so they do not hold it open.
                    if *w.stop.borrow() {
                        return None;
                    }
                    tokio::select! {
                        _ = tokio::time::sleep(EVENT_POLL) => {}
                        _ = w.stop.changed() => return None,
                    }
                    match w.state.store.job(&w.station, &w.id).await {
                        Ok(Some(j)) => j,
                        Ok(None) | Err(_) => return None,
                    }
                }
            };
            // Compared on the row, so an unchanged poll builds no document.
            let key = (job.status, percent(job.progress), job.stage.clone());
            if w.last.as_ref() == Some(&key) {
                continue;
            }
            w.last = Some(key);
            let info = StatusInfo::of(&job, &w.base);
            w.done = job.status.is_final();
            let event = Event::default()
                .event("status")
                .json_data(&info)
                .expect("status serialises");
            return Some((Ok(event), w));
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// Which image of a job a preview shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum PreviewImage {
    /// The capture's blurred frame (while the capture is kept).
    Blurred,
    /// The restored image (a successful restoration's `restored.tiff`).
    Restored,
}

/// Default longest side of a preview, in pixels.
const PREVIEW_SIDE: u32 = 1024;
/// Bounds of the `size` of a preview.
const PREVIEW_SIDES: std::ops::RangeInclusive<u32> = 16..=4096;

/// `GET /jobs/{id}/preview/{image}` query.
#[derive(Debug, Deserialize, IntoParams)]
pub struct PreviewQuery {
    /// Longest side of the preview in pixels, 16-4096 (default 1024). A larger image is
    /// reduced by a whole factor (block means), a smaller one is kept as it is.
    #[param(value_type = Option<u32>, minimum = 16, maximum = 4096)]
    pub size: Option<String>,
}

/// A browser-viewable rendering of a job's blurred frame or restored image: an 8-bit PNG (gray
/// or RGB), samples in [0, 1] mapped to 0-255 and clipped, reduced so that no side is over
/// `size` pixels. The operator page shows the two side by side.
#[utoipa::path(get, path = "/jobs/{id}/preview/{image}", operation_id = "getPreview", tag = "jobs",
    params(
        ("id" = String, Path, description = "job id"),
        ("image" = PreviewImage, Path, description = "`blurred` (the capture's frame) or `restored` (the restoration's result)"),
        PreviewQuery,
    ),
    responses(
        (status = 200, description = "an 8-bit PNG at most `size` pixels a side", content_type = "image/png"),
        (status = 400, description = "an unknown image or a size out of bounds", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "no or an unknown station token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "no such job; its capture was deleted; not finished; or its process restores no image", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "restored: the job failed", body = Problem, content_type = "application/problem+json"),
        (status = 410, description = "restored: the job was dismissed", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn preview(
    State(state): State<AppState>,
    Station(station): Station,
    Path((id, image)): Path<(String, String)>,
    Query(q): Query<PreviewQuery>,
) -> Result<Response, Problem> {
    let image = match image.as_str() {
        "blurred" => PreviewImage::Blurred,
        "restored" => PreviewImage::Restored,
        other => {
            return Err(Problem::bad_request(
                "invalid-path",
                format!("image must be blurred or restored, not '{other}'"),
            )
            .at("path", "image"))
        }
    };
    let size = match q.size.as_deref() {
        None => PREVIEW_SIDE,
        Some(v) => v
            .trim()
            .parse::<u32>()
            .ok()
            .filter(|s| PREVIEW_SIDES.contains(s))
            .ok_or_else(|| {
                Problem::bad_request(
                    "invalid-query",
                    format!(
                        "size must be a whole number of pixels from {} to {}, not '{v}'",
                        PREVIEW_SIDES.start(),
                        PREVIEW_SIDES.end()
                    ),
                )
                .at("query", "size")
            })?,
    };
    let job = job_or_404(&state, &station, &id).await?;
    let (sha256, name) = match image {
        PreviewImage::Blurred => {
            let capture = match &job.capture_id {
                Some(c) => state.store.capture(&station, c).await?,
                None => None,
            };
            let capture = capture.ok_or_else(|| {
                Problem::new(
                    StatusCode::NOT_FOUND,
                    "not-found",
                    format!("job '{id}' has no capture any more: it was deleted"),
                )
                .at("path", "image")
            })?;
            (capture.image_sha256, capture.image_name)
        }
        PreviewImage::Restored => {
            if job.status != JobStatus::Successful {
                return Err(no_results(&job));
            }
            let result = state
                .store
                .job_results(&id)
                .await?
                .into_iter()
                .find(|r| r.name == RESTORED.name)
                .ok_or_else(|| {
                    Problem::new(
                        StatusCode::NOT_FOUND,
                        "not-found",
                        format!(
                            "job '{id}' ran '{}', which restores no image",
                            job.process.id()
                        ),
                    )
                    .at("path", "image")
                })?;
            (result.sha256, RESTORED.name.to_string())
        }
    };
    let path = state
        .blobs
        .fetch(&sha256)
        .await
        .map_err(|e| io_problem(&format!("fetching the {name}"), &e))?;
    let limits = state.config.image_limits();
    // Decoded as an upload is validated: a bounded number at once (memory).
    let _decoding = state
        .validation
        .acquire()
        .await
        .expect("semaphore is never closed");
    let png = tokio::task::spawn_blocking(move || -> crate::Result<Vec<u8>> {
        let bytes =
            std::fs::read(&path).map_err(|e| crate::Error::io(format!("reading the {name}"), e))?;
        let image = crate::io::image::decode_image(&bytes, &name, &limits)?;
        drop(bytes);
        let small = preview_image(&image, size as usize);
        drop(image);
        let (_, png) = encode_image(&small, false, SampleDepth::U8, "preview")?;
        Ok(png)
    })
    .await
    .map_err(|e| Problem::internal(format!("preview task: {e}")))??;
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static("image/png")),
            (
                header::CACHE_CONTROL,
                HeaderValue::from_static("private, no-cache"),
            ),
        ],
        png,
    )
        .into_response())
}
