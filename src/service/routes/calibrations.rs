//! `POST /calibrations` and `GET /calibrations/{id}`: the rig calibration JSON, validated and
//! stored with its derived scale, angle and centre per PSD (Appendix A). As for captures, a
//! retried `POST` with the same `Idempotency-Key` gets the first response back, so a ground
//! station whose link dropped the answer does not store the calibration twice.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::Response;
use axum::routing;
use axum::Router;
use serde::Serialize;
use sha2::{Digest, Sha256};
use utoipa::ToSchema;

use super::base::BaseUrl;
use super::{body_bytes, created_or_replay, idempotency_key, replay_or_conflict};
use crate::io::formats;
use crate::service::auth::Station;
use crate::service::config::ServeArgs;
use crate::service::documents::Link;
use crate::service::problem::{Json, Path, Problem};
use crate::service::state::AppState;
use crate::service::store::{CalibrationRow, Created, IdempotencyKey, Inserted};

/// The calibration routes (bodies up to `--max-json-bytes`).
pub fn router(config: &ServeArgs) -> Router<AppState> {
    Router::new()
        .route(
            "/calibrations",
            super::limited(routing::post(create), config.max_json_bytes),
        )
        .route("/calibrations/{id}", routing::get(self::get))
}

/// A stored calibration.
#[derive(Debug, Serialize, ToSchema)]
pub struct CalibrationInfo {
    pub id: String,
    /// SHA-256 of the stored document.
    pub sha256: String,
    /// The calibration with the derived values of every PSD.
    #[schema(value_type = Object)]
    pub calibration: serde_json::Value,
    pub created: String,
    pub links: Vec<Link>,
}

fn info(row: &CalibrationRow, base: &BaseUrl) -> CalibrationInfo {
    CalibrationInfo {
        id: row.id.clone(),
        sha256: row.sha256.clone(),
        calibration: serde_json::from_str(&row.document).expect("stored calibrations are JSON"),
        created: row.created_at.clone(),
        links: vec![Link::new(
            base.href(&format!("/calibrations/{}", row.id)),
            "self",
            Some("application/json"),
        )],
    }
}

/// Store a calibration.
#[utoipa::path(post, path = "/calibrations", operation_id = "createCalibration", tag = "data",
    request_body(content = Object, description = "calibration JSON (image size, PSDs with pairs or derived values)", content_type = "application/json"),
    params(("Idempotency-Key" = Option<String>, Header, description = "a retry with the same key and body returns the first response")),
    responses(
        (status = 201, description = "stored (or the first response to this Idempotency-Key)", body = CalibrationInfo),
        (status = 400, description = "body not UTF-8, or a malformed Idempotency-Key", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "invalid calibration (names the field), or Idempotency-Key reused with another body", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn create(
    State(state): State<AppState>,
    Station(station): Station,
    base: BaseUrl,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, Problem> {
    let bytes = body_bytes(body, state.config.max_json_bytes)?;
    let key = idempotency_key(
        &headers,
        "calibrations",
        hex::encode(Sha256::digest(&bytes)),
    )?;
    if let Some(key) = &key {
        if let Some(first) = state.store.idempotent_response(&station, key).await? {
            return replay_or_conflict(first, key);
        }
    }
    let text = std::str::from_utf8(&bytes).map_err(|e| {
        Problem::bad_request("invalid-json", format!("the body is not UTF-8: {e}"))
            .at("body", format!("byte {}", e.valid_up_to()))
    })?;
    let stored = store_calibration(&state, &station, &base, text, key.as_ref()).await?;
    created_or_replay(stored.inserted, key.as_ref(), stored.location, stored.body)
}

/// A stored (or replayed) calibration: the insert's outcome, the row, its `Location` and body.
pub struct StoredCalibration {
    pub inserted: Inserted,
    pub row: CalibrationRow,
    pub location: String,
    pub body: String,
}

/// THE calibration commit: reads `text` with the shared calibration reader, checks it against
/// the image limits and stores it for `station`. `POST /calibrations` and execute requests that
/// give a calibration by reference or inline both end here.
pub async fn store_calibration(
    state: &AppState,
    station: &str,
    base: &BaseUrl,
    text: &str,
    key: Option<&IdempotencyKey>,
) -> Result<StoredCalibration, Problem> {
    let calibration = formats::parse_calibration(text, "calibration")?;
    formats::check_calibration_size(&calibration, &state.config.image_limits(), "calibration")?;
    let document = formats::calibration_to_json(&calibration);
    let row = CalibrationRow {
        id: uuid::Uuid::new_v4().to_string(),
        station: station.to_string(),
        sha256: hex::encode(Sha256::digest(document.as_bytes())),
        document,
        created_at: state.store.now().await?,
    };
    let location = base.href(&format!("/calibrations/{}", row.id));
    let body = serde_json::to_string(&info(&row, base)).expect("calibration info serialises");
    let created = Created {
        location: &location,
        body: &body,
    };
    let inserted = state.store.insert_calibration(&row, key, created).await?;
    if matches!(inserted, Inserted::New(())) {
        tracing::info!(calibration = %row.id, "calibration stored");
    }
    Ok(StoredCalibration {
        inserted,
        row,
        location,
        body,
    })
}

/// A stored calibration.
#[utoipa::path(get, path = "/calibrations/{id}", operation_id = "getCalibration", tag = "data",
    params(("id" = String, Path, description = "calibration id")),
    responses(
        (status = 200, body = CalibrationInfo),
        (status = 404, body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn get(
    State(state): State<AppState>,
    Station(station): Station,
    Path(id): Path<String>,
    base: BaseUrl,
) -> Result<Json<CalibrationInfo>, Problem> {
    let row = state
        .store
        .calibration(&station, &id)
        .await?
        .ok_or_else(|| Problem::not_found("calibration", &id))?;
    Ok(Json(info(&row, &base)))
}
