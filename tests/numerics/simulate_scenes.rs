//! Scene simulator end to end: each effect changes only what it touches, background skews the
//! PSD readings by the centroid formula, the no-effect scene is deterministic, and the outputs
//! read back through `io::formats` and feed `pipeline::compute_psf`.

use std::path::{Path, PathBuf};

use svdeblur::geometry::Affine;
use svdeblur::io::formats;
use svdeblur::io::image::{read_image, ImageLimits, SampleDepth};
use svdeblur::motion::{Composition, MotionModel};
use svdeblur::pipeline::{self, Measurements, PsfOptions};
use svdeblur::progress::CancelFlag;
use svdeblur::simulate::{simulate, write_outputs, LoadedScene, Simulation};

/// The default motion of the test scene: a drift, a vibration and a slow roll.
const MOTION: &str = r#"
translation = [
  { kind = "constant_velocity", velocity = [6.0, -2.0] },
  { kind = "vibration", amplitude = [1.0, 0.5], frequency_hz = 4.0 },
]
rotation_deg = [{ kind = "constant_velocity", velocity = 1.0 }]
"#;

/// A small starfield scene: 64 x 64, 0.5 s at 2 kHz, two PSDs, [`MOTION`].
/// `extra` is appended (effects tables).
fn scene_text(extra: &str) -> String {
    scene_with_motion(MOTION, extra)
}

/// The test scene with the body of its `[motion]` table replaced.
fn scene_with_motion(motion: &str, extra: &str) -> String {
    format!(
        r#"
seed = 11
time_steps = 40

[source]
kind = "starfield"
count = 60
spot_sigma_px = 0.8
flux = {{ distribution = "power_law", min = 0.5, max = 20.0, index = 1.2 }}

[rig]
width = 64
height = 64
exposure_s = 0.5
sample_rate_hz = 2000

[[rig.psd]]
id = "a"
position_px = [12, 14]
active_area_px = 24
feature_sigma_px = 1.2

[[rig.psd]]
id = "b"
position_px = [50, 46]
active_area_px = 24
mounting_angle_deg = 3.0

[motion]
{motion}
{extra}
"#
    )
}

fn run(extra: &str) -> Simulation {
    let loaded = LoadedScene::parse(&scene_text(extra), "test.toml", PathBuf::from("."))
        .expect("scene parses");
    simulate(&loaded).expect("scene simulates")
}

/// Which outputs differ from the base run.
#[derive(Debug, PartialEq)]
struct Touched {
    blurred: bool,
    truth: bool,
    positions: bool,
    sums: bool,
}

/// `Touched` from flags in the order blurred, truth, PSD positions, PSD sums.
const fn touched(f: [bool; 4]) -> Touched {
    Touched {
        blurred: f[0],
        truth: f[1],
        positions: f[2],
        sums: f[3],
    }
}

fn differs(base: &Simulation, other: &Simulation) -> Touched {
    let pos = base
        .stream
        .channels
        .iter()
        .zip(&other.stream.channels)
        .any(|(p, q)| p.x != q.x || p.y != q.y);
    let sum = base
        .stream
        .channels
        .iter()
        .zip(&other.stream.channels)
        .any(|(p, q)| p.sum != q.sum);
    assert_eq!(base.stream.t, other.stream.t);
    assert_eq!(
        base.calibration, other.calibration,
        "no effect touches the calibration"
    );
    Touched {
        blurred: base.blurred != other.blurred,
        truth: base.truth != other.truth,
        positions: pos,
        sums: sum,
    }
}

#[test]
fn no_effect_scene_is_noise_free_and_bit_for_bit_deterministic() {
    let (a, b) = (run(""), run(""));
    assert_eq!(a.blurred, b.blurred);
    assert_eq!(a.truth, b.truth);
    assert_eq!(a.stream, b.stream);
    assert!(a.manifest.effects.is_empty());
    // Noise-free: every sum is exactly the declared full-spot sum.
    for ch in &a.stream.channels {
        assert!(ch.sum.as_ref().unwrap().iter().all(|&s| s == 4.0));
    }
    let dirs = [tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap()];
    for (d, sim) in dirs.iter().zip([&a, &b]) {
        write_outputs(sim, d.path()).unwrap();
    }
    for name in [
        "blurred.png",
        "truth.png",
        "psd.csv",
        "calibration.json",
        "capture.json",
    ] {
        let read = |d: &Path| std::fs::read(d.join(name)).unwrap();
        assert_eq!(read(dirs[0].path()), read(dirs[1].path()), "{name}");
    }
}

