//! The request heads the server refuses before hyper sees them, so that those refusals are
//! problem documents too: hyper answers a head it cannot take (too large, URI too long, a NUL
//! byte in a header value) with an empty body it writes itself. [`CheckedListener`] hands
//! hyper connections through [`CheckedIo`], which reads each request head on the connection
//! first, parses it with `httparse` (the parser hyper uses) and checks the service's limits:
//!
//! - the request target at most [`MAX_URI_BYTES`] (else 414),
//! - the head (request line and header fields) at most [`MAX_HEAD_BYTES`], in at most
//!   [`MAX_HEADERS`] fields (else 431),
//! - a head that parses, with a target that is a URI and a body length hyper can frame (else
//!   400).
//!
//! A head that passes goes to hyper unchanged, then the body as it arrives: `CheckedIo` counts
//! the body by its `Content-Length` or chunks to find where the next head starts (an upgraded
//! connection is passed through untouched). A refused head is answered with an
//! `application/problem+json` response and `Connection: close`; what the client still sends is
//! read and dropped for a moment (so closing does not reset the answer away) and hyper is told
//! the connection ended. hyper's own limits are above these, so it never writes such an
//! answer itself.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::task::{ready, Context, Poll};
use std::time::Duration;

use axum::http::StatusCode;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};

use super::problem::{Problem, PROBLEM_JSON};

/// Longest request target (path and query) accepted, in bytes.
pub const MAX_URI_BYTES: usize = 8 * 1024;
/// Longest request head (request line and header fields) accepted, in bytes.
pub const MAX_HEAD_BYTES: usize = 64 * 1024;
/// Most header fields in one request.
pub const MAX_HEADERS: usize = 100;
/// After a refusal, how long and how much of what the client still sends is read and dropped.
const DRAIN_TIME: Duration = Duration::from_secs(2);
const DRAIN_BYTES: u64 = 4 * 1024 * 1024;
/// Longest chunk-size line followed; past it the body is left to hyper.
const MAX_CHUNK_LINE: usize = 4096;

/// A TCP listener whose connections are [`CheckedIo`].
pub struct CheckedListener(pub TcpListener);

impl axum::serve::Listener for CheckedListener {
    type Io = CheckedIo<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        loop {
            match self.0.accept().await {
                Ok((stream, addr)) => return (CheckedIo::new(stream), addr),
                // As axum's own listener: a connection that failed while it was accepted is
                // dropped; anything else (out of file descriptors) waits a moment.
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::ConnectionRefused
                            | io::ErrorKind::ConnectionAborted
                            | io::ErrorKind::ConnectionReset
                    ) => {}
                Err(e) => {
                    tracing::error!("accepting a connection failed: {e}");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        }
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        self.0.local_addr()
    }
}

/// Where the connection's byte stream is.
#[derive(Debug, Clone, PartialEq)]
enum Framing {
    /// A request head is next (being read into `head`).
    Head,
    /// This many body bytes are next.
    Body(u64),
    /// A chunked body: the chunk-size line being read.
    ChunkSize(Vec<u8>),
    /// A chunk's data (and its CRLF): this many bytes.
    ChunkData(u64),
    /// The trailer section after the last chunk, read up to its empty line.
    Trailers(Vec<u8>),
    /// No longer followed (an upgrade, or a body hyper will refuse itself).
    Through,
}

/// A refusal being sent, then what follows it.
struct Refusal {
    response: Vec<u8>,
    written: usize,
    shut: bool,
    drained: u64,
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
}

/// A connection whose request heads are checked before hyper reads them (see the module doc).
pub struct CheckedIo<S> {
    inner: S,
    framing: Framing,
    /// Bytes of a head not yet complete.
    head: Vec<u8>,
    /// Checked bytes not yet handed to hyper.
    ready: Vec<u8>,
    ready_at: usize,
    refusal: Option<Refusal>,
    eof: bool,
}

