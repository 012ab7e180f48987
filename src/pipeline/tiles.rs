//! Restoring a frame in overlapping tiles, for frames whose restoration as one piece would need
//! more memory than a run should hold: the solver's frames (estimate, gradients, CG vectors,
//! weights) grow with the frame, so a 100 MP frame restored whole peaks near 9.5 GB.
//!
//! The frame is cut into a grid of cores; each tile is its core grown by
//! [`TileLayout::overlap_px`] (the PSF radius plus a measured margin, [`TILE_MARGIN_PX`]) on
//! every side that has a neighbour, and is restored
//! as a frame of its own, one tile after another: the operator of a tile is built from the whole
//! frame's PSF grid, its kernels unchanged and only the grid nodes whose bilinear weights reach
//! the tile's domain kept ([`Tile::grid`]), so every pixel's PSF is the one the whole frame
//! interpolates; the TV weight and smoothing come from the whole frame's noise estimate and
//! range. Each tile's estimate is written into the frame's with a weight that is 1 over its core
//! and fades linearly to 0 across [`TileLayout::fade_px`] centred on each cut, so the weights of
//! neighbouring tiles sum to 1 and the light a tile's cut edge leaves unexplained (its
//! boundary's error, largest within the PSF radius of the cut) gets no weight.
//!
//! Which frames are tiled and how finely is the memory budget's choice
//! ([`budget::estimate_within`](super::budget::estimate_within)): above
//! [`TILED_ABOVE_PIXELS`], or when the whole-frame estimate is over the limit.

use std::time::Instant;

use serde::Serialize;

use super::{
    assemble, dispatch, model_psf_error, psf_timings, score_residual, solve, validate,
    ChannelResult, Model, ModelKind, Parameters, Restoration, RestoreOptions, SolveWork, Solver,
    StageTiming,
};
use crate::io::image::Image;
use crate::operator::{Domain, Planner, SvConv};
use crate::progress::{CancelFlag, Progress, SubProgress};
use crate::psf::PsfGrid;
use crate::restore::tv::{MeanPsfCirculant, StepPreconditioner};
use crate::restore::{self, Solution, TvStop};
use crate::{Error, Result};

use super::PsfStage;

/// Frame pixels a tile reaches past its core beyond twice the PSF radius. A tile's cut edge,
/// whose outside light the tile's data cannot hold, disturbs its estimate most within the PSF
/// radius of the cut, and the truncated CG solves carry that inward; the overlap is
/// `2 r + TILE_MARGIN_PX` and the cross-fade `r + TILE_MARGIN_PX` wide, so a tile's weight is 0
/// within `1.5 r + 16` px of its cut edge. Measured on 512 x 512 scenes in 2 x 2 tiles, the RMSE
/// against the truth within 8 px of the cuts relative to the whole-frame restoration's there:
/// heavy blur (k = 113) 1.052 at an overlap of `r + 32`, 1.039 at `r + 64`, 1.036 at
/// `2 r + 32`, 1.009 at `3 r`; moderate blur (k = 71) 1.023 at `r + 32`, 1.005 at `2 r + 32`.
/// On large frames the overlap is a small share of a tile (at 100 MP with k = 39, 70 px on
/// cores of 5,000).
pub const TILE_MARGIN_PX: usize = 32;

/// The largest tile, in frame pixels with its overlap. 30 MP: the whole-frame path's measured
/// peak at 20 MP gray is 1.19 GB, so a tile of this size stays near 2 GB, an eighth of the
/// default limit, and frames up to this size (20 MP among them) keep the whole-frame path.
pub const MAX_TILE_PIXELS: usize = 30_000_000;

/// Frames with more pixels than this are restored in tiles even when the whole-frame estimate
/// is within the limit: the tiles then hold the peak to about the tile's own plus a few frames
/// (a 100 MP gray frame restored whole peaks at 9.5 GB, over the 8 GB a machine of 16 GB can
/// give one run beside the rest).
pub const TILED_ABOVE_PIXELS: usize = MAX_TILE_PIXELS;

