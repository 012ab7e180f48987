//! Simulated captures for the restoration tests and benchmarks: the astronaut image blurred by
//! exact warp-and-integrate motion (`simulate::render`, independent of the PSF grid), Gaussian
//! noise, the PSD stream a rig would record of the same motion (30,000 samples with 0.001 V
//! electronic noise), and the PSF stages computed from that stream (as a user would) and from
//! the true motion (the reference).

// Each test crate and the benchmark use a different part of this module.
#![allow(dead_code)]

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use svdeblur::geometry::Affine;
use svdeblur::io::formats::Capture;
use svdeblur::io::image::{read_image, Image, ImageLimits, SampleDepth};
use svdeblur::motion::Trajectory;
use svdeblur::pipeline::{self, Measurements, PsfOptions, PsfStage, DWELL_TOLERANCE_PX};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::psf::PsfGrid;
use svdeblur::sensor::calibration::{CalibrationRecord, ImageSize, PsdRecord};
use svdeblur::sensor::{Calibration, PsdStream};
use svdeblur::simulate::render::{psd_stream, warp_integrate, Canvas};

/// How far the platform moves during the exposure.
#[derive(Debug, Clone, Copy)]
pub struct Motion {
    /// Translation amplitude (px).
    pub shift: f64,
    /// Rotation over the exposure (rad) about the frame centre.
    pub angle: f64,
}

/// Blur extents up to about 30 px on a 256 x 256 frame.
pub const MODERATE: Motion = Motion {
    shift: 18.0,
    angle: 0.06,
};
/// Blur extents up to about 55 px on a 256 x 256 frame.
pub const HEAVY: Motion = Motion {
    shift: 34.0,
    angle: 0.11,
};

pub struct Scene {
    pub width: usize,
    pub height: usize,
    /// Sharp frame at exposure start.
    pub truth: Vec<f32>,
    pub blurred: Image,
    /// The simulated PSD stream (with electronic noise) and the PSFs computed from it.
    pub stream: PsdStream,
    pub measured: PsfStage,
    /// PSFs from the true motion.
    pub reference: PsfStage,
}

/// The 512 x 512 astronaut, mirrored by 128 px on each side (768 x 768).
fn canvas_data() -> (usize, Vec<f32>) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/images/astronaut_gray.png"
    );
    let img = read_image(std::path::Path::new(path), &ImageLimits::default()).unwrap();
    let (n, p) = (img.width, 128isize);
    let size = n + 2 * p as usize;
    let mirror = |v: isize| -> usize {
        let n = n as isize;
        (if v < 0 {
            -v - 1
        } else if v >= n {
            2 * n - v - 1
        } else {
            v
        }) as usize
    };
    let mut data = Vec::with_capacity(size * size);
    for y in 0..size as isize {
        for x in 0..size as isize {
            data.push(img.channels[0][mirror(y - p) * n + mirror(x - p)]);
        }
    }
    (size, data)
}

/// Motion at time `s` in [0, 1] (identity at exposure start): a curved, shaky path plus a
/// rotation about the frame centre.
fn motion_at(m: Motion, s: f64, centre: [f64; 2]) -> Affine {
    let tau = std::f64::consts::TAU;
    let shift = [
        m.shift * (s + 0.15 * (tau * 1.5 * s).sin()),
        m.shift * (0.6 * s * s - 0.25 * (tau * s).sin()),
    ];
    Affine::similarity_about(
        centre,
        m.angle * (s + 0.1 * (tau * 2.0 * s).sin()),
        1.0,
        shift,
    )
}

pub fn calibration(width: usize, height: usize) -> Calibration {
    let feats = features(width, height);
    let record = CalibrationRecord {
        image: ImageSize {
            width: width as u32,
            height: height as u32,
        },
        psds: feats
            .iter()
            .enumerate()
            .map(|(i, &f)| PsdRecord {
                id: format!("psd{i}"),
                pairs: vec![],
                scale_px_per_v: Some(20.0),
                theta_rad: Some(0.05 * i as f64),
                center_px: Some(f),
                l_mm: None,
                sum_valid_v: None,
                range_v: None,
            })
            .collect(),
    };
    Calibration::from_record(&record).unwrap()
}

fn features(width: usize, height: usize) -> Vec<[f64; 2]> {
    let (w, h) = (width as f64, height as f64);
    vec![[0.2 * w, 0.25 * h], [0.8 * w, 0.3 * h], [0.45 * w, 0.8 * h]]
}