#[test]
fn each_effect_changes_only_what_it_touches() {
    let base = run("");
    // (effect table, name in the manifest, outputs it changes)
    let cases: [(&str, &str, Touched); 9] = [
        (
            "[effects.background]\nlevel = 0.002",
            "background",
            touched([true, true, true, true]),
        ),
        (
            "[effects.read_noise]\nsigma = 0.01",
            "read_noise",
            touched([true, false, false, false]),
        ),
        (
            "[effects.photon_noise]\nfull_well_e = 5000",
            "photon_noise",
            touched([true, false, false, false]),
        ),
        (
            "[effects.psd_noise]\nsigma_v = 0.01",
            "psd_noise",
            touched([false, false, true, true]),
        ),
        (
            "[effects.spot_leaves_area]",
            "spot_leaves_area",
            touched([false, false, true, true]),
        ),
        (
            "[[effects.crossing]]\npsd = \"a\"\noffset_px = [20, 4]",
            "crossing",
            touched([true, true, true, true]),
        ),
        (
            "[effects.saturation]\nlevel = 0.3",
            "saturation",
            touched([true, false, false, false]),
        ),
        (
            "[effects.quantisation]\nimage_bits = 6",
            "quantisation",
            touched([true, false, false, false]),
        ),
        // The camera is quantised at its bit depth whenever quantisation is named.
        (
            "[effects.quantisation]\npsd_bits = 12",
            "quantisation",
            touched([true, false, true, true]),
        ),
    ];
    for (table, name, expect) in cases {
        let sim = run(table);
        assert_eq!(differs(&base, &sim), expect, "{table}");
        let names: Vec<&str> = sim.manifest.effects.iter().map(|e| e.name).collect();
        assert_eq!(names, [name], "{table}");
        assert_eq!(sim.manifest.effects[0].seed, 11);
    }
    // Two noise effects draw from separate streams: naming one leaves the other's draws alone.
    let read = run("[effects.read_noise]\nsigma = 0.01");
    let both = run("[effects.read_noise]\nsigma = 0.01\n[effects.psd_noise]\nsigma_v = 0.01");
    assert_eq!(read.blurred, both.blurred);
}

#[test]
fn background_pulls_readings_toward_the_centre_by_the_centroid_formula() {
    let level = 0.002;
    let base = run("");
    let bg = run(&format!("[effects.background]\nlevel = {level}"));
    for ((ch0, ch1), psd) in base
        .stream
        .channels
        .iter()
        .zip(&bg.stream.channels)
        .zip(&bg.manifest.psds)
    {
        // Spot power F and background power b A^2 on the sensor: reading scales by F / (F + bA^2).
        let f = psd.feature_flux;
        let background = level * psd.active_area_px * psd.active_area_px;
        let factor = f / (f + background);
        assert!(factor < 0.95, "the test needs a visible skew: {factor}");
        assert!((psd.background_fraction.unwrap() - background / f).abs() < 1e-12);
        let mut moved = 0;
        for j in 0..ch0.x.len() {
            for (v0, v1) in [(ch0.x[j], ch1.x[j]), (ch0.y[j], ch1.y[j])] {
                assert!((v1 - v0 * factor).abs() < 1e-9, "{} sample {j}", ch0.id);
                moved += usize::from(v0.abs() > 0.1);
            }
            let sum = ch1.sum.as_ref().unwrap()[j];
            assert!((sum - 4.0 / factor).abs() < 1e-9);
        }
        assert!(moved > 100, "the feature moves away from the centre");
    }
    // It adds to the image too, by exactly the level.
    let d = bg.truth.channels[0][100] - base.truth.channels[0][100];
    assert!((d - level as f32).abs() < 1e-6);
}

