//! Poses with their direction in the type. COLMAP stores world-to-camera
//! (`X_cam = R X_world + t`); trajectories want camera-to-world. Mixing them up is a compile
//! error, not a wrong trajectory.

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Maps world points into the camera frame (z forward, x right, y down).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorldToCamera(pub Isometry3<f64>);

/// Maps camera-frame points into the world; its translation is the camera centre.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraToWorld(pub Isometry3<f64>);

impl WorldToCamera {
    /// From COLMAP's `qvec` (w, x, y, z) and `tvec`. The quaternion is normalised.
    pub fn from_colmap(qvec: [f64; 4], tvec: [f64; 3]) -> Self {
        let q =
            UnitQuaternion::from_quaternion(Quaternion::new(qvec[0], qvec[1], qvec[2], qvec[3]));
        WorldToCamera(Isometry3::from_parts(
            Translation3::new(tvec[0], tvec[1], tvec[2]),
            q,
        ))
    }

    /// COLMAP's `qvec` (w, x, y, z) and `tvec`.
    pub fn to_colmap(&self) -> ([f64; 4], [f64; 3]) {
        let q = self.0.rotation.quaternion();
        let t = self.0.translation.vector;
        ([q.w, q.i, q.j, q.k], [t.x, t.y, t.z])
    }

    pub fn inverse(&self) -> CameraToWorld {
        CameraToWorld(self.0.inverse())
    }

    pub fn center(&self) -> Point3<f64> {
        self.inverse().center()
    }

    pub fn to_camera(&self, p_world: &Point3<f64>) -> Point3<f64> {
        self.0.transform_point(p_world)
    }
}

impl CameraToWorld {
    pub fn from_center_rotation(center: Point3<f64>, camera_to_world: UnitQuaternion<f64>) -> Self {
        CameraToWorld(Isometry3::from_parts(center.coords.into(), camera_to_world))
    }

    pub fn inverse(&self) -> WorldToCamera {
        WorldToCamera(self.0.inverse())
    }

    pub fn center(&self) -> Point3<f64> {
        Point3::from(self.0.translation.vector)
    }

    /// The optical axis (camera +z) in world coordinates.
    pub fn viewing_direction(&self) -> Vector3<f64> {
        self.0.rotation * Vector3::z()
    }

    pub fn rotation(&self) -> UnitQuaternion<f64> {
        self.0.rotation
    }
}

/// The 5-DOF convention (an EM sensor measures only its axis): the shortest-arc rotation
/// from z to `axis`.
pub fn rotation_from_axis(axis: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), axis).unwrap_or_else(|| {
        // Axis opposite to z: any half turn about a perpendicular.
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(Vector3::x()), std::f64::consts::PI)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn colmap_round_trip_and_center() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let c = Point3::new(1.0, 2.0, 3.0);
        let c2w = CameraToWorld::from_center_rotation(c, q);
        let w2c = c2w.inverse();
        let (qv, tv) = w2c.to_colmap();
        let back = WorldToCamera::from_colmap(qv, tv);
        assert_relative_eq!(back.center(), c, epsilon = 1e-12);
        // The centre maps to the camera origin; COLMAP's center = -R^T t.
        assert_relative_eq!(back.to_camera(&c), Point3::origin(), epsilon = 1e-12);
        let r = back.0.rotation.to_rotation_matrix();
        let t = Vector3::from(tv);
        assert_relative_eq!(-(r.transpose() * t), c.coords, epsilon = 1e-12);
    }
}
