//! Restoration quality on simulated captures of a natural image (256 x 256 astronaut crop,
//! exact warp-and-integrate blur, noise sigma 0.005, PSFs from the simulated PSD stream):
//! interior RMSE (10 % margin) relative to the blurred frame's, against the quality bounds the README states.

use svdeblur::simulate::fixtures::scenes;

use scenes::{edge_rmse, interior_rmse, scene, Motion, Scene, HEAVY, MODERATE};
use svdeblur::operator::Boundary;
use svdeblur::pipeline::{restore, Method, PsfStage, RestoreOptions, DEFAULT_LR_PIXEL_TILE};
use svdeblur::progress::{CancelFlag, NoProgress};

const SIGMA: f64 = 0.005;

fn ratio(s: &Scene, stage: &PsfStage, method: Method) -> f64 {
    ratio_with(s, stage, method, DEFAULT_LR_PIXEL_TILE)
}

/// The ratio with pixel-wise RL over blocks of `tile` pixels (1: every pixel its own PSF).
fn ratio_with(s: &Scene, stage: &PsfStage, method: Method, tile: usize) -> f64 {
    let options = RestoreOptions {
        method,
        tile,
        ..RestoreOptions::default()
    };
    let r = restore(&s.blurred, stage, &options, &NoProgress, &CancelFlag::new()).unwrap();
    assert!(r.image.channels[0].iter().all(|v| v.is_finite()));
    let q = interior_rmse(s, &r.image.channels[0]) / interior_rmse(s, &s.blurred.channels[0]);
    eprintln!(
        "{method:?} (tile {tile}): ratio {q:.4}, max extent {:.1} px, {} iterations, {} operator pairs",
        stage.summary().max_extent_px,
        r.report.iterations,
        r.report.operator_pairs
    );
    q
}

/// The scene, checked to have the blur extent the bound is stated for.
fn checked_scene(m: Motion, extent: std::ops::RangeInclusive<f64>) -> Scene {
    let s = scene(256, m, SIGMA, 1);
    let ext = s.measured.summary().max_extent_px;
    assert!(extent.contains(&ext), "extent {ext}");
    s
}

#[test]
fn tv_heavy_blur_meets_bound_and_matches_true_psfs() {
    let s = checked_scene(HEAVY, 40.0..=55.0);
    let measured = ratio(&s, &s.measured, Method::Tv);
    let reference = ratio(&s, &s.reference, Method::Tv);
    assert!(measured <= 0.42, "{measured}");
    assert!(measured <= 1.03 * reference, "{measured} vs {reference}");
}

#[test]
fn tv_moderate_blur_meets_bound() {
    let s = checked_scene(MODERATE, 20.0..=30.0);
    let q = ratio(&s, &s.measured, Method::Tv);
    assert!(q <= 0.33, "{q}");
}

#[test]
fn the_enlarged_domain_does_not_ring_at_the_frame_edge() {
    // Light from outside the frame enters the exact warp-and-integrate blur. Estimating u on
    // the domain enlarged by the PSF radius explains it; a frame-sized estimate cannot, and
    // rings along the edges.
    let s = checked_scene(MODERATE, 20.0..=30.0);
    let blurred = edge_rmse(&s, &s.blurred.channels[0]);
    let edge = |boundary: Boundary| {
        let options = RestoreOptions {
            boundary,
            ..RestoreOptions::default()
        };
        let r = restore(
            &s.blurred,
            &s.measured,
            &options,
            &NoProgress,
            &CancelFlag::new(),
        )
        .unwrap();
        edge_rmse(&s, &r.image.channels[0]) / blurred
    };
    let (enlarged, frame) = (edge(Boundary::Enlarged), edge(Boundary::Frame));
    eprintln!("edge-band RMSE ratio: enlarged {enlarged:.4}, frame {frame:.4}");
    assert!(enlarged < 0.5, "{enlarged}");
    assert!(enlarged < 0.5 * frame, "{enlarged} vs {frame}");
}

#[test]
fn grid_lucy_meets_bound() {
    let s = checked_scene(HEAVY, 40.0..=55.0);
    let q = ratio(&s, &s.measured, Method::Lr);
    assert!(q <= 0.60, "{q}");
}

#[test]
fn pixelwise_lucy_meets_bound() {
    let s = checked_scene(HEAVY, 40.0..=55.0);
    // Every pixel's own PSF (the default), and Fig. 11's neighbourhoods of 16 x 16 blocks.
    let exact = ratio(&s, &s.measured, Method::LrPixel);
    assert!(exact <= 0.50, "{exact}");
    let blocks = ratio_with(&s, &s.measured, Method::LrPixel, 16);
    assert!(blocks <= 0.50, "{blocks}");
}

