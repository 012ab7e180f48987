//! The accuracy benchmark's outputs, all named `accuracy-vs-time.*` so that `svdeblur bench
//! accuracy --out docs` regenerates the committed page in place: `.md` (the page: how the run
//! was made, the machine, Table 2 beside the paper's, each sweep, the PSF cost and the presets),
//! `.csv` (one row per scene and configuration), `-psf-cost.csv`, `.json` (everything, with the
//! machine) and `.png` (interior RMSE against wall time, log scale, each scene's Pareto front).

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::study::{Group, Row, SceneResult};
use crate::charts::{Chart, Panel, Rgb, BLACK, BLUE, GREEN, ORANGE, RED};
use crate::io::image::{write_image, SampleDepth};
use crate::{Error, Result};

/// The machine a run was measured on.
#[derive(Debug, Clone, Serialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub memory_gib: f64,
    /// One-minute load average when the run started (other work skews the times).
    pub load_average: Option<f64>,
    pub crate_version: String,
    pub git_commit: String,
}

impl Machine {
    pub fn detect() -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cpu = cpuinfo
            .lines()
            .find(|l| l.starts_with("model name"))
            .and_then(|l| l.split(':').nth(1))
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|| "unknown".into());
        let meminfo = std::fs::read_to_string("/proc/meminfo").unwrap_or_default();
        let memory_kib: f64 = meminfo
            .lines()
            .find(|l| l.starts_with("MemTotal:"))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0);
        let load_average = std::fs::read_to_string("/proc/loadavg")
            .ok()
            .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()));
        Machine {
            cpu,
            cores: rayon::current_num_threads(),
            memory_gib: memory_kib / (1024.0 * 1024.0),
            load_average,
            crate_version: env!("CARGO_PKG_VERSION").into(),
            git_commit: env!("SVDEBLUR_GIT_COMMIT").into(),
        }
    }

    fn describe(&self) -> String {
        format!(
            "{} ({} threads), {:.0} GiB RAM, load average {} at the start; svdeblur {} ({})",
            self.cpu,
            self.cores,
            self.memory_gib,
            self.load_average
                .map_or("unknown".into(), |l| format!("{l:.2}")),
            self.crate_version,
            self.git_commit
        )
    }
}

fn io_error(path: &Path, e: impl Into<std::io::Error>) -> Error {
    Error::io(format!("writing {}", path.display()), e.into())
}

fn write_csv<T: Serialize>(path: &Path, rows: impl IntoIterator<Item = T>) -> Result<()> {
    let mut writer = csv::Writer::from_path(path).map_err(|e| io_error(path, e))?;
    for row in rows {
        writer.serialize(row).map_err(|e| io_error(path, e))?;
    }
    writer.flush().map_err(|e| io_error(path, e))
}

fn megabytes(bytes: f64) -> String {
    if bytes >= 1e9 {
        format!("{:.1} GB", bytes / 1e9)
    } else if bytes >= 1e6 {
        format!("{:.1} MB", bytes / 1e6)
    } else {
        format!("{:.0} kB", bytes / 1e3)
    }
}

fn seconds(s: f64) -> String {
    if s >= 3600.0 {
        format!("{:.1} h", s / 3600.0)
    } else if s >= 100.0 {
        format!("{:.0} s", s)
    } else {
        format!("{s:.2} s")
    }
}

/// The paper's Table 2 (0.25 MP, 2 s exposure, MATLAB on a 2012 PC): time, PSF memory, RMSE.
const PAPER_TABLE_2: [(&str, &str, &str, &str); 4] = [
    ("blurred image", "", "", "0.109"),
    ("every pixel + RL", "12 h", "625 MB", "0.055"),
    ("bilinear grid + RL", "15 s", "560 kB", "0.082"),
    ("bilinear grid + TV", "140 s", "560 kB", "0.044"),
];

/// `text` for a restoration, nothing for the blurred image (it has no cost).
fn restored_only(r: &Row, text: String) -> String {
    if r.method == "none" {
        String::new()
    } else {
        text
    }
}

fn table_header(out: &mut String, first: &str) {
    let _ = writeln!(
        out,
        "| {first} | grid (PSF error) | PSF | restoration | total | peak memory | PSF memory | RMSE interior | RMSE full | ratio to blurred | PSNR (dB) | SSIM | Pareto |"
    );
    let _ = writeln!(
        out,
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:-:|"
    );
}

