//! Durability over real process restarts: kill -9 while a job runs, restart on the same data
//! directory, and the job completes with the same result as an uninterrupted run; SIGTERM
//! re-queues a job that cannot finish within the grace period; accepted uploads survive.

use std::time::Duration;

use crate::support::{fixture, spawn_app_in};
use serde_json::{json, Value};

const WAIT: Duration = Duration::from_secs(120);

/// Output name -> sha256 of a successful job.
async fn result_hashes(app: &crate::support::TestApp, job: &str) -> Vec<(String, String)> {
    let results = app.get_json(&format!("/jobs/{job}/results")).await;
    let mut out: Vec<(String, String)> = results
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| *k != "provenance")
        .map(|(k, v)| (k.clone(), v["sha256"].as_str().unwrap().to_string()))
        .collect();
    out.sort();
    out
}

#[tokio::test]
async fn a_job_interrupted_by_kill_9_completes_after_restart_with_the_same_result() {
    let dir = tempfile::tempdir().unwrap();
    let f = fixture(1024, 768, 4000, 40.0);
    let mut app = spawn_app_in(dir.path(), &[]);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let inputs = json!({"capture": capture, "grid": 64});
    let job = app.job_id("psf", inputs.clone()).await;
    app.wait_status(&job, "running", WAIT).await;
    app.kill9();

    let app = spawn_app_in(dir.path(), &[]);
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_eq!(done["attempts"], 2, "{done}");
    assert!(
        app.log().contains("re-queued jobs interrupted"),
        "{}",
        app.log()
    );
    let rerun = result_hashes(&app, &job).await;

    // The same inputs run without interruption give the same files.
    let reference = app.job_id("psf", inputs).await;
    assert_eq!(
        app.wait_final(&reference, WAIT).await["status"],
        "successful"
    );
    assert_eq!(result_hashes(&app, &reference).await, rerun);
    assert_eq!(rerun.len(), 3);
    // The capture accepted before the kill is intact.
    let c: Value = app.get_json(&format!("/captures/{capture}")).await;
    assert_eq!(c["psd"]["samples"], 4000);
}

#[tokio::test]
async fn sigterm_requeues_a_job_that_outlives_the_grace_period() {
    let dir = tempfile::tempdir().unwrap();
    let f = fixture(1024, 768, 4000, 40.0);
    let mut app = spawn_app_in(dir.path(), &["--shutdown-grace-seconds", "0"]);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    // A restoration of many steps, so the job is still running when the signal lands (a PSF
    // job on this frame can finish in the moment between the poll and the signal).
    let job = app
        .job_id(
            "restore-tv",
            json!({"capture": capture, "grid": 64, "options": {"iterations": 30}}),
        )
        .await;
    app.wait_status(&job, "running", WAIT).await;
    assert!(app.terminate(), "graceful exit: {}", app.log());
    assert!(
        app.log().contains("re-queueing the running jobs"),
        "{}",
        app.log()
    );

    // Restarted with no worker, the job waits in the queue (it was not lost, nor failed).
    let app = spawn_app_in(dir.path(), &["--workers", "0"]);
    let queued = app.get_json(&format!("/jobs/{job}")).await;
    assert_eq!(queued["status"], "accepted", "{queued}");
    assert_eq!(queued["stage"], "requeued", "{queued}");
}

#[tokio::test]
async fn sigterm_lets_a_running_job_finish_within_the_grace_period() {
    let dir = tempfile::tempdir().unwrap();
    let f = fixture(1024, 768, 4000, 40.0);
    let mut app = spawn_app_in(dir.path(), &["--shutdown-grace-seconds", "60"]);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    // A restoration of many steps, so the job is still running when the signal lands (a PSF
    // job on this frame can finish in the moment between the poll and the signal).
    let job = app
        .job_id(
            "restore-tv",
            json!({"capture": capture, "grid": 64, "options": {"iterations": 30}}),
        )
        .await;
    app.wait_status(&job, "running", WAIT).await;
    assert!(app.terminate(), "graceful exit: {}", app.log());

    let app = spawn_app_in(dir.path(), &["--workers", "0"]);
    let done = app.get_json(&format!("/jobs/{job}")).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_eq!(done["attempts"], 1, "{done}");
}
