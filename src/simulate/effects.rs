//! The physics of each optional effect: what a PSD reads when its light is a set of Gaussian
//! spots, possibly clipped by the active area, plus uniform background (paper Eq. 3-4: the
//! reading is the intensity centroid over the sensor), and the camera's noise, saturation and
//! quantisation. Each function is called only for an effect the scene names.

use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

use super::render::normal_cdf;

/// A Gaussian spot on a PSD, in sensor coordinates: pixels along the sensor's axes from its
/// centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorSpot {
    pub pos: [f64; 2],
    pub flux: f64,
    pub sigma: f64,
    /// Whether the active area clips the spot; unclipped spots count whole.
    pub clipped: bool,
}

/// Mass and first moment of a 1-D Gaussian (centre `s`, width `sigma`, unit mass) over
/// `[-h, h]`: `(Phi(b) - Phi(a), s (Phi(b) - Phi(a)) + sigma (phi(a) - phi(b)))`.
fn clipped_1d(s: f64, sigma: f64, h: f64) -> (f64, f64) {
    let (a, b) = ((-h - s) / sigma, (h - s) / sigma);
    let pdf = |z: f64| (-0.5 * z * z).exp() / (std::f64::consts::TAU).sqrt();
    let mass = normal_cdf(b) - normal_cdf(a);
    (mass, s * mass + sigma * (pdf(a) - pdf(b)))
}

/// The light on a square sensor of half-side `half` (pixels): total power and its centroid.
/// `background` is the uniform intensity per pixel, contributing `background * (2 half)^2`
/// at the centre. Zero power gives a zero centroid.
pub fn sensor_centroid(spots: &[SensorSpot], half: f64, background: f64) -> (f64, [f64; 2]) {
    let mut mass = background * 4.0 * half * half;
    let mut moment = [0.0; 2];
    for s in spots {
        if s.clipped {
            let (mx, fx) = clipped_1d(s.pos[0], s.sigma, half);
            let (my, fy) = clipped_1d(s.pos[1], s.sigma, half);
            mass += s.flux * mx * my;
            moment[0] += s.flux * fx * my;
            moment[1] += s.flux * mx * fy;
        } else {
            mass += s.flux;
            moment[0] += s.flux * s.pos[0];
            moment[1] += s.flux * s.pos[1];
        }
    }
    if mass > 0.0 {
        (mass, [moment[0] / mass, moment[1] / mass])
    } else {
        (0.0, [0.0, 0.0])
    }
}

/// Poisson photon noise: full scale is `full_well_e` electrons.
pub fn photon_noise(plane: &mut [f32], full_well_e: f64, rng: &mut ChaCha8Rng) {
    for v in plane.iter_mut() {
        let lambda = f64::from(*v).max(0.0) * full_well_e;
        // Beyond the sampler's range (about 1.8e19 electrons) the relative noise is below 1e-9
        // and the mean is kept.
        if let Ok(poisson) = Poisson::new(lambda) {
            let electrons: f64 = poisson.sample(rng);
            *v = (electrons / full_well_e) as f32;
        }
    }
}

/// Additive Gaussian noise of standard deviation `sigma`.
pub fn gaussian_noise(values: &mut [f64], sigma: f64, rng: &mut ChaCha8Rng) {
    let normal = Normal::new(0.0, sigma).expect("sigma is finite and non-negative");
    for v in values.iter_mut() {
        *v += normal.sample(rng);
    }
}

/// Camera read noise, as [`gaussian_noise`] on an image plane.
pub fn read_noise(plane: &mut [f32], sigma: f64, rng: &mut ChaCha8Rng) {
    let normal = Normal::new(0.0, sigma as f32).expect("sigma is finite and non-negative");
    for v in plane.iter_mut() {
        *v += normal.sample(rng);
    }
}

/// Saturation at `level`.
pub fn saturate(plane: &mut [f32], level: f64) {
    let level = level as f32;
    plane.iter_mut().for_each(|v| *v = v.min(level));
}

/// Quantisation to `bits` over the full scale [0, 1] (values outside are clipped first, as an
/// ADC does).
pub fn quantise_image(plane: &mut [f32], bits: u8) {
    let levels = ((1u64 << bits) - 1) as f64;
    for v in plane.iter_mut() {
        *v = ((f64::from(*v).clamp(0.0, 1.0) * levels).round() / levels) as f32;
    }
}

/// Quantisation of a PSD output to steps of `step` volts.
pub fn quantise_volts(values: &mut [f64], step: f64) {
    values
        .iter_mut()
        .for_each(|v| *v = (*v / step).round() * step);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unclipped_spot_and_background_give_the_weighted_centroid() {
        let spot = SensorSpot {
            pos: [10.0, -4.0],
            flux: 100.0,
            sigma: 2.0,
            clipped: false,
        };
        let (mass, c) = sensor_centroid(&[spot], 20.0, 0.01);
        let bg = 0.01 * 1600.0;
        assert!((mass - 116.0).abs() < 1e-12);
        assert!((c[0] - 10.0 * 100.0 / (100.0 + bg)).abs() < 1e-12);
        assert!((c[1] + 4.0 * 100.0 / (100.0 + bg)).abs() < 1e-12);
    }

    #[test]
    fn clipped_spot_loses_light_and_runs_to_the_edge() {
        let inside = SensorSpot {
            pos: [0.0, 0.0],
            flux: 1.0,
            sigma: 1.0,
            clipped: true,
        };
        let (m, c) = sensor_centroid(&[inside], 10.0, 0.0);
        assert!((m - 1.0).abs() < 1e-6 && c[0].abs() < 1e-9);
        let at_edge = SensorSpot {
            pos: [10.0, 0.0],
            ..inside
        };
        let (m, c) = sensor_centroid(&[at_edge], 10.0, 0.0);
        assert!((m - 0.5).abs() < 1e-6, "half the spot is off: {m}");
        // Centroid of a half-Gaussian: edge - sigma sqrt(2/pi).
        assert!((c[0] - (10.0 - (2.0 / std::f64::consts::PI).sqrt())).abs() < 1e-5);
        let gone = SensorSpot {
            pos: [40.0, 0.0],
            ..inside
        };
        let (m, c) = sensor_centroid(&[gone], 10.0, 0.0);
        assert!(
            m < 1e-12 && c[0] <= 10.0,
            "the sum drops, the position stays at the edge"
        );
        assert_eq!(sensor_centroid(&[], 10.0, 0.0), (0.0, [0.0, 0.0]));
    }

    #[test]
    fn quantisation_and_saturation_hit_their_levels() {
        let mut p = vec![0.26f32, 1.2, -0.1, 0.9];
        saturate(&mut p, 0.8);
        assert_eq!(p[1], 0.8);
        quantise_image(&mut p, 2);
        let q: Vec<f32> = vec![1.0 / 3.0, 2.0 / 3.0, 0.0, 2.0 / 3.0];
        assert_eq!(p, q);
        let mut v = vec![0.012, -0.013];
        quantise_volts(&mut v, 0.01);
        assert!((v[0] - 0.01).abs() < 1e-15 && (v[1] + 0.01).abs() < 1e-15);
    }
}
