//! The served API definitions must equal the checked-in files: `/openapi.json` (OpenAPI 3.1,
//! generated from the code) is `openapi/openapi.json`; `/openapi-3.0.json` (OpenAPI 3.0.3, OGC
//! class `oas30`) serves `openapi/openapi-3.0.json` as built into the binary, and that file must
//! be what the converter makes of the 3.1 document now. When the API changes, regenerate both
//! with `SVDEBLUR_UPDATE_OPENAPI=1 cargo test --test api openapi` and commit them. The 3.0
//! document must hold no 3.1-only construct, and both must pass the `openapi-spec-validator`
//! package (installed by `.ci/run`; required under `CI=true`).

use std::process::Command;

use reqwest::StatusCode;
use serde_json::Value;

const CHECKED_IN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");
const CHECKED_IN_30: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi-3.0.json");

fn updating() -> bool {
    std::env::var_os("SVDEBLUR_UPDATE_OPENAPI").is_some()
}

/// Fails when `current` differs from the file at `path` (after rewriting it when asked to).
fn assert_matches_file(current: &Value, path: &str) {
    if updating() {
        let text = serde_json::to_string_pretty(current).unwrap() + "\n";
        std::fs::write(path, text).unwrap();
    }
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let checked_in: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
    assert!(
        current == &checked_in,
        "{path} differs from the code's API definition; regenerate it with\n    \
         SVDEBLUR_UPDATE_OPENAPI=1 cargo test --test api openapi\nand commit the file"
    );
}

#[tokio::test]
async fn served_spec_matches_the_checked_in_file() {
    let app = crate::support::spawn_app(&[]);
    let served: Value = app.get_json("/openapi.json").await;
    assert_matches_file(&served, CHECKED_IN);
    assert_eq!(served, svdeblur::service::openapi::document());
    // The spec documents every resource, and Swagger UI is served offline.
    for path in [
        "/captures",
        "/processes/restore-tv/execution",
        "/jobs/{id}",
        "/jobs/{id}/results",
        "/jobs/{id}/events",
    ] {
        assert!(served["paths"][path].is_object(), "{path} missing");
    }
    assert!(served["components"]["securitySchemes"]["bearer"].is_object());
    let ui = app.get("/swagger-ui/").await;
    assert_eq!(ui.status(), StatusCode::OK);
    assert!(ui.text().await.unwrap().contains("swagger"));
}

#[tokio::test]
async fn the_openapi_30_definition_is_served_linked_and_checked_in() {
    let app = crate::support::spawn_app(&[]);
    let landing = app.get_json("/").await;
    let link = landing["links"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["href"] == app.url("/openapi-3.0.json").as_str())
        .unwrap_or_else(|| panic!("no link to the 3.0 definition: {landing}"));
    assert_eq!(link["rel"], "service-desc");
    assert_eq!(link["type"], "application/vnd.oai.openapi+json;version=3.0");
    let r = app.get("/openapi-3.0.json").await;
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(
        r.headers()["content-type"],
        "application/vnd.oai.openapi+json;version=3.0"
    );
    let served = r.text().await.unwrap();
    // The committed file is the 3.1 document as converted now ...
    let converted = svdeblur::service::openapi::convert_to_30().expect("a 3.0 form exists");
    assert_matches_file(&converted, CHECKED_IN_30);
    // ... and is served as is (the server built before a regeneration serves the old file).
    if !updating() {
        assert_eq!(
            served,
            std::fs::read_to_string(CHECKED_IN_30).unwrap(),
            "the served 3.0 definition is not the committed file"
        );
    }
    let served: Value = serde_json::from_str(&served).unwrap();
    assert_eq!(served["openapi"], "3.0.3");
    let mut found = Vec::new();
    only_30_constructs(&served, "", Place::Other, &mut found);
    assert!(found.is_empty(), "3.1-only constructs: {found:#?}");
    // The same API: every path and operation of the 3.1 document is there.
    let full: Value = app.get_json("/openapi.json").await;
    let operations = |d: &Value| -> Vec<String> {
        let mut ops = Vec::new();
        for (p, item) in d["paths"].as_object().unwrap() {
            for m in item.as_object().unwrap().keys() {
                ops.push(format!("{m} {p} {}", item[m]["operationId"]));
            }
        }
        ops
    };
    assert_eq!(operations(&served), operations(&full));
    // The nullable reference of the execute request reads as 3.0 tools expect.
    let subscriber = &served["components"]["schemas"]["ExecuteRequest"]["properties"]["subscriber"];
    assert_eq!(subscriber["nullable"], true, "{subscriber}");
    assert_eq!(
        subscriber["allOf"][0]["$ref"],
        "#/components/schemas/Subscriber"
    );
}

/// What the walker is looking at, by where it is in the document.
#[derive(Clone, Copy, PartialEq)]
enum Place {
    /// A JSON Schema.
    Schema,
    /// A map of property names to schemas.
    Properties,
    Other,
}

