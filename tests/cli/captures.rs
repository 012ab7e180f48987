//! Captures as ground stations send them, through `svdeblur psf` and `svdeblur restore`: a
//! logger's stream whose last sample is one period short of the exposure end, capture and
//! calibration records with fields of their own, images other tools wrote (alpha channels,
//! georeferenced TIFFs, tagged PNGs) whose metadata must reach the restored frame, and
//! `bench accuracy --scene` resolving a scene's paths against its folder.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;
use svdeblur::geometry::Affine;
use svdeblur::io::formats;
use svdeblur::io::image::{read_image, write_image, Image, ImageLimits, SampleDepth};
use svdeblur::simulate::fixtures::rig::rig;
use svdeblur::simulate::render::psd_stream;

fn svdeblur() -> Command {
    Command::new(env!("CARGO_BIN_EXE_svdeblur"))
}

fn data(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(path)
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A rig's files for a `width` x `height` frame in `dir`: `cal.json` (with a field of the
/// station's own at the top and in a PSD entry) and `psd.csv`, `samples` samples at `rate` Hz
/// from t = 0 with times written to six decimals as a logger does.
fn rig_files(dir: &Path, width: usize, height: usize, samples: usize, rate: f64) {
    let r = rig(width, height);
    let t: Vec<f64> = (0..samples)
        .map(|j| (j as f64 / rate * 1e6).round() / 1e6)
        .collect();
    let span = t[samples - 1];
    let maps: Vec<Affine> = t
        .iter()
        .map(|&tj| Affine::translation(1.5 * tj / span, 0.5 * tj / span))
        .collect();
    let stream = psd_stream(&r.calibration, &r.features, &t, &maps, 3.0);
    let mut csv = Vec::new();
    formats::write_psd_csv(&stream, &mut csv).unwrap();
    std::fs::write(dir.join("psd.csv"), csv).unwrap();
    let mut cal: Value =
        serde_json::from_str(&formats::calibration_to_json(&r.calibration)).unwrap();
    cal["rig_serial"] = "B-2".into();
    cal["psds"][0]["temperature_c"] = 21.5.into();
    std::fs::write(dir.join("cal.json"), cal.to_string()).unwrap();
}

fn gray_image(path: &Path, width: usize, height: usize) {
    let plane = (0..width * height)
        .map(|i| 0.3 + 0.4 * (((i % width) / 4 + (i / width) / 4) % 2) as f32)
        .collect();
    write_image(
        &Image::gray(width, height, plane, SampleDepth::U16),
        path,
        SampleDepth::U16,
    )
    .unwrap();
}

fn run(dir: &Path, args: &[&str]) -> Output {
    svdeblur().current_dir(dir).args(args).output().unwrap()
}

#[test]
fn a_window_overhanging_the_stream_by_a_sample_is_clamped_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // 2.0 s at 15 kHz from t = 0: 30,000 samples, the last written 1.999933.
    rig_files(d, 64, 64, 30_000, 15_000.0);
    gray_image(&d.join("blurred.png"), 64, 64);
    let capture = |body: &str| std::fs::write(d.join("capture.json"), body).unwrap();
    capture(
        r#"{"exposure_start_s": 0.0, "exposure_end_s": 2.0, "camera_serial": "A-17",
            "exposure_end": 2.0, "gps": {"lat": 47.1, "lon": 8.5}}"#,
    );
    let base = [
        "--psd",
        "psd.csv",
        "--calibration",
        "cal.json",
        "--capture",
        "capture.json",
        "--grid",
        "3",
    ];
    let psf = |extra: &[&str]| {
        let mut args = vec!["psf"];
        args.extend_from_slice(&base);
        args.extend_from_slice(&["--out", "psf"]);
        args.extend_from_slice(extra);
        run(d, &args)
    };
    let out = psf(&[]);
    assert!(out.status.success(), "{}", stderr(&out));
    let warnings = json(&d.join("psf/psf_grid.json"))["motion"]["warnings"].clone();
    let expect_warnings = |warnings: &Value, what: &str| {
        let list: Vec<&str> = warnings
            .as_array()
            .unwrap()
            .iter()
            .map(|w| w.as_str().unwrap())
            .collect();
        for words in [
            &[
                "exposure_end_s = 2 s",
                "after the stream's last sample at 1.999933 s",
                "clamped",
            ][..],
            &["capture: field 'camera_serial' is not used"],
            &["'exposure_end'", "did you mean 'exposure_end_s'?"],
            &["capture: field 'gps'"],
            &["calibration: field 'rig_serial'"],
            &["calibration psds[id=p0]: field 'temperature_c'"],
        ] {
            assert!(
                list.iter().any(|w| words.iter().all(|x| w.contains(x))),
                "{what}: no warning with {words:?} in {list:?}"
            );
        }
    };
    expect_warnings(&warnings, "psf_grid.json");
    assert_eq!(
        json(&d.join("psf/psf_grid.json"))["motion"]["window_s"],
        serde_json::json!([0.0, 1.999933])
    );

    let out = run(
        d,
        &[
            "restore",
            "--image",
            "blurred.png",
            "--psd",
            "psd.csv",
            "--calibration",
            "cal.json",
            "--capture",
            "capture.json",
            "--grid",
            "3",
            "--iterations",
            "2",
            "--out",
            "restored.png",
            "--report",
            "report.json",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("warning: exposure_end_s"),
        "{}",
        stderr(&out)
    );
    let report = json(&d.join("report.json"));
    expect_warnings(&report["warnings"], "report.json");
    expect_warnings(&report["motion"]["warnings"], "report.json motion");

    // Half a second over: refused, naming the end, the distance and the stream's range.
    capture(r#"{"exposure_start_s": 0.0, "exposure_end_s": 2.5}"#);
    let out = psf(&[]);
    assert!(!out.status.success());
    let msg = stderr(&out);
    for words in [
        "capture: exposure_end_s: exposure_end_s = 2.5 s is outside the stream",
        "0.500067 s (",
        "samples) after the stream's last sample at 1.999933 s",
        "the stream covers [0, 1.999933] s",
    ] {
        assert!(msg.contains(words), "'{words}' not in: {msg}");
    }
    // A larger tolerance on the command line accepts it ...
    let out = psf(&["--window-tolerance-s", "0.6"]);
    assert!(out.status.success(), "{}", stderr(&out));
    // ... unless the capture states its own.
    capture(r#"{"exposure_end_s": 2.5, "window_tolerance_s": 0.0001}"#);
    let out = psf(&["--window-tolerance-s", "0.6"]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("tolerance 0.0001 s"),
        "{}",
        stderr(&out)
    );
    let out = psf(&["--window-tolerance-s=-1"]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("window-tolerance-s"),
        "{}",
        stderr(&out)
    );
}

/// Runs `python3 tests/data/compare_metadata.py input output`; without its packages the check
/// is skipped with a notice, except under `CI=true` (`.ci/run` installs them).
pub fn compare_metadata(input: &Path, output: &Path) {
    let installed = Command::new("python3")
        .args(["-c", "import rasterio, tifffile, PIL"])
        .status()
        .is_ok_and(|s| s.success());
    if !installed {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "rasterio, tifffile or Pillow is missing (.ci/run installs them: pip install rasterio tifffile pillow)"
        );
        eprintln!("rasterio, tifffile or Pillow not installed: metadata comparison skipped");
        return;
    }
    let out = Command::new("python3")
        .arg(data("compare_metadata.py"))
        .arg(input)
        .arg(output)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{} lost metadata of {}:\n{}{}",
        output.display(),
        input.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn restore(d: &Path, image: &Path, out: &str) -> Value {
    let o = svdeblur()
        .current_dir(d)
        .args(["restore", "--image"])
        .arg(image)
        .args([
            "--psd",
            "psd.csv",
            "--calibration",
            "cal.json",
            "--grid",
            "3",
            "--iterations",
            "2",
            "--out",
            out,
            "--report",
            "report.json",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    json(&d.join("report.json"))
}

#[test]
fn restore_keeps_the_metadata_of_tiffs_and_pngs_other_tools_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    rig_files(d, 64, 48, 400, 2000.0);
    // GeoTIFF (GDAL's georeferencing), GDAL metadata and nodata, descriptive tags, EXIF, GPS,
    // XMP and ICC, written by Pillow: all of it in the restored TIFF.
    let geo = data("metadata/georeferenced.tif");
    let report = restore(d, &geo, "restored.tif");
    compare_metadata(&geo, &d.join("restored.tif"));
    let restored = read_image(&d.join("restored.tif"), &ImageLimits::default()).unwrap();
    let input = read_image(&geo, &ImageLimits::default()).unwrap();
    // Every input field is in the output with its value (TIFF's required resolution fields are
    // added where the input had none), and so are the EXIF and GPS directories.
    for (tag, field) in &input.metadata.ifd.fields {
        assert_eq!(
            restored.metadata.ifd.fields.get(tag),
            Some(field),
            "tag {tag}"
        );
    }
    assert_eq!(restored.metadata.ifd.sub, input.metadata.ifd.sub);
    assert_eq!(restored.metadata.ifd.sub.len(), 2);
    assert!(
        !report["warnings"].to_string().contains("not kept"),
        "{report}"
    );

    // The same georeferencing from a big-endian, LZW-compressed TIFF tifffile wrote.
    let big = data("metadata/bigendian.tif");
    restore(d, &big, "restored_big.tif");
    compare_metadata(&big, &d.join("restored_big.tif"));

    // Written as PNG, what PNG can hold stays and the georeferencing is named as lost.
    let report = restore(d, &geo, "restored.png");
    let warnings = report["warnings"].to_string();
    assert!(
        warnings.contains("PNG cannot hold") && warnings.contains("GeoKeyDirectory"),
        "{warnings}"
    );
    let png = read_image(&d.join("restored.png"), &ImageLimits::default()).unwrap();
    for tag in [270, 271, 272, 306, 700, 34675] {
        assert_eq!(
            png.metadata.ifd.fields.get(&tag),
            input.metadata.ifd.fields.get(&tag),
            "tag {tag}"
        );
    }
    assert_eq!(png.metadata.ifd.sub, input.metadata.ifd.sub);

    // A PNG's ICC, EXIF and text chunks stay in the PNG restored from it.
    let tagged = data("metadata/tagged.png");
    restore(d, &tagged, "restored_tagged.png");
    compare_metadata(&tagged, &d.join("restored_tagged.png"));

    // An RGBA PNG: the alpha channel is dropped, and the report says so.
    let report = restore(d, &data("images/rgba_u8.png"), "rgb.png");
    assert!(
        report["warnings"]
            .to_string()
            .contains("the alpha channel dropped"),
        "{report}"
    );
    let rgb = read_image(&d.join("rgb.png"), &ImageLimits::default()).unwrap();
    assert_eq!(rgb.channels.len(), 3);
}

#[test]
fn bench_accuracy_resolves_a_scenes_paths_against_its_folder() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir_all(d.join("scenes")).unwrap();
    std::fs::create_dir_all(d.join("images")).unwrap();
    std::fs::create_dir_all(d.join("elsewhere")).unwrap();
    gray_image(&d.join("images/sharp.png"), 64, 64);
    let scene = r#"
seed = 3
time_steps = 20

[source]
kind = "image"
path = "../images/sharp.png"

[rig]
width = 48
height = 48
exposure_s = 0.05
sample_rate_hz = 2000

[[rig.psd]]
id = "p1"
position_px = [10, 10]
active_area_px = 12

[[rig.psd]]
id = "p2"
position_px = [38, 12]
active_area_px = 12

[[rig.psd]]
id = "p3"
position_px = [12, 38]
active_area_px = 12

[motion]
translation = [{ kind = "constant_velocity", velocity = [40.0, 20.0] }]
"#;
    std::fs::write(d.join("scenes/small.toml"), scene).unwrap();
    // Run from another folder, naming the scene by a relative path.
    let out = svdeblur()
        .current_dir(d.join("elsewhere"))
        .args([
            "bench",
            "accuracy",
            "--quick",
            "--scene",
            "../scenes/small.toml",
            "--out",
            "out",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let csv = std::fs::read_to_string(d.join("elsewhere/out/accuracy-vs-time.csv")).unwrap();
    assert!(csv.lines().nth(1).unwrap().starts_with("small,"), "{csv}");
}
