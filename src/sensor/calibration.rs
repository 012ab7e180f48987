//! Volts-to-pixels calibration of each PSD (paper Appendix A, Eq. A1):
//! `[Px, Py] = (|P| / |V|) R(theta) [Vx, Vy] + centre`, derived from two (or more) still-rig
//! readings of an LED imaged at known pixel positions.
//!
//! The serde types here are the calibration JSON interchange format; `io::formats` reads and
//! writes files of it. Beside Eq. (A1) a PSD may record what background compensation needs
//! (`feature_sum_v`, the sum output with the tracking feature alone; `active_area_px`, its
//! footprint on the image), and whether it is an array of `tiles` (Eq. 21); the calibration
//! may carry a radial distortion model of the lens (`distortion`, see `sensor::distortion`).
//! Fields this program does not use (at the top level and per PSD) are kept in `extra`,
//! written back out by [`Calibration::to_record`] and named in the warnings.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::distortion::RadialDistortion;
use crate::geometry::pointfit::fit_similarity;
use crate::{Error, Result};

/// Frame size the calibration belongs to.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSize {
    pub width: u32,
    pub height: u32,
}

/// One still-rig reading: PSD voltage and the LED centroid in image pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibrationPair {
    pub volts: [f64; 2],
    pub px: [f64; 2],
}

/// One PSD as written in the calibration JSON: Appendix A pairs, or the derived values directly.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PsdRecord {
    pub id: String,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pairs: Vec<CalibrationPair>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scale_px_per_v: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center_px: Option<[f64; 2]>,
    /// Electrode spacing L in mm, needed only for streams of raw electrode currents (Eq. 1).
    #[serde(rename = "L_mm", default, skip_serializing_if = "Option::is_none")]
    pub l_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sum_valid_v: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range_v: Option<f64>,
    /// Sum output with the tracking feature alone on the sensor (room dark), volts: the
    /// reference background compensation compares the capture's sum with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_sum_v: Option<f64>,
    /// Side of the square active area (of one tile, for an array) in image pixels: the
    /// footprint around which background is measured in the image.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub active_area_px: Option<f64>,
    /// An array of `[u, v]` tiles (u along the sensor's x axis), aggregated by Eq. (21).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tiles: Option<[usize; 2]>,
    /// Fields this program does not use, as they were given.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// The fields of a PSD entry this program reads.
pub const PSD_FIELDS: [&str; 11] = [
    "id",
    "pairs",
    "scale_px_per_v",
    "theta_rad",
    "center_px",
    "L_mm",
    "sum_valid_v",
    "range_v",
    "feature_sum_v",
    "active_area_px",
    "tiles",
];

/// The calibration JSON document.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    pub image: ImageSize,
    pub psds: Vec<PsdRecord>,
    /// Radial lens distortion measured in advance (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distortion: Option<RadialDistortion>,
    /// Fields this program does not use, as they were given.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// The top-level fields of the calibration this program reads.
pub const CALIBRATION_FIELDS: [&str; 3] = ["image", "psds", "distortion"];

/// Default valid interval of the sum output (prototype: 1-6 V valid of 0-6 V).
pub const DEFAULT_SUM_VALID_V: [f64; 2] = [1.0, 6.0];
/// Default position range of the module output (prototype: -10..+10 V).
pub const DEFAULT_RANGE_V: f64 = 10.0;
/// Default electrode spacing (prototype: 4 mm x 4 mm active area).
pub const DEFAULT_L_MM: f64 = 4.0;
/// Most tiles one PSD array may have.
pub const MAX_TILES: usize = 256;

/// A PSD's derived calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PsdCalibration {
    pub id: String,
    pub scale_px_per_v: f64,
    pub theta_rad: f64,
    /// Pixel position of the sensor centre (0 V).
    pub center_px: [f64; 2],
    #[serde(rename = "L_mm")]
    pub l_mm: f64,
    pub sum_valid_v: [f64; 2],
    pub range_v: f64,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub pairs: Vec<CalibrationPair>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feature_sum_v: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub active_area_px: Option<f64>,
    /// `[u, v]` tiles; `[1, 1]` for a single PSD.
    pub tiles: [usize; 2],
    /// The record's fields this program does not use.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

