//! `svdeblur bench accuracy`: what accuracy costs in time (the paper's section 8). Simulates the
//! reference scenes of `examples/scenes/accuracy/` (a natural image and a starfield, exact
//! warp-and-integrate blur up to about 100 px, read noise and PSD noise), restores each with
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

/// The reference scenes, relative to the repository's root (the working directory).
pub const SCENES: [&str; 2] = [
    "examples/scenes/accuracy/natural.toml",
    "examples/scenes/accuracy/starfield.toml",
];

/// Runs the benchmark on `scenes` (the reference scenes when empty) and writes into `out`;
/// prints each result as it comes.
pub fn run(scenes: &[PathBuf], quick: bool, out: &Path) -> Result<Vec<study::SceneResult>> {
    let started = Instant::now();
    let machine = report::Machine::detect();
    let paths: Vec<PathBuf> = if scenes.is_empty() {
        SCENES.iter().map(PathBuf::from).collect()
    } else {
        scenes.to_vec()
    };
    let loaded: Vec<LoadedScene> = paths
        .iter()
        .map(|p| LoadedScene::load(p))
        .collect::<Result<_>>()?;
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
