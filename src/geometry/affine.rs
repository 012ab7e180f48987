//! The affine image motion of Eq. (6): `[x', y'] = [[a, b], [d, e]] [x, y] + [c, f]`.

use serde::{Deserialize, Serialize};

/// An affine map of the image plane, Eq. (6). Maps a pixel's position at exposure start to its
/// position at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Affine {
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub d: f64,
    pub e: f64,
    pub f: f64,
}

impl Affine {
    pub const IDENTITY: Affine = Affine {
        a: 1.0,
        b: 0.0,
        c: 0.0,
        d: 0.0,
        e: 1.0,
        f: 0.0,
    };

    pub fn translation(dx: f64, dy: f64) -> Self {
        Affine {
            c: dx,
            f: dy,
            ..Self::IDENTITY
        }
    }

    /// Rotation by `angle` (radians, x toward y) and uniform `scale` about `center`, then a shift.
    pub fn similarity_about(center: [f64; 2], angle: f64, scale: f64, shift: [f64; 2]) -> Self {
        let (s, c) = angle.sin_cos();
        let (a, b, d, e) = (scale * c, -scale * s, scale * s, scale * c);
        Affine {
            a,
            b,
            c: center[0] - a * center[0] - b * center[1] + shift[0],
            d,
            e,
            f: center[1] - d * center[0] - e * center[1] + shift[1],
        }
    }

    /// Applies the map to a point.
    #[inline]
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        [
            self.a * p[0] + self.b * p[1] + self.c,
            self.d * p[0] + self.e * p[1] + self.f,
        ]
    }

    /// Displacement `M(p) - p` of a point.
    #[inline]
    pub fn displacement(&self, p: [f64; 2]) -> [f64; 2] {
        let q = self.apply(p);
        [q[0] - p[0], q[1] - p[1]]
    }

    /// `self ∘ first`: apply `first`, then `self`.
    pub fn compose(&self, first: &Affine) -> Affine {
        Affine {
            a: self.a * first.a + self.b * first.d,
            b: self.a * first.b + self.b * first.e,
            c: self.a * first.c + self.b * first.f + self.c,
            d: self.d * first.a + self.e * first.d,
            e: self.d * first.b + self.e * first.e,
            f: self.d * first.c + self.e * first.f + self.f,
        }
    }

    /// The inverse map, or `None` when the linear part is singular.
    pub fn inverse(&self) -> Option<Affine> {
        let det = self.a * self.e - self.b * self.d;
        if !det.is_finite() || det.abs() < 1e-12 {
            return None;
        }
        let (a, b, d, e) = (self.e / det, -self.b / det, -self.d / det, self.a / det);
        Some(Affine {
            a,
            b,
            c: -(a * self.c + b * self.f),
            d,
            e,
            f: -(d * self.c + e * self.f),
        })
    }

    /// Linear interpolation of the parameters: `(1 - w) self + w other`.
    pub fn lerp(&self, other: &Affine, w: f64) -> Affine {
        let l = |p: f64, q: f64| p + w * (q - p);
        Affine {
            a: l(self.a, other.a),
            b: l(self.b, other.b),
            c: l(self.c, other.c),
            d: l(self.d, other.d),
            e: l(self.e, other.e),
            f: l(self.f, other.f),
        }
    }

    /// Weighted accumulation `self + w other` (for averaging maps, which is exact for the mean
    /// position of every point because the maps are affine).
    pub fn add_scaled(&self, other: &Affine, w: f64) -> Affine {
        Affine {
            a: self.a + w * other.a,
            b: self.b + w * other.b,
            c: self.c + w * other.c,
            d: self.d + w * other.d,
            e: self.e + w * other.e,
            f: self.f + w * other.f,
        }
    }

    pub const ZERO: Affine = Affine {
        a: 0.0,
        b: 0.0,
        c: 0.0,
        d: 0.0,
        e: 0.0,
        f: 0.0,
    };

    pub fn is_finite(&self) -> bool {
        [self.a, self.b, self.c, self.d, self.e, self.f]
            .iter()
            .all(|v| v.is_finite())
    }

    /// Largest distance between the images of a point under `self` and `other` over the
    /// rectangle `[0, w] x [0, h]`; the difference of two affine maps is affine, so the maximum
    /// of its norm is at a corner.
    pub fn max_distance_on_rect(&self, other: &Affine, w: f64, h: f64) -> f64 {
        [[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]
            .iter()
            .map(|&p| {
                let (q, r) = (self.apply(p), other.apply(p));
                (q[0] - r[0]).hypot(q[1] - r[1])
            })
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compose_and_inverse_agree_with_pointwise_application() {
        let m = Affine::similarity_about([10.0, 20.0], 0.1, 1.02, [3.0, -1.0]);
        let n = Affine {
            a: 1.01,
            b: 0.02,
            c: -4.0,
            d: -0.03,
            e: 0.99,
            f: 2.0,
        };
        let p = [7.0, -3.0];
        let q = m.compose(&n).apply(p);
        let r = m.apply(n.apply(p));
        assert!((q[0] - r[0]).abs() < 1e-12 && (q[1] - r[1]).abs() < 1e-12);
        let back = m.inverse().unwrap().apply(m.apply(p));
        assert!((back[0] - p[0]).abs() < 1e-12 && (back[1] - p[1]).abs() < 1e-12);
        let c = m.apply([10.0, 20.0]);
        assert!((c[0] - 13.0).abs() < 1e-12 && (c[1] - 19.0).abs() < 1e-12);
    }
}
