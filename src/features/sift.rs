//! SIFT keypoints and descriptors by COLMAP's `feature_extractor` (CPU), one camera for all
//! frames of a video, the FOV mask applied. [`super::extract`] calls it and checks its work.

use std::path::Path;

use super::extract::CameraSource;
use crate::atomic::{temp_path_for, write_atomic};
use crate::colmap::runner::{Colmap, ColmapCommand, ColmapProgress};
use crate::config::SiftOptions;
use crate::error::Result;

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

/// COLMAP's `feature_extractor` on the images `names` (relative to `image_root`), into
/// `database` (the checks of what it wrote are [`super::extract`]'s).
#[allow(clippy::too_many_arguments)]
pub(super) fn run_extractor(
    colmap: &Colmap,
    database: &Path,
    image_root: &Path,
    names: &[String],
    mask: Option<&Path>,
    sift: &SiftOptions,
    camera: CameraSource,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<()> {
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
    Ok(())
}
