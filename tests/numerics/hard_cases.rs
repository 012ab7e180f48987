//! The hard cases that concern the sensor -> motion -> PSF stages. Each asserts a
//! finite result within a stated bound or a clear error; the case number is in the test name
//! and the README says what each protects against.

use svdeblur::simulate::fixtures::rig;

use svdeblur::geometry::Affine;
use svdeblur::io::formats::{parse_calibration, read_psd_csv, Capture};
use svdeblur::motion::{Composition, FitKind, MotionModel, Trajectory};
use svdeblur::pipeline::{compute_psf, Measurements, PsfOptions, PsfStage};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::sensor::PsdStream;

fn psf(r: &rig::Rig, stream: PsdStream, options: PsfOptions) -> svdeblur::Result<PsfStage> {
    let m = Measurements {
        stream,
        calibration: r.calibration.clone(),
        capture: Capture::default(),
        window_tolerance_s: None,
    };
    compute_psf(
        &m,
        r.width,
        r.height,
        &options,
        &NoProgress,
        &CancelFlag::new(),
    )
}

/// Largest L1 difference between two grids' kernels of the same geometry.
fn max_l1(a: &PsfStage, b: &PsfStage) -> f64 {
    assert_eq!(
        (a.grid.k, a.grid.kernels.len()),
        (b.grid.k, b.grid.kernels.len())
    );
    let kk = a.grid.k * a.grid.k;
    a.grid
        .kernels
        .chunks(kk)
        .zip(b.grid.kernels.chunks(kk))
        .map(|(x, y)| {
            x.iter()
                .zip(y)
                .map(|(p, q)| (p - q).abs() as f64)
                .sum::<f64>()
        })
        .fold(0.0, f64::max)
}

fn wobble(s: f64) -> Affine {
    Affine::similarity_about(
        [128.0, 96.0],
        0.04 * s,
        1.0,
        [18.0 * s, 6.0 * (7.0 * s).sin()],
    )
}

#[test]
fn case_02_nearly_collinear_psds_fall_back_and_warn() {
    let r = rig::rig_with_features(
        256,
        192,
        vec![[40.0, 40.0], [128.0, 96.0 + 1e-5], [216.0, 152.0]],
    );
    let (stream, truth) = r.stream(0.3, 5000.0, wobble);
    let stage = psf(
        &r,
        stream,
        PsfOptions {
            grid: 5,
            ..Default::default()
        },
    )
    .unwrap();
    let report = &stage.trajectory.report;
    assert_eq!(report.ill_conditioned, report.instants);
    assert_eq!(
        report.fits.get(&FitKind::Similarity),
        Some(&report.instants)
    );
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.contains("nearly collinear")),
        "{:?}",
        report.warnings
    );
    // The similarity fallback is exact for this (similarity) motion.
    let err = stage
        .trajectory
        .transforms
        .last()
        .unwrap()
        .max_distance_on_rect(truth.last().unwrap(), 256.0, 192.0);
    assert!(err < 1e-3, "{err}");
    rig::assert_normalised(&stage.grid);
}

#[test]
fn case_02_coincident_psd_positions_are_a_clear_error() {
    let r = rig::rig_with_features(256, 192, vec![[40.0, 40.0], [40.0, 40.0], [216.0, 152.0]]);
    let (stream, _) = r.stream(0.1, 5000.0, wobble);
    let e = psf(&r, stream, PsfOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("same position") && e.contains("coincident"),
        "{e}"
    );
}

#[test]
fn case_03_all_psds_invalid_for_a_burst_and_one_for_most_of_the_exposure() {
    let r = rig::rig(256, 192);
    let (mut stream, _) = r.stream(0.5, 6000.0, wobble);
    let (clean, _) = r.stream(0.5, 6000.0, wobble);
    let n = stream.len();
    for ch in &mut stream.channels {
        ch.sum.as_mut().unwrap()[n / 2..n / 2 + 300]
            .iter_mut()
            .for_each(|v| *v = 0.7);
    }
    stream.channels[0].sum.as_mut().unwrap()[100..n - 100]
        .iter_mut()
        .for_each(|v| *v = 0.3);
    let options = PsfOptions {
        grid: 5,
        ..Default::default()
    };
    let stage = psf(&r, stream, options).unwrap();
    let reference = psf(&r, clean, options).unwrap();
    rig::assert_normalised(&stage.grid);
    let report = &stage.trajectory.report;
    assert_eq!(report.interpolated, 300);
    assert!(report.fits[&FitKind::Similarity] > n / 2);
    // The burst is 5 % of a smooth exposure: interpolating across it keeps every PSF close.
    let l1 = max_l1(&stage, &reference);
    assert!(l1 < 0.1, "L1 difference to the PSFs from clean data: {l1}");
}

