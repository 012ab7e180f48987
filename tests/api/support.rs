//! Helpers for the black-box HTTP tests (zero2prod's `spawn_app` style): start the real
//! `svdeblur serve` binary on 127.0.0.1 port 0 with a fresh data directory
//! (`service::local::LocalServer`, which the service benchmark uses too), and talk to it over
//! HTTP with methods that read like a ground station's actions. Test data is made here with the
//! crate's own writers and the exact simulator (`simulate::render`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use reqwest::multipart::{Form, Part};
use reqwest::{Response, StatusCode};
use serde_json::{json, Value};
use svdeblur::geometry::Affine;
use svdeblur::io::formats;
use svdeblur::io::image::{encode_image, Image, SampleDepth};
use svdeblur::sensor::calibration::{CalibrationRecord, ImageSize, PsdRecord};
use svdeblur::sensor::Calibration;
use svdeblur::service::local::LocalServer;
use svdeblur::simulate::render::{psd_stream, warp_integrate, Canvas};

/// A running server process and a client for it.
pub struct TestApp {
    pub address: String,
    pub client: reqwest::Client,
    pub data_dir: PathBuf,
    pub token: Option<String>,
    server: LocalServer,
}

/// The svdeblur binary under test.
pub fn binary() -> &'static str {
    env!("CARGO_BIN_EXE_svdeblur")
}

fn test_app(server: LocalServer) -> TestApp {
    TestApp {
        address: server.address.clone(),
        client: reqwest::Client::new(),
        data_dir: server.data_dir.clone(),
        token: None,
        server,
    }
}

/// Starts `svdeblur serve` on a fresh data directory.
pub fn spawn_app(extra: &[&str]) -> TestApp {
    test_app(LocalServer::start(Path::new(binary()), extra).expect("server starts"))
}

/// Starts `svdeblur serve` on `data_dir` (which may hold a previous run's data).
pub fn spawn_app_in(data_dir: &Path, extra: &[&str]) -> TestApp {
    test_app(LocalServer::start_in(Path::new(binary()), data_dir, extra).expect("server starts"))
}

/// Starts `svdeblur serve` on `data_dir` with the environment variables `env` set too.
pub fn spawn_app_with_env(data_dir: &Path, extra: &[&str], env: &[(&str, String)]) -> TestApp {
    test_app(
        LocalServer::start_with_env(Path::new(binary()), data_dir, extra, env)
            .expect("server starts"),
    )
}

