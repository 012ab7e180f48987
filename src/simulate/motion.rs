//! Motion profiles of a scene: `M(t)` (Eq. 6) over the exposure, built either from translation,
//! rotation and scale profiles (each a sum of terms: constant velocity, smooth drift, sinusoidal
//! vibration, jolt) about a centre, or from a trajectory file of affine maps. Every term is zero
//! at `t = 0`, so `M(0) = I` as the rest of the crate expects.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::scene::LoadedScene;
use crate::geometry::Affine;
use crate::{Error, Result};

/// One term of a profile; `V` is `[f64; 2]` for translation (pixels) and `f64` for rotation
/// (degrees) and relative scale.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Term<V> {
    /// `velocity * t` (per second).
    ConstantVelocity { velocity: V },
    /// Smooth drift at constant acceleration: `acceleration * t^2 / 2`.
    Drift { acceleration: V },
    /// `amplitude * (sin(2 pi f t + phase) - sin(phase))`.
    Vibration {
        amplitude: V,
        frequency_hz: f64,
        #[serde(default)]
        phase_deg: f64,
    },
    /// A raised-cosine excursion of `amplitude` between `start_s` and `start_s + duration_s`,
    /// back to zero after it (a knock to the platform).
    Jolt {
        amplitude: V,
        start_s: f64,
        duration_s: f64,
    },
}

/// Values a term can carry.
pub trait TermValue: Copy {
    fn finite(&self) -> bool;
    fn scaled(&self, k: f64) -> Self;
    fn plus(&self, other: &Self) -> Self;
    const ZERO: Self;
}

impl TermValue for f64 {
    fn finite(&self) -> bool {
        self.is_finite()
    }
    fn scaled(&self, k: f64) -> Self {
        self * k
    }
    fn plus(&self, other: &Self) -> Self {
        self + other
    }
    const ZERO: Self = 0.0;
}

impl TermValue for [f64; 2] {
    fn finite(&self) -> bool {
        self.iter().all(|v| v.is_finite())
    }
    fn scaled(&self, k: f64) -> Self {
        [self[0] * k, self[1] * k]
    }
    fn plus(&self, other: &Self) -> Self {
        [self[0] + other[0], self[1] + other[1]]
    }
    const ZERO: Self = [0.0, 0.0];
}

impl<V: TermValue> Term<V> {
    /// The term's value at `t` seconds after exposure start.
    pub fn at(&self, t: f64) -> V {
        use std::f64::consts::{PI, TAU};
        match self {
            Term::ConstantVelocity { velocity } => velocity.scaled(t),
            Term::Drift { acceleration } => acceleration.scaled(0.5 * t * t),
            Term::Vibration {
                amplitude,
                frequency_hz,
                phase_deg,
            } => {
                let phase = phase_deg.to_radians();
                amplitude.scaled((TAU * frequency_hz * t + phase).sin() - phase.sin())
            }
            Term::Jolt {
                amplitude,
                start_s,
                duration_s,
            } => {
                let u = (t - start_s) / duration_s;
                if (0.0..=1.0).contains(&u) {
                    amplitude.scaled(0.5 * (1.0 - (2.0 * PI * u).cos()))
                } else {
                    V::ZERO
                }
            }
        }
    }

    fn check(&self, field: &str, name: &str) -> Result<()> {
        let bad = |msg: &str| Err(Error::input(name, field, msg));
        match self {
            Term::ConstantVelocity { velocity: v } | Term::Drift { acceleration: v } => {
                if !v.finite() {
                    return bad("must be finite");
                }
            }
            Term::Vibration {
                amplitude,
                frequency_hz,
                phase_deg,
            } => {
                if !(amplitude.finite() && frequency_hz.is_finite() && phase_deg.is_finite()) {
                    return bad("amplitude, frequency_hz and phase_deg must be finite");
                }
            }
            Term::Jolt {
                amplitude,
                start_s,
                duration_s,
            } => {
                if !(amplitude.finite()
                    && start_s.is_finite()
                    && duration_s.is_finite()
                    && *duration_s > 0.0)
                {
                    return bad("amplitude and start_s must be finite, duration_s positive");
                }
            }
        }
        Ok(())
    }
}

