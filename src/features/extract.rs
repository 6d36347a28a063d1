//! Features of a set of frames into a COLMAP database, by the configured extractor
//! (`[features] extractor`): COLMAP's SIFT ([`super::sift`]) or XFeat in Rust
//! ([`super::xfeat`]), one camera for all frames of a video, the FOV mask applied; then the
//! same checks of what was written, whoever wrote it.
//!
//! XFeat's features go in as COLMAP keeps SIFT's, so the mapper, the registrator and RAUL's
//! matcher read them alike: keypoints with 2 columns (x, y; COLMAP's pixel convention, pixel
//! centres at +0.5), descriptors as 64 signed bytes (the unit vector × 127, rounded) in the
//! `uint8` blob. COLMAP's own matchers would misread them; RAUL never runs those.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use image::GrayImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::xfeat::{XFeat, XFeatFeatures, DESCRIPTOR_DIM};
use crate::colmap::camera::{Camera, CameraModel};
use crate::colmap::database::{CameraId, Database, Descriptors, Keypoints};
use crate::colmap::runner::Colmap;
use crate::config::{Extractor, FeatureOptions, SiftOptions};
use crate::error::{Error, Result};
use crate::video::FrameSet;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExtractionSummary {
    pub images: usize,
    pub mean_keypoints: f64,
    pub min_keypoints: usize,
    pub max_keypoints: usize,
    pub seconds: f64,
}

/// Where the frames' camera comes from.
#[derive(Debug, Clone, Copy)]
pub enum CameraSource<'a> {
    /// A new camera with these intrinsics; `calibrated` = trust the focal length.
    New {
        camera: &'a Camera,
        calibrated: bool,
    },
    /// A camera already in the database (query frames reuse the reference camera).
    Existing(CameraId),
    /// One new camera guessed from the image size, as COLMAP does (only the keypoints will be
    /// used).
    Any,
}

/// The extractor and its options: `[features]` and `[sift]` of the config.
#[derive(Debug, Clone, Copy)]
pub struct Extraction<'a> {
    pub features: &'a FeatureOptions,
    pub sift: &'a SiftOptions,
}

impl Extraction<'_> {
    pub fn extractor(&self) -> Extractor {
        self.features.extractor
    }

    /// What the progress bar calls the step.
    pub fn label(&self) -> &'static str {
        match self.extractor() {
            Extractor::Sift => "SIFT",
            Extractor::Xfeat => "XFeat",
        }
    }
}

