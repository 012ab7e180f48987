//! The spatially-variant blur over the bilinear PSF grid: `H u = sum_i h_i * (alpha_i u)`,
//! Eq. (15), and its adjoint `H* z = sum_i alpha_i (z correlated with h_i)`, Eq. (19).
//!
//! Each grid point is handled on its own window: the support of its alpha_i (the four grid
//! cells around it) for the source side, that window grown by the PSF radius for the observed
//! side. The window is transformed with a 2-D FFT sized to hold the full linear convolution (no
//! wrap-around reaches the pixels read) with the grid PSF's support, the box of its non-zero
//! taps ([`KernelSupport`]): a motion PSF is a path, and the common `k x k` square of the grid
//! (which holds every grid point's path around zero displacement) is often many times larger.
//! The observed window covers only the displacements that support holds. It is multiplied by the grid PSF's spectrum, which is
//! computed once when the operator is built, and transformed back. Windows run in parallel
//! (rayon); a second parallel pass sums the overlapping window results row by row, so results
//! are deterministic. The weights alpha_i are separable (Eq. 11: products of 1-D hat
//! functions), so each window keeps two short weight vectors rather than an image.
//!
//! Kernels of at most [`DIRECT_MAX_K`] pixels (the measured crossover) are convolved directly
//! in pixel space instead ([`ConvPath`]): the same windows and weights, `k^2` multiply-adds per
//! pixel against the FFT's fixed cost per window.
//!
//! Boundaries ([`Boundary`]): the observed frame holds light from scene points outside it. With
//! [`Boundary::Enlarged`] (the restoration default) the unknown image `u` lives on the frame
//! grown by the PSF radius on every side, `H` maps it onto the frame, and the solvers crop the
//! estimate afterwards; light entering from outside is then explained by the margin instead of
//! ringing at the frame edge. Outside the grid the PSFs of the nearest grid points are used
//! (the weights are clamped). [`Boundary::Frame`] keeps `u` on the frame itself with zero
//! outside: the forward model of a sharp frame (the `blur` command).

use std::sync::Mutex;

use super::conv::shifted_axpy;
use super::fft::KernelSupport;
use super::sv_tiled::{tile_sizes, Tiled, TILE_FFT};
use super::{Boundary, Domain, Fft2, LinearOperator, Planner, Work};
use crate::psf::PsfGrid;
use rayon::prelude::*;
use rustfft::num_complex::Complex32;

/// One grid point's window.
struct Window {
    /// Source window in domain pixels: `[sx0, sx0 + sw) x [sy0, sy0 + sh)`.
    sx0: usize,
    sy0: usize,
    sw: usize,
    sh: usize,
    /// 1-D weights over the source window (alpha_i = wx[x] * wy[y]).
    wx: Vec<f32>,
    wy: Vec<f32>,
    /// Observed window in frame pixels (clipped to the frame).
    ox0: usize,
    oy0: usize,
    ow: usize,
    oh: usize,
    kernel: WindowKernel,
}

/// How one window convolves with its grid PSF.
enum WindowKernel {
    /// By FFT: the plan and the grid PSF's spectrum, `[kx][y]`, divided by `nx * ny`.
    Fft {
        fft: std::sync::Arc<Fft2>,
        spectrum: Vec<Complex32>,
    },
    /// Directly in pixel space: the grid PSF itself (`k x k`, rows are y).
    Direct { kernel: Vec<f32> },
}

/// Which convolution the windows use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ConvPath {
    /// Direct for kernels up to [`DIRECT_MAX_K`], FFT above.
    #[default]
    Auto,
    /// FFT on every window.
    Fft,
    /// Direct (pixel-space) convolution on every window.
    Direct,
}

/// Largest kernel size the automatic choice convolves directly: the measured crossover on a
/// 512 x 512 frame with a 15 x 15 grid (README, Benchmarks).
pub const DIRECT_MAX_K: usize = 5;

/// Whether the automatic choice convolves `grid` on `domain` in tiles: when the tiles' FFTs
/// cost less than the windows' by a count of `n log2 n` per transform (`n` its pixels). A
/// window takes a forward and an inverse transform for `H` and again for `H*`; a tile takes, per
/// direction, row transforms for each grid column reaching it (each half a transform), column
/// transforms for each grid point (half) and one whole transform back, with `2 + N / spacing`
/// grid lines reaching an FFT side `N` on each axis. The tiles' count is scaled by
/// [`TILE_COST_RATIO`], measured: so the windows lose from between 1 and 2 MP for a 15 x 15
/// grid of 39 x 39 PSFs on, and tiles never pay at 512 x 512 (README, Benchmarks).
fn tiles_pay(grid: &PsfGrid, domain: &Domain) -> bool {
    counted(grid, domain).is_some_and(|(windows, tiles)| TILE_COST_RATIO * tiles < windows)
}

