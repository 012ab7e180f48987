//! The accuracy benchmark's outputs, all named `accuracy-vs-time.*` so that `svdeblur bench
//! accuracy --out docs` regenerates the committed page in place: `.md` (the page: how the run
//! was made, the machine, Table 2 beside the paper's, each sweep, the PSF cost and the presets),
//! `.csv` (one row per scene and configuration), `-psf-cost.csv`, `.json` (everything, with the
//! machine) and `.png` (interior RMSE against wall time in seconds on a log axis, the Table 2
//! rows and presets labelled, each scene's Pareto front); [`replot`] re-draws the `.png` from a
//! committed `.json` without running anything.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::study::{Group, Row, SceneResult};
use plotters::prelude::*;

use crate::charts::{
    self, Canvas, Entry, Figure, Layout, Mark, Rect, BLUE, GRAY, GREEN, INK, ORANGE, RED,
};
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

/// Colour and marker of a configuration group in the plot.
fn style(group: Group) -> (RGBColor, Mark) {
    let colour = match group {
        Group::Table2 => RED,
        Group::Grid => BLUE,
        Group::Tolerance => RGBColor(0, 128, 128),
        Group::Prior => RGBColor(227, 119, 194),
        Group::Iterations => ORANGE,
        Group::Lambda => GREEN,
        Group::Solver => RGBColor(23, 190, 207),
        Group::Composition | Group::Model => RGBColor(148, 103, 189),
        Group::Presets => RGBColor(140, 86, 75),
        Group::Sensors => GRAY,
    };
    let mark = match group {
        Group::Table2 => Mark::Circle,
        Group::Presets => Mark::Diamond,
        _ => Mark::Cross,
    };
    (colour, mark)
}

/// The name a group has in the legend.
fn legend_name(group: Group) -> &'static str {
    match group {
        Group::Table2 => "Table 2 rows",
        Group::Grid => "grid size G",
        Group::Tolerance => "PSF tolerance",
        Group::Prior => "prior, per-pixel PSF",
        Group::Iterations => "iterations",
        Group::Lambda => "TV weight lambda",
        Group::Solver => "TV solver",
        Group::Composition | Group::Model => "composition, motion model",
        Group::Presets => "quality presets",
        Group::Sensors => "sensor extensions",
    }
}

/// Seconds as an axis label: `0.5 s`, `2 s`, `20 s`.
fn tick_seconds(v: f64) -> String {
    format!("{} s", charts::number(v))
}

