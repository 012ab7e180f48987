//! One simulation end to end: scene -> canvas (source, tracking features, crossing features) ->
//! exact blurred frame over the declared time steps -> camera effects; the same motion at the
//! full PSD rate -> PSD readings (centroid of the light on each sensor, or on each tile of a PSD
//! array) -> PSD effects; the Appendix A calibration pairs; and a manifest of what was applied.
//! Outputs are written with the shared `io` writers, so `svdeblur psf` and `svdeblur restore`
//! read them as they are.
//!
//! With `[rig.distortion]` the canvas holds the scene in undistorted coordinates, where the
//! motion acts; camera and PSD plate see it through the lens: frame pixel `p` shows the canvas
//! at `U(p)` (`U` undoing the distortion `D`), and a feature that started at `q` is on the PSD
//! plate at `D(M(t)(U(q)))`.

use std::collections::BTreeMap;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::effects::{self, SensorSpot};
use super::motion::Motion;
use super::render::{warp_integrate_through, Canvas};
use super::scene::{gaussian_flux, LoadedScene, PsdSpec, Source};
use super::starfield::{draw_stars, render_stars};
use crate::geometry::Affine;
use crate::io::formats::{self, Capture};
use crate::io::image::{self, Image, ImageLimits, SampleDepth};
use crate::sensor::calibration::{CalibrationPair, CalibrationRecord, PsdRecord};
use crate::sensor::stream::ValidityReport;
use crate::sensor::{
    Calibration, ImageSize, PsdCalibration, PsdChannel, PsdStream, RadialDistortion,
};
use crate::{Error, Result};

/// Random streams, one per consumer, so naming one effect never changes another's draws.
const STREAM_STARFIELD: u64 = 1;
const STREAM_PHOTON: u64 = 2;
const STREAM_READ: u64 = 3;
const STREAM_PSD: u64 = 4;

/// Largest canvas, in pixels per channel.
const MAX_CANVAS_PIXELS: usize = 400_000_000;
/// Points per side of the blur-extent grid in the manifest.
const EXTENT_GRID: usize = 5;

fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Everything one simulation produces.
#[derive(Debug, Clone)]
pub struct Simulation {
    pub blurred: Image,
    pub truth: Image,
    pub stream: PsdStream,
    /// As derived from the measured two-point pairs (what `calibration.json` holds).
    pub calibration: Calibration,
    pub capture: Capture,
    pub manifest: Manifest,
}

/// `manifest.json`: what was simulated, with which parameters and seed.
#[derive(Debug, Clone, Serialize)]
pub struct Manifest {
    pub scene: String,
    pub seed: u64,
    pub frame: [usize; 2],
    pub exposure_s: f64,
    pub samples: usize,
    pub sample_interval_s: f64,
    pub time_steps: usize,
    pub margin_px: usize,
    pub bit_depth: u8,
    pub output_depth: SampleDepth,
    pub source: serde_json::Value,
    /// Stars drawn (starfield sources).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stars: Option<usize>,
    pub motion: &'static str,
    pub effects: Vec<AppliedEffect>,
    pub blur_extent: BlurExtent,
    pub psds: Vec<PsdTruth>,
    /// The lens's radial distortion (`[rig.distortion]`) and its largest shift at the corners.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distortion: Option<DistortionTruth>,
    pub validity: ValidityReport,
    /// Samples outside [0, 1] clipped when each image was written (filled by `write_outputs`).
    pub clipped_samples: BTreeMap<String, usize>,
}

/// One effect the scene named.
#[derive(Debug, Clone, Serialize)]
pub struct AppliedEffect {
    pub name: &'static str,
    pub parameters: serde_json::Value,
    pub seed: u64,
    /// The random stream of the seed it draws from (noise effects only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rng_stream: Option<u64>,
}

/// Extent of the blur path (bounding-box diagonal of `M(t) p` over the exposure) on a grid.
#[derive(Debug, Clone, Serialize)]
pub struct BlurExtent {
    pub grid_x: Vec<f64>,
    pub grid_y: Vec<f64>,
    /// `extent_px[iy][ix]`.
    pub extent_px: Vec<Vec<f64>>,
    pub min_px: f64,
    pub max_px: f64,
    pub mean_px: f64,
}

