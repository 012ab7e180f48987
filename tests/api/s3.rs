//! The service with its blobs in an S3-compatible object store (`--blobs s3://...`), on a new
//! bucket of the test process's moto server (`svdeblur::service::local_s3`) and a new database
//! of its PostgreSQL server: an API node and a worker node with data directories of their own
//! share nothing but the database and the bucket, so every blob one reads that the other wrote
//! went through the object store.

use std::path::Path;
use std::time::Duration;

use crate::support::{small, spawn_app_with_env};
use reqwest::StatusCode;
use serde_json::json;
use sha2::{Digest, Sha256};

const WAIT: Duration = Duration::from_secs(120);

/// The object key of blob `sha256` under `prefix`.
fn key(prefix: &str, sha256: &str) -> String {
    format!("{prefix}/sha256/{}/{sha256}", &sha256[..2])
}

/// The blob files under `dir` (a folder backend's or a read cache's).
fn files_under(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for sub in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        for file in std::fs::read_dir(sub.path())
            .into_iter()
            .flatten()
            .flatten()
        {
            out.push(file.file_name().to_string_lossy().into_owned());
        }
    }
    out.sort();
    out
}

/// A capture uploaded to the API node is restored by the worker node (its inputs downloaded
/// from the bucket), and the results the worker stored download from the API node byte for
/// byte (from the bucket into the API node's cache); the bucket holds every input and output
/// under the prefix, and neither node wrote a blob into a data-directory folder.
#[tokio::test]
async fn a_restoration_runs_on_nodes_sharing_only_a_bucket_and_a_database() {
    let bucket = svdeblur::service::local_s3::test_bucket().unwrap_or_else(|e| panic!("{e}"));
    let database =
        svdeblur::service::local_postgres::test_database().unwrap_or_else(|e| panic!("{e}"));
    let prefix = "station-a/blobs";
    let blobs = bucket.url(prefix);
    let env = bucket.env();
    let (api_dir, worker_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let node = |dir: &Path, role: &str| {
        let args = [
            "--database",
            &database,
            "--blobs",
            &blobs,
            "--role",
            role,
            "--workers",
            "1",
        ];
        spawn_app_with_env(dir, &args, &env)
    };
    let api = node(api_dir.path(), "api");
    let worker = node(worker_dir.path(), "worker");

    let f = small();
    let cal = api.calibration_id(&f.calibration).await;
    let capture = api.capture_id(&f, json!({"calibration_id": cal})).await;
    let job = api
        .job_id("restore-tv", json!({"capture": capture, "quality": "fast"}))
        .await;
    let done = api.wait_final(&job, WAIT).await;
    assert_eq!(done["status"], "successful", "{done}\n{}", worker.log());

    let results = api.get_json(&format!("/jobs/{job}/results")).await;
    // The stored outputs: the members that link a file with its hash.
    let results: Vec<(String, String, String)> = results
        .as_object()
        .expect("a results document")
        .iter()
        .filter_map(|(name, link)| {
            let href = link.get("href")?.as_str()?;
            let sha256 = link.get("sha256")?.as_str()?;
            Some((name.clone(), href.to_string(), sha256.to_string()))
        })
        .collect();
    assert!(
        results.iter().any(|(name, _, _)| name == "restored.tiff"),
        "{results:?}"
    );
    let mut expected = vec![
        hex::encode(Sha256::digest(&f.image_png)),
        hex::encode(Sha256::digest(&f.psd_csv)),
    ];
    for (name, href, sha256) in &results {
        let file = api.get(href).await;
        assert_eq!(file.status(), StatusCode::OK, "{name}");
        let bytes = file.bytes().await.unwrap();
        assert_eq!(&hex::encode(Sha256::digest(&bytes)), sha256, "{name}");
        expected.push(sha256.clone());
    }
    let keys = bucket.keys().await;
    for sha256 in &expected {
        assert!(
            keys.contains(&key(prefix, sha256)),
            "{} is not in the bucket: {keys:?}",
            key(prefix, sha256)
        );
    }
    let cached = files_under(&api_dir.path().join("cache/blobs/sha256"));
    for (name, _, sha256) in &results {
        assert!(
            cached.contains(sha256),
            "downloading {name} left no cached file"
        );
    }
    for dir in [api_dir.path(), worker_dir.path()] {
        assert!(
            files_under(&dir.join("blobs/sha256")).is_empty(),
            "a blob was written into the folder of {}",
            dir.display()
        );
    }
}

/// A malformed `--blobs` stops the server before it serves, naming the flag and saying what
/// is wrong; so does a bucket that does not answer (here: one that does not exist).
#[test]
fn a_malformed_or_unreachable_blob_store_stops_the_server_at_start() {
    let bucket = svdeblur::service::local_s3::test_bucket().unwrap_or_else(|e| panic!("{e}"));
    let missing = format!("s3://{}-missing/blobs", bucket.bucket);
    for (value, says) in [
        ("s3://", "the bucket is missing"),
        ("gs://bucket/blobs", "unsupported blob store 'gs'"),
        ("s3://Not_A_Bucket", "not a bucket name"),
        (missing.as_str(), "the bucket does not answer"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let mut child = std::process::Command::new(crate::support::binary())
            .args(["serve", "--bind", "127.0.0.1:0", "--blobs", value])
            .arg("--data-dir")
            .arg(dir.path())
            .envs(bucket.env())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while child.try_wait().unwrap().is_none() {
            if std::time::Instant::now() > deadline {
                let _ = child.kill();
                let out = child.wait_with_output().unwrap();
                panic!(
                    "{value}: the server started: {}",
                    String::from_utf8_lossy(&out.stdout)
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let out = child.wait_with_output().unwrap();
        assert!(!out.status.success(), "{value}: the server started");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("--blobs") && err.contains(says),
            "{value}: {err}"
        );
        assert!(
            out.stdout.is_empty(),
            "{value}: the server announced an address"
        );
    }
}
