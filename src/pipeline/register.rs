//! `raul register`: the reference model into the CT frame (paper §Stage 1.1; DESIGN.md §1, §6).
//!
//! Landmarks come from `[[ct.landmarks]]`: each pairs a point of the reference model — the
//! camera centre of a reference frame (`frame = "000042.png"`, model image
//! `reference/000042.png`) or a model point (`model_xyz`) — with a CT point, given in mm
//! (`ct_mm`) or as the label of a control point of a 3D Slicer markups file
//! (`ct.landmarks_file`, `.mrk.json`). Umeyama on the landmarks, then scaled, trimmed ICP of the
//! model's reliable points (`[registration]` track length and reprojection error filters) to
//! the CT mesh (`geometry::icp`).
//!
//! Coordinate systems: the mesh and `ct_mm` are in `ct.mesh_coordinates` (default RAS, 3D
//! Slicer's internal frame). A markups file states its own `coordinateSystem` (LPS, Slicer's
//! default for files since 4.11, or RAS; missing or empty means LPS); its points are converted
//! into the mesh's system (LPS ↔ RAS negates x and y). Only millimetres are accepted.
//!
//! Outputs: `registration/model_to_ct.json` (the similarity, ICP summary, accuracy, the
//! landmark pairs and their residuals) and `registration/model_points_ct.ply` (the registered
//! points, to view next to the mesh). Trajectories already localized against the reference
//! keep their model-frame poses as the source of truth; this command rewrites their CT
//! columns (`queries/<id>/trajectory.csv` and `.tum`, and those of ablation variants), which
//! is simpler than making every localization depend on the registration and re-running it.

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::atomic::{read_json, write_json_atomic};
use crate::colmap::model::Reconstruction;
use crate::config::{AnatomicalFrame, CtSection, PhantomConfig, REFERENCE_ID};
use crate::error::{Error, Result};
use crate::geometry::icp::{
    register_model_to_ct, register_model_to_ct_global, Registration, RegistrationError,
    SimilarityJson,
};
use crate::geometry::mesh::MeshSurface;
use crate::geometry::ply;
use crate::geometry::sim3::Sim3;
use crate::pipeline::Progress;
use crate::trajectory::{LocalizationStage, Trajectory};
use crate::workspace::Workspace;

use crate::slicer::{read_markups, MarkupPoint};

/// The landmark-based registration against the landmark-free one of the same points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LandmarkCheck {
    /// Mean distance between where the two put the reliable model points (mm); none when the
    /// landmark-free search gave no answer.
    pub disagreement_mm: Option<f64>,
    /// The landmark-free result's ICP residual (mm).
    pub landmark_free_rmse_mm: Option<f64>,
    /// Within [`AGREE_MM`].
    pub agrees: Option<bool>,
    /// What the check says, for people.
    pub note: String,
}

/// Two registrations agree when they put the model points within this of each other (mean).
pub const AGREE_MM: f64 = 1.0;

/// The landmark-free result is preferred (and the landmarks called wrong) when the
/// landmarks' ICP residual is this many times its own.
const WRONG_LANDMARKS_RATIO: f64 = 1.5;

/// One landmark pair as used, with its residual after the final registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LandmarkPair {
    /// The config entry, e.g. `ct.landmarks[2]`.
    pub key: String,
    /// `frame 000042.png` or `model_xyz`.
    pub model_source: String,
    /// `ct_mm` or `label F-3 (LPS file -> RAS)`.
    pub ct_source: String,
    pub model: [f64; 3],
    pub ct_mm: [f64; 3],
    /// ‖model_to_ct(model) − ct‖ after ICP (mm).
    pub residual_mm: f64,
}

