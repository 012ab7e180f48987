//! `svdeblur simulate` as a user runs it: a scene file to an output folder that `svdeblur psf`
//! reads as it is, the tracking study's files, and a bad scene failing with the field named.

use std::process::Command;

const SCENE: &str = r#"
seed = 2
time_steps = 20

[source]
kind = "starfield"
count = 40
spot_sigma_px = 1.0
flux = { distribution = "log_uniform", min = 0.5, max = 5.0 }

[rig]
width = 48
height = 40
exposure_s = 0.2
sample_rate_hz = 1000

[[rig.psd]]
id = "left"
position_px = [10, 10]
active_area_px = 16

[[rig.psd]]
id = "right"
position_px = [38, 30]
active_area_px = 16

[motion]
translation = [{ kind = "constant_velocity", velocity = [10.0, 5.0] }]
rotation_deg = [{ kind = "constant_velocity", velocity = 2.0 }]

[effects.read_noise]
sigma = 0.001
"#;

fn svdeblur(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(args)
        .output()
        .expect("the binary runs")
}

#[test]
fn simulate_writes_what_psf_reads() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene.toml");
    std::fs::write(&scene, SCENE).unwrap();
    let out = dir.path().join("out");
    let run = svdeblur(&[
        "simulate",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    for name in [
        "blurred.png",
        "truth.png",
        "psd.csv",
        "calibration.json",
        "capture.json",
        "manifest.json",
    ] {
        assert!(out.join(name).is_file(), "{name}");
    }
    let p = |name: &str| out.join(name).to_str().unwrap().to_string();
    let psf = svdeblur(&[
        "psf",
        "--psd",
        &p("psd.csv"),
        "--calibration",
        &p("calibration.json"),
        "--capture",
        &p("capture.json"),
        "--image",
        &p("blurred.png"),
        "--grid",
        "3",
        "--out",
        &p("psf"),
    ]);
    assert!(
        psf.status.success(),
        "{}",
        String::from_utf8_lossy(&psf.stderr)
    );
    assert!(out.join("psf/psf_grid.npy").is_file());
}

#[test]
fn tracking_study_writes_its_table_paths_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let run = svdeblur(&["simulate", "tracking-study", "--out", out]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let table = std::fs::read_to_string(dir.path().join("tracking_study.csv")).unwrap();
    assert_eq!(
        table.lines().count(),
        42,
        "header, 0..10 % in 0.5 % steps and 11..30 % in 1 % steps"
    );
    assert!(table.starts_with("background_pct,rms_error_um,max_error_um,mean_scale,predicted_scale,rms_error_compensated_um,max_error_compensated_um,estimated_pct\n"));
    // At 30 % the compensated error is a hundredth of the uncompensated one, or less.
    let last: Vec<f64> = table
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(last[0], 30.0);
    assert!(last[5] * 100.0 < last[1], "{last:?}");
    let paths = std::fs::read_to_string(dir.path().join("tracking_paths.csv")).unwrap();
    assert!(paths.starts_with("sample,true_x_um,true_y_um,x_0pct_um"));
    assert!(paths
        .lines()
        .next()
        .unwrap()
        .ends_with("x_30pct_compensated_um,y_30pct_compensated_um"));
    let png = std::fs::read(dir.path().join("tracking_study.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG"));
}

#[test]
fn a_bad_scene_fails_naming_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("bad.toml");
    std::fs::write(&scene, SCENE.replace("sigma = 0.001", "sigma = -0.5")).unwrap();
    let run = svdeblur(&[
        "simulate",
        scene.to_str().unwrap(),
        "--out",
        dir.path().join("out").to_str().unwrap(),
    ]);
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("effects.read_noise.sigma"),
        "{err}"
    );
    let missing = svdeblur(&["simulate", "--out", "x"]);
    assert!(!missing.status.success(), "SCENE is required");
}
