//! The sensor extensions through the binary: `--background` on `psf` and `restore`, a scene
//! with a PSD array, background and a lens simulated and read back by `psf`, and the errors for
//! what a calibration cannot give (non-zero exit before any work, naming the field).

use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// 64 x 64, two PSDs and a 2 x 2 array whose feature crosses a tile border, a uniform
/// background (10 % of each feature's light) and a lens.
const SCENE: &str = r#"
seed = 4
time_steps = 16

[source]
kind = "starfield"
count = 30
spot_sigma_px = 1.0
flux = { distribution = "log_uniform", min = 0.5, max = 5.0 }

[rig]
width = 64
height = 64
exposure_s = 0.25
sample_rate_hz = 2000
bit_depth = 16

[rig.distortion]
k1 = 0.02
center_px = [31.5, 31.5]
focal_px = 64

[[rig.psd]]
id = "a"
position_px = [12, 12]
active_area_px = 24

[[rig.psd]]
id = "b"
position_px = [48, 14]
active_area_px = 24

[[rig.psd_array]]
id = "arr"
position_px = [20, 46]
tiles = [2, 2]
active_area_px = 16

[motion]
translation = [{ kind = "constant_velocity", velocity = [24.0, 8.0] }]
rotation_deg = [{ kind = "constant_velocity", velocity = 4.0 }]

[effects.background]
level = 0.00245
"#;

fn svdeblur(args: &[&str], dir: &Path) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn simulated(dir: &Path) {
    std::fs::write(dir.join("scene.toml"), SCENE).unwrap();
    let (ok, err) = svdeblur(&["simulate", "scene.toml", "--out", "s"], dir);
    assert!(ok, "{err}");
}

fn psf(dir: &Path, calibration: &str, background: &str) -> (bool, String) {
    svdeblur(
        &[
            "psf",
            "--psd",
            "s/psd.csv",
            "--calibration",
            calibration,
            "--capture",
            "s/capture.json",
            "--image",
            "s/blurred.png",
            "--grid",
            "3",
            "--background",
            background,
            "--out",
            "psf",
        ],
        dir,
    )
}

#[test]
fn a_simulated_array_background_and_lens_round_trip_through_psf() {
    let dir = tempfile::tempdir().unwrap();
    simulated(dir.path());
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("s/manifest.json")).unwrap())
            .unwrap();
    let fraction = manifest["psds"][0]["background_fraction"].as_f64().unwrap();
    assert!((fraction - 0.1).abs() < 0.01, "{fraction}");
    assert_eq!(manifest["psds"][2]["tiles"], serde_json::json!([2, 2]));
    let header = std::fs::read_to_string(dir.path().join("s/psd.csv")).unwrap();
    assert!(header.lines().next().unwrap().contains("arr.2.2.sum"));
    let cal = std::fs::read_to_string(dir.path().join("s/calibration.json")).unwrap();
    for field in [
        "feature_sum_v",
        "active_area_px",
        "\"tiles\"",
        "\"distortion\"",
    ] {
        assert!(cal.contains(field), "{field}: {cal}");
    }
    for (mode, method) in [
        ("auto", "sum"),
        ("sum", "sum"),
        ("image", "image"),
        ("none", "none"),
    ] {
        let (ok, err) = psf(dir.path(), "s/calibration.json", mode);
        assert!(ok, "{mode}: {err}");
        let grid: Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("psf/psf_grid.json")).unwrap(),
        )
        .unwrap();
        let background = &grid["motion"]["background"];
        for id in ["a", "b", "arr"] {
            assert_eq!(background[id]["method"], method, "{mode}: {background}");
        }
        assert!(grid["calibration"]["distortion"]["k1"].is_number());
        assert_eq!(
            mode == "none",
            err.contains("not compensated"),
            "{mode}: {err}"
        );
        if mode == "sum" {
            let f = background["a"]["fraction"].as_f64().unwrap();
            assert!((f - fraction).abs() < 1e-3, "{f}");
            assert!(err.contains("PSD 'a': background 10."), "{err}");
        }
    }
}

#[test]
fn what_the_calibration_cannot_give_is_an_error_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    simulated(dir.path());
    let text = std::fs::read_to_string(dir.path().join("s/calibration.json")).unwrap();
    let mut cal: Value = serde_json::from_str(&text).unwrap();
    for psd in cal["psds"].as_array_mut().unwrap() {
        psd.as_object_mut().unwrap().remove("feature_sum_v");
    }
    std::fs::write(dir.path().join("no_sum.json"), cal.to_string()).unwrap();
    let (ok, err) = psf(dir.path(), "no_sum.json", "sum");
    assert!(!ok);
    assert!(err.contains("psds[0].feature_sum_v"), "{err}");
    assert!(!dir.path().join("psf").exists(), "nothing written");
    // auto falls back to the image (the calibration has the footprints).
    let (ok, err) = psf(dir.path(), "no_sum.json", "auto");
    assert!(ok, "{err}");

    cal["distortion"]["k1"] = serde_json::json!(-1.0);
    std::fs::write(dir.path().join("folded.json"), cal.to_string()).unwrap();
    let (ok, err) = psf(dir.path(), "folded.json", "auto");
    assert!(!ok);
    assert!(
        err.contains("folded.json") && err.contains("distortion.k1") && err.contains("folds"),
        "{err}"
    );
    // Pixel-wise RL refuses a lens it cannot map through.
    let (ok, err) = svdeblur(
        &[
            "restore",
            "--image",
            "s/blurred.png",
            "--psd",
            "s/psd.csv",
            "--calibration",
            "s/calibration.json",
            "--method",
            "lr-pixel",
            "--out",
            "r.png",
        ],
        dir.path(),
    );
    assert!(!ok);
    assert!(
        err.contains("lr-pixel") && err.contains("distortion"),
        "{err}"
    );
}
