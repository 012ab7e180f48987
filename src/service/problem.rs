//! RFC 9457 problem details: every 4xx/5xx the service sends is an `application/problem+json`
//! body naming what was wrong (`source` is the upload part or input, `location` the line, column,
//! field or sample). Crate errors, axum's extractor rejections, its bare 404/405 answers and
//! panics all end up here. The `type` is the exception URI of OGC API - Processes - Part 1 for
//! the kinds it defines (no such process, no such job, result not ready), which OGC clients
//! and test suites match on; every other kind is the service's own `urn:svdeblur:problem:`.

use axum::extract::path::ErrorKind;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::extract::Request;
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use super::store::StoreError;
use crate::Error;

/// The media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// An RFC 9457 problem details object.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Problem {
    /// A URI naming the kind of problem: an OGC API - Processes exception type
    /// (`http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/no-such-job`, ...) where
    /// one exists, else `urn:svdeblur:problem:<kind>`.
    #[serde(rename = "type", serialize_with = "type_uri")]
    #[schema(value_type = String)]
    pub kind: &'static str,
    pub title: &'static str,
    pub status: u16,
    /// What was wrong, for a human.
    pub detail: String,
    /// The upload part, input or file the problem is in.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// Line, column, field or sample within `source`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub location: Option<String>,
    /// Send `WWW-Authenticate: Bearer` (a 401).
    #[serde(skip)]
    pub bearer_challenge: bool,
    /// Send `Retry-After` with this many seconds (a 429 or 503).
    #[serde(skip)]
    pub retry_after: Option<u32>,
}

/// Where the exception types of OGC API - Processes - Part 1 (Core) 1.0 live.
pub const OGC_EXCEPTIONS: &str = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/";

/// The kinds Part 1 defines an exception type for, under their OGC names.
pub const OGC_KINDS: [&str; 3] = ["no-such-process", "no-such-job", "result-not-ready"];

/// Our own problem types.
pub const OWN_TYPES: &str = "urn:svdeblur:problem:";

/// The problem type URI of a kind.
pub fn type_uri_of(kind: &str) -> String {
    if OGC_KINDS.contains(&kind) {
        format!("{OGC_EXCEPTIONS}{kind}")
    } else {
        format!("{OWN_TYPES}{kind}")
    }
}

fn type_uri<S: serde::Serializer>(kind: &&'static str, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(&type_uri_of(kind))
}

impl Problem {
    /// A problem of `kind` (the last part of its type URI) with HTTP `status`.
    pub fn new(status: StatusCode, kind: &'static str, detail: impl Into<String>) -> Self {
        Problem {
            kind,
            title: status.canonical_reason().unwrap_or("Error"),
            status: status.as_u16(),
            detail: detail.into(),
            source: None,
            location: None,
            bearer_challenge: false,
            retry_after: None,
        }
    }

    /// Names the input and the place in it.
    pub fn at(mut self, source: impl Into<String>, location: impl Into<String>) -> Self {
        self.source = Some(source.into());
        self.location = Some(location.into());
        self
    }

    pub fn bad_request(kind: &'static str, detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, kind, detail)
    }

    pub fn unprocessable(kind: &'static str, detail: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, kind, detail)
    }

