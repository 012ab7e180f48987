//! Several nodes on one machine, as a deployment runs them on several: real `svdeblur serve`
//! processes on loopback ports, two `--role api` nodes and two `--role worker` nodes (one job at
//! a time each) on one PostgreSQL database, sharing one `--data-dir` folder for the blobs (the
//! shared mount of a deployment). Each node logs to a file of its own. The tests:
//!
//! - thirty jobs of three stations, queued before any worker runs, each run exactly once and
//!   downloadable through either API node, claimed fairly between the stations and in each
//!   station's own priority order;
//! - a worker node killed (`kill -9`) in the middle of a job: the other worker node takes the
//!   job over when its lease runs out and finishes it, once;
//! - an API node killed: the other answers polls and the event stream of a job queued through
//!   the killed one, to the job's end;
//! - the PostgreSQL server stopped and started again mid-run (a cluster of the test's own): the
//!   nodes answer 503 problems meanwhile and reconnect after, and every job acknowledged
//!   finishes.
//!
//! All four nodes start before any traffic; a worker node that must not claim yet is frozen
//! (SIGSTOP) and resumed (SIGCONT), so the queue is full when claiming begins. Every wait polls
//! with a deadline; nothing asserts how long anything took.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use reqwest::{Response, StatusCode};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use svdeblur::service::local::LocalServer;
use svdeblur::service::local_postgres::{test_database, Cluster};

use crate::support::{assert_problem, binary, fixture, small, Fixture};

/// The longest wait for anything (generous: the machine may be loaded).
const WAIT: Duration = Duration::from_secs(240);
/// A short lease: a killed worker's job is taken over within seconds (heartbeats are every
/// half second, so a live worker keeps its jobs).
const SHORT_LEASE: &str = "3";
/// The lease of the test where no job may be taken over.
const LONG_LEASE: &str = "120";
/// The token every node's `/metrics` takes (stations' tokens do not open it).
const METRICS_TOKEN: &str = "metrics-0123456789abcdef0123456789abcdef";

/// A node process; killed when dropped.
struct Node {
    server: LocalServer,
}

impl Node {
    fn start(dir: &Path, url: &str, role: &str, name: &str, lease: &str) -> Node {
        let log = dir.join(format!("{name}.log"));
        let args = [
            "--database",
            url,
            "--role",
            role,
            "--workers",
            "1",
            "--lease-seconds",
            lease,
            "--metrics-token",
            METRICS_TOKEN,
        ];
        Node {
            server: LocalServer::start_logged(Path::new(binary()), dir, &log, &args)
                .unwrap_or_else(|e| panic!("node {name} starts: {e}")),
        }
    }

    fn address(&self) -> &str {
        &self.server.address
    }

    fn kill9(&mut self) {
        self.server.kill().expect("kill -9");
    }

    fn log(&self) -> String {
        self.server.log()
    }
}

/// Two API nodes and two worker nodes on one database and blob folder.
struct Nodes {
    /// The shared data directory (removed after the nodes are killed).
    #[allow(dead_code)]
    dir: tempfile::TempDir,
    apis: Vec<Node>,
    workers: Vec<Node>,
}

impl Nodes {
    /// Starts the four nodes on one shared data folder (each stages its files in a folder of
    /// its own under `tmp/`).
    fn start(url: &str, lease: &'static str) -> Nodes {
        let dir = tempfile::tempdir().unwrap();
        let apis = (0..2)
            .map(|i| Node::start(dir.path(), url, "api", &format!("api-{i}"), lease))
            .collect();
        let workers = (0..2)
            .map(|i| Node::start(dir.path(), url, "worker", &format!("worker-{i}"), lease))
            .collect();
        Nodes { dir, apis, workers }
    }

    /// Freezes worker node `i` (SIGSTOP): it claims nothing until resumed.
    fn pause_worker(&self, i: usize) {
        self.workers[i].server.pause().expect("SIGSTOP");
    }

