//! Background light on the PSDs and its compensation (paper section 2, Fig. 4-5, and section 9).
//!
//! A PSD reports the centroid of all the light on it: feature flux `F` at `x` and background
//! `B` centred at `c` (the sensor centre, 0 V, for light spread evenly over the active area)
//! read as `r = (F x + B c) / (F + B)`, pulled toward the centre by `F / (F + B)`. With `B`
//! known the feature's position is `x = r (F + B) / F` about the centre. The sum output is
//! proportional to `F + B`, so per sample `x = r S / (S - S_B)` with `S_B` the background's share
//! of the sum, which also follows the feature's own light when part of it leaves the sensor.
//!
//! Two ways to know `S_B`, from what a rig records:
//! - `sum`: the capture's sum against the sum of the feature alone recorded at calibration time
//!   (`feature_sum_v`). The background is taken as steady over one exposure, and the samples
//!   with the whole feature on the sensor are those with the highest sums, so `S_B` is the
//!   upper quartile of the valid samples' sums minus `feature_sum_v` (a quarter of the exposure
//!   with the whole feature on the sensor suffices), never below 0.
//! - `image`: the background level `b` per pixel measured in the blurred image in a ring around
//!   the PSD's footprint (`active_area_px`), and the feature's light `F` summed over the
//!   footprint above `b`: `B / F = b A / F` (A the footprint's area). The level is the sky
//!   estimate astronomers use (iterative 3-sigma clipping, then the mode as
//!   `2.5 median - 1.5 mean`, or the median where the clipped values are strongly skewed), which
//!   discounts faint sources in the ring. It needs the footprint's surroundings to show the
//!   background and the footprint to hold the feature alone (the paper's bright feature on a
//!   dark background: a sky, not a textured scene). With a sum column,
//!   `S_B = S_top f / (1 + f)` (`S_top` the sums' upper quartile) is then applied per sample;
//!   without, `x = r (1 + f)`.
//!
//! After compensation a sample whose feature share `S - S_B` is below the lower end of
//! `sum_valid_v` is invalid ([`InvalidReason::FeatureLost`]): the background can keep the sum in
//! range after the feature has left the sensor.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::calibration::{Calibration, PsdCalibration};
use super::psd::InvalidReason;
use super::readings::{Readings, Track};
use crate::{Error, Result};

/// Which background compensation to apply (`--background`, the service's `background` input).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum BackgroundMode {
    /// Per PSD, the sum when the calibration has `feature_sum_v`, else the image when it has
    /// `active_area_px` and an image is given, else none; warns when background is seen but
    /// cannot be compensated.
    #[default]
    Auto,
    /// From the sum output against the calibration's feature-only sum (every PSD needs it).
    Sum,
    /// From the image around each PSD's footprint (every PSD needs `active_area_px`).
    Image,
    /// No compensation (the estimate is still reported where the sum measures it).
    None,
}

impl BackgroundMode {
    pub fn as_str(self) -> &'static str {
        match self {
            BackgroundMode::Auto => "auto",
            BackgroundMode::Sum => "sum",
            BackgroundMode::Image => "image",
            BackgroundMode::None => "none",
        }
    }
}

/// How one PSD's background was compensated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BackgroundMethod {
    Sum,
    Image,
    /// Not compensated.
    None,
}

/// One PSD's background, for the motion report.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PsdBackground {
    pub method: BackgroundMethod,
    /// Estimated background light on the sensor over the feature's (B / F); `None` when
    /// nothing measures it.
    pub fraction: Option<f64>,
    /// The background's share of the sum output, volts, as removed from each sample.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sum_v: Option<f64>,
    /// Background level per pixel measured in the image around the footprint.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image_level: Option<f64>,
}

/// Above this fraction background counts as seen (far above the sum's noise, 1e-3 of it here).
pub const SHOWN_FRACTION: f64 = 0.01;

/// Quantile of the sums that stands for the samples with the whole feature on the sensor.
pub const FULL_FEATURE_QUANTILE: f64 = 0.75;

