//! `svdeblur bench service --quick` end to end: a 1 MP capture through a server of this binary,
//! the report holding every field (the capture's size and bytes, each phase's time and the
//! server's peak memory, the job's expected time against its run), and bad input refused
//! before any work.

use std::process::Command;

use serde_json::Value;
use svdeblur::service_bench::{Report, JSON, PAGE};

#[test]
fn the_quick_service_run_reports_every_phase_and_the_servers_memory() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("service");
    let status = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(["bench", "service", "--quick", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(out.join(JSON)).unwrap();
    // Every field is there (the report reads back whole) and none is null.
    let report: Report = serde_json::from_str(&text).unwrap();
    let value: Value = serde_json::from_str(&text).unwrap();
    fn no_nulls(v: &Value, at: &str) {
        match v {
            Value::Null => panic!("{at} is null"),
            Value::Object(m) => m
                .iter()
                .for_each(|(k, v)| no_nulls(v, &format!("{at}.{k}"))),
            Value::Array(a) => a.iter().for_each(|v| no_nulls(v, at)),
            _ => {}
        }
    }
    no_nulls(&value, "report");
    assert!(report.quick);
    let c = &report.capture;
    assert_eq!((c.width, c.height, c.channels, c.bits), (1000, 1000, 1, 16));
    // A 16-bit frame's samples at least, and a stream.
    assert!(c.image_bytes > 1_000_000 && c.psd_bytes > 0, "{c:?}");
    assert!(
        (c.kernel as i64 - c.kernel_target as i64).abs() <= 4,
        "{c:?}"
    );
    // Each phase took time, moved its bytes and the server had memory during it.
    for (name, phase) in [("upload", &report.upload), ("download", &report.download)] {
        assert!(phase.seconds > 0.0 && phase.bytes > 0, "{name}: {phase:?}");
        assert!(phase.server_peak_bytes > 0, "{name}: {phase:?}");
    }
    assert!(report.upload.bytes >= c.image_bytes + c.psd_bytes);
    // The download holds the restored 16-bit frame.
    assert!(report.download.bytes >= 2_000_000, "{:?}", report.download);
    let j = &report.job;
    assert_eq!(
        (j.process.as_str(), j.quality.as_str()),
        ("restore-tv", "balanced")
    );
    assert!(j.run_seconds > 0.0 && j.queue_seconds >= 0.0, "{j:?}");
    assert!(j.client_seconds >= j.run_seconds - 0.01, "{j:?}");
    let expected = svdeblur::presets::Quality::Balanced
        .preset()
        .expected_seconds(c.width, c.height, 1);
    assert!((j.expected_seconds - expected).abs() < 1e-9, "{j:?}");
    assert!((j.expected_error - (j.expected_seconds / j.run_seconds - 1.0)).abs() < 1e-9);
    assert!(j.grid > 0 && j.operator_pairs > 0, "{j:?}");
    // The operator's time, measured in the solver, is part of the run.
    assert!(
        j.operator_seconds > 0.0 && j.operator_seconds < j.run_seconds,
        "{j:?}"
    );
    assert!(
        j.timings_s.contains_key("psf_s") && j.timings_s.contains_key("load_s"),
        "{j:?}"
    );
    assert!(!j.solver_timings_s.is_empty(), "{j:?}");
    // The run's steps happened within it.
    for (step, seconds) in j.timings_s.iter().chain(&j.solver_timings_s) {
        assert!(
            *seconds >= 0.0 && *seconds <= j.run_seconds + 0.05,
            "{step}: {j:?}"
        );
    }
    assert!(j.server_peak_bytes > 0 && j.estimate_bytes > 0, "{j:?}");
    // The job holds the frame and more: its peak is above the idle server's.
    assert!(j.server_peak_bytes > report.server_idle_bytes, "{report:?}");
    let peaks = [
        report.server_idle_bytes,
        report.upload.server_peak_bytes,
        j.server_peak_bytes,
        report.download.server_peak_bytes,
    ];
    assert_eq!(report.server_peak_bytes, *peaks.iter().max().unwrap());
    assert!(report.machine.cores > 0 && report.machine.load_before[0].is_finite());
    let page = std::fs::read_to_string(out.join(PAGE)).unwrap();
    assert!(page.contains("load average"), "{page}");
    assert!(
        page.contains(&format!("{:.1} s against its run", j.expected_seconds)),
        "{page}"
    );
}

#[test]
fn bench_service_refuses_bad_input_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    for args in [
        vec!["--megapixels", "0"],
        vec!["--megapixels", "abc"],
        vec!["--megapixels", "900"],
    ] {
        let output = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
            .args(["bench", "service"])
            .args(&args)
            .arg("--out")
            .arg(dir.path().join("out"))
            .output()
            .unwrap();
        assert!(!output.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&output.stderr);
        assert!(err.contains("--megapixels"), "{args:?}: {err}");
        assert!(!dir.path().join("out").exists(), "{args:?}");
    }
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(["bench", "service", "--quick", "--out"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("--out"));
}
