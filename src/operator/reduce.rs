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

/// Dot product accumulated in f64, in parallel blocks ([`sum_blocks`]).
pub fn dot(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "dot: lengths");
    sum_blocks(a.len(), |r| sum4(r, |i| a[i] as f64 * b[i] as f64))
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
    fn sum4_adds_every_index_once() {
        for end in 0..11 {
            let s = sum4(2..end.max(2), |i| i as f64);
            let want: usize = (2..end.max(2)).sum();
            assert_eq!(s, want as f64);
        }
    }
}
