//! Which part of the collecting system's wall the scope saw (issue #20, "inspected surface").
//!
//! From localized frames at most `inspect_every_s` apart, a vertex of the CT mesh is *seen*
//! when it projects into the calibrated camera's image (inside the field-of-view circle, lens
//! distortion applied), lies within `inspect_max_distance_mm` of the camera, is looked at
//! within `inspect_max_incidence_deg` of its normal (a wall seen edge-on is not inspected), and
//! nothing of the mesh lies in between (a ray cast to it meets it first). A triangle counts
//! with the share of its vertices seen; the seen area is a share of the whole mesh's, and per
//! calyx of its wall: the triangles nearest to its cup centre and within its reach plus the
//! lumen's radius there (+0.5 mm).

use std::path::Path;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::calyces::CalyxMap;
use crate::colmap::camera::Camera;
use crate::error::Result;
use crate::geometry::mesh::MeshSurface;
use crate::trajectory::Trajectory;

/// Vertex colours of `seen.ply`: seen, not seen.
const SEEN_RGB: (u8, u8, u8) = (40, 170, 70);
const UNSEEN_RGB: (u8, u8, u8) = (190, 190, 190);

/// How far beyond the lumen's radius at the cup centre its wall still counts (mm).
const WALL_MARGIN_MM: f64 = 0.5;

/// A calibrated camera and its field of view, for visibility.
#[derive(Debug, Clone)]
pub struct CameraView {
    pub camera: Camera,
    /// The field-of-view circle (pixels); none or radius 0: the whole image.
    pub fov: Option<crate::video::Circle>,
}

impl CameraView {
    /// Whether a point in camera coordinates projects into the image (and the FOV circle).
    pub fn sees(&self, c: &Vector3<f64>) -> bool {
        if c.z <= 1e-9 {
            return false;
        }
        let (fx, fy, cx, cy) = self.camera.pinhole();
        let (u, v) = (c.x / c.z, c.y / c.z);
        // Far outside the image the distortion polynomial folds back: not seen.
        if u.abs() > 3.0 || v.abs() > 3.0 {
            return false;
        }
        let (ud, vd) = self.camera.distort(u, v).unwrap_or((u, v));
        let (x, y) = (fx * ud + cx, fy * vd + cy);
        if !(0.0..self.camera.width as f64).contains(&x)
            || !(0.0..self.camera.height as f64).contains(&y)
        {
            return false;
        }
        match self.fov.filter(|f| f.radius > 0.0) {
            Some(f) => (x - f.cx).powi(2) + (y - f.cy).powi(2) <= f.radius * f.radius,
            None => true,
        }
    }
}

/// The seen share of one calyx's wall.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalyxSeen {
    pub id: String,
    pub area_mm2: f64,
    pub seen_pct: f64,
}

/// `metrics.json`'s `anatomy.inspected_surface`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InspectedSurface {
    pub area_mm2: f64,
    pub seen_mm2: f64,
    pub seen_pct: f64,
    pub calyces: Vec<CalyxSeen>,
    pub frames_used: usize,
    /// Frames used at most this often (s).
    pub every_s: f64,
    pub max_distance_mm: f64,
    pub max_incidence_deg: f64,
}

