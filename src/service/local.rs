//! A service on this machine for the HTTP tests and the service benchmark: runs the
//! `svdeblur serve` binary on a random loopback port (`127.0.0.1:0`) with a data directory (a
//! fresh temporary one unless given), reads the address it prints, and owns the process until
//! it is dropped. A separate process, not a server inside the caller, so that a test can kill it
//! without cleanup (`kill -9`), stop it as an operator does (SIGTERM), freeze it (SIGSTOP, until
//! SIGCONT), start it again on the same data, and a benchmark can read the server's own memory
//! in `/proc`.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use crate::{Error, Result};

/// A running `svdeblur serve` process.
pub struct LocalServer {
    /// `http://127.0.0.1:PORT`.
    pub address: String,
    pub data_dir: PathBuf,
    /// Where its log (standard error) is appended.
    pub log_path: PathBuf,
    child: Child,
    /// Keeps the data directory alive when the server was given none.
    _dir: Option<tempfile::TempDir>,
}

/// The file the server's log (its standard error) is appended to, under its data directory.
pub const LOG_FILE: &str = "server.log";

impl LocalServer {
    /// Starts `binary serve` with `args` on a fresh temporary data directory.
    pub fn start(binary: &Path, args: &[&str]) -> Result<Self> {
        let dir =
            tempfile::tempdir().map_err(|e| Error::io("creating a temporary data directory", e))?;
        let mut server = Self::start_in(binary, dir.path(), args)?;
        server._dir = Some(dir);
        Ok(server)
    }

    /// Starts `binary serve` with `args` on `data_dir` (which may hold a previous run's data);
    /// its log is appended to [`LOG_FILE`] there.
    pub fn start_in(binary: &Path, data_dir: &Path, args: &[&str]) -> Result<Self> {
        Self::start_with_env(binary, data_dir, args, &[])
    }

    /// [`LocalServer::start_in`] with the environment variables `env` set too (an object
    /// store's settings, say).
    pub fn start_with_env(
        binary: &Path,
        data_dir: &Path,
        args: &[&str],
        env: &[(&str, String)],
    ) -> Result<Self> {
        Self::spawn(binary, data_dir, &data_dir.join(LOG_FILE), args, env)
    }

    /// [`Self::start_in`] with its log appended to `log_path` instead (nodes sharing one data
    /// directory, each with a log of its own).
    pub fn start_logged(
        binary: &Path,
        data_dir: &Path,
        log_path: &Path,
        args: &[&str],
    ) -> Result<Self> {
        Self::spawn(binary, data_dir, log_path, args, &[])
    }

    fn spawn(
        binary: &Path,
        data_dir: &Path,
        log_path: &Path,
        args: &[&str],
        env: &[(&str, String)],
    ) -> Result<Self> {
        let log_path = log_path.to_path_buf();
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .map_err(|e| Error::io(format!("opening {}", log_path.display()), e))?;
        let mut child = Command::new(binary)
            .args(["serve", "--bind", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .args(args)
            .env("RUST_LOG", "info")
            .envs(env.iter().map(|(k, v)| (k, v)))
            .stdout(Stdio::piped())
            .stderr(Stdio::from(log))
            .spawn()
            .map_err(|e| Error::io(format!("starting {}", binary.display()), e))?;
        let mut line = String::new();
        let read =
            BufReader::new(child.stdout.take().expect("stdout is piped")).read_line(&mut line);
        let address = match (read, line.trim().strip_prefix("listening on ")) {
            (Ok(_), Some(address)) => address.to_string(),
            (read, _) => {
                let _ = child.kill();
                let _ = child.wait();
                let log = std::fs::read_to_string(&log_path).unwrap_or_default();
                let printed = read
                    .map(|_| format!("{line:?}"))
                    .unwrap_or_else(|e| e.to_string());
                return Err(Error::service(
                    "starting the server",
                    format!("it printed {printed} instead of its address; its log:\n{log}"),
                ));
            }
        };
        Ok(LocalServer {
            address,
            data_dir: data_dir.to_path_buf(),
            log_path,
            child,
            _dir: None,
        })
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// SIGKILL (`kill -9`): nothing is flushed or cleaned up.
    pub fn kill(&mut self) -> Result<()> {
        self.child
            .kill()
            .map_err(|e| Error::io("killing the server", e))?;
        self.child
            .wait()
            .map_err(|e| Error::io("waiting for the server", e))?;
        Ok(())
    }

    /// SIGSTOP: the process is frozen (its connections stay open, it does nothing) until
    /// [`Self::resume`].
    pub fn pause(&self) -> Result<()> {
        self.signal(libc::SIGSTOP, "pausing the server")
    }

    /// SIGCONT: a paused process runs on.
    pub fn resume(&self) -> Result<()> {
        self.signal(libc::SIGCONT, "resuming the server")
    }

    fn signal(&self, signal: libc::c_int, what: &str) -> Result<()> {
        let pid = libc::pid_t::try_from(self.child.id()).expect("a process id fits pid_t");
        // SAFETY: sends a signal to our own child process, which has not been waited for.
        if unsafe { libc::kill(pid, signal) } != 0 {
            return Err(Error::io(what, std::io::Error::last_os_error()));
        }
        Ok(())
    }

    /// SIGTERM, then waits for the process to exit; returns whether it exited successfully.
    pub fn terminate(&mut self) -> Result<bool> {
        let pid = libc::pid_t::try_from(self.child.id()).expect("a process id fits pid_t");
        // SAFETY: sends a signal to our own child process, which has not been waited for.
        if unsafe { libc::kill(pid, libc::SIGTERM) } != 0 {
            return Err(Error::io(
                "signalling the server",
                std::io::Error::last_os_error(),
            ));
        }
        let status = self
            .child
            .wait()
            .map_err(|e| Error::io("waiting for the server", e))?;
        Ok(status.success())
    }

    /// What the server has logged so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log_path).unwrap_or_default()
    }
}

impl Drop for LocalServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
