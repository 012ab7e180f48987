//! Planned 2-D real FFTs on small windows, shared by the SV convolution (one window per grid
//! point, Eq. 15/19) and the circulant preconditioner. Rows are transformed with `realfft`
//! (real to half spectrum), then columns with `rustfft`; the spectrum is stored transposed,
//! `[kx][y]`, so the column transforms run on contiguous memory. Rows known to be zero are not
//! transformed, and the inverse transforms only the rows the caller reads.

use std::sync::Arc;

use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

/// Smallest even size `>= n` whose prime factors are 2, 3, 5 and 7 (fast in rustfft).
pub fn fast_len(n: usize) -> usize {
    smooth_len(n, &[2, 3, 5, 7])
}

/// Smallest even size `>= n` whose prime factors are all in `primes`.
pub(super) fn smooth_len(n: usize, primes: &[usize]) -> usize {
    let mut m = n.max(2);
    loop {
        if m.is_multiple_of(2) {
            let mut r = m;
            for &p in primes {
                while r.is_multiple_of(p) {
                    r /= p;
                }
            }
            if r == 1 {
                return m;
            }
        }
        m += 1;
    }
}

/// A planned `nx` x `ny` real 2-D transform (unnormalised in both directions).
pub struct Fft2 {
    pub nx: usize,
    pub ny: usize,
    r2c: Arc<dyn RealToComplex<f32>>,
    c2r: Arc<dyn ComplexToReal<f32>>,
    fwd: Arc<dyn Fft<f32>>,
    inv: Arc<dyn Fft<f32>>,
}

/// Per-thread buffers for [`Fft2`] and its callers; grown on demand so one set serves windows of any size.
#[derive(Default)]
pub struct Work {
    pub spec: Vec<Complex32>,
    /// A second spectrum, for callers summing products of several (the tiled SV convolution).
    pub acc: Vec<Complex32>,
    /// Row spectra a caller reuses for several column transforms (the tiled SV convolution).
    pub rows: Vec<Complex32>,
    /// A real image for callers working in pixel space (the SV convolution's direct path).
    pub image: Vec<f32>,
    /// A few columns of a spectrum, transformed and consumed while they stay in L1.
    pub cols: Vec<Complex32>,
    pub scratch: Scratch,
}

/// Rows transformed together between the row transforms and the transposed spectrum: 8
/// complex values are one 64-byte cache line of a column.
const ROW_BATCH: usize = 8;

/// The transforms' own buffers (one row, the half spectra of a batch of rows, the plans'
/// scratch).
#[derive(Default)]
pub struct Scratch {
    row: Vec<f32>,
    /// [`ROW_BATCH`] rows' half spectra, `[row][kx]`.
    batch: Vec<Complex32>,
    real_scratch: Vec<Complex32>,
    col_scratch: Vec<Complex32>,
}

/// Plans shared across windows of equal size.
pub struct Planner {
    real: RealFftPlanner<f32>,
    complex: FftPlanner<f32>,
    cache: Vec<Arc<Fft2>>,
}

impl Default for Planner {
    fn default() -> Self {
        Planner {
            real: RealFftPlanner::new(),
            complex: FftPlanner::new(),
            cache: Vec::new(),
        }
    }
}

impl Planner {
    pub fn plan(&mut self, nx: usize, ny: usize) -> Arc<Fft2> {
        if let Some(p) = self.cache.iter().find(|p| p.nx == nx && p.ny == ny) {
            return p.clone();
        }
        let p = Arc::new(Fft2 {
            nx,
            ny,
            r2c: self.real.plan_fft_forward(nx),
            c2r: self.real.plan_fft_inverse(nx),
            fwd: self.complex.plan_fft_forward(ny),
            inv: self.complex.plan_fft_inverse(ny),
        });
        self.cache.push(p.clone());
        p
    }
}

impl Fft2 {
    /// Columns of the half spectrum.
    pub fn ncx(&self) -> usize {
        self.nx / 2 + 1
    }

    /// Complex values of one spectrum.
    pub fn spectrum_len(&self) -> usize {
        self.ncx() * self.ny
    }

    #[inline(always)]
    fn prepare(&self, scratch: &mut Scratch) {
        scratch.row.resize(self.nx, 0.0);
        scratch
            .batch
            .resize(ROW_BATCH * self.ncx(), Complex32::new(0.0, 0.0));
        let real = self.r2c.get_scratch_len().max(self.c2r.get_scratch_len());
        scratch.real_scratch.resize(real, Complex32::new(0.0, 0.0));
        let col = self
            .fwd
            .get_inplace_scratch_len()
            .max(self.inv.get_inplace_scratch_len());
        scratch.col_scratch.resize(col, Complex32::new(0.0, 0.0));
    }

