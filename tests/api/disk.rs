//! A full disk: the data directory on a 4 MB tmpfs. An upload that does not fit is answered with
//! a 507 problem, nothing half-written is kept, what was stored before stays intact and usable,
//! and `/readyz` reports the lack of space. Needs root (it mounts a tmpfs): CI runs as root.

use std::process::Command;

use crate::support::{assert_problem, small, spawn_app_in};
use reqwest::StatusCode;
use serde_json::json;

/// A tmpfs mounted for the test's life.
struct Tmpfs(tempfile::TempDir);

impl Tmpfs {
    fn mount(size: &str) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .status()
            .unwrap()
            .success();
        assert!(ok, "mounting a tmpfs needs root");
        Tmpfs(dir)
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.0.path()).status();
    }
}

#[tokio::test]
async fn a_full_disk_is_a_507_and_nothing_stored_is_lost() {
    let fs = Tmpfs::mount("4m");
    let app = spawn_app_in(fs.0.path(), &["--min-free-bytes", "1000000"]);
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;

    let mut parts = f.parts(json!({"calibration_id": cal}));
    parts[1].2 = vec![b'1'; 6_000_000];
    let b = assert_problem(
        app.upload(parts, None).await,
        StatusCode::INSUFFICIENT_STORAGE,
    )
    .await;
    assert!(
        b["detail"].as_str().unwrap().contains("disk is full"),
        "{b}"
    );
    // The partial upload was removed: the space is back and the earlier capture works. (The
    // node's staging folder, `tmp/node-<uuid>/`, holds only its lock file.)
    let mut staged = Vec::new();
    for node in std::fs::read_dir(fs.0.path().join("tmp")).unwrap() {
        for entry in std::fs::read_dir(node.unwrap().path()).unwrap() {
            staged.push(entry.unwrap().file_name());
        }
    }
    assert_eq!(staged, [".lock"], "files left in the staging folder");
    assert_eq!(
        app.get_json(&format!("/captures/{capture}")).await["psd"]["samples"],
        200
    );
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    let done = app
        .wait_final(&job, std::time::Duration::from_secs(60))
        .await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_eq!(app.get("/readyz").await.status(), StatusCode::OK);

    // Below the free-space minimum, /readyz says so.
    let filler = fs.0.path().join("filler");
    std::fs::write(&filler, vec![0u8; 3_000_000]).ok();
    let r = assert_problem(app.get("/readyz").await, StatusCode::SERVICE_UNAVAILABLE).await;
    assert!(r["detail"].as_str().unwrap().contains("free"), "{r}");
    std::fs::remove_file(&filler).unwrap();
    drop(app);
}

/// Writes zeros to `path` until the file system is full.
fn fill(path: &std::path::Path) {
    use std::io::Write;
    let mut f = std::fs::File::create(path).unwrap();
    let chunk = vec![0u8; 16 * 1024];
    loop {
        match f.write_all(&chunk).and_then(|()| f.sync_data()) {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::ENOSPC) => break,
            Err(e) => panic!("filling {}: {e}", path.display()),
        }
    }
}

/// A job whose outputs do not fit (the blob store's disk full, the database on another) waits
/// in the queue with a message that says so, naming no server path, and runs again once there
/// is room; it is not failed.
#[tokio::test]
async fn a_job_that_finds_the_disk_full_waits_in_the_queue_and_runs_when_there_is_room() {
    let fs = Tmpfs::mount("4m");
    let db_dir = tempfile::tempdir().unwrap();
    let database = format!(
        "sqlite://{}",
        db_dir.path().join("svdeblur.sqlite").display()
    );
    let app = spawn_app_in(
        fs.0.path(),
        &[
            "--database",
            &database,
            "--full-disk-retry-seconds",
            "1",
            "--min-free-bytes",
            "0",
        ],
    );
    let f = small();
    let cal = app.calibration_id(&f.calibration).await;
    let capture = app.capture_id(&f, json!({"calibration_id": cal})).await;
    let filler = fs.0.path().join("filler");
    fill(&filler);
    let job = app
        .job_id("psf", json!({"capture": capture, "grid": 3}))
        .await;
    let wait = std::time::Duration::from_secs(60);
    let waiting = app.wait_field(&job, "stage", "waiting", wait).await;
    assert_eq!(waiting["status"], "accepted", "{waiting}");
    let message = waiting["message"].as_str().unwrap();
    assert!(
        message.contains("disk was full (attempt 1 of 6)") && message.contains("waits 1 s"),
        "{message}"
    );
    assert!(
        !message.contains(fs.0.path().to_str().unwrap()) && !message.contains("/tmp"),
        "{message}"
    );
    // Room again: the next attempt stores its outputs.
    std::fs::remove_file(&filler).unwrap();
    let done = app.wait_final(&job, wait).await;
    assert_eq!(done["status"], "successful", "{done}");
    let grid = app.get(&format!("/jobs/{job}/results/psf_grid.npy")).await;
    assert_eq!(grid.status(), StatusCode::OK);
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(
        metrics.contains("svdeblur_jobs_finished_total{process=\"psf\",outcome=\"successful\"} 1")
            && !metrics.contains("outcome=\"failed\""),
        "{metrics}"
    );
}
