//! Preconditioned conjugate gradients for symmetric positive definite operators, such as the
//! systems of the TV scheme, Eq. (8). Vectors are f32; inner products accumulate in f64; the
//! vectors can live in the caller's [`CgWork`] across runs. A run either computes its first
//! residual `b - A x` (one application of `A`) or starts from the residual a previous run left
//! in the work, corrected by the caller for what changed ([`Residual::Carried`]): a solver that
//! reruns CG on a slowly changing system saves one application per run. A breakdown or a
//! non-finite value is an [`Error::Numerics`] naming the caller's stage and the iteration.

use rayon::prelude::*;

use crate::operator::{dot, reduce, reuse_buffer, LinearOperator};
use crate::progress::CancelFlag;
use crate::{Error, Result};

/// When CG stops: `||b - A x|| <= rel_tol ||b||` or after `max_iter` iterations.
#[derive(Debug, Clone, Copy)]
pub struct CgOptions {
    pub max_iter: usize,
    pub rel_tol: f64,
}

/// What one CG run did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CgReport {
    pub iterations: usize,
    /// `||b - A x|| / ||b||` at exit.
    pub rel_residual: f64,
}

/// The residual's step of one iteration in one pass: `r -= alpha q`; returns `r . r` (in the
/// blocks of [`reduce::sum_blocks`], so on any number of threads the same). The estimate's step
/// `x += alpha p` waits for the next direction's pass ([`advance`]), which reads `p` anyway.
fn residual_step(r: &mut [f32], alpha: f64, q: &[f32]) -> f64 {
    let a = alpha as f32;
    let sums: Vec<f64> = r
        .par_chunks_mut(reduce::BLOCK)
        .zip(q.par_chunks(reduce::BLOCK))
        .map(|(r, q)| {
            for (r, &q) in r.iter_mut().zip(q) {
                *r -= a * q;
            }
            reduce::products4(r, r)
        })
        .collect();
    sums.iter().sum()
}

/// The estimate's step and the next direction in one pass: `x += alpha p`, then (with `next`)
/// `p = z + beta p`.
fn advance(x: &mut [f32], p: &mut [f32], alpha: f64, next: Option<(&[f32], f32)>) {
    let a = alpha as f32;
    match next {
        Some((z, beta)) => {
            x.par_iter_mut()
                .zip(p.par_iter_mut().zip(z))
                .for_each(|(x, (p, &z))| {
                    *x += a * *p;
                    *p = z + beta * *p;
                })
        }
        None => x.par_iter_mut().zip(&*p).for_each(|(x, &p)| *x += a * p),
    }
}

/// Where a CG run's first residual `r = b - A x` comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Residual {
    /// Computed from `x`: one application of `A`.
    Computed,
    /// The one in the work ([`CgWork::residual_and_spare`]): the residual the previous run on
    /// this work ended with (CG's recursively updated one), which the caller has corrected for
    /// any change of `A` or `b` since. No application of `A`.
    Carried,
}

/// The vectors of one CG run (residual, preconditioned residual, direction, `A p`), owned by the
/// caller so that a solver running CG once per outer step allocates them once. Without a
/// preconditioner the preconditioned residual is the residual itself and takes no memory (a
/// frame of the domain less at full frame). The default holds no vectors: the first run
/// allocates them.
#[derive(Default)]
pub struct CgWork {
    r: Vec<f32>,
    z: Vec<f32>,
    p: Vec<f32>,
    q: Vec<f32>,
}

impl CgWork {
    /// Work for systems of `n` unknowns (the preconditioned residual is allocated by the first
    /// preconditioned run).
    pub fn new(n: usize) -> Self {
        CgWork {
            r: vec![0.0; n],
            z: Vec::new(),
            p: vec![0.0; n],
            q: vec![0.0; n],
        }
    }

    /// The residual the last run ended with (for a [`Residual::Carried`] start, corrected by
    /// the caller) and a spare vector of the same length (free between runs: the last `A p`).
    pub fn residual_and_spare(&mut self) -> (&mut [f32], &mut [f32]) {
        (&mut self.r, &mut self.q)
    }
}

/// Solves `A x = b` from the initial `x` (warm start), with preconditioner `M ~ A^-1` if
/// given. `A` (and `M`) must be symmetric positive definite; only `apply` is used. `stage`
/// names the caller in errors.
pub fn pcg(
    a: &dyn LinearOperator,
    m: Option<&dyn LinearOperator>,
    b: &[f32],
    x: &mut [f32],
    options: &CgOptions,
    stage: &str,
    cancel: &CancelFlag,
) -> Result<CgReport> {
    let mut work = CgWork::new(b.len());
    pcg_from(
        a,
        m,
        b,
        x,
        options,
        stage,
        cancel,
        &mut work,
        Residual::Computed,
    )
}

