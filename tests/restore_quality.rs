//! Restoration quality on simulated captures of a natural image (256 x 256 astronaut crop,
//! exact warp-and-integrate blur, noise sigma 0.005, PSFs from the simulated PSD stream):
//! interior RMSE (10 % margin) relative to the blurred frame's, against the bounds of issue 4.

mod restore_scene;

use restore_scene::{interior_rmse, scene, Motion, Scene, HEAVY, MODERATE};
use svdeblur::pipeline::{restore, Method, PsfStage, RestoreOptions};
use svdeblur::progress::{CancelFlag, NoProgress};

const SIGMA: f64 = 0.005;

fn ratio(s: &Scene, stage: &PsfStage, method: Method) -> f64 {
    let options = RestoreOptions {
        method,
        ..RestoreOptions::default()
    };
    let r = restore(&s.blurred, stage, &options, &NoProgress, &CancelFlag::new()).unwrap();
    assert!(r.image.channels[0].iter().all(|v| v.is_finite()));
    let q = interior_rmse(s, &r.image.channels[0]) / interior_rmse(s, &s.blurred.channels[0]);
    eprintln!(
        "{method:?}: ratio {q:.4}, max extent {:.1} px, {} iterations, {} operator pairs",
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
fn grid_lucy_meets_bound() {
    let s = checked_scene(HEAVY, 40.0..=55.0);
    let q = ratio(&s, &s.measured, Method::Lr);
    assert!(q <= 0.60, "{q}");
}

#[test]
fn pixelwise_lucy_meets_bound() {
    let s = checked_scene(HEAVY, 40.0..=55.0);
    let q = ratio(&s, &s.measured, Method::LrPixel);
    assert!(q <= 0.50, "{q}");
}
