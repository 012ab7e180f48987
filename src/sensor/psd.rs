//! What one lateral-effect PSD measures (paper Eq. 1-2) and when a sample can be trusted
//! (paper section 2: the spot leaving the active area runs the position to the edge and/or
//! changes the sum).

use serde::Serialize;

/// Position from electrode currents, Eq. (1): `X = (i1 - i2) / (i1 + i2) * L/2`, returned in the
/// same unit as `l` (mm for `L_mm`). Non-finite when `i1 + i2 == 0`; the caller marks such a
/// sample invalid.
pub fn position_from_currents(i_plus: f64, i_minus: f64, l: f64) -> f64 {
    (i_plus - i_minus) / (i_plus + i_minus) * l / 2.0
}

/// Total light, Eq. (2): `S = i1 + i2 = i3 + i4`. Both pairs are averaged, which halves the
/// electronic noise when the two agree.
pub fn sum_from_currents(i: [f64; 4]) -> f64 {
    0.5 * (i[0] + i[1] + i[2] + i[3])
}

/// Why a sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InvalidReason {
    /// The sum output is outside its valid range (spot lost or partly off the sensor).
    SumOutOfRange,
    /// The position is within 2 % of the range edge (spot running off the active area).
    NearEdge,
    /// A value computed from the sample is NaN or infinite (e.g. zero electrode currents).
    NonFinite,
    /// A tile of a PSD array is beyond its sum range or pinned at its position range while
    /// carrying light: its share of Eq. (21) cannot be trusted.
    TileSaturated,
    /// With the background estimated and removed, the feature's own share of the sum is below
    /// the valid range: the feature has left the sensor though the background keeps the sum up.
    FeatureLost,
}

/// Fraction of the position range next to each edge in which readings are rejected.
pub const EDGE_MARGIN: f64 = 0.02;

/// Validity test of one sample (section 2). `range_v` is the module's position range (±),
/// `sum_valid` the valid sum interval; `sum` is `None` when the stream has no sum column.
pub fn classify(
    x: f64,
    y: f64,
    sum: Option<f64>,
    range_v: f64,
    sum_valid: [f64; 2],
) -> Option<InvalidReason> {
    if !x.is_finite() || !y.is_finite() || sum.is_some_and(|s| !s.is_finite()) {
        return Some(InvalidReason::NonFinite);
    }
    if let Some(s) = sum {
        if s < sum_valid[0] || s > sum_valid[1] {
            return Some(InvalidReason::SumOutOfRange);
        }
    }
    let limit = range_v * (1.0 - EDGE_MARGIN);
    if x.abs() > limit || y.abs() > limit {
        return Some(InvalidReason::NearEdge);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn currents_give_centred_and_edge_positions() {
        assert_eq!(position_from_currents(1.0, 1.0, 4.0), 0.0);
        assert!((position_from_currents(3.0, 1.0, 4.0) - 1.0).abs() < 1e-12);
        assert!(position_from_currents(0.0, 0.0, 4.0).is_nan());
        assert!((sum_from_currents([1.0, 2.0, 1.5, 1.5]) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn classify_flags_each_reason() {
        let ok = classify(1.0, -2.0, Some(3.0), 10.0, [1.0, 6.0]);
        assert_eq!(ok, None);
        assert_eq!(
            classify(1.0, 1.0, Some(0.5), 10.0, [1.0, 6.0]),
            Some(InvalidReason::SumOutOfRange)
        );
        assert_eq!(
            classify(9.9, 1.0, Some(3.0), 10.0, [1.0, 6.0]),
            Some(InvalidReason::NearEdge)
        );
        assert_eq!(
            classify(f64::NAN, 1.0, None, 10.0, [1.0, 6.0]),
            Some(InvalidReason::NonFinite)
        );
        assert_eq!(classify(9.7, 0.0, None, 10.0, [1.0, 6.0]), None);
    }
}
