//! The HTTP layer: one module per resource, each exporting its handlers and its `router()`,
//! [`router`] assembling them with the middleware, and the request helpers they share
//! (idempotency keys, bodies). Handlers validate, call the [`Store`](super::store::Store), the
//! blob store and the workers, answer with the [`documents`](super::documents) and turn every
//! error into a problem. Nothing below this layer imports it.

pub mod base;
pub mod calibrations;
pub mod captures;
pub mod inputs;
pub mod jobs;
pub mod ops;
pub mod page;
pub mod processes;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::MethodRouter;
use axum::Router;
use futures_util::StreamExt;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;

use super::metrics::Metrics;
use super::problem::{panic_response, problem_errors, Problem};
use super::state::AppState;
use super::store::{IdempotencyKey, Inserted, StoredResponse};

/// Every route of the service, with the middleware: problem bodies for bare errors, a request
/// body that stalls cut after `--body-idle-timeout-seconds` (408), no reuse of a connection
/// whose request body was refused, panics as 500 problems, request metrics, request tracing.
pub fn router(state: AppState) -> Router {
    let config = state.config.clone();
    let metrics = state.metrics.clone();
    let idle = Duration::from_secs(config.body_idle_timeout_seconds);
    Router::new()
        .merge(ops::router())
        .merge(calibrations::router(&config))
        .merge(captures::router(&config))
        .merge(processes::router(&config))
        .merge(jobs::router())
        .merge(super::openapi::router())
        .layer(axum::middleware::from_fn(problem_errors))
        .layer(axum::middleware::from_fn_with_state(idle, cut_stalled_body))
        .layer(axum::middleware::from_fn(close_after_refused_body))
        .layer(CatchPanicLayer::custom(panic_response))
        .layer(axum::middleware::from_fn_with_state(metrics, count_request))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// Counts a request in the node's metrics by its route's template (what a panic turned into a
/// 500 included), once its response's head is ready.
async fn count_request(
    State(metrics): State<Arc<Metrics>>,
    request: Request,
    next: Next,
) -> Response {
    let started = std::time::Instant::now();
    let method = request.method().as_str().to_string();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let response = next.run(request).await;
    metrics.request(
        &method,
        &route,
        response.status().as_u16(),
        started.elapsed(),
    );
    response
}

/// A route whose request body may be at most `limit` bytes: a request that declares more in
/// its `Content-Length` is refused from its headers (413, before the body is touched, so no
/// `100 Continue` is sent), and a body that turns out longer is cut at the limit as it is read.
pub fn limited<S>(route: MethodRouter<S>, limit: u64) -> MethodRouter<S>
where
    S: Clone + Send + Sync + 'static,
{
    route
        .layer(DefaultBodyLimit::max(
            usize::try_from(limit).unwrap_or(usize::MAX),
        ))
        .layer(axum::middleware::from_fn_with_state(
            limit,
            refuse_declared_length,
        ))
}

/// The 413 of [`limited`], from the headers alone. hyper sends `100 Continue` only when the
/// body is first polled; this answers without polling it.
async fn refuse_declared_length(
    State(limit): State<u64>,
    request: Request,
    next: Next,
) -> Response {
    let declared = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    match declared {
        Some(n) if n > limit => Problem::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too-large",
            format!("the body ({n} bytes, from Content-Length) is over the limit of {limit} bytes"),
        )
        .at("Content-Length", "header")
        .into_response(),
        _ => next.run(request).await,
    }
}

/// Cuts a request body that sends nothing for `idle` while it is being read: the handler's read
/// fails, and whatever it answered becomes a 408 problem (with `Connection: close`, added by
/// [`close_after_refused_body`]). The clock runs only while the server waits for the next
/// piece, not while it handles the last one.
async fn cut_stalled_body(State(idle): State<Duration>, request: Request, next: Next) -> Response {
    let has_body = request.headers().contains_key(header::CONTENT_LENGTH)
        || request.headers().contains_key(header::TRANSFER_ENCODING);
    if !has_body {
        return next.run(request).await;
    }
    let stalled = Arc::new(AtomicBool::new(false));
    let (parts, body) = request.into_parts();
    let flag = stalled.clone();
    let pieces = futures_util::stream::unfold(
        (body.into_data_stream(), false),
        move |(mut stream, cut)| {
            let flag = flag.clone();
            async move {
                if cut {
                    return None;
                }
                match tokio::time::timeout(idle, stream.next()).await {
                    Ok(Some(piece)) => Some((piece, (stream, false))),
                    Ok(None) => None,
                    Err(_) => {
                        flag.store(true, Ordering::Release);
                        let e =
                            axum::Error::new(format!("nothing received for {} s", idle.as_secs()));
                        Some((Err(e), (stream, true)))
                    }
                }
            }
        },
    );
    let request = Request::from_parts(parts, Body::from_stream(pieces));
    let response = next.run(request).await;
    if stalled.load(Ordering::Acquire) {
        tracing::warn!("a request body stalled for {} s: cut", idle.as_secs());
        return Problem::new(
            StatusCode::REQUEST_TIMEOUT,
            "body-timeout",
            format!(
                "the request body sent nothing for {} s (--body-idle-timeout-seconds): the request was cut",
                idle.as_secs()
            ),
        )
        .at("body", "timeout")
        .into_response();
    }
    response
}

/// An error answered before the request body was read whole (a refused upload) leaves the
/// connection unusable: tell the client not to reuse it.
async fn close_after_refused_body(request: Request, next: Next) -> Response {
    let has_body = request.headers().contains_key(header::CONTENT_LENGTH)
        || request.headers().contains_key(header::TRANSFER_ENCODING);
    let mut response = next.run(request).await;
    let status = response.status();
    if has_body && (status.is_client_error() || status.is_server_error()) {
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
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
