//! An execute request that gives the capture itself — the image and the PSD stream by
//! reference (`{"href": ...}`), the calibration and the metadata inline — as a generic OGC
//! client sends it. The references are served by a real HTTP server on a loopback port (a small
//! axum server in its own thread, serving files this test writes), and fetched by the service
//! under its rules: a whole restoration from one request equals the one made from the same files
//! uploaded, and a reference refused (address, redirect, scheme), unavailable (404, stalled),
//! too large or invalid is a 400 naming the input and its pointer.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode as AxumStatus};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::support::{assert_problem, small, spawn_app, Fixture, TestApp};

/// A file server on 127.0.0.1: `/files/NAME` (with Content-Length), `/chunked/NAME` (the
/// same bytes in chunks, no length), `/stall` (answers after a minute), `/redirect?to=URL`.
struct FileServer {
    base: String,
    port: u16,
    dir: tempfile::TempDir,
    requests: Arc<AtomicUsize>,
}

#[derive(Clone)]
struct Served {
    dir: PathBuf,
    requests: Arc<AtomicUsize>,
}

async fn file(State(s): State<Served>, Path(name): Path<String>) -> Response {
    s.requests.fetch_add(1, Ordering::SeqCst);
    match tokio::fs::read(s.dir.join(name)).await {
        Ok(bytes) => bytes.into_response(),
        Err(_) => AxumStatus::NOT_FOUND.into_response(),
    }
}

async fn chunked(State(s): State<Served>, Path(name): Path<String>) -> Response {
    s.requests.fetch_add(1, Ordering::SeqCst);
    let bytes = tokio::fs::read(s.dir.join(name)).await.unwrap();
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        bytes.chunks(256).map(|c| Ok(c.to_vec())).collect();
    Body::from_stream(futures_util::stream::iter(chunks)).into_response()
}

async fn stall(State(s): State<Served>) -> &'static str {
    s.requests.fetch_add(1, Ordering::SeqCst);
    tokio::time::sleep(Duration::from_secs(60)).await;
    "late"
}

#[derive(serde::Deserialize)]
struct To {
    to: String,
}

async fn redirect(State(s): State<Served>, Query(q): Query<To>) -> Response {
    s.requests.fetch_add(1, Ordering::SeqCst);
    (AxumStatus::FOUND, [(header::LOCATION, q.to)]).into_response()
}

impl FileServer {
    fn start() -> FileServer {
        let dir = tempfile::tempdir().unwrap();
        let requests = Arc::new(AtomicUsize::new(0));
        let served = Served {
            dir: dir.path().to_path_buf(),
            requests: requests.clone(),
        };
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let port = listener.local_addr().unwrap().port();
        // Its own thread and runtime: it serves whatever the test's runtime is doing.
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let app = Router::new()
                    .route("/files/{name}", get(file))
                    .route("/chunked/{name}", get(chunked))
                    .route("/stall", get(stall))
                    .route("/redirect", get(redirect))
                    .with_state(served);
                let listener = tokio::net::TcpListener::from_std(listener).unwrap();
                axum::serve(listener, app).await.unwrap();
            });
        });
        FileServer {
            base: format!("http://127.0.0.1:{port}"),
            port,
            dir,
            requests,
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Writes the fixture's image and PSD stream (`blurred.png`, `stream.csv`).
    fn serve_fixture(&self, f: &Fixture) {
        std::fs::write(self.dir.path().join("blurred.png"), &f.image_png).unwrap();
        std::fs::write(self.dir.path().join("stream.csv"), &f.psd_csv).unwrap();
    }

    fn requests(&self) -> usize {
        self.requests.load(Ordering::SeqCst)
    }
}

fn window() -> Value {
    json!({"exposure_start_s": 0.01, "exposure_end_s": 0.19})
}

/// The inputs of a capture given in the request: image and PSD stream at these hrefs, the
/// fixture's calibration and the window inline.
fn given(f: &Fixture, image: &str, psd: &str) -> Value {
    let calibration: Value = serde_json::from_str(&f.calibration).unwrap();
    json!({
        "image": {"href": image, "type": "image/png"},
        "psd": {"href": psd},
        "calibration": {"value": calibration, "mediaType": "application/json"},
        "meta": {"value": window(), "mediaType": "application/json"},
        "grid": 3,
        "iterations": 2,
    })
}

