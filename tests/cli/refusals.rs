//! What `psf`, `restore` and `blur` refuse before any work (outputs no writer can write,
//! folders that are missing, a depth the format cannot hold, a report that cannot be written, a
//! memory estimate over the limit), and what a person reads when they succeed: the choices'
//! own names, never Rust's debug names, and where each file went.
//!
//! "Before any work" is checked by giving a PSD stream that does not exist: a refusal that
//! names the flag and not the stream came before the stream was read.

use std::path::{Path, PathBuf};
use std::process::Command;

use svdeblur::simulate::fixtures::scenes::{scene, write_capture_files, MODERATE};

/// A scene's capture files in a fresh folder.
fn capture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_capture_files(&scene(64, MODERATE, 0.005, 7), dir.path()).unwrap();
    dir
}

/// Runs the binary in `dir` with `env` set: (success, stderr).
fn run(dir: &Path, args: &[&str], env: &[(&str, &str)]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .args(args)
        .envs(env.iter().copied())
        .current_dir(dir)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn restore_args<'a>(psd: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "restore",
        "--image",
        "blurred.png",
        "--psd",
        psd,
        "--calibration",
        "cal.json",
        "--grid",
        "5",
    ];
    a.extend_from_slice(extra);
    a
}

/// Files in `dir` other than the capture's inputs.
fn outputs_in(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if !["blurred.png", "cal.json", "psd.csv"]
                .iter()
                .any(|n| p == dir.join(n))
            {
                found.push(p);
            }
        }
    }
    found
}

#[test]
fn restore_refuses_outputs_it_cannot_write_before_reading_the_stream() {
    let dir = capture();
    std::fs::create_dir(dir.path().join("a-folder")).unwrap();
    // The control: with good outputs, the absent stream is what fails.
    let (ok, err) = run(
        dir.path(),
        &restore_args("absent.csv", &["--out", "r.png"]),
        &[],
    );
    assert!(!ok && err.contains("absent.csv"), "{err}");

    for (extra, flag, why) in [
        (&["--out", "r.jpg"][..], "--out", "'.jpg'"),
        (&["--out", "r"][..], "--out", "no extension"),
        (
            &["--out", "r.png", "--depth", "f32"][..],
            "--out",
            "32-bit float",
        ),
        (&["--out", "missing/r.png"][..], "--out", "does not exist"),
        (&["--out", "a-folder"][..], "--out", "no extension"),
        (
            &["--out", "r.png", "--report", "missing/report.json"][..],
            "--report",
            "does not exist",
        ),
        (
            &["--out", "r.png", "--report", "a-folder"][..],
            "--report",
            "is a folder",
        ),
        (
            &["--out", "r.png", "--psf-grid", "blurred.png"][..],
            "--psf-grid",
            "is a file",
        ),
    ] {
        let (ok, err) = run(dir.path(), &restore_args("absent.csv", extra), &[]);
        assert!(!ok, "{extra:?} succeeded");
        assert!(err.contains(flag) && err.contains(why), "{extra:?}: {err}");
        assert!(
            !err.contains("absent.csv"),
            "{extra:?} read the stream: {err}"
        );
        assert_eq!(outputs_in(dir.path()), Vec::<PathBuf>::new(), "{extra:?}");
    }
    // A float TIFF holds f32; the same request with a .tif path gets as far as the stream.
    let (ok, err) = run(
        dir.path(),
        &restore_args("absent.csv", &["--out", "r.tif", "--depth", "f32"]),
        &[],
    );
    assert!(!ok && err.contains("absent.csv"), "{err}");
}

#[test]
fn psf_and_blur_refuse_their_outputs_before_any_work() {
    let dir = capture();
    let (ok, err) = run(
        dir.path(),
        &[
            "psf",
            "--psd",
            "absent.csv",
            "--calibration",
            "cal.json",
            "--out",
            "blurred.png",
        ],
        &[],
    );
    assert!(
        !ok && err.contains("--out") && err.contains("is a file"),
        "{err}"
    );
    assert!(!err.contains("absent.csv"), "{err}");
    // blur checks its output before it reads the image or the grid.
    let (ok, err) = run(
        dir.path(),
        &[
            "blur",
            "--image",
            "absent.png",
            "--psf-grid",
            "absent-grid",
            "--out",
            "b.jpg",
        ],
        &[],
    );
    assert!(
        !ok && err.contains("--out") && err.contains("'.jpg'"),
        "{err}"
    );
    assert!(!err.contains("absent.png"), "{err}");
}