#[test]
fn rgb_progress_and_cancellation() {
    use std::sync::Mutex;
    use svdeblur::io::image::Image;
    use svdeblur::progress::Progress;

    struct Record(Mutex<Vec<(f64, String)>>);
    impl Progress for Record {
        fn update(&self, fraction: f64, stage: &str) {
            self.0.lock().unwrap().push((fraction, stage.to_string()));
        }
    }

    let s = scene(64, MODERATE, SIGMA, 2);
    let z = &s.blurred.channels[0];
    let rgb = Image {
        channels: vec![z.clone(), z.iter().map(|v| 0.5 * v).collect(), z.clone()],
        ..s.blurred.clone()
    };
    // Pixel-wise RL both ways: every pixel's own PSF, and 16 x 16 blocks.
    for (method, tile) in [
        (Method::Tv, 1),
        (Method::Lr, 1),
        (Method::LrPixel, 1),
        (Method::LrPixel, 16),
    ] {
        let options = RestoreOptions {
            method,
            tile,
            ..RestoreOptions::default()
        };
        let progress = Record(Mutex::new(Vec::new()));
        let r = restore(&rgb, &s.measured, &options, &progress, &CancelFlag::new()).unwrap();
        assert_eq!(r.image.channels.len(), 3);
        assert_eq!(r.image.depth, rgb.depth);
        // The channels share the PSFs: the half-bright channel restores to about half.
        let (a, b) = (&r.image.channels[0], &r.image.channels[1]);
        let mid = 32 * 64 + 32;
        assert!((b[mid] - 0.5 * a[mid]).abs() < 0.05, "{method:?}");
        let updates = progress.0.lock().unwrap();
        assert!(
            updates.iter().all(|u| (0.0..=1.0).contains(&u.0)),
            "{method:?}"
        );
        assert_eq!(updates.last().unwrap().0, 1.0);
        let cancel = CancelFlag::new();
        cancel.cancel();
        let err = restore(&rgb, &s.measured, &options, &NoProgress, &cancel).unwrap_err();
        assert!(
            matches!(err, svdeblur::Error::Cancelled),
            "{method:?}: {err}"
        );
    }
}

#[test]
fn tv_on_every_pixels_own_psf_lands_at_least_as_well_as_on_the_grid() {
    // The same TV solver over two operators of one capture: the PSF grid's (Eq. 15) and every
    // pixel's own PSF from the dwell points (Eq. 5, no interpolation between grid PSFs, the path
    // merged to the operator's 1 px), each on its own enlarged domain, cropped by it. Judged on
    // exact warp-and-integrate blur of a small frame whose PSFs vary strongly (heavy blur and
    // rotation on 128 x 128: extents up to about 42 px).
    use svdeblur::operator::pixel_psf::PIXEL_PSF_DWELL_TOLERANCE_PX;
    use svdeblur::operator::{Gradient, LinearOperator, PixelPsf, SvConv};
    use svdeblur::pipeline::lambda_from_noise;
    use svdeblur::restore::tv::{restore_tv, TvOptions};
    use svdeblur::restore::{full_scale, noise_sigma};

    let s = scene(128, HEAVY, SIGMA, 1);
    let z = &s.blurred.channels[0];
    let (w, h) = (s.width, s.height);
    let scale = full_scale(z);
    let defaults = TvOptions::default();
    let options = TvOptions {
        lambda: lambda_from_noise(noise_sigma(z, w, h), scale),
        epsilon: defaults.epsilon * scale,
        ..defaults
    };
    let blurred = interior_rmse(&s, z);
    let tv = |op: &dyn LinearOperator, domain: &svdeblur::operator::Domain| {
        let sol = restore_tv(
            op,
            &Gradient::on(domain),
            z,
            domain.extend(z),
            &options,
            None,
            &NoProgress,
            &CancelFlag::new(),
        )
        .unwrap();
        let frame = domain.crop(&sol.u);
        assert!(frame.iter().all(|v| v.is_finite()));
        interior_rmse(&s, &frame) / blurred
    };
    for (name, stage) in [("measured", &s.measured), ("reference", &s.reference)] {
        let grid_op = SvConv::new(&stage.grid, Boundary::Enlarged);
        let dwell = stage
            .trajectory
            .dwell_points(w as f64, h as f64, PIXEL_PSF_DWELL_TOLERANCE_PX);
        let pixel_op = PixelPsf::new(&dwell, w, h, Boundary::Enlarged);
        let on_grid = tv(&grid_op, grid_op.domain());
        let on_pixels = tv(&pixel_op, pixel_op.domain());
        eprintln!(
            "{name} PSFs, max extent {:.1} px: TV interior RMSE ratio on the grid {on_grid:.4}, \
             on every pixel's PSF {on_pixels:.4}",
            stage.summary().max_extent_px
        );
        assert!(on_grid < 0.6, "{name}: {on_grid}");
        assert!(on_pixels <= on_grid, "{name}: {on_pixels} vs {on_grid}");
    }
}

