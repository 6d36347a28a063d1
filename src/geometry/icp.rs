//! CT registration (paper §Stage 1.1, DESIGN.md §1 and §6): a similarity from ≥ 3 landmark pairs
//! (Umeyama), refined by scaled, trimmed ICP of the reference model's 3-D points to the CT
//! surface; then the reconstruction-accuracy numbers: mean point error and 95% Hausdorff
//! distance.
//!
//! ICP, per iteration: closest points on the mesh triangles (BVH); keep the `keep_fraction`
//! closest pairs (within `max_correspondence_mm` if set); then either
//! - point-to-point: Umeyama similarity of the kept model points to their closest points, or
//! - point-to-plane: one Gauss–Newton step of a similarity increment (scale, rotation,
//!   translation about the kept points' centroid) minimising the distances to the tangent
//!   planes, slightly damped.
//!
//! It stops when the inlier RMSE changes by less than `tolerance` (relative). A scale that
//! leaves `[s0 / (1 + max_scale_change), s0 · (1 + max_scale_change)]` (s0 from the landmarks)
//! is refused — scaled ICP can shrink the model onto a small patch of the surface — and so is a
//! run that has not converged after `max_iterations`.

use nalgebra::{Matrix3, Point3, SMatrix, SVector, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::mesh::{MeshSurface, PointIndex};
use super::sim3::{alignment_rmse, umeyama, Sim3};
use crate::error::Error;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IcpMethod {
    PointToPoint,
    PointToPlane,
}

/// CT registration's parameters, the config's `[registration]` table: which of the reference
/// model's points take part (`min_track_length`, `max_reprojection_error_px`: applied by
/// `pipeline::register` when it picks the points it gives to the ICP) and the ICP itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IcpOptions {
    /// Model points seen in fewer reference frames are not used.
    pub min_track_length: u32,
    /// Model points with a larger mean reprojection error are not used.
    pub max_reprojection_error_px: f64,
    pub method: IcpMethod,
    pub max_iterations: u32,
    /// Converged when the inlier RMSE changes by less than this fraction between iterations.
    pub tolerance: f64,
    /// Fraction of the point pairs kept each iteration (the closest ones); 1 keeps all.
    pub keep_fraction: f64,
    /// The scale may change by at most this factor from the landmark estimate (0.5: ×/÷ 1.5).
    pub max_scale_change: f64,
    /// Pairs farther apart than this are never used (none: only the trimming applies).
    pub max_correspondence_mm: Option<f64>,
}

impl Default for IcpOptions {
    fn default() -> Self {
        IcpOptions {
            min_track_length: 3,
            max_reprojection_error_px: 2.0,
            method: IcpMethod::PointToPlane,
            max_iterations: 100,
            tolerance: 1e-6,
            keep_fraction: 0.9,
            max_scale_change: 0.5,
            max_correspondence_mm: None,
        }
    }
}

impl IcpOptions {
    /// Its values, checked: the first bad one as (key within `[registration]`, what was
    /// expected).
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        let positive = |key, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err((key, format!("expected a number > 0, found {v}")))
            }
        };
        if self.max_iterations == 0 {
            return Err(("max_iterations", "expected at least 1".into()));
        }
        positive("tolerance", self.tolerance)?;
        positive("max_scale_change", self.max_scale_change)?;
        positive("max_reprojection_error_px", self.max_reprojection_error_px)?;
        if !(self.keep_fraction > 0.0 && self.keep_fraction <= 1.0) {
            return Err((
                "keep_fraction",
                format!(
                    "expected a fraction in (0, 1], found {}",
                    self.keep_fraction
                ),
            ));
        }
        if let Some(d) = self.max_correspondence_mm {
            if !(d.is_finite() && d > 0.0) {
                return Err((
                    "max_correspondence_mm",
                    format!("expected mm > 0, found {d}"),
                ));
            }
        }
        Ok(())
    }
}

