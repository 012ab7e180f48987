//! `svdeblur bench scale` end to end on a tiny frame: every configuration runs in its own child
//! process and the run writes its page, CSV and chart, the CSV with the documented columns and
//! positive times for every stage.

use std::process::Command;

use svdeblur::scaling::{CSV, CSV_COLUMNS, PAGE, PLOT};

#[test]
fn bench_scale_on_a_tiny_frame_writes_its_table_and_chart() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("scaling");
    let status = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(["bench", "scale", "--sizes", "0.06", "--kernels", "15"])
        .args(["--repeats", "1", "--no-peer", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    for file in [PAGE, CSV, PLOT] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    let mut reader = csv::Reader::from_path(out.join(CSV)).unwrap();
    let header: Vec<String> = reader.headers().unwrap().iter().map(String::from).collect();
    assert_eq!(header, CSV_COLUMNS);
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let rows: Vec<csv::StringRecord> = reader.records().map(|r| r.unwrap()).collect();
    // Gray and RGB of the one frame and kernel.
    assert_eq!(rows.len(), 2);
    let channels: Vec<&str> = rows.iter().map(|r| &r[col("channels")]).collect();
    assert_eq!(channels, ["1", "3"]);
    for r in &rows {
        assert_eq!(&r[col("status")], "measured", "{r:?}");
        assert_eq!(&r[col("width")], "245");
        for stage in ["psf_seconds", "pair_seconds", "tv_seconds"] {
            let v: f64 = r[col(stage)].parse().unwrap();
            assert!(v > 0.0 && v.is_finite(), "{stage} = {v}");
        }
        let peak: u64 = r[col("peak_bytes")].parse().unwrap();
        assert!(peak > 1_000_000, "{peak}");
        let k: usize = r[col("kernel")].parse().unwrap();
        assert!((13..=17).contains(&k), "kernel {k}");
    }
    let page = std::fs::read_to_string(out.join(PAGE)).unwrap();
    assert!(page.contains("Measured at commit"), "{page}");
    assert!(page.contains("not run (--no-peer)"), "{page}");
    assert!(page.contains("| 0.06 MP (245 x 245) | gray | "), "{page}");
}

#[test]
fn bench_scale_refuses_bad_sizes_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(["bench", "scale", "--sizes", "0,4", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("--sizes"), "{err}");
    assert!(!dir.path().join(CSV).exists());
}
