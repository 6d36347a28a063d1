//! COLMAP camera models: ids, names, parameter layouts, projection.
//!
//! Pixel convention is COLMAP's: continuous image coordinates with the upper-left pixel's
//! centre at (0.5, 0.5), so a principal point of (W/2, H/2) is the image centre.

use nalgebra::{Point2, Vector3};
use serde::{Deserialize, Serialize};

/// Camera models of COLMAP 3.8 (`src/base/camera_models.h`), with their numeric ids.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum CameraModel {
    SimplePinhole,
    Pinhole,
    SimpleRadial,
    Radial,
    Opencv,
    OpencvFisheye,
    FullOpencv,
    Fov,
    SimpleRadialFisheye,
    RadialFisheye,
    ThinPrismFisheye,
}

impl CameraModel {
    pub const ALL: [CameraModel; 11] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::Opencv,
        CameraModel::OpencvFisheye,
        CameraModel::FullOpencv,
        CameraModel::Fov,
        CameraModel::SimpleRadialFisheye,
        CameraModel::RadialFisheye,
        CameraModel::ThinPrismFisheye,
    ];

    pub fn id(self) -> i32 {
        Self::ALL.iter().position(|m| *m == self).unwrap() as i32
    }

    pub fn from_id(id: i32) -> Option<Self> {
        usize::try_from(id)
            .ok()
            .and_then(|i| Self::ALL.get(i).copied())
    }

    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::Opencv => "OPENCV",
            CameraModel::OpencvFisheye => "OPENCV_FISHEYE",
            CameraModel::FullOpencv => "FULL_OPENCV",
            CameraModel::Fov => "FOV",
            CameraModel::SimpleRadialFisheye => "SIMPLE_RADIAL_FISHEYE",
            CameraModel::RadialFisheye => "RADIAL_FISHEYE",
            CameraModel::ThinPrismFisheye => "THIN_PRISM_FISHEYE",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|m| m.name() == name)
    }

    /// Parameter names in COLMAP's order.
    pub fn param_names(self) -> &'static [&'static str] {
        match self {
            CameraModel::SimplePinhole => &["f", "cx", "cy"],
            CameraModel::Pinhole => &["fx", "fy", "cx", "cy"],
            CameraModel::SimpleRadial => &["f", "cx", "cy", "k"],
            CameraModel::Radial => &["f", "cx", "cy", "k1", "k2"],
            CameraModel::Opencv => &["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"],
            CameraModel::OpencvFisheye => &["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"],
            CameraModel::FullOpencv => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
            ],
            CameraModel::Fov => &["fx", "fy", "cx", "cy", "omega"],
            CameraModel::SimpleRadialFisheye => &["f", "cx", "cy", "k"],
            CameraModel::RadialFisheye => &["f", "cx", "cy", "k1", "k2"],
            CameraModel::ThinPrismFisheye => &[
                "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1",
            ],
        }
    }

    pub fn num_params(self) -> usize {
        self.param_names().len()
    }

    /// Models with a single focal length `f` (params: f, cx, cy, ...).
    fn single_focal(self) -> bool {
        matches!(
            self,
            CameraModel::SimplePinhole
                | CameraModel::SimpleRadial
                | CameraModel::Radial
                | CameraModel::SimpleRadialFisheye
                | CameraModel::RadialFisheye
        )
    }

    pub fn all_names() -> String {
        Self::ALL
            .iter()
            .map(|m| m.name())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// A COLMAP camera: model, size in pixels, parameters in the model's order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub model: CameraModel,
    pub width: u32,
    pub height: u32,
    pub params: Vec<f64>,
}

impl Camera {
    pub fn new(model: CameraModel, width: u32, height: u32, params: Vec<f64>) -> Self {
        Camera {
            model,
            width,
            height,
            params,
        }
    }

    /// `(fx, fy, cx, cy)`.
    pub fn pinhole(&self) -> (f64, f64, f64, f64) {
        let p = &self.params;
        if self.model.single_focal() {
            (p[0], p[0], p[1], p[2])
        } else {
            (p[0], p[1], p[2], p[3])
        }
    }

    /// Extra (distortion) parameters after the focal lengths and principal point.
    pub fn extra_params(&self) -> &[f64] {
        if self.model.single_focal() {
            &self.params[3..]
        } else {
            &self.params[4..]
        }
    }

    /// `params` as COLMAP's `--ImageReader.camera_params` wants them.
    pub fn params_csv(&self) -> String {
        self.params
            .iter()
            .map(|p| format!("{p}"))
            .collect::<Vec<_>>()
            .join(",")
    }