/// Why a registration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegistrationError {
    #[error("{found} landmark pair(s); at least 3 are needed")]
    TooFewLandmarks { found: usize },
    #[error("landmark {index} has a non-finite coordinate")]
    NonFiniteLandmark { index: usize },
    #[error(
        "the {which} landmarks are (nearly) on one line (spread across the line {ratio:.4} of \
         the spread along it): rotation about that line is undetermined; pick points that span \
         a triangle"
    )]
    ColinearLandmarks { which: &'static str, ratio: f64 },
    #[error("the landmarks do not determine a similarity (degenerate configuration)")]
    DegenerateLandmarks,
    #[error("{found} model points usable for ICP; at least {needed} are needed")]
    TooFewPoints { found: usize, needed: usize },
    #[error("invalid ICP option {key}: {message}")]
    Option { key: &'static str, message: String },
    #[error(
        "ICP scale ran away: {reached:.4} at iteration {iteration}, more than ×/÷{limit:.3} from \
         the landmark estimate {initial:.4}; check the landmarks (or raise \
         registration.max_scale_change)"
    )]
    ScaleRunaway {
        initial: f64,
        reached: f64,
        limit: f64,
        iteration: u32,
    },
    #[error(
        "ICP did not converge in {iterations} iterations (last relative RMSE change {last_change:.2e}, \
         tolerance {tolerance:.1e}); check the landmarks or raise registration.max_iterations"
    )]
    NotConverged {
        iterations: u32,
        last_change: f64,
        tolerance: f64,
    },
    #[error("the ICP update is degenerate (the points constrain no similarity)")]
    Degenerate,
    #[error(
        "without landmarks the registration is ambiguous: the best fit leaves {best_mm:.2} mm \
         (trimmed RMSE) with {inside_pct:.0}% of the reference's camera centres inside the \
         mesh, {} — add [[ct.landmarks]] (at least 3)",
        match second_mm {
            Some(s) => format!("a different fit {s:.2} mm"),
            None => "no different fit to compare with".to_string(),
        }
    )]
    Ambiguous {
        best_mm: f64,
        second_mm: Option<f64>,
        inside_pct: f64,
    },
}

impl RegistrationError {
    /// As a user-fixable input error (exit code 2) about `path` (the config or the mesh).
    pub fn into_input_error(self, path: &std::path::Path) -> Error {
        Error::input(path, format!("CT registration: {self}"))
    }
}

/// A similarity in a form people and other tools read: `y = scale · R x + translation`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SimilarityJson {
    pub scale: f64,
    /// Unit quaternion (w, x, y, z).
    pub rotation_wxyz: [f64; 4],
    pub translation: [f64; 3],
    /// The same as a row-major 4×4 matrix.
    pub matrix: [[f64; 4]; 4],
}

impl From<&Sim3> for SimilarityJson {
    fn from(t: &Sim3) -> Self {
        let q = t.rotation.into_inner();
        SimilarityJson {
            scale: t.scale,
            rotation_wxyz: [q.w, q.i, q.j, q.k],
            translation: [t.translation.x, t.translation.y, t.translation.z],
            matrix: t.matrix(),
        }
    }
}

impl SimilarityJson {
    pub fn to_sim3(&self) -> Sim3 {
        let [w, x, y, z] = self.rotation_wxyz;
        Sim3 {
            scale: self.scale,
            rotation: UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
            translation: Vector3::from(self.translation),
        }
    }
}

/// What ICP converged to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IcpResult {
    /// Model → CT.
    pub transform: Sim3,
    pub iterations: u32,
    pub converged: bool,
    /// Fraction of the model points used as pairs at the final transform.
    pub fitness: f64,
    /// RMSE of those pairs' distances (mm).
    pub inlier_rmse_mm: f64,
}

/// Umeyama similarity (model → CT) from `(model point, CT point)` pairs, and its RMSE (mm).
pub fn similarity_from_landmarks(
    pairs: &[(Point3<f64>, Point3<f64>)],
) -> Result<(Sim3, f64), RegistrationError> {
    if pairs.len() < 3 {
        return Err(RegistrationError::TooFewLandmarks { found: pairs.len() });
    }
    if let Some(index) = pairs
        .iter()
        .position(|(a, b)| !(a.iter().all(|v| v.is_finite()) && b.iter().all(|v| v.is_finite())))
    {
        return Err(RegistrationError::NonFiniteLandmark { index });
    }
    let model: Vec<Point3<f64>> = pairs.iter().map(|p| p.0).collect();
    let ct: Vec<Point3<f64>> = pairs.iter().map(|p| p.1).collect();
    for (which, pts) in [("model", &model), ("CT", &ct)] {
        let ratio = planarity(pts);
        if ratio.is_nan() || ratio < 0.01 {
            return Err(RegistrationError::ColinearLandmarks {
                which,
                ratio: if ratio.is_finite() { ratio } else { 0.0 },
            });
        }
    }
    let t = umeyama(&model, &ct, true).ok_or(RegistrationError::DegenerateLandmarks)?;
    if !(t.scale.is_finite() && t.scale > 0.0) {
        return Err(RegistrationError::DegenerateLandmarks);
    }
    let rmse = alignment_rmse(&t, &model, &ct);
    Ok((t, rmse))
}