/// The simulated lens.
#[derive(Debug, Clone, Serialize)]
pub struct DistortionTruth {
    pub model: RadialDistortion,
    pub corner_shift_px: f64,
}

/// The true sensor model of a PSD, for comparison with what is estimated downstream.
#[derive(Debug, Clone, Serialize)]
pub struct PsdTruth {
    pub id: String,
    pub center_px: [f64; 2],
    pub scale_px_per_v: f64,
    pub theta_rad: f64,
    /// Side of the active area (of one tile, for an array).
    pub active_area_px: f64,
    /// `[u, v]` tiles of an array.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tiles: Option<[usize; 2]>,
    pub feature_flux: f64,
    /// Background power on the active area over the feature's power (background effect only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub background_fraction: Option<f64>,
}

/// A crossing feature resolved against its PSD (index into `rig.sensors()`).
struct CrossingFeature {
    psd: usize,
    /// Exposure-start position, undistorted.
    pos: [f64; 2],
    peak: f64,
    sigma: f64,
}

/// Runs a scene.
pub fn simulate(loaded: &LoadedScene) -> Result<Simulation> {
    let scene = &loaded.scene;
    let rig = &scene.rig;
    let (w, h) = (rig.width, rig.height);
    let fx = &scene.effects;
    let sensors = rig.sensors();
    let lens = rig.distortion.as_ref();
    let undistort = |p: [f64; 2]| lens.map_or(p, |d| d.undistort(p));
    let motion = Motion::from_scene(loaded)?;
    let exposure = rig.exposure_s;
    let steps = scene.time_steps;
    let step_maps: Vec<Affine> = (0..steps)
        .map(|i| motion.at((i as f64 + 0.5) * exposure / steps as f64))
        .collect();
    if let Some(i) = step_maps
        .iter()
        .position(|m| !m.is_finite() || m.inverse().is_none())
    {
        return Err(Error::input(
            &loaded.name,
            "motion",
            format!(
                "M(t) is not invertible at t = {} s",
                (i as f64 + 0.5) * exposure / steps as f64
            ),
        ));
    }

    // The sharp scene on a canvas with a margin for light entering the frame.
    let crossings: Vec<CrossingFeature> = fx
        .crossing
        .iter()
        .map(|c| {
            let psd = sensors
                .iter()
                .position(|p| p.id == c.psd)
                .expect("validated");
            let spec = &sensors[psd];
            let (peak, sigma) = c.spot(spec);
            CrossingFeature {
                psd,
                pos: undistort([
                    spec.position_px[0] + c.offset_px[0],
                    spec.position_px[1] + c.offset_px[1],
                ]),
                peak,
                sigma,
            }
        })
        .collect();
    let margin = canvas_margin(loaded, &crossings, &step_maps)?;
    let (canvases, stars) = scene_canvases(loaded, &crossings, margin)?;
    let (truth, blurred) = camera(loaded, &canvases, &step_maps);
    let background = fx.background.as_ref().map(|b| b.level);
    let depth = if rig.bit_depth > 8 {
        SampleDepth::U16
    } else {
        SampleDepth::U8
    };
    let as_image = |channels: Vec<Vec<f32>>| Image::new(w, h, channels, depth);

    // PSDs: the same motion at the full sampling rate.
    let n = (exposure * rig.sample_rate_hz).round().max(1.0) as usize;
    let t: Vec<f64> = (0..=n).map(|j| j as f64 * exposure / n as f64).collect();
    let maps: Vec<Affine> = t.iter().map(|&s| motion.at(s)).collect();
    let true_cals: Vec<PsdCalibration> = sensors.iter().map(true_calibration).collect();
    let channels = psd_channels(loaded, &crossings, &true_cals, &t, &maps);
    let stream = PsdStream { t, channels };

    let calibration = measured_calibration(&sensors, &true_cals, rig.distortion, w, h)?;
    let validity = stream.validity(&calibration).report;
    let manifest = Manifest {
        scene: loaded.name.clone(),
        seed: scene.seed,
        frame: [w, h],
        exposure_s: exposure,
        samples: stream.len(),
        sample_interval_s: exposure / n as f64,
        time_steps: steps,
        margin_px: margin,
        bit_depth: rig.bit_depth,
        output_depth: depth,
        source: serde_json::to_value(&scene.source).expect("source serialises"),
        stars,
        motion: if scene.motion.trajectory.is_some() {
            "trajectory"
        } else {
            "profiles"
        },
        effects: applied_effects(loaded),
        blur_extent: blur_extent(&step_maps, motion.at(exposure), lens, w, h),
        psds: sensors
            .iter()
            .zip(&true_cals)
            .map(|(spec, cal)| {
                let area = spec.area_and_scale().0;
                let tiles = (spec.tiles[0] * spec.tiles[1]) as f64;
                PsdTruth {
                    id: spec.id.clone(),
                    center_px: cal.center_px,
                    scale_px_per_v: cal.scale_px_per_v,
                    theta_rad: cal.theta_rad,
                    active_area_px: area,
                    tiles: cal.is_array().then_some(cal.tiles),
                    feature_flux: spec.feature_flux(),
                    background_fraction: background
                        .map(|b| b * area * area * tiles / spec.feature_flux()),
                }
            })
            .collect(),
        distortion: lens.map(|d| DistortionTruth {
            model: *d,
            corner_shift_px: d.corner_shift_px(w as f64, h as f64),
        }),
        validity,
        clipped_samples: BTreeMap::new(),
    };
    Ok(Simulation {
        blurred: as_image(blurred),
        truth: as_image(truth),
        stream,
        calibration,
        capture: Capture {
            exposure_start_s: Some(0.0),
            exposure_end_s: Some(exposure),
            ..Default::default()
        },
        manifest,
    })
}