/// The counts of [`tiles_pay`] for `grid` on `domain`: the windows' and the tiles' (unscaled);
/// `None` when no window is larger than a tile.
fn counted(grid: &PsfGrid, domain: &Domain) -> Option<(f64, f64)> {
    let k = grid.k;
    let (dw, dh) = domain.size();
    let fft = |n: usize| n as f64 * (n.max(2) as f64).log2();
    let side = |nodes: &[f64], len: usize| -> Vec<usize> {
        (0..nodes.len())
            .map(|j| support(nodes, j, domain.pad, len).1.len())
            .collect()
    };
    let (sx, sy) = (side(&grid.grid_x, dw), side(&grid.grid_y, dh));
    // Each window's transform, sized by its own kernel's support as the windows are.
    let sizes: Vec<usize> = (0..sy.len())
        .flat_map(|iy| {
            let sx = &sx;
            let sh = sy[iy];
            (0..sx.len()).map(move |ix| {
                // A grid given by its shape alone (a memory estimate) has no kernels yet:
                // the whole square bounds their support.
                let held = grid.kernels.len() == grid.gx() * grid.gy() * k * k;
                let s = if held {
                    KernelSupport::of(grid.kernel(iy, ix), k)
                } else {
                    KernelSupport::full(k)
                };
                super::fast_len(sx[ix] + s.width() - 1) * super::fast_len(sh + s.height() - 1)
            })
        })
        .collect();

    let [_, _, nx, ny] = tile_sizes(dw, dh, TILE_FFT, k);
    if sizes.iter().max().copied().unwrap_or(0) <= nx * ny {
        // Windows no larger than a tile: nothing to gain, and a window's zeros stay exact.
        return None;
    }
    let windows: f64 = sizes.iter().map(|&n| 4.0 * fft(n)).sum();
    let [bx, by, ..] = tile_sizes(dw, dh, TILE_FFT, k);
    let reach = |n: usize, len: usize, nodes: usize| -> f64 {
        let spacing = len as f64 / nodes.saturating_sub(1).max(1) as f64;
        (2.0 + n as f64 / spacing).min(nodes as f64)
    };
    let (mx, my) = (reach(nx, dw, sx.len()), reach(ny, dh, sy.len()));
    let per_tile = 2.0 * (mx / 2.0 + mx * my / 2.0 + 1.0) * fft(nx * ny);
    let tiles = (dw.div_ceil(bx) * dh.div_ceil(by)) as f64 * per_tile;
    Some((windows, tiles))
}

/// Measured time of the tiles over their count of [`tiles_pay`], relative to the windows': 0.30
/// to 0.64 (median 0.56) over 1 to 20 MP frames with 15 x 15 grids of 15 to 101 px PSFs (each
/// zero outside a box of 0.6 of its side, as motion paths are), the tiles' transforms at side
/// 128: the count alone puts the crossover too late (the windows' larger transforms run slower
/// per element out of cache). docs/profile.md has the measurement.
pub const TILE_COST_RATIO: f64 = 0.56;

/// The largest source window (both sides) of the grid points at `grid_x` x `grid_y` on `domain`.
fn largest_window(grid_x: &[f64], grid_y: &[f64], domain: &Domain) -> [usize; 2] {
    let (dw, dh) = domain.size();
    let side = |nodes: &[f64], len: usize| -> usize {
        (0..nodes.len())
            .map(|j| support(nodes, j, domain.pad, len).1.len())
            .max()
            .unwrap_or(len)
    };
    [side(grid_x, dw), side(grid_y, dh)]
}

/// `H` of Eq. (15) from a PSF grid, for a given [`Boundary`].
pub struct SvConv {
    domain: Domain,
    /// Kernel size of the grid PSFs.
    k: usize,
    width: usize,
    height: usize,
    pad: usize,
    dw: usize,
    dh: usize,
    windows: Vec<Window>,
    /// The tiled convolution replacing the windows on frames whose windows outgrow the cache.
    tiled: Option<Box<Tiled>>,
    /// One result buffer per window, reused by every application.
    buffers: Mutex<Vec<Vec<f32>>>,
}

/// The 1-D bilinear hat weight of node `j` of `nodes` at `v`, constant beyond the end nodes
/// (Eq. 10-11 factorised; the same clamping as [`PsfGrid::weights_at`]).
fn hat(nodes: &[f64], j: usize, v: f64) -> f64 {
    let n = nodes.len();
    if n == 1 {
        return 1.0;
    }
    if v <= nodes[0] {
        return f64::from(j == 0);
    }
    if v >= nodes[n - 1] {
        return f64::from(j == n - 1);
    }
    let cell = nodes.partition_point(|&g| g <= v).clamp(1, n - 1) - 1;
    let t = (v - nodes[cell]) / (nodes[cell + 1] - nodes[cell]);
    if j == cell {
        1.0 - t
    } else if j == cell + 1 {
        t
    } else {
        0.0
    }
}

/// Source interval `[lo, hi)` (domain pixels, domain length `len`) where node `j`'s hat weight
/// can be non-zero, and the weights over it.
pub(super) fn support(nodes: &[f64], j: usize, pad: usize, len: usize) -> (usize, Vec<f32>) {
    let n = nodes.len();
    let lo = if j == 0 {
        0
    } else {
        ((nodes[j - 1].floor() + pad as f64).max(0.0) as usize).min(len)
    };
    let hi = if j + 1 >= n {
        len
    } else {
        ((nodes[j + 1].ceil() + pad as f64 + 1.0).max(0.0) as usize).min(len)
    };
    let w = (lo..hi)
        .map(|d| hat(nodes, j, d as f64 - pad as f64) as f32)
        .collect();
    (lo, w)
}

/// Copies `dst.len()` values of the cyclic `row` starting at `start` (the window's pixels
/// wrap around the FFT length at most once).
#[inline]
fn copy_wrapped(row: &[f32], start: usize, dst: &mut [f32]) {
    let first = (row.len() - start).min(dst.len());
    let (a, b) = dst.split_at_mut(first);
    a.copy_from_slice(&row[start..start + first]);
    b.copy_from_slice(&row[..b.len()]);
}

/// Clips the interval `[a, b)` (signed) to `[0, len)`; returns (start, length).
fn clip(a: isize, b: isize, len: usize) -> (usize, usize) {
    let lo = a.max(0) as usize;
    let hi = (b.max(0) as usize).min(len);
    (lo.min(hi), hi.saturating_sub(lo))
}

impl SvConv {
    /// Builds the operator with the automatic choice of convolution ([`ConvPath::Auto`]).
    pub fn new(grid: &PsfGrid, boundary: Boundary) -> Self {
        Self::with_path(grid, boundary, ConvPath::Auto)
    }