/// Second over first principal standard deviation: 0 for points on a line (or one point).
fn planarity(pts: &[Point3<f64>]) -> f64 {
    let n = pts.len() as f64;
    let mean = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = Matrix3::zeros();
    for p in pts {
        let d = p.coords - mean;
        cov += d * d.transpose();
    }
    let mut ev: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    if ev[0] <= 0.0 {
        return 0.0;
    }
    (ev[1].max(0.0) / ev[0]).sqrt()
}

fn check_options(o: &IcpOptions) -> Result<(), RegistrationError> {
    o.check()
        .map_err(|(key, message)| RegistrationError::Option { key, message })
}

struct Pairs {
    /// Indices into the model points.
    kept: Vec<usize>,
    closest: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
    rmse: f64,
}

fn correspondences(
    points: &[Point3<f64>],
    t: &Sim3,
    surface: &MeshSurface,
    o: &IcpOptions,
) -> Pairs {
    let mut all: Vec<(usize, f64, Point3<f64>, Vector3<f64>)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let q = surface.closest_point(&t.apply(p));
            (i, q.distance_mm, q.point, q.normal)
        })
        .filter(|c| o.max_correspondence_mm.is_none_or(|m| c.1 <= m))
        .collect();
    let keep = ((o.keep_fraction * points.len() as f64).ceil() as usize).min(all.len());
    if keep < all.len() {
        all.select_nth_unstable_by(keep, |a, b| a.1.total_cmp(&b.1));
        all.truncate(keep);
    }
    let rmse = if all.is_empty() {
        f64::INFINITY
    } else {
        (all.iter().map(|c| c.1 * c.1).sum::<f64>() / all.len() as f64).sqrt()
    };
    Pairs {
        kept: all.iter().map(|c| c.0).collect(),
        closest: all.iter().map(|c| c.2).collect(),
        normals: all.iter().map(|c| c.3).collect(),
        rmse,
    }
}

/// One damped Gauss–Newton step of point-to-plane ICP over a similarity increment about the
/// centroid of the transformed points; returns the increment.
fn point_to_plane_step(y: &[Point3<f64>], pairs: &Pairs) -> Option<Sim3> {
    let n = y.len() as f64;
    let centroid = y.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let mut ata = SMatrix::<f64, 7, 7>::zeros();
    let mut atb = SVector::<f64, 7>::zeros();
    for ((p, c), nrm) in y.iter().zip(&pairs.closest).zip(&pairs.normals) {
        if nrm.norm_squared() < 0.5 {
            continue;
        }
        let u = p.coords - centroid;
        let uxn = u.cross(nrm);
        let row = SVector::<f64, 7>::from_column_slice(&[
            nrm.dot(&u),
            uxn.x,
            uxn.y,
            uxn.z,
            nrm.x,
            nrm.y,
            nrm.z,
        ]);
        let r = nrm.dot(&(p - c));
        ata += row * row.transpose();
        atb -= row * r;
    }
    // Levenberg damping: directions the surface does not constrain (e.g. along a straight
    // tube) stay put instead of drifting.
    let damping = 1e-6 * (0..7).map(|k| ata[(k, k)]).fold(0.0, f64::max);
    for k in 0..7 {
        ata[(k, k)] += damping.max(1e-12);
    }
    let x = ata.cholesky()?.solve(&atb);
    if x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let scale = 1.0 + x[0];
    if scale <= 0.0 {
        return None;
    }
    let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(x[1], x[2], x[3]));
    let tau = Vector3::new(x[4], x[5], x[6]);
    // y' = s R (y − ȳ) + ȳ + τ
    Some(Sim3 {
        scale,
        rotation,
        translation: centroid - scale * (rotation * centroid) + tau,
    })
}