/// Image motion over the exposure: profiles summed per component, or a trajectory file.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionSpec {
    /// Centre of rotation and scaling; default the frame centre.
    #[serde(default)]
    pub center_px: Option<[f64; 2]>,
    #[serde(default)]
    pub translation: Vec<Term<[f64; 2]>>,
    #[serde(default)]
    pub rotation_deg: Vec<Term<f64>>,
    /// Relative scale change: the scale is `1 + sum of terms`.
    #[serde(default)]
    pub scale: Vec<Term<f64>>,
    /// CSV `t,a,b,c,d,e,f` of Eq. (6) maps; excludes the profiles.
    #[serde(default)]
    pub trajectory: Option<PathBuf>,
}

fn sum_at<V: TermValue>(terms: &[Term<V>], t: f64) -> V {
    terms
        .iter()
        .fold(V::ZERO, |acc, term| acc.plus(&term.at(t)))
}

impl MotionSpec {
    /// Checks the terms and that profiles and a trajectory file are not mixed.
    pub fn validate(&self, name: &str) -> Result<()> {
        if self
            .center_px
            .is_some_and(|c| !c.iter().all(|v| v.is_finite()))
        {
            return Err(Error::input(name, "motion.center_px", "must be finite"));
        }
        let profiles =
            !(self.translation.is_empty() && self.rotation_deg.is_empty() && self.scale.is_empty());
        if profiles && self.trajectory.is_some() {
            return Err(Error::input(
                name,
                "motion.trajectory",
                "give either a trajectory file or profiles (translation, rotation_deg, scale), not both",
            ));
        }
        for (i, t) in self.translation.iter().enumerate() {
            t.check(&format!("motion.translation[{i}]"), name)?;
        }
        for (i, t) in self.rotation_deg.iter().enumerate() {
            t.check(&format!("motion.rotation_deg[{i}]"), name)?;
        }
        for (i, t) in self.scale.iter().enumerate() {
            t.check(&format!("motion.scale[{i}]"), name)?;
        }
        Ok(())
    }
}

/// The motion of one exposure, ready to evaluate.
#[derive(Debug, Clone)]
pub enum Motion {
    Profiles {
        center: [f64; 2],
        spec: MotionSpec,
    },
    /// Maps at increasing times, linearly interpolated; the first is at or before 0 and the
    /// table is renormalised so that `M(0) = I`.
    Table {
        t: Vec<f64>,
        maps: Vec<Affine>,
    },
}

impl Motion {
    /// Builds the motion of a loaded scene (reading its trajectory file if it names one).
    pub fn from_scene(loaded: &LoadedScene) -> Result<Self> {
        let spec = &loaded.scene.motion;
        let rig = &loaded.scene.rig;
        match &spec.trajectory {
            Some(path) => read_trajectory(&loaded.resolve(path), rig.exposure_s),
            None => Ok(Motion::Profiles {
                center: spec
                    .center_px
                    .unwrap_or([rig.width as f64 / 2.0, rig.height as f64 / 2.0]),
                spec: spec.clone(),
            }),
        }
    }

    /// `M(t)`.
    pub fn at(&self, t: f64) -> Affine {
        match self {
            Motion::Profiles { center, spec } => Affine::similarity_about(
                *center,
                sum_at(&spec.rotation_deg, t).to_radians(),
                1.0 + sum_at(&spec.scale, t),
                sum_at(&spec.translation, t),
            ),
            Motion::Table { t: times, maps } => table_at(times, maps, t),
        }
    }
}

/// Linear interpolation in a table of maps at increasing times (held at the ends).
fn table_at(times: &[f64], maps: &[Affine], t: f64) -> Affine {
    let hi = times.partition_point(|&s| s < t).clamp(1, times.len() - 1);
    let w = ((t - times[hi - 1]) / (times[hi] - times[hi - 1])).clamp(0.0, 1.0);
    maps[hi - 1].lerp(&maps[hi], w)
}