/// Extract features of every frame of `set` (images under `frames_root`) into `database`.
pub fn extract(
    colmap: &Colmap,
    database: &Path,
    frames_root: &Path,
    set: &FrameSet,
    ex: Extraction,
    camera: CameraSource,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<ExtractionSummary> {
    let names: Vec<String> = set.frames.iter().map(|f| set.colmap_name(f)).collect();
    let mask = set
        .has_mask()
        .then(|| frames_root.join(&set.video_id).join("fov_mask.png"));
    extract_images(
        colmap,
        database,
        frames_root,
        &names,
        mask.as_deref(),
        ex,
        camera,
        progress,
    )
}

/// Extract features of the images `names` (relative to `image_root`) into `database`.
#[allow(clippy::too_many_arguments)]
pub fn extract_images(
    colmap: &Colmap,
    database: &Path,
    image_root: &Path,
    names: &[String],
    mask: Option<&Path>,
    ex: Extraction,
    camera: CameraSource,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<ExtractionSummary> {
    let started = std::time::Instant::now();
    match ex.extractor() {
        Extractor::Sift => super::sift::run_extractor(
            colmap, database, image_root, names, mask, ex.sift, camera, progress,
        )?,
        Extractor::Xfeat => extract_xfeat(
            database,
            image_root,
            names,
            mask,
            ex.features,
            camera,
            progress,
        )?,
    }
    check_extracted(database, names, camera, started)
}

/// What every extractor must have left: every image in the database, ids in frame order,
/// keypoints counted.
fn check_extracted(
    database: &Path,
    names: &[String],
    camera: CameraSource,
    started: std::time::Instant,
) -> Result<ExtractionSummary> {
    // feature_extractor returns 0 even when it could not read images: check the artifact.
    let mut db = Database::open(database)?;
    // Ids in frame order, whatever order COLMAP's threads finished in (reproducible runs).
    if names.iter().all(|n| matches!(db.image_id(n), Ok(Some(_)))) {
        db.renumber_images_in_order(names)?;
    }
    if let CameraSource::New {
        calibrated: false, ..
    } = camera
    {
        db.set_prior_focal_length(false)?;
    }
    let mut counts = Vec::with_capacity(names.len());
    let mut missing = Vec::new();
    for n in names {
        match db.image_id(n)? {
            Some(id) => counts.push(db.read_keypoints(id)?.map(|k| k.len()).unwrap_or(0)),
            None => missing.push(n.as_str()),
        }
    }
    if !missing.is_empty() {
        return Err(Error::artifact(
            database,
            format!(
                "feature extraction did not add {} of {} frames (first: {})",
                missing.len(),
                names.len(),
                missing[0]
            ),
        ));
    }
    let sum: usize = counts.iter().sum();
    Ok(ExtractionSummary {
        images: counts.len(),
        mean_keypoints: sum as f64 / counts.len().max(1) as f64,
        min_keypoints: counts.iter().copied().min().unwrap_or(0),
        max_keypoints: counts.iter().copied().max().unwrap_or(0),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// XFeat keypoints this close to the FOV mask's edge (in pixels, a square neighbourhood) are
/// dropped: the network sees 8×8 cells and more, so a keypoint near the edge of the field of
/// view describes the edge, which stays where it is in every frame while the scene moves.
const XFEAT_MASK_MARGIN_PX: u32 = 8;

/// `mask` with every pixel within `r` (a square) of a zero pixel, or of the border, set to 0.
fn erode(mask: &GrayImage, r: u32) -> GrayImage {
    let (w, h) = mask.dimensions();
    let min_run = |get: &dyn Fn(u32) -> u8, n: u32, i: u32| {
        let lo = i.saturating_sub(r);
        let hi = i + r;
        if i < r || hi >= n {
            return 0;
        }
        (lo..=hi).map(get).min().unwrap_or(0)
    };
    let rows = GrayImage::from_fn(w, h, |x, y| {
        image::Luma([min_run(&|xx| mask.get_pixel(xx, y)[0], w, x)])
    });
    GrayImage::from_fn(w, h, |x, y| {
        image::Luma([min_run(&|yy| rows.get_pixel(x, yy)[0], h, y)])
    })
}

/// Frames the network holds at a time (their features are written, then the next part runs).
const XFEAT_CHUNK: usize = 64;

/// XFeat on every image, written like COLMAP writes SIFT (see the module's header).
fn extract_xfeat(
    database: &Path,
    image_root: &Path,
    names: &[String],
    mask: Option<&Path>,
    opts: &FeatureOptions,
    camera: CameraSource,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<()> {
    let weights = super::xfeat::default_weights_path();
    super::models::verify_xfeat_weights(&weights)?;
    let net = XFeat::load(&weights)?;
    let xopts = opts.xfeat();
    let mask: Option<GrayImage> = mask
        .map(|m| {
            image::open(m)
                .map(|i| erode(&i.to_luma8(), XFEAT_MASK_MARGIN_PX))
                .map_err(|e| Error::input(m, format!("unreadable mask: {e}")))
        })
        .transpose()?;
    let load = |name: &String| {
        let p = image_root.join(name);
        image::open(&p)
            .map(|i| i.to_rgb8())
            .map_err(|e| Error::input(&p, format!("unreadable frame: {e}")))
    };
    let db = Database::open(database)?;
    let camera_id = match camera {
        CameraSource::Existing(id) => id,
        CameraSource::New { camera, calibrated } => db.add_camera(camera, calibrated)?,
        CameraSource::Any => {
            let Some(first) = names.first() else {
                return Ok(());
            };
            let img = load(first)?;
            let (w, h) = (img.width(), img.height());
            let f = 1.2 * f64::from(w.max(h));
            let guess = Camera::new(
                CameraModel::SimpleRadial,
                w,
                h,
                vec![f, f64::from(w) / 2.0, f64::from(h) / 2.0, 0.0],
            );
            db.add_camera(&guess, false)?
        }
    };
    let total = names.len() as u64;
    let done = AtomicU64::new(0);
    let progress = std::sync::Mutex::new(progress);
    for part in names.chunks(XFEAT_CHUNK) {
        let features: Vec<XFeatFeatures> = part
            .par_iter()
            .map(|name| {
                let img = load(name)?;
                if let Some(m) = &mask {
                    if m.dimensions() != img.dimensions() {
                        return Err(Error::input(
                            image_root.join(name),
                            format!(
                                "frame is {}x{}, its FOV mask {}x{}",
                                img.width(),
                                img.height(),
                                m.width(),
                                m.height()
                            ),
                        ));
                    }
                }
                let f = net.detect_and_compute(&img, &xopts, mask.as_ref())?;
                let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                if let Ok(mut p) = progress.lock() {
                    (*p)(d, total);
                }
                Ok(f)
            })
            .collect::<Result<_>>()?;
        let mut db = Database::open(database)?;
        db.transaction(|db| {
            for (name, f) in part.iter().zip(&features) {
                let id = db.add_image(name, camera_id)?;
                db.write_keypoints(id, &colmap_keypoints(f))?;
                db.write_descriptors(id, &signed_bytes(f))?;
            }
            Ok(())
        })?;
    }
    Ok(())
}

/// XFeat's keypoints in COLMAP's convention (pixel centres at +0.5): the package scales the
/// resized grid's pixel centres (integers) by the resize factor `r`; the centre of resized
/// pixel `i` is at `(i + 0.5)·r` in input pixels, so `x + r/2` (`x + 0.5` at `r = 1`).
fn colmap_keypoints(f: &XFeatFeatures) -> Keypoints {
    let (rw, rh) = f.resize;
    Keypoints::from_xy(
        f.keypoints
            .iter()
            .map(|&(x, y)| (x + 0.5 * rw, y + 0.5 * rh)),
    )
}

/// XFeat's unit descriptors as 64 signed bytes each (× 127, rounded), in COLMAP's blob.
fn signed_bytes(f: &XFeatFeatures) -> Descriptors {
    Descriptors {
        dim: DESCRIPTOR_DIM,
        data: f
            .descriptors
            .iter()
            .map(|&v| (v * 127.0).round().clamp(-127.0, 127.0) as i8 as u8)
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erosion_keeps_pixels_r_away_from_zeros_and_borders() {
        let mut m = GrayImage::from_pixel(20, 20, image::Luma([255]));
        m.put_pixel(10, 10, image::Luma([0]));
        let e = erode(&m, 2);
        assert_eq!(e.get_pixel(12, 12)[0], 0);
        assert_eq!(e.get_pixel(13, 10)[0], 255);
        assert_eq!(e.get_pixel(1, 5)[0], 0);
        assert_eq!(e.get_pixel(2, 5)[0], 255);
        assert_eq!(e.get_pixel(17, 5)[0], 255);
        assert_eq!(e.get_pixel(18, 5)[0], 0);
    }

    #[test]
    fn descriptors_go_in_as_signed_bytes_and_keypoints_shift_to_colmap_pixels() {
        let mut f = XFeatFeatures {
            keypoints: vec![(0.0, 3.0)],
            scores: vec![0.5],
            descriptors: vec![0.0; DESCRIPTOR_DIM],
            resize: (1.0, 1.0),
        };
        f.descriptors[0] = 1.0;
        f.descriptors[1] = -0.5;
        let d = signed_bytes(&f);
        assert_eq!(d.dim, 64);
        assert_eq!(d.data[0] as i8, 127);
        assert_eq!(d.data[1] as i8, -64);
        assert_eq!(colmap_keypoints(&f).xy(0), (0.5, 3.5));
    }
}
