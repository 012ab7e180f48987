//! The per-instant motion fit of section 4 with its fallbacks: the selected model (affine Eq. 6,
//! rigid or similarity) when enough well-spread PSDs are valid, a simpler model otherwise.

use serde::{Deserialize, Serialize};

use crate::geometry::pointfit::{
    fit_affine, fit_rigid, fit_similarity, fit_translation, spread_condition,
};
use crate::geometry::Affine;

/// The motion model a user selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MotionModel {
    /// Full affine map per instant, Eq. (6); needs three non-collinear PSDs.
    #[default]
    Affine,
    /// Rotation and translation (SVD); two PSDs suffice.
    Rigid,
    /// Rotation, uniform scale and translation; two PSDs suffice.
    Similarity,
}

/// The model actually fitted at one instant (after fallbacks).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FitKind {
    Affine,
    Rigid,
    Similarity,
    Translation,
}

/// Above this condition number of the PSD layout the affine fit is not trusted (the points are
/// nearly collinear) and the instant falls back to the two-point model.
pub const MAX_AFFINE_CONDITION: f64 = 1e6;

/// The transform fitted at one instant and how it was obtained.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InstantFit {
    pub transform: Affine,
    pub kind: FitKind,
    /// The selected affine model was refused because the layout was nearly collinear.
    pub ill_conditioned: bool,
}

/// Fits `src -> dst` with `model`, falling back to similarity (or rigid, when selected) from two
/// points or an ill-conditioned layout, and to translation from one point or coincident points.
/// `None` only when no point is given.
pub fn fit_instant(model: MotionModel, src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<InstantFit> {
    if src.is_empty() {
        return None;
    }
    let mut ill_conditioned = false;
    if model == MotionModel::Affine && src.len() >= 3 {
        if spread_condition(src) <= MAX_AFFINE_CONDITION {
            if let Some(transform) = fit_affine(src, dst) {
                return Some(InstantFit {
                    transform,
                    kind: FitKind::Affine,
                    ill_conditioned,
                });
            }
        }
        ill_conditioned = true;
    }
    if src.len() >= 2 {
        let two_point = if model == MotionModel::Rigid {
            fit_rigid(src, dst).map(|t| (t, FitKind::Rigid))
        } else {
            fit_similarity(src, dst).map(|t| (t, FitKind::Similarity))
        };
        if let Some((transform, kind)) = two_point {
            return Some(InstantFit {
                transform,
                kind,
                ill_conditioned,
            });
        }
    }
    fit_translation(src, dst).map(|transform| InstantFit {
        transform,
        kind: FitKind::Translation,
        ill_conditioned,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fallbacks_follow_the_number_and_layout_of_points() {
        let src = [[0.0, 0.0], [100.0, 0.0], [0.0, 100.0]];
        let m = Affine::translation(1.0, 2.0);
        let dst: Vec<_> = src.iter().map(|&p| m.apply(p)).collect();
        assert_eq!(
            fit_instant(MotionModel::Affine, &src, &dst).unwrap().kind,
            FitKind::Affine
        );
        assert_eq!(
            fit_instant(MotionModel::Affine, &src[..2], &dst[..2])
                .unwrap()
                .kind,
            FitKind::Similarity
        );
        assert_eq!(
            fit_instant(MotionModel::Rigid, &src, &dst).unwrap().kind,
            FitKind::Rigid
        );
        assert_eq!(
            fit_instant(MotionModel::Affine, &src[..1], &dst[..1])
                .unwrap()
                .kind,
            FitKind::Translation
        );
        assert!(fit_instant(MotionModel::Affine, &[], &[]).is_none());
        let collinear = [[0.0, 0.0], [50.0, 50.0 + 1e-9], [100.0, 100.0]];
        let dst: Vec<_> = collinear.iter().map(|&p| m.apply(p)).collect();
        let fit = fit_instant(MotionModel::Affine, &collinear, &dst).unwrap();
        assert!(fit.ill_conditioned);
        assert_eq!(fit.kind, FitKind::Similarity);
        assert!(fit.transform.max_distance_on_rect(&m, 100.0, 100.0) < 1e-6);
    }
}
