//! The tracking study of the paper's Fig. 4 and 5: a focused spot moves over one PSD of the
//! prototype's size (4 mm, about 450 x 450 image pixels) while a uniform background adds to
//! the light on the sensor. The reading is the centroid of spot plus background (the simulator's
//! own sensor model, `effects::sensor_centroid`), so it is pulled toward the sensor centre by
//! the factor `1 / (1 + f)`, `f` the background power on the active area over the spot power.
//! Fig. 4: tracking error against `f` from 0 to 10 %; Fig. 5: the skewed paths.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::effects::{sensor_centroid, SensorSpot};
use super::scene::gaussian_flux;
use crate::charts::{Chart, Panel, BLACK, BLUE, GREEN, ORANGE, RED};
use crate::io::image::{self, SampleDepth};
use crate::{Error, Result};

/// Sensor side in micrometres (prototype: 4 mm x 4 mm).
const SIDE_UM: f64 = 4000.0;
/// Sensor side in image pixels (prototype: more than 200,000 pixels per sensor).
const SIDE_PX: f64 = 450.0;
/// Width of the focused LED spot on the sensor, pixels.
const SPOT_SIGMA_PX: f64 = 3.0;
/// Samples of the path (one second at 1 kHz).
const SAMPLES: usize = 1000;
/// Background levels of Fig. 4, in percent of the spot power.
const LEVELS_PCT: [f64; 21] = [
    0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 6.5, 7.0, 7.5, 8.0, 8.5, 9.0,
    9.5, 10.0,
];
/// Levels whose paths Fig. 5 shows, percent.
const PATH_LEVELS_PCT: [f64; 3] = [0.0, 5.0, 10.0];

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
}

/// The study's results.
#[derive(Debug, Clone)]
pub struct TrackingStudy {
    pub levels: Vec<LevelResult>,
    /// True path, micrometres from the sensor centre.
    pub truth_um: Vec<[f64; 2]>,
    /// Measured paths at [`PATH_LEVELS_PCT`].
    pub paths_um: Vec<(f64, Vec<[f64; 2]>)>,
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

/// The readings along `path` with background `fraction` of the spot power.
fn readings(path: &[[f64; 2]], fraction: f64) -> Vec<[f64; 2]> {
    let flux = gaussian_flux(1.0, SPOT_SIGMA_PX);
    let level = fraction * flux / (SIDE_PX * SIDE_PX);
    path.iter()
        .map(|&pos| {
            let spot = SensorSpot {
                pos,
                flux,
                sigma: SPOT_SIGMA_PX,
                clipped: true,
            };
            sensor_centroid(&[spot], SIDE_PX / 2.0, level).1
        })
        .collect()
}

/// Runs the study.
pub fn tracking_study() -> TrackingStudy {
    let um = SIDE_UM / SIDE_PX;
    let to_um = |p: &[f64; 2]| [p[0] * um, p[1] * um];
    let truth = true_path_px();
    let levels = LEVELS_PCT
        .iter()
        .map(|&pct| {
            let f = pct / 100.0;
            let read = readings(&truth, f);
            let errors: Vec<f64> = read
                .iter()
                .zip(&truth)
                .map(|(r, p)| (r[0] - p[0]).hypot(r[1] - p[1]) * um)
                .collect();
            let scale = read
                .iter()
                .zip(&truth)
                .map(|(r, p)| r[0].hypot(r[1]) / p[0].hypot(p[1]).max(1e-12))
                .sum::<f64>()
                / SAMPLES as f64;
            LevelResult {
                background_pct: pct,
                rms_error_um: (errors.iter().map(|e| e * e).sum::<f64>() / SAMPLES as f64).sqrt(),
                max_error_um: errors.iter().copied().fold(0.0, f64::max),
                mean_scale: scale,
                predicted_scale: 1.0 / (1.0 + f),
            }
        })
        .collect();
    let paths_um = PATH_LEVELS_PCT
        .iter()
        .map(|&pct| {
            let read = readings(&truth, pct / 100.0);
            (pct, read.iter().map(to_um).collect())
        })
        .collect();
    TrackingStudy {
        levels,
        truth_um: truth.iter().map(to_um).collect(),
        paths_um,
    }
}

impl TrackingStudy {
    /// `tracking_study.csv` (Fig. 4).
    pub fn levels_csv(&self) -> String {
        let mut s =
            String::from("background_pct,rms_error_um,max_error_um,mean_scale,predicted_scale\n");
        for r in &self.levels {
            let _ = writeln!(
                s,
                "{},{:.6},{:.6},{:.8},{:.8}",
                r.background_pct, r.rms_error_um, r.max_error_um, r.mean_scale, r.predicted_scale
            );
        }
        s
    }

