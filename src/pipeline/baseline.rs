//! The plain-SfM baseline (paper Table I, "SfM pipeline"): the reference pipeline run on a
//! query video alone, keeping the largest model. Frames outside it are not localized.

use crate::colmap::runner::Colmap;
use crate::config::PhantomConfig;
use crate::error::Result;
use crate::pipeline::reference::{reconstruct, SfmPaths, SfmSummary};
use crate::pipeline::{frames, Progress};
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
    config.video_source(query_id)?;
    let (set, _) = frames::run(config, ws, query_id, false, &mut |d, t| {
        progress.update("frames", d, t)
    })?;
    reconstruct(
        config,
        ws,
        colmap,
        &set,
        &paths(ws, query_id),
        force,
        progress,
    )
}
