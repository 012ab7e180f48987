//! The memory a run needs, estimated before the work that needs it, and the one limit it is
//! held to for the CLI and the service alike. A request that would not fit is refused with an
//! error naming the estimate, the limit and the choice that drives it, instead of running for
//! hours or aborting in the allocator.
//!
//! Two checks, both called from the pipeline so no front end can skip them:
//! [`check_frame`] from what is known before any PSD is read (the frame size from the
//! calibration, the channels, the grid and the method; the kernel size taken as 1), and
//! [`check_grid`] right after the motion fit, when the kernel size `k` is known and before the
//! grid of G x G kernels of k x k is allocated. The estimates are simple upper bounds of the
//! large buffers (the kernels, the operator's spectra, the solver's frames), not a measurement.
//!
//! A frame whose whole-frame estimate is over the limit, or which has more than
//! [`TILED_ABOVE_PIXELS`](super::tiles::TILED_ABOVE_PIXELS), is restored in overlapping tiles
//! (`pipeline::tiles`, TV and grid RL) when that fits: the estimate is then the tiled path's
//! ([`tiled_restore_bytes`]), with the tile layout it chose ([`Estimate::tiles`]).
//!
//! The limit is [`DEFAULT_MAX_MEMORY_BYTES`] unless the environment variable
//! `SVDEBLUR_MAX_MEMORY_BYTES` sets another (read once, by [`max_memory_bytes`], for the CLI
//! and the server alike; `svdeblur serve --max-memory-bytes` is the same setting as a flag).

use std::sync::OnceLock;

use super::tiles::{TileLayout, MAX_TILE_PIXELS, TILED_ABOVE_PIXELS};
use super::{Method, RestoreOptions};
use crate::{Error, Result};

/// The memory limit of one run unless `SVDEBLUR_MAX_MEMORY_BYTES` says otherwise: 16 GiB.
pub const DEFAULT_MAX_MEMORY_BYTES: u64 = 16 * 1024 * 1024 * 1024;

/// The environment variable that sets the limit.
pub const MAX_MEMORY_ENV: &str = "SVDEBLUR_MAX_MEMORY_BYTES";

/// Frames of the estimate's size a solver holds at once (estimate, data, gradients, CG
/// vectors, weights, scratch), counted generously.
const SOLVER_FRAMES: u64 = 16;

/// The process's limit, set once: by [`set_max_memory_bytes`] (the server's
/// `--max-memory-bytes`, whose default is the same variable) or from the environment.
static LIMIT: OnceLock<u64> = OnceLock::new();

/// Sets the limit of every run of this process (`svdeblur serve --max-memory-bytes`, which
/// reads the same environment variable); `false` if it was set or read already.
pub fn set_max_memory_bytes(limit: u64) -> bool {
    LIMIT.set(limit).is_ok()
}

/// The limit a run's estimate is held to (see the module documentation). An unreadable value
/// of the variable is ignored for the default, with a warning on the log.
pub fn max_memory_bytes() -> u64 {
    *LIMIT.get_or_init(|| match std::env::var(MAX_MEMORY_ENV) {
        Err(_) => DEFAULT_MAX_MEMORY_BYTES,
        Ok(text) => match text.trim().parse::<u64>() {
            Ok(v) if v > 0 => v,
            _ => {
                tracing::warn!(
                    "{MAX_MEMORY_ENV}={text:?} is not a positive number of bytes: using {DEFAULT_MAX_MEMORY_BYTES}"
                );
                DEFAULT_MAX_MEMORY_BYTES
            }
        },
    })
}

/// What a run is estimated to need, and what it needs it for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Estimate {
    /// The PSF grid's kernels: G x G x k x k x 4 bytes.
    pub psf_grid_bytes: u64,
    /// The restoration's operator and solver (0 for the PSF alone); of the tiled path when
    /// `tiles` is given.
    pub restore_bytes: u64,
    /// The tiles the frame is restored in, if it is tiled.
    pub tiles: Option<TileLayout>,
}

impl Estimate {
    pub fn total(&self) -> u64 {
        self.psf_grid_bytes.saturating_add(self.restore_bytes)
    }
}

/// The PSF grid's kernels: `grid` x `grid` kernels of `k` x `k` f32.
pub fn psf_grid_bytes(grid: usize, k: usize) -> u64 {
    (grid as u64)
        .saturating_mul(grid as u64)
        .saturating_mul(k as u64)
        .saturating_mul(k as u64)
        .saturating_mul(4)
}