/// Scaled, trimmed ICP of `model_points` to `surface`, starting from `initial` (model → CT).
pub fn scaled_icp(
    model_points: &[Point3<f64>],
    surface: &MeshSurface,
    initial: &Sim3,
    options: &IcpOptions,
) -> Result<IcpResult, RegistrationError> {
    check_options(options)?;
    let points: Vec<Point3<f64>> = model_points
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    let needed = match options.method {
        IcpMethod::PointToPoint => 3,
        IcpMethod::PointToPlane => 7,
    };
    if points.len() < needed {
        return Err(RegistrationError::TooFewPoints {
            found: points.len(),
            needed,
        });
    }
    let limit = 1.0 + options.max_scale_change;
    let mut t = *initial;
    let mut prev_rmse: Option<f64> = None;
    let mut last_change = f64::INFINITY;
    for iteration in 1..=options.max_iterations {
        let pairs = correspondences(&points, &t, surface, options);
        if pairs.kept.len() < needed {
            return Err(RegistrationError::TooFewPoints {
                found: pairs.kept.len(),
                needed,
            });
        }
        if let Some(prev) = prev_rmse {
            last_change = (prev - pairs.rmse).abs() / prev.max(1e-12);
            if last_change < options.tolerance {
                return Ok(IcpResult {
                    transform: t,
                    iterations: iteration - 1,
                    converged: true,
                    fitness: pairs.kept.len() as f64 / points.len() as f64,
                    inlier_rmse_mm: pairs.rmse,
                });
            }
        }
        prev_rmse = Some(pairs.rmse);
        t = match options.method {
            IcpMethod::PointToPoint => {
                let src: Vec<Point3<f64>> = pairs.kept.iter().map(|&i| points[i]).collect();
                umeyama(&src, &pairs.closest, true).ok_or(RegistrationError::Degenerate)?
            }
            IcpMethod::PointToPlane => {
                let y: Vec<Point3<f64>> = pairs.kept.iter().map(|&i| t.apply(&points[i])).collect();
                point_to_plane_step(&y, &pairs)
                    .ok_or(RegistrationError::Degenerate)?
                    .compose(&t)
            }
        };
        let ratio = t.scale / initial.scale;
        if !(ratio.is_finite() && ratio <= limit && ratio >= 1.0 / limit) {
            return Err(RegistrationError::ScaleRunaway {
                initial: initial.scale,
                reached: t.scale,
                limit,
                iteration,
            });
        }
    }
    Err(RegistrationError::NotConverged {
        iterations: options.max_iterations,
        last_change,
        tolerance: options.tolerance,
    })
}

/// Reconstruction accuracy of registered points against the CT surface (DESIGN.md §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SurfaceAccuracy {
    /// Mean distance of the registered model points to the surface (one-directed).
    pub mean_point_error_mm: f64,
    pub median_point_error_mm: f64,
    /// 95th percentile of the model points → surface distances.
    pub hd95_points_to_surface_mm: f64,
    /// 95th percentile of the surface → model points distances, the surface sampled at the
    /// mesh vertices.
    pub hd95_surface_to_points_mm: f64,
    /// Symmetric HD95: the larger of the two directed values.
    pub hd95_mm: f64,
    pub num_points: usize,
    pub num_surface_samples: usize,
    pub convention: String,
}

/// Percentile `q` (0–100) with linear interpolation between order statistics (numpy's
/// default). `None` for no values.
pub fn percentile(values: &[f64], q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    Some(crate::stats::quantile_sorted(&v, q / 100.0))
}

