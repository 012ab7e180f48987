//! What OGC clients rely on besides the job flow itself: every href and `Location` absolute
//! (from the request's `Host`, from a trusted proxy's `Forwarded` or `X-Forwarded-*`
//! headers, or from `--public-url`; the forwarding headers of any other peer ignored), and the
//! exception types of OGC API - Processes - Part 1 on the errors it defines.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

use crate::support::{assert_problem, binary, small, spawn_app, TestApp, OGC_EXCEPTION_BASE};

const WAIT: Duration = Duration::from_secs(60);

/// Every `href` in `v`, however deep.
fn hrefs(v: &Value) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![v];
    while let Some(v) = stack.pop() {
        match v {
            Value::Object(m) => {
                if let Some(Value::String(h)) = m.get("href") {
                    out.push(h.clone());
                }
                stack.extend(m.values());
            }
            Value::Array(a) => stack.extend(a),
            _ => {}
        }
    }
    out
}

/// `GET path` with extra request headers; the JSON body of its 200.
async fn get_with(app: &TestApp, path: &str, headers: &[(&str, &str)]) -> Value {
    let mut r = app.client.get(app.url(path));
    for (k, v) in headers {
        r = r.header(*k, *v);
    }
    let r = r.send().await.expect("request");
    assert_eq!(r.status(), StatusCode::OK, "GET {path}");
    r.json().await.expect("json")
}

/// Asserts that `doc` has hrefs and every one starts with `base` + `/`.
fn assert_all_under(doc: &Value, base: &str, what: &str) {
    let all = hrefs(doc);
    assert!(!all.is_empty(), "{what}: no hrefs in {doc}");
    for h in all {
        assert!(
            h.starts_with(&format!("{base}/")),
            "{what}: {h} is not under {base}"
        );
    }
}

/// A calibration, a capture and a queued psf job; the three `Location`s.
async fn resources(app: &TestApp, headers: &[(&str, &str)]) -> (String, String, String, String) {
    let f = small();
    let mut r = app
        .client
        .post(app.url("/calibrations"))
        .header("content-type", "application/json")
        .body(f.calibration.clone());
    for (k, v) in headers {
        r = r.header(*k, *v);
    }
    let r = r.send().await.unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    let cal_location = r.headers()["location"].to_str().unwrap().to_string();
    let cal: Value = r.json().await.unwrap();
    let capture = app
        .capture_id(&f, json!({"calibration_id": cal["id"]}))
        .await;
    let mut r = app
        .client
        .post(app.url("/processes/psf/execution"))
        .json(&json!({"inputs": {"capture": capture, "grid": 3}}));
    for (k, v) in headers {
        r = r.header(*k, *v);
    }
    let r = r.send().await.unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    let job_location = r.headers()["location"].to_str().unwrap().to_string();
    let job: Value = r.json().await.unwrap();
    (
        cal_location,
        job_location,
        capture,
        job["jobID"].as_str().unwrap().to_string(),
    )
}

/// The documents whose hrefs are checked (a finished job's results among them).
fn documents(capture: &str, job: &str) -> Vec<String> {
    vec![
        "/".into(),
        "/processes".into(),
        "/processes/restore-tv".into(),
        "/jobs".into(),
        format!("/jobs/{job}"),
        format!("/jobs/{job}/results"),
        format!("/captures/{capture}"),
    ]
}

#[tokio::test]
async fn hrefs_are_absolute_from_the_host_and_forged_forwarding_is_ignored() {
    let app = spawn_app(&[]);
    let (cal_location, job_location, capture, job) = resources(&app, &[]).await;
    assert!(cal_location.starts_with(&format!("{}/calibrations/", app.address)));
    assert_eq!(job_location, app.url(&format!("/jobs/{job}")));
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
    for path in documents(&capture, &job) {
        let doc = app.get_json(&path).await;
        assert_all_under(&doc, &app.address, &path);
        // The links lead somewhere: each is fetched as the client got it (but the event
        // stream, which lasts, and execution, which is a POST).
        let fetchable = |h: &&String| !h.ends_with("/events") && !h.ends_with("/execution");
        for h in hrefs(&doc).iter().filter(fetchable) {
            assert_eq!(app.get(h).await.status(), StatusCode::OK, "{path}: {h}");
        }
    }
    // Another Host: the links follow it.
    let other = get_with(&app, "/", &[("host", "deblur.example:9999")]).await;
    assert_all_under(&other, "http://deblur.example:9999", "Host");

    // The loopback peer is no trusted proxy here: its forwarding headers change nothing.
    let forged = [
        ("forwarded", "for=192.0.2.1;proto=https;host=evil.example"),
        ("x-forwarded-proto", "https"),
        ("x-forwarded-host", "evil.example"),
    ];
    for path in documents(&capture, &job) {
        let doc = get_with(&app, &path, &forged).await;
        assert_all_under(&doc, &app.address, &format!("{path} with forged headers"));
    }
    let (cal_location, ..) = resources(&app, &forged).await;
    assert!(
        cal_location.starts_with(&format!("{}/", app.address)),
        "{cal_location}"
    );

    // A Host that is not a host is refused, naming the header.
    let r = app
        .client
        .request(Method::GET, app.url("/jobs"))
        .header("host", "user@evil.example")
        .send()
        .await
        .unwrap();
    let b = assert_problem(r, StatusCode::BAD_REQUEST).await;
    assert_eq!(
        (b["source"].as_str(), b["location"].as_str()),
        (Some("Host"), Some("header")),
        "{b}"
    );
}