/// Collects every 3.1-only construct of `v` with its path: in schemas, type lists, type null,
/// `examples`, `const`, `contentMediaType`/`contentEncoding`, numeric exclusive bounds, 2020-12
/// keywords, `$ref` with siblings; at the top, `jsonSchemaDialect`, `webhooks`, a license
/// `identifier`, `info.summary`.
fn only_30_constructs(v: &Value, at: &str, place: Place, found: &mut Vec<String>) {
    const KEYWORDS_31: [&str; 15] = [
        "examples",
        "const",
        "contentMediaType",
        "contentEncoding",
        "prefixItems",
        "$defs",
        "if",
        "dependentSchemas",
        "unevaluatedProperties",
        "patternProperties",
        "propertyNames",
        "contains",
        "$schema",
        "$id",
        "$comment",
    ];
    if at.is_empty() {
        for key in ["jsonSchemaDialect", "webhooks"] {
            if v.get(key).is_some() {
                found.push(format!("/{key}"));
            }
        }
        if v["info"]["license"].get("identifier").is_some() {
            found.push("/info/license/identifier".into());
        }
        if v["info"].get("summary").is_some() {
            found.push("/info/summary".into());
        }
    }
    match v {
        Value::Object(obj) => {
            if place == Place::Schema {
                match obj.get("type") {
                    Some(Value::String(t)) if t == "null" => found.push(format!("{at}: type null")),
                    Some(Value::String(_)) | None => {}
                    Some(other) => found.push(format!("{at}: type {other}")),
                }
                for k in KEYWORDS_31.iter().filter(|k| obj.contains_key(**k)) {
                    found.push(format!("{at}: {k}"));
                }
                for k in ["exclusiveMinimum", "exclusiveMaximum"] {
                    if obj.get(k).is_some_and(|b| !b.is_boolean()) {
                        found.push(format!("{at}: numeric {k}"));
                    }
                }
                if obj.contains_key("$ref") && obj.len() > 1 {
                    found.push(format!("{at}: $ref with siblings"));
                }
            }
            for (k, child) in obj {
                let next = match (place, k.as_str()) {
                    (Place::Properties, _) => Place::Schema,
                    (Place::Schema, "properties") => Place::Properties,
                    (Place::Schema, "items" | "not" | "additionalProperties") => Place::Schema,
                    (Place::Schema, "allOf" | "anyOf" | "oneOf") => Place::Schema,
                    (_, "schema") => Place::Schema,
                    _ if at == "/components/schemas" => Place::Schema,
                    (Place::Schema, _) => Place::Other,
                    _ => Place::Other,
                };
                only_30_constructs(child, &format!("{at}/{k}"), next, found);
            }
        }
        Value::Array(list) => {
            for (i, child) in list.iter().enumerate() {
                only_30_constructs(child, &format!("{at}/{i}"), place, found);
            }
        }
        // (`additionalProperties: false` is OpenAPI 3.0 too.)
        Value::Bool(_) if place == Place::Schema && !at.ends_with("/additionalProperties") => {
            found.push(format!("{at}: boolean schema"))
        }
        _ => {}
    }
}

#[test]
fn the_checked_in_definitions_pass_openapi_spec_validator() {
    let installed = Command::new("python3")
        .args(["-c", "import openapi_spec_validator"])
        .status()
        .is_ok_and(|s| s.success());
    if !installed {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "openapi-spec-validator is missing (.ci/run installs it: pip install openapi-spec-validator)"
        );
        eprintln!("openapi-spec-validator not installed: pip install openapi-spec-validator");
        return;
    }
    for (file, version) in [(CHECKED_IN_30, "3.0"), (CHECKED_IN, "3.1")] {
        let out = Command::new("python3")
            .args(["-m", "openapi_spec_validator", "--schema", version, file])
            .output()
            .expect("python3 runs");
        assert!(
            out.status.success(),
            "{file} is not valid OpenAPI {version}:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// The OpenAPI links lead from a new job to its status, results and dismissal (and from a
/// stored calibration or capture back to it): every link names an operation that exists and
/// only parameters that operation takes, and execute answers with 415 and 413 documented.
#[tokio::test]
async fn operations_are_linked_and_every_link_resolves() {
    let app = crate::support::spawn_app(&[]);
    let doc = app.get_json("/openapi.json").await;
    let mut operations = std::collections::HashMap::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (_, op) in item.as_object().unwrap() {
            if let Some(id) = op["operationId"].as_str() {
                let params: Vec<String> = op["parameters"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .filter_map(|p| p["name"].as_str().map(String::from))
                    .collect();
                operations.insert(id.to_string(), (path.clone(), params));
            }
        }
    }
    let mut linked = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            for (status, response) in op["responses"].as_object().into_iter().flatten() {
                for (name, link) in response["links"].as_object().into_iter().flatten() {
                    let target = link["operationId"].as_str().unwrap();
                    let (_, params) = operations
                        .get(target)
                        .unwrap_or_else(|| panic!("{method} {path} {status} {name}: no {target}"));
                    for p in link["parameters"].as_object().unwrap().keys() {
                        assert!(params.contains(p), "{name}: {target} takes no {p}");
                    }
                    linked.push(format!(
                        "{}:{status}->{target}",
                        op["operationId"].as_str().unwrap()
                    ));
                }
            }
        }
    }
    for expected in [
        "execute-restore-tv:201->getStatus",
        "execute-restore-tv:201->getResults",
        "execute-restore-tv:201->dismiss",
        "getStatus:200->getResults",
        "dismiss:200->getStatus",
        "createCapture:201->getCapture",
    ] {
        assert!(
            linked.iter().any(|l| l == expected),
            "{expected} missing: {linked:?}"
        );
    }
    let execute = &doc["paths"]["/processes/restore-tv/execution"]["post"]["responses"];
    for status in ["413", "415"] {
        assert!(
            execute[status].is_object(),
            "execute does not document {status}"
        );
    }
}