#[test]
fn spot_leaving_the_area_drops_the_sum_and_clamps_the_position() {
    // A jolt carries both features far off their sensors mid-exposure and back.
    let motion = r#"
translation = [
  { kind = "constant_velocity", velocity = [6.0, -2.0] },
  { kind = "jolt", amplitude = [40.0, 0.0], start_s = 0.2, duration_s = 0.1 },
]
"#;
    let text = scene_with_motion(motion, "[effects.spot_leaves_area]\npsds = [\"a\"]");
    let loaded = LoadedScene::parse(&text, "t.toml", PathBuf::from(".")).unwrap();
    let sim = simulate(&loaded).unwrap();
    let validity = sim.stream.validity(&sim.calibration);
    let a = &sim.stream.channels[0];
    let b = &sim.stream.channels[1];
    let sums = a.sum.as_ref().unwrap();
    assert!(
        sums.iter().any(|&s| s < 0.01),
        "the sum drops when the spot is off"
    );
    assert!(a.x.iter().all(|v| v.abs() <= 10.0));
    assert!(
        a.x.iter().any(|v| v.abs() > 9.0),
        "the position runs to the edge"
    );
    let invalid_a = validity.valid[0].iter().filter(|v| !**v).count();
    assert!(invalid_a > 50, "a dropout burst: {invalid_a}");
    // PSD b is not named: ideal tracking, its output clamps at the range but its sum holds.
    assert!(b.sum.as_ref().unwrap().iter().all(|&s| s == 4.0));
    assert!(b.x.contains(&10.0));
}

#[test]
fn crossing_feature_makes_the_position_jump_with_a_valid_sum() {
    // Feature a moves +x by 1.5 sensor sides; a second feature one side to its left follows it on.
    let text = scene_with_motion(
        "translation = [{ kind = \"constant_velocity\", velocity = [72.0, 0.0] }]",
        "[effects.spot_leaves_area]\n[[effects.crossing]]\npsd = \"a\"\noffset_px = [-24, 0]",
    );
    let loaded = LoadedScene::parse(&text, "t.toml", PathBuf::from(".")).unwrap();
    let sim = simulate(&loaded).unwrap();
    let a = &sim.stream.channels[0];
    let sums = a.sum.as_ref().unwrap();
    // Around the hand-over the reading swings from one side of the sensor to the other ...
    let (hi, lo) = (
        a.x.iter().cloned().fold(f64::MIN, f64::max),
        a.x.iter().cloned().fold(f64::MAX, f64::min),
    );
    assert!(hi > 6.0 && lo < -6.0, "{lo} .. {hi}");
    let first_hi = a.x.iter().position(|&v| v > 6.0).unwrap();
    let last_lo_after = a.x[first_hi..].iter().position(|&v| v < -6.0).unwrap();
    // ... while the sum stays inside its valid interval the whole time.
    let window = &sums[first_hi..first_hi + last_lo_after + 1];
    assert!(
        window.iter().all(|&s| (1.0..=6.0).contains(&s)),
        "{window:?}"
    );
}

