//! The `quality` input of `restore-tv` over real HTTP: described by the process, mapped to the
//! preset's grid and iterations (visible in the provenance), its expected time stated in the
//! job status, and refused with a problem naming the input when mixed with explicit choices or
//! misspelt.

use std::time::Duration;

use crate::support::{assert_problem, small, spawn_app};
use reqwest::StatusCode;
use serde_json::json;
use svdeblur::presets::Quality;

#[tokio::test]
async fn quality_preset_sets_the_job_and_states_its_expected_time() {
    let app = spawn_app(&[]);
    let tv = app.get_json("/processes/restore-tv").await;
    assert_eq!(
        tv["inputs"]["quality"]["schema"]["enum"],
        json!(["fast", "balanced", "best"])
    );
    let lr = app.get_json("/processes/restore-lr").await;
    assert!(lr["inputs"].get("quality").is_none());

    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let r = app
        .execute(
            "restore-tv",
            json!({"inputs": {"capture": capture, "quality": "fast"}}),
        )
        .await;
    assert_eq!(r.status(), StatusCode::CREATED);
    let status: serde_json::Value = r.json().await.unwrap();
    let fast = Quality::Fast.preset();
    let image = &app.get_json(&format!("/captures/{capture}")).await["image"];
    let (width, height) = (
        image["width"].as_u64().unwrap(),
        image["height"].as_u64().unwrap(),
    );
    // The small fixture is gray.
    let expected = fast.expected_seconds(width as usize, height as usize, 1);
    assert_eq!(status["quality"], "fast");
    assert!(
        (status["expectedSeconds"].as_f64().unwrap() - expected).abs() < 1e-9,
        "{status} vs {expected}"
    );
    assert!(
        status["message"]
            .as_str()
            .unwrap()
            .contains("expected about"),
        "{status}"
    );
    let job = status["jobID"].as_str().unwrap();
    let done = app.wait_final(job, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_eq!(done["expectedSeconds"], status["expectedSeconds"]);
    let provenance = app.get_json(&format!("/jobs/{job}/results")).await;
    let text = provenance.to_string();
    assert!(
        text.contains(&format!("\"tolerance\":{}", fast.tolerance)),
        "the preset's PSF tolerance is not in the provenance: {text}"
    );

    for (inputs, location) in [
        (
            json!({"capture": capture, "quality": "fast", "grid": 5}),
            "grid",
        ),
        (
            json!({"capture": capture, "quality": "best", "options": {"iterations": 3}}),
            "options.iterations",
        ),
        (json!({"capture": capture, "quality": "fastest"}), "quality"),
    ] {
        let body = assert_problem(
            app.execute("restore-tv", json!({ "inputs": inputs })).await,
            StatusCode::BAD_REQUEST,
        )
        .await;
        assert_eq!(body["location"], location, "{body}");
    }
    let body = assert_problem(
        app.execute(
            "restore-lr",
            json!({"inputs": {"capture": capture, "quality": "fast"}}),
        )
        .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(body["location"], "quality", "{body}");
}