    /// [`SvConv::new`] planning its transforms with `planner`, whose plans operators of the
    /// same transform sizes share (the tiles of a frame restored in tiles).
    pub(crate) fn new_in(grid: &PsfGrid, boundary: Boundary, planner: &mut Planner) -> Self {
        Self::with_path_in(grid, boundary, ConvPath::Auto, planner)
    }

    /// Builds the operator with the windows convolving by `path`: for FFT windows, plans the
    /// transforms and computes the grid PSFs' spectra once.
    pub fn with_path(grid: &PsfGrid, boundary: Boundary, path: ConvPath) -> Self {
        Self::with_path_in(grid, boundary, path, &mut Planner::default())
    }

    fn with_path_in(
        grid: &PsfGrid,
        boundary: Boundary,
        path: ConvPath,
        planner: &mut Planner,
    ) -> Self {
        let r = grid.radius();
        let (width, height) = (grid.width, grid.height);
        let domain = Domain::new(width, height, boundary, r);
        let (pad, (dw, dh)) = (domain.pad, domain.size());
        let k = grid.k;
        let direct = match path {
            ConvPath::Auto => k <= DIRECT_MAX_K,
            ConvPath::Fft => false,
            ConvPath::Direct => true,
        };
        if path == ConvPath::Auto && !direct && tiles_pay(grid, &domain) {
            return Self::tiled_in(grid, boundary, TILE_FFT, planner);
        }
        let mut windows = Vec::with_capacity(grid.gx() * grid.gy());
        for iy in 0..grid.gy() {
            let (sy0, wy) = support(&grid.grid_y, iy, pad, dh);
            for ix in 0..grid.gx() {
                let (sx0, wx) = support(&grid.grid_x, ix, pad, dw);
                let (sw, sh) = (wx.len(), wy.len());
                // The kernel's own support: a window sees light only from the displacements
                // its PSF holds, so its observed window and transform cover those alone.
                let support = if direct {
                    KernelSupport::full(k)
                } else {
                    KernelSupport::of(grid.kernel(iy, ix), k)
                };
                let (ox0, ow) = clip(
                    (sx0 + support.x0) as isize - (r + pad) as isize,
                    (sx0 + sw + support.x1) as isize - (r + pad) as isize,
                    width,
                );
                let (oy0, oh) = clip(
                    (sy0 + support.y0) as isize - (r + pad) as isize,
                    (sy0 + sh + support.y1) as isize - (r + pad) as isize,
                    height,
                );
                let kernel = if direct {
                    WindowKernel::Direct {
                        kernel: grid.kernel(iy, ix).to_vec(),
                    }
                } else {
                    let fft = planner.plan(
                        super::fast_len(sw + support.width() - 1),
                        super::fast_len(sh + support.height() - 1),
                    );
                    let scale = 1.0 / (fft.nx * fft.ny) as f32;
                    let mut work = Work::default();
                    fft.forward_kernel_in(&mut work, grid.kernel(iy, ix), k, support, scale);
                    WindowKernel::Fft {
                        fft,
                        spectrum: work.spec,
                    }
                };
                windows.push(Window {
                    sx0,
                    sy0,
                    sw,
                    sh,
                    wx,
                    wy: wy.clone(),
                    ox0,
                    oy0,
                    ow,
                    oh,
                    kernel,
                });
            }
        }
        let buffers = windows
            .iter()
            .map(|w| vec![0.0f32; (w.ow * w.oh).max(w.sw * w.sh)])
            .collect();
        SvConv {
            domain,
            k,
            width,
            height,
            pad,
            dw,
            dh,
            windows,
            tiled: None,
            buffers: Mutex::new(buffers),
        }
    }

    /// Builds the operator convolving in tiles with FFTs of about `target` per side
    /// ([`sv_tiled`](super::sv_tiled)) instead of one FFT per grid-point window.
    pub fn tiled(grid: &PsfGrid, boundary: Boundary, target: usize) -> Self {
        Self::tiled_in(grid, boundary, target, &mut Planner::default())
    }

    fn tiled_in(grid: &PsfGrid, boundary: Boundary, target: usize, planner: &mut Planner) -> Self {
        let domain = Domain::new(grid.width, grid.height, boundary, grid.radius());
        let (pad, (dw, dh)) = (domain.pad, domain.size());
        SvConv {
            tiled: Some(Box::new(Tiled::new(grid, &domain, target, planner))),
            domain,
            k: grid.k,
            width: grid.width,
            height: grid.height,
            pad,
            dw,
            dh,
            windows: Vec::new(),
            buffers: Mutex::new(Vec::new()),
        }
    }

    /// The domain of the estimate `u` around the frame.
    pub fn domain(&self) -> &Domain {
        &self.domain
    }

    /// An upper bound of the bytes [`SvConv::new`] holds for a `width` x `height` frame with a
    /// `g` x `g` grid of `k` x `k` PSFs on the enlarged domain (the larger), and allocates per
    /// worker when applied on `threads` workers: the spectra and buffers of the windows, or of
    /// the tiles ([`sv_tiled`](super::sv_tiled)) when those are chosen.
    pub fn estimated_bytes(width: usize, height: usize, g: usize, k: usize, threads: usize) -> u64 {
        use crate::psf::grid::grid_positions;
        let k = k.max(1);
        let (gx, gy) = (grid_positions(g, width), grid_positions(g, height));
        let domain = Domain::new(width, height, Boundary::Enlarged, k / 2);
        let (dw, dh) = domain.size();
        let spectrum = |nx: usize, ny: usize| ((nx / 2 + 1) * ny * 8) as u64;
        let (g2, threads) = ((g * g) as u64, threads as u64);
        let grid = PsfGrid {
            width,
            height,
            grid_x: gx,
            grid_y: gy,
            k,
            kernels: Vec::new(),
        };
        if k > DIRECT_MAX_K && tiles_pay(&grid, &domain) {
            let [bx, by, nx, ny] = tile_sizes(dw, dh, TILE_FFT, k);
            // The spectra, and per worker three spectra, a tile and a row's plan scratch; the
            // table of the tiles' rows.
            let rows = (dh * dw.div_ceil(bx) * 2 * std::mem::size_of::<usize>()) as u64;
            return g2 * spectrum(nx, ny)
                + threads * (3 * spectrum(nx, ny) + (bx * by * 4) as u64 + spectrum(nx, 4))
                + rows;
        }
        let [sw, sh] = largest_window(&grid.grid_x, &grid.grid_y, &domain);
        let (nx, ny) = (super::fast_len(sw + k - 1), super::fast_len(sh + k - 1));
        // Per window its spectrum (or kernel) and result buffer; per worker a spectrum.
        let buffer = ((sw + k - 1) * (sh + k - 1) * 4) as u64;
        g2 * (spectrum(nx, ny) + buffer) + threads * (spectrum(nx, ny) + buffer)
    }

