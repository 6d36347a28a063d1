//! Stage "frames": a video's frames, timestamps and FOV mask in `frames/<video-id>/`.

use serde::Serialize;

use crate::config::PhantomConfig;
use crate::error::Result;
use crate::video::{extract_frames, ExtractRequest, FrameSet};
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
    let req = ExtractRequest {
        video_id,
        source: &source,
        camera: &camera,
        options: &config.video,
        fov: &config.camera.fov,
    };
    let out_dir = ws.frames_dir(video_id);
    let stage = ws.stage(&format!("frames/{video_id}"), &[&source.video], &req)?;
    if !force && stage.is_done() {
        if let Ok(set) = FrameSet::load(&out_dir) {
            tracing::info!(video = video_id, "frames are up to date");
            return Ok((set, Outcome::UpToDate));
        }
    }
    stage.invalidate()?;
    tracing::info!(video = video_id, source = %source.video.display(), "extracting frames");
    let set = extract_frames(&req, &out_dir, progress)?;
    stage.finish(&[&out_dir])?;
    Ok((set, Outcome::Computed))
}
