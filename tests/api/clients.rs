//! Clients no one here wrote, against the real server: schemathesis generates thousands of
//! requests from the served OpenAPI 3.1 document (every phase, the stateful one following the
//! document's links from each new job to its status, results, provenance, events and
//! dismissal) and checks every answer against the document. The Python side is
//! `tests/clients/schemathesis_run.py` (which states the checks and their one exception); its
//! report and JUnit file land in `target/ci-artifacts/schemathesis/`. Without schemathesis
//! installed the test is skipped with a notice, except under `CI=true` (`.ci/run` installs it).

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
        &["--metrics-token", METRICS_TOKEN, "--workers", "1"],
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
}
