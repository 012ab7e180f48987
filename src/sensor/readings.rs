//! From the raw stream to one track per sensor: a PSD's own outputs, or the tiles of a PSD array
//! aggregated by Eq. (21) into one position, with the validity of every sample (section 2).
//!
//! Eq. (21): `X = sum_tiles (L (u - 1) + X_tile) S_tile / sum_tiles S_tile`, likewise Y with
//! `v - 1`. In module volts a tile's output spans `2 range_v` over its side, so `L` is
//! `2 range_v`; the offsets are taken from the array's centre instead of tile (1, 1), so 0 V is
//! the array's centre as it is a single PSD's, and Eq. (A1) calibrates an array like one large
//! PSD. Each tile reports the centroid of the light on it and a sum proportional to that light,
//! so the sum-weighted mean is the centroid of all the light on the array: a feature crossing
//! a tile border is tracked continuously. A tile with no light (sum 0, position undefined)
//! carries no weight. Tiles are assumed to abut (no dead band between them).
//!
//! Validity of an array sample: the aggregate sum must reach the lower end of `sum_valid_v` (the
//! feature is on the array); a tile beyond the upper end of its sum range, or pinned at its
//! position range while carrying light, is saturated and invalidates the sample (its weight and
//! position are wrong); the aggregate position must stay 2 % of a tile's range inside the
//! array's outer edge.

use std::collections::BTreeMap;

use super::calibration::{Calibration, PsdCalibration};
use super::psd::{classify, InvalidReason, EDGE_MARGIN};
use super::stream::{PsdChannel, PsdStream, ValidityReport};

/// One sensor's positions over the stream, aligned with [`Readings::t`].
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub id: String,
    /// Position along the sensor's axes in volts from its centre (Eq. 21 for an array; after
    /// background compensation, the feature's own centroid).
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Sum output (for an array, the sum over its tiles); `None` when the stream has none.
    pub sum: Option<Vec<f64>>,
    /// `valid[j]`: sample `j` is usable.
    pub valid: Vec<bool>,
}

/// The tracks of one stream, in the order their ids first appear in it.
#[derive(Debug, Clone)]
pub struct Readings {
    pub t: Vec<f64>,
    pub tracks: Vec<Track>,
    pub validity: ValidityReport,
    pub warnings: Vec<String>,
}

/// Share of an array sample's light above which a tile pinned at its position range counts as
/// saturated (below it the tile's error moves the aggregate by less than 5 % of a tile side).
const PINNED_SHARE: f64 = 0.05;

impl Readings {
    /// Aggregates arrays and classifies every sample with its PSD's calibration limits.
    /// Channels whose id is not in the calibration are rejected by the reader, so every channel
    /// has limits here.
    pub fn aggregate(stream: &PsdStream, calibration: &Calibration) -> Self {
        let n = stream.len();
        let mut validity = ValidityReport {
            samples: n,
            ..Default::default()
        };
        let mut warnings = Vec::new();
        let mut ids: Vec<&str> = Vec::new();
        for ch in &stream.channels {
            if !ids.contains(&ch.id.as_str()) {
                ids.push(&ch.id);
            }
        }
        let tracks = ids
            .iter()
            .map(|&id| {
                let cal = calibration
                    .psd(id)
                    .expect("stream channels are checked against the calibration when read");
                let counts = validity.invalid.entry(id.to_string()).or_default();
                let channels: Vec<&PsdChannel> =
                    stream.channels.iter().filter(|c| c.id == id).collect();
                if cal.is_array() {
                    aggregate_array(cal, &channels, n, counts, &mut warnings)
                } else {
                    single(cal, channels[0], n, counts)
                }
            })
            .collect();
        Readings {
            t: stream.t.clone(),
            tracks,
            validity,
            warnings,
        }
    }

    /// The track of sensor `id`.
    pub fn track(&self, id: &str) -> Option<&Track> {
        self.tracks.iter().find(|t| t.id == id)
    }
}

fn single(
    cal: &PsdCalibration,
    ch: &PsdChannel,
    n: usize,
    counts: &mut BTreeMap<InvalidReason, usize>,
) -> Track {
    let valid = (0..n)
        .map(|j| {
            let sum = ch.sum.as_ref().map(|s| s[j]);
            match classify(ch.x[j], ch.y[j], sum, cal.range_v, cal.sum_valid_v) {
                None => true,
                Some(reason) => {
                    *counts.entry(reason).or_default() += 1;
                    false
                }
            }
        })
        .collect();
    Track {
        id: ch.id.clone(),
        x: ch.x.clone(),
        y: ch.y.clone(),
        sum: ch.sum.clone(),
        valid,
    }
}

