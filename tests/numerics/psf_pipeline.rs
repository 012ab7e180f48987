//! The PSD -> motion -> PSF pipeline on known motions: straight lines from translation, arcs
//! from rotation, normalised finite PSFs through invalid bursts, and the drift of the direct
//! and recursive compositions under PSD noise.

use svdeblur::simulate::fixtures::rig;

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use svdeblur::geometry::Affine;
use svdeblur::io::formats::Capture;
use svdeblur::motion::{Composition, MotionModel, Trajectory};
use svdeblur::pipeline::{compute_psf, Measurements, PsfOptions};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::psf::PsfGrid;

fn grid_for(
    r: &rig::Rig,
    stream: svdeblur::sensor::PsdStream,
    options: PsfOptions,
) -> (PsfGrid, svdeblur::motion::MotionReport) {
    let m = Measurements {
        stream,
        calibration: r.calibration.clone(),
        capture: Capture::default(),
        window_tolerance_s: None,
    };
    let stage = compute_psf(
        &m,
        r.width,
        r.height,
        &options,
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap();
    (stage.grid, stage.trajectory.report)
}

#[test]
fn pure_translation_gives_a_straight_line_of_the_right_length_and_direction() {
    let r = rig::rig(256, 192);
    let (dx, dy) = (30.0, -12.0);
    let (stream, _) = r.stream(0.5, 4000.0, |s| Affine::translation(dx * s, dy * s));
    let (grid, report) = grid_for(
        &r,
        stream,
        PsfOptions {
            grid: 5,
            ..Default::default()
        },
    );
    rig::assert_normalised(&grid);
    assert_eq!(
        report.fits.get(&svdeblur::motion::FitKind::Affine),
        Some(&report.instants)
    );
    let len = dx.hypot(dy);
    for iy in 0..grid.gy() {
        for ix in 0..grid.gx() {
            let (c, cov) = rig::moments(grid.kernel(iy, ix), grid.k);
            // Uniform motion: centroid at half the shift, variance L^2/12 along, ~0 across.
            assert!(
                (c[0] - dx / 2.0).abs() < 0.2 && (c[1] - dy / 2.0).abs() < 0.2,
                "centroid {c:?}"
            );
            let (ux, uy) = (dx / len, dy / len);
            let along = ux * ux * cov[0][0] + 2.0 * ux * uy * cov[0][1] + uy * uy * cov[1][1];
            let across = uy * uy * cov[0][0] - 2.0 * ux * uy * cov[0][1] + ux * ux * cov[1][1];
            let measured_len = (12.0 * along).sqrt();
            assert!(
                (measured_len - len).abs() < 0.05 * len,
                "length {measured_len} vs {len}"
            );
            assert!(across < 0.25, "spread across the line {across}");
        }
    }
}

#[test]
fn rotation_about_the_centre_gives_arcs_growing_with_the_radius() {
    let r = rig::rig(256, 256);
    let centre = [127.5, 127.5];
    let angle = 0.15;
    let (stream, _) = r.stream(0.5, 4000.0, |s| {
        Affine::similarity_about(centre, angle * s, 1.0, [0.0, 0.0])
    });
    let (grid, _) = grid_for(
        &r,
        stream,
        PsfOptions {
            grid: 5,
            ..Default::default()
        },
    );
    rig::assert_normalised(&grid);
    let mut by_radius = Vec::new();
    for iy in 0..grid.gy() {
        for ix in 0..grid.gx() {
            let (gx, gy) = (grid.grid_x[ix], grid.grid_y[iy]);
            let radius = (gx - centre[0]).hypot(gy - centre[1]);
            let (c, cov) = rig::moments(grid.kernel(iy, ix), grid.k);
            let length = (12.0 * (cov[0][0] + cov[1][1])).sqrt();
            let arc = radius * angle;
            // A short arc is nearly straight: length from the second moment within 10 % (+1 px
            // for the splat at tiny radii); its centroid is perpendicular to the radius.
            assert!(
                (length - arc).abs() < 0.1 * arc + 1.0,
                "radius {radius}: length {length} vs arc {arc}"
            );
            let radial = ((gx - centre[0]) * c[0] + (gy - centre[1]) * c[1]) / radius.max(1e-9);
            assert!(
                radial.abs() < 0.05 * arc + 0.3,
                "centroid {c:?} leans radially by {radial}"
            );
            by_radius.push((radius, length));
        }
    }
    by_radius.sort_by(|a, b| a.0.total_cmp(&b.0));
    let centre_len = by_radius[0].1;
    let corner_len = by_radius.last().unwrap().1;
    assert!(centre_len < 1.0, "the centre barely moves: {centre_len}");
    assert!(
        corner_len > 20.0 * centre_len.max(1.0),
        "corner {corner_len} vs centre {centre_len}"
    );
}

#[test]
fn psfs_stay_normalised_and_finite_through_invalid_bursts() {
    let r = rig::rig(200, 150);
    let (mut stream, _) = r.stream(1.0, 3000.0, |s| {
        Affine::similarity_about(
            [100.0, 75.0],
            0.05 * (6.0 * s).sin(),
            1.0,
            [20.0 * s, 8.0 * (9.0 * s).sin()],
        )
    });
    let n = stream.len();
    // All PSDs lose their spot for a burst; PSD 2 is lost for most of the exposure.
    for ch in &mut stream.channels {
        let sum = ch.sum.as_mut().unwrap();
        sum[n / 3..n / 3 + 400].iter_mut().for_each(|v| *v = 0.4);
    }
    let lost = stream.channels[2].sum.as_mut().unwrap();
    lost[n / 10..n - 50].iter_mut().for_each(|v| *v = 0.2);
    stream.channels[1].x[n / 2..n / 2 + 30]
        .iter_mut()
        .for_each(|v| *v = 9.95);
    let (grid, report) = grid_for(
        &r,
        stream,
        PsfOptions {
            grid: 7,
            ..Default::default()
        },
    );
    rig::assert_normalised(&grid);
    let invalid = report.validity.total_invalid();
    assert_eq!(
        report.validity.invalid["p2"][&svdeblur::sensor::InvalidReason::SumOutOfRange],
        n - 50 - n / 10
    );
    assert_eq!(
        report.validity.invalid["p1"][&svdeblur::sensor::InvalidReason::NearEdge],
        30
    );
    assert!(invalid > n);
    assert!(
        report.interpolated >= 400,
        "burst instants interpolated: {}",
        report.interpolated
    );
    assert!(report
        .fits
        .contains_key(&svdeblur::motion::FitKind::Similarity));
    assert!(!report.warnings.is_empty());
}

/// Largest distance over the frame corners and the exposure between estimated and true maps.
fn drift(traj: &Trajectory, truth: &[Affine], w: f64, h: f64) -> (f64, f64) {
    // The trajectory's instants are the stream's samples (window = whole stream).
    assert_eq!(traj.transforms.len(), truth.len());
    let errors: Vec<f64> = traj
        .transforms
        .iter()
        .zip(truth)
        .map(|(m, t)| m.max_distance_on_rect(t, w, h))
        .collect();
    (
        errors.iter().copied().fold(0.0, f64::max),
        *errors.last().unwrap(),
    )
}

/// Max and final drift of the direct and recursive compositions under 0.001 V PSD noise over
/// 30,000 samples (2 s at 15 kHz).
fn compositions_under_noise(r: &rig::Rig, model: MotionModel, dropouts: bool) -> [(f64, f64); 2] {
    let (mut stream, truth) = r.stream(2.0, 15_000.0, |s| {
        Affine::similarity_about(
            [256.0, 256.0],
            0.02 * (3.0 * s).sin(),
            1.0,
            [25.0 * s, 10.0 * (5.0 * s).sin()],
        )
    });
    assert_eq!(stream.len(), 30_001);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, 0.001).unwrap();
    for ch in &mut stream.channels {
        ch.x.iter_mut()
            .chain(ch.y.iter_mut())
            .for_each(|v| *v += noise.sample(&mut rng));
    }
    if dropouts {
        // The last PSD drops out for 1,000 samples in every 2,000, so the set of PSDs in the
        // fit keeps changing.
        let sum = stream.channels.last_mut().unwrap().sum.as_mut().unwrap();
        sum.iter_mut()
            .enumerate()
            .filter(|(j, _)| j % 2000 >= 1000)
            .for_each(|(_, v)| *v = 0.5);
    }
    let fit = |composition| {
        Trajectory::from_stream(&stream, &r.calibration, None, model, composition).unwrap()
    };
    [
        drift(&fit(Composition::Direct), &truth, 512.0, 512.0),
        drift(&fit(Composition::Recursive), &truth, 512.0, 512.0),
    ]
}