/// The restoration of a `width` x `height` frame of `channels` with `grid` x `grid` kernels of
/// `k` x `k`: the solver's frames of the domain enlarged by the kernel, and the operator (for
/// the grid methods, [`SvConv::estimated_bytes`](crate::operator::SvConv::estimated_bytes):
/// on small frames each of the G x G windows covers two grid cells plus the kernel and keeps its
/// complex spectrum and result, on large frames the windows are convolved in cache-sized tiles
/// and only one spectrum per grid point at the tile's FFT size is kept; lr-pixel over single
/// pixels stores no kernels: it splats the path's dwell points, which take little, into one
/// accumulation frame per worker thread).
pub fn restore_bytes(
    width: usize,
    height: usize,
    channels: usize,
    grid: usize,
    k: usize,
    options: &RestoreOptions,
) -> u64 {
    let frames = domain_frames_bytes(width, height, k, SOLVER_FRAMES + channels as u64);
    let domain = domain_frames_bytes(width, height, k, 1) / 4;
    let pixel = match options.method {
        Method::LrPixel => options.tile <= 1,
        Method::TvPixel => true,
        Method::Tv | Method::Lr => false,
    };
    let operator = if pixel {
        domain
            .saturating_mul(4)
            .saturating_mul(rayon::current_num_threads() as u64)
    } else {
        grid_operator_bytes(width, height, grid, k)
    };
    frames.saturating_add(operator)
}

/// `frames` f32 frames of a `width` x `height` frame enlarged by `k` on every side (generously:
/// the domain is enlarged by the radius).
fn domain_frames_bytes(width: usize, height: usize, k: usize, frames: u64) -> u64 {
    let (w, h, k) = (width as u64, height as u64, k as u64);
    (w + 2 * k)
        .saturating_mul(h + 2 * k)
        .saturating_mul(4)
        .saturating_mul(frames)
}

/// The grid operator of a `width` x `height` frame on this process's workers.
fn grid_operator_bytes(width: usize, height: usize, grid: usize, k: usize) -> u64 {
    crate::operator::SvConv::estimated_bytes(width, height, grid, k, rayon::current_num_threads())
}

/// The restoration of a `width` x `height` frame of `channels` in the tiles of `layout`: the
/// largest tile's restoration ([`restore_bytes`] of its size, with the whole grid's points as an
/// upper bound of the tile's), and beside it, of the whole frame, the input channels, the
/// blended estimate and the cropped result per channel, the residual's blurred estimate and the
/// whole frame's operator that scores it.
pub fn tiled_restore_bytes(
    width: usize,
    height: usize,
    channels: usize,
    grid: usize,
    k: usize,
    options: &RestoreOptions,
    layout: &TileLayout,
) -> u64 {
    let (tw, th) = layout.largest_tile();
    let tile = restore_bytes(tw, th, channels, grid, k, options);
    let frames = domain_frames_bytes(width, height, k, 3 * channels as u64 + 1);
    tile.saturating_add(frames)
        .saturating_add(grid_operator_bytes(width, height, grid, k))
}

/// The most tiles per side a layout is searched over.
const MAX_TILES_PER_SIDE: usize = 64;

/// The layout of the fewest tiles (the squarest among equals) whose largest tile has at most
/// [`MAX_TILE_PIXELS`] and restores in at most a quarter of `limit` (well within it, beside the
/// whole-frame buffers), with cores at least four overlaps wide; `None` when none does.
pub fn tile_layout(
    width: usize,
    height: usize,
    channels: usize,
    grid: usize,
    k: usize,
    options: &RestoreOptions,
    limit: u64,
) -> Option<TileLayout> {
    let mut best: Option<(usize, usize, TileLayout)> = None;
    for ty in 1..=MAX_TILES_PER_SIDE.min(height.max(1)) {
        for tx in 1..=MAX_TILES_PER_SIDE.min(width.max(1)) {
            let layout = TileLayout::new(width, height, tx, ty, k / 2);
            let count = tx * ty;
            if count < 2 || best.is_some_and(|(n, ..)| n < count) {
                continue;
            }
            if layout.smallest_core() < 4 * layout.overlap_px {
                continue;
            }
            let (tw, th) = layout.largest_tile();
            if tw * th > MAX_TILE_PIXELS
                || restore_bytes(tw, th, channels, grid, k, options) > limit / 4
            {
                continue;
            }
            let skew = tw.abs_diff(th);
            if best.is_none_or(|(n, s, _)| count < n || skew < s) {
                best = Some((count, skew, layout));
            }
        }
    }
    best.map(|(.., layout)| layout)
}

/// The estimate of a run on a `width` x `height` frame of `channels` with a `grid` x `grid`
/// PSF grid of `k` x `k` kernels, restored by `restore` if given, against the process's limit
/// ([`estimate_within`]).
pub fn estimate(
    width: usize,
    height: usize,
    channels: usize,
    grid: usize,
    k: usize,
    restore: Option<&RestoreOptions>,
) -> Estimate {
    estimate_within(
        width,
        height,
        channels,
        grid,
        k,
        restore,
        max_memory_bytes(),
    )
}

