//! `svdeblur demo`: the example scene restored through the in-process service, as the README's
//! Quick start runs it, from a directory holding nothing (the scene is built into the binary).

use std::process::Command;

/// The number after `label` in `text`.
fn number_after(text: &str, label: &str) -> f64 {
    let rest = &text[text
        .find(label)
        .unwrap_or_else(|| panic!("no '{label}' in {text}"))
        + label.len()..];
    rest.split(|c: char| c == ',' || c.is_whitespace())
        .find(|s| !s.is_empty())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no number after '{label}' in {text}"))
}

#[test]
fn demo_restores_the_example_scene_through_the_service() {
    let cwd = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_svdeblur"))
        .arg("demo")
        .current_dir(cwd.path())
        .output()
        .expect("demo runs");
    // The default --out, under the working directory.
    let dir = cwd.path().join("demo");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let blurred = number_after(&stdout, "RMSE against the truth: blurred ");
    let restored = number_after(&stdout, "restored ");
    assert!(
        restored < 0.8 * blurred,
        "restored RMSE {restored} vs blurred {blurred}"
    );
    assert!(stdout.contains("timings: simulate "), "{stdout}");

    let picture = image::open(dir.join("demo.png")).unwrap().to_rgb8();
    let band = svdeblur::demo::CAPTION_BAND as u32;
    assert_eq!((picture.width(), picture.height()), (3 * 512, 512 + band));
    // Each panel's caption is text in the band above it; the blurred panel is not dimmed:
    // its brightest pixels are as bright as the truth's.
    for panel in 0..3 {
        let dark = (panel * 512..(panel + 1) * 512)
            .flat_map(|x| (0..band).map(move |y| (x, y)))
            .filter(|&(x, y)| picture.get_pixel(x, y).0.iter().all(|&v| v < 128))
            .count();
        assert!(
            dark > 300,
            "panel {panel}: {dark} text pixels in its caption"
        );
    }
    let brightest = |x0: u32| {
        (x0..x0 + 512)
            .flat_map(|x| (band..band + 512).map(move |y| (x, y)))
            .map(|(x, y)| picture.get_pixel(x, y).0[2])
            .max()
            .unwrap()
    };
    assert!(brightest(0) >= 250 && brightest(2 * 512) >= 250);
    for name in [
        "restored.tiff",
        "psf_grid.npy",
        "report.json",
        "provenance.json",
    ] {
        assert!(dir.join("results").join(name).is_file(), "{name}");
    }
    let provenance: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("results/provenance.json")).unwrap())
            .unwrap();
    assert_eq!(provenance["process"], "restore-tv");
}
