//! The discrete image gradient of the TV term, Eq. (7)-(8): forward differences with a zero
//! difference across the last column/row (Neumann boundary). The range holds the x-differences
//! plane followed by the y-differences plane; the adjoint is minus the divergence.
//!
//! [`GradientGram`] is the TV term's normal operator `D* W D` (one weight per pixel for both
//! differences) in one pass over the rows: what `Gram::weighted(&gradient, w)` computes, with
//! the same operations in the same order (so the same values to the bit), reading the estimate
//! and the weights once instead of writing and reading a gradient of twice the frame three
//! times. At 20 MP it is one of the largest costs of a conjugate-gradient iteration besides `H`,
//! so its rows are written as loops over slices of one length, which vectorise, and compiled
//! for AVX2 where the processor has it (the same operations, so the same values).

use rayon::prelude::*;

use super::{reduce, reuse_buffer, Domain, LinearOperator};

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

    /// Row `y` of `|grad u|^2` into `out` (`width` values): the squares of the row's x and y
    /// differences as [`apply`](LinearOperator::apply) forms them, added (the same values as
    /// `gx * gx + gy * gy` from its planes), without writing the two planes.
    #[inline(always)]
    pub fn squared_row(&self, u: &[f32], y: usize, out: &mut [f32]) {
        let (w, h) = (self.width, self.height);
        let row = &u[y * w..(y + 1) * w];
        let out = &mut out[..w];
        if y + 1 < h {
            let next = &u[(y + 1) * w..(y + 2) * w];
            for ((o, &n), &r) in out.iter_mut().zip(next).zip(row) {
                let d = n - r;
                *o = d * d;
            }
        } else {
            out.fill(0.0);
        }
        // Across the row; the last column's difference is 0.
        for ((o, &b), &a) in out.iter_mut().zip(&row[1..]).zip(row) {
            let d = b - a;
            *o += d * d;
        }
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

/// `D* diag(w, w) D` on a `width` x `height` image, `w` one weight per pixel.
pub struct GradientGram {
    pub grad: Gradient,
    weights: Vec<f32>,
}

impl GradientGram {
    /// The operator with every weight 1 (set them with [`Self::weights_mut`]).
    pub fn new(grad: Gradient) -> Self {
        GradientGram {
            weights: vec![1.0; grad.domain_len()],
            grad,
        }
    }

    /// The operator with its weights in `weights` ([`reuse_buffer`]: the memory, and what it
    /// holds, kept where it holds the domain; else all 0), to be set before it is applied;
    /// [`Self::into_weights`] gives the vector back for the next.
    pub fn with_weights(grad: Gradient, weights: Vec<f32>) -> Self {
        GradientGram {
            weights: reuse_buffer(weights, grad.domain_len()),
            grad,
        }
    }

    pub fn weights_mut(&mut self) -> &mut [f32] {
        &mut self.weights
    }

    /// The weights' vector.
    pub fn into_weights(self) -> Vec<f32> {
        self.weights
    }
}

impl GradientGram {
    /// Row `y` of `D* W D u` into `out` (`width` values).
    #[inline(always)]
    fn row(&self, u: &[f32], y: usize, out: &mut [f32]) {
        let (w, h) = (self.grad.width, self.grad.height);
        let weights = &self.weights;
        // The weighted differences as `Gram` forms them: `w (u[x + 1] - u[x])` across a row,
        // zero across the last column; `w (u[y + 1] - u[y])` down a column, zero below the
        // last row.
        let row = &u[y * w..(y + 1) * w];
        let wr = &weights[y * w..(y + 1) * w];
        let out = &mut out[..w];
        // out[x] = d[x - 1] - d[x] with d[x] = (row[x + 1] - row[x]) wr[x], d[-1] = d[w - 1] =
        // 0: the ends apart, the interior in slices of one length, which vectorise.
        if w == 1 {
            out[0] = 0.0;
        } else {
            out[0] = 0.0 - (row[1] - row[0]) * wr[0];
            let n = w - 2;
            let (a, b, c) = (&row[..n], &row[1..n + 1], &row[2..]);
            let (wl, wh) = (&wr[..n], &wr[1..n + 1]);
            for (i, o) in out[1..n + 1].iter_mut().enumerate() {
                *o = (b[i] - a[i]) * wl[i] - (c[i] - b[i]) * wh[i];
            }
            out[w - 1] = (row[w - 1] - row[w - 2]) * wr[w - 2] - 0.0;
        }
        if y + 1 < h {
            let next = &u[(y + 1) * w..(y + 2) * w];
            for ((o, (&n, &r)), &wr) in out.iter_mut().zip(next.iter().zip(row)).zip(wr) {
                *o -= (n - r) * wr;
            }
        }
        if y > 0 {
            let above = &u[(y - 1) * w..y * w];
            let wa = &weights[(y - 1) * w..y * w];
            for ((o, (&r, &a)), &wa) in out.iter_mut().zip(row.iter().zip(above)).zip(wa) {
                *o += (r - a) * wa;
            }
        }
    }

    /// One row `y` of [`add_to`](Self::add_to): `out += c (D* W D u)[row y]`, with `term` a
    /// row of scratch; returns the row's `u . out` if `dot`.
    #[inline(always)]
    fn add_row(
        &self,
        u: &[f32],
        y: usize,
        term: &mut [f32],
        out: &mut [f32],
        c: f32,
        dot: bool,
    ) -> f64 {
        let w = self.grad.width;
        self.row(u, y, term);
        for (o, &t) in out.iter_mut().zip(term.iter()) {
            *o += c * t;
        }
        if dot {
            reduce::products4(&u[y * w..(y + 1) * w], out)
        } else {
            0.0
        }
    }

    /// [`Self::add_row`] compiled for AVX2 and FMA (the same operations in the same order, so
    /// the same values).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn add_row_wide(
        &self,
        u: &[f32],
        y: usize,
        term: &mut [f32],
        out: &mut [f32],
        c: f32,
        dot: bool,
    ) -> f64 {
        self.add_row(u, y, term, out, c, dot)
    }

    /// [`Self::row`] compiled for AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_wide(&self, u: &[f32], y: usize, out: &mut [f32]) {
        self.row(u, y, out)
    }

    /// [`Self::row`], wide where the processor allows.
    #[inline(always)]
    fn row_any(&self, wide: bool, u: &[f32], y: usize, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if wide {
            // SAFETY: the processor has AVX2 and FMA (`simd::wide`).
            return unsafe { self.row_wide(u, y, out) };
        }
        let _ = wide;
        self.row(u, y, out)
    }

    pub fn add_to(&self, u: &[f32], out: &mut [f32], c: f32, dot: bool) -> f64 {
        let (w, wide) = (self.grad.width, super::simd::wide());
        let sums: Vec<f64> = out
            .par_chunks_mut(w)
            .enumerate()
            .map_init(
                || vec![0.0f32; w],
                |term, (y, out)| {
                    #[cfg(target_arch = "x86_64")]
                    if wide {
                        // SAFETY: the processor has AVX2 and FMA (`simd::wide`).
                        return unsafe { self.add_row_wide(u, y, term, out, c, dot) };
                    }
                    self.add_row(u, y, term, out, c, dot)
                },
            )
            .collect();
        sums.iter().sum()
    }
}

