//! Image quality against the truth (RMSE over the whole frame or its interior, PSNR, SSIM) and
//! the process's peak memory, for the accuracy benchmark and the demo.

/// Share of each side left out of the interior: the frame's edges hold light from outside it
/// and are the hardest part to restore, so the paper's comparisons and ours use the interior.
pub const INTERIOR_MARGIN: f64 = 0.10;

/// Root-mean-square difference of two same-sized planes.
pub fn rmse(a: &[f32], b: &[f32]) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let sum: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    (sum / a.len().max(1) as f64).sqrt()
}

/// The rectangle `[x0, x1) x [y0, y1)` left after cutting `margin` of each side.
pub fn interior(width: usize, height: usize, margin: f64) -> [usize; 4] {
    let (mx, my) = (
        (width as f64 * margin).round() as usize,
        (height as f64 * margin).round() as usize,
    );
    [mx, my, width - mx, height - my]
}

/// RMSE over the interior rectangle ([`INTERIOR_MARGIN`]) of `width` x `height` planes.
pub fn interior_rmse(a: &[f32], b: &[f32], width: usize, height: usize) -> f64 {
    let [x0, y0, x1, y1] = interior(width, height, INTERIOR_MARGIN);
    let (mut sum, mut n) = (0.0f64, 0usize);
    for y in y0..y1 {
        let row = y * width;
        for x in x0..x1 {
            sum += f64::from(a[row + x] - b[row + x]).powi(2);
            n += 1;
        }
    }
    (sum / n.max(1) as f64).sqrt()
}

/// Peak signal-to-noise ratio in dB for data of full scale 1.
pub fn psnr(rmse: f64) -> f64 {
    if rmse > 0.0 {
        -20.0 * rmse.log10()
    } else {
        f64::INFINITY
    }
}

/// Structural similarity (Wang, Bovik, Sheikh & Simoncelli 2004) of two `width` x `height`
/// planes of data range 1: local means, variances and covariance under an 11 x 11 Gaussian
/// window of sigma 1.5, `K1 = 0.01`, `K2 = 0.03`, averaged over the window positions that lie
/// inside the frame (scikit-image's `structural_similarity(..., gaussian_weights=True,
/// sigma=1.5, use_sample_covariance=False, data_range=1)` computes the same).
pub fn ssim(a: &[f32], b: &[f32], width: usize, height: usize) -> f64 {
    const RADIUS: usize = 5;
    const SIGMA: f64 = 1.5;
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    if width <= 2 * RADIUS || height <= 2 * RADIUS {
        return f64::NAN;
    }
    let taps: Vec<f64> = (0..=2 * RADIUS)
        .map(|i| (-((i as f64 - RADIUS as f64).powi(2)) / (2.0 * SIGMA * SIGMA)).exp())
        .collect();
    let total: f64 = taps.iter().sum();
    let taps: Vec<f64> = taps.iter().map(|t| t / total).collect();
    // Separable Gaussian filtering of each product plane, valid positions only.
    let filter = |plane: &dyn Fn(usize) -> f64| -> Vec<f64> {
        let (ow, oh) = (width - 2 * RADIUS, height - 2 * RADIUS);
        let mut rows = vec![0.0f64; ow * height];
        for y in 0..height {
            for x in 0..ow {
                rows[y * ow + x] = taps
                    .iter()
                    .enumerate()
                    .map(|(i, t)| t * plane(y * width + x + i))
                    .sum();
            }
        }
        let mut out = vec![0.0f64; ow * oh];
        for y in 0..oh {
            for x in 0..ow {
                out[y * ow + x] = taps
                    .iter()
                    .enumerate()
                    .map(|(i, t)| t * rows[(y + i) * ow + x])
                    .sum();
            }
        }
        out
    };
    let (fa, fb) = (|i: usize| f64::from(a[i]), |i: usize| f64::from(b[i]));
    let mu_a = filter(&fa);
    let mu_b = filter(&fb);
    let aa = filter(&|i| fa(i) * fa(i));
    let bb = filter(&|i| fb(i) * fb(i));
    let ab = filter(&|i| fa(i) * fb(i));
    let sum: f64 = (0..mu_a.len())
        .map(|i| {
            let (ma, mb) = (mu_a[i], mu_b[i]);
            let (va, vb, cov) = (aa[i] - ma * ma, bb[i] - mb * mb, ab[i] - ma * mb);
            ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))
        })
        .sum();
    sum / mu_a.len() as f64
}

