//! `raul evaluate`: accuracy of the query trajectories against their EM tracking exports
//! (DESIGN.md §6; `crate::evaluation`). Per query with `em` in the config: reads
//! `queries/<id>/trajectory.csv` (CT poses, mm) and the export, writes
//! `queries/<id>/evaluation.json` and the per-frame errors `queries/<id>/evaluation_frames.csv`.
//! The reference's reconstruction accuracy (mean point error, HD95) is copied from
//! `registration/model_to_ct.json`.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::atomic::{read_json, write_atomic_with, write_json_atomic};
use crate::config::{PhantomConfig, QueryVideo};
use crate::error::{Error, Result};
use crate::evaluation::em::{read_em_export, EmLayout, EmTrack};
use crate::evaluation::sync::{estimate_offset, SyncOptions};
use crate::evaluation::{
    evaluate_trajectory, write_errors_csv, Alignment, ErrorStats, EvaluationError, FrameCounts,
    SensorToCamera,
};
use crate::pipeline::register::RegistrationFile;
use crate::trajectory::Trajectory;
use crate::workspace::Workspace;

/// The per-frame error CSV of a query.
pub fn evaluation_csv(ws: &Workspace, query_id: &str) -> PathBuf {
    ws.query_dir(query_id).join("evaluation_frames.csv")
}

/// The EM track of a query as TUM (`timestamp tx ty tz qx qy qz qw`, EM time, tracker frame,
/// mm), for `evo_ape` against `trajectory.tum` (`--t_offset em_time_offset_s`).
pub fn em_tum(ws: &Workspace, query_id: &str) -> PathBuf {
    ws.query_dir(query_id).join("em.tum")
}

/// Write the usable samples of an EM track as TUM.
pub fn write_em_tum(path: &Path, track: &EmTrack) -> Result<()> {
    write_atomic_with(path, |w| {
        for (t, p) in track.times_s.iter().zip(&track.poses) {
            let q = p.rotation.into_inner();
            let x = p.position_mm;
            writeln!(
                w,
                "{t} {} {} {} {} {} {} {}",
                x.x, x.y, x.z, q.i, q.j, q.k, q.w
            )?;
        }
        Ok(())
    })
}

/// Which EM data the evaluation used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmSource {
    pub path: PathBuf,
    pub layout: EmLayout,
    pub tool: String,
    pub port: String,
    /// `column` (the export's time column) or `frame_rate` (frame / rate_hz).
    pub time_source: String,
    pub rate_hz: f64,
    pub rows: usize,
    pub rows_with_pose: usize,
    /// Rows without a pose, by state.
    pub missing_by_state: BTreeMap<String, usize>,
    pub duplicate_frames: usize,
}

/// The time offset used, and the one estimated from the speed profiles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TimeOffset {
    /// `query[i].em_time_offset_s`: EM time = video time + offset. Used for the errors.
    pub configured_s: f64,
    /// The offset maximising the correlation of the speed profiles (if estimated and found).
    pub estimated_s: Option<f64>,
    pub estimated_minus_configured_s: Option<f64>,
    pub correlation: Option<f64>,
    /// Video speed samples the correlation is over.
    pub correlation_samples: Option<usize>,
    /// The searched interval.
    pub searched_s: Option<[f64; 2]>,
    /// Translation RMSE (SE3) had the estimate been used (mm).
    pub translation_rmse_at_estimate_mm: Option<f64>,
}

/// The reference reconstruction's accuracy after ICP (from the CT registration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReconstructionAccuracy {
    pub mean_point_error_mm: f64,
    pub hd95_mm: f64,
    pub convention: String,
    pub source: PathBuf,
}

