//! The operator's side of the service over real HTTP: who may read `/metrics` (its own token,
//! or its own address; never a station's token), the metric names a Prometheus server expects
//! (`_total` counters, histograms in seconds by route template, `build_info`), and JSON logs.

use std::process::Command;

use reqwest::StatusCode;
use serde_json::Value;

use crate::support::{assert_problem, binary, create_token, spawn_app, spawn_app_in};

const METRICS_TOKEN: &str = "metrics-0123456789abcdef0123456789abcdef";

/// The value of the sample `line` starts (a full series name with its labels), if present.
fn sample(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

#[tokio::test]
async fn the_metrics_need_their_own_token_not_a_stations() {
    let dir = tempfile::tempdir().unwrap();
    let station = create_token(dir.path(), "kiruna");

    // Stations exist and no metrics token is set: nobody reads the metrics on the main address.
    let app = spawn_app_in(dir.path(), &[]).with_token(&station);
    let b = assert_problem(app.get("/metrics").await, StatusCode::UNAUTHORIZED).await;
    assert!(
        b["detail"].as_str().unwrap().contains("--metrics-token"),
        "{b}"
    );
    drop(app);

    let app = spawn_app_in(dir.path(), &["--metrics-token", METRICS_TOKEN]).with_token(&station);
    // A station's token and no token are refused; the metrics token opens them, in any case
    // of the scheme's name.
    assert_problem(app.get("/metrics").await, StatusCode::UNAUTHORIZED).await;
    let r = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_problem(r, StatusCode::UNAUTHORIZED).await;
    // Requests to count: a route with a parameter (404) and a path no route matches.
    assert_eq!(
        app.get("/jobs/no-such-job").await.status(),
        StatusCode::NOT_FOUND
    );
    assert_eq!(
        app.get("/nowhere/at/all").await.status(),
        StatusCode::NOT_FOUND
    );
    let r = app
        .client
        .get(app.url("/metrics"))
        .header("authorization", format!("bearer {METRICS_TOKEN}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("application/openmetrics-text"),
        "{:?}",
        r.headers()
    );
    let text = r.text().await.unwrap();
    // By the route's template, never the id; what matched nothing is one series.
    assert_eq!(
        sample(
            &text,
            "svdeblur_http_requests_total{method=\"GET\",route=\"/jobs/{id}\",status=\"404\"}"
        ),
        Some(1.0),
        "{text}"
    );
    assert_eq!(
        sample(
            &text,
            "svdeblur_http_requests_total{method=\"GET\",route=\"unmatched\",status=\"404\"}"
        ),
        Some(1.0),
        "{text}"
    );
    assert!(!text.contains("no-such-job"), "{text}");
    // The refused scrapes are counted too.
    assert_eq!(
        sample(
            &text,
            "svdeblur_http_requests_total{method=\"GET\",route=\"/metrics\",status=\"401\"}"
        ),
        Some(2.0),
        "{text}"
    );
    assert_eq!(
        sample(
            &text,
            "svdeblur_http_request_duration_seconds_count{method=\"GET\",route=\"/jobs/{id}\"}"
        ),
        Some(1.0),
        "{text}"
    );
    assert!(
        text.contains("# TYPE svdeblur_http_request_duration_seconds histogram"),
        "{text}"
    );
    let build = text
        .lines()
        .find(|l| l.starts_with("svdeblur_build_info{"))
        .unwrap_or_else(|| panic!("no build_info in\n{text}"));
    assert!(
        build.ends_with(" 1") && build.contains("commit=\""),
        "{build}"
    );
    assert_eq!(sample(&text, "svdeblur_queue_depth"), Some(0.0), "{text}");
}

#[tokio::test]
async fn a_metrics_address_serves_the_scraper_and_the_main_one_does_not() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let bind = format!("127.0.0.1:{port}");
    let app = spawn_app(&["--metrics-bind", &bind]);
    let b = assert_problem(app.get("/metrics").await, StatusCode::NOT_FOUND).await;
    assert!(
        b["detail"].as_str().unwrap().contains("--metrics-bind"),
        "{b}"
    );
    let scrape = app
        .client
        .get(format!("http://{bind}/metrics"))
        .send()
        .await
        .unwrap();
    assert_eq!(scrape.status(), StatusCode::OK);
    let text = scrape.text().await.unwrap();
    assert!(
        text.contains("svdeblur_jobs{status=\"accepted\"} 0"),
        "{text}"
    );
    // The main address's refusal is in its metrics.
    assert_eq!(
        sample(
            &text,
            "svdeblur_http_requests_total{method=\"GET\",route=\"/metrics\",status=\"404\"}"
        ),
        Some(1.0),
        "{text}"
    );
    let health = app
        .client
        .get(format!("http://{bind}/healthz"))
        .send()
        .await
        .unwrap();
    assert_eq!(health.status(), StatusCode::OK);
    // Only those two: the API is not on the scraper's address.
    let jobs = app
        .client
        .get(format!("http://{bind}/jobs"))
        .send()
        .await
        .unwrap();
    assert_eq!(jobs.status(), StatusCode::NOT_FOUND);
}

#[test]
fn a_short_metrics_token_stops_the_server_before_it_serves() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(binary())
        .args(["serve", "--bind", "127.0.0.1:0", "--metrics-token", "short"])
        .arg("--data-dir")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--metrics-token") && err.contains("32"),
        "{err}"
    );
    assert!(
        out.stdout.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[tokio::test]
async fn json_logs_are_one_object_per_line() {
    let app = spawn_app(&["--log-format", "json"]);
    assert_eq!(app.get("/healthz").await.status(), StatusCode::OK);
    let log = app.log();
    let events: Vec<Value> = log
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l:?}")))
        .collect();
    assert!(!events.is_empty(), "{log}");
    for e in &events {
        for key in ["timestamp", "level", "target"] {
            assert!(e.get(key).is_some(), "no {key} in {e}");
        }
    }
    let listening = events
        .iter()
        .find(|e| e["message"] == "listening")
        .unwrap_or_else(|| panic!("no 'listening' event in {log}"));
    assert_eq!(listening["level"], "INFO");
    assert!(
        listening["addr"]
            .as_str()
            .unwrap()
            .starts_with("127.0.0.1:"),
        "{listening}"
    );

    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(binary())
        .args(["serve", "--bind", "127.0.0.1:0", "--log-format", "xml"])
        .arg("--data-dir")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--log-format") && err.contains("json"),
        "{err}"
    );
}
