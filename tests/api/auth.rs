//! Access over real HTTP: bearer tokens per ground station, each station sees only its own
//! data (another's answers 404), and an open (token-less) server only on loopback.

use crate::support::{assert_problem, create_token, small, spawn_app_in};
use reqwest::StatusCode;
use serde_json::json;
use std::time::{Duration, Instant};

#[tokio::test]
async fn stations_cannot_see_each_others_data() {
    let dir = tempfile::tempdir().unwrap();
    let kiruna = create_token(dir.path(), "kiruna");
    let svalbard = create_token(dir.path(), "svalbard");
    let app = spawn_app_in(dir.path(), &[]);

    // No token, a malformed header, an unknown token: 401 problems.
    let r = app.get("/jobs").await;
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    let b = assert_problem(r, StatusCode::UNAUTHORIZED).await;
    assert_eq!(b["source"], "Authorization");
    let r = app
        .client
        .get(app.url("/jobs"))
        .header("authorization", "Basic abc")
        .send()
        .await
        .unwrap();
    assert_problem(r, StatusCode::UNAUTHORIZED).await;
    let r = app
        .client
        .get(app.url("/jobs"))
        .bearer_auth("svd_forged")
        .send()
        .await
        .unwrap();
    assert_problem(r, StatusCode::UNAUTHORIZED).await;
    // The scheme's name in any case (RFC 9110): an unknown token, not a malformed header.
    let r = app
        .client
        .get(app.url("/jobs"))
        .header("authorization", "bearer svd_forged")
        .send()
        .await
        .unwrap();
    let b = assert_problem(r, StatusCode::UNAUTHORIZED).await;
    assert!(
        b["detail"].as_str().unwrap().contains("unknown token"),
        "{b}"
    );
    let r = app
        .client
        .get(app.url("/jobs?f=json"))
        .header("authorization", format!("bearer {kiruna}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    // Public: landing page, processes, health.
    assert_eq!(app.get("/").await.status(), StatusCode::OK);
    assert_eq!(app.get("/processes/psf").await.status(), StatusCode::OK);
    assert_eq!(app.get("/healthz").await.status(), StatusCode::OK);

    let a = app.with_token(&kiruna);
    let f = small();
    let cal = a.calibration_id(&f.calibration).await;
    let capture = a.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = a
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    assert_eq!(
        a.wait_final(&job, std::time::Duration::from_secs(60)).await["status"],
        "successful"
    );

    let b = a.with_token(&svalbard);
    for path in [
        format!("/calibrations/{cal}"),
        format!("/captures/{capture}"),
        format!("/jobs/{job}"),
        format!("/jobs/{job}/results"),
        format!("/jobs/{job}/results/psf_grid.npy"),
        format!("/jobs/{job}/provenance"),
        format!("/jobs/{job}/events"),
    ] {
        assert_problem(b.get(&path).await, StatusCode::NOT_FOUND).await;
    }
    assert_eq!(
        b.get_json("/jobs").await["jobs"].as_array().unwrap().len(),
        0
    );
    assert_problem(
        b.delete(&format!("/jobs/{job}")).await,
        StatusCode::NOT_FOUND,
    )
    .await;
    assert_problem(
        b.delete(&format!("/captures/{capture}")).await,
        StatusCode::NOT_FOUND,
    )
    .await;
    let r = b
        .execute("psf", json!({"inputs": {"capture": capture}}))
        .await;
    assert_problem(r, StatusCode::UNPROCESSABLE_ENTITY).await;
    // Nor can it build on the other's calibration.
    let r = b
        .upload(f.parts(json!({"calibration_id": cal})), None)
        .await;
    assert_problem(r, StatusCode::UNPROCESSABLE_ENTITY).await;

    // The owner still sees everything, untouched.
    let a = b.with_token(&kiruna);
    assert_eq!(
        a.get_json(&format!("/jobs/{job}")).await["status"],
        "successful"
    );
    assert_eq!(
        a.get_json("/jobs").await["jobs"].as_array().unwrap().len(),
        1
    );
    // Only the token's hash is stored.
    let db = std::fs::read(dir.path().join("svdeblur.sqlite")).unwrap();
    let needle = kiruna.as_bytes();
    assert!(
        !db.windows(needle.len()).any(|w| w == needle),
        "token stored in clear"
    );
}

#[tokio::test]
async fn a_running_open_server_closes_when_a_token_is_created() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), &["--workers", "0"]);
    assert_eq!(app.get("/jobs").await.status(), StatusCode::OK);

    let token = create_token(dir.path(), "kiruna");
    // Within a couple of seconds, a request without a token is refused.
    let start = Instant::now();
    let refused = loop {
        let r = app.get("/jobs").await;
        if r.status() != StatusCode::OK {
            break r;
        }
        assert!(
            start.elapsed() < Duration::from_secs(3),
            "still open after {:?}",
            start.elapsed()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(refused.headers()["www-authenticate"], "Bearer");
    let b = assert_problem(refused, StatusCode::UNAUTHORIZED).await;
    assert_eq!(b["source"], "Authorization");
    let app = app.with_token(&token);
    assert_eq!(
        app.get_json("/jobs").await["jobs"]
            .as_array()
            .unwrap()
            .len(),
        0
    );
    assert_eq!(
        app.log().matches("open mode ends").count(),
        1,
        "{}",
        app.log()
    );
}

#[test]
fn an_open_server_refuses_a_non_loopback_address() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(crate::support::binary())
        .args(["serve", "--bind", "0.0.0.0:0", "--data-dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("loopback") && err.contains("token create"),
        "{err}"
    );
}
