//! The HTTP layer: one module per resource, each exporting its handlers and its `router()`,
//! [`router`] assembling them with the middleware, and the request helpers they share
//! (idempotency keys, bodies). Handlers validate, call the [`Store`](super::store::Store), the
//! blob store and the workers, answer with the [`documents`](super::documents) and turn every
//! error into a problem. Nothing below this layer imports it.

pub mod calibrations;
pub mod captures;
pub mod jobs;
pub mod ops;
pub mod processes;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::Request;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Router;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::trace::TraceLayer;

use super::problem::{panic_response, problem_errors, Problem};
use super::state::AppState;
use super::store::{IdempotencyKey, Inserted, StoredResponse};

/// Every route of the service, with the middleware: problem bodies for bare errors, no reuse
/// of a connection whose request body was refused, panics as 500 problems, request tracing.
pub fn router(state: AppState) -> Router {
    let config = state.config.clone();
    Router::new()
        .merge(ops::router())
        .merge(calibrations::router(&config))
        .merge(captures::router(&config))
        .merge(processes::router(&config))
        .merge(jobs::router())
        .merge(super::openapi::router())
        .layer(axum::middleware::from_fn(problem_errors))
        .layer(axum::middleware::from_fn(close_after_refused_body))
        .layer(CatchPanicLayer::custom(panic_response))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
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
