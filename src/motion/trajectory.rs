//! The image motion over one exposure: `M(t)` per PSD sample, mapping a pixel's position at
//! exposure start to its position at `t` (so `M(t_start) = I`, which registers the restored image
//! to the scene at exposure start).
//!
//! The PSD positions come from the sensors' tracks (`sensor::readings`: PSD arrays aggregated
//! by Eq. 21, background compensated by `sensor::background`), mapped to pixels by Eq. (A1)
//! and, when the calibration has a radial distortion model, undistorted: `M(t)` is affine in
//! undistorted coordinates, and the PSF rasteriser maps it back through the lens.
//!
//! Two compositions (section 4): `direct` fits every instant against the exposure-start PSD
//! positions and does not accumulate drift; `recursive` is the paper's, fitting consecutive
//! samples and composing the step transforms. Instants no PSD can fit are interpolated.
//! [`Trajectory::dwell_points`] compresses the path into dwell-time-weighted points for the PSF
//! rasteriser (Fig. 7).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::fit::{fit_instant, FitKind, MotionModel};
use crate::geometry::Affine;
use crate::sensor::background::{self, BackgroundMode, FrameView};
use crate::sensor::stream::ValidityReport;
use crate::sensor::{Calibration, PsdBackground, PsdStream, RadialDistortion, Readings};
use crate::{Error, Result};

/// How per-instant transforms are obtained from the PSD positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Composition {
    /// Fit each instant against the exposure-start positions (no drift accumulates).
    #[default]
    Direct,
    /// Fit consecutive samples and compose the step transforms (the paper's scheme).
    Recursive,
}

/// What the motion estimate rests on: sample validity, fits by model, fallbacks.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MotionReport {
    pub model: Option<MotionModel>,
    pub composition: Option<Composition>,
    /// Exposure window used, in the stream's time base.
    pub window_s: [f64; 2],
    pub instants: usize,
    pub validity: ValidityReport,
    /// PSD id -> the background light estimated on it and how it was compensated.
    pub background: BTreeMap<String, PsdBackground>,
    /// Instants fitted with each model (fallbacks show as the simpler kinds).
    pub fits: BTreeMap<FitKind, usize>,
    /// Instants where the affine layout was too ill-conditioned and a two-point model was used.
    pub ill_conditioned: usize,
    /// Instants with no usable PSD, filled by interpolation of their neighbours.
    pub interpolated: usize,
    /// PSD id -> samples rejected because the position disagreed with the other PSDs by more
    /// than [`OUTLIER_RESIDUAL_PX`] (a feature crossing the sensor, section 2).
    pub outliers: BTreeMap<String, usize>,
    pub warnings: Vec<String>,
}

/// The motion of one exposure: times (window start first) and `M(t)` at each, in undistorted
/// coordinates when `distortion` is given (a pixel `p` of the image then moves to
/// `D(M(t)(U(p)))`).
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub t: Vec<f64>,
    pub transforms: Vec<Affine>,
    pub report: MotionReport,
    /// The lens's radial distortion the maps are seen through.
    pub distortion: Option<RadialDistortion>,
}

/// What the motion estimate takes from the sensors beyond the stream and the calibration.
#[derive(Debug, Clone, Copy, Default)]
pub struct SensorOptions<'a> {
    /// Background compensation (`sensor::background`).
    pub background: BackgroundMode,
    /// The blurred frame, for background measured in the image.
    pub frame: Option<FrameView<'a>>,
}

/// One point of the compressed path: a share of the exposure (weights sum to 1) spent at the
/// position given by `transform` (the dwell-weighted mean of the maps it stands for).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DwellPoint {
    pub weight: f64,
    pub transform: Affine,
}

/// PSD positions in pixels at each instant of the window; `None` where the sample is invalid.
struct Instants {
    t: Vec<f64>,
    /// `pos[c][j]`.
    pos: Vec<Vec<Option<[f64; 2]>>>,
}