/// The finished job's files by name, and its report.json without its timings.
async fn outputs(app: &TestApp, job: &str) -> (Vec<(String, Vec<u8>)>, Value) {
    let done = app.wait_final(job, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let results = app.get_json(&format!("/jobs/{job}/results")).await;
    let mut files = Vec::new();
    let mut report = Value::Null;
    for (name, link) in results.as_object().unwrap() {
        if name == "provenance" {
            continue;
        }
        let bytes = app
            .get(link["href"].as_str().unwrap())
            .await
            .bytes()
            .await
            .unwrap()
            .to_vec();
        if name == "report.json" {
            report = serde_json::from_slice(&bytes).unwrap();
            report.as_object_mut().unwrap().remove("timings");
        } else {
            files.push((name.clone(), bytes));
        }
    }
    files.sort();
    (files, report)
}

/// Executes `restore-lr` with `inputs` and returns the 422 problem: the request is well
/// formed, what it points to (or carries inline) cannot be used.
async fn refused(app: &TestApp, inputs: Value) -> Value {
    let r = app.execute("restore-lr", json!({ "inputs": inputs })).await;
    assert_problem(r, StatusCode::UNPROCESSABLE_ENTITY).await
}

/// Executes `restore-lr` with `inputs` and returns the 400 problem: the inputs themselves are
/// wrong (a form given twice or by half, a frame over the memory limit).
async fn bad_request(app: &TestApp, inputs: Value) -> Value {
    let r = app.execute("restore-lr", json!({ "inputs": inputs })).await;
    assert_problem(r, StatusCode::BAD_REQUEST).await
}

fn detail(p: &Value) -> &str {
    p["detail"].as_str().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_execute_request_by_reference_restores_as_the_upload_does() {
    let files = FileServer::start();
    let f = small();
    files.serve_fixture(&f);
    let app = spawn_app(&["--fetch-allow", "127.0.0.0/8"]);

    // The ground station's way: calibration, multipart capture, execute on its id.
    let cal = app.calibration_id(&f.calibration).await;
    let mut meta = window();
    meta["calibration_id"] = cal.into();
    let capture = app.capture_id(&f, meta).await;
    let uploaded = app
        .job_id(
            "restore-lr",
            json!({"capture": capture, "grid": 3, "iterations": 2}),
        )
        .await;

    // A generic client's way: one request; the PSD stream behind a redirect.
    let image_href = files.url("/files/blurred.png");
    let psd_href = files.url(&format!(
        "/redirect?to={}",
        files.url("/chunked/stream.csv")
    ));
    let inputs = given(&f, &image_href, &psd_href);
    let body = json!({ "inputs": inputs });
    let send = |body: Value| {
        app.client
            .post(app.url("/processes/restore-lr/execution"))
            .header("Idempotency-Key", "one-request")
            .json(&body)
            .send()
    };
    let r = send(body.clone()).await.unwrap();
    let status = r.status();
    let first: Value = r.json().await.unwrap();
    assert_eq!(status, StatusCode::CREATED, "{first}");
    let fetched = first["jobID"].as_str().unwrap().to_string();

    // The files byte for byte; the report field by field, its numbers to 1e-9 relative (a
    // solver diagnostic summed by a parallel reduction may differ in its last bits, as in
    // `same_outputs`).
    let (by_upload_files, by_upload_report) = outputs(&app, &uploaded).await;
    let (fetched_files, fetched_report) = outputs(&app, &fetched).await;
    let names = |files: &[(String, Vec<u8>)]| files.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&by_upload_files), names(&fetched_files));
    assert!(names(&fetched_files).contains(&"restored.tiff".to_string()));
    for ((name, a), (_, b)) in by_upload_files.iter().zip(&fetched_files) {
        assert!(a == b, "{name}: the job on the fetched files wrote another file than the one on the uploaded files");
    }
    crate::same_outputs::assert_same(&by_upload_report, &fetched_report, "report.json");

    // Where each input came from, and the same stored files as the upload's.
    let by_upload = app.get_json(&format!("/jobs/{uploaded}/provenance")).await;
    let by_reference = app.get_json(&format!("/jobs/{fetched}/provenance")).await;
    let origins = &by_reference["inputs"]["origins"];
    assert_eq!(origins["image"], image_href, "{by_reference}");
    assert_eq!(origins["psd"], files.url("/chunked/stream.csv"));
    assert_eq!(origins["calibration"], "inline");
    assert_eq!(origins["meta"], "inline");
    assert!(by_upload["inputs"].get("origins").is_none(), "{by_upload}");
    for part in ["image", "psd"] {
        assert_eq!(
            by_reference["inputs"][part]["sha256"], by_upload["inputs"][part]["sha256"],
            "{part}"
        );
    }
    assert_eq!(by_reference["inputs"]["exposure"], window());
    // The capture the request gave is the station's, like an uploaded one.
    let stored = by_reference["inputs"]["capture"].as_str().unwrap();
    let capture = app.get_json(&format!("/captures/{stored}")).await;
    assert_eq!(capture["image"]["width"], 96);

    // A retry with the same key gets the first answer, without fetching again; the same key
    // with another href is refused.
    let before = files.requests();
    let r = send(body.clone()).await.unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    assert_eq!(r.headers()["idempotent-replayed"], "true");
    let again: Value = r.json().await.unwrap();
    assert_eq!(again["jobID"], first["jobID"]);
    assert_eq!(
        files.requests(),
        before,
        "a replay fetched the inputs again"
    );
    let mut other = body.clone();
    other["inputs"]["image"]["href"] = files.url("/files/other.png").into();
    let r = send(other).await.unwrap();
    assert_problem(r, StatusCode::UNPROCESSABLE_ENTITY).await;

    // A stored calibration by id, the metadata by reference.
    std::fs::write(files.dir.path().join("meta.json"), window().to_string()).unwrap();
    let cal = capture["calibration_id"].as_str().unwrap();
    let mut inputs = given(&f, &image_href, &files.url("/files/stream.csv"));
    inputs["calibration"] = cal.into();
    inputs["meta"] = json!({"href": files.url("/files/meta.json")});
    let job = app.job_id("restore-lr", inputs).await;
    let done = app.wait_final(&job, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "successful", "{done}");
}

