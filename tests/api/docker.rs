//! The Docker image's build, checked against the repository without a Docker engine (its
//! run-time steps are `docker/smoke-test.sh`, run by `.ci/run`): the build context carries
//! every file the crate embeds, the dependency layer's stubs match the manifest's targets, and
//! the OCI labels say what the manifest says.

use std::path::Path;

fn read(path: &str) -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The sources COPY'd into the build stage (paths relative to the repository).
fn copied(dockerfile: &str) -> Vec<String> {
    let build = dockerfile
        .split("\nFROM ")
        .nth(1)
        .expect("a build stage after the first FROM");
    build
        .lines()
        .filter_map(|l| l.strip_prefix("COPY "))
        .filter(|l| !l.starts_with("--from"))
        .flat_map(|l| {
            let words: Vec<&str> = l.split_whitespace().collect();
            words[..words.len() - 1]
                .iter()
                .map(|w| w.trim_end_matches('/').to_string())
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Every path the crate's sources embed with `include_bytes!` / `include_str!`, relative to
/// the repository.
fn embedded() -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut out = Vec::new();
    let mut dirs = vec![root.join("src")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                dirs.push(path);
                continue;
            }
            if path.extension() != Some("rs".as_ref()) {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            for (i, _) in text.match_indices("include_") {
                let rest = &text[i..];
                if !(rest.starts_with("include_bytes!(") || rest.starts_with("include_str!(")) {
                    continue;
                }
                // The macro's call up to its closing parenthesis; the path is its last literal.
                let mut depth = 0;
                let end = rest
                    .char_indices()
                    .find(|&(_, c)| {
                        match c {
                            '(' => depth += 1,
                            ')' => depth -= 1,
                            _ => {}
                        }
                        c == ')' && depth == 0
                    })
                    .expect("a closed macro call")
                    .0;
                let call = &rest[..end];
                let literal = call.rsplit('"').nth(1).expect("a path literal");
                let file = if let Some(relative) = literal.strip_prefix('/') {
                    // concat!(env!("CARGO_MANIFEST_DIR"), "/path")
                    root.join(relative)
                } else {
                    path.parent().unwrap().join(literal)
                };
                let file = file
                    .canonicalize()
                    .unwrap_or_else(|e| panic!("{}: {literal}: {e}", path.display()));
                out.push(
                    file.strip_prefix(root.canonicalize().unwrap())
                        .unwrap()
                        .to_string_lossy()
                        .into_owned(),
                );
            }
        }
    }
    out
}

#[test]
fn the_build_stage_copies_every_file_the_crate_embeds() {
    let dockerfile = read("docker/Dockerfile");
    let copied = copied(&dockerfile);
    let embedded = embedded();
    assert!(
        embedded.iter().any(|f| f == "openapi/openapi-3.0.json")
            && embedded
                .iter()
                .any(|f| f.starts_with("examples/scenes/accuracy/")),
        "{embedded:?}"
    );
    for file in &embedded {
        assert!(
            copied
                .iter()
                .any(|c| file == c || file.starts_with(&format!("{c}/"))),
            "docker/Dockerfile does not COPY {file}, which the crate embeds (COPY'd: {copied:?})"
        );
    }
}

#[test]
fn the_dependency_layer_stubs_every_target_of_the_manifest() {
    let dockerfile = read("docker/Dockerfile");
    let manifest: toml::Value = toml::from_str(&read("Cargo.toml")).unwrap();
    let benches: Vec<&str> = manifest["bench"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["name"].as_str().unwrap())
        .collect();
    let stub_line = dockerfile
        .lines()
        .find(|l| l.contains("for b in ") && l.contains("benches/$b.rs"))
        .expect("the stub loop over the benches");
    let listed: Vec<&str> = stub_line
        .split("for b in ")
        .nth(1)
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .split_whitespace()
        .collect();
    let mut want = benches.clone();
    want.sort_unstable();
    let mut got = listed.clone();
    got.sort_unstable();
    assert_eq!(
        got, want,
        "stub benches in docker/Dockerfile vs [[bench]] in Cargo.toml"
    );
    assert_eq!(manifest["lib"]["path"].as_str(), Some("src/lib.rs"));
    assert_eq!(manifest["bin"][0]["path"].as_str(), Some("src/main.rs"));
    assert!(dockerfile.contains("touch src/lib.rs") && dockerfile.contains("> src/main.rs"));
}

#[test]
fn the_oci_labels_say_what_the_manifest_says() {
    let dockerfile = read("docker/Dockerfile");
    let manifest: toml::Value = toml::from_str(&read("Cargo.toml")).unwrap();
    let package = &manifest["package"];
    let version = package["version"].as_str().unwrap();
    assert!(
        dockerfile.contains(&format!("ARG SVDEBLUR_VERSION={version}\n")),
        "the image's version label default is not Cargo.toml's {version}"
    );
    let license = package["license"].as_str().unwrap();
    assert!(
        dockerfile.contains(&format!("org.opencontainers.image.licenses=\"{license}\"")),
        "the image's licence label is not Cargo.toml's {license}"
    );
    for label in ["title", "description", "version", "revision"] {
        assert!(
            dockerfile.contains(&format!("org.opencontainers.image.{label}=")),
            "no org.opencontainers.image.{label} label"
        );
    }
    assert!(dockerfile.contains("org.opencontainers.image.revision=\"${SVDEBLUR_GIT_COMMIT}\""));
}