impl PsdCalibration {
    /// Eq. (A1): PSD voltage to image pixel position.
    pub fn to_px(&self, vx: f64, vy: f64) -> [f64; 2] {
        let (s, c) = self.theta_rad.sin_cos();
        let k = self.scale_px_per_v;
        [
            self.center_px[0] + k * (c * vx - s * vy),
            self.center_px[1] + k * (s * vx + c * vy),
        ]
    }

    /// Whether this PSD is an array of more than one tile.
    pub fn is_array(&self) -> bool {
        self.tiles != [1, 1]
    }

    /// Half-range of the position (volts from the centre to the outer edge) along x and y: the
    /// module's range for a single PSD, `tiles x range_v` for an array (each tile's output spans
    /// `2 range_v` over its side, so Eq. 21's tile offset `L` is `2 range_v` in volts).
    pub fn half_range_v(&self) -> [f64; 2] {
        [
            self.tiles[0] as f64 * self.range_v,
            self.tiles[1] as f64 * self.range_v,
        ]
    }

    /// Inverse of [`Self::to_px`]: the voltage a PSD reads for a spot at pixel `p`.
    pub fn to_volts(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.theta_rad.sin_cos();
        let dx = (p[0] - self.center_px[0]) / self.scale_px_per_v;
        let dy = (p[1] - self.center_px[1]) / self.scale_px_per_v;
        [c * dx + s * dy, -s * dx + c * dy]
    }
}

/// The rig's calibration: frame size, one entry per PSD, and the lens's radial distortion.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Calibration {
    pub image: ImageSize,
    pub psds: Vec<PsdCalibration>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distortion: Option<RadialDistortion>,
    /// The record's top-level fields this program does not use.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

impl Calibration {
    /// Validates a record and derives scale, angle and centre for each PSD.
    pub fn from_record(record: &CalibrationRecord) -> Result<Self> {
        if record.image.width == 0 || record.image.height == 0 {
            return Err(Error::input(
                "calibration",
                "image",
                "width and height must be positive",
            ));
        }
        if record.psds.is_empty() {
            return Err(Error::input("calibration", "psds", "no PSD listed"));
        }
        let mut psds = Vec::with_capacity(record.psds.len());
        for (i, p) in record.psds.iter().enumerate() {
            if p.id.is_empty() {
                return Err(Error::input(
                    "calibration",
                    format!("psds[{i}].id"),
                    "empty id",
                ));
            }
            if record.psds[..i].iter().any(|q| q.id == p.id) {
                return Err(Error::Calibration {
                    psd: p.id.clone(),
                    message: "id listed twice".into(),
                });
            }
            psds.push(derive_psd(p)?);
        }
        if let Some(d) = &record.distortion {
            d.check(
                record.image.width as f64,
                record.image.height as f64,
                "calibration",
                "distortion",
            )?;
        }
        Ok(Calibration {
            image: record.image,
            psds,
            distortion: record.distortion,
            extra: record.extra.clone(),
        })
    }

    /// The record to write back: pairs where known, and the derived values always.
    pub fn to_record(&self) -> CalibrationRecord {
        CalibrationRecord {
            image: self.image,
            psds: self
                .psds
                .iter()
                .map(|p| PsdRecord {
                    id: p.id.clone(),
                    pairs: p.pairs.clone(),
                    scale_px_per_v: Some(p.scale_px_per_v),
                    theta_rad: Some(p.theta_rad),
                    center_px: Some(p.center_px),
                    l_mm: Some(p.l_mm),
                    sum_valid_v: Some(p.sum_valid_v),
                    range_v: Some(p.range_v),
                    feature_sum_v: p.feature_sum_v,
                    active_area_px: p.active_area_px,
                    tiles: p.is_array().then_some(p.tiles),
                    extra: p.extra.clone(),
                })
                .collect(),
            distortion: self.distortion,
            extra: self.extra.clone(),
        }
    }

