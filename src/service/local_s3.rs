//! A throwaway S3-compatible server on this machine for the tests of the object-store blob
//! backend (`--blobs s3://...`), so they run against a real S3 API under a plain `cargo test`:
//! [`test_bucket`] gives a new, empty bucket on it and the settings to reach it.
//!
//! The server is moto's (`moto_server`, or `python3 -m moto.server`; `pip install
//! 'moto[server]'`), one per test process, started by the first call on a free loopback port.
//! It keeps everything in memory and dies with the process: its parent-death signal is set (on
//! a thread that lives as long as the process, as the signal follows the spawning thread), and
//! an exit hook kills it. Each call creates its own bucket, so tests share the server and
//! nothing else. Without moto the call fails saying how to install it; the tests then fail,
//! never skip.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use object_store::aws::AmazonS3Builder;

/// What to do when moto is missing.
const INSTALL: &str = "the S3 blob store tests need moto's S3 server: install it with \
     `pip install 'moto[server]'` (`.ci/run` does)";

/// The credentials and region moto is given (it accepts any).
const ACCESS_KEY: &str = "svdeblur-test";
const SECRET_KEY: &str = "svdeblur-test-secret";
const REGION: &str = "us-east-1";

static SERVER: OnceLock<Result<String, String>> = OnceLock::new();
static BUCKETS: AtomicU64 = AtomicU64::new(0);
/// The running server's process id, for the exit hook.
static RUNNING: Mutex<Option<libc::pid_t>> = Mutex::new(None);

/// A new, empty bucket on the test process's S3 server.
#[derive(Debug, Clone)]
pub struct TestBucket {
    /// `http://127.0.0.1:PORT`.
    pub endpoint: String,
    pub bucket: String,
}

impl TestBucket {
    /// The `--blobs` value of `prefix` in this bucket.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{prefix}", self.bucket)
    }

    /// The environment a `svdeblur serve --blobs` process reaches the server with
    /// (`AmazonS3Builder::from_env` reads it).
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ACCESS_KEY_ID", ACCESS_KEY.into()),
            ("AWS_SECRET_ACCESS_KEY", SECRET_KEY.into()),
            ("AWS_REGION", REGION.into()),
            ("AWS_ENDPOINT_URL", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
        ]
    }

    /// The same settings as a builder, without touching this process's environment.
    pub fn builder(&self) -> AmazonS3Builder {
        AmazonS3Builder::new()
            .with_access_key_id(ACCESS_KEY)
            .with_secret_access_key(SECRET_KEY)
            .with_region(REGION)
            .with_endpoint(&self.endpoint)
            .with_allow_http(true)
            .with_bucket_name(&self.bucket)
    }

    /// The keys of every object in the bucket, sorted.
    pub async fn keys(&self) -> Vec<String> {
        use futures_util::StreamExt;
        use object_store::ObjectStore;
        let store = self.builder().build().expect("the test bucket's settings");
        let mut keys: Vec<String> = store
            .list(None)
            .map(|meta| meta.expect("listing the test bucket").location.to_string())
            .collect()
            .await;
        keys.sort();
        keys
    }
}

/// A new, empty bucket (see the module documentation); `Err` says why there is none and how
/// to install moto.
pub fn test_bucket() -> Result<TestBucket, String> {
    let endpoint = SERVER.get_or_init(start).as_ref().map_err(Clone::clone)?;
    let bucket = format!(
        "svdeblur-test-{}-{}",
        std::process::id(),
        BUCKETS.fetch_add(1, Ordering::SeqCst)
    );
    let status = request(endpoint, "PUT", &format!("/{bucket}"))?;
    if !(200..300).contains(&status) {
        return Err(format!(
            "creating the test bucket {bucket} on {endpoint}: HTTP {status}"
        ));
    }
    Ok(TestBucket {
        endpoint: endpoint.clone(),
        bucket,
    })
}

