//! `svdeblur bench scale-out`: the service's scale-out path measured on this machine. It starts
//! a throwaway PostgreSQL server ([`Cluster`], with `pg_stat_statements` loaded
//! to count the statements the nodes send), two `--role api` nodes and `--workers` `--role
//! worker` nodes (one job at a time each) of this very binary on loopback ports, all on one
//! database and one blob folder, then measures:
//!
//! - **claim throughput**: tiny `psf` jobs (a 64 x 64 capture, grid 3) queued through both API
//!   nodes while the worker nodes are frozen (SIGSTOP), then run: jobs per second by the database's own
//!   clock (first start to last finish), with the statements the database
//!   served per job, queueing and running apart, and the connections the nodes held;
//! - **polling latency**: `GET /jobs/{id}` at a fixed rate spread over both API nodes while
//!   every worker node computes a restoration (p50, p95, p99, max);
//! - **event delivery**: how long after a job's change (its `started` or `finished` instant,
//!   the database's clock, which is this machine's) the `status` event reaches a client of
//!   `/jobs/{id}/events`;
//! - **result sizes** of a real restoration (`restore-tv`), per pixel, for capacity planning.
//!
//! It prints a table and writes `scale-out.json` and `scale-out.md` to `--out`, with the
//! machine (cores, load before and after) the numbers were taken on. `--quick` runs reduced
//! counts in well under a minute (the CI smoke run); numbers from it are noisy.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;
use serde_json::{json, Value};

use crate::geometry::Affine;
use crate::io::formats;
use crate::io::image::{encode_image, Image, SampleDepth};
use crate::sensor::calibration::{CalibrationRecord, ImageSize, PsdRecord};
use crate::sensor::Calibration;
use crate::service::local::LocalServer;
use crate::service::local_postgres::Cluster;
use crate::simulate::render::{psd_stream, warp_integrate, Canvas};
use crate::{Error, Result};

/// The station the benchmark's requests are made as.
const STATION: &str = "bench";
/// Its token (stored with `svdeblur token add`).
const TOKEN: &str = "bench-scale-out-0123456789abcdef0123456789abcdef";
/// The longest any wait of the benchmark may take.
const WAIT: Duration = Duration::from_secs(600);

/// What to run.
#[derive(Debug, Clone)]
pub struct Settings {
    /// Worker nodes (each `--workers 1`).
    pub workers: usize,
    /// Reduced counts (under a minute).
    pub quick: bool,
    /// Where `scale-out.json` and `scale-out.md` go.
    pub out: PathBuf,
}

impl Settings {
    fn claim_jobs(&self) -> usize {
        if self.quick {
            40
        } else {
            400
        }
    }

    fn poll_rate(&self) -> u32 {
        if self.quick {
            100
        } else {
            200
        }
    }

    fn poll_seconds(&self) -> u64 {
        if self.quick {
            4
        } else {
            20
        }
    }

    /// Restorations queued for the polling phase: enough to keep every worker node busy
    /// through it.
    fn busy_jobs(&self) -> usize {
        self.workers * if self.quick { 3 } else { 10 }
    }
}

/// The machine and its load.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub cores: usize,
    pub cpu: String,
    /// `/proc/loadavg`'s 1, 5 and 15 minute averages before the run.
    pub load_before: [f64; 3],
    /// The same after it.
    pub load_after: [f64; 3],
}

/// Claim throughput.
#[derive(Debug, Clone, Serialize)]
pub struct Claims {
    pub jobs: usize,
    pub process: String,
    pub capture: String,
    /// Seconds to queue them all through the two API nodes (8 requests at a time).
    pub queue_seconds: f64,
    pub queued_per_second: f64,
    /// The database's clock, from the first job's start to the last one's end.
    pub run_seconds: f64,
    pub jobs_per_second: f64,
    pub jobs_per_second_per_worker_node: f64,
    /// Statements the database ran per job while the jobs were queued (the execute requests)
    /// and while they ran (claims, heartbeats, loads, finishes, the idle workers' polls).
    pub statements_per_job_queue: f64,
    pub statements_per_job_run: f64,
    /// Statements of storing the jobs' one calibration and capture (an upload).
    pub statements_upload: u64,
    /// Milliseconds the database spent executing the run phase's statements, per job.
    pub database_ms_per_job_run: f64,
    /// The statements of the run phase, most called first: calls, total milliseconds the
    /// database spent in them, text.
    pub run_statements: Vec<(u64, f64, String)>,
    /// The most connections to the service's database seen at once during the run.
    pub peak_connections: u64,
}