#[test]
fn the_automatic_tv_weight_grows_with_the_grids_interpolation_error() {
    // The noise's weight within the default PSF tolerance, a larger one for a coarser grid (its
    // misplaced PSF weight is error in the data the model cannot explain), none for every
    // pixel's own PSF; and on exact warp-and-integrate blur the coarse grid restores closer to
    // the truth with it than with the noise's weight alone.
    use svdeblur::pipeline::{
        automatic_lambda, lambda_from_noise, model_error_factor, DEFAULT_PSF_TOLERANCE,
        MODEL_ERROR_GAIN,
    };
    use svdeblur::psf::PsfGrid;
    use svdeblur::restore::{full_scale, noise_sigma};

    assert_eq!(model_error_factor(None), 1.0);
    assert_eq!(model_error_factor(Some(DEFAULT_PSF_TOLERANCE)), 1.0);
    assert_eq!(model_error_factor(Some(1.0)), 1.0 + MODEL_ERROR_GAIN);
    let factors: Vec<f64> = (0..=10)
        .map(|i| model_error_factor(Some(i as f64 / 10.0)))
        .collect();
    assert!(factors.windows(2).all(|p| p[1] >= p[0]), "{factors:?}");

    let s = scene(128, HEAVY, SIGMA, 1);
    let (w, h) = (s.width, s.height);
    let z = &s.blurred.channels[0];
    let noise = lambda_from_noise(noise_sigma(z, w, h), full_scale(z));
    let blurred = interior_rmse(&s, z);
    let mut coarse_seen = false;
    for g in [1, 3, 25] {
        let grid = PsfGrid::from_dwell(&s.reference.dwell, w, h, g, g);
        let stage = PsfStage::new(
            s.reference.trajectory.clone(),
            s.reference.dwell.clone(),
            grid,
            0.0,
        );
        let e = stage.choice.error.max;
        let run = |lambda: Option<f64>| {
            let options = RestoreOptions {
                lambda,
                ..RestoreOptions::default()
            };
            restore(
                &s.blurred,
                &stage,
                &options,
                &NoProgress,
                &CancelFlag::new(),
            )
            .unwrap()
        };
        let automatic = run(None);
        let lambda = automatic.report.lambda.expect("TV reports its weight");
        let expected = automatic_lambda(noise_sigma(z, w, h), full_scale(z), Some(e));
        assert!(
            (lambda - expected).abs() <= 1e-12 * expected,
            "{lambda} vs {expected}"
        );
        let ratio = interior_rmse(&s, &automatic.image.channels[0]) / blurred;
        eprintln!(
            "G = {g}: interpolation error {e:.3}, weight x {:.3}, RMSE ratio {ratio:.4}",
            lambda / noise
        );
        if e > DEFAULT_PSF_TOLERANCE + 0.2 {
            coarse_seen = true;
            assert!(lambda > 1.1 * noise, "G = {g}: {lambda} vs {noise}");
            let plain = run(Some(noise));
            let plain_ratio = interior_rmse(&s, &plain.image.channels[0]) / blurred;
            eprintln!("G = {g} at the noise's weight: RMSE ratio {plain_ratio:.4}");
            assert!(ratio < plain_ratio, "G = {g}: {ratio} vs {plain_ratio}");
        } else if e <= DEFAULT_PSF_TOLERANCE {
            assert_eq!(lambda, noise);
        }
    }
    assert!(coarse_seen, "no grid coarse enough to test");
    let pixel = RestoreOptions {
        method: Method::TvPixel,
        iterations: Some(1),
        ..RestoreOptions::default()
    };
    let r = restore(
        &s.blurred,
        &s.reference,
        &pixel,
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap();
    assert_eq!(r.report.lambda, Some(noise));
}

#[test]
fn amplified_noise_on_the_reference_starfield_stops_the_reweighting_where_its_median_gradient_falls(
) {
    // The reference starfield (docs/accuracy-vs-time.md; exact warp-and-integrate blur, known
    // answer) restored at a quarter of its automatic TV weight: each step amplifies the noise
    // into spikes over a minority of the pixels while the flat sky flattens further, so the
    // median |grad u| falls from step to step while its upper decile rises. The stop watches
    // the upper decile: it undoes the step that raises it and returns an estimate closer to
    // the truth than running every step. At the automatic weight it does not fire.
    use svdeblur::accuracy::metrics::interior_rmse;
    use svdeblur::operator::{Gradient, LinearOperator, SvConv};
    use svdeblur::pipeline::{automatic_lambda, compute_psf_with_image, Measurements, PsfOptions};
    use svdeblur::restore::tv::{restore_tv, TvOptions};
    use svdeblur::restore::{full_scale, noise_sigma, TvStop};
    use svdeblur::simulate::examples::{write_files, ACCURACY_STARFIELD_SCENE};
    use svdeblur::simulate::{simulate, LoadedScene};

    let dir = tempfile::tempdir().unwrap();
    write_files(&[ACCURACY_STARFIELD_SCENE], dir.path()).unwrap();
    let loaded = LoadedScene::load(&dir.path().join(ACCURACY_STARFIELD_SCENE.0)).unwrap();
    let sim = simulate(&loaded).unwrap();
    let inputs = Measurements::new(
        sim.stream.clone(),
        sim.calibration.clone(),
        sim.capture.clone(),
    );
    let cancel = CancelFlag::new();
    let stage = compute_psf_with_image(
        &inputs,
        &sim.blurred,
        &PsfOptions::default(),
        &NoProgress,
        &cancel,
    )
    .unwrap();
    let (w, h) = (sim.blurred.width, sim.blurred.height);
    let (z, truth) = (&sim.blurred.channels[0], &sim.truth.channels[0]);
    let op = SvConv::new(&stage.grid, Boundary::Enlarged);
    let grad = Gradient::on(op.domain());
    let scale = full_scale(z);
    let automatic = automatic_lambda(noise_sigma(z, w, h), scale, Some(stage.choice.error.max));
    let defaults = TvOptions::default();
    let run = |factor: f64, steps: usize, roughening: f64| {
        let options = TvOptions {
            lambda: factor * automatic,
            epsilon: defaults.epsilon * scale,
            epsilon_min: defaults.epsilon_min * scale,
            max_outer: steps,
            roughening,
            ..defaults
        };
        let s = restore_tv(
            &op,
            &grad,
            z,
            op.extend(z),
            &options,
            None,
            &NoProgress,
            &cancel,
        )
        .unwrap();
        let error = interior_rmse(&op.crop(&s.u), truth, w, h);
        (s, error)
    };
    // The median and the upper decile of |grad u| over the solver's domain.
    let spread = |u: &[f32]| {
        let n = u.len();
        let mut g = vec![0.0f32; 2 * n];
        grad.apply(u, &mut g);
        let mut m: Vec<f32> = (0..n).map(|i| g[i].hypot(g[i + n])).collect();
        m.sort_unstable_by(f32::total_cmp);
        let at = |q: f64| m[((n - 1) as f64 * q).round() as usize];
        (at(0.5), at(0.9))
    };

    let steps = defaults.max_outer;
    let (stopped, e_stopped) = run(0.25, steps, defaults.roughening);
    let (unchecked, e_unchecked) = run(0.25, steps, f64::INFINITY);
    eprintln!(
        "weight x 0.25: stopped after {} steps ({:?}): interior RMSE {e_stopped:.5}; all {steps} steps: {e_unchecked:.5}",
        stopped.iterations, stopped.stop
    );
    assert_eq!(stopped.stop, Some(TvStop::Roughening));
    assert!(stopped.iterations >= 2 && stopped.iterations < steps);
    assert_eq!(unchecked.stop, Some(TvStop::StepCap));
    assert!(
        e_stopped < 0.95 * e_unchecked,
        "{e_stopped} vs {e_unchecked}"
    );
    // What the stop sees: the upper decile rises past its threshold at the step undone, while
    // the median falls over the steps run on (a median rule would not stop).
    let at_stop = spread(&stopped.u);
    let (next, _) = run(0.25, stopped.iterations + 1, f64::INFINITY);
    let after = spread(&next.u);
    let last = spread(&unchecked.u);
    eprintln!(
        "median, upper decile: at the stop {at_stop:?}, next step {after:?}, all steps {last:?}"
    );
    assert!(after.1 > (1.0 + defaults.roughening as f32) * at_stop.1);
    assert!(last.0 < at_stop.0 && after.0 < at_stop.0);

    let (sound, _) = run(1.0, steps, defaults.roughening);
    let (sound_unchecked, _) = run(1.0, steps, f64::INFINITY);
    assert_eq!(sound.stop, Some(TvStop::StepCap));
    assert_eq!(sound.u, sound_unchecked.u);
}