/// Interior RMSE against total time, one panel per scene: time on a log axis in seconds, one
/// marker per configuration coloured by group, each Table 2 row and preset labelled at its point
/// (configurations at the same point share a label), the blurred image's RMSE as a gray line
/// and the Pareto front joined in black; one legend to the right of the panels.
pub fn plot(results: &[SceneResult]) -> Result<Figure> {
    const PANEL_W: u32 = 660;
    const LEGEND_W: u32 = 300;
    const HEIGHT: u32 = 640;
    let panels = results.len().max(1) as u32;
    let mut canvas = Canvas::new(PANEL_W * panels + LEGEND_W, HEIGHT);
    let mut layout = Layout::default();
    let fail = charts::failed(PLOT);
    {
        let root = canvas.area();
        let (charts_area, _) = root.split_horizontally(PANEL_W * panels);
        let cells = charts_area.split_evenly((1, panels as usize));
        let mut groups: Vec<Group> = Vec::new();
        for (i, (result, cell)) in results.iter().zip(&cells).enumerate() {
            // The sensor-extension rows are on variants of the scene, not on this panel.
            let restored: Vec<&Row> = result
                .rows
                .iter()
                .filter(|r| r.method != "none" && r.group != Group::Sensors)
                .collect();
            for r in &restored {
                if !groups.contains(&r.group) {
                    groups.push(r.group);
                }
            }
            let blurred = result.rows.iter().find(|r| r.method == "none");
            let (t0, t1) = restored
                .iter()
                .map(|r| r.total_seconds.max(1e-3))
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), t| {
                    (a.min(t), b.max(t))
                });
            let (t0, t1) = if t0.is_finite() {
                (t0 / 1.6, t1 * 1.6)
            } else {
                (0.1, 10.0)
            };
            let top = restored
                .iter()
                .map(|r| r.rmse_interior)
                .chain(blurred.map(|b| b.rmse_interior))
                .fold(0.0, f64::max)
                * 1.08
                + 1e-6;
            let ticks = charts::log_ticks(t0, t1);
            let mut chart = ChartBuilder::on(cell)
                .caption(
                    format!("{} scene: interior RMSE against time", result.scene),
                    charts::font(21.0),
                )
                .margin(14)
                .x_label_area_size(56)
                .y_label_area_size(72)
                .build_cartesian_2d(
                    (t0..t1).log_scale().with_key_points(ticks.clone()),
                    0.0..top,
                )
                .map_err(&fail)?;
            chart
                .configure_mesh()
                .bold_line_style(RGBColor(228, 228, 228))
                .light_line_style(WHITE)
                .axis_style(INK)
                .label_style(charts::font(14.0))
                .axis_desc_style(charts::font(16.0))
                .x_label_formatter(&|v| tick_seconds(*v))
                .y_label_formatter(&|v| charts::number(*v))
                .x_desc("total time of PSFs and restoration (s, log scale)")
                .y_desc("interior RMSE (intensity, full scale 1)")
                .draw()
                .map_err(&fail)?;
            let plot_rect = Rect::of_area(chart.plotting_area());
            layout.plots.push(plot_rect);
            layout.x_ticks.push(
                ticks
                    .iter()
                    .map(|&v| (v, chart.backend_coord(&(v, 0.0)).0))
                    .collect(),
            );
            if let Some(b) = blurred {
                chart
                    .draw_series(LineSeries::new(
                        [(t0, b.rmse_interior), (t1, b.rmse_interior)],
                        GRAY.stroke_width(2),
                    ))
                    .map_err(&fail)?;
            }
            let mut front: Vec<(f64, f64)> = restored
                .iter()
                .filter(|r| r.pareto)
                .map(|r| (r.total_seconds.max(1e-3), r.rmse_interior))
                .collect();
            front.sort_by(|a, b| a.0.total_cmp(&b.0));
            chart
                .draw_series(LineSeries::new(front, INK.stroke_width(2)))
                .map_err(&fail)?;
            // Markers on the root, in canvas pixels: the labelled groups last, on top.
            let mut ordered = restored.clone();
            ordered.sort_by_key(|r| matches!(r.group, Group::Table2 | Group::Presets));
            let mut taken: Vec<Rect> = Vec::new();
            let mut labelled: Vec<((i32, i32), Vec<String>)> = Vec::new();
            for r in &ordered {
                let p = chart.backend_coord(&(r.total_seconds.max(1e-3), r.rmse_interior));
                let (colour, m) = style(r.group);
                charts::mark(&root, m, p, 5, &colour)?;
                taken.push(Rect::new(p.0 - 6, p.1 - 6, 13, 13));
                layout.points.push((i, r.label.clone(), p));
                if matches!(r.group, Group::Table2 | Group::Presets) {
                    let name = r.label.clone();
                    match labelled
                        .iter_mut()
                        .find(|(q, _)| (q.0 - p.0).abs() <= 3 && (q.1 - p.1).abs() <= 3)
                    {
                        Some((_, names)) => names.push(name),
                        None => labelled.push((p, vec![name])),
                    }
                }
            }
            let bounds = plot_rect.grown(-2);
            if let Some(b) = blurred {
                let p = chart.backend_coord(&(t1, b.rmse_interior));
                let text = format!("blurred image {:.3}", b.rmse_interior);
                let probe = charts::text_box(&root, &text, 14.0, (0, 0))?;
                let at = (p.0 - probe.x1 - 6, p.1 + 4 - probe.y0);
                let drawn = charts::text(&root, &text, 14.0, &INK, at)?;
                taken.push(drawn);
                layout.texts.push((text, drawn));
            }
            for (p, names) in labelled {
                let text = names.join(" = ");
                let drawn = charts::label_point(&root, p, &text, 14.0, bounds, &mut taken)?;
                layout.texts.push((text, drawn));
            }
        }
        let mut entries: Vec<Entry> = Group::SWEEPS
            .into_iter()
            .chain([Group::Table2, Group::Presets])
            .filter(|g| groups.contains(g))
            .fold(Vec::new(), |mut out: Vec<Entry>, g| {
                let (colour, mark) = style(g);
                if !out.iter().any(|e| e.label == legend_name(g)) {
                    out.push(Entry {
                        label: legend_name(g).into(),
                        colour,
                        mark,
                    });
                }
                out
            });
        entries.push(Entry {
            label: "Pareto front".into(),
            colour: INK,
            mark: Mark::Line,
        });
        entries.push(Entry {
            label: "blurred image".into(),
            colour: GRAY,
            mark: Mark::Line,
        });
        let x = (PANEL_W * panels) as i32 + 8;
        charts::legend(&root, (x, 70), "configurations", &entries, &mut layout)?;
    }
    Ok(Figure {
        image: canvas.into_image(),
        layout,
    })
}