fn window_instants(readings: &Readings, calibration: &Calibration, window: [f64; 2]) -> Instants {
    let t = &readings.t;
    let [t0, t1] = window;
    // Samples strictly inside, plus the window ends interpolated between their neighbours.
    let first_inside = t.partition_point(|&s| s <= t0);
    let last_inside = t.partition_point(|&s| s < t1);
    let mut times = vec![t0];
    times.extend_from_slice(&t[first_inside..last_inside]);
    times.push(t1);
    let lens = calibration.distortion;
    let pos = readings
        .tracks
        .iter()
        .map(|track| {
            let cal = calibration
                .psd(&track.id)
                .expect("tracks match the calibration");
            let to_px = |vx: f64, vy: f64| {
                let p = cal.to_px(vx, vy);
                lens.map_or(p, |d| d.undistort(p))
            };
            let at = |tq: f64| -> Option<[f64; 2]> {
                let hi = t.partition_point(|&s| s < tq).min(t.len() - 1);
                if t[hi] == tq {
                    return track.valid[hi].then(|| to_px(track.x[hi], track.y[hi]));
                }
                let lo = hi.checked_sub(1)?;
                if !(track.valid[lo] && track.valid[hi]) {
                    return None;
                }
                let w = (tq - t[lo]) / (t[hi] - t[lo]);
                let vx = track.x[lo] + w * (track.x[hi] - track.x[lo]);
                let vy = track.y[lo] + w * (track.y[hi] - track.y[lo]);
                Some(to_px(vx, vy))
            };
            let mut col = Vec::with_capacity(times.len());
            col.push(at(t0));
            for j in first_inside..last_inside {
                col.push(track.valid[j].then(|| to_px(track.x[j], track.y[j])));
            }
            col.push(at(t1));
            col
        })
        .collect();
    Instants { t: times, pos }
}

impl Trajectory {
    /// Estimates `M(t)` over `window` (default: the whole stream), with the default
    /// [`SensorOptions`] (background compensation `auto`, no image).
    pub fn from_stream(
        stream: &PsdStream,
        calibration: &Calibration,
        window: Option<[f64; 2]>,
        model: MotionModel,
        composition: Composition,
    ) -> Result<Self> {
        Self::from_sensors(
            stream,
            calibration,
            window,
            model,
            composition,
            SensorOptions::default(),
        )
    }

    /// Estimates `M(t)` over `window` (default: the whole stream) from the sensors' tracks:
    /// arrays aggregated, background compensated as `sensors` says, positions undistorted.
    pub fn from_sensors(
        stream: &PsdStream,
        calibration: &Calibration,
        window: Option<[f64; 2]>,
        model: MotionModel,
        composition: Composition,
        sensors: SensorOptions<'_>,
    ) -> Result<Self> {
        if stream.len() < 2 {
            return Err(Error::Motion(
                "the stream needs at least two samples".into(),
            ));
        }
        // Callers resolve the capture's window with its tolerance first (`Capture::
        // exposure_window`); what arrives here must lie in the stream, by the same rule.
        let window = match window {
            Some([s, e]) => {
                crate::sensor::window::resolve_window(
                    &stream.t,
                    Some(s),
                    Some(e),
                    Some(0.0),
                    "capture",
                )?
                .window
            }
            None => [stream.t[0], stream.t[stream.len() - 1]],
        };
        let mut readings = Readings::aggregate(stream, calibration);
        let background = background::compensate(
            &mut readings,
            calibration,
            window,
            sensors.background,
            sensors.frame,
        )?;
        let mut inst = window_instants(&readings, calibration, window);
        let n = inst.t.len();
        let mut report = MotionReport {
            model: Some(model),
            composition: Some(composition),
            window_s: window,
            instants: n,
            validity: readings.validity.clone(),
            background,
            warnings: readings.warnings.clone(),
            ..Default::default()
        };
        let ids: Vec<&str> = readings.tracks.iter().map(|c| c.id.as_str()).collect();
        let frame = (
            calibration.image.width as f64,
            calibration.image.height as f64,
        );
        let (start, reference) =
            references_and_outliers(&mut inst, model, frame, &ids, &mut report)?;
        let fitted = match composition {
            Composition::Direct => fit_direct(&inst, start, &reference, model, &mut report),
            Composition::Recursive => fit_recursive(&inst, start, model, &mut report),
        };
        if report.ill_conditioned > 0 {
            report.warnings.push(format!(
                "{} instants: the valid PSDs are nearly collinear (condition number over {:.0e}); fell back to the {} model",
                report.ill_conditioned,
                super::fit::MAX_AFFINE_CONDITION,
                if model == MotionModel::Rigid { "rigid" } else { "similarity" }
            ));
        }
        let transforms = fill_gaps(fitted, &inst.t, &mut report)?;
        Ok(Trajectory {
            t: inst.t,
            transforms,
            report,
            distortion: calibration.distortion,
        })
    }

    /// Builds a trajectory from known maps (simulation, tests).
    pub fn from_transforms(t: Vec<f64>, transforms: Vec<Affine>) -> Self {
        let report = MotionReport {
            window_s: [t[0], t[t.len() - 1]],
            instants: t.len(),
            ..Default::default()
        };
        Trajectory {
            t,
            transforms,
            report,
            distortion: None,
        }
    }

