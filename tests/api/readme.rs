//! The README's commands: the curl and Python walkthroughs run as written against a real server, the
//! configuration table lists every `serve` setting, and the Quick start's test command is the
//! one `.ci/run` runs.

use std::process::Command;

use crate::support::{small, spawn_app};

const README: &str = include_str!("../../README.md");

/// The text between `<!-- name -->` and `<!-- /name -->`, without the code fence.
fn block(name: &str) -> String {
    let start = README
        .find(&format!("<!-- {name} -->"))
        .unwrap_or_else(|| panic!("README has no {name} block"));
    let end = README
        .find(&format!("<!-- /{name} -->"))
        .unwrap_or_else(|| panic!("README's {name} block is not closed"));
    README[start..end]
        .lines()
        .skip(1)
        .filter(|l| !l.starts_with("```"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// A folder holding `scene/` as `svdeblur simulate --out scene` writes it (calibration.json,
/// blurred.png, psd.csv), the small capture: where the walkthroughs run.
fn scene_dir() -> tempfile::TempDir {
    let f = small();
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    std::fs::create_dir(&scene).unwrap();
    std::fs::write(scene.join("calibration.json"), &f.calibration).unwrap();
    std::fs::write(scene.join("blurred.png"), &f.image_png).unwrap();
    std::fs::write(scene.join("psd.csv"), &f.psd_csv).unwrap();
    dir
}

#[test]
fn curl_walkthrough_runs_as_written() {
    let app = spawn_app(&[]);
    let dir = scene_dir();
    let out = Command::new("bash")
        .args(["-euo", "pipefail", "-c", &block("walkthrough")])
        .env("SERVER", &app.address)
        .current_dir(dir.path())
        .output()
        .expect("bash runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}\n{}",
        String::from_utf8_lossy(&out.stderr),
        app.log()
    );
    assert!(stdout.contains("successful 100%"), "{stdout}");
    assert!(stdout.contains("restored.tiff"), "{stdout}");
    let restored = std::fs::read(dir.path().join("restored.tiff")).unwrap();
    assert!(restored.starts_with(b"II*\0") || restored.starts_with(b"MM\0*"));
    let provenance: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(provenance["process"], "restore-tv");
}

/// The README's Python round trip runs as written (requests and numpy; skipped with a notice
/// without them, except under `CI=true`, where `.ci/run` installs them).
#[test]
fn python_walkthrough_runs_as_written() {
    let installed = Command::new("python3")
        .args(["-c", "import requests, numpy"])
        .status()
        .is_ok_and(|s| s.success());
    if !installed {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "requests or numpy is missing (.ci/run installs them: pip install requests numpy)"
        );
        eprintln!("requests or numpy not installed: the Python walkthrough is skipped");
        return;
    }
    let app = spawn_app(&[]);
    let dir = scene_dir();
    let out = Command::new("python3")
        .args(["-c", &block("python walkthrough")])
        .env("SERVER", &app.address)
        .current_dir(dir.path())
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}\n{}",
        String::from_utf8_lossy(&out.stderr),
        app.log()
    );
    assert!(stdout.contains("successful 100"), "{stdout}");
    // numpy read the grid: G x G nodes of k x k kernels (the grid chosen from the blur by
    // default), float32, each PSF summing to 1.
    let line = stdout.lines().find(|l| l.starts_with("psf grid")).unwrap();
    let shape: Vec<usize> = line["psf grid (".len()..]
        .split(')')
        .next()
        .unwrap()
        .split(", ")
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(
        shape.len() == 4 && shape[0] == shape[1] && shape[0] >= 1 && shape[2] == shape[3],
        "{line}"
    );
    assert!(line.contains("float32"), "{line}");
    let sums: Vec<f64> = line
        .split("sums ")
        .nth(1)
        .unwrap()
        .split_whitespace()
        .take(2)
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-4), "{line}");
    let restored = std::fs::read(dir.path().join("restored.tiff")).unwrap();
    assert!(restored.starts_with(b"II*\0") || restored.starts_with(b"MM\0*"));
}

#[test]
fn configuration_table_lists_every_serve_setting() {
    // Each `env = "VAR"` attribute and the field it is on (`pub NAME:`), whose flag is `--NAME`.
    let config = include_str!("../../src/service/config.rs");
    let settings: Vec<(&str, String)> = config
        .split("env = \"")
        .skip(1)
        .map(|rest| {
            let var = &rest[..rest.find('"').unwrap()];
            let field = rest.split("pub ").nth(1).unwrap();
            let name = field[..field.find(':').unwrap()].replace('_', "-");
            (var, name)
        })
        .collect();
    assert!(settings.len() >= 10, "{settings:?}");
    for (var, name) in settings {
        let flag = format!("`--{name}`");
        assert!(
            README
                .lines()
                .any(|l| l.starts_with(&format!("| {flag} | `{var}` |"))),
            "README's configuration table has no row for {flag} / {var}"
        );
    }
}

#[test]
fn quick_start_test_command_is_the_one_ci_runs() {
    let quick = &README[README.find("## Quick start").unwrap()..];
    let quick = &quick[..quick[3..].find("\n## ").unwrap()];
    let commands: Vec<&str> = quick
        .split("```sh")
        .nth(1)
        .unwrap()
        .split("```")
        .next()
        .unwrap()
        .lines()
        .filter_map(|l| l.split('#').next().map(str::trim))
        .filter(|l| !l.is_empty())
        .collect();
    assert_eq!(
        commands,
        [
            "cargo run --release -- demo",
            "cargo test --release --locked"
        ]
    );
    let ci = include_str!("../../.ci/run");
    assert!(
        ci.lines().any(|l| l == "cargo test --release --locked"),
        "{ci}"
    );
}
