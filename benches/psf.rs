//! PSF speed: the 15 x 15 grid from a 3 x 30,000-sample stream (target < 100 ms on
//! 2 cores), and a PSF for every pixel of a 512 x 512 frame (the paper's 12 h case; target
//! < 1 min). The motion is a drift with vibration and roll, about 25 px of blur as in the paper.

use criterion::{criterion_group, criterion_main, Criterion};
use rayon::prelude::*;
use svdeblur::geometry::Affine;
use svdeblur::io::formats::Capture;
use svdeblur::pipeline::{compute_psf, Measurements, PsfOptions};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::psf::{kernel_radius, rasterize};
use svdeblur::sensor::calibration::{CalibrationRecord, ImageSize, PsdRecord};
use svdeblur::sensor::Calibration;
use svdeblur::simulate::render::psd_stream;

fn measurements() -> Measurements {
    let features = [[80.0, 90.0], [430.0, 110.0], [250.0, 440.0]];
    let psds = (0..3)
        .map(|i| PsdRecord {
            id: format!("p{i}"),
            pairs: vec![],
            scale_px_per_v: Some(22.0),
            theta_rad: Some(0.01 * i as f64),
            center_px: Some(features[i]),
            ..Default::default()
        })
        .collect();
    let calibration = Calibration::from_record(&CalibrationRecord {
        image: ImageSize {
            width: 512,
            height: 512,
        },
        psds,
        distortion: None,
        extra: Default::default(),
    })
    .unwrap();
    let n = 30_000;
    let t: Vec<f64> = (0..n).map(|j| j as f64 / 15_000.0).collect();
    let maps: Vec<Affine> = t
        .iter()
        .map(|&tj| {
            let s = tj / 2.0;
            Affine::similarity_about(
                [256.0, 256.0],
                0.03 * s + 0.005 * (40.0 * s).sin(),
                1.0,
                [14.0 * s + 2.0 * (25.0 * s).sin(), 6.0 * s],
            )
        })
        .collect();
    let stream = psd_stream(&calibration, &features, &t, &maps, 3.0);
    Measurements {
        stream,
        calibration,
        capture: Capture::default(),
        window_tolerance_s: None,
    }
}

fn bench(c: &mut Criterion) {
    let m = measurements();
    let options = PsfOptions::default();
    let cancel = CancelFlag::new();
    let mut group = c.benchmark_group("psf");
    group.sample_size(20);
    group.bench_function("grid_15x15_from_3x30000_samples", |b| {
        b.iter(|| compute_psf(&m, 512, 512, &options, &NoProgress, &cancel).unwrap())
    });
    let stage = compute_psf(&m, 512, 512, &options, &NoProgress, &cancel).unwrap();
    let k = 2 * kernel_radius(&stage.dwell, 512.0, 512.0) + 1;
    eprintln!(
        "{} dwell points, kernels {k} x {k}, grid memory {} B",
        stage.dwell.len(),
        stage.grid.memory_bytes()
    );
    group.sample_size(10);
    group.bench_function("every_pixel_512x512", |b| {
        b.iter(|| {
            (0..512usize)
                .into_par_iter()
                .map_init(
                    || vec![0.0f32; k * k],
                    |buf, y| {
                        let mut peak = 0.0f32;
                        for x in 0..512 {
                            rasterize(&stage.dwell, [x as f64, y as f64], k, buf);
                            peak = peak.max(buf[k * k / 2]);
                        }
                        peak
                    },
                )
                .reduce(|| 0.0, f32::max)
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
