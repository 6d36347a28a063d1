//! 3-D points for newly registered images of a model, from the verified matches of its
//! database: what the query's registration rounds need between two `image_registrator` calls,
//! without COLMAP's `point_triangulator` (which re-triangulates every registered image of the
//! model, reference included, merges and completes every track and bundle-adjusts every point:
//! ~5 s a call on the demo whatever the round added).
//!
//! COLMAP's registrator finds a frame's 2-D–3-D correspondences through the correspondence
//! graph: a keypoint of the frame, matched (verified) to a keypoint of a registered image that
//! has a 3-D point. So what the next round needs is a 3-D point on as many keypoints of the
//! newly registered images as the geometry allows. Per keypoint of a new image that has none:
//! - **continue** a point one of its matches already has, if the point reprojects into the new
//!   image within the error bound (the nearest such point);
//! - else **create** one from the keypoint and its matches in registered images that have no
//!   point yet: the least-squares intersection of their rays, the worst observation dropped
//!   while one is beyond the error bound (never the new image's own), kept if at least two
//!   observations remain, every one in front of its camera, and two of them meet at the
//!   minimum triangulation angle; then refined (Gauss-Newton on the reprojection errors);
//! - at the end every point made or continued is refit to all its observations (as COLMAP's
//!   points-only bundle adjustment), observations then beyond the bound dropped.
//!
//! Only camera models whose distortion [`Camera::distort`] implements ([`supports`]); the
//! caller uses COLMAP's triangulator for the others.
//!
//! Poses are not touched; images are done in id order, keypoints in index order, so the result
//! is a pure function of the model and the matches.

use std::collections::{BTreeMap, HashMap};

use nalgebra::{Matrix3, Point2, Point3, Vector3};

use crate::colmap::camera::Camera;
use crate::colmap::database::{ImageId, TwoViewGeometry};
use crate::colmap::model::{Point3D, Reconstruction};

/// Whether RAUL can project and unproject through `camera` (its distortion model is one
/// [`Camera::distort`] implements).
pub fn supports(camera: &Camera) -> bool {
    camera.distort(0.1, 0.1).is_some()
}

/// Whether every observation of every point is that point on its image's keypoint and back,
/// every track has two observations or more, each of a different image: what COLMAP needs of
/// a model it reads.
pub fn tracks_consistent(model: &Reconstruction) -> bool {
    let tracks_ok = model.points3d.iter().all(|(id, p)| {
        let mut images: Vec<u32> = p.track.iter().map(|(im, _)| *im).collect();
        images.sort_unstable();
        images.dedup();
        p.track.len() >= 2
            && images.len() == p.track.len()
            && p.track.iter().all(|(im, k)| {
                model
                    .images
                    .get(im)
                    .and_then(|i| i.points2d.get(*k as usize))
                    .is_some_and(|q| q.point3d_id == Some(*id))
            })
    });
    tracks_ok
        && model.images.values().all(|im| {
            im.points2d.iter().enumerate().all(|(k, q)| {
                q.point3d_id.is_none_or(|id| {
                    model
                        .points3d
                        .get(&id)
                        .is_some_and(|p| p.track.contains(&(im.image_id, k as u32)))
                })
            })
        })
}

/// The bounds a point must meet; COLMAP's mapper defaults (`Mapper.filter_max_reproj_error`,
/// `Mapper.filter_min_tri_angle`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulationOptions {
    /// Largest reprojection error of any observation, pixels.
    pub max_reproj_error_px: f64,
    /// Smallest angle (degrees) at which two observations of a created point meet.
    pub min_tri_angle_deg: f64,
}

impl Default for TriangulationOptions {
    fn default() -> Self {
        TriangulationOptions {
            max_reproj_error_px: 4.0,
            min_tri_angle_deg: 1.5,
        }
    }
}

