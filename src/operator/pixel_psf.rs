//! `H` of Eq. (5) with every source pixel's own PSF, straight from the dwell points: source
//! pixel `p` sends the share `w_d` of its light to `M_d p` for each dwell point `d`, splatted
//! bilinearly onto the four pixels around it. That is the convention of
//! [`rasterize`](crate::psf::rasterize), so the PSF this operator applies at `p` is exactly the
//! rasterised PSF of `p` (Fig. 7), with no kernel to truncate it; the adjoint is the matching
//! bilinear gather, `[H* z](p) = sum_d w_d z(M_d p)`, with the same four weights, so the two are
//! exact transposes. The cost is four multiply-adds per dwell point per pixel, whatever the
//! kernel size: nothing is rasterised or stored but the dwell points.
//!
//! Domain as for [`SvConv`](super::SvConv): with [`Boundary::Enlarged`] the estimate lives on
//! the frame grown by the PSF radius ([`kernel_radius`] on the frame), with
//! [`Boundary::Frame`] on the frame itself; light landing outside the frame is lost either way.
//! Splats go to a frame grown by a margin that holds the largest displacement anywhere on the
//! domain, so the inner loops need no bounds tests and the frame is cropped out at the end.
//!
//! Parallel with rayon and free of races: the forward scatter runs over bands of source rows,
//! each into its own buffer (the rows its light can reach), and a second pass sums the buffers
//! row by row, so results are deterministic; the adjoint gathers each domain row independently.

use std::sync::Mutex;

use rayon::prelude::*;

use super::{Boundary, Domain, LinearOperator};
use crate::geometry::Affine;
use crate::motion::DwellPoint;
use crate::psf::kernel_radius;

/// Dwell tolerance (px) of the path this operator is built from in pixel-by-pixel RL, coarser
/// than the PSF grid's ([`GRID_DWELL_TOLERANCE_PX`](crate::pipeline::GRID_DWELL_TOLERANCE_PX),
/// 0.25 px) because the cost is linear in the dwell points. On the 512 x 512 heavy-blur benchmark
/// (30 RL iterations): 393 points at 0.25 px, 15.7 s, RMSE ratio 0.2149; 178 at 0.5 px, 7.6 s,
/// 0.2149; 87 at 1 px, 4.3 s, 0.2148; 43 at 2 px, 2.0 s, 0.2159. Merged points keep the
/// dwell-weighted mean of their maps, so a 1 px spread only redistributes light within the
/// bilinear splat's own reach.
pub const PIXEL_PSF_DWELL_TOLERANCE_PX: f64 = 1.0;

/// Source rows per band of the forward scatter.
const BAND_ROWS: usize = 32;

/// One dwell point: its share of the exposure (normalised to sum 1) and its map, offset to
/// the padded grid.
#[derive(Debug, Clone, Copy)]
struct Point {
    weight: f32,
    map: Affine,
}

/// `H` of Eq. (5) with each pixel's own rasterised PSF, from the dwell points.
pub struct PixelPsf {
    domain: Domain,
    dw: usize,
    dh: usize,
    /// Margin of the padded grid around the domain (holds every splat).
    margin: usize,
    /// Padded grid width, `dw + 2 margin`.
    pw: usize,
    points: Vec<Point>,
    /// One scatter buffer per band of [`BAND_ROWS`] source rows (`rows + 2 margin` padded rows).
    buffers: Mutex<Vec<Vec<f32>>>,
}

impl PixelPsf {
    /// Builds the operator for a `width` x `height` frame from the dwell points of its capture.
    pub fn new(dwell: &[DwellPoint], width: usize, height: usize, boundary: Boundary) -> Self {
        let radius = kernel_radius(dwell, width as f64, height as f64);
        let domain = Domain::new(width, height, boundary, radius);
        let (dw, dh) = domain.size();
        let pad = domain.pad as f64;
        // The largest displacement on the domain (at a corner: the maps are affine), plus the
        // bilinear neighbour and a pixel for rounding.
        let corners = [
            [-pad, -pad],
            [width as f64 - 1.0 + pad, -pad],
            [-pad, height as f64 - 1.0 + pad],
            [width as f64 - 1.0 + pad, height as f64 - 1.0 + pad],
        ];
        let reach = dwell
            .iter()
            .flat_map(|d| corners.iter().map(move |&p| d.transform.displacement(p)))
            .map(|v| v[0].abs().max(v[1].abs()))
            .fold(0.0, f64::max);
        let margin = reach.ceil() as usize + 2;
        let total: f64 = dwell.iter().map(|d| d.weight).sum();
        // Padded column of domain pixel (sx, sy) is sx + margin; of frame point x, x + pad + margin.
        let shift = pad + margin as f64;
        let points = dwell
            .iter()
            .map(|d| {
                let m = d.transform;
                // Maps domain coordinates to padded coordinates: q = M (s - pad) + pad + margin.
                let map = Affine {
                    c: m.c - (m.a + m.b) * pad + shift,
                    f: m.f - (m.d + m.e) * pad + shift,
                    ..m
                };
                Point {
                    weight: (d.weight / total) as f32,
                    map,
                }
            })
            .collect();
        let buffers = (0..dh.div_ceil(BAND_ROWS))
            .map(|b| {
                let rows = BAND_ROWS.min(dh - b * BAND_ROWS) + 2 * margin;
                vec![0.0f32; rows * (dw + 2 * margin)]
            })
            .collect();
        PixelPsf {
            domain,
            dw,
            dh,
            margin,
            pw: dw + 2 * margin,
            points,
            buffers: Mutex::new(buffers),
        }
    }

