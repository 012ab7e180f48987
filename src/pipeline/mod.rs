//! One job end to end: inputs -> motion -> PSF grid (-> operator -> solver -> outputs), with
//! progress and cancellation. The CLI, the service and the benchmarks all call this module, so
//! a result does not depend on how it was asked for: [`choices`] turns what a caller chose
//! (flags, execute inputs, a preset) into the options, [`compute_psf`] and [`restore`] compute,
//! and [`outputs`] writes the files, the report and the provenance.

pub mod choices;
pub mod outputs;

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
    /// The window tolerance in seconds for a capture that gives none (the CLI's
    /// `--window-tolerance-s`, the server's setting); `None`: the default rule.
    pub window_tolerance_s: Option<f64>,
}

impl Measurements {
    /// Measurements with the default window tolerance.
    pub fn new(stream: PsdStream, calibration: Calibration, capture: Capture) -> Self {
        Measurements {
            stream,
            calibration,
            capture,
            window_tolerance_s: None,
        }
    }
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
    let window =
        inputs
            .capture
            .exposure_window(&inputs.stream, inputs.window_tolerance_s, "capture")?;
    let mut trajectory = Trajectory::from_stream(
        &inputs.stream,
        &inputs.calibration,
        Some(window.window),
        options.model,
        options.composition,
    )?;
    // What the inputs said that was clamped or not used comes first: every report that carries
    // the motion report's warnings (report.json, psf_grid.json, the job provenance) names it.
    let mut warnings = window.warnings;
    warnings.extend(inputs.capture.warnings());
    warnings.extend(inputs.calibration.warnings());
    warnings.append(&mut trajectory.report.warnings);
    trajectory.report.warnings = warnings;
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

// ---------------------------------------------------------------------------------------------
// Restoration stage (section 7): the SV operator over the PSF grid, then TV or Richardson-Lucy.

/// Restoration algorithm (section 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Total variation, Eq. (7)-(8).
    #[default]
    Tv,
    /// Richardson-Lucy over the bilinear grid, Eq. (20) with (15), (19).
    Lr,
    /// Richardson-Lucy pixel by pixel (Fig. 11).
    LrPixel,
}

/// Default Richardson-Lucy iterations (both variants).
pub const DEFAULT_LR_ITERATIONS: usize = 30;
/// Default pixel-wise RL block. 1: every pixel its own PSF, Eq. (20) over the exact per-pixel
/// operator of Eq. (5) ([`PixelPsf`](crate::operator::PixelPsf)) on the whole frame. N > 1:
/// Fig. 11's scheme with N x N blocks sharing one neighbourhood deconvolution and the PSF of
/// their centre ([`lucy_pixelwise`](crate::restore::lucy::lucy_pixelwise)).
pub const DEFAULT_LR_PIXEL_TILE: usize = 1;

/// How to restore.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RestoreOptions {
    pub method: Method,
    /// TV: cap on reweighting steps; RL: iterations. Default per method.
    pub iterations: Option<usize>,
    /// TV weight; default from the estimated noise level ([`lambda_from_noise`]).
    pub lambda: Option<f64>,
    pub boundary: crate::operator::Boundary,
    /// Block size of pixel-wise RL ([`DEFAULT_LR_PIXEL_TILE`]: 1 is the exact per-pixel
    /// operator, N > 1 Fig. 11's neighbourhoods of N x N blocks).
    pub tile: usize,
    /// TV: precondition each Eq. (8) solve with the circulant system of the grid's mean PSF
    /// (its price and gain are measured in docs/accuracy-vs-time.md).
    pub precondition: bool,
}

impl Default for RestoreOptions {
    fn default() -> Self {
        RestoreOptions {
            method: Method::Tv,
            iterations: None,
            lambda: None,
            boundary: crate::operator::Boundary::Enlarged,
            tile: DEFAULT_LR_PIXEL_TILE,
            precondition: false,
        }
    }
}

/// The TV weight for a noise level `sigma` of an image of full scale `scale` (1 for images in
/// [0, 1], see [`restore::full_scale`](crate::restore::full_scale)), with a floor that still
/// regularises noise-free data against PSF error. Both terms scale with the data, as the TV
/// objective's minimiser does only if the weight does.
pub fn lambda_from_noise(sigma: f64, scale: f64) -> f64 {
    (0.1 * sigma).max(2e-4 * scale)
}

/// Wall time of one stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageTiming {
    pub stage: String,
    pub seconds: f64,
}

