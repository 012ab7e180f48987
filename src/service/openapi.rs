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
    modifiers(&BearerAuth, &OperationLinks, &HeadLimits),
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

/// States the limits on request heads (`head`), which apply to every operation: a head refused
/// for them is answered before any route, with a problem too.
struct HeadLimits;

impl Modify for HeadLimits {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use super::head::{MAX_HEADERS, MAX_HEAD_BYTES, MAX_URI_BYTES};
        let limits = format!(
            " Any request may also be refused from its head, before any operation: 414 when the \
             request target is over {MAX_URI_BYTES} bytes, 431 when the head (request line and \
             header fields) is over {MAX_HEAD_BYTES} bytes or has more than {MAX_HEADERS} header \
             fields, 400 when the head is malformed (e.g. a NUL byte in a header value); these \
             answers are problems too, and close the connection."
        );
        let description = openapi.info.description.get_or_insert_with(String::new);
        description.push_str(&limits);
    }
}

/// One link: its name, the operationId it leads to, the runtime expression of the `id`.
type LinkTo = (&'static str, &'static str, &'static str);

/// OpenAPI links between the operations, so a client (and schemathesis's stateful phase)
/// goes from a new job to its status, results, provenance, events and dismissal, and from a
/// stored calibration or capture to reading it back: `(path, method, status, [(link name,
/// operationId, where the id comes from)])`.
const LINKS: &[(&str, &str, &str, &[LinkTo])] = &[
    (
        "/processes/{id}/execution",
        "post",
        "201",
        &[
            ("GetStatus", "getStatus", "$response.body#/jobID"),
            ("GetResults", "getResults", "$response.body#/jobID"),
            ("GetProvenance", "getProvenance", "$response.body#/jobID"),
            ("GetJobEvents", "getJobEvents", "$response.body#/jobID"),
            ("Dismiss", "dismiss", "$response.body#/jobID"),
        ],
    ),
    (
        "/jobs/{id}",
        "get",
        "200",
        &[
            ("GetResults", "getResults", "$response.body#/jobID"),
            ("GetProvenance", "getProvenance", "$response.body#/jobID"),
            ("Dismiss", "dismiss", "$response.body#/jobID"),
        ],
    ),
    (
        "/jobs/{id}",
        "delete",
        "200",
        &[("GetStatus", "getStatus", "$response.body#/jobID")],
    ),
    (
        "/calibrations",
        "post",
        "201",
        &[("GetCalibration", "getCalibration", "$response.body#/id")],
    ),
    (
        "/captures",
        "post",
        "201",
        &[
            ("GetCapture", "getCapture", "$response.body#/id"),
            ("DeleteCapture", "deleteCapture", "$response.body#/id"),
        ],
    ),
];

/// Adds [`LINKS`] to the responses they start from.
struct OperationLinks;

impl Modify for OperationLinks {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::link::LinkBuilder;
        use utoipa::openapi::RefOr;
        for (path, method, status, links) in LINKS {
            let item = openapi
                .paths
                .paths
                .get_mut(*path)
                .unwrap_or_else(|| panic!("no path {path} to link from"));
            let operation = match *method {
                "get" => item.get.as_mut(),
                "post" => item.post.as_mut(),
                "delete" => item.delete.as_mut(),
                _ => None,
            }
            .unwrap_or_else(|| panic!("no {method} {path} to link from"));
            let Some(RefOr::T(response)) = operation.responses.responses.get_mut(*status) else {
                panic!("no {status} response of {method} {path} to link from");
            };
            for (name, operation_id, id) in *links {
                let link = LinkBuilder::new()
                    .operation_id(*operation_id)
                    .parameter("id", *id)
                    .description(format!(
                        "`{operation_id}` of the resource this answer names"
                    ))
                    .build();
                response.links.insert((*name).to_string(), RefOr::T(link));
            }
        }
    }
}

/// The OpenAPI 3.1 document, as served: the generated one as JSON, with its Link Objects'
/// fields under their OpenAPI names (utoipa 5 writes `operation_id`, `request_body` and
/// `operation_ref` in snake case).
pub fn document() -> serde_json::Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).expect("the API definition serialises");
    let responses = doc["paths"]
        .as_object_mut()
        .into_iter()
        .flat_map(|paths| paths.values_mut())
        .filter_map(serde_json::Value::as_object_mut)
        .flat_map(|item| item.values_mut())
        .filter_map(|op| {
            op.get_mut("responses")
                .and_then(serde_json::Value::as_object_mut)
        })
        .flat_map(|r| r.values_mut());
    for response in responses {
        let links = response
            .get_mut("links")
            .and_then(serde_json::Value::as_object_mut);
        for link in links.into_iter().flat_map(|l| l.values_mut()) {
            if let Some(link) = link.as_object_mut() {
                for (snake, camel) in [
                    ("operation_id", "operationId"),
                    ("operation_ref", "operationRef"),
                    ("request_body", "requestBody"),
                ] {
                    if let Some(v) = link.remove(snake) {
                        link.insert(camel.into(), v);
                    }
                }
            }
        }
    }
    doc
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
    oas30::convert(&document())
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
                .external_url_unchecked("/openapi.json", document())
                .config(utoipa_swagger_ui::Config::default().validator_url("none")),
        )
}