/// The canvas margin: as declared, or the largest motion of any frame point over the time
/// steps plus five widths of the widest spot; errors when the canvas would be too large.
fn canvas_margin(
    loaded: &LoadedScene,
    crossings: &[CrossingFeature],
    step_maps: &[Affine],
) -> Result<usize> {
    let scene = &loaded.scene;
    let rig = &scene.rig;
    let (w, h) = (rig.width, rig.height);
    let widest = rig
        .sensors()
        .iter()
        .map(|p| p.feature_sigma_px)
        .chain(crossings.iter().map(|c| c.sigma))
        .chain(match &scene.source {
            Source::Starfield { spot_sigma_px, .. } => Some(*spot_sigma_px),
            Source::Image { .. } => None,
        })
        .fold(0.0, f64::max);
    let margin = match scene.margin_px {
        Some(m) => m,
        None => {
            let reach = step_maps
                .iter()
                .filter_map(Affine::inverse)
                .map(|inv| inv.max_distance_on_rect(&Affine::IDENTITY, w as f64, h as f64))
                .fold(0.0, f64::max);
            // The lens moves the frame's edge in the canvas by up to its corner shift.
            let lens = rig
                .distortion
                .map_or(0.0, |d| d.corner_shift_px(w as f64, h as f64));
            (reach + lens + 5.0 * widest + 2.0).ceil() as usize
        }
    };
    let side = |len: usize| len.saturating_add(margin.saturating_mul(2));
    if side(w).saturating_mul(side(h)) > MAX_CANVAS_PIXELS {
        return Err(Error::input(
            &loaded.name,
            "margin_px",
            format!("a canvas of {w} x {h} plus a margin of {margin} px exceeds {MAX_CANVAS_PIXELS} pixels: the motion is too large"),
        ));
    }
    Ok(margin)
}

/// The sharp scene, one canvas per channel: the source, the tracking features and the crossing
/// features; also the number of stars drawn for a starfield.
fn scene_canvases(
    loaded: &LoadedScene,
    crossings: &[CrossingFeature],
    margin: usize,
) -> Result<(Vec<Canvas>, Option<usize>)> {
    let scene = &loaded.scene;
    let rig = &scene.rig;
    let (w, h) = (rig.width, rig.height);
    let mut stars = None;
    let mut canvases = match &scene.source {
        Source::Image { path } => image_canvases(&loaded.resolve(path), w, h, margin)?,
        Source::Starfield {
            count,
            flux,
            spot_sigma_px,
        } => {
            let mut canvas = Canvas::dark(w, h, margin);
            let drawn = draw_stars(
                &canvas,
                *count,
                flux,
                &mut rng(scene.seed, STREAM_STARFIELD),
            );
            render_stars(&mut canvas, &drawn, *spot_sigma_px);
            stars = Some(drawn.len());
            vec![canvas]
        }
    };
    let lens = rig.distortion.as_ref();
    for canvas in &mut canvases {
        for p in &rig.sensors() {
            let at = lens.map_or(p.position_px, |d| d.undistort(p.position_px));
            canvas.add_gaussian_spot(at, p.feature_peak, p.feature_sigma_px);
        }
        for c in crossings {
            canvas.add_gaussian_spot(c.pos, c.peak, c.sigma);
        }
    }

    Ok((canvases, stars))
}