/// The background's share of the sum: the upper quartile of `sums` minus the feature-only sum,
/// at least 0. Also returns the raw excess (negative when the feature is dimmer than at
/// calibration). `None` without samples.
pub fn background_sum(sums: &mut [f64], feature_sum_v: f64) -> Option<(f64, f64)> {
    let top = quantile(sums, FULL_FEATURE_QUANTILE)?;
    Some(((top - feature_sum_v).max(0.0), top - feature_sum_v))
}

/// The `q` quantile (0..=1) of `values`, interpolated between order statistics.
fn quantile(values: &mut [f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_unstable_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (values.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos.fract());
    let next = values[(i + 1).min(values.len() - 1)];
    Some(values[i] + frac * (next - values[i]))
}

/// The sky level of `values` (module doc): 3-sigma clipping about the median until nothing
/// more is clipped, then `2.5 median - 1.5 mean` unless the clipped values are skewed by more
/// than 0.3 sigma, when the median is kept.
fn sky_level(values: &mut Vec<f64>) -> Option<f64> {
    for _ in 0..20 {
        let med = median(values)?;
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        let before = values.len();
        values.retain(|v| (v - med).abs() <= 3.0 * sd);
        if values.len() == before || values.is_empty() {
            break;
        }
    }
    let med = median(values)?;
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    Some(if sd > 0.0 && (mean - med).abs() / sd < 0.3 {
        2.5 * med - 1.5 * mean
    } else {
        med
    })
}

/// The compensated position of one sample: `r S / (S - S_B)` about the centre; `None` when
/// the feature's share `S - S_B` is not positive.
pub fn compensate_sample(x: f64, y: f64, sum: f64, background_sum_v: f64) -> Option<[f64; 2]> {
    let feature = sum - background_sum_v;
    (feature > 0.0).then(|| {
        let k = sum / feature;
        [x * k, y * k]
    })
}

fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    let m = *m;
    Some(if values.len().is_multiple_of(2) {
        let lower = values[..mid].iter().copied().fold(f64::MIN, f64::max);
        0.5 * (m + lower)
    } else {
        m
    })
}

/// The background seen in the image around one PSD's footprint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageEstimate {
    /// Sky level per pixel in the ring around the footprint.
    pub level: f64,
    /// The feature's light: the footprint's sum above `level`.
    pub feature_flux: f64,
    /// `level x footprint area / feature_flux`.
    pub fraction: f64,
    pub ring_pixels: usize,
}

/// Pixels between the footprint's edge and the ring where the level is measured (the feature's
/// spot near the edge must not reach the ring).
const RING_GUARD_PX: f64 = 3.0;
/// Fewest ring pixels that give a level.
const MIN_RING_PIXELS: usize = 16;