#[test]
fn drift_of_direct_and_recursive_compositions_under_psd_noise_stays_bounded() {
    // Five PSDs over-determine the affine fit, so each recursive step leaves a residual that
    // the composition accumulates; three PSDs with the rigid model do the same.
    let five = rig::rig_with_features(
        512,
        512,
        vec![
            [60.0, 70.0],
            [450.0, 90.0],
            [200.0, 440.0],
            [470.0, 400.0],
            [256.0, 250.0],
        ],
    );
    for (label, r, model, dropouts) in [
        ("affine, 5 PSDs", &five, MotionModel::Affine, false),
        (
            "affine, 5 PSDs, one dropping out",
            &five,
            MotionModel::Affine,
            true,
        ),
        (
            "rigid, 3 PSDs",
            &rig::rig(512, 512),
            MotionModel::Rigid,
            false,
        ),
    ] {
        let [(direct_max, direct_end), (recursive_max, recursive_end)] =
            compositions_under_noise(r, model, dropouts);
        eprintln!(
            "{label}: drift over 30,000 samples with 0.001 V noise (~0.02 px): direct max {direct_max:.3} px (end {direct_end:.3}), recursive max {recursive_max:.3} px (end {recursive_end:.3})"
        );
        // Direct: each instant carries only its own noise (0.02 px per PSD, larger at the corners).
        assert!(direct_max < 0.3, "{label}: direct drift {direct_max}");
        // Recursive: a random walk over 30,000 steps.
        // Recursive: the least-squares step fits absorb the noise difference of consecutive
        // samples, which telescopes along the chain, so white PSD noise makes it drift only
        // through the changing projections, slowly (measured: up to 0.21 px here).
        assert!(
            recursive_max < 1.0 && recursive_end < 0.5,
            "{label}: recursive drift {recursive_max} (end {recursive_end})"
        );
    }
    // With exactly three PSDs the affine step fits are exact, so the composition equals the
    // direct fit: the paper's scheme only drifts when the fit is over-determined.
    let [(direct_max, _), (recursive_max, _)] =
        compositions_under_noise(&rig::rig(512, 512), MotionModel::Affine, false);
    assert!(
        (direct_max - recursive_max).abs() < 1e-6,
        "{direct_max} vs {recursive_max}"
    );
}
