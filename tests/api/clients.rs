//! Clients no one here wrote, against the real server. OWSLib makes an OGC API - Processes
//! round trip with inputs by reference (`tests/clients/owslib_round_trip.py`). Schemathesis
//! generates thousands of requests from the served OpenAPI 3.1 document (every phase, the
//! stateful one following the document's links from each new job to its status, results,
//! provenance, events and dismissal) and checks every answer against the document
//! (`tests/clients/schemathesis_run.py`, which states the checks and their one exception; its
//! report and JUnit file land in `target/ci-artifacts/schemathesis/`). Without the Python
//! packages a test is skipped with a notice, except under `CI=true` (`.ci/run` installs them).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use serde_json::json;

use crate::support::{create_token, small, spawn_app_in};

const METRICS_TOKEN: &str = "metrics-schemathesis-0123456789abcdef0123456789";

fn clients_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/clients")
}

/// Whether `python3` imports `module`; missing under `CI=true` is a failure naming the fix.
fn python_has(module: &str, install: &str) -> bool {
    let installed = Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .status()
        .is_ok_and(|s| s.success());
    if !installed {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "{module} is missing (.ci/run installs it: pip install {install})"
        );
        eprintln!("{module} not installed: skipped (pip install {install})");
    }
    installed
}

/// Schemathesis finds no failure in at least 2,000 generated cases, with its stateful phase,
/// on a server with a station token, a metrics token, and a stored calibration, capture and
/// finished job for the generated requests to reach.
#[tokio::test]
async fn schemathesis_finds_no_failure_in_2000_cases() {
    if !python_has("schemathesis", "schemathesis") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let token = create_token(dir.path(), "schemathesis");
    let app = spawn_app_in(
        dir.path(),
        &[
            "--metrics-token",
            METRICS_TOKEN,
            "--workers",
            "1",
            "--fetch-timeout-seconds",
            "5",
        ],
    )
    .with_token(&token);
    let f = small();
    let calibration = app.calibration_id(&f.calibration).await;
    let capture = app
        .capture_id(&f, json!({ "calibration_id": calibration }))
        .await;
    let job = app.job_id("psf", json!({ "capture": capture })).await;
    let done = app.wait_final(&job, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "successful", "{done}");

    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/ci-artifacts/schemathesis");
    let run = tokio::task::spawn_blocking({
        let (address, out) = (app.address.clone(), out.clone());
        move || {
            Command::new("python3")
                .arg(clients_dir().join("schemathesis_run.py"))
                .arg(&address)
                .args(["--token", &token, "--metrics-token", METRICS_TOKEN])
                .args([
                    "--capture",
                    &capture,
                    "--calibration",
                    &calibration,
                    "--job",
                    &job,
                ])
                .arg("--out")
                .arg(&out)
                .args(["--min-cases", "2000"])
                .output()
                .expect("python3 runs")
        }
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "schemathesis found failures (report in {}):\n{stdout}{}",
        out.display(),
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains("stateful ✅"), "{stdout}");
    // The generated executes reached the queue: jobs beyond the one made here exist.
    let jobs = app.get_json("/jobs?limit=1000").await;
    let made = jobs["jobs"].as_array().unwrap().len();
    assert!(made > 10, "schemathesis queued only {made} jobs: {stdout}");
}

/// OWSLib drives a whole round trip as a generic OGC client: landing page, `api()`,
/// conformance, processes, an asynchronous `restore-tv` whose image and PSD stream are URLs of
/// a file server the script runs on loopback (allowed here with `--fetch-allow`) and whose
/// calibration is inline, the job followed through the links it returns, and the results.
#[tokio::test]
async fn owslib_runs_a_restoration_given_by_reference() {
    if !python_has("owslib", "owslib") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let token = create_token(dir.path(), "owslib");
    let app = spawn_app_in(dir.path(), &["--fetch-allow", "127.0.0.0/8"]).with_token(&token);
    let files = tempfile::tempdir().unwrap();
    small().write_files(files.path());
    let address = app.address.clone();
    let files_dir = files.path().to_path_buf();
    let run = tokio::task::spawn_blocking(move || {
        Command::new("python3")
            .arg(clients_dir().join("owslib_round_trip.py"))
            .arg(&address)
            .args(["--token", &token])
            .arg("--files")
            .arg(&files_dir)
            .output()
            .expect("python3 runs")
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}{}\n{}",
        String::from_utf8_lossy(&run.stderr),
        app.log()
    );
    assert!(stdout.contains("ok   the job succeeds"), "{stdout}");
    assert!(stdout.contains("0 failed check(s)"), "{stdout}");
}