/// The vertices seen from the localized frames of `traj` (CT poses) at most `every_s`
/// apart, and the summary.
pub fn inspected_surface(
    traj: &Trajectory,
    surface: &MeshSurface,
    view: &CameraView,
    map: &CalyxMap,
    max_distance_mm: f64,
    max_incidence_deg: f64,
    every_s: f64,
) -> (InspectedSurface, Vec<bool>) {
    let mesh = surface.mesh();
    let vertices = mesh.vertices();
    let nt = mesh.triangles().len();
    // Vertex normals: the sum of the adjacent triangles' (area-weighted) normals.
    let mut normals = vec![Vector3::zeros(); vertices.len()];
    for (t, tri) in mesh.triangles().iter().enumerate() {
        let [a, b, c] = mesh.triangle(t);
        let n = (b - a).cross(&(c - a));
        for &v in tri {
            normals[v as usize] += n;
        }
    }
    for n in &mut normals {
        *n = n.try_normalize(1e-12).unwrap_or_else(Vector3::z);
    }
    let cos_max = max_incidence_deg.to_radians().cos();
    let mut seen = vec![false; vertices.len()];
    let mut frames_used = 0;
    let mut last_t = f64::NEG_INFINITY;
    for f in &traj.frames {
        let Some(pose) = f.localization.and_then(|l| l.camera_to_ct) else {
            continue;
        };
        if f.t_s - last_t < every_s - 1e-9 {
            continue;
        }
        last_t = f.t_s;
        frames_used += 1;
        let (o, r) = (pose.center(), pose.rotation());
        let r_inv = r.inverse();
        for (v, p) in vertices.iter().enumerate() {
            if seen[v] {
                continue;
            }
            let d = p - o;
            let dist = d.norm();
            if dist > max_distance_mm || dist < 1e-9 {
                continue;
            }
            let dir = d / dist;
            if normals[v].dot(&dir).abs() < cos_max || !view.sees(&(r_inv * d)) {
                continue;
            }
            // Unoccluded: the first wall along the ray is at the vertex.
            let first = surface
                .ray_hit(&o, &dir, dist + 0.1)
                .map_or(f64::INFINITY, |h| h.1);
            if first >= dist - (0.05 + 1e-3 * dist) {
                seen[v] = true;
            }
        }
    }
    let area = |t: usize| {
        let [a, b, c] = mesh.triangle(t);
        0.5 * (b - a).cross(&(c - a)).norm()
    };
    let seen_share = |t: usize| {
        mesh.triangles()[t]
            .iter()
            .filter(|&&v| seen[v as usize])
            .count() as f64
            / 3.0
    };
    let total: f64 = (0..nt).map(area).sum();
    let seen_mm2: f64 = (0..nt).map(|t| area(t) * seen_share(t)).sum();
    // A calyx's wall: the triangles nearest to its cup centre, within the depth of the calyx
    // past its entry plus the lumen's radius there (the wall lies beyond the tree's end).
    let tips: Vec<(Point3<f64>, f64)> = map
        .calyces
        .iter()
        .map(|c| {
            let tip = Point3::from(c.tip_mm);
            (
                tip,
                c.length_mm - c.entry_mm + surface.distance(&tip) + WALL_MARGIN_MM,
            )
        })
        .collect();
    let mut per = vec![(0.0f64, 0.0f64); map.calyces.len()];
    for t in 0..nt {
        let [a, b, c] = mesh.triangle(t);
        let centroid = Point3::from((a.coords + b.coords + c.coords) / 3.0);
        let nearest = tips
            .iter()
            .enumerate()
            .map(|(k, (tip, r))| (k, (tip - centroid).norm(), *r))
            .min_by(|x, y| x.1.total_cmp(&y.1));
        if let Some((k, d, r)) = nearest {
            if d <= r {
                per[k].0 += area(t);
                per[k].1 += area(t) * seen_share(t);
            }
        }
    }
    let pct = |part: f64, whole: f64| {
        if whole > 0.0 {
            100.0 * part / whole
        } else {
            0.0
        }
    };
    let summary = InspectedSurface {
        area_mm2: total,
        seen_mm2,
        seen_pct: pct(seen_mm2, total),
        calyces: map
            .calyces
            .iter()
            .zip(&per)
            .map(|(c, &(a, s))| CalyxSeen {
                id: c.id.clone(),
                area_mm2: a,
                seen_pct: pct(s, a),
            })
            .collect(),
        frames_used,
        every_s,
        max_distance_mm,
        max_incidence_deg,
    };
    (summary, seen)
}

/// The mesh with its seen vertices green and the others grey (PLY with per-vertex colours),
/// written atomically.
pub fn write_seen_ply(path: &Path, surface: &MeshSurface, vertex_seen: &[bool]) -> Result<()> {
    let colours: Vec<[u8; 3]> = (0..surface.mesh().vertices().len())
        .map(|v| {
            let (r, g, b) = if vertex_seen.get(v).copied().unwrap_or(false) {
                SEEN_RGB
            } else {
                UNSEEN_RGB
            };
            [r, g, b]
        })
        .collect();
    let mut ply = surface
        .mesh()
        .ply(&["RAUL inspected surface: green seen, grey not"]);
    ply.colours = Some(&colours);
    crate::geometry::ply::write(path, &ply)
}

