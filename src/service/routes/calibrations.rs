//! `POST /calibrations` and `GET /calibrations/{id}`: the rig calibration JSON, validated and
//! stored with its derived scale, angle and centre per PSD (Appendix A).

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use sha2::{Digest, Sha256};
use utoipa::ToSchema;

use super::{body_bytes, Link};
use crate::io::formats;
use crate::service::app::AppState;
use crate::service::auth::Station;
use crate::service::problem::{Json, Problem};
use crate::service::store::CalibrationRow;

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

fn info(row: &CalibrationRow) -> CalibrationInfo {
    CalibrationInfo {
        id: row.id.clone(),
        sha256: row.sha256.clone(),
        calibration: serde_json::from_str(&row.document).expect("stored calibrations are JSON"),
        created: row.created_at.clone(),
        links: vec![Link::new(
            format!("/calibrations/{}", row.id),
            "self",
            Some("application/json"),
        )],
    }
}

/// Store a calibration.
#[utoipa::path(post, path = "/calibrations", tag = "data",
    request_body(content = Object, description = "calibration JSON (image size, PSDs with pairs or derived values)", content_type = "application/json"),
    responses(
        (status = 201, description = "stored", body = CalibrationInfo),
        (status = 413, description = "body over the limit", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "invalid calibration (names the field)", body = Problem, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])))]
pub async fn create(
    State(state): State<AppState>,
    Station(station): Station,
    body: Result<Bytes, BytesRejection>,
) -> Result<Response, Problem> {
    let bytes = body_bytes(body, state.config.max_json_bytes)?;
    let text = std::str::from_utf8(&bytes).map_err(|e| {
        Problem::bad_request("invalid-json", format!("the body is not UTF-8: {e}"))
            .at("body", format!("byte {}", e.valid_up_to()))
    })?;
    let calibration = formats::parse_calibration(text, "calibration")?;
    let document = formats::calibration_to_json(&calibration);
    let row = CalibrationRow {
        id: uuid::Uuid::new_v4().to_string(),
        station,
        sha256: hex::encode(Sha256::digest(document.as_bytes())),
        document,
        created_at: state.store.now().await?,
    };
    state.store.insert_calibration(&row).await?;
    let location = format!("/calibrations/{}", row.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(info(&row)),
    )
        .into_response())
}

/// A stored calibration.
#[utoipa::path(get, path = "/calibrations/{id}", tag = "data",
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
) -> Result<Json<CalibrationInfo>, Problem> {
    let row = state
        .store
        .calibration(&station, &id)
        .await?
        .ok_or_else(|| Problem::not_found("calibration", &id))?;
    Ok(Json(info(&row)))
}
