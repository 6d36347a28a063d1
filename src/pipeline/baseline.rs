//! The plain-SfM baseline (paper Table I, "SfM pipeline"): the reference pipeline run on a
//! query video alone, keeping the largest model. Frames outside it are not localized. Its
//! trajectory (`queries/<id>/baseline/trajectory.csv`) is in the baseline model's own frame.

use std::path::PathBuf;

use crate::colmap::model::Reconstruction;
use crate::colmap::runner::Colmap;
use crate::config::PhantomConfig;
use crate::error::Result;
use crate::pipeline::reference::{reconstruct, SfmPaths, SfmSummary};
use crate::pipeline::{frames, Progress};
use crate::trajectory::{LocalizationStage, Localized, Trajectory, TrajectoryFrame};
use crate::video::FrameSet;
use crate::workspace::Workspace;

/// Where the baseline of a query lives: `queries/<id>/baseline/`.
pub fn paths(ws: &Workspace, query_id: &str) -> SfmPaths {
    SfmPaths {
        dir: ws.query_dir(query_id).join("baseline"),
    }
}

/// `raul baseline --query ID`.
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    query_id: &str,
    force: bool,
    progress: &Progress,
) -> Result<SfmSummary> {
    // A query's own SfM; the reference has `raul reference`.
    config.query_by_id(query_id)?;
    let config = &*config.for_sfm(query_id);
    let (set, _) = frames::run(config, ws, query_id, false, &mut |d, t| {
        progress.update("frames", d, t)
    })?;
    let out = paths(ws, query_id);
    let summary = reconstruct(config, ws, colmap, &set, &out, force, progress, &mut || {})?;
    let model = Reconstruction::read(&out.model())?;
    let trajectory = trajectory(&set, &model);
    trajectory.write_csv(&trajectory_csv(ws, query_id))?;
    trajectory.write_tum(&trajectory_csv(ws, query_id).with_extension("tum"))?;
    Ok(summary)
}

/// The frames (names as in the trajectory) that any of the baseline's models holds with at
/// least `rule` inliers: the largest model and every other one the mapper made
/// (`other_models/`), whose frames the largest-model trajectory leaves out. A localization that
/// is a superset of the query's own reconstruction localizes all of them.
pub fn frames_in_any_model(
    ws: &Workspace,
    query_id: &str,
    rule: usize,
) -> Result<std::collections::BTreeSet<String>> {
    let p = paths(ws, query_id);
    let mut models = vec![Reconstruction::read(&p.model())?];
    models.extend(p.read_other_models()?);
    let prefix = format!("{query_id}/");
    Ok(models
        .iter()
        .flat_map(|m| m.images.values())
        .filter(|im| {
            im.points2d
                .iter()
                .filter(|p| p.point3d_id.is_some())
                .count()
                >= rule
        })
        .map(|im| {
            im.name
                .strip_prefix(&prefix)
                .unwrap_or(&im.name)
                .to_string()
        })
        .collect())
}

/// `queries/<id>/baseline/trajectory.csv` (and `.tum` next to it).
pub fn trajectory_csv(ws: &Workspace, query_id: &str) -> PathBuf {
    paths(ws, query_id).dir.join("trajectory.csv")
}

/// The baseline trajectory: every frame of the query, localized if it is in the baseline's
/// model, with its pose in that model's own frame (stage `baseline`; no CT pose: the model is
/// not registered to the CT).
pub fn trajectory(set: &FrameSet, model: &Reconstruction) -> Trajectory {
    model_trajectory(set, model, LocalizationStage::Baseline)
}

/// Every frame of `set`, localized (as `stage`) where `model` has an image of it, with its pose
/// in the model's own frame and no CT pose.
pub fn model_trajectory(
    set: &FrameSet,
    model: &Reconstruction,
    stage: LocalizationStage,
) -> Trajectory {
    Trajectory::new(
        set.frames
            .iter()
            .map(|f| TrajectoryFrame {
                frame: f.name.clone(),
                t_s: f.t_s,
                localization: model
                    .image_by_name(&set.colmap_name(f))
                    .map(|im| Localized {
                        stage,
                        inliers: im
                            .points2d
                            .iter()
                            .filter(|p| p.point3d_id.is_some())
                            .count(),
                        quality: Default::default(),
                        world_to_camera: im.world_to_camera(),
                        camera_to_ct: None,
                    }),
            })
            .collect(),
    )
}
