//! The ground-station client (`svdeblur client`, and the demo): talks to the service over plain
//! HTTP and survives a flaky link. Every request, reading its whole answer included, is retried
//! with exponential backoff on a connection error, a silent link (see [`Backoff::timeout`]), an
//! answer cut short or a 502/503/504; a 429 (the station is at its limit of unfinished jobs)
//! waits the server's `Retry-After` and tries again, for up to [`QUEUE_WAIT`], without using up
//! attempts, since it is the service pacing the station, not a failure. Calibrations, uploads and job starts carry an
//! `Idempotency-Key` derived from the request's content, so a retry of a request the server did
//! receive gets the first response back instead of a second capture or job. Downloads go to a
//! temporary file that takes the result's name only once complete and checked.

use std::path::{Path, PathBuf};
use std::time::Duration;

use reqwest::multipart::{Form, Part};
use reqwest::{RequestBuilder, Response, StatusCode};
use serde_json::{json, Map, Value};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use crate::io::formats::{self, Capture};
use crate::progress::Progress;
use crate::{Error, Result};

/// How often `wait` polls a running job.
const POLL: Duration = Duration::from_millis(250);
/// Longest wait for a connection to the server.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);
/// How long in all a request answered 429 is retried, each time after the server's
/// `Retry-After` (1 s to 10 min; 10 s when it gives none).
pub const QUEUE_WAIT: Duration = Duration::from_secs(3600);

/// The wait a 429 answer asks for: its `Retry-After` in seconds, bounded.
fn retry_after(r: &Response) -> Duration {
    let seconds = r
        .headers()
        .get(reqwest::header::RETRY_AFTER)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .unwrap_or(10);
    Duration::from_secs(seconds.clamp(1, 600))
}

/// When an attempt has failed on the link, and how it is retried.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    /// Attempts in all (at least 1).
    pub attempts: u32,
    /// Delay before the first retry; doubled after each further failure.
    pub first_delay: Duration,
    pub max_delay: Duration,
    /// Longest silence of the link: from sending a request (its upload included) until the
    /// answer starts, and then between two pieces of the answer. An attempt is also failed when
    /// connecting takes over 10 s, so every attempt that makes no progress ends.
    pub timeout: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            attempts: 6,
            first_delay: Duration::from_millis(200),
            max_delay: Duration::from_secs(5),
            timeout: Duration::from_secs(60),
        }
    }
}

/// Why an attempt failed: on the link (retried) or for good.
enum Failure {
    Link(String),
    Final(Error),
}

/// An answer read in full: its status and body.
struct Answer {
    status: StatusCode,
    text: String,
}

/// The files of one capture to upload.
#[derive(Debug, Clone)]
pub struct CaptureFiles {
    pub image: PathBuf,
    pub psd: PathBuf,
    /// Capture metadata (exposure window) JSON; default: the whole stream.
    pub capture: Option<PathBuf>,
}

/// A connection to one service.
pub struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
    backoff: Backoff,
}

fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(format!("reading {}", path.display()), e))
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "upload".into())
}

impl Client {
    /// A client of the service at `server` (e.g. `http://127.0.0.1:8080`).
    pub fn new(server: &str, token: Option<String>, backoff: Backoff) -> Result<Self> {
        let base = server.trim_end_matches('/').to_string();
        if !(base.starts_with("http://") || base.starts_with("https://")) {
            return Err(Error::input(
                "--server",
                "value",
                format!("'{server}' is not an http:// URL"),
            ));
        }
        let http = reqwest::Client::builder()
            .connect_timeout(CONNECT_TIMEOUT)
            .read_timeout(backoff.timeout)
            .build()
            .map_err(|e| Error::service("building the HTTP client", e))?;
        Ok(Client {
            http,
            base,
            token,
            backoff,
        })
    }