/// The landmark pairs of `ct` against `model` (the reference reconstruction). Unknown frames
/// and labels are [`Error::Config`] naming the landmark's key.
pub fn resolve_landmarks(
    config: &PhantomConfig,
    ct: &CtSection,
    model: &Reconstruction,
    frames_dir: &Path,
) -> Result<Vec<LandmarkPair>> {
    let markups = match &ct.landmarks_file {
        Some(f) => Some((f, read_markups(f, ct.mesh_coordinates)?)),
        None => None,
    };
    let mut out = Vec::with_capacity(ct.landmarks.len());
    for (i, l) in ct.landmarks.iter().enumerate() {
        let key = format!("ct.landmarks[{i}]");
        let err =
            |field: &str, m: String| Error::config(&config.source, format!("{key}.{field}"), m);
        let (model_source, model_point) = match (&l.frame, &l.model_xyz) {
            (Some(frame), _) => {
                let name = format!("{REFERENCE_ID}/{frame}");
                let Some(im) = model.image_by_name(&name) else {
                    let why = if frames_dir.join(frame).is_file() {
                        "is a reference frame, but the reconstruction did not register it; pick a frame of the model"
                    } else {
                        "is not a frame of the reference video"
                    };
                    let mut names: Vec<&str> = model
                        .images
                        .values()
                        .filter_map(|im| im.name.strip_prefix(&format!("{REFERENCE_ID}/")))
                        .collect();
                    names.sort_unstable();
                    return Err(err(
                        "frame",
                        format!(
                            "\"{frame}\" {why} ({} of its frames are in the model, from {} to {})",
                            names.len(),
                            names.first().unwrap_or(&"-"),
                            names.last().unwrap_or(&"-")
                        ),
                    ));
                };
                (format!("frame {frame}"), im.center())
            }
            (None, Some(p)) => ("model_xyz".to_string(), Point3::from(*p)),
            (None, None) => {
                return Err(err(
                    "frame",
                    "expected a reference frame name or model_xyz".into(),
                ))
            }
        };
        let (ct_source, ct_point) = match (&l.ct_mm, &l.label) {
            (Some(p), _) => ("ct_mm".to_string(), Point3::from(*p)),
            (None, Some(label)) => {
                let Some((file, points)) = &markups else {
                    return Err(err(
                        "label",
                        "a label needs ct.landmarks_file (a 3D Slicer .mrk.json)".into(),
                    ));
                };
                let found: Vec<&MarkupPoint> =
                    points.iter().filter(|p| &p.label == label).collect();
                match found.as_slice() {
                    [p] => (
                        format!(
                            "label {label} ({:?} file -> {:?})",
                            p.from, ct.mesh_coordinates
                        )
                        .to_lowercase(),
                        p.position_mm,
                    ),
                    [] => {
                        let labels: Vec<&str> = points.iter().map(|p| p.label.as_str()).collect();
                        return Err(err(
                            "label",
                            format!(
                                "no defined control point labelled \"{label}\" in {}; its labels: {}",
                                file.display(),
                                if labels.is_empty() { "(none)".to_string() } else { labels.join(", ") }
                            ),
                        ));
                    }
                    _ => {
                        return Err(err(
                            "label",
                            format!(
                                "{} control points are labelled \"{label}\" in {}; labels must be unique",
                                found.len(),
                                file.display()
                            ),
                        ))
                    }
                }
            }
            (None, None) => return Err(err("ct_mm", "expected ct_mm or label".into())),
        };
        out.push(LandmarkPair {
            key,
            model_source,
            ct_source,
            model: [model_point.x, model_point.y, model_point.z],
            ct_mm: [ct_point.x, ct_point.y, ct_point.z],
            residual_mm: f64::NAN,
        });
    }
    Ok(out)
}

/// The model points that take part in ICP: track length ≥ `min_track_length` and mean
/// reprojection error ≤ `max_reprojection_error_px`.
pub fn reliable_points(
    model: &Reconstruction,
    min_track_length: u32,
    max_reprojection_error_px: f64,
) -> Vec<Point3<f64>> {
    model
        .points3d
        .values()
        .filter(|p| {
            p.track.len() >= min_track_length as usize
                && p.error <= max_reprojection_error_px
                && p.xyz.iter().all(|v| v.is_finite())
        })
        .map(|p| Point3::from(p.xyz))
        .collect()
}

/// `registration/model_to_ct.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationFile {
    #[serde(flatten)]
    pub registration: Registration,
    pub mesh: PathBuf,
    pub mesh_coordinates: AnatomicalFrame,
    pub landmark_pairs: Vec<LandmarkPair>,
    /// RMSE of the landmark residuals after ICP (mm); none without landmarks.
    pub landmark_rmse_after_icp_mm: Option<f64>,
    /// With landmarks: the landmark-free registration as their check.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub landmark_check: Option<LandmarkCheck>,
    pub model_points_total: usize,
    pub model_points_used: usize,
    pub min_track_length: u32,
    pub max_reprojection_error_px: f64,
    pub registered_points_ply: PathBuf,
}

