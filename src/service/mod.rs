//! The restoration service (`svdeblur serve`): an HTTP API in the style of OGC API - Processes
//! Part 1, a durable job queue, a worker pool computing on a bounded rayon pool, a
//! content-addressed blob store and provenance for every result. `docs/architecture.md` walks
//! through it.
//!
//! Rooms, each owning one thing, from the HTTP layer down:
//! - `routes` (one module per resource with its `router()`; `routes::router` assembles them),
//!   `auth` (station tokens), `openapi` (the API definition), `problem` (RFC 9457 errors),
//!   `head` (request heads checked before hyper reads them), `fetch` (inputs given by
//!   reference);
//! - `app` (the server's life: start, sweeps, shutdown) and `state` (what handlers reach);
//! - `worker` (claiming, leases, heartbeats, cancellation, shutdown of jobs), `run` (one job's
//!   inputs, the dispatch into `pipeline`, its provenance), `callbacks` (OGC subscriber
//!   notifications), `metrics` (the node's Prometheus counters and histograms);
//! - `documents` (statusInfo and results, for routes and workers), `processes` (what can be
//!   run, its inputs and outputs), `provenance` (a job's provenance document);
//! - `blobs` (the files, their lock, commit and garbage collection: the invariant that no row
//!   points at a deleted file), `store` (the database interface, typed rows, their codec; all
//!   SQL is in its two implementations, SQLite and PostgreSQL), `config` (flags);
//! - `local` (the server as a child process on a loopback port) and `local_postgres` (a
//!   throwaway PostgreSQL server), for the tests and benchmarks (`crate::scale_out`, `svdeblur
//!   bench scale-out`, runs several nodes of this binary on one database).
//!
//! Nothing below the HTTP layer imports `routes`.

pub mod app;
pub mod auth;
pub mod blobs;
pub mod callbacks;
pub mod config;
pub mod datetime;
pub mod documents;
pub mod fetch;
pub mod head;
pub mod local;
pub mod local_postgres;
pub mod local_s3;
pub mod metrics;
pub mod openapi;
pub mod problem;
pub mod processes;
pub mod provenance;
pub mod routes;
pub mod run;
pub mod state;
pub mod store;
pub mod worker;

use crate::{Error, Result};

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))
}

/// `svdeblur serve`: logs to stderr (`RUST_LOG`, default info; text or JSON lines by
/// `--log-format`), serves until SIGINT/SIGTERM.
pub fn serve_command(args: config::ServeArgs) -> Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let log = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match args.log_format {
        config::LogFormat::Text => log
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .try_init(),
        config::LogFormat::Json => log
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .with_span_list(false)
            .try_init(),
    };
    runtime()?
        .block_on(app::serve(args))
        .map_err(|e| Error::service("serve", format!("{e:#}")))
}

/// Shortest token `svdeblur token add` accepts (a hex-encoded 128-bit secret).
pub const MIN_TOKEN_LEN: usize = 32;

fn station_name(station: &str) -> Result<()> {
    if station.trim().is_empty() {
        return Err(Error::input(
            "--station",
            "value",
            "the station name must not be empty",
        ));
    }
    Ok(())
}

/// Opens the database the token commands were given, runs `f` on it and closes it.
fn with_store<T>(
    database: &config::DatabaseArgs,
    f: impl AsyncFnOnce(&dyn store::Store) -> Result<T>,
) -> Result<T> {
    let db = database.database()?;
    runtime()?.block_on(async {
        let store = db
            .open(config::DEFAULT_IDEMPOTENCY)
            .await
            .map_err(|e| Error::service(format!("opening the database ({db})"), e))?;
        let result = f(store.as_ref()).await;
        store.close().await;
        result
    })
}

/// `svdeblur token create`: stores the hash of a new token for `station` and returns the token.
pub fn create_token(database: &config::DatabaseArgs, station: &str) -> Result<String> {
    let token = auth::new_token();
    add_token(database, station, &token)?;
    Ok(token)
}

/// `svdeblur token add`: stores the hash of a token chosen by the operator (a deployment's
/// environment) for `station`. Adding a token the station already has changes nothing, so a
/// deployment can run it at every start; a token of another station is refused.
pub fn add_token(database: &config::DatabaseArgs, station: &str, token: &str) -> Result<()> {
    station_name(station)?;
    if token.len() < MIN_TOKEN_LEN || !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(Error::input(
            "--token",
            "value",
            format!(
                "a token must be at least {MIN_TOKEN_LEN} visible ASCII characters (e.g. `openssl rand -hex 32`)"
            ),
        ));
    }
    with_store(database, async |store| {
        let hash = auth::token_hash(token);
        let existing = store
            .station_for_token(&hash)
            .await
            .map_err(|e| Error::service("reading the tokens", e))?;
        match existing {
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
        }
    })
}

/// `svdeblur token revoke`: deletes every token of `station` (a running server refuses them
/// from the next request); returns how many. A station with no token is an error, so a
/// misspelt name is not taken for a revocation.
pub fn revoke_tokens(database: &config::DatabaseArgs, station: &str) -> Result<u64> {
    station_name(station)?;
    let revoked = with_store(database, async |store| {
        store
            .revoke_tokens(station)
            .await
            .map_err(|e| Error::service("revoking the tokens", e))
    })?;
    if revoked == 0 {
        return Err(Error::input(
            "--station",
            "value",
            format!("station '{station}' has no token: nothing was revoked"),
        ));
    }
    Ok(revoked)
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
