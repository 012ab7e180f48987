//! One job end to end: inputs -> motion -> PSF grid (-> operator -> solver -> outputs), with
//! progress and cancellation. The CLI, the service and the benchmarks all call this module, so
//! a result does not depend on how it was asked for.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::io::formats::Capture;
use crate::motion::{Composition, DwellPoint, MotionModel, MotionReport, Trajectory};
use crate::progress::{CancelFlag, Progress};
use crate::psf::grid::GridSummary;
use crate::psf::PsfGrid;
use crate::sensor::{Calibration, PsdStream};
use crate::{Error, Result};

/// Default grid size: the paper's 15 x 15 (more did not help).
pub const DEFAULT_GRID: usize = 15;

/// Largest spread of one dwell point, in pixels, anywhere on the frame.
pub const DWELL_TOLERANCE_PX: f64 = 0.25;

/// How the PSFs are computed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PsfOptions {
    pub grid: usize,
    pub model: MotionModel,
    pub composition: Composition,
}

impl Default for PsfOptions {
    fn default() -> Self {
        PsfOptions {
            grid: DEFAULT_GRID,
            model: MotionModel::Affine,
            composition: Composition::Direct,
        }
    }
}

/// The measured inputs of one capture.
#[derive(Debug, Clone)]
pub struct Measurements {
    pub stream: PsdStream,
    pub calibration: Calibration,
    pub capture: Capture,
}

/// The motion and PSF grid of one capture.
#[derive(Debug, Clone)]
pub struct PsfStage {
    pub trajectory: Trajectory,
    pub dwell: Vec<DwellPoint>,
    pub grid: PsfGrid,
    pub seconds: f64,
}

impl PsfStage {
    pub fn summary(&self) -> GridSummary {
        self.grid.summary()
    }

    /// What `psf_grid.json` records beside the geometry: model, composition, sample validity
    /// and fallback counts, the derived calibration and the grid's memory.
    pub fn metadata(
        &self,
        calibration: &Calibration,
    ) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        let report: &MotionReport = &self.trajectory.report;
        m.insert(
            "motion".into(),
            serde_json::to_value(report).expect("report serialises"),
        );
        m.insert(
            "calibration".into(),
            serde_json::to_value(calibration).expect("calibration serialises"),
        );
        m.insert(
            "summary".into(),
            serde_json::to_value(self.summary()).expect("summary serialises"),
        );
        m.insert("dwell_points".into(), self.dwell.len().into());
        m
    }
}

/// Motion and PSF grid for a `width` x `height` frame (section 4 and 6). The frame must match the
/// calibration's image size.
pub fn compute_psf(
    inputs: &Measurements,
    width: usize,
    height: usize,
    options: &PsfOptions,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<PsfStage> {
    let started = Instant::now();
    let cal_size = inputs.calibration.image;
    if (cal_size.width as usize, cal_size.height as usize) != (width, height) {
        return Err(Error::input(
            "image",
            "size",
            format!(
                "the image is {width} x {height} but the calibration is for {} x {}",
                cal_size.width, cal_size.height
            ),
        ));
    }
    if options.grid == 0 {
        return Err(Error::input(
            "options",
            "grid",
            "the grid needs at least one point per side",
        ));
    }
    progress.update(0.0, "motion");
    let window = inputs.capture.window(&inputs.stream);
    let trajectory = Trajectory::from_stream(
        &inputs.stream,
        &inputs.calibration,
        window,
        options.model,
        options.composition,
    )?;
    cancel.check()?;
    progress.update(0.5, "psf");
    let dwell = trajectory.dwell_points(width as f64, height as f64, DWELL_TOLERANCE_PX);
    let grid = PsfGrid::from_dwell(&dwell, width, height, options.grid, options.grid);
    progress.update(1.0, "psf");
    Ok(PsfStage {
        trajectory,
        dwell,
        grid,
        seconds: started.elapsed().as_secs_f64(),
    })
}
