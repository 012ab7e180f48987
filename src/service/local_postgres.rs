//! A throwaway PostgreSQL server on this machine for the tests and benchmarks of the
//! PostgreSQL store, so they run under a plain `cargo test` with no setup: [`test_database`]
//! gives the URL of a new, empty database on it.
//!
//! Unless `SVDEBLUR_TEST_DATABASE_URL` names a server (whose user may create databases), the
//! first call starts one cluster for the whole test process: `initdb` into a temporary folder,
//! then `postgres` on a free loopback port with its socket in that folder, durability off
//! (nothing in it outlives the process). The binaries are the machine's own: those of the
//! newest `/usr/lib/postgresql/<version>/bin` (Debian's layout), else the folder `initdb` on
//! `PATH` resolves to. As root (initdb refuses root) they run as the `postgres` user, which
//! owns the folder. The server dies with the process: its parent-death signal is set (on a
//! thread that lives as long as the process, as the signal follows the spawning thread), and
//! an exit hook stops it and removes the folder. Without PostgreSQL the call fails saying how
//! to install it; the tests then fail, never skip.
//!
//! A test that stops and restarts its server (a database outage) takes a [`Cluster`] of its own
//! instead, started the same way on a free port in a temporary folder: [`Cluster::stop`] shuts
//! it down (PostgreSQL's fast shutdown), [`Cluster::start`] starts it again on the same port and
//! folder, and dropping it stops it and removes the folder.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

/// The variable naming a server to create the test databases on instead.
pub const URL_VARIABLE: &str = "SVDEBLUR_TEST_DATABASE_URL";

/// The superuser of the throwaway cluster (trusted on loopback).
const USER: &str = "svdeblur";

/// What to do when PostgreSQL is missing.
const INSTALL: &str = "install PostgreSQL (Debian/Ubuntu: `apt-get install -y postgresql`; \
     `.ci/run` does) or set SVDEBLUR_TEST_DATABASE_URL=postgres://USER@HOST:PORT/postgres to a \
     server where USER may create databases";

/// The server the test databases are made on.
struct Server {
    /// The URL of a database to connect to for `CREATE DATABASE`.
    admin_url: String,
    /// The `psql` that runs it.
    psql: PathBuf,
}

static SERVER: OnceLock<Result<Server, String>> = OnceLock::new();
static DATABASES: AtomicU64 = AtomicU64::new(0);
/// The running cluster's postmaster and folder, for the exit hook.
static CLUSTER: Mutex<Option<(libc::pid_t, PathBuf)>> = Mutex::new(None);

