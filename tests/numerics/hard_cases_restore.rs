//! The hard cases that concern the restoration stage (operator, TV with CG,
//! Richardson-Lucy) and the image files the CLI reads. Each asserts a finite result within a
//! stated bound or a clear error; the case number is in the test name and the README says what
//! each protects against.

use svdeblur::simulate::fixtures::rig;
use svdeblur::simulate::fixtures::scenes;

use std::process::Command;
use svdeblur::accuracy::metrics::rmse;

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use svdeblur::geometry::Affine;
use svdeblur::io::formats;
use svdeblur::io::image::{read_image, write_image, Image, ImageLimits, SampleDepth};
use svdeblur::motion::Trajectory;
use svdeblur::pipeline::{
    restore, Method, Prior, PsfStage, Restoration, RestoreOptions, GRID_DWELL_TOLERANCE_PX,
};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::psf::PsfGrid;

/// A solver of the hard cases: a method with, for the TV methods, its prior.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Case {
    method: Method,
    prior: Prior,
}

impl From<Method> for Case {
    fn from(method: Method) -> Self {
        Case {
            method,
            prior: Prior::Tv,
        }
    }
}

impl Case {
    fn is_tv(self) -> bool {
        self.method.is_tv()
    }
}

/// Every method, and the TV methods with the hyper-Laplacian prior too.
const METHODS: [Case; 6] = [
    Case {
        method: Method::Tv,
        prior: Prior::Tv,
    },
    Case {
        method: Method::Lr,
        prior: Prior::Tv,
    },
    Case {
        method: Method::LrPixel,
        prior: Prior::Tv,
    },
    Case {
        method: Method::TvPixel,
        prior: Prior::Tv,
    },
    Case {
        method: Method::Tv,
        prior: Prior::HyperLaplacian,
    },
    Case {
        method: Method::TvPixel,
        prior: Prior::HyperLaplacian,
    },
];

/// The PSF stage of known motion `motion(s)`, s in [0, 1], on a `w` x `h` frame.
fn stage_of(w: usize, h: usize, grid: usize, motion: impl Fn(f64) -> Affine) -> PsfStage {
    let t: Vec<f64> = (0..=200).map(|j| j as f64 / 200.0).collect();
    let maps = t.iter().map(|&s| motion(s)).collect();
    let trajectory = Trajectory::from_transforms(t, maps);
    let dwell = trajectory.dwell_points(w as f64, h as f64, GRID_DWELL_TOLERANCE_PX);
    let grid = PsfGrid::from_dwell(&dwell, w, h, grid, grid);
    PsfStage::new(trajectory, dwell, grid, 0.0)
}

fn run(image: &Image, stage: &PsfStage, options: RestoreOptions) -> Restoration {
    let r = restore(image, stage, &options, &NoProgress, &CancelFlag::new())
        .unwrap_or_else(|e| panic!("{:?}: {e}", options.method));
    for plane in &r.image.channels {
        assert!(
            plane.iter().all(|v| v.is_finite()),
            "{:?}: non-finite",
            options.method
        );
    }
    assert!(r.report.final_residual.is_finite());
    r
}

