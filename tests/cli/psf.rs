//! `svdeblur psf` end to end through the binary: the files it writes, and the errors it gives
//! for bad input (non-zero exit, message naming the file, line or PSD).

use svdeblur::simulate::fixtures::rig;

use std::path::Path;
use std::process::Command;

use svdeblur::geometry::Affine;
use svdeblur::io::formats::{calibration_to_json, read_psf_grid, write_psd_csv};
use svdeblur::io::image::{write_image, Image, SampleDepth};

fn write_inputs(dir: &Path) -> rig::Rig {
    let r = rig::rig(160, 120);
    let (stream, _) = r.stream(0.2, 5000.0, |s| {
        Affine::similarity_about([80.0, 60.0], 0.1 * s, 1.0, [12.0 * s, -5.0 * s])
    });
    write_psd_csv(&stream, std::fs::File::create(dir.join("psd.csv")).unwrap()).unwrap();
    std::fs::write(dir.join("cal.json"), calibration_to_json(&r.calibration)).unwrap();
    std::fs::write(
        dir.join("capture.json"),
        r#"{"exposure_start_s": 0.01, "exposure_end_s": 0.19}"#,
    )
    .unwrap();
    let img = Image::gray(
        160,
        120,
        (0..160 * 120).map(|i| (i % 160) as f32 / 160.0).collect(),
        SampleDepth::U8,
    );
    write_image(&img, &dir.join("blurred.png"), SampleDepth::U8).unwrap();
    r
}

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

#[test]
fn psf_writes_the_grid_its_metadata_and_the_overlay() {
    let dir = tempfile::tempdir().unwrap();
    write_inputs(dir.path());
    let (ok, stderr) = svdeblur(
        &[
            "psf",
            "--psd",
            "psd.csv",
            "--calibration",
            "cal.json",
            "--capture",
            "capture.json",
            "--grid",
            "4",
            "--image",
            "blurred.png",
            "--out",
            "out",
        ],
        dir.path(),
    );
    assert!(ok, "{stderr}");
    let (grid, meta) = read_psf_grid(&dir.path().join("out")).unwrap();
    assert_eq!((grid.gx(), grid.gy()), (4, 4));
    assert_eq!(grid.grid_x, vec![0.0, 53.0, 106.0, 159.0]);
    assert_eq!(grid.grid_y.len(), 4);
    assert!(grid.k % 2 == 1 && grid.k >= 25);
    for i in 0..16 {
        let s: f32 = grid.kernels[i * grid.k * grid.k..(i + 1) * grid.k * grid.k]
            .iter()
            .sum();
        assert!((s - 1.0).abs() < 1e-4);
    }
    assert_eq!(meta.extra["motion"]["model"], "affine");
    assert_eq!(meta.extra["motion"]["composition"], "direct");
    assert_eq!(meta.extra["motion"]["window_s"][0], 0.01);
    assert!(
        meta.extra["calibration"]["psds"][0]["scale_px_per_v"]
            .as_f64()
            .unwrap()
            > 19.9
    );
    assert!(
        meta.extra["summary"]["memory_bytes"].as_u64().unwrap()
            == (16 * grid.k * grid.k * 4) as u64
    );
    let overlay = svdeblur::io::image::read_image(
        &dir.path().join("out/psf_overlay.png"),
        &Default::default(),
    )
    .unwrap();
    assert_eq!(
        (overlay.width, overlay.height, overlay.channels.len()),
        (160, 120, 3)
    );
    assert!(stderr.contains("PSF grid 4 x 4"), "{stderr}");
}

fn psf_error(dir: &Path) -> String {
    let (ok, stderr) = svdeblur(
        &[
            "psf",
            "--psd",
            "psd.csv",
            "--calibration",
            "cal.json",
            "--out",
            "out",
        ],
        dir,
    );
    assert!(!ok, "expected failure");
    stderr
}

fn edit_csv(dir: &Path, f: impl Fn(&str) -> String) {
    let text = std::fs::read_to_string(dir.join("psd.csv")).unwrap();
    std::fs::write(dir.join("psd.csv"), f(&text)).unwrap();
}

#[test]
fn a_missing_column_is_named() {
    let dir = tempfile::tempdir().unwrap();
    write_inputs(dir.path());
    edit_csv(dir.path(), |t| {
        t.lines()
            .map(|l| {
                let cells: Vec<&str> = l.split(',').collect();
                // Drop p1.y (column 5: t, p0.x, p0.y, p0.sum, p1.x, p1.y, ...).
                cells
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i != 5)
                    .map(|(_, c)| *c)
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .collect::<Vec<_>>()
            .join("\n")
    });
    let e = psf_error(dir.path());
    assert!(
        e.contains("psd.csv") && e.contains("PSD 'p1' has p1.x but no p1.y"),
        "{e}"
    );
}

#[test]
fn a_bad_number_is_named_with_its_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    write_inputs(dir.path());
    edit_csv(dir.path(), |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        let mut cells: Vec<String> = lines[6].split(',').map(String::from).collect();
        cells[2] = "1.2.3".into();
        lines[6] = cells.join(",");
        lines.join("\n")
    });
    let e = psf_error(dir.path());
    assert!(
        e.contains("psd.csv: line 7, column 'p0.y': cannot parse '1.2.3'"),
        "{e}"
    );
}

#[test]
fn unknown_psd_ids_and_bad_timestamps_are_named() {
    let dir = tempfile::tempdir().unwrap();
    write_inputs(dir.path());
    edit_csv(dir.path(), |t| {
        t.replacen("p2.x,p2.y,p2.sum", "zz.x,zz.y,zz.sum", 1)
    });
    let e = psf_error(dir.path());
    assert!(e.contains("[\"zz\"] are not in the calibration"), "{e}");

    write_inputs(dir.path());
    edit_csv(dir.path(), |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        lines[10] = lines[9].clone();
        lines.join("\n")
    });
    let e = psf_error(dir.path());
    assert!(
        e.contains("line 11, column 't'") && e.contains("does not increase"),
        "{e}"
    );
}

#[test]
fn a_degenerate_calibration_names_the_psd() {
    let dir = tempfile::tempdir().unwrap();
    write_inputs(dir.path());
    let cal = r#"{"image": {"width": 160, "height": 120}, "psds": [
        {"id": "p0", "pairs": [{"volts": [1, 1], "px": [10, 10]}, {"volts": [2, 1], "px": [30, 10]}]},
        {"id": "p1", "pairs": [{"volts": [1, 1], "px": [10, 10]}, {"volts": [1, 1], "px": [10, 10]}]},
        {"id": "p2", "scale_px_per_v": 20, "theta_rad": 0, "center_px": [60, 100]}]}"#;
    std::fs::write(dir.path().join("cal.json"), cal).unwrap();
    let e = psf_error(dir.path());
    assert!(
        e.contains("calibration of PSD 'p1'") && e.contains("coincide"),
        "{e}"
    );
    std::fs::write(
        dir.path().join("cal.json"),
        "{\"image\": {\"width\": 160}, \"psds\": []}",
    )
    .unwrap();
    let e = psf_error(dir.path());
    assert!(
        e.contains("cal.json: line 1") && e.contains("height"),
        "{e}"
    );
}
