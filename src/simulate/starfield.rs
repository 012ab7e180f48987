//! The starfield source: `count` Gaussian stars at uniformly random positions over the whole
//! canvas (so stars drift in from outside the frame), fluxes drawn from the declared
//! distribution, on a dark background. Drawn from its own seeded random stream.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::render::Canvas;
use super::scene::gaussian_flux;
use crate::{Error, Result};

/// Distribution of star fluxes (integrated intensity, full-scale units times pixels).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "distribution", rename_all = "snake_case", deny_unknown_fields)]
pub enum FluxDistribution {
    Uniform {
        min: f64,
        max: f64,
    },
    LogUniform {
        min: f64,
        max: f64,
    },
    /// `N(> F) ∝ F^-index` between `min` and `max`.
    PowerLaw {
        min: f64,
        max: f64,
        index: f64,
    },
}

/// One star: frame position (may lie in the margin) and integrated flux.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Star {
    pub pos: [f64; 2],
    pub flux: f64,
}

impl FluxDistribution {
    /// Checks the bounds (`0 < min <= max`, finite) and the index (positive); errors name the
    /// scene file `name` and the field.
    pub fn validate(&self, name: &str) -> Result<()> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let (min, max, index) = match *self {
            FluxDistribution::Uniform { min, max } => (min, max, None),
            FluxDistribution::LogUniform { min, max } => (min, max, None),
            FluxDistribution::PowerLaw { min, max, index } => (min, max, Some(index)),
        };
        if !(positive(min) && max.is_finite() && min <= max) {
            return Err(Error::input(
                name,
                "source.flux",
                "needs 0 < min <= max, finite",
            ));
        }
        if index.is_some_and(|a| !positive(a)) {
            return Err(Error::input(name, "source.flux.index", "must be positive"));
        }
        Ok(())
    }

    /// Inverse-CDF draw from `u` in `[0, 1)`.
    fn quantile(&self, u: f64) -> f64 {
        match *self {
            FluxDistribution::Uniform { min, max } => min + u * (max - min),
            FluxDistribution::LogUniform { min, max } => min * (max / min).powf(u),
            FluxDistribution::PowerLaw { min, max, index } => {
                let (lo, hi) = (min.powf(-index), max.powf(-index));
                (lo - u * (lo - hi)).powf(-1.0 / index)
            }
        }
    }
}

/// Draws the stars of a canvas.
pub fn draw_stars(
    canvas: &Canvas,
    count: usize,
    flux: &FluxDistribution,
    rng: &mut ChaCha8Rng,
) -> Vec<Star> {
    let m = canvas.margin as f64;
    (0..count)
        .map(|_| {
            let x = rng.random::<f64>() * canvas.width as f64 - m;
            let y = rng.random::<f64>() * canvas.height as f64 - m;
            Star {
                pos: [x, y],
                flux: flux.quantile(rng.random::<f64>()),
            }
        })
        .collect()
}

/// Renders stars of width `sigma` onto the canvas.
pub fn render_stars(canvas: &mut Canvas, stars: &[Star], sigma: f64) {
    let unit = gaussian_flux(1.0, sigma);
    for s in stars {
        canvas.add_gaussian_spot(s.pos, s.flux / unit, sigma);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn fluxes_stay_in_range_and_power_law_favours_faint_stars() {
        let canvas = Canvas::dark(64, 64, 8);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let dist = FluxDistribution::PowerLaw {
            min: 1.0,
            max: 100.0,
            index: 1.5,
        };
        let stars = draw_stars(&canvas, 2000, &dist, &mut rng);
        assert!(stars.iter().all(|s| (1.0..=100.0).contains(&s.flux)));
        let faint = stars.iter().filter(|s| s.flux < 2.0).count();
        // P(F < 2) = (1 - 2^-1.5) / (1 - 100^-1.5) = 0.647.
        assert!((faint as f64 / 2000.0 - 0.647).abs() < 0.04, "{faint}");
        assert!(stars
            .iter()
            .all(|s| s.pos.iter().all(|&v| (-8.0..72.0).contains(&v))));
        let mut c = Canvas::dark(64, 64, 8);
        render_stars(&mut c, &stars[..1], 1.2);
        let total: f64 = c.data.iter().map(|&v| f64::from(v)).sum();
        let expect = stars[0].flux;
        // All of the flux lands unless the star sits within 5 sigma of the canvas edge.
        assert!(total <= expect * 1.0001 && total > 0.0);
    }
}
