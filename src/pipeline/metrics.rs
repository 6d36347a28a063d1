//! `raul metrics`: the navigation metrics of the queries (DESIGN.md §5; `crate::metrics`) from
//! `queries/<id>/trajectory.csv` (CT poses, mm) and the centerline length of
//! `anatomy/centerline.json`, into `queries/<id>/metrics.json`, and `metrics.csv` of every query
//! of the phantom that has metrics (with participant and group).

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::anatomy::centerline::Centerline;
use crate::anatomy::inspected::{inspected_surface, write_seen_ply, CameraView};
use crate::anatomy::visits::FramePlace;
use crate::anatomy::{anatomy_metrics, CalyxMap};
use crate::atomic::read_json;
use crate::config::PhantomConfig;
use crate::error::{Error, Result};
use crate::geometry::mesh::MeshSurface;
use crate::metrics::{compute_metrics, write_metrics_csv, write_metrics_json, Metrics, MetricsRow};
use crate::trajectory::Trajectory;
use crate::workspace::{Stage, Workspace};

/// The metrics of one query.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QueryMetrics {
    pub query_id: String,
    pub participant: String,
    pub group: String,
    pub up_to_date: bool,
    pub trajectory: PathBuf,
    pub json: PathBuf,
    pub metrics: Metrics,
}

/// What `raul metrics` did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MetricsSummary {
    pub centerline_length_mm: Option<f64>,
    pub queries: Vec<QueryMetrics>,
    /// Queries without a trajectory yet (only when all queries were asked for).
    pub not_localized: Vec<String>,
    /// `metrics.csv` of the phantom.
    pub csv: PathBuf,
    /// `report.html` of the phantom (not written by a query task).
    #[serde(default)]
    pub report: Option<PathBuf>,
    pub warnings: Vec<String>,
}

/// `metrics.csv` of the workspace.
pub fn metrics_csv(ws: &Workspace) -> PathBuf {
    ws.root().join("metrics.csv")
}

/// The centerline length of `anatomy/centerline.json`, if it exists.
pub fn centerline_length(ws: &Workspace) -> Result<Option<f64>> {
    let p = ws.centerline_json();
    if !p.is_file() {
        return Ok(None);
    }
    let c: Centerline = read_json(&p)?;
    if !(c.total_length_mm.is_finite() && c.total_length_mm > 0.0) {
        return Err(Error::artifact(
            &p,
            format!(
                "total_length_mm is {}; rerun `raul centerline --force`",
                c.total_length_mm
            ),
        ));
    }
    Ok(Some(c.total_length_mm))
}

/// What the anatomy metrics need: the calyces of the centerline, and the CT surface for the
/// wall distance.
pub struct AnatomyInputs {
    pub map: CalyxMap,
    pub surface: Option<MeshSurface>,
}

/// The camera of a query's frames (`frames/<id>/frames.json`), for the inspected surface;
/// `None` when it is off or the frames are not there.
pub fn camera_view(ws: &Workspace, id: &str, on: bool) -> Option<CameraView> {
    if !on {
        return None;
    }
    let frames = crate::video::FrameSet::load(ws.frames_json(id).parent()?).ok()?;
    Some(CameraView {
        camera: frames.camera,
        fov: frames.fov,
    })
}

/// `queries/<id>/seen.ply`: the CT mesh coloured by what the scope saw.
pub fn seen_ply(ws: &Workspace, id: &str) -> PathBuf {
    ws.query_dir(id).join("seen.ply")
}

/// The anatomy inputs of the workspace: `None` without `anatomy/centerline.json`; the wall
/// distance only when `ct.mesh` reads.
pub fn anatomy_inputs(config: &PhantomConfig, ws: &Workspace) -> Result<Option<AnatomyInputs>> {
    let p = ws.centerline_json();
    if !p.is_file() {
        return Ok(None);
    }
    let c: Centerline = read_json(&p)?;
    let c = calyx_tree(config, ws, c)?;
    let frame = config
        .ct
        .as_ref()
        .map(|ct| ct.mesh_coordinates)
        .unwrap_or_default();
    let surface = match &config.ct {
        Some(ct) if ct.mesh.is_file() => Some(MeshSurface::read(&ct.mesh)?),
        _ => None,
    };
    let map = CalyxMap::new(&c, config.anatomy.calyx_entry, frame);
    Ok(Some(AnatomyInputs { map, surface }))
}