#[test]
fn a_run_over_the_memory_limit_is_refused_naming_the_estimate_and_the_limit() {
    let dir = capture();
    // Before the stream is read: the restoration of the frame alone is over 100 kB.
    let limit = [("SVDEBLUR_MAX_MEMORY_BYTES", "100000")];
    let (ok, err) = run(
        dir.path(),
        &restore_args("absent.csv", &["--out", "r.png"]),
        &limit,
    );
    assert!(!ok, "{err}");
    assert!(
        err.contains("--image") && err.contains("100000 bytes"),
        "{err}"
    );
    assert!(err.contains("estimated"), "{err}");
    assert!(!err.contains("absent.csv"), "{err}");
    assert_eq!(outputs_in(dir.path()), Vec::<PathBuf>::new());

    // After the motion fit, when the kernel size is known: 5 x 5 kernels of 1 px fit in
    // 1000 bytes, the kernels of this blur do not, and nothing is written.
    let psf = [
        "psf",
        "--psd",
        "psd.csv",
        "--calibration",
        "cal.json",
        "--grid",
        "5",
        "--out",
        "grid",
    ];
    let (ok, err) = run(dir.path(), &psf, &[("SVDEBLUR_MAX_MEMORY_BYTES", "1000")]);
    assert!(!ok, "{err}");
    assert!(
        err.contains("grid") && err.contains("5 x 5 kernels of") && err.contains("1000 bytes"),
        "{err}"
    );
    assert!(!dir.path().join("grid/psf_grid.npy").exists());
    // Under the default limit the same run succeeds.
    let (ok, err) = run(dir.path(), &psf, &[]);
    assert!(ok, "{err}");
    assert!(dir.path().join("grid/psf_grid.npy").exists());
}

#[test]
fn bounds_are_refused_before_any_work_naming_the_flag() {
    let dir = capture();
    for (extra, flag) in [
        (
            &["--iterations", "1000000000", "--method", "lr"][..],
            "--iterations",
        ),
        (&["--iterations", "101"][..], "--iterations"),
        (
            &["--method", "lr-pixel", "--tile", "1000000000000000000"][..],
            "--tile",
        ),
        (&["--lambda", "1e9"][..], "--lambda"),
    ] {
        let mut args = restore_args("absent.csv", extra);
        args.extend(["--out", "r.png"]);
        let (ok, err) = run(dir.path(), &args, &[]);
        assert!(!ok, "{extra:?}: {err}");
        assert!(err.contains(flag), "{extra:?}: {err}");
        assert!(!err.contains("absent.csv"), "{extra:?}: {err}");
    }
    // A calibration for a frame no image may have (over 32768 per side) is refused reading it.
    let text = std::fs::read_to_string(dir.path().join("cal.json")).unwrap();
    let mut cal: serde_json::Value = serde_json::from_str(&text).unwrap();
    cal["image"]["width"] = 4_000_000_000u64.into();
    std::fs::write(dir.path().join("cal.json"), cal.to_string()).unwrap();
    let (ok, err) = run(
        dir.path(),
        &[
            "psf",
            "--psd",
            "psd.csv",
            "--calibration",
            "cal.json",
            "--out",
            "grid",
        ],
        &[],
    );
    assert!(!ok, "{err}");
    assert!(
        err.contains("cal.json") && err.contains("image") && err.contains("32768"),
        "{err}"
    );
    assert_eq!(outputs_in(dir.path()), Vec::<PathBuf>::new());
}

/// Rust's debug names of the choices and of the motion report, none of which a person types.
const DEBUG_NAMES: [&str; 12] = [
    "Tv:",
    "Lr:",
    "LrPixel",
    "Affine",
    "Rigid",
    "Similarity",
    "Translation",
    ": Sum",
    ": Image",
    ": None",
    "{",
    "}",
];

fn assert_no_debug_names(text: &str) {
    for name in DEBUG_NAMES {
        assert!(!text.contains(name), "'{name}' in: {text}");
    }
}

#[test]
fn restore_and_psf_speak_the_users_words_and_say_where_they_wrote() {
    let dir = capture();
    for method in ["tv", "lr-pixel"] {
        let (ok, err) = run(
            dir.path(),
            &restore_args(
                "psd.csv",
                &[
                    "--method",
                    method,
                    "--iterations",
                    "2",
                    "--out",
                    "r.png",
                    "--report",
                    "report.json",
                    "--psf-grid",
                    "grid",
                ],
            ),
            &[],
        );
        assert!(ok, "{err}");
        assert_no_debug_names(&err);
        let summary = format!("{method}: ");
        assert!(
            err.lines()
                .any(|l| l.starts_with(&summary) && l.contains(" iterations, ")),
            "{err}"
        );
        assert!(
            err.contains("samples (") && err.contains("%) clipped"),
            "{err}"
        );
        for written in [
            "r.png",
            "report.json",
            "grid/psf_grid.npy",
            "grid/psf_grid.json",
        ] {
            assert!(
                err.contains(&format!("wrote {written}")),
                "{written}: {err}"
            );
        }
    }
    let (ok, err) = run(
        dir.path(),
        &restore_args("psd.csv", &["--quality", "fast", "--out", "q.png"])
            .into_iter()
            .filter(|a| !["--grid", "5"].contains(a))
            .collect::<Vec<_>>(),
        &[],
    );
    assert!(ok, "{err}");
    assert_no_debug_names(&err);
    assert!(err.contains("wrote q.png"), "{err}");

    let (ok, err) = run(
        dir.path(),
        &[
            "psf",
            "--psd",
            "psd.csv",
            "--calibration",
            "cal.json",
            "--grid",
            "5",
            "--out",
            "grid2",
        ],
        &[],
    );
    assert!(ok, "{err}");
    assert_no_debug_names(&err);
    assert!(
        err.contains("instants fitted: ") && err.contains(" affine"),
        "{err}"
    );
    assert!(err.contains("wrote grid2/psf_grid.npy"), "{err}");
}
