//! Service benchmarks: they measure, print, then check the targets the README states.
//!
//! `cargo bench --bench service`
//!
//! - polling: `GET /jobs/{id}` at 200 requests/s while every worker computes; target p99 < 20 ms.
//! - upload memory: a 20 MP 16-bit TIFF with a 3 x 30,000-sample stream; target: the server's
//!   peak resident memory grows by less than 100 MB.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Map};
use svdeblur::client::{Backoff, CaptureFiles, Client};
use svdeblur::io::formats;
use svdeblur::io::image::{encode_image, Image, SampleDepth};
use svdeblur::service::local::LocalServer;
use svdeblur::simulate::fixtures::scenes;

/// The server under test, started from the binary cargo built for this benchmark.
fn server(args: &[&str]) -> LocalServer {
    LocalServer::start(Path::new(env!("CARGO_BIN_EXE_svdeblur")), args).expect("server starts")
}

fn client(server: &LocalServer) -> Client {
    Client::new(&server.address, None, Backoff::default()).expect("client")
}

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
    let app = server(&["--workers", "2"]);
    let station = client(&app);
    // A 512 x 512 capture blurred by exact warp-and-integrate motion, as a station's files.
    let dir = tempfile::tempdir().unwrap();
    let scene = scenes::scene(512, scenes::HEAVY, 0.01, 1);
    scenes::write_capture_files(&scene, dir.path()).unwrap();
    let cal = station
        .calibration(dir.path().join("cal.json").to_str().unwrap())
        .await
        .unwrap();
    let files = CaptureFiles {
        image: dir.path().join("blurred.png"),
        psd: dir.path().join("psd.csv"),
        capture: None,
    };
    let capture = station.upload(&files, &cal).await.unwrap();
    let mut jobs = Vec::new();
    // Different iteration counts: the same request would be answered with the same job.
    for i in 0..8 {
        let mut inputs = Map::new();
        inputs.insert("iterations".into(), json!(12 + i));
        jobs.push(
            station
                .execute("restore-tv", &capture, inputs)
                .await
                .unwrap(),
        );
    }
    let start = Instant::now();
    while station.status(&jobs[1]).await.unwrap()["status"] != "running" {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "second job never ran"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let http = reqwest::Client::new();
    let url = format!("{}/jobs/{}", app.address, jobs[0]);
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    let mut handles = Vec::new();
    for _ in 0..1000 {
        tick.tick().await;
        let (client, url) = (http.clone(), url.clone());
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
    let running: serde_json::Value = http
        .get(format!("{}/jobs?status=running", app.address))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let busy = running["jobs"].as_array().unwrap().len();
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
    let cal = scenes::calibration(w, h);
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

    let dir = tempfile::tempdir().unwrap();
    let files = CaptureFiles {
        image: dir.path().join("big.tiff"),
        psd: dir.path().join("stream.csv"),
        capture: None,
    };
    std::fs::write(&files.image, tiff).unwrap();
    std::fs::write(&files.psd, csv).unwrap();
    let cal_path = dir.path().join("cal.json");
    std::fs::write(&cal_path, formats::calibration_to_json(&cal)).unwrap();

    let app = server(&[]);
    let station = client(&app);
    let cal_id = station
        .calibration(cal_path.to_str().unwrap())
        .await
        .unwrap();
    let before = status_kb(app.pid(), "VmRSS:");
    let t0 = Instant::now();
    station.upload(&files, &cal_id).await.unwrap();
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