#[test]
fn case_04_a_feature_crossing_a_psd_is_rejected_and_does_not_tear_the_psf() {
    let r = rig::rig(256, 192);
    let (clean, truth) = r.stream(0.5, 6000.0, wobble);
    let n = clean.len();
    // PSD p1's reading slides from its feature to another one about 190 px away (9.5 V at
    // 20 px/V, nearly the sensor's half-size), quickly or slowly, with the sum staying valid.
    for slide in [150, 1500] {
        let mut stream = clean.clone();
        let (a, b) = (n / 3, n / 3 + slide);
        for j in a..n {
            let w = ((j - a) as f64 / (b - a) as f64).min(1.0);
            stream.channels[1].x[j] -= 9.0 * w;
            stream.channels[1].y[j] += 3.0 * w;
        }
        for composition in [Composition::Direct, Composition::Recursive] {
            let options = PsfOptions {
                grid: 5,
                composition,
                ..Default::default()
            };
            let stage = psf(&r, stream.clone(), options).unwrap();
            let reference = psf(&r, clean.clone(), options).unwrap();
            rig::assert_normalised(&stage.grid);
            let report = &stage.trajectory.report;
            let rejected = report.outliers.get("p1").copied().unwrap_or(0);
            let others: usize = report
                .outliers
                .iter()
                .filter(|(id, _)| *id != "p1")
                .map(|(_, c)| c)
                .sum();
            let err = stage
                .trajectory
                .transforms
                .last()
                .unwrap()
                .max_distance_on_rect(truth.last().unwrap(), 256.0, 192.0);
            let l1 = max_l1(&stage, &reference);
            eprintln!("slide over {slide} samples, {composition:?}: rejected {rejected} of {} moved samples (others {others}), end error {err:.3} px, PSF L1 {l1:.4}", n - a);
            // The whole slide and what follows is rejected (bar the first samples within noise).
            assert!(
                rejected + 5 >= n - a && rejected <= n - a,
                "rejected {rejected}"
            );
            assert_eq!(others, 0);
            assert!(report
                .warnings
                .iter()
                .any(|w| w.contains("PSD 'p1'") && w.contains("crossing")));
            // Direct: exact once the PSD is rejected. Recursive keeps what the steps absorbed
            // before detection (sub-pixel); a torn PSF would differ by an L1 near 2.
            let (max_err, max_l1) = match composition {
                Composition::Direct => (0.05, 0.02),
                Composition::Recursive => (0.5, 0.5),
            };
            assert!(err < max_err, "end-of-exposure error {err} px");
            assert!(l1 < max_l1, "L1 difference to the clean PSFs {l1}");
        }
    }
}

#[test]
fn case_05_zero_motion_gives_a_delta() {
    let r = rig::rig(64, 48);
    let (stream, _) = r.stream(0.2, 15000.0, |_| Affine::IDENTITY);
    let stage = psf(&r, stream, PsfOptions::default()).unwrap();
    let g = &stage.grid;
    assert_eq!(g.k, 3);
    for kernel in g.kernels.chunks(9) {
        assert_eq!(kernel[4], 1.0);
        assert_eq!(kernel.iter().sum::<f32>(), 1.0);
    }
}

/// Max corner error over the exposure of a recursive composition of `steps` exact step maps,
/// evaluated in f64 (our arithmetic) and in f32.
fn recursive_drift(steps: &[Affine], truth: &[Affine], w: f64, h: f64) -> (f64, f64) {
    let mut m64 = Affine::IDENTITY;
    let mut m32 = [1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0];
    let (mut e64, mut e32) = (0.0f64, 0.0f64);
    for (s, t) in steps.iter().zip(&truth[1..]) {
        m64 = s.compose(&m64);
        let q = [
            s.a as f32, s.b as f32, s.c as f32, s.d as f32, s.e as f32, s.f as f32,
        ];
        m32 = [
            q[0] * m32[0] + q[1] * m32[3],
            q[0] * m32[1] + q[1] * m32[4],
            q[0] * m32[2] + q[1] * m32[5] + q[2],
            q[3] * m32[0] + q[4] * m32[3],
            q[3] * m32[1] + q[4] * m32[4],
            q[3] * m32[2] + q[4] * m32[5] + q[5],
        ];
        let as64 = Affine {
            a: m32[0] as f64,
            b: m32[1] as f64,
            c: m32[2] as f64,
            d: m32[3] as f64,
            e: m32[4] as f64,
            f: m32[5] as f64,
        };
        e64 = e64.max(m64.max_distance_on_rect(t, w, h));
        e32 = e32.max(as64.max_distance_on_rect(t, w, h));
    }
    (e64, e32)
}

