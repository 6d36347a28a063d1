//! Stage "frames": a video's frames, timestamps and FOV mask in `frames/<video-id>/`.

use serde::Serialize;

use crate::config::PhantomConfig;
use crate::error::Result;
use crate::video::{extract_frames, image_folder, ExtractRequest, FrameSet};
use crate::workspace::Workspace;

/// What happened to a stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Computed,
    UpToDate,
}

/// Extract (or reuse) the frames of `video_id`.
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    video_id: &str,
    force: bool,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<(FrameSet, Outcome)> {
    let source = config.video_source(video_id)?;
    let camera = config.camera()?;
    let folder = image_folder(&source.video);
    // An image folder is taken whole, at the rate it was recorded at, unless [video] fps says.
    let mut options = config.video.clone();
    if let (Some(_), Some(image_fps), false) = (&folder, source.image_fps, options.fps_given) {
        options.fps = image_fps;
    }
    let req = ExtractRequest {
        video_id,
        source: &source,
        camera: &camera,
        options: &options,
        fov: &config.camera.fov,
    };
    let out_dir = ws.frames_dir(video_id);
    let input = folder
        .as_ref()
        .map(|(dir, _)| dir.clone())
        .unwrap_or_else(|| source.video.clone());
    // A mask file is an input like the video: editing it redoes the frames.
    let mut inputs: Vec<&std::path::Path> = vec![&input];
    if let Some(f) = &config.camera.fov.file {
        inputs.push(f);
    }
    // The second element: the extraction's version (2: each frame keeps the time the video
    // shows it, not the fps filter's grid stamp).
    let stage = ws.stage(&format!("frames/{video_id}"), &inputs, &(&req, 2))?;
    if !force && stage.is_done() {
        if let Ok(set) = FrameSet::load(&out_dir) {
            tracing::info!(video = video_id, "frames are up to date");
            return Ok((set, Outcome::UpToDate));
        }
    }
    stage.invalidate()?;
    tracing::info!(video = video_id, source = %source.video.display(), "extracting frames");
    let set = extract_frames(&req, &out_dir, progress)?;
    if let (Some(n), Some(image_fps)) = (set.source_images, source.image_fps) {
        if set.frames.len() < n {
            tracing::info!(
                video = video_id,
                "took {} of {n} images (recorded at {image_fps} fps, extracted at [video] fps = {})",
                set.frames.len(),
                set.fps
            );
        }
    }
    if !set.left_out.is_empty() {
        tracing::info!(
            video = video_id,
            "left out {} file(s) that are not frames of this video: {}",
            set.left_out.len(),
            set.left_out.join(", ")
        );
    }
    stage.finish(&[&out_dir])?;
    Ok((set, Outcome::Computed))
}
