//! Captures as ground stations send them, through the service: a window that overhangs the
//! stream by a sample is accepted and reported, one beyond the tolerance refused naming the
//! end; fields the station adds to `meta` and the calibration are kept and echoed in the
//! provenance; a semicolon-separated stream reads; a georeferenced TIFF's metadata reaches
//! `restored.tiff`; the server's window tolerance setting applies.

use std::path::Path;
use std::time::Duration;

use reqwest::StatusCode;
use serde_json::{json, Value};

use crate::support::{assert_problem, fixture, spawn_app, Fixture};

const WAIT: Duration = Duration::from_secs(120);

fn data(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(path)
}

/// Runs `tests/data/compare_metadata.py`; skipped with a notice without its packages, except
/// under `CI=true` (`.ci/run` installs them).
fn compare_metadata(input: &Path, output: &Path) {
    let installed = std::process::Command::new("python3")
        .args(["-c", "import rasterio, tifffile, PIL"])
        .status()
        .is_ok_and(|s| s.success());
    if !installed {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "rasterio, tifffile or Pillow is missing (.ci/run installs them: pip install rasterio tifffile pillow)"
        );
        eprintln!("rasterio, tifffile or Pillow not installed: metadata comparison skipped");
        return;
    }
    let out = std::process::Command::new("python3")
        .arg(data("compare_metadata.py"))
        .arg(input)
        .arg(output)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "restored.tiff lost metadata:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The 64 x 48 capture with the georeferenced TIFF as its image, a semicolon-separated stream
/// and a calibration with fields of the station's own.
fn station_capture() -> Fixture {
    let mut f = fixture(64, 48, 200, 2.0);
    f.image_png = std::fs::read(data("metadata/georeferenced.tif")).unwrap();
    f.psd_csv = String::from_utf8(f.psd_csv)
        .unwrap()
        .replace(',', ";")
        .into_bytes();
    let mut cal: Value = serde_json::from_str(&f.calibration).unwrap();
    cal["rig_serial"] = "B-2".into();
    cal["psds"][0]["temperature_c"] = 21.5.into();
    f.calibration = cal.to_string();
    f
}

fn words(list: &Value) -> Vec<String> {
    list.as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap().to_string())
        .collect()
}

#[tokio::test]
async fn a_station_capture_is_accepted_reported_and_keeps_its_metadata() {
    let app = spawn_app(&[]);
    let f = station_capture();
    let cal = app.calibration_id(&f.calibration).await;
    // 200 samples over 0.2 s: the window ends one sample period after the last sample.
    let period = 0.2 / 199.0;
    let meta = json!({
        "calibration_id": cal,
        "exposure_start_s": 0.0,
        "exposure_end_s": 0.2 + period,
        "camera_serial": "A-17",
        "exposure_end": 0.2,
        "tags": {"pass": 3},
    });
    let capture = app.capture_id(&f, meta).await;
    let stored = app.get_json(&format!("/captures/{capture}")).await;
    assert_eq!(stored["exposure"]["camera_serial"], "A-17", "{stored}");
    assert_eq!(stored["tags"]["pass"], 3);

    let job = app
        .job_id(
            "restore-tv",
            json!({"capture": capture, "grid": 3, "options": {"iterations": 2}}),
        )
        .await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    let provenance = app.get_json(&format!("/jobs/{job}/provenance")).await;
    assert_eq!(
        provenance["extra"]["capture"]["camera_serial"], "A-17",
        "{provenance}"
    );
    assert_eq!(provenance["extra"]["capture"]["exposure_end"], 0.2);
    assert_eq!(provenance["extra"]["calibration"]["rig_serial"], "B-2");
    assert_eq!(
        provenance["extra"]["calibration"]["psds"]["p0"]["temperature_c"],
        21.5
    );
    assert_eq!(provenance["motion"]["window_s"], json!([0.0, 0.2]));
    let results = app.get_json(&format!("/jobs/{job}/results")).await;
    let report: Value = app
        .get(results["report.json"]["href"].as_str().unwrap())
        .await
        .json()
        .await
        .unwrap();
    for list in [
        &provenance["warnings"],
        &provenance["motion"]["warnings"],
        &report["warnings"],
    ] {
        let list = words(list);
        for expected in [
            &[
                "exposure_end_s",
                "after the stream's last sample at 0.2 s",
                "clamped",
            ][..],
            &["'camera_serial' is not used"],
            &["'exposure_end'", "did you mean 'exposure_end_s'?"],
            &["calibration: field 'rig_serial'"],
            &["calibration psds[id=p0]: field 'temperature_c'"],
        ] {
            assert!(
                list.iter().any(|w| expected.iter().all(|x| w.contains(x))),
                "no warning with {expected:?} in {list:?}"
            );
        }
    }
    let tiff = app
        .get(results["restored.tiff"]["href"].as_str().unwrap())
        .await
        .bytes()
        .await
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let restored = dir.path().join("restored.tiff");
    std::fs::write(&restored, &tiff).unwrap();
    compare_metadata(&data("metadata/georeferenced.tif"), &restored);

    // Beyond the tolerance: refused, naming the end, the distance and the stream's range.
    let b = assert_problem(
        app.upload(
            f.parts(json!({"calibration_id": cal, "exposure_end_s": 0.3})),
            None,
        )
        .await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    assert_eq!(
        (b["source"].as_str(), b["location"].as_str()),
        (Some("meta"), Some("exposure_end_s")),
        "{b}"
    );
    let detail = b["detail"].as_str().unwrap();
    for w in [
        "after the stream's last sample at 0.2 s",
        "the stream covers [0, 0.2] s",
        "samples)",
    ] {
        assert!(detail.contains(w), "'{w}' not in {detail}");
    }
}

#[tokio::test]
async fn the_servers_window_tolerance_applies_unless_the_capture_gives_its_own() {
    let app = spawn_app(&["--window-tolerance-s", "0.2"]);
    let f = fixture(64, 48, 50, 1.0);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app
        .capture_id(&f, json!({"calibration_id": cal, "exposure_end_s": 0.3}))
        .await;
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    let done = app.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}");
    let provenance = app.get_json(&format!("/jobs/{job}/provenance")).await;
    assert!(
        provenance["warnings"]
            .to_string()
            .contains("within the tolerance 0.2 s"),
        "{provenance}"
    );
    let b = assert_problem(
        app.upload(
            f.parts(
                json!({"calibration_id": cal, "exposure_end_s": 0.3, "window_tolerance_s": 0.01}),
            ),
            None,
        )
        .await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    assert!(
        b["detail"].as_str().unwrap().contains("tolerance 0.01 s"),
        "{b}"
    );
    let b = assert_problem(
        app.upload(
            f.parts(json!({"calibration_id": cal, "window_tolerance_s": -1})),
            None,
        )
        .await,
        StatusCode::UNPROCESSABLE_ENTITY,
    )
    .await;
    assert_eq!(b["location"], "window_tolerance_s", "{b}");
}
