//! The discrete image gradient of the TV term, Eq. (7)-(8): forward differences with a zero
//! difference across the last column/row (Neumann boundary). The range holds the x-differences
//! plane followed by the y-differences plane; the adjoint is minus the divergence.

use rayon::prelude::*;

use super::{Domain, LinearOperator};

/// Forward differences on a `width` x `height` image.
#[derive(Debug, Clone, Copy)]
pub struct Gradient {
    pub width: usize,
    pub height: usize,
}

impl Gradient {
    /// The gradient over a blur operator's domain (the estimate's image).
    pub fn on(domain: &Domain) -> Self {
        let (width, height) = domain.size();
        Gradient { width, height }
    }
}

impl LinearOperator for Gradient {
    fn domain_len(&self) -> usize {
        self.width * self.height
    }

    fn range_len(&self) -> usize {
        2 * self.width * self.height
    }

    fn apply(&self, u: &[f32], g: &mut [f32]) {
        let (w, h) = (self.width, self.height);
        let (gx, gy) = g.split_at_mut(w * h);
        gx.par_chunks_mut(w)
            .zip(gy.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (rx, ry))| {
                let row = &u[y * w..(y + 1) * w];
                for x in 0..w - 1 {
                    rx[x] = row[x + 1] - row[x];
                }
                rx[w - 1] = 0.0;
                if y + 1 < h {
                    let next = &u[(y + 1) * w..(y + 2) * w];
                    for x in 0..w {
                        ry[x] = next[x] - row[x];
                    }
                } else {
                    ry.iter_mut().for_each(|v| *v = 0.0);
                }
            });
    }

    fn adjoint(&self, g: &[f32], u: &mut [f32]) {
        let (w, h) = (self.width, self.height);
        let (gx, gy) = g.split_at(w * h);
        u.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            let rx = &gx[y * w..(y + 1) * w];
            for x in 0..w {
                let left = if x > 0 { rx[x - 1] } else { 0.0 };
                let here = if x + 1 < w { rx[x] } else { 0.0 };
                out[x] = left - here;
            }
            let ry = &gy[y * w..(y + 1) * w];
            if y + 1 < h {
                out.iter_mut().zip(ry).for_each(|(o, &v)| *o -= v);
            }
            if y > 0 {
                let above = &gy[(y - 1) * w..y * w];
                out.iter_mut().zip(above).for_each(|(o, &v)| *o += v);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;

    #[test]
    fn gradient_passes_the_dot_test() {
        for (w, h) in [(1, 1), (7, 5), (32, 17)] {
            let g = Gradient {
                width: w,
                height: h,
            };
            assert!(dot_test(&g, 3) < 1e-5, "{w} x {h}");
        }
    }

    #[test]
    fn gradient_of_a_ramp_is_constant_inside() {
        let g = Gradient {
            width: 4,
            height: 3,
        };
        let u: Vec<f32> = (0..12)
            .map(|i| (i % 4) as f32 * 2.0 + (i / 4) as f32)
            .collect();
        let mut out = vec![0.0; 24];
        g.apply(&u, &mut out);
        assert_eq!(&out[0..4], &[2.0, 2.0, 2.0, 0.0]);
        assert_eq!(&out[12..16], &[1.0; 4]);
        assert_eq!(&out[20..24], &[0.0; 4]);
    }
}
