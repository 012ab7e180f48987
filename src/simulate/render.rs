//! Exact forward rendering for simulation and tests, independent of the PSF-grid model:
//! the blurred frame integrates the warped scene over the exposure (Eq. 5 without any PSF
//! approximation), and the PSD stream reports where each tracking feature is at every sample.

use rayon::prelude::*;

use crate::geometry::Affine;
use crate::sensor::{Calibration, PsdChannel, PsdStream, RadialDistortion};

/// A scene larger than the frame: `data` is `width x height`, and frame pixel `(0, 0)` sits at
/// canvas pixel `(margin, margin)`, so light can enter the frame from outside it.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub margin: usize,
    pub data: Vec<f32>,
}

impl Canvas {
    /// A dark canvas for a `frame_width` x `frame_height` frame with `margin` pixels around it.
    pub fn dark(frame_width: usize, frame_height: usize, margin: usize) -> Self {
        let (width, height) = (frame_width + 2 * margin, frame_height + 2 * margin);
        Canvas {
            width,
            height,
            margin,
            data: vec![0.0; width * height],
        }
    }

    /// Adds a Gaussian spot of peak `peak` and width `sigma` centred at frame coordinates
    /// `center`, integrated over each pixel (so small spots keep their flux), out to 5 sigma.
    pub fn add_gaussian_spot(&mut self, center: [f64; 2], peak: f64, sigma: f64) {
        let flux = peak * std::f64::consts::TAU * sigma * sigma;
        let reach = 5.0 * sigma + 1.0;
        let m = self.margin as f64;
        let (cx, cy) = (center[0] + m, center[1] + m);
        let span = |c: f64, len: usize| {
            let lo = (c - reach).floor().max(0.0);
            let hi = (c + reach).ceil().min(len as f64 - 1.0);
            (lo as usize, hi as usize, lo <= hi)
        };
        let ((x0, x1, okx), (y0, y1, oky)) = (span(cx, self.width), span(cy, self.height));
        if !(okx && oky) {
            return;
        }
        let share = |c: f64, i: usize| {
            normal_cdf((i as f64 + 0.5 - c) / sigma) - normal_cdf((i as f64 - 0.5 - c) / sigma)
        };
        let wx: Vec<f64> = (x0..=x1).map(|i| share(cx, i)).collect();
        for y in y0..=y1 {
            let wy = flux * share(cy, y);
            let row = &mut self.data[y * self.width..][x0..=x1];
            for (v, w) in row.iter_mut().zip(&wx) {
                *v += (wy * w) as f32;
            }
        }
    }

    /// Bilinear sample at frame coordinates `(x, y)`; zero outside the canvas.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let (cx, cy) = (x + self.margin as f64, y + self.margin as f64);
        if !(cx >= 0.0 && cy >= 0.0) {
            return 0.0;
        }
        // Truncation is the floor here (both are non-negative) and, unlike `floor`, needs no
        // library call on baseline x86-64: this is the simulator's innermost loop.
        let (x0, y0) = (cx as usize, cy as usize);
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return 0.0;
        }
        let (fx, fy) = ((cx - x0 as f64) as f32, (cy - y0 as f64) as f32);
        let i = y0 * self.width + x0;
        let d = &self.data;
        let top = d[i] + fx * (d[i + 1] - d[i]);
        let bottom = d[i + self.width] + fx * (d[i + self.width + 1] - d[i + self.width]);
        top + fy * (bottom - top)
    }

    /// The frame as the scene was at exposure start (the truth a restoration aims at).
    pub fn frame(&self, width: usize, height: usize) -> Vec<f32> {
        let m = self.margin;
        (0..height)
            .flat_map(|y| (0..width).map(move |x| (x, y)))
            .map(|(x, y)| self.data[(y + m) * self.width + x + m])
            .collect()
    }
}

impl Canvas {
    /// The frame at exposure start seen through `lens`: frame pixel `p` shows the canvas at the
    /// undistorted position `U(p)` (bilinear).
    pub fn frame_through(&self, lens: &RadialDistortion, width: usize, height: usize) -> Vec<f32> {
        (0..height)
            .flat_map(|y| (0..width).map(move |x| (x, y)))
            .map(|(x, y)| {
                let q = lens.undistort([x as f64, y as f64]);
                self.sample(q[0], q[1])
            })
            .collect()
    }
}