#[test]
fn case_09_a_30000_step_recursive_composition_drifts_little_in_f64_and_visibly_in_f32() {
    let r = rig::rig(512, 512);
    let motion = |s: f64| {
        Affine::similarity_about(
            [256.0, 256.0],
            0.05 * (4.0 * s).sin(),
            1.0,
            [40.0 * s, 15.0 * (3.0 * s).sin()],
        )
    };
    let (stream, truth) = r.stream(2.0, 15_000.0, motion);
    let traj = Trajectory::from_stream(
        &stream,
        &r.calibration,
        None,
        MotionModel::Affine,
        Composition::Recursive,
    )
    .unwrap();
    let ours = traj
        .transforms
        .iter()
        .zip(&truth)
        .map(|(m, t)| m.max_distance_on_rect(t, 512.0, 512.0))
        .fold(0.0, f64::max);
    let steps: Vec<Affine> = truth
        .windows(2)
        .map(|w| w[1].compose(&w[0].inverse().unwrap()))
        .collect();
    let (e64, e32) = recursive_drift(&steps, &truth, 512.0, 512.0);
    eprintln!("30,000-step composition drift: pipeline (f64) {ours:.2e} px, f64 {e64:.2e} px, f32 {e32:.2e} px");
    // Stated bounds: f64 composition stays below 1e-6 px; f32 would drift by more than
    // 1e-3 px, which is why every transform is kept in f64.
    assert!(ours < 1e-6 && e64 < 1e-6, "f64 drift {ours}, {e64}");
    assert!(e32 > 1e-3 && e32 < 5.0, "f32 drift {e32}");
}

#[test]
fn case_10_non_finite_values_in_the_stream_or_calibration_are_named() {
    let r = rig::rig(64, 48);
    let csv = "t,p0.x,p0.y,p1.x,p1.y,p2.x,p2.y\n0,0,0,0,0,0,0\n0.001,0,NaN,0,0,0,0\n";
    let e = read_psd_csv(csv.as_bytes(), "psd.csv", &r.calibration)
        .unwrap_err()
        .to_string();
    assert_eq!(e, "psd.csv: line 3, column 'p0.y': non-finite value 'NaN'");
    let csv = "t,p0.x,p0.y,p1.x,p1.y,p2.x,p2.y\n0,0,0,0,0,0,0\ninf,0,0,0,0,0,0\n";
    let e = read_psd_csv(csv.as_bytes(), "psd.csv", &r.calibration)
        .unwrap_err()
        .to_string();
    assert!(e.contains("line 3, column 't': non-finite"), "{e}");
    let cal = r#"{"image": {"width": 64, "height": 48}, "psds": [{"id": "a", "scale_px_per_v": 1e999, "theta_rad": 0, "center_px": [1, 2]}]}"#;
    let e = parse_calibration(cal, "cal.json").unwrap_err().to_string();
    assert!(
        e.starts_with("cal.json: line 1, column") && e.contains("out of range"),
        "{e}"
    );
    // Electrode currents summing to zero give a non-finite position: an invalid sample.
    let cal = r#"{"image": {"width": 64, "height": 48}, "psds": [{"id": "a", "scale_px_per_v": 20, "theta_rad": 0, "center_px": [30, 20], "L_mm": 4}]}"#;
    let cal = parse_calibration(cal, "cal.json").unwrap();
    let csv = "t,a.i1,a.i2,a.i3,a.i4\n0,1,1,1,1\n0.001,0,0,1,1\n0.002,1.2,0.8,1,1\n";
    let stream = read_psd_csv(csv.as_bytes(), "psd.csv", &cal).unwrap();
    assert!(stream.channels[0].x[1].is_nan());
    let validity = stream.validity(&cal);
    assert_eq!(validity.valid[0], vec![true, false, true]);
    assert!(
        (stream.channels[0].x[2] - 2.0).abs() < 1e-12,
        "0.2 of half the range: 2 V"
    );
}

#[test]
fn case_11_tiny_odd_and_one_pixel_wide_frames_get_normalised_psfs() {
    for (w, h) in [(1, 40), (40, 1), (7, 5), (3, 3)] {
        let r = rig::rig_with_features(w, h, vec![[0.0, 0.0], [30.0, 2.0], [5.0, 25.0]]);
        let (stream, _) = r.stream(0.2, 5000.0, |s| Affine::translation(20.0 * s, 10.0 * s));
        let stage = psf(&r, stream, PsfOptions::default()).unwrap();
        assert_eq!(stage.grid.gx(), w.min(15));
        assert_eq!(stage.grid.gy(), h.min(15));
        assert!(stage.grid.k > w.max(h), "the PSF is larger than the frame");
        rig::assert_normalised(&stage.grid);
    }
}

