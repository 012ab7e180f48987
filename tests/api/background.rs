//! The `background` process input: the same values and meaning as the CLI's `--background`,
//! reaching the PSF stage, and the estimate per PSD reaching `psf_grid.json` and the provenance.

use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::support::{assert_problem, small, spawn_app};

const WAIT: Duration = Duration::from_secs(60);

#[tokio::test]
async fn the_background_input_reaches_the_psf_stage_and_the_estimate_the_outputs() {
    let app = spawn_app(&[]);
    let f = small();
    // The fixture's sums are 3 V; a feature-only sum of 2.5 V makes the sum show 20 %.
    let mut cal: Value = serde_json::from_str(&f.calibration).unwrap();
    for psd in cal["psds"].as_array_mut().unwrap() {
        psd["feature_sum_v"] = json!(2.5);
    }
    let cal_id = app.calibration_id(&cal.to_string()).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal_id})).await;

    let b = assert_problem(
        app.execute(
            "psf",
            json!({"inputs": {"capture": capture, "background": "sky"}}),
        )
        .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "background", "{b}");
    assert!(
        b["detail"]
            .as_str()
            .unwrap()
            .contains("`auto`, `sum`, `image`, `none`"),
        "{b}"
    );

    let described = app.get_json("/processes/restore-tv").await;
    assert_eq!(
        described["inputs"]["background"]["schema"]["enum"],
        json!(["auto", "sum", "image", "none"])
    );

    for (mode, method) in [("sum", "sum"), ("none", "none"), ("auto", "sum")] {
        let job = app
            .job_id("psf", json!({"capture": capture, "background": mode}))
            .await;
        let done = app.wait_final(&job, WAIT).await;
        assert_eq!(done["status"], "successful", "{mode}: {done}");
        let results = app.get_json(&format!("/jobs/{job}/results")).await;
        let p = &results["provenance"]["value"];
        assert_eq!(p["parameters"]["psf"]["background"], mode);
        let estimate = &p["motion"]["background"]["p0"];
        assert_eq!(estimate["method"], method, "{mode}: {p}");
        assert!(
            (estimate["fraction"].as_f64().unwrap() - 0.2).abs() < 1e-9,
            "{estimate}"
        );
        let warned = p["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("not compensated"));
        assert_eq!(warned, mode == "none", "{mode}: {p}");
        let grid: Value = app
            .get(results["psf_grid.json"]["href"].as_str().unwrap())
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(grid["motion"]["background"]["p0"]["method"], method);
    }

    // What the calibration cannot give fails the job, naming the field.
    let job = app
        .job_id("psf", json!({"capture": capture, "background": "image"}))
        .await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "failed", "{done}");
    let message = done["message"].as_str().unwrap();
    assert!(message.contains("psds[0].active_area_px"), "{message}");
}
