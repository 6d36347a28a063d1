//! `raul study CONFIG... --out DIR`: the skill study over many phantoms (paper §Comparison of
//! Metrics Across Skill Levels, Table II, Figs. 4–6; DESIGN.md §7).
//!
//! It reads what `raul metrics` wrote (`queries/<id>/metrics.json`, and `trajectory.csv` for
//! the trajectory figures) for every query of every given phantom, and writes into DIR:
//! `study.json` (everything), `metrics.csv` (one row per query), `table2.md` (mean ± SD per
//! group and the Mann-Whitney U tests), `figures/` (PNG and SVG) and `report.html` (one
//! self-contained page). DIR is built in a temporary sibling folder and moved into place whole,
//! so an interrupted study never leaves a half-written DIR.

pub mod figures;
pub mod report;
pub mod slurm;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic::{fresh_temp_dir, read_json, replace_dir};
use crate::config::PhantomConfig;
use crate::error::{io_err, Error, Result};
use crate::metrics::{Conventions, Metrics, METRICS_CSV_COLUMNS};
use crate::stats::{self, GroupSummary, MannWhitney};
use crate::trajectory::Trajectory;
use crate::workspace::Workspace;

/// The skill groups of the paper, in the order of its table.
pub const GROUPS: [&str; 3] = ["expert", "high_pgy", "low_pgy"];

/// The two groups compared by the U test, in the order passed to it: U₁ is low PGY's, so
/// r > 0 means low PGY values tend to be larger — the sign the paper reports (r = +0.58 for
/// LDLJ_t with high PGY lower). Lower is better for all but the inspected share of the wall.
pub const COMPARED: (&str, &str) = ("low_pgy", "high_pgy");

/// How a group is written for people.
pub fn group_label(group: &str) -> String {
    match group {
        "expert" => "Expert".into(),
        "high_pgy" => "High PGY".into(),
        "low_pgy" => "Low PGY".into(),
        other => other.to_string(),
    }
}

/// The four metrics of Table II, then the anatomy metrics (issue #20).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StudyMetric {
    LdljT,
    LdljA,
    LNorm,
    TAdj,
    /// Calyces no localized frame was in and no localization gap could have hidden.
    CalycesMissed,
    /// Time the tip spent closer to the wall than `anatomy.wall_threshold_mm`.
    WallCloseS,
    /// Share of the collecting system's wall the scope saw (higher is better).
    InspectedPct,
}

impl StudyMetric {
    pub const ALL: [StudyMetric; 7] = [
        StudyMetric::LdljT,
        StudyMetric::LdljA,
        StudyMetric::LNorm,
        StudyMetric::TAdj,
        StudyMetric::CalycesMissed,
        StudyMetric::WallCloseS,
        StudyMetric::InspectedPct,
    ];

    /// Key in `study.json` and file names (the `metrics.json` field it comes from).
    pub fn key(self) -> &'static str {
        match self {
            StudyMetric::LdljT => "ldlj_t",
            StudyMetric::LdljA => "ldlj_a",
            StudyMetric::LNorm => "path_length_norm",
            StudyMetric::TAdj => "duration_adj_s_per_mm",
            StudyMetric::CalycesMissed => "calyces_missed",
            StudyMetric::WallCloseS => "wall_close_s",
            StudyMetric::InspectedPct => "inspected_pct",
        }
    }

    /// The symbol, as in the paper.
    pub fn symbol(self) -> &'static str {
        match self {
            StudyMetric::LdljT => "LDLJ_t",
            StudyMetric::LdljA => "LDLJ_a",
            StudyMetric::LNorm => "L_norm",
            StudyMetric::TAdj => "T_adj",
            StudyMetric::CalycesMissed => "N_missed",
            StudyMetric::WallCloseS => "T_wall",
            StudyMetric::InspectedPct => "A_seen",
        }
    }

    /// The symbol with its unit (axis titles).
    pub fn label(self) -> &'static str {
        match self {
            StudyMetric::LdljT => "LDLJ_t",
            StudyMetric::LdljA => "LDLJ_a",
            StudyMetric::LNorm => "L_norm",
            StudyMetric::TAdj => "T_adj (s/mm)",
            StudyMetric::CalycesMissed => "N_missed (calyces)",
            StudyMetric::WallCloseS => "T_wall (s)",
            StudyMetric::InspectedPct => "A_seen (%)",
        }
    }

    /// "LDLJ_t", "T_adj, s/mm": the symbol and unit inside the parentheses of a table row.
    pub fn label_with_unit_in_parens(self) -> String {
        match self {
            StudyMetric::TAdj => "T_adj, s/mm".into(),
            StudyMetric::WallCloseS => "T_wall, s".into(),
            StudyMetric::InspectedPct => "A_seen, %".into(),
            m => m.symbol().into(),
        }
    }

    /// The row name of Table II.
    pub fn description(self) -> &'static str {
        match self {
            StudyMetric::LdljT => "Translational LDLJ",
            StudyMetric::LdljA => "Angular LDLJ",
            StudyMetric::LNorm => "Normalized path length",
            StudyMetric::TAdj => "Centerline-adjusted duration",
            StudyMetric::CalycesMissed => "Calyces missed",
            StudyMetric::WallCloseS => "Time within the wall threshold",
            StudyMetric::InspectedPct => "Wall surface inspected",
        }
    }

    /// Decimals in tables (those of the paper's Table II).
    /// What a value means, for a person reading the report.
    pub fn reading(self) -> &'static str {
        match self {
            StudyMetric::LdljT => {
                "how smoothly the scope's tip moves (log dimensionless jerk): lower is smoother; \
                 1 more means e ≈ 2.7 times the jerk for the same duration and distance"
            }
            StudyMetric::LdljA => {
                "the same for how the scope turns (its angular velocity): lower is smoother"
            }
            StudyMetric::LNorm => {
                "the tip's path length divided by the length of the kidney's centerline: lower is \
                 a more economical path (1 = once the length of the centerline)"
            }
            StudyMetric::TAdj => {
                "seconds taken per millimetre of centerline: lower is quicker (the whole \
                 exploration's time, so pauses count)"
            }
            StudyMetric::CalycesMissed => {
                "calyces the scope never entered, where the localization leaves no doubt (a \
                 calyx that a stretch without localization could have hidden is unknown, not \
                 missed): lower is more complete; a missed calyx can be a missed stone"
            }
            StudyMetric::WallCloseS => {
                "seconds the scope's tip spent closer to the CT wall than the threshold \
                 (default 1 mm), a proxy for wall contacts: lower is more careful"
            }
            StudyMetric::InspectedPct => {
                "the share of the collecting system's wall the camera saw (within 20 mm, not \
                 edge-on): HIGHER is more thorough — the one metric here where more is better"
            }
        }
    }

    pub fn decimals(self) -> usize {
        match self {
            StudyMetric::LdljT | StudyMetric::LdljA => 1,
            StudyMetric::LNorm | StudyMetric::TAdj => 2,
            StudyMetric::CalycesMissed => 1,
            StudyMetric::WallCloseS => 1,
            StudyMetric::InspectedPct => 1,
        }
    }

    pub fn value(self, m: &Metrics) -> Option<f64> {
        match self {
            StudyMetric::LdljT => m.ldlj_t,
            StudyMetric::LdljA => m.ldlj_a,
            StudyMetric::LNorm => m.path_length_norm,
            StudyMetric::TAdj => m.duration_adj_s_per_mm,
            StudyMetric::CalycesMissed => m.anatomy.as_ref().map(|a| a.calyces_missed as f64),
            StudyMetric::WallCloseS => m
                .anatomy
                .as_ref()
                .and_then(|a| a.wall.as_ref())
                .map(|w| w.close_s),
            StudyMetric::InspectedPct => m
                .anatomy
                .as_ref()
                .and_then(|a| a.inspected_surface.as_ref())
                .map(|i| i.seen_pct),
        }
        .filter(|v| v.is_finite())
    }
}

