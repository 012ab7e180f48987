//! The client on a flaky link: a TCP proxy between it and a real server cuts the first
//! connection, either mid-upload (the server never gets the whole request) or after the server
//! answered (the server stored the capture or calibration but the client never hears so). The
//! client must retry with the same idempotency key and succeed, and the server must hold exactly
//! one capture (or calibration).

mod api_support;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use api_support::{row_count, small, spawn_app, Fixture};
use reqwest::StatusCode;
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
    let backoff = Backoff {
        attempts: 4,
        first_delay: Duration::from_millis(50),
        max_delay: Duration::from_millis(200),
    };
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
    let backoff = Backoff {
        attempts: 4,
        first_delay: Duration::from_millis(50),
        max_delay: Duration::from_millis(200),
    };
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