    /// `tracking_paths.csv` (Fig. 5): the true path and the readings at each level shown.
    pub fn paths_csv(&self) -> String {
        let mut s = String::from("sample,true_x_um,true_y_um");
        for (pct, _) in &self.paths_um {
            let _ = write!(s, ",x_{pct}pct_um,y_{pct}pct_um");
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

    /// Both figures side by side.
    pub fn plot(&self) -> Chart {
        let mut chart = Chart::new(1200, 560);
        let max_err = self
            .levels
            .iter()
            .map(|r| r.max_error_um)
            .fold(0.0, f64::max);
        let fig4 = Panel {
            left: 80.0,
            top: 80.0,
            right: 560.0,
            bottom: 500.0,
            x: [0.0, 10.0],
            y: [0.0, (max_err * 1.1).max(1.0)],
        };
        fig4.axes(
            &mut chart,
            "FIG. 4: TRACKING ERROR",
            "BACKGROUND (% OF SPOT POWER)",
            "ERROR (UM)",
        );
        let series = |f: fn(&LevelResult) -> f64| -> Vec<[f64; 2]> {
            self.levels
                .iter()
                .map(|r| [r.background_pct, f(r)])
                .collect()
        };
        fig4.polyline(&mut chart, &series(|r| r.max_error_um), RED, 2);
        fig4.polyline(&mut chart, &series(|r| r.rms_error_um), BLUE, 2);
        fig4.legend(&mut chart, &[("MAX", RED), ("RMS", BLUE)]);
        let half = SIDE_UM / 2.0;
        let fig5 = Panel {
            left: 700.0,
            top: 80.0,
            right: 1120.0,
            bottom: 500.0,
            x: [-half, half],
            y: [-half, half],
        };
        fig5.axes(
            &mut chart,
            "FIG. 5: SKEW TO CENTRE",
            "X (UM)",
            "Y (UM); THE FRAME IS THE SENSOR EDGE",
        );
        let colours = [BLACK, ORANGE, RED, GREEN];
        let mut names: Vec<String> = Vec::new();
        for ((pct, path), c) in self.paths_um.iter().zip(colours) {
            fig5.polyline(&mut chart, path, c, 1);
            names.push(if *pct == 0.0 {
                "TRUE (0 %)".into()
            } else {
                format!("{pct} %")
            });
        }
        let entries: Vec<(&str, _)> = names.iter().map(String::as_str).zip(colours).collect();
        fig5.legend(&mut chart, &entries);
        chart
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
            &self.plot().into_image(),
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
    fn error_grows_with_background_and_matches_the_centroid_formula() {
        let s = tracking_study();
        assert!(s.levels[0].rms_error_um < 1e-9);
        assert!(s
            .levels
            .windows(2)
            .all(|w| w[1].rms_error_um > w[0].rms_error_um));
        for r in &s.levels {
            // The spot stays well inside the sensor, so the skew is the formula's.
            assert!((r.mean_scale - r.predicted_scale).abs() < 1e-6, "{r:?}");
        }
        let five = &s.levels[10];
        assert_eq!(five.background_pct, 5.0);
        // |error| = |p| f / (1 + f); |p| reaches 0.39 of the side (1560 um) at most.
        assert!(five.max_error_um < 1560.0 * 0.05 / 1.05 + 1e-6);
        assert!(five.max_error_um > 50.0, "visible: {}", five.max_error_um);
    }
}