/// `anatomy/calyx_tree.json`: the tree the calyces are read from.
pub fn calyx_tree_json(ws: &Workspace) -> PathBuf {
    ws.root().join("anatomy").join("calyx_tree.json")
}

/// The centerline tree the calyces come from: its branches drawn through the middle of the
/// lumen to each cup's largest inscribed sphere (`paths = "inscribed"`), whatever
/// `[centerline] paths` is for the centerline length. A wavefront tree forks where its rings
/// part, about a lumen radius beyond the anatomical branching; measured on the synthetic truth
/// (README, "Calyces reached and missed") the inscribed tree places visits much closer to it.
/// Cached in `anatomy/calyx_tree.json` with its own stage record; without a readable CT mesh
/// the centerline itself.
fn calyx_tree(
    config: &PhantomConfig,
    ws: &Workspace,
    centerline: Centerline,
) -> Result<Centerline> {
    let Some(ct) = config.ct.as_ref().filter(|ct| ct.mesh.is_file()) else {
        return Ok(centerline);
    };
    if centerline.paths == crate::anatomy::CenterlinePaths::Inscribed {
        return Ok(centerline);
    }
    let options = calyx_tree_options(config);
    let path = calyx_tree_json(ws);
    let stage = calyx_tree_stage(config, ws, &ct.mesh)?;
    if stage.is_done() {
        if let Ok(c) = read_json::<Centerline>(&path) {
            return Ok(c);
        }
    }
    stage.invalidate()?;
    let origin = ct.ureter_origin_mm.map(nalgebra::Point3::from);
    let tree = crate::anatomy::centerline_from_file(&ct.mesh, origin, &options)?;
    tree.write_json(&path)?;
    stage.finish(&[&path])?;
    Ok(tree)
}

fn calyx_tree_options(config: &PhantomConfig) -> crate::anatomy::CenterlineOptions {
    let mut options = config.centerline.clone();
    options.paths = crate::anatomy::CenterlinePaths::Inscribed;
    options
}

fn calyx_tree_stage(config: &PhantomConfig, ws: &Workspace, mesh: &Path) -> Result<Stage> {
    let origin = config.ct.as_ref().and_then(|ct| ct.ureter_origin_mm);
    ws.stage(
        "calyx_tree",
        &[mesh],
        &(origin, &calyx_tree_options(config)),
    )
}

/// Whether the calyx tree the queries' anatomy metrics read is computed and current (true
/// when the phantom needs none: no readable CT mesh, or an inscribed centerline).
pub fn calyx_tree_current(config: &PhantomConfig, ws: &Workspace) -> Result<bool> {
    let Some(ct) = config.ct.as_ref().filter(|ct| ct.mesh.is_file()) else {
        return Ok(true);
    };
    let Ok(c) = read_json::<Centerline>(&ws.centerline_json()) else {
        return Ok(true);
    };
    if c.paths == crate::anatomy::CenterlinePaths::Inscribed {
        return Ok(true);
    }
    Ok(calyx_tree_stage(config, ws, &ct.mesh)?.is_done() && calyx_tree_json(ws).is_file())
}

/// `queries/<id>/anatomy.csv`: where each localized frame was (calyx, depth, pelvis, wall).
pub fn anatomy_csv(ws: &Workspace, id: &str) -> PathBuf {
    ws.query_dir(id).join("anatomy.csv")
}

fn write_anatomy_csv(path: &Path, map: &CalyxMap, places: &[FramePlace]) -> Result<()> {
    let mut s = String::from("frame,t_s,calyx,calyx_name,depth,in_pelvis,wall_mm\n");
    let f = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.4}"));
    for p in places {
        let (id, name) = p.calyx.map_or((String::new(), String::new()), |k| {
            (map.calyces[k].id.clone(), map.calyces[k].name.clone())
        });
        s += &format!(
            "{},{},{},\"{}\",{},{},{}\n",
            p.frame,
            p.t_s,
            id,
            name,
            f(p.depth),
            p.in_pelvis,
            f(p.wall_mm)
        );
    }
    crate::atomic::write_atomic(path, s.as_bytes())
}