    /// The URL of `path` on the server, or `path` itself when it is absolute (the server's
    /// hrefs are).
    fn url(&self, path: &str) -> String {
        if path.starts_with("http://") || path.starts_with("https://") {
            path.to_string()
        } else {
            format!("{}{path}", self.base)
        }
    }

    /// What went wrong on the link, naming a silence as such.
    fn link_problem(&self, e: &reqwest::Error) -> String {
        if e.is_timeout() && !e.is_connect() {
            format!("the link was silent for {:?}", self.backoff.timeout)
        } else {
            error_chain(e)
        }
    }

    /// Sends the request `build` makes and hands its answer to `read`; both again after a
    /// link failure (of either) or a 502/503/504, with exponential backoff. `what` names the
    /// request in errors.
    async fn exchange<T>(
        &self,
        what: &str,
        build: impl Fn() -> RequestBuilder,
        read: impl AsyncFn(Response) -> std::result::Result<T, Failure>,
    ) -> Result<T> {
        let mut delay = self.backoff.first_delay;
        let attempts = self.backoff.attempts.max(1);
        let mut attempt = 1;
        let mut queued_for = Duration::ZERO;
        loop {
            let mut request = build();
            if let Some(t) = &self.token {
                request = request.bearer_auth(t);
            }
            let problem = match request.send().await {
                Ok(r) if r.status() == StatusCode::TOO_MANY_REQUESTS && queued_for < QUEUE_WAIT => {
                    let wait = retry_after(&r);
                    let detail = r
                        .json::<Value>()
                        .await
                        .ok()
                        .and_then(|v| v["detail"].as_str().map(str::to_string))
                        .unwrap_or_else(|| "too many requests".into());
                    eprintln!("{what}: the server answered 429: {detail}; retrying in {wait:?}");
                    tokio::time::sleep(wait).await;
                    queued_for += wait;
                    continue;
                }
                Ok(r) if matches!(r.status().as_u16(), 502..=504) => {
                    format!("the server answered {}", r.status())
                }
                Ok(r) => match read(r).await {
                    Ok(v) => return Ok(v),
                    Err(Failure::Link(problem)) => problem,
                    Err(Failure::Final(e)) => return Err(e),
                },
                Err(e) if e.is_builder() => return Err(Error::service(what, e)),
                Err(e) => self.link_problem(&e),
            };
            if attempt >= attempts {
                return Err(Error::service(
                    what,
                    format!("{problem} (gave up after {attempts} attempts)"),
                ));
            }
            eprintln!("{what}: {problem}; retrying in {delay:?} (attempt {attempt} of {attempts})");
            tokio::time::sleep(delay).await;
            delay = (delay * 2).min(self.backoff.max_delay);
            attempt += 1;
        }
    }

    /// Sends the request `build` makes and reads its answer in full, retried as [`Self::exchange`]
    /// says.
    async fn send(&self, what: &str, build: impl Fn() -> RequestBuilder) -> Result<Answer> {
        self.exchange(what, build, async |r: Response| {
            let status = r.status();
            let text = r.text().await.map_err(|e| {
                Failure::Link(format!("reading the response: {}", self.link_problem(&e)))
            })?;
            Ok(Answer { status, text })
        })
        .await
    }

    /// The JSON body of an answer with status `want`, or an error with the server's problem
    /// detail.
    fn expect_json(what: &str, answer: Answer, want: StatusCode) -> Result<Value> {
        let Answer { status, text } = answer;
        if status != want {
            let detail = serde_json::from_str::<Value>(&text)
                .ok()
                .and_then(|v| v["detail"].as_str().map(str::to_string))
                .unwrap_or(text);
            return Err(Error::service(
                what,
                format!("the server answered {status}: {detail}"),
            ));
        }
        serde_json::from_str(&text)
            .map_err(|e| Error::service(what, format!("the response is not JSON: {e}")))
    }