impl<S> CheckedIo<S> {
    pub fn new(inner: S) -> Self {
        CheckedIo {
            inner,
            framing: Framing::Head,
            head: Vec::new(),
            ready: Vec::new(),
            ready_at: 0,
            refusal: None,
            eof: false,
        }
    }

    /// Follows `data` through the stream: checked bytes go to `ready`, a bad head is refused.
    fn feed(&mut self, data: &[u8]) -> Result<(), Problem> {
        let mut data = data.to_vec();
        while !data.is_empty() {
            match &mut self.framing {
                Framing::Through => {
                    self.ready.extend_from_slice(&data);
                    return Ok(());
                }
                Framing::Body(n) | Framing::ChunkData(n) => {
                    let k = (*n).min(data.len() as u64) as usize;
                    self.ready.extend_from_slice(&data[..k]);
                    *n -= k as u64;
                    if *n == 0 {
                        self.framing = match self.framing {
                            Framing::ChunkData(_) => Framing::ChunkSize(Vec::new()),
                            _ => Framing::Head,
                        };
                    }
                    data.drain(..k);
                }
                Framing::ChunkSize(line) | Framing::Trailers(line) => {
                    let end = data.iter().position(|b| *b == b'\n');
                    let k = end.map_or(data.len(), |e| e + 1);
                    line.extend_from_slice(&data[..k]);
                    self.ready.extend_from_slice(&data[..k]);
                    data.drain(..k);
                    if end.is_none() {
                        if line.len() > MAX_CHUNK_LINE {
                            self.framing = Framing::Through;
                        }
                        continue;
                    }
                    let line = std::mem::take(line);
                    self.framing = match &self.framing {
                        Framing::ChunkSize(_) => match httparse::parse_chunk_size(&line) {
                            Ok(httparse::Status::Complete((_, 0))) => Framing::Trailers(Vec::new()),
                            // The data and the CRLF after it.
                            Ok(httparse::Status::Complete((_, n))) => {
                                Framing::ChunkData(n.saturating_add(2))
                            }
                            _ => Framing::Through,
                        },
                        _ if line == b"\r\n" || line == b"\n" => Framing::Head,
                        _ => Framing::Trailers(Vec::new()),
                    };
                }
                Framing::Head => {
                    self.head.extend_from_slice(&data);
                    data.clear();
                    if let Some((length, framing)) = check_head(&self.head)? {
                        let rest = self.head.split_off(length);
                        self.ready.append(&mut self.head);
                        self.framing = framing;
                        data = rest;
                    }
                }
            }
        }
        Ok(())
    }
}

fn refuse(status: StatusCode, kind: &'static str, detail: String, location: &str) -> Problem {
    Problem::new(status, kind, detail).at("request", location)
}

/// The request target read so far (it may not be whole yet).
fn target_so_far(head: &[u8]) -> &[u8] {
    let start = head
        .iter()
        .position(|b| *b != b'\r' && *b != b'\n')
        .unwrap_or(head.len());
    let line = &head[start..];
    let Some(space) = line.iter().position(|b| *b == b' ') else {
        return &[];
    };
    let target = &line[space + 1..];
    let end = target
        .iter()
        .position(|b| matches!(b, b' ' | b'\r' | b'\n'))
        .unwrap_or(target.len());
    &target[..end]
}

fn uri_too_long(length: usize) -> Problem {
    refuse(
        StatusCode::URI_TOO_LONG,
        "uri-too-long",
        format!("the request target is over the limit of {MAX_URI_BYTES} bytes ({length} bytes or more)"),
        "uri",
    )
}

fn head_too_large(length: usize) -> Problem {
    refuse(
        StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
        "header-too-large",
        format!(
            "the request head is over the limit of {MAX_HEAD_BYTES} bytes ({length} bytes or more)"
        ),
        "headers",
    )
}

fn malformed(detail: impl Into<String>, location: &str) -> Problem {
    refuse(
        StatusCode::BAD_REQUEST,
        "malformed-request",
        detail.into(),
        location,
    )
}

