//! Requests the service refuses before doing the work: an upload whose `Content-Length` is over
//! the body limit (413 from the headers, never `100 Continue`; spoken over a raw TCP socket, as
//! no HTTP client shows the interim response), a body that stalls (cut after the idle
//! timeout), a job whose memory estimate is over the limit (400 naming the input, or a failed
//! job after the motion fit). And what becomes of what was made while the server ran open,
//! once the first token exists.

use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::support::{assert_problem, create_token, small, spawn_app, spawn_app_in, TestApp};

const WAIT: Duration = Duration::from_secs(120);

async fn connect(app: &TestApp) -> TcpStream {
    let host = app.address.trim_start_matches("http://").to_string();
    TcpStream::connect(host).await.expect("connects")
}

/// Everything the server sends until it closes the connection (at most `limit`).
async fn read_to_close(stream: &mut TcpStream, limit: Duration) -> String {
    let mut got = Vec::new();
    let read = tokio::time::timeout(limit, stream.read_to_end(&mut got)).await;
    assert!(
        read.is_ok(),
        "the server kept the connection open for {limit:?}; it sent: {}",
        String::from_utf8_lossy(&got)
    );
    String::from_utf8_lossy(&got).into_owned()
}

/// The problem document at the end of a raw response.
fn body_of(response: &str) -> Value {
    let body = response.split("\r\n\r\n").nth(1).unwrap_or("");
    serde_json::from_str(body.trim()).unwrap_or_else(|e| panic!("{e}: {response}"))
}

#[tokio::test]
async fn an_upload_declaring_more_than_the_limit_gets_413_and_never_100_continue() {
    let app = spawn_app(&["--workers", "0", "--max-body-bytes", "1000000"]);
    for (path, content_type, length) in [
        (
            "/captures",
            "multipart/form-data; boundary=XYZ",
            "50000000000",
        ),
        ("/calibrations", "application/json", "2000000"),
        ("/processes/psf/execution", "application/json", "2000000"),
    ] {
        let mut stream = connect(&app).await;
        let head = format!(
            "POST {path} HTTP/1.1\r\nHost: localhost\r\nContent-Type: {content_type}\r\nContent-Length: {length}\r\nExpect: 100-continue\r\n\r\n"
        );
        stream.write_all(head.as_bytes()).await.unwrap();
        // Nothing of the body is sent: the answer must come from the headers alone.
        let response = read_to_close(&mut stream, Duration::from_secs(30)).await;
        assert!(response.starts_with("HTTP/1.1 413"), "{path}: {response}");
        assert!(!response.contains("100 Continue"), "{path}: {response}");
        let lower = response.to_ascii_lowercase();
        assert!(
            lower.contains("content-type: application/problem+json"),
            "{path}: {response}"
        );
        assert!(lower.contains("connection: close"), "{path}: {response}");
        let problem = body_of(&response);
        assert_eq!(problem["status"], 413, "{problem}");
        assert_eq!(problem["source"], "Content-Length", "{problem}");
        assert!(
            problem["detail"].as_str().unwrap().contains(length),
            "{problem}"
        );
    }
    // A body within the limit is still served as before.
    let f = small();
    assert_eq!(
        app.post_calibration(&f.calibration).await.status(),
        StatusCode::CREATED
    );
}

#[tokio::test]
async fn a_body_that_stalls_is_cut_after_the_idle_timeout() {
    let app = spawn_app(&["--workers", "0", "--body-idle-timeout-seconds", "1"]);
    let mut stream = connect(&app).await;
    let part = "--XYZ\r\nContent-Disposition: form-data; name=\"image\"; filename=\"a.png\"\r\nContent-Type: image/png\r\n\r\n\u{89}PNG";
    let head = format!(
        "POST /captures HTTP/1.1\r\nHost: localhost\r\nContent-Type: multipart/form-data; boundary=XYZ\r\nContent-Length: 100000\r\n\r\n{part}"
    );
    let started = Instant::now();
    stream.write_all(head.as_bytes()).await.unwrap();
    // Then nothing: the server must give up on its own.
    let response = read_to_close(&mut stream, Duration::from_secs(30)).await;
    let waited = started.elapsed();
    assert!(response.starts_with("HTTP/1.1 408"), "{response}");
    assert!(
        waited >= Duration::from_millis(900),
        "cut before the timeout, after {waited:?}"
    );
    let problem = body_of(&response);
    assert_eq!(problem["status"], 408, "{problem}");
    assert_eq!(problem["source"], "body", "{problem}");
    // Nothing of the upload was kept, and the server goes on.
    assert_eq!(
        crate::support::row_count(&app.data_dir, "captures").await,
        0
    );
    assert_eq!(app.get("/healthz").await.status(), StatusCode::OK);
}

#[tokio::test]
async fn a_job_over_the_memory_limit_is_refused_naming_the_input() {
    let app = spawn_app(&["--max-memory-bytes", "1000"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;

    // Known from the capture's frame before the job is queued.
    let b = assert_problem(
        app.execute(
            "restore-tv",
            json!({"inputs": {"capture": capture, "grid": 5}}),
        )
        .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "capture", "{b}");
    let detail = b["detail"].as_str().unwrap();
    assert!(
        detail.contains("1000 bytes") && detail.contains("estimated"),
        "{b}"
    );
    let b = assert_problem(
        app.execute("psf", json!({"inputs": {"capture": capture, "grid": 64}}))
            .await,
        StatusCode::BAD_REQUEST,
    )
    .await;
    assert_eq!(b["location"], "grid", "{b}");
    assert!(
        b["detail"].as_str().unwrap().contains("64 x 64 kernels"),
        "{b}"
    );

    // 5 x 5 kernels of 1 px fit; the kernels of this blur do not, found after the motion fit.
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 5}))
        .await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "failed", "{done}");
    let message = done["message"].as_str().unwrap();
    assert!(
        message.contains("5 x 5 kernels of") && message.contains("1000 bytes"),
        "{message}"
    );
}

#[tokio::test]
async fn what_was_made_while_open_is_reachable_by_no_token_once_one_exists() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), &["--workers", "0"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app.job_id("psf", json!({"capture": capture})).await;

    let token = create_token(dir.path(), "kiruna");
    let start = Instant::now();
    while app.get("/jobs").await.status() == StatusCode::OK {
        assert!(start.elapsed() < Duration::from_secs(10), "still open");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Without a token: 401; with the new station's token: 404, as the README says.
    for path in [
        format!("/captures/{capture}"),
        format!("/jobs/{job}"),
        format!("/calibrations/{cal}"),
    ] {
        assert_problem(app.get(&path).await, StatusCode::UNAUTHORIZED).await;
    }
    let app = app.with_token(&token);
    for path in [
        format!("/captures/{capture}"),
        format!("/jobs/{job}"),
        format!("/calibrations/{cal}"),
    ] {
        assert_problem(app.get(&path).await, StatusCode::NOT_FOUND).await;
    }
    assert_problem(
        app.delete(&format!("/captures/{capture}")).await,
        StatusCode::NOT_FOUND,
    )
    .await;
    // Not deleted: the rows are still in the data directory.
    assert_eq!(crate::support::row_count(dir.path(), "captures").await, 1);
    assert_eq!(crate::support::row_count(dir.path(), "jobs").await, 1);
}
