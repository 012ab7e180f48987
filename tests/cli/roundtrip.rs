//! simulate -> restore round trip through the binary: a scene file with read noise and PSD
//! noise, simulated by exact warp-and-integrate, then restored from the files the simulator
//! wrote, with PSFs computed from its PSD stream. The quality bound is the one for TV on a
//! natural image (interior RMSE at most 0.42 of the blurred image's).

use std::path::Path;
use std::process::Command;

use svdeblur::io::image::{read_image, Image};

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

/// RMSE over the frame less a 10 % margin on each side.
fn interior_rmse(a: &Image, b: &Image) -> f64 {
    let (w, h) = (a.width, a.height);
    let (mx, my) = (w / 10, h / 10);
    let mut sum = 0.0;
    let mut n = 0usize;
    for y in my..h - my {
        for x in mx..w - mx {
            let d = (a.channels[0][y * w + x] - b.channels[0][y * w + x]) as f64;
            sum += d * d;
            n += 1;
        }
    }
    (sum / n as f64).sqrt()
}

#[test]
fn a_simulated_scene_restores_within_the_tv_quality_bound() {
    let dir = tempfile::tempdir().unwrap();
    let image = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/images/astronaut_gray.png");
    let scene = format!(
        r#"
seed = 11
time_steps = 300

[source]
kind = "image"
path = "{}"

[rig]
width = 256
height = 256
bit_depth = 16

[[rig.psd]]
id = "a"
position_px = [40, 40]
active_area_px = 128

[[rig.psd]]
id = "b"
position_px = [216, 48]
active_area_px = 128

[[rig.psd]]
id = "c"
position_px = [60, 216]
active_area_px = 128

[motion]
translation = [
  {{ kind = "constant_velocity", velocity = [12.0, 6.0] }},
  {{ kind = "vibration", amplitude = [3.0, 2.0], frequency_hz = 2.0 }},
]
rotation_deg = [{{ kind = "constant_velocity", velocity = 1.0 }}]

[effects.read_noise]
sigma = 0.005

[effects.psd_noise]
sigma_v = 0.001
"#,
        image.display()
    );
    std::fs::write(dir.path().join("scene.toml"), scene).unwrap();
    svdeblur(&["simulate", "scene.toml", "--out", "sim"], dir.path());
    svdeblur(
        &[
            "restore",
            "--image",
            "sim/blurred.png",
            "--psd",
            "sim/psd.csv",
            "--calibration",
            "sim/calibration.json",
            "--capture",
            "sim/capture.json",
            "--out",
            "restored.png",
            "--report",
            "report.json",
        ],
        dir.path(),
    );
    let read = |p: &str| read_image(&dir.path().join(p), &Default::default()).unwrap();
    let (truth, blurred, restored) = (
        read("sim/truth.png"),
        read("sim/blurred.png"),
        read("restored.png"),
    );
    assert_eq!(
        (restored.width, restored.height, restored.depth),
        (256, 256, blurred.depth)
    );
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("sim/manifest.json")).unwrap(),
    )
    .unwrap();
    let max_extent = manifest["blur_extent"]["extent_px"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|row| row.as_array().unwrap())
        .map(|v| v.as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!(
        max_extent > 25.0 && max_extent < 55.0,
        "blur extent {max_extent}"
    );
    let ratio = interior_rmse(&restored, &truth) / interior_rmse(&blurred, &truth);
    eprintln!(
        "round trip: blur extent up to {max_extent:.1} px, TV interior RMSE ratio {ratio:.3}"
    );
    assert!(ratio <= 0.42, "TV interior RMSE ratio {ratio}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("report.json")).unwrap())
            .unwrap();
    assert_eq!(report["method"], "tv", "{report}");
    assert_eq!(
        report["motion"]["fits"]["affine"], 30001,
        "PSFs from the simulated PSD stream"
    );
}
