//! The CT surface from `ct.segmentation` (a labelmap or 3D Slicer segmentation; DESIGN.md §5):
//! the chosen structure meshed (`geometry::isosurface`) into `anatomy/surface.ply`, the mesh
//! every later CT step reads (registration, centerline, calyces, wall distance), with
//! `anatomy/surface.json` saying what it was made from, in which coordinate system and how
//! close its volume is to the voxels'. A config with `ct.mesh` has nothing to do here.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::atomic::{read_json, write_json_atomic};
use crate::config::{AnatomicalFrame, PhantomConfig};
use crate::error::{Error, Result};
use crate::geometry::isosurface::{labelmap_surface, SurfaceOptions, SurfaceReport};
use crate::geometry::labelmap::Labelmap;
use crate::pipeline::Progress;
use crate::workspace::{Stage, Workspace};

/// Bumped when the way a labelmap becomes a surface changes (the surfaces made before are
/// then made again).
const SURFACE_VERSION: u32 = 1;

/// `anatomy/surface.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SurfaceFile {
    pub segmentation: PathBuf,
    /// `NRRD` or `NIfTI-1`.
    pub format: String,
    /// The labelmap's own anatomical frame.
    pub file_frame: String,
    /// The surface's coordinate system (`ct.mesh_coordinates`): `RAS` or `LPS`, mm.
    pub coordinates: String,
    /// The segment meshed, when the file names its segments.
    pub segment: Option<String>,
    pub layer: usize,
    pub label: i32,
    pub size: [usize; 3],
    /// Voxel edge lengths, mm.
    pub spacing_mm: [f64; 3],
    pub smoothing_iterations: usize,
    pub blur_voxels: f64,
    pub surface: SurfaceReport,
}

/// What the surface step did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SurfaceSummary {
    pub up_to_date: bool,
    pub mesh: PathBuf,
    pub json: PathBuf,
    pub file: SurfaceFile,
}

fn options() -> SurfaceOptions {
    SurfaceOptions::default()
}

fn stage(config: &PhantomConfig, ws: &Workspace) -> Result<Option<(Stage, PathBuf)>> {
    let Some(ct) = &config.ct else {
        return Ok(None);
    };
    let Some(seg) = &ct.segmentation else {
        return Ok(None);
    };
    let o = options();
    let files = crate::geometry::labelmap::input_files(seg);
    let inputs: Vec<&std::path::Path> = files.iter().map(|p| p.as_path()).collect();
    let s = ws.stage(
        "surface",
        &inputs,
        &(
            SURFACE_VERSION,
            ct.label,
            &ct.segment,
            ct.mesh_coordinates,
            o.smoothing_iterations,
            o.blur_voxels,
        ),
    )?;
    Ok(Some((s, seg.clone())))
}

/// Whether the surface is made and current (true when the config gives a mesh).
pub fn current(config: &PhantomConfig, ws: &Workspace) -> Result<bool> {
    Ok(match stage(config, ws)? {
        None => true,
        Some((s, _)) => s.is_done() && ws.ct_surface_ply().is_file(),
    })
}

/// Make `anatomy/surface.ply` from `ct.segmentation` unless it is current; `None` when the
/// config gives a mesh (or no CT).
pub fn ensure(
    config: &PhantomConfig,
    ws: &Workspace,
    progress: &Progress,
) -> Result<Option<SurfaceSummary>> {
    let Some((stage, seg)) = stage(config, ws)? else {
        return Ok(None);
    };
    let (ply, json) = (ws.ct_surface_ply(), ws.ct_surface_json());
    if stage.is_done() && ply.is_file() {
        if let Ok(file) = read_json::<SurfaceFile>(&json) {
            return Ok(Some(SurfaceSummary {
                up_to_date: true,
                mesh: ply,
                json,
                file,
            }));
        }
    }
    stage.invalidate()?;
    progress.update("surface from the segmentation", 0, 1);
    let ct = config.ct.as_ref().expect("a stage only with [ct]");
    let map = Labelmap::read(&seg)?;
    let (layer, label) = map.select(ct.label, ct.segment.as_deref()).map_err(|m| {
        let key = match (&ct.segment, ct.label) {
            (Some(_), _) => "ct.segment",
            (None, Some(_)) => "ct.label",
            (None, None) => "ct.segmentation",
        };
        Error::config(&config.source, key, format!("{}: {m}", seg.display()))
    })?;
    let segment = map
        .segments
        .iter()
        .find(|s| s.layer == layer && s.label == label as i64)
        .map(|s| s.name.clone());
    let o = options();
    let lps = ct.mesh_coordinates == AnatomicalFrame::Lps;
    let (mesh, report) = labelmap_surface(&map, layer, label, lps, &o).ok_or_else(|| {
        Error::input(
            &seg,
            format!("no surface from the voxels of value {label} (layer {layer}): none, or a degenerate voxel geometry"),
        )
    })?;
    tracing::info!(
        "surface: {} voxels of label {label} → {} triangles, volume {:.1} mm³ (voxels {:.1})",
        report.voxels,
        report.triangles,
        report.mesh_volume_mm3,
        report.voxel_volume_mm3
    );
    let file = SurfaceFile {
        segmentation: seg.clone(),
        format: map.format.to_string(),
        file_frame: map.file_frame.clone(),
        coordinates: if lps { "LPS" } else { "RAS" }.to_string(),
        segment,
        layer,
        label,
        size: map.size,
        spacing_mm: [0, 1, 2].map(|a| map.direction.column(a).norm()),
        smoothing_iterations: o.smoothing_iterations,
        blur_voxels: o.blur_voxels,
        surface: report,
    };
    mesh.write_ply_in(&ply, &file.coordinates)?;
    write_json_atomic(&json, &file)?;
    stage.finish(&[&ply, &json])?;
    progress.update("surface from the segmentation", 1, 1);
    Ok(Some(SurfaceSummary {
        up_to_date: false,
        mesh: ply,
        json,
        file,
    }))
}
