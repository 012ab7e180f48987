//! A synthetic rig for tests: a calibration for three (or more) PSDs, features at known pixel
//! positions, and the PSD stream of a known motion (noise-free unless noise is added).

#![allow(dead_code)]

use svdeblur::geometry::Affine;
use svdeblur::sensor::calibration::{CalibrationPair, CalibrationRecord, ImageSize, PsdRecord};
use svdeblur::sensor::{Calibration, PsdStream};
use svdeblur::simulate::render::psd_stream;

pub struct Rig {
    pub width: usize,
    pub height: usize,
    pub calibration: Calibration,
    pub features: Vec<[f64; 2]>,
}

/// Three PSDs near three corners of a `width x height` frame, each calibrated by two pairs
/// with its own scale and mounting angle (about 20 px/V, so ±10 V spans ±200 px).
pub fn rig(width: usize, height: usize) -> Rig {
    let (w, h) = (width as f64, height as f64);
    let features = vec![
        [0.15 * w, 0.2 * h],
        [0.85 * w, 0.25 * h],
        [0.4 * w, 0.85 * h],
    ];
    rig_with_features(width, height, features)
}

pub fn rig_with_features(width: usize, height: usize, features: Vec<[f64; 2]>) -> Rig {
    let psds = features
        .iter()
        .enumerate()
        .map(|(i, &f)| {
            let scale = 20.0 + i as f64;
            let theta = 0.02 * (i as f64 - 1.0);
            let (s, c) = f64::sin_cos(theta);
            let to_px = |v: [f64; 2]| {
                [
                    f[0] + scale * (c * v[0] - s * v[1]),
                    f[1] + scale * (s * v[0] + c * v[1]),
                ]
            };
            let (v1, v2) = ([-2.0, 1.0], [3.0, -1.5]);
            PsdRecord {
                id: format!("p{i}"),
                pairs: vec![
                    CalibrationPair {
                        volts: v1,
                        px: to_px(v1),
                    },
                    CalibrationPair {
                        volts: v2,
                        px: to_px(v2),
                    },
                ],
                scale_px_per_v: None,
                theta_rad: None,
                center_px: None,
                l_mm: None,
                sum_valid_v: None,
                range_v: None,
            }
        })
        .collect();
    let record = CalibrationRecord {
        image: ImageSize {
            width: width as u32,
            height: height as u32,
        },
        psds,
    };
    Rig {
        width,
        height,
        calibration: Calibration::from_record(&record).unwrap(),
        features,
    }
}

impl Rig {
    /// The stream of `motion(s)` (s = t / exposure in [0, 1]) sampled at `rate` Hz for `seconds`.
    pub fn stream(
        &self,
        seconds: f64,
        rate: f64,
        motion: impl Fn(f64) -> Affine,
    ) -> (PsdStream, Vec<Affine>) {
        let n = (seconds * rate).round() as usize + 1;
        let t: Vec<f64> = (0..n).map(|j| j as f64 / rate).collect();
        let maps: Vec<Affine> = t.iter().map(|&tj| motion(tj / seconds)).collect();
        (
            psd_stream(&self.calibration, &self.features, &t, &maps, 3.0),
            maps,
        )
    }
}

/// Mass centroid and covariance of a `k x k` kernel, in displacement coordinates.
pub fn moments(kernel: &[f32], k: usize) -> ([f64; 2], [[f64; 2]; 2]) {
    let r = (k / 2) as f64;
    let (mut m, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (j, &v) in kernel.iter().enumerate() {
        let (x, y) = ((j % k) as f64 - r, (j / k) as f64 - r);
        m += v as f64;
        sx += v as f64 * x;
        sy += v as f64 * y;
    }
    let (cx, cy) = (sx / m, sy / m);
    let mut cov = [[0.0; 2]; 2];
    for (j, &v) in kernel.iter().enumerate() {
        let (x, y) = ((j % k) as f64 - r - cx, (j / k) as f64 - r - cy);
        cov[0][0] += v as f64 * x * x;
        cov[0][1] += v as f64 * x * y;
        cov[1][1] += v as f64 * y * y;
    }
    for row in &mut cov {
        for c in row.iter_mut() {
            *c /= m;
        }
    }
    cov[1][0] = cov[0][1];
    ([cx, cy], cov)
}

/// Every kernel of `grid` is finite, non-negative and sums to 1.
pub fn assert_normalised(grid: &svdeblur::psf::PsfGrid) {
    for iy in 0..grid.gy() {
        for ix in 0..grid.gx() {
            let k = grid.kernel(iy, ix);
            assert!(k.iter().all(|v| v.is_finite() && *v >= 0.0));
            let s: f64 = k.iter().map(|&v| v as f64).sum();
            assert!((s - 1.0).abs() < 1e-5, "PSF ({iy}, {ix}) sums to {s}");
        }
    }
}