/// [`pcg`] in the caller's `work` (resized to `b.len()` if needed), its first residual from
/// `start`. A [`Residual::Carried`] start needs the work's residual to be of `b.len()` (left by
/// an earlier run on this work).
pub fn pcg_from(
    a: &dyn LinearOperator,
    m: Option<&dyn LinearOperator>,
    b: &[f32],
    x: &mut [f32],
    options: &CgOptions,
    stage: &str,
    cancel: &CancelFlag,
    work: &mut CgWork,
    start: Residual,
) -> Result<CgReport> {
    let n = b.len();
    let b_norm = dot(b, b).sqrt();
    let CgWork { r, z, p, q } = work;
    if b_norm == 0.0 {
        // The solution is 0, and so is its residual (for a run carrying it on).
        x.iter_mut().for_each(|v| *v = 0.0);
        r.clear();
        r.resize(n, 0.0);
        return Ok(CgReport {
            iterations: 0,
            rel_residual: 0.0,
        });
    }
    if start == Residual::Carried {
        assert_eq!(r.len(), n, "{stage}: a carried residual of another length");
    }
    for v in [&mut *r, &mut *p, &mut *q] {
        *v = reuse_buffer(std::mem::take(v), n);
    }
    if m.is_some() {
        *z = reuse_buffer(std::mem::take(z), n);
    } else {
        *z = Vec::new();
    }
    if start == Residual::Computed {
        a.apply(x, r);
        r.par_iter_mut().zip(b).for_each(|(r, &b)| *r = b - *r);
    }
    // The preconditioned residual: z = M r, or r itself.
    let precondition = |r: &'_ [f32], z: &'_ mut Vec<f32>| -> bool {
        if let Some(m) = m {
            m.apply(r, z);
        }
        m.is_some()
    };
    let zr: &[f32] = if precondition(r, z) { z } else { r };
    p.copy_from_slice(zr);
    let mut rz = dot(r, zr);
    let mut rel = dot(r, r).sqrt() / b_norm;
    if !rel.is_finite() {
        return Err(Error::Numerics(format!(
            "{stage}: conjugate gradients started from a non-finite right-hand side or estimate"
        )));
    }
    let mut it = 0;
    while it < options.max_iter && rel > options.rel_tol {
        cancel.check()?;
        let pq = a.apply_dot(p, q);
        if !(pq.is_finite() && rz.is_finite()) {
            return Err(Error::Numerics(format!(
                "{stage}: conjugate gradients produced a non-finite value at iteration {}",
                it + 1
            )));
        }
        if pq <= 0.0 {
            // Only rounding can make an SPD system's curvature vanish: x is as good as it gets.
            break;
        }
        let alpha = rz / pq;
        let rr = residual_step(r, alpha, q);
        it += 1;
        rel = rr.sqrt() / b_norm;
        if !rel.is_finite() {
            return Err(Error::Numerics(format!(
                "{stage}: conjugate gradients residual is non-finite at iteration {it}"
            )));
        }
        if it >= options.max_iter || rel <= options.rel_tol {
            advance(x, p, alpha, None);
            break;
        }
        let (zr, rz_new): (&[f32], f64) = if precondition(r, z) {
            (z, dot(r, z))
        } else {
            (r, rr)
        };
        let beta = (rz_new / rz) as f32;
        rz = rz_new;
        advance(x, p, alpha, Some((zr, beta)));
    }
    Ok(CgReport {
        iterations: it,
        rel_residual: rel,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `A = I + c L` with L the 1-D second-difference matrix (SPD).
    struct Tridiag {
        n: usize,
        c: f32,
    }

    impl LinearOperator for Tridiag {
        fn domain_len(&self) -> usize {
            self.n
        }
        fn range_len(&self) -> usize {
            self.n
        }
        fn apply(&self, x: &[f32], y: &mut [f32]) {
            for i in 0..self.n {
                let l = if i > 0 { x[i - 1] } else { 0.0 };
                let r = if i + 1 < self.n { x[i + 1] } else { 0.0 };
                y[i] = x[i] + self.c * (2.0 * x[i] - l - r);
            }
        }
        fn adjoint(&self, y: &[f32], x: &mut [f32]) {
            self.apply(y, x)
        }
    }

    /// Jacobi preconditioner of `Tridiag`.
    struct Diag(f32, usize);

    impl LinearOperator for Diag {
        fn domain_len(&self) -> usize {
            self.1
        }
        fn range_len(&self) -> usize {
            self.1
        }
        fn apply(&self, x: &[f32], y: &mut [f32]) {
            y.iter_mut().zip(x).for_each(|(y, &x)| *y = x / self.0);
        }
        fn adjoint(&self, y: &[f32], x: &mut [f32]) {
            self.apply(y, x)
        }
    }

    #[test]
    fn cg_recovers_a_known_solution() {
        let a = Tridiag { n: 200, c: 30.0 };
        let truth: Vec<f32> = (0..200).map(|i| ((i as f32) * 0.1).sin()).collect();
        let mut b = vec![0.0; 200];
        a.apply(&truth, &mut b);
        let opts = CgOptions {
            max_iter: 500,
            rel_tol: 1e-6,
        };
        for m in [None, Some(&Diag(61.0, 200) as &dyn LinearOperator)] {
            let mut x = vec![0.0; 200];
            let rep = pcg(&a, m, &b, &mut x, &opts, "test", &CancelFlag::new()).unwrap();
            assert!(rep.rel_residual <= 1e-6, "{rep:?}");
            let err = x
                .iter()
                .zip(&truth)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-3, "{err}");
        }
        // A warm start at the answer needs no iteration.
        let mut x = truth.clone();
        let rep = pcg(&a, None, &b, &mut x, &opts, "test", &CancelFlag::new()).unwrap();
        assert!(rep.iterations <= 1, "{rep:?}");
        // Work reused from another run (stale values, another size) changes nothing.
        let mut work = CgWork::new(7);
        let mut other = vec![0.0; 7];
        let small = Tridiag { n: 7, c: 2.0 };
        pcg_from(
            &small,
            None,
            &[1.0; 7],
            &mut other,
            &opts,
            "t",
            &CancelFlag::new(),
            &mut work,
            Residual::Computed,
        )
        .unwrap();
        let (mut fresh, mut reused) = (vec![0.0; 200], vec![0.0; 200]);
        let cancel = CancelFlag::new();
        let a_rep = pcg(&a, None, &b, &mut fresh, &opts, "t", &cancel).unwrap();
        let b_rep = pcg_from(
            &a,
            None,
            &b,
            &mut reused,
            &opts,
            "t",
            &cancel,
            &mut work,
            Residual::Computed,
        )
        .unwrap();
        assert_eq!(a_rep, b_rep);
        assert_eq!(fresh, reused);
    }

    /// Counts its applications of `A`.
    struct Counted<'a>(&'a dyn LinearOperator, std::sync::atomic::AtomicUsize);

    impl LinearOperator for Counted<'_> {
        fn domain_len(&self) -> usize {
            self.0.domain_len()
        }
        fn range_len(&self) -> usize {
            self.0.range_len()
        }
        fn apply(&self, x: &[f32], y: &mut [f32]) {
            self.1.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            self.0.apply(x, y)
        }
        fn adjoint(&self, y: &[f32], x: &mut [f32]) {
            self.apply(y, x)
        }
    }

    #[test]
    fn a_carried_residual_saves_one_application_and_stays_the_true_residual() {
        // Runs of 5 iterations in turn on one work: carried from the second on, each applies A
        // once per iteration only, the work's residual stays b - A x, and the runs converge to
        // the known answer as computed starts do.
        let tri = Tridiag { n: 200, c: 30.0 };
        let a = Counted(&tri, Default::default());
        let truth: Vec<f32> = (0..200).map(|i| ((i as f32) * 0.1).sin()).collect();
        let mut b = vec![0.0; 200];
        tri.apply(&truth, &mut b);
        let opts = CgOptions {
            max_iter: 5,
            rel_tol: 1e-6,
        };
        let cancel = CancelFlag::new();
        let (mut carried, mut computed) = (vec![0.0; 200], vec![0.0; 200]);
        let (mut work, mut other) = (CgWork::new(200), CgWork::new(200));
        for run in 0..40 {
            let start = if run == 0 {
                Residual::Computed
            } else {
                Residual::Carried
            };
            let before = a.1.load(std::sync::atomic::Ordering::Relaxed);
            let rep = pcg_from(
                &a,
                None,
                &b,
                &mut carried,
                &opts,
                "t",
                &cancel,
                &mut work,
                start,
            )
            .unwrap();
            let applied = a.1.load(std::sync::atomic::Ordering::Relaxed) - before;
            let first = usize::from(start == Residual::Computed);
            assert_eq!(applied, rep.iterations + first, "run {run}: {rep:?}");
            pcg_from(
                &tri,
                None,
                &b,
                &mut computed,
                &opts,
                "t",
                &cancel,
                &mut other,
                Residual::Computed,
            )
            .unwrap();
            let mut ax = vec![0.0; 200];
            tri.apply(&carried, &mut ax);
            let (r, _) = work.residual_and_spare();
            let drift = r
                .iter()
                .zip(ax.iter().zip(&b))
                .map(|(r, (ax, b))| (r - (b - ax)).abs())
                .fold(0.0, f32::max);
            let b_max = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(drift <= 1e-5 * b_max, "run {run}: drift {drift} of {b_max}");
        }
        for x in [&carried, &computed] {
            let err = x
                .iter()
                .zip(&truth)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-3, "{err}");
        }
    }

    #[test]
    fn cancellation_and_non_finite_input_are_errors() {
        let a = Tridiag { n: 10, c: 1.0 };
        let b = vec![1.0; 10];
        let opts = CgOptions {
            max_iter: 50,
            rel_tol: 1e-9,
        };
        let cancel = CancelFlag::new();
        cancel.cancel();
        let mut x = vec![0.0; 10];
        assert!(matches!(
            pcg(&a, None, &b, &mut x, &opts, "t", &cancel),
            Err(Error::Cancelled)
        ));
        let mut bad = b.clone();
        bad[3] = f32::NAN;
        let mut x = vec![0.0; 10];
        let err = pcg(&a, None, &bad, &mut x, &opts, "tv", &CancelFlag::new()).unwrap_err();
        assert!(matches!(err, Error::Numerics(_)), "{err}");
    }
}