/// Re-draws `dir/accuracy-vs-time.png` from `dir/accuracy-vs-time.json` (a run's results),
/// leaving every other file as it is.
pub fn replot(dir: &Path) -> Result<()> {
    let json = dir.join(JSON);
    let text = std::fs::read_to_string(&json)
        .map_err(|e| Error::io(format!("reading {}", json.display()), e))?;
    let doc: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::input(json.display().to_string(), "JSON", e.to_string()))?;
    let results: Vec<SceneResult> = serde_json::from_value(doc["scenes"].clone())
        .map_err(|e| Error::input(json.display().to_string(), "scenes", e.to_string()))?;
    write_image(&plot(&results)?.image, &dir.join(PLOT), SampleDepth::U8).map(|_| ())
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
    write_image(&plot(results)?.image, &dir.join(PLOT), SampleDepth::U8).map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::charts::tests::dark_pixels;

    fn committed() -> Vec<SceneResult> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("docs")
            .join(JSON);
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        serde_json::from_value(doc["scenes"].clone()).unwrap()
    }

    #[test]
    fn time_is_a_log_axis_in_seconds() {
        let results = committed();
        let figure = plot(&results).unwrap();
        assert_eq!(figure.layout.x_ticks.len(), results.len());
        for ticks in &figure.layout.x_ticks {
            let px = |v: f64| {
                ticks
                    .iter()
                    .find(|t| (t.0 - v).abs() < 1e-9)
                    .unwrap_or_else(|| panic!("no tick at {v} s in {ticks:?}"))
                    .1 as f64
            };
            // Pixels per decade from the widest pair of ticks (a scene whose times stay below
            // 10 s has no tick there); every tick then sits at its logarithm.
            let (lo, hi) = (ticks[0].0, ticks[ticks.len() - 1].0);
            let decade = (px(hi) - px(lo)) / (hi / lo).log10();
            assert!(decade > 100.0, "{ticks:?}");
            for &(v, _) in ticks.iter() {
                let expected = px(1.0) + v.log10() * decade;
                assert!(
                    (px(v) - expected).abs() <= 1.5,
                    "{v} s at {} not {expected}",
                    px(v)
                );
            }
            assert!((px(1.0) - px(0.5) - 2f64.log10() * decade).abs() <= 1.5);
        }
        assert_eq!(tick_seconds(0.5), "0.5 s");
        assert_eq!(tick_seconds(10.0), "10 s");
        // The tick labels and the axis descriptions are drawn under and left of each panel.
        for plot in &figure.layout.plots {
            let under = Rect::new(plot.x0, plot.y1 + 4, plot.x1 - plot.x0, 50);
            let left = Rect::new(plot.x0 - 70, plot.y0, 66, plot.y1 - plot.y0);
            assert!(dark_pixels(&figure.image, &under, 0.5) > 200, "{under:?}");
            assert!(dark_pixels(&figure.image, &left, 0.5) > 200, "{left:?}");
        }
    }

    #[test]
    fn table_2_rows_and_presets_are_labelled_and_the_legend_is_clear_of_the_data() {
        let results = committed();
        let figure = plot(&results).unwrap();
        let layout = &figure.layout;
        assert_eq!(
            (figure.image.width, figure.image.height),
            (660 * results.len() + 300, 640)
        );
        assert_eq!(layout.legends.len(), 1);
        let legend = layout.legends[0];
        for plot in &layout.plots {
            assert!(!legend.overlaps(plot), "{legend:?} over {plot:?}");
        }
        for (panel, name, p) in &layout.points {
            assert!(layout.plots[*panel].contains(*p), "{name} at {p:?}");
            assert!(!legend.grown(6).contains(*p), "{name} under the legend");
        }
        let mut labels = Vec::new();
        for (panel, result) in results.iter().enumerate() {
            for r in result
                .rows
                .iter()
                .filter(|r| matches!(r.group, Group::Table2 | Group::Presets))
            {
                let wanted = if r.method == "none" {
                    "blurred image ".to_string()
                } else {
                    r.label.clone()
                };
                let (text, rect) = layout
                    .texts
                    .iter()
                    .find(|(t, rect)| {
                        t.split(" = ").any(|part| part.starts_with(&wanted))
                            && rect.inside(&layout.plots[panel])
                    })
                    .unwrap_or_else(|| panic!("{}: no label '{wanted}'", result.scene));
                assert!(
                    dark_pixels(&figure.image, rect, 0.5) > 20,
                    "'{text}' not drawn"
                );
                labels.push(*rect);
            }
        }
        labels.dedup();
        for (i, a) in labels.iter().enumerate() {
            for b in &labels[i + 1..] {
                assert!(a == b || !a.overlaps(b), "labels {a:?} and {b:?} overlap");
            }
        }
        // The legend's entries are drawn inside its box.
        for name in ["Table 2 rows", "quality presets", "Pareto front"] {
            let (_, rect) = layout.texts.iter().find(|(t, _)| t == name).unwrap();
            assert!(rect.inside(&legend) && dark_pixels(&figure.image, rect, 0.5) > 20);
        }
    }
}
