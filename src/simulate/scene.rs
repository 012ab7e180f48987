//! The scene file (TOML): source, rig, motion and the effects to simulate. Every effect is an
//! optional table, absent unless named; `docs/scene-format.md` is the reference for every field.
//!
//! [`Scene::load`] parses and validates a file; errors name the file and the field (or line and
//! column for syntax errors). Relative paths in the file are resolved against its folder.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::motion::MotionSpec;
use super::starfield::FluxDistribution;
use crate::sensor::calibration::{DEFAULT_L_MM, DEFAULT_RANGE_V, DEFAULT_SUM_VALID_V, MAX_TILES};
use crate::sensor::RadialDistortion;
use crate::{Error, Result};

/// A parsed and validated scene, with the folder its relative paths are resolved against.
#[derive(Debug, Clone)]
pub struct LoadedScene {
    pub scene: Scene,
    /// Name of the scene file, for error messages and the manifest.
    pub name: String,
    pub base_dir: PathBuf,
}

/// The scene file's top level.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Seed of every random draw (starfield, noise); a run is reproducible from the file.
    #[serde(default)]
    pub seed: u64,
    /// Instants the blurred image integrates over (mid-points of equal steps of the exposure).
    #[serde(default = "default_time_steps")]
    pub time_steps: usize,
    /// Canvas margin around the frame in pixels; default: the largest motion of any frame point
    /// plus the spot widths, so all light that reaches the frame is on the canvas.
    #[serde(default)]
    pub margin_px: Option<usize>,
    pub source: Source,
    pub rig: Rig,
    pub motion: MotionSpec,
    #[serde(default)]
    pub effects: Effects,
}

fn default_time_steps() -> usize {
    500
}

/// The sharp scene.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Source {
    /// An image file (PNG or TIFF, gray or RGB, 8/16-bit), centred on the frame and mirrored
    /// where it does not cover the canvas.
    Image { path: PathBuf },
    /// Gaussian stars at uniformly random positions over the canvas, on a dark background.
    Starfield {
        count: usize,
        flux: FluxDistribution,
        /// Standard deviation of the optical spot in pixels.
        spot_sigma_px: f64,
    },
}

/// Camera and PSD plate.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rig {
    pub width: usize,
    pub height: usize,
    #[serde(default = "default_exposure")]
    pub exposure_s: f64,
    #[serde(default = "default_rate")]
    pub sample_rate_hz: f64,
    /// Camera bit depth: 8 writes 8-bit PNGs, more writes 16-bit PNGs.
    #[serde(default = "default_bit_depth")]
    pub bit_depth: u8,
    #[serde(rename = "psd", default)]
    pub psds: Vec<PsdSpec>,
    /// Arrays of PSD tiles, each tracking one feature by Eq. (21); absent unless named.
    #[serde(rename = "psd_array", default)]
    pub psd_arrays: Vec<PsdArraySpec>,
    /// Radial distortion of the lens in front of camera and PSD plate; absent unless named.
    #[serde(default)]
    pub distortion: Option<RadialDistortion>,
}

impl Rig {
    /// Every sensor: the single PSDs, then the arrays (as a `PsdSpec` with their `tiles`).
    pub fn sensors(&self) -> Vec<PsdSpec> {
        self.psds
            .iter()
            .cloned()
            .chain(self.psd_arrays.iter().map(PsdArraySpec::sensor))
            .collect()
    }
}

fn default_exposure() -> f64 {
    2.0
}
fn default_rate() -> f64 {
    15_000.0
}
fn default_bit_depth() -> u8 {
    8
}

