//! Similarity transforms (scale, rotation, translation) and Umeyama's closed-form estimate.

use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::pose::CameraToWorld;

/// `y = scale * R x + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Sim3 {
    pub fn identity() -> Self {
        Sim3 {
            scale: 1.0,
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.scale * (self.rotation * p.coords) + self.translation)
    }

    /// A camera pose moved by this similarity: centre transformed, orientation rotated.
    pub fn apply_pose(&self, pose: &CameraToWorld) -> CameraToWorld {
        CameraToWorld::from_center_rotation(
            self.apply(&pose.center()),
            self.rotation * pose.rotation(),
        )
    }

    pub fn inverse(&self) -> Sim3 {
        let rotation = self.rotation.inverse();
        let scale = 1.0 / self.scale;
        Sim3 {
            scale,
            rotation,
            translation: -(scale * (rotation * self.translation)),
        }
    }

    /// `self ∘ other` (apply `other` first).
    pub fn compose(&self, other: &Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * other.scale,
            rotation: self.rotation * other.rotation,
            translation: self.scale * (self.rotation * other.translation) + self.translation,
        }
    }

    /// Row-major 4x4 matrix.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let r = self.rotation.to_rotation_matrix();
        let mut m = [[0.0; 4]; 4];
        for (i, row) in m.iter_mut().take(3).enumerate() {
            for (j, v) in row.iter_mut().take(3).enumerate() {
                *v = self.scale * r[(i, j)];
            }
            row[3] = self.translation[i];
        }
        m[3][3] = 1.0;
        m
    }
}

/// Umeyama (1991): the similarity (or, with `with_scale = false`, rigid motion) minimising
/// `Σ ‖dst_i − (s R src_i + t)‖²`. `None` for fewer than 3 pairs or a degenerate source.
pub fn umeyama(src: &[Point3<f64>], dst: &[Point3<f64>], with_scale: bool) -> Option<Sim3> {
    let n = src.len();
    if n < 3 || n != dst.len() {
        return None;
    }
    let nf = n as f64;
    let mean = |pts: &[Point3<f64>]| pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / nf;
    let (ms, md) = (mean(src), mean(dst));
    let mut cov = Matrix3::zeros();
    let mut var_src = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (a, b) = (s.coords - ms, d.coords - md);
        cov += b * a.transpose();
        var_src += a.norm_squared();
    }
    cov /= nf;
    var_src /= nf;
    if var_src <= f64::EPSILON {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u.determinant() * v_t.determinant()) < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    let scale = if with_scale {
        (svd.singular_values.component_mul(&d.diagonal())).sum() / var_src
    } else {
        1.0
    };
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = md - scale * (rotation * ms);
    Some(Sim3 {
        scale,
        rotation,
        translation,
    })
}

/// Root mean square of `‖dst_i − T src_i‖`.
pub fn alignment_rmse(t: &Sim3, src: &[Point3<f64>], dst: &[Point3<f64>]) -> f64 {
    let sum: f64 = src
        .iter()
        .zip(dst)
        .map(|(s, d)| (t.apply(s) - d).norm_squared())
        .sum();
    (sum / src.len().max(1) as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};

    #[test]
    fn recovers_a_known_similarity() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let truth = Sim3 {
            scale: 2.5,
            rotation: UnitQuaternion::from_euler_angles(0.4, -1.2, 2.0),
            translation: Vector3::new(3.0, -1.0, 10.0),
        };
        let src: Vec<Point3<f64>> = (0..20)
            .map(|_| {
                Point3::new(
                    rng.gen_range(-5.0..5.0),
                    rng.gen_range(-5.0..5.0),
                    rng.gen_range(-5.0..5.0),
                )
            })
            .collect();
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let est = umeyama(&src, &dst, true).unwrap();
        assert_relative_eq!(est.scale, truth.scale, epsilon = 1e-9);
        assert_relative_eq!(est.translation, truth.translation, epsilon = 1e-9);
        assert!(est.rotation.angle_to(&truth.rotation) < 1e-9);
        assert!(alignment_rmse(&est, &src, &dst) < 1e-9);
        // Inverse and composition.
        let id = est.inverse().compose(&est);
        assert_relative_eq!(id.apply(&src[0]), src[0], epsilon = 1e-9);
        // Rigid variant keeps scale 1.
        assert_eq!(umeyama(&src, &dst, false).unwrap().scale, 1.0);
    }

    #[test]
    fn degenerate_input_gives_none() {
        let p = Point3::new(1.0, 1.0, 1.0);
        assert!(umeyama(&[p, p, p], &[p, p, p], true).is_none());
        assert!(umeyama(&[p, p], &[p, p], true).is_none());
    }
}
