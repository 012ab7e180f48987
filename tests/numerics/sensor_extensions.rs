//! The sensor extensions of the paper's section 9, judged on exact warp-and-integrate blur from
//! the simulator: background compensation (from the sum and from the image), PSD arrays
//! (Eq. 21) and radial distortion, with their hard cases.

use std::path::{Path, PathBuf};

use svdeblur::accuracy::metrics::interior_rmse;
use svdeblur::geometry::Affine;
use svdeblur::io::formats;
use svdeblur::motion::Trajectory;
use svdeblur::pipeline::{self, Measurements, Method, PsfOptions, PsfStage, RestoreOptions};
use svdeblur::progress::{CancelFlag, NoProgress};
use svdeblur::sensor::background::{self, BackgroundMethod, BackgroundMode};
use svdeblur::sensor::{Calibration, InvalidReason, Readings};
use svdeblur::simulate::motion::Motion;
use svdeblur::simulate::{simulate, LoadedScene, Simulation};

fn example(name: &str) -> LoadedScene {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/scenes")
        .join(name);
    LoadedScene::load(&path).unwrap()
}

fn parse(text: &str) -> LoadedScene {
    LoadedScene::parse(text, "test.toml", PathBuf::from(".")).unwrap()
}

fn measurements(sim: &Simulation) -> Measurements {
    Measurements::new(
        sim.stream.clone(),
        sim.calibration.clone(),
        sim.capture.clone(),
    )
}