/// The URL of a new, empty database (see the module documentation); `Err` says why there is
/// none and how to get PostgreSQL.
pub fn test_database() -> Result<String, String> {
    let server = SERVER.get_or_init(start).as_ref().map_err(Clone::clone)?;
    let name = format!(
        "svdeblur_test_{}_{}",
        std::process::id(),
        DATABASES.fetch_add(1, Ordering::SeqCst)
    );
    let out = Command::new(&server.psql)
        .arg(&server.admin_url)
        .args(["-v", "ON_ERROR_STOP=1", "-qAtc"])
        .arg(format!("CREATE DATABASE {name}"))
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("running {}: {e}", server.psql.display()))?;
    if !out.status.success() {
        return Err(format!(
            "creating the test database {name}: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    Ok(with_database(&server.admin_url, &name))
}

/// `url` naming database `name` instead of its own (its options kept).
fn with_database(url: &str, name: &str) -> String {
    let (scheme, rest) = url.split_once("://").unwrap_or(("postgres", url));
    let (rest, query) = match rest.split_once('?') {
        Some((r, q)) => (r, Some(q)),
        None => (rest, None),
    };
    let authority = rest.split('/').next().unwrap_or(rest);
    let mut out = format!("{scheme}://{authority}/{name}");
    if let Some(q) = query {
        out.push('?');
        out.push_str(q);
    }
    out
}

fn start() -> Result<Server, String> {
    if let Some(url) = std::env::var(URL_VARIABLE).ok().filter(|u| !u.is_empty()) {
        let psql = find_bin_dir()
            .map(|d| d.join("psql"))
            .filter(|p| p.exists())
            .unwrap_or_else(|| PathBuf::from("psql"));
        return Ok(Server {
            admin_url: url,
            psql,
        });
    }
    let bin = server_binaries()?;
    let user = run_as()?;
    let dir = init_cluster(&bin, user)?;
    // A port picked free can be taken before the server binds it: then another.
    let mut last = String::new();
    for _ in 0..3 {
        let port = free_port()?;
        match run_postgres(&bin, &dir, port, user, &[]) {
            Ok(postmaster) => {
                *CLUSTER.lock().expect("cluster") = Some((postmaster.pid, dir.clone()));
                // SAFETY: registers a plain function without captures.
                unsafe {
                    libc::atexit(stop_cluster);
                }
                return Ok(Server {
                    admin_url: admin_url(port),
                    psql: bin.join("psql"),
                });
            }
            Err(e) => last = e,
        }
    }
    Err(last)
}

/// The URL of the `postgres` database of a cluster on loopback `port`, as its superuser.
fn admin_url(port: u16) -> String {
    format!("postgres://{USER}@127.0.0.1:{port}/postgres")
}

/// The folder of PostgreSQL's server binaries, with `initdb`, `postgres` and `psql` in it.
fn server_binaries() -> Result<PathBuf, String> {
    let bin = find_bin_dir().ok_or_else(|| {
        format!("PostgreSQL's initdb was not found (in /usr/lib/postgresql/*/bin or on PATH): {INSTALL}")
    })?;
    for tool in ["initdb", "postgres", "psql"] {
        if !bin.join(tool).exists() {
            return Err(format!(
                "{} is missing beside initdb: {INSTALL}",
                bin.join(tool).display()
            ));
        }
    }
    Ok(bin)
}

/// A new temporary folder (kept: its owner removes it) holding a new cluster in `data/`, owned
/// by `user` when given.
fn init_cluster(bin: &Path, user: Option<(u32, u32)>) -> Result<PathBuf, String> {
    let dir = tempfile::Builder::new()
        .prefix("svdeblur-postgres-")
        .tempdir()
        .map_err(|e| format!("creating the cluster's folder: {e}"))?
        .keep();
    if let Some((uid, gid)) = user {
        std::os::unix::fs::chown(&dir, Some(uid), Some(gid))
            .map_err(|e| format!("giving {} to the postgres user: {e}", dir.display()))?;
    }
    let data = dir.join("data");
    let mut initdb = Command::new(bin.join("initdb"));
    initdb
        .arg("-D")
        .arg(&data)
        .args([
            "-U",
            USER,
            "-A",
            "trust",
            "-E",
            "UTF8",
            "--locale=C",
            "--no-sync",
        ])
        .current_dir(&dir)
        .stdin(Stdio::null());
    as_user(&mut initdb, user);
    let out = initdb
        .output()
        .map_err(|e| format!("running {}: {e}", bin.join("initdb").display()))?;
    if !out.status.success() {
        let _ = std::fs::remove_dir_all(&dir);
        return Err(format!(
            "initdb failed: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    Ok(dir)
}

/// The folder of PostgreSQL's server binaries.
fn find_bin_dir() -> Option<PathBuf> {
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let version = e.file_name().to_str()?.parse::<u32>().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").exists().then_some((version, bin))
        })
        .collect();
    versions.sort();
    if let Some((_, bin)) = versions.pop() {
        return Some(bin);
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join("initdb"))
        .find(|p| p.exists())
        .and_then(|p| std::fs::canonicalize(p).ok())
        .and_then(|p| p.parent().map(Path::to_path_buf))
}

/// The `postgres` user's ids when running as root (PostgreSQL refuses root), else `None`.
fn run_as() -> Result<Option<(u32, u32)>, String> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Ok(None);
    }
    let name = std::ffi::CString::new("postgres").expect("no NUL");
    // SAFETY: getpwnam reads a static entry; its fields are copied before any other call.
    let entry = unsafe { libc::getpwnam(name.as_ptr()) };
    if entry.is_null() {
        return Err(format!(
            "running as root, the cluster needs the 'postgres' user, which does not exist: {INSTALL}"
        ));
    }
    // SAFETY: entry is a valid passwd record (checked non-null above).
    let (uid, gid) = unsafe { ((*entry).pw_uid, (*entry).pw_gid) };
    Ok(Some((uid, gid)))
}

fn as_user(command: &mut Command, user: Option<(u32, u32)>) {
    if let Some((uid, gid)) = user {
        command
            .uid(uid)
            .gid(gid)
            .env("HOME", "/tmp")
            .env("USER", "postgres");
    }
}

fn free_port() -> Result<u16, String> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(|e| format!("finding a free loopback port: {e}"))
}