/// What a restoration did, for `report.json` and the service.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RestoreReport {
    pub method: Method,
    pub boundary: crate::operator::Boundary,
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// TV weight used (None for RL).
    pub lambda: Option<f64>,
    /// TV: whether CG ran with the circulant mean-PSF preconditioner.
    pub preconditioned: bool,
    /// Estimated noise standard deviation per channel.
    pub noise_sigma: Vec<f64>,
    /// Outer iterations of the last channel (TV reweighting steps, RL iterations).
    pub iterations: usize,
    /// CG iterations summed over channels (TV).
    pub cg_iterations: usize,
    /// Applications of H with H*, summed over channels.
    pub operator_pairs: usize,
    /// Relative change of the estimate in the last iteration (largest over channels).
    pub final_change: f64,
    /// `||z - H u|| / ||z||` over all channels.
    pub final_residual: f64,
    /// TV: relative residual `||b - A x|| / ||b||` of the last CG solve (largest over
    /// channels); above the CG tolerance when CG stopped at its iteration cap.
    pub cg_residual: Option<f64>,
    pub psf_memory_bytes: usize,
    /// Precomputed spectra and buffers of the operator.
    pub operator_memory_bytes: usize,
    /// Restored samples outside [0, 1] (clipped when written at an integer depth).
    pub out_of_range_samples: usize,
    /// Samples the writer clipped (filled by whoever writes the image).
    pub clipped_samples: usize,
    pub timings: Vec<StageTiming>,
    pub warnings: Vec<String>,
}

/// A restored frame (same size, channels and depth as the input) and its report.
#[derive(Debug, Clone)]
pub struct Restoration {
    pub image: crate::io::image::Image,
    pub report: RestoreReport,
}

