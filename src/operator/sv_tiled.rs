//! The spatially-variant blur of Eq. (15) and its adjoint Eq. (19) in cache-sized tiles, for
//! frames whose grid-point windows are too large for one FFT each to stay in cache (at 20 MP a
//! 15 x 15 grid's window is about 800 x 560 pixels, 1.8 MB of spectrum, against 512 KB of L2).
//!
//! `H`: the frame is cut into tiles. A `w x h` tile's value is read from the source pixels
//! under it grown by the kernels reaching it (at most `w + k - 1` by `h + k - 1`), so one FFT
//! of `nx x ny` holding that block holds the tile's pixels free of wrap-around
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
//! A motion PSF is a path: its non-zero taps fill a box ([`KernelSupport`]) often far smaller
//! than the grid's common `k x k` square, which holds every grid point's path. So the tiles are
//! not all of one size: the frame is cut into bands of rows and each band into tiles, each as
//! large as the transform holds once grown by the box of the supports of the grid points
//! reaching it (with the zero displacement), rather than by `k - 1`. Under a roll the boxes are
//! narrow in `x` along the rows through the centre and in `y` along its columns, and at 20 MP
//! the tiles are about a sixth fewer than with the square's overlap.
//!
//! Each tile is written by one task, the tiles run in parallel (rayon) and the grid points
//! of a tile are summed in a fixed order, so results are deterministic; nothing of the frame's
//! size is held besides the input and the output, and the spectra are one per grid point at
//! the tile's FFT size.

use std::ops::Range;
use std::sync::Arc;

use rayon::prelude::*;
use rustfft::num_complex::Complex32;

use super::fft::KernelSupport;
use super::sv_conv::support;
use super::{simd, Domain, Fft2, Planner, Work};
use crate::psf::PsfGrid;

/// The FFT side the tiles are sized for (before rounding up to a length of factors 2 and 3,
/// `tile_len`): the block's spectrum, its running sum and the PSF's spectrum (3 x 66 KB at
/// 128 x 128) stay in L2 with room for the frame's rows. With the tiles grown by their kernels'
/// supports rather than by `k - 1`, 128 ran the 20 MP restoration faster than 192
/// (docs/profile.md).
pub const TILE_FFT: usize = 128;

/// Spectrum columns handled together between a grid point's weighting, its column transforms
/// and its product with the PSF's spectrum: 8 columns of a 128-long FFT are 8 KB, in L1.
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
    width: usize,
    height: usize,
    pad: usize,
    dw: usize,
    dh: usize,
    nodes_x: Vec<Node>,
    nodes_y: Vec<Node>,
    /// Grid PSF `(iy, ix)`'s spectrum at `iy * gx + ix`, `[kx][y]`, divided by `nx * ny`.
    spectra: Vec<Vec<Complex32>>,
    /// The frame's tiles (`H`) and the domain's (`H*`).
    frame_tiles: Layout,
    domain_tiles: Layout,
}

/// One tile: its pixels `[x0, x0 + w) x [y0, y0 + h)` (of the frame for `H`, of the domain for
/// `H*`) and where they sit in the tile's transform.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Tile {
    x0: usize,
    y0: usize,
    w: usize,
    h: usize,
    /// Index in the transform of the tile's first column and row: for `H` the largest
    /// displacement of the supports reaching it, for `H*` the largest negative one.
    lead: [usize; 2],
    /// Columns and rows of the block read under the tile: the tile grown by the supports' box.
    span: [usize; 2],
}

/// An image cut into bands of rows and each band into tiles.
struct Layout {
    tiles: Vec<Tile>,
    /// Each band's first row, its height and its tiles (left to right) in `tiles`.
    bands: Vec<(usize, usize, Range<usize>)>,
}