    /// Size of the domain (the estimate `u`): the frame grown by the boundary margin.
    pub fn domain_size(&self) -> (usize, usize) {
        self.domain.size()
    }

    /// Margin between the domain and the frame on each side.
    pub fn pad(&self) -> usize {
        self.pad
    }

    /// Frame size (the range).
    pub fn frame_size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Whether the operator convolves in tiles ([`sv_tiled`](super::sv_tiled)) rather than one
    /// FFT per grid-point window.
    pub fn is_tiled(&self) -> bool {
        self.tiled.is_some()
    }

    /// Bytes held by the precomputed spectra and window buffers.
    pub fn memory_bytes(&self) -> usize {
        if let Some(t) = &self.tiled {
            return t.memory_bytes();
        }
        let spectra: usize = self
            .windows
            .iter()
            .map(|w| match &w.kernel {
                WindowKernel::Fft { spectrum, .. } => spectrum.len() * 8,
                WindowKernel::Direct { kernel } => kernel.len() * 4,
            })
            .sum();
        let buffers: usize = self
            .buffers
            .lock()
            .map(|b| b.iter().map(|v| v.len() * 4).sum())
            .unwrap_or(0);
        spectra + buffers
    }

    /// Crops a domain image to the frame ([`Domain::crop`]).
    pub fn crop(&self, u: &[f32]) -> Vec<f32> {
        self.domain.crop(u)
    }

    /// Extends a frame image onto the domain by repeating its edge pixels ([`Domain::extend`]).
    pub fn extend(&self, z: &[f32]) -> Vec<f32> {
        self.domain.extend(z)
    }

    /// One window of Eq. (15): `h_i * (alpha_i u)` on the observed window, into `out`.
    fn apply_window(&self, win: &Window, u: &[f32], out: &mut [f32], work: &mut Work) {
        let (fft, spectrum) = match &win.kernel {
            WindowKernel::Fft { fft, spectrum } => (fft, spectrum),
            WindowKernel::Direct { kernel } => return self.apply_direct(win, kernel, u, out, work),
        };
        let (nx, ny) = (fft.nx, fft.ny);
        fft.forward(work, |y, row| {
            if y >= win.sh {
                return false;
            }
            let wy = win.wy[y];
            if wy == 0.0 {
                return false;
            }
            let src = &u[(win.sy0 + y) * self.dw + win.sx0..][..win.sw];
            for ((o, &s), &wx) in row.iter_mut().zip(src).zip(&win.wx) {
                *o = s * wx * wy;
            }
            true
        });
        super::simd::mul_assign(&mut work.spec, spectrum, false);
        let base_y = win.oy0 as isize + self.pad as isize - win.sy0 as isize;
        let base_x = win.ox0 as isize + self.pad as isize - win.sx0 as isize;
        let rows = (0..win.oh).map(|j| (base_y + j as isize).rem_euclid(ny as isize) as usize);
        let start = base_x.rem_euclid(nx as isize) as usize;
        let mut j = 0;
        fft.inverse(work, rows, |_, row| {
            let dst = &mut out[j * win.ow..(j + 1) * win.ow];
            copy_wrapped(row, start, dst);
            j += 1;
        });
    }

    /// One window of Eq. (19): `alpha_i (z correlated with h_i)` on the source window.
    fn adjoint_window(&self, win: &Window, z: &[f32], out: &mut [f32], work: &mut Work) {
        let (fft, spectrum) = match &win.kernel {
            WindowKernel::Fft { fft, spectrum } => (fft, spectrum),
            WindowKernel::Direct { kernel } => return self.adjoint_direct(win, kernel, z, out),
        };
        let (nx, ny) = (fft.nx, fft.ny);
        let base_y = win.oy0 as isize + self.pad as isize - win.sy0 as isize;
        let base_x = win.ox0 as isize + self.pad as isize - win.sx0 as isize;
        fft.forward(work, |y, row| {
            // Local row y holds observed row j with (base_y + j) mod ny == y.
            let j = (y as isize - base_y).rem_euclid(ny as isize) as usize;
            if j >= win.oh {
                return false;
            }
            let src = &z[(win.oy0 + j) * self.width + win.ox0..][..win.ow];
            let start = base_x.rem_euclid(nx as isize) as usize;
            let first = (nx - start).min(src.len());
            row[start..start + first].copy_from_slice(&src[..first]);
            row[..src.len() - first].copy_from_slice(&src[first..]);
            true
        });
        super::simd::mul_assign(&mut work.spec, spectrum, true);
        fft.inverse(work, 0..win.sh, |y, row| {
            let wy = win.wy[y];
            let dst = &mut out[y * win.sw..(y + 1) * win.sw];
            for ((d, &v), &wx) in dst.iter_mut().zip(row).zip(&win.wx) {
                *d = v * wx * wy;
            }
        });
    }

