//! The README's commands: the curl walkthrough runs as written against a real server, the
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

#[test]
fn curl_walkthrough_runs_as_written() {
    let app = spawn_app(&[]);
    let f = small();
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("scene");
    std::fs::create_dir(&scene).unwrap();
    std::fs::write(scene.join("calibration.json"), &f.calibration).unwrap();
    std::fs::write(scene.join("blurred.png"), &f.image_png).unwrap();
    std::fs::write(scene.join("psd.csv"), &f.psd_csv).unwrap();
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