impl RegistrationFile {
    /// `model_to_ct.json`, its paths (stored relative to its folder) made whole again.
    pub fn read(path: &Path) -> Result<RegistrationFile> {
        let mut f: RegistrationFile = read_json(path)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        f.mesh = crate::workspace::resolve_from(dir, &f.mesh);
        f.registered_points_ply = crate::workspace::resolve_from(dir, &f.registered_points_ply);
        Ok(f)
    }

    /// Written with its paths relative to its folder, so a copied phantom folder holds the
    /// same bytes.
    fn write(&self, path: &Path) -> Result<()> {
        let dir = path.parent().unwrap_or(Path::new("."));
        let mut f = self.clone();
        f.mesh = crate::workspace::relative_to(dir, &f.mesh);
        f.registered_points_ply = crate::workspace::relative_to(dir, &f.registered_points_ply);
        write_json_atomic(path, &f)
    }
}

/// What `raul register` did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RegisterSummary {
    pub up_to_date: bool,
    pub json: PathBuf,
    pub file: RegistrationFile,
    /// Trajectories whose CT columns were (re)written.
    pub trajectories_updated: Vec<PathBuf>,
}

/// The reference model → CT similarity of `registration/model_to_ct.json`, if it exists.
pub fn load_model_to_ct(ws: &Workspace) -> Result<Option<Sim3>> {
    let p = ws.model_to_ct_json();
    if !p.is_file() {
        return Ok(None);
    }
    #[derive(Deserialize)]
    struct Only {
        model_to_ct: SimilarityJson,
    }
    let v: Only = read_json(&p)?;
    let sim = v.model_to_ct.to_sim3();
    if !(sim.scale.is_finite() && sim.scale > 0.0) {
        return Err(Error::artifact(
            &p,
            format!("scale {} is not positive", sim.scale),
        ));
    }
    Ok(Some(sim))
}

fn landmark_error(config: &PhantomConfig, e: RegistrationError) -> Error {
    match e {
        RegistrationError::TooFewLandmarks { .. }
        | RegistrationError::NonFiniteLandmark { .. }
        | RegistrationError::ColinearLandmarks { .. }
        | RegistrationError::DegenerateLandmarks => {
            Error::config(&config.source, "ct.landmarks", e.to_string())
        }
        other => other.into_input_error(&config.source),
    }
}

/// The landmark registration `r` checked by the landmark-free one: an error (exit 2, naming
/// `ct.landmarks`) when they disagree and the landmark-free one fits clearly better — the
/// landmarks are then wrong —, else what was found (a disagreement with a worse or ambiguous
/// landmark-free fit is only reported: the landmarks are the person's word).
fn check_landmarks(
    config: &PhantomConfig,
    surface: &MeshSurface,
    points: &[Point3<f64>],
    centres: &[Point3<f64>],
    r: &Registration,
) -> Result<LandmarkCheck> {
    let rg = &config.registration;
    let free = match register_model_to_ct_global(surface, points, centres, rg) {
        Ok(f) => f,
        Err(e) => {
            return Ok(LandmarkCheck {
                disagreement_mm: None,
                landmark_free_rmse_mm: None,
                agrees: None,
                note: format!("no landmark-free result to check the landmarks with: {e}"),
            })
        }
    };
    let (a, b) = (r.model_to_ct(), free.model_to_ct());
    let d = crate::geometry::global::mean_distance_mm(&a, &b, points);
    let (mine, theirs) = (r.icp.inlier_rmse_mm, free.icp.inlier_rmse_mm);
    let agrees = d <= AGREE_MM;
    if !agrees && mine > WRONG_LANDMARKS_RATIO * theirs {
        return Err(Error::config(
            &config.source,
            "ct.landmarks",
            format!(
                "the landmarks and the landmark-free registration disagree by {d:.1} mm (mean over the model points), and the landmark-free one fits the CT surface better (ICP residual {theirs:.3} mm against {mine:.3} mm from the landmarks): a landmark is probably wrong (a swapped or mistyped point, or a frame name off by some frames). Check them, or remove [[ct.landmarks]] to register without"
            ),
        ));
    }
    let note = if agrees {
        format!("the landmark-free registration agrees ({d:.2} mm)")
    } else {
        format!(
            "the landmark-free registration disagrees by {d:.1} mm but fits no better (ICP residual {theirs:.3} mm against {mine:.3} mm): the landmarks' result is kept"
        )
    };
    if !agrees {
        tracing::warn!("CT registration: {note}");
    }
    Ok(LandmarkCheck {
        disagreement_mm: Some(d),
        landmark_free_rmse_mm: Some(theirs),
        agrees: Some(agrees),
        note,
    })
}

