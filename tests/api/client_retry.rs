//! The client on a flaky link: a TCP proxy between it and a real server cuts the first
//! connection, either mid-upload (the server never gets the whole request) or after the server
//! answered (the server stored the capture or calibration but the client never hears so). The
//! client must retry with the same idempotency key and succeed, and the server must hold exactly
//! one capture (or calibration). A scripted server checks downloads: a result cut short or
//! stalled mid-body is fetched again, and a corrupted one never takes the result's name.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::support::{row_count, small, spawn_app, Fixture};
use reqwest::StatusCode;
use sha2::Digest;
use svdeblur::client::{Backoff, CaptureFiles, Client};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// Where the proxy cuts its first connection.
#[derive(Clone, Copy)]
enum Cut {
    /// After forwarding this many bytes of the request.
    RequestAfter(usize),
    /// When the server's first response bytes arrive (they are not forwarded).
    AtResponse,
}

/// Starts a proxy to `upstream` (`http://host:port`); returns its URL and the connections
/// it accepted.
async fn flaky_proxy(upstream: &str, cut: Cut) -> (String, Arc<AtomicUsize>) {
    let upstream = upstream.trim_start_matches("http://").to_string();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let accepted = Arc::new(AtomicUsize::new(0));
    let count = accepted.clone();
    tokio::spawn(async move {
        loop {
            let Ok((client, _)) = listener.accept().await else {
                return;
            };
            let first = count.fetch_add(1, Ordering::SeqCst) == 0;
            let server = TcpStream::connect(&upstream).await.unwrap();
            tokio::spawn(async move {
                if first {
                    cut_connection(client, server, cut).await;
                } else {
                    let (mut client, mut server) = (client, server);
                    let _ = tokio::io::copy_bidirectional(&mut client, &mut server).await;
                }
            });
        }
    });
    (url, accepted)
}

/// Forwards the request until the cut, then drops both sides.
async fn cut_connection(client: TcpStream, server: TcpStream, cut: Cut) {
    let (mut from_client, _to_client) = client.into_split();
    let (mut from_server, mut to_server) = server.into_split();
    let limit = match cut {
        Cut::RequestAfter(n) => n,
        Cut::AtResponse => usize::MAX,
    };
    let forward = async {
        let mut sent = 0usize;
        let mut buf = vec![0u8; 4096];
        while sent < limit {
            let n = match from_client.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n.min(limit - sent),
            };
            if to_server.write_all(&buf[..n]).await.is_err() {
                return;
            }
            sent += n;
        }
    };
    let response = async {
        let mut byte = [0u8; 1];
        let _ = from_server.read(&mut byte).await;
    };
    match cut {
        Cut::RequestAfter(_) => forward.await,
        Cut::AtResponse => tokio::select! { _ = forward => {}, _ = response => {} },
    }
}

/// Four attempts with short delays and a 1 s silence timeout.
fn quick() -> Backoff {
    Backoff {
        attempts: 4,
        first_delay: Duration::from_millis(50),
        max_delay: Duration::from_millis(200),
        timeout: Duration::from_secs(1),
    }
}

async fn upload_through(cut: impl FnOnce(&Fixture) -> Cut) {
    let app = spawn_app(&[]);
    let f = small();
    let cut = cut(&f);
    let dir = tempfile::tempdir().unwrap();
    let files = f.write_files(dir.path());
    let direct = Client::new(&app.address, None, Backoff::default()).unwrap();
    let calibration = direct
        .calibration(files.calibration.to_str().unwrap())
        .await
        .unwrap();

    let (proxy, accepted) = flaky_proxy(&app.address, cut).await;
    let backoff = quick();
    let flaky = Client::new(&proxy, None, backoff).unwrap();
    let capture = CaptureFiles {
        image: files.image,
        psd: files.psd,
        capture: None,
    };
    let id = flaky.upload(&capture, &calibration).await.unwrap();

    assert!(accepted.load(Ordering::SeqCst) >= 2, "no retry happened");
    let stored = app.get(&format!("/captures/{id}")).await;
    assert_eq!(stored.status(), StatusCode::OK);
    assert_eq!(row_count(&app.data_dir, "captures").await, 1);
}

#[tokio::test]
async fn connection_dropped_mid_upload_is_retried() {
    upload_through(|f| Cut::RequestAfter((f.image_png.len() + f.psd_csv.len()) / 2)).await;
}

#[tokio::test]
async fn lost_response_is_retried_and_replayed_not_stored_twice() {
    upload_through(|_| Cut::AtResponse).await;
}

#[tokio::test]
async fn lost_calibration_response_is_retried_and_one_calibration_stored() {
    let app = spawn_app(&[]);
    let dir = tempfile::tempdir().unwrap();
    let files = small().write_files(dir.path());
    let (proxy, accepted) = flaky_proxy(&app.address, Cut::AtResponse).await;
    let backoff = quick();
    let flaky = Client::new(&proxy, None, backoff).unwrap();
    let path = files.calibration.to_str().unwrap();
    let id = flaky.calibration(path).await.unwrap();
    assert!(accepted.load(Ordering::SeqCst) >= 2, "no retry happened");
    assert_eq!(row_count(&app.data_dir, "calibrations").await, 1);
    let stored = app.get(&format!("/calibrations/{id}")).await;
    assert_eq!(stored.status(), StatusCode::OK);
    // The key is the file's hash: submitting the same file again reuses the calibration.
    let direct = Client::new(&app.address, None, Backoff::default()).unwrap();
    assert_eq!(direct.calibration(path).await.unwrap(), id);
    assert_eq!(row_count(&app.data_dir, "calibrations").await, 1);
}