/// Where a query's trajectory comes from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrajectorySource {
    /// `queries/<id>/trajectory.csv`: localized by RAUL (metrics by `raul metrics`).
    #[default]
    Localized,
    /// `truth/<id>_poses.csv` of a synthetic phantom: every frame, ground truth.
    Truth,
}

/// One query of the study.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyQuery {
    pub phantom: String,
    pub query: String,
    pub participant: String,
    pub group: String,
    #[serde(default)]
    pub source: TrajectorySource,
    /// Localized frames / all frames of the video.
    pub coverage: f64,
    pub metrics_json: PathBuf,
    pub trajectory_csv: PathBuf,
    /// The trajectory figure (PNG, relative to DIR), if it could be drawn.
    pub trajectory_figure: Option<String>,
    pub metrics: Metrics,
    pub warnings: Vec<String>,
    /// Accuracy against EM tracking, where `raul evaluate` has measured it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accuracy: Option<QueryAccuracy>,
}

/// How far a query's localized trajectory is from its EM track (`evaluation.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QueryAccuracy {
    pub translation_rmse_mm: f64,
    pub rotation_rmse_deg: f64,
    /// Frames with a translation error above 5 mm (% of those matched to EM).
    pub over_5mm_pct: f64,
    /// Per route (how a frame was placed): localized frames and their translation RMSE.
    pub by_route: Vec<RouteAccuracy>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RouteAccuracy {
    pub route: String,
    pub frames: usize,
    pub translation_rmse_mm: Option<f64>,
}

/// How well the phantom's reference sits on its CT (`registration/model_to_ct.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RegistrationCheck {
    pub mean_point_error_mm: f64,
    pub hd95_mm: f64,
    /// None for a registration without landmarks.
    pub landmark_rmse_after_icp_mm: Option<f64>,
}

/// One phantom of the study.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyPhantom {
    pub name: String,
    pub config: PathBuf,
    pub workspace: PathBuf,
    pub ct_mesh: Option<PathBuf>,
    pub queries: usize,
    /// Queries of the config without `metrics.json` (left out of the study).
    pub without_metrics: Vec<String>,
    /// SHA-256 of the config file as it was read: which settings made these numbers.
    #[serde(default)]
    pub config_sha256: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub registration: Option<RegistrationCheck>,
}

/// Mean ± SD (and quartiles) of each metric in one group.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GroupStats {
    pub group: String,
    pub label: String,
    pub queries: usize,
    /// Keyed by [`StudyMetric::key`].
    pub metrics: BTreeMap<String, GroupSummary>,
}

/// The Mann-Whitney U test of one metric.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Comparison {
    pub metric: String,
    /// First sample (its U is U₁).
    pub first_group: String,
    pub second_group: String,
    pub n_first: usize,
    pub n_second: usize,
    pub test: Option<MannWhitney>,
    /// Why there is no test (an empty group).
    pub message: Option<String>,
}

/// The conventions the study's numbers depend on.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyConventions {
    pub summary: String,
    pub test: String,
    pub rank_biserial: String,
    pub stars: String,
    pub box_plots: String,
    pub trajectory_figures: String,
    /// The distinct metrics conventions of the queries' `metrics.json` (normally one).
    pub metrics: Vec<Conventions>,
}

/// Paths written.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyFiles {
    pub study_json: PathBuf,
    pub metrics_csv: PathBuf,
    pub table2_md: PathBuf,
    pub report_html: PathBuf,
    /// Every figure, relative to DIR (PNG and SVG).
    pub figures: Vec<String>,
}

/// The error of one metric's localized values against the truth of the same frames.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MetricError {
    pub metric: String,
    /// Queries with both a localized and a truth value.
    pub n: usize,
    /// Mean of localized − truth.
    pub bias: Option<f64>,
    /// Mean of |localized − truth|.
    pub mae: Option<f64>,
    /// Largest |localized − truth| (signed) and its query, `phantom/query`.
    pub worst: Option<f64>,
    pub worst_query: Option<String>,
}

/// How far the localized trajectories move the study from what the truth gives (synthetic
/// queries, whose `metrics.json` has a `truth` block).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TruthCheck {
    /// Queries with a truth block.
    pub queries: usize,
    pub errors: Vec<MetricError>,
    /// Table II on the truth of the same queries.
    pub groups: Vec<GroupStats>,
    pub comparisons: Vec<Comparison>,
    /// Per metric: the order of the group means (lowest first) on the localized values and on
    /// the truth, and whether they agree.
    pub ordering: Vec<OrderingCheck>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OrderingCheck {
    pub metric: String,
    pub localized: Vec<String>,
    pub truth: Vec<String>,
    pub same: bool,
}