    fn id_of(what: &str, body: &Value, field: &str) -> Result<String> {
        body[field]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| Error::service(what, format!("the response has no '{field}': {body}")))
    }

    /// `GET /healthz`: Ok when the service answers 200.
    pub async fn health(&self) -> Result<()> {
        let r = self
            .send("GET /healthz", || self.http.get(self.url("/healthz")))
            .await?;
        Self::expect_json("GET /healthz", r, StatusCode::OK).map(|_| ())
    }

    /// The id of the calibration `spec`: a calibration JSON file is checked locally and stored
    /// (`POST /calibrations`, with an idempotency key that is the hash of the file, so a retry
    /// or a later submit of the same file gets the calibration stored first); anything else is
    /// the id of a stored one, which must exist.
    pub async fn calibration(&self, spec: &str) -> Result<String> {
        let path = Path::new(spec);
        if !path.is_file() {
            let what = format!("GET /calibrations/{spec}");
            let r = self
                .send(&what, || {
                    self.http.get(self.url(&format!("/calibrations/{spec}")))
                })
                .await?;
            let body = Self::expect_json(
                &format!("{what} (--calibration is neither a file nor a stored id)"),
                r,
                StatusCode::OK,
            )?;
            return Self::id_of(&what, &body, "id");
        }
        let doc = read(path)?;
        // Checked here, so a bad file fails before anything is sent.
        let name = path.display().to_string();
        let text = std::str::from_utf8(&doc)
            .map_err(|e| Error::input(&name, "file", format!("not UTF-8 text: {e}")))?;
        formats::parse_calibration(text, &name)?;
        let key = format!("calibration-{}", &sha256_hex(&doc)[..40]);
        let what = "POST /calibrations";
        let r = self
            .send(what, || {
                self.http
                    .post(self.url("/calibrations"))
                    .header("content-type", "application/json")
                    .header("Idempotency-Key", &key)
                    .body(doc.clone())
            })
            .await?;
        let body = Self::expect_json(what, r, StatusCode::CREATED)?;
        Self::id_of(what, &body, "id")
    }

    /// Uploads a capture (`POST /captures`) and returns its id. The idempotency key is the hash
    /// of the three parts, so every retry of the same upload carries the same key.
    pub async fn upload(&self, files: &CaptureFiles, calibration_id: &str) -> Result<String> {
        let image = read(&files.image)?;
        let psd = read(&files.psd)?;
        let capture = match &files.capture {
            Some(p) => formats::read_capture_file(p)?,
            None => Capture::default(),
        };
        let mut meta = match serde_json::to_value(capture) {
            Ok(Value::Object(m)) => m,
            _ => Map::new(),
        };
        meta.insert("calibration_id".into(), json!(calibration_id));
        let meta = Value::Object(meta).to_string().into_bytes();
        let key = format!(
            "capture-{}",
            &sha256_hex(
                format!(
                    "{}:{}:{}",
                    sha256_hex(&image),
                    sha256_hex(&psd),
                    sha256_hex(&meta)
                )
                .as_bytes()
            )[..40]
        );
        let (image_name, psd_name) = (file_name(&files.image), file_name(&files.psd));
        let what = "POST /captures";
        let r = self
            .send(what, || {
                let form = Form::new()
                    .part(
                        "image",
                        Part::bytes(image.clone()).file_name(image_name.clone()),
                    )
                    .part("psd", Part::bytes(psd.clone()).file_name(psd_name.clone()))
                    .part("meta", Part::bytes(meta.clone()).file_name("meta.json"));
                self.http
                    .post(self.url("/captures"))
                    .header("Idempotency-Key", &key)
                    .multipart(form)
            })
            .await?;
        let body = Self::expect_json(what, r, StatusCode::CREATED)?;
        Self::id_of(what, &body, "id")
    }

    /// Starts `process` on a capture (`POST /processes/{process}/execution`) with the extra
    /// `inputs`, and returns the job id. The idempotency key is the hash of the request.
    pub async fn execute(
        &self,
        process: &str,
        capture_id: &str,
        inputs: Map<String, Value>,
    ) -> Result<String> {
        let mut inputs = inputs;
        inputs.insert("capture".into(), json!(capture_id));
        let body = json!({ "inputs": inputs });
        let key = format!(
            "execution-{}",
            &sha256_hex(format!("{process}:{body}").as_bytes())[..40]
        );
        let what = format!("POST /processes/{process}/execution");
        let r = self
            .send(&what, || {
                self.http
                    .post(self.url(&format!("/processes/{process}/execution")))
                    .header("Prefer", "respond-async")
                    .header("Idempotency-Key", &key)
                    .json(&body)
            })
            .await?;
        let body = Self::expect_json(&what, r, StatusCode::CREATED)?;
        Self::id_of(&what, &body, "jobID")
    }

    /// `GET /jobs/{id}`: the job's status document.
    pub async fn status(&self, job: &str) -> Result<Value> {
        let what = format!("GET /jobs/{job}");
        let r = self
            .send(&what, || self.http.get(self.url(&format!("/jobs/{job}"))))
            .await?;
        Self::expect_json(&what, r, StatusCode::OK)
    }

    /// Polls the job until it is final, reporting its progress; an error unless it succeeded.
    pub async fn wait(&self, job: &str, progress: &dyn Progress) -> Result<Value> {
        loop {
            let status = self.status(job).await?;
            let state = status["status"].as_str().unwrap_or("unknown");
            let percent = status["progress"].as_f64().unwrap_or(0.0);
            progress.update(percent / 100.0, status["stage"].as_str().unwrap_or(state));
            match state {
                "successful" => return Ok(status),
                "failed" | "dismissed" => {
                    return Err(Error::service(
                        format!("job {job}"),
                        format!(
                            "{state}: {}",
                            status["message"].as_str().unwrap_or("no message")
                        ),
                    ))
                }
                _ => tokio::time::sleep(POLL).await,
            }
        }
    }

    /// Downloads a successful job's results and its provenance (`provenance.json`) into `out`,
    /// checking each file's SHA-256; returns the files written.
    pub async fn fetch(&self, job: &str, out: &Path) -> Result<Vec<PathBuf>> {
        let what = format!("GET /jobs/{job}/results");
        let r = self
            .send(&what, || {
                self.http.get(self.url(&format!("/jobs/{job}/results")))
            })
            .await?;
        let results = Self::expect_json(&what, r, StatusCode::OK)?;
        let Value::Object(results) = results else {
            return Err(Error::service(&what, "the response is not an object"));
        };
        std::fs::create_dir_all(out)
            .map_err(|e| Error::io(format!("creating {}", out.display()), e))?;
        let mut written = Vec::new();
        for (name, link) in &results {
            if name == "provenance" {
                continue;
            }
            if name.contains(['/', '\\']) || name.starts_with('.') {
                return Err(Error::service(
                    &what,
                    format!("refusing the result name '{name}'"),
                ));
            }
            let href = link["href"]
                .as_str()
                .ok_or_else(|| Error::service(&what, format!("result '{name}' has no href")))?;
            let dest = out.join(name);
            self.download(href, link["sha256"].as_str(), &dest).await?;
            written.push(dest);
        }
        let what = format!("GET /jobs/{job}/provenance");
        let r = self
            .send(&what, || {
                self.http.get(self.url(&format!("/jobs/{job}/provenance")))
            })
            .await?;
        let provenance = Self::expect_json(&what, r, StatusCode::OK)?;
        let text = serde_json::to_string_pretty(&provenance).expect("JSON serialises");
        written.push(write_file(&out.join("provenance.json"), text.as_bytes())?);
        Ok(written)
    }

    /// Downloads `href` into `dest` through a temporary file beside it, checking the SHA-256
    /// against `sha256` if given. A transfer cut short, stalled or corrupted is retried; a partial
    /// file never takes `dest`'s name.
    async fn download(&self, href: &str, sha256: Option<&str>, dest: &Path) -> Result<()> {
        let what = format!("GET {href}");
        let part = partial(dest);
        self.exchange(
            &what,
            || self.http.get(self.url(href)),
            async |r: Response| {
                if r.status() != StatusCode::OK {
                    return Err(Failure::Final(Error::service(
                        &what,
                        format!("the server answered {}", r.status()),
                    )));
                }
                let saved = match (self.save(r, &part).await, sha256) {
                    (Ok(got), Some(want)) if got != want => Err(Failure::Link(format!(
                        "SHA-256 {got} does not match the listed {want}"
                    ))),
                    (Ok(_), _) => rename(&part, dest).map_err(Failure::Final),
                    (Err(f), _) => Err(f),
                };
                if saved.is_err() {
                    let _ = std::fs::remove_file(&part);
                }
                saved
            },
        )
        .await
    }

    /// Writes the body of `r` to `path`; returns its SHA-256.
    async fn save(&self, mut r: Response, path: &Path) -> std::result::Result<String, Failure> {
        let io = |e| Failure::Final(Error::io(format!("writing {}", path.display()), e));
        let mut file = tokio::fs::File::create(path).await.map_err(io)?;
        let mut hash = Sha256::new();
        while let Some(chunk) = r
            .chunk()
            .await
            .map_err(|e| Failure::Link(format!("reading the file: {}", self.link_problem(&e))))?
        {
            hash.update(&chunk);
            file.write_all(&chunk).await.map_err(io)?;
        }
        file.flush().await.map_err(io)?;
        Ok(hex::encode(hash.finalize()))
    }

    /// Calibration, upload, job start, wait (with `progress`) and download into `out`: what a
    /// ground station does with one capture. Returns the job id.
    pub async fn submit(&self, s: &Submission<'_>, progress: &dyn Progress) -> Result<String> {
        let calibration = self.calibration(s.calibration).await?;
        let capture = self.upload(s.files, &calibration).await?;
        eprintln!("calibration {calibration}, capture {capture}");
        let job = self.execute(s.process, &capture, s.inputs.clone()).await?;
        eprintln!("job {job} ({})", s.process);
        if s.wait || s.out.is_some() {
            self.wait(&job, progress).await?;
        }
        if let Some(out) = s.out {
            for f in self.fetch(&job, out).await? {
                eprintln!("wrote {}", f.display());
            }
        }
        Ok(job)
    }
}

