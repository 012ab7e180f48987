//! The base URL of absolute hrefs: OGC clients (OWSLib, QGIS) follow the links the service
//! returns as they are, so every href and `Location` is absolute. The base is `--public-url`
//! when it is set; otherwise the request's `Host` with `http`, or, when the peer is one of
//! `--trusted-proxies`, what the proxy says the client asked for: RFC 7239 `Forwarded`
//! (`proto=`, `host=` of its first element), else `X-Forwarded-Proto` / `X-Forwarded-Host`.
//! From any other peer those headers are ignored, so a client cannot make the service hand
//! out links to a host of its choosing.

use std::net::SocketAddr;

use axum::extract::{ConnectInfo, FromRequestParts};
use axum::http::request::Parts;
use axum::http::uri::Authority;
use axum::http::{header, HeaderMap};

use crate::service::config::ServeArgs;
use crate::service::problem::Problem;
use crate::service::state::AppState;

/// Longest `Host` (or forwarded host) used in an href.
const MAX_HOST_LEN: usize = 255;

/// `scheme://authority[/prefix]`, no trailing slash: `format!("{base}/jobs")` is an href.
#[derive(Debug, Clone)]
pub struct BaseUrl(pub String);

impl BaseUrl {
    /// The absolute href of `path` (which starts with `/`).
    pub fn href(&self, path: &str) -> String {
        format!("{}{path}", self.0)
    }
}

/// A host as an href may carry it: a valid authority (host and optional port), no user.
fn valid_host(h: &str) -> Option<&str> {
    let h = h.trim();
    if h.is_empty() || h.len() > MAX_HOST_LEN || h.contains('@') {
        return None;
    }
    h.parse::<Authority>().ok().map(|_| h)
}

fn valid_proto(p: &str) -> Option<&'static str> {
    match p.trim().to_ascii_lowercase().as_str() {
        "http" => Some("http"),
        "https" => Some("https"),
        _ => None,
    }
}

/// The first value of a header that may be repeated or comma-separated.
fn first_value<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    let v = headers.get(name)?.to_str().ok()?;
    v.split(',').next().map(str::trim).filter(|v| !v.is_empty())
}

/// `proto` and `host` of the first element of an RFC 7239 `Forwarded` header (quoted or not).
fn forwarded(headers: &HeaderMap) -> (Option<&str>, Option<&str>) {
    let Some(first) = first_value(headers, "forwarded") else {
        return (None, None);
    };
    let (mut proto, mut host) = (None, None);
    for pair in first.split(';') {
        let Some((k, v)) = pair.split_once('=') else {
            continue;
        };
        let v = v.trim().trim_matches('"');
        match k.trim().to_ascii_lowercase().as_str() {
            "proto" => proto = Some(v),
            "host" => host = Some(v),
            _ => {}
        }
    }
    (proto, host)
}

/// The base URL for a request with `headers` from `peer` (`None`: unknown, not trusted).
pub fn resolve(
    config: &ServeArgs,
    headers: &HeaderMap,
    uri_authority: Option<&str>,
    peer: Option<SocketAddr>,
) -> Result<BaseUrl, Problem> {
    if let Some(url) = &config.public_url {
        return Ok(BaseUrl(url.as_str().to_string()));
    }
    let trusted = peer.is_some_and(|p| config.trusts_proxy(p.ip()));
    let (mut proto, mut host) = (None, None);
    if trusted {
        let (fp, fh) = forwarded(headers);
        proto = fp.and_then(valid_proto);
        host = fh.and_then(valid_host);
        if fp.is_none() {
            proto = first_value(headers, "x-forwarded-proto").and_then(valid_proto);
        }
        if fh.is_none() {
            host = first_value(headers, "x-forwarded-host").and_then(valid_host);
        }
    }
    let host = match host {
        Some(h) => h.to_string(),
        None => match headers.get(header::HOST) {
            Some(v) => v
                .to_str()
                .ok()
                .and_then(valid_host)
                .map(str::to_string)
                .ok_or_else(|| {
                    Problem::bad_request(
                        "invalid-host",
                        "the Host header is not a host name or address with an optional port",
                    )
                    .at("Host", "header")
                })?,
            // HTTP/1.0 without Host, or HTTP/2 (the authority is in the URI).
            None => uri_authority
                .and_then(valid_host)
                .map(str::to_string)
                .unwrap_or_else(|| config.bind.to_string()),
        },
    };
    Ok(BaseUrl(format!("{}://{host}", proto.unwrap_or("http"))))
}