    pub fn not_found(what: &str, id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "not-found",
            format!("no {what} '{id}'"),
        )
    }

    /// No process of this id (OGC `no-such-process`).
    pub fn no_such_process(id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "no-such-process",
            format!("no process '{id}'"),
        )
        .at("path", "id")
    }

    /// No job of this id for the caller's station (OGC `no-such-job`).
    pub fn no_such_job(id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "no-such-job",
            format!("no job '{id}'"),
        )
        .at("path", "id")
    }

    /// An execution's `capture` input names no capture of the station.
    pub fn unknown_capture(id: &str) -> Self {
        Self::unprocessable("unknown-capture", format!("no capture '{id}'")).at("inputs", "capture")
    }

    pub fn too_large(source: &str, limit: u64) -> Self {
        Self::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too-large",
            format!("{source} is over the limit of {limit} bytes"),
        )
        .at(source, "size")
    }

    /// A server-side failure; the detail is logged and also returned (no secrets are in it).
    /// 429: the station already has `limit` unfinished jobs; retry after `retry_after` seconds.
    pub fn station_full(limit: i64, retry_after: u32) -> Self {
        Problem {
            retry_after: Some(retry_after),
            ..Problem::new(
                StatusCode::TOO_MANY_REQUESTS,
                "too-many-jobs",
                format!(
                    "the station has {limit} unfinished (queued or running) jobs, the most it \
                     may have; retry after {retry_after} s, when one of them has finished"
                ),
            )
        }
    }

    pub fn internal(detail: impl Into<String>) -> Self {
        let detail = detail.into();
        tracing::error!("internal error: {detail}");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", detail)
    }

    pub fn status_code(&self) -> StatusCode {
        StatusCode::from_u16(self.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR)
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let status = self.status_code();
        let body = serde_json::to_vec(&self).expect("problem serialises");
        let mut response = (
            status,
            [(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON))],
            body,
        )
            .into_response();
        if self.bearer_challenge {
            response
                .headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        if let Some(seconds) = self.retry_after {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(seconds));
        }
        response
    }
}

/// I/O failures: a full disk is 507 (nothing half-written is kept), anything else 500.
pub fn io_problem(context: &str, e: &std::io::Error) -> Problem {
    if e.kind() == std::io::ErrorKind::StorageFull || e.raw_os_error() == Some(libc::ENOSPC) {
        tracing::error!("disk full: {context}: {e}");
        Problem::new(
            StatusCode::INSUFFICIENT_STORAGE,
            "storage-full",
            format!("{context}: the disk is full; nothing was stored"),
        )
    } else {
        Problem::internal(format!("{context}: {e}"))
    }
}

impl From<Error> for Problem {
    fn from(e: Error) -> Self {
        match e {
            Error::Input {
                source_name,
                location,
                message,
            } => Problem::unprocessable(
                "invalid-input",
                format!("{source_name}: {location}: {message}"),
            )
            .at(source_name, location),
            Error::Calibration { ref psd, .. } => {
                let location = format!("psds[id={psd}]");
                Problem::unprocessable("invalid-calibration", e.to_string())
                    .at("calibration", location)
            }
            Error::Image {
                ref source_name, ..
            } => {
                let source = source_name.clone();
                Problem::unprocessable("invalid-image", e.to_string()).at(source, "header")
            }
            Error::Motion(m) => Problem::unprocessable("motion", m),
            Error::Numerics(m) => Problem::internal(format!("numerics: {m}")),
            Error::Cancelled => {
                Problem::new(StatusCode::CONFLICT, "cancelled", "the job was dismissed")
            }
            Error::Service { context, message } => {
                Problem::internal(format!("{context}: {message}"))
            }
            Error::Io { context, source } => io_problem(&context, &source),
        }
    }
}

impl From<StoreError> for Problem {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::StorageFull(m) => {
                tracing::error!("disk full: database: {m}");
                Problem::new(
                    StatusCode::INSUFFICIENT_STORAGE,
                    "storage-full",
                    format!("database: {m}; nothing was stored"),
                )
            }
            StoreError::Unavailable(m) => {
                tracing::warn!("database unavailable: {m}");
                Problem::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "unavailable",
                    format!("database unavailable: {m}; retry later"),
                )
            }
            // Only a job insert reports it: the capture went while the execution was checked.
            StoreError::UnknownCapture(id) => Problem::unknown_capture(&id),
            // The route answers it with its own wait (`Problem::station_full`); this is the
            // fallback of any other caller.
            StoreError::StationFull { limit, .. } => Problem::station_full(limit, 1),
            StoreError::Other(m) => Problem::internal(format!("database: {m}")),
        }
    }
}

impl From<JsonRejection> for Problem {
    fn from(r: JsonRejection) -> Self {
        let status = r.status();
        let kind = if status == StatusCode::PAYLOAD_TOO_LARGE {
            "too-large"
        } else if status == StatusCode::UNSUPPORTED_MEDIA_TYPE {
            "unsupported-media-type"
        } else {
            "invalid-json"
        };
        Problem::new(status, kind, r.body_text()).at("body", "json")
    }
}

impl From<QueryRejection> for Problem {
    fn from(r: QueryRejection) -> Self {
        Problem::bad_request("invalid-query", r.body_text()).at("query", "parameters")
    }
}

