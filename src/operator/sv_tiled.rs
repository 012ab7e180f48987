//! The spatially-variant blur of Eq. (15) and its adjoint Eq. (19) in cache-sized tiles, for
//! frames whose grid-point windows are too large for one FFT each to stay in cache (at 20 MP a
//! 15 x 15 grid's window is about 800 x 560 pixels, 1.8 MB of spectrum, against 512 KB of L2).
//!
//! `H`: the frame is cut into tiles of `bx x by` pixels. A tile's value is read from the source
//! pixels under it grown by the kernel (`bx + k - 1` by `by + k - 1`), so one FFT of
//! `nx x ny >= (bx + k - 1) x (by + k - 1)` holds the tile's pixels free of wrap-around
//! (overlap-save). For each grid point whose weights `alpha_i` reach that source block, the
//! weighted block is transformed and multiplied by the grid PSF's spectrum at the tile's FFT
//! size; the products are summed in frequency space and one inverse transform gives the tile.
//! `alpha_i` is separable (Eq. 11), so the row transforms of `wx_j u` are shared by all grid
//! points of the column `j`: a grid point costs one set of column transforms.
//!
//! `H*`: the domain is cut into tiles the same way; one forward transform of the observed block
//! under a tile (grown by the kernel) serves every grid point reaching it; each grid point's
//! correlation is column-transformed back, weighted by its `wy`, and summed per grid column,
//! whose row transforms back are shared likewise before the `wx` weights.
//!
//! Each tile is written by one task, bands of tiles run in parallel (rayon) and the grid points
//! of a tile are summed in a fixed order, so results are deterministic; nothing of the frame's
//! size is held besides the input and the output, and the spectra are one per grid point at
//! the tile's FFT size.

use std::sync::Arc;

use rayon::prelude::*;
use rustfft::num_complex::Complex32;

use super::sv_conv::support;
use super::{fast_len, simd, Domain, Fft2, Planner, Work};
use crate::psf::PsfGrid;

/// The FFT side the tiles are sized for (before rounding to a fast length): the block's
/// spectrum, its running sum and the PSF's spectrum (3 x 130 KB at 192 x 192) stay in L2.
pub const TILE_FFT: usize = 192;

/// Spectrum columns handled together between a grid point's weighting, its column transforms
/// and its product with the PSF's spectrum: 8 columns of a 192-long FFT are 12 KB, in L1.
const COLUMN_BATCH: usize = 8;

/// One grid line's weights: the domain interval `[lo, lo + w.len())` where its 1-D hat can be
/// non-zero, and the weights over it.
struct Node {
    lo: usize,
    w: Vec<f32>,
}

impl Node {
    /// The part of `[a, b)` this node's weights cover, if any.
    fn overlap(&self, a: usize, b: usize) -> Option<(usize, usize)> {
        let (lo, hi) = (self.lo.max(a), (self.lo + self.w.len()).min(b));
        (lo < hi).then_some((lo, hi))
    }
}

/// The tiled operator of a PSF grid over a [`Domain`].
pub(super) struct Tiled {
    fft: Arc<Fft2>,
    /// Tile size; the FFT is at least the tile grown by `k - 1` on each axis.
    bx: usize,
    by: usize,
    k: usize,
    /// Kernel index of zero displacement (`k / 2`); `k - 1 - r` is the tile's offset in its
    /// source block.
    r: usize,
    width: usize,
    height: usize,
    pad: usize,
    dw: usize,
    dh: usize,
    nodes_x: Vec<Node>,
    nodes_y: Vec<Node>,
    /// Grid PSF `(iy, ix)`'s spectrum at `iy * gx + ix`, `[kx][y]`, divided by `nx * ny`.
    spectra: Vec<Vec<Complex32>>,
}

/// Tile side for a domain side `len`, FFT side target `target` and kernel `k`: the longest
/// tile the target's FFT holds, shortened so the tiles cut `len` evenly.
fn tile_side(len: usize, target: usize, k: usize) -> usize {
    let longest = target.saturating_sub(k - 1).max(k).min(len.max(1));
    let tiles = len.div_ceil(longest).max(1);
    len.div_ceil(tiles)
}

