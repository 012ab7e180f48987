//! Bearer tokens per ground station. `svdeblur token create` prints a token once and stores only
//! its SHA-256; a request's station is the one its token belongs to, and every query is scoped to
//! it, so another station's captures and jobs answer 404. With no token at all the service runs
//! open (every request is the anonymous station ""), which `app` allows on loopback only.

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{header, StatusCode};
use rand::Rng;
use sha2::{Digest, Sha256};

use super::app::AppState;
use super::problem::Problem;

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

impl FromRequestParts<AppState> for Station {
    type Rejection = Problem;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Problem> {
        if state.open {
            return Ok(Station(String::new()));
        }
        let value = parts
            .headers
            .get(header::AUTHORIZATION)
            .ok_or_else(|| unauthorized("an 'Authorization: Bearer <token>' header is required"))?;
        let token = value
            .to_str()
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .ok_or_else(|| unauthorized("the Authorization header must be 'Bearer <token>'"))?;
        match state.store.station_for_token(&token_hash(token)).await? {
            Some(station) => Ok(Station(station)),
            None => Err(unauthorized("unknown token")),
        }
    }
}