/// Standard normal cumulative distribution, from the complementary error function of
/// Numerical Recipes (`erfcc`, fractional error below 1.2e-7).
pub fn normal_cdf(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -1.26551223
        + t * (1.00002368
            + t * (0.37409196
                + t * (0.09678418
                    + t * (-0.18628806
                        + t * (0.27886807
                            + t * (-1.13520398
                                + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
    let erfc = t * (-z * z + poly).exp();
    if x >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    }
}

/// The blurred frame `z(p) = mean_t u(M_t^{-1} p)` over the given instants (equal dwell each;
/// pass the mid-points of equal time steps). `M_t` maps exposure-start positions to positions at
/// `t`, so frame pixel `p` sees at `t` the scene point that started at `M_t^{-1} p`.
pub fn warp_integrate(
    canvas: &Canvas,
    transforms: &[Affine],
    width: usize,
    height: usize,
) -> Vec<f32> {
    let inverses: Vec<Affine> = transforms
        .iter()
        .map(|m| m.inverse().expect("simulated motion maps are invertible"))
        .collect();
    let norm = 1.0 / inverses.len().max(1) as f32;
    let mut out = vec![0.0f32; width * height];
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        for inv in &inverses {
            // Along a row the source point moves by (a, d) per pixel.
            let start = inv.apply([0.0, y as f64]);
            let (mut sx, mut sy) = (start[0], start[1]);
            for v in row.iter_mut() {
                *v += canvas.sample(sx, sy);
                sx += inv.a;
                sy += inv.d;
            }
        }
        row.iter_mut().for_each(|v| *v *= norm);
    });
    out
}

/// [`warp_integrate`] through `lens`: frame pixel `p` sees at `t` the canvas point
/// `M_t^{-1}(U(p))`, `U` undoing the lens's distortion. Without a lens, [`warp_integrate`].
pub fn warp_integrate_through(
    canvas: &Canvas,
    transforms: &[Affine],
    lens: Option<&RadialDistortion>,
    width: usize,
    height: usize,
) -> Vec<f32> {
    let Some(lens) = lens else {
        return warp_integrate(canvas, transforms, width, height);
    };
    let inverses: Vec<Affine> = transforms
        .iter()
        .map(|m| m.inverse().expect("simulated motion maps are invertible"))
        .collect();
    let norm = 1.0 / inverses.len().max(1) as f32;
    let mut out = vec![0.0f32; width * height];
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        let undistorted: Vec<[f64; 2]> = (0..width)
            .map(|x| lens.undistort([x as f64, y as f64]))
            .collect();
        for inv in &inverses {
            for (v, &q) in row.iter_mut().zip(&undistorted) {
                let s = inv.apply(q);
                *v += canvas.sample(s[0], s[1]);
            }
        }
        row.iter_mut().for_each(|v| *v *= norm);
    });
    out
}

/// The noise-free PSD stream of features at exposure-start pixel positions `features` (one per
/// calibrated PSD, in calibration order), moving with `transforms` at times `t`: each reading
/// is the feature's pixel position mapped to volts by the inverse of Eq. (A1). `sum_v` is the
/// sum output reported for a fully tracked spot.
pub fn psd_stream(
    calibration: &Calibration,
    features: &[[f64; 2]],
    t: &[f64],
    transforms: &[Affine],
    sum_v: f64,
) -> PsdStream {
    let channels = calibration
        .psds
        .iter()
        .zip(features)
        .map(|(cal, &f)| {
            let (x, y): (Vec<f64>, Vec<f64>) = transforms
                .iter()
                .map(|m| {
                    let v = cal.to_volts(m.apply(f));
                    (v[0], v[1])
                })
                .unzip();
            PsdChannel {
                id: cal.id.clone(),
                tile: None,
                x,
                y,
                sum: Some(vec![sum_v; t.len()]),
            }
        })
        .collect();
    PsdStream {
        t: t.to_vec(),
        channels,
    }
}