/// One PSD and the tracking feature (a bright Gaussian spot) imaged onto its centre.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PsdSpec {
    pub id: String,
    /// Frame pixel of the sensor centre; the tracking feature starts there.
    pub position_px: [f64; 2],
    /// Side of the square active area in image pixels. With `scale_px_per_v` one determines the
    /// other (`active_area_px = 2 * range_v * scale_px_per_v`: the position range spans the area).
    #[serde(default)]
    pub active_area_px: Option<f64>,
    /// True calibration scale (Eq. A1), pixels per volt.
    #[serde(default)]
    pub scale_px_per_v: Option<f64>,
    /// Mounting misalignment: angle from the sensor's axes to the image axes, degrees.
    #[serde(default)]
    pub mounting_angle_deg: f64,
    #[serde(rename = "L_mm", default = "default_l_mm")]
    pub l_mm: f64,
    #[serde(default = "default_range")]
    pub range_v: f64,
    #[serde(default = "default_sum_valid")]
    pub sum_valid_v: [f64; 2],
    /// Sum output with the whole tracking feature on the sensor and no background.
    #[serde(default = "default_sum")]
    pub sum_v: f64,
    /// Peak intensity of the tracking feature (full scale 1).
    #[serde(default = "default_feature_peak")]
    pub feature_peak: f64,
    #[serde(default = "default_feature_sigma")]
    pub feature_sigma_px: f64,
    /// `[u, v]` tiles of an array (`[[rig.psd_array]]`); `[1, 1]` for a single PSD.
    #[serde(skip, default = "one_tile")]
    pub tiles: [usize; 2],
}

fn one_tile() -> [usize; 2] {
    [1, 1]
}

/// An array of `tiles = [u, v]` abutting PSD tiles centred on `position_px`, tracking the
/// feature imaged there (Eq. 21). The fields are those of a PSD, per tile: `active_area_px`
/// and `scale_px_per_v` are one tile's, `sum_v` is the sum of the whole feature on one tile.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PsdArraySpec {
    pub id: String,
    /// Frame pixel of the array's centre; the tracking feature starts there.
    pub position_px: [f64; 2],
    pub tiles: [usize; 2],
    #[serde(default)]
    pub active_area_px: Option<f64>,
    #[serde(default)]
    pub scale_px_per_v: Option<f64>,
    #[serde(default)]
    pub mounting_angle_deg: f64,
    #[serde(rename = "L_mm", default = "default_l_mm")]
    pub l_mm: f64,
    #[serde(default = "default_range")]
    pub range_v: f64,
    #[serde(default = "default_sum_valid")]
    pub sum_valid_v: [f64; 2],
    #[serde(default = "default_sum")]
    pub sum_v: f64,
    #[serde(default = "default_feature_peak")]
    pub feature_peak: f64,
    #[serde(default = "default_feature_sigma")]
    pub feature_sigma_px: f64,
}

impl PsdArraySpec {
    /// The array as a sensor of the rig.
    pub fn sensor(&self) -> PsdSpec {
        PsdSpec {
            id: self.id.clone(),
            position_px: self.position_px,
            active_area_px: self.active_area_px,
            scale_px_per_v: self.scale_px_per_v,
            mounting_angle_deg: self.mounting_angle_deg,
            l_mm: self.l_mm,
            range_v: self.range_v,
            sum_valid_v: self.sum_valid_v,
            sum_v: self.sum_v,
            feature_peak: self.feature_peak,
            feature_sigma_px: self.feature_sigma_px,
            tiles: self.tiles,
        }
    }
}

fn default_l_mm() -> f64 {
    DEFAULT_L_MM
}
fn default_range() -> f64 {
    DEFAULT_RANGE_V
}
fn default_sum_valid() -> [f64; 2] {
    DEFAULT_SUM_VALID_V
}
fn default_sum() -> f64 {
    4.0
}
fn default_feature_peak() -> f64 {
    1.0
}
fn default_feature_sigma() -> f64 {
    1.5
}

/// Active-area side used when neither it nor the scale is given.
pub const DEFAULT_ACTIVE_AREA_PX: f64 = 64.0;

impl PsdSpec {
    /// Side of the active area and calibration scale, each derived from the other when missing.
    pub fn area_and_scale(&self) -> (f64, f64) {
        match (self.active_area_px, self.scale_px_per_v) {
            (Some(a), Some(s)) => (a, s),
            (Some(a), None) => (a, a / (2.0 * self.range_v)),
            (None, Some(s)) => (2.0 * self.range_v * s, s),
            (None, None) => (
                DEFAULT_ACTIVE_AREA_PX,
                DEFAULT_ACTIVE_AREA_PX / (2.0 * self.range_v),
            ),
        }
    }

    /// Integrated intensity of the tracking feature.
    pub fn feature_flux(&self) -> f64 {
        gaussian_flux(self.feature_peak, self.feature_sigma_px)
    }
}

