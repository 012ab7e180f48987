//! Request heads the server refuses before any route sees them — a header section over the
//! limit, a request target over the limit, a malformed head (a NUL byte in a header value) —
//! are answered with RFC 9457 problem documents like every other error, over raw TCP as a
//! client would send them, and the connection is closed after the answer.

use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::support::{small, spawn_app};

/// The status, the lower-cased header lines and the body of one response.
struct Answer {
    status: u16,
    headers: Vec<String>,
    body: Vec<u8>,
}

fn parse(bytes: &[u8]) -> Answer {
    let end = bytes
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no head in {:?}", String::from_utf8_lossy(bytes)));
    let head = String::from_utf8_lossy(&bytes[..end]).to_string();
    let mut lines = head.split("\r\n");
    let status = lines
        .next()
        .unwrap()
        .split(' ')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    let headers: Vec<String> = lines.map(str::to_ascii_lowercase).collect();
    let length: usize = headers
        .iter()
        .find_map(|h| h.strip_prefix("content-length: "))
        .map_or(0, |n| n.trim().parse().unwrap());
    let body = bytes[end + 4..end + 4 + length].to_vec();
    Answer {
        status,
        headers,
        body,
    }
}

/// Sends `request` on a new connection and reads until the server closes it.
async fn exchange(address: &str, request: &[u8]) -> Answer {
    let mut stream = TcpStream::connect(address.trim_start_matches("http://"))
        .await
        .unwrap();
    stream.write_all(request).await.unwrap();
    let mut bytes = Vec::new();
    tokio::time::timeout(
        std::time::Duration::from_secs(20),
        stream.read_to_end(&mut bytes),
    )
    .await
    .expect("the server closes the connection")
    .unwrap();
    parse(&bytes)
}

/// Checks a problem answer: status, media type, `Connection: close`, and the document's
/// `type`, `title` and `status`.
fn assert_problem(a: &Answer, status: u16, kind: &str, title: &str) -> Value {
    assert_eq!(a.status, status, "{}", String::from_utf8_lossy(&a.body));
    assert!(
        a.headers
            .contains(&"content-type: application/problem+json".to_string()),
        "{:?}",
        a.headers
    );
    assert!(a.headers.contains(&"connection: close".to_string()));
    let doc: Value = serde_json::from_slice(&a.body).expect("a JSON body");
    assert_eq!(doc["type"], format!("urn:svdeblur:problem:{kind}"), "{doc}");
    assert_eq!(doc["title"], title, "{doc}");
    assert_eq!(doc["status"], status, "{doc}");
    assert!(!doc["detail"].as_str().unwrap().is_empty());
    doc
}

#[tokio::test]
async fn heads_refused_before_the_routes_get_problem_documents() {
    let app = spawn_app(&["--workers", "0"]);
    let big = "a".repeat(100 * 1024);

    let header = format!("GET /processes HTTP/1.1\r\nHost: x\r\nX-Big: {big}\r\n\r\n");
    let a = exchange(&app.address, header.as_bytes()).await;
    let doc = assert_problem(
        &a,
        431,
        "header-too-large",
        "Request Header Fields Too Large",
    );
    assert!(doc["detail"].as_str().unwrap().contains("65536"), "{doc}");

    let uri = format!("GET /{big} HTTP/1.1\r\nHost: x\r\n\r\n");
    let a = exchange(&app.address, uri.as_bytes()).await;
    let doc = assert_problem(&a, 414, "uri-too-long", "URI Too Long");
    assert!(doc["detail"].as_str().unwrap().contains("8192"), "{doc}");

    let nul = b"GET /processes HTTP/1.1\r\nHost: x\r\nX-A: a\0b\r\n\r\n";
    let a = exchange(&app.address, nul).await;
    let doc = assert_problem(&a, 400, "malformed-request", "Bad Request");
    assert_eq!(doc["location"], "headers", "{doc}");

    // Every head on a kept-alive connection is checked: a good request with a body, then a bad
    // head on the same connection.
    let mut stream = TcpStream::connect(app.address.trim_start_matches("http://"))
        .await
        .unwrap();
    let calibration = small().calibration;
    let good = format!(
        "POST /calibrations HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{calibration}",
        calibration.len()
    );
    stream.write_all(good.as_bytes()).await.unwrap();
    let mut bytes = Vec::new();
    let mut buf = [0u8; 4096];
    let first = loop {
        let n = stream.read(&mut buf).await.unwrap();
        assert!(n > 0, "the connection closed after a good request");
        bytes.extend_from_slice(&buf[..n]);
        if let Some(end) = bytes.windows(4).position(|w| w == b"\r\n\r\n") {
            let a = parse(&bytes[..]);
            if bytes.len() >= end + 4 + a.body.len() {
                break a;
            }
        }
    };
    assert_eq!(
        first.status,
        201,
        "{}",
        String::from_utf8_lossy(&first.body)
    );
    stream.write_all(nul).await.unwrap();
    let mut rest = Vec::new();
    stream.read_to_end(&mut rest).await.unwrap();
    assert_problem(&parse(&rest), 400, "malformed-request", "Bad Request");

    // Ordinary requests still pass.
    let r = app.get("/processes").await;
    assert_eq!(r.status(), reqwest::StatusCode::OK);
}
