//! Radial (barrel or pincushion) lens distortion measured in advance (paper section 9), in the
//! Brown-Conrady form that lens calibration tools (OpenCV's `calibrateCamera`, for one) report:
//! a point at undistorted position `p_u` is imaged at
//! `p_d = c + (p_u - c) (1 + k1 r^2 + k2 r^4 + k3 r^6)`, `r = |p_u - c| / focal_px`.
//!
//! The camera and the PSD plate sit behind the same lens, so PSD readings (Eq. A1 maps volts
//! linearly onto the camera's pixels) are distorted positions too. The motion is affine in
//! undistorted coordinates: PSD positions are undistorted before the fit (`motion`), and every
//! PSF is the path `D(M(t)(U(p))) - p` of a distorted pixel `p` (`psf::raster`).

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The radial model of the calibration JSON (`"distortion"`), also the simulator's
/// `[rig.distortion]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadialDistortion {
    pub k1: f64,
    #[serde(default)]
    pub k2: f64,
    #[serde(default)]
    pub k3: f64,
    /// Distortion centre (principal point), image pixels.
    pub center_px: [f64; 2],
    /// Length in pixels that radii are measured in (the focal length in pixels, for
    /// coefficients from a camera calibration).
    pub focal_px: f64,
}

/// Newton steps of [`RadialDistortion::undistort`]; it converges in 3-5 inside the frame.
const NEWTON_STEPS: usize = 30;

impl RadialDistortion {
    /// The factor `1 + k1 r^2 + k2 r^4 + k3 r^6` at squared normalised radius `r2`.
    fn gain(&self, r2: f64) -> f64 {
        1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
    }

    /// `d r_d / d r_u = 1 + 3 k1 r^2 + 5 k2 r^4 + 7 k3 r^6`.
    fn slope(&self, r2: f64) -> f64 {
        1.0 + r2 * (3.0 * self.k1 + r2 * (5.0 * self.k2 + r2 * 7.0 * self.k3))
    }

    /// Undistorted to distorted (image) position.
    pub fn distort(&self, p: [f64; 2]) -> [f64; 2] {
        let [cx, cy] = self.center_px;
        let (dx, dy) = (p[0] - cx, p[1] - cy);
        let r2 = (dx * dx + dy * dy) / (self.focal_px * self.focal_px);
        let g = self.gain(r2);
        [cx + dx * g, cy + dy * g]
    }

    /// Distorted (image) to undistorted position: the radial equation solved by Newton's
    /// method, exact to round-off where the model does not fold (checked by [`Self::check`]).
    pub fn undistort(&self, p: [f64; 2]) -> [f64; 2] {
        let [cx, cy] = self.center_px;
        let (dx, dy) = (p[0] - cx, p[1] - cy);
        let rd = dx.hypot(dy) / self.focal_px;
        if rd == 0.0 {
            return p;
        }
        let mut r = rd;
        for _ in 0..NEWTON_STEPS {
            let r2 = r * r;
            let step = (r * self.gain(r2) - rd) / self.slope(r2);
            r -= step;
            if step.abs() <= 1e-15 * rd.max(1.0) {
                break;
            }
        }
        let s = r / rd;
        [cx + dx * s, cy + dy * s]
    }

    /// Largest displacement `|D(p) - p|` at the corners of a `width` x `height` frame.
    pub fn corner_shift_px(&self, width: f64, height: f64) -> f64 {
        let corners = [
            [0.0, 0.0],
            [width - 1.0, 0.0],
            [0.0, height - 1.0],
            [width - 1.0, height - 1.0],
        ];
        corners
            .iter()
            .map(|&p| {
                let q = self.undistort(p);
                (q[0] - p[0]).hypot(q[1] - p[1])
            })
            .fold(0.0, f64::max)
    }

