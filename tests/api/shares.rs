//! Fair shares between stations: each station's limit of unfinished jobs (429 with
//! `Retry-After`, nothing stored) and jobs served in turns between stations, `priority` ordering
//! only a station's own jobs, on the embedded SQLite store. (The store contract checks the same
//! on PostgreSQL; `multinode.rs` checks fairness across nodes.)

use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{json, Value};
use svdeblur::service::datetime;

use crate::support::{assert_problem, create_token, small, spawn_app_in, TestApp};

/// Queues a `psf` job of `app`'s station on `capture` with `priority`; returns the answer.
async fn queue(
    app: &TestApp,
    capture: &str,
    priority: i64,
    key: Option<&str>,
) -> reqwest::Response {
    let mut request = app
        .client
        .post(app.url("/processes/psf/execution"))
        .bearer_auth(app.token.as_deref().expect("a station token"))
        .json(&json!({"inputs": {"capture": capture, "grid": 3}, "priority": priority}));
    if let Some(key) = key {
        request = request.header("Idempotency-Key", key);
    }
    request.send().await.unwrap()
}

async fn job_id(r: reqwest::Response) -> String {
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, StatusCode::CREATED, "{body}");
    body["jobID"].as_str().unwrap().to_string()
}

/// A capture of `app`'s station.
async fn capture(app: &TestApp) -> String {
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    app.capture_id(&f, json!({"calibration_id": cal})).await
}

async fn job_count(app: &TestApp) -> usize {
    app.get_json("/jobs?limit=100").await["jobs"]
        .as_array()
        .unwrap()
        .len()
}

#[tokio::test]
async fn a_station_at_its_job_limit_is_told_when_to_retry() {
    let dir = tempfile::tempdir().unwrap();
    let kiruna = create_token(dir.path(), "kiruna");
    let svalbard = create_token(dir.path(), "svalbard");
    let mut a = spawn_app_in(dir.path(), &["--workers", "0", "--station-max-jobs", "2"])
        .with_token(&kiruna);
    let cap = capture(&a).await;
    let first = job_id(queue(&a, &cap, 0, Some("first")).await).await;
    job_id(queue(&a, &cap, 0, None).await).await;

    let r = queue(&a, &cap, 0, None).await;
    assert_eq!(
        r.headers()["retry-after"],
        "10",
        "no job of the station has finished: the default wait"
    );
    let b = assert_problem(r, StatusCode::TOO_MANY_REQUESTS).await;
    assert_eq!(b["type"], "urn:svdeblur:problem:too-many-jobs", "{b}");
    assert!(
        b["detail"].as_str().unwrap().contains("2 unfinished"),
        "{b}"
    );
    assert_eq!(job_count(&a).await, 2, "the refused job was stored");

    // A retry of an accepted request is still its replay, at the limit.
    assert_eq!(job_id(queue(&a, &cap, 0, Some("first")).await).await, first);
    // Another station is not held back by this one.
    a.token = Some(svalbard);
    let theirs = capture(&a).await;
    job_id(queue(&a, &theirs, 0, None).await).await;
    // A dismissed job makes room.
    a.token = Some(kiruna);
    assert_eq!(
        a.delete(&format!("/jobs/{first}")).await.status(),
        StatusCode::OK
    );
    job_id(queue(&a, &cap, 0, None).await).await;
    assert_eq!(
        queue(&a, &cap, 0, None).await.status(),
        StatusCode::TOO_MANY_REQUESTS
    );
}

/// The names of `jobs` (name, id, its station's token) in the order the jobs started; each
/// must succeed.
async fn start_order(app: &mut TestApp, jobs: &[(&str, String, String)]) -> Vec<String> {
    let mut started = Vec::new();
    for (name, id, token) in jobs {
        app.token = Some(token.clone());
        let job = app.wait_final(id, Duration::from_secs(120)).await;
        assert_eq!(job["status"], "successful", "{job}");
        let at = datetime::parse(job["started"].as_str().unwrap())
            .unwrap()
            .ms;
        started.push((at, job["jobID"].as_str().unwrap().to_string(), *name));
    }
    started.sort();
    started.into_iter().map(|(_, _, n)| n.to_string()).collect()
}

#[tokio::test]
async fn stations_are_served_in_turns_and_priority_orders_only_their_own_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let kiruna = create_token(dir.path(), "kiruna");
    let svalbard = create_token(dir.path(), "svalbard");
    // Everything is queued before a worker runs: kiruna's three jobs first, then svalbard's,
    // whose last has the highest priority of all.
    let mut idle = spawn_app_in(dir.path(), &["--workers", "0"]).with_token(&kiruna);
    let cap_a = capture(&idle).await;
    let mut jobs = Vec::new();
    for name in ["a1", "a2", "a3"] {
        let id = job_id(queue(&idle, &cap_a, 0, None).await).await;
        jobs.push((name, id, kiruna.clone()));
    }
    idle.token = Some(svalbard.clone());
    let cap_b = capture(&idle).await;
    for (name, priority) in [("b1", 0), ("b2", 0), ("b3", 50)] {
        let id = job_id(queue(&idle, &cap_b, priority, None).await).await;
        jobs.push((name, id, svalbard.clone()));
    }
    assert!(idle.terminate());

    let mut app = spawn_app_in(dir.path(), &["--workers", "1"]);
    let order = start_order(&mut app, &jobs[3..]).await;
    assert_eq!(
        order,
        ["b3", "b1", "b2"],
        "priority orders svalbard's own jobs"
    );
    let order = start_order(&mut app, &jobs).await;
    assert_eq!(order, ["a1", "b3", "a2", "b1", "a3", "b2"]);
}

#[tokio::test]
async fn the_wait_at_the_limit_is_the_median_run_time_of_the_stations_last_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let kiruna = create_token(dir.path(), "kiruna");
    let mut app = spawn_app_in(dir.path(), &["--workers", "1"]).with_token(&kiruna);
    let cap = capture(&app).await;
    let mut seconds = Vec::new();
    for _ in 0..3 {
        let id = job_id(queue(&app, &cap, 0, None).await).await;
        let job = app.wait_final(&id, Duration::from_secs(120)).await;
        let at = |field: &str| datetime::parse(job[field].as_str().unwrap()).unwrap().ms;
        seconds.push((at("finished") - at("started")) as f64 / 1000.0);
    }
    seconds.sort_by(f64::total_cmp);
    let expected = (seconds[1].ceil() as u64).clamp(1, 3600);
    assert!(app.terminate());

    let app = spawn_app_in(dir.path(), &["--workers", "0", "--station-max-jobs", "1"])
        .with_token(&kiruna);
    job_id(queue(&app, &cap, 0, None).await).await;
    let r = queue(&app, &cap, 0, None).await;
    assert_eq!(r.status(), StatusCode::TOO_MANY_REQUESTS);
    assert_eq!(r.headers()["retry-after"], expected.to_string().as_str());
}
