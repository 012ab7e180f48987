//! Wider vector instructions for the operators' own loops (the weighting, the products with
//! the PSF spectra, the accumulation and the transposes around the FFTs), chosen when the
//! program runs: the release build targets any x86-64, whose 128-bit instructions leave half of
//! a current core's vector width unused. An operator keeps a copy of its hot function compiled
//! for AVX2 and FMA (`#[target_feature]`, with what it calls marked `#[inline(always)]` so it
//! is compiled for them too) and calls it when [`wide`] says the processor has them. The FFTs
//! choose their instructions inside `rustfft`. Results may differ from the 128-bit code's by
//! the rounding of fused multiply-adds, not more.
//!
//! The loops LLVM vectorises poorly are written here with AVX2 and FMA intrinsics, each with
//! its plain loop for other processors: the complex products (`fmaddsub` on duplicated real
//! and imaginary parts, where the compiler's own code separates the parts with twice the
//! shuffles), complex-by-real weighting, and the transposes between the row transforms and
//! the columns (blocks of 4 x 4 complex values instead of one value at a time).

/// Whether this processor runs AVX2 and FMA (the standard library caches the answer).
#[inline(always)]
pub(crate) fn wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

use rustfft::num_complex::Complex32;

/// `acc[i] += s[i] * k[i]` over the shortest of the three.
#[inline(always)]
pub(crate) fn mul_add(acc: &mut [Complex32], s: &[Complex32], k: &[Complex32]) {
    let n = acc.len().min(s.len()).min(k.len());
    // SAFETY: `n` values of each; `acc` and `s` are distinct borrows.
    unsafe { products::<false, true>(acc.as_mut_ptr(), s.as_ptr(), k.as_ptr(), n) }
}

/// `out[i] = s[i] * conj(k[i])` over the shortest of the three.
#[inline(always)]
pub(crate) fn mul_conj(out: &mut [Complex32], s: &[Complex32], k: &[Complex32]) {
    let n = out.len().min(s.len()).min(k.len());
    // SAFETY: `n` values of each; `out` and `s` are distinct borrows.
    unsafe { products::<true, false>(out.as_mut_ptr(), s.as_ptr(), k.as_ptr(), n) }
}

/// `a[i] *= k[i]` (`conj`: `a[i] *= conj(k[i])`) over the shorter of the two.
#[inline(always)]
pub(crate) fn mul_assign(a: &mut [Complex32], k: &[Complex32], conj: bool) {
    let n = a.len().min(k.len());
    let a = a.as_mut_ptr();
    // SAFETY: `n` values of each; each value of `a` is read before it is written.
    unsafe {
        if conj {
            products::<true, false>(a, a, k.as_ptr(), n)
        } else {
            products::<false, false>(a, a, k.as_ptr(), n)
        }
    }
}

/// `out[i] = s[i] * k[i]` (`CONJ`: `s[i] * conj(k[i])`; `ADD`: added into `out[i]`) for `i` in
/// `0..n`, with AVX2 and FMA where the processor has them. `out` may be `s` itself.
///
/// # Safety
/// `out`, `s` and `k` must each hold `n` values; `out` may alias `s` but not `k`.
#[inline(always)]
unsafe fn products<const CONJ: bool, const ADD: bool>(
    out: *mut Complex32,
    s: *const Complex32,
    k: *const Complex32,
    n: usize,
) {
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the processor has AVX2 and FMA; the caller's bounds.
        done = unsafe { avx::products::<CONJ, ADD>(out, s, k, n) };
    }
    for i in done..n {
        // SAFETY: `i < n`; `s[i]` is read before `out[i]` is written.
        unsafe {
            let kv = *k.add(i);
            let p = *s.add(i) * if CONJ { kv.conj() } else { kv };
            *out.add(i) = if ADD { *out.add(i) + p } else { p };
        }
    }
}

/// `out[i] = s[i] * w[i]` (real weights) over the shortest of the three.
#[inline(always)]
pub(crate) fn scale(out: &mut [Complex32], s: &[Complex32], w: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the processor has AVX2 and FMA.
        return unsafe { avx::scale::<false>(out, s, w) };
    }
    for ((o, &s), &w) in out.iter_mut().zip(s).zip(w) {
        *o = s * w;
    }
}

