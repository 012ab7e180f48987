//! The tracking study of the paper's Fig. 4 and 5: a focused spot moves over one PSD of the
//! prototype's size (4 mm, about 450 x 450 image pixels) while a uniform background adds to
//! the light on the sensor. The reading is the centroid of spot plus background (the simulator's
//! own sensor model, `effects::sensor_centroid`), so it is pulled toward the sensor centre by
//! the factor `1 / (1 + f)`, `f` the background power on the active area over the spot power.
//! Fig. 4: tracking error against `f` from 0 to 30 % (the paper goes to 10 %), uncompensated
//! and compensated from the sum output (`sensor::background`, the pipeline's own functions,
//! with the sum of the spot alone as the calibration records it); Fig. 5: the skewed paths. Both
//! are drawn into `tracking_study.png` with their units and their legends beside the axes.
//! The PSD outputs carry the prototype's noise (0.15 um on each position output, 0.1 % of the
//! spot's sum on the sum output; seeded), which is what limits the compensated curve.

use std::fmt::Write as _;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::effects::{gaussian_noise, sensor_centroid, SensorSpot};
use super::scene::gaussian_flux;
use plotters::prelude::*;

use crate::charts::{
    self, Canvas, Entry, Figure, Layout, Mark, Rect, BLUE, GREEN, INK, ORANGE, RED,
};
use crate::io::image::{self, SampleDepth};
use crate::sensor::background::{background_sum, compensate_sample};
use crate::{Error, Result};

/// Sensor side in micrometres (prototype: 4 mm x 4 mm).
const SIDE_UM: f64 = 4000.0;
/// Sensor side in image pixels (prototype: more than 200,000 pixels per sensor).
const SIDE_PX: f64 = 450.0;
/// Width of the focused LED spot on the sensor, pixels.
const SPOT_SIGMA_PX: f64 = 3.0;
/// Samples of the path (one second at 1 kHz).
const SAMPLES: usize = 1000;
/// Position noise of the prototype (100-200 nm), micrometres per axis.
const POSITION_NOISE_UM: f64 = 0.15;
/// Sum output of the spot alone, volts, and its noise.
const SPOT_SUM_V: f64 = 4.0;
const SUM_NOISE_V: f64 = 0.004;
/// Seed of the noise.
const SEED: u64 = 45;
/// Levels of Fig. 4, in percent of the spot power: the paper's 0-10 % in 0.5 % steps, then
/// to 30 % in 1 % steps.
fn levels_pct() -> Vec<f64> {
    (0..=20)
        .map(|i| i as f64 * 0.5)
        .chain((11..=30).map(f64::from))
        .collect()
}
/// Levels whose paths Fig. 5 shows, percent; the last is also shown compensated.
const PATH_LEVELS_PCT: [f64; 3] = [0.0, 10.0, 30.0];

/// One row of Fig. 4.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct LevelResult {
    pub background_pct: f64,
    pub rms_error_um: f64,
    pub max_error_um: f64,
    /// Mean of |reading| / |true position| (1 = no skew).
    pub mean_scale: f64,
    /// The centroid formula's prediction of that ratio, `1 / (1 + f)`.
    pub predicted_scale: f64,
    /// After compensation from the sum.
    pub rms_error_compensated_um: f64,
    pub max_error_compensated_um: f64,
    /// The background the sum shows, percent of the spot power.
    pub estimated_pct: f64,
}

/// The study's results.
#[derive(Debug, Clone)]
pub struct TrackingStudy {
    pub levels: Vec<LevelResult>,
    /// True path, micrometres from the sensor centre.
    pub truth_um: Vec<[f64; 2]>,
    /// Measured paths at [`PATH_LEVELS_PCT`], then the last one compensated (its label).
    pub paths_um: Vec<(String, Vec<[f64; 2]>)>,
}

/// The spot's true path: a two-axis platform vibration over a large part of the sensor.
fn true_path_px() -> Vec<[f64; 2]> {
    use std::f64::consts::TAU;
    (0..SAMPLES)
        .map(|j| {
            let t = j as f64 / SAMPLES as f64;
            [
                0.30 * SIDE_PX * (TAU * 3.0 * t).sin(),
                0.25 * SIDE_PX * (TAU * 2.0 * t + 1.0).sin(),
            ]
        })
        .collect()
}

