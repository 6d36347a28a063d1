//! Rotated copies of a frame (paper Stage 2): a frame seen upside down (the scope rolled) is
//! described again on a rotated copy, and the copy's keypoints are mapped back into the
//! original frame's coordinates so they can be appended to it.
//!
//! Coordinates are COLMAP's continuous pixel convention (upper-left pixel centre at (0.5, 0.5),
//! image edges at 0 and W). Rotating an image by a multiple of 90° clockwise maps the image
//! rectangle onto itself (180°) or its transpose (90°, 270°) exactly.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::colmap::database::Keypoints;

/// A clockwise rotation by a multiple of 90°.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Rotation {
    Cw90,
    Cw180,
    Cw270,
}

impl Rotation {
    pub fn from_degrees(deg: u32) -> Option<Rotation> {
        match deg % 360 {
            90 => Some(Rotation::Cw90),
            180 => Some(Rotation::Cw180),
            270 => Some(Rotation::Cw270),
            _ => None,
        }
    }

    pub fn degrees(self) -> u32 {
        match self {
            Rotation::Cw90 => 90,
            Rotation::Cw180 => 180,
            Rotation::Cw270 => 270,
        }
    }

    /// Size of the rotated image.
    pub fn rotated_size(self, w: u32, h: u32) -> (u32, u32) {
        match self {
            Rotation::Cw180 => (w, h),
            _ => (h, w),
        }
    }

    pub fn apply(self, img: &RgbImage) -> RgbImage {
        match self {
            Rotation::Cw90 => image::imageops::rotate90(img),
            Rotation::Cw180 => image::imageops::rotate180(img),
            Rotation::Cw270 => image::imageops::rotate270(img),
        }
    }

    pub fn apply_gray(self, img: &image::GrayImage) -> image::GrayImage {
        match self {
            Rotation::Cw90 => image::imageops::rotate90(img),
            Rotation::Cw180 => image::imageops::rotate180(img),
            Rotation::Cw270 => image::imageops::rotate270(img),
        }
    }

    /// A point of the original image (size w x h) in the rotated image.
    pub fn forward(self, w: f64, h: f64, x: f64, y: f64) -> (f64, f64) {
        match self {
            // image::rotate90 (clockwise): pixel (x, y) goes to (h - 1 - y, x); continuous: (h - y, x).
            Rotation::Cw90 => (h - y, x),
            Rotation::Cw180 => (w - x, h - y),
            Rotation::Cw270 => (y, w - x),
        }
    }

    /// A point of the rotated image back in the original image (size w x h).
    pub fn backward(self, w: f64, h: f64, xr: f64, yr: f64) -> (f64, f64) {
        match self {
            Rotation::Cw90 => (yr, h - xr),
            Rotation::Cw180 => (w - xr, h - yr),
            Rotation::Cw270 => (w - yr, xr),
        }
    }

    /// The linear part of `backward` (rotated → original), row-major 2x2.
    fn backward_linear(self) -> [[f64; 2]; 2] {
        match self {
            Rotation::Cw90 => [[0.0, 1.0], [-1.0, 0.0]],
            Rotation::Cw180 => [[-1.0, 0.0], [0.0, -1.0]],
            Rotation::Cw270 => [[0.0, -1.0], [1.0, 0.0]],
        }
    }

    /// Map keypoints detected on the rotated copy into the original frame (size w x h):
    /// positions by `backward`, affine shapes (6 columns) by the rotation's linear part,
    /// orientations (4 columns) by the rotation angle.
    pub fn keypoints_to_original(self, rotated: &Keypoints, w: u32, h: u32) -> Keypoints {
        let (w, h) = (f64::from(w), f64::from(h));
        let r = self.backward_linear();
        let cols = rotated.cols();
        let mut data = Vec::with_capacity(rotated.len() * cols);
        for i in 0..rotated.len() {
            let row = rotated.row(i);
            let (x, y) = self.backward(w, h, f64::from(row[0]), f64::from(row[1]));
            data.push(x as f32);
            data.push(y as f32);
            match cols {
                4 => {
                    data.push(row[2]);
                    // In image coordinates (y down) a clockwise rotation of the image turns
                    // orientations by +angle; going back subtracts it.
                    let a = f64::from(row[3]) - f64::from(self.degrees()).to_radians();
                    data.push(a.rem_euclid(std::f64::consts::TAU) as f32);
                }
                6 => {
                    let a = [
                        [f64::from(row[2]), f64::from(row[3])],
                        [f64::from(row[4]), f64::from(row[5])],
                    ];
                    for rr in &r {
                        data.push((rr[0] * a[0][0] + rr[1] * a[1][0]) as f32);
                        data.push((rr[0] * a[0][1] + rr[1] * a[1][1]) as f32);
                    }
                }
                _ => {}
            }
        }
        Keypoints::new(cols, data).expect("same column count")
    }
}