impl From<PathRejection> for Problem {
    fn from(r: PathRejection) -> Self {
        if r.status().is_server_error() {
            return Problem::internal(r.body_text());
        }
        let key = match &r {
            PathRejection::FailedToDeserializePathParams(e) => match e.kind() {
                ErrorKind::InvalidUtf8InPathParam { key }
                | ErrorKind::ParseErrorAtKey { key, .. }
                | ErrorKind::DeserializeError { key, .. } => Some(key.clone()),
                _ => None,
            },
            _ => None,
        };
        let problem = Problem::new(r.status(), "invalid-path", r.body_text());
        match key {
            Some(key) => problem.at("path", key),
            None => problem,
        }
    }
}

/// A JSON body whose rejections are problems.
#[derive(axum::extract::FromRequest)]
#[from_request(via(axum::Json), rejection(Problem))]
pub struct Json<T>(pub T);

impl<T: Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

/// A query string whose rejections are problems.
#[derive(axum::extract::FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(Problem))]
pub struct Query<T>(pub T);

/// Path parameters whose rejections are problems naming the parameter.
#[derive(axum::extract::FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(Problem))]
pub struct Path<T>(pub T);

/// Gives an error response that is not a problem yet (axum's bare 404 and 405, a nested router's
/// empty 404, a plain-text rejection) a problem body naming the method and path. Headers such
/// as `Allow` are kept.
pub async fn problem_errors(request: Request, next: Next) -> Response {
    let (method, path) = (request.method().clone(), request.uri().path().to_string());
    let response = next.run(request).await;
    let status = response.status();
    let is_problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(PROBLEM_JSON.as_bytes()));
    if is_problem || !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let (mut parts, body) = response.into_parts();
    let problem = match status {
        StatusCode::NOT_FOUND => {
            Problem::new(status, "not-found", format!("no resource at {path}"))
        }
        StatusCode::METHOD_NOT_ALLOWED => Problem::new(
            status,
            "method-not-allowed",
            format!("{method} is not allowed on {path}; the Allow header lists what is"),
        ),
        _ => {
            let text = axum::body::to_bytes(body, 4096)
                .await
                .ok()
                .and_then(|b| String::from_utf8(b.to_vec()).ok())
                .filter(|t| !t.trim().is_empty());
            let detail = text.unwrap_or_else(|| {
                let reason = status.canonical_reason().unwrap_or("error");
                format!("{method} {path}: {reason}")
            });
            if status.is_server_error() {
                Problem::internal(detail)
            } else {
                Problem::new(status, "invalid-request", detail)
            }
        }
    };
    parts.headers.remove(header::CONTENT_TYPE);
    parts.headers.remove(header::CONTENT_LENGTH);
    let mut out = problem.into_response();
    out.headers_mut().extend(parts.headers);
    out
}

/// Turns a panic inside a handler into a 500 problem (the server keeps serving).
pub fn panic_response(panic: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let what = panic
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| panic.downcast_ref::<&str>().copied())
        .unwrap_or("unknown panic");
    Problem::internal(format!("handler panicked: {what}")).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The OGC kinds get the OGC exception URIs, the rest our own URNs.
    #[test]
    fn ogc_kinds_have_ogc_exception_types() {
        let json = |p: Problem| serde_json::to_value(p).unwrap()["type"].clone();
        assert_eq!(
            json(Problem::no_such_job("j")),
            "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/no-such-job"
        );
        assert_eq!(
            json(Problem::no_such_process("p")),
            "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/no-such-process"
        );
        assert_eq!(
            json(Problem::not_found("capture", "c")),
            "urn:svdeblur:problem:not-found"
        );
    }

    /// A job insert that finds its capture gone answers like an unknown capture (422 naming
    /// the input), not a 500.
    #[test]
    fn a_capture_deleted_meanwhile_is_an_unknown_capture() {
        let p = Problem::from(StoreError::UnknownCapture("c-1".into()));
        assert_eq!(
            (p.status, p.kind, p.source.as_deref(), p.location.as_deref()),
            (422, "unknown-capture", Some("inputs"), Some("capture"))
        );
        assert_eq!(p.detail, "no capture 'c-1'");
    }
}