fn table_row(out: &mut String, first: &str, r: &Row) {
    let _ = writeln!(
        out,
        "| {first} | {} | {} | {} | {} | {} | {} | {:.4} | {:.4} | {:.3} | {:.2} | {:.4} | {} |",
        match r.psf_error {
            Some(e) => format!("{g} x {g} ({e:.3})", g = r.grid),
            None => String::new(),
        },
        seconds(r.psf_seconds),
        seconds(r.restore_seconds),
        seconds(r.total_seconds),
        r.peak_memory_bytes
            .map_or("n/a".into(), |b| megabytes(b as f64)),
        restored_only(r, megabytes(r.psf_memory_bytes as f64)),
        r.rmse_interior,
        r.rmse_full,
        r.rmse_ratio,
        r.psnr_db,
        r.ssim,
        if r.pareto { "*" } else { "" }
    );
}

/// File names of the outputs.
pub const PAGE: &str = "accuracy-vs-time.md";
pub const CSV: &str = "accuracy-vs-time.csv";
pub const PSF_COST_CSV: &str = "accuracy-vs-time-psf-cost.csv";
pub const JSON: &str = "accuracy-vs-time.json";
pub const PLOT: &str = "accuracy-vs-time.png";

/// What the page says before the measurements.
const INTRO: &str = "# What accuracy costs in time

Generated by `svdeblur bench accuracy --out docs` (from the repository's root; about 3 minutes
on 2 cores, `--quick` about 1). Each reference scene of `examples/scenes/accuracy/` (a natural
image, a starfield and the natural image under a fast roll and zoom, 512 x 512, exact
warp-and-integrate blur with extents up to about 100 px, camera read noise 0.005 and PSD noise
0.001 V) is simulated once; every configuration then
computes its PSFs from the simulated PSD stream, as a user would, and restores. Times are
wall-clock seconds of one run (after an untimed warm-up restoration) split into the PSF stage (motion fit and PSF grid) and the
restoration (operator set-up and solver); peak memory is the process's resident peak during the
configuration (an upper bound: it includes heap the allocator kept from earlier configurations). RMSE, PSNR and SSIM are against the motionless truth (interior: 10 % of each side
cut), with restored values clamped to [0, 1] as an 8/16-bit output holds them. The truth is the
scene at exposure start, so the blurred image's RMSE includes the displacement of the whole
frame. `*` marks the scene's Pareto front: no faster configuration is more than 1 % more
accurate (a tolerance for the noise of one scene and one run). The quality
presets (`--quality fast|balanced|best`, the `quality` input of the service) are the rows of
their own table; a test checks that they lie on the natural scene's front of the committed run.
The \"grid (PSF error)\" column gives the grid used and its measured interpolation error (the
largest share of a PSF's weight misplaced between grid points); the \"PSF tolerance\" rows
choose the grid for that error, the \"Prior and per-pixel PSF\" rows run the hyper-Laplacian
prior and TV over every pixel's own PSF (`tv-pixel`; full run only).
The \"Sensor extensions\" rows run on variants of each scene that need one (README \"Sensor
extensions\"): 25 % background light on the PSDs, the last PSD replaced by a 3 x 3 PSD array of
the same area (against one of its tiles alone), a lens with 5 px of radial distortion at the
corners; each handled (compensated from the sum, aggregated by Eq. 21, PSFs through the lens
model) and ignored. They are scored against the variant's own truth and blurred image, are not
on the Pareto front or the plot, and their PSF time against the Table 2 TV row is what the
extension costs (`--quick` runs the handled rows only).

![Interior RMSE against time](accuracy-vs-time.png)

The numbers behind the tables: [`accuracy-vs-time.csv`](accuracy-vs-time.csv),
[`accuracy-vs-time-psf-cost.csv`](accuracy-vs-time-psf-cost.csv) and
[`accuracy-vs-time.json`](accuracy-vs-time.json).
";