#[tokio::test]
async fn a_loopback_reference_is_refused_without_the_allow_list() {
    let files = FileServer::start();
    let f = small();
    files.serve_fixture(&f);
    let app = spawn_app(&["--workers", "0"]);
    let href = files.url("/files/blurred.png");
    let p = refused(&app, given(&f, &href, &files.url("/files/stream.csv"))).await;
    assert_eq!(p["type"], "urn:svdeblur:problem:reference-refused", "{p}");
    assert_eq!(
        (&p["source"], &p["location"]),
        (&json!("inputs"), &json!("image.href"))
    );
    assert!(
        detail(&p).contains("inputs.image.href") && detail(&p).contains("127.0.0.1"),
        "{p}"
    );
    assert!(detail(&p).contains("--fetch-allow"), "{p}");
    // By name too: `localhost` resolves to loopback.
    let by_name = format!("http://localhost:{}/files/blurred.png", files.port);
    let p = refused(&app, given(&f, &by_name, &files.url("/files/stream.csv"))).await;
    assert_eq!(p["location"], "image.href", "{p}");
    assert!(detail(&p).contains("localhost"), "{p}");
    assert_eq!(files.requests(), 0, "a refused address was connected to");
}

#[tokio::test]
async fn references_refused_or_unavailable_name_the_input_and_why() {
    let files = FileServer::start();
    let f = small();
    files.serve_fixture(&f);
    std::fs::write(files.dir.path().join("bad.json"), "{\"image\": ").unwrap();
    let app = spawn_app(&[
        "--workers",
        "0",
        "--fetch-allow",
        "127.0.0.1/32",
        "--fetch-timeout-seconds",
        "2",
        "--max-memory-bytes",
        "1000",
    ]);
    let image = files.url("/files/blurred.png");
    let psd = files.url("/files/stream.csv");

    // Schemes other than http and https.
    for href in ["file:///etc/passwd", "ftp://127.0.0.1/frame.png"] {
        let p = refused(&app, given(&f, href, &psd)).await;
        assert_eq!(p["type"], "urn:svdeblur:problem:invalid-reference", "{p}");
        assert_eq!(p["location"], "image.href");
        let scheme = href.split(':').next().unwrap();
        assert!(detail(&p).contains(&format!("'{scheme}'")), "{p}");
    }
    // The remote's status.
    let p = refused(&app, given(&f, &image, &files.url("/files/missing.csv"))).await;
    assert_eq!(p["location"], "psd.href", "{p}");
    assert!(detail(&p).contains("404"), "{p}");
    // A server that stalls: cut at --fetch-timeout-seconds.
    let started = Instant::now();
    let p = refused(&app, given(&f, &files.url("/stall"), &psd)).await;
    assert_eq!(p["type"], "urn:svdeblur:problem:reference-timeout", "{p}");
    assert!(detail(&p).contains("2 s"), "{p}");
    assert!(started.elapsed() < Duration::from_secs(20));
    // A redirect to an address outside the allow list: each hop is checked.
    let elsewhere = format!("http://127.0.0.2:{}/files/blurred.png", files.port);
    let hop = files.url(&format!("/redirect?to={elsewhere}"));
    let p = refused(&app, given(&f, &hop, &psd)).await;
    assert_eq!(p["type"], "urn:svdeblur:problem:reference-refused", "{p}");
    assert!(detail(&p).contains("127.0.0.2"), "{p}");
    // Content the shared readers refuse, with their message.
    let p = refused(&app, given(&f, &psd, &psd)).await;
    assert_eq!(p["type"], "urn:svdeblur:problem:invalid-image", "{p}");
    assert_eq!(p["location"], "image.href");
    assert!(detail(&p).contains("not a PNG or TIFF"), "{p}");
    let p = refused(&app, given(&f, &image, &image)).await;
    assert_eq!(p["location"], "psd.href", "{p}");
    let mut inputs = given(&f, &image, &psd);
    inputs["calibration"] = json!({"href": files.url("/files/bad.json")});
    let p = refused(&app, inputs).await;
    assert_eq!(p["location"], "calibration.href", "{p}");
    assert!(detail(&p).contains("not JSON"), "{p}");
    let mut inputs = given(&f, &image, &psd);
    inputs["calibration"] = json!({"value": {"image": {"width": 96}}});
    let p = refused(&app, inputs).await;
    assert_eq!(p["location"], "calibration.value", "{p}");
    let mut inputs = given(&f, &image, &psd);
    inputs["meta"] = json!({"value": {"calibration_id": "x"}});
    let p = refused(&app, inputs).await;
    assert_eq!(p["location"], "meta.value", "{p}");
    // Both forms, or half of one.
    let mut inputs = given(&f, &image, &psd);
    inputs["capture"] = "c".into();
    let p = bad_request(&app, inputs).await;
    assert!(detail(&p).contains("inputs.capture"), "{p}");
    let p = bad_request(&app, json!({"image": {"href": image}})).await;
    assert_eq!(p["location"], "psd", "{p}");
    // Valid files, but a job over the memory limit on their frame: named by the image.
    let p = bad_request(&app, given(&f, &image, &psd)).await;
    assert_eq!(p["location"], "image.href", "{p}");
    assert!(
        detail(&p).contains("inputs.image.href") && detail(&p).contains("1000 bytes"),
        "{p}"
    );
    // No server path in any of it.
    assert!(!detail(&p).contains(app.data_dir.to_str().unwrap()));
}

