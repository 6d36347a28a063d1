//! Two-view epipolar geometry for geometric verification: a robust fundamental matrix on
//! normalised (undistorted, intrinsics removed) image coordinates.
//!
//! With the intrinsics known, a fundamental matrix on normalised coordinates is an essential
//! matrix without its two equal singular values enforced. RAUL uses it only to sort raw matches
//! into inliers and outliers (the mapper re-estimates the geometry of its initial pair from the
//! inliers, `reference/colmap-3.8.md` §2), so the seven-point sample (closed-form cubic) is enough and much
//! cheaper than a five-point solver. Estimation is LO-RANSAC: minimal seven-point samples, a
//! least-squares eight-point refit on the inliers of every new best model, an adaptive trial
//! count, and a final refit. Errors are Sampson distances.

use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector3};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// RANSAC settings, in normalised image units where a length is concerned.
#[derive(Debug, Clone)]
pub struct RansacOptions {
    /// Inlier threshold on the Sampson distance (normalised units: pixels / focal length).
    pub max_error: f64,
    /// Stop when a better model is this unlikely to exist.
    pub confidence: f64,
    /// Trials at least (unless every sample is degenerate) and at most.
    pub min_num_trials: usize,
    pub max_num_trials: usize,
    /// The trial count never needs to exceed what this inlier ratio would need.
    pub min_inlier_ratio: f64,
    /// Multiplier on the adaptive trial count (COLMAP uses 3).
    pub dyn_num_trials_multiplier: f64,
    /// Local optimisation refits after a new best model.
    pub local_iterations: usize,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions {
            max_error: 4.0 / 300.0,
            confidence: 0.999,
            min_num_trials: 30,
            max_num_trials: 2000,
            min_inlier_ratio: 0.1,
            dyn_num_trials_multiplier: 3.0,
            local_iterations: 4,
        }
    }
}

/// A robust estimate: the model, which correspondences are inliers, and the work done.
#[derive(Debug, Clone)]
pub struct FundamentalEstimate {
    /// `x2ᵀ F x1 = 0` for inliers (homogeneous normalised coordinates).
    pub f: Matrix3<f64>,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    pub trials: usize,
}

/// Squared Sampson distance of `(x1, x2)` to the epipolar geometry `f`.
#[inline]
pub fn sampson_sq(f: &Matrix3<f64>, x1: [f64; 2], x2: [f64; 2]) -> f64 {
    let (u1, v1, u2, v2) = (x1[0], x1[1], x2[0], x2[1]);
    let fx1_0 = f[(0, 0)] * u1 + f[(0, 1)] * v1 + f[(0, 2)];
    let fx1_1 = f[(1, 0)] * u1 + f[(1, 1)] * v1 + f[(1, 2)];
    let fx1_2 = f[(2, 0)] * u1 + f[(2, 1)] * v1 + f[(2, 2)];
    let ftx2_0 = f[(0, 0)] * u2 + f[(1, 0)] * v2 + f[(2, 0)];
    let ftx2_1 = f[(0, 1)] * u2 + f[(1, 1)] * v2 + f[(2, 1)];
    let e = u2 * fx1_0 + v2 * fx1_1 + fx1_2;
    let den = fx1_0 * fx1_0 + fx1_1 * fx1_1 + ftx2_0 * ftx2_0 + ftx2_1 * ftx2_1;
    if den <= 0.0 {
        return f64::INFINITY;
    }
    e * e / den
}

/// The epipolar constraint row of one correspondence (F row-major).
#[inline]
fn constraint_row(x1: [f64; 2], x2: [f64; 2]) -> [f64; 9] {
    let (u1, v1, u2, v2) = (x1[0], x1[1], x2[0], x2[1]);
    [u2 * u1, u2 * v1, u2, v2 * u1, v2 * v1, v2, u1, v1, 1.0]
}

fn to_matrix(f: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::new(f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8])
}