#[test]
fn outputs_read_back_through_the_shared_readers_and_feed_the_psf_stage() {
    let sim = run("[effects.psd_noise]\nsigma_v = 0.0005\n[effects.read_noise]\nsigma = 0.002");
    let dir = tempfile::tempdir().unwrap();
    let manifest = write_outputs(&sim, dir.path()).unwrap();
    let calibration = formats::read_calibration_file(&dir.path().join("calibration.json")).unwrap();
    assert_eq!(calibration, sim.calibration);
    let stream = formats::read_psd_csv_file(&dir.path().join("psd.csv"), &calibration).unwrap();
    assert_eq!(stream.len(), sim.stream.len());
    let capture = formats::read_capture_file(&dir.path().join("capture.json")).unwrap();
    let blurred = read_image(&dir.path().join("blurred.png"), &ImageLimits::default()).unwrap();
    assert_eq!(
        (blurred.width, blurred.height, blurred.depth),
        (64, 64, SampleDepth::U8)
    );
    let text = std::fs::read_to_string(dir.path().join("manifest.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(json["effects"].as_array().unwrap().len(), 2);
    assert!(manifest.blur_extent.max_px > manifest.blur_extent.min_px);
    assert!(json["clipped_samples"]["blurred.png"].is_u64());

    let inputs = Measurements {
        stream,
        calibration,
        capture,
        window_tolerance_s: None,
    };
    let options = PsfOptions {
        grid: 5,
        model: MotionModel::Affine,
        composition: Composition::Direct,
        ..PsfOptions::default()
    };
    let stage = pipeline::compute_psf(
        &inputs,
        64,
        64,
        &options,
        &svdeblur::progress::NoProgress,
        &CancelFlag::new(),
    )
    .unwrap();
    // The estimated end-of-exposure map matches the declared motion to a fraction of a pixel.
    let end = *stage.trajectory.transforms.last().unwrap();
    let truth = Affine::similarity_about(
        [32.0, 32.0],
        0.5f64.to_radians(),
        1.0,
        [
            3.0 + (4.0 * std::f64::consts::TAU * 0.5).sin(),
            -1.0 + 0.5 * (4.0 * std::f64::consts::TAU * 0.5).sin(),
        ],
    );
    let err = end.max_distance_on_rect(&truth, 64.0, 64.0);
    assert!(err < 0.1, "end map off by {err} px");
}

#[test]
fn deep_camera_writes_16_bit_png_and_quantises_at_its_depth() {
    let text = scene_text("[effects.quantisation]").replace(
        "sample_rate_hz = 2000",
        "sample_rate_hz = 2000\nbit_depth = 12",
    );
    let loaded = LoadedScene::parse(&text, "t.toml", PathBuf::from(".")).unwrap();
    let sim = simulate(&loaded).unwrap();
    for v in &sim.blurred.channels[0] {
        let k = v * 4095.0;
        assert!((k - k.round()).abs() < 1e-3, "{v} is on the 12-bit grid");
    }
    let dir = tempfile::tempdir().unwrap();
    write_outputs(&sim, dir.path()).unwrap();
    let back = read_image(&dir.path().join("blurred.png"), &ImageLimits::default()).unwrap();
    assert_eq!(back.depth, SampleDepth::U16);
}

#[test]
fn trajectory_file_gives_the_same_motion_as_the_profile() {
    let dir = tempfile::tempdir().unwrap();
    let mut csv = String::from("t,a,b,c,d,e,f\n");
    for j in 0..=100 {
        let t = j as f64 * 0.005;
        csv.push_str(&format!("{t},1,0,{},0,1,{}\n", 6.0 * t, -2.0 * t));
    }
    std::fs::write(dir.path().join("traj.csv"), csv).unwrap();
    let profile = scene_with_motion(
        "translation = [{ kind = \"constant_velocity\", velocity = [6.0, -2.0] }]",
        "",
    );
    let start = profile.find("[motion]").unwrap();
    let table = format!("{}[motion]\ntrajectory = \"traj.csv\"\n", &profile[..start]);
    let a = simulate(&LoadedScene::parse(&profile, "p.toml", dir.path().into()).unwrap()).unwrap();
    let b = simulate(&LoadedScene::parse(&table, "t.toml", dir.path().into()).unwrap()).unwrap();
    assert_eq!(b.manifest.motion, "trajectory");
    for (p, q) in a.stream.channels.iter().zip(&b.stream.channels) {
        for (u, v) in p.x.iter().zip(&q.x) {
            assert!((u - v).abs() < 1e-9);
        }
    }
    let max_diff = a.blurred.channels[0]
        .iter()
        .zip(&b.blurred.channels[0])
        .map(|(u, v)| (u - v).abs())
        .fold(0.0f32, f32::max);
    assert!(max_diff < 1e-4, "{max_diff}");
    // A bad row is reported with its line.
    std::fs::write(
        dir.path().join("traj.csv"),
        "t,a,b,c,d,e,f\n0,1,0,0,0,1,0\n1,1,0,x,0,1,0\n",
    )
    .unwrap();
    let err = simulate(&LoadedScene::parse(&table, "t.toml", dir.path().into()).unwrap())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("traj.csv") && err.contains("line 3") && err.contains("'c'"),
        "{err}"
    );
}

#[test]
fn bad_scenes_fail_with_the_field_named() {
    let missing = scene_text("").replace(
        "kind = \"starfield\"\ncount = 60\nspot_sigma_px = 0.8\nflux = { distribution = \"power_law\", min = 0.5, max = 20.0, index = 1.2 }",
        "kind = \"image\"\npath = \"no_such.png\"",
    );
    let err =
        simulate(&LoadedScene::parse(&missing, "s.toml", PathBuf::from("/nonexistent")).unwrap())
            .unwrap_err()
            .to_string();
    assert!(err.contains("no_such.png"), "{err}");
    for (from, to, field) in [
        ("exposure_s = 0.5", "exposure_s = -1", "rig.exposure_s"),
        (
            "frequency_hz = 4.0",
            "frequency_hz = inf",
            "motion.translation[1]",
        ),
        ("id = \"b\"", "id = \"a\"", "rig.psd[1].id"),
    ] {
        let text = scene_text("").replace(from, to);
        let err = LoadedScene::parse(&text, "s.toml", PathBuf::from("."))
            .unwrap_err()
            .to_string();
        assert!(err.contains(field), "{field}: {err}");
    }
    let text = scene_text("[effects.read_noise]\nsigma = -1");
    let err = LoadedScene::parse(&text, "s.toml", PathBuf::from("."))
        .unwrap_err()
        .to_string();
    assert!(err.contains("effects.read_noise.sigma"), "{err}");
}

#[test]
fn example_scenes_parse_and_show_their_hard_case() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/scenes");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let mut loaded = LoadedScene::load(&path).unwrap();
        // Few time steps keep the test fast; the blur extent and PSD stream do not depend on them.
        loaded.scene.time_steps = 4;
        let sim = simulate(&loaded).unwrap();
        let invalid = sim.manifest.validity.total_invalid();
        let name = path.file_stem().unwrap().to_str().unwrap().to_string();
        match name.as_str() {
            "large_blur" => assert!(sim.manifest.blur_extent.max_px > 100.0),
            "dropout_burst" => assert!(invalid > 100, "{invalid}"),
            "crossing_feature" => {
                assert!(sim.manifest.effects.iter().any(|e| e.name == "crossing"))
            }
            "strong_background" | "bright_sky" => {
                assert!(sim
                    .manifest
                    .psds
                    .iter()
                    .all(|p| p.background_fraction.unwrap() >= 0.1));
                assert_eq!(invalid, 0, "{name}");
            }
            "lens_distortion" => {
                let shift = sim.manifest.distortion.as_ref().unwrap().corner_shift_px;
                assert!((shift - 5.0).abs() < 0.01, "{shift}");
                assert!(sim.calibration.distortion.is_some());
                assert_eq!(invalid, 0, "{name}");
            }
            "psd_array" => {
                assert!(sim.manifest.psds.iter().any(|p| p.tiles == Some([3, 3])));
                assert_eq!(invalid, 0, "{name}");
            }
            _ => assert_eq!(invalid, 0, "{name}"),
        }
        seen += 1;
    }
    assert!(seen >= 9, "{seen} example scenes");
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]

    /// Any number in any of these fields gives a simulation or an error, never a panic.
    #[test]
    fn odd_numbers_fail_cleanly_or_simulate(
        field in 0usize..8,
        value in proptest::sample::select(vec![
            "0", "-1", "1e308", "-1e308", "nan", "inf", "1e-300", "3", "1e12",
        ]),
    ) {
        let targets = [
            ("velocity = [6.0, -2.0]", format!("velocity = [{value}, -2.0]")),
            ("frequency_hz = 4.0", format!("frequency_hz = {value}")),
            ("active_area_px = 24\nfeature", format!("active_area_px = {value}\nfeature")),
            ("feature_sigma_px = 1.2", format!("feature_sigma_px = {value}")),
            ("mounting_angle_deg = 3.0", format!("mounting_angle_deg = {value}")),
            ("spot_sigma_px = 0.8", format!("spot_sigma_px = {value}")),
            ("velocity = 1.0", format!("velocity = {value}")),
            ("exposure_s = 0.5", format!("exposure_s = {value}")),
        ];
        let (from, to) = &targets[field];
        let text = scene_text("[effects.photon_noise]\nfull_well_e = 1000\n[effects.spot_leaves_area]")
            .replacen(from, to, 1);
        if let Ok(loaded) = LoadedScene::parse(&text, "p.toml", PathBuf::from(".")) {
            let _ = simulate(&loaded);
        }
    }
}