/// Checks a (possibly partial) head: `None` while it is not whole, else its length and what
/// follows it.
fn check_head(head: &[u8]) -> Result<Option<(usize, Framing)>, Problem> {
    // The HTTP/2 preface: not a head of HTTP/1; hyper answers it.
    const PREFACE: &[u8] = b"PRI * HTTP/2.0";
    if head.starts_with(PREFACE) || PREFACE.starts_with(head) {
        return Ok((head.len() >= PREFACE.len()).then_some((head.len(), Framing::Through)));
    }
    let target = target_so_far(head).len();
    if target > MAX_URI_BYTES {
        return Err(uri_too_long(target));
    }
    let mut fields = [httparse::EMPTY_HEADER; MAX_HEADERS];
    let mut request = httparse::Request::new(&mut fields);
    let length = match request.parse(head) {
        Ok(httparse::Status::Partial) if head.len() > MAX_HEAD_BYTES => {
            return Err(head_too_large(head.len()))
        }
        Ok(httparse::Status::Partial) => return Ok(None),
        Ok(httparse::Status::Complete(n)) => n,
        Err(httparse::Error::TooManyHeaders) => {
            return Err(refuse(
                StatusCode::REQUEST_HEADER_FIELDS_TOO_LARGE,
                "header-too-large",
                format!("the request has more than {MAX_HEADERS} header fields"),
                "headers",
            ))
        }
        Err(e) => {
            let location = match e {
                httparse::Error::HeaderName | httparse::Error::HeaderValue => "headers",
                httparse::Error::Token => "method",
                httparse::Error::Version => "version",
                _ => "head",
            };
            return Err(malformed(
                format!("the request head is malformed: {e}"),
                location,
            ));
        }
    };
    if length > MAX_HEAD_BYTES {
        return Err(head_too_large(length));
    }
    let path = request.path.unwrap_or_default();
    if path.parse::<axum::http::Uri>().is_err() {
        return Err(malformed(
            format!(
                "the request target '{}' is not a URI",
                path.escape_default()
            ),
            "uri",
        ));
    }
    let header = |name: &str| -> Vec<String> {
        request
            .headers
            .iter()
            .filter(|h| h.name.eq_ignore_ascii_case(name))
            .map(|h| String::from_utf8_lossy(h.value).to_string())
            .collect()
    };
    if !header("upgrade").is_empty()
        || request
            .method
            .is_some_and(|m| m.eq_ignore_ascii_case("CONNECT"))
    {
        return Ok(Some((length, Framing::Through)));
    }
    let codings: Vec<String> = header("transfer-encoding")
        .into_iter()
        .flat_map(|v| {
            v.split(',')
                .map(|c| c.trim().to_ascii_lowercase())
                .collect::<Vec<_>>()
        })
        .filter(|c| !c.is_empty())
        .collect();
    if !codings.is_empty() {
        if codings.last().map(String::as_str) != Some("chunked") || request.version == Some(0) {
            return Err(malformed(
                format!(
                    "Transfer-Encoding '{}' is not accepted: a request body is sent with Content-Length or chunked (HTTP/1.1) last",
                    codings.join(", ")
                ),
                "Transfer-Encoding",
            ));
        }
        return Ok(Some((length, Framing::ChunkSize(Vec::new()))));
    }
    let mut declared: Option<u64> = None;
    for value in header("content-length") {
        for part in value.split(',') {
            let n = part.trim().parse::<u64>().ok().filter(|_| {
                !part.trim().is_empty() && part.trim().bytes().all(|b| b.is_ascii_digit())
            });
            match (n, declared) {
                (Some(n), None) => declared = Some(n),
                (Some(n), Some(d)) if n == d => {}
                _ => {
                    return Err(malformed(
                        format!("Content-Length '{value}' is not one length in bytes"),
                        "Content-Length",
                    ))
                }
            }
        }
    }
    Ok(Some(match declared {
        Some(n) if n > 0 => (length, Framing::Body(n)),
        _ => (length, Framing::Head),
    }))
}