/// The ground-truth poses of query `id` if the phantom is synthetic: `truth/<id>_poses.csv`
/// next to the config, as `raul synth` writes it.
pub fn truth_poses(config: &PhantomConfig, id: &str) -> Option<PathBuf> {
    let dir = config.source.parent()?;
    let p = dir.join("truth").join(format!("{id}_poses.csv"));
    p.is_file().then_some(p)
}

/// The metrics of one trajectory file (`Error::Input` naming it if it has no CT poses), with
/// the metrics of the truth of the same frames when `truth` (a `truth/<id>_poses.csv`) is
/// given.
pub fn metrics_of_file(
    trajectory: &Path,
    centerline_length_mm: Option<f64>,
    config: &PhantomConfig,
    truth: Option<&Path>,
    anatomy: Option<&AnatomyInputs>,
    view: Option<&CameraView>,
) -> Result<(Metrics, Vec<FramePlace>, Option<Vec<bool>>)> {
    let traj = Trajectory::read_csv(trajectory)?;
    let mut metrics = compute_metrics(&traj, centerline_length_mm, &config.metrics)
        .map_err(|e| e.for_trajectory(trajectory))?;
    let mut places = Vec::new();
    let mut seen = None;
    let an = &config.anatomy;
    let inspect = |t: &Trajectory, a: &AnatomyInputs| {
        let (s, v) = (a.surface.as_ref()?, view?);
        Some(inspected_surface(
            t,
            s,
            v,
            &a.map,
            an.inspect_max_distance_mm,
            an.inspect_max_incidence_deg,
            an.inspect_every_s,
        ))
    };
    if let Some(a) = anatomy {
        let (mut m, p) = anatomy_metrics(&traj, &a.map, a.surface.as_ref(), an);
        if let Some((summary, s)) = inspect(&traj, a) {
            m.inspected_surface = Some(summary);
            seen = Some(s);
        }
        metrics.anatomy = Some(m);
        places = p;
    }
    let Some(truth) = truth else {
        return Ok((metrics, places, seen));
    };
    let poses = crate::synth::truth::read_poses(truth)?;
    // Truth that does not cover the frames is another video's (a trajectory copied in by
    // hand): the trajectory's own metrics stand, without a truth block.
    let Some(truth_traj) = crate::synth::truth::trajectory_at_frames(&poses, &traj) else {
        tracing::warn!(
            "{} does not cover the frames of {} (t_s {:.3} to {:.3} s): not the truth of this video; no truth block",
            truth.display(),
            trajectory.display(),
            traj.frames.first().map_or(0.0, |f| f.t_s),
            traj.frames.last().map_or(0.0, |f| f.t_s)
        );
        return Ok((metrics, places, seen));
    };
    let mut truth_metrics = compute_metrics(&truth_traj, centerline_length_mm, &config.metrics)
        .map_err(|e| e.for_trajectory(truth))?;
    if let Some(a) = anatomy {
        let (mut m, _) = anatomy_metrics(&truth_traj, &a.map, a.surface.as_ref(), an);
        m.inspected_surface = inspect(&truth_traj, a).map(|x| x.0);
        truth_metrics.anatomy = Some(m);
    }
    Ok((
        crate::metrics::with_truth(metrics, truth_metrics),
        places,
        seen,
    ))
}

/// `raul metrics CONFIG [--query ID]`.
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    query: Option<&str>,
    force: bool,
) -> Result<MetricsSummary> {
    crate::pipeline::surface::ensure(config, ws, &crate::pipeline::Progress::none())?;
    let mut s = compute(config, ws, query, force)?;
    s.csv = write_phantom_csv(config, ws, &s.queries)?;
    // The report shows every query with metrics, not only the ones computed now.
    let all: Vec<QueryMetrics> = config
        .query
        .iter()
        .filter_map(|q| {
            s.queries
                .iter()
                .find(|m| m.query_id == q.id)
                .cloned()
                .or_else(|| {
                    read_json::<Metrics>(&ws.metrics_json(&q.id))
                        .ok()
                        .map(|metrics| QueryMetrics {
                            query_id: q.id.clone(),
                            participant: q.participant.clone(),
                            group: q.group.clone(),
                            up_to_date: true,
                            trajectory: ws.trajectory_csv(&q.id),
                            json: ws.metrics_json(&q.id),
                            metrics,
                        })
                })
        })
        .collect();
    s.report = Some(crate::pipeline::report::write(config, ws, &all)?);
    Ok(s)
}

