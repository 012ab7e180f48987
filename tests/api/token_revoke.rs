//! `svdeblur token revoke --station S`: every token of the station is refused (401) by a
//! running server from the next request, other stations' tokens keep working, and revoking a
//! station that has no token fails naming it.

use std::path::Path;
use std::process::{Command, Output};

use crate::support::{assert_problem, binary, spawn_app_in};
use reqwest::StatusCode;

const KIRUNA_1: &str = "11111111111111111111111111111111aaaaaaaaaaaaaaaa";
const KIRUNA_2: &str = "22222222222222222222222222222222bbbbbbbbbbbbbbbb";
const SVALBARD: &str = "33333333333333333333333333333333cccccccccccccccc";

fn token(data_dir: &Path, args: &[&str]) -> Output {
    Command::new(binary())
        .arg("token")
        .args(args)
        .arg("--data-dir")
        .arg(data_dir)
        .output()
        .expect("token command runs")
}

#[tokio::test]
async fn revoked_tokens_are_refused_at_once_and_only_the_station_s() {
    let dir = tempfile::tempdir().unwrap();
    for (station, t) in [
        ("kiruna", KIRUNA_1),
        ("kiruna", KIRUNA_2),
        ("svalbard", SVALBARD),
    ] {
        let out = token(dir.path(), &["add", "--station", station, "--token", t]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let app = spawn_app_in(dir.path(), &["--workers", "0"]);
    for t in [KIRUNA_1, KIRUNA_2, SVALBARD] {
        assert_eq!(get_jobs(&app.address, t).await.status(), StatusCode::OK);
    }

    let out = token(dir.path(), &["revoke", "--station", "kiruna"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("revoked 2"), "{said}");
    for t in [KIRUNA_1, KIRUNA_2] {
        assert_problem(get_jobs(&app.address, t).await, StatusCode::UNAUTHORIZED).await;
    }
    assert_eq!(
        get_jobs(&app.address, SVALBARD).await.status(),
        StatusCode::OK
    );

    let again = token(dir.path(), &["revoke", "--station", "kiruna"]);
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(
        err.contains("--station") && err.contains("'kiruna' has no token"),
        "{err}"
    );
}

/// `GET /jobs` with `token`.
async fn get_jobs(address: &str, token: &str) -> reqwest::Response {
    reqwest::Client::new()
        .get(format!("{address}/jobs"))
        .bearer_auth(token)
        .send()
        .await
        .expect("request")
}