/// A `size` x `size` capture with motion `m` and Gaussian noise `sigma`.
pub fn scene(size: usize, m: Motion, sigma: f64, seed: u64) -> Scene {
    let (csize, data) = canvas_data();
    let canvas = Canvas {
        width: csize,
        height: csize,
        margin: (csize - size) / 2,
        data,
    };
    let centre = [(size - 1) as f64 / 2.0; 2];
    let n = 600;
    let t: Vec<f64> = (0..n).map(|j| j as f64 / (n - 1) as f64).collect();
    let transforms: Vec<Affine> = t.iter().map(|&s| motion_at(m, s, centre)).collect();
    let mut blurred = warp_integrate(&canvas, &transforms, size, size);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, sigma).unwrap();
    blurred
        .iter_mut()
        .for_each(|v| *v += noise.sample(&mut rng) as f32);
    let cal = calibration(size, size);
    let ts: Vec<f64> = (0..=30_000).map(|j| j as f64 / 30_000.0).collect();
    let stream_maps: Vec<Affine> = ts.iter().map(|&s| motion_at(m, s, centre)).collect();
    let mut stream = psd_stream(&cal, &features(size, size), &ts, &stream_maps, 3.0);
    let psd_noise = Normal::new(0.0, 0.001).unwrap();
    for ch in &mut stream.channels {
        ch.x.iter_mut()
            .chain(ch.y.iter_mut())
            .for_each(|v| *v += psd_noise.sample(&mut rng));
    }
    let measurements = Measurements {
        stream: stream.clone(),
        calibration: cal,
        capture: Capture::default(),
    };
    let measured = pipeline::compute_psf(
        &measurements,
        size,
        size,
        &PsfOptions::default(),
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap();
    let trajectory = Trajectory::from_transforms(t, transforms);
    let dwell = trajectory.dwell_points(size as f64, size as f64, DWELL_TOLERANCE_PX);
    let g = pipeline::DEFAULT_GRID;
    let grid = PsfGrid::from_dwell(&dwell, size, size, g, g);
    let reference = PsfStage {
        trajectory,
        dwell,
        grid,
        seconds: 0.0,
    };
    Scene {
        width: size,
        height: size,
        truth: canvas.frame(size, size),
        blurred: Image::gray(size, size, blurred, SampleDepth::U16),
        stream,
        measured,
        reference,
    }
}

/// Writes the scene as a user's files into `dir`: `blurred.png` (16-bit), `cal.json`, `psd.csv`.
pub fn write_capture_files(scene: &Scene, dir: &std::path::Path) {
    svdeblur::io::image::write_image(&scene.blurred, &dir.join("blurred.png"), SampleDepth::U16)
        .unwrap();
    std::fs::write(
        dir.join("cal.json"),
        svdeblur::io::formats::calibration_to_json(&calibration(scene.width, scene.height)),
    )
    .unwrap();
    svdeblur::io::formats::write_psd_csv(
        &scene.stream,
        std::fs::File::create(dir.join("psd.csv")).unwrap(),
    )
    .unwrap();
}

/// RMSE against the truth over the interior (10 % margin on each side).
pub fn interior_rmse(scene: &Scene, img: &[f32]) -> f64 {
    band_rmse(scene, img, true)
}

/// RMSE against the truth over the frame's outer band (the 10 % margin the interior leaves).
pub fn edge_rmse(scene: &Scene, img: &[f32]) -> f64 {
    band_rmse(scene, img, false)
}

fn band_rmse(scene: &Scene, img: &[f32], interior: bool) -> f64 {
    let (w, h) = (scene.width, scene.height);
    let (mx, my) = (w / 10, h / 10);
    let mut acc = 0.0;
    let mut n = 0usize;
    for y in 0..h {
        for x in 0..w {
            let inside = (mx..w - mx).contains(&x) && (my..h - my).contains(&y);
            if inside == interior {
                let d = (img[y * w + x] - scene.truth[y * w + x]) as f64;
                acc += d * d;
                n += 1;
            }
        }
    }
    (acc / n as f64).sqrt()
}

/// Blur extents up to about 55 px on a 512 x 512 frame (the rotation reaches farther out).
pub const HEAVY_512: Motion = Motion {
    shift: 36.0,
    angle: 0.07,
};