/// [`run`] for one query without the phantom's `metrics.csv` (which holds every query): what
/// a query task of a cluster writes, its own files only. The study job writes the CSV.
pub fn run_query_only(
    config: &PhantomConfig,
    ws: &Workspace,
    query: &str,
    force: bool,
) -> Result<MetricsSummary> {
    compute(config, ws, Some(query), force)
}

/// The metrics of `query` (or every localized query), computed where not up to date.
fn compute(
    config: &PhantomConfig,
    ws: &Workspace,
    query: Option<&str>,
    force: bool,
) -> Result<MetricsSummary> {
    let ids: Vec<&str> = match query {
        Some(id) => vec![config.query_by_id(id)?.id.as_str()],
        None => config.query.iter().map(|q| q.id.as_str()).collect(),
    };
    let centerline = centerline_length(ws)?;
    let anatomy = anatomy_inputs(config, ws)?;
    let mut warnings = Vec::new();
    if centerline.is_none() {
        warnings.push(format!(
            "no {}: L_norm and T_adj need the centerline; run `raul centerline {}`",
            ws.centerline_json().display(),
            config.source.display()
        ));
    }
    let mut todo = Vec::new();
    let mut not_localized = Vec::new();
    for id in ids {
        let q = config
            .query
            .iter()
            .find(|q| q.id == id)
            .ok_or_else(|| Error::Internal(format!("query {id} vanished")))?;
        let trajectory = ws.trajectory_csv(id);
        if !trajectory.is_file() {
            if query.is_some() {
                return Err(Error::input(
                    &trajectory,
                    format!(
                        "no trajectory; run `raul localize {} --query {id}` first",
                        config.source.display()
                    ),
                ));
            }
            not_localized.push(id.to_string());
            continue;
        }
        // Its latest localization failed: the trajectory on disk is an earlier one's.
        if let Some(f) = crate::pipeline::localize::latest_failure(ws, id) {
            let message = format!(
                "query {id}: its latest localization failed ({}); the earlier trajectory is kept \
                 but not used. Fix it and run `raul localize {} --query {id}` again",
                f.error,
                config.source.display()
            );
            if query.is_some() {
                return Err(Error::input(ws.query_dir(id).join("failed.json"), message));
            }
            warnings.push(message);
            not_localized.push(id.to_string());
            continue;
        }
        todo.push((q, trajectory));
    }
    // One query per core (the inspected surface casts rays over the CT mesh for every
    // frame); the results in config order, the first error in that order returned.
    let queries = todo
        .into_par_iter()
        .map(|(q, trajectory)| {
            query_metrics(
                config,
                ws,
                q,
                trajectory,
                centerline,
                anatomy.as_ref(),
                force,
            )
        })
        .collect::<Vec<_>>()
        .into_iter()
        .collect::<Result<Vec<_>>>()?;
    if queries.is_empty() {
        return Err(Error::input(
            ws.root().join("queries"),
            format!(
                "no query is localized yet; run `raul localize {} --all` first",
                config.source.display()
            ),
        ));
    }

    Ok(MetricsSummary {
        centerline_length_mm: centerline,
        queries,
        not_localized,
        csv: metrics_csv(ws),
        report: None,
        warnings,
    })
}

