//! Registration without landmarks: the similarity from the reference model to the CT found by
//! multi-start scaled ICP, the starts spread over the orientations that map the model's
//! principal axes onto the CT surface's (all 24 proper axis permutations and sign flips) at
//! three scales around the ratio of their spreads. Each start is refined by a short
//! point-to-point ICP; the candidates are ranked by their trimmed residual among those that
//! keep the reference's camera centres inside the lumen (a reference video is filmed from
//! inside the collecting system), and the best is compared with the best *different*
//! solution: when the two fit about as well, the answer is ambiguous and refused.

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::icp::{scaled_icp, IcpMethod, IcpOptions, RegistrationError};
use super::mesh::MeshSurface;
use super::sim3::Sim3;

/// Options of the landmark-free search (fixed; measured on the synthetic phantoms).
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalOptions {
    /// Scales of the starts, times the ratio of the spreads (CT over model).
    pub scales: Vec<f64>,
    /// Iterations of each start's ICP.
    pub iterations: u32,
    /// Model points of the rigid search from every start (an even subsample).
    pub coarse_points: usize,
    /// Model points of the refinement and the scores (an even subsample).
    pub max_points: usize,
    /// The best starts (after their rigid ICP) refined with the scale free.
    pub refine: usize,
    /// Two solutions are the same when they place the model points within this (mm, RMS).
    pub same_mm: f64,
    /// The best is ambiguous when the best different solution's residual is below this
    /// multiple of its own.
    pub ambiguity_ratio: f64,
    /// Share of the reference's camera centres a candidate must keep inside the surface.
    pub min_inside: f64,
}

impl Default for GlobalOptions {
    fn default() -> Self {
        GlobalOptions {
            scales: vec![0.6, 0.75, 0.9, 1.1, 1.3, 1.6],
            // Measured on the synthetic phantoms: 20 iterations on 300 or 800 points missed
            // tiny seed 2's basin, 30 on 500 and 40 on 500 or 800 found it (README).
            iterations: 40,
            coarse_points: 500,
            max_points: 800,
            refine: 8,
            same_mm: 2.0,
            ambiguity_ratio: 1.5,
            min_inside: 0.8,
        }
    }
}

/// One refined start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub start: usize,
    pub model_to_ct: super::icp::SimilarityJson,
    /// Trimmed RMSE of the point-to-surface distances (mm).
    pub rmse_mm: f64,
    /// Share of the camera centres inside the surface.
    pub inside: f64,
}

impl Candidate {
    pub fn transform(&self) -> Sim3 {
        self.model_to_ct.to_sim3()
    }
}

/// What the search found: the best candidate and the best one that differs from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GlobalResult {
    pub best: Candidate,
    pub second: Option<Candidate>,
    /// Starts tried, and how many ICP refused (scale run away, too few pairs).
    pub starts: usize,
    pub failed_starts: usize,
    /// The second's residual over the best's (none without a second).
    pub residual_ratio: Option<f64>,
    pub ambiguous: bool,
    /// Every refined start, best first (for measurements; not written).
    #[serde(skip)]
    pub candidates: Vec<Candidate>,
    /// Why the starts that failed did (for measurements; not written).
    #[serde(skip)]
    pub failures: Vec<String>,
}

/// Principal axes (columns, largest spread first, right-handed), centroid and RMS radius.
fn principal_frame(points: &[Point3<f64>]) -> (Matrix3<f64>, Vector3<f64>, f64) {
    let n = points.len().max(1) as f64;
    let mean = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - mean;
        cov += d * d.transpose();
    }
    cov /= n;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = Matrix3::from_columns(&[
        eig.eigenvectors.column(order[0]).into_owned(),
        eig.eigenvectors.column(order[1]).into_owned(),
        eig.eigenvectors.column(order[2]).into_owned(),
    ]);
    if axes.determinant() < 0.0 {
        axes.set_column(2, &(-axes.column(2)));
    }
    let radius = (cov.trace()).sqrt();
    (axes, mean, radius)
}

/// The 24 rotations of the cube (signed permutation matrices with determinant +1).
fn cube_rotations() -> Vec<Matrix3<f64>> {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let mut out = Vec::new();
    for p in perms {
        for signs in 0..8u8 {
            let mut m = Matrix3::zeros();
            for (row, &col) in p.iter().enumerate() {
                m[(row, col)] = if signs & (1 << row) != 0 { -1.0 } else { 1.0 };
            }
            if m.determinant() > 0.0 {
                out.push(m);
            }
        }
    }
    out
}

