//! How well the PSF grid's bilinear interpolation (Eq. 9-11) reproduces the exact PSF between
//! its nodes, and the grid chosen from the blur for a tolerance on that error.
//!
//! The error at a point is half the L1 distance between the interpolated PSF and the PSF
//! rasterised at that point from the same path: the share of the PSF's weight that the
//! interpolation puts in the wrong place (0: exact, 1: none of it where it belongs). It is
//! measured at the test points farthest from the nodes, the cell centres (for a grid of one
//! point per side, the frame's corners, where the single PSF is extrapolated farthest), and
//! reported as its largest and mean value.
//!
//! A grid for a tolerance is chosen by refining a uniform G x G grid from G = 1: measure,
//! and if the largest error is over the tolerance, grow G in proportion to the excess (the
//! error of a thin PSF path falls about linearly with the cell size), at least by one and at
//! most doubling the cells, until the error is within the tolerance or the cap (the largest grid
//! the memory limit allows) is reached, which is then used and said.

use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::grid::PsfGrid;
use super::raster::rasterize_through;
use crate::motion::DwellPoint;
use crate::sensor::RadialDistortion;

/// The interpolation error of one grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InterpolationError {
    /// Grid points per side.
    pub grid: usize,
    /// Largest and mean error over the test points.
    pub max: f64,
    pub mean: f64,
    pub test_points: usize,
}

/// How the grid was chosen, for the report and provenance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GridChoice {
    /// The tolerance asked for; `None`: the grid was fixed (`grid`) and only measured.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tolerance: Option<f64>,
    /// The chosen grid's error.
    pub error: InterpolationError,
    /// Whether the error is within the tolerance (always for a fixed grid).
    pub met: bool,
    /// Every grid measured on the way, in order (the last is the chosen one).
    pub tried: Vec<InterpolationError>,
    /// Wall time of the choice and the measurements, in seconds (reported with the run's
    /// timings, not with the grid: the grid's files do not depend on how fast it was made).
    #[serde(skip)]
    pub seconds: f64,
}

/// The test points of `positions` along one axis of length `len`: the midpoints between
/// consecutive nodes, or both ends for a single node.
fn midpoints(positions: &[f64], len: usize) -> Vec<f64> {
    if positions.len() < 2 {
        return vec![0.0, len.saturating_sub(1) as f64];
    }
    positions.windows(2).map(|p| 0.5 * (p[0] + p[1])).collect()
}

/// The interpolation error of `grid`, whose PSFs were rasterised from `dwell` through `lens`.
pub fn interpolation_error(
    grid: &PsfGrid,
    dwell: &[DwellPoint],
    lens: Option<&RadialDistortion>,
) -> InterpolationError {
    let xs = midpoints(&grid.grid_x, grid.width);
    let ys = midpoints(&grid.grid_y, grid.height);
    let k = grid.k;
    let errors: Vec<f64> = (0..xs.len() * ys.len())
        .into_par_iter()
        .map_init(
            || (vec![0.0f32; k * k], vec![0.0f32; k * k]),
            |(exact, interpolated), i| {
                let p = [xs[i % xs.len()], ys[i / xs.len()]];
                rasterize_through(dwell, lens, p, k, exact);
                grid.interpolated(p[0], p[1], interpolated);
                0.5 * exact
                    .iter()
                    .zip(interpolated.iter())
                    .map(|(a, b)| (a - b).abs() as f64)
                    .sum::<f64>()
            },
        )
        .collect();
    let n = errors.len().max(1);
    InterpolationError {
        grid: grid.gx().max(grid.gy()),
        max: errors.iter().copied().fold(0.0, f64::max),
        mean: errors.iter().sum::<f64>() / n as f64,
        test_points: errors.len(),
    }
}

/// The next grid to try after `g` points per side measured `error` against `tolerance`.
fn next_grid(g: usize, error: f64, tolerance: f64) -> usize {
    let cells = g.saturating_sub(1).max(1) as f64;
    let wanted = (1.0 + cells * error / tolerance).ceil() as usize;
    wanted.clamp(g + 1, (2 * g - 1).max(3))
}

/// A `g` x `g` grid of the path, measured.
fn measured_grid(
    dwell: &[DwellPoint],
    lens: Option<&RadialDistortion>,
    width: usize,
    height: usize,
    g: usize,
) -> (PsfGrid, InterpolationError) {
    let grid = PsfGrid::from_dwell_through(dwell, lens, width, height, g, g);
    let error = interpolation_error(&grid, dwell, lens);
    (grid, error)
}

/// The fixed `g` x `g` grid with its interpolation error measured.
pub fn fixed(
    dwell: &[DwellPoint],
    lens: Option<&RadialDistortion>,
    width: usize,
    height: usize,
    g: usize,
) -> (PsfGrid, GridChoice) {
    let started = Instant::now();
    let grid = PsfGrid::from_dwell_through(dwell, lens, width, height, g, g);
    let mut choice = measured(&grid, dwell, lens);
    choice.seconds = started.elapsed().as_secs_f64();
    (grid, choice)
}