    /// Compresses the path into dwell points no wider than `tol_px` anywhere on a `width` x
    /// `height` frame. Between instants the motion is taken as linear in time, so each interval's
    /// duration is spread evenly along it (subdivided where it moves more than `tol_px`); then
    /// consecutive pieces that stay within `tol_px` of the first are merged into their
    /// dwell-weighted mean, which is exact for every pixel because the maps are affine.
    pub fn dwell_points(&self, width: f64, height: f64, tol_px: f64) -> Vec<DwellPoint> {
        let total = self.t[self.t.len() - 1] - self.t[0];
        let mut out: Vec<DwellPoint> = Vec::new();
        let mut group_start = Affine::IDENTITY;
        let mut acc = Affine::ZERO;
        let mut acc_w = 0.0;
        let mut push = |weight: f64, m: Affine, out: &mut Vec<DwellPoint>| {
            if acc_w > 0.0 && m.max_distance_on_rect(&group_start, width, height) > tol_px {
                out.push(DwellPoint {
                    weight: acc_w,
                    transform: scale(&acc, 1.0 / acc_w),
                });
                acc = Affine::ZERO;
                acc_w = 0.0;
            }
            if acc_w == 0.0 {
                group_start = m;
            }
            acc = acc.add_scaled(&m, weight);
            acc_w += weight;
        };
        for j in 0..self.t.len() - 1 {
            let (m0, m1) = (&self.transforms[j], &self.transforms[j + 1]);
            let dt = if total > 0.0 {
                (self.t[j + 1] - self.t[j]) / total
            } else {
                0.0
            };
            let pieces = (m0.max_distance_on_rect(m1, width, height) / tol_px)
                .ceil()
                .max(1.0);
            let pieces = pieces.min(1e6) as usize;
            for k in 0..pieces {
                let w = (k as f64 + 0.5) / pieces as f64;
                push(dt / pieces as f64, m0.lerp(m1, w), &mut out);
            }
        }
        if acc_w > 0.0 {
            out.push(DwellPoint {
                weight: acc_w,
                transform: scale(&acc, 1.0 / acc_w),
            });
        }
        if out.is_empty() {
            out.push(DwellPoint {
                weight: 1.0,
                transform: Affine::IDENTITY,
            });
        }
        out
    }
}

fn scale(m: &Affine, s: f64) -> Affine {
    Affine::ZERO.add_scaled(m, s)
}

fn record(report: &mut MotionReport, fit: &super::fit::InstantFit) {
    *report.fits.entry(fit.kind).or_default() += 1;
    report.ill_conditioned += usize::from(fit.ill_conditioned);
}

/// Rejects reference layouts in which two PSDs sit at the same place: no model can use them.
fn check_distinct(refs: &[(usize, [f64; 2])]) -> Result<()> {
    for (i, (ci, pi)) in refs.iter().enumerate() {
        for (cj, pj) in &refs[i + 1..] {
            if (pi[0] - pj[0]).hypot(pi[1] - pj[1]) < 1e-6 {
                return Err(Error::Motion(format!(
                    "PSD channels {ci} and {cj} report the same position ({:.3}, {:.3}) px: duplicated or coincident PSDs cannot determine the motion",
                    pi[0], pi[1]
                )));
            }
        }
    }
    Ok(())
}

/// Residual (pixels) above which a PSD's position is taken to disagree with the others at an
/// instant: far above PSD noise (0.02 px) and the non-rigid part of platform motion, far below
/// the jump of a feature crossing the sensor (up to twice the sensor size).
pub const OUTLIER_RESIDUAL_PX: f64 = 3.0;