/// Everything `raul study` found and computed (`study.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Study {
    pub raul_version: String,
    /// When the study was made (UTC, ISO 8601).
    #[serde(default)]
    pub created_utc: String,
    pub out: PathBuf,
    pub phantoms: Vec<StudyPhantom>,
    pub groups: Vec<GroupStats>,
    pub comparisons: Vec<Comparison>,
    /// Localized against truth (present when some query is synthetic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth_check: Option<TruthCheck>,
    pub queries: Vec<StudyQuery>,
    pub conventions: StudyConventions,
    pub files: StudyFiles,
    pub warnings: Vec<String>,
}

/// The groups of the study: the paper's three always (an absent one shows as n = 0), then
/// others in order of appearance.
fn groups_of(queries: &[StudyQuery]) -> Vec<String> {
    let mut out: Vec<String> = GROUPS.iter().map(|g| g.to_string()).collect();
    for q in queries {
        if !out.contains(&q.group) {
            out.push(q.group.clone());
        }
    }
    out
}

/// The values of `metric` in `group`, and how many queries of the group lack it.
pub fn group_values(queries: &[StudyQuery], group: &str, metric: StudyMetric) -> (Vec<f64>, usize) {
    let mut missing = 0;
    let mut v = Vec::new();
    for q in queries.iter().filter(|q| q.group == group) {
        match metric.value(&q.metrics) {
            Some(x) => v.push(x),
            None => missing += 1,
        }
    }
    (v, missing)
}

fn group_stats(queries: &[StudyQuery], warnings: &mut Vec<String>) -> Vec<GroupStats> {
    groups_of(queries)
        .into_iter()
        .map(|g| {
            let mut metrics = BTreeMap::new();
            for m in StudyMetric::ALL {
                let (v, missing) = group_values(queries, &g, m);
                if missing > 0 {
                    warnings.push(format!(
                        "{}: {missing} quer(ies) without {} (left out of its statistics)",
                        group_label(&g),
                        m.symbol()
                    ));
                }
                metrics.insert(m.key().to_string(), stats::summarize(&v));
            }
            GroupStats {
                label: group_label(&g),
                queries: queries.iter().filter(|q| q.group == g).count(),
                group: g,
                metrics,
            }
        })
        .collect()
}

fn comparisons(queries: &[StudyQuery]) -> Vec<Comparison> {
    let (a, b) = COMPARED;
    StudyMetric::ALL
        .into_iter()
        .map(|m| {
            let (x, _) = group_values(queries, a, m);
            let (y, _) = group_values(queries, b, m);
            let (test, message) = match stats::mann_whitney_u(&x, &y) {
                Ok(mut t) => {
                    for n in t.notes.iter_mut() {
                        *n = n
                            .replace("the first sample", &group_label(a))
                            .replace("the second sample", &group_label(b));
                    }
                    (Some(t), None)
                }
                Err(stats::StatsError::EmptySample { which }) => {
                    let g = if which == "first" { a } else { b };
                    (
                        None,
                        Some(format!(
                            "no test: {} has no {} value (n = 0)",
                            group_label(g),
                            m.symbol()
                        )),
                    )
                }
                Err(e) => (None, Some(format!("no test: {e}"))),
            };
            Comparison {
                metric: m.key().to_string(),
                first_group: a.to_string(),
                second_group: b.to_string(),
                n_first: x.len(),
                n_second: y.len(),
                test,
                message,
            }
        })
        .collect()
}

/// Group means of `metric`, lowest first (groups without a value left out).
fn mean_order(groups: &[GroupStats], metric: StudyMetric) -> Vec<String> {
    let mut v: Vec<(f64, String)> = groups
        .iter()
        .filter_map(|g| {
            let m = g.metrics.get(metric.key())?.mean?;
            Some((m, g.group.clone()))
        })
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    v.into_iter().map(|x| x.1).collect()
}

/// The localized values against the truth blocks of the queries' metrics, if any has one.
fn truth_check(queries: &[StudyQuery], groups: &[GroupStats]) -> Option<TruthCheck> {
    let with_truth: Vec<StudyQuery> = queries
        .iter()
        .filter_map(|q| {
            let t = q.metrics.truth.as_ref()?;
            let mut tq = q.clone();
            tq.metrics = (**t).clone();
            Some(tq)
        })
        .collect();
    if with_truth.is_empty() {
        return None;
    }
    let errors = StudyMetric::ALL
        .into_iter()
        .map(|m| {
            let d: Vec<(f64, String)> = queries
                .iter()
                .filter_map(|q| {
                    let t = m.value(q.metrics.truth.as_ref()?)?;
                    Some((
                        m.value(&q.metrics)? - t,
                        format!("{}/{}", q.phantom, q.query),
                    ))
                })
                .collect();
            let n = d.len();
            let worst = d.iter().max_by(|a, b| a.0.abs().total_cmp(&b.0.abs()));
            MetricError {
                metric: m.key().to_string(),
                n,
                bias: (n > 0).then(|| d.iter().map(|x| x.0).sum::<f64>() / n as f64),
                mae: (n > 0).then(|| d.iter().map(|x| x.0.abs()).sum::<f64>() / n as f64),
                worst: worst.map(|w| w.0),
                worst_query: worst.map(|w| w.1.clone()),
            }
        })
        .collect();
    let mut ignored = Vec::new();
    let truth_groups = group_stats(&with_truth, &mut ignored);
    let ordering = StudyMetric::ALL
        .into_iter()
        .map(|m| {
            let localized = mean_order(groups, m);
            let truth = mean_order(&truth_groups, m);
            OrderingCheck {
                metric: m.key().to_string(),
                same: localized == truth,
                localized,
                truth,
            }
        })
        .collect();
    Some(TruthCheck {
        queries: with_truth.len(),
        errors,
        comparisons: comparisons(&with_truth),
        groups: truth_groups,
        ordering,
    })
}

