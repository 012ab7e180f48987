//! `H` with one PSF everywhere (space-invariant), the blur of one neighbourhood in
//! pixel-by-pixel Richardson-Lucy (Fig. 11): `H u = h * u` from the [`Domain`] of the estimate
//! onto the frame, and its adjoint, the correlation with `h`. It is Eq. (15) with a single grid
//! point, computed the way [`SvConv`](super::SvConv) computes one window (by FFT, or directly in
//! pixel space for kernels up to [`DIRECT_MAX_K`]), but planned from a caller's [`Planner`], so a
//! solver that builds one operator per neighbourhood plans each transform size once. The FFT's
//! buffers are allocated when the operator is built.

use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use rustfft::num_complex::Complex32;

use super::DIRECT_MAX_K;
use super::{fast_len, Boundary, ConvPath, Domain, Fft2, LinearOperator, Planner, Work};

/// How the kernel is applied.
enum Kernel {
    /// The plan and the kernel's spectrum `[kx][y]`, divided by `nx * ny`, with the buffers.
    Fft {
        fft: Arc<Fft2>,
        spectrum: Vec<Complex32>,
        work: Box<Mutex<Work>>,
    },
    /// The kernel itself (`k x k`, rows are y).
    Direct(Vec<f32>),
}

/// `H u = h * u` for one centred `k x k` PSF `h` (zero displacement at `k / 2`).
pub struct Convolution {
    domain: Domain,
    k: usize,
    kernel: Kernel,
}

impl Convolution {
    /// The blur of a `width` x `height` frame by `kernel` (`k x k`), with the automatic choice of
    /// path ([`ConvPath::Auto`]) and a planner of its own.
    pub fn new(kernel: &[f32], k: usize, width: usize, height: usize, boundary: Boundary) -> Self {
        let mut planner = Planner::default();
        Self::with_plan(
            kernel,
            k,
            width,
            height,
            boundary,
            ConvPath::Auto,
            |nx, ny| planner.plan(nx, ny),
        )
    }

    /// As [`new`](Self::new), convolving by `path`, with the `nx` x `ny` FFT (if the path needs
    /// one) from `plan(nx, ny)`: the caller's planner, so plans of equal size are shared.
    pub(crate) fn with_plan(
        kernel: &[f32],
        k: usize,
        width: usize,
        height: usize,
        boundary: Boundary,
        path: ConvPath,
        plan: impl FnOnce(usize, usize) -> Arc<Fft2>,
    ) -> Self {
        assert_eq!(kernel.len(), k * k, "Convolution: kernel length");
        let domain = Domain::new(width, height, boundary, k / 2);
        let direct = match path {
            ConvPath::Auto => k <= DIRECT_MAX_K,
            ConvPath::Fft => false,
            ConvPath::Direct => true,
        };
        let kernel = if direct {
            Kernel::Direct(kernel.to_vec())
        } else {
            let (dw, dh) = domain.size();
            let fft = plan(fast_len(dw + k - 1), fast_len(dh + k - 1));
            let scale = 1.0 / (fft.nx * fft.ny) as f32;
            let mut work = Work::default();
            fft.forward_kernel(&mut work, kernel, k, scale);
            let spectrum = std::mem::take(&mut work.spec);
            Kernel::Fft {
                fft,
                spectrum,
                work: Box::new(Mutex::new(work)),
            }
        };
        Convolution { domain, k, kernel }
    }

    /// The domain of the estimate `u` around the frame.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    /// Offset of frame pixel 0 in the full linear convolution of the domain (the domain margin
    /// plus the kernel radius).
    fn full_offset(&self) -> isize {
        (self.domain.pad + self.k / 2) as isize
    }
}

/// `dst[i] += a * src[i + shift]` wherever `i + shift` falls inside `src`.
/// `dst[i] += a * src[i + shift]` where both indices are in range (a row of a kernel
/// splatted at an offset); shared by the space-invariant and the windowed operator.
#[inline]
pub(crate) fn shifted_axpy(dst: &mut [f32], src: &[f32], shift: isize, a: f32) {
    let lo = (-shift).clamp(0, dst.len() as isize) as usize;
    let hi = (src.len() as isize - shift).clamp(lo as isize, dst.len() as isize) as usize;
    if hi == lo {
        return;
    }
    let from = (lo as isize + shift) as usize;
    dst[lo..hi]
        .iter_mut()
        .zip(&src[from..from + (hi - lo)])
        .for_each(|(d, &s)| *d += a * s);
}

impl LinearOperator for Convolution {
    fn domain_len(&self) -> usize {
        let (dw, dh) = self.domain.size();
        dw * dh
    }

    fn range_len(&self) -> usize {
        self.domain.width * self.domain.height
    }

    fn apply(&self, u: &[f32], z: &mut [f32]) {
        assert_eq!(u.len(), self.domain_len(), "H: domain length");
        assert_eq!(z.len(), self.range_len(), "H: range length");
        let (dw, dh) = self.domain.size();
        let (w, pad) = (self.domain.width, self.domain.pad);
        match &self.kernel {
            Kernel::Fft {
                fft,
                spectrum,
                work,
            } => {
                let mut work = work.lock().unwrap_or_else(|e| e.into_inner());
                fft.forward(&mut work, |y, row| {
                    if y >= dh {
                        return false;
                    }
                    row[..dw].copy_from_slice(&u[y * dw..(y + 1) * dw]);
                    true
                });
                work.spec
                    .iter_mut()
                    .zip(spectrum)
                    .for_each(|(a, b)| *a *= b);
                // Frame row j is row pad + j of the circular result, frame column x column
                // pad + x; the transform is large enough that neither wraps.
                let mut j = 0;
                fft.inverse(&mut work, pad..pad + self.domain.height, |_, row| {
                    z[j * w..(j + 1) * w].copy_from_slice(&row[pad..pad + w]);
                    j += 1;
                });
            }
            Kernel::Direct(kernel) => {
                let (k, f) = (self.k, self.full_offset());
                z.par_chunks_mut(w).enumerate().for_each(|(j, row)| {
                    row.iter_mut().for_each(|v| *v = 0.0);
                    for ky in 0..k {
                        let y = f + j as isize - ky as isize;
                        if y < 0 || y >= dh as isize {
                            continue;
                        }
                        let src = &u[y as usize * dw..][..dw];
                        for (kx, &a) in kernel[ky * k..][..k].iter().enumerate() {
                            shifted_axpy(row, src, f - kx as isize, a);
                        }
                    }
                });
            }
        }
    }