/// ICP from the landmarks failed: when the landmark-free registration succeeds, the landmarks
/// are named as probably wrong (a config error of `ct.landmarks`), else the ICP error as it is.
fn failed_from_landmarks(
    config: &PhantomConfig,
    surface: &MeshSurface,
    points: &[Point3<f64>],
    centres: &[Point3<f64>],
    e: RegistrationError,
) -> Error {
    let icp_failed = matches!(
        e,
        RegistrationError::NotConverged { .. } | RegistrationError::ScaleRunaway { .. }
    );
    if icp_failed {
        if let Ok(free) =
            register_model_to_ct_global(surface, points, centres, &config.registration)
        {
            return Error::config(
                &config.source,
                "ct.landmarks",
                format!(
                    "ICP from the landmarks failed ({e}), while the landmark-free registration fits the CT surface (ICP residual {:.3} mm): a landmark is probably wrong (a swapped or mistyped point, or a frame name off by some frames). Check them, or remove [[ct.landmarks]] to register without",
                    free.icp.inlier_rmse_mm
                ),
            );
        }
    }
    landmark_error(config, e)
}

/// `raul register CONFIG`.
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    force: bool,
    progress: &Progress,
) -> Result<RegisterSummary> {
    let ct = config.ct.as_ref().ok_or_else(|| {
        Error::config(
            &config.source,
            "ct",
            "no [ct] section: CT registration needs ct.mesh (and, if wanted, at least 3 [[ct.landmarks]])",
        )
    })?;
    crate::pipeline::surface::ensure(config, ws, progress)?;
    let model_dir = ws.reference_model();
    if !model_dir.join("images.bin").is_file() && !model_dir.join("images.txt").is_file() {
        return Err(Error::input(
            ws.reference_dir(),
            format!(
                "no reference reconstruction; run `raul reference {}` first",
                config.source.display()
            ),
        ));
    }
    let landmark_free = ct.landmarks.is_empty() && ct.landmarks_file.is_none();
    if !landmark_free && ct.landmarks.len() < 3 {
        return Err(Error::config(
            &config.source,
            "ct.landmarks",
            format!(
                "{} landmark pair(s); at least 3 are needed (a reference frame or model point and its CT point each, not on one line)",
                ct.landmarks.len()
            ),
        ));
    }
    let json_path = ws.model_to_ct_json();
    let ply_path = json_path.with_file_name("model_points_ct.ply");
    let stage = stage(config, ws, ct)?;
    if !force && stage.is_done() {
        if let (Ok(file), Some(sim)) = (RegistrationFile::read(&json_path), load_model_to_ct(ws)?) {
            let updated = update_trajectories(ws, &sim)?;
            return Ok(RegisterSummary {
                up_to_date: true,
                json: json_path,
                file,
                trajectories_updated: updated,
            });
        }
    }
    stage.invalidate()?;

    progress.update("reading", 0, 3);
    let model = Reconstruction::read(&model_dir)?;
    let rg = &config.registration;
    let points = reliable_points(&model, rg.min_track_length, rg.max_reprojection_error_px);
    progress.update("reading the CT mesh", 1, 3);
    let surface = MeshSurface::read(&ct.mesh)?;
    progress.update("ICP", 2, 3);
    if points.len() < 3 {
        return Err(Error::input(
            &model_dir,
            format!(
                "{} of the reference's {} points have track length >= {} and reprojection error <= {} px; relax registration.min_track_length or registration.max_reprojection_error_px",
                points.len(),
                model.points3d.len(),
                rg.min_track_length,
                rg.max_reprojection_error_px
            ),
        ));
    }
    // The reference's camera centres: inside the lumen, what the landmark-free search keeps.
    let centres: Vec<Point3<f64>> = model.images.values().map(|im| im.center()).collect();
    let (mut pairs, registration, landmark_check) = if landmark_free {
        progress.update("landmark-free search", 2, 3);
        let r = register_model_to_ct_global(&surface, &points, &centres, rg)
            .map_err(|e| e.into_input_error(&config.source))?;
        (Vec::new(), r, None)
    } else {
        let pairs = resolve_landmarks(config, ct, &model, &ws.frames_dir(REFERENCE_ID))?;
        let landmarks: Vec<(Point3<f64>, Point3<f64>)> = pairs
            .iter()
            .map(|p| (Point3::from(p.model), Point3::from(p.ct_mm)))
            .collect();
        let r = match register_model_to_ct(&surface, &points, &landmarks, rg) {
            Ok(r) => r,
            Err(e) => {
                return Err(failed_from_landmarks(
                    config, &surface, &points, &centres, e,
                ))
            }
        };
        progress.update("landmark-free check", 2, 3);
        let check = check_landmarks(config, &surface, &points, &centres, &r)?;
        (pairs, r, Some(check))
    };
    let sim = registration.model_to_ct();
    let mut sq = 0.0;
    for p in &mut pairs {
        p.residual_mm = (sim.apply(&Point3::from(p.model)) - Point3::from(p.ct_mm)).norm();
        sq += p.residual_mm * p.residual_mm;
    }
    let file = RegistrationFile {
        landmark_rmse_after_icp_mm: (!pairs.is_empty()).then(|| (sq / pairs.len() as f64).sqrt()),
        landmark_check,
        registration,
        mesh: ct.mesh.clone(),
        mesh_coordinates: ct.mesh_coordinates,
        landmark_pairs: pairs,
        model_points_total: model.points3d.len(),
        model_points_used: points.len(),
        min_track_length: rg.min_track_length,
        max_reprojection_error_px: rg.max_reprojection_error_px,
        registered_points_ply: ply_path.clone(),
    };
    let registered: Vec<Point3<f64>> = points.iter().map(|p| sim.apply(p)).collect();
    ply::write_points(&ply_path, &registered)?;
    let path_ply = reference_path_ply(ws);
    write_reference_path(&path_ply, &model, &sim)?;
    file.write(&json_path)?;
    stage.finish(&[&json_path, &ply_path, &path_ply])?;
    progress.update("ICP", 3, 3);
    // The similarity as every later reader sees it (a JSON round trip may move the last bit of
    // a number), so trajectories written now and later agree exactly.
    let sim = load_model_to_ct(ws)?.unwrap_or(sim);
    let updated = update_trajectories(ws, &sim)?;
    Ok(RegisterSummary {
        up_to_date: false,
        json: json_path,
        file,
        trajectories_updated: updated,
    })
}