/// One capture to process.
pub struct Submission<'a> {
    /// A calibration JSON file, or the id of a stored calibration.
    pub calibration: &'a str,
    pub files: &'a CaptureFiles,
    pub process: &'a str,
    /// Process inputs besides `capture` (grid, model, options, ...).
    pub inputs: Map<String, Value>,
    /// Wait until the job is final.
    pub wait: bool,
    /// Wait, then download the results here.
    pub out: Option<&'a Path>,
}

/// The temporary file `path` is written to before it takes its name: hidden, beside it.
fn partial(path: &Path) -> PathBuf {
    path.with_file_name(format!(".{}.part", file_name(path)))
}

fn rename(from: &Path, to: &Path) -> Result<()> {
    std::fs::rename(from, to).map_err(|e| {
        Error::io(
            format!("renaming {} to {}", from.display(), to.display()),
            e,
        )
    })
}

/// Writes `bytes` to `path` through [`partial`], so `path` is whole or absent.
fn write_file(path: &Path, bytes: &[u8]) -> Result<PathBuf> {
    let part = partial(path);
    std::fs::write(&part, bytes)
        .map_err(|e| Error::io(format!("writing {}", part.display()), e))
        .and_then(|()| rename(&part, path))
        .inspect_err(|_| {
            let _ = std::fs::remove_file(&part);
        })?;
    Ok(path.to_path_buf())
}

/// An error with its causes ("error sending request: connection reset by peer").
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(&format!(": {s}"));
        source = s.source();
    }
    text
}