/// The two-dimensional null space of a 7×9 system by Gauss-Jordan elimination with full
/// pivoting; `None` when the rows are (numerically) dependent.
fn null_space_7x9(mut a: [[f64; 9]; 7]) -> Option<([f64; 9], [f64; 9])> {
    let scale = a
        .iter()
        .flat_map(|r| r.iter())
        .fold(0.0f64, |m, v| m.max(v.abs()));
    if scale == 0.0 || !scale.is_finite() {
        return None;
    }
    let mut pivot_col = [usize::MAX; 7];
    let mut is_pivot = [false; 9];
    for r in 0..7 {
        let (mut bi, mut bj, mut bv) = (r, usize::MAX, 0.0f64);
        for (i, row) in a.iter().enumerate().skip(r) {
            for (j, &v) in row.iter().enumerate() {
                if !is_pivot[j] && v.abs() > bv {
                    (bi, bj, bv) = (i, j, v.abs());
                }
            }
        }
        if bj == usize::MAX || bv <= 1e-12 * scale {
            return None;
        }
        a.swap(r, bi);
        let p = a[r][bj];
        for v in a[r].iter_mut() {
            *v /= p;
        }
        let pivot_row = a[r];
        for (i, row) in a.iter_mut().enumerate() {
            if i != r {
                let m = row[bj];
                if m != 0.0 {
                    for (v, pv) in row.iter_mut().zip(pivot_row.iter()) {
                        *v -= m * pv;
                    }
                }
            }
        }
        pivot_col[r] = bj;
        is_pivot[bj] = true;
    }
    let free: Vec<usize> = (0..9).filter(|&j| !is_pivot[j]).collect();
    let basis = |c: usize| {
        let mut x = [0.0; 9];
        x[c] = 1.0;
        for r in 0..7 {
            x[pivot_col[r]] = -a[r][c];
        }
        x
    };
    Some((basis(free[0]), basis(free[1])))
}

/// Real roots of `c3 t³ + c2 t² + c1 t + c0`.
fn real_cubic_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
    let m = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if m == 0.0 || !m.is_finite() {
        return Vec::new();
    }
    let (c3, c2, c1, c0) = (c3 / m, c2 / m, c1 / m, c0 / m);
    if c3.abs() < 1e-12 {
        // Quadratic (or linear).
        if c2.abs() < 1e-12 {
            return if c1.abs() < 1e-12 {
                Vec::new()
            } else {
                vec![-c0 / c1]
            };
        }
        let d = c1 * c1 - 4.0 * c2 * c0;
        if d < 0.0 {
            return Vec::new();
        }
        let s = d.sqrt();
        let q = -0.5 * (c1 + c1.signum() * s);
        let mut r = vec![q / c2];
        if q != 0.0 {
            r.push(c0 / q);
        }
        return r;
    }
    let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
    let p = b - a * a / 3.0;
    let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    // A (near) double root counts as two real roots, not as the one a tiny positive
    // discriminant from rounding would give.
    let mut roots = if disc > 1e-12 {
        let s = disc.sqrt();
        vec![(-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt() - a / 3.0]
    } else if p >= 0.0 {
        vec![-a / 3.0]
    } else {
        let r = 2.0 * (-p / 3.0).sqrt();
        let phi = ((3.0 * q) / (p * r)).clamp(-1.0, 1.0).acos() / 3.0;
        (0..3)
            .map(|k| r * (phi - 2.0 * std::f64::consts::PI * k as f64 / 3.0).cos() - a / 3.0)
            .collect()
    };
    // One Newton step each against rounding.
    for t in roots.iter_mut() {
        let f = ((c3 * *t + c2) * *t + c1) * *t + c0;
        let df = (3.0 * c3 * *t + 2.0 * c2) * *t + c1;
        if df.abs() > 1e-15 {
            *t -= f / df;
        }
    }
    roots
}

/// The fundamental matrices (one or three) through seven correspondences.
pub fn seven_point(x1: &[[f64; 2]; 7], x2: &[[f64; 2]; 7]) -> Vec<Matrix3<f64>> {
    let mut a = [[0.0; 9]; 7];
    for i in 0..7 {
        a[i] = constraint_row(x1[i], x2[i]);
    }
    let Some((f1, f2)) = null_space_7x9(a) else {
        return Vec::new();
    };
    let (f1, f2) = (to_matrix(&f1), to_matrix(&f2));
    // det(F2 + t (F1 - F2)) is a cubic in t; its coefficients from four samples.
    let d = f1 - f2;
    let det = |t: f64| (f2 + d * t).determinant();
    let (p0, p1, pm1, p2) = (det(0.0), det(1.0), det(-1.0), det(2.0));
    let c0 = p0;
    let c2 = (p1 + pm1) / 2.0 - c0;
    let s = (p1 - pm1) / 2.0; // c1 + c3
    let c3 = (p2 - c0 - 4.0 * c2 - 2.0 * s) / 6.0;
    let c1 = s - c3;
    real_cubic_roots(c3, c2, c1, c0)
        .into_iter()
        .filter(|t| t.is_finite())
        .map(|t| {
            let f = f2 + d * t;
            let n = f.norm();
            f / n
        })
        .collect()
}