/// `svdeblur token create --station NAME --data-dir D`: the printed token.
pub fn create_token(data_dir: &Path, station: &str) -> String {
    let out = Command::new(binary())
        .args(["token", "create", "--station", station, "--data-dir"])
        .arg(data_dir)
        .output()
        .expect("token command runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let token = String::from_utf8(out.stdout).unwrap().trim().to_string();
    assert!(token.starts_with("svd_") && token.len() > 60, "{token}");
    token
}

impl TestApp {
    /// The URL of `path` on the server, or `path` itself when it is absolute (an href the
    /// server returned).
    pub fn url(&self, path: &str) -> String {
        if path.starts_with("http://") || path.starts_with("https://") {
            path.to_string()
        } else {
            format!("{}{path}", self.address)
        }
    }

    /// The same server, acting as another station.
    pub fn with_token(mut self, token: &str) -> Self {
        self.token = Some(token.to_string());
        self
    }

    fn auth(&self, r: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    pub async fn get(&self, path: &str) -> Response {
        self.auth(self.client.get(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    pub async fn delete(&self, path: &str) -> Response {
        self.auth(self.client.delete(self.url(path)))
            .send()
            .await
            .expect("request")
    }

    pub async fn get_json(&self, path: &str) -> Value {
        let r = self.get(path).await;
        assert_eq!(r.status(), StatusCode::OK, "GET {path}");
        r.json().await.expect("json")
    }

    /// The `report.json` of finished job `job`, fetched by the href of its results document.
    pub async fn job_report(&self, job: &str) -> Value {
        let results = self.get_json(&format!("/jobs/{job}/results")).await;
        let href = results["report.json"]["href"]
            .as_str()
            .expect("a restoration's results list report.json");
        self.get(href)
            .await
            .json()
            .await
            .expect("report.json is JSON")
    }

    pub async fn post_calibration(&self, body: &str) -> Response {
        self.post_calibration_with_key(body, None).await
    }

    /// `POST /calibrations`, with an `Idempotency-Key` if given.
    pub async fn post_calibration_with_key(&self, body: &str, key: Option<&str>) -> Response {
        let mut r = self
            .auth(self.client.post(self.url("/calibrations")))
            .header("content-type", "application/json")
            .body(body.to_string());
        if let Some(k) = key {
            r = r.header("Idempotency-Key", k);
        }
        r.send().await.expect("request")
    }

    /// Stores a calibration and returns its id.
    pub async fn calibration_id(&self, body: &str) -> String {
        let r = self.post_calibration(body).await;
        assert_eq!(r.status(), StatusCode::CREATED);
        r.json::<Value>().await.unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string()
    }

    /// `POST /captures` with the given parts (name, file name, bytes).
    pub async fn upload(&self, parts: Vec<(&str, &str, Vec<u8>)>, key: Option<&str>) -> Response {
        self.try_upload(parts, key).await.expect("request")
    }

    /// [`Self::upload`], `Err` when the server closed the connection while the body was still
    /// being written (a body refused from its headers).
    pub async fn try_upload(
        &self,
        parts: Vec<(&str, &str, Vec<u8>)>,
        key: Option<&str>,
    ) -> reqwest::Result<Response> {
        let mut form = Form::new();
        for (name, file, bytes) in parts {
            form = form.part(
                name.to_string(),
                Part::bytes(bytes).file_name(file.to_string()),
            );
        }
        let mut r = self
            .auth(self.client.post(self.url("/captures")))
            .multipart(form);
        if let Some(k) = key {
            r = r.header("Idempotency-Key", k);
        }
        r.send().await
    }

    /// Uploads a fixture with `meta` and returns the capture id.
    pub async fn capture_id(&self, f: &Fixture, meta: Value) -> String {
        let r = self.upload(f.parts(meta), None).await;
        let status = r.status();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, StatusCode::CREATED, "{body}");
        body["id"].as_str().unwrap().to_string()
    }

    pub async fn execute(&self, process: &str, body: Value) -> Response {
        self.auth(
            self.client
                .post(self.url(&format!("/processes/{process}/execution"))),
        )
        .header("Prefer", "respond-async")
        .json(&body)
        .send()
        .await
        .expect("request")
    }

    /// Queues a job and returns its id.
    pub async fn job_id(&self, process: &str, inputs: Value) -> String {
        let r = self.execute(process, json!({ "inputs": inputs })).await;
        let status = r.status();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, StatusCode::CREATED, "{body}");
        body["jobID"].as_str().unwrap().to_string()
    }

    /// Polls `GET /jobs/{id}` until the job is final (or `timeout`).
    pub async fn wait_final(&self, id: &str, timeout: Duration) -> Value {
        let start = Instant::now();
        loop {
            let job = self.get_json(&format!("/jobs/{id}")).await;
            if ["successful", "failed", "dismissed"].contains(&job["status"].as_str().unwrap()) {
                return job;
            }
            assert!(
                start.elapsed() < timeout,
                "job {id} not final after {timeout:?}: {job}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Polls until the job has the given status.
    pub async fn wait_status(&self, id: &str, status: &str, timeout: Duration) -> Value {
        self.wait_field(id, "status", status, timeout).await
    }

    /// Polls until the job's statusInfo has `field` (e.g. `stage`) equal to `value`.
    pub async fn wait_field(&self, id: &str, field: &str, value: &str, timeout: Duration) -> Value {
        let start = Instant::now();
        loop {
            let job = self.get_json(&format!("/jobs/{id}")).await;
            if job[field] == value {
                return job;
            }
            assert!(
                start.elapsed() < timeout,
                "job {id} never {field} {value}: {job}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// SIGKILL (kill -9): nothing is flushed or cleaned up.
    pub fn kill9(&mut self) {
        self.server.kill().expect("kill");
    }

    /// SIGTERM and wait for the process to exit; returns whether it exited successfully.
    pub fn terminate(&mut self) -> bool {
        self.server.terminate().expect("terminate")
    }

    pub fn log(&self) -> String {
        self.server.log()
    }
}

/// Where OGC API - Processes - Part 1 1.0 puts its exception types.
pub const OGC_EXCEPTION_BASE: &str =
    "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/";
/// The exception types of Part 1 the service uses.
pub const OGC_EXCEPTIONS: [&str; 3] = ["no-such-process", "no-such-job", "result-not-ready"];

/// Asserts that `r` is an RFC 9457 problem with `status`, and returns its body.
pub async fn assert_problem(r: Response, status: StatusCode) -> Value {
    assert_eq!(
        r.headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string()),
        Some("application/problem+json".into()),
        "status {}",
        r.status()
    );
    let got = r.status();
    let body: Value = r.json().await.expect("problem body");
    assert_eq!(got, status, "{body}");
    assert_eq!(body["status"], status.as_u16(), "{body}");
    // Our own URN, or one of the exception types OGC API - Processes - Part 1 defines.
    let kind = body["type"].as_str().unwrap();
    assert!(
        kind.starts_with("urn:svdeblur:problem:")
            || OGC_EXCEPTIONS
                .iter()
                .any(|e| kind == format!("{OGC_EXCEPTION_BASE}{e}")),
        "{body}"
    );
    assert!(!body["detail"].as_str().unwrap().is_empty(), "{body}");
    body
}

/// A consistent capture: calibration, blurred image, PSD stream.
pub struct Fixture {
    pub calibration: String,
    pub image_png: Vec<u8>,
    pub psd_csv: Vec<u8>,
}

impl Fixture {
    /// The same capture with every PSD sum reading below the valid 1-6 V: no sample can be
    /// trusted, so a job on it fails (in the motion stage).
    pub fn with_dark_psd(mut self) -> Self {
        let csv = String::from_utf8(self.psd_csv.clone()).unwrap();
        let dark: Vec<String> = csv
            .lines()
            .enumerate()
            .map(|(i, line)| {
                if i == 0 {
                    return line.to_string();
                }
                let cells: Vec<&str> = line.split(',').collect();
                cells
                    .iter()
                    .enumerate()
                    .map(|(c, v)| if c > 0 && c % 3 == 0 { "0.2" } else { v })
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .collect();
        self.psd_csv = (dark.join("\n") + "\n").into_bytes();
        self
    }

    /// The three upload parts with `meta`.
    pub fn parts(&self, meta: Value) -> Vec<(&'static str, &'static str, Vec<u8>)> {
        vec![
            ("image", "blurred.png", self.image_png.clone()),
            ("psd", "stream.csv", self.psd_csv.clone()),
            ("meta", "meta.json", meta.to_string().into_bytes()),
        ]
    }
}

/// A `width` x `height` capture with three PSDs, `samples` samples over 0.2 s, and a shift of
/// `shift_px` with a small rotation during the exposure.
pub fn fixture(width: usize, height: usize, samples: usize, shift_px: f64) -> Fixture {
    let (w, h) = (width as f64, height as f64);
    let features = [[0.2 * w, 0.25 * h], [0.8 * w, 0.25 * h], [0.5 * w, 0.8 * h]];
    let record = CalibrationRecord {
        image: ImageSize {
            width: width as u32,
            height: height as u32,
        },
        psds: features
            .iter()
            .enumerate()
            .map(|(i, f)| PsdRecord {
                id: format!("p{i}"),
                pairs: vec![],
                scale_px_per_v: Some(4.0 + i as f64),
                theta_rad: Some(0.05 * i as f64),
                center_px: Some(*f),
                ..Default::default()
            })
            .collect(),
        distortion: None,
        extra: Default::default(),
    };
    let calibration = serde_json::to_string(&record).unwrap();
    let cal = Calibration::from_record(&record).unwrap();
    let t: Vec<f64> = (0..samples)
        .map(|j| 0.2 * j as f64 / (samples - 1) as f64)
        .collect();
    let transforms: Vec<Affine> = t
        .iter()
        .map(|&tj| {
            let s = tj / 0.2;
            Affine::similarity_about(
                [w / 2.0, h / 2.0],
                0.01 * s,
                1.0,
                [shift_px * s, 0.5 * shift_px * s * s],
            )
        })
        .collect();
    let stream = psd_stream(&cal, &features, &t, &transforms, 3.0);
    let mut psd_csv = Vec::new();
    formats::write_psd_csv(&stream, &mut psd_csv).unwrap();
    let margin = 16 + shift_px.ceil() as usize;
    let (cw, ch) = (width + 2 * margin, height + 2 * margin);
    let data = (0..cw * ch)
        .map(|i| {
            let (x, y) = ((i % cw) as f32, (i / cw) as f32);
            0.5 + 0.25 * (x * 0.3).sin() * (y * 0.2).cos()
                + if (x as usize / 7 + y as usize / 5).is_multiple_of(2) {
                    0.2
                } else {
                    0.0
                }
        })
        .collect();
    let canvas = Canvas {
        width: cw,
        height: ch,
        margin,
        data,
    };
    // At most 64 instants of the motion blur the image: enough for a realistic frame, and fast.
    let step = transforms.len().div_ceil(64);
    let instants: Vec<Affine> = transforms.iter().step_by(step).copied().collect();
    let blurred = warp_integrate(&canvas, &instants, width, height);
    let image = Image::gray(width, height, blurred, SampleDepth::U16);
    let (_, image_png) = encode_image(&image, false, SampleDepth::U16, "fixture").unwrap();
    Fixture {
        calibration,
        image_png,
        psd_csv,
    }
}

/// The usual small capture.
pub fn small() -> Fixture {
    fixture(96, 64, 200, 4.0)
}

/// The fixture's files as a ground station has them.
pub struct FixtureFiles {
    pub calibration: PathBuf,
    pub image: PathBuf,
    pub psd: PathBuf,
}

impl Fixture {
    /// Writes calibration.json, blurred.png and stream.csv into `dir`.
    pub fn write_files(&self, dir: &Path) -> FixtureFiles {
        let files = FixtureFiles {
            calibration: dir.join("calibration.json"),
            image: dir.join("blurred.png"),
            psd: dir.join("stream.csv"),
        };
        std::fs::write(&files.calibration, &self.calibration).unwrap();
        std::fs::write(&files.image, &self.image_png).unwrap();
        std::fs::write(&files.psd, &self.psd_csv).unwrap();
        files
    }
}

/// Rows in `table` (`captures`, `calibrations`) of the server's database.
pub async fn row_count(data_dir: &Path, table: &str) -> i64 {
    use sqlx::Connection;
    let url = format!(
        "sqlite://{}?mode=ro",
        svdeblur::service::config::database_file(data_dir).display()
    );
    let mut db = sqlx::SqliteConnection::connect(&url)
        .await
        .expect("database");
    sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {table}"))
        .fetch_one(&mut db)
        .await
        .expect("count")
}