fn stage(sim: &Simulation, calibration: &Calibration, background: BackgroundMode) -> PsfStage {
    let inputs = Measurements {
        calibration: calibration.clone(),
        ..measurements(sim)
    };
    let options = PsfOptions {
        background,
        ..PsfOptions::default()
    };
    pipeline::compute_psf_with_image(
        &inputs,
        &sim.blurred,
        &options,
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap()
}

/// Interior RMSE of the default TV restoration against the simulation's truth.
fn restored_rmse(sim: &Simulation, stage: &PsfStage) -> f64 {
    let r = pipeline::restore(
        &sim.blurred,
        stage,
        &RestoreOptions::default(),
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap();
    let (w, h) = (sim.blurred.width, sim.blurred.height);
    interior_rmse(&r.image.channels[0], &sim.truth.channels[0], w, h)
}

fn blurred_rmse(sim: &Simulation) -> f64 {
    let (w, h) = (sim.blurred.width, sim.blurred.height);
    interior_rmse(&sim.blurred.channels[0], &sim.truth.channels[0], w, h)
}

/// Largest distance (px) between a sensor's track and where its feature truly is, over the
/// valid samples, and the share of samples that are invalid.
fn track_error(
    readings: &Readings,
    calibration: &Calibration,
    loaded: &LoadedScene,
    id: &str,
) -> (f64, f64) {
    let motion = Motion::from_scene(loaded).unwrap();
    let spec = loaded
        .scene
        .rig
        .sensors()
        .into_iter()
        .find(|s| s.id == id)
        .unwrap();
    let cal = calibration.psd(id).unwrap();
    let track = readings.track(id).unwrap();
    let (mut worst, mut invalid) = (0.0f64, 0usize);
    for (j, &t) in readings.t.iter().enumerate() {
        if !track.valid[j] {
            invalid += 1;
            continue;
        }
        let truth = motion.at(t).apply(spec.position_px);
        let got = cal.to_px(track.x[j], track.y[j]);
        worst = worst.max((got[0] - truth[0]).hypot(got[1] - truth[1]));
    }
    (worst, invalid as f64 / readings.t.len() as f64)
}

/// The readings of a simulation with background compensated as `mode` says.
fn compensated(sim: &Simulation, mode: BackgroundMode) -> Readings {
    let mut r = Readings::aggregate(&sim.stream, &sim.calibration);
    let window = [0.0, sim.capture.exposure_end_s.unwrap()];
    background::compensate(&mut r, &sim.calibration, window, mode, None).unwrap();
    r
}

// --------------------------------------------------------------------------------------------
// Background compensation.

#[test]
fn strong_background_compensated_restores_within_10_percent_of_the_scene_without_it() {
    let loaded = example("strong_background.toml");
    let mut clean = loaded.clone();
    clean.scene.effects.background = None;
    let (sim, sim_clean) = (simulate(&loaded).unwrap(), simulate(&clean).unwrap());
    let fraction = sim.manifest.psds[0].background_fraction.unwrap();
    assert!((fraction - 0.29).abs() < 0.01, "{fraction}");

    let auto = stage(&sim, &sim.calibration, BackgroundMode::Auto);
    for b in auto.trajectory.report.background.values() {
        assert_eq!(b.method, BackgroundMethod::Sum);
        assert!((b.fraction.unwrap() - fraction).abs() < 1e-3, "{b:?}");
    }
    let none = stage(&sim, &sim.calibration, BackgroundMode::None);
    assert!(none
        .trajectory
        .report
        .warnings
        .iter()
        .any(|w| w.contains("not compensated")));
    let clean_stage = stage(&sim_clean, &sim_clean.calibration, BackgroundMode::Auto);
    let (comp, uncomp, reference) = (
        restored_rmse(&sim, &auto),
        restored_rmse(&sim, &none),
        restored_rmse(&sim_clean, &clean_stage),
    );
    let blurred = blurred_rmse(&sim);
    eprintln!(
        "strong background: blurred {blurred:.4}, uncompensated {uncomp:.4} ({:.2} of blurred), compensated {comp:.4}, without background {reference:.4} (ratio {:.3})",
        uncomp / blurred,
        comp / reference
    );
    assert!(comp <= 1.10 * reference, "{comp} vs {reference}");
    assert!(
        uncomp > 1.5 * reference,
        "the uncompensated case must be visibly worse"
    );
}

#[test]
fn bright_sky_starfield_compensated_from_the_sum_or_the_image_within_10_percent() {
    let mut loaded = example("bright_sky.toml");
    // Fewer time steps keep the test fast; the comparison is between equally simulated scenes.
    loaded.scene.time_steps = 200;
    let mut clean = loaded.clone();
    clean.scene.effects.background = None;
    let (sim, sim_clean) = (simulate(&loaded).unwrap(), simulate(&clean).unwrap());
    let truth_fraction = sim.manifest.psds[0].background_fraction.unwrap();
    let reference = restored_rmse(
        &sim_clean,
        &stage(&sim_clean, &sim_clean.calibration, BackgroundMode::Auto),
    );
    let uncomp = restored_rmse(&sim, &stage(&sim, &sim.calibration, BackgroundMode::None));
    for mode in [BackgroundMode::Sum, BackgroundMode::Image] {
        let s = stage(&sim, &sim.calibration, mode);
        for (id, b) in &s.trajectory.report.background {
            eprintln!("{mode:?} {id}: {b:?} (true {truth_fraction:.4})");
            assert!(
                (b.fraction.unwrap() - truth_fraction).abs() < 0.1 * truth_fraction,
                "{mode:?} {id}: {b:?}"
            );
        }
        let comp = restored_rmse(&sim, &s);
        eprintln!(
            "bright sky, {mode:?}: compensated {comp:.4}, uncompensated {uncomp:.4}, without background {reference:.4} (ratio {:.3})",
            comp / reference
        );
        assert!(comp <= 1.10 * reference, "{mode:?}: {comp} vs {reference}");
    }
    assert!(uncomp > 1.25 * reference, "{uncomp} vs {reference}");
}

/// A 128 x 128 rig whose features move up to about 15 px from their sensors' centres, with PSD
/// noise; `extra` is appended.
fn small_rig(extra: &str) -> String {
    format!(
        r#"
seed = 5
time_steps = 20

[source]
kind = "starfield"
count = 20
spot_sigma_px = 1.0
flux = {{ distribution = "uniform", min = 0.5, max = 2.0 }}

[rig]
width = 128
height = 128
exposure_s = 1.0
sample_rate_hz = 2000

[[rig.psd]]
id = "a"
position_px = [24, 24]

[[rig.psd]]
id = "b"
position_px = [104, 30]
mounting_angle_deg = 2.0

[[rig.psd]]
id = "c"
position_px = [40, 100]

[motion]
translation = [{{ kind = "vibration", amplitude = [12.0, 8.0], frequency_hz = 1.3 }}]
rotation_deg = [{{ kind = "constant_velocity", velocity = 2.0 }}]

[effects.psd_noise]
sigma_v = 0.001
{extra}
"#
    )
}

#[test]
fn tracking_error_at_10_percent_background_is_at_most_0_1_px() {
    // Feature flux 2 pi 1.5^2 = 14.14 on a 64 px area: a level of 3.45e-4 is 10 %.
    let loaded = parse(&small_rig("[effects.background]\nlevel = 3.4516e-4"));
    let sim = simulate(&loaded).unwrap();
    assert!((sim.manifest.psds[0].background_fraction.unwrap() - 0.10).abs() < 1e-3);
    let raw = Readings::aggregate(&sim.stream, &sim.calibration);
    let fixed = compensated(&sim, BackgroundMode::Auto);
    for id in ["a", "b", "c"] {
        let (before, _) = track_error(&raw, &sim.calibration, &loaded, id);
        let (after, invalid) = track_error(&fixed, &sim.calibration, &loaded, id);
        eprintln!(
            "PSD {id}: tracking error {before:.3} px uncompensated, {after:.4} px compensated"
        );
        assert_eq!(invalid, 0.0);
        assert!(after <= 0.1, "{id}: {after}");
        assert!(
            before > 0.5,
            "{id}: the background must visibly pull: {before}"
        );
    }
}

#[test]
fn no_background_leaves_the_readings_and_psfs_as_they_were() {
    let sim = simulate(&parse(&small_rig(""))).unwrap();
    let auto = stage(&sim, &sim.calibration, BackgroundMode::Auto);
    let none = stage(&sim, &sim.calibration, BackgroundMode::None);
    for b in auto.trajectory.report.background.values() {
        assert_eq!(b.method, BackgroundMethod::Sum);
        // PSD noise on the sum: the median excess is within a few hundredths of a percent.
        assert!(b.fraction.unwrap() < 3e-4, "{b:?}");
    }
    let diff = auto
        .grid
        .kernels
        .iter()
        .zip(&none.grid.kernels)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-3, "{diff}");
    assert!(
        auto.trajectory.report.warnings.is_empty(),
        "{:?}",
        auto.trajectory.report.warnings
    );
}

#[test]
fn background_larger_than_the_feature_is_compensated_with_a_warning() {
    // Background of 1.5 times the feature's light; the feature's sum lowered to 2 V so that the
    // total (5 V) stays in the module's valid range.
    let text = small_rig("[effects.background]\nlevel = 5.178e-3")
        .replace("id = \"a\"", "id = \"a\"\nsum_v = 2.0")
        .replace("id = \"b\"", "id = \"b\"\nsum_v = 2.0")
        .replace("id = \"c\"", "id = \"c\"\nsum_v = 2.0");
    let loaded = parse(&text);
    let sim = simulate(&loaded).unwrap();
    assert!((sim.manifest.psds[0].background_fraction.unwrap() - 1.5).abs() < 1e-3);
    let fixed = compensated(&sim, BackgroundMode::Sum);
    assert!(
        fixed.warnings.iter().any(|w| w.contains("150 %")),
        "{:?}",
        fixed.warnings
    );
    for id in ["a", "b", "c"] {
        let (after, invalid) = track_error(&fixed, &sim.calibration, &loaded, id);
        eprintln!("PSD {id}: tracking error {after:.4} px compensated at 150 % background");
        assert_eq!(invalid, 0.0);
        // The PSD noise is multiplied by 2.5 with the readings.
        assert!(after <= 0.1, "{id}: {after}");
    }
}

#[test]
fn a_feature_leaving_under_background_is_rejected_not_followed() {
    // PSD a's feature runs off its 64 px sensor; the background keeps the sum in range.
    let text =
        small_rig("[effects.background]\nlevel = 2e-3\n[effects.spot_leaves_area]\npsds = [\"a\"]")
            .replace("amplitude = [12.0, 8.0]", "amplitude = [40.0, 8.0]")
            .replace("id = \"a\"", "id = \"a\"\nsum_v = 2.0");
    let loaded = parse(&text);
    let sim = simulate(&loaded).unwrap();
    let raw = Readings::aggregate(&sim.stream, &sim.calibration);
    let fixed = compensated(&sim, BackgroundMode::Auto);
    let lost = fixed.validity.invalid["a"]
        .get(&InvalidReason::FeatureLost)
        .copied()
        .unwrap_or(0);
    let (worst_raw, _) = track_error(&raw, &sim.calibration, &loaded, "a");
    let (worst, _) = track_error(&fixed, &sim.calibration, &loaded, "a");
    eprintln!("feature lost in {lost} samples; worst valid error {worst_raw:.2} px before, {worst:.2} px after");
    assert!(lost > 100, "{lost}");
    assert!(
        worst_raw > 5.0,
        "without compensation the lost feature looks valid: {worst_raw}"
    );
    // What stays valid is the feature partly on the sensor (at least half its light), whose
    // centroid is the part still on it: at most about a spot width off.
    assert!(worst < 2.0, "{worst}");
}

// --------------------------------------------------------------------------------------------
// PSD arrays (Eq. 21).

/// A rig whose third sensor is either a 3 x 3 array of 32 px tiles or a single 32 px PSD,
/// the feature moving across two tile borders.
fn crossing_rig(third: &str, extra: &str) -> String {
    small_rig(extra)
        .replace("[[rig.psd]]\nid = \"c\"\nposition_px = [40, 100]\n", third)
        .replace(
            "translation = [{ kind = \"vibration\", amplitude = [12.0, 8.0], frequency_hz = 1.3 }]",
            "translation = [{ kind = \"constant_velocity\", velocity = [26.0, 22.0] }]",
        )
        .replace("velocity = 2.0 }", "velocity = 1.0 }")
}

const ARRAY: &str =
    "[[rig.psd_array]]\nid = \"c\"\nposition_px = [40, 90]\ntiles = [3, 3]\nactive_area_px = 32\n";
const ONE_TILE: &str = "[[rig.psd]]\nid = \"c\"\nposition_px = [40, 90]\nactive_area_px = 32\n";

#[test]
fn a_feature_crossing_two_tile_borders_is_tracked_within_0_2_px_where_one_tile_loses_it() {
    let loaded = parse(&crossing_rig(ARRAY, ""));
    let sim = simulate(&loaded).unwrap();
    assert_eq!(sim.stream.channels.len(), 2 + 9);
    let readings = Readings::aggregate(&sim.stream, &sim.calibration);
    // The feature starts at the centre tile and moves 26 px right and 22 px down: it crosses
    // the border 16 px to the right and the one 16 px below.
    let motion = Motion::from_scene(&loaded).unwrap();
    let end = motion.at(1.0).apply([40.0, 90.0]);
    assert!(
        end[0] > 40.0 + 16.0 + 5.0 && end[1] > 90.0 + 16.0 + 3.0,
        "{end:?}"
    );
    let (worst, invalid) = track_error(&readings, &sim.calibration, &loaded, "c");
    eprintln!(
        "array: worst tracking error {worst:.4} px, {:.1} % invalid",
        100.0 * invalid
    );
    assert_eq!(invalid, 0.0);
    assert!(worst <= 0.2, "{worst}");

    // One tile alone, its spot clipped by its 32 px area: the feature runs off it.
    let single = parse(&crossing_rig(
        ONE_TILE,
        "[effects.spot_leaves_area]\npsds = [\"c\"]",
    ));
    let sim1 = simulate(&single).unwrap();
    let r1 = Readings::aggregate(&sim1.stream, &sim1.calibration);
    let (worst1, invalid1) = track_error(&r1, &sim1.calibration, &single, "c");
    eprintln!(
        "one tile: worst valid error {worst1:.2} px, {:.1} % invalid",
        100.0 * invalid1
    );
    assert!(
        invalid1 > 0.25,
        "the single tile loses the track: {invalid1}"
    );

    // Through the motion fit the array is one PSD like the others: the PSFs follow the truth.
    let measured = stage(&sim, &sim.calibration, BackgroundMode::Auto);
    assert_eq!(measured.trajectory.report.interpolated, 0);
    let truth = true_stage(&loaded, &sim, measured.grid.gx(), None);
    let err = worst_centroid_error(&measured, &truth);
    eprintln!("array rig: worst PSF centroid error {err:.3} px");
    assert!(err < 0.2, "{err}");
}

#[test]
fn a_saturated_tile_is_rejected_and_named_and_the_fit_carries_on() {
    let loaded = parse(&crossing_rig(
        ARRAY,
        "[[effects.saturated_tile]]\npsd = \"c\"\ntile = [3, 3]\nstart_s = 0.6\nend_s = 0.8",
    ));
    let sim = simulate(&loaded).unwrap();
    let readings = Readings::aggregate(&sim.stream, &sim.calibration);
    let saturated = readings.validity.invalid["c"][&InvalidReason::TileSaturated];
    assert!(
        (350..=450).contains(&saturated),
        "0.2 s at 2 kHz: {saturated}"
    );
    assert!(readings.warnings.iter().any(|w| w.contains("tile (3, 3)")));
    let (worst, _) = track_error(&readings, &sim.calibration, &loaded, "c");
    assert!(worst <= 0.2, "the other samples stay exact: {worst}");
    let measured = stage(&sim, &sim.calibration, BackgroundMode::Auto);
    assert!(measured
        .trajectory
        .report
        .warnings
        .iter()
        .any(|w| w.contains("tile (3, 3)")));
    for kern in measured
        .grid
        .kernels
        .chunks(measured.grid.k * measured.grid.k)
    {
        let sum: f64 = kern.iter().map(|&v| v as f64).sum();
        assert!((sum - 1.0).abs() < 1e-4 && kern.iter().all(|v| v.is_finite()));
    }
    let truth = true_stage(&loaded, &sim, measured.grid.gx(), None);
    let err = worst_centroid_error(&measured, &truth);
    eprintln!("saturated tile: worst PSF centroid error {err:.3} px");
    assert!(err < 0.3, "{err}");
}

#[test]
fn array_streams_round_trip_through_the_csv_and_bad_layouts_are_named() {
    let sim = simulate(&parse(&crossing_rig(ARRAY, ""))).unwrap();
    let mut csv = Vec::new();
    formats::write_psd_csv(&sim.stream, &mut csv).unwrap();
    let text = String::from_utf8(csv).unwrap();
    let header = text.lines().next().unwrap();
    assert!(
        header.contains(",c.1.1.x,c.1.1.y,c.1.1.sum,c.2.1.x"),
        "{header}"
    );
    let back = formats::read_psd_csv(text.as_bytes(), "psd.csv", &sim.calibration).unwrap();
    assert_eq!(back.channels.len(), sim.stream.channels.len());
    for (a, b) in back.channels.iter().zip(&sim.stream.channels) {
        assert_eq!((&a.id, a.tile), (&b.id, b.tile));
        assert!(a.x.iter().zip(&b.x).all(|(p, q)| (p - q).abs() < 1e-12));
    }
    let calibration_json = formats::calibration_to_json(&sim.calibration);
    assert!(calibration_json.contains("\"tiles\""), "{calibration_json}");
    let cal = formats::parse_calibration(&calibration_json, "cal.json").unwrap();
    for (a, b) in cal.psds.iter().zip(&sim.calibration.psds) {
        assert_eq!(
            (a.tiles, a.feature_sum_v, a.active_area_px),
            (b.tiles, b.feature_sum_v, b.active_area_px)
        );
    }

    let bad = |from: &str, to: &str| {
        let text = text.replacen(from, to, 1);
        formats::read_psd_csv(text.as_bytes(), "psd.csv", &sim.calibration)
            .unwrap_err()
            .to_string()
    };
    let err = bad("c.3.3.x,c.3.3.y,c.3.3.sum", "c.3.4.x,c.3.4.y,c.3.4.sum");
    assert!(
        err.contains("psd.csv") && err.contains("tile (3, 4)"),
        "{err}"
    );
    let err = bad("c.2.2.sum", "c.2.2.i9");
    assert!(err.contains("i9"), "{err}");
    let cut: Vec<&str> = header
        .split(',')
        .filter(|c| !c.starts_with("c.2.2."))
        .collect();
    let err = formats::read_psd_csv(
        format!("{}\n", cut.join(",")).as_bytes(),
        "psd.csv",
        &sim.calibration,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("c.2.2"), "{err}");
    let no_sum: Vec<&str> = header.split(',').filter(|c| *c != "c.1.2.sum").collect();
    let err = formats::read_psd_csv(
        format!("{}\n", no_sum.join(",")).as_bytes(),
        "psd.csv",
        &sim.calibration,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("c.1.2.sum"), "{err}");
}

// --------------------------------------------------------------------------------------------
// Radial distortion.

/// The PSF grid of the true motion (through `lens` when given), at the grid of `g` points.
fn true_stage(
    loaded: &LoadedScene,
    sim: &Simulation,
    g: usize,
    lens: Option<&svdeblur::sensor::RadialDistortion>,
) -> PsfStage {
    let motion = Motion::from_scene(loaded).unwrap();
    let t = sim.stream.t.clone();
    let maps: Vec<Affine> = t.iter().map(|&s| motion.at(s)).collect();
    let trajectory = Trajectory::from_transforms(t, maps);
    let (w, h) = (sim.blurred.width, sim.blurred.height);
    let dwell = trajectory.dwell_points(w as f64, h as f64, pipeline::GRID_DWELL_TOLERANCE_PX);
    let grid = svdeblur::psf::PsfGrid::from_dwell_through(&dwell, lens, w, h, g, g);
    PsfStage::new(trajectory, dwell, grid, 0.0)
}

/// Centroid of each grid kernel (pixels of displacement).
fn centroids(stage: &PsfStage) -> Vec<[f64; 2]> {
    let k = stage.grid.k;
    let r = (k / 2) as f64;
    stage
        .grid
        .kernels
        .chunks(k * k)
        .map(|kern| {
            let mut c = [0.0, 0.0];
            for (i, &v) in kern.iter().enumerate() {
                c[0] += v as f64 * ((i % k) as f64 - r);
                c[1] += v as f64 * ((i / k) as f64 - r);
            }
            c
        })
        .collect()
}

fn worst_centroid_error(a: &PsfStage, b: &PsfStage) -> f64 {
    centroids(a)
        .iter()
        .zip(centroids(b))
        .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
        .fold(0.0, f64::max)
}

/// The corner grid points' centroid errors against the truth.
fn corner_errors(a: &PsfStage, truth: &PsfStage) -> Vec<f64> {
    let g = a.grid.gx();
    let (ca, ct) = (centroids(a), centroids(truth));
    [0, g - 1, g * (g - 1), g * g - 1]
        .iter()
        .map(|&i| (ca[i][0] - ct[i][0]).hypot(ca[i][1] - ct[i][1]))
        .collect()
}

#[test]
fn corner_psfs_through_the_lens_are_within_0_3_px_and_worse_without_the_model() {
    let mut loaded = example("lens_distortion.toml");
    loaded.scene.time_steps = 40;
    let sim = simulate(&loaded).unwrap();
    let lens = sim
        .calibration
        .distortion
        .expect("the simulator records the lens");
    let shift = sim.manifest.distortion.as_ref().unwrap().corner_shift_px;
    assert!((shift - 5.0).abs() < 0.2, "{shift}");
    let with = stage(&sim, &sim.calibration, BackgroundMode::Auto);
    let mut bare = sim.calibration.clone();
    bare.distortion = None;
    let without = stage(&sim, &bare, BackgroundMode::Auto);
    let truth = true_stage(&loaded, &sim, with.grid.gx(), Some(&lens));
    let (e_with, e_without) = (
        corner_errors(&with, &truth),
        corner_errors(&without, &truth),
    );
    eprintln!(
        "corner PSF centroid errors: with the model {e_with:.3?} px, without {e_without:.3?} px"
    );
    let worst_with = e_with.iter().copied().fold(0.0, f64::max);
    let worst_without = e_without.iter().copied().fold(0.0, f64::max);
    assert!(worst_with <= 0.3, "{worst_with}");
    assert!(
        worst_without >= 0.6 && worst_without >= 3.0 * worst_with,
        "{worst_without}"
    );
    // Pixel-wise RL would ignore the lens: refused, saying why.
    let options = RestoreOptions {
        method: Method::LrPixel,
        ..RestoreOptions::default()
    };
    let err = pipeline::restore(
        &sim.blurred,
        &with,
        &options,
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("lr-pixel") && err.contains("distortion"),
        "{err}"
    );
}

#[test]
fn restoration_through_the_lens_is_within_5_percent_of_the_scene_without_distortion() {
    let mut loaded = example("lens_distortion.toml");
    loaded.scene.time_steps = 200;
    let mut flat = loaded.clone();
    flat.scene.rig.distortion = None;
    let (sim, sim_flat) = (simulate(&loaded).unwrap(), simulate(&flat).unwrap());
    let with = restored_rmse(&sim, &stage(&sim, &sim.calibration, BackgroundMode::Auto));
    let mut bare = sim.calibration.clone();
    bare.distortion = None;
    let without = restored_rmse(&sim, &stage(&sim, &bare, BackgroundMode::Auto));
    let reference = restored_rmse(
        &sim_flat,
        &stage(&sim_flat, &sim_flat.calibration, BackgroundMode::Auto),
    );
    eprintln!(
        "lens: restored {with:.4} with the model, {without:.4} without; {reference:.4} without distortion (ratio {:.3}); blurred {:.4}",
        with / reference,
        blurred_rmse(&sim)
    );
    assert!(with <= 1.05 * reference, "{with} vs {reference}");
}

#[test]
fn folding_coefficients_are_an_error_naming_the_field() {
    let text = small_rig("").replace(
        "[motion]",
        "[rig.distortion]\nk1 = -1.5\ncenter_px = [64, 64]\nfocal_px = 100\n\n[motion]",
    );
    let err = LoadedScene::parse(&text, "lens.toml", PathBuf::from("."))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("lens.toml") && err.contains("rig.distortion.k1"),
        "{err}"
    );
    let sim = simulate(&parse(&small_rig(""))).unwrap();
    let mut json: serde_json::Value =
        serde_json::from_str(&formats::calibration_to_json(&sim.calibration)).unwrap();
    json["distortion"] =
        serde_json::json!({"k1": 0.01, "k2": -3.0, "center_px": [64, 64], "focal_px": 100});
    let err = formats::parse_calibration(&json.to_string(), "cal.json")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("cal.json") && err.contains("distortion.k2"),
        "{err}"
    );
}

#[test]
fn the_image_method_needs_what_it_measures_and_says_which_psd() {
    let sim = simulate(&parse(&small_rig(""))).unwrap();
    // Without the image: an error before any work is done.
    let err = pipeline::compute_psf(
        &measurements(&sim),
        128,
        128,
        &PsfOptions {
            background: BackgroundMode::Image,
            ..PsfOptions::default()
        },
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("background") && err.contains("image"), "{err}");
    // Footprints reaching outside the frame cannot be measured: the error names the PSD.
    let mut cal = sim.calibration.clone();
    cal.psds[0].center_px = [5.0, 24.0];
    let mut readings = Readings::aggregate(&sim.stream, &cal);
    let luma = sim.blurred.luminance();
    let err = background::compensate(
        &mut readings,
        &cal,
        [0.0, 1.0],
        BackgroundMode::Image,
        Some(background::FrameView {
            luma: &luma,
            width: 128,
            height: 128,
        }),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("PSD 'a'") && err.contains("outside"), "{err}");
}
