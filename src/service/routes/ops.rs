//! The OGC landing page and conformance classes, and the operational endpoints: `/healthz`
//! (the process answers), `/readyz` (database writable, disk space above the minimum) and
//! `/metrics` (Prometheus metrics, `service::metrics`; also on a separate address with
//! `--metrics-bind`).

use std::path::Path;

use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use serde::Serialize;
use utoipa::ToSchema;

use super::base::BaseUrl;
use crate::service::auth::{metrics_access, MetricsDoor};
use crate::service::documents::Link;
use crate::service::metrics;
use crate::service::openapi::{OAS30_MEDIA_TYPE, OAS30_PATH};
use crate::service::problem::{Json, Problem};
use crate::service::state::AppState;

/// The landing page, conformance and operational routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(landing))
        .route("/conformance", get(conformance))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
}

/// The OGC API landing page.
#[derive(Debug, Serialize, ToSchema)]
pub struct LandingPage {
    pub title: String,
    pub description: String,
    pub links: Vec<Link>,
}

/// The conformance classes implemented.
#[derive(Debug, Serialize, ToSchema)]
pub struct Conformance {
    #[serde(rename = "conformsTo")]
    pub conforms_to: Vec<String>,
}

/// Health and readiness.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    pub status: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub free_bytes: Option<u64>,
}

/// Landing page.
#[utoipa::path(get, path = "/", operation_id = "getLandingPage", tag = "ogc", responses((status = 200, body = LandingPage)))]
pub async fn landing(base: BaseUrl) -> Json<LandingPage> {
    let href = |p: &str| base.href(p);
    let rel = |r: &str| format!("http://www.opengis.net/def/rel/ogc/1.0/{r}");
    Json(LandingPage {
        title: "svdeblur restoration service".into(),
        description: "Restoration of images blurred by spatially-variant platform motion, from PSD sensor streams (OGC API - Processes)".into(),
        links: vec![
            Link::new(href("/"), "self", Some("application/json")),
            Link::new(href("/openapi.json"), "service-desc", Some("application/vnd.oai.openapi+json;version=3.1")),
            Link::new(href(OAS30_PATH), "service-desc", Some(OAS30_MEDIA_TYPE)),
            Link::new(href("/swagger-ui/"), "service-doc", Some("text/html")),
            Link::new(href("/conformance"), &rel("conformance"), Some("application/json")),
            Link::new(href("/processes"), &rel("processes"), Some("application/json")),
            Link::new(href("/jobs"), &rel("job-list"), Some("application/json")),
        ],
    })
}

/// Conformance classes.
#[utoipa::path(get, path = "/conformance", operation_id = "getConformance", tag = "ogc", responses((status = 200, body = Conformance)))]
pub async fn conformance() -> Json<Conformance> {
    let base = "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf";
    Json(Conformance {
        conforms_to: [
            "core",
            "json",
            "ogc-process-description",
            "oas30",
            "job-list",
            "dismiss",
            "callback",
        ]
        .iter()
        .map(|c| format!("{base}/{c}"))
        .collect(),
    })
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", operation_id = "getHealth", tag = "operations", responses((status = 200, body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        free_bytes: None,
    })
}

/// Free bytes on the file system of `dir`.
fn free_bytes(dir: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).map_err(std::io::Error::other)?;
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid NUL-terminated path and `s` a writable statvfs.
    if unsafe { libc::statvfs(c.as_ptr(), &mut s) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(s.f_bavail as u64 * s.f_frsize as u64)
}

/// Readiness: the database takes a write and the disk has room.
#[utoipa::path(get, path = "/readyz", operation_id = "getReadiness", tag = "operations",
    responses((status = 200, body = Health), (status = 503, body = Problem, content_type = "application/problem+json")))]
pub async fn readyz(State(state): State<AppState>) -> Result<Json<Health>, Problem> {
    let unavailable =
        |detail: String| Problem::new(StatusCode::SERVICE_UNAVAILABLE, "not-ready", detail);
    state
        .store
        .check_writable()
        .await
        .map_err(|e| unavailable(format!("database not writable: {e}")))?;
    let free = free_bytes(&state.config.data_dir)
        .map_err(|e| unavailable(format!("cannot stat the data directory: {e}")))?;
    if free < state.config.min_free_bytes {
        return Err(unavailable(format!(
            "{free} bytes free in the data directory, below the minimum of {}",
            state.config.min_free_bytes
        )));
    }
    Ok(Json(Health {
        status: "ready".into(),
        free_bytes: Some(free),
    }))
}

/// Prometheus metrics (OpenMetrics text; see `service::metrics`): on the main address only with
/// the metrics token, or while the service runs open.
#[utoipa::path(get, path = "/metrics", operation_id = "getMetrics", tag = "operations",
    responses(
        (status = 200, description = "OpenMetrics text format", content_type = "application/openmetrics-text"),
        (status = 401, body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "served on the metrics address instead", body = Problem, content_type = "application/problem+json")),
    security((), ("metrics" = [])))]
pub async fn metrics(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    exposition(&state, &headers, MetricsDoor::Main).await
}

/// `/metrics` on the `--metrics-bind` address.
async fn scraper_metrics(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    exposition(&state, &headers, MetricsDoor::Scraper).await
}

async fn exposition(
    state: &AppState,
    headers: &HeaderMap,
    door: MetricsDoor,
) -> Result<Response, Problem> {
    metrics_access(state, headers, door).await?;
    let counts = state.store.job_counts().await?;
    let text = state.metrics.encode(&counts, state.workers.running());
    Ok(([(header::CONTENT_TYPE, metrics::CONTENT_TYPE)], text).into_response())
}

/// The routes of the `--metrics-bind` address: `/metrics` and `/healthz`.
pub fn scraper_router(state: AppState) -> Router {
    Router::new()
        .route("/metrics", get(scraper_metrics))
        .route("/healthz", get(healthz))
        .layer(axum::middleware::from_fn(
            crate::service::problem::problem_errors,
        ))
        .with_state(state)
}