/// `registration/reference_path_ct.ply`: the reference's camera centres in the CT frame.
pub fn reference_path_ply(ws: &Workspace) -> PathBuf {
    ws.model_to_ct_json()
        .with_file_name("reference_path_ct.ply")
}

/// The registered reference frames' camera centres in frame order, as a PLY polyline (an
/// edge between frames that follow each other in the video).
fn write_reference_path(path: &Path, model: &Reconstruction, sim: &Sim3) -> Result<()> {
    let mut images: Vec<&crate::colmap::model::Image> = model.images.values().collect();
    images.sort_by(|a, b| a.name.cmp(&b.name));
    let index = |name: &str| name.split('.').next().and_then(|n| n.parse::<u64>().ok());
    let centres: Vec<Point3<f64>> = images.iter().map(|im| sim.apply(&im.center())).collect();
    let edges: Vec<[u32; 2]> = (1..images.len())
        .filter(
            |&k| match (index(&images[k - 1].name), index(&images[k].name)) {
                (Some(a), Some(b)) => b == a + 1,
                _ => true,
            },
        )
        .map(|k| [k as u32 - 1, k as u32])
        .collect();
    ply::write_polyline(path, &centres, &edges)
}

fn stage(
    config: &PhantomConfig,
    ws: &Workspace,
    ct: &crate::config::CtSection,
) -> Result<crate::workspace::Stage> {
    let model_dir = ws.reference_model();
    let mut inputs: Vec<&Path> = vec![&model_dir, &ct.mesh];
    if let Some(f) = &ct.landmarks_file {
        inputs.push(f);
    }
    ws.stage(
        "registration",
        &inputs,
        // The last element: what the stage does (3: the reference's camera path, and the
        // landmark-free search, alone or as the landmarks' check).
        &(&ct.landmarks, ct.mesh_coordinates, &config.registration, 3),
    )
}

