//! Operators composed from operators, so a solver's system is written once for any blur `H`:
//! the weighted Gram operator `A* W A` ([`Gram`], the normal operator of a least-squares term,
//! `W = I` unless weights are given) and the weighted sum `A + c B` ([`Sum`]) of two operators
//! with one domain and one range. The TV step of Eq. (8), `H* H + lambda D* W D`, is
//! `Sum(Gram(H), lambda, Gram(D, W))` in value; its solver fuses the sum's second term into
//! the first's result (`restore::tv::StepSystem`). Each owns the one intermediate vector it
//! needs, allocated when it is built, so applying it allocates nothing. [`Timed`] is an operator itself with a
//! clock: how much of a solve its applications took, measured inside the solve.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use rayon::prelude::*;

use super::{reuse_buffer, LinearOperator};

/// `A* W A` for an operator `A` and a diagonal `W` on its range (self-adjoint; positive
/// semi-definite for non-negative weights).
pub struct Gram<'a> {
    a: &'a dyn LinearOperator,
    /// The diagonal of `W`, repeated over each consecutive block of `weights.len()` range
    /// values (a gradient's x and y planes share one weight per pixel); empty: `W = I`.
    weights: Vec<f32>,
    /// `A x` (range of `A`).
    scratch: Mutex<Vec<f32>>,
}

impl<'a> Gram<'a> {
    /// `A* A`.
    pub fn new(a: &'a dyn LinearOperator) -> Self {
        Self::weighted(a, Vec::new())
    }

    /// `A* W A` with `W`'s diagonal `weights`, repeated over the range of `a` in blocks of
    /// `weights.len()` values, which must divide `a.range_len()`.
    pub fn weighted(a: &'a dyn LinearOperator, weights: Vec<f32>) -> Self {
        assert!(
            weights.is_empty() || a.range_len().is_multiple_of(weights.len()),
            "Gram: {} weights do not tile a range of {}",
            weights.len(),
            a.range_len()
        );
        Gram {
            a,
            weights,
            scratch: Mutex::new(vec![0.0; a.range_len()]),
        }
    }

    /// `A* A` with `A x` formed in `scratch` ([`reuse_buffer`]: its memory kept where it holds
    /// `A`'s range), which [`Self::into_scratch`] gives back for the next Gram.
    pub fn with_scratch(a: &'a dyn LinearOperator, scratch: Vec<f32>) -> Self {
        Gram {
            a,
            weights: Vec::new(),
            scratch: Mutex::new(reuse_buffer(scratch, a.range_len())),
        }
    }

    /// The vector `A x` was formed in.
    pub fn into_scratch(self) -> Vec<f32> {
        self.scratch.into_inner().unwrap_or_else(|e| e.into_inner())
    }

    /// The diagonal of `W` (one block), to be changed in place between applications.
    pub fn weights_mut(&mut self) -> &mut [f32] {
        &mut self.weights
    }
}

impl LinearOperator for Gram<'_> {
    fn domain_len(&self) -> usize {
        self.a.domain_len()
    }

    fn range_len(&self) -> usize {
        self.a.domain_len()
    }

    fn apply(&self, x: &[f32], y: &mut [f32]) {
        let mut ax = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        self.a.apply(x, &mut ax);
        if !self.weights.is_empty() {
            let w = &self.weights;
            ax.par_chunks_mut(w.len()).for_each(|block| {
                block.iter_mut().zip(w).for_each(|(v, &w)| *v *= w);
            });
        }
        self.a.adjoint(&ax, y);
    }

    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        self.apply(y, x)
    }
}

/// `A + c B` for operators `A` and `B` of one domain and one range.
pub struct Sum<A, B> {
    pub a: A,
    pub b: B,
    c: f32,
    /// `B x` or `B* y` (the larger of domain and range).
    scratch: Mutex<Vec<f32>>,
}

impl<A: LinearOperator, B: LinearOperator> Sum<A, B> {
    pub fn new(a: A, c: f32, b: B) -> Self {
        assert_eq!(a.domain_len(), b.domain_len(), "Sum: domain lengths");
        assert_eq!(a.range_len(), b.range_len(), "Sum: range lengths");
        let n = a.domain_len().max(a.range_len());
        Sum {
            a,
            b,
            c,
            scratch: Mutex::new(vec![0.0; n]),
        }
    }
}

/// `y += c s`.
fn add_scaled(y: &mut [f32], c: f32, s: &[f32]) {
    y.par_iter_mut().zip(s).for_each(|(y, &s)| *y += c * s);
}

impl<A: LinearOperator, B: LinearOperator> LinearOperator for Sum<A, B> {
    fn domain_len(&self) -> usize {
        self.a.domain_len()
    }

    fn range_len(&self) -> usize {
        self.a.range_len()
    }

    fn apply(&self, x: &[f32], y: &mut [f32]) {
        let mut s = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        let s = &mut s[..self.range_len()];
        self.a.apply(x, y);
        self.b.apply(x, s);
        add_scaled(y, self.c, s);
    }

    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        let mut s = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        let s = &mut s[..self.domain_len()];
        self.a.adjoint(y, x);
        self.b.adjoint(y, s);
        add_scaled(x, self.c, s);
    }
}

/// `A` itself, adding the wall time of each application (`apply` and `adjoint`) to its clock.
pub struct Timed<'a> {
    a: &'a dyn LinearOperator,
    nanos: AtomicU64,
}

impl<'a> Timed<'a> {
    pub fn new(a: &'a dyn LinearOperator) -> Self {
        Timed {
            a,
            nanos: AtomicU64::new(0),
        }
    }