fn conventions(queries: &[StudyQuery]) -> StudyConventions {
    let mut metrics: Vec<Conventions> = Vec::new();
    for q in queries {
        if !metrics.contains(&q.metrics.conventions) {
            metrics.push(q.metrics.conventions.clone());
        }
    }
    StudyConventions {
        summary: "per group: mean ± sample SD (n − 1 denominator); SD is not given for a single \
                  value; queries whose metric could not be computed are left out of that metric"
            .into(),
        test: format!(
            "Mann-Whitney U, two-sided, {} (first sample, U = U1) vs {}, one value per query; \
             method as scipy >= 1.7 `auto`: exact null distribution when there are no ties and \
             not both groups have more than 8 values, else the normal approximation with tie \
             correction and continuity correction; p = 2 P(U >= max(U1, U2)), at most 1",
            COMPARED.0, COMPARED.1
        ),
        rank_biserial: format!(
            "r = 2 U1 / (n1 n2) - 1 = P({a} > {b}) - P({a} < {b}) (ties count 1/2): r > 0 means \
             {a} values tend to be larger (worse: lower is better for all four metrics)",
            a = COMPARED.0,
            b = COMPARED.1
        ),
        stars: "*** p < 0.001, ** p < 0.01, * p < 0.05, n.s. otherwise (the paper's Figs. 5-6)"
            .into(),
        box_plots: "box from the first to the third quartile (linear interpolation, numpy's \
                    default), line at the median, whiskers to the most extreme value within 1.5 \
                    IQR of the box, every query as a point (horizontal jitter only)"
            .into(),
        trajectory_figures: "camera centres of the localized frames in the CT frame (mm), \
                             projected onto the x-z (coronal for RAS/LPS CT) and y-z (sagittal) \
                             planes over the silhouette of the CT mesh; colour = time; a dashed \
                             grey chord joins the ends of every run of frames that were not \
                             localized"
            .into(),
        metrics,
    }
}

/// A file-name-safe form of `s`.
fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The accuracy block of a query's `evaluation.json`, if it has one.
fn query_accuracy(path: &Path) -> Option<QueryAccuracy> {
    let e: crate::pipeline::evaluate::Evaluation = read_json(path).ok()?;
    Some(QueryAccuracy {
        translation_rmse_mm: e.translation_rmse_mm,
        rotation_rmse_deg: e.rotation_rmse_deg,
        over_5mm_pct: e.over_5mm_pct,
        by_route: e
            .by_route
            .iter()
            .map(|(route, r)| RouteAccuracy {
                route: route.clone(),
                frames: r.frames,
                translation_rmse_mm: r.translation_rmse_mm,
            })
            .collect(),
    })
}

/// SHA-256 of a file in hex ("" if it cannot be read).
fn file_sha256(path: &Path) -> String {
    use sha2::{Digest, Sha256};
    std::fs::read(path)
        .map(|b| format!("{:x}", Sha256::digest(&b)))
        .unwrap_or_default()
}

/// `2026-12-17T08:30:00Z` for seconds since 1970 (proleptic Gregorian, UTC).
pub fn utc_iso8601(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let secs = unix_s % 86_400;
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        secs / 3600,
        secs % 3600 / 60,
        secs % 60
    )
}

fn older_than(a: &Path, b: &Path) -> bool {
    let m = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    matches!((m(a), m(b)), (Some(x), Some(y)) if x < y)
}

/// Read the queries of the phantoms: what `raul metrics` wrote.
fn gather(configs: &[PathBuf]) -> Result<(Vec<StudyPhantom>, Vec<StudyQuery>, Vec<String>)> {
    let mut phantoms: Vec<StudyPhantom> = Vec::new();
    let mut queries = Vec::new();
    let mut warnings = Vec::new();
    let mut seen: Vec<PathBuf> = Vec::new();
    for path in configs {
        let config = PhantomConfig::load(path)?;
        let canonical = path.canonicalize().map_err(io_err(path))?;
        if seen.contains(&canonical) {
            return Err(Error::input(path, "given twice: each phantom counts once"));
        }
        seen.push(canonical);
        let ws = Workspace::new(&config.phantom.workspace);
        let mut name = config.phantom.name.clone();
        if phantoms.iter().any(|p| p.name == name) {
            let n = phantoms.len() + 1;
            warnings.push(format!(
                "{}: phantom name \"{name}\" is used by an earlier config; called \"{name}-{n}\" \
                 here",
                path.display()
            ));
            name = format!("{name}-{n}");
        }
        let mut without = Vec::new();
        let mut found = 0;
        for q in &config.query {
            let json = ws.metrics_json(&q.id);
            let trajectory = ws.trajectory_csv(&q.id);
            if let Some(f) = crate::pipeline::localize::latest_failure(&ws, &q.id) {
                warnings.push(format!(
                    "{}: query {} left out: its latest localization failed ({}); its earlier \
                     results are kept on disk but not used",
                    path.display(),
                    q.id,
                    f.error
                ));
                continue;
            }
            if !json.is_file() {
                without.push(q.id.clone());
                continue;
            }
            let metrics: Metrics = read_json(&json)?;
            let mut qw = Vec::new();
            // Metrics of another trajectory than the one on disk are never used.
            let stale = || {
                Error::input(
                    &json,
                    format!(
                        "query {}: these metrics were computed from an earlier trajectory.csv \
                         (it was localized again since); run `raul metrics {} --query {}` (or \
                         `raul run`) first",
                        q.id,
                        path.display(),
                        q.id
                    ),
                )
            };
            match ws.computed_from_current(&format!("queries/{}/metrics", q.id), &trajectory) {
                Some(false) => return Err(stale()),
                Some(true) => {}
                None if !trajectory.is_file() => {}
                None if older_than(&json, &trajectory) => return Err(stale()),
                None => {}
            }
            let coverage = if metrics.frames.total > 0 {
                metrics.frames.localized as f64 / metrics.frames.total as f64
            } else {
                0.0
            };
            for w in &metrics.warnings {
                qw.push(w.clone());
            }
            found += 1;
            queries.push(StudyQuery {
                phantom: name.clone(),
                query: q.id.clone(),
                participant: q.participant.clone(),
                group: q.group.clone(),
                source: TrajectorySource::Localized,
                coverage,
                metrics_json: json,
                trajectory_csv: trajectory,
                trajectory_figure: None,
                metrics,
                warnings: qw,
                accuracy: query_accuracy(&ws.evaluation_json(&q.id)),
            });
        }
        if found == 0 {
            return Err(Error::input(
                path,
                format!(
                    "no query of phantom \"{}\" has metrics (no {}): run `raul metrics {}` first",
                    config.phantom.name,
                    ws.query_dir("<id>").join("metrics.json").display(),
                    path.display()
                ),
            ));
        }
        if !without.is_empty() {
            warnings.push(format!(
                "{}: quer(ies) without metrics.json left out: {}",
                name,
                without.join(", ")
            ));
        }
        phantoms.push(StudyPhantom {
            name,
            config: config.source.clone(),
            workspace: config.phantom.workspace.clone(),
            ct_mesh: config.ct.as_ref().map(|c| c.mesh.clone()),
            queries: config.query.len(),
            without_metrics: without,
            config_sha256: file_sha256(&config.source),
            registration: crate::pipeline::register::RegistrationFile::read(&ws.model_to_ct_json())
                .ok()
                .map(|r| RegistrationCheck {
                    mean_point_error_mm: r.registration.accuracy.mean_point_error_mm,
                    hd95_mm: r.registration.accuracy.hd95_mm,
                    landmark_rmse_after_icp_mm: r.landmark_rmse_after_icp_mm,
                }),
        });
    }
    Ok((phantoms, queries, warnings))
}

