//! Bearer tokens per ground station. `svdeblur token create` prints a token once and stores only
//! its SHA-256; a request's station is the one its token belongs to, and every query is scoped to
//! it, so another station's captures and jobs answer 404. While no token exists at all the
//! service runs open (every request is the anonymous station ""), which `app` allows on loopback
//! only; the first token created, even while the server runs, ends open mode for good.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{header, StatusCode};
use rand::Rng;
use sha2::{Digest, Sha256};

use super::problem::Problem;
use super::state::AppState;
use super::store::{Store, StoreError};

/// How long an open server trusts its last look at the token table.
const OPEN_RECHECK: Duration = Duration::from_secs(1);

/// Whether requests need no token: only while the token table is empty, looked at again at most
/// every [`OPEN_RECHECK`]. Once a token exists the server stays closed until it restarts.
pub struct OpenMode {
    open: AtomicBool,
    next_check: Mutex<Instant>,
}

impl OpenMode {
    pub fn new(open: bool) -> Self {
        OpenMode {
            open: AtomicBool::new(open),
            next_check: Mutex::new(Instant::now() + OPEN_RECHECK),
        }
    }

    /// Whether a request without a token is served now.
    pub async fn is_open(&self, store: &dyn Store) -> Result<bool, StoreError> {
        if !self.open.load(Ordering::Acquire) {
            return Ok(false);
        }
        {
            let mut next = self.next_check.lock().expect("open-mode clock");
            let now = Instant::now();
            if now < *next {
                return Ok(true);
            }
            *next = now + OPEN_RECHECK;
        }
        if store.token_count().await? > 0 && self.open.swap(false, Ordering::AcqRel) {
            tracing::warn!("a station token exists: open mode ends, every request needs a token");
        }
        Ok(self.open.load(Ordering::Acquire))
    }
}

/// The station a request acts for.
#[derive(Debug, Clone)]
pub struct Station(pub String);

/// SHA-256 of a token, hex: what the database keeps.
pub fn token_hash(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

/// A new random token (256 bits).
pub fn new_token() -> String {
    let bytes: [u8; 32] = rand::rng().random();
    format!("svd_{}", hex::encode(bytes))
}

fn unauthorized(detail: &str) -> Problem {
    Problem {
        bearer_challenge: true,
        ..Problem::new(StatusCode::UNAUTHORIZED, "unauthorized", detail)
            .at("Authorization", "header")
    }
}

/// The token of an `Authorization` value `Bearer <token>`: the scheme's name in any case
/// (RFC 9110 section 11.1), then one or more spaces.
fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, rest) = value.split_once(' ')?;
    let token = rest.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

/// Where a `/metrics` request came in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MetricsDoor {
    /// The service's own address.
    Main,
    /// The `--metrics-bind` address.
    Scraper,
}

/// Whether a `/metrics` request may read the service's metrics: the metrics token when one is
/// set (wherever `/metrics` is served); else freely on the metrics address, and on the main one
/// only while the service runs open. The main address does not serve them while a metrics
/// address exists (404), so there is one way in to guard.
pub async fn metrics_access(
    state: &AppState,
    headers: &axum::http::HeaderMap,
    door: MetricsDoor,
) -> Result<(), Problem> {
    if door == MetricsDoor::Main && state.config.metrics_bind.is_some() {
        return Err(Problem::new(
            StatusCode::NOT_FOUND,
            "not-found",
            "the metrics are served on the metrics address (--metrics-bind), not here",
        ));
    }
    match &state.config.metrics_token {
        Some(expected) => {
            let given = headers
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(bearer_token)
                .ok_or_else(|| {
                    unauthorized("the metrics need 'Authorization: Bearer <metrics token>'")
                })?;
            // Compared as hashes: equal length, and a timing difference tells nothing of the token.
            if token_hash(given) != token_hash(expected) {
                return Err(unauthorized("not the metrics token"));
            }
            Ok(())
        }
        None if door == MetricsDoor::Scraper => Ok(()),
        None if state.open.is_open(state.store.as_ref()).await? => Ok(()),
        None => Err(unauthorized(
            "the metrics are the whole service's: a station token does not open them; start \
             the server with --metrics-token or --metrics-bind to read them",
        )),
    }
}

impl FromRequestParts<AppState> for Station {
    type Rejection = Problem;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Problem> {
        if state.open.is_open(state.store.as_ref()).await? {
            return Ok(Station(String::new()));
        }
        let value = parts
            .headers
            .get(header::AUTHORIZATION)
            .ok_or_else(|| unauthorized("an 'Authorization: Bearer <token>' header is required"))?;
        let token = value
            .to_str()
            .ok()
            .and_then(bearer_token)
            .ok_or_else(|| unauthorized("the Authorization header must be 'Bearer <token>'"))?;
        match state.store.station_for_token(&token_hash(token)).await? {
            Some(station) => Ok(Station(station)),
            None => Err(unauthorized("unknown token")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::bearer_token;

    #[test]
    fn the_bearer_scheme_is_case_insensitive() {
        for value in ["Bearer abc", "bearer abc", "BEARER  abc ", "bEaReR abc"] {
            assert_eq!(bearer_token(value), Some("abc"), "{value:?}");
        }
        for value in ["Basic abc", "Bearer", "Bearer ", "Bearerabc", "Token abc"] {
            assert_eq!(bearer_token(value), None, "{value:?}");
        }
    }
}