/// Reads a trajectory CSV (`t,a,b,c,d,e,f`, times in seconds from exposure start) covering
/// `[0, exposure_s]`; every map must be invertible.
fn read_trajectory(path: &Path, exposure_s: f64) -> Result<Motion> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| Error::io(format!("opening {name}"), e))?;
    let mut csv = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .comment(Some(b'#'))
        .from_reader(std::io::BufReader::new(file));
    let header = csv
        .headers()
        .map_err(|e| Error::input(&name, "line 1", e.to_string()))?
        .clone();
    let want = ["t", "a", "b", "c", "d", "e", "f"];
    if header.iter().ne(want.iter().copied()) {
        return Err(Error::input(
            &name,
            "line 1",
            format!("header must be {}", want.join(",")),
        ));
    }
    let (mut t, mut maps) = (Vec::new(), Vec::new());
    for row in csv.records() {
        let row = row.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            Error::input(&name, format!("line {line}"), e.to_string())
        })?;
        let line = row.position().map_or(0, |p| p.line());
        let mut v = [0.0; 7];
        for (i, cell) in row.iter().enumerate() {
            v[i] = cell
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    Error::input(
                        &name,
                        format!("line {line}, column '{}'", want[i]),
                        format!("'{cell}' is not a finite number"),
                    )
                })?;
        }
        if t.last().is_some_and(|&p| v[0] <= p) {
            return Err(Error::input(
                &name,
                format!("line {line}, column 't'"),
                "times must increase",
            ));
        }
        let m = Affine {
            a: v[1],
            b: v[2],
            c: v[3],
            d: v[4],
            e: v[5],
            f: v[6],
        };
        if m.inverse().is_none() {
            return Err(Error::input(
                &name,
                format!("line {line}"),
                "the map is not invertible",
            ));
        }
        t.push(v[0]);
        maps.push(m);
    }
    if t.len() < 2 || t[0] > 0.0 || t[t.len() - 1] < exposure_s {
        return Err(Error::input(
            &name,
            "rows",
            format!(
                "the trajectory must cover the exposure [0, {exposure_s}] s with at least two rows"
            ),
        ));
    }
    let start_inv = table_at(&t, &maps, 0.0)
        .inverse()
        .ok_or_else(|| Error::input(&name, "rows", "the map at t = 0 is not invertible"))?;
    let maps = maps.iter().map(|m| m.compose(&start_inv)).collect();
    Ok(Motion::Table { t, maps })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_term_is_zero_at_start_and_has_its_shape() {
        let terms: Vec<Term<f64>> = vec![
            Term::ConstantVelocity { velocity: 3.0 },
            Term::Drift { acceleration: 4.0 },
            Term::Vibration {
                amplitude: 2.0,
                frequency_hz: 1.0,
                phase_deg: 30.0,
            },
            Term::Jolt {
                amplitude: 5.0,
                start_s: 0.5,
                duration_s: 0.2,
            },
        ];
        for term in &terms {
            assert_eq!(term.at(0.0), 0.0, "{term:?}");
        }
        assert_eq!(terms[0].at(2.0), 6.0);
        assert_eq!(terms[1].at(2.0), 8.0);
        assert!((terms[2].at(0.25) - 2.0 * (120f64.to_radians().sin() - 0.5)).abs() < 1e-12);
        assert!((terms[3].at(0.6) - 5.0).abs() < 1e-12);
        assert_eq!(terms[3].at(0.8), 0.0);
    }

    #[test]
    fn profiles_give_identity_at_start() {
        let spec = MotionSpec {
            translation: vec![Term::ConstantVelocity {
                velocity: [10.0, -5.0],
            }],
            rotation_deg: vec![Term::Vibration {
                amplitude: 1.0,
                frequency_hz: 3.0,
                phase_deg: 45.0,
            }],
            ..Default::default()
        };
        let m = Motion::Profiles {
            center: [16.0, 16.0],
            spec,
        };
        let m0 = m.at(0.0);
        assert!(m0.max_distance_on_rect(&Affine::IDENTITY, 32.0, 32.0) < 1e-12);
        let c = m.at(1.0).apply([16.0, 16.0]);
        assert!((c[0] - 26.0).abs() < 1e-9 && (c[1] - 11.0).abs() < 1e-9);
    }
}
