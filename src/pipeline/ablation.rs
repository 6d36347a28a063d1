//! `raul ablation CONFIG... --out DIR`: the paper's Table I. For every query with an EM export
//! of the given phantoms, three configurations on the same video:
//! - `sfm`: plain structure from motion on the query alone (`raul baseline`), largest model;
//! - `reference`: localized against the reference, no rotation refinement;
//! - `reference+rotation`: the same with rotation refinement (Stage 2).
//!
//! Each is evaluated against the EM track (`raul evaluate`'s conventions). The baseline's model
//! has its own arbitrary scale and frame, so its errors come from the Sim3 alignment; the
//! reference-assisted rows use the rigid SE3 alignment of the trajectory in CT millimetres
//! (their Sim3 numbers are in the CSV too). Mean point error and HD95 are the reference
//! reconstruction's, from the CT registration (the baseline's own model is not registered to
//! the CT, so it has none).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::atomic::{write_atomic, write_json_atomic};
use crate::colmap::runner::Colmap;
use crate::config::{LocalizationStrategy, PhantomConfig, QueryVideo};
use crate::error::{Error, Result};
use crate::evaluation::em::read_em_export;
use crate::evaluation::evaluate_trajectory;
use crate::geometry::sim3::Sim3;
use crate::pipeline::evaluate::{self, EvaluationOutputs, RouteErrors};
use crate::pipeline::localize::{self, LocalizeRequest, QueryPaths};
use crate::pipeline::{baseline, Progress};
use crate::trajectory::Trajectory;
use crate::workspace::Workspace;

/// The paper's three rows; the reference-assisted ones use the configured strategy.
pub const CONFIGURATIONS: [&str; 3] = ["sfm", "reference", "reference+rotation"];

/// One row of Table I: what runs on each query.
#[derive(Debug, Clone, PartialEq)]
pub enum Configuration {
    /// Plain SfM on the query alone.
    Sfm,
    /// Localized against the reference.
    Localize {
        strategy: LocalizationStrategy,
        rotation: bool,
    },
}

/// The rows for a phantom: the paper's three with the configured strategy, then
/// `<strategy>+rotation` for every other strategy asked for, in order.
pub fn configurations(
    configured: LocalizationStrategy,
    also: &[LocalizationStrategy],
) -> Vec<(String, Configuration)> {
    let mut v = vec![
        (CONFIGURATIONS[0].to_string(), Configuration::Sfm),
        (
            CONFIGURATIONS[1].to_string(),
            Configuration::Localize {
                strategy: configured,
                rotation: false,
            },
        ),
        (
            CONFIGURATIONS[2].to_string(),
            Configuration::Localize {
                strategy: configured,
                rotation: true,
            },
        ),
    ];
    for &s in also {
        let name = format!("{}+rotation", s.as_str());
        if s != configured && !v.iter().any(|(n, _)| *n == name) {
            v.push((
                name,
                Configuration::Localize {
                    strategy: s,
                    rotation: true,
                },
            ));
        }
    }
    v
}

/// One exploration under one configuration.
#[derive(Debug, Clone, Serialize)]
pub struct AblationRow {
    pub phantom: String,
    pub query: String,
    pub group: String,
    pub configuration: String,
    pub frames: usize,
    pub localized: usize,
    pub coverage_pct: f64,
    /// The headline alignment: `sim3` for the baseline, `se3` otherwise.
    pub alignment: String,
    pub translation_rmse_mm: f64,
    pub translation_max_mm: f64,
    pub translation_rmse_sim3_mm: f64,
    pub rotation_rmse_deg: f64,
    /// Share of the frames paired with EM whose translation error is above 5 mm (%).
    pub over_5mm_pct: f64,
    /// Localization (or plain SfM) seconds per query frame, as the run recorded them.
    pub seconds_per_frame: Option<f64>,
    /// The strategy of a reference-assisted row.
    pub strategy: Option<String>,
    /// Frames and errors per route (`stage` of the trajectory).
    pub by_route: BTreeMap<String, RouteErrors>,
    pub mean_point_error_mm: Option<f64>,
    pub hd95_mm: Option<f64>,
    /// Frames plain SfM holds in any of its models (largest or not, same inlier rule): for
    /// the `sfm` row how many; for the others how many of them this row did not localize.
    pub sfm_all_models: Option<usize>,
    pub trajectory: PathBuf,
}