/// What one call added.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TriangulationStats {
    /// Observations added to points that existed.
    pub continued: usize,
    /// Points created.
    pub created: usize,
    /// Observations of the created points.
    pub created_observations: usize,
}

/// Per image, its verified matches keypoint by keypoint: `(keypoint, other image, its keypoint)`
/// sorted by keypoint. Pairs with fewer inliers than COLMAP's `Mapper.min_num_matches` are left
/// out, as COLMAP's correspondence graph leaves them out.
#[derive(Debug, Default)]
pub struct Correspondences {
    by_image: HashMap<ImageId, Vec<(u32, ImageId, u32)>>,
}

impl Correspondences {
    /// The correspondences of the images for which `keep` is true (their partners may be any).
    pub fn new(
        geometries: &[TwoViewGeometry],
        min_num_matches: usize,
        keep: impl Fn(ImageId) -> bool,
    ) -> Correspondences {
        let mut by_image: HashMap<ImageId, Vec<(u32, ImageId, u32)>> = HashMap::new();
        for g in geometries {
            if g.inliers.len() < min_num_matches.max(1) {
                continue;
            }
            let (a, b) = (g.image_id1, g.image_id2);
            if keep(a) {
                let list = by_image.entry(a).or_default();
                list.extend(g.inliers.iter().map(|&(ka, kb)| (ka, b, kb)));
            }
            if keep(b) {
                let list = by_image.entry(b).or_default();
                list.extend(g.inliers.iter().map(|&(ka, kb)| (kb, a, ka)));
            }
        }
        for list in by_image.values_mut() {
            list.sort_unstable();
            list.dedup();
        }
        Correspondences { by_image }
    }

    /// The matches of keypoint `k` of `image`: `(other image, its keypoint)`.
    fn of(&self, image: ImageId, k: u32) -> &[(u32, ImageId, u32)] {
        let Some(list) = self.by_image.get(&image) else {
            return &[];
        };
        let lo = list.partition_point(|e| e.0 < k);
        let hi = list.partition_point(|e| e.0 <= k);
        &list[lo..hi]
    }
}

/// A registered image's pose and its keypoints' viewing rays (camera frame, unit).
struct View {
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
    center: Point3<f64>,
    rays: Vec<Option<Vector3<f64>>>,
}

/// The images' poses and rays, computed when first needed.
struct Views<'a> {
    model: &'a Reconstruction,
    views: HashMap<ImageId, Option<View>>,
}

impl<'a> Views<'a> {
    fn get(&mut self, id: ImageId) -> Option<&View> {
        let model = self.model;
        self.views
            .entry(id)
            .or_insert_with(|| {
                let im = model.images.get(&id)?;
                let camera = model.cameras.get(&im.camera_id)?;
                let pose = im.world_to_camera().0;
                let rotation = *pose.rotation.to_rotation_matrix().matrix();
                let rays = im
                    .points2d
                    .iter()
                    .map(|p| camera.ray(&Point2::new(p.xy[0], p.xy[1])))
                    .collect();
                Some(View {
                    rotation,
                    translation: pose.translation.vector,
                    center: im.center(),
                    rays,
                })
            })
            .as_ref()
    }
}

/// One observation of a point: image, keypoint.
type Obs = (ImageId, u32);

/// The camera and pixel coordinates of an observation.
fn keypoint(model: &Reconstruction, (im, k): Obs) -> Option<(&Camera, [f64; 2])> {
    let image = model.images.get(&im)?;
    Some((
        model.cameras.get(&image.camera_id)?,
        image.points2d.get(k as usize)?.xy,
    ))
}