    /// The camera of frames that were first cropped to `(x0, y0, width, height)` and then
    /// resized to `new_width` x `new_height`. Distortion coefficients act on normalised
    /// coordinates and stay as they are.
    pub fn cropped_and_resized(
        &self,
        crop: Option<(u32, u32, u32, u32)>,
        new_width: u32,
        new_height: u32,
    ) -> Camera {
        let (x0, y0, w, h) = crop.unwrap_or((0, 0, self.width, self.height));
        let sx = f64::from(new_width) / f64::from(w);
        let sy = f64::from(new_height) / f64::from(h);
        let mut params = self.params.clone();
        if self.model.single_focal() {
            // One focal length: the resize must be isotropic to stay exact; use the mean.
            params[0] *= 0.5 * (sx + sy);
            params[1] = (params[1] - f64::from(x0)) * sx;
            params[2] = (params[2] - f64::from(y0)) * sy;
        } else {
            params[0] *= sx;
            params[1] *= sy;
            params[2] = (params[2] - f64::from(x0)) * sx;
            params[3] = (params[3] - f64::from(y0)) * sy;
        }
        Camera {
            model: self.model,
            width: new_width,
            height: new_height,
            params,
        }
    }

    /// Project a point in camera coordinates (z forward) to pixels; `None` behind the camera
    /// or for models whose distortion is not implemented here.
    #[inline]
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Point2<f64>> {
        if p_cam.z <= 0.0 {
            return None;
        }
        let (u, v) = (p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        let (ud, vd) = self.distort(u, v)?;
        let (fx, fy, cx, cy) = self.pinhole();
        Some(Point2::new(fx * ud + cx, fy * vd + cy))
    }

    /// Apply lens distortion to normalised coordinates, as COLMAP's `Distortion` does.
    #[inline]
    pub fn distort(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let e = self.extra_params();
        let r2 = u * u + v * v;
        Some(match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => (u, v),
            CameraModel::SimpleRadial => {
                let radial = 1.0 + e[0] * r2;
                (u * radial, v * radial)
            }
            CameraModel::Radial => {
                let radial = 1.0 + e[0] * r2 + e[1] * r2 * r2;
                (u * radial, v * radial)
            }
            CameraModel::Opencv => {
                let (k1, k2, p1, p2) = (e[0], e[1], e[2], e[3]);
                let radial = 1.0 + k1 * r2 + k2 * r2 * r2;
                let uv = u * v;
                (
                    u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * u * u),
                    v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * v * v),
                )
            }
            _ => return None,
        })
    }

    /// Invert `distort` by fixed-point iteration (fine for the moderate distortion of
    /// endoscope calibrations).
    pub fn undistort(&self, ud: f64, vd: f64) -> Option<(f64, f64)> {
        let (mut u, mut v) = (ud, vd);
        for _ in 0..100 {
            let (du, dv) = self.distort(u, v)?;
            let (eu, ev) = (du - ud, dv - vd);
            u -= eu;
            v -= ev;
            if eu.abs() < 1e-14 && ev.abs() < 1e-14 {
                break;
            }
        }
        Some((u, v))
    }

    /// The viewing ray (unit, camera coordinates) through a pixel.
    #[inline]
    pub fn ray(&self, pixel: &Point2<f64>) -> Option<Vector3<f64>> {
        let (fx, fy, cx, cy) = self.pinhole();
        let (u, v) = self.undistort((pixel.x - cx) / fx, (pixel.y - cy) / fy)?;
        Some(Vector3::new(u, v, 1.0).normalize())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ids_and_names_round_trip() {
        for m in CameraModel::ALL {
            assert_eq!(CameraModel::from_id(m.id()), Some(m));
            assert_eq!(CameraModel::from_name(m.name()), Some(m));
        }
        assert_eq!(CameraModel::Opencv.id(), 4);
        assert_eq!(CameraModel::ThinPrismFisheye.id(), 10);
        assert_eq!(CameraModel::from_id(11), None);
        assert_eq!(CameraModel::from_name("opencv"), None);
    }

    #[test]
    fn project_and_ray_are_inverse() {
        let cam = Camera::new(
            CameraModel::Opencv,
            200,
            200,
            vec![150.0, 151.0, 100.0, 99.5, -0.2, 0.05, 0.001, -0.002],
        );
        let p = Vector3::new(0.3, -0.2, 1.7);
        let px = cam.project(&p).unwrap();
        let ray = cam.ray(&px).unwrap();
        assert_relative_eq!(ray, p.normalize(), epsilon = 1e-10);
    }

    #[test]
    fn crop_and_resize_moves_the_principal_point() {
        let cam = Camera::new(
            CameraModel::Pinhole,
            400,
            300,
            vec![300.0, 300.0, 200.0, 150.0],
        );
        let c = cam.cropped_and_resized(Some((50, 0, 300, 300)), 150, 150);
        assert_eq!(c.params, vec![150.0, 150.0, 75.0, 75.0]);
        // A point projects to the same place before and after, mapped by the same transform.
        let p = Vector3::new(0.1, 0.05, 1.0);
        let a = cam.project(&p).unwrap();
        let b = c.project(&p).unwrap();
        assert_relative_eq!((a.x - 50.0) * 0.5, b.x, epsilon = 1e-12);
        assert_relative_eq!(a.y * 0.5, b.y, epsilon = 1e-12);
    }
}