impl FromRequestParts<AppState> for BaseUrl {
    type Rejection = Problem;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Problem> {
        let peer = parts
            .extensions
            .get::<ConnectInfo<SocketAddr>>()
            .map(|c| c.0);
        resolve(
            &state.config,
            &parts.headers,
            parts.uri.authority().map(Authority::as_str),
            peer,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Args {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn config(flags: &[&str]) -> ServeArgs {
        let mut argv = vec!["serve"];
        argv.extend_from_slice(flags);
        Args::try_parse_from(argv).expect("flags parse").serve
    }

    fn headers(pairs: &[(&'static str, &'static str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.append(*k, v.parse().unwrap());
        }
        h
    }

    fn base(config: &ServeArgs, pairs: &[(&'static str, &'static str)], peer: &str) -> String {
        resolve(config, &headers(pairs), None, Some(peer.parse().unwrap()))
            .map(|b| b.0)
            .unwrap_or_else(|p| format!("problem: {}", p.detail))
    }

    #[test]
    fn forwarding_headers_count_only_from_trusted_peers() {
        let c = config(&["--trusted-proxies", "10.0.0.0/8,::1"]);
        let fwd = [
            ("host", "internal:8080"),
            (
                "forwarded",
                "for=192.0.2.1;proto=https;host=\"deblur.example.org\", for=10.0.0.9",
            ),
        ];
        assert_eq!(
            base(&c, &fwd, "10.1.1.1:5000"),
            "https://deblur.example.org"
        );
        assert_eq!(base(&c, &fwd, "[::1]:5000"), "https://deblur.example.org");
        assert_eq!(base(&c, &fwd, "192.0.2.7:5000"), "http://internal:8080");
        let xf = [
            ("host", "internal:8080"),
            ("x-forwarded-proto", "https"),
            ("x-forwarded-host", "deblur.example.org:8443, other"),
        ];
        assert_eq!(
            base(&c, &xf, "10.1.1.1:5000"),
            "https://deblur.example.org:8443"
        );
        assert_eq!(base(&c, &xf, "127.0.0.1:5000"), "http://internal:8080");
        // A forwarded value that is not a host or scheme is not used.
        let bad = [
            ("host", "internal:8080"),
            ("x-forwarded-proto", "gopher"),
            ("x-forwarded-host", "evil.example/path"),
        ];
        assert_eq!(base(&c, &bad, "10.1.1.1:5000"), "http://internal:8080");
    }

    #[test]
    fn the_public_url_wins_and_a_bad_host_is_refused() {
        let c = config(&[
            "--public-url",
            "https://deblur.example.org/api/",
            "--trusted-proxies",
            "0.0.0.0/0",
        ]);
        let fwd = [("host", "internal"), ("x-forwarded-host", "other.example")];
        assert_eq!(
            base(&c, &fwd, "10.1.1.1:1"),
            "https://deblur.example.org/api"
        );
        let plain = config(&[]);
        assert_eq!(
            base(&plain, &[("host", "127.0.0.1:9")], "127.0.0.1:1"),
            "http://127.0.0.1:9"
        );
        assert_eq!(
            base(&plain, &[("host", "a@b")], "127.0.0.1:1"),
            "problem: the Host header is not a host name or address with an optional port"
        );
        assert_eq!(base(&plain, &[], "127.0.0.1:1"), "http://127.0.0.1:8080");
    }
}