#[tokio::test]
async fn references_over_the_size_limit_are_refused_with_by_how_much() {
    let files = FileServer::start();
    let f = small();
    files.serve_fixture(&f);
    let app = spawn_app(&[
        "--workers",
        "0",
        "--fetch-allow",
        "127.0.0.0/8",
        "--max-body-bytes",
        "2000",
    ]);
    let (image, psd) = (f.image_png.len(), f.psd_csv.len());
    assert!(image > 2000 && psd > 2000);
    // From the Content-Length, before the body.
    let p = refused(
        &app,
        given(
            &f,
            &files.url("/files/blurred.png"),
            &files.url("/files/stream.csv"),
        ),
    )
    .await;
    assert_eq!(p["type"], "urn:svdeblur:problem:reference-too-large", "{p}");
    assert_eq!(p["location"], "image.href");
    assert!(
        detail(&p).contains(&format!("{image} bytes"))
            && detail(&p).contains(&format!("{} over the limit of 2000", image - 2000)),
        "{p}"
    );
    // Without one: cut as it arrives.
    let p = refused(
        &app,
        given(
            &f,
            &files.url("/chunked/blurred.png"),
            &files.url("/files/stream.csv"),
        ),
    )
    .await;
    assert_eq!(p["type"], "urn:svdeblur:problem:reference-too-large", "{p}");
    assert!(detail(&p).contains("cut after"), "{p}");
}