/// How a frame is cut into tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct TileLayout {
    /// Frame size.
    pub width: usize,
    pub height: usize,
    /// Tiles across and down.
    pub tiles_x: usize,
    pub tiles_y: usize,
    /// Frame pixels each tile reaches past its core on every side with a neighbour.
    pub overlap_px: usize,
    /// Width of the linear cross-fade centred on each cut between cores.
    pub fade_px: usize,
}

/// One tile: its core and the frame pixels it restores (the core grown by the overlap, clipped
/// to the frame), `[x0, x1) x [y0, y1)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tile {
    pub core_x: (usize, usize),
    pub core_y: (usize, usize),
    pub x0: usize,
    pub x1: usize,
    pub y0: usize,
    pub y1: usize,
}

/// The cuts of `len` into `n` cores: `n + 1` boundaries.
fn cuts(len: usize, n: usize) -> Vec<usize> {
    (0..=n).map(|i| i * len / n).collect()
}

impl TileLayout {
    /// `tiles_x` x `tiles_y` tiles of a `width` x `height` frame for PSFs of radius `radius`:
    /// the overlap is `2 radius + TILE_MARGIN_PX`, the cross-fade `radius + TILE_MARGIN_PX`
    /// ([`TILE_MARGIN_PX`]).
    pub fn new(width: usize, height: usize, tiles_x: usize, tiles_y: usize, radius: usize) -> Self {
        TileLayout {
            width,
            height,
            tiles_x: tiles_x.max(1),
            tiles_y: tiles_y.max(1),
            overlap_px: 2 * radius + TILE_MARGIN_PX,
            fade_px: radius + TILE_MARGIN_PX,
        }
    }

    /// The tiles, row by row.
    pub fn tiles(&self) -> Vec<Tile> {
        let (cx, cy) = (
            cuts(self.width, self.tiles_x),
            cuts(self.height, self.tiles_y),
        );
        let ov = self.overlap_px;
        let mut out = Vec::with_capacity(self.tiles_x * self.tiles_y);
        for y in cy.windows(2) {
            for x in cx.windows(2) {
                out.push(Tile {
                    core_x: (x[0], x[1]),
                    core_y: (y[0], y[1]),
                    x0: x[0].saturating_sub(ov),
                    x1: (x[1] + ov).min(self.width),
                    y0: y[0].saturating_sub(ov),
                    y1: (y[1] + ov).min(self.height),
                });
            }
        }
        out
    }

    /// The largest tile's width and height (frame pixels with the overlap).
    pub fn largest_tile(&self) -> (usize, usize) {
        let widest = |len: usize, n: usize| {
            cuts(len, n)
                .windows(2)
                .map(|c| (c[1] + self.overlap_px).min(len) - c[0].saturating_sub(self.overlap_px))
                .max()
                .unwrap_or(0)
        };
        (
            widest(self.width, self.tiles_x),
            widest(self.height, self.tiles_y),
        )
    }

    /// The smallest core side.
    pub fn smallest_core(&self) -> usize {
        (self.width / self.tiles_x).min(self.height / self.tiles_y)
    }

    /// Whether the layout is one tile (the whole frame).
    pub fn is_whole(&self) -> bool {
        self.tiles_x * self.tiles_y == 1
    }
}

/// The weight of a tile of core `[a, b)` at frame coordinate `v` along one axis: 1 over the
/// core, a linear ramp of width `fade` centred on each cut with a neighbour (`a > 0`,
/// `b < len`), 0 beyond. The ramps of two neighbours sum to 1 at every pixel.
fn axis_weight(v: isize, (a, b): (usize, usize), len: usize, fade: usize) -> f64 {
    let ramp = |cut: usize| -> f64 {
        if fade == 0 {
            return f64::from(v >= cut as isize);
        }
        ((v as f64 + 0.5 - (cut as f64 - fade as f64 / 2.0)) / fade as f64).clamp(0.0, 1.0)
    };
    let rise = if a == 0 { 1.0 } else { ramp(a) };
    let fall = if b >= len { 1.0 } else { 1.0 - ramp(b) };
    rise * fall
}

