//! `svdeblur bench accuracy`: what accuracy costs in time (the paper's section 8). Simulates the
//! reference scenes of `examples/scenes/accuracy/`, built into the binary (a natural image and a
//! starfield, exact warp-and-integrate blur up to about 100 px, read noise and PSD noise),
//! restores each with
//! the PSFs computed from its simulated PSD stream under every configuration of
//! [`study::configurations`] (the rows of Table 2, then sweeps of grid size, iterations,
//! lambda, PSF composition and motion model), and writes the results ([`report`]). The quality
//! presets ([`crate::presets`]) are points of the Pareto front it draws.

pub mod metrics;
pub mod report;
pub mod study;

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::simulate::LoadedScene;
use crate::Result;

/// The reference scenes (paths under `examples/`), built into the binary with the image they
/// blur, so the benchmark runs from any directory.
pub const SCENES: [(&str, &[u8]); 3] = [
    crate::simulate::examples::ACCURACY_NATURAL_SCENE,
    crate::simulate::examples::ACCURACY_STARFIELD_SCENE,
    crate::simulate::examples::ACCURACY_ROTATION_SCENE,
];

/// Loads the built-in reference scenes: written with the files they use into a temporary
/// folder (returned: the scenes read their image from it when simulated), named by their paths
/// under `examples/`.
fn reference_scenes() -> Result<(tempfile::TempDir, Vec<LoadedScene>)> {
    let dir =
        tempfile::tempdir().map_err(|e| crate::Error::io("creating a temporary folder", e))?;
    let mut files = SCENES.to_vec();
    files.push(crate::simulate::examples::ASTRONAUT_GRAY);
    crate::simulate::examples::write_files(&files, dir.path())?;
    let loaded = SCENES
        .iter()
        .map(|(name, _)| {
            let mut loaded = LoadedScene::load(&dir.path().join(name))?;
            loaded.name = format!("examples/{name}");
            Ok(loaded)
        })
        .collect::<Result<_>>()?;
    Ok((dir, loaded))
}

/// Runs the benchmark on `scenes` (the built-in reference scenes when empty; a scene file's
/// relative paths resolve against its folder) and writes into `out`; prints each result as it
/// comes.
pub fn run(scenes: &[PathBuf], quick: bool, out: &Path) -> Result<Vec<study::SceneResult>> {
    let started = Instant::now();
    let machine = report::Machine::detect();
    let (_examples, loaded) = if scenes.is_empty() {
        let (dir, loaded) = reference_scenes()?;
        (Some(dir), loaded)
    } else {
        let loaded: Vec<LoadedScene> = scenes
            .iter()
            .map(|p| LoadedScene::load(p))
            .collect::<Result<_>>()?;
        (None, loaded)
    };
    let configs = study::configurations(quick);
    let mut results = Vec::new();
    for scene in &loaded {
        eprintln!("{}: {} configurations", scene.name, configs.len());
        let result = study::run_scene(scene, &configs, quick, &mut |row| {
            eprintln!(
                "  {:<28} psf {:>7.2} s  restore {:>7.2} s  RMSE {:.4} (interior) {:.4} (full)  SSIM {:.4}",
                row.label, row.psf_seconds, row.restore_seconds, row.rmse_interior, row.rmse_full, row.ssim
            );
        })?;
        results.push(result);
    }
    report::write(out, &results, &machine, quick)?;
    eprintln!(
        "wrote {} ({}, {}, {}, {}, {}) in {:.0} s",
        out.display(),
        report::PAGE,
        report::CSV,
        report::PSF_COST_CSV,
        report::JSON,
        report::PLOT,
        started.elapsed().as_secs_f64()
    );
    Ok(results)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The built-in scenes load from any working directory, with the image they blur.
    #[test]
    fn the_reference_scenes_are_built_in() {
        let (dir, scenes) = reference_scenes().unwrap();
        let names: Vec<&str> = scenes.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "examples/scenes/accuracy/natural.toml",
                "examples/scenes/accuracy/starfield.toml",
                "examples/scenes/accuracy/rotation.toml"
            ]
        );
        let natural = &scenes[0];
        let crate::simulate::scene::Source::Image { path } = &natural.scene.source else {
            panic!("the natural scene blurs an image")
        };
        let image = natural.resolve(path);
        assert!(
            image.starts_with(dir.path()) && image.exists(),
            "{}",
            image.display()
        );
    }
}