/// Write a scratch copy (read back once by COLMAP) as PNG at the fastest compression: the
/// pixels are the same, the file larger, and writing it several times quicker than at the
/// default level.
pub fn save_png_fast(img: &RgbImage, path: &std::path::Path) -> image::ImageResult<()> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let encoder = PngEncoder::new_with_quality(file, CompressionType::Fast, FilterType::Adaptive);
    img.write_with_encoder(encoder)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_and_backward_are_inverse() {
        for r in [Rotation::Cw90, Rotation::Cw180, Rotation::Cw270] {
            let (w, h) = (192.0, 160.0);
            for &(x, y) in &[(0.5, 0.5), (10.25, 100.75), (191.5, 159.5), (96.0, 80.0)] {
                let (xr, yr) = r.forward(w, h, x, y);
                assert_eq!(r.backward(w, h, xr, yr), (x, y), "{r:?}");
            }
        }
    }

    #[test]
    fn point_mapping_matches_the_rotated_pixels() {
        // A single lit pixel must land where `forward` says, for every rotation.
        let (w, h) = (7u32, 5u32);
        let mut img = RgbImage::new(w, h);
        img.put_pixel(2, 1, image::Rgb([255, 0, 0]));
        for r in [Rotation::Cw90, Rotation::Cw180, Rotation::Cw270] {
            let rot = r.apply(&img);
            assert_eq!(rot.dimensions(), r.rotated_size(w, h));
            let (xr, yr) = r.forward(f64::from(w), f64::from(h), 2.5, 1.5);
            assert_eq!(
                rot.get_pixel((xr - 0.5) as u32, (yr - 0.5) as u32).0[0],
                255,
                "{r:?}"
            );
        }
    }

    #[test]
    fn a_fast_png_reads_back_the_same_pixels() {
        let img = RgbImage::from_fn(37, 23, |x, y| {
            image::Rgb([(x * 7) as u8, (y * 11) as u8, (x ^ y) as u8])
        });
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        save_png_fast(&img, &p).unwrap();
        assert_eq!(image::open(&p).unwrap().to_rgb8(), img);
    }

    #[test]
    fn keypoints_map_back_exactly_for_180() {
        // 180°: x' = W - x, y' = H - y; affine shape negated (orientation + π).
        let rotated = Keypoints::new(
            6,
            vec![
                10.5, 20.25, 2.0, 0.5, -0.5, 2.0, 191.0, 0.75, 1.0, 0.0, 0.0, 1.0,
            ],
        )
        .unwrap();
        let back = Rotation::Cw180.keypoints_to_original(&rotated, 192, 160);
        assert_eq!(back.row(0), &[181.5, 139.75, -2.0, -0.5, 0.5, -2.0]);
        assert_eq!(back.row(1), &[1.0, 159.25, -1.0, -0.0, -0.0, -1.0]);
        // Applying it twice gives the original keypoints back.
        let twice = Rotation::Cw180.keypoints_to_original(&back, 192, 160);
        assert_eq!(twice, rotated);
    }

    #[test]
    fn keypoints_round_trip_for_90_and_270() {
        let k = Keypoints::new(6, vec![3.5, 40.5, 1.5, 0.25, -0.25, 1.5]).unwrap();
        let (w, h) = (64u32, 48u32);
        // Rotating by 90 and mapping back with 270 (a copy of a copy) returns the start.
        let in90 = Rotation::Cw270.keypoints_to_original(&k, h, w);
        let back = Rotation::Cw90.keypoints_to_original(&in90, w, h);
        for (a, b) in back.row(0).iter().zip(k.row(0)) {
            assert!((a - b).abs() < 1e-6, "{:?} vs {:?}", back.row(0), k.row(0));
        }
    }
}