    fn adjoint(&self, z: &[f32], u: &mut [f32]) {
        assert_eq!(z.len(), self.range_len(), "H*: range length");
        assert_eq!(u.len(), self.domain_len(), "H*: domain length");
        let (dw, dh) = self.domain.size();
        let (w, h, pad) = (self.domain.width, self.domain.height, self.domain.pad);
        match &self.kernel {
            Kernel::Fft {
                fft,
                spectrum,
                work,
            } => {
                let mut work = work.lock().unwrap_or_else(|e| e.into_inner());
                fft.forward(&mut work, |y, row| {
                    if y < pad || y >= pad + h {
                        return false;
                    }
                    let j = y - pad;
                    row[pad..pad + w].copy_from_slice(&z[j * w..(j + 1) * w]);
                    true
                });
                work.spec
                    .iter_mut()
                    .zip(spectrum)
                    .for_each(|(a, b)| *a *= b.conj());
                fft.inverse(&mut work, 0..dh, |y, row| {
                    u[y * dw..(y + 1) * dw].copy_from_slice(&row[..dw]);
                });
            }
            Kernel::Direct(kernel) => {
                let (k, f) = (self.k, self.full_offset());
                u.par_chunks_mut(dw).enumerate().for_each(|(y, row)| {
                    row.iter_mut().for_each(|v| *v = 0.0);
                    for ky in 0..k {
                        let j = y as isize + ky as isize - f;
                        if j < 0 || j >= h as isize {
                            continue;
                        }
                        let src = &z[j as usize * w..][..w];
                        for (kx, &a) in kernel[ky * k..][..k].iter().enumerate() {
                            shifted_axpy(row, src, kx as isize - f, a);
                        }
                    }
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::{dot_test, SvConv};
    use crate::psf::PsfGrid;
    use rand::{Rng, SeedableRng};

    fn random_kernel(k: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..k * k).map(|_| rng.random_range(0.0..1.0)).collect();
        let s: f32 = v.iter().sum();
        v.iter().map(|x| x / s).collect()
    }

    const PATHS: [ConvPath; 2] = [ConvPath::Fft, ConvPath::Direct];
    const BOUNDARIES: [Boundary; 2] = [Boundary::Enlarged, Boundary::Frame];

    #[test]
    fn dot_test_holds_for_both_boundaries_and_paths() {
        let mut planner = Planner::default();
        for (i, &(w, h, k)) in [(40, 30, 7), (17, 9, 5), (23, 31, 11)].iter().enumerate() {
            let kernel = random_kernel(k, i as u64);
            for b in BOUNDARIES {
                for path in PATHS {
                    let op = Convolution::with_plan(&kernel, k, w, h, b, path, |nx, ny| {
                        planner.plan(nx, ny)
                    });
                    let err = dot_test(&op, 20 + i as u64);
                    assert!(err < 1e-5, "{w}x{h} k {k} {b:?} {path:?}: {err}");
                }
            }
        }
    }

    #[test]
    fn equals_the_grid_operator_with_one_grid_point() {
        // SvConv with a 1 x 1 grid is the same blur (and is checked against Eq. 5 summed
        // directly): both directions agree to rounding on every path and boundary.
        let mut planner = Planner::default();
        for (w, h, k) in [(40, 30, 7), (12, 19, 3), (33, 21, 9)] {
            let kernel = random_kernel(k, 4);
            let grid = PsfGrid {
                width: w,
                height: h,
                grid_x: vec![(w - 1) as f64 / 2.0],
                grid_y: vec![(h - 1) as f64 / 2.0],
                k,
                kernels: kernel.clone(),
            };
            for b in BOUNDARIES {
                for path in PATHS {
                    let op = Convolution::with_plan(&kernel, k, w, h, b, path, |nx, ny| {
                        planner.plan(nx, ny)
                    });
                    let reference = SvConv::with_path(&grid, b, path);
                    assert_eq!(op.domain(), reference.domain());
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
                    let u: Vec<f32> = (0..op.domain_len())
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect();
                    let z: Vec<f32> = (0..op.range_len())
                        .map(|_| rng.random_range(-1.0..1.0))
                        .collect();
                    let (mut a, mut e) = (vec![0.0; op.range_len()], vec![0.0; op.range_len()]);
                    op.apply(&u, &mut a);
                    reference.apply(&u, &mut e);
                    let worst = a
                        .iter()
                        .zip(&e)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0, f32::max);
                    assert!(worst < 1e-6, "H {w}x{h} k {k} {b:?} {path:?}: {worst}");
                    let (mut a, mut e) = (vec![0.0; op.domain_len()], vec![0.0; op.domain_len()]);
                    op.adjoint(&z, &mut a);
                    reference.adjoint(&z, &mut e);
                    let worst = a
                        .iter()
                        .zip(&e)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0, f32::max);
                    assert!(worst < 1e-6, "H* {w}x{h} k {k} {b:?} {path:?}: {worst}");
                }
            }
        }
    }
}