/// What the scripted server does to the result file's body.
#[derive(Clone, Copy)]
enum BodyFault {
    /// The first response closes the connection halfway through the body.
    CutOnce,
    /// The first response stops halfway through the body and keeps the connection open.
    StallOnce,
    /// Every response has one byte changed (the listed SHA-256 never matches).
    Corrupt,
}

const RESULT: &[u8] = &[7u8; 100_000];

/// A server with one successful job `j` whose result `out.bin` is [`RESULT`]; returns its URL
/// and the number of requests for the result.
async fn results_server(fault: BodyFault) -> (String, Arc<AtomicUsize>) {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let downloads = Arc::new(AtomicUsize::new(0));
    let count = downloads.clone();
    tokio::spawn(async move {
        loop {
            let Ok((stream, _)) = listener.accept().await else {
                return;
            };
            let count = count.clone();
            tokio::spawn(async move { answer(stream, fault, &count).await });
        }
    });
    (url, downloads)
}

/// Answers one request (`Connection: close`).
async fn answer(mut stream: TcpStream, fault: BodyFault, downloads: &AtomicUsize) {
    let mut request = Vec::new();
    let mut buf = [0u8; 1024];
    while !request.windows(4).any(|w| w == b"\r\n\r\n") {
        match stream.read(&mut buf).await {
            Ok(0) | Err(_) => return,
            Ok(n) => request.extend_from_slice(&buf[..n]),
        }
    }
    let text = String::from_utf8_lossy(&request);
    let path = text.split_whitespace().nth(1).unwrap_or("");
    let sha = hex::encode(sha2::Sha256::digest(RESULT));
    let (body, cut): (Vec<u8>, bool) = match path {
        "/jobs/j/results" => (
            serde_json::json!({"out.bin": {"href": "/jobs/j/results/out.bin", "sha256": sha}})
                .to_string()
                .into_bytes(),
            false,
        ),
        "/jobs/j/results/out.bin" => {
            let first = downloads.fetch_add(1, Ordering::SeqCst) == 0;
            let mut body = RESULT.to_vec();
            if matches!(fault, BodyFault::Corrupt) {
                body[RESULT.len() / 3] ^= 1;
            }
            (body, first && !matches!(fault, BodyFault::Corrupt))
        }
        "/jobs/j/provenance" => (br#"{"process": "psf"}"#.to_vec(), false),
        _ => (b"{}".to_vec(), false),
    };
    let head = format!(
        "HTTP/1.1 200 OK\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        body.len()
    );
    let sent = if cut { body.len() / 2 } else { body.len() };
    if stream.write_all(head.as_bytes()).await.is_err()
        || stream.write_all(&body[..sent]).await.is_err()
    {
        return;
    }
    let _ = stream.flush().await;
    if cut && matches!(fault, BodyFault::StallOnce) {
        tokio::time::sleep(Duration::from_secs(30)).await;
    }
}

/// Fetches job `j` from a [`results_server`] with `fault`: the outcome, the output directory
/// and the number of result downloads.
async fn fetch_with(
    fault: BodyFault,
) -> (
    svdeblur::Result<Vec<std::path::PathBuf>>,
    tempfile::TempDir,
    usize,
) {
    let (url, downloads) = results_server(fault).await;
    let out = tempfile::tempdir().unwrap();
    let client = Client::new(&url, None, quick()).unwrap();
    let fetched = tokio::time::timeout(Duration::from_secs(20), client.fetch("j", out.path()))
        .await
        .expect("the fetch ends in bounded time");
    (fetched, out, downloads.load(Ordering::SeqCst))
}

/// The names in `dir`.
fn listing(dir: &std::path::Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[tokio::test]
async fn download_cut_mid_body_is_fetched_again() {
    let (fetched, out, downloads) = fetch_with(BodyFault::CutOnce).await;
    fetched.unwrap();
    assert_eq!(downloads, 2);
    assert_eq!(std::fs::read(out.path().join("out.bin")).unwrap(), RESULT);
    assert_eq!(listing(out.path()), ["out.bin", "provenance.json"]);
}

#[tokio::test]
async fn download_stalled_mid_body_times_out_and_is_fetched_again() {
    let (fetched, out, downloads) = fetch_with(BodyFault::StallOnce).await;
    fetched.unwrap();
    assert_eq!(downloads, 2);
    assert_eq!(std::fs::read(out.path().join("out.bin")).unwrap(), RESULT);
    assert_eq!(listing(out.path()), ["out.bin", "provenance.json"]);
}

#[tokio::test]
async fn corrupted_download_fails_naming_it_and_leaves_no_file() {
    let (fetched, out, downloads) = fetch_with(BodyFault::Corrupt).await;
    let err = fetched.unwrap_err().to_string();
    assert!(
        err.contains("GET /jobs/j/results/out.bin")
            && err.contains("does not match the listed")
            && err.contains("gave up after 4 attempts"),
        "{err}"
    );
    assert_eq!(downloads, 4);
    assert!(listing(out.path()).is_empty(), "{:?}", listing(out.path()));
}