    /// Offsets of the observed window in the full linear convolution of the source window
    /// (index `source + kernel index`): observed pixel `(i, j)` is full index
    /// `(i + x, j + y)`.
    fn full_offsets(&self, win: &Window) -> (isize, isize) {
        let r = (self.k / 2) as isize;
        (
            win.ox0 as isize + self.pad as isize - win.sx0 as isize + r,
            win.oy0 as isize + self.pad as isize - win.sy0 as isize + r,
        )
    }

    /// [`apply_window`](Self::apply_window) in pixel space: each observed row gathers the
    /// weighted source rows under the kernel, a shifted multiply-add per kernel tap.
    fn apply_direct(
        &self,
        win: &Window,
        kernel: &[f32],
        u: &[f32],
        out: &mut [f32],
        work: &mut Work,
    ) {
        let k = self.k;
        let weighted = &mut work.image;
        weighted.clear();
        for y in 0..win.sh {
            let src = &u[(win.sy0 + y) * self.dw + win.sx0..][..win.sw];
            let wy = win.wy[y];
            weighted.extend(src.iter().zip(&win.wx).map(|(&s, &wx)| s * wx * wy));
        }
        let (fx, fy) = self.full_offsets(win);
        for (j, row) in out[..win.ow * win.oh].chunks_mut(win.ow).enumerate() {
            row.iter_mut().for_each(|v| *v = 0.0);
            for ky in 0..k {
                let y = fy + j as isize - ky as isize;
                if y < 0 || y >= win.sh as isize || win.wy[y as usize] == 0.0 {
                    continue;
                }
                let src = &weighted[y as usize * win.sw..][..win.sw];
                for (kx, &a) in kernel[ky * k..][..k].iter().enumerate() {
                    shifted_axpy(row, src, fx - kx as isize, a);
                }
            }
        }
    }

    /// [`adjoint_window`](Self::adjoint_window) in pixel space: each source row correlates the
    /// observed rows under the kernel, then takes its weights.
    fn adjoint_direct(&self, win: &Window, kernel: &[f32], z: &[f32], out: &mut [f32]) {
        let k = self.k;
        let (fx, fy) = self.full_offsets(win);
        for (y, row) in out[..win.sw * win.sh].chunks_mut(win.sw).enumerate() {
            row.iter_mut().for_each(|v| *v = 0.0);
            let wy = win.wy[y];
            if wy == 0.0 {
                continue;
            }
            for ky in 0..k {
                let j = y as isize + ky as isize - fy;
                if j < 0 || j >= win.oh as isize {
                    continue;
                }
                let src = &z[(win.oy0 + j as usize) * self.width + win.ox0..][..win.ow];
                for (kx, &a) in kernel[ky * k..][..k].iter().enumerate() {
                    shifted_axpy(row, src, kx as isize - fx, a);
                }
            }
            row.iter_mut()
                .zip(&win.wx)
                .for_each(|(v, &wx)| *v *= wx * wy);
        }
    }
}

/// `dst[i] += a * src[i + shift]` wherever `i + shift` falls inside `src`.
impl LinearOperator for SvConv {
    fn domain_len(&self) -> usize {
        self.dw * self.dh
    }

    fn range_len(&self) -> usize {
        self.width * self.height
    }

    fn apply(&self, u: &[f32], z: &mut [f32]) {
        assert_eq!(u.len(), self.domain_len(), "H: domain length");
        assert_eq!(z.len(), self.range_len(), "H: range length");
        if let Some(t) = &self.tiled {
            return t.apply(u, z);
        }
        let mut buffers = self.buffers.lock().unwrap_or_else(|e| e.into_inner());
        self.windows
            .par_iter()
            .zip(buffers.par_iter_mut())
            .for_each_init(Work::default, |work, (win, buf)| {
                self.apply_window(win, u, buf, work)
            });
        let buffers = &*buffers;
        z.par_chunks_mut(self.width)
            .enumerate()
            .for_each(|(y, row)| {
                row.iter_mut().for_each(|v| *v = 0.0);
                for (win, buf) in self.windows.iter().zip(buffers) {
                    if y >= win.oy0 && y < win.oy0 + win.oh {
                        let src = &buf[(y - win.oy0) * win.ow..][..win.ow];
                        for (d, &s) in row[win.ox0..win.ox0 + win.ow].iter_mut().zip(src) {
                            *d += s;
                        }
                    }
                }
            });
    }

