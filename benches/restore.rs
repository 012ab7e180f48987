//! Whole-restoration benchmark: a 512 x 512 capture with blur extents up to about
//! 55 px (exact warp-and-integrate blur, noise 0.005, PSFs from the simulated PSD stream),
//! restored by TV, grid RL (30 iterations) and pixel-wise RL (every pixel's own PSF, and Fig.
//! 11's neighbourhoods of 8 x 8 blocks); prints median wall times, the quality ratio, peak
//! memory (VmHWM), and how an operator pair and its memory grow for 1, 4 and 16 MP frames.
//! Run: `cargo bench --bench restore` (add `-- --skip-pixel` to skip pixel-wise RL).

use svdeblur::simulate::fixtures::scenes;

use std::time::Instant;

use scenes::{interior_rmse, scene, HEAVY_512};
use svdeblur::operator::pixel_psf::PIXEL_PSF_DWELL_TOLERANCE_PX;
use svdeblur::operator::{Boundary, LinearOperator, SvConv};
use svdeblur::pipeline::{restore, Method, RestoreOptions};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::psf::grid::grid_positions;
use svdeblur::psf::PsfGrid;

fn peak_rss_mb() -> f64 {
    svdeblur::accuracy::metrics::PeakMemory::peak_bytes()
        .map_or(f64::NAN, |b| b as f64 / 1_048_576.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let skip_pixel = std::env::args().any(|a| a == "--skip-pixel");
    println!(
        "threads: {}, frame 512 x 512, grid 15 x 15",
        rayon::current_num_threads()
    );
    let s = scene(512, HEAVY_512, 0.005, 1);
    let summary = s.measured.summary();
    println!(
        "max blur extent {:.1} px, kernels {k} x {k}, PSF memory {:.1} MB, {} dwell points \
         ({} at the {PIXEL_PSF_DWELL_TOLERANCE_PX} px of the per-pixel operator)",
        summary.max_extent_px,
        summary.memory_bytes as f64 / 1e6,
        s.measured.dwell.len(),
        s.measured
            .trajectory
            .dwell_points(512.0, 512.0, PIXEL_PSF_DWELL_TOLERANCE_PX)
            .len(),
        k = summary.k
    );
    let blurred = interior_rmse(&s, &s.blurred.channels[0]);
    // (method, tile, runs)
    let mut methods = vec![(Method::Tv, 1, 3), (Method::Lr, 1, 3)];
    if !skip_pixel {
        methods.extend([(Method::LrPixel, 1, 3), (Method::LrPixel, 8, 1)]);
    }
    for (method, tile, runs) in methods {
        let options = RestoreOptions {
            method,
            tile,
            ..RestoreOptions::default()
        };
        let mut times = Vec::new();
        let mut last = None;
        for _ in 0..runs {
            let t = Instant::now();
            let r = restore(
                &s.blurred,
                &s.measured,
                &options,
                &NoProgress,
                &CancelFlag::new(),
            )
            .expect("restoration");
            times.push(t.elapsed().as_secs_f64());
            last = Some(r);
        }
        let r = last.expect("at least one run");
        let name = match method {
            Method::LrPixel if tile > 1 => format!("lr-pixel, blocks of {tile} x {tile}"),
            _ => method.as_str().to_string(),
        };
        println!(
            "{name}: median {:.2} s over {runs}, ratio {:.3}, iterations {}, operator pairs {}, \
             peak RSS so far {:.0} MB",
            median(times),
            interior_rmse(&s, &r.image.channels[0]) / blurred,
            r.report.iterations,
            r.report.operator_pairs,
            peak_rss_mb()
        );
    }
    for size in [1024, 2048, 4096] {
        let k = summary.k;
        let grid = PsfGrid {
            width: size,
            height: size,
            grid_x: grid_positions(15, size),
            grid_y: grid_positions(15, size),
            k,
            kernels: vec![1.0 / (k * k) as f32; 225 * k * k],
        };
        let t = Instant::now();
        let op = SvConv::new(&grid, Boundary::Enlarged);
        let build = t.elapsed().as_secs_f64();
        let u = vec![0.5f32; op.domain_len()];
        let mut z = vec![0.0; op.range_len()];
        let mut back = vec![0.0; op.domain_len()];
        let pair = median(
            (0..3)
                .map(|_| {
                    let t = Instant::now();
                    op.apply(&u, &mut z);
                    op.adjoint(&z, &mut back);
                    t.elapsed().as_secs_f64()
                })
                .collect(),
        );
        println!(
            "{:.0} MP: operator build {build:.2} s, H + H* pair {:.3} s, operator memory {:.0} MB, \
             peak RSS so far {:.0} MB",
            (size * size) as f64 / 1e6,
            pair,
            op.memory_bytes() as f64 / 1e6,
            peak_rss_mb()
        );
    }
}