/// [`estimate`] against `limit`, which decides the tiling: a TV or grid RL restoration of a
/// frame of more than [`TILED_ABOVE_PIXELS`], or whose whole-frame estimate is over `limit`, is
/// estimated in the tiles of [`tile_layout`] when there is such a layout; every other run as
/// one piece.
pub fn estimate_within(
    width: usize,
    height: usize,
    channels: usize,
    grid: usize,
    k: usize,
    restore: Option<&RestoreOptions>,
    limit: u64,
) -> Estimate {
    let psf_grid_bytes = psf_grid_bytes(grid, k);
    let whole = Estimate {
        psf_grid_bytes,
        restore_bytes: restore
            .map(|r| restore_bytes(width, height, channels, grid, k, r))
            .unwrap_or(0),
        tiles: None,
    };
    let Some(options) = restore else {
        return whole;
    };
    let tileable = matches!(options.method, Method::Tv | Method::Lr);
    if !tileable || (width * height <= TILED_ABOVE_PIXELS && whole.total() <= limit) {
        return whole;
    }
    match tile_layout(width, height, channels, grid, k, options, limit) {
        Some(layout) => Estimate {
            psf_grid_bytes,
            restore_bytes: tiled_restore_bytes(width, height, channels, grid, k, options, &layout),
            tiles: Some(layout),
        },
        None => whole,
    }
}

/// Why an estimate is over the limit: the message names the estimate, the limit and what
/// drives it, for the choice `field`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OverBudget {
    /// The choice to change: `grid` when the PSF grid dominates, else `image` (the frame).
    pub field: &'static str,
    pub message: String,
}

fn gb(bytes: u64) -> String {
    format!("{:.2} GB", bytes as f64 / 1e9)
}

/// Checks `estimate` against `limit`; `k` is the kernel size it was made with.
pub fn check(
    estimate: Estimate,
    grid: usize,
    k: usize,
    limit: u64,
) -> std::result::Result<(), OverBudget> {
    let total = estimate.total();
    if total <= limit {
        return Ok(());
    }
    let field = if estimate.psf_grid_bytes >= estimate.restore_bytes {
        "grid"
    } else {
        "image"
    };
    let mut message = format!(
        "needs an estimated {} ({} bytes) of memory, over the limit of {} ({limit} bytes; {MAX_MEMORY_ENV} sets it): ",
        gb(total),
        total,
        gb(limit),
    );
    if field == "grid" {
        message.push_str(&format!(
            "the PSF grid of {grid} x {grid} kernels of {k} x {k} px alone takes {}; choose a smaller grid",
            gb(estimate.psf_grid_bytes)
        ));
    } else {
        message.push_str(&format!(
            "the restoration of the frame takes {}; use a smaller image or a grid method",
            gb(estimate.restore_bytes)
        ));
    }
    Err(OverBudget { field, message })
}

/// The check before any PSD is read: kernels taken as 1 x 1 (the least they can be).
pub fn check_frame(
    width: usize,
    height: usize,
    channels: usize,
    grid: usize,
    restore: Option<&RestoreOptions>,
) -> std::result::Result<(), OverBudget> {
    check(
        estimate(width, height, channels, grid, 1, restore),
        grid,
        1,
        max_memory_bytes(),
    )
}

/// The largest PSF kernel side: a blur longer than this (about 2,000 px either way) is no
/// platform motion a PSD stream can describe, but a wrong calibration scale or a stream from
/// another capture.
pub const MAX_KERNEL: usize = 4097;