    fn adjoint(&self, z: &[f32], u: &mut [f32]) {
        assert_eq!(z.len(), self.range_len(), "H*: range length");
        assert_eq!(u.len(), self.domain_len(), "H*: domain length");
        if let Some(t) = &self.tiled {
            return t.adjoint(z, u);
        }
        let mut buffers = self.buffers.lock().unwrap_or_else(|e| e.into_inner());
        self.windows
            .par_iter()
            .zip(buffers.par_iter_mut())
            .for_each_init(Work::default, |work, (win, buf)| {
                self.adjoint_window(win, z, buf, work)
            });
        let buffers = &*buffers;
        u.par_chunks_mut(self.dw).enumerate().for_each(|(y, row)| {
            row.iter_mut().for_each(|v| *v = 0.0);
            for (win, buf) in self.windows.iter().zip(buffers) {
                if y >= win.sy0 && y < win.sy0 + win.sh {
                    let src = &buf[(y - win.sy0) * win.sw..][..win.sw];
                    for (d, &s) in row[win.sx0..win.sx0 + win.sw].iter_mut().zip(src) {
                        *d += s;
                    }
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::operator::dot_test;
    use rand::{Rng, SeedableRng};

    /// A grid of random non-negative kernels, each summing to 1.
    fn random_grid(w: usize, h: usize, gx: usize, gy: usize, k: usize, seed: u64) -> PsfGrid {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut kernels = Vec::new();
        for _ in 0..gx * gy {
            let kern: Vec<f32> = (0..k * k).map(|_| rng.random_range(0.0..1.0)).collect();
            let s: f32 = kern.iter().sum();
            kernels.extend(kern.iter().map(|v| v / s));
        }
        PsfGrid {
            width: w,
            height: h,
            grid_x: crate::psf::grid::grid_positions(gx, w),
            grid_y: crate::psf::grid::grid_positions(gy, h),
            k,
            kernels,
        }
    }

    fn random_image(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// Eq. (5) summed directly: every source pixel spreads its value with its own interpolated
    /// PSF (Eq. 9).
    fn brute_force(grid: &PsfGrid, pad: usize, u: &[f32]) -> Vec<f32> {
        let (w, h, k, r) = (grid.width, grid.height, grid.k, grid.radius() as isize);
        let (dw, dh) = (w + 2 * pad, h + 2 * pad);
        let mut z = vec![0.0f64; w * h];
        let mut psf = vec![0.0f32; k * k];
        for sy in 0..dh {
            for sx in 0..dw {
                let (fx, fy) = (sx as f64 - pad as f64, sy as f64 - pad as f64);
                grid.interpolated(fx, fy, &mut psf);
                for ky in 0..k {
                    for kx in 0..k {
                        let x = sx as isize - pad as isize + kx as isize - r;
                        let y = sy as isize - pad as isize + ky as isize - r;
                        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                            z[y as usize * w + x as usize] +=
                                u[sy * dw + sx] as f64 * psf[ky * k + kx] as f64;
                        }
                    }
                }
            }
        }
        z.into_iter().map(|v| v as f32).collect()
    }

    fn max_rel_err(a: &[f32], b: &[f32]) -> f32 {
        let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
            / scale
    }

    /// Both convolutions of the windows.
    const PATHS: [ConvPath; 2] = [ConvPath::Fft, ConvPath::Direct];

    #[test]
    fn dot_test_holds_for_both_boundaries_and_paths() {
        for (i, &(w, h, gx, gy, k)) in [(40, 30, 3, 4, 7), (64, 64, 5, 5, 15), (17, 9, 1, 2, 5)]
            .iter()
            .enumerate()
        {
            let grid = random_grid(w, h, gx, gy, k, i as u64);
            for (b, path) in [Boundary::Enlarged, Boundary::Frame]
                .into_iter()
                .flat_map(|b| PATHS.map(|p| (b, p)))
            {
                let op = SvConv::with_path(&grid, b, path);
                // Seed 7 made <Ax, y> nearly vanish on the 40 x 30 case (5e-4 of
                // ||Ax|| ||y||, against 1/sqrt(n) = 3e-2 typically), so f32 rounding alone gave
                // a relative mismatch of 1e-5; these seeds give <Ax, y> its usual size.
                let err = dot_test(&op, 11 + i as u64);
                assert!(err < 1e-5, "{w}x{h} {b:?} {path:?}: {err}");
            }
        }
    }

    #[test]
    fn equals_the_brute_force_sv_sum_on_both_paths() {
        for (w, h, gx, gy, k) in [(40, 30, 3, 4, 7), (23, 31, 4, 2, 9), (12, 12, 1, 1, 5)] {
            let grid = random_grid(w, h, gx, gy, k, 11);
            for (b, path) in [Boundary::Enlarged, Boundary::Frame]
                .into_iter()
                .flat_map(|b| PATHS.map(|p| (b, p)))
            {
                let op = SvConv::with_path(&grid, b, path);
                let u = random_image(op.domain_len(), 5);
                let mut z = vec![0.0; op.range_len()];
                op.apply(&u, &mut z);
                let expect = brute_force(&grid, op.pad(), &u);
                let err = max_rel_err(&z, &expect);
                assert!(err < 1e-5, "{w}x{h} {b:?} {path:?}: {err}");
            }
        }
    }

    /// A grid of random kernels that are zero outside a narrow box away from the centre,
    /// a different box at each grid point (motion paths drifting one way, as a whole-frame
    /// translation makes them), each summing to 1.
    fn path_grid(w: usize, h: usize, gx: usize, gy: usize, k: usize, seed: u64) -> PsfGrid {
        let mut grid = random_grid(w, h, gx, gy, k, seed);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 100);
        for kern in grid.kernels.chunks_mut(k * k) {
            let (x0, y0) = (rng.random_range(0..k), rng.random_range(0..k));
            let (x1, y1) = (rng.random_range(x0..k), rng.random_range(y0..k));
            for (y, row) in kern.chunks_mut(k).enumerate() {
                for (x, v) in row.iter_mut().enumerate() {
                    if !(x0..=x1).contains(&x) || !(y0..=y1).contains(&y) {
                        *v = 0.0;
                    }
                }
            }
            let s: f32 = kern.iter().sum();
            kern.iter_mut().for_each(|v| *v /= s);
        }
        grid
    }

    #[test]
    fn windows_transform_only_their_kernels_support() {
        // Kernels far narrower than the common k x k square, off its centre: the FFT windows
        // sized to each kernel's support still equal Eq. (5) summed directly, and H* is H's
        // adjoint, on both boundaries.
        for (i, &(w, h, gx, gy, k)) in [(40, 30, 3, 4, 15), (37, 29, 4, 3, 21), (16, 20, 1, 2, 11)]
            .iter()
            .enumerate()
        {
            let grid = path_grid(w, h, gx, gy, k, 30 + i as u64);
            let narrow = (0..gx * gy)
                .filter(|&j| {
                    let s = KernelSupport::of(&grid.kernels[j * k * k..][..k * k], k);
                    s.width() < k || s.height() < k
                })
                .count();
            assert!(narrow > 0, "the test needs kernels narrower than k");
            for b in [Boundary::Enlarged, Boundary::Frame] {
                let op = SvConv::with_path(&grid, b, ConvPath::Fft);
                let u = random_image(op.domain_len(), 6 + i as u64);
                let mut z = vec![0.0; op.range_len()];
                op.apply(&u, &mut z);
                let err = max_rel_err(&z, &brute_force(&grid, op.pad(), &u));
                assert!(err < 1e-5, "{w}x{h} k {k} {b:?}: {err}");
                let dot = dot_test(&op, 40 + i as u64);
                assert!(dot < 1e-5, "{w}x{h} k {k} {b:?}: dot test {dot}");
            }
        }
    }

    #[test]
    fn a_kernels_support_is_its_non_zero_box() {
        let k = 5;
        let mut kern = vec![0.0f32; k * k];
        kern[k + 3] = 0.5;
        kern[3 * k + 1] = 0.5;
        let s = KernelSupport::of(&kern, k);
        assert_eq!((s.x0, s.x1, s.y0, s.y1), (1, 3, 1, 3));
        assert_eq!((s.width(), s.height()), (3, 3));
        assert_eq!(
            KernelSupport::of(&vec![0.0; k * k], k),
            KernelSupport::full(k)
        );
    }

    #[test]
    fn one_grid_psf_is_an_ordinary_convolution() {
        let (w, h, k) = (33, 21, 9);
        let grid = random_grid(w, h, 1, 1, k, 2);
        let u = random_image(w * h, 9);
        let r = (k / 2) as isize;
        let kern = grid.kernel(0, 0);
        let mut expect = vec![0.0f32; w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let mut acc = 0.0f64;
                for ky in 0..k as isize {
                    for kx in 0..k as isize {
                        let (sx, sy) = (x - (kx - r), y - (ky - r));
                        if sx >= 0 && sy >= 0 && sx < w as isize && sy < h as isize {
                            acc += u[(sy * w as isize + sx) as usize] as f64
                                * kern[(ky * k as isize + kx) as usize] as f64;
                        }
                    }
                }
                expect[(y * w as isize + x) as usize] = acc as f32;
            }
        }
        for path in PATHS {
            let op = SvConv::with_path(&grid, Boundary::Frame, path);
            let mut z = vec![0.0; w * h];
            op.apply(&u, &mut z);
            assert!(max_rel_err(&z, &expect) < 1e-5, "{path:?}");
        }
    }

    #[test]
    fn psfs_sum_to_one_so_interior_light_is_conserved() {
        let grid = random_grid(48, 40, 4, 3, 7, 4);
        for path in PATHS {
            light_is_conserved(&SvConv::with_path(&grid, Boundary::Enlarged, path), &grid);
        }
    }

    /// Max relative difference of `H u` and of `H* z` between two operators on one domain.
    fn max_rel_diff(a: &SvConv, b: &SvConv, seed: u64) -> (f32, f32) {
        let u = random_image(a.domain_len(), seed);
        let z = random_image(a.range_len(), seed + 1);
        let (mut za, mut zb) = (vec![0.0; a.range_len()], vec![0.0; b.range_len()]);
        a.apply(&u, &mut za);
        b.apply(&u, &mut zb);
        let (mut ua, mut ub) = (vec![0.0; a.domain_len()], vec![0.0; b.domain_len()]);
        a.adjoint(&z, &mut ua);
        b.adjoint(&z, &mut ub);
        (max_rel_err(&za, &zb), max_rel_err(&ua, &ub))
    }

    #[test]
    fn tiles_equal_whole_windows_for_several_kernels() {
        // Windows of 2 x 3 grid points over 150 x 110 frames span 75-150 px; tiles of FFT side
        // 48-64 hold far less, and no frame or domain side is a multiple of the tile side.
        for (i, &(w, h, gx, gy, k, target)) in [
            (150, 110, 2, 3, 7, 48),
            (151, 97, 3, 2, 15, 56),
            (133, 121, 2, 2, 21, 64),
            (90, 70, 3, 3, 5, 40),
        ]
        .iter()
        .enumerate()
        {
            let grid = random_grid(w, h, gx, gy, k, 30 + i as u64);
            for b in [Boundary::Enlarged, Boundary::Frame] {
                let windows = SvConv::with_path(&grid, b, ConvPath::Fft);
                let tiled = SvConv::tiled(&grid, b, target);
                let (nx, ny) = tiled.tiled.as_ref().expect("tiled").fft_size();
                let largest = windows
                    .windows
                    .iter()
                    .filter_map(|w| match &w.kernel {
                        WindowKernel::Fft { fft, .. } => Some((fft.nx, fft.ny)),
                        WindowKernel::Direct { .. } => None,
                    })
                    .max()
                    .expect("FFT windows");
                assert!(
                    nx < largest.0 && ny < largest.1,
                    "{nx}x{ny} tiles, windows up to {largest:?}"
                );
                let (fwd, adj) = max_rel_diff(&tiled, &windows, 3 + i as u64);
                assert!(fwd < 1e-5 && adj < 1e-5, "{w}x{h} k{k} {b:?}: {fwd} {adj}");
            }
        }
    }

    /// [`random_grid`] with every kernel zero outside a 3 x 4 box beside the centre.
    fn narrow_grid(w: usize, h: usize, gx: usize, gy: usize, k: usize, seed: u64) -> PsfGrid {
        let mut grid = random_grid(w, h, gx, gy, k, seed);
        let r = k / 2;
        for kern in grid.kernels.chunks_mut(k * k) {
            for (y, row) in kern.chunks_mut(k).enumerate() {
                for (x, v) in row.iter_mut().enumerate() {
                    if !(r - 1..=r + 1).contains(&y) || !(r..=r + 3).contains(&x) {
                        *v = 0.0;
                    }
                }
            }
            let s: f32 = kern.iter().sum();
            kern.iter_mut().for_each(|v| *v /= s);
        }
        grid
    }

    #[test]
    fn tiles_grow_by_the_supports_reaching_them_and_still_equal_whole_windows() {
        // Path kernels, each zero outside its own box off the centre, and kernels narrow
        // everywhere: a tile is grown by the box of the supports of the grid points reaching
        // it, not by k - 1, and H and H* still equal the windows' exact linear convolutions.
        for (i, &(w, h, gx, gy, k, target)) in [
            (150, 110, 3, 3, 15, 48),
            (151, 97, 4, 3, 21, 56),
            (133, 121, 2, 2, 11, 40),
        ]
        .iter()
        .enumerate()
        {
            let seed = 60 + i as u64;
            for (narrow, grid) in [
                (false, path_grid(w, h, gx, gy, k, seed)),
                (true, narrow_grid(w, h, gx, gy, k, seed)),
            ] {
                for b in [Boundary::Enlarged, Boundary::Frame] {
                    let windows = SvConv::with_path(&grid, b, ConvPath::Fft);
                    let tiled = SvConv::tiled(&grid, b, target);
                    let (fwd, adj) = max_rel_diff(&tiled, &windows, 7 + i as u64);
                    assert!(fwd < 1e-5 && adj < 1e-5, "{w}x{h} k{k} {b:?}: {fwd} {adj}");
                    let dot = dot_test(&tiled, 70 + i as u64);
                    assert!(dot < 1e-5, "{w}x{h} k{k} {b:?}: dot test {dot}");
                    if narrow {
                        // The same frame with kernels filling the square takes more tiles.
                        let square = random_grid(w, h, gx, gy, k, seed);
                        let full = SvConv::tiled(&square, b, target);
                        let count = |op: &SvConv| op.tiled.as_ref().expect("tiled").tile_counts();
                        let ([a, b_], [c, d]) = (count(&tiled), count(&full));
                        assert!(
                            a < c && b_ < d,
                            "{w}x{h} k{k}: {a}, {b_} tiles against {c}, {d}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn tiles_equal_the_brute_force_sv_sum() {
        let grid = random_grid(70, 52, 3, 2, 9, 21);
        for b in [Boundary::Enlarged, Boundary::Frame] {
            let op = SvConv::tiled(&grid, b, 32);
            let u = random_image(op.domain_len(), 8);
            let mut z = vec![0.0; op.range_len()];
            op.apply(&u, &mut z);
            let err = max_rel_err(&z, &brute_force(&grid, op.pad(), &u));
            assert!(err < 1e-5, "{b:?}: {err}");
        }
    }

    #[test]
    fn dot_test_holds_with_tiles() {
        for (i, &(w, h, gx, gy, k, target)) in [
            (150, 110, 2, 3, 7, 48),
            (97, 131, 4, 3, 15, 50),
            (60, 45, 1, 1, 11, 30),
        ]
        .iter()
        .enumerate()
        {
            let grid = random_grid(w, h, gx, gy, k, 50 + i as u64);
            for b in [Boundary::Enlarged, Boundary::Frame] {
                let op = SvConv::tiled(&grid, b, target);
                let err = dot_test(&op, 21 + i as u64);
                assert!(err < 1e-5, "{w}x{h} k{k} {b:?}: {err}");
            }
        }
    }

    #[test]
    fn full_frames_tile_and_small_frames_keep_whole_windows() {
        let shape = |w: usize, h: usize, k: usize| {
            let grid = PsfGrid {
                width: w,
                height: h,
                grid_x: crate::psf::grid::grid_positions(15, w),
                grid_y: crate::psf::grid::grid_positions(15, h),
                k,
                kernels: Vec::new(),
            };
            let domain = Domain::new(w, h, Boundary::Enlarged, grid.radius());
            tiles_pay(&grid, &domain)
        };
        assert!(shape(5472, 3648, 39));
        assert!(!shape(512, 512, 31));
        assert!(!shape(512, 512, 101));
    }

    #[test]
    fn the_memory_estimate_bounds_what_the_operator_holds() {
        // Frames that keep whole windows and frames that tile (the estimate counts the
        // per-worker buffers on top of what the operator holds).
        let mut tiled = Vec::new();
        for (w, h, g, k) in [(512, 512, 15, 31), (300, 200, 15, 39), (1732, 1155, 15, 39)] {
            let grid = random_grid(w, h, g, g, k, 1);
            let op = SvConv::new(&grid, Boundary::Enlarged);
            let held = op.memory_bytes() as u64;
            let bound = SvConv::estimated_bytes(w, h, g, k, 1);
            assert!(held <= bound, "{w}x{h} k{k}: {held} > {bound}");
            assert!(
                bound < 4 * held + (1 << 20),
                "{w}x{h} k{k}: {bound} for {held}"
            );
            tiled.push(op.is_tiled());
        }
        assert_eq!(tiled, [false, false, true]);
    }

    fn light_is_conserved(op: &SvConv, grid: &PsfGrid) {
        // H* 1 is the light each source pixel puts into the frame: all of it for sources whose
        // PSF lies inside the frame.
        let mut back = vec![0.0; op.domain_len()];
        op.adjoint(&vec![1.0; op.range_len()], &mut back);
        let (dw, p, r) = (op.domain_size().0, op.pad(), grid.radius());
        for y in p + r..p + 40 - r {
            for x in p + r..p + 48 - r {
                assert!((back[y * dw + x] - 1.0).abs() < 1e-5);
            }
        }
        // Constant scene: every frame pixel receives exactly 1 with the enlarged domain.
        let mut z = vec![0.0; op.range_len()];
        op.apply(&vec![1.0; op.domain_len()], &mut z);
        let worst = z.iter().map(|v| (v - 1.0).abs()).fold(0.0f32, f32::max);
        assert!(worst < 0.35, "{worst}");
    }
}