/// The choice of a fixed `grid` of the path (built by the caller): its error measured.
pub fn measured(
    grid: &PsfGrid,
    dwell: &[DwellPoint],
    lens: Option<&RadialDistortion>,
) -> GridChoice {
    let started = Instant::now();
    let error = interpolation_error(grid, dwell, lens);
    GridChoice {
        tolerance: None,
        error,
        met: true,
        tried: vec![error],
        seconds: started.elapsed().as_secs_f64(),
    }
}

/// The coarsest uniform grid (up to `cap` points per side) whose interpolation error is within
/// `tolerance`, refined as the module says; at the cap, the cap's grid with `met` false.
pub fn for_tolerance(
    dwell: &[DwellPoint],
    lens: Option<&RadialDistortion>,
    width: usize,
    height: usize,
    tolerance: f64,
    cap: usize,
) -> (PsfGrid, GridChoice) {
    let started = Instant::now();
    let cap = cap.max(1);
    let mut g = 1;
    let mut tried = Vec::new();
    loop {
        let (grid, error) = measured_grid(dwell, lens, width, height, g);
        tried.push(error);
        let met = error.max <= tolerance;
        if met || g >= cap {
            let choice = GridChoice {
                tolerance: Some(tolerance),
                error,
                met,
                tried,
                seconds: started.elapsed().as_secs_f64(),
            };
            return (grid, choice);
        }
        g = next_grid(g, error.max, tolerance).min(cap);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Affine;

    /// A path of `n` dwell points rotating by `angle` about the frame's centre.
    fn rotation(w: usize, h: usize, angle: f64, n: usize) -> Vec<DwellPoint> {
        let centre = [w as f64 / 2.0, h as f64 / 2.0];
        (0..n)
            .map(|i| {
                let s = i as f64 / (n - 1) as f64;
                DwellPoint {
                    weight: 1.0 / n as f64,
                    transform: Affine::similarity_about(centre, angle * s, 1.0, [2.0 * s, 0.0]),
                }
            })
            .collect()
    }

    #[test]
    fn a_translation_needs_one_psf_and_a_rotation_more_the_faster_it_turns() {
        let (w, h) = (200, 160);
        // The same PSF everywhere: one point, no error.
        let shift = rotation(w, h, 0.0, 40);
        let (grid, choice) = for_tolerance(&shift, None, w, h, 0.01, 64);
        assert_eq!(grid.gx(), 1, "{choice:?}");
        assert!(choice.met && choice.error.max < 1e-6, "{choice:?}");
        // A roll: the tolerance is met, by a finer grid for a faster roll and a tighter
        // tolerance.
        let slow = rotation(w, h, 0.02, 200);
        let fast = rotation(w, h, 0.06, 600);
        let g = |dwell: &[DwellPoint], tol: f64| {
            let (grid, choice) = for_tolerance(dwell, None, w, h, tol, 64);
            assert!(choice.met, "{choice:?}");
            assert!(choice.error.max <= tol, "{choice:?}");
            assert_eq!(choice.error.grid, grid.gx());
            // What was measured on the way did not meet it.
            for e in &choice.tried[..choice.tried.len() - 1] {
                assert!(e.max > tol, "{choice:?}");
            }
            grid.gx()
        };
        let (slow_loose, slow_tight, fast_tight) = (g(&slow, 0.3), g(&slow, 0.1), g(&fast, 0.1));
        assert!(slow_loose > 1, "{slow_loose}");
        assert!(slow_tight > slow_loose, "{slow_tight} vs {slow_loose}");
        assert!(fast_tight > slow_tight, "{fast_tight} vs {slow_tight}");
    }

    #[test]
    fn the_error_falls_as_the_grid_is_refined_and_the_cap_is_said() {
        let (w, h) = (200, 160);
        let dwell = rotation(w, h, 0.05, 400);
        let errors: Vec<f64> = [2, 3, 5, 9, 17]
            .iter()
            .map(|&g| fixed(&dwell, None, w, h, g).1.error.max)
            .collect();
        for pair in errors.windows(2) {
            assert!(pair[1] < pair[0], "{errors:?}");
        }
        // A tolerance no grid under the cap meets: the cap's grid, not met.
        let (grid, choice) = for_tolerance(&dwell, None, w, h, 1e-3, 5);
        assert_eq!(grid.gx(), 5);
        assert!(!choice.met && choice.error.max > 1e-3, "{choice:?}");
        // A fixed grid is measured and counts as met.
        let (_, fixed_choice) = fixed(&dwell, None, w, h, 9);
        assert!(fixed_choice.met && fixed_choice.tolerance.is_none());
        assert_eq!(fixed_choice.error.test_points, 8 * 8);
    }

    #[test]
    fn next_grid_grows_by_at_least_one_and_at_most_doubles_the_cells() {
        assert_eq!(next_grid(1, 10.0, 0.1), 3);
        assert_eq!(next_grid(5, 0.11, 0.1), 6);
        assert_eq!(next_grid(5, 1.0, 0.1), 9);
        assert_eq!(next_grid(9, 0.15, 0.1), 13);
    }
}