/// The grid nodes along one axis whose weights reach the domain span `[lo, hi]` (frame
/// coordinates): from the last node at or before `lo` to the first at or after `hi`, so the
/// bilinear weights over the span are the whole grid's.
fn node_range(nodes: &[f64], lo: f64, hi: f64) -> std::ops::RangeInclusive<usize> {
    let first = nodes.iter().rposition(|&n| n <= lo).unwrap_or(0);
    let last = nodes
        .iter()
        .position(|&n| n >= hi)
        .unwrap_or(nodes.len() - 1);
    first..=last.max(first)
}

impl Tile {
    pub fn width(&self) -> usize {
        self.x1 - self.x0
    }

    pub fn height(&self) -> usize {
        self.y1 - self.y0
    }

    /// The tile's PSF grid from the whole frame's: the nodes whose weights reach the tile's
    /// domain (the tile grown by `pad`), at their positions relative to the tile, with their
    /// kernels unchanged.
    pub fn grid(&self, grid: &PsfGrid, pad: usize) -> PsfGrid {
        let span = |v0: usize, v1: usize| (v0 as f64 - pad as f64, (v1 - 1 + pad) as f64);
        let (ax, bx) = span(self.x0, self.x1);
        let (ay, by) = span(self.y0, self.y1);
        let rx = node_range(&grid.grid_x, ax, bx);
        let ry = node_range(&grid.grid_y, ay, by);
        let k = grid.k;
        let mut kernels = Vec::with_capacity(rx.clone().count() * ry.clone().count() * k * k);
        for iy in ry.clone() {
            for ix in rx.clone() {
                kernels.extend_from_slice(grid.kernel(iy, ix));
            }
        }
        PsfGrid {
            width: self.width(),
            height: self.height(),
            grid_x: rx.map(|i| grid.grid_x[i] - self.x0 as f64).collect(),
            grid_y: ry.map(|i| grid.grid_y[i] - self.y0 as f64).collect(),
            k,
            kernels,
        }
    }

    /// The tile's pixels of a `width`-wide frame plane.
    pub fn crop(&self, plane: &[f32], width: usize) -> Vec<f32> {
        (self.y0..self.y1)
            .flat_map(|y| {
                plane[y * width + self.x0..y * width + self.x1]
                    .iter()
                    .copied()
            })
            .collect()
    }

    /// Adds the tile's estimate `u` (on its domain, the tile grown by `pad`) times its weights
    /// into `out`, the frame's estimate on the frame's domain (the frame grown by `pad`).
    fn blend(&self, layout: &TileLayout, pad: usize, u: &[f32], out: &mut [f32]) {
        let (tw, th) = (self.width() + 2 * pad, self.height() + 2 * pad);
        let dw = layout.width + 2 * pad;
        let weights = |v0: usize, n: usize, core: (usize, usize), len: usize| -> Vec<f32> {
            (0..n)
                .map(|i| {
                    let v = (v0 + i) as isize - pad as isize;
                    axis_weight(v, core, len, layout.fade_px) as f32
                })
                .collect()
        };
        let wx = weights(self.x0, tw, self.core_x, layout.width);
        let wy = weights(self.y0, th, self.core_y, layout.height);
        for (j, &wyj) in wy.iter().enumerate() {
            if wyj == 0.0 {
                continue;
            }
            let dst = &mut out[(self.y0 + j) * dw + self.x0..][..tw];
            for ((d, &s), &wxi) in dst.iter_mut().zip(&u[j * tw..(j + 1) * tw]).zip(&wx) {
                *d += wyj * wxi * s;
            }
        }
    }
}