/// Cuts `[0, len)` into consecutive parts, the part starting at `at` at most `longest(at)`
/// long: as few parts as the greedy cut needs, evened out (each part no longer than an even
/// share of what is left), so that no thin part is left at the end.
fn cut(len: usize, longest: impl Fn(usize) -> usize) -> Vec<(usize, usize)> {
    let (mut count, mut at) = (0, 0);
    while at < len {
        at += longest(at).clamp(1, len - at);
        count += 1;
    }
    let (mut parts, mut at) = (Vec::with_capacity(count), 0);
    while at < len {
        let even = (len - at).div_ceil(count.saturating_sub(parts.len()).max(1));
        let part = longest(at).min(even).clamp(1, len - at);
        parts.push((at, part));
        at += part;
    }
    parts
}

/// The largest `n` in `[1, max]` for which `fits(n)` holds, `fits` holding up to some `n` and
/// not beyond (1 if it holds nowhere).
fn largest(max: usize, fits: impl Fn(usize) -> bool) -> usize {
    let (mut lo, mut hi) = (1, max.max(1));
    if fits(hi) {
        return hi;
    }
    while hi - lo > 1 {
        let mid = (lo + hi) / 2;
        if fits(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// The nodes whose weights reach `[a, b)` (signed domain pixels): consecutive, since the
/// nodes' intervals are ordered.
fn reaching(nodes: &[Node], a: isize, b: isize) -> Range<usize> {
    let reaches = |n: &Node| (n.lo as isize) < b && ((n.lo + n.w.len()) as isize) > a;
    match nodes.iter().position(reaches) {
        Some(first) => first..first + nodes[first..].iter().take_while(|n| reaches(n)).count(),
        None => 0..0,
    }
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
    [bx, by, tile_len(bx + k - 1), tile_len(by + k - 1)]
}

/// The smallest even `2^a 3^b >= n`: the transform lengths rustfft runs fastest. The
/// windows' [`fast_len`](super::fast_len) admits factors of 5 and 7 to fit each window closely;
/// the tiles' transform is chosen once and run for every tile, and a tile of 126 (2 x 3^2 x
/// 7) ran at half the speed of one of 128.
fn tile_len(n: usize) -> usize {
    super::fft::smooth_len(n, &[2, 3])
}

/// Clips `[a, b)` (signed) to `[0, len)`; `None` if empty.
fn clip(a: isize, b: isize, len: usize) -> Option<(usize, usize)> {
    let lo = a.max(0) as usize;
    let hi = (b.max(0) as usize).min(len);
    (lo < hi).then_some((lo, hi))
}

/// What a layout of tiles is cut by: the grid's nodes on both axes, its kernels' supports
/// (`iy * gx + ix`) and the transform's size.
struct Shapes<'a> {
    nodes_x: &'a [Node],
    nodes_y: &'a [Node],
    supports: &'a [KernelSupport],
    /// Kernel index of zero displacement.
    r: usize,
    n: [usize; 2],
}

/// Tile start positions that [`Shapes::layout`] bounds a band's supports over together.
const LAYOUT_STEP: usize = 8;

impl Shapes<'_> {
    /// The box of the supports of the grid points reaching `[x.0, x.1) x [y.0, y.1)` (signed
    /// domain pixels), grown to hold the zero displacement, so that a tile's place in its
    /// transform is never negative.
    fn union(&self, x: [isize; 2], y: [isize; 2]) -> KernelSupport {
        let gx = self.nodes_x.len();
        let r = self.r;
        let mut s = KernelSupport {
            x0: r,
            x1: r,
            y0: r,
            y1: r,
        };
        for iy in reaching(self.nodes_y, y[0], y[1]) {
            for ix in reaching(self.nodes_x, x[0], x[1]) {
                let k = &self.supports[iy * gx + ix];
                (s.x0, s.x1) = (s.x0.min(k.x0), s.x1.max(k.x1));
                (s.y0, s.y1) = (s.y0.min(k.y0), s.y1.max(k.y1));
            }
        }
        s
    }

    /// Tiles over a `len[0] x len[1]` image: a tile `[x0, x0 + w)` (and likewise in `y`) is
    /// reached by the grid points over the domain pixels `[x0 + grow[0], x0 + w + grow[1])`,
    /// each tile is as large as the transform holds once grown by the box of their supports,
    /// and `lead(box)` places the tile in its transform. A band's height holds the boxes of
    /// every tile it could have.
    fn layout(
        &self,
        len: [usize; 2],
        grow: [isize; 2],
        lead: impl Fn(&KernelSupport) -> [usize; 2],
    ) -> Layout {
        let [nx, ny] = self.n;
        let range = |at: usize, l: usize| [at as isize + grow[0], (at + l) as isize + grow[1]];
        // Every tile of a band starts in one of these steps and is at most `nx` wide.
        let windows: Vec<[isize; 2]> = (0..len[0])
            .step_by(LAYOUT_STEP)
            .map(|x| range(x, LAYOUT_STEP + nx))
            .collect();
        let (mut tiles, mut bands) = (Vec::new(), Vec::new());
        let heights = cut(len[1], |y0| {
            largest(ny.min(len[1] - y0), |h| {
                let y = range(y0, h);
                windows
                    .iter()
                    .all(|&x| h + self.union(x, y).height() <= ny + 1)
            })
        });
        for (y0, h) in heights {
            let y = range(y0, h);
            let first = tiles.len();
            let widths = cut(len[0], |x0| {
                largest(nx.min(len[0] - x0), |w| {
                    w + self.union(range(x0, w), y).width() <= nx + 1
                })
            });
            for (x0, w) in widths {
                let s = self.union(range(x0, w), y);
                assert!(
                    w + s.width() <= nx + 1 && h + s.height() <= ny + 1,
                    "a tile outgrew its transform"
                );
                tiles.push(Tile {
                    x0,
                    y0,
                    w,
                    h,
                    lead: lead(&s),
                    span: [w + s.width() - 1, h + s.height() - 1],
                });
            }
            bands.push((y0, h, first..tiles.len()));
        }
        Layout { tiles, bands }
    }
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
        // The transform holds a tile of the square's overlap; tiles reached by narrower
        // supports grow within it.
        let [_, _, nx, ny] = tile_sizes(dw, dh, target, k);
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
        let mut supports = Vec::with_capacity(grid.gx() * grid.gy());
        let mut work = Work::default();
        for iy in 0..grid.gy() {
            for ix in 0..grid.gx() {
                fft.forward_kernel(&mut work, grid.kernel(iy, ix), k, scale);
                spectra.push(work.spec.clone());
                supports.push(KernelSupport::of(grid.kernel(iy, ix), k));
            }
        }
        let (nodes_x, nodes_y) = (nodes(&grid.grid_x, dw), nodes(&grid.grid_y, dh));
        let r = k / 2;
        let shapes = Shapes {
            nodes_x: &nodes_x,
            nodes_y: &nodes_y,
            supports: &supports,
            r,
            n: [fft.nx, fft.ny],
        };
        // A frame tile reads the domain under it grown by at most the kernel's radius; a
        // domain tile's value takes the weights of the grid points over it alone.
        let (p, ri) = (pad as isize, r as isize);
        let frame_tiles =
            shapes.layout([width, height], [p - ri, p + ri], |s| [s.x1 - r, s.y1 - r]);
        let domain_tiles = shapes.layout([dw, dh], [0, 0], |s| [r - s.x0, r - s.y0]);
        Tiled {
            width,
            height,
            pad,
            dw,
            dh,
            nodes_x,
            nodes_y,
            spectra,
            fft,
            frame_tiles,
            domain_tiles,
        }
    }

    /// The number of tiles of `H` and of `H*`.
    #[cfg(test)]
    pub(super) fn tile_counts(&self) -> [usize; 2] {
        [self.frame_tiles.tiles.len(), self.domain_tiles.tiles.len()]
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

    /// Runs `tile(t, work, rows)` on every tile `t` of `layout` over a `width`-wide image
    /// `image`, each writing its `h` rows of `w` pixels, `rows` (disjoint slices of the image)
    /// in place.
    fn for_each_tile(
        &self,
        image: &mut [f32],
        width: usize,
        layout: &Layout,
        tile: impl Fn(&Tile, &mut Work, &mut [&mut [f32]]) + Sync,
    ) {
        // Each tile's rows, as disjoint slices of the image.
        let mut rows: Vec<Vec<&mut [f32]>> = layout.tiles.iter().map(|_| Vec::new()).collect();
        let mut bands = layout.bands.iter().peekable();
        for (y, mut row) in image.chunks_mut(width).enumerate() {
            while bands.next_if(|&&(y0, h, _)| y >= y0 + h).is_some() {}
            let Some((_, _, tiles)) = bands.peek() else {
                break;
            };
            for t in tiles.clone() {
                let (part, rest) = row.split_at_mut(layout.tiles[t].w);
                rows[t].push(part);
                row = rest;
            }
        }
        rows.into_par_iter()
            .zip(&layout.tiles)
            .for_each_init(Work::default, |work, (mut dst, t)| tile(t, work, &mut dst));
    }

    /// `z = H u`.
    pub(super) fn apply(&self, u: &[f32], z: &mut [f32]) {
        let wide = simd::wide();
        self.for_each_tile(z, self.width, &self.frame_tiles, |t, work, out| {
            #[cfg(target_arch = "x86_64")]
            if wide {
                // SAFETY: the processor has AVX2 and FMA (`simd::wide`).
                return unsafe { self.apply_tile_wide(u, t, work, out) };
            }
            self.apply_tile(u, t, work, out)
        });
    }

    /// `u = H* z`.
    pub(super) fn adjoint(&self, z: &[f32], u: &mut [f32]) {
        let wide = simd::wide();
        self.for_each_tile(u, self.dw, &self.domain_tiles, |t, work, out| {
            #[cfg(target_arch = "x86_64")]
            if wide {
                // SAFETY: the processor has AVX2 and FMA (`simd::wide`).
                return unsafe { self.adjoint_tile_wide(z, t, work, out) };
            }
            self.adjoint_tile(z, t, work, out)
        });
    }

    /// [`Self::apply_tile`] compiled for AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn apply_tile_wide(&self, u: &[f32], t: &Tile, work: &mut Work, out: &mut [&mut [f32]]) {
        self.apply_tile(u, t, work, out)
    }

    /// [`Self::adjoint_tile`] compiled for AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn adjoint_tile_wide(
        &self,
        z: &[f32],
        t: &Tile,
        work: &mut Work,
        out: &mut [&mut [f32]],
    ) {
        self.adjoint_tile(z, t, work, out)
    }

    /// The frame tile `t` of `H u` into its rows `out`.
    #[inline(always)]
    fn apply_tile(&self, u: &[f32], t: &Tile, work: &mut Work, out: &mut [&mut [f32]]) {
        let fft = &*self.fft;
        let (ny, n) = (fft.ny, fft.spectrum_len());
        let (x0, y0, w, h, [lead_x, lead_y]) = (t.x0, t.y0, t.w, t.h, t.lead);
        // Array index a of the source block is domain pixel s0 + a; frame pixel o is at
        // index o - x0 + lead.
        let s0x = (x0 + self.pad) as isize - lead_x as isize;
        let s0y = (y0 + self.pad) as isize - lead_y as isize;
        // Every row is written below, unless no source pixel is under the tile.
        let (Some((sxa, sxb)), Some((sya, syb))) = (
            clip(s0x, s0x + t.span[0] as isize, self.dw),
            clip(s0y, s0y + t.span[1] as isize, self.dh),
        ) else {
            for row in out.iter_mut() {
                row.fill(0.0);
            }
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
                        simd::scale(&mut dst[a0..a1], &src[a0..a1], wy);
                        dst[a1..].fill(Complex32::new(0.0, 0.0));
                    }
                    fft.forward_columns(scratch, cols);
                    simd::mul_add(sum, cols, k);
                }
            }
        }
        fft.inverse_columns(scratch, acc);
        fft.inverse_rows(scratch, acc, lead_y..lead_y + h, |a, row| {
            out[a - lead_y].copy_from_slice(&row[lead_x..lead_x + w]);
        });
    }

    /// The domain tile `t` of `H* z` into its rows `out`.
    #[inline(always)]
    fn adjoint_tile(&self, z: &[f32], t: &Tile, work: &mut Work, out: &mut [&mut [f32]]) {
        let fft = &*self.fft;
        let (ny, n) = (fft.ny, fft.spectrum_len());
        let (x0, y0, w, h, [lead_x, lead_y]) = (t.x0, t.y0, t.w, t.h, t.lead);
        // Array index a of the observed block is frame pixel q0 + a; domain pixel d is at
        // index d - x0 + lead.
        let q0x = x0 as isize - (self.pad + lead_x) as isize;
        let q0y = y0 as isize - (self.pad + lead_y) as isize;
        for row in out.iter_mut() {
            row.fill(0.0);
        }
        let (Some((oxa, oxb)), Some((oya, oyb))) = (
            clip(q0x, q0x + t.span[0] as isize, self.width),
            clip(q0y, q0y + t.span[1] as isize, self.height),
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
                let (a0, a1) = (ya - y0 + lead_y, yb - y0 + lead_y);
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
                    simd::mul_conj(cols, src, k);
                    fft.inverse_columns(scratch, cols);
                    for (dst, src) in sum.chunks_mut(ny).zip(cols.chunks(ny)) {
                        simd::scale_add(&mut dst[a0..a1], &src[a0..a1], wy);
                    }
                }
            }
            if first >= last {
                continue;
            }
            let wx = &node_x.w[xa - node_x.lo..xb - node_x.lo];
            let (c0, c1) = (xa - x0, xb - x0);
            fft.inverse_rows(scratch, rows, first..last, |a, row| {
                let dst = &mut out[a - lead_y][c0..c1];
                let src = &row[c0 + lead_x..c1 + lead_x];
                for ((d, &s), &wx) in dst.iter_mut().zip(src).zip(wx) {
                    *d += s * wx;
                }
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cut_takes_the_fewest_parts_and_evens_them_out() {
        // At most 10 long: 4 parts, not 10 + 10 + 10 + 3.
        assert_eq!(cut(33, |_| 10), [(0, 9), (9, 8), (17, 8), (25, 8)]);
        // Longer parts allowed further on: the greedy cut's count, each part within its bound.
        let parts = cut(50, |at| if at < 20 { 6 } else { 30 });
        assert_eq!(parts.len(), 5, "{parts:?}");
        let mut at = 0;
        for &(start, len) in &parts {
            assert_eq!(start, at);
            assert!(len <= if start < 20 { 6 } else { 30 }, "{parts:?}");
            at += len;
        }
        assert_eq!(at, 50);
        assert_eq!(cut(0, |_| 5), []);
    }

    #[test]
    fn tile_transforms_have_factors_two_and_three_only() {
        assert_eq!(tile_len(1), 2);
        assert_eq!(tile_len(125), 128);
        assert_eq!(tile_len(129), 144);
        assert_eq!(tile_len(163), 192);
        assert_eq!(tile_len(201), 216);
    }

    #[test]
    fn the_largest_fitting_size_is_found() {
        assert_eq!(largest(100, |n| n <= 37), 37);
        assert_eq!(largest(100, |_| true), 100);
        assert_eq!(largest(100, |_| false), 1);
        assert_eq!(largest(1, |n| n <= 1), 1);
    }
}
