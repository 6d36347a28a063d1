//! SIFT keypoints and descriptors by COLMAP's `feature_extractor` (CPU), one camera for all
//! frames of a video, the FOV mask applied.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::atomic::{temp_path_for, write_atomic};
use crate::colmap::camera::Camera;
use crate::colmap::database::{CameraId, Database};
use crate::colmap::runner::{Colmap, ColmapCommand, ColmapProgress};
use crate::config::SiftOptions;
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
    /// One new camera guessed by COLMAP (only the keypoints will be used).
    Any,
}

/// The `SiftExtraction.*` options COLMAP gets.
pub fn sift_args(cmd: ColmapCommand, s: &SiftOptions) -> ColmapCommand {
    cmd.opt(
        "SiftExtraction.peak_threshold",
        s.peak_threshold.to_string(),
    )
    .opt(
        "SiftExtraction.edge_threshold",
        s.edge_threshold.to_string(),
    )
    .opt(
        "SiftExtraction.max_num_features",
        s.max_num_features.to_string(),
    )
    .opt("SiftExtraction.first_octave", s.first_octave.to_string())
    .opt("SiftExtraction.num_octaves", s.num_octaves.to_string())
    .opt("SiftExtraction.upright", (s.upright as u8).to_string())
    .opt(
        "SiftExtraction.estimate_affine_shape",
        (s.estimate_affine_shape as u8).to_string(),
    )
    .opt(
        "SiftExtraction.domain_size_pooling",
        (s.domain_size_pooling as u8).to_string(),
    )
    .opt("SiftExtraction.num_threads", s.num_threads.to_string())
}

/// Extract features of every frame of `set` (images under `frames_root`) into `database`.
pub fn extract(
    colmap: &Colmap,
    database: &Path,
    frames_root: &Path,
    set: &FrameSet,
    sift: &SiftOptions,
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
        sift,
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
    sift: &SiftOptions,
    camera: CameraSource,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<ExtractionSummary> {
    let started = std::time::Instant::now();
    let list = temp_path_for(&database.with_file_name("image_list.txt"));
    write_atomic(&list, (names.join("\n") + "\n").as_bytes())?;

    let mut cmd = ColmapCommand::new("feature_extractor")
        .path("database_path", database)
        .path("image_path", image_root)
        .path("image_list_path", &list)
        .opt("ImageReader.single_camera", "1");
    match camera {
        CameraSource::New { camera, .. } => {
            cmd = cmd
                .opt("ImageReader.camera_model", camera.model.name())
                .opt("ImageReader.camera_params", camera.params_csv());
        }
        CameraSource::Existing(id) => {
            cmd = cmd.opt("ImageReader.existing_camera_id", id.to_string())
        }
        CameraSource::Any => {}
    }
    if let Some(mask) = mask {
        cmd = cmd.path("ImageReader.camera_mask_path", mask);
    }
    cmd = sift_args(cmd, sift);
    let total = names.len() as u64;
    colmap.run(&cmd, &mut |p| {
        if let ColmapProgress::ProcessedFile { done, .. } = p {
            progress(done, total)
        }
    })?;
    let _ = std::fs::remove_file(&list);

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
                "colmap feature_extractor did not add {} of {} frames (first: {})",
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