fn with(case: impl Into<Case>) -> RestoreOptions {
    let case = case.into();
    RestoreOptions {
        method: case.method,
        prior: case.prior,
        iterations: Some(if case.is_tv() { 3 } else { 10 }),
        ..RestoreOptions::default()
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A smooth pattern with edges in [0.2, 0.8].
fn pattern(w: usize, h: usize) -> Vec<f32> {
    (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let block = if (x / 16.0) as usize % 2 == (y / 12.0) as usize % 2 {
                0.15
            } else {
                -0.15
            };
            0.5 + block + 0.1 * (x / 9.0).sin() * (y / 7.0).cos()
        })
        .collect()
}

fn noisy(z: &[f32], sigma: f64, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = Normal::new(0.0, sigma).unwrap();
    z.iter().map(|v| v + n.sample(&mut rng) as f32).collect()
}

/// `H u` of the stage's own operator (frame boundary).
fn blur(stage: &PsfStage, u: &[f32]) -> Vec<f32> {
    use svdeblur::operator::{Boundary, LinearOperator, SvConv};
    let op = SvConv::new(&stage.grid, Boundary::Frame);
    let mut z = vec![0.0; op.range_len()];
    op.apply(u, &mut z);
    z
}

fn rotation(w: usize, h: usize, angle: f64, shift: [f64; 2]) -> impl Fn(f64) -> Affine {
    let c = [(w - 1) as f64 / 2.0, (h - 1) as f64 / 2.0];
    move |s| Affine::similarity_about(c, angle * s, 1.0, [shift[0] * s, shift[1] * s])
}

#[test]
fn case_01_blur_over_100_px_at_the_corners_is_finite_and_tv_beats_the_blurred_frame() {
    let m = scenes::Motion {
        shift: 12.0,
        angle: 0.8,
    };
    let s = scenes::scene(192, m, 0.005, 11);
    // A 13 x 13 grid: the bilinear interpolation between grid PSFs of a 0.8 rad rotation is
    // too coarse below it for TV solved to convergence, which fits the interpolation error
    // (5 x 5: RMSE 0.21 -> 0.23; 9 x 9: 0.21 -> 0.18, a ratio of 0.86).
    let stage = PsfStage {
        grid: PsfGrid::from_dwell(&s.reference.dwell, 192, 192, 13, 13),
        ..s.reference.clone()
    };
    assert!(stage.grid.k > 201, "kernel {}", stage.grid.k);
    let r = run(&s.blurred, &stage, with(Method::Tv));
    let (before, after) = (
        scenes::interior_rmse(&s, &s.blurred.channels[0]),
        scenes::interior_rmse(&s, &r.image.channels[0]),
    );
    eprintln!("kernel {} px: RMSE {before:.4} -> {after:.4}", stage.grid.k);
    assert!(after < 0.8 * before, "{before} -> {after}");
}

#[test]
fn case_05_zero_motion_every_restoration_returns_the_input_up_to_noise() {
    let (w, h) = (64, 48);
    let stage = stage_of(w, h, 15, |_| Affine::IDENTITY);
    let clean = pattern(w, h);
    let sigma = 0.01;
    let z = Image::gray(w, h, noisy(&clean, sigma, 5), SampleDepth::F32);
    for method in METHODS {
        let r = run(&z, &stage, with(method));
        let u = &r.image.channels[0];
        let (to_input, to_clean) = (rmse(u, &z.channels[0]), rmse(u, &clean));
        eprintln!("{method:?}: RMSE to input {to_input:.2e}, to clean {to_clean:.2e}");
        match method.is_tv() {
            // TV may only remove noise: it stays within the noise level of the input and
            // no farther from the clean frame than the input is.
            true => {
                assert!(to_input <= sigma, "{to_input}");
                assert!(to_clean <= sigma, "{to_clean}");
            }
            // RL with a delta PSF is the identity: the ratio z / u is 1 after one step.
            false => assert!(max_abs_diff(u, &z.channels[0]) <= 1e-5, "{method:?}"),
        }
    }
}

#[test]
fn case_06_black_saturated_and_full_range_frames_stay_in_range() {
    let (w, h) = (48, 40);
    let stage = stage_of(w, h, 5, rotation(w, h, 0.1, [6.0, 3.0]));
    for (name, value) in [("black", 0.0f32), ("saturated", 1.0)] {
        let z = Image::gray(w, h, vec![value; w * h], SampleDepth::U16);
        for method in METHODS {
            let r = run(&z, &stage, with(method));
            let d = r.image.channels[0]
                .iter()
                .map(|v| (v - value).abs())
                .fold(0.0, f32::max);
            // Eq. (15) interpolates the weights, not the PSFs: H 1 = 1 only up to the
            // interpolation error (1.7e-3 on this motion), and u = 1 +- that fits z = 1.
            assert!(d <= 5e-3, "{name} {method:?}: off by {d}");
        }
    }
    // Full-range 16-bit: blocks at 0 and 65535 blurred by the model.
    let sharp: Vec<f32> = pattern(w, h)
        .iter()
        .map(|&v| if v > 0.5 { 1.0 } else { 0.0 })
        .collect();
    let z = blur(&stage, &sharp);
    let z = Image::gray(
        w,
        h,
        z.iter().map(|v| (v * 65535.0).round() / 65535.0).collect(),
        SampleDepth::U16,
    );
    let m = stage.grid.radius() + 1;
    let before = rmse(
        &interior(&z.channels[0], w, h, m),
        &interior(&sharp, w, h, m),
    );
    for method in METHODS {
        let r = run(&z, &stage, with(method));
        let u = interior(&r.image.channels[0], w, h, m);
        let (lo, hi) = u
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        let after = rmse(&u, &interior(&sharp, w, h, m));
        eprintln!("full range {method:?}: interior [{lo}, {hi}], RMSE {before:.4} -> {after:.4}");
        // Away from the frame edge (where a pixel keeps little of its light in the frame and
        // RL overshoots up to 2), within half the range beyond [0, 1] (RL's edge overshoot
        // after 10 iterations: 1.36), and sharper.
        assert!(lo >= -0.5 && hi <= 1.5, "{method:?}: [{lo}, {hi}]");
        assert!(after < before, "{method:?}: {before} -> {after}");
    }
}

/// The `w` x `h` image `u` without a margin of `m` pixels.
fn interior(u: &[f32], w: usize, h: usize, m: usize) -> Vec<f32> {
    (m..h - m)
        .flat_map(|y| u[y * w + m..y * w + w - m].iter().copied())
        .collect()
}

#[test]
fn case_06_a_single_star_on_black_keeps_its_flux_and_rl_zeros_stay_zero() {
    let (w, h) = (48, 40);
    let stage = stage_of(w, h, 5, rotation(w, h, 0.05, [7.0, 2.0]));
    let mut sharp = vec![0.0f32; w * h];
    sharp[20 * w + 24] = 1.0;
    let z = Image::gray(w, h, blur(&stage, &sharp), SampleDepth::F32);
    let blurred_peak = z.channels[0].iter().copied().fold(0.0, f32::max);
    for method in METHODS {
        let r = run(&z, &stage, with(method));
        let u = &r.image.channels[0];
        let flux: f32 = u.iter().sum();
        let peak = u.iter().copied().fold(0.0, f32::max);
        eprintln!("{method:?}: flux {flux:.4}, peak {blurred_peak:.4} -> {peak:.4}");
        // RL keeps the flux exactly; the TV family only up to what a few reweighting steps of
        // a few CG iterations settle, cropped from the enlarged domain (after 3 steps TV keeps
        // 96 % of it, the hyper-Laplacian prior 106 %).
        let tolerance = if method.is_tv() { 0.07 } else { 1e-3 };
        assert!((flux - 1.0).abs() < tolerance, "{method:?}: flux {flux}");
        assert!(peak > 1.5 * blurred_peak, "{method:?}: peak {peak}");
        if !method.is_tv() {
            // RL is multiplicative: pixels whose light cannot reach the star stay exactly 0.
            assert!(u.iter().all(|&v| v >= 0.0));
            assert_eq!(u[0], 0.0, "{method:?}");
        }
    }
}

#[test]
fn case_06_float_input_up_to_1e4_restores_like_the_unit_range() {
    let (w, h) = (64, 48);
    let stage = stage_of(w, h, 5, rotation(w, h, 0.08, [6.0, 4.0]));
    let clean = pattern(w, h);
    let z = noisy(&blur(&stage, &clean), 0.002, 9);
    for method in METHODS {
        let unit = run(
            &Image::gray(w, h, z.clone(), SampleDepth::F32),
            &stage,
            with(method),
        );
        let big = Image::gray(w, h, z.iter().map(|v| v * 1e4).collect(), SampleDepth::F32);
        let scaled = run(&big, &stage, with(method));
        let back: Vec<f32> = scaled.image.channels[0].iter().map(|v| v / 1e4).collect();
        let (e_unit, e_big) = (rmse(&unit.image.channels[0], &clean), rmse(&back, &clean));
        eprintln!("{method:?}: RMSE unit range {e_unit:.4}, 1e4 range {e_big:.4}");
        // The restoration is scale-equivariant: within 10 % of the unit-range error.
        assert!(
            e_big <= 1.1 * e_unit + 1e-4,
            "{method:?}: {e_unit} vs {e_big}"
        );
        assert!(e_big < rmse(&z, &clean), "{method:?}");
    }
}

#[test]
fn case_07_lambda_near_zero_and_very_large_and_tv_of_a_constant() {
    let (w, h) = (64, 48);
    let stage = stage_of(w, h, 5, rotation(w, h, 0.08, [6.0, 4.0]));
    let clean = pattern(w, h);
    let zv = noisy(&blur(&stage, &clean), 0.005, 3);
    let z = Image::gray(w, h, zv.clone(), SampleDepth::F32);
    let blurred = rmse(&zv, &clean);
    for prior in [Prior::Tv, Prior::HyperLaplacian] {
        case_07_with(prior, &stage, &clean, &z, &zv, blurred);
    }
}

/// Case 7 for one prior of the TV method.
fn case_07_with(
    prior: Prior,
    stage: &PsfStage,
    clean: &[f32],
    z: &Image,
    zv: &[f32],
    blurred: f64,
) {
    let (w, h) = (z.width, z.height);
    let tv = |lambda: f64| {
        let options = RestoreOptions {
            lambda: Some(lambda),
            prior,
            ..with(Method::Tv)
        };
        run(z, stage, options)
    };
    // Near 0: deconvolution without regularisation, a few CG steps from the data: no blow-up.
    let r = tv(1e-12);
    let e = rmse(&r.image.channels[0], clean);
    eprintln!("lambda 1e-12: RMSE {blurred:.4} -> {e:.4}");
    assert!(e < 2.0 * blurred, "{e}");
    // Very large: TV dominates; the estimate flattens towards the mean and stays in range.
    let mean = zv.iter().sum::<f32>() / zv.len() as f32;
    let r = tv(1e6);
    let u = &r.image.channels[0];
    let (lo, hi) = u
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    eprintln!("lambda 1e6: [{lo}, {hi}], mean {mean}");
    assert!(lo >= 0.0 && hi <= 1.0, "[{lo}, {hi}]");
    // Constant frame: grad u = 0 everywhere, every weight at its 1 / eps cap.
    let c = Image::gray(w, h, vec![0.37; w * h], SampleDepth::F32);
    for lambda in [None, Some(1e-12), Some(1e6)] {
        let options = RestoreOptions {
            lambda,
            prior,
            ..with(Method::Tv)
        };
        let r = run(&c, stage, options);
        let d = r.image.channels[0]
            .iter()
            .map(|v| (v - 0.37).abs())
            .fold(0.0, f32::max);
        // Under a spatially-variant blur a constant scene is not exactly a constant frame (the
        // light a pixel receives depends on its neighbours' PSFs), so the solve, run to its
        // residual target, leaves the constant by that much (measured 4.7e-4 of 0.37).
        assert!(d <= 1e-3, "{prior:?}, lambda {lambda:?}: {d}");
    }
}

#[test]
fn case_08_a_box_blur_with_spectral_zeros_stops_cleanly_and_reports_the_residual() {
    let (w, h, k) = (64, 48, 9);
    let grid = PsfGrid {
        width: w,
        height: h,
        grid_x: svdeblur::psf::grid::grid_positions(2, w),
        grid_y: svdeblur::psf::grid::grid_positions(2, h),
        k,
        kernels: vec![1.0 / (k * k) as f32; 4 * k * k],
    };
    let stage = PsfStage {
        grid,
        ..stage_of(w, h, 2, |_| Affine::IDENTITY)
    };
    let clean = pattern(w, h);
    let z = Image::gray(
        w,
        h,
        noisy(&blur(&stage, &clean), 0.002, 4),
        SampleDepth::F32,
    );
    // lambda 0 leaves H* H, singular at the box's spectral zeros; 1e-9 barely lifts them. TV
    // and the hyper-Laplacian prior.
    let priors = [Prior::Tv, Prior::HyperLaplacian];
    for (lambda, prior) in [0.0, 1e-9].into_iter().flat_map(|l| priors.map(|p| (l, p))) {
        let options = RestoreOptions {
            lambda: Some(lambda),
            iterations: Some(4),
            prior,
            ..with(Method::Tv)
        };
        let r = run(&z, &stage, options);
        let (cg, its) = (
            r.report.cg_residual.expect("TV reports its CG residual"),
            r.report.cg_iterations,
        );
        eprintln!(
            "lambda {lambda}, {prior:?}: {its} CG iterations, CG residual {cg:.2e}, data residual {:.2e}",
            r.report.final_residual
        );
        // 4 reweighting steps of at most the defaults' cap of CG iterations each: CG stops at
        // its target or at the cap short of it, and the report says how far it got.
        let defaults = svdeblur::restore::tv::TvOptions::default();
        let cap = 4 * defaults.cg_iterations;
        assert!(its <= cap, "{its}");
        assert!(cg.is_finite() && cg < 0.1, "{cg}");
        assert!(
            cg <= defaults.cg_tol || its == cap,
            "{its} iterations, residual {cg}"
        );
        // z - H u is down to the noise (0.002 on a mean of 0.5).
        assert!(
            r.report.final_residual < 0.02,
            "{}",
            r.report.final_residual
        );
    }
}

/// Largest deviation of `u` from the constant `c`.
fn off_constant(u: &[f32], c: f32) -> f32 {
    u.iter().map(|v| (v - c).abs()).fold(0.0, f32::max)
}

#[test]
fn case_11_frames_smaller_than_the_psf_odd_non_square_and_one_pixel_wide_restore() {
    for (w, h) in [(1, 40), (40, 1), (1, 1), (7, 5), (3, 3), (37, 23)] {
        let stage = stage_of(w, h, 15, |s| Affine::translation(20.0 * s, 10.0 * s));
        assert!(stage.grid.k > w.max(h), "the PSF is larger than the frame");
        let flat = Image::gray(w, h, vec![0.6; w * h], SampleDepth::F32);
        // A varied scene that extends beyond the frame, blurred into it (most of the light
        // on a frame this small comes from outside).
        let varied = {
            use svdeblur::operator::{Boundary, LinearOperator, SvConv};
            let op = SvConv::new(&stage.grid, Boundary::Enlarged);
            let (dw, dh) = op.domain_size();
            let mut z = vec![0.0; w * h];
            op.apply(&pattern(dw, dh), &mut z);
            Image::gray(w, h, z, SampleDepth::F32)
        };
        for method in METHODS {
            let r = run(&flat, &stage, with(method));
            let d = off_constant(&r.image.channels[0], 0.6);
            assert!(d <= 1e-3, "{w} x {h} {method:?}: flat frame off by {d}");
            // The margin of the enlarged domain explains the light from outside: no blow-up.
            let r = run(&varied, &stage, with(method));
            let u = &r.image.channels[0];
            let (lo, hi) = u
                .iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            eprintln!(
                "{w} x {h} {method:?}: [{lo:.3}, {hi:.3}], residual {:.2e}",
                r.report.final_residual
            );
            // The scene is in [0.2, 0.8]; the estimate stays within [0, 1].
            assert!(lo >= 0.0 && hi <= 1.0, "{w} x {h} {method:?}: [{lo}, {hi}]");
            // Every method fits H u = z on the enlarged domain (lr-pixel with every pixel's
            // own PSF, and the report measures its residual with that operator).
            assert!(r.report.final_residual < 0.1, "{w} x {h} {method:?}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Through the CLI: the inputs are files.

fn svdeblur() -> Command {
    Command::new(env!("CARGO_BIN_EXE_svdeblur"))
}

/// A capture on disk for a `w` x `h` frame: `cal.json` and `psd.csv` of a small motion.
fn capture_files(dir: &std::path::Path, w: usize, h: usize) -> rig::Rig {
    let r = rig::rig(w, h);
    let (stream, _) = r.stream(0.1, 2000.0, rotation(w, h, 0.05, [4.0, 2.0]));
    std::fs::write(
        dir.join("cal.json"),
        formats::calibration_to_json(&r.calibration),
    )
    .unwrap();
    formats::write_psd_csv(&stream, std::fs::File::create(dir.join("psd.csv")).unwrap()).unwrap();
    r
}

/// Runs `svdeblur restore` on the files in `dir`; returns (success, stderr).
fn restore_cli(dir: &std::path::Path, image: &str, psd: &str, out: &str) -> (bool, String) {
    let o = svdeblur()
        .args(["restore", "--grid", "5", "--iterations", "3", "--image"])
        .arg(dir.join(image))
        .arg("--psd")
        .arg(dir.join(psd))
        .arg("--calibration")
        .arg(dir.join("cal.json"))
        .arg("--out")
        .arg(dir.join(out))
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn case_06_cli_full_range_16_bit_and_float_up_to_1e4_restore() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (64, 48);
    capture_files(dir.path(), w, h);
    let sharp: Vec<f32> = pattern(w, h)
        .iter()
        .map(|&v| if v > 0.5 { 1.0 } else { 0.0 })
        .collect();
    // Blurred by the motion of the stream, quantised to 16 bits over the full range.
    let stage = stage_of(w, h, 5, rotation(w, h, 0.05, [4.0, 2.0]));
    let blurred = blur(&stage, &sharp);
    let img = Image::gray(w, h, blurred.clone(), SampleDepth::U16);
    write_image(&img, &dir.path().join("full.png"), SampleDepth::U16).unwrap();
    let (ok, err) = restore_cli(dir.path(), "full.png", "psd.csv", "full_out.png");
    assert!(ok, "{err}");
    let out = read_image(&dir.path().join("full_out.png"), &ImageLimits::default()).unwrap();
    assert_eq!(out.depth, SampleDepth::U16);
    let m = stage.grid.radius() + 1;
    let sharp_in = interior(&sharp, w, h, m);
    let (before, after) = (
        rmse(&interior(&blurred, w, h, m), &sharp_in),
        rmse(&interior(&out.channels[0], w, h, m), &sharp_in),
    );
    assert!(after < before, "16-bit: {before} -> {after}");

    // The same frame as float data scaled to 1e4 (the smooth pattern, not clipped on output).
    let big: Vec<f32> = blur(&stage, &pattern(w, h))
        .iter()
        .map(|v| v * 1e4)
        .collect();
    let img = Image::gray(w, h, big.clone(), SampleDepth::F32);
    write_image(&img, &dir.path().join("big.tif"), SampleDepth::F32).unwrap();
    let (ok, err) = restore_cli(dir.path(), "big.tif", "psd.csv", "big_out.tif");
    assert!(ok, "{err}");
    let out = read_image(&dir.path().join("big_out.tif"), &ImageLimits::default()).unwrap();
    assert_eq!(out.depth, SampleDepth::F32);
    let u = &out.channels[0];
    assert!(u.iter().all(|v| v.is_finite()));
    // Float output is not clipped: the values keep their 1e4 scale and sharpen the pattern.
    let truth: Vec<f32> = interior(&pattern(w, h), w, h, m)
        .iter()
        .map(|v| v * 1e4)
        .collect();
    let (before, after) = (
        rmse(&interior(&big, w, h, m), &truth) / 1e4,
        rmse(&interior(u, w, h, m), &truth) / 1e4,
    );
    assert!(
        after < before,
        "float 1e4: relative RMSE {before} -> {after}"
    );
}

#[test]
fn case_10_cli_a_nan_in_a_float_tiff_is_an_error_naming_the_pixel() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (32, 24);
    capture_files(dir.path(), w, h);
    let mut plane = vec![0.5f32; w * h];
    plane[3 * w + 5] = f32::NAN;
    let img = Image::gray(w, h, plane, SampleDepth::F32);
    write_image(&img, &dir.path().join("nan.tif"), SampleDepth::F32).unwrap();
    let (ok, err) = restore_cli(dir.path(), "nan.tif", "psd.csv", "out.tif");
    assert!(!ok);
    assert!(
        err.contains("nan.tif")
            && err.contains("non-finite value at pixel (x 5, y 3) of channel 0"),
        "{err}"
    );
    assert!(!dir.path().join("out.tif").exists());
}

/// `psd.csv` with line `line` (1-based, the header is line 1) changed by `edit`.
fn edit_csv(
    dir: &std::path::Path,
    name: &str,
    line: usize,
    edit: impl Fn(&[&str], &mut Vec<String>),
) {
    let text = std::fs::read_to_string(dir.join("psd.csv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let mut cells: Vec<String> = lines[line - 1].split(',').map(String::from).collect();
    edit(&lines, &mut cells);
    let mut out: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    out[line - 1] = cells.join(",");
    std::fs::write(dir.join(name), out.join("\n") + "\n").unwrap();
}

#[test]
fn case_10_cli_a_nan_cell_in_the_stream_is_an_error_naming_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (32, 24);
    capture_files(dir.path(), w, h);
    write_image(
        &Image::gray(w, h, vec![0.5; w * h], SampleDepth::U8),
        &dir.path().join("z.png"),
        SampleDepth::U8,
    )
    .unwrap();
    edit_csv(dir.path(), "nan.csv", 7, |lines, cells| {
        let col = lines[0].split(',').position(|c| c == "p1.x").unwrap();
        cells[col] = "NaN".into();
    });
    let (ok, err) = restore_cli(dir.path(), "z.png", "nan.csv", "out.png");
    assert!(!ok);
    assert!(
        err.contains("nan.csv: line 7, column 'p1.x': non-finite value 'NaN'"),
        "{err}"
    );
}

#[test]
fn case_12_cli_a_duplicated_timestamp_is_an_error_naming_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (32, 24);
    capture_files(dir.path(), w, h);
    write_image(
        &Image::gray(w, h, vec![0.5; w * h], SampleDepth::U8),
        &dir.path().join("z.png"),
        SampleDepth::U8,
    )
    .unwrap();
    edit_csv(dir.path(), "dup.csv", 5, |lines, cells| {
        cells[0] = lines[3].split(',').next().unwrap().to_string();
    });
    let (ok, err) = restore_cli(dir.path(), "z.png", "dup.csv", "out.png");
    assert!(!ok);
    assert!(
        err.contains("dup.csv: line 5, column 't'") && err.contains("duplicated"),
        "{err}"
    );
}