/// The camera: truth (the scene at exposure start) and blurred frame per channel, then the
/// camera effects in the order light meets them.
fn camera(
    loaded: &LoadedScene,
    canvases: &[Canvas],
    step_maps: &[Affine],
) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let scene = &loaded.scene;
    let (rig, fx) = (&scene.rig, &scene.effects);
    let (w, h) = (rig.width, rig.height);
    let lens = rig.distortion.as_ref();
    let mut truth: Vec<Vec<f32>> = canvases
        .iter()
        .map(|c| match lens {
            None => c.frame(w, h),
            Some(d) => c.frame_through(d, w, h),
        })
        .collect();
    let mut blurred: Vec<Vec<f32>> = canvases
        .iter()
        .map(|c| warp_integrate_through(c, step_maps, lens, w, h))
        .collect();
    if let Some(level) = fx.background.as_ref().map(|b| b.level) {
        for plane in truth.iter_mut().chain(blurred.iter_mut()) {
            plane.iter_mut().for_each(|v| *v += level as f32);
        }
    }
    if let Some(p) = &fx.photon_noise {
        let mut r = rng(scene.seed, STREAM_PHOTON);
        blurred
            .iter_mut()
            .for_each(|plane| effects::photon_noise(plane, p.full_well_e, &mut r));
    }
    if let Some(n) = &fx.read_noise {
        let mut r = rng(scene.seed, STREAM_READ);
        blurred
            .iter_mut()
            .for_each(|plane| effects::read_noise(plane, n.sigma, &mut r));
    }
    if let Some(s) = &fx.saturation {
        blurred
            .iter_mut()
            .for_each(|plane| effects::saturate(plane, s.level));
    }
    if let Some(q) = &fx.quantisation {
        let bits = q.image_bits.unwrap_or(rig.bit_depth);
        blurred
            .iter_mut()
            .for_each(|plane| effects::quantise_image(plane, bits));
    }
    (truth, blurred)
}