    /// Seconds spent in the applications so far.
    pub fn seconds(&self) -> f64 {
        self.nanos.load(Ordering::Relaxed) as f64 * 1e-9
    }

    fn time(&self, f: impl FnOnce()) {
        let t = Instant::now();
        f();
        let nanos = u64::try_from(t.elapsed().as_nanos()).unwrap_or(u64::MAX);
        self.nanos.fetch_add(nanos, Ordering::Relaxed);
    }
}

impl LinearOperator for Timed<'_> {
    fn domain_len(&self) -> usize {
        self.a.domain_len()
    }

    fn range_len(&self) -> usize {
        self.a.range_len()
    }

    fn apply(&self, x: &[f32], y: &mut [f32]) {
        self.time(|| self.a.apply(x, y))
    }

    fn adjoint(&self, y: &[f32], x: &mut [f32]) {
        self.time(|| self.a.adjoint(y, x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::{dot, dot_test, Gradient};

    /// A dense `m x n` matrix with fixed pseudo-random entries (not symmetric, not square).
    struct Dense {
        m: usize,
        n: usize,
        a: Vec<f32>,
    }

    impl Dense {
        fn new(m: usize, n: usize, seed: u32) -> Self {
            let a = (0..m * n)
                .map(|i| {
                    ((((i as u32).wrapping_mul(2654435761) ^ seed) >> 7) % 2001) as f32 / 1000.0
                        - 1.0
                })
                .collect();
            Dense { m, n, a }
        }
    }

    impl LinearOperator for Dense {
        fn domain_len(&self) -> usize {
            self.n
        }
        fn range_len(&self) -> usize {
            self.m
        }
        fn apply(&self, x: &[f32], y: &mut [f32]) {
            for (i, y) in y.iter_mut().enumerate() {
                *y = dot(&self.a[i * self.n..(i + 1) * self.n], x) as f32;
            }
        }
        fn adjoint(&self, y: &[f32], x: &mut [f32]) {
            for (j, x) in x.iter_mut().enumerate() {
                *x = (0..self.m)
                    .map(|i| self.a[i * self.n + j] as f64 * y[i] as f64)
                    .sum::<f64>() as f32;
            }
        }
    }

    #[test]
    fn timed_is_its_operator_with_a_clock_of_both_directions() {
        let a = Dense::new(300, 200, 4);
        let timed = Timed::new(&a);
        assert_eq!(timed.seconds(), 0.0);
        assert!(dot_test(&timed, 6) < 1e-5);
        let after_dot_test = timed.seconds();
        assert!(after_dot_test > 0.0);
        let x: Vec<f32> = (0..200).map(|i| (i % 13) as f32 / 13.0).collect();
        let (mut y, mut expect) = (vec![0.0; 300], vec![0.0; 300]);
        timed.apply(&x, &mut y);
        a.apply(&x, &mut expect);
        assert_eq!(y, expect);
        let after_apply = timed.seconds();
        assert!(after_apply > after_dot_test);
        let (mut back, mut expect) = (vec![0.0; 200], vec![0.0; 200]);
        timed.adjoint(&y, &mut back);
        a.adjoint(&y, &mut expect);
        assert_eq!(back, expect);
        assert!(timed.seconds() > after_apply);
    }

    #[test]
    fn compositions_pass_the_dot_test() {
        let (a, b) = (Dense::new(30, 20, 1), Dense::new(30, 20, 2));
        assert!(dot_test(&Gram::new(&a), 1) < 1e-5);
        let w: Vec<f32> = (0..10).map(|i| 0.5 + i as f32).collect();
        assert!(dot_test(&Gram::weighted(&a, w), 2) < 1e-5);
        assert!(dot_test(&Sum::new(&a, 0.3, &b), 3) < 1e-5);
        let g = Gradient {
            width: 9,
            height: 7,
        };
        let c = Dense::new(40, 20, 3);
        let tv_like = Sum::new(Gram::new(&a), 0.1, Gram::new(&c));
        assert!(dot_test(&tv_like, 4) < 1e-5);
        let weighted_gradient = Gram::weighted(&g, (0..63).map(|i| 1.0 + (i % 5) as f32).collect());
        assert!(dot_test(&weighted_gradient, 5) < 1e-5);
    }

    #[test]
    fn compositions_equal_their_definitions() {
        // A* W A x and (A + c B) x against the matrices written out.
        let (a, b) = (Dense::new(6, 4, 7), Dense::new(6, 4, 8));
        let x = [0.3f32, -1.0, 0.5, 2.0];
        let w = [2.0f32, 0.5, 1.0];
        let mut ax = vec![0.0; 6];
        a.apply(&x, &mut ax);
        let wax: Vec<f32> = ax.iter().enumerate().map(|(i, v)| v * w[i % 3]).collect();
        let mut expect = vec![0.0; 4];
        a.adjoint(&wax, &mut expect);
        let mut got = vec![0.0; 4];
        Gram::weighted(&a, w.to_vec()).apply(&x, &mut got);
        for (g, e) in got.iter().zip(&expect) {
            assert!((g - e).abs() < 1e-5, "{got:?} {expect:?}");
        }
        let mut bx = vec![0.0; 6];
        b.apply(&x, &mut bx);
        let mut sum = vec![0.0; 6];
        Sum::new(&a, 0.25, &b).apply(&x, &mut sum);
        for i in 0..6 {
            assert!((sum[i] - (ax[i] + 0.25 * bx[i])).abs() < 1e-5);
        }
    }
}