/// Measures the background around `cal`'s footprint (its active area, tiles included: a square
/// of `active_area_px` per tile along the sensor's axes, centred on `center_px`) in the
/// luminance `luma` of a `width` x `height` frame. The error says why it cannot.
pub fn measure_in_image(
    luma: &[f32],
    width: usize,
    height: usize,
    cal: &PsdCalibration,
) -> std::result::Result<ImageEstimate, String> {
    let side = cal
        .active_area_px
        .ok_or_else(|| "the calibration gives no active_area_px".to_string())?;
    let half = [
        0.5 * side * cal.tiles[0] as f64,
        0.5 * side * cal.tiles[1] as f64,
    ];
    let ring = (0.25 * side).max(4.0);
    let outer = [
        half[0] + RING_GUARD_PX + ring,
        half[1] + RING_GUARD_PX + ring,
    ];
    let (s, c) = cal.theta_rad.sin_cos();
    let [cx, cy] = cal.center_px;
    // Bounding boxes of the rotated footprint and of the ring.
    let extent = |h: [f64; 2]| {
        [
            (c * h[0]).abs() + (s * h[1]).abs(),
            (s * h[0]).abs() + (c * h[1]).abs(),
        ]
    };
    let e = extent(half);
    if cx - e[0] < -0.5
        || cy - e[1] < -0.5
        || cx + e[0] > width as f64 - 0.5
        || cy + e[1] > height as f64 - 0.5
    {
        return Err(format!(
            "the footprint ({:.1} x {:.1} px about ({cx:.1}, {cy:.1})) reaches outside the {width} x {height} frame",
            2.0 * half[0],
            2.0 * half[1]
        ));
    }
    let o = extent(outer);
    let x0 = (cx - o[0]).floor().max(0.0) as usize;
    let y0 = (cy - o[1]).floor().max(0.0) as usize;
    let x1 = ((cx + o[0]).ceil() as usize).min(width - 1);
    let y1 = ((cy + o[1]).ceil() as usize).min(height - 1);
    let mut ring_values = Vec::new();
    let (mut inside_sum, mut inside_count) = (0.0f64, 0usize);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            let (u, v) = ((c * dx + s * dy).abs(), (-s * dx + c * dy).abs());
            let z = luma[y * width + x] as f64;
            if u <= half[0] && v <= half[1] {
                inside_sum += z;
                inside_count += 1;
            } else if u <= outer[0]
                && v <= outer[1]
                && (u > half[0] + RING_GUARD_PX || v > half[1] + RING_GUARD_PX)
            {
                ring_values.push(z);
            }
        }
    }
    let ring_pixels = ring_values.len();
    if ring_pixels < MIN_RING_PIXELS {
        return Err(format!(
            "only {ring_pixels} pixels around the footprint are in the frame (at least {MIN_RING_PIXELS} needed)"
        ));
    }
    let level = sky_level(&mut ring_values).expect("not empty").max(0.0);
    let feature_flux = inside_sum - level * inside_count as f64;
    if feature_flux.is_nan() || feature_flux <= 0.0 {
        return Err(format!(
            "the footprint holds no light above the surrounding level {level:.4}"
        ));
    }
    Ok(ImageEstimate {
        level,
        feature_flux,
        fraction: level * 4.0 * half[0] * half[1] / feature_flux,
        ring_pixels,
    })
}

/// The blurred frame for the image method: luminance and size.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    pub luma: &'a [f32],
    pub width: usize,
    pub height: usize,
}

