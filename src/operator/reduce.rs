//! Sums over whole frames, in parallel and with the same result on any number of threads: the
//! values are cut into fixed blocks of [`BLOCK`], each block is summed with several f64
//! accumulators (so the additions do not wait on one another), and the block sums are added in
//! order. At 20 MP a serial f64 sum is one dependent addition per pixel, about 25 ms, and the
//! conjugate gradients take three dot products per iteration.

use rayon::prelude::*;

/// Values summed by one task.
pub const BLOCK: usize = 1 << 14;

/// `sum_i f(block)` over the blocks `[i * BLOCK, (i + 1) * BLOCK)` of `0..n`, in block order.
pub fn sum_blocks(n: usize, f: impl Fn(std::ops::Range<usize>) -> f64 + Sync) -> f64 {
    if n <= BLOCK {
        return f(0..n);
    }
    let sums: Vec<f64> = (0..n.div_ceil(BLOCK))
        .into_par_iter()
        .map(|i| f(i * BLOCK..((i + 1) * BLOCK).min(n)))
        .collect();
    sums.iter().sum()
}

/// `sum_i g(i)` over `i` in `range`, in four interleaved f64 accumulators.
#[inline(always)]
pub fn sum4(range: std::ops::Range<usize>, g: impl Fn(usize) -> f64) -> f64 {
    let mut acc = [0.0f64; 4];
    let (start, end) = (range.start, range.end);
    let mut i = start;
    while i + 4 <= end {
        for (j, a) in acc.iter_mut().enumerate() {
            *a += g(i + j);
        }
        i += 4;
    }
    for (a, k) in acc.iter_mut().zip(i..end) {
        *a += g(k);
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
}

/// `sum_i a[i] b[i]` in f64 over the shorter of the two: the same sums, in the same order, as
/// `sum4(0..n, |i| a[i] as f64 * b[i] as f64)`, in vector registers (AVX2 where the processor
/// has it; the sum's order, not the instructions, fixes its bits).
#[inline(always)]
pub fn products4(a: &[f32], b: &[f32]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if super::simd::wide() {
        // SAFETY: the processor has AVX2 and FMA.
        return unsafe { products4_wide(a, b) };
    }
    products4_plain(a, b)
}

/// [`products4`] compiled for AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn products4_wide(a: &[f32], b: &[f32]) -> f64 {
    products4_plain(a, b)
}

#[inline(always)]
fn products4_plain(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (a[..n].chunks_exact(4), b[..n].chunks_exact(4));
    let (rest_a, rest_b) = (a.remainder(), b.remainder());
    let mut acc = [0.0f64; 4];
    for (x, y) in a.zip(b) {
        for j in 0..4 {
            acc[j] += x[j] as f64 * y[j] as f64;
        }
    }
    for (j, (&x, &y)) in rest_a.iter().zip(rest_b).enumerate() {
        acc[j] += x as f64 * y as f64;
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
}

/// Dot product accumulated in f64, in parallel blocks ([`sum_blocks`]).
pub fn dot(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "dot: lengths");
    sum_blocks(a.len(), |r| products4(&a[r.clone()], &b[r]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_matches_the_serial_sum_and_does_not_depend_on_the_threads() {
        for n in [0, 1, 5, BLOCK - 1, BLOCK, 3 * BLOCK + 7] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 37) % 101) as f32 / 7.0 - 6.0)
                .collect();
            let b: Vec<f32> = (0..n).map(|i| ((i * 11) % 53) as f32 / 3.0 - 8.0).collect();
            let serial: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
            let d = dot(&a, &b);
            assert!(
                (d - serial).abs() <= 1e-12 * serial.abs().max(1.0),
                "{n}: {d} {serial}"
            );
            let one = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap()
                .install(|| dot(&a, &b));
            assert_eq!(d.to_bits(), one.to_bits(), "{n}: one thread");
        }
    }

    #[test]
    fn products4_is_sum4_of_the_products_to_the_bit() {
        for n in [0, 1, 3, 4, 7, 64, 4510] {
            let a: Vec<f32> = (0..n)
                .map(|i| ((i * 37) % 101) as f32 / 7.3 - 6.0)
                .collect();
            let b: Vec<f32> = (0..n).map(|i| ((i * 11) % 53) as f32 / 3.1 - 8.0).collect();
            let want = sum4(0..n, |i| a[i] as f64 * b[i] as f64);
            assert_eq!(products4(&a, &b).to_bits(), want.to_bits(), "{n}");
            assert_eq!(products4_plain(&a, &b).to_bits(), want.to_bits(), "{n}");
        }
    }

    #[test]
    fn sum4_adds_every_index_once() {
        for end in 0..11 {
            let s = sum4(2..end.max(2), |i| i as f64);
            let want: usize = (2..end.max(2)).sum();
            assert_eq!(s, want as f64);
        }
    }
}
