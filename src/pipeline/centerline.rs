//! `raul centerline`: the centerline tree of the CT collecting-system mesh (DESIGN.md §1, §5;
//! `anatomy::centerline`): `anatomy/centerline.json` and a PLY polyline, its total length (the
//! L_centerline of L_norm and T_adj) and end points (calyx tips).

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::anatomy::centerline::{centerline_from_file, Centerline, CenterlineOptions};
use crate::atomic::read_json;
use crate::config::PhantomConfig;
use crate::error::{Error, Result};
use crate::pipeline::Progress;
use crate::workspace::Workspace;

/// What `raul centerline` wrote.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CenterlineSummary {
    pub up_to_date: bool,
    pub mesh: PathBuf,
    pub json: PathBuf,
    pub ply: PathBuf,
    pub total_length_mm: f64,
    /// How the branches were drawn: `wavefront` or `inscribed`.
    pub paths: String,
    pub nodes: usize,
    pub origin_mm: [f64; 3],
    /// The branch ends other than the root (calyx tips), mm.
    pub end_points_mm: Vec<[f64; 3]>,
    pub warnings: Vec<String>,
}

impl CenterlineSummary {
    fn of(c: &Centerline, mesh: &Path, json: PathBuf, up_to_date: bool) -> Self {
        CenterlineSummary {
            up_to_date,
            mesh: mesh.to_path_buf(),
            ply: json.with_extension("ply"),
            json,
            total_length_mm: c.total_length_mm,
            paths: match c.paths {
                crate::anatomy::centerline::CenterlinePaths::Wavefront => "wavefront".into(),
                crate::anatomy::centerline::CenterlinePaths::Inscribed => "inscribed".into(),
            },
            nodes: c.nodes.len(),
            origin_mm: c
                .nodes
                .first()
                .map_or(c.origin.position_mm, |n| n.position_mm),
            end_points_mm: c
                .end_points
                .iter()
                .map(|&i| c.nodes[i].position_mm)
                .collect(),
            warnings: c.warnings.clone(),
        }
    }
}

/// The centerline of `mesh` from `origin` into `json` and the `.ply` next to it.
pub fn extract_to(
    mesh: &Path,
    origin: Option<Point3<f64>>,
    options: &CenterlineOptions,
    json: &Path,
) -> Result<CenterlineSummary> {
    let c = centerline_from_file(mesh, origin, options)?;
    if c.nodes.len() < 2 {
        return Err(Error::input(
            mesh,
            format!(
                "no centerline: {}",
                c.warnings
                    .first()
                    .map(String::as_str)
                    .unwrap_or("the mesh gives a single node")
            ),
        ));
    }
    let ply = json.with_extension("ply");
    c.write_ply(&ply)?;
    c.write_json(json)?;
    Ok(CenterlineSummary::of(&c, mesh, json.to_path_buf(), false))
}

/// `raul centerline CONFIG`: `ct.mesh` from `ct.ureter_origin_mm` with `[centerline]`, into
/// `anatomy/centerline.json` (skipped when up to date).
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    force: bool,
    progress: &Progress,
) -> Result<CenterlineSummary> {
    let ct = config.ct.as_ref().ok_or_else(|| {
        Error::config(
            &config.source,
            "ct",
            "no [ct] section: the centerline needs ct.mesh (the collecting system's surface, mm)",
        )
    })?;
    crate::pipeline::surface::ensure(config, ws, progress)?;
    let json = ws.centerline_json();
    let stage = stage(config, ws, ct)?;
    if !force && stage.is_done() {
        if let Ok(c) = read_json::<Centerline>(&json) {
            return Ok(CenterlineSummary::of(&c, &ct.mesh, json, true));
        }
    }
    stage.invalidate()?;
    progress.update("centerline", 0, 1);
    let origin = ct.ureter_origin_mm.map(Point3::from);
    let summary = extract_to(&ct.mesh, origin, &config.centerline, &json)?;
    stage.finish(&[&summary.json, &summary.ply])?;
    progress.update("centerline", 1, 1);
    Ok(summary)
}

fn stage(
    config: &PhantomConfig,
    ws: &Workspace,
    ct: &crate::config::CtSection,
) -> Result<crate::workspace::Stage> {
    ws.stage(
        "centerline",
        &[&ct.mesh],
        &(ct.ureter_origin_mm, &config.centerline),
    )
}

/// Whether the phantom's centerline is computed and current (true without a `[ct]`).
pub fn current(config: &PhantomConfig, ws: &Workspace) -> Result<bool> {
    match &config.ct {
        None => Ok(true),
        Some(ct) if !ct.mesh.is_file() => Ok(false),
        Some(ct) => Ok(stage(config, ws, ct)?.is_done() && ws.centerline_json().is_file()),
    }
}

/// `--origin X,Y,Z` (mm).
pub fn parse_origin(text: &str) -> std::result::Result<Point3<f64>, String> {
    let v: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("expected X,Y,Z in mm, e.g. 0,0,-12.5 ({e})"))?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok(Point3::new(*x, *y, *z)),
        _ => Err(format!(
            "expected three finite numbers X,Y,Z in mm, found {}",
            v.len()
        )),
    }
}

/// Where `raul centerline --mesh FILE` writes without `--out`: `FILE-stem.centerline.json`
/// in the current folder (never into the CT input's folder, which may be a shared archive).
pub fn default_output(mesh: &Path) -> PathBuf {
    let stem = mesh
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "mesh".into());
    PathBuf::from(format!("{stem}.centerline.json"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origins_parse_or_say_what_is_expected() {
        assert_eq!(
            parse_origin("1, -2.5,3e1").unwrap(),
            Point3::new(1.0, -2.5, 30.0)
        );
        assert!(parse_origin("1,2").unwrap_err().contains("three"));
        assert!(parse_origin("a,b,c").unwrap_err().contains("X,Y,Z"));
        assert!(parse_origin("1,2,inf").is_err());
        assert_eq!(
            default_output(Path::new("/d/ct/surface.stl")),
            PathBuf::from("surface.centerline.json")
        );
    }
}