/// The model with spare degrees of freedom for a consistency test on `n` points: affine from
/// four, the two-point model (similarity, or rigid when selected) from three.
fn redundant_fit(model: MotionModel, src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<Affine> {
    use crate::geometry::pointfit::{fit_affine, fit_rigid, fit_similarity};
    match model {
        MotionModel::Affine if src.len() >= 4 => {
            fit_affine(src, dst).or_else(|| fit_similarity(src, dst))
        }
        MotionModel::Rigid => fit_rigid(src, dst),
        _ => fit_similarity(src, dst),
    }
}

/// Exposure-start reference positions of every PSD, and robust rejection of inconsistent
/// samples (section 2's pathological crossing feature). Walking the instants, the PSDs with a
/// reference are fitted with a model that has spare degrees of freedom; while the worst residual
/// exceeds [`OUTLIER_RESIDUAL_PX`] that sample is rejected and the rest refitted (three or more
/// PSDs needed). A PSD first valid after exposure start gets its reference by mapping its
/// position back through the fit of the others. Returns the first instant with a valid PSD
/// (where `M = I`) and the references.
fn references_and_outliers(
    inst: &mut Instants,
    model: MotionModel,
    frame: (f64, f64),
    ids: &[&str],
    report: &mut MotionReport,
) -> Result<(usize, Vec<Option<[f64; 2]>>)> {
    let channels = inst.pos.len();
    let n = inst.t.len();
    let Some(start) = (0..n).find(|&j| (0..channels).any(|c| inst.pos[c][j].is_some())) else {
        return Err(Error::Motion(
            "no valid PSD sample in the exposure window".into(),
        ));
    };
    if start > 0 {
        report.warnings.push(format!(
            "no PSD is valid at exposure start; the image is registered to t = {:.6} s instead",
            inst.t[start]
        ));
    }
    let mut reference: Vec<Option<[f64; 2]>> = (0..channels).map(|c| inst.pos[c][start]).collect();
    let refs: Vec<(usize, [f64; 2])> = reference
        .iter()
        .enumerate()
        .filter_map(|(c, r)| r.map(|r| (c, r)))
        .collect();
    check_distinct(&refs)?;
    let (w, h) = frame;
    // Fit of `members` (all but index `skip`) at instant `j`; `None` if any is invalid there.
    let fit_members = |members: &[usize],
                       skip: Option<usize>,
                       j: usize,
                       inst: &Instants,
                       reference: &[Option<[f64; 2]>]| {
        let mut src = Vec::with_capacity(members.len());
        let mut dst = Vec::with_capacity(members.len());
        for (i, &c) in members.iter().enumerate() {
            if Some(i) != skip {
                src.push(reference[c]?);
                dst.push(inst.pos[c][j]?);
            }
        }
        let fit = if src.len() >= 2 {
            redundant_fit(model, &src, &dst)
        } else {
            None
        };
        fit.map(|m| (m, src, dst))
    };
    let mut members: Vec<usize> = Vec::with_capacity(channels);
    // PSDs rejected at the previous instant: while the set stays inconsistent they are dropped
    // first, so a feature that has settled after crossing stays rejected.
    let mut suspects: Vec<usize> = Vec::new();
    for j in start..n {
        members.clear();
        members
            .extend((0..channels).filter(|&c| reference[c].is_some() && inst.pos[c][j].is_some()));
        let mut rejected = Vec::new();
        let fit = loop {
            let Some((m, src, dst)) = fit_members(&members, None, j, inst, &reference) else {
                break None;
            };
            let consistent = src.iter().zip(&dst).all(|(s, d)| {
                let p = m.apply(*s);
                (p[0] - d[0]).hypot(p[1] - d[1]) <= OUTLIER_RESIDUAL_PX
            });
            if members.len() < 3 || consistent {
                break Some(m);
            }
            // Which PSD to drop. One bad point bends the fit of every subset that holds it, and
            // with three PSDs its residual alone cannot tell which it is; but the bad point is
            // moving fast (a centroid sliding between features) while the platform moves
            // slowly, so drop the PSD whose exclusion leaves the slowest-changing fit.
            let drop = members
                .iter()
                .position(|c| suspects.contains(c))
                .unwrap_or_else(|| {
                    (0..members.len())
                        .filter_map(|i| {
                            let now = fit_members(&members, Some(i), j, inst, &reference)?.0;
                            let before = fit_members(
                                &members,
                                Some(i),
                                j.checked_sub(1)?,
                                inst,
                                &reference,
                            )?
                            .0;
                            Some((i, now.max_distance_on_rect(&before, w, h)))
                        })
                        .min_by(|a, b| a.1.total_cmp(&b.1))
                        .map_or(0, |(i, _)| i)
                });
            let c = members.remove(drop);
            inst.pos[c][j] = None;
            rejected.push(c);
            let mut count = 1;
            if !suspects.contains(&c) {
                // A new outlier: its slide began below the threshold, so reject the samples
                // before it while they still disagree with the others by more than noise.
                let others: Vec<usize> = members.clone();
                for k in (start..j).rev() {
                    let Some(p) = inst.pos[c][k] else { break };
                    let Some((m, _, _)) = fit_members(&others, None, k, inst, &reference) else {
                        break;
                    };
                    let q = m.apply(reference[c].expect("member"));
                    if (q[0] - p[0]).hypot(q[1] - p[1]) <= OUTLIER_RESIDUAL_PX / 30.0 {
                        break;
                    }
                    inst.pos[c][k] = None;
                    count += 1;
                }
            }
            *report.outliers.entry(ids[c].to_string()).or_default() += count;
        };
        suspects = rejected;
        if let Some(inv) = fit.and_then(|m| m.inverse()) {
            for c in 0..channels {
                if let (None, Some(p)) = (reference[c], inst.pos[c][j]) {
                    reference[c] = Some(inv.apply(p));
                }
            }
        }
    }
    for (id, count) in &report.outliers {
        report.warnings.push(format!(
            "PSD '{id}': {count} samples disagreed with the other PSDs by more than {OUTLIER_RESIDUAL_PX} px and were rejected (a feature crossing the sensor?)"
        ));
    }
    Ok((start, reference))
}

/// Direct composition: `M(t_j)` fitted from the reference positions to the positions at `t_j`.
fn fit_direct(
    inst: &Instants,
    start: usize,
    reference: &[Option<[f64; 2]>],
    model: MotionModel,
    report: &mut MotionReport,
) -> Vec<Option<Affine>> {
    let channels = inst.pos.len();
    let mut out = vec![None; inst.t.len()];
    let (mut src, mut dst) = (Vec::with_capacity(channels), Vec::with_capacity(channels));
    for j in start..inst.t.len() {
        src.clear();
        dst.clear();
        for c in 0..channels {
            if let (Some(r), Some(p)) = (reference[c], inst.pos[c][j]) {
                src.push(r);
                dst.push(p);
            }
        }
        if let Some(fit) = fit_instant(model, &src, &dst) {
            record(report, &fit);
            out[j] = Some(fit.transform);
        }
    }
    out
}

/// Recursive composition (the paper): step transforms between consecutive usable instants,
/// composed `M_j = S_j ∘ M_prev`. A step with no PSD valid at both ends bridges to the last
/// fitted instant that shares a valid PSD.
fn fit_recursive(
    inst: &Instants,
    start: usize,
    model: MotionModel,
    report: &mut MotionReport,
) -> Vec<Option<Affine>> {
    let channels = inst.pos.len();
    let n = inst.t.len();
    let mut out = vec![None; n];
    out[start] = Some(Affine::IDENTITY);
    let mut prev = start;
    let (mut src, mut dst) = (Vec::with_capacity(channels), Vec::with_capacity(channels));
    for j in start + 1..n {
        src.clear();
        dst.clear();
        for c in 0..channels {
            if let (Some(p), Some(q)) = (inst.pos[c][prev], inst.pos[c][j]) {
                src.push(p);
                dst.push(q);
            }
        }
        let Some(fit) = fit_instant(model, &src, &dst) else {
            continue;
        };
        record(report, &fit);
        let m_prev = out[prev].expect("prev is fitted");
        out[j] = Some(fit.transform.compose(&m_prev));
        prev = j;
    }
    out
}

/// Interpolates unfitted instants linearly in time between fitted neighbours (held constant at the ends).
fn fill_gaps(
    fitted: Vec<Option<Affine>>,
    t: &[f64],
    report: &mut MotionReport,
) -> Result<Vec<Affine>> {
    let known: Vec<usize> = (0..fitted.len()).filter(|&j| fitted[j].is_some()).collect();
    if known.is_empty() {
        return Err(Error::Motion(
            "no valid PSD sample in the exposure window".into(),
        ));
    }
    let mut out = Vec::with_capacity(fitted.len());
    let mut next = 0usize;
    for (j, f) in fitted.iter().enumerate() {
        if let Some(m) = f {
            out.push(*m);
            next += 1;
            continue;
        }
        report.interpolated += 1;
        let m = match (next.checked_sub(1).map(|i| known[i]), known.get(next)) {
            (Some(a), Some(&b)) => {
                let w = (t[j] - t[a]) / (t[b] - t[a]);
                fitted[a].unwrap().lerp(&fitted[b].unwrap(), w)
            }
            (Some(a), None) => fitted[a].unwrap(),
            (None, Some(&b)) => fitted[b].unwrap(),
            (None, None) => unreachable!("known is not empty"),
        };
        out.push(m);
    }
    if report.interpolated > 0 {
        report.warnings.push(format!(
            "{} of {} instants had no usable PSD and were interpolated",
            report.interpolated,
            fitted.len()
        ));
    }
    Ok(out)
}