/// Mean ± SD (n − 1) across explorations.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct MeanSd {
    pub mean: f64,
    pub sd: Option<f64>,
    pub n: usize,
}

impl MeanSd {
    fn of(v: &[f64]) -> Option<MeanSd> {
        if v.is_empty() {
            return None;
        }
        let n = v.len();
        let mean = v.iter().sum::<f64>() / n as f64;
        let sd = (n > 1)
            .then(|| (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
        Some(MeanSd { mean, sd, n })
    }

    fn show(m: Option<MeanSd>, digits: usize) -> String {
        match m {
            None => "–".into(),
            Some(m) => match m.sd {
                Some(sd) => format!("{:.digits$} ± {:.digits$}", m.mean, sd),
                None => format!("{:.digits$}", m.mean),
            },
        }
    }
}

/// One row of Table I.
#[derive(Debug, Clone, Serialize)]
pub struct TableRow {
    pub configuration: String,
    pub explorations: usize,
    pub translation_rmse_mm: Option<MeanSd>,
    pub rotation_rmse_deg: Option<MeanSd>,
    pub coverage_pct: Option<MeanSd>,
    pub over_5mm_pct: Option<MeanSd>,
    pub seconds_per_frame: Option<MeanSd>,
    /// Pooled over the explorations: frames, and the RMSE of all their EM-paired errors.
    pub by_route: BTreeMap<String, RouteErrors>,
    /// Explorations on which this row kept fewer frames than `sfm` (same inlier rule).
    pub below_sfm: Vec<String>,
    /// Pooled: for `sfm` the frames in any of its models, for the others how many of those
    /// they left unlocalized (0: a superset of every model plain SfM made).
    pub sfm_all_models: Option<usize>,
    pub mean_point_error_mm: Option<MeanSd>,
    pub hd95_mm: Option<MeanSd>,
}

#[derive(Debug, Clone, Serialize)]
pub struct AblationSummary {
    pub table: Vec<TableRow>,
    pub rows: Vec<AblationRow>,
    /// Queries left out (no EM export), as `phantom/query`.
    pub without_em: Vec<String>,
    pub markdown: PathBuf,
    pub csv: PathBuf,
    pub json: PathBuf,
    pub conventions: Vec<String>,
}

fn conventions() -> Vec<String> {
    vec![
        "sfm: plain SfM on the query alone (largest model); its errors from the Sim3 alignment to EM (its scale is arbitrary)".into(),
        "reference, reference+rotation: localized against the fixed reference, trajectory in CT mm; errors from the rigid SE3 alignment to EM".into(),
        "translation RMSE: camera centres vs EM positions at matching times (mm); rotation RMSE: viewing direction, roll excluded (degrees)".into(),
        "coverage: localized frames / all frames of the clip; one inlier rule for every row: a frame counts if it has at least localization.min_num_inliers inliers (default mapping.abs_pose_min_num_inliers, the baseline mapper's own threshold)".into(),
        "frames > 5 mm: share of the EM-paired frames whose translation error is above 5 mm".into(),
        "by route: the trajectory's stage column (initial, rotation_refined: placed against the reference; indirect, mapped: through the query's own links; baseline: plain SfM)".into(),
        "mean point error, HD95: the reference reconstruction vs the CT surface after registration (HD95 symmetric: max of the two directed 95th percentiles)".into(),
        "mean ± SD (n − 1) across explorations".into(),
    ]
}

/// Run the three configurations on every EM-tracked query of `configs` and write Table I.
pub fn run(
    configs: &[PathBuf],
    out: &Path,
    colmap: &Colmap,
    also: &[LocalizationStrategy],
    force: bool,
    progress: &Progress,
) -> Result<AblationSummary> {
    let mut loaded = Vec::new();
    for c in configs {
        loaded.push(PhantomConfig::load(c)?);
    }
    let mut rows = Vec::new();
    let mut without_em = Vec::new();
    let total: usize = loaded
        .iter()
        .map(|c| {
            c.query.iter().filter(|q| q.em.is_some()).count()
                * configurations(c.localization.strategy, also).len()
        })
        .sum();
    if total == 0 {
        return Err(Error::input(
            &configs[0],
            "no query of these phantoms has an EM export (query.em): nothing to evaluate",
        ));
    }
    let mut done = 0usize;
    for config in &loaded {
        let ws = Workspace::new(&config.phantom.workspace);
        let _lock = ws.lock(&format!("raul ablation {}", config.source.display()))?;
        let accuracy = evaluate::reconstruction_accuracy(&ws)?;
        if accuracy.is_none() {
            return Err(Error::input(
                ws.model_to_ct_json(),
                format!(
                    "the reference is not registered to the CT; run `raul register {}` (or `raul run`) first",
                    config.source.display()
                ),
            ));
        }
        for q in &config.query {
            let Some(em) = &q.em else {
                without_em.push(format!("{}/{}", config.phantom.name, q.id));
                continue;
            };
            let rule = config.localization_min_inliers() as usize;
            for (name, configuration) in configurations(config.localization.strategy, also) {
                let p = progress.prefixed(format!(
                    "[{}/{total}] {} {} {name}",
                    done + 1,
                    config.phantom.name,
                    q.id
                ));
                let job = Job {
                    config,
                    ws: &ws,
                    colmap,
                    q,
                    name: &name,
                    force,
                    p: &p,
                };
                let row = match configuration {
                    Configuration::Sfm => sfm_row(&job, em, rule)?,
                    Configuration::Localize { strategy, rotation } => {
                        localized_row(&job, strategy, rotation, accuracy.as_ref())?
                    }
                };
                tracing::info!(
                    "ablation {} {} {name}: coverage {:.1}%, translation RMSE {:.3} mm",
                    config.phantom.name,
                    q.id,
                    row.coverage_pct,
                    row.translation_rmse_mm
                );
                rows.push(row);
                done += 1;
            }
        }
    }
    let table = table(&rows);
    std::fs::create_dir_all(out).map_err(crate::error::io_err(out))?;
    let markdown = out.join("table1.md");
    let csv = out.join("table1.csv");
    let json = out.join("table1.json");
    write_atomic(&markdown, markdown_table(&table).as_bytes())?;
    write_atomic(&csv, csv_rows(&rows).as_bytes())?;
    let summary = AblationSummary {
        table,
        rows,
        without_em,
        markdown,
        csv,
        json: json.clone(),
        conventions: conventions(),
    };
    write_json_atomic(&json, &summary)?;
    Ok(summary)
}

/// One query under one configuration of Table I.
struct Job<'a> {
    config: &'a PhantomConfig,
    ws: &'a Workspace,
    colmap: &'a Colmap,
    q: &'a QueryVideo,
    name: &'a str,
    force: bool,
    p: &'a Progress,
}

/// The `sfm` row: plain SfM on the query, its frames counted by the inlier `rule`.
fn sfm_row(job: &Job, em: &Path, rule: usize) -> Result<AblationRow> {
    let Job {
        config,
        ws,
        colmap,
        q,
        name,
        force,
        p,
    } = *job;
    let sfm = baseline::run(config, ws, colmap, &q.id, force, p)?;
    let path = baseline::trajectory_csv(ws, &q.id);
    // Its own frame and scale: evaluated as if it were CT, by Sim3. The
    // same inlier rule as the localization.
    let mut traj = Trajectory::read_csv(&path)?.with_model_to_ct(Some(&Sim3::identity()));
    for f in &mut traj.frames {
        if f.localization.is_some_and(|l| l.inliers < rule) {
            f.localization = None;
        }
    }
    let export = read_em_export(em)?;
    let opts = &config.evaluation;
    let track = export
        .tool(opts.em_tool.as_deref())?
        .track(em, opts.em_time, opts.em_rate_hz)?;
    let e = evaluate_trajectory(&traj, &track, q.em_time_offset_s, opts.max_time_diff_s)
        .map_err(|e| Error::input(&path, e.to_string()))?;
    // Its errors are the Sim3 ones: put them where the route split reads.
    let sim3_errors: Vec<_> = e
        .per_frame
        .iter()
        .map(|f| crate::evaluation::FrameError {
            translation_error_mm: f.translation_error_sim3_mm,
            ..f.clone()
        })
        .collect();
    let over: Vec<f64> = sim3_errors
        .iter()
        .filter_map(|f| f.translation_error_mm)
        .collect();
    let s = &sfm.seconds;
    Ok(AblationRow {
        phantom: config.phantom.name.clone(),
        query: q.id.clone(),
        group: q.group.clone(),
        configuration: name.to_string(),
        frames: traj.frames.len(),
        localized: traj.num_localized(),
        coverage_pct: 100.0 * traj.coverage(),
        alignment: "sim3".into(),
        translation_rmse_mm: e.sim3.translation_error_mm.rmse,
        translation_max_mm: e.sim3.translation_error_mm.max,
        translation_rmse_sim3_mm: e.sim3.translation_error_mm.rmse,
        rotation_rmse_deg: e.viewing_direction_error_deg.rmse,
        over_5mm_pct: 100.0 * over.iter().filter(|&&x| x > 5.0).count() as f64
            / over.len().max(1) as f64,
        seconds_per_frame: Some(
            (s.extraction + s.vocabulary + s.retrieval + s.matching + s.verification + s.mapping)
                / sfm.frames.max(1) as f64,
        ),
        strategy: None,
        by_route: evaluate::errors_by_route(&traj, &sim3_errors),
        mean_point_error_mm: None,
        hd95_mm: None,
        sfm_all_models: Some(baseline::frames_in_any_model(ws, &q.id, rule)?.len()),
        trajectory: path,
    })
}

/// A reference-assisted row: the query localized by `strategy`, evaluated in CT mm.
fn localized_row(
    job: &Job,
    strategy: LocalizationStrategy,
    rotation: bool,
    accuracy: Option<&evaluate::ReconstructionAccuracy>,
) -> Result<AblationRow> {
    let Job {
        config,
        ws,
        colmap,
        q,
        name,
        force,
        p,
    } = *job;
    let req = LocalizeRequest {
        query_id: q.id.clone(),
        rotation_refinement: rotation,
        strategy,
    };
    let loc = localize::run(config, ws, colmap, &req, force, p)?;
    let dir = QueryPaths::new(ws, config, &req);
    let path = dir.trajectory_csv();
    let outputs = EvaluationOutputs {
        json: dir.dir.join("ablation_evaluation.json"),
        csv: dir.dir.join("ablation_evaluation_frames.csv"),
        em_tum: None,
    };
    let e = evaluate::evaluate_file(config, ws, q, &path, &outputs)?;
    // Plain SfM's frames (all its models) this row left out, when the baseline has run.
    let sfm_all_models = if baseline::paths(ws, &q.id)
        .model()
        .join("images.bin")
        .is_file()
    {
        let localized: std::collections::BTreeSet<String> = Trajectory::read_csv(&path)?
            .frames
            .into_iter()
            .filter(|f| f.localized())
            .map(|f| f.frame)
            .collect();
        let rule = config.localization_min_inliers() as usize;
        Some(
            baseline::frames_in_any_model(ws, &q.id, rule)?
                .difference(&localized)
                .count(),
        )
    } else {
        None
    };
    Ok(AblationRow {
        phantom: config.phantom.name.clone(),
        query: q.id.clone(),
        group: q.group.clone(),
        configuration: name.to_string(),
        frames: e.frames.total,
        localized: e.frames.localized,
        coverage_pct: 100.0 * e.coverage,
        alignment: "se3".into(),
        translation_rmse_mm: e.translation_rmse_mm,
        translation_max_mm: e.translation_max_mm,
        translation_rmse_sim3_mm: e.sim3.translation_error_mm.rmse,
        rotation_rmse_deg: e.rotation_rmse_deg,
        over_5mm_pct: e.over_5mm_pct,
        seconds_per_frame: Some(loc.seconds_per_frame),
        strategy: Some(strategy.as_str().to_string()),
        by_route: e.by_route.clone(),
        mean_point_error_mm: accuracy.map(|a| a.mean_point_error_mm),
        hd95_mm: accuracy.map(|a| a.hd95_mm),
        sfm_all_models,
        trajectory: path,
    })
}

/// Table I rows (one per configuration, in order) from the per-exploration rows.
pub fn table(rows: &[AblationRow]) -> Vec<TableRow> {
    let mut names: Vec<&str> = Vec::new();
    for r in rows {
        if !names.contains(&r.configuration.as_str()) {
            names.push(&r.configuration);
        }
    }
    names
        .iter()
        .map(|c| {
            let r: Vec<&AblationRow> = rows.iter().filter(|r| r.configuration == *c).collect();
            let mut by_route: BTreeMap<String, (RouteErrors, f64)> = BTreeMap::new();
            for x in &r {
                for (route, e) in &x.by_route {
                    let (acc, sq) = by_route.entry(route.clone()).or_default();
                    acc.frames += e.frames;
                    acc.matched_to_em += e.matched_to_em;
                    acc.over_5mm += e.over_5mm;
                    *sq += e.translation_rmse_mm.unwrap_or(0.0).powi(2) * e.matched_to_em as f64;
                    acc.translation_max_mm = match (acc.translation_max_mm, e.translation_max_mm) {
                        (Some(a), Some(b)) => Some(a.max(b)),
                        (a, b) => a.or(b),
                    };
                }
            }
            let by_route = by_route
                .into_iter()
                .map(|(k, (mut e, sq))| {
                    if e.matched_to_em > 0 {
                        e.translation_rmse_mm = Some((sq / e.matched_to_em as f64).sqrt());
                    }
                    (k, e)
                })
                .collect();
            let below_sfm = r
                .iter()
                .filter(|x| {
                    x.configuration != CONFIGURATIONS[0]
                        && rows.iter().any(|b| {
                            b.configuration == CONFIGURATIONS[0]
                                && b.phantom == x.phantom
                                && b.query == x.query
                                && b.localized > x.localized
                        })
                })
                .map(|x| format!("{}/{}", x.phantom, x.query))
                .collect();
            let col = |f: &dyn Fn(&AblationRow) -> Option<f64>| {
                MeanSd::of(&r.iter().filter_map(|x| f(x)).collect::<Vec<_>>())
            };
            TableRow {
                configuration: c.to_string(),
                explorations: r.len(),
                translation_rmse_mm: col(&|x| Some(x.translation_rmse_mm)),
                rotation_rmse_deg: col(&|x| Some(x.rotation_rmse_deg)),
                coverage_pct: col(&|x| Some(x.coverage_pct)),
                over_5mm_pct: col(&|x| Some(x.over_5mm_pct)),
                seconds_per_frame: col(&|x| x.seconds_per_frame),
                by_route,
                below_sfm,
                sfm_all_models: r.iter().map(|x| x.sfm_all_models).sum::<Option<usize>>(),
                mean_point_error_mm: col(&|x| x.mean_point_error_mm),
                hd95_mm: col(&|x| x.hd95_mm),
            }
        })
        .collect()
}

pub fn markdown_table(table: &[TableRow]) -> String {
    let mut s = String::from(
        "| configuration | explorations | translation RMSE (mm) | rotation RMSE (°) | coverage (%) | frames > 5 mm (%) | s per frame | below sfm | SfM frames missed | mean point error (mm) | HD95 (mm) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in table {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.configuration,
            r.explorations,
            MeanSd::show(r.translation_rmse_mm, 3),
            MeanSd::show(r.rotation_rmse_deg, 2),
            MeanSd::show(r.coverage_pct, 1),
            MeanSd::show(r.over_5mm_pct, 2),
            MeanSd::show(r.seconds_per_frame, 3),
            if r.configuration == CONFIGURATIONS[0] {
                "–".to_string()
            } else {
                r.below_sfm.len().to_string()
            },
            match (r.configuration == CONFIGURATIONS[0], r.sfm_all_models) {
                (_, None) => "–".to_string(),
                (true, Some(n)) => format!("({n} in all its models)"),
                (false, Some(n)) => n.to_string(),
            },
            MeanSd::show(r.mean_point_error_mm, 3),
            MeanSd::show(r.hd95_mm, 3),
        );
    }
    s += "\nMean ± SD across explorations. sfm: Sim3 alignment (its scale is arbitrary); the others: SE3 in CT mm. Rotation: viewing direction, roll excluded. One inlier rule for every row. below sfm: explorations on which the row kept fewer frames than plain SfM. SfM frames missed: frames that any of plain SfM's models holds (its largest and every other, pooled over the explorations) and the row did not localize; 0 means the row holds everything the query's own reconstruction could.\n";
    s += "\nBy route (all explorations pooled; frames, share of the row's localized frames, translation RMSE and frames > 5 mm of those paired with EM):\n\n| configuration | route | frames | share (%) | translation RMSE (mm) | > 5 mm |\n|---|---|---:|---:|---:|---:|\n";
    for r in table {
        let all: usize = r.by_route.values().map(|e| e.frames).sum();
        for (route, e) in &r.by_route {
            s += &format!(
                "| {} | {route} | {} | {:.1} | {} | {} |\n",
                r.configuration,
                e.frames,
                100.0 * e.frames as f64 / all.max(1) as f64,
                e.translation_rmse_mm
                    .map_or("–".to_string(), |x| format!("{x:.3}")),
                e.over_5mm
            );
        }
    }
    s
}