/// `queries/<id>/evaluation.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub query_id: String,
    pub trajectory: PathBuf,
    /// Localized / all frames of the clip.
    pub coverage: f64,
    /// SE3-aligned translation error (mm).
    pub translation_rmse_mm: f64,
    pub translation_max_mm: f64,
    /// Viewing-direction error, roll excluded (degrees).
    pub rotation_rmse_deg: f64,
    pub frames: FrameCounts,
    pub se3: Alignment,
    pub sim3: Alignment,
    pub viewing_direction_error_deg: ErrorStats,
    pub sensor_to_camera: SensorToCamera,
    pub time_offset: TimeOffset,
    pub em: EmSource,
    pub reconstruction: Option<ReconstructionAccuracy>,
    pub errors_csv: PathBuf,
    /// The EM track as TUM, for `evo_ape` (if written).
    pub em_tum: Option<PathBuf>,
    /// The SE3 translation error split by how each frame was placed (the trajectory's
    /// `stage` column): can the frames only the query's own links placed be trusted?
    #[serde(default)]
    pub by_route: BTreeMap<String, RouteErrors>,
    /// Share of the frames matched to EM whose SE3 translation error is above 5 mm (%).
    #[serde(default)]
    pub over_5mm_pct: f64,
    pub conventions: BTreeMap<String, String>,
    pub warnings: Vec<String>,
}

/// Errors of the frames placed by one route.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RouteErrors {
    /// Localized frames of this route.
    pub frames: usize,
    /// Of them, paired with an EM pose.
    pub matched_to_em: usize,
    pub translation_rmse_mm: Option<f64>,
    pub translation_max_mm: Option<f64>,
    /// Frames with an SE3 translation error above 5 mm.
    pub over_5mm: usize,
}

/// Per route (stage name): frames, and the SE3 translation errors of those paired with EM.
pub fn errors_by_route(
    traj: &Trajectory,
    per_frame: &[crate::evaluation::FrameError],
) -> BTreeMap<String, RouteErrors> {
    let error_of: std::collections::HashMap<&str, f64> = per_frame
        .iter()
        .filter_map(|f| f.translation_error_mm.map(|e| (f.frame.as_str(), e)))
        .collect();
    let mut out: BTreeMap<String, (RouteErrors, f64)> = BTreeMap::new();
    for f in &traj.frames {
        let Some(l) = &f.localization else { continue };
        let (r, sq) = out.entry(l.stage.as_str().to_string()).or_default();
        r.frames += 1;
        if let Some(&e) = error_of.get(f.frame.as_str()) {
            r.matched_to_em += 1;
            *sq += e * e;
            r.translation_max_mm = Some(r.translation_max_mm.map_or(e, |m| m.max(e)));
            r.over_5mm += usize::from(e > 5.0);
        }
    }
    out.into_iter()
        .map(|(k, (mut r, sq))| {
            if r.matched_to_em > 0 {
                r.translation_rmse_mm = Some((sq / r.matched_to_em as f64).sqrt());
            }
            (k, r)
        })
        .collect()
}

