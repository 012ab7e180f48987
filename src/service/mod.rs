//! The restoration service (`svdeblur serve`): an HTTP API in the style of OGC API - Processes
//! Part 1, a durable SQLite job queue, a worker pool computing on a bounded rayon pool, a
//! content-addressed blob store and provenance for every result.
//!
//! Layout: `app` (state, router, life cycle), `routes` (handlers), `processes` (what can be
//! run and its inputs), `jobs` (workers and the dispatch into `pipeline`), `callbacks` (OGC
//! subscriber notifications), `store` (the database interface; every SQL statement is in its
//! SQLite implementation), `blobs` (files), `auth` (station tokens), `problem` (RFC 9457),
//! `config` (flags), `openapi` (the API definition, and its OpenAPI 3.0 form in `oas30`).

pub mod app;
pub mod auth;
pub mod blobs;
pub mod callbacks;
pub mod config;
pub mod jobs;
pub mod openapi;
pub mod problem;
pub mod processes;
pub mod routes;
pub mod store;

use std::path::Path;

use store::Store as _;

use crate::{Error, Result};

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("starting the async runtime", e))
}

fn failed(context: &str, e: impl std::fmt::Display) -> Error {
    Error::io(context, std::io::Error::other(e.to_string()))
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
        .map_err(|e| failed("serve", format!("{e:#}")))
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
            .map_err(|e| failed("opening the database", e))?;
        let hash = auth::token_hash(token);
        let existing = store
            .station_for_token(&hash)
            .await
            .map_err(|e| failed("reading the tokens", e))?;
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
                .map_err(|e| failed("storing the token", e)),
        };
        store.close().await;
        result
    })
}