    /// One warning per field the record gave that this program does not use.
    pub fn warnings(&self) -> Vec<String> {
        use crate::io::formats::unused_field_warnings;
        let mut out = unused_field_warnings("calibration", &self.extra, &CALIBRATION_FIELDS);
        for p in &self.psds {
            out.extend(unused_field_warnings(
                &format!("calibration psds[id={}]", p.id),
                &p.extra,
                &PSD_FIELDS,
            ));
        }
        out
    }

    /// The calibration of PSD `id`.
    pub fn psd(&self, id: &str) -> Option<&PsdCalibration> {
        self.psds.iter().find(|p| p.id == id)
    }
}

fn calib_err(psd: &str, message: impl Into<String>) -> Error {
    Error::Calibration {
        psd: psd.to_string(),
        message: message.into(),
    }
}

/// Smallest |V| (volts) and |P| (pixels) between two pairs that still defines a calibration.
const MIN_PAIR_SEPARATION: f64 = 1e-6;

fn derive_psd(p: &PsdRecord) -> Result<PsdCalibration> {
    let id = p.id.as_str();
    let range_v = p.range_v.unwrap_or(DEFAULT_RANGE_V);
    let sum_valid_v = p.sum_valid_v.unwrap_or(DEFAULT_SUM_VALID_V);
    let l_mm = p.l_mm.unwrap_or(DEFAULT_L_MM);
    if !(range_v.is_finite() && range_v > 0.0) {
        return Err(calib_err(
            id,
            format!("range_v must be positive and finite, got {range_v}"),
        ));
    }
    if !(sum_valid_v.iter().all(|v| v.is_finite()) && sum_valid_v[0] < sum_valid_v[1]) {
        return Err(calib_err(
            id,
            format!("sum_valid_v must be an increasing finite interval, got {sum_valid_v:?}"),
        ));
    }
    if !(l_mm.is_finite() && l_mm > 0.0) {
        return Err(calib_err(
            id,
            format!("L_mm must be positive and finite, got {l_mm}"),
        ));
    }
    for (field, v) in [
        ("feature_sum_v", p.feature_sum_v),
        ("active_area_px", p.active_area_px),
    ] {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0) {
                return Err(calib_err(
                    id,
                    format!("{field} must be positive and finite, got {v}"),
                ));
            }
        }
    }
    let tiles = p.tiles.unwrap_or([1, 1]);
    if tiles[0] == 0 || tiles[1] == 0 || tiles[0].saturating_mul(tiles[1]) > MAX_TILES {
        return Err(calib_err(
            id,
            format!(
                "tiles must be [u, v] with at least one tile each way and at most {MAX_TILES} in all, got {tiles:?}"
            ),
        ));
    }
    let direct = match (p.scale_px_per_v, p.theta_rad, p.center_px) {
        (Some(s), Some(t), Some(c)) => {
            if !(s.is_finite() && s > 0.0 && t.is_finite() && c.iter().all(|v| v.is_finite())) {
                return Err(calib_err(
                    id,
                    "scale_px_per_v must be positive; theta_rad and center_px finite",
                ));
            }
            Some((s, t, c))
        }
        (None, None, None) => None,
        _ => {
            return Err(calib_err(
                id,
                "give scale_px_per_v, theta_rad and center_px together, or pairs",
            ))
        }
    };
    let derived = if p.pairs.is_empty() {
        None
    } else {
        Some(fit_pairs(id, &p.pairs)?)
    };
    let (scale, theta, center) = match (derived, direct) {
        (Some(d), Some(g)) => {
            let dtheta = (d.1 - g.1 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            let close = (d.0 - g.0).abs() <= 1e-6 * g.0
                && dtheta.abs() <= 1e-6
                && (d.2[0] - g.2[0]).hypot(d.2[1] - g.2[1]) <= 1e-3;
            if !close {
                return Err(calib_err(
                    id,
                    format!(
                        "pairs give scale {:.6}, theta {:.6}, centre {:?}, which disagree with the values given ({:.6}, {:.6}, {:?})",
                        d.0, d.1, d.2, g.0, g.1, g.2
                    ),
                ));
            }
            d
        }
        (Some(d), None) => d,
        (None, Some(g)) => g,
        (None, None) => return Err(calib_err(id, "neither pairs nor scale/theta/centre given")),
    };
    Ok(PsdCalibration {
        id: id.to_string(),
        scale_px_per_v: scale,
        theta_rad: theta,
        center_px: center,
        l_mm,
        sum_valid_v,
        range_v,
        pairs: p.pairs.clone(),
        feature_sum_v: p.feature_sum_v,
        active_area_px: p.active_area_px,
        tiles,
        extra: p.extra.clone(),
    })
}