/// Tile size and FFT size `(bx, by, nx, ny)` on a `dw x dh` domain for FFT side target
/// `target` and kernel `k`.
pub(super) fn tile_sizes(dw: usize, dh: usize, target: usize, k: usize) -> [usize; 4] {
    let (bx, by) = (tile_side(dw, target, k), tile_side(dh, target, k));
    [bx, by, fast_len(bx + k - 1), fast_len(by + k - 1)]
}

/// Clips `[a, b)` (signed) to `[0, len)`; `None` if empty.
fn clip(a: isize, b: isize, len: usize) -> Option<(usize, usize)> {
    let lo = a.max(0) as usize;
    let hi = (b.max(0) as usize).min(len);
    (lo < hi).then_some((lo, hi))
}

impl Tiled {
    /// The tiled operator of `grid` on `domain` with FFTs of about `target` per side, planned by
    /// `planner`.
    pub(super) fn new(
        grid: &PsfGrid,
        domain: &Domain,
        target: usize,
        planner: &mut Planner,
    ) -> Self {
        let k = grid.k;
        let (width, height) = (grid.width, grid.height);
        let (pad, (dw, dh)) = (domain.pad, domain.size());
        let [bx, by, nx, ny] = tile_sizes(dw, dh, target, k);
        let fft = planner.plan(nx, ny);
        let scale = 1.0 / (fft.nx * fft.ny) as f32;
        let nodes = |g: &[f64], len: usize| -> Vec<Node> {
            (0..g.len())
                .map(|j| {
                    let (lo, w) = support(g, j, pad, len);
                    Node { lo, w }
                })
                .collect()
        };
        let mut spectra = Vec::with_capacity(grid.gx() * grid.gy());
        let mut work = Work::default();
        for iy in 0..grid.gy() {
            for ix in 0..grid.gx() {
                fft.forward_kernel(&mut work, grid.kernel(iy, ix), k, scale);
                spectra.push(work.spec.clone());
            }
        }
        Tiled {
            bx,
            by,
            k,
            r: k / 2,
            width,
            height,
            pad,
            dw,
            dh,
            nodes_x: nodes(&grid.grid_x, dw),
            nodes_y: nodes(&grid.grid_y, dh),
            spectra,
            fft,
        }
    }

    /// Bytes of the grid PSFs' spectra.
    pub(super) fn memory_bytes(&self) -> usize {
        self.spectra.iter().map(|s| s.len() * 8).sum()
    }

    /// The FFT size of a tile.
    #[cfg(test)]
    pub(super) fn fft_size(&self) -> (usize, usize) {
        (self.fft.nx, self.fft.ny)
    }

    /// Runs `tile(x0, y0, w, h, work, out)` on every tile of a `width`-wide image `image`
    /// (tiles of `bx x by`), each filling its `w x h` pixels in `out` (a per-thread buffer),
    /// which are then copied into the tile's rows of `image`.
    fn for_each_tile(
        &self,
        image: &mut [f32],
        width: usize,
        tile: impl Fn(usize, usize, usize, usize, &mut Work, &mut Vec<f32>) + Sync,
    ) {
        let (bx, by) = (self.bx, self.by);
        let tiles_x = width.div_ceil(bx);
        let tiles_y = (image.len() / width).div_ceil(by);
        // Each tile's rows, as disjoint slices of the image.
        let mut rows: Vec<Vec<&mut [f32]>> = (0..tiles_x * tiles_y).map(|_| Vec::new()).collect();
        for (y, row) in image.chunks_mut(width).enumerate() {
            for (tx, part) in row.chunks_mut(bx).enumerate() {
                rows[(y / by) * tiles_x + tx].push(part);
            }
        }
        rows.into_par_iter()
            .enumerate()
            .for_each_init(Work::default, |work, (t, mut dst)| {
                let (x0, y0) = ((t % tiles_x) * bx, (t / tiles_x) * by);
                let (w, h) = (dst[0].len(), dst.len());
                let mut out = std::mem::take(&mut work.image);
                tile(x0, y0, w, h, work, &mut out);
                for (d, s) in dst.iter_mut().zip(out.chunks(w)) {
                    d.copy_from_slice(s);
                }
                work.image = out;
            });
    }

    /// `z = H u`.
    pub(super) fn apply(&self, u: &[f32], z: &mut [f32]) {
        let wide = simd::wide();
        self.for_each_tile(z, self.width, |x0, y0, w, h, work, out| {
            #[cfg(target_arch = "x86_64")]
            if wide {
                // SAFETY: the processor has AVX2 and FMA (`simd::wide`).
                return unsafe { self.apply_tile_wide(u, x0, y0, w, h, work, out) };
            }
            self.apply_tile(u, x0, y0, w, h, work, out)
        });
    }