/// `acc[i] += s[i] * w[i]` (real weights) over the shortest of the three.
#[inline(always)]
pub(crate) fn scale_add(acc: &mut [Complex32], s: &[Complex32], w: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if wide() {
        // SAFETY: the processor has AVX2 and FMA.
        return unsafe { avx::scale::<true>(acc, s, w) };
    }
    for ((a, &s), &w) in acc.iter_mut().zip(s).zip(w) {
        *a += s * w;
    }
}

/// Writes `rows` rows of `batch` (`[row][kx]`, `ncx` per row) into the columns of `out`
/// (`[kx][y]`, `ny` per column) at rows `y0..y0 + rows`.
#[inline(always)]
pub(crate) fn rows_to_columns(
    batch: &[Complex32],
    ncx: usize,
    rows: usize,
    out: &mut [Complex32],
    ny: usize,
    y0: usize,
) {
    assert!(batch.len() >= rows * ncx && out.len() >= ncx * ny && y0 + rows <= ny);
    let mut kx0 = 0;
    #[cfg(target_arch = "x86_64")]
    if wide() && rows.is_multiple_of(4) {
        // SAFETY: the processor has AVX2; the bounds are asserted above.
        kx0 = unsafe { avx::rows_to_columns(batch, ncx, rows, out, ny, y0) };
    }
    for kx in kx0..ncx {
        for (j, v) in out[kx * ny + y0..][..rows].iter_mut().enumerate() {
            *v = batch[j * ncx + kx];
        }
    }
}

/// Reads rows `ys` of the columns of `data` (`[kx][y]`, `ny` per column, `ncx` columns) into
/// the rows of `batch` (`[row][kx]`, `ncx` per row).
#[inline(always)]
pub(crate) fn columns_to_rows(
    data: &[Complex32],
    ny: usize,
    ncx: usize,
    ys: &[usize],
    batch: &mut [Complex32],
) {
    assert!(batch.len() >= ys.len() * ncx && data.len() >= ncx * ny);
    assert!(ys.iter().all(|&y| y < ny));
    let mut kx0 = 0;
    #[cfg(target_arch = "x86_64")]
    {
        let consecutive = ys.windows(2).all(|p| p[1] == p[0] + 1);
        if wide() && consecutive && ys.len().is_multiple_of(4) {
            // SAFETY: the processor has AVX2; the rows are consecutive and in bounds.
            kx0 = unsafe { avx::columns_to_rows(data, ny, ncx, ys[0], ys.len(), batch) };
        }
    }
    for kx in kx0..ncx {
        let column = &data[kx * ny..][..ny];
        for (j, &y) in ys.iter().enumerate() {
            batch[j * ncx + kx] = column[y];
        }
    }
}

/// The half spectra `a` and `b` (`n / 2 + 1` values each) of the rows whose values were the
/// real and the imaginary parts of the transformed `z` (`n` values, `n` even): a real row's
/// spectrum is conjugate-symmetric, so `A[k] = (Z[k] + conj Z[n - k]) / 2` and `B[k] = (Z[k] -
/// conj Z[n - k]) / 2i`. Without `b`, the imaginary row was zero and only `a` is written.
#[inline(always)]
pub(crate) fn part_rows(z: &[Complex32], a: &mut [Complex32], b: Option<&mut [Complex32]>) {
    let n = z.len();
    let h = n / 2;
    assert!(
        n.is_multiple_of(2) && a.len() == h + 1,
        "half spectra of an even row"
    );
    let mirror = |k: usize| z[(n - k) % n].conj();
    match b {
        Some(b) => {
            assert_eq!(b.len(), h + 1, "half spectra of an even row");
            let mut done = 1;
            #[cfg(target_arch = "x86_64")]
            if wide() {
                // SAFETY: the processor has AVX2 and FMA; the lengths are checked above.
                done = unsafe { avx::part_rows(z, a, b) };
            }
            for k in (0..1).chain(done..h + 1) {
                let (s, m) = (z[k], mirror(k));
                let (sum, diff) = (s + m, s - m);
                a[k] = Complex32::new(0.5 * sum.re, 0.5 * sum.im);
                b[k] = Complex32::new(0.5 * diff.im, -0.5 * diff.re);
            }
        }
        None => {
            for (k, a) in a.iter_mut().enumerate() {
                let sum = z[k] + mirror(k);
                *a = Complex32::new(0.5 * sum.re, 0.5 * sum.im);
            }
        }
    }
}