/// Integrated intensity of a Gaussian spot of peak `peak` and width `sigma`.
pub fn gaussian_flux(peak: f64, sigma: f64) -> f64 {
    peak * std::f64::consts::TAU * sigma * sigma
}

/// The effects, each absent unless named.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Effects {
    #[serde(default)]
    pub background: Option<Background>,
    #[serde(default)]
    pub read_noise: Option<ReadNoise>,
    #[serde(default)]
    pub photon_noise: Option<PhotonNoise>,
    #[serde(default)]
    pub psd_noise: Option<PsdNoise>,
    #[serde(default)]
    pub spot_leaves_area: Option<SpotLeavesArea>,
    #[serde(default)]
    pub crossing: Vec<Crossing>,
    #[serde(default)]
    pub saturation: Option<Saturation>,
    #[serde(default)]
    pub quantisation: Option<Quantisation>,
    #[serde(default)]
    pub saturated_tile: Vec<SaturatedTile>,
}

/// A tile of a PSD array blinded over an interval (a glint, a bright source): its sum output
/// sits above its valid range and its position outputs at the range.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaturatedTile {
    /// The array's id.
    pub psd: String,
    /// `[u, v]`, from 1.
    pub tile: [usize; 2],
    #[serde(default)]
    pub start_s: f64,
    /// Default: the end of the exposure.
    #[serde(default)]
    pub end_s: Option<f64>,
}

/// Uniform background light over image and PSD plate.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Background {
    /// Intensity per pixel, full scale 1.
    pub level: f64,
}

/// Gaussian read noise of the camera.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReadNoise {
    /// Standard deviation, full scale 1.
    pub sigma: f64,
}

/// Poisson photon noise; full scale corresponds to `full_well_e` electrons.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhotonNoise {
    pub full_well_e: f64,
}

/// Gaussian electronic noise on the PSD outputs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PsdNoise {
    /// On each position output, volts.
    pub sigma_v: f64,
    /// On the sum output, volts; default `sigma_v`.
    #[serde(default)]
    pub sum_sigma_v: Option<f64>,
}

/// The finite active area: light off the sensor is lost (the sum drops) and the reading is the
/// centroid of what remains (the position runs to the edge, and clamps at the output range).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpotLeavesArea {
    /// PSDs affected; default all.
    #[serde(default)]
    pub psds: Option<Vec<String>>,
}

/// A second bright feature in the scene, `offset_px` from a PSD's tracking feature at exposure
/// start. It moves with the scene; its light counts on the PSD only while it is on the active
/// area, so the motion can carry it on while the tracked feature moves off (the pathological
/// case of section 2).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Crossing {
    pub psd: String,
    pub offset_px: [f64; 2],
    /// Peak intensity; default the PSD's `feature_peak`.
    #[serde(default)]
    pub peak: Option<f64>,
    /// Spot width; default the PSD's `feature_sigma_px`.
    #[serde(default)]
    pub sigma_px: Option<f64>,
}

/// The camera saturates at `level` (full scale 1).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Saturation {
    #[serde(default = "default_saturation")]
    pub level: f64,
}

fn default_saturation() -> f64 {
    1.0
}

/// Analogue-to-digital quantisation of the camera (`image_bits`, default the rig's bit depth)
/// and of the PSD outputs (`psd_bits` over the position range; none unless given).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Quantisation {
    #[serde(default)]
    pub image_bits: Option<u8>,
    #[serde(default)]
    pub psd_bits: Option<u8>,
}

impl Crossing {
    /// Peak and width of the crossing feature, with the PSD's feature as default.
    pub fn spot(&self, psd: &PsdSpec) -> (f64, f64) {
        (
            self.peak.unwrap_or(psd.feature_peak),
            self.sigma_px.unwrap_or(psd.feature_sigma_px),
        )
    }
}