/// Restores `image` in the tiles of `layout`, one after another, as the module describes: what
/// [`restore`](super::restore) does for a frame the budget tiles, callable with any layout (a
/// test compares it with the whole-frame restoration). Over the PSF grid only (`tv`, `lr`).
pub fn restore_tiled(
    image: &Image,
    stage: &PsfStage,
    options: &RestoreOptions,
    layout: TileLayout,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Restoration> {
    let (kind, solver) = dispatch(options);
    validate(image, stage, options, solver)?;
    if kind != ModelKind::Grid || !matches!(solver, Solver::Tv | Solver::Lucy) {
        return Err(Error::input(
            "options",
            "method",
            format!(
                "{} cannot restore in tiles: only tv and lr, over the PSF grid, do",
                options.method.as_str()
            ),
        ));
    }
    if (layout.width, layout.height) != (image.width, image.height) {
        return Err(Error::input(
            "options",
            "tiles",
            "the tile layout is for another frame size",
        ));
    }
    if layout.fade_px.div_ceil(2) > layout.overlap_px
        || layout.fade_px.div_ceil(2) > layout.smallest_core() / 2
    {
        return Err(Error::input(
            "options",
            "tiles",
            "the cross-fade must lie within the overlap and within half a core",
        ));
    }
    run(image, stage, options, solver, layout, progress, cancel)
}

/// [`restore_tiled`] after the checks.
pub(super) fn run(
    image: &Image,
    stage: &PsfStage,
    options: &RestoreOptions,
    solver: Solver,
    layout: TileLayout,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Restoration> {
    let grid = &stage.grid;
    let (w, h, nch) = (image.width, image.height, image.channels.len());
    let frame = Domain::new(w, h, options.boundary, grid.radius());
    let (pad, (dw, dh)) = (frame.pad, frame.size());
    let mut timings = psf_timings(stage);
    // The solver's parameters of each channel from the whole frame: one weight for all tiles.
    let started = Instant::now();
    let parameters: Vec<(f64, Parameters)> = image
        .channels
        .iter()
        .map(|z| {
            let sigma = restore::noise_sigma(z, w, h);
            let psf_error = model_psf_error(options, stage);
            (sigma, Parameters::of(solver, z, sigma, psf_error, options))
        })
        .collect();
    let mut solving = started.elapsed();
    let mut building = std::time::Duration::ZERO;
    let mut planes = vec![vec![0.0f32; dw * dh]; nch];
    let mut totals = vec![Solution::default(); nch];
    let mut operator_bytes = 0;
    let mut planner = Planner::default();
    let mut work = SolveWork::default();
    let tiles = layout.tiles();
    let steps = (tiles.len() * nch) as f64;
    progress.update(0.0, "operator");
    for (t, tile) in tiles.iter().enumerate() {
        cancel.check()?;
        let started = Instant::now();
        let model = Model::Grid(SvConv::new_in(
            &tile.grid(grid, pad),
            options.boundary,
            &mut planner,
        ));
        // The preconditioner's mean PSF is the whole grid's, as on the whole frame.
        let mut preconditioner = (solver == Solver::Tv && options.precondition)
            .then(|| MeanPsfCirculant::new(grid, model.domain()));
        operator_bytes = operator_bytes.max(model.memory_bytes());
        building += started.elapsed();
        for (c, plane) in image.channels.iter().enumerate() {
            let sub = SubProgress {
                parent: progress,
                start: (t * nch + c) as f64 / steps,
                span: 1.0 / steps,
            };
            let started = Instant::now();
            let z = tile.crop(plane, w);
            let pre = preconditioner
                .as_mut()
                .map(|p| p as &mut dyn StepPreconditioner);
            let solution = solve(
                &mut work,
                &model,
                &parameters[c].1,
                stage,
                &z,
                pre,
                &sub,
                cancel,
            )?;
            restore::check_finite(&solution.u, "restoration")?;
            tile.blend(&layout, pad, &solution.u, &mut planes[c]);
            let total = &mut totals[c];
            total.iterations = total.iterations.max(solution.iterations);
            total.inner_iterations += solution.inner_iterations;
            total.operator_pairs += solution.operator_pairs;
            total.operator_seconds += solution.operator_seconds;
            if solution.rel_change.is_finite() {
                total.rel_change = total.rel_change.max(solution.rel_change);
            }
            total.cg_residual = match (total.cg_residual, solution.cg_residual) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            };
            total.prior_weight = solution.prior_weight.or(total.prior_weight);
            // A tile stopped by roughening says so for the channel; else the last tile's stop.
            if total.stop != Some(TvStop::Roughening) {
                total.stop = solution.stop;
            }
            total.smoothing = match (total.smoothing, solution.smoothing) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            };
            solving += started.elapsed();
        }
    }
    // The whole frame's operator scores the residual of the blended estimate, as on the
    // whole-frame path, in work of its own: the tiles' frames are freed first.
    work = SolveWork::default();
    let started = Instant::now();
    let model = Model::build(ModelKind::Grid, stage, options.boundary);
    building += started.elapsed();
    timings.push(StageTiming {
        stage: "operator".into(),
        seconds: building.as_secs_f64(),
    });
    timings.push(StageTiming {
        stage: options.method.as_str().to_string(),
        seconds: solving.as_secs_f64(),
    });
    let channels = planes
        .into_iter()
        .zip(totals)
        .zip(parameters)
        .zip(&image.channels)
        .map(|(((u, total), (noise_sigma, parameters)), z)| {
            let residual = score_residual(&mut work, &model, &u, z);
            ChannelResult {
                noise_sigma,
                lambda: parameters.lambda(),
                solution: Solution { u, ..total },
                residual,
            }
        })
        .collect();
    drop(work);
    progress.update(1.0, "done");
    let mut restoration = assemble(image, stage, options, solver, &model, channels, timings);
    restoration.report.operator_memory_bytes =
        operator_bytes.max(restoration.report.operator_memory_bytes);
    restoration.report.tiles = Some(layout);
    Ok(restoration)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_weights_of_neighbouring_tiles_sum_to_one_and_cover_the_frame_domain() {
        let layout = TileLayout::new(301, 203, 3, 2, 7);
        let pad = 7;
        let (dw, dh) = (301 + 2 * pad, 203 + 2 * pad);
        let mut sum = vec![0.0f32; dw * dh];
        for tile in layout.tiles() {
            let ones = vec![1.0f32; (tile.width() + 2 * pad) * (tile.height() + 2 * pad)];
            tile.blend(&layout, pad, &ones, &mut sum);
        }
        let worst = sum.iter().map(|v| (v - 1.0).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "{worst}");
        // The cross-fade is inside the overlap: a tile's weight is 0 at its own edge.
        let t = layout.tiles()[0];
        assert_eq!(
            axis_weight(t.x1 as isize - 1, t.core_x, 301, layout.fade_px),
            0.0
        );
        let inside = t.core_x.1 as isize - (layout.fade_px / 2 + 1) as isize;
        assert_eq!(axis_weight(inside, t.core_x, 301, layout.fade_px), 1.0);
        assert!(axis_weight(inside + 2, t.core_x, 301, layout.fade_px) < 1.0);
    }

    #[test]
    fn a_tiles_grid_keeps_the_kernels_and_the_bilinear_weights_of_the_frame() {
        let (w, h, k) = (400, 300, 9);
        let n = 5 * 4;
        let kernels: Vec<f32> = (0..n * k * k).map(|i| (i / (k * k)) as f32).collect();
        let grid = PsfGrid {
            width: w,
            height: h,
            grid_x: crate::psf::grid::grid_positions(5, w),
            grid_y: crate::psf::grid::grid_positions(4, h),
            k,
            kernels,
        };
        let layout = TileLayout::new(w, h, 2, 2, k / 2);
        let pad = k / 2;
        for tile in layout.tiles() {
            let sub = tile.grid(&grid, pad);
            // Every pixel of the tile's domain gets the whole grid's weights of the same nodes.
            for y in [0isize, 37, tile.height() as isize - 1, -(pad as isize)] {
                for x in [0isize, 51, tile.width() as isize + pad as isize - 1] {
                    let (fx, fy) = ((tile.x0 as isize + x) as f64, (tile.y0 as isize + y) as f64);
                    let mut a = vec![0.0f32; k * k];
                    let mut b = vec![0.0f32; k * k];
                    grid.interpolated(fx, fy, &mut a);
                    sub.interpolated(x as f64, y as f64, &mut b);
                    // The kernels are constant planes of their node's index: equal blends
                    // mean equal nodes and weights.
                    assert!((a[0] - b[0]).abs() < 1e-4, "tile {tile:?} at ({x}, {y})");
                }
            }
        }
    }
}