/// The folder DIR may be replaced only if it is absent, empty or an earlier study holding
/// nothing but what a study writes (a file of the user's in it would be lost: refused, named).
fn check_out(out: &Path) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    if !out.is_dir() {
        return Err(Error::input(out, "exists and is not a folder"));
    }
    let entries: Vec<std::fs::DirEntry> = std::fs::read_dir(out)
        .map_err(io_err(out))?
        .flatten()
        .collect();
    if entries.is_empty() {
        return Ok(());
    }
    let only_slurm = entries.iter().all(|e| e.file_name() == "slurm");
    if !out.join("study.json").is_file() && !only_slurm {
        return Err(Error::input(
            out,
            "exists and is not a RAUL study folder (no study.json): it would be replaced; choose \
             another --out",
        ));
    }
    let mut foreign = Vec::new();
    for e in entries {
        let name = e.file_name().to_string_lossy().into_owned();
        let path = e.path();
        // A cluster submission's scripts, job ids and logs: kept across studies.
        if name == "slurm" && path.is_dir() {
            continue;
        }
        if name == "figures" && path.is_dir() {
            for f in std::fs::read_dir(&path).map_err(io_err(&path))?.flatten() {
                let fname = f.file_name().to_string_lossy().into_owned();
                let written =
                    f.path().is_file() && (fname.ends_with(".png") || fname.ends_with(".svg"));
                if !written {
                    foreign.push(format!("figures/{fname}"));
                }
            }
        } else if !(path.is_file() && STUDY_FILES.contains(&name.as_str())) {
            foreign.push(name);
        }
    }
    if foreign.is_empty() {
        return Ok(());
    }
    foreign.sort();
    Err(Error::input(
        out,
        format!(
            "is an earlier study, but also holds {} that a study does not write: {}; replacing the \
             folder would delete them. Move them out or choose another --out",
            if foreign.len() == 1 { "a file" } else { "files" },
            foreign.join(", ")
        ),
    ))
}

/// The files a study writes at the top of its folder (besides `figures/`).
const STUDY_FILES: [&str; 4] = ["study.json", "metrics.csv", "table2.md", "report.html"];

/// `raul study CONFIG... --out DIR`.
pub fn run(configs: &[PathBuf], out: &Path) -> Result<Study> {
    if configs.is_empty() {
        return Err(Error::input(out, "no phantom config given"));
    }
    check_out(out)?;
    let (phantoms, queries, warnings) = gather(configs)?;
    write_study(out, phantoms, queries, warnings)
}

/// `raul study --truth DIR... --out DIR`: the study on the ground-truth trajectories of
/// synthetic phantoms (`raul synth`, with or without `--trajectories-only`), every metric
/// computed here from `truth/<id>_poses.csv` and the truth centerline's length, with the
/// phantom config's `[metrics]` where there is a config, else the defaults.
pub fn run_truth(synth_dirs: &[PathBuf], out: &Path) -> Result<Study> {
    if synth_dirs.is_empty() {
        return Err(Error::input(out, "no synthetic phantom folder given"));
    }
    check_out(out)?;
    let (phantoms, queries, warnings) = gather_truth(synth_dirs)?;
    write_study(out, phantoms, queries, warnings)
}

/// The metrics of every query of the synthetic phantoms in `synth_dirs`, on their truth.
fn gather_truth(
    synth_dirs: &[PathBuf],
) -> Result<(Vec<StudyPhantom>, Vec<StudyQuery>, Vec<String>)> {
    use crate::synth::{anatomy::Centerline, truth, SynthSummary};
    let mut phantoms: Vec<StudyPhantom> = Vec::new();
    let mut queries = Vec::new();
    let mut warnings = Vec::new();
    for dir in synth_dirs {
        let summary_path = dir.join("synth_summary.json");
        if !summary_path.is_file() {
            return Err(Error::input(
                dir,
                "not a `raul synth` output folder (no synth_summary.json)",
            ));
        }
        let summary: SynthSummary = read_json(&summary_path)?;
        for p in &summary.phantoms {
            let centerline: Centerline = read_json(&p.centerline)?;
            let length = centerline.total_length_mm;
            if !(length.is_finite() && length > 0.0) {
                return Err(Error::input(
                    &p.centerline,
                    format!("total_length_mm: expected a positive length, found {length}"),
                ));
            }
            let options = match &p.config {
                Some(c) => PhantomConfig::load(c)?.metrics,
                None => crate::config::MetricsOptions::default(),
            };
            let mut name = p.name.clone();
            if phantoms.iter().any(|x| x.name == name) {
                let n = phantoms.len() + 1;
                warnings.push(format!(
                    "{}: phantom name \"{name}\" is used by an earlier folder; called \"{name}-{n}\" here",
                    dir.display()
                ));
                name = format!("{name}-{n}");
            }
            let mut n = 0;
            for v in &p.videos {
                if v.id == crate::config::REFERENCE_ID {
                    continue;
                }
                let poses = truth::read_poses(&v.poses)?;
                let metrics = crate::metrics::compute_metrics(
                    &truth::trajectory(&poses),
                    Some(length),
                    &options,
                )
                .map_err(|e| e.for_trajectory(&v.poses))?;
                queries.push(StudyQuery {
                    phantom: name.clone(),
                    query: v.id.clone(),
                    participant: v.participant.clone(),
                    group: v.group.clone(),
                    source: TrajectorySource::Truth,
                    coverage: 1.0,
                    metrics_json: v.poses.clone(),
                    trajectory_csv: v.poses.clone(),
                    trajectory_figure: None,
                    warnings: metrics.warnings.clone(),
                    metrics,
                    accuracy: None,
                });
                n += 1;
            }
            if n == 0 {
                warnings.push(format!("{name}: no query in {}", p.dir.display()));
            }
            phantoms.push(StudyPhantom {
                name,
                config: p.config.clone().unwrap_or_else(|| summary_path.clone()),
                workspace: p.dir.clone(),
                ct_mesh: p.mesh_stl.is_file().then(|| p.mesh_stl.clone()),
                queries: n,
                without_metrics: Vec::new(),
                config_sha256: file_sha256(p.config.as_ref().unwrap_or(&summary_path)),
                registration: None,
            });
        }
    }
    Ok((phantoms, queries, warnings))
}