#[test]
fn case_12_gaps_and_other_sample_rates_give_the_same_psfs() {
    let r = rig::rig(256, 192);
    let options = PsfOptions {
        grid: 5,
        ..Default::default()
    };
    let reference = psf(&r, r.stream(0.5, 15_000.0, wobble).0, options).unwrap();
    for rate in [1_000.0, 100_000.0] {
        let stage = psf(&r, r.stream(0.5, rate, wobble).0, options).unwrap();
        let l1 = max_l1(&stage, &reference);
        assert!(l1 < 0.05, "{rate} Hz: L1 difference {l1}");
    }
    // A 50 ms hole in the stream: the motion is interpolated across it.
    let (mut stream, _) = r.stream(0.5, 15_000.0, wobble);
    let keep: Vec<usize> = (0..stream.len())
        .filter(|&j| !(3000..3750).contains(&j))
        .collect();
    stream.t = keep.iter().map(|&j| stream.t[j]).collect();
    for ch in &mut stream.channels {
        ch.x = keep.iter().map(|&j| ch.x[j]).collect();
        ch.y = keep.iter().map(|&j| ch.y[j]).collect();
        ch.sum = ch
            .sum
            .as_ref()
            .map(|s| keep.iter().map(|&j| s[j]).collect());
    }
    let stage = psf(&r, stream, options).unwrap();
    rig::assert_normalised(&stage.grid);
    let l1 = max_l1(&stage, &reference);
    assert!(l1 < 0.1, "gap: L1 difference {l1}");
}

/// Simulates an example scene and computes its PSF grid through the binary; returns the
/// simulator's manifest and `psf_grid.json`.
fn simulate_and_psf(scene: &str) -> (serde_json::Value, serde_json::Value, svdeblur::psf::PsfGrid) {
    let dir = tempfile::tempdir().unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let run = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_svdeblur"))
            .args(args)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let scene = root.join("examples/scenes").join(scene);
    run(&["simulate", scene.to_str().unwrap(), "--out", "sim"]);
    run(&[
        "psf",
        "--psd",
        "sim/psd.csv",
        "--calibration",
        "sim/calibration.json",
        "--capture",
        "sim/capture.json",
        "--out",
        "psf",
    ]);
    let json = |p: &str| {
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(p)).unwrap()).unwrap()
    };
    let (grid, _) = svdeblur::io::formats::read_psf_grid(&dir.path().join("psf")).unwrap();
    (json("sim/manifest.json"), json("psf/psf_grid.json"), grid)
}

fn max_extent(manifest: &serde_json::Value) -> f64 {
    manifest["blur_extent"]["extent_px"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap())
        .map(|v| v.as_f64().unwrap())
        .fold(0.0, f64::max)
}

#[test]
fn case_03_cli_a_psd_dropout_burst_scene_is_interpolated_into_normalised_psfs() {
    let (manifest, meta, grid) = simulate_and_psf("dropout_burst.toml");
    let invalid: u64 = meta["motion"]["validity"]["invalid"]
        .as_object()
        .unwrap()
        .values()
        .flat_map(|m| m.as_object().unwrap().values())
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert!(invalid > 1000, "{}", meta["motion"]);
    for kernel in grid.kernels.chunks(grid.k * grid.k) {
        let s: f64 = kernel.iter().map(|&v| v as f64).sum();
        assert!(kernel.iter().all(|v| v.is_finite()) && (s - 1.0).abs() < 1e-5);
    }
    // The jolt happens while the spots are off the sensors: the motion there is unknown and
    // interpolated, so the PSFs are normalised and no wider than the true blur, never torn.
    assert!(
        meta["motion"]["interpolated"].as_u64().unwrap() > 0,
        "{}",
        meta["motion"]
    );
    let (truth, measured) = (
        max_extent(&manifest),
        meta["summary"]["max_extent_px"].as_f64().unwrap(),
    );
    assert!(
        measured > 1.0 && measured <= truth + 2.0,
        "extent {measured} vs true {truth}"
    );
}

#[test]
fn case_04_cli_the_crossing_feature_scene_is_detected_and_keeps_the_true_extent() {
    let (manifest, meta, _) = simulate_and_psf("crossing_feature.toml");
    let rejected = meta["motion"]["outliers"]["p1"].as_u64().unwrap_or(0);
    assert!(rejected > 1000, "{}", meta["motion"]);
    assert!(meta["motion"]["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .any(|w| w.as_str().unwrap().contains("crossing")));
    let (truth, measured) = (
        max_extent(&manifest),
        meta["summary"]["max_extent_px"].as_f64().unwrap(),
    );
    assert!(
        (measured - truth).abs() < 0.1 * truth + 2.0,
        "extent {measured} vs true {truth}"
    );
}