/// The check after the motion fit, with the kernel size `k`, before the grid is built: the
/// kernel bound, then the memory estimate.
pub fn check_grid(grid: usize, k: usize) -> Result<()> {
    if k > MAX_KERNEL {
        return Err(Error::input(
            "motion",
            "kernel",
            format!(
                "the fitted motion needs PSF kernels of {k} x {k} pixels, more than the {MAX_KERNEL} x {MAX_KERNEL} allowed: check the calibration's scale and that the stream is this capture's"
            ),
        ));
    }
    check(
        estimate(0, 0, 0, grid, k, None),
        grid,
        k,
        max_memory_bytes(),
    )
    .map_err(|e| Error::input("options", e.field, e.message))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_kernel_over_the_bound_is_refused_naming_it() {
        let e = check_grid(1, MAX_KERNEL + 2).unwrap_err().to_string();
        assert!(
            e.contains("kernel") && e.contains(&MAX_KERNEL.to_string()),
            "{e}"
        );
    }

    #[test]
    fn the_grid_estimate_is_g_g_k_k_4() {
        assert_eq!(psf_grid_bytes(15, 101), 15 * 15 * 101 * 101 * 4);
        assert_eq!(psf_grid_bytes(usize::MAX, usize::MAX), u64::MAX);
    }

    #[test]
    fn over_the_limit_names_the_grid_or_the_image_and_both_numbers() {
        let e = estimate(100, 100, 1, 64, 1001, None);
        let err = check(e, 64, 1001, 1_000_000).unwrap_err();
        assert_eq!(err.field, "grid");
        assert!(
            err.message.contains(&e.total().to_string()),
            "{}",
            err.message
        );
        assert!(err.message.contains("1000000 bytes"), "{}", err.message);
        assert!(err.message.contains("64 x 64 kernels of 1001 x 1001"));
        let r = RestoreOptions::default();
        let e = estimate(20_000, 20_000, 3, 5, 1, Some(&r));
        let err = check(e, 5, 1, 1_000_000_000).unwrap_err();
        assert_eq!(err.field, "image");
        assert!(check(
            estimate(640, 480, 3, 15, 41, Some(&r)),
            15,
            41,
            DEFAULT_MAX_MEMORY_BYTES
        )
        .is_ok());
    }

    #[test]
    fn a_100_mp_frame_is_estimated_in_tiles_under_8_gb_and_accepted() {
        let r = RestoreOptions::default();
        // The scale benchmark's 100 MP gray frame: a 15 x 15 grid of 39 x 39 PSFs.
        let (w, h, g, k) = (10_000, 10_000, 15, 39);
        let whole = restore_bytes(w, h, 1, g, k, &r);
        let e = estimate_within(w, h, 1, g, k, Some(&r), DEFAULT_MAX_MEMORY_BYTES);
        let layout = e.tiles.expect("a 100 MP frame is tiled");
        assert_eq!((layout.tiles_x, layout.tiles_y), (2, 2));
        assert_eq!(
            layout.overlap_px,
            2 * (k / 2) + super::super::tiles::TILE_MARGIN_PX
        );
        let (tw, th) = layout.largest_tile();
        assert!(tw * th <= MAX_TILE_PIXELS, "{tw} x {th}");
        assert_eq!(
            e.restore_bytes,
            tiled_restore_bytes(w, h, 1, g, k, &r, &layout)
        );
        assert!(e.total() < 8_000_000_000, "{}", e.total());
        // Measured: 3.51 GB against 6.95 GB whole (the tile's solver frames, and four frames of
        // the whole frame: the input, the blended estimate, the result and the residual's).
        assert!(
            e.restore_bytes * 5 < whole * 3,
            "{} vs {whole}",
            e.restore_bytes
        );
        // Accepted under the default limit and under 8 GB alike.
        assert!(check(e, g, k, DEFAULT_MAX_MEMORY_BYTES).is_ok());
        let tight = estimate_within(w, h, 1, g, k, Some(&r), 8_000_000_000);
        assert!(tight.tiles.is_some());
        assert!(check(tight, g, k, 8_000_000_000).is_ok());
    }

    #[test]
    fn frames_that_fit_are_estimated_whole() {
        let r = RestoreOptions::default();
        for (w, h, k) in [(512, 512, 157), (4472, 4472, 39), (5472, 3648, 101)] {
            let e = estimate_within(w, h, 3, 15, k, Some(&r), DEFAULT_MAX_MEMORY_BYTES);
            assert_eq!(e.tiles, None, "{w} x {h}");
            assert_eq!(e.restore_bytes, restore_bytes(w, h, 3, 15, k, &r));
        }
        // Over the limit, a frame is tiled where tiles fit, and its estimate is the tiles'.
        let whole = restore_bytes(4472, 4472, 1, 15, 39, &r);
        let e = estimate_within(4472, 4472, 1, 15, 39, Some(&r), whole / 2);
        let layout = e.tiles.expect("tiled under half the whole estimate");
        assert!(layout.tiles_x * layout.tiles_y >= 2);
        assert!(check(e, 15, 39, whole / 2).is_ok());
        // The per-pixel methods are never tiled.
        let pixel = RestoreOptions {
            method: Method::TvPixel,
            ..Default::default()
        };
        let e = estimate_within(10_000, 10_000, 1, 15, 39, Some(&pixel), u64::MAX);
        assert_eq!(e.tiles, None);
    }

    #[test]
    fn pixel_wise_lucy_holds_frames_not_a_kernel_per_pixel() {
        let pixel = RestoreOptions {
            method: Method::LrPixel,
            ..Default::default()
        };
        // The accuracy benchmark's scenes: 512 x 512 with kernels of 157 px, which pixel-wise
        // RL restores in about 150 MB; a kernel per pixel would be 26 GB.
        let bytes = restore_bytes(512, 512, 1, 15, 157, &pixel);
        let frames = (512 + 2 * 157) * (512 + 2 * 157) * 4;
        assert!(bytes >= frames * SOLVER_FRAMES, "{bytes}");
        assert!(bytes < 1_000_000_000, "{bytes}");
    }
}