/// Mean point error and 95% Hausdorff distances of `points_ct` (already in the CT frame).
/// `None` if there are no finite points.
pub fn surface_accuracy(
    points_ct: &[Point3<f64>],
    surface: &MeshSurface,
) -> Option<SurfaceAccuracy> {
    let pts: Vec<Point3<f64>> = points_ct
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    if pts.is_empty() {
        return None;
    }
    let to_surface: Vec<f64> = pts.iter().map(|p| surface.distance(p)).collect();
    let index = PointIndex::new(pts.clone());
    let verts = surface.mesh().vertices();
    let to_points: Vec<f64> = verts
        .iter()
        .filter_map(|v| index.nearest(v).map(|(_, d)| d))
        .collect();
    let hd_p = percentile(&to_surface, 95.0)?;
    let hd_s = percentile(&to_points, 95.0)?;
    Some(SurfaceAccuracy {
        mean_point_error_mm: to_surface.iter().sum::<f64>() / to_surface.len() as f64,
        median_point_error_mm: percentile(&to_surface, 50.0)?,
        hd95_points_to_surface_mm: hd_p,
        hd95_surface_to_points_mm: hd_s,
        hd95_mm: hd_p.max(hd_s),
        num_points: pts.len(),
        num_surface_samples: to_points.len(),
        convention: "distances to the nearest point of the mesh triangles (points -> surface) \
                     and from each mesh vertex to the nearest registered point (surface -> \
                     points); 95th percentiles with linear interpolation; hd95_mm = max of the \
                     two directed values (MONAI's convention, not medpy's pooled percentile); \
                     the mean point error is one-directed (points -> surface)"
            .into(),
    })
}

/// The landmark step of a registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LandmarkFit {
    pub count: usize,
    pub rmse_mm: f64,
    pub model_to_ct: SimilarityJson,
}

/// The ICP step of a registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IcpSummary {
    pub method: IcpMethod,
    pub iterations: u32,
    pub converged: bool,
    pub fitness: f64,
    pub inlier_rmse_mm: f64,
    pub num_points: usize,
}

/// `registration/model_to_ct.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Registration {
    /// Reference model → CT (mm).
    pub model_to_ct: SimilarityJson,
    pub landmarks: LandmarkFit,
    pub icp: IcpSummary,
    pub accuracy: SurfaceAccuracy,
    pub options: IcpOptions,
    /// The landmark-free search, when it was run (without landmarks, or as their check).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub global: Option<super::global::GlobalResult>,
}

impl Registration {
    pub fn model_to_ct(&self) -> Sim3 {
        self.model_to_ct.to_sim3()
    }
}

/// Register a reference model to the CT surface: Umeyama from `landmarks` (model point, CT
/// point), then scaled ICP of `model_points` (the model's reliable 3-D points), then the
/// accuracy of the registered points. The registered points are `model_to_ct().apply(p)`.
pub fn register_model_to_ct(
    surface: &MeshSurface,
    model_points: &[Point3<f64>],
    landmarks: &[(Point3<f64>, Point3<f64>)],
    options: &IcpOptions,
) -> Result<Registration, RegistrationError> {
    let (initial, landmark_rmse) = similarity_from_landmarks(landmarks)?;
    refine(
        surface,
        model_points,
        &initial,
        landmarks.len(),
        landmark_rmse,
        options,
    )
}

/// Register without landmarks: the landmark-free search ([`super::global`]) from the model's
/// points and its camera centres (inside the lumen), then the configured ICP from its best
/// candidate. Ambiguous searches are refused ([`RegistrationError::Ambiguous`]).
pub fn register_model_to_ct_global(
    surface: &MeshSurface,
    model_points: &[Point3<f64>],
    camera_centres: &[Point3<f64>],
    options: &IcpOptions,
) -> Result<Registration, RegistrationError> {
    let g = super::global::global_similarity(
        surface,
        model_points,
        camera_centres,
        options,
        &super::global::GlobalOptions::default(),
    )?;
    if g.ambiguous {
        return Err(RegistrationError::Ambiguous {
            best_mm: g.best.rmse_mm,
            second_mm: g.second.as_ref().map(|s| s.rmse_mm),
            inside_pct: 100.0 * g.best.inside,
        });
    }
    let mut r = refine(surface, model_points, &g.best.transform(), 0, 0.0, options)?;
    r.global = Some(g);
    Ok(r)
}

