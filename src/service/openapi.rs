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

use serde_json::{json, Value};

use super::documents::{Link, StatusInfo};
use super::problem::Problem;
use super::processes::{inputs_schema, ProcessId};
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
        jobs::list, jobs::get, jobs::results, jobs::result_file, jobs::provenance, jobs::dismiss, jobs::events, jobs::preview,
    ),
    components(schemas(Problem, Link, StatusInfo, crate::service::store::JobStatus, crate::service::callbacks::Subscriber, jobs::Format, jobs::PreviewImage)),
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
/// `operation_ref` in snake case), the execute operation described once per process
/// ([`execution_per_process`]), the 401 of every operation that takes a token, and the
/// `Idempotency-Key` header's syntax.
pub fn document() -> serde_json::Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).expect("the API definition serialises");
    rename_link_fields(&mut doc);
    execution_per_process(&mut doc);
    unauthorized_responses(&mut doc);
    idempotency_key_syntax(&mut doc);
    result_files(&mut doc);
    job_list_values(&mut doc);
    doc
}

fn rename_link_fields(doc: &mut Value) {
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
}

/// The path every process is executed at, as the handler declares it.
const EXECUTION_TEMPLATE: &str = "/processes/{id}/execution";

/// Replaces the handler's `POST /processes/{id}/execution` by one operation per process at
/// `/processes/<process>/execution` (operationId `execute-<process>`), each with a request
/// schema (`ExecuteRequest.<process>`) whose `inputs` are that process's own and no other: what
/// is described is exactly what each process accepts, as its description (`GET
/// /processes/{id}`) lists it. The handler is one; only its description is per process.
fn execution_per_process(doc: &mut Value) {
    let generic = doc["paths"]
        .as_object_mut()
        .and_then(|paths| paths.remove(EXECUTION_TEMPLATE))
        .expect("the execute operation is declared");
    let request = doc["components"]["schemas"]["ExecuteRequest"].clone();
    for process in ProcessId::ALL {
        let id = process.id();
        let schema_name = format!("ExecuteRequest.{id}");
        let mut body = request.clone();
        body["description"] = Value::from(format!("An execute request of `{id}`."));
        body["properties"]["inputs"] = inputs_schema(
            process,
            &format!("Input name -> value: the inputs of `{id}` (GET /processes/{id})."),
        );
        doc["components"]["schemas"][&schema_name] = body;
        let mut item = generic.clone();
        let op = &mut item["post"];
        op["operationId"] = Value::from(format!("execute-{id}"));
        op["summary"] = Value::from(format!("Execute `{id}` ({})", process.title()));
        if let Some(params) = op["parameters"].as_array_mut() {
            params.retain(|p| !(p["in"] == "path" && p["name"] == "id"));
        }
        op["requestBody"]["content"]["application/json"]["schema"] =
            json!({"$ref": format!("#/components/schemas/{schema_name}")});
        // The path names a process that exists: no 404 for an unknown one.
        if let Some(responses) = op["responses"].as_object_mut() {
            responses.remove("404");
        }
        doc["paths"][format!("/processes/{id}/execution")] = item;
    }
}

/// Every operation that takes a token (`bearer`, or the metrics token) documents the 401 it
/// answers without a valid one.
fn unauthorized_responses(doc: &mut Value) {
    let operations = doc["paths"]
        .as_object_mut()
        .into_iter()
        .flat_map(|paths| paths.values_mut())
        .filter_map(Value::as_object_mut)
        .flat_map(|item| item.values_mut());
    for op in operations {
        let takes_token = op["security"].as_array().is_some_and(|s| {
            s.iter()
                .any(|r| r.as_object().is_some_and(|r| !r.is_empty()))
        });
        if !takes_token {
            continue;
        }
        let Some(responses) = op["responses"].as_object_mut() else {
            continue;
        };
        responses.entry("401").or_insert_with(|| {
            json!({
                "description": "no token, an unknown or revoked token, or a scheme other than Bearer",
                "content": {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
            })
        });
    }
}

/// `GET /jobs`: the list parameters hold at least one value each, `type` only `process` and
/// `processID` only the processes offered (what the handler accepts; another value is a 400).
fn job_list_values(doc: &mut Value) {
    let processes: Vec<&str> = ProcessId::ALL.iter().map(|p| p.id()).collect();
    let params = doc["paths"]["/jobs"]["get"]["parameters"].as_array_mut();
    for p in params.into_iter().flatten() {
        let items = match p["name"].as_str() {
            Some("type") => Some(json!(["process"])),
            Some("processID") => Some(json!(processes)),
            Some("status") => None,
            _ => continue,
        };
        p["schema"]["minItems"] = json!(1);
        if let Some(values) = items {
            p["schema"]["items"] = json!({"type": "string", "enum": values});
        }
    }
}

/// `GET /jobs/{id}/results/{name}`: the output names any process writes, and the media type
/// each is served in, from the processes' output table.
fn result_files(doc: &mut Value) {
    let mut names = Vec::new();
    let mut content = serde_json::Map::new();
    for output in ProcessId::ALL.iter().flat_map(|p| p.outputs()) {
        if !names.contains(&output.name) {
            names.push(output.name);
        }
        let schema = if output.media_type.ends_with("json") {
            json!({"type": "object"})
        } else {
            json!({"type": "string", "format": "binary"})
        };
        content.insert(output.media_type.to_string(), json!({ "schema": schema }));
    }
    let op = &mut doc["paths"]["/jobs/{id}/results/{name}"]["get"];
    if let Some(params) = op["parameters"].as_array_mut() {
        for p in params.iter_mut().filter(|p| p["name"] == "name") {
            p["schema"] = json!({"type": "string", "enum": names});
        }
    }
    op["responses"]["200"]["content"] = Value::Object(content);
}

/// The `Idempotency-Key` header's syntax, as [`routes::idempotency_key`] reads it: 1-255
/// visible ASCII characters without a double quote, no space at either end.
///
/// [`routes::idempotency_key`]: super::routes::idempotency_key
fn idempotency_key_syntax(doc: &mut Value) {
    let parameters = doc["paths"]
        .as_object_mut()
        .into_iter()
        .flat_map(|paths| paths.values_mut())
        .filter_map(Value::as_object_mut)
        .flat_map(|item| item.values_mut())
        .filter_map(|op| op.get_mut("parameters").and_then(Value::as_array_mut))
        .flatten()
        .filter(|p| p["in"] == "header" && p["name"] == "Idempotency-Key");
    for p in parameters {
        p["schema"] = json!({
            "type": "string",
            "minLength": 1,
            "maxLength": 255,
            "pattern": "^[!#-~]([ !#-~]*[!#-~])?$"
        });
    }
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