fn csv_rows(rows: &[AblationRow]) -> String {
    let mut s = String::from("phantom,query,group,configuration,frames,localized,coverage_pct,alignment,translation_rmse_mm,translation_max_mm,translation_rmse_sim3_mm,rotation_rmse_deg,over_5mm_pct,seconds_per_frame,mean_point_error_mm,hd95_mm,sfm_all_models\n");
    let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    for r in rows {
        s += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.phantom,
            r.query,
            r.group,
            r.configuration,
            r.frames,
            r.localized,
            r.coverage_pct,
            r.alignment,
            r.translation_rmse_mm,
            r.translation_max_mm,
            r.translation_rmse_sim3_mm,
            r.rotation_rmse_deg,
            r.over_5mm_pct,
            opt(r.seconds_per_frame),
            opt(r.mean_point_error_mm),
            opt(r.hd95_mm),
            r.sfm_all_models.map(|n| n.to_string()).unwrap_or_default()
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(c: &str, rmse: f64, cov: f64) -> AblationRow {
        AblationRow {
            phantom: "A".into(),
            query: "q".into(),
            group: "expert".into(),
            configuration: c.into(),
            frames: 10,
            localized: 5,
            coverage_pct: cov,
            alignment: "se3".into(),
            translation_rmse_mm: rmse,
            translation_max_mm: rmse,
            translation_rmse_sim3_mm: rmse,
            rotation_rmse_deg: 1.0,
            over_5mm_pct: 0.0,
            seconds_per_frame: Some(0.1),
            strategy: None,
            by_route: BTreeMap::new(),
            mean_point_error_mm: (c != "sfm").then_some(0.25),
            hd95_mm: (c != "sfm").then_some(1.0),
            sfm_all_models: Some(if c == "sfm" { 7 } else { 1 }),
            trajectory: PathBuf::new(),
        }
    }

    #[test]
    fn one_row_per_strategy_after_the_papers_three() {
        use LocalizationStrategy::*;
        let names: Vec<String> = configurations(Extend, &[Register, Extend, Mapper, Register])
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert_eq!(
            names,
            [
                "sfm",
                "reference",
                "reference+rotation",
                "register+rotation",
                "mapper+rotation"
            ]
        );
        let c = configurations(Register, &[]);
        assert_eq!(
            c[2].1,
            Configuration::Localize {
                strategy: Register,
                rotation: true
            }
        );
    }

    #[test]
    fn routes_pool_over_explorations_and_losses_to_sfm_are_named() {
        let route = |frames, matched, rmse: f64, over| RouteErrors {
            frames,
            matched_to_em: matched,
            translation_rmse_mm: Some(rmse),
            translation_max_mm: Some(rmse * 2.0),
            over_5mm: over,
        };
        let mut a = row("reference+rotation", 0.5, 80.0);
        a.localized = 8;
        a.by_route.insert("initial".into(), route(6, 6, 1.0, 0));
        a.by_route.insert("mapped".into(), route(2, 2, 2.0, 1));
        let mut b = row("reference+rotation", 0.5, 80.0);
        b.query = "r".into();
        b.localized = 3;
        b.by_route.insert("initial".into(), route(3, 2, 4.0, 0));
        let mut sa = row("sfm", 1.0, 50.0);
        sa.localized = 5;
        let mut sb = row("sfm", 1.0, 50.0);
        sb.query = "r".into();
        sb.localized = 4;
        b.sfm_all_models = None;
        let t = table(&[sa, sb, a, b]);
        let full = &t[1];
        assert_eq!(full.below_sfm, ["A/r"]);
        assert_eq!(
            t[0].sfm_all_models,
            Some(14),
            "pooled over the explorations"
        );
        assert_eq!(
            full.sfm_all_models, None,
            "unknown on one exploration: unknown"
        );
        let init = &full.by_route["initial"];
        assert_eq!((init.frames, init.matched_to_em), (9, 8));
        // sqrt((6·1² + 2·4²) / 8)
        assert!((init.translation_rmse_mm.unwrap() - (38.0f64 / 8.0).sqrt()).abs() < 1e-12);
        assert_eq!(full.by_route["mapped"].over_5mm, 1);
        let md = markdown_table(&t);
        assert!(
            md.contains("| reference+rotation | mapped | 2 | 18.2 |"),
            "{md}"
        );
    }

    #[test]
    fn table_has_one_row_per_configuration_with_mean_and_sd() {
        let rows = vec![
            row("sfm", 1.0, 40.0),
            row("sfm", 3.0, 60.0),
            row("reference", 0.5, 80.0),
            row("reference+rotation", 0.4, 90.0),
            row("reference+rotation", 0.6, 100.0),
        ];
        let t = table(&rows);
        assert_eq!(t.len(), 3);
        assert_eq!(t[0].configuration, "sfm");
        let m = t[0].translation_rmse_mm.unwrap();
        assert_eq!((m.mean, m.n), (2.0, 2));
        assert!((m.sd.unwrap() - 2f64.sqrt()).abs() < 1e-12);
        assert!(
            t[0].mean_point_error_mm.is_none(),
            "the baseline has no CT accuracy"
        );
        assert_eq!(
            t[1].translation_rmse_mm.unwrap().sd,
            None,
            "one exploration: no SD"
        );
        assert_eq!(t[2].coverage_pct.unwrap().mean, 95.0);
        let md = markdown_table(&t);
        let main = md.split("By route").next().unwrap();
        assert_eq!(main.lines().filter(|l| l.starts_with("| ")).count(), 4);
        assert!(md.contains("| sfm | 2 | 2.000 ± 1.414 |"), "{md}");
        assert!(md.contains("| – | (14 in all its models) |"), "{md}");
        let full = main
            .lines()
            .find(|l| l.starts_with("| reference+rotation |"))
            .unwrap();
        assert!(
            full.contains("| 0 | 2 | 0.250"),
            "below sfm 0, 2 SfM frames missed: {full}"
        );
        assert!(md.contains("| reference | 1 | 0.500 |"), "{md}");
    }
}