/// The PSD outputs at each sample map: the centroid of the light on each sensor (its feature,
/// crossing features, background), on each tile for an array; then saturated tiles, PSD
/// noise, quantisation and the output range clamp. Channels are in sensor order, an array's
/// tiles row by row.
fn psd_channels(
    loaded: &LoadedScene,
    crossings: &[CrossingFeature],
    true_cals: &[PsdCalibration],
    t: &[f64],
    maps: &[Affine],
) -> Vec<PsdChannel> {
    let scene = &loaded.scene;
    let (rig, fx) = (&scene.rig, &scene.effects);
    let sensors = rig.sensors();
    let lens = rig.distortion.as_ref();
    let background = fx.background.as_ref().map_or(0.0, |b| b.level);
    let leaves = |id: &str| {
        fx.spot_leaves_area
            .as_ref()
            .is_some_and(|s| s.psds.as_ref().is_none_or(|l| l.iter().any(|p| p == id)))
    };
    let mut channels: Vec<PsdChannel> = Vec::new();
    for (k, (spec, cal)) in sensors.iter().zip(true_cals).enumerate() {
        let (area, scale) = spec.area_and_scale();
        let flux = spec.feature_flux();
        let [nu, nv] = spec.tiles;
        let array = spec.tiles != [1, 1];
        // An array's tiles always clip: that is what Eq. (21) undoes.
        let clip = array || leaves(&spec.id);
        // Where a point that started at (undistorted) `q` is on the plate at `m`, in sensor pixels.
        let to_sensor = |m: &Affine, q: [f64; 2]| {
            let p = m.apply(q);
            let v = cal.to_volts(lens.map_or(p, |d| d.distort(p)));
            [v[0] * scale, v[1] * scale]
        };
        let feature = lens.map_or(spec.position_px, |d| d.undistort(spec.position_px));
        let mine: Vec<_> = crossings
            .iter()
            .filter(|c| c.psd == k)
            .map(|c| (c.pos, gaussian_flux(c.peak, c.sigma), c.sigma))
            .collect();
        let tile_centres: Vec<[usize; 2]> = (1..=nv)
            .flat_map(|v| (1..=nu).map(move |u| [u, v]))
            .collect();
        let first = channels.len();
        for &tile in &tile_centres {
            channels.push(PsdChannel {
                id: spec.id.clone(),
                tile: array.then_some(tile),
                x: Vec::with_capacity(maps.len()),
                y: Vec::with_capacity(maps.len()),
                sum: Some(Vec::with_capacity(maps.len())),
            });
        }
        let mut spots = Vec::with_capacity(1 + mine.len());
        for m in maps {
            spots.clear();
            spots.push(SensorSpot {
                pos: to_sensor(m, feature),
                flux,
                sigma: spec.feature_sigma_px,
                clipped: clip,
            });
            spots.extend(mine.iter().map(|&(pos, f, sigma)| SensorSpot {
                pos: to_sensor(m, pos),
                flux: f,
                sigma,
                clipped: true,
            }));
            for (i, &[u, v]) in tile_centres.iter().enumerate() {
                let centre = [
                    area * (u as f64 - (nu as f64 + 1.0) / 2.0),
                    area * (v as f64 - (nv as f64 + 1.0) / 2.0),
                ];
                let local: Vec<SensorSpot> = spots
                    .iter()
                    .map(|s| SensorSpot {
                        pos: [s.pos[0] - centre[0], s.pos[1] - centre[1]],
                        ..*s
                    })
                    .collect();
                let (mass, c) = effects::sensor_centroid(&local, area / 2.0, background);
                let ch = &mut channels[first + i];
                ch.x.push(c[0] / scale);
                ch.y.push(c[1] / scale);
                ch.sum
                    .as_mut()
                    .expect("simulated")
                    .push(spec.sum_v * mass / flux);
            }
        }
        for sat in fx.saturated_tile.iter().filter(|s| s.psd == spec.id) {
            let i = tile_centres
                .iter()
                .position(|&tile| tile == sat.tile)
                .expect("validated");
            let ch = &mut channels[first + i];
            let end = sat.end_s.unwrap_or(rig.exposure_s);
            for (j, &tj) in t.iter().enumerate() {
                if (sat.start_s..=end).contains(&tj) {
                    ch.x[j] = spec.range_v;
                    ch.y[j] = spec.range_v;
                    ch.sum.as_mut().expect("simulated")[j] = SATURATED_SUM * spec.sum_valid_v[1];
                }
            }
        }
    }
    let spec_of = |ch: &PsdChannel| {
        sensors
            .iter()
            .find(|s| s.id == ch.id)
            .expect("channels come from the sensors")
    };
    if let Some(noise) = &fx.psd_noise {
        let mut r = rng(scene.seed, STREAM_PSD);
        for ch in &mut channels {
            effects::gaussian_noise(&mut ch.x, noise.sigma_v, &mut r);
            effects::gaussian_noise(&mut ch.y, noise.sigma_v, &mut r);
            let sum = ch.sum.as_mut().expect("simulated channels have a sum");
            effects::gaussian_noise(sum, noise.sum_sigma_v.unwrap_or(noise.sigma_v), &mut r);
        }
    }
    if let Some(bits) = fx.quantisation.as_ref().and_then(|q| q.psd_bits) {
        for ch in channels.iter_mut() {
            let step = 2.0 * spec_of(ch).range_v / (1u64 << bits) as f64;
            effects::quantise_volts(&mut ch.x, step);
            effects::quantise_volts(&mut ch.y, step);
            effects::quantise_volts(ch.sum.as_mut().expect("simulated"), step);
        }
    }
    // The module's position output saturates at its range.
    for ch in channels.iter_mut() {
        let r = spec_of(ch).range_v;
        ch.x.iter_mut()
            .chain(ch.y.iter_mut())
            .for_each(|v| *v = v.clamp(-r, r));
    }
    channels
}

/// A saturated tile's sum output, as a multiple of the top of its valid range.
const SATURATED_SUM: f64 = 1.25;