/// ICP from `initial`, and the registration it gives.
fn refine(
    surface: &MeshSurface,
    model_points: &[Point3<f64>],
    initial: &Sim3,
    landmark_count: usize,
    landmark_rmse: f64,
    options: &IcpOptions,
) -> Result<Registration, RegistrationError> {
    let initial = *initial;
    let icp = scaled_icp(model_points, surface, &initial, options)?;
    let registered: Vec<Point3<f64>> = model_points
        .iter()
        .map(|p| icp.transform.apply(p))
        .collect();
    let accuracy =
        surface_accuracy(&registered, surface).ok_or(RegistrationError::TooFewPoints {
            found: 0,
            needed: 3,
        })?;
    Ok(Registration {
        model_to_ct: SimilarityJson::from(&icp.transform),
        landmarks: LandmarkFit {
            count: landmark_count,
            rmse_mm: landmark_rmse,
            model_to_ct: SimilarityJson::from(&initial),
        },
        icp: IcpSummary {
            method: options.method,
            iterations: icp.iterations,
            converged: icp.converged,
            fitness: icp.fitness,
            inlier_rmse_mm: icp.inlier_rmse_mm,
            num_points: registered.len(),
        },
        accuracy,
        options: options.clone(),
        global: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_meshes::{capsule, marching_tetrahedra};
    use crate::geometry::mesh::TriMesh;
    use rand::{Rng, SeedableRng};

    /// A small asymmetric "collecting system": a ureter, a pelvis blob and three calyces.
    fn kidney_mesh() -> TriMesh {
        let p = |x, y, z| Point3::new(x, y, z);
        let parts = [
            (p(0.0, 0.0, -12.0), p(1.0, 0.0, 0.0), 1.6),
            (p(1.0, 0.0, 0.0), p(2.0, 0.5, 2.0), 4.0),
            (p(2.0, 0.5, 2.0), p(-3.0, 1.0, 11.0), 1.8),
            (p(2.0, 0.5, 2.0), p(9.0, -1.0, 6.0), 2.0),
            (p(1.0, 0.0, 0.0), p(6.0, 3.0, -5.0), 1.5),
        ];
        marching_tetrahedra(
            |q| {
                parts
                    .iter()
                    .map(|(a, b, r)| capsule(q, a, b, *r))
                    .fold(f64::INFINITY, f64::min)
            },
            p(-7.0, -6.0, -15.0),
            p(13.0, 7.0, 15.0),
            0.5,
        )
    }

    fn truth() -> Sim3 {
        Sim3 {
            scale: 3.2,
            rotation: UnitQuaternion::from_euler_angles(0.3, -0.8, 1.9),
            translation: Vector3::new(40.0, -12.0, 7.0),
        }
    }

    /// Model points: CT-surface samples mapped back into the model frame, with noise.
    fn model_points(mesh: &TriMesh, seed: u64, noise_mm: f64) -> Vec<Point3<f64>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let inv = truth().inverse();
        mesh.vertices()
            .iter()
            .step_by(3)
            .map(|v| {
                let n = Vector3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                ) * noise_mm;
                inv.apply(&(v + n))
            })
            .collect()
    }

    fn perturbed(t: &Sim3) -> Sim3 {
        let d = Sim3 {
            scale: 1.06,
            rotation: UnitQuaternion::from_euler_angles(0.05, -0.06, 0.04),
            translation: Vector3::new(1.2, -0.8, 1.0),
        };
        d.compose(t)
    }

    #[test]
    fn icp_recovers_a_known_similarity_from_a_perturbed_start() {
        let mesh = kidney_mesh();
        let surface = MeshSurface::new(mesh.clone());
        let pts = model_points(&mesh, 5, 0.1);
        let start = perturbed(&truth());
        let start_rot = start.rotation.angle_to(&truth().rotation).to_degrees();
        for method in [IcpMethod::PointToPoint, IcpMethod::PointToPlane] {
            let o = IcpOptions {
                method,
                max_iterations: 200,
                ..Default::default()
            };
            let r = scaled_icp(&pts, &surface, &start, &o).unwrap();
            let rot = r
                .transform
                .rotation
                .angle_to(&truth().rotation)
                .to_degrees();
            let scale = (r.transform.scale / truth().scale - 1.0).abs() * 100.0;
            println!(
                "{method:?}: {} iterations, rotation error {rot:.4}° (start {start_rot:.2}°), \
                 scale error {scale:.4}%, rmse {:.3} mm, fitness {:.2}",
                r.iterations, r.inlier_rmse_mm, r.fitness
            );
            assert!(r.converged);
            assert!(rot < 0.5, "{method:?} rotation error {rot}°");
            assert!(scale < 0.5, "{method:?} scale error {scale}%");
            assert!(r.inlier_rmse_mm < 0.2);
            assert!((r.fitness - 0.9).abs() < 0.01);
        }
    }

    #[test]
    fn icp_refuses_a_bad_start_and_bad_options() {
        let mesh = kidney_mesh();
        let surface = MeshSurface::new(mesh.clone());
        let pts = model_points(&mesh, 6, 0.1);
        // Landmarks that put the model at a third of its size, far off and turned around:
        // scaled ICP shrinks it onto a patch of the surface.
        let bad = Sim3 {
            scale: truth().scale * 0.35,
            rotation: UnitQuaternion::from_euler_angles(2.5, 0.3, -1.0) * truth().rotation,
            translation: truth().translation + Vector3::new(25.0, 0.0, 0.0),
        };
        let o = IcpOptions {
            method: IcpMethod::PointToPoint,
            max_scale_change: 0.2,
            max_iterations: 60,
            ..Default::default()
        };
        let e = scaled_icp(&pts, &surface, &bad, &o).unwrap_err();
        println!("bad start: {e}");
        assert!(
            matches!(
                e,
                RegistrationError::ScaleRunaway { .. } | RegistrationError::NotConverged { .. }
            ),
            "{e:?}"
        );
        // Too few iterations to converge from the perturbed start.
        let short = IcpOptions {
            max_iterations: 2,
            ..Default::default()
        };
        let e = scaled_icp(&pts, &surface, &perturbed(&truth()), &short).unwrap_err();
        assert!(
            matches!(e, RegistrationError::NotConverged { iterations: 2, .. }),
            "{e:?}"
        );
        let zero = IcpOptions {
            keep_fraction: 0.0,
            ..Default::default()
        };
        assert!(matches!(
            scaled_icp(&pts, &surface, &truth(), &zero),
            Err(RegistrationError::Option {
                key: "keep_fraction",
                ..
            })
        ));
        assert!(matches!(
            scaled_icp(&pts[..2], &surface, &truth(), &IcpOptions::default()),
            Err(RegistrationError::TooFewPoints { found: 2, .. })
        ));
        let err = RegistrationError::TooFewLandmarks { found: 2 }
            .into_input_error(std::path::Path::new("p.toml"));
        assert_eq!(err.exit_code(), 2);
    }

    #[test]
    fn landmarks_give_the_similarity_and_reject_bad_sets() {
        let t = truth();
        let model = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(5.0, 0.0, 1.0),
            Point3::new(0.0, 4.0, -1.0),
            Point3::new(2.0, 2.0, 3.0),
        ];
        let pairs: Vec<_> = model.iter().map(|p| (*p, t.apply(p))).collect();
        let (est, rmse) = similarity_from_landmarks(&pairs).unwrap();
        assert!(rmse < 1e-9);
        assert!((est.scale - t.scale).abs() < 1e-9);
        assert!(est.rotation.angle_to(&t.rotation) < 1e-9);
        assert!((est.translation - t.translation).norm() < 1e-9);
        assert_eq!(
            similarity_from_landmarks(&pairs[..2]),
            Err(RegistrationError::TooFewLandmarks { found: 2 })
        );
        let line: Vec<_> = (0..4)
            .map(|k| {
                let p = Point3::new(k as f64, 2.0 * k as f64, 0.001 * (k % 2) as f64);
                (p, t.apply(&p))
            })
            .collect();
        assert!(matches!(
            similarity_from_landmarks(&line),
            Err(RegistrationError::ColinearLandmarks { which: "model", .. })
        ));
        let mut nan = pairs.clone();
        nan[1].1.x = f64::NAN;
        assert_eq!(
            similarity_from_landmarks(&nan),
            Err(RegistrationError::NonFiniteLandmark { index: 1 })
        );
        // The readable form round-trips.
        let j = SimilarityJson::from(&t);
        let back = j.to_sim3();
        assert!((back.apply(&model[3]) - t.apply(&model[3])).norm() < 1e-12);
    }

    /// An icosphere-like sphere: a latitude-longitude mesh of radius `r`.
    fn sphere(r: f64, nu: usize, nv: usize) -> TriMesh {
        let mut v = vec![Point3::new(0.0, 0.0, r)];
        for i in 1..nv {
            for j in 0..nu {
                let th = std::f64::consts::PI * i as f64 / nv as f64;
                let ph = 2.0 * std::f64::consts::PI * j as f64 / nu as f64;
                v.push(Point3::new(
                    r * th.sin() * ph.cos(),
                    r * th.sin() * ph.sin(),
                    r * th.cos(),
                ));
            }
        }
        v.push(Point3::new(0.0, 0.0, -r));
        let last = (v.len() - 1) as u32;
        let ring = |i: usize, j: usize| (1 + (i - 1) * nu + j % nu) as u32;
        let mut t = Vec::new();
        for j in 0..nu {
            t.push([0, ring(1, j), ring(1, j + 1)]);
            t.push([last, ring(nv - 1, j + 1), ring(nv - 1, j)]);
        }
        for i in 1..nv - 1 {
            for j in 0..nu {
                t.push([ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)]);
                t.push([ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]);
            }
        }
        TriMesh::new(v, t).unwrap()
    }

    #[test]
    fn point_error_and_hd95_of_an_offset_surface_equal_the_offset() {
        let (r, offset) = (10.0, 0.75);
        let surface = MeshSurface::new(sphere(r, 48, 24));
        // Every vertex pushed out radially by the offset: for a convex mesh inscribed in the
        // sphere the nearest surface point of each is its own vertex, and vice versa.
        let pts: Vec<Point3<f64>> = surface
            .mesh()
            .vertices()
            .iter()
            .map(|v| Point3::from(v.coords * ((r + offset) / r)))
            .collect();
        let a = surface_accuracy(&pts, &surface).unwrap();
        println!("offset sphere: {a:?}");
        for v in [
            a.mean_point_error_mm,
            a.median_point_error_mm,
            a.hd95_points_to_surface_mm,
            a.hd95_surface_to_points_mm,
            a.hd95_mm,
        ] {
            assert!((v - offset).abs() < 1e-9, "{v}");
        }
        // Points over only the upper half: still on the surface, but half of the surface is
        // far from them, which only the surface → points direction sees.
        let half: Vec<Point3<f64>> = pts.iter().copied().filter(|p| p.z > 2.0).collect();
        let h = surface_accuracy(&half, &surface).unwrap();
        assert!((h.hd95_points_to_surface_mm - offset).abs() < 1e-9);
        assert!(
            h.hd95_surface_to_points_mm > 5.0,
            "{}",
            h.hd95_surface_to_points_mm
        );
        assert_eq!(h.hd95_mm, h.hd95_surface_to_points_mm);
        assert!(surface_accuracy(&[], &surface).is_none());
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0, 5.0], 95.0), Some(4.8));
    }

    #[test]
    fn full_registration_reports_every_number() {
        let mesh = kidney_mesh();
        let surface = MeshSurface::new(mesh.clone());
        let pts = model_points(&mesh, 8, 0.05);
        // Landmarks picked by a person: the CT points are a millimetre or so off.
        let inv = truth().inverse();
        let ct = [
            Point3::new(0.0, 0.0, -11.0),
            Point3::new(-3.0, 1.0, 11.5),
            Point3::new(9.5, -1.0, 6.0),
            Point3::new(6.0, 3.0, -5.5),
        ];
        let landmarks: Vec<_> = ct
            .iter()
            .enumerate()
            .map(|(k, c)| {
                (
                    inv.apply(c),
                    c + Vector3::new(0.8, -0.5, 0.6) * (k as f64 - 1.5),
                )
            })
            .collect();
        let reg = register_model_to_ct(&surface, &pts, &landmarks, &IcpOptions::default()).unwrap();
        let t = reg.model_to_ct();
        assert!(t.rotation.angle_to(&truth().rotation).to_degrees() < 0.5);
        assert!((t.scale / truth().scale - 1.0).abs() < 0.005);
        assert!(reg.landmarks.rmse_mm > 0.1);
        assert!(reg.accuracy.mean_point_error_mm < 0.1);
        let json = serde_json::to_string(&reg).unwrap();
        let back: Registration = serde_json::from_str(&json).unwrap();
        assert_eq!(back.icp.iterations, reg.icp.iterations);
        assert!((back.model_to_ct().scale - t.scale).abs() < 1e-12);
    }
}
