//! OGC callbacks (`subscriber`) over real HTTP: a receiver on a loopback port of this test gets
//! the statusInfo when a job starts, the results document when it succeeds (after one refused
//! attempt: delivery retries) and the statusInfo when another fails; a job queued before a
//! restart still notifies; bad URIs are refused naming the field.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::support::{assert_problem, small, spawn_app, spawn_app_in, TestApp};
use axum::extract::{Path, State};
use axum::http::StatusCode as AxumStatus;
use axum::routing::post;
use reqwest::StatusCode;
use serde_json::{json, Value};

/// What the receiver got: (path, body), in order of arrival.
type Received = Arc<Mutex<Vec<(String, Value)>>>;

/// Longest a job of these small captures may take.
const WAIT: Duration = Duration::from_secs(60);

/// A callback receiver on 127.0.0.1; its first POST to `/success` is answered 503.
struct Receiver {
    base: String,
    got: Received,
}

impl Receiver {
    async fn start() -> Self {
        async fn take(
            State((got, refused)): State<(Received, Arc<Mutex<bool>>)>,
            Path(kind): Path<String>,
            axum::Json(body): axum::Json<Value>,
        ) -> AxumStatus {
            let mut refused = refused.lock().unwrap();
            if kind == "success" && !*refused {
                *refused = true;
                return AxumStatus::SERVICE_UNAVAILABLE;
            }
            got.lock().unwrap().push((kind, body));
            AxumStatus::NO_CONTENT
        }
        let got = Received::default();
        let app = axum::Router::new()
            .route("/{kind}", post(take))
            .with_state((got.clone(), Arc::new(Mutex::new(false))));
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
        Receiver { base, got }
    }

    fn subscriber(&self) -> Value {
        json!({
            "successUri": format!("{}/success", self.base),
            "inProgressUri": format!("{}/progress", self.base),
            "failedUri": format!("{}/failed", self.base),
        })
    }

    /// Waits for the callback to `kind` about `job`.
    async fn wait_for(&self, kind: &str, job: &str) -> Value {
        let start = Instant::now();
        loop {
            let found = self
                .got
                .lock()
                .unwrap()
                .iter()
                .find(|(k, body)| k == kind && about(body) == Some(job))
                .map(|(_, body)| body.clone());
            if let Some(body) = found {
                return body;
            }
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "no {kind} callback for {job}: {:?}",
                self.got.lock().unwrap()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    fn kinds_about(&self, job: &str) -> Vec<String> {
        let got = self.got.lock().unwrap();
        got.iter()
            .filter(|(_, body)| about(body) == Some(job))
            .map(|(k, _)| k.clone())
            .collect()
    }
}

/// The job a callback body is about: a statusInfo's `jobID`, or a results document's
/// provenance.
fn about(body: &Value) -> Option<&str> {
    body["jobID"]
        .as_str()
        .or_else(|| body["provenance"]["value"]["job"].as_str())
}

async fn execute_with(app: &TestApp, capture: &str, subscriber: Value) -> reqwest::Response {
    app.execute(
        "psf",
        json!({"inputs": {"capture": capture, "grid": 3}, "subscriber": subscriber}),
    )
    .await
}

async fn job_with(app: &TestApp, capture: &str, subscriber: Value) -> String {
    let r = execute_with(app, capture, subscriber).await;
    assert_eq!(r.status(), StatusCode::CREATED);
    r.json::<Value>().await.unwrap()["jobID"]
        .as_str()
        .unwrap()
        .to_string()
}

#[tokio::test]
async fn callbacks_announce_the_start_the_results_and_a_failure() {
    let receiver = Receiver::start().await;
    let app = spawn_app(&[]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = job_with(&app, &capture, receiver.subscriber()).await;
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");

    let started = receiver.wait_for("progress", &job).await;
    assert_eq!(
        (started["status"].as_str(), started["processID"].as_str()),
        (Some("running"), Some("psf")),
        "{started}"
    );
    let results = receiver.wait_for("success", &job).await;
    assert_eq!(results, app.get_json(&format!("/jobs/{job}/results")).await);
    assert_eq!(
        results["psf_grid.npy"]["href"],
        app.url(&format!("/jobs/{job}/results/psf_grid.npy"))
    );
    assert!(
        app.log().contains("callback attempt failed"),
        "the refused first attempt is logged and retried"
    );

    let dark = small().with_dark_psd();
    let dark_capture = app.capture_id(&dark, json!({"calibration_id": cal})).await;
    let failing = job_with(&app, &dark_capture, receiver.subscriber()).await;
    assert_eq!(app.wait_final(&failing, WAIT).await["status"], "failed");
    let failed = receiver.wait_for("failed", &failing).await;
    assert_eq!(failed["status"], "failed", "{failed}");
    assert!(
        failed["message"].as_str().unwrap().starts_with("motion:"),
        "{failed}"
    );
    assert_eq!(receiver.kinds_about(&job), ["progress", "success"]);
    assert_eq!(receiver.kinds_about(&failing), ["progress", "failed"]);
}

#[tokio::test]
async fn a_job_queued_before_a_restart_still_notifies() {
    let receiver = Receiver::start().await;
    let dir = tempfile::tempdir().unwrap();
    let mut idle = spawn_app_in(dir.path(), &["--workers", "0"]);
    let f = small();
    let cal = idle.calibration_id(&f.calibration).await;
    let capture = idle.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = job_with(&idle, &capture, receiver.subscriber()).await;
    assert!(idle.terminate());
    let app = spawn_app_in(dir.path(), &[]);
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
    receiver.wait_for("progress", &job).await;
    receiver.wait_for("success", &job).await;
}

#[tokio::test]
async fn bad_subscribers_are_refused_naming_the_field() {
    let app = spawn_app(&["--workers", "0"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    for (subscriber, location) in [
        (
            json!({"successUri": "ftp://127.0.0.1/x"}),
            "subscriber.successUri",
        ),
        (
            json!({"inProgressUri": "http://127.0.0.1/p"}),
            "subscriber.successUri",
        ),
        (json!({"successUri": "not a uri"}), "subscriber.successUri"),
        (
            json!({"successUri": "http://127.0.0.1/s", "failedUri": "javascript:alert(1)"}),
            "subscriber.failedUri",
        ),
        (json!(["http://127.0.0.1/s"]), "subscriber"),
    ] {
        let b = assert_problem(
            execute_with(&app, &capture, subscriber.clone()).await,
            StatusCode::BAD_REQUEST,
        )
        .await;
        assert_eq!(b["location"], location, "{subscriber}: {b}");
    }
    assert_eq!(app.get_json("/jobs").await["jobs"], json!([]));
    assert_eq!(app.get("/healthz").await.status(), StatusCode::OK);
}