impl LoadedScene {
    /// Reads, parses and validates a scene file.
    pub fn load(path: &Path) -> Result<Self> {
        let name = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|e| Error::io(format!("reading {name}"), e))?;
        let base_dir = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        Self::parse(&text, &name, base_dir)
    }

    /// Parses and validates scene text; `name` labels errors, `base_dir` resolves paths.
    pub fn parse(text: &str, name: &str, base_dir: PathBuf) -> Result<Self> {
        let scene: Scene = toml::from_str(text).map_err(|e| {
            let location = match e.span() {
                Some(span) => {
                    let before = &text[..span.start.min(text.len())];
                    let line = before.matches('\n').count() + 1;
                    let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
                    format!("line {line}, column {column}")
                }
                None => "document".to_string(),
            };
            Error::input(name, location, e.message().to_string())
        })?;
        scene.validate(name)?;
        Ok(LoadedScene {
            scene,
            name: name.to_string(),
            base_dir,
        })
    }

    /// A path from the scene file, resolved against its folder.
    pub fn resolve(&self, path: &Path) -> PathBuf {
        if path.is_absolute() {
            path.to_path_buf()
        } else {
            self.base_dir.join(path)
        }
    }
}

/// Largest frame side the simulator accepts (as the image reader's limit).
const MAX_SIDE: usize = 32_768;
/// Narrowest spot width in pixels (narrower spots carry no representable flux).
const MIN_SPOT_SIGMA_PX: f64 = 0.01;
const SPOT_WIDTH_RULE: &str = "must be a width of at least 0.01 px";

fn spot_width(sigma: f64) -> bool {
    sigma.is_finite() && sigma >= MIN_SPOT_SIGMA_PX
}

/// Largest noise standard deviation (full scale, or volts).
const MAX_NOISE: f64 = 1e6;
/// Largest number of PSD samples in one stream.
const MAX_SAMPLES: f64 = 50_000_000.0;