/// Least-squares fundamental matrix through `idx` (at least 8) with Hartley normalisation
/// and rank 2 enforced.
pub fn eight_point(x1: &[[f64; 2]], x2: &[[f64; 2]], idx: &[usize]) -> Option<Matrix3<f64>> {
    if idx.len() < 8 {
        return None;
    }
    let norm = |pts: &[[f64; 2]]| -> Matrix3<f64> {
        let n = idx.len() as f64;
        let (mut cx, mut cy) = (0.0, 0.0);
        for &i in idx {
            cx += pts[i][0];
            cy += pts[i][1];
        }
        cx /= n;
        cy /= n;
        let mut d = 0.0;
        for &i in idx {
            d += ((pts[i][0] - cx).powi(2) + (pts[i][1] - cy).powi(2)).sqrt();
        }
        d /= n;
        let s = if d > 0.0 {
            std::f64::consts::SQRT_2 / d
        } else {
            1.0
        };
        Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0)
    };
    let (t1, t2) = (norm(x1), norm(x2));
    let apply = |t: &Matrix3<f64>, p: [f64; 2]| {
        [t[(0, 0)] * p[0] + t[(0, 2)], t[(1, 1)] * p[1] + t[(1, 2)]]
    };
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for &i in idx {
        let r = constraint_row(apply(&t1, x1[i]), apply(&t2, x2[i]));
        for a in 0..9 {
            for b in a..9 {
                ata[(a, b)] += r[a] * r[b];
            }
        }
    }
    for a in 0..9 {
        for b in 0..a {
            ata[(a, b)] = ata[(b, a)];
        }
    }
    let eig = SymmetricEigen::new(ata);
    let k = eig.eigenvalues.imin();
    let v = eig.eigenvectors.column(k);
    let f = Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]);
    let svd = f.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = svd.singular_values;
    let f = u * Matrix3::from_diagonal(&Vector3::new(s[0], s[1], 0.0)) * vt;
    // Undo the normalisation: x2ᵀ T2ᵀ F T1 x1.
    let f = t2.transpose() * f * t1;
    let n = f.norm();
    if !(n > 0.0 && n.is_finite()) {
        return None;
    }
    Some(f / n)
}

/// The essential matrix nearest to `f` (singular values equalised, third zeroed).
pub fn nearest_essential(f: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = f.svd(true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => {
            let s = (svd.singular_values[0] + svd.singular_values[1]) / 2.0;
            u * Matrix3::from_diagonal(&Vector3::new(s, s, 0.0)) * vt
        }
        _ => *f,
    }
}

/// Trials needed to draw one all-inlier sample of `sample` points with `confidence` when
/// a share `ratio` of the correspondences are inliers.
pub fn num_trials(ratio: f64, sample: usize, confidence: f64) -> usize {
    let p = ratio.clamp(0.0, 1.0).powi(sample as i32);
    if p >= 1.0 {
        return 1;
    }
    if p <= 0.0 {
        return usize::MAX;
    }
    let n = (1.0 - confidence).ln() / (1.0 - p).ln();
    if n.is_finite() {
        n.ceil().max(1.0) as usize
    } else {
        usize::MAX
    }
}

/// Inlier count and the sum of inlier residuals (ties go to the smaller sum).
fn score(f: &Matrix3<f64>, x1: &[[f64; 2]], x2: &[[f64; 2]], thr2: f64) -> (usize, f64) {
    let mut n = 0;
    let mut sum = 0.0;
    for (a, b) in x1.iter().zip(x2) {
        let r = sampson_sq(f, *a, *b);
        if r < thr2 {
            n += 1;
            sum += r;
        }
    }
    (n, sum)
}

fn inlier_indices(f: &Matrix3<f64>, x1: &[[f64; 2]], x2: &[[f64; 2]], thr2: f64) -> Vec<usize> {
    (0..x1.len())
        .filter(|&i| sampson_sq(f, x1[i], x2[i]) < thr2)
        .collect()
}