/// The image source on one canvas per channel: centred on the frame, mirrored past its edges.
fn image_canvases(path: &Path, w: usize, h: usize, margin: usize) -> Result<Vec<Canvas>> {
    let img = image::read_image(path, &ImageLimits::default())?;
    if img.width < w || img.height < h {
        return Err(Error::input(
            path.display().to_string(),
            "size",
            format!(
                "the image is {} x {}, smaller than the {w} x {h} frame",
                img.width, img.height
            ),
        ));
    }
    let reflect = |i: isize, n: usize| {
        let period = 2 * n as isize;
        let r = i.rem_euclid(period) as usize;
        if r < n {
            r
        } else {
            2 * n - 1 - r
        }
    };
    let (ox, oy) = ((img.width - w) / 2, (img.height - h) / 2);
    Ok(img
        .channels
        .iter()
        .map(|plane| {
            let mut c = Canvas::dark(w, h, margin);
            for cy in 0..c.height {
                let iy = reflect(cy as isize - margin as isize + oy as isize, img.height);
                for cx in 0..c.width {
                    let ix = reflect(cx as isize - margin as isize + ox as isize, img.width);
                    c.data[cy * c.width + cx] = plane[iy * img.width + ix];
                }
            }
            c
        })
        .collect())
}

/// The true Eq. (A1) model of a PSD.
fn true_calibration(spec: &PsdSpec) -> PsdCalibration {
    let (area, scale) = spec.area_and_scale();
    PsdCalibration {
        id: spec.id.clone(),
        scale_px_per_v: scale,
        theta_rad: spec.mounting_angle_deg.to_radians(),
        center_px: spec.position_px,
        l_mm: spec.l_mm,
        sum_valid_v: spec.sum_valid_v,
        range_v: spec.range_v,
        pairs: Vec::new(),
        feature_sum_v: Some(spec.sum_v),
        active_area_px: Some(area),
        tiles: spec.tiles,
        extra: Default::default(),
    }
}

/// Appendix A as a rig measures it: with the rig still and the room dark, an LED is imaged at
/// two places on each sensor (a quarter of the active area either side of the centre), and the
/// PSD voltage and the LED's pixel centroid are recorded at each; the sum with the feature
/// alone on the sensor (`feature_sum_v`), the active area's side in image pixels (one tile's,
/// for an array) and the tiles; and the lens model measured in advance.
fn measured_calibration(
    specs: &[PsdSpec],
    truths: &[PsdCalibration],
    distortion: Option<RadialDistortion>,
    w: usize,
    h: usize,
) -> Result<Calibration> {
    let psds = specs
        .iter()
        .zip(truths)
        .map(|(spec, cal)| {
            let r = spec.range_v;
            let pairs = [[0.5 * r, 0.25 * r], [-0.5 * r, -0.25 * r]]
                .iter()
                .map(|&v| CalibrationPair {
                    volts: v,
                    px: cal.to_px(v[0], v[1]),
                })
                .collect();
            PsdRecord {
                id: spec.id.clone(),
                pairs,
                scale_px_per_v: None,
                theta_rad: None,
                center_px: None,
                l_mm: Some(spec.l_mm),
                sum_valid_v: Some(spec.sum_valid_v),
                range_v: Some(spec.range_v),
                feature_sum_v: cal.feature_sum_v,
                active_area_px: cal.active_area_px,
                tiles: cal.is_array().then_some(cal.tiles),
                extra: Default::default(),
            }
        })
        .collect();
    Calibration::from_record(&CalibrationRecord {
        image: ImageSize {
            width: w as u32,
            height: h as u32,
        },
        psds,
        distortion,
        extra: Default::default(),
    })
}