/// Estimates and removes the background of every track (module doc), over the samples of
/// `window`; returns each PSD's estimate and adds warnings to `readings`. Errors (before any
/// sample is changed) when `mode` asks for what the calibration, the stream or the image
/// cannot give, naming the field.
pub fn compensate(
    readings: &mut Readings,
    calibration: &Calibration,
    window: [f64; 2],
    mode: BackgroundMode,
    frame: Option<FrameView<'_>>,
) -> Result<BTreeMap<String, PsdBackground>> {
    let lo = readings.t.partition_point(|&s| s < window[0]);
    let hi = readings.t.partition_point(|&s| s <= window[1]);
    // What each track can use, checked before anything changes.
    let mut plans = Vec::with_capacity(readings.tracks.len());
    for track in &readings.tracks {
        let index = calibration
            .psds
            .iter()
            .position(|p| p.id == track.id)
            .expect("tracks come from calibrated channels");
        let cal = &calibration.psds[index];
        let by_sum = cal.feature_sum_v.is_some() && track.sum.is_some();
        let measure =
            |frame: FrameView<'_>| measure_in_image(frame.luma, frame.width, frame.height, cal);
        let plan = match mode {
            BackgroundMode::Sum => {
                if cal.feature_sum_v.is_none() {
                    return Err(Error::input(
                        "calibration",
                        format!("psds[{index}].feature_sum_v"),
                        format!("PSD '{}' has no feature-only sum, which background compensation from the sum needs (or choose background auto, image or none)", cal.id),
                    ));
                }
                if track.sum.is_none() {
                    return Err(Error::input(
                        "PSD stream",
                        format!("column '{}.sum'", cal.id),
                        "background compensation from the sum needs the sum output",
                    ));
                }
                Plan::Sum
            }
            BackgroundMode::Image => {
                if cal.active_area_px.is_none() {
                    return Err(Error::input(
                        "calibration",
                        format!("psds[{index}].active_area_px"),
                        format!("PSD '{}' has no active area in image pixels, which background compensation from the image needs (or choose background auto, sum or none)", cal.id),
                    ));
                }
                let Some(frame) = frame else {
                    return Err(Error::input(
                        "options",
                        "background",
                        "background compensation from the image needs the blurred image",
                    ));
                };
                Plan::Image(
                    measure(frame).map_err(|m| {
                        Error::input("image", format!("around PSD '{}'", cal.id), m)
                    })?,
                )
            }
            BackgroundMode::Auto if by_sum => Plan::Sum,
            BackgroundMode::Auto => match frame.filter(|_| cal.active_area_px.is_some()) {
                Some(frame) => match measure(frame) {
                    Ok(e) => Plan::Image(e),
                    Err(m) => Plan::Unmeasured(Some(format!(
                        "PSD '{}': background not measured in the image: {m}",
                        cal.id
                    ))),
                },
                None => Plan::Unmeasured(None),
            },
            BackgroundMode::None => Plan::Unmeasured(None),
        };
        plans.push(plan);
    }
    let mut out = BTreeMap::new();
    let mut warnings = Vec::new();
    let mut unmeasured = Vec::new();
    let mut shown: f64 = 0.0;
    for (track, plan) in readings.tracks.iter_mut().zip(plans) {
        let cal = calibration.psd(&track.id).expect("checked");
        let window_sums = |track: &Track| -> Vec<f64> {
            track.sum.as_ref().map_or(Vec::new(), |s| {
                (lo..hi).filter(|&j| track.valid[j]).map(|j| s[j]).collect()
            })
        };
        // The fraction the sum shows, with the calibration's feature-only sum.
        let by_sum = cal.feature_sum_v.and_then(|fs| {
            background_sum(&mut window_sums(track), fs).map(|(b, raw)| (fs, b, raw))
        });
        let entry = match plan {
            Plan::Sum => {
                let (fs, b, raw) =
                    by_sum.unwrap_or((cal.feature_sum_v.expect("planned"), 0.0, 0.0));
                if raw < -0.02 * fs {
                    warnings.push(format!(
                        "PSD '{}': the sum is {:.1} % below the feature-only sum of the calibration ({fs} V): the feature is dimmer than at calibration; no background assumed",
                        track.id,
                        -100.0 * raw / fs
                    ));
                }
                apply(track, cal, b, &mut readings.validity.invalid);
                PsdBackground {
                    method: BackgroundMethod::Sum,
                    fraction: Some(b / fs),
                    sum_v: Some(b),
                    image_level: None,
                }
            }
            Plan::Image(e) => {
                let f = e.fraction;
                let sum_v = match quantile(&mut window_sums(track), FULL_FEATURE_QUANTILE) {
                    Some(s) => {
                        let b = s * f / (1.0 + f);
                        apply(track, cal, b, &mut readings.validity.invalid);
                        Some(b)
                    }
                    None => {
                        for v in track.x.iter_mut().chain(track.y.iter_mut()) {
                            *v *= 1.0 + f;
                        }
                        None
                    }
                };
                PsdBackground {
                    method: BackgroundMethod::Image,
                    fraction: Some(f),
                    sum_v,
                    image_level: Some(e.level),
                }
            }
            Plan::Unmeasured(why) => {
                warnings.extend(why);
                let fraction = by_sum.map(|(fs, b, _)| b / fs);
                if let Some(f) = fraction.filter(|&f| f > SHOWN_FRACTION) {
                    let (fs, b, _) = by_sum.expect("fraction from the sum");
                    warnings.push(format!(
                        "PSD '{}': the sum shows background light at {:.1} % of the feature's (sum {:.3} V against {fs} V for the feature alone), not compensated (background {}); readings are pulled toward the sensor centre by 1 / {:.3}",
                        track.id,
                        100.0 * f,
                        fs + b,
                        mode.as_str(),
                        1.0 + f
                    ));
                } else if fraction.is_none() {
                    unmeasured.push(track.id.clone());
                }
                PsdBackground {
                    method: BackgroundMethod::None,
                    fraction,
                    sum_v: None,
                    image_level: None,
                }
            }
        };
        if let Some(f) = entry.fraction {
            shown = shown.max(f);
            if f > 1.0 && entry.method != BackgroundMethod::None {
                warnings.push(format!(
                    "PSD '{}': background light is {:.0} % of the feature's; compensation scales the PSD's noise by {:.2}",
                    track.id,
                    100.0 * f,
                    1.0 + f
                ));
            }
        }
        out.insert(track.id.clone(), entry);
    }
    if mode == BackgroundMode::Auto && shown > SHOWN_FRACTION {
        for id in unmeasured {
            warnings.push(format!(
                "PSD '{id}': background light is on the rig (up to {:.1} % of the feature's light on other PSDs) but nothing measures it here (no feature_sum_v in the calibration, nor active_area_px with an image): not compensated",
                100.0 * shown
            ));
        }
    }
    readings.warnings.extend(warnings);
    Ok(out)
}