fn conventions(max_time_diff_s: f64) -> BTreeMap<String, String> {
    [
        ("time", "EM time = video time + em_time_offset_s; a localized frame is paired with the EM pose linearly interpolated between the usable samples around its EM time, both at most max_time_diff_s away".to_string()),
        ("max_time_diff_s", max_time_diff_s.to_string()),
        ("alignment", "Umeyama of the localized camera centres (CT, mm) onto the EM positions (tracker, mm), positions only (as evo_ape -a / -as); se3 = rigid (the headline numbers), sim3 = with scale".to_string()),
        ("translation_error", "per frame ‖s R c + t − e‖ (mm), evo's APE trans_part".to_string()),
        ("rotation_error", "per frame angle between the sensor axis predicted by the camera (R_align R_camera a) and the measured sensor axis; a = constant sensor axis in camera coordinates, least squares; roll excluded (5-DOF sensor); a constant tilt is absorbed by a".to_string()),
        ("coverage", "localized frames / all frames of the clip".to_string()),
        ("errors_csv_frame", "positions in CT (mm); EM positions mapped into CT by the inverse SE3 alignment".to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The reconstruction accuracy of `registration/model_to_ct.json`, if it exists.
pub fn reconstruction_accuracy(ws: &Workspace) -> Result<Option<ReconstructionAccuracy>> {
    let p = ws.model_to_ct_json();
    if !p.is_file() {
        return Ok(None);
    }
    let f = RegistrationFile::read(&p)?;
    let a = &f.registration.accuracy;
    Ok(Some(ReconstructionAccuracy {
        mean_point_error_mm: a.mean_point_error_mm,
        hd95_mm: a.hd95_mm,
        convention: a.convention.clone(),
        source: p,
    }))
}

/// Where [`evaluate_file`] writes.
#[derive(Debug, Clone)]
pub struct EvaluationOutputs {
    pub json: PathBuf,
    pub csv: PathBuf,
    /// The EM track as TUM (none: not written).
    pub em_tum: Option<PathBuf>,
}

/// Evaluate one trajectory file of `query` against its EM export (also for the ablation's
/// variant trajectories).
pub fn evaluate_file(
    config: &PhantomConfig,
    ws: &Workspace,
    query: &QueryVideo,
    trajectory: &Path,
    out: &EvaluationOutputs,
) -> Result<Evaluation> {
    let (json, csv) = (&out.json, &out.csv);
    let opts = &config.evaluation;
    let em_path = query.em.as_ref().ok_or_else(|| {
        Error::config(
            &config.source,
            format!("query[{}].em", query.id),
            "no EM export for this query",
        )
    })?;
    let export = read_em_export(em_path)?;
    let tool = export.tool(opts.em_tool.as_deref())?;
    let track = tool.track(em_path, opts.em_time, opts.em_rate_hz)?;
    let traj = Trajectory::read_csv(trajectory)?;
    let offset = query.em_time_offset_s;
    let as_input = |e: EvaluationError| match e {
        EvaluationError::MissingCtPose(m) => Error::input(trajectory, m.to_string()),
        other => Error::input(trajectory, format!("{other} (EM: {})", em_path.display())),
    };
    let errors =
        evaluate_trajectory(&traj, &track, offset, opts.max_time_diff_s).map_err(as_input)?;
    let mut warnings = Vec::new();

    let mut time_offset = TimeOffset {
        configured_s: offset,
        estimated_s: None,
        estimated_minus_configured_s: None,
        correlation: None,
        correlation_samples: None,
        searched_s: None,
        translation_rmse_at_estimate_mm: None,
    };
    if opts.estimate_offset {
        let samples = traj
            .localized_samples()
            .map_err(|m| Error::input(trajectory, m.to_string()))?;
        let vt: Vec<f64> = samples.iter().map(|s| s.t_s).collect();
        let vp: Vec<Vector3<f64>> = samples.iter().map(|s| s.position.coords).collect();
        let ep: Vec<Vector3<f64>> = track.poses.iter().map(|p| p.position_mm).collect();
        let sync = SyncOptions::default();
        match estimate_offset(
            &vt,
            &vp,
            &track.times_s,
            &ep,
            offset,
            opts.offset_search_s,
            &sync,
        ) {
            Some(est) => {
                time_offset.estimated_s = Some(est.offset_s);
                time_offset.estimated_minus_configured_s = Some(est.offset_s - offset);
                time_offset.correlation = Some(est.correlation);
                time_offset.correlation_samples = Some(est.samples);
                time_offset.searched_s = Some(est.searched_s);
                time_offset.translation_rmse_at_estimate_mm =
                    evaluate_trajectory(&traj, &track, est.offset_s, opts.max_time_diff_s)
                        .ok()
                        .map(|e| e.se3.translation_error_mm.rmse);
                if (est.offset_s - offset).abs() > 0.1 {
                    warnings.push(format!(
                        "the speed profiles suggest an EM time offset of {:.3} s (correlation {:.3}), {:+.3} s from the configured {offset} s; check query.em_time_offset_s",
                        est.offset_s,
                        est.correlation,
                        est.offset_s - offset
                    ));
                }
            }
            None => warnings.push(format!(
                "no time offset estimate: the speed profiles do not overlap enough within {offset} ± {} s",
                opts.offset_search_s
            )),
        }
    }
    if errors.frames.localized_without_em > 0 {
        warnings.push(format!(
            "{} localized frame(s) have no EM sample at their EM time (EM gap or outside the recording) and are not in the errors",
            errors.frames.localized_without_em
        ));
    }
    let reconstruction = reconstruction_accuracy(ws)?;
    if reconstruction.is_none() {
        warnings.push(format!(
            "no {}: the reconstruction accuracy needs `raul register`",
            ws.model_to_ct_json().display()
        ));
    }
    write_errors_csv(csv, &errors.per_frame)?;
    let by_route = errors_by_route(&traj, &errors.per_frame);
    let matched: Vec<f64> = errors
        .per_frame
        .iter()
        .filter_map(|f| f.translation_error_mm)
        .collect();
    let over_5mm_pct =
        100.0 * matched.iter().filter(|&&e| e > 5.0).count() as f64 / matched.len().max(1) as f64;
    if let Some(p) = &out.em_tum {
        write_em_tum(p, &track)?;
    }
    let evaluation = Evaluation {
        query_id: query.id.clone(),
        trajectory: trajectory.to_path_buf(),
        coverage: errors.coverage,
        translation_rmse_mm: errors.se3.translation_error_mm.rmse,
        translation_max_mm: errors.se3.translation_error_mm.max,
        rotation_rmse_deg: errors.viewing_direction_error_deg.rmse,
        frames: errors.frames,
        se3: errors.se3,
        sim3: errors.sim3,
        viewing_direction_error_deg: errors.viewing_direction_error_deg,
        sensor_to_camera: errors.sensor_to_camera,
        time_offset,
        em: EmSource {
            path: em_path.clone(),
            layout: export.layout,
            tool: tool.name.clone(),
            port: tool.port.clone(),
            time_source: track.time_source.clone(),
            rate_hz: opts.em_rate_hz,
            rows: track.rows,
            rows_with_pose: tool.num_with_pose(),
            missing_by_state: track.missing_by_state.clone(),
            duplicate_frames: track.duplicate_frames,
        },
        reconstruction,
        by_route,
        over_5mm_pct,
        errors_csv: csv.to_path_buf(),
        em_tum: out.em_tum.clone(),
        conventions: conventions(opts.max_time_diff_s),
        warnings,
    };
    write_json_atomic(json, &evaluation)?;
    Ok(evaluation)
}

/// The evaluation of one query.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QueryEvaluation {
    pub query_id: String,
    pub up_to_date: bool,
    pub json: PathBuf,
    pub evaluation: Evaluation,
}

/// What `raul evaluate` did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvaluateSummary {
    pub queries: Vec<QueryEvaluation>,
    /// Queries without an EM export in the config.
    pub without_em: Vec<String>,
    /// Queries with an EM export but no trajectory yet (only when all were asked for).
    pub not_localized: Vec<String>,
}

/// `raul evaluate CONFIG [--query ID]`.
pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    query: Option<&str>,
    force: bool,
) -> Result<EvaluateSummary> {
    let queries: Vec<&QueryVideo> = match query {
        Some(id) => vec![config.query_by_id(id)?],
        None => config.query.iter().collect(),
    };
    let mut summary = EvaluateSummary {
        queries: Vec::new(),
        without_em: Vec::new(),
        not_localized: Vec::new(),
    };
    for (i, q) in config.query.iter().enumerate() {
        if !queries.iter().any(|x| x.id == q.id) {
            continue;
        }
        let Some(em) = &q.em else {
            if query.is_some() {
                return Err(Error::config(
                    &config.source,
                    format!("query[{i}].em"),
                    format!("query \"{}\" has no EM export to evaluate against", q.id),
                ));
            }
            summary.without_em.push(q.id.clone());
            continue;
        };
        let trajectory = ws.trajectory_csv(&q.id);
        if !trajectory.is_file() {
            if query.is_some() {
                return Err(Error::input(
                    &trajectory,
                    format!(
                        "no trajectory; run `raul localize {} --query {}` first",
                        config.source.display(),
                        q.id
                    ),
                ));
            }
            summary.not_localized.push(q.id.clone());
            continue;
        }
        // Its latest localization failed: the trajectory on disk is an earlier one's.
        if let Some(f) = crate::pipeline::localize::latest_failure(ws, &q.id) {
            if query.is_some() {
                return Err(Error::input(
                    ws.query_dir(&q.id).join("failed.json"),
                    format!(
                        "query {}: its latest localization failed ({}); the earlier trajectory \
                         is kept but not evaluated",
                        q.id, f.error
                    ),
                ));
            }
            summary.not_localized.push(q.id.clone());
            continue;
        }
        let json = ws.evaluation_json(&q.id);
        let csv = evaluation_csv(ws, &q.id);
        let registration = ws.model_to_ct_json();
        let mut inputs: Vec<&Path> = vec![&trajectory, em];
        if registration.is_file() {
            inputs.push(&registration);
        }
        let stage = ws.stage(
            &format!("queries/{}/evaluation", q.id),
            &inputs,
            &(&config.evaluation, q.em_time_offset_s),
        )?;
        if !force && stage.is_done() {
            if let Ok(evaluation) = read_json::<Evaluation>(&json) {
                summary.queries.push(QueryEvaluation {
                    query_id: q.id.clone(),
                    up_to_date: true,
                    json,
                    evaluation,
                });
                continue;
            }
        }
        stage.invalidate()?;
        let out = EvaluationOutputs {
            json: json.clone(),
            csv: csv.clone(),
            em_tum: Some(em_tum(ws, &q.id)),
        };
        let evaluation = evaluate_file(config, ws, q, &trajectory, &out)?;
        stage.finish(&[&json, &csv, &em_tum(ws, &q.id)])?;
        summary.queries.push(QueryEvaluation {
            query_id: q.id.clone(),
            up_to_date: false,
            json,
            evaluation,
        });
    }
    if summary.queries.is_empty() {
        let m = if summary.without_em.len() == queries.len() {
            "no query has an EM export (query.em in the config)".to_string()
        } else {
            format!(
                "no query with an EM export is localized yet; run `raul localize {} --all` first",
                config.source.display()
            )
        };
        return Err(Error::input(&config.source, m));
    }
    Ok(summary)
}