    /// Forward transform into `work.spec` (`[kx][y]`). `fill(y, row)` writes row `y` (length
    /// `nx`, zeroed beforehand) and returns false if the row is all zero.
    pub fn forward(&self, work: &mut Work, fill: impl FnMut(usize, &mut [f32]) -> bool) {
        self.forward_rows(&mut work.scratch, &mut work.spec, fill);
        self.forward_columns(&mut work.scratch, &mut work.spec);
    }

    /// The first half of [`forward`](Self::forward): the row transforms, into `out` (resized
    /// to [`spectrum_len`](Self::spectrum_len), layout `[kx][y]`).
    #[inline(always)]
    pub fn forward_rows(
        &self,
        scratch: &mut Scratch,
        out: &mut Vec<Complex32>,
        mut fill: impl FnMut(usize, &mut [f32]) -> bool,
    ) {
        self.prepare(scratch);
        out.resize(self.spectrum_len(), Complex32::new(0.0, 0.0));
        let (ny, ncx) = (self.ny, self.ncx());
        let Scratch {
            row,
            batch,
            real_scratch,
            ..
        } = scratch;
        // A batch of rows is transformed, then written out column by column: each column gets
        // the batch's values side by side (one cache line) instead of one strided value a row.
        for y0 in (0..ny).step_by(ROW_BATCH) {
            let rows = ROW_BATCH.min(ny - y0);
            for (j, spectrum) in batch.chunks_mut(ncx).take(rows).enumerate() {
                row.iter_mut().for_each(|v| *v = 0.0);
                if fill(y0 + j, row) {
                    self.r2c
                        .process_with_scratch(row, spectrum, real_scratch)
                        .expect("buffer lengths come from the plan");
                } else {
                    spectrum.fill(Complex32::new(0.0, 0.0));
                }
            }
            super::simd::rows_to_columns(batch, ncx, rows, out, ny, y0);
        }
    }

    /// The second half of [`forward`](Self::forward): the column transforms of `data`
    /// (`[kx][y]`, [`spectrum_len`](Self::spectrum_len) values), in place.
    #[inline(always)]
    pub fn forward_columns(&self, scratch: &mut Scratch, data: &mut [Complex32]) {
        self.prepare(scratch);
        self.fwd
            .process_with_scratch(data, &mut scratch.col_scratch);
    }

    /// Forward transform of a centred `k x k` kernel (zero displacement at index `k/2`) times
    /// `scale`, placed circularly: offset `(dx, dy)` at index `(dx mod nx, dy mod ny)`.
    pub fn forward_kernel(&self, work: &mut Work, kernel: &[f32], k: usize, scale: f32) {
        self.forward_kernel_in(work, kernel, k, KernelSupport::full(k), scale)
    }

    /// [`forward_kernel`](Self::forward_kernel) of a kernel that is zero outside `support`:
    /// only the support's taps are placed, so the transform need only be as long as the
    /// support (plus the signal), not the whole `k x k` square.
    pub fn forward_kernel_in(
        &self,
        work: &mut Work,
        kernel: &[f32],
        k: usize,
        support: KernelSupport,
        scale: f32,
    ) {
        let r = (k / 2) as isize;
        let (nx, ny) = (self.nx as isize, self.ny as isize);
        assert!(
            support.width() <= self.nx && support.height() <= self.ny,
            "the kernel's support must fit the transform"
        );
        let lo = support.y0 as isize - r;
        self.forward(work, |y, row| {
            // The displacement dy in the support's range that lands on row y.
            let dy = (y as isize - lo).rem_euclid(ny) + lo;
            if dy > support.y1 as isize - r {
                return false;
            }
            let krow = &kernel[(dy + r) as usize * k..][..k];
            for (kx, &v) in krow
                .iter()
                .enumerate()
                .take(support.x1 + 1)
                .skip(support.x0)
            {
                row[(kx as isize - r).rem_euclid(nx) as usize] = v * scale;
            }
            true
        });
    }

    /// Inverse transform of `work.spec` (destroyed); `read(y, row)` receives each requested row
    /// `y` of `rows` (real, length `nx`).
    pub fn inverse(
        &self,
        work: &mut Work,
        rows: impl Iterator<Item = usize>,
        read: impl FnMut(usize, &[f32]),
    ) {
        self.inverse_columns(&mut work.scratch, &mut work.spec);
        self.inverse_rows(&mut work.scratch, &work.spec, rows, read);
    }