/// Eq. (21) over the tiles of one array (the reader checks that every tile is there, with a sum).
fn aggregate_array(
    cal: &PsdCalibration,
    tiles: &[&PsdChannel],
    n: usize,
    counts: &mut BTreeMap<InvalidReason, usize>,
    warnings: &mut Vec<String>,
) -> Track {
    let [nu, nv] = cal.tiles;
    let r = cal.range_v;
    let offset = |i: usize, count: usize| 2.0 * r * (i as f64 - (count as f64 + 1.0) / 2.0);
    let tile_of = |ch: &PsdChannel| ch.tile.expect("array channels name their tile");
    let offsets: Vec<[f64; 2]> = tiles
        .iter()
        .map(|ch| {
            let [u, v] = tile_of(ch);
            [offset(u, nu), offset(v, nv)]
        })
        .collect();
    let half = cal.half_range_v();
    let limit = [half[0] - EDGE_MARGIN * r, half[1] - EDGE_MARGIN * r];
    let mut saturated_tiles: BTreeMap<[usize; 2], usize> = BTreeMap::new();
    let (mut x, mut y, mut sum, mut valid) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for j in 0..n {
        let (mut total, mut raw_total, mut mx, mut my) = (0.0, 0.0, 0.0, 0.0);
        let mut reason = None;
        let mut pinned: Vec<(usize, f64)> = Vec::new();
        let mut saturated: Vec<usize> = Vec::new();
        for (k, ch) in tiles.iter().enumerate() {
            let s = ch.sum.as_ref().expect("array tiles have a sum")[j];
            let (tx, ty) = (ch.x[j], ch.y[j]);
            if !s.is_finite() {
                reason = Some(InvalidReason::NonFinite);
                continue;
            }
            raw_total += s;
            if s <= 0.0 {
                // No light on the tile: no weight, whatever its (undefined) position.
                continue;
            }
            if !(tx.is_finite() && ty.is_finite()) {
                reason = Some(InvalidReason::NonFinite);
                continue;
            }
            if s > cal.sum_valid_v[1] {
                saturated.push(k);
            }
            if tx.abs() >= r * (1.0 - 1e-9) || ty.abs() >= r * (1.0 - 1e-9) {
                pinned.push((k, s));
            }
            total += s;
            mx += s * (offsets[k][0] + tx);
            my += s * (offsets[k][1] + ty);
        }
        saturated.extend(
            pinned
                .into_iter()
                .filter(|&(k, s)| s > PINNED_SHARE * total && !saturated.contains(&k))
                .map(|(k, _)| k)
                .collect::<Vec<_>>(),
        );
        if !saturated.is_empty() {
            reason.get_or_insert(InvalidReason::TileSaturated);
        }
        for k in saturated {
            *saturated_tiles.entry(tile_of(tiles[k])).or_default() += 1;
        }
        let (ax, ay) = if total > 0.0 {
            (mx / total, my / total)
        } else {
            (0.0, 0.0)
        };
        if reason.is_none() && raw_total < cal.sum_valid_v[0] {
            reason = Some(InvalidReason::SumOutOfRange);
        }
        if reason.is_none() && (ax.abs() > limit[0] || ay.abs() > limit[1]) {
            reason = Some(InvalidReason::NearEdge);
        }
        if let Some(reason) = reason {
            *counts.entry(reason).or_default() += 1;
        }
        x.push(ax);
        y.push(ay);
        sum.push(raw_total);
        valid.push(reason.is_none());
    }
    for ([u, v], count) in saturated_tiles {
        warnings.push(format!(
            "PSD array '{}': tile ({u}, {v}) was saturated in {count} samples (sum above {} V or position pinned at ±{r} V while carrying light); those samples of the array are not used",
            cal.id, cal.sum_valid_v[1]
        ));
    }
    Track {
        id: cal.id.clone(),
        x,
        y,
        sum: Some(sum),
        valid,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::calibration::{CalibrationRecord, ImageSize, PsdRecord};
    use crate::simulate::effects::{sensor_centroid, SensorSpot};

    fn array_calibration(tiles: [usize; 2]) -> Calibration {
        Calibration::from_record(&CalibrationRecord {
            image: ImageSize {
                width: 256,
                height: 256,
            },
            psds: vec![PsdRecord {
                id: "a".into(),
                scale_px_per_v: Some(3.2),
                theta_rad: Some(0.0),
                center_px: Some([128.0, 128.0]),
                tiles: Some(tiles),
                ..Default::default()
            }],
            distortion: None,
            extra: Default::default(),
        })
        .unwrap()
    }

    /// The tiles' readings of a spot at `pos` (pixels from the array centre): each tile sees the
    /// part of the spot on it (64 px sides, 3.2 px/V, 4 V for the whole spot).
    fn tile_channels(pos: &[[f64; 2]], tiles: [usize; 2]) -> Vec<PsdChannel> {
        let side = 64.0;
        let mut out = Vec::new();
        for v in 1..=tiles[1] {
            for u in 1..=tiles[0] {
                let centre = [
                    side * (u as f64 - (tiles[0] as f64 + 1.0) / 2.0),
                    side * (v as f64 - (tiles[1] as f64 + 1.0) / 2.0),
                ];
                let mut ch = PsdChannel {
                    id: "a".into(),
                    tile: Some([u, v]),
                    x: vec![],
                    y: vec![],
                    sum: Some(vec![]),
                };
                for p in pos {
                    let spot = SensorSpot {
                        pos: [p[0] - centre[0], p[1] - centre[1]],
                        flux: 10.0,
                        sigma: 1.5,
                        clipped: true,
                    };
                    let (mass, c) = sensor_centroid(&[spot], side / 2.0, 0.0);
                    ch.x.push(c[0] / 3.2);
                    ch.y.push(c[1] / 3.2);
                    ch.sum.as_mut().unwrap().push(4.0 * mass / 10.0);
                }
                out.push(ch);
            }
        }
        out
    }

    #[test]
    fn eq_21_tracks_a_spot_across_tile_borders() {
        // A spot crossing the vertical border of a 2 x 2 array, then the horizontal one.
        let path: Vec<[f64; 2]> = (0..=40)
            .map(|i| {
                let s = i as f64 / 40.0;
                [-20.0 + 40.0 * s, -10.0 + 25.0 * s]
            })
            .collect();
        let cal = array_calibration([2, 2]);
        let stream = PsdStream {
            t: (0..path.len()).map(|i| i as f64).collect(),
            channels: tile_channels(&path, [2, 2]),
        };
        let r = Readings::aggregate(&stream, &cal);
        let track = &r.tracks[0];
        for (j, p) in path.iter().enumerate() {
            assert!(track.valid[j], "sample {j}");
            let got = [track.x[j] * 3.2, track.y[j] * 3.2];
            assert!(
                (got[0] - p[0]).hypot(got[1] - p[1]) < 1e-6,
                "{j}: {got:?} vs {p:?}"
            );
            assert!((track.sum.as_ref().unwrap()[j] - 4.0).abs() < 1e-6);
        }
        assert_eq!(r.validity.total_invalid(), 0);
    }

    #[test]
    fn a_saturated_tile_invalidates_the_array_sample_and_is_named() {
        let path = vec![[-20.0, -20.0]; 10];
        let cal = array_calibration([2, 2]);
        let mut channels = tile_channels(&path, [2, 2]);
        // Tile (1, 1) blinded in samples 3..6: sum beyond its range, position at the range.
        for j in 3..6 {
            channels[0].sum.as_mut().unwrap()[j] = 9.0;
            channels[0].x[j] = 10.0;
        }
        // Tile (2, 2) dark, with undefined positions (zero currents).
        for j in 0..10 {
            channels[3].x[j] = f64::NAN;
            channels[3].y[j] = f64::NAN;
            channels[3].sum.as_mut().unwrap()[j] = 0.0;
        }
        let stream = PsdStream {
            t: (0..10).map(|i| i as f64).collect(),
            channels,
        };
        let r = Readings::aggregate(&stream, &cal);
        let valid = &r.tracks[0].valid;
        assert_eq!(valid.iter().filter(|v| !**v).count(), 3, "{:?}", r.validity);
        assert!(!valid[3] && !valid[5] && valid[6]);
        assert_eq!(r.validity.invalid["a"][&InvalidReason::TileSaturated], 3);
        assert!(
            r.warnings[0].contains("tile (1, 1)") && r.warnings[0].contains("3 samples"),
            "{:?}",
            r.warnings
        );
        // The spot lies on tile (1, 1); the dark tile (2, 2) does not disturb the others.
        assert!((r.tracks[0].x[0] * 3.2 + 20.0).abs() < 1e-6);
    }

    #[test]
    fn a_spot_off_the_array_is_invalid() {
        let path = vec![[0.0, 0.0], [200.0, 0.0], [60.0, 0.0]];
        let cal = array_calibration([2, 1]);
        let mut channels = tile_channels(&path, [2, 1]);
        // A narrow spot at the outer edge: tile (2, 1) reads 9.95 V, the array 19.95 V of 20.
        channels[1].x[2] = 9.95;
        let stream = PsdStream {
            t: vec![0.0, 1.0, 2.0],
            channels,
        };
        let r = Readings::aggregate(&stream, &cal);
        assert_eq!(r.tracks[0].valid, vec![true, false, false]);
        assert_eq!(r.validity.invalid["a"][&InvalidReason::SumOutOfRange], 1);
        assert_eq!(r.validity.invalid["a"][&InvalidReason::NearEdge], 1);
    }
}
