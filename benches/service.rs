//! Service benchmarks: they measure, print, then check the targets the README states.
//!
//! `cargo bench --bench service`
//!
//! - polling: `GET /jobs/{id}` at 200 requests/s while every worker computes; target p99 < 20 ms.
//! - upload memory: a 20 MP 16-bit TIFF with a 3 x 30,000-sample stream; target: the server's
//!   peak resident memory grows by less than 100 MB.

// The HTTP tests' harness (start the real server on a loopback port, act as a station); the
// benchmark uses only part of it.
#[allow(dead_code)]
#[path = "../tests/api/support.rs"]
mod support;

use std::time::{Duration, Instant};

use serde_json::json;
use support::{fixture, spawn_app};
use svdeblur::io::formats;
use svdeblur::io::image::{encode_image, Image, SampleDepth};

/// A field of /proc/PID/status in kB.
fn status_kb(pid: u32, field: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    text.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap()
}

async fn polling_latency_while_every_worker_is_busy() {
    let app = spawn_app(&["--workers", "2"]);
    let f = fixture(512, 512, 4000, 40.0);
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let mut jobs = Vec::new();
    for _ in 0..8 {
        jobs.push(
            app.job_id(
                "restore-tv",
                json!({"capture": capture, "options": {"iterations": 12}}),
            )
            .await,
        );
    }
    app.wait_status(&jobs[1], "running", Duration::from_secs(60))
        .await;
    let url = app.url(&format!("/jobs/{}", jobs[0]));
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    let mut handles = Vec::new();
    for _ in 0..1000 {
        tick.tick().await;
        let (client, url) = (app.client.clone(), url.clone());
        handles.push(tokio::spawn(async move {
            let t = Instant::now();
            let r = client.get(&url).send().await.unwrap();
            assert!(r.status().is_success());
            r.bytes().await.unwrap();
            t.elapsed()
        }));
    }
    let mut lat = Vec::new();
    for h in handles {
        lat.push(h.await.unwrap());
    }
    lat.sort();
    let p = |q: f64| lat[((lat.len() as f64 * q) as usize).min(lat.len() - 1)];
    let busy = app.get_json("/jobs?status=running").await["jobs"]
        .as_array()
        .unwrap()
        .len();
    eprintln!(
        "GET /jobs/{{id}} at 200/s, {busy} jobs running: p50 {:?}, p99 {:?}, max {:?}",
        p(0.5),
        p(0.99),
        lat[lat.len() - 1]
    );
    assert!(p(0.99) < Duration::from_millis(20), "p99 {:?}", p(0.99));
}

async fn upload_memory_of_a_20_mp_16_bit_tiff() {
    let (w, h) = (5472usize, 3648usize);
    let small = fixture(w, h, 2, 0.0);
    // The calibration of a full frame, a 30,000-sample stream of it, and a 16-bit TIFF.
    let cal = formats::parse_calibration(&small.calibration, "cal").unwrap();
    let t: Vec<f64> = (0..30_000).map(|j| j as f64 / 15_000.0).collect();
    let motion: Vec<_> = t
        .iter()
        .map(|&s| svdeblur::geometry::Affine::translation(3.0 * s, s))
        .collect();
    let features: Vec<[f64; 2]> = cal.psds.iter().map(|p| p.center_px).collect();
    let stream = svdeblur::simulate::render::psd_stream(&cal, &features, &t, &motion, 3.0);
    let mut csv = Vec::new();
    formats::write_psd_csv(&stream, &mut csv).unwrap();
    let plane = (0..w * h)
        .map(|i| ((i * 7919) % 65_536) as f32 / 65_535.0)
        .collect();
    let (_, tiff) = encode_image(
        &Image::gray(w, h, plane, SampleDepth::U16),
        true,
        SampleDepth::U16,
        "big",
    )
    .unwrap();
    eprintln!(
        "upload: {:.1} MB TIFF, {:.1} MB CSV",
        tiff.len() as f64 / 1e6,
        csv.len() as f64 / 1e6
    );

    let app = spawn_app(&[]);
    let cal_id = app.calibration_id(&small.calibration).await;
    let before = status_kb(app.pid(), "VmRSS:");
    let t0 = Instant::now();
    let r = app
        .upload(
            vec![
                ("image", "big.tiff", tiff),
                ("psd", "stream.csv", csv),
                (
                    "meta",
                    "meta.json",
                    json!({"calibration_id": cal_id}).to_string().into_bytes(),
                ),
            ],
            None,
        )
        .await;
    assert_eq!(
        r.status(),
        reqwest::StatusCode::CREATED,
        "{}",
        r.text().await.unwrap()
    );
    let peak = status_kb(app.pid(), "VmHWM:");
    let grew_mb = (peak.saturating_sub(before)) as f64 / 1024.0;
    eprintln!(
        "upload took {:?}; RSS before {} MB, peak {} MB: +{grew_mb:.0} MB",
        t0.elapsed(),
        before / 1024,
        peak / 1024
    );
    assert!(grew_mb < 100.0, "memory grew by {grew_mb:.0} MB");
}

fn main() {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(polling_latency_while_every_worker_is_busy());
    runtime.block_on(upload_memory_of_a_20_mp_16_bit_tiff());
}