/// Sends a bodiless, unsigned request (moto does not check signatures); returns its status.
fn request(endpoint: &str, method: &str, path: &str) -> Result<u16, String> {
    let authority = endpoint.trim_start_matches("http://");
    let mut stream = TcpStream::connect(authority).map_err(|e| format!("{endpoint}: {e}"))?;
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .map_err(|e| format!("{endpoint}: {e}"))?;
    write!(
        stream,
        "{method} {path} HTTP/1.1\r\nHost: {authority}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )
    .map_err(|e| format!("{endpoint}: {e}"))?;
    let mut answer = String::new();
    stream
        .read_to_string(&mut answer)
        .map_err(|e| format!("{endpoint}: {e}"))?;
    answer
        .split(' ')
        .nth(1)
        .and_then(|code| code.parse().ok())
        .ok_or_else(|| format!("{endpoint}: not an HTTP answer: {answer:.200}"))
}

/// The command that runs moto's server: `moto_server` on `PATH`, else the module of the
/// `python3` on `PATH`.
fn moto_command() -> Result<Command, String> {
    let on_path = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|d| d.join("moto_server"))
            .find(|p| p.is_file())
    });
    if let Some(bin) = on_path {
        return Ok(Command::new(bin));
    }
    let importable = Command::new("python3")
        .args(["-c", "import moto.server"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !importable {
        return Err(format!(
            "moto_server is not on PATH and python3 cannot import moto.server: {INSTALL}"
        ));
    }
    let mut command = Command::new("python3");
    command.args(["-m", "moto.server"]);
    Ok(command)
}

fn free_port() -> Result<u16, String> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(|e| format!("finding a free loopback port: {e}"))
}

fn start() -> Result<String, String> {
    // A port picked free can be taken before the server binds it: then another.
    let mut last = String::new();
    for _ in 0..3 {
        let port = free_port()?;
        match run_moto(port) {
            Ok(endpoint) => return Ok(endpoint),
            Err(e) => last = e,
        }
    }
    Err(last)
}

/// Starts moto on `port` from a thread that lives as long as the process, and waits until it
/// answers.
fn run_moto(port: u16) -> Result<String, String> {
    let log_path: PathBuf =
        std::env::temp_dir().join(format!("svdeblur-moto-{}-{port}.log", std::process::id()));
    let log = std::fs::File::create(&log_path)
        .map_err(|e| format!("creating {}: {e}", log_path.display()))?;
    let log_err = log
        .try_clone()
        .map_err(|e| format!("opening {}: {e}", log_path.display()))?;
    let mut moto = moto_command()?;
    moto.args(["-H", "127.0.0.1", "-p", &port.to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::from(log))
        .stderr(Stdio::from(log_err));
    // SAFETY: prctl is async-signal-safe; it runs in the child before exec.
    unsafe {
        moto.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let (started, running) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("svdeblur-moto".into())
        .spawn(move || match moto.spawn() {
            Ok(mut child) => {
                let _ = started.send(Ok(child.id()));
                let status = child.wait();
                let _ = started.send(Err(format!("moto's server exited: {status:?}")));
                // The parent-death signal follows this thread: it must outlive the tests.
                loop {
                    std::thread::park();
                }
            }
            Err(e) => {
                let _ = started.send(Err(format!("starting moto's server: {e}: {INSTALL}")));
            }
        })
        .map_err(|e| format!("starting the moto thread: {e}"))?;
    let pid = running
        .recv()
        .map_err(|e| format!("starting moto's server: {e}"))??;
    let pid = libc::pid_t::try_from(pid).expect("a process id fits pid_t");
    *RUNNING.lock().expect("moto pid") = Some(pid);
    // SAFETY: registers a plain function without captures.
    unsafe {
        libc::atexit(stop_moto);
    }
    let endpoint = format!("http://127.0.0.1:{port}");
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if request(&endpoint, "GET", "/").is_ok_and(|status| status == 200) {
            let _ = std::fs::remove_file(&log_path);
            return Ok(endpoint);
        }
        let log = || std::fs::read_to_string(&log_path).unwrap_or_default();
        if let Ok(Err(exited)) = running.try_recv() {
            *RUNNING.lock().expect("moto pid") = None;
            return Err(format!("{exited}; its log:\n{}\n{INSTALL}", log()));
        }
        if Instant::now() > deadline {
            return Err(format!(
                "moto's server did not answer on port {port} within a minute; its log:\n{}",
                log()
            ));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The exit hook: kills the server.
extern "C" fn stop_moto() {
    let Ok(mut running) = RUNNING.lock() else {
        return;
    };
    if let Some(pid) = running.take() {
        // SAFETY: signals the server this process started.
        unsafe {
            libc::kill(pid, libc::SIGKILL);
        }
    }
}