impl Scene {
    /// Checks every value a simulation relies on; the error names the field.
    pub fn validate(&self, name: &str) -> Result<()> {
        let bad = |field: String, msg: String| Err(Error::input(name, field, msg));
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if self.time_steps == 0 || self.time_steps > 1_000_000 {
            return bad(
                "time_steps".into(),
                "must be between 1 and 1,000,000".into(),
            );
        }
        let rig = &self.rig;
        if rig.width < 2 || rig.height < 2 || rig.width > MAX_SIDE || rig.height > MAX_SIDE {
            return bad(
                "rig.width/rig.height".into(),
                format!("frame sides must be between 2 and {MAX_SIDE} pixels"),
            );
        }
        if !positive(rig.exposure_s) {
            return bad("rig.exposure_s".into(), "must be positive".into());
        }
        if !positive(rig.sample_rate_hz) {
            return bad("rig.sample_rate_hz".into(), "must be positive".into());
        }
        if rig.exposure_s * rig.sample_rate_hz < 1.0 {
            return bad(
                "rig.sample_rate_hz".into(),
                "the exposure must span at least one sample interval".into(),
            );
        }
        if rig.exposure_s * rig.sample_rate_hz > MAX_SAMPLES {
            return bad(
                "rig.sample_rate_hz".into(),
                format!("exposure x rate exceeds {MAX_SAMPLES} samples"),
            );
        }
        if !(1..=16).contains(&rig.bit_depth) {
            return bad("rig.bit_depth".into(), "must be between 1 and 16".into());
        }
        if rig.psds.is_empty() && rig.psd_arrays.is_empty() {
            return bad(
                "rig.psd".into(),
                "at least one [[rig.psd]] or [[rig.psd_array]] is needed".into(),
            );
        }
        let sensors = rig.sensors();
        let field_names: Vec<String> = (0..rig.psds.len())
            .map(|i| format!("rig.psd[{i}]"))
            .chain((0..rig.psd_arrays.len()).map(|i| format!("rig.psd_array[{i}]")))
            .collect();
        for (i, (p, prefix)) in sensors.iter().zip(&field_names).enumerate() {
            let f = |field: &str| format!("{prefix}.{field}");
            if p.id.is_empty() || p.id.contains([',', '.']) {
                return bad(f("id"), "must be non-empty, without ',' or '.'".into());
            }
            if sensors[..i].iter().any(|q| q.id == p.id) {
                return bad(f("id"), format!("'{}' is listed twice", p.id));
            }
            if !p.position_px.iter().all(|v| v.is_finite()) {
                return bad(f("position_px"), "must be finite".into());
            }
            let [nu, nv] = p.tiles;
            if nu == 0 || nv == 0 || nu.saturating_mul(nv) > MAX_TILES {
                return bad(
                    f("tiles"),
                    format!("needs at least one tile each way and at most {MAX_TILES} in all"),
                );
            }
            for (field, v) in [
                ("active_area_px", p.active_area_px),
                ("scale_px_per_v", p.scale_px_per_v),
            ] {
                if v.is_some_and(|v| !positive(v)) {
                    return bad(f(field), "must be positive".into());
                }
            }
            if let (Some(a), Some(s)) = (p.active_area_px, p.scale_px_per_v) {
                let implied = 2.0 * p.range_v * s;
                if (a - implied).abs() > 1e-9 * a {
                    return bad(
                        f("scale_px_per_v"),
                        format!("{s} px/V spans {implied} px over the ±{} V range, but active_area_px is {a}; give one of them", p.range_v),
                    );
                }
            }
            if !p.mounting_angle_deg.is_finite() {
                return bad(f("mounting_angle_deg"), "must be finite".into());
            }
            for (field, v) in [
                ("L_mm", p.l_mm),
                ("range_v", p.range_v),
                ("sum_v", p.sum_v),
                ("feature_peak", p.feature_peak),
            ] {
                if !positive(v) {
                    return bad(f(field), "must be positive".into());
                }
            }
            if !spot_width(p.feature_sigma_px) {
                return bad(f("feature_sigma_px"), SPOT_WIDTH_RULE.into());
            }
            if !(p.sum_valid_v.iter().all(|v| v.is_finite()) && p.sum_valid_v[0] < p.sum_valid_v[1])
            {
                return bad(f("sum_valid_v"), "must be an increasing interval".into());
            }
        }
        if let Some(d) = &rig.distortion {
            d.check(rig.width as f64, rig.height as f64, name, "rig.distortion")?;
        }
        match &self.source {
            Source::Image { path } if path.as_os_str().is_empty() => {
                return bad("source.path".into(), "is empty".into())
            }
            Source::Image { .. } => {}
            Source::Starfield {
                count,
                flux,
                spot_sigma_px,
            } => {
                if *count > 10_000_000 {
                    return bad("source.count".into(), "at most 10,000,000 stars".into());
                }
                if !spot_width(*spot_sigma_px) {
                    return bad("source.spot_sigma_px".into(), SPOT_WIDTH_RULE.into());
                }
                flux.validate(name)?;
            }
        }
        self.motion.validate(name)?;
        let e = &self.effects;
        if let Some(b) = &e.background {
            if !non_negative(b.level) {
                return bad("effects.background.level".into(), "must be >= 0".into());
            }
        }
        let noise_level = |v: f64| non_negative(v) && v <= MAX_NOISE;
        if let Some(r) = &e.read_noise {
            if !noise_level(r.sigma) {
                return bad(
                    "effects.read_noise.sigma".into(),
                    format!("must be between 0 and {MAX_NOISE}"),
                );
            }
        }
        if let Some(p) = &e.photon_noise {
            if !positive(p.full_well_e) || p.full_well_e > 1e12 {
                return bad(
                    "effects.photon_noise.full_well_e".into(),
                    "must be positive and at most 1e12".into(),
                );
            }
        }
        if let Some(p) = &e.psd_noise {
            if !noise_level(p.sigma_v) || p.sum_sigma_v.is_some_and(|v| !noise_level(v)) {
                return bad(
                    "effects.psd_noise".into(),
                    format!("sigma_v and sum_sigma_v must be between 0 and {MAX_NOISE}"),
                );
            }
        }
        let known = |id: &str| sensors.iter().any(|p| p.id == id);
        if let Some(s) = &e.spot_leaves_area {
            for (i, id) in s.psds.iter().flatten().enumerate() {
                if !known(id) {
                    return bad(
                        format!("effects.spot_leaves_area.psds[{i}]"),
                        format!("no PSD '{id}' in [[rig.psd]]"),
                    );
                }
            }
        }
        for (i, c) in e.crossing.iter().enumerate() {
            let f = |field: &str| format!("effects.crossing[{i}].{field}");
            if !known(&c.psd) {
                return bad(f("psd"), format!("no PSD '{}' in [[rig.psd]]", c.psd));
            }
            if !c.offset_px.iter().all(|v| v.is_finite()) {
                return bad(f("offset_px"), "must be finite".into());
            }
            if c.peak.is_some_and(|v| !positive(v)) {
                return bad(f("peak"), "must be positive".into());
            }
            if c.sigma_px.is_some_and(|v| !spot_width(v)) {
                return bad(f("sigma_px"), SPOT_WIDTH_RULE.into());
            }
        }
        for (i, t) in e.saturated_tile.iter().enumerate() {
            let f = |field: &str| format!("effects.saturated_tile[{i}].{field}");
            let Some(array) = sensors.iter().find(|p| p.id == t.psd) else {
                return bad(f("psd"), format!("no PSD '{}' in the rig", t.psd));
            };
            let [nu, nv] = array.tiles;
            if array.tiles == [1, 1] {
                return bad(f("psd"), format!("'{}' is not a [[rig.psd_array]]", t.psd));
            }
            if !(1..=nu).contains(&t.tile[0]) || !(1..=nv).contains(&t.tile[1]) {
                return bad(
                    f("tile"),
                    format!("{:?} is outside the {nu} x {nv} array '{}'", t.tile, t.psd),
                );
            }
            let end = t.end_s.unwrap_or(rig.exposure_s);
            if !(t.start_s.is_finite() && end.is_finite() && t.start_s < end) {
                return bad(f("start_s"), "needs finite start_s < end_s".into());
            }
        }
        if let Some(s) = &e.saturation {
            if !positive(s.level) {
                return bad("effects.saturation.level".into(), "must be positive".into());
            }
        }
        if let Some(q) = &e.quantisation {
            for (field, v) in [("image_bits", q.image_bits), ("psd_bits", q.psd_bits)] {
                if v.is_some_and(|b| !(1..=24).contains(&b)) {
                    return bad(
                        format!("effects.quantisation.{field}"),
                        "must be between 1 and 24".into(),
                    );
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
        [source]
        kind = "starfield"
        count = 10
        spot_sigma_px = 1.0
        flux = { distribution = "uniform", min = 1.0, max = 2.0 }
        [rig]
        width = 32
        height = 32
        [[rig.psd]]
        id = "a"
        position_px = [8, 8]
        [motion]
        translation = [{ kind = "constant_velocity", velocity = [1.0, 0.0] }]
    "#;

    fn parse(text: &str) -> Result<LoadedScene> {
        LoadedScene::parse(text, "scene.toml", PathBuf::from("."))
    }

    #[test]
    fn minimal_scene_takes_the_documented_defaults() {
        let s = parse(MINIMAL).unwrap().scene;
        assert_eq!(s.rig.exposure_s, 2.0);
        assert_eq!(s.rig.sample_rate_hz, 15_000.0);
        assert_eq!(s.rig.bit_depth, 8);
        let p = &s.rig.psds[0];
        assert_eq!(p.area_and_scale(), (64.0, 3.2));
        assert!(s.effects.background.is_none() && s.effects.crossing.is_empty());
    }

    #[test]
    fn errors_name_the_field_or_line() {
        let msg = parse(&MINIMAL.replace("count = 10", "count = 10\nbogus = 1"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("scene.toml") && msg.contains("bogus"), "{msg}");
        assert!(msg.contains("line 2"), "{msg}");
        let msg = parse(&MINIMAL.replace("width = 32", "width = 0"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("rig.width"), "{msg}");
        let with_effect =
            format!("{MINIMAL}\n[[effects.crossing]]\npsd = \"zz\"\noffset_px = [1, 1]");
        let msg = parse(&with_effect).unwrap_err().to_string();
        assert!(
            msg.contains("effects.crossing[0].psd") && msg.contains("zz"),
            "{msg}"
        );
        let msg =
            parse(&MINIMAL.replace("[8, 8]", "[8, 8]\nactive_area_px = 10\nscale_px_per_v = 1"))
                .unwrap_err()
                .to_string();
        assert!(msg.contains("rig.psd[0].scale_px_per_v"), "{msg}");
    }
}
