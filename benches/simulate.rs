//! Simulator speed: a 512 x 512 scene integrated over 1,000 time steps with the PSD stream at
//! the full 15 kHz over 2 s (target: at most 5 s on the 2-core machine).

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion};
use svdeblur::simulate::{simulate, LoadedScene};

fn bench_simulate(c: &mut Criterion) {
    let scenes = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenes");
    let mut loaded = LoadedScene::load(&scenes.join("natural_image.toml")).expect("example scene");
    loaded.scene.time_steps = 1000;
    let mut group = c.benchmark_group("simulate");
    group.sample_size(10);
    group.bench_function("512x512_1000_steps", |b| {
        b.iter(|| simulate(&loaded).expect("simulates"))
    });
    group.finish();
}

criterion_group!(benches, bench_simulate);
criterion_main!(benches);