/// The page: introduction, machine, Table 2 beside the paper's, each sweep, the PSF cost.
pub fn markdown(results: &[SceneResult], machine: &Machine, quick: bool) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{INTRO}");
    let _ = writeln!(out, "Machine: {}.", machine.describe());
    let _ = writeln!(
        out,
        "\n## Headline (as in the README)\n\n{}",
        headline(results)
    );
    let _ = writeln!(
        out,
        "This run: `svdeblur bench accuracy{}`.\n",
        if quick { " --quick" } else { "" }
    );
    for result in results {
        let _ = writeln!(
            out,
            "## Scene `{}`: {} x {}, blur extents up to {:.0} px\n",
            result.scene, result.frame[0], result.frame[1], result.max_blur_extent_px
        );
        let _ = writeln!(out, "### Table 2\n");
        let _ = writeln!(
            out,
            "| configuration | time | PSF memory | RMSE interior | RMSE full | PSNR (dB) | SSIM | paper: time | paper: PSF memory | paper: RMSE |"
        );
        let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
        for r in result.rows.iter().filter(|r| r.group == Group::Table2) {
            let paper = PAPER_TABLE_2
                .iter()
                .find(|p| p.0 == r.label)
                .copied()
                .unwrap_or(("", "", "", ""));
            let _ = writeln!(
                out,
                "| {} | {} | {} | {:.4} | {:.4} | {:.2} | {:.4} | {} | {} | {} |",
                r.label,
                restored_only(r, seconds(r.total_seconds)),
                restored_only(r, megabytes(r.psf_memory_bytes as f64)),
                r.rmse_interior,
                r.rmse_full,
                r.psnr_db,
                r.ssim,
                paper.1,
                paper.2,
                paper.3
            );
        }
        let _ = writeln!(out);
        for group in Group::SWEEPS.into_iter().chain([Group::Presets]) {
            if !result.rows.iter().any(|r| r.group == group) {
                continue;
            }
            let _ = writeln!(out, "### {}\n", group.title());
            table_header(&mut out, "configuration");
            for r in result.rows.iter().filter(|r| r.group == group) {
                table_row(&mut out, &r.label, r);
            }
            let _ = writeln!(out);
        }
    }
    let _ = writeln!(out, "## PSF for every pixel against the grid\n");
    let _ = writeln!(
        out,
        "| scene | kernel | dwell points | every pixel: time | every pixel: dense memory | 15 x 15 grid: time | grid memory |"
    );
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|");
    for result in results {
        let c = &result.psf_cost;
        let _ = writeln!(
            out,
            "| {} | {} x {} | {} | {}{} | {} | {} | {} |",
            c.scene,
            c.kernel,
            c.kernel,
            c.dwell_points,
            seconds(c.every_pixel_seconds),
            if c.sampled_pixels < c.pixels {
                format!(" (from {} of {} pixels)", c.sampled_pixels, c.pixels)
            } else {
                String::new()
            },
            megabytes(c.every_pixel_bytes as f64),
            seconds(c.grid_seconds),
            megabytes(c.grid_bytes as f64)
        );
    }
    out
}

/// The README's headline: per scene, the Table 2 rows and the presets, with time, interior
/// RMSE, SSIM and whether each is on the front.
pub fn headline(results: &[SceneResult]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| scene | configuration | time | peak memory | RMSE interior | SSIM | Pareto |"
    );
    let _ = writeln!(out, "|---|---|---:|---:|---:|---:|:-:|");
    for result in results {
        for r in result
            .rows
            .iter()
            .filter(|r| matches!(r.group, Group::Table2 | Group::Presets))
        {
            let _ = writeln!(
                out,
                "| {} | {} | {} | {} | {:.4} | {:.3} | {} |",
                result.scene,
                r.label,
                restored_only(r, seconds(r.total_seconds)),
                restored_only(
                    r,
                    r.peak_memory_bytes
                        .map_or("n/a".into(), |b| megabytes(b as f64))
                ),
                r.rmse_interior,
                r.ssim,
                if r.pareto { "*" } else { "" }
            );
        }
    }
    out
}

/// Colour of a configuration group in the plot.
fn colour(group: Group) -> Rgb {
    match group {
        Group::Table2 => RED,
        Group::Grid => BLUE,
        Group::Tolerance => [0, 128, 128],
        Group::Prior => [227, 119, 194],
        Group::Iterations => ORANGE,
        Group::Lambda => GREEN,
        Group::Solver => [23, 190, 207],
        Group::Composition | Group::Model => [148, 103, 189],
        Group::Presets => [140, 86, 75],
        Group::Sensors => [127, 127, 127],
    }
}

