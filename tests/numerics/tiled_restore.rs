//! Restoration in overlapping tiles (`pipeline::tiles`) against the whole frame's, on 512 x 512
//! captures blurred by exact warp-and-integrate motion and forced into 2 x 2 tiles: the two
//! agree in the interior, and the pixels along the cuts are restored as well as the rest.

use svdeblur::pipeline::tiles::{restore_tiled, TileLayout};
use svdeblur::pipeline::{restore, Restoration, RestoreOptions};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::simulate::fixtures::scenes::{scene, Scene, HEAVY_512, MODERATE};

const SIGMA: f64 = 0.005;
const SIZE: usize = 512;

/// The whole-frame restoration and the one in 2 x 2 tiles of the default overlap.
fn both(s: &Scene) -> (Restoration, Restoration) {
    let options = RestoreOptions::default();
    let cancel = CancelFlag::new();
    let whole = restore(&s.blurred, &s.measured, &options, &NoProgress, &cancel).unwrap();
    assert!(whole.report.tiles.is_none());
    let layout = TileLayout::new(s.width, s.height, 2, 2, s.measured.grid.radius());
    let tiled = restore_tiled(
        &s.blurred,
        &s.measured,
        &options,
        layout,
        &NoProgress,
        &cancel,
    )
    .unwrap();
    assert_eq!(tiled.report.tiles, Some(layout));
    assert!(tiled.image.channels[0].iter().all(|v| v.is_finite()));
    (whole, tiled)
}

/// RMSE against the truth over the interior (10 % margin) pixels `(x, y)` that `keep` takes.
fn rmse_where(s: &Scene, img: &[f32], keep: impl Fn(usize, usize) -> bool) -> f64 {
    let (w, h) = (s.width, s.height);
    let (mut acc, mut n) = (0.0f64, 0usize);
    for y in h / 10..h - h / 10 {
        for x in w / 10..w - w / 10 {
            if keep(x, y) {
                let d = (img[y * w + x] - s.truth[y * w + x]) as f64;
                acc += d * d;
                n += 1;
            }
        }
    }
    (acc / n as f64).sqrt()
}

#[test]
fn tiles_agree_with_the_whole_frame_in_the_interior() {
    let s = scene(SIZE, MODERATE, SIGMA, 1);
    let (whole, tiled) = both(&s);
    let (w, h) = (s.width, s.height);
    let (a, b) = (&whole.image.channels[0], &tiled.image.channels[0]);
    let (mut max, mut acc, mut n) = (0.0f64, 0.0f64, 0usize);
    for y in h / 10..h - h / 10 {
        for x in w / 10..w - w / 10 {
            let d = (a[y * w + x] - b[y * w + x]).abs() as f64;
            max = max.max(d);
            acc += d * d;
            n += 1;
        }
    }
    let rms = (acc / n as f64).sqrt();
    let quality = rmse_where(&s, b, |_, _| true) / rmse_where(&s, a, |_, _| true);
    eprintln!(
        "k {}: tiled - whole in the interior: max {max:.5}, rms {rms:.6}; RMSE tiled / whole {quality:.4}",
        s.measured.grid.k
    );
    // Measured: max 0.0121, rms 0.00143 (a 0.2 % larger RMSE against the truth).
    assert!(max < 0.015, "{max}");
    assert!(rms < 0.002, "{rms}");
    assert!(quality < 1.01, "{quality}");
}

#[test]
fn no_seam_along_the_cuts_between_tiles() {
    let s = scene(SIZE, HEAVY_512, SIGMA, 1);
    let (whole, tiled) = both(&s);
    // The cuts of 2 x 2 tiles are at the middle of each axis.
    let (cx, cy) = (s.width / 2, s.height / 2);
    let near = |x: usize, y: usize| x.abs_diff(cx) <= 4 || y.abs_diff(cy) <= 4;
    let ratio = |img: &[f32]| rmse_where(&s, img, near) / rmse_where(&s, img, |x, y| !near(x, y));
    let (t, w) = (
        ratio(&tiled.image.channels[0]),
        ratio(&whole.image.channels[0]),
    );
    eprintln!(
        "k {}: RMSE within 4 px of the cuts / elsewhere: tiled {t:.4}, whole frame {w:.4}",
        s.measured.grid.k
    );
    // Measured: 1.043 (the whole frame's own 1.028 is the content along those lines); with no
    // margin beyond the PSF radius and no cross-fade it is 1.27.
    assert!(t <= 1.05, "{t}");
}