#[tokio::test]
async fn a_trusted_proxy_names_the_scheme_and_host() {
    let app = spawn_app(&["--trusted-proxies", "192.0.2.0/24,127.0.0.0/8"]);
    let rfc7239 = [(
        "forwarded",
        "for=192.0.2.60;proto=https;host=\"deblur.example.org\", for=127.0.0.1",
    )];
    let (cal_location, job_location, capture, job) = resources(&app, &rfc7239).await;
    assert!(
        cal_location.starts_with("https://deblur.example.org/calibrations/"),
        "{cal_location}"
    );
    assert_eq!(
        job_location,
        format!("https://deblur.example.org/jobs/{job}")
    );
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
    for path in documents(&capture, &job) {
        let doc = get_with(&app, &path, &rfc7239).await;
        assert_all_under(&doc, "https://deblur.example.org", &path);
    }
    let x_forwarded = [
        ("x-forwarded-proto", "https"),
        ("x-forwarded-host", "gateway.example.org:8443"),
    ];
    for path in documents(&capture, &job) {
        let doc = get_with(&app, &path, &x_forwarded).await;
        assert_all_under(&doc, "https://gateway.example.org:8443", &path);
    }
    // Without forwarding headers, the Host as usual.
    assert_all_under(&app.get_json("/").await, &app.address, "/");
}

#[tokio::test]
async fn the_public_url_names_every_href() {
    let public = "https://deblur.example.org/svdeblur";
    let app = spawn_app(&[
        "--public-url",
        "https://deblur.example.org/svdeblur/",
        "--trusted-proxies",
        "127.0.0.1",
    ]);
    let forwarded = [("x-forwarded-host", "gateway.example.org")];
    let (cal_location, job_location, capture, job) = resources(&app, &forwarded).await;
    assert!(
        cal_location.starts_with(&format!("{public}/calibrations/")),
        "{cal_location}"
    );
    assert_eq!(job_location, format!("{public}/jobs/{job}"));
    assert_eq!(app.wait_final(&job, WAIT).await["status"], "successful");
    for path in documents(&capture, &job) {
        assert_all_under(&get_with(&app, &path, &forwarded).await, public, &path);
    }
}

/// `svdeblur serve` with `env` and `args` must exit at once, saying `expect`.
fn refused_at_start(env: &[(&str, &str)], args: &[&str], expect: &str) {
    let dir = tempfile::tempdir().unwrap();
    let mut cmd = Command::new(binary());
    cmd.args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
        .arg(dir.path())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            panic!("serve {args:?} {env:?} started instead of refusing");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains(expect), "{stderr}");
}

#[test]
fn a_bad_public_url_or_proxy_list_is_refused_at_start() {
    refused_at_start(
        &[],
        &["--public-url", "ftp://deblur.example.org"],
        "--public-url",
    );
    refused_at_start(
        &[("SVDEBLUR_PUBLIC_URL", "deblur.example.org")],
        &[],
        "--public-url",
    );
    refused_at_start(
        &[],
        &["--public-url", "https://deblur.example.org/?x=1"],
        "query",
    );
    refused_at_start(
        &[],
        &["--trusted-proxies", "10.0.0.0/8,10.0.0.0/33"],
        "--trusted-proxies",
    );
    refused_at_start(
        &[("SVDEBLUR_TRUSTED_PROXIES", "proxy.local")],
        &[],
        "--trusted-proxies",
    );
}

#[tokio::test]
async fn ogc_errors_carry_the_ogc_exception_types() {
    let app = spawn_app(&["--workers", "0"]);
    let ogc = |kind: &str| format!("{OGC_EXCEPTION_BASE}{kind}");
    let b = assert_problem(app.get("/processes/nope").await, StatusCode::NOT_FOUND).await;
    assert_eq!(b["type"], ogc("no-such-process"), "{b}");
    let b = assert_problem(
        app.execute("nope", json!({"inputs": {}})).await,
        StatusCode::NOT_FOUND,
    )
    .await;
    assert_eq!(b["type"], ogc("no-such-process"), "{b}");
    for path in ["/jobs/nope", "/jobs/nope/results", "/jobs/nope/provenance"] {
        let b = assert_problem(app.get(path).await, StatusCode::NOT_FOUND).await;
        assert_eq!(b["type"], ogc("no-such-job"), "{path}: {b}");
    }
    let b = assert_problem(app.delete("/jobs/nope").await, StatusCode::NOT_FOUND).await;
    assert_eq!(b["type"], ogc("no-such-job"), "{b}");
    // A queued job (no worker runs here) has no results yet.
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = app.job_id("psf", json!({"capture": capture})).await;
    let b = assert_problem(
        app.get(&format!("/jobs/{job}/results")).await,
        StatusCode::NOT_FOUND,
    )
    .await;
    assert_eq!(b["type"], ogc("result-not-ready"), "{b}");
    // What Part 1 defines no type for keeps the service's own.
    let b = assert_problem(app.get("/captures/nope").await, StatusCode::NOT_FOUND).await;
    assert_eq!(b["type"], "urn:svdeblur:problem:not-found", "{b}");
}
