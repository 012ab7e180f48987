//! Criterion benchmarks of the SV blur operator H (Eq. 15) and its adjoint (Eq. 19) on a
//! 512 x 512 frame with a 15 x 15 PSF grid, for 31 x 31 and 101 x 101 PSFs (targets:
//! 15 ms and 60 ms for H), and of H with every pixel's own PSF from the dwell points
//! (`PixelPsf`, Eq. 5) on the 512 x 512 heavy-blur capture of the restoration benchmark; and
//! the crossover between the FFT and direct window convolutions over small kernels, which sets
//! `DIRECT_MAX_K`; and one H + H* pair at full-frame sizes (4 MP and 20 MP, 3:2, 15 x 15 grid,
//! 39 x 39 PSFs, enlarged domain), where the windows no longer fit in cache and the operator
//! convolves them in cache-sized tiles. Run: `cargo bench --bench operator`.

use svdeblur::simulate::fixtures::scenes;

use std::time::Duration;

use criterion::measurement::WallTime;
use criterion::{criterion_group, criterion_main, BenchmarkGroup, Criterion};
use svdeblur::operator::pixel_psf::PIXEL_PSF_DWELL_TOLERANCE_PX;
use svdeblur::operator::{Boundary, ConvPath, LinearOperator, PixelPsf, SvConv};
use svdeblur::psf::grid::grid_positions;
use svdeblur::psf::PsfGrid;

fn grid(size: usize, g: usize, k: usize) -> PsfGrid {
    frame_grid(size, size, g, k)
}

/// A `g` x `g` grid of `k` x `k` box PSFs (each sums to 1) over a `width` x `height` frame.
fn frame_grid(width: usize, height: usize, g: usize, k: usize) -> PsfGrid {
    let v = 1.0 / (k * k) as f32;
    PsfGrid {
        width,
        height,
        grid_x: grid_positions(g, width),
        grid_y: grid_positions(g, height),
        k,
        kernels: vec![v; g * g * k * k],
    }
}

/// Benchmarks `H` as `H_{name}` and, with `adjoint`, `H*` as `Hadj_{name}`.
fn bench_op(
    group: &mut BenchmarkGroup<'_, WallTime>,
    name: &str,
    op: &dyn LinearOperator,
    adjoint: bool,
) {
    let u: Vec<f32> = (0..op.domain_len())
        .map(|i| (i % 97) as f32 / 97.0)
        .collect();
    let mut z = vec![0.0; op.range_len()];
    group.bench_function(format!("H_{name}"), |b| b.iter(|| op.apply(&u, &mut z)));
    if adjoint {
        let mut back = vec![0.0; op.domain_len()];
        group.bench_function(format!("Hadj_{name}"), |b| {
            b.iter(|| op.adjoint(&z, &mut back))
        });
    }
}

fn bench_operator(c: &mut Criterion) {
    let mut group = c.benchmark_group("sv_conv_512_grid15");
    group.sample_size(20);
    for k in [31, 101] {
        let psfs = grid(512, 15, k);
        for boundary in [Boundary::Frame, Boundary::Enlarged] {
            let op = SvConv::new(&psfs, boundary);
            bench_op(&mut group, &format!("k{k}_{boundary:?}"), &op, true);
        }
    }
    group.finish();
}

/// H by either window convolution, enlarged domain, for kernels around the crossover.
fn bench_paths(c: &mut Criterion) {
    let mut group = c.benchmark_group("sv_conv_512_grid15_paths");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    for k in [3, 5, 7, 9, 11, 15, 31] {
        let psfs = grid(512, 15, k);
        for path in [ConvPath::Fft, ConvPath::Direct] {
            let op = SvConv::with_path(&psfs, Boundary::Enlarged, path);
            bench_op(&mut group, &format!("k{k}_{path:?}"), &op, false);
        }
    }
    group.finish();
}

fn bench_pixel_psf(c: &mut Criterion) {
    let s = scenes::scene(512, scenes::HEAVY_512, 0.005, 1);
    // The dwell points pixel-by-pixel RL runs on.
    let dwell = &s
        .measured
        .trajectory
        .dwell_points(512.0, 512.0, PIXEL_PSF_DWELL_TOLERANCE_PX);
    let op = PixelPsf::new(dwell, 512, 512, Boundary::Enlarged);
    let mut group = c.benchmark_group(format!("pixel_psf_512_heavy_{}dwell", dwell.len()));
    group.sample_size(10);
    bench_op(&mut group, "Enlarged", &op, true);
    group.finish();
}

/// One H + H* pair (what a CG iteration of TV costs in operator work) on full frames.
fn bench_full_frame(c: &mut Criterion) {
    let mut group = c.benchmark_group("sv_conv_pair_grid15_k39");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(10));
    for (name, w, h) in [("4MP", 2448, 1632), ("20MP", 5472, 3648)] {
        let op = SvConv::new(&frame_grid(w, h, 15, 39), Boundary::Enlarged);
        eprintln!(
            "{name}: operator holds {:.0} MB",
            op.memory_bytes() as f64 / 1e6
        );
        let u: Vec<f32> = (0..op.domain_len())
            .map(|i| (i % 97) as f32 / 97.0)
            .collect();
        let mut z = vec![0.0; op.range_len()];
        let mut back = vec![0.0; op.domain_len()];
        group.bench_function(format!("pair_{name}"), |b| {
            b.iter(|| {
                op.apply(&u, &mut z);
                op.adjoint(&z, &mut back);
            })
        });
    }
    group.finish();
}

criterion_group!(
    benches,
    bench_operator,
    bench_paths,
    bench_pixel_psf,
    bench_full_frame
);
criterion_main!(benches);