/// The vertices of a `seen.ply` this module wrote, and whether each was seen (green).
pub fn read_seen_ply(path: &Path) -> Result<Vec<(Point3<f64>, bool)>> {
    let bytes = std::fs::read(path).map_err(crate::error::io_err(path))?;
    let bad = |m: String| crate::error::Error::artifact(path, m);
    let ply = crate::geometry::ply::parse(&bytes).map_err(bad)?;
    if ply.colours.len() != ply.vertices.len() {
        return Err(bad("expected x y z red green blue per vertex".into()));
    }
    Ok(ply
        .vertices
        .into_iter()
        .zip(ply.colours)
        .map(|(p, [r, g, b])| (p, (r, g, b) == SEEN_RGB))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anatomy::calyces::tests::y_tree;
    use crate::colmap::camera::CameraModel;
    use crate::config::AnatomicalFrame;
    use crate::geometry::mesh::test_meshes::{capsule, marching_tetrahedra};
    use crate::synth::truth::{trajectory, TruthPose};
    use nalgebra::UnitQuaternion;

    /// A closed capsule along z from 0 to 10 mm, radius 3: a cup of a calyx whose neck is at
    /// z = 0, and a 90° camera.
    fn scene() -> (MeshSurface, CameraView, CalyxMap) {
        let (a, b) = (Point3::new(0.0, 0.0, 0.0), Point3::new(0.0, 0.0, 10.0));
        let mesh = marching_tetrahedra(
            |p| capsule(p, &a, &b, 3.0),
            Point3::new(-4.0, -4.0, -4.0),
            Point3::new(4.0, 4.0, 14.0),
            0.25,
        );
        let camera = Camera::new(CameraModel::Pinhole, 100, 100, vec![50.0, 50.0, 50.0, 50.0]);
        let map = CalyxMap::new(&y_tree(), 0.0, AnatomicalFrame::Ras);
        (
            MeshSurface::new(mesh),
            CameraView { camera, fov: None },
            map,
        )
    }

    fn at(p: Point3<f64>, look: Vector3<f64>) -> Trajectory {
        trajectory(&[TruthPose {
            frame: 0,
            t_s: 0.0,
            position: p,
            rotation: UnitQuaternion::rotation_between(&Vector3::z(), &look).unwrap_or_else(|| {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            }),
        }])
    }

    /// Share of the far cup's vertices (the cap beyond z = 10.5) seen.
    fn far_cup_seen(surface: &MeshSurface, seen: &[bool]) -> f64 {
        let cap: Vec<usize> = (0..seen.len())
            .filter(|&v| surface.mesh().vertices()[v].z > 10.5)
            .collect();
        cap.iter().filter(|&&v| seen[v]).count() as f64 / cap.len() as f64
    }

    #[test]
    fn a_camera_at_the_neck_looking_in_sees_the_cup_and_looking_away_none_of_it() {
        let (surface, view, map) = scene();
        // A ray along the axis meets the far cap at z = 13, one sideways the wall at r = 3.
        let (_, t) = surface
            .ray_hit(&Point3::new(0.0, 0.0, 0.5), &Vector3::z(), 20.0)
            .unwrap();
        assert!((t - 12.5).abs() < 0.05, "{t}");
        let (_, t) = surface
            .ray_hit(&Point3::new(0.0, 0.0, 5.0), &Vector3::x(), 20.0)
            .unwrap();
        assert!((t - 3.0).abs() < 0.05, "{t}");
        assert!(surface
            .ray_hit(&Point3::new(0.0, 0.0, 5.0), &Vector3::x(), 2.5)
            .is_none());
        // At the neck (z = 0.5) looking into the cup along the capsule.
        let (in_, seen) = inspected_surface(
            &at(Point3::new(0.0, 0.0, 0.5), Vector3::z()),
            &surface,
            &view,
            &map,
            20.0,
            89.0,
            0.0,
        );
        let cup = far_cup_seen(&surface, &seen);
        println!(
            "looking in: {:.1}% of the wall, {:.1}% of the cup",
            in_.seen_pct,
            100.0 * cup
        );
        assert!(cup > 0.9, "cup {cup}");
        assert!(in_.seen_pct > 25.0 && in_.seen_pct < 90.0, "{in_:?}");
        // Every seen vertex lies ahead of the camera.
        for (v, s) in seen.iter().enumerate() {
            assert!(!s || surface.mesh().vertices()[v].z > 0.5);
        }
        // Looking away from the cup: none of it (the near end is seen instead).
        let (away, seen) = inspected_surface(
            &at(Point3::new(0.0, 0.0, 0.5), -Vector3::z()),
            &surface,
            &view,
            &map,
            20.0,
            89.0,
            0.0,
        );
        assert_eq!(far_cup_seen(&surface, &seen), 0.0);
        assert!(away.seen_mm2 > 0.0);
        // Beyond the reach: nothing; unlocalized: nothing.
        let (far, _) = inspected_surface(
            &at(Point3::new(0.0, 0.0, 5.0), Vector3::z()),
            &surface,
            &view,
            &map,
            1.0,
            89.0,
            0.0,
        );
        assert_eq!(far.seen_mm2, 0.0);
        let mut lost = at(Point3::new(0.0, 0.0, 0.5), Vector3::z());
        lost.frames[0].localization = None;
        let (none, _) = inspected_surface(&lost, &surface, &view, &map, 20.0, 89.0, 0.0);
        assert_eq!((none.frames_used, none.seen_mm2), (0, 0.0));
        let d = tempfile::tempdir().unwrap();
        write_seen_ply(&d.path().join("seen.ply"), &surface, &seen).unwrap();
        let bytes = std::fs::read(d.path().join("seen.ply")).unwrap();
        assert!(String::from_utf8_lossy(&bytes).contains("property uchar green"));
        assert!(bytes.windows(3).any(|w| w == [40, 170, 70]));
        let back = read_seen_ply(&d.path().join("seen.ply")).unwrap();
        assert_eq!(back.len(), seen.len());
        assert!(back.iter().zip(&seen).all(|(b, s)| b.1 == *s));
    }
}