/// The full spectrum `z` (`n` values, `n` even) of the complex row whose real part has the
/// half spectrum `a` and whose imaginary part has `b` (zero without `b`), `n / 2 + 1` values
/// each: `Z[k] = A[k] + i B[k]` and `Z[n - k] = conj A[k] + i conj B[k]`. The zero and Nyquist
/// frequencies of a real row are real; their imaginary parts, rounding's, are dropped.
#[inline(always)]
pub(crate) fn join_rows(a: &[Complex32], b: Option<&[Complex32]>, z: &mut [Complex32]) {
    let n = z.len();
    let h = n / 2;
    assert!(
        n.is_multiple_of(2) && a.len() == h + 1,
        "half spectra of an even row"
    );
    let zero = Complex32::new(0.0, 0.0);
    let mut done = 1;
    if let Some(b) = b {
        assert_eq!(b.len(), h + 1, "half spectra of an even row");
        #[cfg(target_arch = "x86_64")]
        if wide() {
            // SAFETY: the processor has AVX2 and FMA; the lengths are checked above.
            done = unsafe { avx::join_rows(a, b, z) };
        }
    }
    let b_at = |k: usize| b.map_or(zero, |b| b[k]);
    z[0] = Complex32::new(a[0].re, b_at(0).re);
    z[h] = Complex32::new(a[h].re, b_at(h).re);
    for k in done..h {
        let (a, b) = (a[k], b_at(k));
        z[k] = Complex32::new(a.re - b.im, a.im + b.re);
        z[n - k] = Complex32::new(a.re + b.im, b.re - a.im);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx {
    //! The AVX2 and FMA bodies: four complex values to a 256-bit register, interleaved
    //! (re, im); products by `fmaddsub` on the real and imaginary parts duplicated.
    use std::arch::x86_64::*;

    use rustfft::num_complex::Complex32;

    /// `s * k` (`CONJ`: `s * conj(k)`) of four complex values.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn product<const CONJ: bool>(s: __m256, k: __m256) -> __m256 {
        let (kr, ki) = (_mm256_moveldup_ps(k), _mm256_movehdup_ps(k));
        let swapped = _mm256_mul_ps(_mm256_permute_ps(s, 0b1011_0001), ki);
        if CONJ {
            _mm256_fmsubadd_ps(s, kr, swapped)
        } else {
            _mm256_fmaddsub_ps(s, kr, swapped)
        }
    }

    /// [`super::products`] four values at a time; returns how many it did (the rest, fewer
    /// than four, are the caller's).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn products<const CONJ: bool, const ADD: bool>(
        out: *mut Complex32,
        s: *const Complex32,
        k: *const Complex32,
        n: usize,
    ) -> usize {
        let (o, sp, kp) = (out as *mut f32, s as *const f32, k as *const f32);
        let mut i = 0;
        while i + 4 <= n {
            let p = product::<CONJ>(
                _mm256_loadu_ps(sp.add(2 * i)),
                _mm256_loadu_ps(kp.add(2 * i)),
            );
            let p = if ADD {
                _mm256_add_ps(_mm256_loadu_ps(o.add(2 * i)), p)
            } else {
                p
            };
            _mm256_storeu_ps(o.add(2 * i), p);
            i += 4;
        }
        i
    }

    /// `out = s * w` (`ADD`: `out += s * w`), real weights `w`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn scale<const ADD: bool>(out: &mut [Complex32], s: &[Complex32], w: &[f32]) {
        let n = out.len().min(s.len()).min(w.len());
        let (o, sp, wp) = (
            out.as_mut_ptr() as *mut f32,
            s.as_ptr() as *const f32,
            w.as_ptr(),
        );
        // Each weight twice, for the real and the imaginary part.
        let pairs = _mm256_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3);
        let mut i = 0;
        while i + 4 <= n {
            let w4 = _mm256_castps128_ps256(_mm_loadu_ps(wp.add(i)));
            let w8 = _mm256_permutevar8x32_ps(w4, pairs);
            let v = _mm256_loadu_ps(sp.add(2 * i));
            let r = if ADD {
                _mm256_fmadd_ps(v, w8, _mm256_loadu_ps(o.add(2 * i)))
            } else {
                _mm256_mul_ps(v, w8)
            };
            _mm256_storeu_ps(o.add(2 * i), r);
            i += 4;
        }
        for j in i..n {
            if ADD {
                out[j] += s[j] * w[j];
            } else {
                out[j] = s[j] * w[j];
            }
        }
    }

    /// Four complex values in reverse order.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn reverse(v: __m256) -> __m256 {
        _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(v), 0b00_01_10_11))
    }

    /// The sign bits of the imaginary parts (`IMAGINARY`) or of the real parts.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn signs<const IMAGINARY: bool>() -> __m256 {
        if IMAGINARY {
            _mm256_setr_ps(0.0, -0.0, 0.0, -0.0, 0.0, -0.0, 0.0, -0.0)
        } else {
            _mm256_setr_ps(-0.0, 0.0, -0.0, 0.0, -0.0, 0.0, -0.0, 0.0)
        }
    }

    /// [`super::part_rows`] for `k` from 1, four at a time; returns the first `k` left to the
    /// caller (`z` even, `a` and `b` of `z.len() / 2 + 1`).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn part_rows(
        z: &[Complex32],
        a: &mut [Complex32],
        b: &mut [Complex32],
    ) -> usize {
        let (n, h) = (z.len(), z.len() / 2);
        let (zp, ap, bp) = (
            z.as_ptr() as *const f32,
            a.as_mut_ptr() as *mut f32,
            b.as_mut_ptr() as *mut f32,
        );
        let (half, imaginary) = (_mm256_set1_ps(0.5), signs::<true>());
        let mut k = 1;
        while k + 4 <= h {
            let s = _mm256_loadu_ps(zp.add(2 * k));
            // conj Z[n - k], ..., conj Z[n - k - 3].
            let m = _mm256_xor_ps(reverse(_mm256_loadu_ps(zp.add(2 * (n - k - 3)))), imaginary);
            let (sum, diff) = (_mm256_add_ps(s, m), _mm256_sub_ps(s, m));
            _mm256_storeu_ps(ap.add(2 * k), _mm256_mul_ps(half, sum));
            // diff / 2i = (diff.im, -diff.re) / 2.
            let swapped = _mm256_xor_ps(_mm256_permute_ps(diff, 0b1011_0001), imaginary);
            _mm256_storeu_ps(bp.add(2 * k), _mm256_mul_ps(half, swapped));
            k += 4;
        }
        k
    }

    /// [`super::join_rows`] for `k` from 1, four at a time (and their mirrors); returns the
    /// first `k` left to the caller (`z` even, `a` and `b` of `z.len() / 2 + 1`).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn join_rows(a: &[Complex32], b: &[Complex32], z: &mut [Complex32]) -> usize {
        let (n, h) = (z.len(), z.len() / 2);
        let (ap, bp, zp) = (
            a.as_ptr() as *const f32,
            b.as_ptr() as *const f32,
            z.as_mut_ptr() as *mut f32,
        );
        let (imaginary, real) = (signs::<true>(), signs::<false>());
        let mut k = 1;
        while k + 4 <= h {
            let av = _mm256_loadu_ps(ap.add(2 * k));
            // i B = (-B.im, B.re).
            let ib = _mm256_xor_ps(
                _mm256_permute_ps(_mm256_loadu_ps(bp.add(2 * k)), 0b1011_0001),
                real,
            );
            _mm256_storeu_ps(zp.add(2 * k), _mm256_add_ps(av, ib));
            // Z[n - k] = conj(A - i B), stored from Z[n - k - 3] up.
            let mirror = _mm256_xor_ps(_mm256_sub_ps(av, ib), imaginary);
            _mm256_storeu_ps(zp.add(2 * (n - k - 3)), reverse(mirror));
            k += 4;
        }
        k
    }

    /// Transposes the 4 x 4 complex values in `r` (four rows of four).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn transpose4(r: [__m256d; 4]) -> [__m256d; 4] {
        let t0 = _mm256_unpacklo_pd(r[0], r[1]);
        let t1 = _mm256_unpackhi_pd(r[0], r[1]);
        let t2 = _mm256_unpacklo_pd(r[2], r[3]);
        let t3 = _mm256_unpackhi_pd(r[2], r[3]);
        [
            _mm256_permute2f128_pd(t0, t2, 0x20),
            _mm256_permute2f128_pd(t1, t3, 0x20),
            _mm256_permute2f128_pd(t0, t2, 0x31),
            _mm256_permute2f128_pd(t1, t3, 0x31),
        ]
    }

    /// [`super::rows_to_columns`] in blocks of 4 x 4 for `rows` a multiple of 4; returns the
    /// first column left to the caller.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn rows_to_columns(
        batch: &[Complex32],
        ncx: usize,
        rows: usize,
        out: &mut [Complex32],
        ny: usize,
        y0: usize,
    ) -> usize {
        let (b, o) = (batch.as_ptr() as *const f64, out.as_mut_ptr() as *mut f64);
        let mut kx = 0;
        while kx + 4 <= ncx {
            for j in (0..rows).step_by(4) {
                let r = [0, 1, 2, 3].map(|i| _mm256_loadu_pd(b.add((j + i) * ncx + kx)));
                for (i, c) in transpose4(r).into_iter().enumerate() {
                    _mm256_storeu_pd(o.add((kx + i) * ny + y0 + j), c);
                }
            }
            kx += 4;
        }
        kx
    }

    /// [`super::columns_to_rows`] in blocks of 4 x 4 for the `rows` consecutive rows from `y0`,
    /// `rows` a multiple of 4; returns the first column left to the caller.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn columns_to_rows(
        data: &[Complex32],
        ny: usize,
        ncx: usize,
        y0: usize,
        rows: usize,
        batch: &mut [Complex32],
    ) -> usize {
        let (d, b) = (data.as_ptr() as *const f64, batch.as_mut_ptr() as *mut f64);
        let mut kx = 0;
        while kx + 4 <= ncx {
            for j in (0..rows).step_by(4) {
                let c = [0, 1, 2, 3].map(|i| _mm256_loadu_pd(d.add((kx + i) * ny + y0 + j)));
                for (i, r) in transpose4(c).into_iter().enumerate() {
                    _mm256_storeu_pd(b.add((j + i) * ncx + kx), r);
                }
            }
            kx += 4;
        }
        kx
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn complex(n: usize, seed: u64) -> Vec<Complex32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| Complex32::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)))
            .collect()
    }

    fn close(a: &[Complex32], b: &[Complex32]) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).norm() < 1e-6, "{i}: {x} against {y}");
        }
    }

    #[test]
    fn rows_parted_and_joined_are_the_symmetric_sums() {
        // Lengths with and without a remainder past the last four, as the plain loops do.
        for n in [2usize, 6, 10, 16, 18, 128, 144] {
            let h = n / 2;
            let z = complex(n, n as u64);
            let mirror = |k: usize| z[(n - k) % n].conj();
            let mut a = vec![Complex32::default(); h + 1];
            let mut b = vec![Complex32::default(); h + 1];
            part_rows(&z, &mut a, Some(&mut b));
            let i = Complex32::new(0.0, 1.0);
            let want_a: Vec<Complex32> = (0..=h).map(|k| (z[k] + mirror(k)) * 0.5).collect();
            let want_b: Vec<Complex32> = (0..=h).map(|k| (z[k] - mirror(k)) / (2.0 * i)).collect();
            close(&a, &want_a);
            close(&b, &want_b);
            let mut only = vec![Complex32::default(); h + 1];
            part_rows(&z, &mut only, None);
            close(&only, &want_a);
            let (a, b) = (complex(h + 1, 7), complex(h + 1, 8));
            let mut joined = vec![Complex32::default(); n];
            for b in [Some(&b[..]), None] {
                join_rows(&a, b, &mut joined);
                let b_at = |k: usize| b.map_or(Complex32::default(), |b| b[k]);
                let want: Vec<Complex32> = (0..n)
                    .map(|k| match k {
                        0 => Complex32::new(a[0].re, b_at(0).re),
                        k if k == h => Complex32::new(a[h].re, b_at(h).re),
                        k if k < h => a[k] + i * b_at(k),
                        k => a[n - k].conj() + i * b_at(n - k).conj(),
                    })
                    .collect();
                close(&joined, &want);
            }
        }
    }

    #[test]
    fn the_products_are_the_complex_arithmetics() {
        // Lengths with and without a remainder past the last four.
        for n in [0, 3, 4, 13, 97] {
            let (s, k, a) = (complex(n, 1), complex(n, 2), complex(n, 3));
            let w: Vec<f32> = complex(n, 4).iter().map(|c| c.re).collect();
            let mut acc = a.clone();
            mul_add(&mut acc, &s, &k);
            let expect: Vec<_> = (0..n).map(|i| a[i] + s[i] * k[i]).collect();
            close(&acc, &expect);
            for conj in [false, true] {
                let mut prod = s.clone();
                mul_assign(&mut prod, &k, conj);
                let expect: Vec<_> = (0..n)
                    .map(|i| s[i] * if conj { k[i].conj() } else { k[i] })
                    .collect();
                close(&prod, &expect);
            }
            let mut out = vec![Complex32::new(9.0, 9.0); n];
            mul_conj(&mut out, &s, &k);
            close(
                &out,
                &(0..n).map(|i| s[i] * k[i].conj()).collect::<Vec<_>>(),
            );
            scale(&mut out, &s, &w);
            close(&out, &(0..n).map(|i| s[i] * w[i]).collect::<Vec<_>>());
            let mut acc = a.clone();
            scale_add(&mut acc, &s, &w);
            close(
                &acc,
                &(0..n).map(|i| a[i] + s[i] * w[i]).collect::<Vec<_>>(),
            );
        }
    }

    #[test]
    fn rows_and_columns_trade_places_exactly() {
        // 8 and 6 rows (the wide path and the plain one), column counts with a remainder.
        for (rows, ncx, ny, y0) in [(8, 97, 40, 16), (8, 12, 8, 0), (6, 13, 20, 3), (4, 5, 9, 5)] {
            let batch = complex(rows * ncx, 5);
            let mut out = complex(ncx * ny, 6);
            let before = out.clone();
            rows_to_columns(&batch, ncx, rows, &mut out, ny, y0);
            for kx in 0..ncx {
                for y in 0..ny {
                    let expect = if (y0..y0 + rows).contains(&y) {
                        batch[(y - y0) * ncx + kx]
                    } else {
                        before[kx * ny + y]
                    };
                    assert_eq!(out[kx * ny + y], expect, "{rows} rows: ({kx}, {y})");
                }
            }
            // And back, from consecutive rows and from rows out of order.
            let ys: Vec<usize> = (y0..y0 + rows).collect();
            let mut back = vec![Complex32::new(0.0, 0.0); rows * ncx];
            columns_to_rows(&out, ny, ncx, &ys, &mut back);
            assert_eq!(back, batch);
            let shuffled: Vec<usize> = ys.iter().rev().copied().collect();
            columns_to_rows(&out, ny, ncx, &shuffled, &mut back);
            for (j, &y) in shuffled.iter().enumerate() {
                assert_eq!(back[j * ncx..][..ncx], batch[(y - y0) * ncx..][..ncx]);
            }
        }
    }
}
