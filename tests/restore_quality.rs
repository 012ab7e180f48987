//! Restoration quality on simulated captures (exact warp-and-integrate blur, noise sigma
//! 0.005, PSFs from the simulated PSD stream): interior RMSE relative to the blurred frame's,
//! against the bounds of issue 4.

mod restore_scene;

use restore_scene::{interior_rmse, scene, Scene, HEAVY, MODERATE};
use svdeblur::pipeline::{restore, Method, PsfStage, RestoreOptions};
use svdeblur::progress::{CancelFlag, NoProgress};

const SIGMA: f64 = 0.005;

fn ratio(s: &Scene, stage: &PsfStage, method: Method) -> f64 {
    let options = RestoreOptions {
        method,
        ..RestoreOptions::default()
    };
    let r = restore(&s.blurred, stage, &options, &NoProgress, &CancelFlag::new()).unwrap();
    let q = interior_rmse(s, &r.image.channels[0]) / interior_rmse(s, &s.blurred.channels[0]);
    eprintln!(
        "{method:?}: ratio {q:.4}, max extent {:.1} px, {:?}",
        stage.summary().max_extent_px,
        r.report
    );
    q
}

#[test]
fn tv_heavy_blur() {
    let s = scene(256, HEAVY, SIGMA, 1);
    let ext = s.measured.summary().max_extent_px;
    assert!((40.0..=56.0).contains(&ext), "extent {ext}");
    let measured = ratio(&s, &s.measured, Method::Tv);
    let reference = ratio(&s, &s.reference, Method::Tv);
    assert!(measured <= 0.42, "{measured}");
    assert!(measured <= 1.03 * reference, "{measured} vs {reference}");
}
