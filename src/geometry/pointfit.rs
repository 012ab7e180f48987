//! Least-squares fits of a point set `src` onto `dst` (both in pixels): translation, rigid
//! (rotation + translation by SVD, Kabsch), similarity (rotation, uniform scale, translation;
//! Umeyama in complex form) and full affine (Eq. 6). Each returns `None` when the points cannot
//! determine the model.

use nalgebra::{Matrix2, Matrix3, Vector3};

use super::Affine;

fn centroid(points: &[[f64; 2]]) -> [f64; 2] {
    let n = points.len() as f64;
    let (sx, sy) = points
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    [sx / n, sy / n]
}

/// Mean shift from `src` to `dst`.
pub fn fit_translation(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<Affine> {
    if src.is_empty() || src.len() != dst.len() {
        return None;
    }
    let (cs, cd) = (centroid(src), centroid(dst));
    Some(Affine::translation(cd[0] - cs[0], cd[1] - cs[1]))
}

/// Rotation from `src` to `dst` about the centroids and the shift between them.
fn from_linear(lin: Matrix2<f64>, cs: [f64; 2], cd: [f64; 2]) -> Affine {
    Affine {
        a: lin[(0, 0)],
        b: lin[(0, 1)],
        c: cd[0] - lin[(0, 0)] * cs[0] - lin[(0, 1)] * cs[1],
        d: lin[(1, 0)],
        e: lin[(1, 1)],
        f: cd[1] - lin[(1, 0)] * cs[0] - lin[(1, 1)] * cs[1],
    }
}

/// Rigid fit (Kabsch): the rotation `R = V diag(1, det) U^T` from the SVD of the cross-covariance
/// `sum (s - cs)(d - cd)^T`, with reflections excluded.
pub fn fit_rigid(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<Affine> {
    if src.len() < 2 || src.len() != dst.len() {
        return None;
    }
    let (cs, cd) = (centroid(src), centroid(dst));
    let mut cov = Matrix2::zeros();
    for (s, d) in src.iter().zip(dst) {
        let (sx, sy) = (s[0] - cs[0], s[1] - cs[1]);
        let (dx, dy) = (d[0] - cd[0], d[1] - cd[1]);
        cov += Matrix2::new(sx * dx, sx * dy, sy * dx, sy * dy);
    }
    if cov.norm() < 1e-18 {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let v = vt.transpose();
    let det = (v * u.transpose()).determinant().signum();
    let rot = v * Matrix2::new(1.0, 0.0, 0.0, det) * u.transpose();
    Some(from_linear(rot, cs, cd))
}

/// Similarity fit (rotation, uniform scale, shift) by least squares of `d - cd = z (s - cs)`
/// over a complex `z = scale e^{i theta}`.
pub fn fit_similarity(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<Affine> {
    if src.len() < 2 || src.len() != dst.len() {
        return None;
    }
    let (cs, cd) = (centroid(src), centroid(dst));
    let (mut re, mut im, mut ss) = (0.0, 0.0, 0.0);
    for (s, d) in src.iter().zip(dst) {
        let (sx, sy) = (s[0] - cs[0], s[1] - cs[1]);
        let (dx, dy) = (d[0] - cd[0], d[1] - cd[1]);
        re += dx * sx + dy * sy;
        im += dy * sx - dx * sy;
        ss += sx * sx + sy * sy;
    }
    if ss < 1e-18 {
        return None;
    }
    let (zr, zi) = (re / ss, im / ss);
    Some(from_linear(Matrix2::new(zr, -zi, zi, zr), cs, cd))
}

/// Condition number (ratio of singular values) of the centred, RMS-normalised source points:
/// large when they are nearly collinear, infinite when they coincide. Translation-invariant and
/// scale-invariant, so it measures the geometry alone.
pub fn spread_condition(src: &[[f64; 2]]) -> f64 {
    if src.len() < 2 {
        return f64::INFINITY;
    }
    let cs = centroid(src);
    let (mut xx, mut xy, mut yy) = (0.0, 0.0, 0.0);
    for s in src {
        let (x, y) = (s[0] - cs[0], s[1] - cs[1]);
        xx += x * x;
        xy += x * y;
        yy += y * y;
    }
    let tr = xx + yy;
    let disc = ((xx - yy).powi(2) + 4.0 * xy * xy).sqrt();
    let (l1, l2) = ((tr + disc) / 2.0, (tr - disc) / 2.0);
    if l1 <= 0.0 {
        return f64::INFINITY;
    }
    if l2 <= l1 * 1e-300 {
        return f64::INFINITY;
    }
    (l1 / l2).sqrt()
}

/// Full affine least-squares fit, Eq. (6), from three or more points: normal equations of the
/// design `[x - cx, y - cy, 1]` (centred for conditioning); `None` for (numerically) collinear
/// points.
pub fn fit_affine(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Option<Affine> {
    if src.len() < 3 || src.len() != dst.len() || spread_condition(src) > 1e12 {
        return None;
    }
    let (cs, cd) = (centroid(src), centroid(dst));
    let mut ata = Matrix3::zeros();
    let mut atx = Vector3::zeros();
    let mut aty = Vector3::zeros();
    for (s, d) in src.iter().zip(dst) {
        let row = Vector3::new(s[0] - cs[0], s[1] - cs[1], 1.0);
        ata += row * row.transpose();
        atx += row * (d[0] - cd[0]);
        aty += row * (d[1] - cd[1]);
    }
    let chol = ata.cholesky()?;
    let px = chol.solve(&atx);
    let py = chol.solve(&aty);
    let lin = Matrix2::new(px[0], px[1], py[0], py[1]);
    let mut m = from_linear(lin, cs, cd);
    m.c += px[2];
    m.f += py[2];
    m.is_finite().then_some(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(m: &Affine, n: &Affine, tol: f64) -> bool {
        m.max_distance_on_rect(n, 100.0, 100.0) < tol
    }

    #[test]
    fn each_fit_recovers_its_own_model_exactly() {
        let src = [[10.0, 10.0], [90.0, 15.0], [40.0, 80.0], [70.0, 60.0]];
        let sim = Affine::similarity_about([50.0, 50.0], 0.05, 1.01, [2.0, -3.0]);
        let rigid = Affine::similarity_about([50.0, 50.0], -0.2, 1.0, [5.0, 1.0]);
        let aff = Affine {
            a: 1.01,
            b: 0.03,
            c: 2.0,
            d: -0.02,
            e: 0.98,
            f: -1.0,
        };
        let map = |m: &Affine| src.iter().map(|&p| m.apply(p)).collect::<Vec<_>>();
        assert!(close(&fit_affine(&src, &map(&aff)).unwrap(), &aff, 1e-9));
        assert!(close(
            &fit_similarity(&src, &map(&sim)).unwrap(),
            &sim,
            1e-9
        ));
        assert!(close(&fit_rigid(&src, &map(&rigid)).unwrap(), &rigid, 1e-9));
        let t = Affine::translation(3.0, 4.0);
        assert!(close(&fit_translation(&src, &map(&t)).unwrap(), &t, 1e-12));
        // Rigid and similarity from only two points.
        assert!(close(
            &fit_rigid(&src[..2], &map(&rigid)[..2]).unwrap(),
            &rigid,
            1e-9
        ));
        assert!(close(
            &fit_similarity(&src[..2], &map(&sim)[..2]).unwrap(),
            &sim,
            1e-9
        ));
    }

    #[test]
    fn degenerate_sets_are_refused_or_flagged() {
        let collinear = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]];
        assert!(spread_condition(&collinear) > 1e12);
        assert!(fit_affine(&collinear, &collinear).is_none());
        let good = [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]];
        assert!(spread_condition(&good) < 3.0);
        let same = [[5.0, 5.0], [5.0, 5.0]];
        assert!(fit_similarity(&same, &same).is_none());
        assert_eq!(spread_condition(&same), f64::INFINITY);
    }
}
