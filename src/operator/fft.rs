//! Planned 2-D real FFTs on small windows, shared by the SV convolution (one window per grid
//! point, Eq. 15/19) and the circulant preconditioner. Rows are transformed two at a time, one
//! as the real and one as the imaginary part of one complex transform, and parted into their
//! half spectra by the symmetry of a real signal's spectrum; then the columns. Both are
//! `rustfft`'s. The spectrum is stored transposed, `[kx][y]`, so the column transforms run on
//! contiguous memory. Rows known to be zero are not transformed, and the inverse transforms only
//! the rows the caller reads.
//!
//! Two rows in one complex transform rather than each in a real one (`realfft`, which runs a
//! complex transform of half the length and a pass of twiddles): at the tiles' 128 the twiddle
//! pass cost more than the half-length transform itself, and the pairs' parting is a few adds
//! per value without twiddles (docs/profile.md).

use std::sync::Arc;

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

/// A planned `nx` x `ny` real 2-D transform (unnormalised in both directions), `nx` even.
pub struct Fft2 {
    pub nx: usize,
    pub ny: usize,
    /// Complex transforms of length `nx`, each of two real rows.
    rows_fwd: Arc<dyn Fft<f32>>,
    rows_inv: Arc<dyn Fft<f32>>,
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

/// The transforms' own buffers (two rows, their complex transform, the half spectra of a
/// batch of rows, the plans' scratch).
#[derive(Default)]
pub struct Scratch {
    row: Vec<f32>,
    row_b: Vec<f32>,
    pair: Vec<Complex32>,
    /// [`ROW_BATCH`] rows' half spectra, `[row][kx]`.
    batch: Vec<Complex32>,
    row_scratch: Vec<Complex32>,
    col_scratch: Vec<Complex32>,
}

/// Plans shared across windows of equal size.
pub struct Planner {
    complex: FftPlanner<f32>,
    cache: Vec<Arc<Fft2>>,
}

impl Default for Planner {
    fn default() -> Self {
        Planner {
            complex: FftPlanner::new(),
            cache: Vec::new(),
        }
    }
}

impl Planner {
    /// The `nx` x `ny` transform; `nx` must be even (every size comes from [`smooth_len`]).
    pub fn plan(&mut self, nx: usize, ny: usize) -> Arc<Fft2> {
        assert!(
            nx >= 2 && nx.is_multiple_of(2),
            "a 2-D real transform's rows must be of even length, not {nx}"
        );
        if let Some(p) = self.cache.iter().find(|p| p.nx == nx && p.ny == ny) {
            return p.clone();
        }
        let p = Arc::new(Fft2 {
            nx,
            ny,
            rows_fwd: self.complex.plan_fft_forward(nx),
            rows_inv: self.complex.plan_fft_inverse(nx),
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
        scratch.row_b.resize(self.nx, 0.0);
        scratch.pair.resize(self.nx, Complex32::new(0.0, 0.0));
        scratch
            .batch
            .resize(ROW_BATCH * self.ncx(), Complex32::new(0.0, 0.0));
        let rows = self
            .rows_fwd
            .get_inplace_scratch_len()
            .max(self.rows_inv.get_inplace_scratch_len());
        scratch.row_scratch.resize(rows, Complex32::new(0.0, 0.0));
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
            row_b,
            pair,
            batch,
            row_scratch,
            ..
        } = scratch;
        // A batch of rows is transformed, two rows a transform, then written out column by
        // column: each column gets the batch's values side by side (one cache line) instead of
        // one strided value a row.
        for y0 in (0..ny).step_by(ROW_BATCH) {
            let rows = ROW_BATCH.min(ny - y0);
            for (j, spectra) in batch.chunks_mut(2 * ncx).take(rows.div_ceil(2)).enumerate() {
                let y = y0 + 2 * j;
                let (a, b) = spectra.split_at_mut(ncx);
                row.fill(0.0);
                let has_a = fill(y, row);
                let has_b = y + 1 < y0 + rows && {
                    row_b.fill(0.0);
                    fill(y + 1, row_b)
                };
                if !has_a && !has_b {
                    spectra.fill(Complex32::new(0.0, 0.0));
                    continue;
                }
                // A row said to be zero is made so, whatever its fill left in it.
                for (r, has) in [(&mut *row, has_a), (&mut *row_b, has_b)] {
                    if !has {
                        r.fill(0.0);
                    }
                }
                for ((z, &re), &im) in pair.iter_mut().zip(&*row).zip(&*row_b) {
                    *z = Complex32::new(re, im);
                }
                self.rows_fwd.process_with_scratch(pair, row_scratch);
                let b = if y + 1 < y0 + rows {
                    Some(&mut b[..ncx])
                } else {
                    None
                };
                super::simd::part_rows(pair, a, b);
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
            row_b,
            pair,
            batch,
            row_scratch,
            ..
        } = scratch;
        // The requested rows a batch at a time, gathered column by column (the batch's values
        // of a column are side by side when the rows are), then transformed two at a time and
        // read.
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
            for (spectra, ys) in batch.chunks(2 * ncx).zip(ys[..n].chunks(2)) {
                let (a, b) = spectra.split_at(ncx);
                super::simd::join_rows(a, (ys.len() == 2).then_some(&b[..ncx]), pair);
                self.rows_inv.process_with_scratch(pair, row_scratch);
                for ((z, re), im) in pair.iter().zip(row.iter_mut()).zip(row_b.iter_mut()) {
                    (*re, *im) = (z.re, z.im);
                }
                read(ys[0], row);
                if let Some(&y) = ys.get(1) {
                    read(y, row_b);
                }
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

    /// `sum_x,y v[y][x] e^(-2 pi i (kx x / nx + ky y / ny))`, directly.
    fn dft(v: &[f32], nx: usize, ny: usize, kx: usize, ky: usize) -> (f64, f64) {
        let (mut re, mut im) = (0.0, 0.0);
        for y in 0..ny {
            for x in 0..nx {
                let t = -2.0
                    * std::f64::consts::PI
                    * ((kx * x) as f64 / nx as f64 + (ky * y) as f64 / ny as f64);
                re += v[y * nx + x] as f64 * t.cos();
                im += v[y * nx + x] as f64 * t.sin();
            }
        }
        (re, im)
    }

    #[test]
    fn rows_transformed_in_pairs_give_the_direct_transform_and_back() {
        // Odd and even row counts (a row left without a partner), rows said to be zero with
        // something left in them, and an odd number of rows read back in any order.
        for (nx, ny) in [(10, 5), (8, 9), (6, 4), (128, 12)] {
            let mut planner = Planner::default();
            let f = planner.plan(nx, ny);
            let zero_rows = |y: usize| y % 3 == 1;
            let v: Vec<f32> = (0..nx * ny)
                .map(|i| {
                    if zero_rows(i / nx) {
                        0.0
                    } else {
                        ((i * 37) % 11) as f32 - 5.0
                    }
                })
                .collect();
            let mut work = Work::default();
            f.forward(&mut work, |y, row| {
                if zero_rows(y) {
                    row.fill(9.0);
                    return false;
                }
                row.copy_from_slice(&v[y * nx..][..nx]);
                true
            });
            for kx in 0..f.ncx() {
                for ky in 0..ny {
                    let (re, im) = dft(&v, nx, ny, kx, ky);
                    let s = work.spec[kx * ny + ky];
                    let tol = 1e-4 * (nx * ny) as f64;
                    assert!(
                        (s.re as f64 - re).abs() < tol && (s.im as f64 - im).abs() < tol,
                        "{nx}x{ny} ({kx}, {ky}): {s} against {re} {im}"
                    );
                }
            }
            let wanted: Vec<usize> = (0..ny).rev().step_by(2).collect();
            let mut read = vec![false; ny];
            f.inverse(&mut work, wanted.iter().copied(), |y, row| {
                read[y] = true;
                for (x, &r) in row.iter().enumerate() {
                    let want = v[y * nx + x] * (nx * ny) as f32;
                    assert!(
                        (r - want).abs() < 1e-3 * (nx * ny) as f32,
                        "{nx}x{ny} ({x}, {y})"
                    );
                }
            });
            for y in 0..ny {
                assert_eq!(read[y], wanted.contains(&y), "{nx}x{ny} row {y}");
            }
        }
    }

    #[test]
    #[should_panic(expected = "even length")]
    fn rows_of_odd_length_are_refused() {
        Planner::default().plan(9, 4);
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