/// A latency distribution in milliseconds.
#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    pub count: usize,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Latency {
    fn of(mut ms: Vec<f64>) -> Option<Latency> {
        if ms.is_empty() {
            return None;
        }
        ms.sort_by(f64::total_cmp);
        let p = |q: f64| ms[((ms.len() as f64 * q) as usize).min(ms.len() - 1)];
        Some(Latency {
            count: ms.len(),
            p50_ms: p(0.5),
            p95_ms: p(0.95),
            p99_ms: p(0.99),
            max_ms: ms[ms.len() - 1],
        })
    }
}

/// Polling latency while the workers compute.
#[derive(Debug, Clone, Serialize)]
pub struct Polling {
    pub rate_per_second: u32,
    pub seconds: u64,
    /// Jobs running when the polling started and when it ended.
    pub running_at_start: usize,
    pub running_at_end: usize,
    pub errors: usize,
    pub all: Option<Latency>,
    /// Per API node.
    pub by_node: Vec<Option<Latency>>,
}

/// Event delivery latency.
#[derive(Debug, Clone, Serialize)]
pub struct Events {
    /// The server's event poll interval (`routes::jobs`), milliseconds.
    pub poll_interval_ms: u64,
    /// From `started` to the `running` event.
    pub started: Option<Latency>,
    /// From `finished` to the final event.
    pub finished: Option<Latency>,
}

/// What a restoration moves through the blob store.
#[derive(Debug, Clone, Serialize)]
pub struct Sizes {
    pub process: String,
    pub width: usize,
    pub height: usize,
    /// The capture's upload: image, PSD stream and meta parts.
    pub upload_image_bytes: u64,
    pub upload_psd_bytes: u64,
    /// Output name -> bytes.
    pub results: BTreeMap<String, u64>,
    pub result_bytes: u64,
    pub result_bytes_per_pixel: f64,
    /// Seconds one restoration took on a worker node (started to finished).
    pub seconds: Vec<f64>,
}

/// The whole report (`scale-out.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub machine: Machine,
    pub quick: bool,
    pub api_nodes: usize,
    pub worker_nodes: usize,
    pub claims: Claims,
    pub polling: Polling,
    pub events: Events,
    pub sizes: Sizes,
}

/// Runs the benchmark (see the module documentation) and writes its files.
pub fn run(settings: &Settings) -> Result<Report> {
    if settings.workers == 0 {
        return Err(Error::input(
            "--workers",
            "value",
            "at least one worker node",
        ));
    }
    let binary =
        std::env::current_exe().map_err(|e| Error::io("finding this program's binary", e))?;
    let load_before = load();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))?;
    let report = runtime.block_on(measure(settings, &binary, load_before))?;
    std::fs::create_dir_all(&settings.out)
        .map_err(|e| Error::io(format!("creating {}", settings.out.display()), e))?;
    let json_path = settings.out.join("scale-out.json");
    std::fs::write(
        &json_path,
        serde_json::to_string_pretty(&report).expect("the report serialises") + "\n",
    )
    .map_err(|e| Error::io(format!("writing {}", json_path.display()), e))?;
    let md = markdown(&report);
    let md_path = settings.out.join("scale-out.md");
    std::fs::write(&md_path, &md)
        .map_err(|e| Error::io(format!("writing {}", md_path.display()), e))?;
    println!("{md}");
    println!("wrote {} and {}", json_path.display(), md_path.display());
    Ok(report)
}

fn bench_error(what: &str) -> impl Fn(String) -> Error + '_ {
    move |e| Error::service(what, e)
}

/// `/proc/loadavg`'s three averages.
pub(crate) fn load() -> [f64; 3] {
    let text = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mut v = text
        .split_whitespace()
        .take(3)
        .map(|x| x.parse().unwrap_or(f64::NAN));
    [
        v.next().unwrap_or(f64::NAN),
        v.next().unwrap_or(f64::NAN),
        v.next().unwrap_or(f64::NAN),
    ]
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .map(|l| l.trim_start_matches([' ', '\t', ':']).to_string())
        .unwrap_or_else(|| "unknown".into())
}

fn now_ms() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64() * 1000.0)
}

/// A store timestamp (`YYYY-MM-DDTHH:MM:SS.sssZ`) in milliseconds since 1970.
pub(crate) fn instant_ms(job: &Value, field: &str) -> Option<f64> {
    let text = job[field].as_str()?;
    crate::service::datetime::parse(text)
        .ok()
        .map(|i| i.ms as f64)
}