/// Whether `p` is inside the closed surface: the first triangle met along each of three
/// directions faces away from `p` (its outward normal along the ray), by majority. `flip`
/// for a mesh whose normals point inwards.
fn inside(surface: &MeshSurface, p: &Point3<f64>, flip: bool, reach: f64) -> bool {
    let dirs = [
        Vector3::new(0.577, 0.577, 0.577),
        Vector3::new(-0.816, 0.408, 0.408),
        Vector3::new(0.0, -0.707, 0.707),
    ];
    let votes = dirs
        .iter()
        .filter(|d| {
            let d = d.normalize();
            match surface.ray_hit(p, &d, reach) {
                Some((t, _)) => (surface.normal(t).dot(&d) > 0.0) != flip,
                None => false,
            }
        })
        .count();
    votes >= 2
}

/// Whether the mesh's normals point inwards (negative signed volume).
fn normals_inward(surface: &MeshSurface) -> bool {
    let m = surface.mesh();
    let volume: f64 = (0..m.triangles().len())
        .map(|t| {
            let [a, b, c] = m.triangle(t);
            a.coords.dot(&b.coords.cross(&c.coords)) / 6.0
        })
        .sum();
    volume < 0.0
}

/// RMS distance between where two similarities put `points`.
fn disagreement(a: &Sim3, b: &Sim3, points: &[Point3<f64>]) -> f64 {
    let n = points.len().max(1) as f64;
    (points
        .iter()
        .map(|p| (a.apply(p) - b.apply(p)).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
}

/// An even subsample of at most `max` points (every k-th).
fn subsample(points: &[Point3<f64>], max: usize) -> Vec<Point3<f64>> {
    let step = points.len().div_ceil(max.max(1)).max(1);
    points.iter().step_by(step).copied().collect()
}

/// The landmark-free search (see the module). `icp` gives the trimming (keep fraction) and
/// the correspondence limit; the starts run point-to-point for `options.iterations`.
pub fn global_similarity(
    surface: &MeshSurface,
    model_points: &[Point3<f64>],
    camera_centres: &[Point3<f64>],
    icp: &IcpOptions,
    options: &GlobalOptions,
) -> Result<GlobalResult, RegistrationError> {
    let points: Vec<Point3<f64>> = model_points
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    if points.len() < 10 {
        return Err(RegistrationError::TooFewPoints {
            found: points.len(),
            needed: 10,
        });
    }
    let sample = subsample(&points, options.max_points);
    let coarse_sample = subsample(&points, options.coarse_points);
    let centres = subsample(camera_centres, 200);
    let (model_axes, model_mean, model_radius) = principal_frame(&sample);
    let mesh_points = subsample(surface.mesh().vertices(), 20_000);
    let (ct_axes, ct_mean, ct_radius) = principal_frame(&mesh_points);
    if !(model_radius > 0.0 && ct_radius > 0.0) {
        return Err(RegistrationError::Degenerate);
    }
    let (lo, hi) = surface.mesh().bounds();
    let reach = 2.0 * (hi - lo).norm();
    let flip = normals_inward(surface);
    let mut starts = Vec::new();
    for r in cube_rotations() {
        let rotation = ct_axes * r * model_axes.transpose();
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation));
        for &s in &options.scales {
            let scale = s * ct_radius / model_radius;
            starts.push(Sim3 {
                scale,
                rotation: q,
                translation: ct_mean - scale * (q * model_mean),
            });
        }
    }
    use rayon::prelude::*;
    // 1. Each start by rigid ICP at its own scale: a free scale shrinks the model into the
    //    lumen's wall from most starts (trimmed point-to-point pairs favour it).
    let score = |t: &Sim3, k: usize, pts: &[Point3<f64>]| Candidate {
        start: k,
        model_to_ct: super::icp::SimilarityJson::from(t),
        rmse_mm: trimmed_rmse(pts, t, surface, icp.keep_fraction),
        inside: centres
            .iter()
            .filter(|c| inside(surface, &t.apply(c), flip, reach))
            .count() as f64
            / centres.len().max(1) as f64,
    };
    let mut rigid: Vec<Candidate> = starts
        .par_iter()
        .enumerate()
        .map(|(k, start)| {
            let t = rigid_icp(
                &coarse_sample,
                surface,
                start,
                options.iterations,
                icp.keep_fraction,
            );
            score(&t, k, &coarse_sample)
        })
        .collect();
    rank(&mut rigid, options.min_inside);
    // 2. The best distinct ones with the scale free (the configured ICP's trimming).
    let mut chosen: Vec<Candidate> = Vec::new();
    for c in &rigid {
        if chosen.len() >= options.refine {
            break;
        }
        let t = c.transform();
        if chosen
            .iter()
            .all(|o| disagreement(&o.transform(), &t, &sample) > options.same_mm)
        {
            chosen.push(c.clone());
        }
    }
    let fine = IcpOptions {
        method: IcpMethod::PointToPoint,
        max_iterations: 4 * options.iterations,
        tolerance: 1e-5,
        ..icp.clone()
    };
    let refined: Vec<Result<Candidate, String>> = chosen
        .par_iter()
        .map(|c| {
            let t = match scaled_icp(&sample, surface, &c.transform(), &fine) {
                Ok(r) => r.transform,
                // Not settled: where the rigid search put it.
                Err(RegistrationError::NotConverged { .. }) => c.transform(),
                Err(e) => return Err(e.to_string()),
            };
            Ok(score(&t, c.start, &sample))
        })
        .collect();
    let failures: Vec<String> = refined
        .iter()
        .filter_map(|c| c.as_ref().err().cloned())
        .collect();
    let failed_starts = failures.len();
    let mut candidates: Vec<Candidate> = refined.into_iter().filter_map(|c| c.ok()).collect();
    if candidates.is_empty() {
        tracing::debug!("every landmark-free start failed: {failures:?}");
        return Err(RegistrationError::Degenerate);
    }
    rank(&mut candidates, options.min_inside);
    let best = candidates[0].clone();
    let bt = best.transform();
    let second = candidates[1..]
        .iter()
        .find(|c| {
            c.inside >= options.min_inside.min(best.inside)
                && disagreement(&bt, &c.transform(), &sample) > options.same_mm
        })
        .cloned();
    let residual_ratio = second.as_ref().map(|s| s.rmse_mm / best.rmse_mm.max(1e-9));
    Ok(GlobalResult {
        ambiguous: best.inside < options.min_inside
            || residual_ratio.is_some_and(|r| r < options.ambiguity_ratio),
        best,
        second,
        starts: starts.len(),
        failed_starts,
        residual_ratio,
        candidates,
        failures,
    })
}