/// Robust fundamental matrix of the correspondences `x1[i] ↔ x2[i]`, reproducible for a
/// given `seed`. `None` with fewer than 8 correspondences or when no sample gives a model.
pub fn estimate_fundamental(
    x1: &[[f64; 2]],
    x2: &[[f64; 2]],
    opts: &RansacOptions,
    seed: u64,
) -> Option<FundamentalEstimate> {
    let n = x1.len();
    assert_eq!(n, x2.len());
    if n < 8 {
        return None;
    }
    let thr2 = opts.max_error * opts.max_error;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cap = opts
        .max_num_trials
        .min(num_trials(opts.min_inlier_ratio, 7, opts.confidence))
        .max(1);
    let mut dyn_max = cap;
    let mut best: Option<(usize, f64, Matrix3<f64>)> = None;
    let better = |c: (usize, f64), b: &Option<(usize, f64, Matrix3<f64>)>| match b {
        None => c.0 > 0,
        Some((bn, bs, _)) => c.0 > *bn || (c.0 == *bn && c.1 < *bs),
    };
    let mut trials = 0;
    let mut s1 = [[0.0; 2]; 7];
    let mut s2 = [[0.0; 2]; 7];
    while trials < cap && (trials < dyn_max || trials < opts.min_num_trials) {
        trials += 1;
        let mut idx = [0usize; 7];
        let mut k = 0;
        while k < 7 {
            let i = rng.gen_range(0..n);
            if !idx[..k].contains(&i) {
                idx[k] = i;
                k += 1;
            }
        }
        for (j, &i) in idx.iter().enumerate() {
            s1[j] = x1[i];
            s2[j] = x2[i];
        }
        for f in seven_point(&s1, &s2) {
            let sc = score(&f, x1, x2, thr2);
            if !better(sc, &best) {
                continue;
            }
            best = Some((sc.0, sc.1, f));
            // Local optimisation: refit on the inliers while that helps.
            for _ in 0..opts.local_iterations {
                let (_, _, bf) = best.unwrap();
                let inl = inlier_indices(&bf, x1, x2, thr2);
                let Some(g) = eight_point(x1, x2, &inl) else {
                    break;
                };
                let sg = score(&g, x1, x2, thr2);
                if better(sg, &best) {
                    best = Some((sg.0, sg.1, g));
                } else {
                    break;
                }
            }
            let ratio = best.unwrap().0 as f64 / n as f64;
            let need =
                num_trials(ratio, 7, opts.confidence) as f64 * opts.dyn_num_trials_multiplier;
            dyn_max = if need >= cap as f64 {
                cap
            } else {
                need as usize
            };
        }
    }
    let (_, _, f) = best?;
    let inliers: Vec<bool> = (0..n)
        .map(|i| sampson_sq(&f, x1[i], x2[i]) < thr2)
        .collect();
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    Some(FundamentalEstimate {
        f,
        inliers,
        num_inliers,
        trials,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    /// `n` points in front of two cameras (camera 2 = R·X + t), normalised coordinates with
    /// noise `sigma`; the first `n_out` of them replaced by random points in image 2.
    fn scene(
        n: usize,
        n_out: usize,
        sigma: f64,
        r: Rotation3<f64>,
        t: Vector3<f64>,
        seed: u64,
    ) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut a = Vec::new();
        let mut b = Vec::new();
        while a.len() < n {
            let p = Vector3::new(
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-3.0..3.0),
                rng.gen_range(4.0..10.0),
            );
            let q = r * p + t;
            if q.z <= 0.5 {
                continue;
            }
            let mut g = || sigma * (rng.gen::<f64>() + rng.gen::<f64>() + rng.gen::<f64>() - 1.5);
            a.push([p.x / p.z + g(), p.y / p.z + g()]);
            b.push([q.x / q.z + g(), q.y / q.z + g()]);
        }
        for item in b.iter_mut().take(n_out) {
            *item = [rng.gen_range(-0.8..0.8), rng.gen_range(-0.8..0.8)];
        }
        (a, b)
    }

    fn motion() -> (Rotation3<f64>, Vector3<f64>) {
        (
            Rotation3::from_euler_angles(0.05, -0.1, 0.2),
            Vector3::new(0.6, -0.2, 0.3),
        )
    }

    #[test]
    fn seven_exact_correspondences_give_a_model_through_all_of_them() {
        let (r, t) = motion();
        let (a, b) = scene(7, 0, 0.0, r, t, 3);
        let s1: [[f64; 2]; 7] = a.clone().try_into().unwrap();
        let s2: [[f64; 2]; 7] = b.clone().try_into().unwrap();
        let models = seven_point(&s1, &s2);
        assert!(!models.is_empty() && models.len() <= 3);
        for f in &models {
            assert!(f.determinant().abs() < 1e-9, "rank 2");
            for i in 0..7 {
                assert!(sampson_sq(f, a[i], b[i]) < 1e-20);
            }
        }
        // The true essential matrix [t]x R is among them (up to scale and sign).
        let e = t.cross_matrix() * r.matrix();
        let e = e / e.norm();
        let best = models
            .iter()
            .map(|f| (f - e).norm().min((f + e).norm()))
            .fold(f64::INFINITY, f64::min);
        assert!(best < 1e-6, "nearest model {best}");
    }

    #[test]
    fn cubic_roots_are_roots() {
        for &(c3, c2, c1, c0, n) in &[
            (1.0, -6.0, 11.0, -6.0, 3), // 1, 2, 3
            (1.0, 0.0, 0.0, -8.0, 1),   // 2
            (0.0, 1.0, -3.0, 2.0, 2),   // quadratic: 1, 2
            (2.0, -4.0, 2.0, 0.0, 3),   // 0, 1, 1
        ] {
            let r = real_cubic_roots(c3, c2, c1, c0);
            assert_eq!(r.len(), n, "{c3} {c2} {c1} {c0}: {r:?}");
            for t in r {
                assert!((((c3 * t + c2) * t + c1) * t + c0).abs() < 1e-6, "{t}");
            }
        }
    }

    #[test]
    fn eight_point_recovers_the_essential_matrix_from_exact_points() {
        let (r, t) = motion();
        let (a, b) = scene(40, 0, 0.0, r, t, 5);
        let idx: Vec<usize> = (0..a.len()).collect();
        let f = eight_point(&a, &b, &idx).unwrap();
        let e = t.cross_matrix() * r.matrix();
        let e = e / e.norm();
        assert!((f - e).norm().min((f + e).norm()) < 1e-8);
    }

    #[test]
    fn ransac_separates_inliers_from_outliers() {
        let (r, t) = motion();
        // 40% outliers, ~1 px noise at f = 300.
        let (a, b) = scene(200, 80, 1.0 / 300.0, r, t, 7);
        let opts = RansacOptions::default();
        let est = estimate_fundamental(&a, &b, &opts, 1).unwrap();
        let tp = (80..200).filter(|&i| est.inliers[i]).count();
        let fp = (0..80).filter(|&i| est.inliers[i]).count();
        let recall = tp as f64 / 120.0;
        let precision = tp as f64 / (tp + fp) as f64;
        println!(
            "recall {recall:.3} precision {precision:.3} trials {}",
            est.trials
        );
        assert!(recall > 0.95, "recall {recall}");
        assert!(precision > 0.93, "precision {precision}");
        assert!(est.trials < opts.max_num_trials);
        // Reproducible for a seed.
        let again = estimate_fundamental(&a, &b, &opts, 1).unwrap();
        assert_eq!(est.inliers, again.inliers);
    }

    #[test]
    fn pure_rotation_still_keeps_the_true_correspondences() {
        // No baseline: the epipolar geometry is undetermined, but correct matches must not be
        // rejected (consecutive frames of a scope turning in place).
        let r = Rotation3::from_euler_angles(0.02, 0.05, 0.3);
        let (a, b) = scene(150, 30, 0.5 / 300.0, r, Vector3::zeros(), 9);
        let est = estimate_fundamental(&a, &b, &RansacOptions::default(), 2).unwrap();
        let tp = (30..150).filter(|&i| est.inliers[i]).count();
        assert!(tp as f64 / 120.0 > 0.95, "kept {tp}/120");
    }

    #[test]
    fn random_matches_do_not_verify_as_a_large_set() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let a: Vec<[f64; 2]> = (0..100)
            .map(|_| [rng.gen_range(-0.8..0.8), rng.gen_range(-0.8..0.8)])
            .collect();
        let b: Vec<[f64; 2]> = (0..100)
            .map(|_| [rng.gen_range(-0.8..0.8), rng.gen_range(-0.8..0.8)])
            .collect();
        let est = estimate_fundamental(&a, &b, &RansacOptions::default(), 3).unwrap();
        // A 7-dof model always fits its own sample; with a 4 px band it should catch few more.
        assert!(est.num_inliers < 25, "{} inliers", est.num_inliers);
        assert_eq!(est.trials, 2000, "an outlier-only pair runs every trial");
    }

    #[test]
    fn too_few_correspondences_give_no_model() {
        let (r, t) = motion();
        let (a, b) = scene(7, 0, 0.0, r, t, 1);
        assert!(estimate_fundamental(&a, &b, &RansacOptions::default(), 0).is_none());
    }
}