    /// `u = H* z`.
    pub(super) fn adjoint(&self, z: &[f32], u: &mut [f32]) {
        let wide = simd::wide();
        self.for_each_tile(u, self.dw, |x0, y0, w, h, work, out| {
            #[cfg(target_arch = "x86_64")]
            if wide {
                // SAFETY: the processor has AVX2 and FMA (`simd::wide`).
                return unsafe { self.adjoint_tile_wide(z, x0, y0, w, h, work, out) };
            }
            self.adjoint_tile(z, x0, y0, w, h, work, out)
        });
    }

    /// [`Self::apply_tile`] compiled for AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn apply_tile_wide(
        &self,
        u: &[f32],
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        work: &mut Work,
        out: &mut Vec<f32>,
    ) {
        self.apply_tile(u, x0, y0, w, h, work, out)
    }

    /// [`Self::adjoint_tile`] compiled for AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn adjoint_tile_wide(
        &self,
        z: &[f32],
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        work: &mut Work,
        out: &mut Vec<f32>,
    ) {
        self.adjoint_tile(z, x0, y0, w, h, work, out)
    }

    /// The frame tile `[x0, x0 + w) x [y0, y0 + h)` of `H u`, row-major into `out`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn apply_tile(
        &self,
        u: &[f32],
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        work: &mut Work,
        out: &mut Vec<f32>,
    ) {
        let fft = &*self.fft;
        let (ny, n) = (fft.ny, fft.spectrum_len());
        let lead = self.k - 1 - self.r;
        // Array index a of the source block is domain pixel s0 + a; frame pixel o is at
        // index o - x0 + lead.
        let s0x = (x0 + self.pad) as isize - lead as isize;
        let s0y = (y0 + self.pad) as isize - lead as isize;
        out.clear();
        out.resize(w * h, 0.0);
        let (Some((sxa, sxb)), Some((sya, syb))) = (
            clip(s0x, s0x + (w + self.k - 1) as isize, self.dw),
            clip(s0y, s0y + (h + self.k - 1) as isize, self.dh),
        ) else {
            return;
        };
        let Work {
            acc,
            rows,
            cols,
            scratch,
            ..
        } = work;
        acc.clear();
        acc.resize(n, Complex32::new(0.0, 0.0));
        let gx = self.nodes_x.len();
        for (jx, node_x) in self.nodes_x.iter().enumerate() {
            let Some((xa, xb)) = node_x.overlap(sxa, sxb) else {
                continue;
            };
            let wx = &node_x.w[xa - node_x.lo..xb - node_x.lo];
            let at = (xa as isize - s0x) as usize;
            fft.forward_rows(scratch, rows, |a, row| {
                let d = s0y + a as isize;
                if d < sya as isize || d >= syb as isize {
                    return false;
                }
                let src = &u[d as usize * self.dw + xa..][..xb - xa];
                for ((o, &s), &wx) in row[at..].iter_mut().zip(src).zip(wx) {
                    *o = s * wx;
                }
                true
            });
            for (jy, node_y) in self.nodes_y.iter().enumerate() {
                let Some((ya, yb)) = node_y.overlap(sya, syb) else {
                    continue;
                };
                let wy = &node_y.w[ya - node_y.lo..yb - node_y.lo];
                let (a0, a1) = ((ya as isize - s0y) as usize, (yb as isize - s0y) as usize);
                let kernel = &self.spectra[jy * gx + jx];
                // A few columns at a time, weighted, transformed and multiplied into the sum
                // while they stay in L1.
                let batch = COLUMN_BATCH * ny;
                cols.resize(batch, Complex32::new(0.0, 0.0));
                for ((src, sum), k) in rows
                    .chunks(batch)
                    .zip(acc.chunks_mut(batch))
                    .zip(kernel.chunks(batch))
                {
                    let cols = &mut cols[..src.len()];
                    for (dst, src) in cols.chunks_mut(ny).zip(src.chunks(ny)) {
                        dst[..a0].fill(Complex32::new(0.0, 0.0));
                        for ((d, &s), &wy) in dst[a0..a1].iter_mut().zip(&src[a0..a1]).zip(wy) {
                            *d = s * wy;
                        }
                        dst[a1..].fill(Complex32::new(0.0, 0.0));
                    }
                    fft.forward_columns(scratch, cols);
                    for ((a, &s), &k) in sum.iter_mut().zip(cols.iter()).zip(k) {
                        *a += s * k;
                    }
                }
            }
        }
        fft.inverse_columns(scratch, acc);
        fft.inverse_rows(scratch, acc, lead..lead + h, |a, row| {
            out[(a - lead) * w..][..w].copy_from_slice(&row[lead..lead + w]);
        });
    }

    /// The domain tile `[x0, x0 + w) x [y0, y0 + h)` of `H* z`, row-major into `out`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn adjoint_tile(
        &self,
        z: &[f32],
        x0: usize,
        y0: usize,
        w: usize,
        h: usize,
        work: &mut Work,
        out: &mut Vec<f32>,
    ) {
        let fft = &*self.fft;
        let (ny, n, r) = (fft.ny, fft.spectrum_len(), self.r);
        // Array index a of the observed block is frame pixel q0 + a; domain pixel d is at
        // index d - x0 + r.
        let q0x = x0 as isize - (self.pad + r) as isize;
        let q0y = y0 as isize - (self.pad + r) as isize;
        out.clear();
        out.resize(w * h, 0.0);
        let (Some((oxa, oxb)), Some((oya, oyb))) = (
            clip(q0x, q0x + (w + self.k - 1) as isize, self.width),
            clip(q0y, q0y + (h + self.k - 1) as isize, self.height),
        ) else {
            return;
        };
        let Work {
            spec,
            rows,
            cols,
            scratch,
            ..
        } = work;
        let at = (oxa as isize - q0x) as usize;
        fft.forward_rows(scratch, spec, |a, row| {
            let o = q0y + a as isize;
            if o < oya as isize || o >= oyb as isize {
                return false;
            }
            row[at..at + oxb - oxa]
                .copy_from_slice(&z[o as usize * self.width + oxa..][..oxb - oxa]);
            true
        });
        fft.forward_columns(scratch, spec);
        let gx = self.nodes_x.len();
        for (jx, node_x) in self.nodes_x.iter().enumerate() {
            let Some((xa, xb)) = node_x.overlap(x0, x0 + w) else {
                continue;
            };
            rows.clear();
            rows.resize(n, Complex32::new(0.0, 0.0));
            let (mut first, mut last) = (usize::MAX, 0);
            for (jy, node_y) in self.nodes_y.iter().enumerate() {
                let Some((ya, yb)) = node_y.overlap(y0, y0 + h) else {
                    continue;
                };
                let kernel = &self.spectra[jy * gx + jx];
                let wy = &node_y.w[ya - node_y.lo..yb - node_y.lo];
                let (a0, a1) = (ya - y0 + r, yb - y0 + r);
                (first, last) = (first.min(a0), last.max(a1));
                // A few columns at a time, correlated, transformed back and weighted into the
                // grid column's sum while they stay in L1.
                let batch = COLUMN_BATCH * ny;
                cols.resize(batch, Complex32::new(0.0, 0.0));
                for ((src, sum), k) in spec
                    .chunks(batch)
                    .zip(rows.chunks_mut(batch))
                    .zip(kernel.chunks(batch))
                {
                    let cols = &mut cols[..src.len()];
                    for ((c, &s), &k) in cols.iter_mut().zip(src).zip(k) {
                        *c = s * k.conj();
                    }
                    fft.inverse_columns(scratch, cols);
                    for (dst, src) in sum.chunks_mut(ny).zip(cols.chunks(ny)) {
                        for ((d, &s), &wy) in dst[a0..a1].iter_mut().zip(&src[a0..a1]).zip(wy) {
                            *d += s * wy;
                        }
                    }
                }
            }
            if first >= last {
                continue;
            }
            let wx = &node_x.w[xa - node_x.lo..xb - node_x.lo];
            let (c0, c1) = (xa - x0, xb - x0);
            fft.inverse_rows(scratch, rows, first..last, |a, row| {
                let dst = &mut out[(a - r) * w..][c0..c1];
                for ((d, &s), &wx) in dst.iter_mut().zip(&row[c0 + r..c1 + r]).zip(wx) {
                    *d += s * wx;
                }
            });
        }
    }
}
