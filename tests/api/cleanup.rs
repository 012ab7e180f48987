//! What the service stores goes when its resource goes: idempotency keys die with the capture or
//! job they created (deleted, dismissed, purged) and expire; a capture's deletion keeps its
//! finished jobs; blob files no row knows (a crash between an output's commit and its record)
//! are swept at start.

use std::time::{Duration, SystemTime};

use crate::support::{small, spawn_app, spawn_app_in, TestApp};
use reqwest::{Response, StatusCode};
use serde_json::{json, Value};

const WAIT: Duration = Duration::from_secs(60);

/// `POST /processes/psf/execution` on `capture` with `Idempotency-Key: key`.
async fn execute_with_key(app: &TestApp, capture: &str, key: &str) -> Response {
    app.client
        .post(app.url("/processes/psf/execution"))
        .header("Idempotency-Key", key)
        .json(&json!({"inputs": {"capture": capture, "grid": 3}}))
        .send()
        .await
        .expect("request")
}

/// The id in a 201 answer, and whether it was a replay.
async fn created(r: Response, id: &str) -> (String, bool) {
    let replayed = r.headers().contains_key("idempotent-replayed");
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, StatusCode::CREATED, "{body}");
    (body[id].as_str().unwrap().to_string(), replayed)
}

/// A blob's file in a data directory.
fn blob_file(app: &TestApp, sha: &str) -> std::path::PathBuf {
    app.data_dir.join("blobs/sha256").join(&sha[..2]).join(sha)
}

#[tokio::test]
async fn keys_of_a_deleted_capture_or_dismissed_job_no_longer_replay() {
    // No worker: jobs stay queued until dismissed.
    let app = spawn_app(&["--workers", "0"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let parts = || f.parts(json!({"calibration_id": cal}));
    let (capture, _) = created(app.upload(parts(), Some("up-1")).await, "id").await;

    let (job, replayed) = created(execute_with_key(&app, &capture, "ex-1").await, "jobID").await;
    assert!(!replayed);
    let (same, replayed) = created(execute_with_key(&app, &capture, "ex-1").await, "jobID").await;
    assert_eq!((same.as_str(), replayed), (job.as_str(), true));
    assert_eq!(
        app.delete(&format!("/jobs/{job}")).await.status(),
        StatusCode::OK
    );
    let (again, replayed) = created(execute_with_key(&app, &capture, "ex-1").await, "jobID").await;
    assert!(!replayed && again != job, "the dismissed job was replayed");
    assert_eq!(
        app.get_json(&format!("/jobs/{again}")).await["status"],
        "accepted"
    );
    assert_eq!(
        app.delete(&format!("/jobs/{again}")).await.status(),
        StatusCode::OK
    );

    assert_eq!(
        app.delete(&format!("/captures/{capture}")).await.status(),
        StatusCode::NO_CONTENT
    );
    let (stored, replayed) = created(app.upload(parts(), Some("up-1")).await, "id").await;
    assert!(
        !replayed && stored != capture,
        "the deleted capture was replayed"
    );
    app.get_json(&format!("/captures/{stored}")).await;
}

#[tokio::test]
async fn keys_expire() {
    let app = spawn_app(&["--idempotency-seconds", "1"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let parts = || f.parts(json!({"calibration_id": cal}));
    let (first, _) = created(app.upload(parts(), Some("up-1")).await, "id").await;
    let (replay, replayed) = created(app.upload(parts(), Some("up-1")).await, "id").await;
    assert_eq!((replay.as_str(), replayed), (first.as_str(), true));
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let (later, replayed) = created(app.upload(parts(), Some("up-1")).await, "id").await;
    assert!(!replayed && later != first, "an expired key replayed");
}

#[tokio::test]
async fn keys_go_with_jobs_retention_purges() {
    // Keys live a day: only the purge can make the second execution new.
    let app = spawn_app(&["--retention-seconds", "1"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let (job, _) = created(execute_with_key(&app, &capture, "ex-1").await, "jobID").await;
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
    let start = std::time::Instant::now();
    while app.get(&format!("/jobs/{job}")).await.status() != StatusCode::NOT_FOUND {
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "job never purged"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (next, replayed) = created(execute_with_key(&app, &capture, "ex-1").await, "jobID").await;
    assert!(!replayed && next != job, "a purged job was replayed");
}

#[tokio::test]
async fn finished_jobs_outlive_their_deleted_capture() {
    let app = spawn_app(&[]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
    let image = app.get_json(&format!("/captures/{capture}")).await["image"]["sha256"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        app.delete(&format!("/captures/{capture}")).await.status(),
        StatusCode::NO_CONTENT
    );
    assert!(
        !blob_file(&app, &image).exists(),
        "the capture's image stayed"
    );
    assert_eq!(
        app.get_json(&format!("/jobs/{job}")).await["status"],
        "successful"
    );
    let results = app.get_json(&format!("/jobs/{job}/results")).await;
    let npy = results["psf_grid.npy"]["sha256"].as_str().unwrap();
    assert!(blob_file(&app, npy).exists(), "a kept result lost its file");
    let provenance = app.get_json(&format!("/jobs/{job}/provenance")).await;
    assert_eq!(provenance["inputs"]["capture"], capture.as_str());
    let r = app.get(&format!("/jobs/{job}/results/psf_grid.npy")).await;
    assert_eq!(r.status(), StatusCode::OK);
}

/// Sets a file's modification time `age` in the past.
fn age_file(path: &std::path::Path, age: Duration) {
    let file = std::fs::File::options().write(true).open(path).unwrap();
    file.set_modified(SystemTime::now() - age).unwrap();
}

#[tokio::test]
async fn blob_files_no_row_knows_are_swept_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let mut app = spawn_app_in(dir.path(), &[]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let info = app.get_json(&format!("/captures/{capture}")).await;
    assert!(app.terminate());

    // What a crash between an output's commit and its record leaves: files with no row.
    let plant = |content: &str| {
        let sha = hex::encode(<sha2::Sha256 as sha2::Digest>::digest(content));
        let path = blob_file(&app, &sha);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, content).unwrap();
        path
    };
    let (old, fresh) = (plant("old orphan"), plant("fresh orphan"));
    let two_hours = Duration::from_secs(7200);
    age_file(&old, two_hours);
    let kept: Vec<_> = ["image", "psd"]
        .map(|part| blob_file(&app, info[part]["sha256"].as_str().unwrap()))
        .into();
    for k in &kept {
        age_file(k, two_hours);
    }

    let app = spawn_app_in(dir.path(), &[]);
    assert!(!old.exists(), "an old orphan file stayed");
    assert!(
        fresh.exists(),
        "a fresh file (a write in flight) was deleted"
    );
    assert!(
        kept.iter().all(|k| k.exists()),
        "a referenced blob was deleted"
    );
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
}