    /// The domain of the estimate `u` around the frame.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    /// Bytes held by the dwell points and the scatter buffers.
    pub fn memory_bytes(&self) -> usize {
        let buffers: usize = self
            .buffers
            .lock()
            .map(|b| b.iter().map(|v| v.len() * 4).sum())
            .unwrap_or(0);
        std::mem::size_of_val(self.points.as_slice()) + buffers
    }

    /// Calls `f(sx, index, weights)` for every pixel of domain row `sy` and dwell point `p`:
    /// the padded-grid index of the top-left of the four pixels around `M_d p` and their
    /// bilinear weights times the dwell weight (the splat of
    /// [`rasterize`](crate::psf::rasterize)). The one place both directions take their weights
    /// from, so they are exact transposes. Positions step along the row in 32.32 fixed point
    /// (error below 1e-6 px over any row), which keeps the floor and fraction to integer
    /// operations.
    #[inline(always)]
    fn row_taps(&self, sy: usize, p: &Point, mut f: impl FnMut(usize, usize, [f32; 4])) {
        const ONE: f64 = (1u64 << FRACTION_BITS) as f64;
        let m = &p.map;
        // Non-negative by the margin.
        let mut x = ((m.b * sy as f64 + m.c) * ONE).round() as i64;
        let mut y = ((m.e * sy as f64 + m.f) * ONE).round() as i64;
        let (step_x, step_y) = ((m.a * ONE).round() as i64, (m.d * ONE).round() as i64);
        let pw = self.pw as i64;
        for sx in 0..self.dw {
            let i = (y >> FRACTION_BITS) * pw + (x >> FRACTION_BITS);
            let (fx, fy) = (fraction(x), fraction(y));
            let (wy0, wy1) = (p.weight * (1.0 - fy), p.weight * fy);
            f(
                sx,
                i as usize,
                [wy0 * (1.0 - fx), wy0 * fx, wy1 * (1.0 - fx), wy1 * fx],
            );
            x += step_x;
            y += step_y;
        }
    }
}

/// Fractional bits of the fixed-point positions in [`PixelPsf::row_taps`].
const FRACTION_BITS: u32 = 32;

/// The fractional part of a fixed-point position, to the 24 bits an f32 holds (below 1).
#[inline(always)]
fn fraction(v: i64) -> f32 {
    const BITS: u32 = FRACTION_BITS - 24;
    ((v >> BITS) & 0xff_ffff) as f32 * (1.0 / (1u32 << 24) as f32)
}

impl LinearOperator for PixelPsf {
    fn domain_len(&self) -> usize {
        self.dw * self.dh
    }

    fn range_len(&self) -> usize {
        self.domain.width * self.domain.height
    }