/// The peak resident memory of this process (or of one it started), resettable on Linux
/// (`/proc/PID/clear_refs`), so each benchmark configuration or stage reports its own peak.
/// `None` where the platform does not tell.
pub struct PeakMemory;

impl PeakMemory {
    /// Starts a new measurement: the peak becomes the current resident size.
    pub fn reset() {
        // Best effort: where this is not available, `peak_bytes` keeps the lifetime peak.
        let _ = Self::reset_process("self");
    }

    /// The peak resident size since the last [`reset`](Self::reset) (`VmHWM`).
    pub fn peak_bytes() -> Option<u64> {
        Self::peak_bytes_of("self")
    }

    /// [`reset`](Self::reset) for the process `pid` (a process id, or `self`), one of ours
    /// (a server this process started, say); whether it could be reset.
    pub fn reset_process(pid: &str) -> bool {
        std::fs::write(format!("/proc/{pid}/clear_refs"), "5").is_ok()
    }

    /// The peak resident size of the process `pid` since its last reset (`VmHWM`).
    pub fn peak_bytes_of(pid: &str) -> Option<u64> {
        Self::status_bytes(pid, "VmHWM:")
    }

    /// The current resident size of the process `pid` (`VmRSS`).
    pub fn resident_bytes_of(pid: &str) -> Option<u64> {
        Self::status_bytes(pid, "VmRSS:")
    }

    /// A field of `/proc/PID/status` given in kB, in bytes.
    fn status_bytes(pid: &str, field: &str) -> Option<u64> {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let line = status.lines().find(|l| l.starts_with(field))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib * 1024)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(width: usize, height: usize) -> Vec<f32> {
        (0..width * height)
            .map(|i| {
                let (x, y) = ((i % width) as f32, (i / width) as f32);
                0.5 + 0.4 * (0.3 * x).sin() * (0.2 * y).cos()
            })
            .collect()
    }

    #[test]
    fn rmse_and_psnr_of_a_constant_offset() {
        let a = vec![0.5f32; 100];
        let b = vec![0.6f32; 100];
        assert!((rmse(&a, &b) - 0.1).abs() < 1e-6);
        assert!((psnr(0.1) - 20.0).abs() < 1e-9);
        assert!(psnr(0.0).is_infinite());
    }

    #[test]
    fn interior_rmse_ignores_the_margin() {
        let (w, h) = (50, 40);
        let a = vec![0.0f32; w * h];
        let mut b = a.clone();
        // Errors only in the outer 10 %.
        for y in 0..h {
            b[y * w] = 1.0;
            b[y * w + w - 1] = 1.0;
        }
        assert_eq!(interior(w, h, INTERIOR_MARGIN), [5, 4, 45, 36]);
        assert_eq!(interior_rmse(&a, &b, w, h), 0.0);
        assert!(rmse(&a, &b) > 0.1);
    }

    #[test]
    fn ssim_is_one_for_identical_images_and_drops_with_noise() {
        let (w, h) = (64, 48);
        let a = ramp(w, h);
        assert!((ssim(&a, &a, w, h) - 1.0).abs() < 1e-12);
        let noisy: Vec<f32> = a
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % 2 == 0 { 0.05 } else { -0.05 })
            .collect();
        let s = ssim(&a, &noisy, w, h);
        assert!(s < 0.9 && s > 0.0, "{s}");
    }

    /// Against scikit-image 0.26 on the same planes:
    /// `structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
    /// use_sample_covariance=False, data_range=1)` where `a` is [`ramp`] and `b` is `a` times 0.8
    /// plus 0.1 (`skimage` crops the same 5-pixel border before averaging).
    #[test]
    fn ssim_matches_scikit_image() {
        let (w, h) = (64, 48);
        let a = ramp(w, h);
        let b: Vec<f32> = a.iter().map(|v| 0.8 * v + 0.1).collect();
        let s = ssim(&a, &b, w, h);
        assert!((s - SKIMAGE_SSIM).abs() < 1e-4, "{s} vs {SKIMAGE_SSIM}");
    }

    const SKIMAGE_SSIM: f64 = 0.972_830_263;

    #[test]
    fn peak_memory_grows_with_an_allocation() {
        PeakMemory::reset();
        let before = PeakMemory::peak_bytes().expect("Linux reports VmHWM");
        let block = vec![1u8; 64 << 20];
        std::hint::black_box(&block);
        let after = PeakMemory::peak_bytes().unwrap();
        assert!(after >= 64 << 20, "{before} -> {after}");
    }
}