/// Whether the reference's registration to the CT is computed and current (true without a
/// `[ct]`: its queries get no mm then).
pub fn current(config: &PhantomConfig, ws: &Workspace) -> Result<bool> {
    match &config.ct {
        Some(ct) if !ct.mesh.is_file() => Ok(false),
        Some(ct) => Ok(stage(config, ws, ct)?.is_done() && ws.model_to_ct_json().is_file()),
        None => Ok(true),
    }
}

/// Rewrite the CT columns of every trajectory localized against the reference
/// (`queries/<id>/trajectory.csv`, `queries/<id>/variants/<v>/trajectory.csv`, and the `.tum`
/// next to each) from their model-frame poses; a file already up to date is left alone.
/// Baseline trajectories are in their own model's frame and are never touched.
pub fn update_trajectories(ws: &Workspace, model_to_ct: &Sim3) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let queries = ws.root().join("queries");
    let Ok(entries) = std::fs::read_dir(&queries) else {
        return Ok(files);
    };
    let mut dirs: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    dirs.sort();
    for q in dirs {
        files.push(q.join("trajectory.csv"));
        if let Ok(vs) = std::fs::read_dir(q.join("variants")) {
            let mut vs: Vec<PathBuf> = vs.filter_map(|e| e.ok().map(|e| e.path())).collect();
            vs.sort();
            files.extend(vs.into_iter().map(|v| v.join("trajectory.csv")));
        }
    }
    let mut updated = Vec::new();
    for csv in files.into_iter().filter(|f| f.is_file()) {
        let traj = Trajectory::read_csv(&csv)?;
        if traj.frames.iter().any(|f| {
            f.localization
                .is_some_and(|l| l.stage == LocalizationStage::Baseline)
        }) {
            continue;
        }
        let registered = traj.with_model_to_ct(Some(model_to_ct));
        if registered != traj {
            registered.write_csv(&csv)?;
            registered.write_tum(&csv.with_extension("tum"))?;
            updated.push(csv);
        }
    }
    Ok(updated)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MARKUPS: &str = r#"{
  "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
  "markups": [
    {
      "type": "Fiducial",
      "coordinateSystem": "LPS",
      "coordinateUnits": "mm",
      "controlPoints": [
        { "id": "1", "label": "F-1", "position": [10.0, -20.0, 30.0], "positionStatus": "defined" },
        { "id": "2", "label": "F-2", "position": [1.5, 2.5, -3.5], "positionStatus": "defined" },
        { "id": "3", "label": "F-3", "position": [0.0, 0.0, 0.0], "positionStatus": "undefined" }
      ]
    },
    {
      "type": "Fiducial",
      "coordinateSystem": "RAS",
      "controlPoints": [
        { "id": "1", "label": "tip", "position": [4.0, 5.0, 6.0] }
      ]
    }
  ]
}"#;

    #[test]
    fn markups_honour_the_coordinate_system() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("landmarks.mrk.json");
        std::fs::write(&p, MARKUPS).unwrap();
        let ras = read_markups(&p, AnatomicalFrame::Ras).unwrap();
        // The undefined point is skipped.
        assert_eq!(ras.len(), 3);
        assert_eq!(ras[0].label, "F-1");
        // LPS file -> RAS mesh: x and y negated.
        assert_eq!(ras[0].position_mm, Point3::new(-10.0, 20.0, 30.0));
        assert_eq!(ras[0].from, AnatomicalFrame::Lps);
        // RAS file -> RAS mesh: unchanged.
        assert_eq!(ras[2].position_mm, Point3::new(4.0, 5.0, 6.0));
        let lps = read_markups(&p, AnatomicalFrame::Lps).unwrap();
        assert_eq!(lps[0].position_mm, Point3::new(10.0, -20.0, 30.0));
        assert_eq!(lps[2].position_mm, Point3::new(-4.0, -5.0, 6.0));
    }

    #[test]
    fn bad_markups_files_name_the_file_and_place() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("bad.mrk.json");
        let cases = [
            ("not json", "not JSON"),
            ("{\"points\": []}", "no \"markups\" list"),
            (
                r#"{"markups": [{"coordinateSystem": "XYZ", "controlPoints": []}]}"#,
                "markups[0].coordinateSystem",
            ),
            (
                r#"{"markups": [{"coordinateUnits": "um", "controlPoints": []}]}"#,
                "coordinateUnits",
            ),
            (
                r#"{"markups": [{"controlPoints": [{"label": "a", "position": [1, 2]}]}]}"#,
                "markups[0].controlPoints[0].position",
            ),
            (
                r#"{"markups": [{"controlPoints": [{"position": [1, 2, 3]}]}]}"#,
                "controlPoints[0].label",
            ),
        ];
        for (text, needle) in cases {
            std::fs::write(&p, text).unwrap();
            let e = read_markups(&p, AnatomicalFrame::Ras).unwrap_err();
            let m = e.to_string();
            assert_eq!(e.exit_code(), 2, "{m}");
            assert!(m.contains("bad.mrk.json") && m.contains(needle), "{m}");
        }
    }

    fn model() -> Reconstruction {
        crate::colmap::model::tests::sample()
    }

    fn config_with(d: &Path, landmarks: &str, extra_ct: &str) -> Result<PhantomConfig> {
        std::fs::write(d.join("ref.mp4"), b"x").unwrap();
        std::fs::write(d.join("mesh.stl"), b"x").unwrap();
        let text = format!(
            "[phantom]\nname = \"k\"\n[camera]\nmodel = \"PINHOLE\"\nparams = [200.0, 200.0, 160.0, 160.0]\nwidth = 320\nheight = 320\n[reference]\nvideo = \"ref.mp4\"\n[ct]\nmesh = \"mesh.stl\"\n{extra_ct}\n{landmarks}"
        );
        PhantomConfig::from_toml(&text, &d.join("phantom.toml"))
    }

    #[test]
    fn landmarks_resolve_frames_model_points_and_labels() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("lm.mrk.json"), MARKUPS).unwrap();
        let m = model();
        let mut names: Vec<&String> = m.images.values().map(|im| &im.name).collect();
        names.sort();
        let frame = names[0].rsplit('/').next().unwrap().to_string();
        let first = m.image_by_name(names[0]).unwrap().center();
        let landmarks = format!(
            "[[ct.landmarks]]\nframe = \"{frame}\"\nct_mm = [1.0, 2.0, 3.0]\n\
             [[ct.landmarks]]\nmodel_xyz = [0.5, 0.5, 0.5]\nlabel = \"F-1\"\n\
             [[ct.landmarks]]\nmodel_xyz = [1.0, 0.0, 0.0]\nlabel = \"tip\"\n"
        );
        // The sample model's image names may not be under reference/: skip the frame case
        // then (the end-to-end test covers it).
        let with_frame = names[0].starts_with("reference/");
        let landmarks = if with_frame {
            landmarks
        } else {
            landmarks.replace(
                &format!("frame = \"{frame}\""),
                "model_xyz = [9.0, 9.0, 9.0]",
            )
        };
        let c = config_with(d.path(), &landmarks, "landmarks_file = \"lm.mrk.json\"").unwrap();
        let ct = c.ct.as_ref().unwrap();
        let pairs = resolve_landmarks(&c, ct, &m, &d.path().join("frames")).unwrap();
        assert_eq!(pairs.len(), 3);
        if with_frame {
            assert_eq!(pairs[0].model, [first.x, first.y, first.z]);
            assert_eq!(pairs[0].model_source, format!("frame {frame}"));
        }
        assert_eq!(pairs[0].ct_mm, [1.0, 2.0, 3.0]);
        assert_eq!(pairs[1].ct_mm, [-10.0, 20.0, 30.0]);
        assert!(
            pairs[1].ct_source.contains("lps file -> ras"),
            "{}",
            pairs[1].ct_source
        );
        assert_eq!(pairs[2].model, [1.0, 0.0, 0.0]);
        assert_eq!(pairs[2].ct_mm, [4.0, 5.0, 6.0]);
    }

    #[test]
    fn landmark_errors_name_the_key() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("lm.mrk.json"), MARKUPS).unwrap();
        let m = model();
        let file = "landmarks_file = \"lm.mrk.json\"";
        let message = |landmarks: &str, extra: &str| -> String {
            let e = match config_with(d.path(), landmarks, extra) {
                Err(e) => e,
                Ok(c) => resolve_landmarks(&c, c.ct.as_ref().unwrap(), &m, &d.path().join("f"))
                    .unwrap_err(),
            };
            assert_eq!(e.exit_code(), 2, "{e}");
            e.to_string()
        };
        let cases = [
            (
                "[[ct.landmarks]]\nframe = \"999999.png\"\nct_mm = [1.0, 2.0, 3.0]\n",
                "",
                "ct.landmarks[0].frame",
                "999999.png",
            ),
            (
                "[[ct.landmarks]]\nmodel_xyz = [0.0, 0.0, 0.0]\nct_mm = [0.0, 0.0, 0.0]\n[[ct.landmarks]]\nmodel_xyz = [0.0, 0.0, 1.0]\nlabel = \"nope\"\n",
                file,
                "ct.landmarks[1].label",
                "F-1, F-2, tip",
            ),
            (
                "[[ct.landmarks]]\nmodel_xyz = [0.0, 0.0, 0.0]\nlabel = \"F-1\"\n",
                "",
                "ct.landmarks[0].label",
                "ct.landmarks_file",
            ),
            (
                "[[ct.landmarks]]\nmodel_xyz = [0.0, 0.0, 0.0]\n",
                "",
                "ct.landmarks[0].ct_mm",
                "expected",
            ),
            (
                "[[ct.landmarks]]\nct_mm = [0.0, 0.0, 0.0]\n",
                "",
                "ct.landmarks[0].frame",
                "expected",
            ),
            (
                "[[ct.landmarks]]\nframe = \"a.png\"\nmodel_xyz = [0.0, 0.0, 0.0]\nct_mm = [0.0, 0.0, 0.0]\n",
                "",
                "ct.landmarks[0].model_xyz",
                "not both",
            ),
            (
                "[[ct.landmarks]]\nframe = \"a.png\"\nct_mm = [0.0, 0.0, 0.0]\ncolour = 1\n",
                "",
                "ct.landmarks[0]",
                "unknown field",
            ),
            (
                "",
                "landmarks_file = \"missing.mrk.json\"",
                "ct.landmarks_file",
                "does not exist",
            ),
            (
                "",
                "mesh_coordinates = \"xyz\"",
                "ct.mesh_coordinates",
                "unknown variant",
            ),
        ];
        for (landmarks, extra, key, needle) in cases {
            let m = message(landmarks, extra);
            assert!(m.contains(key) && m.contains(needle), "{key}: {m}");
        }
    }

    #[test]
    fn too_few_and_colinear_landmarks_are_config_errors() {
        let d = tempfile::tempdir().unwrap();
        let c = config_with(d.path(), "", "").unwrap();
        let colinear: Vec<(Point3<f64>, Point3<f64>)> = (0..4)
            .map(|i| {
                let p = Point3::new(i as f64, 0.0, 0.0);
                (p, p * 2.0)
            })
            .collect();
        let e = crate::geometry::icp::similarity_from_landmarks(&colinear).unwrap_err();
        let e = landmark_error(&c, e);
        assert_eq!(e.exit_code(), 2);
        let m = e.to_string();
        assert!(m.contains("ct.landmarks") && m.contains("one line"), "{m}");
        // One or two (none is a registration without landmarks): refused before anything
        // is read.
        let two = "[[ct.landmarks]]\nframe = \"000000.png\"\nct_mm = [1.0, 2.0, 3.0]\n\n\
                   [[ct.landmarks]]\nframe = \"000001.png\"\nct_mm = [2.0, 2.0, 3.0]\n";
        let c = config_with(d.path(), two, "").unwrap();
        let ws = Workspace::new(d.path().join("ws"));
        let model_dir = ws.reference_model();
        std::fs::create_dir_all(&model_dir).unwrap();
        model().write_bin(&model_dir).unwrap();
        let e = run(&c, &ws, false, &Progress::none()).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("at least 3"), "{e}");
    }
}