/// A postmaster this process started.
struct Postmaster {
    pid: libc::pid_t,
    /// Receives why it exited, once it has.
    exited: Mutex<std::sync::mpsc::Receiver<String>>,
}

impl Postmaster {
    /// Signals the postmaster (`SIGINT`: fast shutdown, `SIGQUIT`: immediate) and waits up
    /// to a minute for it to exit.
    fn stop(&self, signal: libc::c_int) -> Result<(), String> {
        // SAFETY: signals the postmaster this process started and has not seen exit.
        if unsafe { libc::kill(self.pid, signal) } != 0 {
            return Err(format!(
                "signalling postgres ({}): {}",
                self.pid,
                std::io::Error::last_os_error()
            ));
        }
        match self
            .exited
            .lock()
            .expect("postmaster")
            .recv_timeout(Duration::from_secs(60))
        {
            Ok(_) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => Ok(()),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => Err(format!(
                "postgres ({}) did not stop within a minute",
                self.pid
            )),
        }
    }
}

/// Starts the postmaster of the cluster in `dir` on `port` (with `settings`, `name=value`
/// each, besides this module's own) from a thread that lives as long as it does, and waits
/// until it answers.
fn run_postgres(
    bin: &Path,
    dir: &Path,
    port: u16,
    user: Option<(u32, u32)>,
    settings: &[&str],
) -> Result<Postmaster, String> {
    let log_path = dir.join(format!("postgres-{port}.log"));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(|e| format!("opening {}: {e}", log_path.display()))?;
    let log_err = log
        .try_clone()
        .map_err(|e| format!("opening {}: {e}", log_path.display()))?;
    let mut postgres = Command::new(bin.join("postgres"));
    postgres
        .arg("-D")
        .arg(dir.join("data"))
        .arg("-p")
        .arg(port.to_string())
        .arg("-k")
        .arg(dir)
        .args(["-c", "listen_addresses=127.0.0.1"])
        .args(["-c", "fsync=off", "-c", "synchronous_commit=off"])
        .args(["-c", "full_page_writes=off", "-c", "max_connections=300"]);
    for setting in settings {
        postgres.arg("-c").arg(setting);
    }
    postgres
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::from(log))
        .stderr(Stdio::from(log_err));
    as_user(&mut postgres, user);
    // SAFETY: prctl is async-signal-safe; it runs in the child after the user change (which
    // would clear it) and before exec. SIGQUIT is PostgreSQL's immediate shutdown.
    unsafe {
        postgres.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGQUIT) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let (started, running) = std::sync::mpsc::channel();
    let (exit_tx, exited) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("svdeblur-postgres".into())
        .spawn(move || match postgres.spawn() {
            Ok(mut child) => {
                let _ = started.send(Ok(child.id()));
                // The parent-death signal follows this thread: it waits as long as the
                // postmaster runs.
                let status = child.wait();
                let _ = exit_tx.send(format!("postgres exited: {status:?}"));
            }
            Err(e) => {
                let _ = started.send(Err(format!("starting postgres: {e}")));
            }
        })
        .map_err(|e| format!("starting the postgres thread: {e}"))?;
    let pid = running
        .recv()
        .map_err(|e| format!("starting postgres: {e}"))??;
    let pid = libc::pid_t::try_from(pid).expect("a process id fits pid_t");
    let deadline = Instant::now() + Duration::from_secs(60);
    let psql = bin.join("psql");
    loop {
        let ready = Command::new(&psql)
            .arg(admin_url(port))
            .args(["-qAtc", "SELECT 1"])
            .stdin(Stdio::null())
            .output()
            .is_ok_and(|o| o.status.success());
        if ready {
            return Ok(Postmaster {
                pid,
                exited: Mutex::new(exited),
            });
        }
        let log = || std::fs::read_to_string(&log_path).unwrap_or_default();
        if let Ok(exited) = exited.try_recv() {
            return Err(format!("{exited}; its log:\n{}", log()));
        }
        if Instant::now() > deadline {
            // SAFETY: signals the postmaster started above, which has not been waited for.
            unsafe {
                libc::kill(pid, libc::SIGQUIT);
            }
            return Err(format!(
                "postgres did not answer on port {port} within a minute; its log:\n{}",
                log()
            ));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A PostgreSQL server of one's own (see the module documentation): its superuser is trusted
/// on loopback, its data dies with it.
pub struct Cluster {
    bin: PathBuf,
    dir: PathBuf,
    port: u16,
    user: Option<(u32, u32)>,
    settings: Vec<String>,
    postmaster: Option<Postmaster>,
}

impl Cluster {
    /// A new cluster, running on a free loopback port.
    pub fn create() -> Result<Cluster, String> {
        Self::create_with(&[])
    }

    /// [`Cluster::create`] with server settings (`name=value` each, e.g.
    /// `shared_preload_libraries=pg_stat_statements`), kept across restarts.
    pub fn create_with(settings: &[&str]) -> Result<Cluster, String> {
        let bin = server_binaries()?;
        let user = run_as()?;
        let dir = init_cluster(&bin, user)?;
        let mut cluster = Cluster {
            bin,
            dir,
            port: 0,
            user,
            settings: settings.iter().map(|s| s.to_string()).collect(),
            postmaster: None,
        };
        // A port picked free can be taken before the server binds it: then another.
        let mut last = String::new();
        for _ in 0..3 {
            cluster.port = free_port()?;
            match cluster.start() {
                Ok(()) => return Ok(cluster),
                Err(e) => last = e,
            }
        }
        Err(last)
    }

    /// The URL of its `postgres` database, as its superuser.
    pub fn url(&self) -> String {
        admin_url(self.port)
    }

    /// The loopback port it listens on (the same across restarts).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The folder of its data and logs.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether the server runs.
    pub fn is_running(&self) -> bool {
        self.postmaster.is_some()
    }

    /// Stops the server as `pg_ctl stop -m fast` does (SIGINT: open sessions are ended, the
    /// data is checkpointed) and waits until it has exited. Nothing when it is stopped.
    pub fn stop(&mut self) -> Result<(), String> {
        match self.postmaster.take() {
            Some(postmaster) => postmaster.stop(libc::SIGINT),
            None => Ok(()),
        }
    }

    /// Starts the stopped server again, on the same port and folder, and waits until it
    /// answers. Nothing when it runs.
    pub fn start(&mut self) -> Result<(), String> {
        if self.postmaster.is_some() {
            return Ok(());
        }
        let settings: Vec<&str> = self.settings.iter().map(String::as_str).collect();
        self.postmaster = Some(run_postgres(
            &self.bin, &self.dir, self.port, self.user, &settings,
        )?);
        Ok(())
    }

    /// Creates database `name` (a plain identifier): its URL, as the superuser.
    pub fn create_database(&self, name: &str) -> Result<String, String> {
        self.psql("postgres", &format!("CREATE DATABASE {name}"))?;
        Ok(with_database(&self.url(), name))
    }

    /// Runs `sql` on database `database` with `psql`; its unaligned output, one row a line.
    pub fn psql(&self, database: &str, sql: &str) -> Result<String, String> {
        let out = Command::new(self.bin.join("psql"))
            .arg(with_database(&self.url(), database))
            .args(["-v", "ON_ERROR_STOP=1", "-qAtc", sql])
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("running psql: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "psql -c {sql:?}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
        Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if let Some(postmaster) = self.postmaster.take() {
            let _ = postmaster.stop(libc::SIGQUIT);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The exit hook: stops the cluster (immediate shutdown) and removes its folder.
extern "C" fn stop_cluster() {
    let Ok(mut cluster) = CLUSTER.lock() else {
        return;
    };
    if let Some((pid, dir)) = cluster.take() {
        // SAFETY: signals the postmaster this process started.
        unsafe {
            libc::kill(pid, libc::SIGQUIT);
        }
        // The postmaster removes its pid file as it goes; wait for that, briefly.
        let pid_file = dir.join("data/postmaster.pid");
        let deadline = Instant::now() + Duration::from_secs(5);
        while pid_file.exists() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

#[cfg(test)]
mod tests {
    use super::with_database;

    #[test]
    fn a_database_url_names_the_new_database_and_keeps_the_options() {
        assert_eq!(
            with_database("postgres://u:p@h:5/postgres?sslmode=disable", "t1"),
            "postgres://u:p@h:5/t1?sslmode=disable"
        );
        assert_eq!(
            with_database("postgresql://u@h", "t2"),
            "postgresql://u@h/t2"
        );
    }
}