    fn apply(&self, u: &[f32], z: &mut [f32]) {
        assert_eq!(u.len(), self.domain_len(), "H: domain length");
        assert_eq!(z.len(), self.range_len(), "H: range length");
        let pw = self.pw;
        let mut buffers = self.buffers.lock().unwrap_or_else(|e| e.into_inner());
        buffers.par_iter_mut().enumerate().for_each(|(b, buf)| {
            buf.iter_mut().for_each(|v| *v = 0.0);
            // The band's buffer starts at padded row sy0: its sources reach no higher.
            let sy0 = b * BAND_ROWS;
            let origin = sy0 * pw;
            for sy in sy0..(sy0 + BAND_ROWS).min(self.dh) {
                let src = &u[sy * self.dw..][..self.dw];
                for p in &self.points {
                    self.row_taps(sy, p, |sx, i, w| {
                        let v = src[sx];
                        let i = i - origin;
                        buf[i] += v * w[0];
                        buf[i + 1] += v * w[1];
                        buf[i + pw] += v * w[2];
                        buf[i + pw + 1] += v * w[3];
                    });
                }
            }
        });
        let buffers = &*buffers;
        let (width, off) = (self.domain.width, self.domain.pad + self.margin);
        z.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
            row.iter_mut().for_each(|v| *v = 0.0);
            let py = y + off;
            for (b, buf) in buffers.iter().enumerate() {
                let sy0 = b * BAND_ROWS;
                let rows = buf.len() / pw;
                if py >= sy0 && py < sy0 + rows {
                    let src = &buf[(py - sy0) * pw + off..][..width];
                    row.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
                }
            }
        });
    }

    fn adjoint(&self, z: &[f32], u: &mut [f32]) {
        assert_eq!(z.len(), self.range_len(), "H*: range length");
        assert_eq!(u.len(), self.domain_len(), "H*: domain length");
        let (pw, width) = (self.pw, self.domain.width);
        let off = self.domain.pad + self.margin;
        // The frame on the padded grid, zero around it.
        let mut padded = vec![0.0f32; pw * (self.dh + 2 * self.margin)];
        padded
            .par_chunks_mut(pw)
            .skip(off)
            .zip(z.par_chunks(width))
            .for_each(|(dst, src)| dst[off..off + width].copy_from_slice(src));
        let padded = &padded;
        u.par_chunks_mut(self.dw).enumerate().for_each(|(sy, row)| {
            row.iter_mut().for_each(|v| *v = 0.0);
            for p in &self.points {
                self.row_taps(sy, p, |sx, i, w| {
                    row[sx] += w[0] * padded[i]
                        + w[1] * padded[i + 1]
                        + w[2] * padded[i + pw]
                        + w[3] * padded[i + pw + 1];
                });
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use crate::psf::rasterize;
    use rand::{Rng, SeedableRng};

    /// A curved, rotating path sampled at `n` dwell points of random weights.
    fn path(w: usize, h: usize, n: usize, seed: u64) -> Vec<DwellPoint> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let centre = [w as f64 / 2.0, h as f64 / 3.0];
        let weights: Vec<f64> = (0..n).map(|_| rng.random_range(0.2..1.0)).collect();
        let total: f64 = weights.iter().sum();
        weights
            .iter()
            .enumerate()
            .map(|(i, &wt)| {
                let s = i as f64 / n as f64;
                DwellPoint {
                    weight: wt / total,
                    transform: Affine::similarity_about(
                        centre,
                        0.08 * s,
                        1.0 + 0.02 * s,
                        [4.3 * s + 0.7 * (7.0 * s).sin(), -2.1 * s * s],
                    ),
                }
            })
            .collect()
    }

    fn random_image(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn dot_test_holds_for_both_boundaries() {
        for (i, &(w, h, n)) in [(40, 30, 23), (17, 45, 7), (64, 64, 60)].iter().enumerate() {
            let dwell = path(w, h, n, i as u64);
            for b in [Boundary::Enlarged, Boundary::Frame] {
                let op = PixelPsf::new(&dwell, w, h, b);
                let err = dot_test(&op, 3 + i as u64);
                assert!(err < 1e-5, "{w}x{h} {b:?}: {err}");
            }
        }
    }

    /// Eq. (5) summed directly with the rasterised PSF of every source pixel, on a kernel large
    /// enough to hold it anywhere on the domain.
    #[test]
    fn equals_the_brute_force_sum_of_rasterised_psfs() {
        for (w, h, n) in [(40, 30, 23), (23, 31, 9)] {
            let dwell = path(w, h, n, 5);
            for b in [Boundary::Enlarged, Boundary::Frame] {
                let op = PixelPsf::new(&dwell, w, h, b);
                let Domain { pad, .. } = *op.domain();
                let (dw, dh) = op.domain().size();
                let u = random_image(dw * dh, 8);
                let mut z = vec![0.0; w * h];
                op.apply(&u, &mut z);
                let r = op.margin as isize;
                let k = 2 * op.margin + 1;
                let mut psf = vec![0.0f32; k * k];
                let mut expect = vec![0.0f64; w * h];
                for sy in 0..dh {
                    for sx in 0..dw {
                        let p = [sx as f64 - pad as f64, sy as f64 - pad as f64];
                        rasterize(&dwell, p, k, &mut psf);
                        for (j, &v) in psf.iter().enumerate() {
                            let x = p[0] as isize + (j % k) as isize - r;
                            let y = p[1] as isize + (j / k) as isize - r;
                            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                                expect[y as usize * w + x as usize] +=
                                    u[sy * dw + sx] as f64 * v as f64;
                            }
                        }
                    }
                }
                let scale = expect.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                let err = z
                    .iter()
                    .zip(&expect)
                    .map(|(&a, &e)| (a as f64 - e).abs())
                    .fold(0.0, f64::max)
                    / scale;
                assert!(err < 1e-5, "{w}x{h} {b:?}: {err}");
            }
        }
    }

    #[test]
    fn interior_columns_sum_to_one() {
        let (w, h) = (48, 40);
        let dwell = path(w, h, 31, 2);
        let op = PixelPsf::new(&dwell, w, h, Boundary::Enlarged);
        // H* 1 is the light each source pixel puts into the frame: all of it for the pixels
        // whose whole PSF lands inside the frame.
        let mut back = vec![0.0; op.domain_len()];
        op.adjoint(&vec![1.0; op.range_len()], &mut back);
        let (dw, dh) = op.domain().size();
        let pad = op.domain().pad as f64;
        let mut interior = 0;
        for sy in 0..dh {
            for sx in 0..dw {
                let p = [sx as f64 - pad, sy as f64 - pad];
                let inside = dwell.iter().all(|d| {
                    let q = d.transform.apply(p);
                    q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= (w - 1) as f64 && q[1] <= (h - 1) as f64
                });
                if inside {
                    interior += 1;
                    assert!((back[sy * dw + sx] - 1.0).abs() < 1e-5, "({sx}, {sy})");
                }
            }
        }
        assert!(interior > w * h / 3, "{interior}");
    }
}
