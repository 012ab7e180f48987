//! `svdeblur client` against a real server on loopback: health, submit (calibration, upload,
//! job, wait, download), status and fetch, reuse of a stored calibration, and the errors.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use crate::support::{binary, small, spawn_app};
use serde_json::Value;

fn client(args: &[&str]) -> Output {
    Command::new(binary())
        .arg("client")
        .args(args)
        .output()
        .expect("client runs")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

const PSF_OUTPUTS: [&str; 4] = [
    "psf_grid.npy",
    "psf_grid.json",
    "psf_overlay.png",
    "provenance.json",
];

#[test]
fn health_answers_and_fails_clearly_without_a_server() {
    let app = spawn_app(&[]);
    ok(&client(&["health", "--server", &app.address]));
    let out = client(&[
        "health",
        "--server",
        "http://127.0.0.1:9",
        "--attempts",
        "2",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("GET /healthz") && err.contains("gave up after 2 attempts"),
        "{err}"
    );
}

#[test]
fn a_server_that_never_answers_times_out_and_gives_up() {
    // Accepts connections and holds them open without a byte of answer.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let server = format!("http://{}", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        let held: Vec<_> = listener.incoming().collect();
        drop(held);
    });
    let mut child = Command::new(binary())
        .args(["client", "health", "--server", &server])
        .args(["--attempts", "2", "--timeout-seconds", "1"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(20) {
            child.kill().unwrap();
            panic!("the client still waits after {:?}", started.elapsed());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("GET /healthz: the link was silent for 1s; retrying")
            && err.contains(
                "error: GET /healthz: the link was silent for 1s (gave up after 2 attempts)"
            ),
        "{err}"
    );
}

#[test]
fn submit_waits_downloads_and_status_and_fetch_agree() {
    let app = spawn_app(&[]);
    let dir = tempfile::tempdir().unwrap();
    let files = small().write_files(dir.path());
    let capture = dir.path().join("capture.json");
    std::fs::write(
        &capture,
        r#"{"exposure_start_s": 0.02, "exposure_end_s": 0.18}"#,
    )
    .unwrap();
    let out = dir.path().join("out");
    let stdout = ok(&client(&[
        "submit",
        "--server",
        &app.address,
        "--image",
        p(&files.image),
        "--psd",
        p(&files.psd),
        "--calibration",
        p(&files.calibration),
        "--capture",
        p(&capture),
        "--process",
        "psf",
        "--inputs",
        r#"{"grid": 3}"#,
        "--out",
        p(&out),
    ]));
    let job = stdout.trim();
    for name in PSF_OUTPUTS {
        assert!(out.join(name).is_file(), "{name} missing");
    }
    let provenance: Value =
        serde_json::from_slice(&std::fs::read(out.join("provenance.json")).unwrap()).unwrap();
    assert_eq!(provenance["process"], "psf", "{provenance}");
    assert_eq!(provenance["job"], job, "{provenance}");
    assert_eq!(provenance["parameters"]["psf"]["grid"], 3, "{provenance}");
    assert_eq!(
        provenance["motion"]["window_s"],
        serde_json::json!([0.02, 0.18])
    );

    let status: Value =
        serde_json::from_str(&ok(&client(&["status", job, "--server", &app.address]))).unwrap();
    assert_eq!(status["status"], "successful");
    assert_eq!(status["jobID"], job);

    let again = dir.path().join("again");
    ok(&client(&[
        "fetch",
        job,
        "--server",
        &app.address,
        "--out",
        p(&again),
    ]));
    for name in PSF_OUTPUTS {
        assert_eq!(
            std::fs::read(out.join(name)).unwrap(),
            std::fs::read(again.join(name)).unwrap(),
            "{name}"
        );
    }
}

#[tokio::test]
async fn submit_reuses_a_stored_calibration_and_names_a_missing_one() {
    let app = spawn_app(&[]);
    let f = small();
    let calibration = app.calibration_id(&f.calibration).await;
    let dir = tempfile::tempdir().unwrap();
    let files = f.write_files(dir.path());
    let submit = |calibration: &str| {
        client(&[
            "submit",
            "--server",
            &app.address,
            "--image",
            p(&files.image),
            "--psd",
            p(&files.psd),
            "--calibration",
            calibration,
            "--process",
            "psf",
        ])
    };
    let job = ok(&submit(&calibration)).trim().to_string();
    let done = app.wait_final(&job, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "successful", "{done}");

    let out = submit("no-such-calibration");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("GET /calibrations/no-such-calibration") && err.contains("404"),
        "{err}"
    );
}

#[test]
fn status_of_an_unknown_job_is_an_error_naming_it() {
    let app = spawn_app(&[]);
    let out = client(&["status", "nope", "--server", &app.address]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("GET /jobs/nope") && err.contains("404"),
        "{err}"
    );
}

/// A station at its job limit: `submit` is answered 429, waits the server's `Retry-After` and
/// tries again (the same idempotency key) until a slot frees, then finishes as usual.
#[tokio::test]
async fn submit_waits_out_a_station_at_its_job_limit() {
    let app = spawn_app(&["--workers", "1", "--station-max-jobs", "1"]);
    // A restoration that would hold the worker (and the station's one slot) for minutes.
    let f = crate::support::fixture(1024, 768, 4000, 40.0);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app
        .capture_id(&f, serde_json::json!({"calibration_id": cal}))
        .await;
    let blocking = app
        .job_id(
            "restore-tv",
            serde_json::json!({"capture": capture, "grid": 64, "options": {"iterations": 100}}),
        )
        .await;

    let dir = tempfile::tempdir().unwrap();
    let files = small().write_files(dir.path());
    let out = dir.path().join("out");
    let stderr_path = dir.path().join("stderr");
    let mut submit = Command::new(binary())
        .args([
            "client",
            "submit",
            "--server",
            &app.address,
            "--process",
            "psf",
        ])
        .args(["--image", p(&files.image), "--psd", p(&files.psd)])
        .args([
            "--calibration",
            p(&files.calibration),
            "--inputs",
            r#"{"grid": 3}"#,
        ])
        .args(["--out", p(&out)])
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&stderr_path).unwrap())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let told = loop {
        let text = std::fs::read_to_string(&stderr_path).unwrap();
        if text.contains("answered 429") {
            break text;
        }
        assert!(
            submit.try_wait().unwrap().is_none(),
            "submit ended before it was refused: {text}"
        );
        assert!(start.elapsed() < Duration::from_secs(120), "{text}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert!(told.contains("retrying in 10s"), "{told}");
    // The slot frees; the client's next attempt gets it.
    let r = app.delete(&format!("/jobs/{blocking}")).await;
    assert_eq!(r.status(), reqwest::StatusCode::OK);
    let done = tokio::task::spawn_blocking(move || submit.wait_with_output().unwrap())
        .await
        .unwrap();
    let stderr = std::fs::read_to_string(&stderr_path).unwrap();
    assert!(done.status.success(), "{stderr}");
    for name in PSF_OUTPUTS {
        assert!(out.join(name).is_file(), "{name} missing: {stderr}");
    }
}