    /// Checks that the model is finite and maps the frame one to one: the distorted radius must
    /// grow with the undistorted one out to the frame's farthest corner (plus 5 %, for light
    /// entering the frame during the exposure). `field` prefixes the field names in errors
    /// (`distortion` in a calibration, `rig.distortion` in a scene); `source` names the file.
    pub fn check(&self, width: f64, height: f64, source: &str, field: &str) -> Result<()> {
        for (name, v) in [("k1", self.k1), ("k2", self.k2), ("k3", self.k3)] {
            if !v.is_finite() {
                return Err(Error::input(
                    source,
                    format!("{field}.{name}"),
                    "must be finite",
                ));
            }
        }
        if !self.center_px.iter().all(|v| v.is_finite()) {
            return Err(Error::input(
                source,
                format!("{field}.center_px"),
                "must be finite",
            ));
        }
        if !(self.focal_px.is_finite() && self.focal_px > 0.0) {
            return Err(Error::input(
                source,
                format!("{field}.focal_px"),
                format!("must be positive and finite, got {}", self.focal_px),
            ));
        }
        let [cx, cy] = self.center_px;
        let reach = [[0.0, 0.0], [width, 0.0], [0.0, height], [width, height]]
            .iter()
            .map(|p| (p[0] - cx).hypot(p[1] - cy))
            .fold(0.0, f64::max)
            * 1.05
            / self.focal_px;
        // Walk the undistorted radius outward until the distorted one passes the frame's reach;
        // the slope must stay positive on the way (a polynomial with a positive slope grows
        // without bound, so the walk ends).
        let steps = 20_000;
        let dr = reach.max(1e-12) / 2_000.0;
        for i in 0..=steps {
            let r = i as f64 * dr;
            let r2 = r * r;
            if self.slope(r2) <= 0.0 {
                let terms = [
                    ("k1", 3.0 * self.k1 * r2),
                    ("k2", 5.0 * self.k2 * r2 * r2),
                    ("k3", 7.0 * self.k3 * r2 * r2 * r2),
                ];
                let worst = terms
                    .iter()
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .map_or("k1", |t| t.0);
                return Err(Error::input(
                    source,
                    format!("{field}.{worst}"),
                    format!(
                        "the radial model (k1 {}, k2 {}, k3 {}) folds the image: the distorted radius stops growing {:.1} px from the centre, inside the {width} x {height} frame (its farthest corner is {:.1} px away); coefficients are for radii in units of focal_px = {}",
                        self.k1,
                        self.k2,
                        self.k3,
                        r * self.focal_px,
                        reach / 1.05 * self.focal_px,
                        self.focal_px
                    ),
                ));
            }
            if r * self.gain(r2) >= reach {
                return Ok(());
            }
        }
        Err(Error::input(
            source,
            format!("{field}.k1"),
            format!(
                "the radial model (k1 {}, k2 {}, k3 {}) shrinks the frame by more than a factor of 10",
                self.k1, self.k2, self.k3
            ),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(k1: f64, k2: f64, k3: f64) -> RadialDistortion {
        RadialDistortion {
            k1,
            k2,
            k3,
            center_px: [250.0, 260.0],
            focal_px: 500.0,
        }
    }

    #[test]
    fn undistort_inverts_distort_across_the_frame() {
        for m in [
            model(0.03, 0.0, 0.0),
            model(-0.05, 0.01, -0.002),
            model(0.1, -0.02, 0.003),
        ] {
            m.check(512.0, 512.0, "cal", "distortion").unwrap();
            for &p in &[
                [0.0, 0.0],
                [511.0, 0.0],
                [250.0, 260.0],
                [400.0, 100.0],
                [0.0, 511.0],
            ] {
                let q = m.undistort(m.distort(p));
                assert!((q[0] - p[0]).hypot(q[1] - p[1]) < 1e-9, "{m:?} {p:?} {q:?}");
                let d = m.distort(m.undistort(p));
                assert!((d[0] - p[0]).hypot(d[1] - p[1]) < 1e-9, "{m:?} {p:?} {d:?}");
            }
        }
        // Pincushion (k1 > 0) pushes the corners out: their undistorted positions are inside.
        let m = model(0.03, 0.0, 0.0);
        let u = m.undistort([0.0, 0.0]);
        assert!(u[0] > 0.0 && u[1] > 0.0);
        let shift = m.corner_shift_px(512.0, 512.0);
        assert!(shift > 1.0 && shift < 10.0, "{shift}");
    }

    #[test]
    fn a_folding_model_is_an_error_naming_the_coefficient() {
        // r_d = r (1 - 0.5 r^2) stops growing at r = 0.816, 408 px: inside a 1024 frame.
        let err = model(-0.5, 0.0, 0.0)
            .check(1024.0, 1024.0, "cal.json", "distortion")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("cal.json") && err.contains("distortion.k1"),
            "{err}"
        );
        assert!(err.contains("folds"), "{err}");
        let err = model(0.01, -2.0, 0.0)
            .check(1024.0, 1024.0, "cal.json", "distortion")
            .unwrap_err()
            .to_string();
        assert!(err.contains("distortion.k2"), "{err}");
        // The same coefficients are fine on a frame small enough to stay inside the fold (the
        // distorted radius peaks at 272 px).
        RadialDistortion {
            center_px: [150.0, 150.0],
            ..model(-0.5, 0.0, 0.0)
        }
        .check(300.0, 300.0, "cal.json", "distortion")
        .unwrap();
        let err = RadialDistortion {
            focal_px: 0.0,
            ..model(0.0, 0.0, 0.0)
        }
        .check(10.0, 10.0, "cal.json", "distortion")
        .unwrap_err()
        .to_string();
        assert!(err.contains("distortion.focal_px"), "{err}");
        let err = model(f64::NAN, 0.0, 0.0)
            .check(10.0, 10.0, "s.toml", "rig.distortion")
            .unwrap_err()
            .to_string();
        assert!(err.contains("rig.distortion.k1"), "{err}");
    }
}