/// Those that keep the camera inside first, then by residual.
fn rank(candidates: &mut [Candidate], min_inside: f64) {
    candidates.sort_by(|a, b| {
        let (ia, ib) = (a.inside >= min_inside, b.inside >= min_inside);
        ib.cmp(&ia).then(a.rmse_mm.total_cmp(&b.rmse_mm))
    });
}

/// Trimmed point-to-point ICP with the scale held at `start`'s: rotation and translation only.
fn rigid_icp(
    points: &[Point3<f64>],
    surface: &MeshSurface,
    start: &Sim3,
    iterations: u32,
    keep: f64,
) -> Sim3 {
    let mut t = *start;
    let mut prev = f64::INFINITY;
    // Each point's closest triangle of the last iteration: where this one's search starts.
    let mut near: Vec<Option<usize>> = vec![None; points.len()];
    for _ in 0..iterations {
        let mut pairs: Vec<(f64, Point3<f64>, Point3<f64>)> = points
            .iter()
            .zip(near.iter_mut())
            .map(|(p, hint)| {
                let y = t.apply(p);
                let q = surface.closest_point_from(&y, *hint);
                *hint = Some(q.triangle);
                (q.distance_mm, y, q.point)
            })
            .collect();
        let k = ((keep * pairs.len() as f64).ceil() as usize).clamp(3, pairs.len());
        if k < pairs.len() {
            pairs.select_nth_unstable_by(k, |a, b| a.0.total_cmp(&b.0));
            pairs.truncate(k);
        }
        let rmse = (pairs.iter().map(|p| p.0 * p.0).sum::<f64>() / k as f64).sqrt();
        let (src, dst): (Vec<Point3<f64>>, Vec<Point3<f64>>) =
            pairs.iter().map(|p| (p.1, p.2)).unzip();
        let Some(step) = super::sim3::umeyama(&src, &dst, false) else {
            break;
        };
        t = step.compose(&t);
        if (prev - rmse).abs() < 1e-4 * prev {
            break;
        }
        prev = rmse;
    }
    t
}

/// RMSE of the closest `keep` share of the point-to-surface distances.
fn trimmed_rmse(points: &[Point3<f64>], t: &Sim3, surface: &MeshSurface, keep: f64) -> f64 {
    let mut d: Vec<f64> = points
        .iter()
        .map(|p| surface.distance(&t.apply(p)))
        .collect();
    d.sort_by(|a, b| a.total_cmp(b));
    let k = ((keep * d.len() as f64).ceil() as usize).clamp(1, d.len());
    (d[..k].iter().map(|x| x * x).sum::<f64>() / k as f64).sqrt()
}

/// Mean distance between where two similarities put `points` (mm): how far two
/// registrations disagree (the measure of `register`'s landmark check and the README's table).
pub fn mean_distance_mm(a: &Sim3, b: &Sim3, points: &[Point3<f64>]) -> f64 {
    points
        .iter()
        .map(|p| (a.apply(p) - b.apply(p)).norm())
        .sum::<f64>()
        / points.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cube_has_24_rotations() {
        let r = cube_rotations();
        assert_eq!(r.len(), 24);
        for m in &r {
            assert!((m.determinant() - 1.0).abs() < 1e-12);
            assert!((m * m.transpose() - Matrix3::identity()).norm() < 1e-12);
        }
    }
}