/// The readings along `path` with background `fraction` of the spot power: positions (pixels)
/// and sums (volts), with the PSD's noise.
fn readings(path: &[[f64; 2]], fraction: f64) -> (Vec<[f64; 2]>, Vec<f64>) {
    let flux = gaussian_flux(1.0, SPOT_SIGMA_PX);
    let level = fraction * flux / (SIDE_PX * SIDE_PX);
    let (mut xs, mut ys, mut sums) = (Vec::new(), Vec::new(), Vec::new());
    for &pos in path {
        let spot = SensorSpot {
            pos,
            flux,
            sigma: SPOT_SIGMA_PX,
            clipped: true,
        };
        let (mass, c) = sensor_centroid(&[spot], SIDE_PX / 2.0, level);
        xs.push(c[0]);
        ys.push(c[1]);
        sums.push(SPOT_SUM_V * mass / flux);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let sigma_px = POSITION_NOISE_UM * SIDE_PX / SIDE_UM;
    gaussian_noise(&mut xs, sigma_px, &mut rng);
    gaussian_noise(&mut ys, sigma_px, &mut rng);
    gaussian_noise(&mut sums, SUM_NOISE_V, &mut rng);
    (xs.into_iter().zip(ys).map(|(x, y)| [x, y]).collect(), sums)
}

/// The readings compensated from the sum, and the background fraction the sum shows.
fn compensated(read: &[[f64; 2]], sums: &[f64]) -> (Vec<[f64; 2]>, f64) {
    let (b, _) = background_sum(&mut sums.to_vec(), SPOT_SUM_V).expect("samples");
    let out = read
        .iter()
        .zip(sums)
        .map(|(r, &s)| compensate_sample(r[0], r[1], s, b).expect("the spot stays on the sensor"))
        .collect();
    (out, b / SPOT_SUM_V)
}

fn errors_um(read: &[[f64; 2]], truth: &[[f64; 2]]) -> (f64, f64) {
    let um = SIDE_UM / SIDE_PX;
    let e: Vec<f64> = read
        .iter()
        .zip(truth)
        .map(|(r, p)| (r[0] - p[0]).hypot(r[1] - p[1]) * um)
        .collect();
    (
        (e.iter().map(|e| e * e).sum::<f64>() / e.len() as f64).sqrt(),
        e.iter().copied().fold(0.0, f64::max),
    )
}

/// Runs the study.
pub fn tracking_study() -> TrackingStudy {
    let um = SIDE_UM / SIDE_PX;
    let to_um = |p: &[f64; 2]| [p[0] * um, p[1] * um];
    let truth = true_path_px();
    let levels = levels_pct()
        .into_iter()
        .map(|pct| {
            let f = pct / 100.0;
            let (read, sums) = readings(&truth, f);
            let (rms, max) = errors_um(&read, &truth);
            let (fixed, estimated) = compensated(&read, &sums);
            let (rms_c, max_c) = errors_um(&fixed, &truth);
            let scale = read
                .iter()
                .zip(&truth)
                .map(|(r, p)| r[0].hypot(r[1]) / p[0].hypot(p[1]).max(1e-12))
                .sum::<f64>()
                / SAMPLES as f64;
            LevelResult {
                background_pct: pct,
                rms_error_um: rms,
                max_error_um: max,
                mean_scale: scale,
                predicted_scale: 1.0 / (1.0 + f),
                rms_error_compensated_um: rms_c,
                max_error_compensated_um: max_c,
                estimated_pct: 100.0 * estimated,
            }
        })
        .collect();
    let mut paths_um: Vec<(String, Vec<[f64; 2]>)> = PATH_LEVELS_PCT
        .iter()
        .map(|&pct| {
            let (read, _) = readings(&truth, pct / 100.0);
            (format!("{pct}pct"), read.iter().map(to_um).collect())
        })
        .collect();
    let last = PATH_LEVELS_PCT[PATH_LEVELS_PCT.len() - 1];
    let (read, sums) = readings(&truth, last / 100.0);
    paths_um.push((
        format!("{last}pct_compensated"),
        compensated(&read, &sums).0.iter().map(to_um).collect(),
    ));
    TrackingStudy {
        levels,
        truth_um: truth.iter().map(to_um).collect(),
        paths_um,
    }
}

impl TrackingStudy {
    /// `tracking_study.csv` (Fig. 4).
    pub fn levels_csv(&self) -> String {
        let mut s = String::from(
            "background_pct,rms_error_um,max_error_um,mean_scale,predicted_scale,rms_error_compensated_um,max_error_compensated_um,estimated_pct\n",
        );
        for r in &self.levels {
            let _ = writeln!(
                s,
                "{},{:.6},{:.6},{:.8},{:.8},{:.6},{:.6},{:.4}",
                r.background_pct,
                r.rms_error_um,
                r.max_error_um,
                r.mean_scale,
                r.predicted_scale,
                r.rms_error_compensated_um,
                r.max_error_compensated_um,
                r.estimated_pct
            );
        }
        s
    }

    /// `tracking_paths.csv` (Fig. 5): the true path and the readings at each level shown.
    pub fn paths_csv(&self) -> String {
        let mut s = String::from("sample,true_x_um,true_y_um");
        for (label, _) in &self.paths_um {
            let _ = write!(s, ",x_{label}_um,y_{label}_um");
        }
        s.push('\n');
        for (j, p) in self.truth_um.iter().enumerate() {
            let _ = write!(s, "{j},{:.4},{:.4}", p[0], p[1]);
            for (_, path) in &self.paths_um {
                let _ = write!(s, ",{:.4},{:.4}", path[j][0], path[j][1]);
            }
            s.push('\n');
        }
        s
    }

    /// Both figures side by side, each with its legend to its right: Fig. 4 the tracking
    /// error (µm, log axis) against the background, Fig. 5 the paths on the sensor (µm, the
    /// frame is the sensor's edge).
    pub fn plot(&self) -> Result<Figure> {
        const CELL_W: u32 = 820;
        const CHART_W: u32 = 570;
        const HEIGHT: u32 = 620;
        let fail = charts::failed("tracking_study.png");
        let mut canvas = Canvas::new(2 * CELL_W, HEIGHT);
        let mut layout = Layout::default();
        {
            let root = canvas.area();
            let (left, right) = root.split_horizontally(CELL_W);
            let (fig4_area, _) = left.split_horizontally(CHART_W);
            let (fig5_area, _) = right.split_horizontally(CHART_W);

            let max_err = self
                .levels
                .iter()
                .map(|r| r.max_error_um)
                .fold(1.0, f64::max);
            let min_err = self
                .levels
                .iter()
                .map(|r| r.rms_error_compensated_um.min(r.rms_error_um))
                .fold(max_err, f64::min)
                .max(1e-3);
            let (e0, e1) = (min_err / 2.0, max_err * 2.0);
            let top_pct = self.levels.last().map_or(10.0, |r| r.background_pct);
            let mut fig4 = ChartBuilder::on(&fig4_area)
                .caption(
                    "Fig. 4: tracking error against background",
                    charts::font(21.0),
                )
                .margin(14)
                .x_label_area_size(56)
                .y_label_area_size(72)
                .build_cartesian_2d(
                    0.0..top_pct,
                    (e0..e1)
                        .log_scale()
                        .with_key_points(charts::log_ticks(e0, e1)),
                )
                .map_err(&fail)?;
            fig4.configure_mesh()
                .bold_line_style(RGBColor(228, 228, 228))
                .light_line_style(WHITE)
                .axis_style(INK)
                .label_style(charts::font(14.0))
                .axis_desc_style(charts::font(16.0))
                .x_label_formatter(&|v| charts::number(*v))
                .y_label_formatter(&|v| charts::number(*v))
                .x_desc("background light on the PSD (% of the spot's power)")
                .y_desc("tracking error (µm, log scale)")
                .draw()
                .map_err(&fail)?;
            layout.plots.push(Rect::of_area(fig4.plotting_area()));
            layout.x_ticks.push(Vec::new());
            let series = |f: fn(&LevelResult) -> f64| -> Vec<(f64, f64)> {
                self.levels
                    .iter()
                    .map(|r| (r.background_pct, f(r).max(e0)))
                    .collect()
            };
            // A curve: its name, what it plots, its colour.
            type Curve = (&'static str, fn(&LevelResult) -> f64, RGBColor);
            let lines: [Curve; 4] = [
                ("maximum, uncompensated", |r| r.max_error_um, RED),
                ("RMS, uncompensated", |r| r.rms_error_um, BLUE),
                (
                    "maximum, compensated",
                    |r| r.max_error_compensated_um,
                    ORANGE,
                ),
                ("RMS, compensated", |r| r.rms_error_compensated_um, GREEN),
            ];
            for (_, f, c) in &lines {
                fig4.draw_series(LineSeries::new(series(*f), c.stroke_width(2)))
                    .map_err(&fail)?;
            }
            let entries: Vec<Entry> = lines
                .iter()
                .map(|(name, _, c)| Entry {
                    label: (*name).into(),
                    colour: *c,
                    mark: Mark::Line,
                })
                .collect();
            charts::legend(
                &root,
                (CHART_W as i32 + 4, 70),
                "tracking error",
                &entries,
                &mut layout,
            )?;

            let half = SIDE_UM / 2.0;
            let mut fig5 = ChartBuilder::on(&fig5_area)
                .caption("Fig. 5: paths skewed to the centre", charts::font(21.0))
                .margin(14)
                .x_label_area_size(56)
                .y_label_area_size(72)
                .build_cartesian_2d(-half..half, -half..half)
                .map_err(&fail)?;
            fig5.configure_mesh()
                .bold_line_style(RGBColor(228, 228, 228))
                .light_line_style(WHITE)
                .axis_style(INK)
                .label_style(charts::font(14.0))
                .axis_desc_style(charts::font(16.0))
                .x_label_formatter(&|v| charts::number(*v))
                .y_label_formatter(&|v| charts::number(*v))
                .x_desc("x on the sensor (µm; the frame is its edge)")
                .y_desc("y on the sensor (µm)")
                .draw()
                .map_err(&fail)?;
            layout.plots.push(Rect::of_area(fig5.plotting_area()));
            layout.x_ticks.push(Vec::new());
            // The true path wide and light, so the compensated reading shows lying on it.
            let styles = [
                (RGBColor(185, 185, 185), 6),
                (ORANGE, 2),
                (RED, 2),
                (GREEN, 2),
            ];
            let mut entries = Vec::new();
            for ((label, path), (c, width)) in self.paths_um.iter().zip(styles) {
                fig5.draw_series(LineSeries::new(
                    path.iter().map(|p| (p[0], p[1])),
                    c.stroke_width(width),
                ))
                .map_err(&fail)?;
                entries.push(Entry {
                    label: match label.strip_suffix("pct") {
                        Some("0") => "true path (0 %)".into(),
                        Some(pct) => format!("read at {pct} % background"),
                        None => format!(
                            "{} %, compensated",
                            label.trim_end_matches("pct_compensated")
                        ),
                    },
                    colour: c,
                    mark: Mark::Line,
                });
            }
            charts::legend(
                &root,
                ((CELL_W + CHART_W) as i32 + 4, 70),
                "PSD readings",
                &entries,
                &mut layout,
            )?;
        }
        Ok(Figure {
            image: canvas.into_image(),
            layout,
        })
    }

    /// Writes `tracking_study.csv`, `tracking_paths.csv` and `tracking_study.png` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
        for (name, text) in [
            ("tracking_study.csv", self.levels_csv()),
            ("tracking_paths.csv", self.paths_csv()),
        ] {
            let path = dir.join(name);
            std::fs::write(&path, text)
                .map_err(|e| Error::io(format!("writing {}", path.display()), e))?;
        }
        image::write_image(
            &self.plot()?.image,
            &dir.join("tracking_study.png"),
            SampleDepth::U8,
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_grows_with_background_matches_the_centroid_formula_and_compensation_removes_it() {
        let s = tracking_study();
        assert!(s.levels.len() >= 41 && s.levels.last().unwrap().background_pct >= 30.0);
        // At 0 % only the PSD noise remains (0.15 um per axis).
        assert!(s.levels[0].rms_error_um < 0.5, "{:?}", s.levels[0]);
        assert!(s
            .levels
            .windows(2)
            .all(|w| w[1].rms_error_um > w[0].rms_error_um));
        for r in &s.levels {
            // The spot stays well inside the sensor, so the skew is the formula's.
            assert!((r.mean_scale - r.predicted_scale).abs() < 1e-4, "{r:?}");
            // Compensated, the error stays at the noise's level however strong the background.
            assert!(r.rms_error_compensated_um < 1.0, "{r:?}");
            assert!(r.max_error_compensated_um < 3.0, "{r:?}");
            assert!((r.estimated_pct - r.background_pct).abs() < 0.1, "{r:?}");
        }
        let five = s.levels.iter().find(|r| r.background_pct == 5.0).unwrap();
        // |error| = |p| f / (1 + f); |p| reaches 0.39 of the side (1560 um) at most.
        assert!(five.max_error_um < 1560.0 * 0.05 / 1.05 + 1.0);
        assert!(five.max_error_um > 50.0, "visible: {}", five.max_error_um);
        let thirty = s.levels.last().unwrap();
        assert!(thirty.max_error_um > 300.0, "{thirty:?}");
        assert!(thirty.rms_error_compensated_um < thirty.rms_error_um / 100.0);
    }

    #[test]
    fn figures_have_units_and_legends_beside_the_axes() {
        let figure = tracking_study().plot().unwrap();
        let layout = &figure.layout;
        assert_eq!((figure.image.width, figure.image.height), (1640, 620));
        assert_eq!((layout.plots.len(), layout.legends.len()), (2, 2));
        for legend in &layout.legends {
            for plot in &layout.plots {
                assert!(!legend.overlaps(plot), "{legend:?} over {plot:?}");
            }
        }
        assert!(!layout.legends[0].overlaps(&layout.legends[1]));
        for name in ["RMS, compensated", "true path (0 %)", "30 %, compensated"] {
            let (_, rect) = layout
                .texts
                .iter()
                .find(|(t, _)| t == name)
                .unwrap_or_else(|| panic!("no legend entry {name}"));
            assert!(crate::charts::tests::dark_pixels(&figure.image, rect, 0.5) > 20);
        }
        for plot in &layout.plots {
            let under = Rect::new(plot.x0, plot.y1 + 4, plot.x1 - plot.x0, 50);
            assert!(crate::charts::tests::dark_pixels(&figure.image, &under, 0.5) > 200);
        }
    }
}
