//! `svdeblur bench accuracy` and the quality presets: the benchmark runs end to end on a small
//! scene and writes every output; the committed results (`docs/accuracy-vs-time.json`) hold each preset as
//! a measured point on the Pareto front with the time its expected-time model states; and
//! `svdeblur restore --quality` runs the preset and refuses to mix it with explicit choices.

use svdeblur::simulate::fixtures::scenes;

use std::path::Path;
use std::process::Command;

use scenes::{interior_rmse, scene, write_capture_files, MODERATE};
use svdeblur::io::image::{read_image, ImageLimits};
use svdeblur::presets::Quality;

fn svdeblur() -> Command {
    Command::new(env!("CARGO_BIN_EXE_svdeblur"))
}

/// A 96 x 96 starfield with read and PSD noise and a blur of about 10 px.
const SMALL_SCENE: &str = r#"
seed = 5
time_steps = 60

[source]
kind = "starfield"
count = 40
spot_sigma_px = 1.0
flux = { distribution = "uniform", min = 0.2, max = 1.0 }

[rig]
width = 96
height = 96
exposure_s = 0.2
sample_rate_hz = 15000

[[rig.psd]]
id = "p1"
position_px = [16, 16]
active_area_px = 24

[[rig.psd]]
id = "p2"
position_px = [80, 16]
active_area_px = 24

[[rig.psd]]
id = "p3"
position_px = [16, 80]
active_area_px = 24

[motion]
translation = [{ kind = "constant_velocity", velocity = [30.0, 20.0] }]
rotation_deg = [{ kind = "constant_velocity", velocity = 5.0 }]

[effects.read_noise]
sigma = 0.005

[effects.psd_noise]
sigma_v = 0.001
"#;

#[test]
fn bench_accuracy_writes_tables_csv_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("small.toml");
    std::fs::write(&scene, SMALL_SCENE).unwrap();
    let out_dir = dir.path().join("out");
    let out = svdeblur()
        .args(["bench", "accuracy", "--quick", "--scene"])
        .arg(&scene)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(out_dir.join("accuracy-vs-time.csv")).unwrap();
    let mut reader = csv::Reader::from_reader(csv.as_bytes());
    let headers = reader.headers().unwrap().clone();
    for column in [
        "scene",
        "group",
        "label",
        "psf_seconds",
        "restore_seconds",
        "peak_memory_bytes",
        "psf_memory_bytes",
        "rmse_interior",
        "rmse_full",
        "psnr_db",
        "ssim",
        "pareto",
    ] {
        assert!(headers.iter().any(|h| h == column), "no column {column}");
    }
    let rows: Vec<csv::StringRecord> = reader.records().map(Result::unwrap).collect();
    let field = |r: &csv::StringRecord, name: &str| -> String {
        r[headers.iter().position(|h| h == name).unwrap()].to_string()
    };
    let configurations = svdeblur::accuracy::study::configurations(true).len();
    assert_eq!(rows.len(), configurations);
    let blurred: f64 = field(&rows[0], "rmse_interior").parse().unwrap();
    assert_eq!(field(&rows[0], "method"), "none");
    // Every restoration beats the blurred image here (the sensor-extension rows their own
    // variant's blurred image, and never on the front), and some lie on the front.
    let mut sensor_rows = 0;
    for r in &rows[1..] {
        let rmse: f64 = field(r, "rmse_interior").parse().unwrap();
        if field(r, "group") == "sensors" {
            sensor_rows += 1;
            let ratio: f64 = field(r, "rmse_ratio").parse().unwrap();
            assert!(ratio < 1.0, "{}: {ratio}", field(r, "label"));
            assert_eq!(field(r, "pareto"), "false", "{}", field(r, "label"));
            assert!(field(r, "psf_seconds").parse::<f64>().unwrap() > 0.0);
        } else {
            assert!(rmse < blurred, "{}: {rmse} vs {blurred}", field(r, "label"));
        }
        let ssim: f64 = field(r, "ssim").parse().unwrap();
        assert!(ssim > 0.0 && ssim <= 1.0);
        assert!(field(r, "peak_memory_bytes").parse::<u64>().unwrap() > 0);
    }
    // Background compensated, the PSD array, the lens through the model (`--quick`).
    assert_eq!(sensor_rows, 3);
    // Every restoration row gives its grid's measured error; a tolerance row's grid meets it
    // (or is the largest grid allowed).
    let mut tolerance_rows = 0;
    for r in rows.iter().filter(|r| field(r, "method") != "none") {
        let error: f64 = field(r, "psf_error").parse().unwrap();
        assert!(
            (0.0..=1.0).contains(&error),
            "{}: {error}",
            field(r, "label")
        );
        if field(r, "group") == "tolerance" {
            tolerance_rows += 1;
            let label = field(r, "label");
            let tolerance: f64 = label.rsplit(' ').next().unwrap().parse().unwrap();
            let grid: usize = field(r, "grid").parse().unwrap();
            assert!(
                error <= tolerance || grid == 64,
                "{label}: {error} on {grid}"
            );
        }
    }
    assert!(tolerance_rows > 0);
    assert!(rows.iter().any(|r| field(r, "pareto") == "true"));
    let page = std::fs::read_to_string(out_dir.join("accuracy-vs-time.md")).unwrap();
    for heading in [
        "### Table 2",
        "### Grid size G",
        "### Quality presets",
        "### Sensor extensions",
        "### PSF tolerance",
        "### Prior and per-pixel PSF",
        "every pixel + RL",
        "## PSF for every pixel against the grid",
    ] {
        assert!(page.contains(heading), "the page lacks {heading}");
    }
    let plot = read_image(
        &out_dir.join("accuracy-vs-time.png"),
        &ImageLimits::default(),
    )
    .unwrap();
    assert_eq!((plot.width, plot.height), (660 + 300, 640));
    let cost = std::fs::read_to_string(out_dir.join("accuracy-vs-time-psf-cost.csv")).unwrap();
    assert_eq!(cost.lines().count(), 2);
}