/// The response of a refusal.
fn response(problem: &Problem) -> Vec<u8> {
    let body = serde_json::to_vec(problem).expect("problem serialises");
    let status = problem.status_code();
    let mut bytes = format!(
        "HTTP/1.1 {} {}\r\ncontent-type: {PROBLEM_JSON}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        status.as_u16(),
        status.canonical_reason().unwrap_or("Error"),
        body.len()
    )
    .into_bytes();
    bytes.extend_from_slice(&body);
    bytes
}

impl<S: AsyncRead + AsyncWrite + Unpin> CheckedIo<S> {
    /// Sends the refusal, closes the sending side and drops what the client still sends for a
    /// moment; ready when hyper may be told the connection ended.
    fn poll_refusal(&mut self, cx: &mut Context<'_>) -> Poll<()> {
        let Some(r) = self.refusal.as_mut() else {
            return Poll::Ready(());
        };
        let mut inner = Pin::new(&mut self.inner);
        while r.written < r.response.len() {
            match ready!(inner.as_mut().poll_write(cx, &r.response[r.written..])) {
                Ok(0) | Err(_) => return Poll::Ready(()),
                Ok(n) => r.written += n,
            }
        }
        if !r.shut {
            if ready!(inner.as_mut().poll_flush(cx)).is_err()
                || ready!(inner.as_mut().poll_shutdown(cx)).is_err()
            {
                return Poll::Ready(());
            }
            r.shut = true;
        }
        let deadline = r
            .deadline
            .get_or_insert_with(|| Box::pin(tokio::time::sleep(DRAIN_TIME)));
        if deadline.as_mut().poll(cx).is_ready() {
            return Poll::Ready(());
        }
        let mut scratch = [0u8; 8192];
        while r.drained < DRAIN_BYTES {
            let mut buf = ReadBuf::new(&mut scratch);
            match ready!(inner.as_mut().poll_read(cx, &mut buf)) {
                Ok(()) if !buf.filled().is_empty() => r.drained += buf.filled().len() as u64,
                _ => return Poll::Ready(()),
            }
        }
        Poll::Ready(())
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin> AsyncRead for CheckedIo<S> {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        loop {
            if this.ready_at < this.ready.len() {
                let n = buf.remaining().min(this.ready.len() - this.ready_at);
                buf.put_slice(&this.ready[this.ready_at..this.ready_at + n]);
                this.ready_at += n;
                if this.ready_at == this.ready.len() {
                    this.ready.clear();
                    this.ready_at = 0;
                }
                return Poll::Ready(Ok(()));
            }
            if this.refusal.is_some() {
                ready!(this.poll_refusal(cx));
                // The end of the connection, as far as hyper is concerned.
                return Poll::Ready(Ok(()));
            }
            if this.eof {
                if this.head.is_empty() {
                    return Poll::Ready(Ok(()));
                }
                // A head cut short: hyper sees it end early, as it came.
                this.ready = std::mem::take(&mut this.head);
                continue;
            }
            if this.framing == Framing::Through {
                return Pin::new(&mut this.inner).poll_read(cx, buf);
            }
            let mut scratch = [0u8; 16 * 1024];
            let mut read = ReadBuf::new(&mut scratch);
            ready!(Pin::new(&mut this.inner).poll_read(cx, &mut read))?;
            if read.filled().is_empty() {
                this.eof = true;
                continue;
            }
            if let Err(problem) = this.feed(read.filled()) {
                tracing::info!(
                    status = problem.status,
                    "request head refused: {}",
                    problem.detail
                );
                this.head.clear();
                this.refusal = Some(Refusal {
                    response: response(&problem),
                    written: 0,
                    shut: false,
                    drained: 0,
                    deadline: None,
                });
            }
        }
    }
}

impl<S: AsyncRead + AsyncWrite + Unpin> AsyncWrite for CheckedIo<S> {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn follow(chunks: &[&[u8]]) -> (Vec<u8>, Result<(), Problem>, Framing) {
        let mut io = CheckedIo::new(());
        for c in chunks {
            if let Err(p) = io.feed(c) {
                return (io.ready, Err(p), io.framing);
            }
        }
        (io.ready, Ok(()), io.framing)
    }