impl LinearOperator for GradientGram {
    fn domain_len(&self) -> usize {
        self.grad.domain_len()
    }

    fn range_len(&self) -> usize {
        self.grad.domain_len()
    }

    fn apply(&self, u: &[f32], out: &mut [f32]) {
        let (w, wide) = (self.grad.width, super::simd::wide());
        out.par_chunks_mut(w)
            .enumerate()
            .for_each(|(y, out)| self.row_any(wide, u, y, out));
    }

    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        self.apply(y, x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::{dot_test, Gram};

    #[test]
    fn the_fused_gram_is_grams_weighted_gradient_to_the_bit_and_self_adjoint() {
        for (w, h) in [(1, 1), (1, 6), (7, 1), (7, 5), (33, 18)] {
            let grad = Gradient {
                width: w,
                height: h,
            };
            let n = w * h;
            let weights: Vec<f32> = (0..n).map(|i| 0.1 + ((i * 13) % 7) as f32 * 0.3).collect();
            let u: Vec<f32> = (0..n).map(|i| ((i * 29) % 17) as f32 / 5.0 - 1.5).collect();
            let mut fused = GradientGram::new(grad);
            fused.weights_mut().copy_from_slice(&weights);
            let gram = Gram::weighted(&grad, weights);
            let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
            fused.apply(&u, &mut a);
            gram.apply(&u, &mut b);
            assert_eq!(a, b, "{w} x {h}");
            assert!(dot_test(&fused, 5) < 1e-5, "{w} x {h}");
        }
    }

    #[test]
    fn adding_the_term_is_apply_then_a_scaled_sum_to_the_bit_and_its_dot_is_u_dot_out() {
        for (w, h) in [(1, 1), (7, 5), (33, 18)] {
            let grad = Gradient {
                width: w,
                height: h,
            };
            let n = w * h;
            let mut fused = GradientGram::new(grad);
            fused
                .weights_mut()
                .iter_mut()
                .enumerate()
                .for_each(|(i, v)| *v = 0.2 + (i % 5) as f32);
            let u: Vec<f32> = (0..n).map(|i| ((i * 31) % 19) as f32 / 7.0 - 1.0).collect();
            let start: Vec<f32> = (0..n).map(|i| (i % 3) as f32 - 0.7).collect();
            let mut term = vec![0.0; n];
            fused.apply(&u, &mut term);
            let expect: Vec<f32> = start.iter().zip(&term).map(|(s, t)| s + 0.3 * t).collect();
            let mut out = start.clone();
            let d = fused.add_to(&u, &mut out, 0.3, true);
            assert_eq!(out, expect, "{w} x {h}");
            let reference = crate::operator::dot(&u, &out);
            assert!(
                (d - reference).abs() <= 1e-9 * reference.abs().max(1.0),
                "{d} {reference}"
            );
            let mut again = start.clone();
            assert_eq!(fused.add_to(&u, &mut again, 0.3, false), 0.0);
            assert_eq!(again, expect);
        }
    }

    #[test]
    fn squared_rows_are_the_planes_squares_summed_to_the_bit() {
        for (w, h) in [(1, 1), (1, 6), (7, 1), (7, 5), (33, 18)] {
            let grad = Gradient {
                width: w,
                height: h,
            };
            let n = w * h;
            let u: Vec<f32> = (0..n).map(|i| ((i * 37) % 23) as f32 / 3.0 - 2.9).collect();
            let mut g = vec![0.0; 2 * n];
            grad.apply(&u, &mut g);
            let (gx, gy) = g.split_at(n);
            let expect: Vec<f32> = (0..n).map(|i| gx[i] * gx[i] + gy[i] * gy[i]).collect();
            let mut got = vec![f32::NAN; n];
            for (y, row) in got.chunks_mut(w).enumerate() {
                grad.squared_row(&u, y, row);
            }
            assert_eq!(got, expect, "{w} x {h}");
        }
    }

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