/// The metrics of one localized query: from its stage record when up to date, else computed
/// and written (`metrics.json`, with the anatomy `anatomy.csv` and `seen.ply`).
fn query_metrics(
    config: &PhantomConfig,
    ws: &Workspace,
    q: &crate::config::QueryVideo,
    trajectory: PathBuf,
    centerline: Option<f64>,
    anatomy: Option<&AnatomyInputs>,
    force: bool,
) -> Result<QueryMetrics> {
    let id = q.id.as_str();
    let json = ws.metrics_json(id);
    let centerline_json = ws.centerline_json();
    let truth = truth_poses(config, id);
    let mut inputs: Vec<&Path> = vec![&trajectory];
    if centerline.is_some() {
        inputs.push(&centerline_json);
    }
    let tree_json = calyx_tree_json(ws);
    if anatomy.is_some() && tree_json.is_file() {
        inputs.push(&tree_json);
    }
    let mesh = config.ct.as_ref().map(|ct| ct.mesh.as_path());
    let frames_json = ws.frames_json(id);
    if let (Some(m), Some(a)) = (mesh, anatomy) {
        if a.surface.is_some() {
            inputs.push(m);
            // The camera of the inspected surface.
            if config.anatomy.inspect_every_s > 0.0 && frames_json.is_file() {
                inputs.push(&frames_json);
            }
        }
    }
    if let Some(t) = &truth {
        inputs.push(t);
    }
    let stage = ws.stage(
        &format!("queries/{id}/metrics"),
        &inputs,
        // The last element: the stage's version (2: with the Slicer curve and path PLY; 3: a
        // gap has to reach a calyx's entry, not only its fork, to leave it unknown).
        &(&config.metrics, centerline, &config.anatomy, 3),
    )?;
    if !force && stage.is_done() {
        if let Ok(metrics) = read_json::<Metrics>(&json) {
            return Ok(QueryMetrics {
                query_id: id.to_string(),
                participant: q.participant.clone(),
                group: q.group.clone(),
                up_to_date: true,
                trajectory,
                json,
                metrics,
            });
        }
    }
    stage.invalidate()?;
    let view = camera_view(ws, id, config.anatomy.inspect_every_s > 0.0);
    let (metrics, places, seen) = metrics_of_file(
        &trajectory,
        centerline,
        config,
        truth.as_deref(),
        anatomy,
        view.as_ref(),
    )?;
    let mut outputs = vec![json.clone()];
    if let Some(a) = anatomy {
        let csv = anatomy_csv(ws, id);
        write_anatomy_csv(&csv, &a.map, &places)?;
        outputs.push(csv);
        if let (Some(s), Some(seen)) = (&a.surface, &seen) {
            let ply = seen_ply(ws, id);
            write_seen_ply(&ply, s, seen)?;
            outputs.push(ply);
        }
    }
    if let Some(ct) = &config.ct {
        outputs.extend(write_path_views(ws, id, &trajectory, ct.mesh_coordinates)?);
    }
    write_metrics_json(&json, &metrics)?;
    let outputs: Vec<&Path> = outputs.iter().map(|p| p.as_path()).collect();
    stage.finish(&outputs)?;
    Ok(QueryMetrics {
        query_id: id.to_string(),
        participant: q.participant.clone(),
        group: q.group.clone(),
        up_to_date: false,
        trajectory,
        json,
        metrics,
    })
}

/// `queries/<id>/trajectory.mrk.json`: the localized camera path as a 3D Slicer markups curve.
pub fn markups_curve(ws: &Workspace, id: &str) -> PathBuf {
    ws.query_dir(id).join("trajectory.mrk.json")
}

/// `queries/<id>/trajectory_ct.ply`: the localized camera path as a PLY polyline.
pub fn path_ply(ws: &Workspace, id: &str) -> PathBuf {
    ws.query_dir(id).join("trajectory_ct.ply")
}

/// Unlocalized stretches longer than this (s) break the PLY polyline.
const PATH_BREAK_S: f64 = 0.5;

/// The trajectory in the CT frame for viewers: a Slicer markups curve (one control point per
/// localized frame, labelled with its time, the camera's axes as its orientation; in the mesh's
/// coordinate system) and a PLY polyline broken where frames were not localized for more
/// than [`PATH_BREAK_S`]. Nothing is written for a trajectory without CT poses.
fn write_path_views(
    ws: &Workspace,
    id: &str,
    trajectory: &Path,
    frame: crate::config::AnatomicalFrame,
) -> Result<Vec<PathBuf>> {
    let t = Trajectory::read_csv(trajectory)?;
    let mut points = Vec::new();
    let mut curve = Vec::new();
    let mut edges = Vec::new();
    let mut last_t: Option<f64> = None;
    for f in &t.frames {
        let Some(pose) = f.localization.and_then(|l| l.camera_to_ct.map(|p| (l, p))) else {
            continue;
        };
        let (l, p) = pose;
        if let Some(prev) = last_t {
            if f.t_s - prev <= PATH_BREAK_S + 1e-9 {
                edges.push([points.len() as u32 - 1, points.len() as u32]);
            }
        }
        last_t = Some(f.t_s);
        points.push(p.center());
        curve.push(crate::slicer::CurvePoint {
            label: format!("{:.2} s", f.t_s),
            description: format!("frame {}, {}", f.frame, l.stage.as_str()),
            position_mm: p.center(),
            orientation: p.rotation().to_rotation_matrix().into_inner(),
        });
    }
    if points.is_empty() {
        return Ok(Vec::new());
    }
    let (mrk, ply) = (markups_curve(ws, id), path_ply(ws, id));
    crate::slicer::write_markups_curve(&mrk, &format!("{id} trajectory"), frame, &curve)?;
    crate::geometry::ply::write_polyline(&ply, &points, &edges)?;
    Ok(vec![mrk, ply])
}