/// One panel per scene: interior RMSE against log10 of the total time, one cross per
/// configuration coloured by group, the blurred image's RMSE as a gray line and the Pareto
/// front joined in black.
pub fn plot(results: &[SceneResult]) -> Chart {
    let panel_w = 520.0;
    let mut chart = Chart::new(80 + results.len().max(1) * 600, 600);
    for (i, result) in results.iter().enumerate() {
        // The sensor-extension rows are on variants of the scene, not on this panel.
        let restored: Vec<&Row> = result
            .rows
            .iter()
            .filter(|r| r.method != "none" && r.group != Group::Sensors)
            .collect();
        let blurred = result.rows.iter().find(|r| r.method == "none");
        let times: Vec<f64> = restored
            .iter()
            .map(|r| r.total_seconds.max(1e-3).log10())
            .collect();
        let (t0, t1) = times
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &t| {
                (a.min(t), b.max(t))
            });
        let top = restored
            .iter()
            .map(|r| r.rmse_interior)
            .chain(blurred.map(|b| b.rmse_interior))
            .fold(0.0, f64::max);
        let left = 90.0 + i as f64 * 600.0;
        let panel = Panel {
            left,
            top: 90.0,
            right: left + panel_w - 40.0,
            bottom: 520.0,
            x: [(t0 - 0.2).floor(), (t1 + 0.2).ceil()],
            y: [0.0, top * 1.1 + 1e-6],
        };
        panel.axes(
            &mut chart,
            &format!("{}: RMSE AGAINST TIME", result.scene.to_uppercase()),
            "LOG10 OF TOTAL TIME (S)",
            "RMSE (INTERIOR)",
        );
        if let Some(b) = blurred {
            panel.polyline(
                &mut chart,
                &[[panel.x[0], b.rmse_interior], [panel.x[1], b.rmse_interior]],
                [150, 150, 150],
                1,
            );
        }
        let mut front: Vec<[f64; 2]> = Vec::new();
        for (r, &t) in restored.iter().zip(&times) {
            let p = panel.map([t, r.rmse_interior]);
            let c = colour(r.group);
            chart.line([p[0] - 4.0, p[1] - 4.0], [p[0] + 4.0, p[1] + 4.0], c, 2);
            chart.line([p[0] - 4.0, p[1] + 4.0], [p[0] + 4.0, p[1] - 4.0], c, 2);
            if r.pareto {
                front.push([t, r.rmse_interior]);
            }
        }
        front.sort_by(|a, b| a[0].total_cmp(&b[0]));
        panel.polyline(&mut chart, &front, BLACK, 2);
        panel.legend(
            &mut chart,
            &[
                ("TABLE 2", colour(Group::Table2)),
                ("GRID", colour(Group::Grid)),
                ("ITERATIONS", colour(Group::Iterations)),
                ("LAMBDA", colour(Group::Lambda)),
                ("TV SOLVER", colour(Group::Solver)),
                ("COMPOSITION, MODEL", colour(Group::Model)),
                ("PRESETS", colour(Group::Presets)),
                ("PARETO FRONT", BLACK),
                ("BLURRED", [150, 150, 150]),
            ],
        );
    }
    chart
}

/// Writes the page and its data files into `dir`.
pub fn write(dir: &Path, results: &[SceneResult], machine: &Machine, quick: bool) -> Result<()> {
    std::fs::create_dir_all(dir)
        .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
    write_csv(&dir.join(CSV), results.iter().flat_map(|r| &r.rows))?;
    write_csv(&dir.join(PSF_COST_CSV), results.iter().map(|r| &r.psf_cost))?;
    let page = dir.join(PAGE);
    std::fs::write(&page, markdown(results, machine, quick)).map_err(|e| io_error(&page, e))?;
    let json = dir.join(JSON);
    let doc = serde_json::json!({ "machine": machine, "quick": quick, "scenes": results });
    std::fs::write(
        &json,
        serde_json::to_string_pretty(&doc).expect("results serialise"),
    )
    .map_err(|e| io_error(&json, e))?;
    write_image(
        &plot(results).into_image(),
        &dir.join(PLOT),
        SampleDepth::U8,
    )?;
    Ok(())
}