/// Add 3-D points for the keypoints of `images` (registered images of `model`) that have none,
/// from `corr`. See the module documentation.
pub fn triangulate_images(
    model: &mut Reconstruction,
    images: &[ImageId],
    corr: &Correspondences,
    options: &TriangulationOptions,
) -> TriangulationStats {
    let mut images: Vec<ImageId> = images.to_vec();
    images.sort_unstable();
    images.dedup();
    let was_consistent = cfg!(debug_assertions) && tracks_consistent(model);
    let first_new = model.points3d.keys().next_back().map_or(1, |k| k + 1);
    // The model is only read while the points are made; the changes are applied after.
    let (points, assigned) = {
        let model: &Reconstruction = model;
        let mut t = Triangulation {
            model,
            views: Views {
                model,
                views: HashMap::new(),
            },
            options,
            cos_min_angle: options.min_tri_angle_deg.to_radians().cos(),
            points: BTreeMap::new(),
            assigned: HashMap::new(),
            next_id: first_new,
        };
        for &image in &images {
            let n_kp = model.images.get(&image).map_or(0, |im| im.points2d.len());
            for k in 0..n_kp as u32 {
                if t.point_of((image, k)).is_some() {
                    continue;
                }
                let matches: Vec<Obs> = corr
                    .of(image, k)
                    .iter()
                    .filter(|(_, j, _)| *j != image && model.images.contains_key(j))
                    .map(|&(_, j, kj)| (j, kj))
                    .collect();
                if !matches.is_empty() && !t.continue_point((image, k), &matches) {
                    t.create_point((image, k), &matches);
                }
            }
        }
        t.refit_all();
        (t.points, t.assigned)
    };
    let stats = TriangulationStats {
        continued: assigned.values().filter(|id| **id < first_new).count(),
        created: points.range(first_new..).count(),
        created_observations: points.range(first_new..).map(|(_, p)| p.track.len()).sum(),
    };
    for ((im, k), id) in assigned {
        if let Some(p) = model
            .images
            .get_mut(&im)
            .and_then(|i| i.points2d.get_mut(k as usize))
        {
            p.point3d_id = Some(id);
        }
    }
    model.points3d.extend(points);
    debug_assert!(
        !was_consistent || tracks_consistent(model),
        "triangulation left the model inconsistent"
    );
    stats
}

/// One call's state: the points created or continued (as they are now) and the keypoint →
/// point assignments made; the model itself is updated at the end.
struct Triangulation<'a> {
    model: &'a Reconstruction,
    views: Views<'a>,
    options: &'a TriangulationOptions,
    cos_min_angle: f64,
    points: BTreeMap<u64, Point3D>,
    assigned: HashMap<Obs, u64>,
    next_id: u64,
}