enum Plan {
    Sum,
    Image(ImageEstimate),
    /// Not compensated; the warning to give when there is one.
    Unmeasured(Option<String>),
}

/// Removes `background_sum_v` from every valid sample of `track`; samples whose feature share
/// falls below the valid range become invalid.
fn apply(
    track: &mut Track,
    cal: &PsdCalibration,
    background_sum_v: f64,
    invalid: &mut BTreeMap<String, BTreeMap<InvalidReason, usize>>,
) {
    let sums = track
        .sum
        .as_ref()
        .expect("compensation from the sum has one");
    let counts = invalid.entry(track.id.clone()).or_default();
    for j in 0..track.x.len() {
        if !track.valid[j] {
            continue;
        }
        match compensate_sample(track.x[j], track.y[j], sums[j], background_sum_v) {
            Some([x, y]) if sums[j] - background_sum_v >= cal.sum_valid_v[0] => {
                track.x[j] = x;
                track.y[j] = y;
            }
            _ => {
                track.valid[j] = false;
                *counts.entry(InvalidReason::FeatureLost).or_default() += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::calibration::{CalibrationRecord, ImageSize, PsdRecord};
    use crate::sensor::{PsdChannel, PsdStream};

    fn calibration(feature_sum: Option<f64>, area: Option<f64>) -> Calibration {
        Calibration::from_record(&CalibrationRecord {
            image: ImageSize {
                width: 128,
                height: 128,
            },
            psds: vec![PsdRecord {
                id: "p".into(),
                scale_px_per_v: Some(3.2),
                theta_rad: Some(0.0),
                center_px: Some([64.0, 64.0]),
                feature_sum_v: feature_sum,
                active_area_px: area,
                ..Default::default()
            }],
            distortion: None,
            extra: Default::default(),
        })
        .unwrap()
    }

    /// Readings of a feature at `pos` volts with background `f` of its light: pulled toward the
    /// centre by 1 / (1 + f), the sum 2 (1 + f) V.
    fn readings(pos: &[[f64; 2]], f: f64, cal: &Calibration) -> Readings {
        let stream = PsdStream {
            t: (0..pos.len()).map(|i| i as f64).collect(),
            channels: vec![PsdChannel {
                id: "p".into(),
                tile: None,
                x: pos.iter().map(|p| p[0] / (1.0 + f)).collect(),
                y: pos.iter().map(|p| p[1] / (1.0 + f)).collect(),
                sum: Some(vec![2.0 * (1.0 + f); pos.len()]),
            }],
        };
        Readings::aggregate(&stream, cal)
    }

    #[test]
    fn the_sum_method_undoes_the_pull_toward_the_centre() {
        let pos = [[3.0, -2.0], [5.0, 1.0], [-4.0, 0.5]];
        let cal = calibration(Some(2.0), None);
        for f in [0.0, 0.1, 0.29, 1.5] {
            let mut r = readings(&pos, f, &cal);
            let bg = compensate(&mut r, &cal, [0.0, 2.0], BackgroundMode::Auto, None).unwrap();
            assert_eq!(bg["p"].method, BackgroundMethod::Sum);
            assert!((bg["p"].fraction.unwrap() - f).abs() < 1e-12, "{f}: {bg:?}");
            for (j, p) in pos.iter().enumerate() {
                assert!((r.tracks[0].x[j] - p[0]).abs() < 1e-12);
                assert!((r.tracks[0].y[j] - p[1]).abs() < 1e-12);
            }
            // Background above the feature's light works, with a warning.
            assert_eq!(
                f > 1.0,
                r.warnings.iter().any(|w| w.contains("150 %")),
                "{:?}",
                r.warnings
            );
        }
    }

    #[test]
    fn without_compensation_the_background_is_reported_and_warned_about() {
        let pos = [[3.0, -2.0]; 4];
        let cal = calibration(Some(2.0), None);
        let mut r = readings(&pos, 0.29, &cal);
        let bg = compensate(&mut r, &cal, [0.0, 3.0], BackgroundMode::None, None).unwrap();
        assert_eq!(bg["p"].method, BackgroundMethod::None);
        assert!((bg["p"].fraction.unwrap() - 0.29).abs() < 1e-12);
        assert!((r.tracks[0].x[0] - 3.0 / 1.29).abs() < 1e-12, "unchanged");
        assert!(
            r.warnings
                .iter()
                .any(|w| w.contains("29.0 %") && w.contains("not compensated")),
            "{:?}",
            r.warnings
        );
        // Nothing to measure with: nothing reported, nothing changed, no warning.
        let bare = calibration(None, None);
        let mut r = readings(&pos, 0.29, &bare);
        let bg = compensate(&mut r, &bare, [0.0, 3.0], BackgroundMode::Auto, None).unwrap();
        assert_eq!(bg["p"].fraction, None);
        assert!(r.warnings.is_empty());
    }

    #[test]
    fn a_feature_gone_under_the_background_is_invalid() {
        // Background of 1.5 times the feature's light: 3 V of sum without it.
        let cal = calibration(Some(2.0), None);
        let stream = PsdStream {
            t: vec![0.0, 1.0, 2.0],
            channels: vec![PsdChannel {
                id: "p".into(),
                tile: None,
                x: vec![1.0, 1.0, 0.0],
                y: vec![0.0, 0.0, 0.0],
                sum: Some(vec![5.0, 5.0, 3.0]),
            }],
        };
        let mut r = Readings::aggregate(&stream, &cal);
        assert!(
            r.tracks[0].valid.iter().all(|v| *v),
            "the sum alone looks valid"
        );
        compensate(&mut r, &cal, [0.0, 2.0], BackgroundMode::Sum, None).unwrap();
        assert_eq!(r.tracks[0].valid, vec![true, true, false]);
        assert_eq!(r.validity.invalid["p"][&InvalidReason::FeatureLost], 1);
        assert!((r.tracks[0].x[0] - 2.5).abs() < 1e-12);
    }

    #[test]
    fn explicit_modes_name_the_missing_field() {
        let pos = [[1.0, 1.0]; 2];
        let cal = calibration(None, None);
        let mut r = readings(&pos, 0.1, &cal);
        let err = compensate(&mut r, &cal, [0.0, 1.0], BackgroundMode::Sum, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("psds[0].feature_sum_v"), "{err}");
        let err = compensate(&mut r, &cal, [0.0, 1.0], BackgroundMode::Image, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("psds[0].active_area_px"), "{err}");
        let cal = calibration(None, Some(32.0));
        let err = compensate(&mut r, &cal, [0.0, 1.0], BackgroundMode::Image, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("background") && err.contains("image"), "{err}");
    }

    #[test]
    fn the_image_gives_the_level_around_the_footprint_and_the_feature_inside() {
        // A 32 px footprint at (64, 64) on a level of 0.01, a feature of flux 40 inside it.
        let (w, h) = (128, 128);
        let mut luma = vec![0.01f32; w * h];
        for (i, v) in [(60, 5.0f32), (61, 10.0), (62, 10.0), (63, 10.0), (64, 5.0)] {
            luma[64 * w + i] += v;
        }
        let cal = calibration(None, Some(32.0));
        let e = measure_in_image(&luma, w, h, &cal.psds[0]).unwrap();
        assert!((e.level - 0.01).abs() < 1e-6, "{e:?}");
        assert!((e.feature_flux - 40.0).abs() < 1e-3, "{e:?}");
        assert!((e.fraction - 0.01 * 1024.0 / 40.0).abs() < 1e-4, "{e:?}");
        // A footprint reaching outside the frame is refused, saying so.
        let mut near = cal.psds[0].clone();
        near.center_px = [10.0, 64.0];
        let err = measure_in_image(&luma, w, h, &near).unwrap_err();
        assert!(err.contains("outside"), "{err}");
    }
}
