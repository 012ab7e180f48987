//! The restoration service (`svdeblur serve`): an HTTP API in the style of OGC API - Processes
//! Part 1, a durable job queue, a worker pool computing on a bounded rayon pool, a
//! content-addressed blob store and provenance for every result. `docs/architecture.md` walks
//! through it.
//!
//! Rooms, each owning one thing, from the HTTP layer down:
//! - `routes` (one module per resource with its `router()`; `routes::router` assembles them),
//!   `auth` (station tokens), `openapi` (the API definition), `problem` (RFC 9457 errors);
//! - `app` (the server's life: start, sweeps, shutdown) and `state` (what handlers reach);
//! - `worker` (claiming, leases, heartbeats, cancellation, shutdown of jobs), `run` (one job's
//!   inputs, the dispatch into `pipeline`, its provenance), `callbacks` (OGC subscriber
//!   notifications);
//! - `documents` (statusInfo and results, for routes and workers), `processes` (what can be
//!   run, its inputs and outputs), `provenance` (a job's provenance document);
//! - `blobs` (the files, their lock, commit and garbage collection: the invariant that no row
//!   points at a deleted file), `store` (the database interface, typed rows, their codec; all
//!   SQL is in its SQLite implementation), `config` (flags);
//! - `local` (the server as a child process on a loopback port, for the tests and benchmarks).
//!
//! Nothing below the HTTP layer imports `routes`.

pub mod app;
pub mod auth;
pub mod blobs;
pub mod callbacks;
pub mod config;
pub mod datetime;
pub mod documents;
pub mod local;
pub mod openapi;
pub mod problem;
pub mod processes;
pub mod provenance;
pub mod routes;
pub mod run;
pub mod state;
pub mod store;
pub mod worker;

use std::path::Path;

use store::Store as _;

use crate::{Error, Result};

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))
}

/// `svdeblur serve`: logs to stderr (`RUST_LOG`, default info), serves until SIGINT/SIGTERM.
pub fn serve_command(args: config::ServeArgs) -> Result<()> {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
    runtime()?
        .block_on(app::serve(args))
        .map_err(|e| Error::service("serve", format!("{e:#}")))
}

/// Shortest token `svdeblur token add` accepts (a hex-encoded 128-bit secret).
pub const MIN_TOKEN_LEN: usize = 32;

/// `svdeblur token create`: stores the hash of a new token for `station` and returns the token.
pub fn create_token(data_dir: &Path, station: &str) -> Result<String> {
    let token = auth::new_token();
    add_token(data_dir, station, &token)?;
    Ok(token)
}

/// `svdeblur token add`: stores the hash of a token chosen by the operator (a deployment's
/// environment) for `station`. Adding a token the station already has changes nothing, so a
/// deployment can run it at every start; a token of another station is refused.
pub fn add_token(data_dir: &Path, station: &str, token: &str) -> Result<()> {
    if station.trim().is_empty() {
        return Err(Error::input(
            "--station",
            "value",
            "the station name must not be empty",
        ));
    }
    if token.len() < MIN_TOKEN_LEN || !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(Error::input(
            "--token",
            "value",
            format!(
                "a token must be at least {MIN_TOKEN_LEN} visible ASCII characters (e.g. `openssl rand -hex 32`)"
            ),
        ));
    }
    std::fs::create_dir_all(data_dir)
        .map_err(|e| Error::io(format!("creating {}", data_dir.display()), e))?;
    let db = config::database_file(data_dir);
    runtime()?.block_on(async {
        let store = store::SqliteStore::open(&db)
            .await
            .map_err(|e| Error::service("opening the database", e))?;
        let hash = auth::token_hash(token);
        let existing = store
            .station_for_token(&hash)
            .await
            .map_err(|e| Error::service("reading the tokens", e))?;
        let result = match existing {
            Some(s) if s == station => Ok(()),
            Some(_) => Err(Error::input(
                "--token",
                "value",
                "this token already belongs to another station",
            )),
            None => store
                .insert_token(&hash, station)
                .await
                .map_err(|e| Error::service("storing the token", e)),
        };
        store.close().await;
        result
    })
}

#[cfg(test)]
mod tests {
    /// The layers: only the HTTP layer (`routes`, and `app`, `openapi` which assemble and
    /// describe it) names `routes`; workers, runs, documents, blobs and the store never do.
    #[test]
    fn nothing_below_the_http_layer_imports_routes() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/service");
        let mut files = Vec::new();
        let mut dirs = vec![root.clone()];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).expect("source directory") {
                let path = entry.expect("directory entry").path();
                if path.is_dir() {
                    if path.file_name() != Some("routes".as_ref()) {
                        dirs.push(path);
                    }
                } else if path.extension() == Some("rs".as_ref()) {
                    files.push(path);
                }
            }
        }
        let http = ["app.rs", "openapi.rs", "mod.rs"];
        let below: Vec<_> = files
            .iter()
            .filter(|f| {
                f.parent() != Some(root.as_path())
                    || !http.contains(&f.file_name().unwrap().to_str().unwrap())
            })
            .collect();
        assert!(below.iter().any(|f| f.ends_with("worker.rs")));
        assert!(below.iter().any(|f| f.ends_with("store/sqlite.rs")));
        for f in below {
            let text = std::fs::read_to_string(f).expect("source file");
            assert!(
                !text.contains("routes::") && !text.contains("routes;"),
                "{} imports routes: only the HTTP layer may",
                f.display()
            );
        }
    }

    /// Each module of the service starts with a doc comment saying what it owns.
    #[test]
    fn every_module_says_what_it_owns() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/service");
        let mut dirs = vec![root];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).expect("source directory") {
                let path = entry.expect("directory entry").path();
                if path.is_dir() {
                    dirs.push(path);
                } else if path.extension() == Some("rs".as_ref()) {
                    let text = std::fs::read_to_string(&path).expect("source file");
                    assert!(
                        text.starts_with("//!"),
                        "{} has no module doc",
                        path.display()
                    );
                }
            }
        }
    }
}
