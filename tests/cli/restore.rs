//! Black-box tests of `svdeblur restore` and `svdeblur blur` on a small simulated capture.

use svdeblur::simulate::fixtures::scenes;

use std::process::Command;

use scenes::{interior_rmse, scene, write_capture_files, MODERATE};
use svdeblur::io::formats;
use svdeblur::io::image::{read_image, write_image, ImageLimits, SampleDepth};

fn svdeblur() -> Command {
    Command::new(env!("CARGO_BIN_EXE_svdeblur"))
}

/// `svdeblur restore` on the capture files in `dir` with `args` after the inputs.
fn restore_in(dir: &std::path::Path, args: &[&str]) -> std::process::Output {
    svdeblur()
        .args(["restore", "--image"])
        .arg(dir.join("blurred.png"))
        .arg("--psd")
        .arg(dir.join("psd.csv"))
        .arg("--calibration")
        .arg(dir.join("cal.json"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap()
}

#[test]
fn restore_and_blur_commands_run_end_to_end() {
    let s = scene(128, MODERATE, 0.005, 3);
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name);
    write_capture_files(&s, dir.path()).unwrap();

    for (method, extra) in [
        ("tv", &[][..]),
        ("tv", &["--precondition"][..]),
        ("lr", &[]),
        ("lr-pixel", &[]),
        ("tv-pixel", &[]),
    ] {
        let mut args = vec!["--method", method, "--grid", "7"];
        args.extend_from_slice(extra);
        args.extend(["--out", "restored.png", "--report", "report.json"]);
        let out = restore_in(dir.path(), &args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let restored = read_image(&p("restored.png"), &ImageLimits::default()).unwrap();
        assert_eq!(restored.depth, SampleDepth::U16);
        let ratio =
            interior_rmse(&s, &restored.channels[0]) / interior_rmse(&s, &s.blurred.channels[0]);
        assert!(ratio < 0.8, "{method}: {ratio}");
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p("report.json")).unwrap()).unwrap();
        for field in [
            "timings",
            "psf_memory_bytes",
            "iterations",
            "final_residual",
            "clipped_samples",
            "warnings",
        ] {
            assert!(report.get(field).is_some(), "{method}: {field} missing");
        }
        assert_eq!(report["method"], method);
        assert_eq!(report["preconditioned"], !extra.is_empty(), "{method}");
        assert!(report["final_residual"].as_f64().unwrap() < 0.05);
    }

    // The grid chosen for a PSF tolerance and the hyper-Laplacian prior: what was chosen, its
    // measured interpolation error and the prior's weight in the report and on the terminal.
    let out = restore_in(
        dir.path(),
        &[
            "--psf-tolerance",
            "0.25",
            "--prior",
            "hyper-laplacian",
            "--out",
            "restored.png",
            "--report",
            "report.json",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("chosen for the PSF tolerance 0.25 (met"),
        "{stderr}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("report.json")).unwrap()).unwrap();
    let choice = &report["psf"]["choice"];
    assert!(choice["error"]["max"].as_f64().unwrap() <= 0.25, "{report}");
    assert_eq!(choice["error"]["grid"], report["psf"]["gx"], "{report}");
    assert_eq!(report["prior"], "hyper-laplacian");
    assert_eq!(report["alpha"], 0.7);
    let restored = read_image(&p("restored.png"), &ImageLimits::default()).unwrap();
    let ratio =
        interior_rmse(&s, &restored.channels[0]) / interior_rmse(&s, &s.blurred.channels[0]);
    assert!(ratio < 0.8, "hyper-Laplacian: {ratio}");
    // Refused before any work, naming the flag: both a grid and a tolerance; a prior for RL.
    for args in [
        &["--grid", "5", "--psf-tolerance", "0.2"][..],
        &["--method", "lr", "--prior", "hyper-laplacian"][..],
    ] {
        let mut all = args.to_vec();
        all.extend(["--out", "refused.png"]);
        let out = restore_in(dir.path(), &all);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}");
        let flag = if args[0] == "--grid" {
            "--psf-tolerance"
        } else {
            "--prior"
        };
        assert!(stderr.contains(flag), "{args:?}: {stderr}");
        assert!(!p("refused.png").exists());
    }

    // The forward model alone, from the grid the `psf` command writes.
    formats::write_psf_grid(&s.measured.grid, &p("grid"), Default::default()).unwrap();
    let sharp = svdeblur::io::image::Image::gray(128, 128, s.truth.clone(), SampleDepth::U16);
    write_image(&sharp, &p("sharp.png"), SampleDepth::U16).unwrap();
    let out = svdeblur()
        .args(["blur", "--image"])
        .arg(p("sharp.png"))
        .arg("--psf-grid")
        .arg(p("grid"))
        .arg("--out")
        .arg(p("reblurred.tif"))
        .args(["--depth", "f32"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let reblurred = read_image(&p("reblurred.tif"), &ImageLimits::default()).unwrap();
    assert_eq!(reblurred.depth, SampleDepth::F32);
    // The model reproduces the exact blur in the interior up to noise and edge effects.
    let model_vs_exact = {
        // Away from the edges, where the zero outside the sharp frame does not matter.
        let (w, m) = (128, s.measured.grid.radius() + 1);
        let mut acc = 0.0f64;
        let mut n = 0;
        for y in m..w - m {
            for x in m..w - m {
                let d =
                    (reblurred.channels[0][y * w + x] - s.blurred.channels[0][y * w + x]) as f64;
                acc += d * d;
                n += 1;
            }
        }
        (acc / n as f64).sqrt()
    };
    // The noise (0.005) dominates: the model and the exact blur agree far more closely.
    assert!(model_vs_exact < 0.006, "{model_vs_exact}");

    // A size mismatch is an error naming the image, not a panic.
    let small = svdeblur::io::image::Image::gray(64, 64, vec![0.5; 4096], SampleDepth::U8);
    write_image(&small, &p("small.png"), SampleDepth::U8).unwrap();
    let out = svdeblur()
        .args(["blur", "--image"])
        .arg(p("small.png"))
        .arg("--psf-grid")
        .arg(p("grid"))
        .arg("--out")
        .arg(p("x.png"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("small.png"));
}
