//! One capture through `svdeblur psf` / `svdeblur restore` and through the service's process of
//! the same choices (the same names: `--grid 5` is `"grid": 5`): the outputs must be the same,
//! byte for byte for the files (restored image, PSF grid, overlay) and field for field for
//! `report.json` (timings aside), because both end in the one outputs step. Report numbers
//! are compared to 1e-9 relative: a solver diagnostic summed by a parallel reduction
//! (Richardson-Lucy's last relative change) can differ in its last bits between two runs,
//! while every image sample is computed element by element and compares exactly.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::{json, Value};

use crate::support::{fixture, spawn_app};

/// The service's files of a successful job, by name.
async fn job_files(app: &crate::support::TestApp, job: &str) -> Vec<(String, Vec<u8>)> {
    let done = app.wait_final(job, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let results = app.get_json(&format!("/jobs/{job}/results")).await;
    let mut files = Vec::new();
    for (name, link) in results.as_object().unwrap() {
        if name == "provenance" {
            continue;
        }
        let bytes = app
            .get(link["href"].as_str().unwrap())
            .await
            .bytes()
            .await
            .unwrap();
        files.push((name.clone(), bytes.to_vec()));
    }
    files
}

fn svdeblur(args: &[&str], dir: &Path) {
    let out = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "svdeblur {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `report.json` without its timings.
fn without_timings(bytes: &[u8]) -> Value {
    let mut report: Value = serde_json::from_slice(bytes).unwrap();
    let timings = report
        .as_object_mut()
        .unwrap()
        .remove("timings")
        .expect("a report has timings");
    assert!(!timings.as_array().unwrap().is_empty());
    report
}

/// Fails naming the first field where `a` and `b` differ (numbers: beyond 1e-9 relative).
pub fn assert_same(a: &Value, b: &Value, at: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys = |m: &serde_json::Map<String, Value>| m.keys().cloned().collect::<Vec<_>>();
            assert_eq!(keys(x), keys(y), "{at}: fields");
            for (k, v) in x {
                assert_same(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}: length");
            for (i, (v, w)) in x.iter().zip(y).enumerate() {
                assert_same(v, w, &format!("{at}[{i}]"));
            }
        }
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(y.abs()),
                "{at}: {x} against {y}"
            );
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

#[tokio::test]
async fn the_cli_and_the_service_write_the_same_outputs() {
    let app = spawn_app(&[]);
    let f = fixture(96, 64, 300, 5.0);
    let dir = tempfile::tempdir().unwrap();
    let files = f.write_files(dir.path());
    let window = json!({"exposure_start_s": 0.01, "exposure_end_s": 0.19});
    std::fs::write(dir.path().join("capture.json"), window.to_string()).unwrap();
    let cal = app.calibration_id(&f.calibration).await;
    let mut meta = window.clone();
    meta["calibration_id"] = cal.into();
    let capture = app.capture_id(&f, meta).await;
    let common = [
        "--image",
        files.image.to_str().unwrap(),
        "--psd",
        files.psd.to_str().unwrap(),
        "--calibration",
        files.calibration.to_str().unwrap(),
        "--capture",
        "capture.json",
    ];

    // (process, its inputs, the same choices as flags of `svdeblur restore`).
    let cases: [(&str, Value, &[&str]); 3] = [
        (
            "restore-tv",
            json!({"grid": 5, "iterations": 2, "lambda": 0.002, "precondition": true,
                   "boundary": "frame", "depth": "f32"}),
            &[
                "--grid",
                "5",
                "--iterations",
                "2",
                "--lambda",
                "0.002",
                "--precondition",
                "--boundary",
                "frame",
                "--depth",
                "f32",
            ],
        ),
        (
            "restore-lr",
            json!({"grid": 3, "model": "rigid", "composition": "recursive", "iterations": 4}),
            &[
                "--method",
                "lr",
                "--grid",
                "3",
                "--model",
                "rigid",
                "--composition",
                "recursive",
                "--iterations",
                "4",
            ],
        ),
        (
            "restore-tv",
            json!({"quality": "fast"}),
            &["--quality", "fast"],
        ),
    ];
    for (i, (process, inputs, flags)) in cases.iter().enumerate() {
        let case = format!("case-{i}");
        let out = dir.path().join(&case);
        std::fs::create_dir_all(&out).unwrap();
        let mut args = vec!["restore"];
        args.extend(common);
        args.extend(*flags);
        let (restored, report, grid) = (
            format!("{case}/restored.tiff"),
            format!("{case}/report.json"),
            case.clone(),
        );
        args.extend(["--out", &restored, "--report", &report, "--psf-grid", &grid]);
        svdeblur(&args, dir.path());

        let mut body = inputs.clone();
        body["capture"] = capture.clone().into();
        let job = app.job_id(process, body).await;
        let served = job_files(&app, &job).await;
        let names: Vec<&str> = served.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "psf_grid.json",
                "psf_grid.npy",
                "psf_overlay.png",
                "report.json",
                "restored.tiff"
            ],
            "{process}"
        );
        for (name, bytes) in &served {
            let written = std::fs::read(out.join(name)).unwrap();
            if name == "report.json" {
                assert_same(
                    &without_timings(bytes),
                    &without_timings(&written),
                    &format!("{process} {inputs}: report.json"),
                );
            } else {
                assert!(
                    *bytes == written,
                    "{process} {inputs}: {name} differs ({} bytes served, {} written)",
                    bytes.len(),
                    written.len()
                );
            }
        }
    }

    // The PSF alone: `svdeblur psf` and the `psf` process.
    svdeblur(
        &[
            "psf",
            "--psd",
            files.psd.to_str().unwrap(),
            "--calibration",
            files.calibration.to_str().unwrap(),
            "--capture",
            "capture.json",
            "--image",
            files.image.to_str().unwrap(),
            "--grid",
            "4",
            "--out",
            "psf",
        ],
        dir.path(),
    );
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 4}))
        .await;
    let served = job_files(&app, &job).await;
    assert_eq!(served.len(), 3);
    for (name, bytes) in &served {
        let written = std::fs::read(dir.path().join("psf").join(name)).unwrap();
        assert!(*bytes == written, "psf: {name} differs");
    }
}
