//! Records the git commit the crate is built from (`SVDEBLUR_GIT_COMMIT`, "unknown" outside a
//! git checkout) for the provenance of every service result. A build without the git history
//! (the Docker build) passes the commit in the `SVDEBLUR_GIT_COMMIT` environment variable.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}

fn main() {
    let commit = std::env::var("SVDEBLUR_GIT_COMMIT")
        .ok()
        .filter(|c| !c.is_empty())
        .or_else(|| git(&["rev-parse", "HEAD"]))
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rerun-if-env-changed=SVDEBLUR_GIT_COMMIT");
    println!("cargo:rustc-env=SVDEBLUR_GIT_COMMIT={commit}");
    for path in ["HEAD", "logs/HEAD"] {
        if let Some(p) = git(&["rev-parse", "--git-path", path]) {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