/// `metrics.csv`: every query of the config that has metrics, in config order (those not
/// computed in this run from their metrics.json).
fn write_phantom_csv(
    config: &PhantomConfig,
    ws: &Workspace,
    queries: &[QueryMetrics],
) -> Result<PathBuf> {
    let mut all: Vec<(String, String, String, Metrics)> = Vec::new();
    for q in &config.query {
        if let Some(m) = queries.iter().find(|m| m.query_id == q.id) {
            all.push((
                q.id.clone(),
                q.participant.clone(),
                q.group.clone(),
                m.metrics.clone(),
            ));
        } else if let Ok(m) = read_json::<Metrics>(&ws.metrics_json(&q.id)) {
            all.push((q.id.clone(), q.participant.clone(), q.group.clone(), m));
        }
    }
    let rows: Vec<MetricsRow> = all
        .iter()
        .map(|(id, p, g, m)| MetricsRow {
            query_id: id,
            participant: p,
            group: g,
            metrics: m,
        })
        .collect();
    let csv = metrics_csv(ws);
    write_metrics_csv(&csv, &rows)?;
    Ok(csv)
}

/// A small text table of the metrics (one row per query).
pub fn table(summary: &MetricsSummary) -> String {
    let opt = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |x| format!("{x:.p$}"));
    let mut s = format!(
        "{:<10} {:<10} {:<10} {:>7} {:>9} {:>7} {:>9} {:>7} {:>7} {:>9} {:>17} {:>10}\n",
        "query",
        "participant",
        "group",
        "T s",
        "L mm",
        "L_norm",
        "T_adj s/mm",
        "LDLJ_t",
        "LDLJ_a",
        "localized",
        "calyces v/m/?",
        "wall<thr s"
    );
    let calyces = |m: &Metrics| {
        m.anatomy.as_ref().map_or("-".to_string(), |a| {
            format!(
                "{}/{}/{} of {}",
                a.calyces_visited, a.calyces_missed, a.calyces_unknown, a.calyces_total
            )
        })
    };
    let wall = |m: &Metrics| {
        m.anatomy
            .as_ref()
            .and_then(|a| a.wall.as_ref())
            .map_or("-".to_string(), |w| format!("{:.1}", w.close_s))
    };
    for q in &summary.queries {
        let m = &q.metrics;
        s += &format!(
            "{:<10} {:<10} {:<10} {:>7.2} {:>9.2} {:>7} {:>9} {:>7} {:>7} {:>9} {:>17} {:>10}\n",
            q.query_id,
            q.participant,
            q.group,
            m.duration_s,
            m.path_length_mm,
            opt(m.path_length_norm, 3),
            opt(m.duration_adj_s_per_mm, 4),
            opt(m.ldlj_t, 2),
            opt(m.ldlj_a, 2),
            format!("{}/{}", m.frames.localized, m.frames.total),
            calyces(m),
            wall(m),
        );
        if let Some(t) = &m.truth {
            s += &format!(
                "{:<10} {:<10} {:<10} {:>7.2} {:>9.2} {:>7} {:>9} {:>7} {:>7} {:>9} {:>17} {:>10}\n",
                "  truth",
                "",
                "",
                t.duration_s,
                t.path_length_mm,
                opt(t.path_length_norm, 3),
                opt(t.duration_adj_s_per_mm, 4),
                opt(t.ldlj_t, 2),
                opt(t.ldlj_a, 2),
                format!("{}/{}", t.frames.localized, t.frames.total),
                calyces(t),
                wall(t),
            );
        }
    }
    s
}