/// A small text table (one row per query).
pub fn table(s: &EvaluateSummary) -> String {
    let mut out = format!(
        "{:<10} {:>9} {:>11} {:>10} {:>10} {:>11} {:>9} {:>10} {:>10}\n",
        "query",
        "coverage",
        "trans RMSE",
        "trans max",
        "rot RMSE",
        "sim3 RMSE",
        "matched",
        "offset s",
        "estimate s"
    );
    for q in &s.queries {
        let e = &q.evaluation;
        out += &format!(
            "{:<10} {:>8.1}% {:>8.3} mm {:>7.3} mm {:>6.2} deg {:>8.3} mm {:>9} {:>10.3} {:>10}\n",
            q.query_id,
            100.0 * e.coverage,
            e.translation_rmse_mm,
            e.translation_max_mm,
            e.rotation_rmse_deg,
            e.sim3.translation_error_mm.rmse,
            format!("{}/{}", e.frames.matched_to_em, e.frames.total),
            e.time_offset.configured_s,
            e.time_offset
                .estimated_s
                .map_or("-".to_string(), |x| format!("{x:.3}")),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const CONFIG: &str = r#"
[phantom]
name = "p"
[camera]
model = "PINHOLE"
params = [200.0, 200.0, 160.0, 160.0]
width = 320
height = 320
[reference]
video = "ref.mp4"
"#;

    #[test]
    fn evaluation_section_defaults_and_errors_name_the_key() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("ref.mp4"), b"x").unwrap();
        let parse = |extra: &str| {
            PhantomConfig::from_toml(&format!("{CONFIG}{extra}"), &d.path().join("p.toml"))
        };
        let c = parse("").unwrap();
        assert_eq!(c.evaluation, crate::config::EvaluationOptions::default());
        assert!(c.evaluation.estimate_offset && c.evaluation.em_rate_hz == 40.0);
        let c = parse("[evaluation]\nem_tool = \"0x0A\"\nem_time = \"frame\"\n").unwrap();
        assert_eq!(c.evaluation.em_tool.as_deref(), Some("0x0A"));
        assert_eq!(
            c.evaluation.em_time,
            crate::evaluation::em::EmTimeSource::Frame
        );
        for (extra, key) in [
            ("[evaluation]\nem_rate_hz = 0.0\n", "evaluation.em_rate_hz"),
            (
                "[evaluation]\nmax_time_diff_s = -1.0\n",
                "evaluation.max_time_diff_s",
            ),
            ("[evaluation]\nem_time = \"clock\"\n", "evaluation.em_time"),
            ("[evaluation]\nem_tools = \"x\"\n", "evaluation"),
        ] {
            let e = parse(extra).unwrap_err();
            assert_eq!(e.exit_code(), 2);
            assert!(e.to_string().contains(key), "{key}: {e}");
        }
    }
}