impl Triangulation<'_> {
    fn point_of(&self, (im, k): Obs) -> Option<u64> {
        if let Some(id) = self.assigned.get(&(im, k)) {
            return Some(*id);
        }
        self.model
            .images
            .get(&im)?
            .points2d
            .get(k as usize)?
            .point3d_id
    }

    fn point(&self, id: u64) -> Option<&Point3D> {
        self.points
            .get(&id)
            .or_else(|| self.model.points3d.get(&id))
    }

    /// Add `obs` to the point among its matches' that reprojects nearest into its image,
    /// within the bound, and not seen by that image yet. Whether one was found.
    fn continue_point(&mut self, obs: Obs, matches: &[Obs]) -> bool {
        let image = obs.0;
        let Some((camera, xy)) = keypoint(self.model, obs) else {
            return false;
        };
        let mut best: Option<(f64, u64)> = None;
        for &m in matches {
            let Some(pid) = self.point_of(m) else {
                continue;
            };
            let Some(p) = self.point(pid) else {
                continue;
            };
            if p.track.iter().any(|(im, _)| *im == image) {
                continue;
            }
            let x = Point3::from(p.xyz);
            let Some(view) = self.views.get(image) else {
                return false;
            };
            let e = reprojection_error(camera, view, &x, xy);
            if e <= self.options.max_reproj_error_px && best.is_none_or(|(b, _)| e < b) {
                best = Some((e, pid));
            }
        }
        let Some((_, pid)) = best else {
            return false;
        };
        let model = self.model;
        self.points
            .entry(pid)
            .or_insert_with(|| model.points3d[&pid].clone())
            .track
            .push(obs);
        self.assigned.insert(obs, pid);
        true
    }

    /// A new point from `obs` and those of its matches that have no point (one per image),
    /// if they meet the bounds.
    fn create_point(&mut self, obs: Obs, matches: &[Obs]) {
        let mut track: Vec<Obs> = vec![obs];
        for &m in matches {
            if self.point_of(m).is_none() && !track.iter().any(|(im, _)| *im == m.0) {
                track.push(m);
            }
        }
        let Some((x, errors)) = fit(self.model, &mut self.views, &mut track, self.options) else {
            return;
        };
        if !wide_enough(&mut self.views, &track, &x, self.cos_min_angle) {
            return;
        }
        let id = self.next_id;
        self.next_id += 1;
        for &o in &track {
            self.assigned.insert(o, id);
        }
        self.points.insert(
            id,
            Point3D {
                xyz: [x.x, x.y, x.z],
                rgb: [0, 0, 0],
                error: errors.iter().sum::<f64>() / errors.len() as f64,
                track,
            },
        );
    }

    /// Every point made or continued here, refit to all its observations (as COLMAP's bundle
    /// adjustment of the points does). A point made here loses the observations then beyond
    /// the bound, and the point if fewer than two are left or they meet at too small an
    /// angle; a point that existed keeps its refit only if all its earlier observations stay
    /// within the bound, else it stays as it was, without this call's observations (kept, they
    /// made COLMAP's mapper that continues from the rounds place fewer frames: bench seed 1
    /// phantom 1 p02 70.3% instead of 75.6%).
    fn refit_all(&mut self) {
        let ids: Vec<u64> = self.points.keys().copied().collect();
        for id in ids {
            let before = self.model.points3d.get(&id);
            let refit = refit(
                self.model,
                &mut self.views,
                &self.points[&id],
                self.options,
                self.cos_min_angle,
            )
            .filter(|(_, kept, _)| before.is_none_or(|b| b.track.iter().all(|o| kept.contains(o))));
            let p = self.points.get_mut(&id).expect("listed above");
            match refit {
                Some((x, kept, error)) => {
                    for o in p.track.iter().filter(|o| !kept.contains(o)) {
                        self.assigned.remove(o);
                    }
                    p.xyz = [x.x, x.y, x.z];
                    p.track = kept;
                    p.error = error;
                }
                None => {
                    for o in &p.track {
                        if self.assigned.get(o) == Some(&id) {
                            self.assigned.remove(o);
                        }
                    }
                    self.points.remove(&id);
                }
            }
        }
    }
}

/// The least-squares intersection of the observations' rays and each one's reprojection error;
/// the worst observation (never the first) dropped and the rest refit while it is beyond the
/// bound (one behind its camera counts as infinitely far), then refined (kept if it stays
/// within the bound). `None` when fewer than two remain, the first is the worst, or the rays
/// are parallel.
fn fit(
    model: &Reconstruction,
    views: &mut Views,
    obs: &mut Vec<Obs>,
    options: &TriangulationOptions,
) -> Option<(Point3<f64>, Vec<f64>)> {
    loop {
        if obs.len() < 2 {
            return None;
        }
        let mut a = Matrix3::zeros();
        let mut b = Vector3::zeros();
        for &(im, k) in obs.iter() {
            let view = views.get(im)?;
            let d = view.rotation.transpose() * view.rays.get(k as usize).copied().flatten()?;
            let m = Matrix3::identity() - d * d.transpose();
            a += m;
            b += m * view.center.coords;
        }
        let x = Point3::from(a.try_inverse()? * b);
        let errors = errors_of(model, views, obs, &x)?;
        let (worst, e) = errors
            .iter()
            .copied()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        if e <= options.max_reproj_error_px {
            // The intersection of rays is not the point that reprojects best: a few
            // Gauss-Newton steps on the reprojection errors (poses fixed), kept if the point
            // stays within the bound.
            if let Some(refined) = refine(model, views, obs, x) {
                if let Some(refined_errors) = errors_of(model, views, obs, &refined) {
                    if refined_errors
                        .iter()
                        .all(|e| *e <= options.max_reproj_error_px)
                    {
                        return Some((refined, refined_errors));
                    }
                }
            }
            return Some((x, errors));
        }
        if worst == 0 {
            return None;
        }
        obs.remove(worst);
    }
}

