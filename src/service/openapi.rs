//! The API definition and its routes. utoipa generates the OpenAPI 3.1 document from the
//! handlers' annotations; it is served at `/openapi.json` (with Swagger UI at `/swagger-ui/`,
//! assets vendored). For the OGC class `oas30` the committed OpenAPI 3.0.3 file
//! (`openapi/openapi-3.0.json`, built into the binary) is served as is at [`OAS30_PATH`]: it
//! was converted from the 3.1 document by [`oas30`], which is kept to regenerate it. Both files
//! are checked in and `tests/api/openapi.rs` fails when either drifts from the code
//! (`SVDEBLUR_UPDATE_OPENAPI=1 cargo test --test api openapi` regenerates them).

pub mod oas30;

use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};
use utoipa_swagger_ui::SwaggerUi;

use super::documents::{Link, StatusInfo};
use super::problem::Problem;
use super::routes::{calibrations, captures, jobs, ops, processes};
use super::state::AppState;

/// The service's API definition.
#[derive(OpenApi)]
#[openapi(
    info(title = "svdeblur", description = "Restoration of images blurred by spatially-variant platform motion, from PSD sensor streams. Job endpoints follow OGC API - Processes Part 1 (Core); every error is an RFC 9457 problem."),
    paths(
        ops::landing, ops::conformance, ops::healthz, ops::readyz, ops::metrics,
        calibrations::create, calibrations::get,
        captures::create, captures::get, captures::delete,
        processes::list, processes::get, processes::execute,
        jobs::list, jobs::get, jobs::results, jobs::result_file, jobs::provenance, jobs::dismiss, jobs::events,
    ),
    components(schemas(Problem, Link, StatusInfo, crate::service::store::JobStatus, crate::service::callbacks::Subscriber)),
    modifiers(&BearerAuth),
    tags(
        (name = "ogc", description = "OGC API landing page and conformance"),
        (name = "data", description = "calibrations and captures"),
        (name = "processes", description = "OGC processes and execution"),
        (name = "jobs", description = "OGC jobs: status, results, provenance, dismiss, events"),
        (name = "operations", description = "health, readiness, metrics"),
    )
)]
pub struct ApiDoc;

/// Declares the per-station bearer token scheme and the metrics token.
struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
        components.add_security_scheme(
            "metrics",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("the server's --metrics-token (not a station token)"))
                    .build(),
            ),
        );
    }
}

/// The OpenAPI 3.1 document, as served.
pub fn document() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

/// Where the OpenAPI 3.0 document is served.
pub const OAS30_PATH: &str = "/openapi-3.0.json";
/// Its media type (OGC `/req/oas30/oas-definition-2`).
pub const OAS30_MEDIA_TYPE: &str = "application/vnd.oai.openapi+json;version=3.0";

/// The committed OpenAPI 3.0.3 file, as served.
pub const DOCUMENT_30: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/openapi/openapi-3.0.json"
));

/// The OpenAPI 3.0.3 form of [`document`], converted now (to regenerate and check the
/// committed file).
pub fn convert_to_30() -> Result<serde_json::Value, oas30::Untranslatable> {
    let doc = serde_json::to_value(document()).expect("the API definition serialises");
    oas30::convert(&doc)
}

/// The API definition routes: both documents and Swagger UI.
pub fn router() -> Router<AppState> {
    Router::new()
        .route(
            OAS30_PATH,
            get(|| async {
                ([(header::CONTENT_TYPE, OAS30_MEDIA_TYPE)], DOCUMENT_30).into_response()
            }),
        )
        // No outside validator: the page asks nothing of hosts the operator did not name.
        .merge(
            SwaggerUi::new("/swagger-ui")
                .url("/openapi.json", document())
                .config(utoipa_swagger_ui::Config::default().validator_url("none")),
        )
}
