//! The operator page: one HTML document, its CSS and JS built into the binary
//! (`src/service/page/`), served for `GET /jobs?f=html` and `GET /jobs/{id}?f=html` (and for a
//! browser's `Accept: text/html` without `f`) in place of the JSON. It shows a station's jobs
//! with their live progress, and a job's blurred and restored images side by side, the PSF
//! overlay, the report and provenance, and a dismiss button.
//!
//! The document holds no data, so it is served without a token; the page's script signs in
//! with the station token (kept in `sessionStorage`, sent as `Authorization`, never in a URL)
//! and reads everything through the API. The style and script are inline, allowed by their
//! hashes in a Content-Security-Policy that forbids every other origin and inline code.

use std::sync::OnceLock;

use axum::extract::Request;
use axum::http::{header, HeaderMap, HeaderValue, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use base64::Engine;
use sha2::{Digest, Sha256};

/// The document; `{{style}}` and `{{script}}` take the two files below.
const HTML: &str = include_str!("../page/index.html");
const STYLE: &str = include_str!("../page/page.css");
const SCRIPT: &str = include_str!("../page/page.js");

/// The page and its Content-Security-Policy, built once.
struct Page {
    html: String,
    csp: String,
}

/// The CSP source of an inline element's exact text.
fn hash_source(text: &str) -> String {
    let digest = Sha256::digest(text.as_bytes());
    format!(
        "'sha256-{}'",
        base64::engine::general_purpose::STANDARD.encode(digest)
    )
}

fn page() -> &'static Page {
    static PAGE: OnceLock<Page> = OnceLock::new();
    PAGE.get_or_init(|| Page {
        html: HTML
            .replace("{{style}}", STYLE)
            .replace("{{script}}", SCRIPT),
        // Nothing from another origin; the images are the API's, read as blobs.
        csp: format!(
            "default-src 'none'; script-src {}; style-src {}; img-src 'self' blob:; \
             connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
            hash_source(SCRIPT),
            hash_source(STYLE)
        ),
    })
}

/// The operator page's response.
pub fn html() -> Response {
    let page = page();
    let mut response = page.html.clone().into_response();
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/html; charset=utf-8"),
    );
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_str(&page.csp).expect("the policy is ASCII"),
    );
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    headers.insert(header::VARY, HeaderValue::from_static("Accept"));
    response
}

/// Whether a request asks for the page: a GET (or HEAD) with `f=html`, or without `f` from a
/// browser, whose `Accept` names `text/html` and not `application/json`. Another `f` goes on
/// to the route, which answers `f=json` and refuses the rest.
fn wants_page(method: &Method, query: Option<&str>, headers: &HeaderMap) -> bool {
    if method != Method::GET && method != Method::HEAD {
        return false;
    }
    let f = query.and_then(|q| {
        q.split('&')
            .map(|pair| pair.split_once('=').unwrap_or((pair, "")))
            .find(|(name, _)| *name == "f")
            .map(|(_, value)| value.to_string())
    });
    match f {
        Some(f) => f == "html",
        None => headers
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|accept| {
                let accept = accept.to_ascii_lowercase();
                accept.contains("text/html") && !accept.contains("application/json")
            }),
    }
}

/// Middleware of the job routes: the page when the request asks for it, else the route.
pub async fn page_or_api(request: Request, next: Next) -> Response {
    if wants_page(request.method(), request.uri().query(), request.headers()) {
        return html();
    }
    next.run(request).await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn accept(v: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::ACCEPT, HeaderValue::from_str(v).unwrap());
        h
    }

    #[test]
    fn the_page_is_asked_for_by_f_or_by_a_browser() {
        let none = HeaderMap::new();
        let browser = accept("text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8");
        assert!(wants_page(&Method::GET, Some("f=html"), &none));
        assert!(wants_page(&Method::HEAD, Some("limit=5&f=html"), &none));
        assert!(wants_page(&Method::GET, None, &browser));
        assert!(!wants_page(&Method::GET, Some("f=json"), &browser));
        assert!(!wants_page(&Method::GET, Some("f=xml"), &none));
        assert!(!wants_page(&Method::GET, None, &none));
        assert!(!wants_page(
            &Method::GET,
            None,
            &accept("application/json, text/html")
        ));
        assert!(!wants_page(&Method::GET, None, &accept("*/*")));
        assert!(!wants_page(&Method::DELETE, Some("f=html"), &none));
    }

    #[test]
    fn the_policy_allows_exactly_the_inline_style_and_script() {
        let page = page();
        assert!(!page.html.contains("{{"), "every slot is filled");
        assert!(page.csp.contains(&hash_source(SCRIPT)));
        assert!(page.csp.contains(&hash_source(STYLE)));
        assert!(!page.csp.contains("unsafe"));
        assert!(!page.csp.contains("http"));
    }
}