    /// The first half of [`inverse`](Self::inverse): the column transforms of `data`
    /// (`[kx][y]`), in place.
    #[inline(always)]
    pub fn inverse_columns(&self, scratch: &mut Scratch, data: &mut [Complex32]) {
        self.prepare(scratch);
        self.inv
            .process_with_scratch(data, &mut scratch.col_scratch);
    }

    /// The second half of [`inverse`](Self::inverse): the row transforms of the requested rows
    /// of `data` (`[kx][y]`, left unchanged), each passed to `read(y, row)`.
    #[inline(always)]
    pub fn inverse_rows(
        &self,
        scratch: &mut Scratch,
        data: &[Complex32],
        rows: impl Iterator<Item = usize>,
        mut read: impl FnMut(usize, &[f32]),
    ) {
        self.prepare(scratch);
        let (ny, ncx) = (self.ny, self.ncx());
        let Scratch {
            row,
            batch,
            real_scratch,
            ..
        } = scratch;
        // The requested rows a batch at a time, gathered column by column (the batch's values
        // of a column are side by side when the rows are), then each transformed and read.
        let mut rows = rows.peekable();
        let mut ys = [0usize; ROW_BATCH];
        while rows.peek().is_some() {
            let mut n = 0;
            while n < ROW_BATCH {
                match rows.next() {
                    Some(y) => ys[n] = y,
                    None => break,
                }
                n += 1;
            }
            super::simd::columns_to_rows(data, ny, ncx, &ys[..n], batch);
            for (spectrum, &y) in batch.chunks_mut(ncx).zip(&ys[..n]) {
                // The DC (and Nyquist) column of a real signal's row transform is real;
                // rounding leaves a tiny imaginary part that realfft would reject.
                spectrum[0].im = 0.0;
                if self.nx.is_multiple_of(2) {
                    spectrum[ncx - 1].im = 0.0;
                }
                self.c2r
                    .process_with_scratch(spectrum, row, real_scratch)
                    .expect("buffer lengths come from the plan");
                read(y, row);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_len_is_even_and_smooth() {
        assert_eq!(fast_len(1), 2);
        assert_eq!(fast_len(97), 98);
        assert_eq!(fast_len(101), 108);
        assert_eq!(fast_len(128), 128);
    }

    #[test]
    fn forward_then_inverse_is_identity_times_size() {
        let mut planner = Planner::default();
        let f = planner.plan(10, 6);
        let data: Vec<f32> = (0..60).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
        let mut work = Work::default();
        f.forward(&mut work, |y, row| {
            row.copy_from_slice(&data[y * 10..(y + 1) * 10]);
            true
        });
        let mut back = vec![0.0f32; 60];
        f.inverse(&mut work, 0..6, |y, row| {
            back[y * 10..(y + 1) * 10].copy_from_slice(row)
        });
        for (a, b) in data.iter().zip(&back) {
            assert!((a * 60.0 - b).abs() < 1e-3, "{a} {b}");
        }
    }
}

/// The columns `x0..=x1` and rows `y0..=y1` of a `k x k` kernel outside which it is zero: a
/// motion PSF is a path, far narrower than the square that holds every grid point's kernel
/// around the common centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KernelSupport {
    pub x0: usize,
    pub x1: usize,
    pub y0: usize,
    pub y1: usize,
}

impl KernelSupport {
    /// The whole `k x k` square.
    pub fn full(k: usize) -> Self {
        KernelSupport {
            x0: 0,
            x1: k - 1,
            y0: 0,
            y1: k - 1,
        }
    }

    /// The bounding box of the kernel's non-zero taps (the whole square if none is).
    pub fn of(kernel: &[f32], k: usize) -> Self {
        let mut b: Option<KernelSupport> = None;
        for (y, row) in kernel.chunks(k).enumerate() {
            for (x, &v) in row.iter().enumerate() {
                if v != 0.0 {
                    let s = b.get_or_insert(KernelSupport {
                        x0: x,
                        x1: x,
                        y0: y,
                        y1: y,
                    });
                    s.x0 = s.x0.min(x);
                    s.x1 = s.x1.max(x);
                    s.y1 = y;
                }
            }
        }
        b.unwrap_or_else(|| KernelSupport::full(k))
    }

    pub fn width(&self) -> usize {
        self.x1 + 1 - self.x0
    }

    pub fn height(&self) -> usize {
        self.y1 + 1 - self.y0
    }
}
