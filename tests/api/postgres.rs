//! The service on PostgreSQL (`--database postgres://...`), each test on a new database of the
//! test process's throwaway server (`svdeblur::service::local_postgres`): a station's whole
//! round trip with its token stored and revoked by `svdeblur token` on the same database, and
//! several nodes on one database, where a job queued through one API node is run by a worker
//! node and followed (polls, events, results) through another.

use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use crate::support::{assert_problem, binary, small, spawn_app, spawn_app_in, TestApp};
use reqwest::StatusCode;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

const WAIT: Duration = Duration::from_secs(60);
const TOKEN: &str = "fedcba9876543210fedcba9876543210fedcba9876543210";

/// A new database on the test server.
fn database() -> String {
    svdeblur::service::local_postgres::test_database().unwrap_or_else(|e| panic!("{e}"))
}

fn token(args: &[&str], database: &str) -> Output {
    Command::new(binary())
        .arg("token")
        .args(args)
        .args(["--database", database])
        .output()
        .expect("token command runs")
}

/// Every result of `job` downloads, with the size and hash its results document gives.
async fn results_download(app: &TestApp, job: &str) -> Value {
    let results = app.get_json(&format!("/jobs/{job}/results")).await;
    for name in ["psf_grid.npy", "psf_grid.json", "psf_overlay.png"] {
        let link = &results[name];
        let file = app.get(link["href"].as_str().unwrap()).await;
        assert_eq!(file.status(), StatusCode::OK, "{name}");
        let bytes = file.bytes().await.unwrap();
        assert_eq!(
            hex::encode(Sha256::digest(&bytes)),
            link["sha256"].as_str().unwrap(),
            "{name}"
        );
    }
    results
}

/// A token added with `--database` authenticates on a server of that database (which writes
/// no SQLite file); a capture goes through a job to its results; a revoked token is refused
/// at the next request; SIGTERM stops the server (its database listener and pool closed).
#[tokio::test]
async fn a_job_round_trip_on_postgres_with_its_token_added_and_revoked() {
    let url = database();
    let added = token(&["add", "--station", "kiruna", "--token", TOKEN], &url);
    assert!(
        added.status.success(),
        "{}",
        String::from_utf8_lossy(&added.stderr)
    );
    let app = spawn_app(&["--database", &url]);
    assert_eq!(app.get("/jobs").await.status(), StatusCode::UNAUTHORIZED);
    let app = app.with_token(TOKEN);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 5}))
        .await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    results_download(&app, &job).await;
    let listed = app.get_json("/jobs?status=successful").await;
    assert_eq!(listed["jobs"][0]["jobID"], job.as_str());
    assert_eq!(app.get("/readyz").await.status(), StatusCode::OK);
    assert!(
        !app.data_dir.join("svdeblur.sqlite").exists(),
        "a SQLite file was written beside the PostgreSQL database"
    );

    let revoked = token(&["revoke", "--station", "kiruna"], &url);
    assert!(
        revoked.status.success(),
        "{}",
        String::from_utf8_lossy(&revoked.stderr)
    );
    assert_problem(app.get("/jobs").await, StatusCode::UNAUTHORIZED).await;
    let mut app = app;
    assert!(
        app.terminate(),
        "SIGTERM stops the server cleanly: {}",
        app.log()
    );
}

/// The `status` events of a stream, in order.
fn statuses(events: &str) -> Vec<String> {
    events
        .lines()
        .filter_map(|l| l.strip_prefix("data:"))
        .map(|d| serde_json::from_str::<Value>(d.trim()).expect("statusInfo JSON"))
        .map(|v| v["status"].as_str().unwrap().to_string())
        .collect()
}

fn start_node(dir: &Path, url: &str, role: &str) -> TestApp {
    spawn_app_in(dir, &["--database", url, "--role", role, "--workers", "1"])
}

/// Two API nodes (`--role api`: no workers, whatever `--workers` says) and one worker node on
/// one database (and one blob folder, a shared mount): a job queued through node A is followed
/// through node B's event stream from `accepted` (no worker exists yet) to `successful` (run by
/// the worker node started after), polled and its results downloaded through B. The worker
/// node answers health and metrics only.
#[tokio::test]
async fn a_job_queued_on_one_node_is_run_by_another_and_followed_on_a_third() {
    let url = database();
    let dir = tempfile::tempdir().unwrap();
    let a = start_node(dir.path(), &url, "api");
    let b = start_node(dir.path(), &url, "api");
    let f = small();
    let cal = a.calibration_id(&f.calibration).await;
    let capture = a.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = a
        .job_id("psf", json!({"capture": capture, "grid": 5}))
        .await;
    assert_eq!(
        b.get_json(&format!("/captures/{capture}")).await["id"],
        capture.as_str()
    );
    let events = b.get(&format!("/jobs/{job}/events")).await;
    assert_eq!(events.status(), StatusCode::OK);
    assert_eq!(events.headers()["content-type"], "text/event-stream");

    let worker = start_node(dir.path(), &url, "worker");
    let text = tokio::time::timeout(WAIT, events.text())
        .await
        .expect("the event stream ends when the job is final")
        .unwrap();
    let seen = statuses(&text);
    assert_eq!(seen.first().map(String::as_str), Some("accepted"), "{text}");
    assert_eq!(
        seen.last().map(String::as_str),
        Some("successful"),
        "{text}"
    );

    let polled = b.wait_final(&job, WAIT).await;
    assert_eq!(polled["status"], "successful", "{polled}");
    let on_b = results_download(&b, &job).await;
    let on_a = a.get_json(&format!("/jobs/{job}/results")).await;
    // The same document, each node's hrefs on its own address.
    let relative = |doc: &serde_json::Value, node: &str| doc.to_string().replace(node, "");
    assert_eq!(
        relative(&on_a, &a.address),
        relative(&on_b, &b.address),
        "both API nodes give the same results document"
    );
    assert!(on_b.to_string().contains(&b.address), "{on_b}");
    let metrics = b.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains("svdeblur_jobs{status=\"successful\"} 1"),
        "{metrics}"
    );
    assert_eq!(worker.get("/healthz").await.status(), StatusCode::OK);
    assert_eq!(worker.get("/readyz").await.status(), StatusCode::OK);
    let worked = worker.get("/metrics").await.text().await.unwrap();
    assert!(
        worked.contains("svdeblur_jobs_finished_total{process=\"psf\",outcome=\"successful\"} 1"),
        "{worked}"
    );
    for path in [
        format!("/jobs/{job}"),
        "/".to_string(),
        "/processes".to_string(),
    ] {
        assert_problem(worker.get(&path).await, StatusCode::NOT_FOUND).await;
    }
}