/// Statistics, figures and report of `queries` into `out` (built in a temporary sibling and
/// moved into place whole).
fn write_study(
    out: &Path,
    phantoms: Vec<StudyPhantom>,
    mut queries: Vec<StudyQuery>,
    mut warnings: Vec<String>,
) -> Result<Study> {
    let groups = group_stats(&queries, &mut warnings);
    let comparisons = comparisons(&queries);
    let truth_check = truth_check(&queries, &groups);
    for g in GROUPS {
        if !queries.iter().any(|q| q.group == g) {
            warnings.push(format!("no {} query in the study", group_label(g)));
        }
    }
    let conventions = conventions(&queries);
    if conventions.metrics.len() > 1 {
        warnings.push(format!(
            "the queries' metrics were computed with {} different conventions (see \
             conventions.metrics): rerun `raul metrics --force` with one config",
            conventions.metrics.len()
        ));
    }

    remove_stale_siblings(out);
    let tmp = fresh_temp_dir(out)?;
    let result = (|| -> Result<Study> {
        let fig_dir = tmp.join("figures");
        std::fs::create_dir_all(&fig_dir).map_err(io_err(&fig_dir))?;
        let mut figure_files = box_plots(&fig_dir, &queries, &comparisons)?;
        figure_files.extend(trajectory_figures(
            &fig_dir,
            &phantoms,
            &mut queries,
            &mut warnings,
        )?);
        let study = Study {
            raul_version: env!("CARGO_PKG_VERSION").to_string(),
            created_utc: utc_iso8601(crate::workspace::now_unix_s()),
            out: out.to_path_buf(),
            phantoms,
            groups,
            comparisons,
            truth_check,
            queries,
            conventions,
            files: StudyFiles {
                study_json: out.join("study.json"),
                metrics_csv: out.join("metrics.csv"),
                table2_md: out.join("table2.md"),
                report_html: out.join("report.html"),
                figures: figure_files,
            },
            warnings,
        };
        write_study_files(&tmp, &study)?;
        Ok(study)
    })();
    match result {
        Ok(study) => {
            move_into_place(&tmp, out)?;
            Ok(study)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

/// One box plot per metric (PNG and SVG); their paths in the study.
fn box_plots(
    fig_dir: &Path,
    queries: &[StudyQuery],
    comparisons: &[Comparison],
) -> Result<Vec<String>> {
    let mut files = Vec::new();
    for m in StudyMetric::ALL {
        let stem = format!("box_{}", m.key());
        let data = figures::BoxPlotData::new(queries, comparisons, m);
        figures::write_box_plot(fig_dir, &stem, &data)?;
        files.push(format!("figures/{stem}.png"));
        files.push(format!("figures/{stem}.svg"));
    }
    Ok(files)
}

/// The trajectory of each query over its phantom's CT silhouette (each mesh read once); a
/// query whose trajectory cannot be drawn gets a warning instead. Their paths in the study.
fn trajectory_figures(
    fig_dir: &Path,
    phantoms: &[StudyPhantom],
    queries: &mut [StudyQuery],
    warnings: &mut Vec<String>,
) -> Result<Vec<String>> {
    let mut files = Vec::new();
    let mut meshes: BTreeMap<PathBuf, Option<figures::Silhouettes>> = BTreeMap::new();
    for q in queries.iter_mut() {
        let phantom = phantoms
            .iter()
            .find(|p| p.name == q.phantom)
            .ok_or_else(|| Error::Internal(format!("phantom {} vanished", q.phantom)))?;
        let silhouettes = match &phantom.ct_mesh {
            Some(mesh) => meshes
                .entry(mesh.clone())
                .or_insert_with(|| match figures::Silhouettes::of_mesh(mesh) {
                    Ok(s) => Some(s),
                    Err(e) => {
                        warnings.push(format!("{}: no CT silhouette: {e}", phantom.name));
                        None
                    }
                })
                .as_ref(),
            None => None,
        };
        if let Some(stem) = trajectory_figure(fig_dir, q, silhouettes)? {
            files.push(format!("figures/{stem}.png"));
            files.push(format!("figures/{stem}.svg"));
        }
    }
    Ok(files)
}

/// The trajectory figure of one query (its stem), or `None` with a warning on the query when
/// its trajectory cannot be read or has no CT poses.
fn trajectory_figure(
    fig_dir: &Path,
    q: &mut StudyQuery,
    silhouettes: Option<&figures::Silhouettes>,
) -> Result<Option<String>> {
    let read = match q.source {
        TrajectorySource::Localized => Trajectory::read_csv(&q.trajectory_csv),
        TrajectorySource::Truth => crate::synth::truth::read_poses(&q.trajectory_csv)
            .map(|p| crate::synth::truth::trajectory(&p)),
    };
    let trajectory = match read {
        Ok(t) if t.has_ct_poses() => t,
        Ok(_) => {
            q.warnings
                .push("trajectory.csv has no CT poses: no trajectory figure".into());
            return Ok(None);
        }
        Err(e) => {
            q.warnings.push(format!("no trajectory figure: {e}"));
            return Ok(None);
        }
    };
    let stem = format!("trajectory_{}_{}", slug(&q.phantom), slug(&q.query));
    let title = format!(
        "{} / {} ({}, {}): {:.0}% of frames localized",
        q.phantom,
        q.query,
        q.participant,
        group_label(&q.group),
        100.0 * q.coverage
    );
    let marks: Vec<figures::CalyxMark> = q
        .metrics
        .anatomy
        .iter()
        .flat_map(|a| &a.calyces)
        .map(|c| figures::CalyxMark {
            id: c.id.clone(),
            tip_mm: c.tip_mm,
            status: c.status,
        })
        .collect();
    // The wall the scope saw, next to the trajectory (`raul metrics` wrote it).
    let seen = match q.source {
        TrajectorySource::Localized => {
            let p = q.trajectory_csv.with_file_name("seen.ply");
            p.is_file()
                .then(|| crate::anatomy::inspected::read_seen_ply(&p).ok())
                .flatten()
        }
        TrajectorySource::Truth => None,
    };
    figures::write_trajectory_plot(
        fig_dir,
        &stem,
        &title,
        &trajectory,
        silhouettes,
        &marks,
        seen.as_deref(),
    )?;
    q.trajectory_figure = Some(format!("figures/{stem}.png"));
    Ok(Some(stem))
}

/// `metrics.csv`, `table2.md`, `report.html` and `study.json` of `study` into `dir`.
fn write_study_files(dir: &Path, study: &Study) -> Result<()> {
    write_metrics_csv(&dir.join("metrics.csv"), &study.queries)?;
    write_file(
        &dir.join("table2.md"),
        report::table2_markdown(study).as_bytes(),
    )?;
    write_file(
        &dir.join("report.html"),
        report::html(study, dir)?.as_bytes(),
    )?;
    let mut json = serde_json::to_vec_pretty(study).map_err(|e| Error::Internal(e.to_string()))?;
    json.push(b'\n');
    write_file(&dir.join("study.json"), &json)
}

/// The study built in `tmp` replaces `out`; the cluster submission's folder moves into the
/// new study whole (its logs still open by a running job follow it: the files are the same).
fn move_into_place(tmp: &Path, out: &Path) -> Result<()> {
    let slurm = slurm::slurm_dir(out);
    let keep = slurm.is_dir();
    if keep {
        std::fs::rename(&slurm, slurm::slurm_dir(tmp)).map_err(io_err(&slurm))?;
    }
    if let Err(e) = replace_dir(tmp, out) {
        if keep {
            let _ = std::fs::rename(slurm::slurm_dir(tmp), &slurm);
        }
        return Err(e);
    }
    Ok(())
}

/// Remove `.DIR.tmp-PID` and `.DIR.old-PID` folders of earlier study runs that were killed
/// (their process is gone), so they do not pile up next to DIR.
fn remove_stale_siblings(out: &Path) {
    let (Some(parent), Some(name)) = (out.parent(), out.file_name()) else {
        return;
    };
    let parent = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    let name = name.to_string_lossy();
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        if file.starts_with(&format!(".{name}.")) && crate::workspace::is_dead_temp(&file) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A file inside the temporary study folder (made whole by the folder's rename).
fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(io_err(path))
}

/// The columns of the study's `metrics.csv`: phantom first, then those of a phantom's
/// `metrics.csv`, then coverage.
pub fn metrics_csv_columns() -> Vec<&'static str> {
    let mut c = vec!["phantom"];
    c.extend(METRICS_CSV_COLUMNS);
    c.push("coverage");
    c
}

fn write_metrics_csv(path: &Path, queries: &[StudyQuery]) -> Result<()> {
    let csv_err = |e: csv::Error| Error::write(path)(e);
    let mut w = csv::Writer::from_path(path).map_err(csv_err)?;
    w.write_record(metrics_csv_columns()).map_err(csv_err)?;
    for q in queries {
        let mut row = vec![
            q.phantom.clone(),
            q.query.clone(),
            q.participant.clone(),
            q.group.clone(),
        ];
        row.extend(crate::metrics::metrics_csv_fields(&q.metrics));
        row.push(q.coverage.to_string());
        w.write_record(&row).map_err(csv_err)?;
    }
    w.flush().map_err(io_err(path))
}

/// The text `raul study` prints.
pub fn summary_text(s: &Study) -> String {
    let mut out = report::table2_markdown(s);
    out += &format!(
        "\n{} queries of {} phantom(s)\n",
        s.queries.len(),
        s.phantoms.len()
    );
    for w in &s.warnings {
        out += &format!("warning: {w}\n");
    }
    out += &format!(
        "report {}\n{} figures in {}\n",
        s.files.report_html.display(),
        s.files.figures.len(),
        s.out.join("figures").display()
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::compute_metrics;
    use crate::trajectory::TrajectoryFrame;

    /// Metrics of an empty trajectory, with the four study metrics set.
    fn metrics(v: [Option<f64>; 4]) -> Metrics {
        let mut m = compute_metrics(
            &Trajectory::new(Vec::<TrajectoryFrame>::new()),
            Some(100.0),
            &Default::default(),
        )
        .unwrap();
        (
            m.ldlj_t,
            m.ldlj_a,
            m.path_length_norm,
            m.duration_adj_s_per_mm,
        ) = (v[0], v[1], v[2], v[3]);
        m
    }

    fn query(group: &str, id: &str, v: [Option<f64>; 4]) -> StudyQuery {
        StudyQuery {
            phantom: "ph".into(),
            query: id.into(),
            participant: id.to_uppercase(),
            group: group.into(),
            source: TrajectorySource::Localized,
            coverage: 1.0,
            metrics_json: PathBuf::new(),
            trajectory_csv: PathBuf::new(),
            trajectory_figure: None,
            metrics: metrics(v),
            warnings: Vec::new(),
            accuracy: None,
        }
    }

    #[test]
    fn dates_are_utc_iso8601() {
        assert_eq!(utc_iso8601(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_iso8601(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_iso8601(1_797_492_768), "2026-12-17T07:32:48Z");
        assert_eq!(utc_iso8601(4_107_542_399), "2100-02-28T23:59:59Z");
    }

    #[test]
    fn groups_in_table_order_and_tests_low_vs_high() {
        let s = |x: f64| [Some(x), Some(x + 1.0), Some(x / 10.0), Some(x / 100.0)];
        let qs = vec![
            query("low_pgy", "a", s(30.0)),
            query("resident", "b", s(20.0)),
            query("high_pgy", "c", s(10.0)),
            query("low_pgy", "d", s(31.0)),
            query("expert", "e", s(5.0)),
            query("high_pgy", "f", s(11.0)),
            query("high_pgy", "g", [Some(12.0), None, None, None]),
        ];
        assert_eq!(
            groups_of(&qs),
            vec!["expert", "high_pgy", "low_pgy", "resident"]
        );
        // The paper's three groups always appear.
        assert_eq!(groups_of(&qs[..1]), vec!["expert", "high_pgy", "low_pgy"]);
        let mut warnings = Vec::new();
        let g = group_stats(&qs, &mut warnings);
        assert_eq!(g[1].queries, 3);
        assert_eq!(g[1].metrics["ldlj_t"].n, 3);
        assert_eq!(g[1].metrics["ldlj_a"].n, 2);
        assert!(
            warnings.iter().any(|w| w.contains("High PGY: 1 quer")),
            "{warnings:?}"
        );
        let c = comparisons(&qs);
        let t = c[0].test.as_ref().unwrap();
        // Low PGY first: both low values above every high one → U₁ = n₁n₂, r = +1.
        assert_eq!((c[0].n_first, c[0].n_second), (2, 3));
        assert_eq!(t.u1, 6.0);
        assert_eq!(t.rank_biserial, 1.0);
        assert!((t.p_value - 0.2).abs() < 1e-12, "{}", t.p_value);
    }

    /// A localized study of synthetic queries: the error of every metric against the truth
    /// block, and Table II on the truth beside the localized one.
    #[test]
    fn localized_metrics_are_checked_against_the_truth() {
        let with_truth = |group: &str, id: &str, loc: f64, truth: f64| {
            let mut q = query(group, id, [Some(loc); 4]);
            q.metrics.truth = Some(Box::new(metrics([Some(truth); 4])));
            q
        };
        let qs = vec![
            with_truth("expert", "a", 1.0, 1.5),
            with_truth("high_pgy", "b", 2.5, 2.0),
            with_truth("high_pgy", "c", 2.0, 2.1),
            with_truth("low_pgy", "d", 1.8, 3.0),
            with_truth("low_pgy", "e", 1.9, 3.2),
            // Without truth: not part of the check.
            query("low_pgy", "f", [Some(9.0); 4]),
        ];
        assert!(truth_check(&qs[5..], &[]).is_none());
        let mut w = Vec::new();
        let g = group_stats(&qs, &mut w);
        let t = truth_check(&qs, &g).unwrap();
        assert_eq!(t.queries, 5);
        let e = &t.errors[0];
        assert_eq!(e.n, 5);
        // Differences −0.5, +0.5, −0.1, −1.2, −1.3.
        assert!((e.bias.unwrap() - (-2.6 / 5.0)).abs() < 1e-12);
        assert!((e.mae.unwrap() - 3.6 / 5.0).abs() < 1e-12);
        assert!((e.worst.unwrap() + 1.3).abs() < 1e-12);
        assert_eq!(e.worst_query.as_deref(), Some("ph/e"));
        // Truth: expert < high < low. Localized over all queries, f lifts low PGY's mean to
        // the same order; without f the localized order is expert < low < high.
        let o = &t.ordering[0];
        assert_eq!(o.truth, vec!["expert", "high_pgy", "low_pgy"]);
        assert_eq!(o.localized, vec!["expert", "high_pgy", "low_pgy"]);
        assert!(o.same);
        let g2 = group_stats(&qs[..5], &mut w);
        let t2 = truth_check(&qs[..5], &g2).unwrap();
        assert_eq!(
            t2.ordering[0].localized,
            vec!["expert", "low_pgy", "high_pgy"]
        );
        assert!(!t2.ordering[0].same);
        // The U test on the truth: both low values above both high ones.
        let c = t2.comparisons[0].test.as_ref().unwrap();
        assert_eq!((c.u1, c.rank_biserial), (4.0, 1.0));
        let md = report::truth_check_markdown(&t2);
        assert!(
            md.contains("| LDLJ_t | 5 | -0.520 | 0.720 | -1.300 (ph/e) |"),
            "{md}"
        );
        assert!(
            md.contains("no (localized expert < low_pgy < high_pgy)"),
            "{md}"
        );
    }

    #[test]
    fn an_empty_group_gives_a_message_not_nan() {
        let qs = vec![
            query("low_pgy", "a", [Some(30.0); 4]),
            query("expert", "b", [Some(20.0); 4]),
        ];
        let c = comparisons(&qs);
        assert!(c.iter().all(|c| c.test.is_none()));
        assert_eq!(
            c[0].message.as_deref(),
            Some("no test: High PGY has no LDLJ_t value (n = 0)")
        );
        let mut w = Vec::new();
        let g = group_stats(&qs, &mut w);
        assert_eq!(
            stats::format_mean_sd(&g[0].metrics["ldlj_t"], 1),
            "20.0 (n = 1, no SD)"
        );
    }

    #[test]
    fn out_folder_is_replaced_only_when_it_is_a_study() {
        let d = tempfile::tempdir().unwrap();
        assert!(check_out(&d.path().join("new")).is_ok());
        assert!(check_out(d.path()).is_ok()); // empty
        std::fs::write(d.path().join("notes.txt"), "mine").unwrap();
        let e = check_out(d.path()).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        std::fs::write(d.path().join("study.json"), "{}").unwrap();
        // An earlier study with a file of the user's in it: refused, the file named.
        let e = check_out(d.path()).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("notes.txt"), "{e}");
        std::fs::remove_file(d.path().join("notes.txt")).unwrap();
        for f in STUDY_FILES {
            std::fs::write(d.path().join(f), "x").unwrap();
        }
        std::fs::create_dir_all(d.path().join("figures")).unwrap();
        std::fs::write(d.path().join("figures/box_ldlj_t.png"), "x").unwrap();
        assert!(check_out(d.path()).is_ok(), "only what a study writes");
        std::fs::write(d.path().join("figures/my_edit.xcf"), "x").unwrap();
        let e = check_out(d.path()).unwrap_err();
        assert!(e.to_string().contains("figures/my_edit.xcf"), "{e}");
        assert_eq!(slug("a b/c-d_e"), "a_b_c-d_e");
    }
}