#[test]
fn bench_accuracy_replot_redraws_the_committed_plot_from_its_json() {
    let dir = tempfile::tempdir().unwrap();
    let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs");
    std::fs::copy(
        docs.join("accuracy-vs-time.json"),
        dir.path().join("accuracy-vs-time.json"),
    )
    .unwrap();
    let out = svdeblur()
        .args(["bench", "accuracy", "--replot", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let plot = dir.path().join("accuracy-vs-time.png");
    let drawn = read_image(&plot, &ImageLimits::default()).unwrap();
    // One panel per scene of the committed results.
    let scenes = committed_results()["scenes"].as_array().unwrap().len();
    assert_eq!((drawn.width, drawn.height), (scenes * 660 + 300, 640));
    // The committed plot is this drawing of the committed results.
    assert_eq!(
        std::fs::read(&plot).unwrap(),
        std::fs::read(docs.join("accuracy-vs-time.png")).unwrap(),
        "docs/accuracy-vs-time.png is stale: run `svdeblur bench accuracy --out docs --replot`"
    );
    // Nothing else is written, and --replot runs nothing (no scene can be named with it).
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    let refused = svdeblur()
        .args(["bench", "accuracy", "--replot", "--quick", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!refused.status.success());
}

fn committed_results() -> serde_json::Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/accuracy-vs-time.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn presets_are_measured_points_on_the_committed_pareto_front() {
    let results = committed_results();
    assert_eq!(results["quick"], false, "commit the full run");
    let natural = results["scenes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["scene"] == "natural")
        .expect("the natural scene");
    let megapixels =
        natural["frame"][0].as_f64().unwrap() * natural["frame"][1].as_f64().unwrap() / 1e6;
    for quality in Quality::ALL {
        let preset = quality.preset();
        let label = format!("preset {}", quality.as_str());
        let row = natural["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["label"] == label.as_str())
            .unwrap_or_else(|| panic!("no row {label}"));
        // The grid was chosen for the preset's tolerance, and met it.
        let error = row["psf_error"]
            .as_f64()
            .unwrap_or_else(|| panic!("{label}: psf_error"));
        assert!(
            error <= preset.tolerance,
            "{label}: interpolation error {error}"
        );
        assert_eq!(row["iterations"], preset.iterations, "{label}");
        assert_eq!(
            row["method"],
            serde_json::to_value(preset.method).unwrap(),
            "{label}"
        );
        assert_eq!(row["pareto"], true, "{label} is not on the front");
        let measured = row["total_seconds"].as_f64().unwrap() / megapixels;
        assert!(
            (measured - preset.seconds_per_megapixel).abs() <= 0.15 * measured,
            "{label}: measured {measured:.2} s/MP, preset states {}",
            preset.seconds_per_megapixel
        );
    }
}

#[test]
fn readme_headline_is_the_committed_run() {
    let results: Vec<svdeblur::accuracy::study::SceneResult> =
        serde_json::from_value(committed_results()["scenes"].clone()).unwrap();
    let headline = svdeblur::accuracy::report::headline(&results);
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    assert!(
        readme.contains(&headline),
        "README's accuracy table differs from docs/accuracy-vs-time.json; paste:\n{headline}"
    );
}

#[test]
fn restore_with_a_quality_preset() {
    let s = scene(128, MODERATE, 0.005, 3);
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name);
    write_capture_files(&s, dir.path()).unwrap();
    let restore = |extra: &[&str]| {
        svdeblur()
            .args(["restore", "--image"])
            .arg(p("blurred.png"))
            .arg("--psd")
            .arg(p("psd.csv"))
            .arg("--calibration")
            .arg(p("cal.json"))
            .arg("--out")
            .arg(p("restored.png"))
            .arg("--report")
            .arg(p("report.json"))
            .args(extra)
            .output()
            .unwrap()
    };
    let out = restore(&["--quality", "fast"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("quality fast") && stderr.contains("expected about"));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("report.json")).unwrap()).unwrap();
    let fast = Quality::Fast.preset();
    let chosen = &report["psf"]["choice"];
    assert_eq!(chosen["tolerance"], fast.tolerance, "{chosen}");
    assert!(report["psf"]["gx"].as_u64().unwrap() >= 1);
    assert!(report["iterations"].as_u64().unwrap() <= fast.iterations as u64);
    let restored = read_image(&p("restored.png"), &ImageLimits::default()).unwrap();
    let ratio =
        interior_rmse(&s, &restored.channels[0]) / interior_rmse(&s, &s.blurred.channels[0]);
    assert!(ratio < 0.8, "{ratio}");

    let out = restore(&["--quality", "best", "--grid", "5"]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--quality") && stderr.contains("--grid"),
        "{stderr}"
    );
}