/// A capture of `size` x `size` pixels with three PSDs and `samples` samples (the tests'
/// construction): calibration JSON, 16-bit PNG, PSD CSV.
fn capture(size: usize, samples: usize, shift_px: f64) -> (String, Vec<u8>, Vec<u8>) {
    let s = size as f64;
    let features = [[0.2 * s, 0.25 * s], [0.8 * s, 0.25 * s], [0.5 * s, 0.8 * s]];
    let record = CalibrationRecord {
        image: ImageSize {
            width: size as u32,
            height: size as u32,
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
    let calibration = serde_json::to_string(&record).expect("a calibration serialises");
    let cal = Calibration::from_record(&record).expect("the calibration is valid");
    let t: Vec<f64> = (0..samples)
        .map(|j| 0.2 * j as f64 / (samples - 1) as f64)
        .collect();
    let transforms: Vec<Affine> = t
        .iter()
        .map(|&tj| {
            let u = tj / 0.2;
            Affine::similarity_about(
                [s / 2.0, s / 2.0],
                0.01 * u,
                1.0,
                [shift_px * u, 0.5 * shift_px * u * u],
            )
        })
        .collect();
    let stream = psd_stream(&cal, &features, &t, &transforms, 3.0);
    let mut psd = Vec::new();
    formats::write_psd_csv(&stream, &mut psd).expect("writing to memory");
    let margin = 16 + shift_px.ceil() as usize;
    let c = size + 2 * margin;
    let data = (0..c * c)
        .map(|i| {
            let (x, y) = ((i % c) as f32, (i / c) as f32);
            0.5 + 0.25 * (x * 0.3).sin() * (y * 0.2).cos()
                + if (x as usize / 7 + y as usize / 5).is_multiple_of(2) {
                    0.2
                } else {
                    0.0
                }
        })
        .collect();
    let canvas = Canvas {
        width: c,
        height: c,
        margin,
        data,
    };
    let step = transforms.len().div_ceil(64);
    let instants: Vec<Affine> = transforms.iter().step_by(step).copied().collect();
    let blurred = warp_integrate(&canvas, &instants, size, size);
    let image = Image::gray(size, size, blurred, SampleDepth::U16);
    let (_, png) =
        encode_image(&image, false, SampleDepth::U16, "bench").expect("encoding to memory");
    (calibration, png, psd)
}

/// The nodes, their database and the station's HTTP client.
struct Nodes {
    cluster: Cluster,
    url: String,
    dir: tempfile::TempDir,
    binary: PathBuf,
    apis: Vec<LocalServer>,
    workers: Vec<LocalServer>,
    http: reqwest::Client,
    db: sqlx::PgPool,
}

impl Nodes {
    fn start_node(&self, role: &str, name: &str) -> Result<LocalServer> {
        let log = self.dir.path().join(format!("{name}.log"));
        LocalServer::start_logged(
            &self.binary,
            self.dir.path(),
            &log,
            &[
                "--database",
                &self.url,
                "--role",
                role,
                "--workers",
                "1",
                // One station queues every job of the claim phase at once.
                "--station-max-jobs",
                "1000000",
            ],
        )
    }

    fn api(&self, i: usize) -> &str {
        &self.apis[i % self.apis.len()].address
    }

    async fn get_json(&self, url: &str) -> Result<Value> {
        let r = self
            .http
            .get(url)
            .bearer_auth(TOKEN)
            .send()
            .await
            .map_err(|e| Error::service(format!("GET {url}"), e))?;
        let status = r.status();
        let text = r
            .text()
            .await
            .map_err(|e| Error::service(format!("GET {url}"), e))?;
        if !status.is_success() {
            return Err(Error::service(
                format!("GET {url}"),
                format!("{status}: {text}"),
            ));
        }
        serde_json::from_str(&text).map_err(|e| Error::service(format!("GET {url}"), e))
    }

    /// Stores a calibration and capture through API node `node`: the capture id.
    async fn upload(&self, node: usize, files: &(String, Vec<u8>, Vec<u8>)) -> Result<String> {
        let base = self.api(node);
        let r = self
            .http
            .post(format!("{base}/calibrations"))
            .bearer_auth(TOKEN)
            .header("content-type", "application/json")
            .body(files.0.clone())
            .send()
            .await
            .map_err(|e| Error::service("POST /calibrations", e))?;
        let cal: Value = r
            .json()
            .await
            .map_err(|e| Error::service("POST /calibrations", e))?;
        let cal = cal["id"]
            .as_str()
            .ok_or_else(|| Error::service("POST /calibrations", format!("no id: {cal}")))?;
        let form = reqwest::multipart::Form::new()
            .part(
                "image",
                reqwest::multipart::Part::bytes(files.1.clone()).file_name("blurred.png"),
            )
            .part(
                "psd",
                reqwest::multipart::Part::bytes(files.2.clone()).file_name("stream.csv"),
            )
            .part(
                "meta",
                reqwest::multipart::Part::bytes(
                    json!({"calibration_id": cal}).to_string().into_bytes(),
                )
                .file_name("meta.json"),
            );
        let r = self
            .http
            .post(format!("{base}/captures"))
            .bearer_auth(TOKEN)
            .multipart(form)
            .send()
            .await
            .map_err(|e| Error::service("POST /captures", e))?;
        let body: Value = r
            .json()
            .await
            .map_err(|e| Error::service("POST /captures", e))?;
        body["id"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| Error::service("POST /captures", format!("no id: {body}")))
    }

    /// Queues a job through API node `node`: its id.
    async fn execute(&self, node: usize, process: &str, inputs: Value) -> Result<String> {
        execute(&self.http, self.api(node), process, inputs).await
    }

    /// Jobs of the service's database that are final.
    async fn final_jobs(&self) -> Result<i64> {
        sqlx::query_scalar(
            "SELECT count(*) AS bench_done FROM jobs WHERE status IN ('successful', 'failed', 'dismissed')",
        )
        .fetch_one(&self.db)
        .await
        .map_err(|e| Error::service("counting the finished jobs", e))
    }

    async fn wait_final(&self, jobs: usize) -> Result<()> {
        let deadline = Instant::now() + WAIT;
        while (self.final_jobs().await? as usize) < jobs {
            if Instant::now() > deadline {
                return Err(Error::service(
                    "waiting for the jobs",
                    format!("not all {jobs} final after {WAIT:?}"),
                ));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Ok(())
    }

    /// The statements the service's database ran since the last reset (the benchmark's own
    /// excluded), most called first.
    async fn statements(&self) -> Result<Vec<(u64, f64, String)>> {
        let rows: Vec<(i64, f64, String)> = sqlx::query_as(
            "SELECT calls, total_exec_time, query FROM pg_stat_statements \
             WHERE dbid = (SELECT oid FROM pg_database WHERE datname = current_database()) \
             AND query NOT LIKE '%bench_done%' AND query NOT LIKE '%pg_stat%' \
             ORDER BY calls DESC",
        )
        .fetch_all(&self.db)
        .await
        .map_err(|e| Error::service("reading pg_stat_statements", e))?;
        Ok(rows
            .into_iter()
            .map(|(calls, ms, q)| {
                let q: String = q.split_whitespace().collect::<Vec<_>>().join(" ");
                let short: String = q.chars().take(90).collect();
                (calls.max(0) as u64, ms, short)
            })
            .collect())
    }

    async fn reset_statements(&self) -> Result<()> {
        sqlx::query("SELECT pg_stat_statements_reset()")
            .execute(&self.db)
            .await
            .map_err(|e| Error::service("resetting pg_stat_statements", e))?;
        Ok(())
    }

    async fn connections(&self) -> Result<u64> {
        let n: i64 = sqlx::query_scalar(
            "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database()",
        )
        .fetch_one(&self.db)
        .await
        .map_err(|e| Error::service("reading pg_stat_activity", e))?;
        // The benchmark's own connection.
        Ok(n.max(1) as u64 - 1)
    }
}

async fn execute(
    http: &reqwest::Client,
    base: &str,
    process: &str,
    inputs: Value,
) -> Result<String> {
    let what = format!("POST {base}/processes/{process}/execution");
    let r = http
        .post(format!("{base}/processes/{process}/execution"))
        .bearer_auth(TOKEN)
        .header("Prefer", "respond-async")
        .json(&json!({ "inputs": inputs }))
        .send()
        .await
        .map_err(|e| Error::service(&what, e))?;
    let status = r.status();
    let body: Value = r.json().await.map_err(|e| Error::service(&what, e))?;
    if status != reqwest::StatusCode::CREATED {
        return Err(Error::service(&what, format!("{status}: {body}")));
    }
    body["jobID"]
        .as_str()
        .map(str::to_string)
        .ok_or_else(|| Error::service(&what, format!("no jobID: {body}")))
}

async fn measure(settings: &Settings, binary: &Path, load_before: [f64; 3]) -> Result<Report> {
    eprintln!("starting PostgreSQL and the nodes");
    let cluster = Cluster::create_with(&[
        "shared_preload_libraries=pg_stat_statements",
        // The statements the nodes send, not those run inside them (foreign key checks).
        "pg_stat_statements.track=top",
    ])
    .map_err(bench_error("starting PostgreSQL"))?;
    let url = cluster
        .create_database("svdeblur")
        .map_err(bench_error("creating the database"))?;
    cluster
        .psql(
            "svdeblur",
            "CREATE EXTENSION IF NOT EXISTS pg_stat_statements",
        )
        .map_err(bench_error("loading pg_stat_statements"))?;
    let added = Command::new(binary)
        .args(["token", "add", "--station", STATION, "--token", TOKEN])
        .args(["--database", &url])
        .output()
        .map_err(|e| Error::io("running svdeblur token add", e))?;
    if !added.status.success() {
        return Err(Error::service(
            "svdeblur token add",
            String::from_utf8_lossy(&added.stderr),
        ));
    }
    let db = sqlx::postgres::PgPoolOptions::new()
        .max_connections(1)
        .connect(&url)
        .await
        .map_err(|e| Error::service("connecting to the database", e))?;
    let mut nodes = Nodes {
        cluster,
        url,
        dir: tempfile::tempdir().map_err(|e| Error::io("creating the blob folder", e))?,
        binary: binary.to_path_buf(),
        apis: Vec::new(),
        workers: Vec::new(),
        http: reqwest::Client::builder()
            .pool_max_idle_per_host(64)
            .timeout(Duration::from_secs(120))
            .build()
            .map_err(|e| Error::service("building the HTTP client", e))?,
        db,
    };
    for i in 0..2 {
        let api = nodes.start_node("api", &format!("api-{i}"))?;
        nodes.apis.push(api);
    }
    // Every node starts before any traffic; the worker nodes wait frozen (SIGSTOP) until the
    // claim phase's queue is full.
    for i in 0..settings.workers {
        let worker = nodes.start_node("worker", &format!("worker-{i}"))?;
        worker.pause()?;
        nodes.workers.push(worker);
    }

    let claims = claim_throughput(settings, &nodes).await?;
    eprintln!(
        "claims: {:.1} jobs/s over {} worker nodes",
        claims.jobs_per_second, settings.workers
    );
    let (polling, events, sizes) = polling_latency(settings, &nodes).await?;
    let report = Report {
        machine: Machine {
            cores: std::thread::available_parallelism().map_or(0, |n| n.get()),
            cpu: cpu_model(),
            load_before,
            load_after: load(),
        },
        quick: settings.quick,
        api_nodes: nodes.apis.len(),
        worker_nodes: nodes.workers.len(),
        claims,
        polling,
        events,
        sizes,
    };
    // Nodes first, then the database they use.
    nodes.workers.clear();
    nodes.apis.clear();
    drop(nodes.cluster);
    Ok(report)
}

async fn claim_throughput(settings: &Settings, nodes: &Nodes) -> Result<Claims> {
    let files = capture(64, 200, 3.0);
    nodes.reset_statements().await?;
    let capture = nodes.upload(0, &files).await?;
    let statements_upload = nodes.statements().await?.iter().map(|s| s.0).sum();
    let n = settings.claim_jobs();
    eprintln!("queueing {n} psf jobs through 2 API nodes");
    nodes.reset_statements().await?;
    let t0 = Instant::now();
    let mut queued = tokio::task::JoinSet::new();
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    for _ in 0..8 {
        let (http, next, capture) = (nodes.http.clone(), next.clone(), capture.clone());
        let bases: Vec<String> = nodes.apis.iter().map(|a| a.address.clone()).collect();
        queued.spawn(async move {
            let mut ids = Vec::new();
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if i >= n {
                    return Ok::<_, Error>(ids);
                }
                let inputs = json!({"capture": capture, "grid": 3});
                ids.push(execute(&http, &bases[i % bases.len()], "psf", inputs).await?);
            }
        });
    }
    let mut ids = Vec::new();
    while let Some(r) = queued.join_next().await {
        ids.extend(r.map_err(|e| Error::service("queueing", e))??);
    }
    let queue_seconds = t0.elapsed().as_secs_f64();
    let queue_statements: u64 = nodes.statements().await?.iter().map(|s| s.0).sum();

    nodes.reset_statements().await?;
    eprintln!("resuming {} worker nodes", settings.workers);
    for worker in &nodes.workers {
        worker.resume()?;
    }
    let mut peak_connections = 0;
    let deadline = Instant::now() + WAIT;
    while (nodes.final_jobs().await? as usize) < n {
        peak_connections = peak_connections.max(nodes.connections().await?);
        if Instant::now() > deadline {
            return Err(Error::service(
                "running the psf jobs",
                format!("not all final after {WAIT:?}"),
            ));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let run_statements = nodes.statements().await?;
    let run_total: u64 = run_statements.iter().map(|s| s.0).sum();
    let run_ms: f64 = run_statements.iter().map(|s| s.1).sum();

    // The database's clock: first start to last finish, over the jobs' documents.
    let (mut first, mut last) = (f64::MAX, f64::MIN);
    for (i, id) in ids.iter().enumerate() {
        let job = nodes
            .get_json(&format!("{}/jobs/{id}", nodes.api(i)))
            .await?;
        if job["status"] != "successful" {
            return Err(Error::service(
                "a psf job",
                format!("not successful: {job}"),
            ));
        }
        first = first.min(instant_ms(&job, "started").unwrap_or(f64::MAX));
        last = last.max(instant_ms(&job, "finished").unwrap_or(f64::MIN));
    }
    let run_seconds = ((last - first) / 1000.0).max(1e-3);
    let jobs_per_second = n as f64 / run_seconds;
    let per_job = |x: u64| x as f64 / n as f64;
    Ok(Claims {
        jobs: n,
        process: "psf (grid 3)".into(),
        capture: "64 x 64, 16-bit gray, 3 PSDs x 200 samples".into(),
        queue_seconds,
        queued_per_second: n as f64 / queue_seconds,
        run_seconds,
        jobs_per_second,
        jobs_per_second_per_worker_node: jobs_per_second / settings.workers as f64,
        statements_per_job_queue: per_job(queue_statements),
        statements_per_job_run: per_job(run_total),
        statements_upload,
        database_ms_per_job_run: run_ms / n as f64,
        run_statements: run_statements.into_iter().take(25).collect(),
        peak_connections,
    })
}

/// What a client of one job's event stream saw.
struct Followed {
    id: String,
    /// When the stream was opened, ms since 1970.
    opened: f64,
    /// (status, arrival in ms since 1970) of each event.
    seen: Vec<(String, f64)>,
}

/// Follows job `id`'s event stream on `base` to its end.
async fn follow_events(http: reqwest::Client, base: String, id: String) -> Result<Followed> {
    let what = format!("GET {base}/jobs/{id}/events");
    let opened = now_ms();
    let mut r = http
        .get(format!("{base}/jobs/{id}/events"))
        .bearer_auth(TOKEN)
        .timeout(WAIT)
        .send()
        .await
        .map_err(|e| Error::service(&what, e))?;
    let mut buffer = String::new();
    let mut seen = Vec::new();
    while let Some(chunk) = r.chunk().await.map_err(|e| Error::service(&what, e))? {
        let arrived = now_ms();
        buffer.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(end) = buffer.find("\n\n") {
            let event: String = buffer.drain(..end + 2).collect();
            for data in event.lines().filter_map(|l| l.strip_prefix("data:")) {
                if let Ok(v) = serde_json::from_str::<Value>(data.trim()) {
                    if let Some(s) = v["status"].as_str() {
                        seen.push((s.to_string(), arrived));
                    }
                }
            }
        }
    }
    Ok(Followed { id, opened, seen })
}

async fn polling_latency(settings: &Settings, nodes: &Nodes) -> Result<(Polling, Events, Sizes)> {
    // Restorations slow enough to keep the worker nodes busy while polled.
    let size = 1024;
    let files = capture(size, 400, 5.0);
    let capture = nodes.upload(1, &files).await?;
    let jobs = settings.busy_jobs();
    eprintln!("queueing {jobs} restore-tv jobs (default settings) on a {size} x {size} capture");
    let mut ids = Vec::new();
    let mut streams = tokio::task::JoinSet::new();
    for i in 0..jobs {
        // The default restoration: what the 20 MP reference time was measured with.
        let inputs = json!({ "capture": capture });
        let id = nodes.execute(i, "restore-tv", inputs).await?;
        streams.spawn(follow_events(
            nodes.http.clone(),
            nodes.api(i + 1).to_string(),
            id.clone(),
        ));
        ids.push(id);
    }
    let running = |ids: Vec<String>| async move {
        let mut n = 0;
        for (i, id) in ids.iter().enumerate() {
            let job = nodes
                .get_json(&format!("{}/jobs/{id}", nodes.api(i)))
                .await?;
            n += usize::from(job["status"] == "running");
        }
        Ok::<_, Error>(n)
    };
    let deadline = Instant::now() + WAIT;
    let mut running_at_start = running(ids.clone()).await?;
    while running_at_start < settings.workers.min(jobs) {
        if Instant::now() > deadline {
            return Err(Error::service(
                "waiting for every worker node to run a job",
                format!("{running_at_start} running after {WAIT:?}"),
            ));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        running_at_start = running(ids.clone()).await?;
    }

    let rate = settings.poll_rate();
    let total = rate as u64 * settings.poll_seconds();
    eprintln!(
        "polling GET /jobs/{{id}} at {rate}/s for {} s over both API nodes",
        settings.poll_seconds()
    );
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate as f64));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let mut polls = tokio::task::JoinSet::new();
    for i in 0..total as usize {
        tick.tick().await;
        let node = i % nodes.apis.len();
        let url = format!("{}/jobs/{}", nodes.api(node), ids[i % ids.len()]);
        let http = nodes.http.clone();
        polls.spawn(async move {
            let t = Instant::now();
            let ok = match http.get(&url).bearer_auth(TOKEN).send().await {
                Ok(r) => r.status().is_success() && r.bytes().await.is_ok(),
                Err(_) => false,
            };
            (node, ok, t.elapsed().as_secs_f64() * 1000.0)
        });
    }
    let mut all = Vec::new();
    let mut by_node = vec![Vec::new(); nodes.apis.len()];
    let mut errors = 0;
    while let Some(r) = polls.join_next().await {
        let (node, ok, ms) = r.map_err(|e| Error::service("polling", e))?;
        if ok {
            all.push(ms);
            by_node[node].push(ms);
        } else {
            errors += 1;
        }
    }
    let running_at_end = running(ids.clone()).await?;
    let polling = Polling {
        rate_per_second: rate,
        seconds: settings.poll_seconds(),
        running_at_start,
        running_at_end,
        errors,
        all: Latency::of(all),
        by_node: by_node.into_iter().map(Latency::of).collect(),
    };

    eprintln!("waiting for the restorations to finish");
    nodes.wait_final(settings.claim_jobs() + jobs).await?;
    let mut followed = BTreeMap::new();
    while let Some(r) = streams.join_next().await {
        let f = r.map_err(|e| Error::service("following events", e))??;
        followed.insert(f.id.clone(), f);
    }
    let mut started_ms = Vec::new();
    let mut finished_ms = Vec::new();
    let mut seconds = Vec::new();
    for (i, id) in ids.iter().enumerate() {
        let job = nodes
            .get_json(&format!("{}/jobs/{id}", nodes.api(i)))
            .await?;
        if job["status"] != "successful" {
            return Err(Error::service(
                "a restore-tv job",
                format!("not successful: {job}"),
            ));
        }
        let (Some(s), Some(f)) = (instant_ms(&job, "started"), instant_ms(&job, "finished")) else {
            continue;
        };
        seconds.push((f - s) / 1000.0);
        let Some(stream) = followed.get(id) else {
            continue;
        };
        // Only changes after the stream was opened: an earlier one is its first event.
        if s > stream.opened {
            if let Some((_, at)) = stream.seen.iter().find(|(st, _)| st == "running") {
                started_ms.push(at - s);
            }
        }
        if f > stream.opened {
            if let Some((_, at)) = stream.seen.iter().find(|(st, _)| st == "successful") {
                finished_ms.push(at - f);
            }
        }
    }
    let events = Events {
        poll_interval_ms: 250,
        started: Latency::of(started_ms),
        finished: Latency::of(finished_ms),
    };

    let results = nodes
        .get_json(&format!("{}/jobs/{}/results", nodes.api(0), ids[0]))
        .await?;
    let mut sizes = BTreeMap::new();
    for (name, link) in results.as_object().into_iter().flatten() {
        if let Some(size) = link["size"].as_u64() {
            sizes.insert(name.clone(), size);
        }
    }
    let result_bytes: u64 = sizes.values().sum();
    let sizes = Sizes {
        process: "restore-tv".into(),
        width: size,
        height: size,
        upload_image_bytes: files.1.len() as u64,
        upload_psd_bytes: files.2.len() as u64,
        results: sizes,
        result_bytes,
        result_bytes_per_pixel: result_bytes as f64 / (size * size) as f64,
        seconds,
    };
    Ok((polling, events, sizes))
}

fn latency_row(what: &str, l: &Option<Latency>) -> String {
    match l {
        Some(l) => format!(
            "| {what} | {} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
            l.count, l.p50_ms, l.p95_ms, l.p99_ms, l.max_ms
        ),
        None => format!("| {what} | 0 | - | - | - | - |\n"),
    }
}

/// The report as Markdown (`scale-out.md`, and what is printed).
pub fn markdown(r: &Report) -> String {
    let m = &r.machine;
    let c = &r.claims;
    let p = &r.polling;
    let mut out = format!(
        "# svdeblur bench scale-out{}\n\n\
         Machine: {} cores ({}); load average before {:.2} {:.2} {:.2}, after {:.2} {:.2} {:.2}. \
         Nodes: {} API, {} worker (each `--workers 1`), one PostgreSQL (local, durability off), \
         one blob folder, all on this machine.\n\n",
        if r.quick { " (quick)" } else { "" },
        m.cores,
        m.cpu,
        m.load_before[0],
        m.load_before[1],
        m.load_before[2],
        m.load_after[0],
        m.load_after[1],
        m.load_after[2],
        r.api_nodes,
        r.worker_nodes,
    );
    out.push_str(&format!(
        "## Claim throughput\n\n{} jobs, {} on a {}, queued while the worker nodes were frozen, then run.\n\n\
         | measure | value |\n|---|---|\n\
         | queued through 2 API nodes (8 at a time) | {:.1} jobs/s ({:.2} s) |\n\
         | run, first start to last finish (database clock) | {:.2} s |\n\
         | completed | {:.1} jobs/s, {:.1} per worker node |\n\
         | statements per job, queueing (execute requests) | {:.1} |\n\
         | statements per job, running (claim to finish, idle polls included) | {:.1} |\n\
         | statements of the upload (calibration and capture) | {} |\n\
         | database time per job, running (statements' execution) | {:.2} ms |\n\
         | most connections to the database at once | {} |\n\n",
        c.jobs,
        c.process,
        c.capture,
        c.queued_per_second,
        c.queue_seconds,
        c.run_seconds,
        c.jobs_per_second,
        c.jobs_per_second_per_worker_node,
        c.statements_per_job_queue,
        c.statements_per_job_run,
        c.statements_upload,
        c.database_ms_per_job_run,
        c.peak_connections,
    ));
    out.push_str("Statements of the running phase, most called first (time: the database's, in all):\n\n| calls | per job | ms in all | ms each | statement |\n|---|---|---|---|---|\n");
    for (calls, ms, q) in c.run_statements.iter().take(12) {
        out.push_str(&format!(
            "| {calls} | {:.2} | {ms:.0} | {:.3} | `{}` |\n",
            *calls as f64 / c.jobs as f64,
            ms / (*calls).max(1) as f64,
            q.replace('|', "\\|")
        ));
    }
    out.push_str(&format!(
        "\n## Polling latency\n\n`GET /jobs/{{id}}` at {} requests/s for {} s, alternating the two \
         API nodes, while the worker nodes restore ({} jobs running at the start, {} at the end); \
         {} failed requests.\n\n| requests | count | p50 ms | p95 ms | p99 ms | max ms |\n|---|---|---|---|---|---|\n",
        p.rate_per_second, p.seconds, p.running_at_start, p.running_at_end, p.errors
    ));
    out.push_str(&latency_row("both nodes", &p.all));
    for (i, l) in p.by_node.iter().enumerate() {
        out.push_str(&latency_row(&format!("API node {i}"), l));
    }
    let e = &r.events;
    out.push_str(&format!(
        "\n## Event delivery\n\nFrom a job's change (its `started` or `finished` instant, the \
         database's clock) to the `status` event's arrival at a client of `/jobs/{{id}}/events` \
         (the API node looks at the job every {} ms).\n\n| event | count | p50 ms | p95 ms | p99 ms | max ms |\n|---|---|---|---|---|---|\n",
        e.poll_interval_ms
    ));
    out.push_str(&latency_row("running (from started)", &e.started));
    out.push_str(&latency_row("final (from finished)", &e.finished));
    let s = &r.sizes;
    let mean = s.seconds.iter().sum::<f64>() / s.seconds.len().max(1) as f64;
    out.push_str(&format!(
        "\n## Result sizes\n\n`{}` on a {} x {} capture (upload: {} B image, {} B PSD stream): \
         {} B of results, {:.2} B per pixel; {:.2} s per job on a worker node (mean of {}).\n\n\
         | output | bytes |\n|---|---|\n",
        s.process,
        s.width,
        s.height,
        s.upload_image_bytes,
        s.upload_psd_bytes,
        s.result_bytes,
        s.result_bytes_per_pixel,
        mean,
        s.seconds.len()
    ));
    for (name, size) in &s.results {
        out.push_str(&format!("| {name} | {size} |\n"));
    }
    out
}