/// `p` refit to its track: the point, the observations within the bound (refit again to
/// them if some were dropped) and their mean error; `None` if fewer than two are left, they
/// meet at too small an angle, or one falls behind its camera.
fn refit(
    model: &Reconstruction,
    views: &mut Views,
    p: &Point3D,
    options: &TriangulationOptions,
    cos_min_angle: f64,
) -> Option<(Point3<f64>, Vec<Obs>, f64)> {
    let mut track = p.track.clone();
    let mut x = refine(model, views, &track, Point3::from(p.xyz))?;
    let errors = errors_of(model, views, &track, &x)?;
    if errors.iter().any(|e| *e > options.max_reproj_error_px) {
        let mut within = errors.iter().map(|e| *e <= options.max_reproj_error_px);
        track.retain(|_| within.next().unwrap_or(false));
        if track.len() < 2 {
            return None;
        }
        x = refine(model, views, &track, x)?;
    }
    let errors = errors_of(model, views, &track, &x)?;
    if errors.iter().any(|e| *e > options.max_reproj_error_px)
        || !wide_enough(views, &track, &x, cos_min_angle)
    {
        return None;
    }
    let error = errors.iter().sum::<f64>() / errors.len() as f64;
    Some((x, track, error))
}

/// Each observation's reprojection error of `x`, pixels.
fn errors_of(
    model: &Reconstruction,
    views: &mut Views,
    obs: &[Obs],
    x: &Point3<f64>,
) -> Option<Vec<f64>> {
    obs.iter()
        .map(|&o| {
            let (camera, xy) = keypoint(model, o)?;
            Some(reprojection_error(camera, views.get(o.0)?, x, xy))
        })
        .collect()
}

/// Gauss-Newton on the observations' reprojection residuals (pixels) over the point alone,
/// forward-difference Jacobian, a step kept only if it lowers the squared error; `None` if an
/// observation is behind its camera at `x`.
fn refine(
    model: &Reconstruction,
    views: &mut Views,
    obs: &[Obs],
    mut x: Point3<f64>,
) -> Option<Point3<f64>> {
    const STEPS: usize = 5;
    let cost = |views: &mut Views, x: &Point3<f64>| -> Option<f64> {
        Some(errors_of(model, views, obs, x)?.iter().map(|e| e * e).sum())
    };
    let mut c = cost(views, &x)?;
    for _ in 0..STEPS {
        let mut jtj = Matrix3::zeros();
        let mut jtr = Vector3::zeros();
        for &o in obs {
            let (camera, xy) = keypoint(model, o)?;
            let view = views.get(o.0)?;
            let project =
                |p: &Vector3<f64>| camera.project(&(view.rotation * p + view.translation));
            let uv = project(&x.coords)?;
            let r = nalgebra::Vector2::new(uv.x - xy[0], uv.y - xy[1]);
            let depth = (x - view.center).norm();
            let h = 1e-7 * depth.max(1e-3);
            let mut j = nalgebra::Matrix2x3::zeros();
            for a in 0..3 {
                let mut p = x.coords;
                p[a] += h;
                let q = project(&p)?;
                j[(0, a)] = (q.x - uv.x) / h;
                j[(1, a)] = (q.y - uv.y) / h;
            }
            jtj += j.transpose() * j;
            jtr += j.transpose() * r;
        }
        let dx = jtj.try_inverse()? * jtr;
        let next = x - dx;
        // A step is kept only if it lowers the squared error (no damping otherwise): a point
        // never leaves refinement worse than it came.
        match cost(views, &next) {
            Some(n) if n < c => (x, c) = (next, n),
            _ => break,
        }
        if dx.norm() < 1e-9 * x.coords.norm().max(1.0) {
            break;
        }
    }
    Some(x)
}