/// Appendix A from two pairs: V = v2 - v1, P = p2 - p1, scale |P|/|V|, theta the angle from V
/// to P, centre the pixel of 0 V. With more pairs the same similarity is fitted by least squares,
/// which reduces to Appendix A for two.
fn fit_pairs(id: &str, pairs: &[CalibrationPair]) -> Result<(f64, f64, [f64; 2])> {
    if pairs.len() < 2 {
        return Err(calib_err(id, "at least two pairs are needed (Appendix A)"));
    }
    for (i, q) in pairs.iter().enumerate() {
        if !q.volts.iter().chain(q.px.iter()).all(|v| v.is_finite()) {
            return Err(calib_err(id, format!("pairs[{i}] has a non-finite value")));
        }
    }
    let volts: Vec<[f64; 2]> = pairs.iter().map(|q| q.volts).collect();
    let px: Vec<[f64; 2]> = pairs.iter().map(|q| q.px).collect();
    let spread = |pts: &[[f64; 2]]| {
        pts.iter()
            .flat_map(|a| pts.iter().map(move |b| (a[0] - b[0]).hypot(a[1] - b[1])))
            .fold(0.0, f64::max)
    };
    let (spread_v, spread_p) = (spread(&volts), spread(&px));
    if spread_v < MIN_PAIR_SEPARATION {
        return Err(calib_err(id, format!("the pairs' voltages coincide (|V| = {spread_v:.3e} V): the LED must be imaged at two distinct places")));
    }
    if spread_p < MIN_PAIR_SEPARATION {
        return Err(calib_err(
            id,
            format!("the pairs' pixel positions coincide (|P| = {spread_p:.3e} px)"),
        ));
    }
    let m = fit_similarity(&volts, &px)
        .ok_or_else(|| calib_err(id, "pairs give no usable similarity"))?;
    let scale = m.a.hypot(m.d);
    let theta = m.d.atan2(m.a);
    if !(scale.is_finite() && scale > 0.0) {
        return Err(calib_err(id, "pairs give no usable scale"));
    }
    Ok((scale, theta, [m.c, m.f]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record_with_pairs(pairs: Vec<CalibrationPair>) -> CalibrationRecord {
        CalibrationRecord {
            image: ImageSize {
                width: 100,
                height: 80,
            },
            psds: vec![PsdRecord {
                id: "a".into(),
                pairs,
                ..Default::default()
            }],
            distortion: None,
            extra: Map::new(),
        }
    }

    #[test]
    fn two_pairs_recover_known_scale_theta_and_centre() {
        let truth = PsdCalibration {
            id: "a".into(),
            scale_px_per_v: 22.5,
            theta_rad: 0.03,
            center_px: [40.0, -12.0],
            l_mm: 4.0,
            sum_valid_v: DEFAULT_SUM_VALID_V,
            range_v: 10.0,
            pairs: vec![],
            feature_sum_v: None,
            active_area_px: None,
            tiles: [1, 1],
            extra: Map::new(),
        };
        let v1 = [-3.0, 1.5];
        let v2 = [4.0, -2.0];
        let pairs = vec![
            CalibrationPair {
                volts: v1,
                px: truth.to_px(v1[0], v1[1]),
            },
            CalibrationPair {
                volts: v2,
                px: truth.to_px(v2[0], v2[1]),
            },
        ];
        let cal = Calibration::from_record(&record_with_pairs(pairs)).unwrap();
        let p = &cal.psds[0];
        assert!((p.scale_px_per_v - 22.5).abs() < 1e-9);
        assert!((p.theta_rad - 0.03).abs() < 1e-12);
        assert!((p.center_px[0] - 40.0).abs() < 1e-9 && (p.center_px[1] + 12.0).abs() < 1e-9);
        let back = p.to_volts(p.to_px(1.25, -0.5));
        assert!((back[0] - 1.25).abs() < 1e-12 && (back[1] + 0.5).abs() < 1e-12);
        // The written record derives to the same calibration.
        assert_eq!(Calibration::from_record(&cal.to_record()).unwrap(), cal);
    }

    #[test]
    fn degenerate_pairs_are_rejected_naming_the_psd() {
        let same = CalibrationPair {
            volts: [1.0, 1.0],
            px: [10.0, 10.0],
        };
        let err = Calibration::from_record(&record_with_pairs(vec![same, same])).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("PSD 'a'") && msg.contains("coincide"), "{msg}");
        let nan = CalibrationPair {
            volts: [f64::NAN, 1.0],
            px: [10.0, 10.0],
        };
        let other = CalibrationPair {
            volts: [2.0, 1.0],
            px: [30.0, 10.0],
        };
        let msg = Calibration::from_record(&record_with_pairs(vec![nan, other]))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("PSD 'a'") && msg.contains("non-finite"),
            "{msg}"
        );
        let msg = Calibration::from_record(&record_with_pairs(vec![other]))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("two pairs"), "{msg}");
    }

    #[test]
    fn the_extension_fields_are_kept_and_checked() {
        let mut record = record_with_pairs(vec![]);
        record.psds[0].scale_px_per_v = Some(2.0);
        record.psds[0].theta_rad = Some(0.0);
        record.psds[0].center_px = Some([50.0, 40.0]);
        record.psds[0].feature_sum_v = Some(3.5);
        record.psds[0].active_area_px = Some(40.0);
        record.psds[0].tiles = Some([3, 2]);
        record.distortion = Some(RadialDistortion {
            k1: 0.02,
            k2: 0.0,
            k3: 0.0,
            center_px: [50.0, 40.0],
            focal_px: 100.0,
        });
        let cal = Calibration::from_record(&record).unwrap();
        let p = &cal.psds[0];
        assert!(p.is_array());
        assert_eq!(p.half_range_v(), [30.0, 20.0]);
        assert_eq!((p.feature_sum_v, p.active_area_px), (Some(3.5), Some(40.0)));
        // Written back as given.
        let back = cal.to_record();
        assert_eq!(back.psds[0].tiles, Some([3, 2]));
        assert_eq!(back.distortion, record.distortion);
        assert_eq!(Calibration::from_record(&back).unwrap(), cal);
        for (tiles, what) in [([0, 2], "tiles"), ([20, 20], "at most 256")] {
            let mut bad = record.clone();
            bad.psds[0].tiles = Some(tiles);
            let msg = Calibration::from_record(&bad).unwrap_err().to_string();
            assert!(msg.contains("PSD 'a'") && msg.contains(what), "{msg}");
        }
        let mut bad = record.clone();
        bad.psds[0].feature_sum_v = Some(-1.0);
        let msg = Calibration::from_record(&bad).unwrap_err().to_string();
        assert!(msg.contains("feature_sum_v"), "{msg}");
        let mut bad = record;
        bad.distortion.as_mut().unwrap().k1 = -2.0;
        let msg = Calibration::from_record(&bad).unwrap_err().to_string();
        assert!(
            msg.contains("distortion.k1") && msg.contains("folds"),
            "{msg}"
        );
    }
}