/// The effects the scene names, in the order they are applied.
fn applied_effects(loaded: &LoadedScene) -> Vec<AppliedEffect> {
    let fx = &loaded.scene.effects;
    let seed = loaded.scene.seed;
    fn value<T: Serialize>(v: &T) -> serde_json::Value {
        serde_json::to_value(v).expect("effect parameters serialise")
    }
    let mut out = Vec::new();
    let mut push = |name, parameters, rng_stream| {
        out.push(AppliedEffect {
            name,
            parameters,
            seed,
            rng_stream,
        })
    };
    if let Some(e) = &fx.background {
        push("background", value(e), None);
    }
    if !fx.crossing.is_empty() {
        push("crossing", value(&fx.crossing), None);
    }
    if let Some(e) = &fx.spot_leaves_area {
        push("spot_leaves_area", value(e), None);
    }
    if !fx.saturated_tile.is_empty() {
        push("saturated_tile", value(&fx.saturated_tile), None);
    }
    if let Some(e) = &fx.photon_noise {
        push("photon_noise", value(e), Some(STREAM_PHOTON));
    }
    if let Some(e) = &fx.read_noise {
        push("read_noise", value(e), Some(STREAM_READ));
    }
    if let Some(e) = &fx.saturation {
        push("saturation", value(e), None);
    }
    if let Some(e) = &fx.psd_noise {
        push("psd_noise", value(e), Some(STREAM_PSD));
    }
    if let Some(e) = &fx.quantisation {
        push("quantisation", value(e), None);
    }
    out
}

/// Blur extent over a grid of frame points: the bounding-box diagonal of each point's path
/// through the time-step maps and the exposure's end (`M(0) = I` is its start), through the
/// lens when there is one.
fn blur_extent(
    maps: &[Affine],
    end: Affine,
    lens: Option<&RadialDistortion>,
    w: usize,
    h: usize,
) -> BlurExtent {
    let axis = |len: usize| -> Vec<f64> {
        (0..EXTENT_GRID)
            .map(|i| i as f64 * (len - 1) as f64 / (EXTENT_GRID - 1) as f64)
            .collect()
    };
    let (gx, gy) = (axis(w), axis(h));
    let extent_px: Vec<Vec<f64>> = gy
        .iter()
        .map(|&y| {
            gx.iter()
                .map(|&x| {
                    let (mut lo, mut hi) = ([x, y], [x, y]);
                    let start = lens.map_or([x, y], |d| d.undistort([x, y]));
                    for m in maps.iter().chain([&end]) {
                        let q = m.apply(start);
                        let q = lens.map_or(q, |d| d.distort(q));
                        lo = [lo[0].min(q[0]), lo[1].min(q[1])];
                        hi = [hi[0].max(q[0]), hi[1].max(q[1])];
                    }
                    (hi[0] - lo[0]).hypot(hi[1] - lo[1])
                })
                .collect()
        })
        .collect();
    let all = extent_px.iter().flatten().copied();
    let count = (EXTENT_GRID * EXTENT_GRID) as f64;
    BlurExtent {
        min_px: all.clone().fold(f64::INFINITY, f64::min),
        max_px: all.clone().fold(0.0, f64::max),
        mean_px: all.sum::<f64>() / count,
        grid_x: gx,
        grid_y: gy,
        extent_px,
    }
}

/// Writes `blurred.png`, `truth.png`, `psd.csv`, `calibration.json`, `capture.json` and
/// `manifest.json` into `dir` (created if missing); returns the manifest as written.
pub fn write_outputs(sim: &Simulation, dir: &Path) -> Result<Manifest> {
    std::fs::create_dir_all(dir)
        .map_err(|e| Error::io(format!("creating {}", dir.display()), e))?;
    let mut manifest = sim.manifest.clone();
    for (name, img) in [("blurred.png", &sim.blurred), ("truth.png", &sim.truth)] {
        let clipped = image::write_image(img, &dir.join(name), img.depth)?.clipped;
        manifest.clipped_samples.insert(name.to_string(), clipped);
    }
    let csv_path = dir.join("psd.csv");
    let file = std::fs::File::create(&csv_path)
        .map_err(|e| Error::io(format!("creating {}", csv_path.display()), e))?;
    formats::write_psd_csv(&sim.stream, std::io::BufWriter::new(file))?;
    let write = |name: &str, text: String| {
        let path = dir.join(name);
        std::fs::write(&path, text).map_err(|e| Error::io(format!("writing {}", path.display()), e))
    };
    write(
        "calibration.json",
        formats::calibration_to_json(&sim.calibration),
    )?;
    write("capture.json", formats::capture_to_json(&sim.capture))?;
    write(
        "manifest.json",
        serde_json::to_string_pretty(&manifest).expect("manifest serialises"),
    )?;
    Ok(manifest)
}