/// Whether two of the observations see `x` at the minimum angle or more.
fn wide_enough(views: &mut Views, obs: &[Obs], x: &Point3<f64>, cos_min_angle: f64) -> bool {
    let dirs: Vec<Vector3<f64>> = obs
        .iter()
        .filter_map(|&(im, _)| views.get(im).map(|v| (x - v.center).normalize()))
        .collect();
    dirs.iter()
        .enumerate()
        .any(|(i, a)| dirs[i + 1..].iter().any(|b| a.dot(b) <= cos_min_angle))
}

/// Pixels between a keypoint and the projection of `x`; infinite behind the camera.
fn reprojection_error(camera: &Camera, view: &View, x: &Point3<f64>, xy: [f64; 2]) -> f64 {
    let pc = view.rotation * x.coords + view.translation;
    match camera.project(&pc) {
        Some(uv) => ((uv.x - xy[0]).powi(2) + (uv.y - xy[1]).powi(2)).sqrt(),
        None => f64::INFINITY,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::colmap::camera::{Camera, CameraModel};
    use crate::colmap::database::TwoViewConfig;
    use crate::colmap::model::{Image, Point2D};
    use crate::geometry::pose::WorldToCamera;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    /// Three cameras 1 mm apart looking down +z at points 8–12 mm away, their keypoints the
    /// exact projections (OPENCV distortion). Images 1 and 2 are registered with a 3-D point on
    /// the first `with_points` points; image 3 is new, with none.
    fn scene(with_points: usize) -> (Reconstruction, Vec<Point3<f64>>) {
        let camera = Camera::new(
            CameraModel::Opencv,
            288,
            288,
            vec![150.0, 150.0, 144.0, 144.0, -0.18, 0.03, 5e-4, -4e-4],
        );
        let points: Vec<Point3<f64>> = (0..60)
            .map(|i| {
                let a = i as f64 * 0.7;
                Point3::new(2.5 * a.cos(), 2.0 * a.sin(), 8.0 + (i % 5) as f64)
            })
            .collect();
        let mut model = Reconstruction::default();
        model.cameras.insert(1, camera.clone());
        for (id, x) in [(1u32, -1.0), (2, 0.0), (3, 1.0)] {
            let pose = WorldToCamera(Isometry3::from_parts(
                Translation3::new(-x, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.02 * x, 0.0),
            ));
            let points2d = points
                .iter()
                .map(|p| {
                    let uv = camera.project(&(pose.0 * p).coords).unwrap();
                    Point2D {
                        xy: [uv.x, uv.y],
                        point3d_id: None,
                    }
                })
                .collect();
            let mut image = Image {
                image_id: id,
                qvec: [1.0, 0.0, 0.0, 0.0],
                tvec: [0.0; 3],
                camera_id: 1,
                name: format!("{id:06}.png"),
                points2d,
            };
            image.set_world_to_camera(&pose);
            model.images.insert(id, image);
        }
        for (i, p) in points.iter().enumerate().take(with_points) {
            let id = 100 + i as u64;
            model.points3d.insert(
                id,
                Point3D {
                    xyz: [p.x, p.y, p.z],
                    rgb: [0; 3],
                    error: 0.0,
                    track: vec![(1, i as u32), (2, i as u32)],
                },
            );
            for im in [1, 2] {
                model.images.get_mut(&im).unwrap().points2d[i].point3d_id = Some(id);
            }
        }
        (model, points)
    }

    fn pairs(n: u32, pairs: &[(ImageId, ImageId)]) -> Vec<TwoViewGeometry> {
        pairs
            .iter()
            .map(|&(a, b)| TwoViewGeometry {
                image_id1: a,
                image_id2: b,
                inliers: (0..n).map(|k| (k, k)).collect(),
                config: TwoViewConfig::Calibrated,
            })
            .collect()
    }

    #[test]
    fn a_new_image_continues_the_points_it_matches_and_creates_the_rest() {
        let (mut model, truth) = scene(20);
        let corr = Correspondences::new(&pairs(60, &[(1, 3), (2, 3)]), 15, |id| id == 3);
        let stats = triangulate_images(&mut model, &[3], &corr, &TriangulationOptions::default());
        assert_eq!(stats.continued, 20);
        assert_eq!(stats.created, 40);
        // Each created point has all three observations, one per image.
        assert_eq!(stats.created_observations, 120);
        for (k, p) in model.images[&3].points2d.iter().enumerate() {
            let id = p
                .point3d_id
                .expect("every keypoint of the new image has a point");
            let point = &model.points3d[&id];
            assert!(point.track.contains(&(3, k as u32)));
            for &(im, kp) in &point.track {
                assert_eq!(model.images[&im].points2d[kp as usize].point3d_id, Some(id));
            }
            let x = Point3::from(point.xyz);
            assert!((x - truth[k]).norm() < 1e-6, "{k}: {x} vs {}", truth[k]);
        }
        // The old points were continued, not moved or duplicated.
        assert!(tracks_consistent(&model));
        assert_eq!(model.points3d.len(), 60);
        assert_eq!(model.images[&3].points2d[0].point3d_id, Some(100));
    }

    #[test]
    fn a_wrong_match_is_dropped_and_a_wrong_point_not_continued() {
        let (mut model, truth) = scene(1);
        // Keypoint 0 of image 3 matches keypoint 0 of image 1 (which has point 100) but that
        // point is moved far off; keypoint 1 matches keypoint 1 in image 2 and, wrongly,
        // keypoint 7 in image 1.
        model.points3d.get_mut(&100).unwrap().xyz = [3.0, 3.0, 9.0];
        let geometries = vec![
            TwoViewGeometry {
                image_id1: 1,
                image_id2: 3,
                inliers: vec![(0, 0), (7, 1)],
                config: TwoViewConfig::Calibrated,
            },
            TwoViewGeometry {
                image_id1: 2,
                image_id2: 3,
                inliers: vec![(1, 1)],
                config: TwoViewConfig::Calibrated,
            },
        ];
        let corr = Correspondences::new(&geometries, 1, |id| id == 3);
        let stats = triangulate_images(&mut model, &[3], &corr, &TriangulationOptions::default());
        assert_eq!(stats.continued, 0);
        assert_eq!(stats.created, 1);
        let id = model.images[&3].points2d[1].point3d_id.unwrap();
        let point = &model.points3d[&id];
        assert_eq!(point.track, vec![(3, 1), (2, 1)]);
        assert!((Point3::from(point.xyz) - truth[1]).norm() < 1e-6);
        assert_eq!(model.images[&1].points2d[7].point3d_id, None);
        // Keypoint 0 matched only a point that does not reproject: nothing.
        assert_eq!(model.images[&3].points2d[0].point3d_id, None);
    }

    #[test]
    fn no_point_from_rays_that_meet_at_too_small_an_angle() {
        // Image 3 moved to 0.1 mm from image 2: the rays meet at ~0.6° at 8-12 mm.
        let (mut model, _) = scene(0);
        let camera = model.cameras[&1].clone();
        let pose = WorldToCamera(Isometry3::from_parts(
            Translation3::new(-0.1, 0.0, 0.0),
            UnitQuaternion::identity(),
        ));
        let truth: Vec<Point3<f64>> = {
            let two = model.images[&2].world_to_camera().inverse();
            model.images[&2]
                .points2d
                .iter()
                .map(|p| {
                    // Back along image 2's ray to the depth the scene has (8-12 mm).
                    let r = camera.ray(&Point2::new(p.xy[0], p.xy[1])).unwrap();
                    two.0 * Point3::from(r * (10.0 / r.z))
                })
                .collect()
        };
        let image = model.images.get_mut(&3).unwrap();
        image.set_world_to_camera(&pose);
        for (p, x) in image.points2d.iter_mut().zip(&truth) {
            let uv = camera.project(&(pose.0 * x).coords).unwrap();
            p.xy = [uv.x, uv.y];
        }
        let corr = Correspondences::new(&pairs(60, &[(2, 3)]), 15, |id| id == 3);
        let mut narrow = model.clone();
        let stats = triangulate_images(&mut narrow, &[3], &corr, &TriangulationOptions::default());
        assert_eq!(stats, TriangulationStats::default());
        assert!(narrow.points3d.is_empty());
        // The same rays with the bound at 0.3°: the points are there (the angle is what
        // refused them).
        let options = TriangulationOptions {
            min_tri_angle_deg: 0.3,
            ..Default::default()
        };
        let stats = triangulate_images(&mut model, &[3], &corr, &options);
        assert_eq!(stats.created, 60);
        assert!(tracks_consistent(&model));
    }

    #[test]
    fn two_new_images_in_one_call_share_their_points() {
        // Images 2 and 3 both new, no point anywhere: the first (2) makes each point from
        // itself, image 1 and image 3; image 3 then has all its keypoints taken.
        let (mut model, truth) = scene(0);
        let corr = Correspondences::new(&pairs(60, &[(1, 2), (1, 3), (2, 3)]), 15, |id| id >= 2);
        let mut other_order = model.clone();
        let stats =
            triangulate_images(&mut model, &[3, 2], &corr, &TriangulationOptions::default());
        assert_eq!(stats.created, 60);
        assert_eq!(stats.created_observations, 180);
        assert_eq!(stats.continued, 0);
        assert!(tracks_consistent(&model));
        for (k, x) in truth.iter().enumerate() {
            let id = model.images[&3].points2d[k].point3d_id.unwrap();
            assert_eq!(model.images[&1].points2d[k].point3d_id, Some(id));
            assert!((Point3::from(model.points3d[&id].xyz) - x).norm() < 1e-6);
        }
        // The order the images are given in does not matter.
        triangulate_images(
            &mut other_order,
            &[2, 3],
            &corr,
            &TriangulationOptions::default(),
        );
        assert_eq!(model, other_order);
    }

    #[test]
    fn an_inconsistent_track_is_found() {
        let (mut model, _) = scene(3);
        assert!(tracks_consistent(&model));
        model.images.get_mut(&2).unwrap().points2d[1].point3d_id = None;
        assert!(!tracks_consistent(&model));
        let (mut model, _) = scene(3);
        model.points3d.get_mut(&100).unwrap().track = vec![(1, 0)];
        model.images.get_mut(&2).unwrap().points2d[0].point3d_id = None;
        assert!(!tracks_consistent(&model), "a track of one");
    }

    #[test]
    fn pairs_below_the_match_floor_and_unregistered_partners_give_nothing() {
        let (mut model, _) = scene(0);
        let corr = Correspondences::new(&pairs(10, &[(1, 3)]), 15, |id| id == 3);
        let stats = triangulate_images(&mut model, &[3], &corr, &TriangulationOptions::default());
        assert_eq!(stats.created, 0);
        // Image 4 is not in the model.
        let corr = Correspondences::new(&pairs(60, &[(3, 4)]), 15, |id| id == 3);
        let stats = triangulate_images(&mut model, &[3], &corr, &TriangulationOptions::default());
        assert_eq!(stats.created, 0);
    }
}
