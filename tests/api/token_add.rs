//! `svdeblur token add`: a token from the environment (as `docker/compose.yaml` passes it),
//! idempotent for its station, refused for another or when too short; the server accepts it.

use std::path::Path;
use std::process::{Command, Output};

use crate::support::{binary, spawn_app_in};
use reqwest::StatusCode;

const TOKEN: &str = "0123456789abcdef0123456789abcdef0123456789abcdef";

fn add(data_dir: &Path, station: &str, token: &str) -> Output {
    Command::new(binary())
        .args(["token", "add", "--station", station])
        .env("SVDEBLUR_DATA_DIR", data_dir)
        .env("SVDEBLUR_STATION_TOKEN", token)
        .output()
        .expect("token add runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[tokio::test]
async fn token_from_the_environment_authenticates_and_adding_it_again_is_a_no_op() {
    let dir = tempfile::tempdir().unwrap();
    for _ in 0..2 {
        let out = add(dir.path(), "ground-1", TOKEN);
        assert!(out.status.success(), "{}", stderr(&out));
    }
    let other = add(dir.path(), "ground-2", TOKEN);
    assert!(!other.status.success());
    assert!(
        stderr(&other).contains("another station"),
        "{}",
        stderr(&other)
    );
    let short = add(dir.path(), "ground-1", "short");
    assert!(!short.status.success());
    assert!(stderr(&short).contains("at least 32"), "{}", stderr(&short));

    let app = spawn_app_in(dir.path(), &[]);
    assert_eq!(app.get("/jobs").await.status(), StatusCode::UNAUTHORIZED);
    let app = app.with_token(TOKEN);
    assert_eq!(app.get("/jobs").await.status(), StatusCode::OK);
}
