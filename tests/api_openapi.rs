//! The served `/openapi.json` must equal the checked-in `openapi/openapi.json`. When the API
//! changes, regenerate the file with
//! `SVDEBLUR_UPDATE_OPENAPI=1 cargo test --test api_openapi` and commit it.

mod api_support;

use reqwest::StatusCode;
use serde_json::Value;

const CHECKED_IN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");

#[tokio::test]
async fn served_spec_matches_the_checked_in_file() {
    let app = api_support::spawn_app(&[]);
    let served: Value = app.get_json("/openapi.json").await;
    if std::env::var_os("SVDEBLUR_UPDATE_OPENAPI").is_some() {
        let text = serde_json::to_string_pretty(&served).unwrap() + "\n";
        std::fs::write(CHECKED_IN, text).unwrap();
    }
    let text = std::fs::read_to_string(CHECKED_IN).unwrap_or_default();
    let checked_in: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
    assert!(
        served == checked_in,
        "openapi/openapi.json differs from the served /openapi.json; regenerate it with\n    \
         SVDEBLUR_UPDATE_OPENAPI=1 cargo test --test api_openapi\nand commit the file"
    );
    // The spec documents every resource, and Swagger UI is served offline.
    for path in [
        "/captures",
        "/processes/{id}/execution",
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