    /// Lets a frozen worker node run on (SIGCONT).
    fn resume_worker(&self, i: usize) {
        self.workers[i].server.resume().expect("SIGCONT");
    }

    fn api(&self, i: usize) -> &str {
        self.apis[i % self.apis.len()].address()
    }

    /// Every node's log, for a failed assertion's message.
    fn logs(&self) -> String {
        let mut out = String::new();
        for (i, n) in self.apis.iter().enumerate() {
            out.push_str(&format!("--- api-{i}\n{}\n", tail(&n.log())));
        }
        for (i, n) in self.workers.iter().enumerate() {
            out.push_str(&format!("--- worker-{i}\n{}\n", tail(&n.log())));
        }
        out
    }
}

fn tail(log: &str) -> String {
    let lines: Vec<&str> = log.lines().collect();
    lines[lines.len().saturating_sub(40)..].join("\n")
}

/// A ground station: its token, talking to any node.
struct Station {
    name: String,
    token: String,
    http: reqwest::Client,
}

impl Station {
    /// Adds the station's token with `svdeblur token add --database`.
    fn add(name: &str, url: &str) -> Station {
        let token = format!("{name}-0123456789abcdef0123456789abcdef0123456789");
        let out = Command::new(binary())
            .args(["token", "add", "--station", name, "--token", &token])
            .args(["--database", url])
            .output()
            .expect("token command runs");
        assert!(
            out.status.success(),
            "token add: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Station {
            name: name.to_string(),
            token,
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(120))
                .build()
                .unwrap(),
        }
    }

    fn url(node: &str, path: &str) -> String {
        if path.starts_with("http://") {
            path.to_string()
        } else {
            format!("{node}{path}")
        }
    }

    async fn try_get(&self, node: &str, path: &str) -> reqwest::Result<Response> {
        self.http
            .get(Self::url(node, path))
            .bearer_auth(&self.token)
            .send()
            .await
    }

    async fn get(&self, node: &str, path: &str) -> Response {
        self.try_get(node, path).await.expect("request")
    }

    async fn get_json(&self, node: &str, path: &str) -> Value {
        let r = self.get(node, path).await;
        let status = r.status();
        let body = r.text().await.unwrap();
        assert_eq!(status, StatusCode::OK, "GET {node}{path}: {body}");
        serde_json::from_str(&body).expect("json")
    }

    /// Stores the fixture's calibration and capture through `node`: the capture id.
    async fn capture(&self, node: &str, f: &Fixture) -> String {
        let r = self
            .http
            .post(format!("{node}/calibrations"))
            .bearer_auth(&self.token)
            .header("content-type", "application/json")
            .body(f.calibration.clone())
            .send()
            .await
            .expect("request");
        assert_eq!(r.status(), StatusCode::CREATED, "calibration");
        let cal: Value = r.json().await.unwrap();
        let mut form = reqwest::multipart::Form::new();
        for (name, file, bytes) in f.parts(json!({"calibration_id": cal["id"]})) {
            form = form.part(name, reqwest::multipart::Part::bytes(bytes).file_name(file));
        }
        let r = self
            .http
            .post(format!("{node}/captures"))
            .bearer_auth(&self.token)
            .multipart(form)
            .send()
            .await
            .expect("request");
        let status = r.status();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, StatusCode::CREATED, "{body}");
        body["id"].as_str().unwrap().to_string()
    }

    async fn execute(
        &self,
        node: &str,
        process: &str,
        inputs: Value,
        priority: i64,
    ) -> reqwest::Result<Response> {
        self.http
            .post(format!("{node}/processes/{process}/execution"))
            .bearer_auth(&self.token)
            .header("Prefer", "respond-async")
            .json(&json!({"inputs": inputs, "priority": priority}))
            .send()
            .await
    }

    /// Queues a job through `node`: its id.
    async fn job_id(&self, node: &str, process: &str, inputs: Value, priority: i64) -> String {
        let r = self
            .execute(node, process, inputs, priority)
            .await
            .expect("request");
        let status = r.status();
        let body: Value = r.json().await.unwrap();
        assert_eq!(status, StatusCode::CREATED, "{body}");
        body["jobID"].as_str().unwrap().to_string()
    }

    /// Polls the job on `node` until `done` holds of its document (or the deadline).
    async fn wait_until(
        &self,
        node: &str,
        id: &str,
        what: &str,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = Instant::now() + WAIT;
        loop {
            let job = self.get_json(node, &format!("/jobs/{id}")).await;
            if done(&job) {
                return job;
            }
            assert!(
                Instant::now() < deadline,
                "job {id} of {} not {what} after {WAIT:?}: {job}",
                self.name
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    async fn wait_final(&self, node: &str, id: &str) -> Value {
        self.wait_until(node, id, "final", |j| {
            ["successful", "failed", "dismissed"].contains(&j["status"].as_str().unwrap())
        })
        .await
    }

    /// Downloads every result of the successful job through `node`, checking each against
    /// the size and hash its results document gives: the documents' outputs, hrefs made
    /// relative.
    async fn download_results(&self, node: &str, id: &str) -> BTreeMap<String, String> {
        let results = self.get_json(node, &format!("/jobs/{id}/results")).await;
        let mut hashes = BTreeMap::new();
        for (name, link) in results.as_object().unwrap() {
            if name == "provenance" {
                continue;
            }
            let href = link["href"].as_str().unwrap();
            assert!(href.starts_with(node), "{href} is on {node}");
            let file = self.get(node, href).await;
            assert_eq!(file.status(), StatusCode::OK, "{href}");
            let bytes = file.bytes().await.unwrap();
            let sha = hex::encode(Sha256::digest(&bytes));
            assert_eq!(sha, link["sha256"].as_str().unwrap(), "{href}");
            assert_eq!(bytes.len() as u64, link["size"].as_u64().unwrap(), "{href}");
            hashes.insert(name.clone(), sha);
        }
        assert!(!hashes.is_empty(), "job {id} has results: {results}");
        hashes
    }
}

/// `jobs.worker` of each job (`NODE/INDEX`, the node a random id) and its attempts, read from
/// the database.
async fn workers_of_jobs(url: &str) -> BTreeMap<String, (String, i64)> {
    use sqlx::Connection;
    let mut db = sqlx::PgConnection::connect(url).await.expect("database");
    let rows: Vec<(String, Option<String>, i64)> =
        sqlx::query_as("SELECT id, worker, attempts FROM jobs")
            .fetch_all(&mut db)
            .await
            .expect("jobs");
    rows.into_iter()
        .map(|(id, worker, attempts)| (id, (worker.unwrap_or_default(), attempts)))
        .collect()
}

/// The node part of a worker id (`NODE/INDEX`).
fn node_of(worker: &str) -> &str {
    worker.split('/').next().unwrap_or(worker)
}

/// `svdeblur_jobs_finished_total` of a worker node's metrics for `process`, successful.
async fn finished_on(node: &Node, process: &str) -> u64 {
    let text = reqwest::Client::new()
        .get(format!("{}/metrics", node.address()))
        .bearer_auth(METRICS_TOKEN)
        .send()
        .await
        .expect("metrics")
        .text()
        .await
        .unwrap();
    let series =
        format!("svdeblur_jobs_finished_total{{process=\"{process}\",outcome=\"successful\"}} ");
    text.lines()
        .find_map(|l| l.strip_prefix(series.as_str()))
        .map_or(0, |v| v.trim().parse().expect("a count"))
}

/// The `status` values of an event stream's events, in order.
fn statuses(events: &str) -> Vec<String> {
    events
        .lines()
        .filter_map(|l| l.strip_prefix("data:"))
        .map(|d| serde_json::from_str::<Value>(d.trim()).expect("statusInfo JSON"))
        .map(|v| v["status"].as_str().unwrap().to_string())
        .collect()
}

/// A job's start instant (`YYYY-MM-DDTHH:MM:SS.mmmZ`, the database's clock): ordered as text.
fn started(job: &Value) -> String {
    let s = job["started"]
        .as_str()
        .expect("a started job has 'started'");
    assert_eq!(s.len(), 24, "{s}");
    s.to_string()
}

/// Within each station, the order of priority holds with a slack of one (two workers claim at
/// once): the job of the k-th highest priority started no later than that of the (k+2)-th.
fn assert_priority_order(name: &str, jobs: &[(i64, String)]) {
    let mut by_priority = jobs.to_vec();
    by_priority.sort_by_key(|j| std::cmp::Reverse(j.0));
    for i in 0..by_priority.len() {
        for j in i + 2..by_priority.len() {
            assert!(
                by_priority[i].1 <= by_priority[j].1,
                "station {name}: priority {} started at {}, after priority {} at {}: {by_priority:?}",
                by_priority[i].0,
                by_priority[i].1,
                by_priority[j].0,
                by_priority[j].1
            );
        }
    }
}

/// Fair shares with a slack of one (claims run concurrently): for any stations s and t and
/// any k, the k-th job of s to start started no later than the (k+2)-th job of t.
fn assert_fair(starts: &BTreeMap<String, Vec<String>>) {
    for (s, of_s) in starts {
        for (t, of_t) in starts {
            if s == t {
                continue;
            }
            for k in 0..of_s.len() {
                if let Some(later) = of_t.get(k + 2) {
                    assert!(
                        of_s[k] <= *later,
                        "unfair: job {} of station {s} started at {}, after job {} of station \
                         {t} at {later}; start times by station: {starts:#?}",
                        k + 1,
                        of_s[k],
                        k + 3
                    );
                }
            }
        }
    }
}

/// Thirty quick jobs of three stations (ten each: station A's queued first, then B's, then
/// C's, each station's priorities distinct and A's all above B's, B's above C's), all queued
/// through the two API nodes before the two worker nodes start. Each job is successful after
/// exactly one attempt, by one of the two worker nodes (the database's `worker` column), the
/// worker nodes together finished thirty jobs (none twice), and each job's results download
/// through either API node, the same bytes. The claims were fair between the stations (a
/// station's priority orders only its own jobs) and each station's jobs ran in its priority
/// order.
#[tokio::test]
async fn thirty_jobs_of_three_stations_run_once_each_and_fairly() {
    let url = test_database().unwrap_or_else(|e| panic!("{e}"));
    let stations: Vec<Station> = ["alpha", "bravo", "charlie"]
        .iter()
        .map(|n| Station::add(n, &url))
        .collect();
    let nodes = Nodes::start(&url, LONG_LEASE);
    // The worker nodes wait, frozen, until the queue is full.
    nodes.pause_worker(0);
    nodes.pause_worker(1);
    let f = small();
    // (station index, priority, job id), in the order queued.
    let mut queued = Vec::new();
    for (s, station) in stations.iter().enumerate() {
        let capture = station.capture(nodes.api(s), &f).await;
        for i in 0..10 {
            // A permutation of 0..9 above the next station's range.
            let priority = 20 - 10 * s as i64 + (i * 3 % 10) as i64;
            let id = station
                .job_id(
                    nodes.api(i),
                    "psf",
                    json!({"capture": capture, "grid": 5}),
                    priority,
                )
                .await;
            queued.push((s, priority, id));
        }
    }
    // Nothing runs before the workers do.
    let first = stations[0]
        .get_json(nodes.api(1), &format!("/jobs/{}", queued[0].2))
        .await;
    assert_eq!(first["status"], "accepted", "{first}");
    nodes.resume_worker(0);
    nodes.resume_worker(1);

    let mut starts: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut by_station: BTreeMap<String, Vec<(i64, String)>> = BTreeMap::new();
    for (n, (s, priority, id)) in queued.iter().enumerate() {
        let station = &stations[*s];
        let job = station.wait_final(nodes.api(n + 1), id).await;
        assert_eq!(job["status"], "successful", "{job}\n{}", nodes.logs());
        assert_eq!(job["attempts"], 1, "{job}");
        assert_eq!(job["priority"], *priority, "{job}");
        let (created, start, finished) = (
            job["created"].as_str().unwrap(),
            started(&job),
            job["finished"].as_str().unwrap().to_string(),
        );
        assert!(created <= start.as_str() && start <= finished, "{job}");
        starts
            .entry(station.name.clone())
            .or_default()
            .push(start.clone());
        by_station
            .entry(station.name.clone())
            .or_default()
            .push((*priority, start));
        // Each API node serves the results, the same files.
        let on_a = station.download_results(nodes.api(0), id).await;
        let on_b = station.download_results(nodes.api(1), id).await;
        assert_eq!(on_a, on_b, "job {id}");
    }

    // Exactly once: one attempt each by one of the two worker nodes, thirty finishes in all.
    let rows = workers_of_jobs(&url).await;
    assert_eq!(rows.len(), 30, "{rows:?}");
    let worker_nodes: BTreeSet<&str> = rows.values().map(|(w, _)| node_of(w)).collect();
    assert!(
        !worker_nodes.contains("") && worker_nodes.len() <= 2,
        "jobs ran on worker nodes {worker_nodes:?}"
    );
    assert!(rows.values().all(|(_, a)| *a == 1), "{rows:?}");
    let mut finished = 0;
    for w in &nodes.workers {
        finished += finished_on(w, "psf").await;
    }
    assert_eq!(finished, 30, "jobs finished by the worker nodes");
    let all = stations[0].get_json(nodes.api(0), "/jobs?limit=100").await;
    assert_eq!(
        all["jobs"].as_array().unwrap().len(),
        10,
        "a station lists only its own jobs: {all}"
    );

    for (name, jobs) in &by_station {
        assert_priority_order(name, jobs);
    }
    for s in starts.values_mut() {
        s.sort();
    }
    assert_fair(&starts);
}

/// A job slow enough to be surely running when its worker node is killed: Richardson-Lucy
/// iterations on a 128 x 128 capture.
fn slow_inputs(capture: &str) -> Value {
    json!({"capture": capture, "grid": 5, "iterations": 4000})
}

/// A worker node killed (`kill -9`) while it runs a job: the job stays `running` with that
/// worker until its lease runs out, then the other worker node takes it over and finishes it;
/// the job is successful once, after two attempts, and the surviving node finished it.
#[tokio::test]
async fn a_job_of_a_killed_worker_node_is_finished_by_the_other_after_its_lease() {
    let url = test_database().unwrap_or_else(|e| panic!("{e}"));
    let station = Station::add("kiruna", &url);
    let mut nodes = Nodes::start(&url, SHORT_LEASE);
    // Only the first worker node runs while the job starts: it is that node's.
    nodes.pause_worker(1);
    let f = fixture(128, 128, 400, 5.0);
    let capture = station.capture(nodes.api(0), &f).await;
    let job = station
        .job_id(nodes.api(0), "restore-lr", slow_inputs(&capture), 0)
        .await;
    let running = station
        .wait_until(nodes.api(1), &job, "running", |j| j["status"] == "running")
        .await;
    assert_eq!(running["attempts"], 1, "{running}");
    let first_worker = workers_of_jobs(&url).await[&job].0.clone();
    assert!(!first_worker.is_empty());
    nodes.resume_worker(1);
    nodes.workers[0].kill9();
    // The job was still running when its worker node was killed: not finished by it.
    let after_kill = station
        .get_json(nodes.api(0), &format!("/jobs/{job}"))
        .await;
    assert_eq!(
        after_kill["status"], "running",
        "the job was still running when its worker node was killed: {after_kill}"
    );
    assert!(
        nodes.workers[0].log().contains(&job),
        "the killed node logged the job it ran: {}",
        nodes.logs()
    );

    let done = station.wait_final(nodes.api(1), &job).await;
    assert_eq!(done["status"], "successful", "{done}\n{}", nodes.logs());
    assert_eq!(done["attempts"], 2, "{done}");
    let (second_worker, attempts) = workers_of_jobs(&url).await[&job].clone();
    assert_eq!(attempts, 2);
    assert_ne!(
        node_of(&second_worker),
        node_of(&first_worker),
        "the surviving node finished the job"
    );
    assert_eq!(finished_on(&nodes.workers[1], "restore-lr").await, 1);
    station.download_results(nodes.api(0), &job).await;
    station.download_results(nodes.api(1), &job).await;
}

/// An API node killed (`kill -9`) after queueing a job: the other API node, whose event
/// stream of the job was opened before the kill, streams it from `accepted` to `successful`;
/// polls and a stream opened after the kill answer too, and the results download from it.
/// The killed node answers nothing.
#[tokio::test]
async fn the_other_api_node_follows_a_job_of_a_killed_one_to_its_end() {
    let url = test_database().unwrap_or_else(|e| panic!("{e}"));
    let station = Station::add("esrange", &url);
    let mut nodes = Nodes::start(&url, SHORT_LEASE);
    // No job runs before the API node is killed.
    nodes.pause_worker(0);
    nodes.pause_worker(1);
    let f = fixture(128, 128, 400, 5.0);
    let capture = station.capture(nodes.api(0), &f).await;
    let job = station
        .job_id(
            nodes.api(0),
            "restore-lr",
            json!({"capture": capture, "grid": 5, "iterations": 1500}),
            0,
        )
        .await;
    let survivor = nodes.api(1).to_string();
    let events = station.get(&survivor, &format!("/jobs/{job}/events")).await;
    assert_eq!(events.status(), StatusCode::OK);
    assert_eq!(events.headers()["content-type"], "text/event-stream");
    let killed = nodes.api(0).to_string();
    nodes.apis[0].kill9();
    assert!(
        station.try_get(&killed, "/healthz").await.is_err(),
        "the killed node still answers"
    );
    let polled = station.get_json(&survivor, &format!("/jobs/{job}")).await;
    assert_eq!(polled["status"], "accepted", "{polled}");

    nodes.resume_worker(0);
    nodes.resume_worker(1);
    let running = station
        .wait_until(&survivor, &job, "running", |j| j["status"] != "accepted")
        .await;
    let second = station.get(&survivor, &format!("/jobs/{job}/events")).await;
    assert_eq!(second.status(), StatusCode::OK);
    let text = tokio::time::timeout(WAIT, events.text())
        .await
        .expect("the event stream ends when the job is final")
        .unwrap();
    let seen = statuses(&text);
    assert_eq!(seen.first().map(String::as_str), Some("accepted"), "{text}");
    assert!(seen.iter().any(|s| s == "running"), "{text}");
    assert_eq!(
        seen.last().map(String::as_str),
        Some("successful"),
        "{text}\n{}",
        nodes.logs()
    );
    let text = tokio::time::timeout(WAIT, second.text())
        .await
        .expect("the second event stream ends")
        .unwrap();
    assert_eq!(
        statuses(&text).last().map(String::as_str),
        Some("successful"),
        "a stream opened after the kill, while the job was {}: {text}",
        running["status"]
    );
    let done = station.wait_final(&survivor, &job).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_eq!(done["attempts"], 1, "{done}");
    station.download_results(&survivor, &job).await;
}

/// The PostgreSQL server stopped (fast shutdown) while jobs run and are queued, and started
/// again on the same port and data after the requests below: meanwhile the API nodes answer a
/// poll, a job list, an execute request and `/readyz` with 503 problem documents; after, the
/// nodes reconnect by themselves, the same requests succeed, and every job acknowledged
/// (before the outage and after it) is successful. A cluster of the test's own, as the shared
/// test server is in use by other tests.
#[tokio::test]
async fn the_nodes_ride_out_a_postgres_restart() {
    let mut cluster = Cluster::create().unwrap_or_else(|e| panic!("{e}"));
    let url = cluster.url();
    let station = Station::add("svalbard", &url);
    let nodes = Nodes::start(&url, SHORT_LEASE);
    let quick = small();
    let slow = fixture(128, 128, 400, 5.0);
    let quick_capture = station.capture(nodes.api(0), &quick).await;
    let slow_capture = station.capture(nodes.api(1), &slow).await;
    let mut acknowledged = Vec::new();
    for i in 0..2 {
        acknowledged.push(
            station
                .job_id(
                    nodes.api(i),
                    "restore-lr",
                    json!({"capture": slow_capture, "grid": 5, "iterations": 1500 + i}),
                    0,
                )
                .await,
        );
    }
    for i in 0..4 {
        acknowledged.push(
            station
                .job_id(
                    nodes.api(i),
                    "psf",
                    json!({"capture": quick_capture, "grid": 5}),
                    0,
                )
                .await,
        );
    }
    let first = acknowledged[0].clone();
    station
        .wait_until(nodes.api(0), &first, "running", |j| {
            j["status"] != "accepted"
        })
        .await;

    cluster.stop().unwrap_or_else(|e| panic!("{e}"));
    // Requests while the database is down, at once (each may wait for a connection).
    let first_path = format!("/jobs/{first}");
    let poll = station.get(nodes.api(0), &first_path);
    let list = station.get(nodes.api(1), "/jobs");
    let execute = station.execute(
        nodes.api(0),
        "psf",
        json!({"capture": quick_capture, "grid": 7}),
        0,
    );
    let ready = reqwest::get(format!("{}/readyz", nodes.api(1)));
    let (poll, list, execute, ready) = tokio::join!(poll, list, execute, ready);
    assert_problem(poll, StatusCode::SERVICE_UNAVAILABLE).await;
    assert_problem(list, StatusCode::SERVICE_UNAVAILABLE).await;
    assert_problem(execute.expect("request"), StatusCode::SERVICE_UNAVAILABLE).await;
    assert_eq!(
        ready.expect("request").status(),
        StatusCode::SERVICE_UNAVAILABLE,
        "/readyz while the database is down"
    );
    assert!(
        !cluster.is_running(),
        "the server stayed down through the requests"
    );
    cluster.start().unwrap_or_else(|e| panic!("{e}"));

    // The nodes reconnect by themselves: the same requests succeed (once their pools have
    // new connections).
    let deadline = Instant::now() + WAIT;
    loop {
        let r = station.get(nodes.api(0), &format!("/jobs/{first}")).await;
        if r.status() == StatusCode::OK {
            break;
        }
        assert_problem(r, StatusCode::SERVICE_UNAVAILABLE).await;
        assert!(Instant::now() < deadline, "no reconnection after {WAIT:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let listed = station.get_json(nodes.api(1), "/jobs").await;
    assert!(listed["jobs"].as_array().is_some(), "{listed}");
    for i in 0..4 {
        acknowledged.push(
            station
                .job_id(
                    nodes.api(i),
                    "psf",
                    json!({"capture": quick_capture, "grid": 7}),
                    0,
                )
                .await,
        );
    }
    for (n, id) in acknowledged.iter().enumerate() {
        let job = station.wait_final(nodes.api(n), id).await;
        assert_eq!(job["status"], "successful", "{job}\n{}", nodes.logs());
    }
    for i in 0..2 {
        let ready = reqwest::get(format!("{}/readyz", nodes.api(i)))
            .await
            .expect("request");
        assert_eq!(ready.status(), StatusCode::OK);
        for w in &nodes.workers {
            let r = reqwest::get(format!("{}/readyz", w.address()))
                .await
                .expect("request");
            assert_eq!(r.status(), StatusCode::OK, "a worker node is ready again");
        }
    }
    station
        .download_results(nodes.api(1), &acknowledged[0])
        .await;
}