/// Restores `image` (gray or RGB; the channels share the PSFs) with the PSF stage of the same
/// capture.
pub fn restore(
    image: &crate::io::image::Image,
    stage: &PsfStage,
    options: &RestoreOptions,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<Restoration> {
    use crate::operator::{LinearOperator, SvConv};
    use crate::progress::SubProgress;
    use crate::restore::{self, lucy, tv};

    let grid = &stage.grid;
    let (w, h) = (image.width, image.height);
    if (grid.width, grid.height) != (w, h) {
        return Err(Error::input(
            "image",
            "size",
            format!(
                "the image is {w} x {h} but the PSFs are for {} x {}",
                grid.width, grid.height
            ),
        ));
    }
    if image.channels.is_empty() || image.channels.iter().any(|c| c.len() != w * h) {
        return Err(Error::input(
            "image",
            "channels",
            "every channel needs width x height samples",
        ));
    }
    for (c, plane) in image.channels.iter().enumerate() {
        if let Some(i) = plane.iter().position(|v| !v.is_finite()) {
            return Err(Error::input(
                "image",
                format!("channel {c}, pixel ({}, {})", i % w, i / w),
                "non-finite sample",
            ));
        }
    }
    let mut timings = vec![StageTiming {
        stage: "psf".into(),
        seconds: stage.seconds,
    }];
    let mut warnings = stage.trajectory.report.warnings.clone();
    // What reading the image left out (an alpha channel, unreadable metadata).
    warnings.extend(image.metadata.warnings.iter().cloned());
    progress.update(0.0, "operator");
    let started = Instant::now();
    let op = SvConv::new(grid, options.boundary);
    timings.push(StageTiming {
        stage: "operator".into(),
        seconds: started.elapsed().as_secs_f64(),
    });
    cancel.check()?;

    let started = Instant::now();
    let nch = image.channels.len();
    let noise_sigma: Vec<f64> = image
        .channels
        .iter()
        .map(|c| restore::noise_sigma(c, w, h))
        .collect();
    let mut report_lambda = None;
    let mut planes = Vec::with_capacity(nch);
    let mut domains = Vec::with_capacity(nch);
    let (mut iterations, mut cg_iterations, mut pairs, mut change) = (0, 0, 0, 0.0f64);
    let mut cg_residual: Option<f64> = None;
    // Pixel RL with every pixel's own PSF, exactly: Eq. (20) over Eq. (5) from the dwell
    // points, merged to the operator's coarser tolerance. It also scores the residual below.
    let pixel_op = (options.method == Method::LrPixel && options.tile <= 1).then(|| {
        use crate::operator::pixel_psf::DWELL_TOLERANCE_PX;
        let dwell = stage
            .trajectory
            .dwell_points(w as f64, h as f64, DWELL_TOLERANCE_PX);
        let bytes = std::mem::size_of_val(dwell.as_slice());
        (
            crate::operator::pixel_psf::PixelPsf::new(&dwell, w, h, options.boundary),
            bytes,
        )
    });
    // What the solver's PSFs occupy: the grid, or the dwell points of the per-pixel operator.
    let psf_memory = pixel_op
        .as_ref()
        .map_or(grid.memory_bytes(), |(_, bytes)| *bytes);
    for (c, z) in image.channels.iter().enumerate() {
        let sub = SubProgress {
            parent: progress,
            start: c as f64 / nch as f64,
            span: 1.0 / nch as f64,
        };
        let sol = match options.method {
            Method::Tv => {
                let scale = restore::full_scale(z);
                let lambda = options
                    .lambda
                    .unwrap_or_else(|| lambda_from_noise(noise_sigma[c], scale));
                if !(lambda.is_finite() && lambda >= 0.0) {
                    return Err(Error::input("options", "lambda", "must be finite and >= 0"));
                }
                report_lambda = Some(lambda);
                let defaults = tv::TvOptions::default();
                let tv_options = tv::TvOptions {
                    lambda,
                    // The smoothing of |grad u| is in image units: a multiple of full scale.
                    epsilon: defaults.epsilon * scale,
                    max_outer: options.iterations.unwrap_or(defaults.max_outer),
                    precondition: options.precondition,
                    ..defaults
                };
                tv::restore_tv(&op, grid, z, op.extend(z), &tv_options, &sub, cancel)?
            }
            Method::Lr => lucy::lucy(
                &op,
                z,
                op.extend(z),
                options.iterations.unwrap_or(DEFAULT_LR_ITERATIONS),
                &sub,
                cancel,
            )?,
            Method::LrPixel if pixel_op.is_some() => {
                let (pixel, _) = pixel_op.as_ref().expect("checked by the guard");
                let mut sol = lucy::lucy(
                    pixel,
                    z,
                    pixel.domain().extend(z),
                    options.iterations.unwrap_or(DEFAULT_LR_ITERATIONS),
                    &sub,
                    cancel,
                )?;
                // Both domains come from the same PSF radius; re-extend should they not.
                if pixel.domain() != op.domain() {
                    sol.u = op.extend(&pixel.domain().crop(&sol.u));
                }
                sol
            }
            Method::LrPixel => {
                // Fig. 11's neighbourhoods, one per block of `tile` x `tile` pixels.
                let mut sol = lucy::lucy_pixelwise(
                    &stage.dwell,
                    z,
                    w,
                    h,
                    options.tile,
                    options.iterations.unwrap_or(DEFAULT_LR_ITERATIONS),
                    &sub,
                    cancel,
                )?;
                // Onto the operator's domain, for the residual below.
                sol.u = op.extend(&sol.u);
                sol
            }
        };
        restore::check_finite(&sol.u, "restoration")?;
        iterations = sol.iterations;
        cg_iterations += sol.inner_iterations;
        pairs += sol.operator_pairs;
        if let Some(r) = sol.cg_residual {
            cg_residual = Some(cg_residual.map_or(r, |m| m.max(r)));
        }
        if sol.rel_change.is_finite() {
            change = change.max(sol.rel_change);
        }
        planes.push(op.crop(&sol.u));
        domains.push(sol.u);
    }
    timings.push(StageTiming {
        stage: format!("{:?}", options.method).to_lowercase(),
        seconds: started.elapsed().as_secs_f64(),
    });

    let (mut res2, mut z2) = (0.0f64, 0.0f64);
    let mut hu = vec![0.0f32; op.range_len()];
    for (u, z) in domains.iter().zip(&image.channels) {
        // Against the model the solver used.
        match &pixel_op {
            Some((pixel, _)) if pixel.domain() == op.domain() => pixel.apply(u, &mut hu),
            Some((pixel, _)) => pixel.apply(&pixel.domain().extend(&op.crop(u)), &mut hu),
            None => op.apply(u, &mut hu),
        }
        res2 += hu
            .iter()
            .zip(z)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>();
        z2 += crate::operator::dot(z, z);
    }
    let out_of_range = planes
        .iter()
        .flatten()
        .filter(|v| !(0.0..=1.0).contains(*v))
        .count();
    if out_of_range * 1000 > nch * w * h {
        warnings.push(format!(
            "{out_of_range} restored samples fall outside [0, 1] and are clipped at integer depths"
        ));
    }
    progress.update(1.0, "done");
    let report = RestoreReport {
        method: options.method,
        boundary: options.boundary,
        width: w,
        height: h,
        channels: nch,
        lambda: report_lambda,
        preconditioned: options.method == Method::Tv && options.precondition,
        noise_sigma,
        iterations,
        cg_iterations,
        operator_pairs: pairs,
        final_change: change,
        final_residual: (res2 / z2.max(f64::MIN_POSITIVE)).sqrt(),
        cg_residual,
        psf_memory_bytes: psf_memory,
        operator_memory_bytes: op.memory_bytes(),
        out_of_range_samples: out_of_range,
        clipped_samples: 0,
        timings,
        warnings,
    };
    Ok(Restoration {
        // The input's metadata goes with the restored frame (registered to the exposure start).
        image: crate::io::image::Image {
            width: w,
            height: h,
            channels: planes,
            depth: image.depth,
            metadata: crate::io::image::Metadata {
                warnings: Vec::new(),
                ..image.metadata.clone()
            },
        },
        report,
    })
}