    #[test]
    fn heads_and_bodies_are_followed_across_reads() {
        let a = b"POST /a HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n\r\nhello";
        let b = b"POST /b HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n3;x=y\r\nabc\r\n0\r\nT: 1\r\n\r\n";
        let c = b"GET /c HTTP/1.1\r\n\r\n";
        let all: Vec<u8> = [&a[..], &b[..], &c[..]].concat();
        // Byte by byte and whole: everything passes, and the stream ends at a head.
        let bytes: Vec<&[u8]> = all.chunks(1).collect();
        let (ready, result, framing) = follow(&bytes);
        assert!(result.is_ok());
        assert_eq!(ready, all);
        assert_eq!(framing, Framing::Head);
        let (ready, _, framing) = follow(&[&all]);
        assert_eq!((ready, framing), (all.clone(), Framing::Head));
        // A bad head after good requests is refused; the good ones went through.
        let bad = [&all[..], b"GET / HTTP/1.1\r\nX-A: a\0b\r\n\r\n"].concat();
        let (ready, result, _) = follow(&[&bad]);
        assert_eq!(ready, all);
        assert_eq!(result.unwrap_err().status, 400);
    }

    #[test]
    fn the_limits_are_refused_with_their_status() {
        let long_uri = format!("GET /{} HTTP/1.1\r\n", "a".repeat(MAX_URI_BYTES + 1));
        let (_, r, _) = follow(&[long_uri.as_bytes()]);
        assert_eq!(r.unwrap_err().status, 414);
        // Even before the request line is whole.
        let partial = format!("GET /{}", "a".repeat(MAX_URI_BYTES + 1));
        let (_, r, _) = follow(&[partial.as_bytes()]);
        assert_eq!(r.unwrap_err().status, 414);
        let big = format!("GET / HTTP/1.1\r\nX-A: {}\r\n", "a".repeat(MAX_HEAD_BYTES));
        let (_, r, _) = follow(&[big.as_bytes()]);
        assert_eq!(r.unwrap_err().status, 431);
        let many: String = (0..=MAX_HEADERS).map(|i| format!("X-{i}: v\r\n")).collect();
        let (_, r, _) = follow(&[format!("GET / HTTP/1.1\r\n{many}\r\n").as_bytes()]);
        assert_eq!(r.unwrap_err().status, 431);
        for bad in [
            &b"GET / HTTP/1.1\r\nContent-Length: 1, 2\r\n\r\n"[..],
            b"POST / HTTP/1.1\r\nTransfer-Encoding: gzip\r\n\r\n",
            b"GET / HTTP/3.0\r\n\r\n",
        ] {
            let (_, r, _) = follow(&[bad]);
            assert_eq!(r.unwrap_err().status, 400, "{}", bad.escape_ascii());
        }
        let ok = format!("GET /{} HTTP/1.1\r\n\r\n", "a".repeat(MAX_URI_BYTES - 1));
        assert!(follow(&[ok.as_bytes()]).1.is_ok());
    }

    #[test]
    fn a_refusal_is_a_problem_response() {
        let text = String::from_utf8(response(&head_too_large(70_000))).unwrap();
        let (head, body) = text.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"));
        assert!(head.contains("content-type: application/problem+json"));
        assert!(head.contains(&format!("content-length: {}", body.len())));
        let doc: serde_json::Value = serde_json::from_str(body).unwrap();
        assert_eq!(doc["status"], 431);
        assert_eq!(doc["type"], "urn:svdeblur:problem:header-too-large");
    }
}
