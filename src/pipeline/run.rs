//! `raul run`: every stage of one phantom in order — reference (with its frames), CT
//! registration, centerline, the localization of every query, navigation metrics, accuracy
//! against EM tracking where a query has an export — each
//! skipped when its record says it is up to date, so an interrupted run resumes where it
//! stopped. A query that fails does not stop (or undo) the others; the run reports it and
//! ends with the worst exit code.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use serde::Serialize;

use crate::colmap::runner::Colmap;
use crate::config::PhantomConfig;
use crate::error::{Error, Result};
use crate::pipeline::localize::{self, LocalizeRequest, LocalizeSummary};
use crate::pipeline::{centerline, evaluate, metrics, reference, register, Progress};
use crate::workspace::{computed_ago, Workspace};

/// `Done`, or `UpToDate` with what the reused step holds.
fn status(up_to_date: bool, what: impl FnOnce() -> String) -> StepStatus {
    if up_to_date {
        StepStatus::UpToDate(what())
    } else {
        StepStatus::Done
    }
}

/// What happened to one step.
#[derive(Debug, Clone, Serialize)]
#[serde(rename_all = "snake_case", tag = "status", content = "detail")]
pub enum StepStatus {
    Done,
    /// Nothing to redo: its results are current (what they are and when they were computed).
    UpToDate(String),
    /// Not applicable to this phantom (the reason is given).
    Skipped(String),
    Failed(String),
}

#[derive(Debug, Clone, Serialize)]
pub struct Step {
    pub name: String,
    #[serde(flatten)]
    pub status: StepStatus,
    pub seconds: f64,
    #[serde(skip)]
    pub exit_code: i32,
}

/// One query's line of the run summary.
#[derive(Debug, Clone, Serialize)]
pub struct QueryLine {
    pub id: String,
    pub participant: String,
    pub group: String,
    pub localization: Option<LocalizeSummary>,
    pub metrics: Option<crate::metrics::Metrics>,
    pub evaluation: Option<evaluate::Evaluation>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub phantom: String,
    pub workspace: std::path::PathBuf,
    pub reference: Option<reference::SfmSummary>,
    pub registration_scale: Option<f64>,
    pub centerline_length_mm: Option<f64>,
    pub steps: Vec<Step>,
    pub queries: Vec<QueryLine>,
    /// The phantom's `report.html` (with the 3-D view), when the metrics step wrote it.
    pub report: Option<std::path::PathBuf>,
    pub seconds: f64,
}

impl RunSummary {
    /// 0 when every step worked (or did not apply), else the worst step's exit code.
    pub fn exit_code(&self) -> i32 {
        self.steps.iter().map(|s| s.exit_code).max().unwrap_or(0)
    }
}

/// The steps `run` takes for this config, in order (for a progress display).
pub fn step_names(config: &PhantomConfig) -> Vec<String> {
    let mut v = vec!["reference".to_string()];
    v.push("register".into());
    v.push("centerline".into());
    v.extend(config.query.iter().map(|q| format!("localize {}", q.id)));
    v.push("metrics".into());
    v.push("evaluate".into());
    v
}

/// The progress prefix of step `k` of `names`: "[k+1/N] name".
fn step_prefix(names: &[String], k: usize) -> String {
    format!("[{}/{}] {}", k + 1, names.len(), names[k])
}

/// Which steps `raul run` takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope<'a> {
    /// Every step of the phantom.
    All,
    /// Only the phantom's own steps (reference, CT registration, centerline and the calyx
    /// tree the anatomy metrics read): a cluster's first job, before the query tasks.
    Reference,
    /// Only this query's steps (localize, metrics, evaluate), against a reference whose steps
    /// are done and current (else an error that says so): one task of a cluster's array.
    /// Writes nothing outside the query's folder and its stage records.
    Query(&'a str),
}

pub fn run(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    force: bool,
    jobs: usize,
    scope: Scope<'_>,
    progress: &Progress,
) -> Result<RunSummary> {
    if let Scope::Query(id) = scope {
        return run_query(config, ws, colmap, id, force, progress);
    }
    let reference_only = scope == Scope::Reference;
    let started = Instant::now();
    let names = if reference_only {
        step_names(config)[..3].to_vec()
    } else {
        step_names(config)
    };
    let total = names.len();
    // Progress of step k: "[k/N] name: phase".
    let step_progress = |k: usize| progress.prefixed(step_prefix(&names, k));
    let log = StepLog::default();

    // The reference: without it nothing else can run, so its failure ends the run. While
    // COLMAP maps it, the queries' features are extracted (see `WorkOrder`).
    let t = Instant::now();
    let ahead = WorkOrder::new(config);
    let (reference, extracting) = reference_and_features_ahead(
        config,
        ws,
        colmap,
        force,
        // The queries' features are theirs to extract when only the reference runs.
        !reference_only,
        jobs,
        &ahead,
        &names,
        progress,
    );
    let reference = reference?;
    let st = status(reference.up_to_date, || {
        format!(
            "{:.1}% of the frames registered, {}",
            reference.registered_pct,
            computed_ago(reference.computed_unix_s)
        )
    });
    log.record("reference", t, Ok(st));

    let ct = ct_steps(config, ws, force, &log, &step_progress)?;
    let summary = |queries, report| RunSummary {
        phantom: config.phantom.name.clone(),
        workspace: ws.root().to_path_buf(),
        reference: Some(reference.clone()),
        registration_scale: ct.registration_scale,
        centerline_length_mm: ct.centerline_length_mm,
        steps: log.take(),
        queries,
        report,
        seconds: started.elapsed().as_secs_f64(),
    };
    if reference_only {
        // The calyx tree the query tasks' anatomy metrics read (they only read it).
        if ct.centerline_length_mm.is_some() {
            metrics::anatomy_inputs(config, ws)?;
        }
        return Ok(summary(Vec::new(), None));
    }

    // Every query, `jobs` at a time; one failing does not stop the others.
    let done = localize_queries(config, ws, colmap, force, jobs, &ahead, &|i| {
        step_progress(3 + i)
    });
    let localizations = record_localizations(config, done, &log);
    // The extraction ahead has stopped by now (its queries were waited for): finish it.
    drop(extracting);
    stop_if_interrupted()?;

    progress.update(&format!("[{}/{total}] metrics", total - 1), 0, 1);
    let (query_metrics, report) = metrics_step(config, ws, force, &ct, &log);
    stop_if_interrupted()?;
    progress.update(&format!("[{total}/{total}] evaluate"), 0, 1);
    let evaluations = evaluate_step(config, ws, force, &ct, !localizations.is_empty(), &log);

    let queries = query_lines(config, &localizations, &query_metrics, &evaluations);
    Ok(summary(queries, report))
}

/// The steps of a run in the order they were taken.
#[derive(Default)]
struct StepLog(std::cell::RefCell<Vec<Step>>);

impl StepLog {
    fn record_seconds(&self, name: &str, seconds: f64, r: std::result::Result<StepStatus, Error>) {
        let (status, code) = match r {
            Ok(s) => (s, 0),
            Err(e) => (StepStatus::Failed(e.to_string()), e.exit_code()),
        };
        tracing::info!("run: {name}: {status:?}");
        self.0.borrow_mut().push(Step {
            name: name.to_string(),
            status,
            seconds,
            exit_code: code,
        });
    }

    fn record(&self, name: &str, t: Instant, r: std::result::Result<StepStatus, Error>) {
        self.record_seconds(name, t.elapsed().as_secs_f64(), r)
    }

    fn take(&self) -> Vec<Step> {
        std::mem::take(&mut self.0.borrow_mut())
    }
}

/// What the CT steps left for the later ones.
struct CtSteps {
    registration_scale: Option<f64>,
    centerline_length_mm: Option<f64>,
    /// Why later steps have no trajectory in mm, when `registration_scale` is `None`.
    unregistered: &'static str,
}

/// CT registration and centerline (steps 2 and 3), when the phantom has a CT.
fn ct_steps(
    config: &PhantomConfig,
    ws: &Workspace,
    force: bool,
    log: &StepLog,
    step_progress: &dyn Fn(usize) -> Progress,
) -> Result<CtSteps> {
    let no_ct = || Ok(StepStatus::Skipped("no [ct] section in the config".into()));
    let mut registration_scale = None;
    let mut centerline_length_mm = None;
    let t = Instant::now();
    let r = match &config.ct {
        None => no_ct(),
        // With landmarks, or without (the landmark-free search).
        Some(_) => register::run(config, ws, force, &step_progress(1)).map(|s| {
            registration_scale = Some(s.file.registration.model_to_ct.scale);
            status(s.up_to_date, || {
                format!("scale {:.4}", s.file.registration.model_to_ct.scale)
            })
        }),
    };
    // A failed registration is named as such by the steps it stops (not "not registered":
    // an earlier model_to_ct.json may well exist).
    let unregistered = match &r {
        Err(_) => {
            "the CT registration failed (see register above), so there is no trajectory in mm"
        }
        Ok(_) => "the reference is not registered to a CT, so there is no trajectory in mm",
    };
    log.record("register", t, r);
    stop_if_interrupted()?;
    let t = Instant::now();
    let r = match &config.ct {
        None => no_ct(),
        Some(_) => centerline::run(config, ws, force, &step_progress(2)).map(|s| {
            centerline_length_mm = Some(s.total_length_mm);
            status(s.up_to_date, || format!("{:.1} mm", s.total_length_mm))
        }),
    };
    log.record("centerline", t, r);
    stop_if_interrupted()?;
    Ok(CtSteps {
        registration_scale,
        centerline_length_mm,
        unregistered,
    })
}

/// Each query's localization (`localize_queries`' outcomes, in config order) recorded as its
/// own step; the summaries of those localized.
fn record_localizations(
    config: &PhantomConfig,
    done: Vec<Option<Localized>>,
    log: &StepLog,
) -> Vec<LocalizeSummary> {
    let mut localizations = Vec::new();
    for (q, outcome) in config.query.iter().zip(done) {
        let Some((seconds, r)) = outcome else {
            continue;
        };
        let r = r.map(|s| {
            let st = status(s.up_to_date, || {
                format!(
                    "localized {:.1}%, {}",
                    s.coverage_pct,
                    computed_ago(s.computed_unix_s)
                )
            });
            localizations.push(s);
            st
        });
        log.record_seconds(&format!("localize {}", q.id), seconds, r);
    }
    localizations
}

/// Metrics of every localized query (they need the trajectory in the CT frame), and the
/// phantom's report.
fn metrics_step(
    config: &PhantomConfig,
    ws: &Workspace,
    force: bool,
    ct: &CtSteps,
    log: &StepLog,
) -> (Vec<metrics::QueryMetrics>, Option<std::path::PathBuf>) {
    let t = Instant::now();
    let mut query_metrics = Vec::new();
    let mut report = None;
    let r = if ct.registration_scale.is_none() {
        Ok(StepStatus::Skipped(ct.unregistered.into()))
    } else {
        metrics::run(config, ws, None, force).map(|s| {
            let current = s.queries.iter().all(|q| q.up_to_date);
            report = s.report;
            query_metrics = s.queries;
            status(current, || format!("{} queries", query_metrics.len()))
        })
    };
    log.record("metrics", t, r);
    (query_metrics, report)
}

/// Accuracy against EM tracking, for the queries that have an export.
fn evaluate_step(
    config: &PhantomConfig,
    ws: &Workspace,
    force: bool,
    ct: &CtSteps,
    any_localized: bool,
    log: &StepLog,
) -> Vec<evaluate::QueryEvaluation> {
    let t = Instant::now();
    let mut evaluations = Vec::new();
    let r = if !config.query.iter().any(|q| q.em.is_some()) {
        Ok(StepStatus::Skipped(
            "no query has an EM export (query.em)".into(),
        ))
    } else if ct.registration_scale.is_none() {
        Ok(StepStatus::Skipped(ct.unregistered.into()))
    } else if !any_localized {
        Ok(StepStatus::Skipped("no query was localized".into()))
    } else {
        evaluate::run(config, ws, None, force).map(|s| {
            let current = s.queries.iter().all(|q| q.up_to_date);
            evaluations = s.queries;
            status(current, || format!("{} queries", evaluations.len()))
        })
    };
    log.record("evaluate", t, r);
    evaluations
}

/// The phantom's own steps are done and current, so its queries can be localized against
/// them without writing anything of the phantom's: else an error naming what is missing and
/// the command that makes it.
pub fn check_reference_ready(config: &PhantomConfig, ws: &Workspace) -> Result<()> {
    let steps = [
        (
            crate::pipeline::surface::current(config, ws)?,
            "the CT surface from ct.segmentation",
            ws.ct_surface_ply(),
        ),
        (
            reference::current(config, ws)?,
            "the reference model",
            ws.reference_model(),
        ),
        (
            register::current(config, ws)?,
            "the CT registration",
            ws.model_to_ct_json(),
        ),
        (
            centerline::current(config, ws)?,
            "the centerline",
            ws.centerline_json(),
        ),
        (
            metrics::calyx_tree_current(config, ws)?,
            "the calyx tree",
            metrics::calyx_tree_json(ws),
        ),
    ];
    if let Some((_, what, path)) = steps.into_iter().find(|(current, _, _)| !current) {
        return Err(Error::input(
            path,
            format!(
                "{what} is missing or not current: the phantom's reference steps must be done first (`raul run {} --reference-only`; on a cluster, the phantom's reference job)",
                config.source.display()
            ),
        ));
    }
    Ok(())
}

/// [`Scope::Query`]: localize, metrics and evaluate of one query. A step that fails is
/// recorded and the ones after it that need it are skipped.
fn run_query(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    id: &str,
    force: bool,
    progress: &Progress,
) -> Result<RunSummary> {
    let started = Instant::now();
    let q = config.query_by_id(id)?;
    check_reference_ready(config, ws)?;
    let paths = reference::SfmPaths {
        dir: ws.reference_dir(),
    };
    let reference: Option<reference::SfmSummary> = crate::atomic::read_json(&paths.summary()).ok();
    let registered = crate::pipeline::register::load_model_to_ct(ws)?;
    let centerline_length_mm =
        crate::atomic::read_json::<crate::anatomy::centerline::Centerline>(&ws.centerline_json())
            .ok()
            .map(|c| c.total_length_mm);
    let mut steps = Vec::new();
    let mut record = |name: String, t: Instant, r: std::result::Result<StepStatus, Error>| {
        let (status, exit_code) = match r {
            Ok(s) => (s, 0),
            Err(e) => (StepStatus::Failed(e.to_string()), e.exit_code()),
        };
        tracing::info!("run: {name}: {status:?}");
        steps.push(Step {
            name,
            status,
            seconds: t.elapsed().as_secs_f64(),
            exit_code,
        });
    };
    let names = ["localize", "metrics", "evaluate"].map(|s| format!("{s} {id}"));
    let prefixed = |k: usize| progress.prefixed(format!("[{}/3] {}", k + 1, names[k]));

    let t = Instant::now();
    let req = LocalizeRequest::from_config(config, id);
    let localized = localize::run(config, ws, colmap, &req, force, &prefixed(0));
    let localization = localized.as_ref().ok().cloned();
    record(
        names[0].clone(),
        t,
        localized.map(|s| {
            status(s.up_to_date, || {
                format!(
                    "localized {:.1}%, {}",
                    s.coverage_pct,
                    computed_ago(s.computed_unix_s)
                )
            })
        }),
    );
    stop_if_interrupted()?;

    let t = Instant::now();
    let mut query_metrics = Vec::new();
    let r = if localization.is_none() {
        Ok(StepStatus::Skipped("the localization failed".into()))
    } else if registered.is_none() {
        Ok(StepStatus::Skipped(
            "the reference is not registered to a CT, so there is no trajectory in mm".into(),
        ))
    } else {
        prefixed(1).update("metrics", 0, 1);
        metrics::run_query_only(config, ws, id, force).map(|s| {
            let current = s.queries.iter().all(|q| q.up_to_date);
            query_metrics = s.queries;
            status(current, || "computed earlier".into())
        })
    };
    record(names[1].clone(), t, r);
    stop_if_interrupted()?;

    let t = Instant::now();
    let mut evaluations = Vec::new();
    let r = if q.em.is_none() {
        Ok(StepStatus::Skipped(
            "the query has no EM export (query.em)".into(),
        ))
    } else if localization.is_none() || registered.is_none() {
        Ok(StepStatus::Skipped(
            "no trajectory in mm (see the steps above)".into(),
        ))
    } else {
        prefixed(2).update("evaluate", 0, 1);
        evaluate::run(config, ws, Some(id), force).map(|s| {
            let current = s.queries.iter().all(|q| q.up_to_date);
            evaluations = s.queries;
            status(current, || "computed earlier".into())
        })
    };
    record(names[2].clone(), t, r);

    let localizations: Vec<LocalizeSummary> = localization.into_iter().collect();
    let mut queries = query_lines(config, &localizations, &query_metrics, &evaluations);
    queries.retain(|l| l.id == id);
    Ok(RunSummary {
        phantom: config.phantom.name.clone(),
        workspace: ws.root().to_path_buf(),
        reference,
        registration_scale: registered.map(|s| s.scale),
        centerline_length_mm,
        steps,
        queries,
        // A query task writes only its own files; the study job writes the phantom's.
        report: None,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// One line per query of the config, with what the run has of it.
fn query_lines(
    config: &PhantomConfig,
    localizations: &[LocalizeSummary],
    metrics: &[metrics::QueryMetrics],
    evaluations: &[evaluate::QueryEvaluation],
) -> Vec<QueryLine> {
    config
        .query
        .iter()
        .map(|q| QueryLine {
            id: q.id.clone(),
            participant: q.participant.clone(),
            group: q.group.clone(),
            localization: localizations.iter().find(|s| s.query_id == q.id).cloned(),
            metrics: metrics
                .iter()
                .find(|m| m.query_id == q.id)
                .map(|m| m.metrics.clone()),
            evaluation: evaluations
                .iter()
                .find(|e| e.query_id == q.id)
                .map(|e| e.evaluation.clone()),
        })
        .collect()
}

/// Step 1, the reference, with the queries' features extracted ahead while it is mapped
/// (not with `force`, nor without `extract_ahead`): its summary and the extracting thread, to be dropped (stopped and
/// joined) once the localizations are done.
#[allow(clippy::too_many_arguments)]
fn reference_and_features_ahead(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    force: bool,
    extract_ahead: bool,
    jobs: usize,
    ahead: &Arc<WorkOrder>,
    names: &[String],
    progress: &Progress,
) -> (Result<reference::SfmSummary>, Option<Extracting>) {
    let (ready, wait) = std::sync::mpsc::channel::<()>();
    // Its own progress lane, after the localizations' (`jobs` of them).
    let extracting = (!force && extract_ahead).then(|| {
        let (names, progress) = (names.to_vec(), progress.clone());
        ahead.extract_ahead(config, ws, colmap, wait, move |i: usize| {
            progress
                .prefixed(step_prefix(&names, 3 + i))
                .in_lane(jobs.max(1))
        })
    });
    let p = progress.prefixed(step_prefix(names, 0));
    let reference = reference::run_notifying(config, ws, colmap, force, &p, &mut || {
        let _ = ready.send(());
    });
    // `ready` is dropped here: a thread still waiting learns that there is nothing to
    // extract ahead (the model was up to date, or the reference failed).
    drop(ready);
    ahead.stop();
    (reference, extracting)
}

/// How the queries are worked on: longest first (by their videos' seconds), so that with a
/// few lanes the last to finish is a short one and no core waits long for it (the demo, seed
/// 1, in config order: its longest query, 748 frames, ran alone for its last 45 s); each by
/// one thread at a time (its lock).
///
/// Their Stage 1.1 (frames, SIFT) is extracted ahead while COLMAP maps the reference: the
/// mapper keeps about one of two cores busy (the demo reference: 139% CPU over its 128 s),
/// and a query's features need only the reference's database. One thread at the lowest
/// priority (so the mapper is hardly slowed; the tools it starts inherit it) takes the
/// queries in this order until stopped; a localization that comes to a query still being
/// extracted waits for it, then finds its features up to date. Not with `--force` (the
/// localization would extract them again).
struct WorkOrder {
    /// Indices into `config.query`, longest first.
    order: Vec<usize>,
    stop: AtomicBool,
    locks: Vec<Mutex<()>>,
}

/// The thread of [`WorkOrder::start`]; stopped and joined on drop.
struct Extracting {
    ahead: Arc<WorkOrder>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for Extracting {
    fn drop(&mut self) {
        self.ahead.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl WorkOrder {
    fn new(config: &PhantomConfig) -> Arc<WorkOrder> {
        let seconds: Vec<f64> = config
            .query
            .iter()
            .map(|q| query_seconds(config, &q.id))
            .collect();
        Arc::new(WorkOrder {
            order: longest_first(&seconds),
            stop: AtomicBool::new(false),
            locks: config.query.iter().map(|_| Mutex::new(())).collect(),
        })
    }

    fn stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    /// Query `i`, for one thread at a time.
    fn lock(&self, i: usize) -> MutexGuard<'_, ()> {
        self.locks[i].lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A thread that waits for `ready` (the reference database is final), then extracts the
    /// queries' features in config order until stopped.
    fn extract_ahead(
        self: &Arc<Self>,
        config: &PhantomConfig,
        ws: &Workspace,
        colmap: &Colmap,
        ready: std::sync::mpsc::Receiver<()>,
        progress_of: impl Fn(usize) -> Progress + Send + 'static,
    ) -> Extracting {
        let (ahead, config, ws, colmap) =
            (self.clone(), config.clone(), ws.clone(), colmap.clone());
        let thread = std::thread::Builder::new()
            .name("features-ahead".into())
            .spawn(move || {
                if ready.recv().is_err() {
                    return;
                }
                lowest_priority();
                for &i in &ahead.order {
                    let q = &config.query[i];
                    if ahead.stop.load(Ordering::SeqCst) || crate::process::interrupted().is_some()
                    {
                        break;
                    }
                    // Already being localized: the rest is the localizations' too.
                    let Ok(_working) = ahead.locks[i].try_lock() else {
                        break;
                    };
                    let t = Instant::now();
                    match localize::extract_features(&config, &ws, &colmap, &q.id, &progress_of(i))
                    {
                        Ok(ran) => tracing::info!(
                            query = %q.id,
                            ran,
                            seconds = t.elapsed().as_secs_f64(),
                            "features extracted while the reference is mapped"
                        ),
                        // The localization meets it again and reports it.
                        Err(e) => tracing::debug!(query = %q.id, "features ahead: {e}"),
                    }
                }
            })
            .map_err(|e| tracing::warn!("no thread to extract the queries' features ahead: {e}"))
            .ok();
        Extracting {
            ahead: self.clone(),
            thread,
        }
    }
}

/// The seconds of a query's video (an image folder: its images over their rate); 0 when it
/// cannot be read (its localization says why).
fn query_seconds(config: &PhantomConfig, id: &str) -> f64 {
    let Ok(source) = config.video_source(id) else {
        return 0.0;
    };
    match crate::video::image_folder(&source.video) {
        Some((dir, pattern)) => crate::video::list_images(&dir, pattern.as_deref())
            .map(|l| l.images.len() as f64 / source.image_fps.unwrap_or(1.0))
            .unwrap_or(0.0),
        None => crate::video::probe(&source.video)
            .map(|i| i.duration_s)
            .unwrap_or(0.0),
    }
}

/// Indices of `seconds`, the longest first; equal ones in their order.
fn longest_first(seconds: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..seconds.len()).collect();
    order.sort_by(|&a, &b| seconds[b].total_cmp(&seconds[a]));
    order
}

/// This thread, and the processes it starts from now on, at the lowest CPU priority (nice 19;
/// on Linux a thread's nice value is its own and children inherit it).
fn lowest_priority() {
    // SAFETY: setpriority only changes this thread's scheduling priority.
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 19) };
    if r != 0 {
        tracing::debug!(
            "setpriority: {} (the features ahead run at normal priority)",
            std::io::Error::last_os_error()
        );
    }
}

/// A query's localization: the seconds it took and its outcome.
type Localized = (f64, Result<LocalizeSummary>);

/// Localize every query of `config`, `jobs` at a time, each job with its share of the cores
/// (COLMAP's `*.num_threads` capped, RAUL's own work in a pool of that size). In config
/// order: the seconds each took and its outcome, `None` for a query not started because the
/// run was interrupted. Queries write only under their own folders, so jobs share nothing
/// they write.
fn localize_queries(
    config: &PhantomConfig,
    ws: &Workspace,
    colmap: &Colmap,
    force: bool,
    jobs: usize,
    ahead: &WorkOrder,
    progress_of: &(dyn Fn(usize) -> Progress + Sync),
) -> Vec<Option<Localized>> {
    let n = config.query.len();
    let jobs = jobs.clamp(1, n.max(1));
    let cores = crate::process::cpus();
    let share = (cores / jobs).max(1);
    let colmap = match jobs {
        1 => colmap.clone(),
        _ => colmap.with_max_threads(share),
    };
    if jobs > 1 {
        tracing::info!(jobs, threads_each = share, "localizing {n} queries");
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<Localized>>> =
        (0..n).map(|_| std::sync::Mutex::new(None)).collect();
    let lane = std::sync::atomic::AtomicUsize::new(0);
    let work = || {
        let lane = lane.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let pool = (jobs > 1)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(share)
                    .build()
                    .ok()
            })
            .flatten();
        loop {
            if crate::process::interrupted().is_some() {
                break;
            }
            let k = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let Some(&i) = ahead.order.get(k) else {
                break;
            };
            let _query = ahead.lock(i);
            let t = Instant::now();
            let req = LocalizeRequest::from_config(config, &config.query[i].id);
            let p = progress_of(i).in_lane(lane);
            let one = || localize::run(config, ws, &colmap, &req, force, &p);
            let r = match &pool {
                Some(pool) => pool.install(one),
                None => one(),
            };
            if let Ok(mut slot) = slots[i].lock() {
                *slot = Some((t.elapsed().as_secs_f64(), r));
            }
        }
    };
    if jobs == 1 {
        work();
    } else {
        std::thread::scope(|s| {
            for _ in 0..jobs {
                s.spawn(work);
            }
        });
    }
    slots
        .into_iter()
        .map(|m| m.into_inner().ok().flatten())
        .collect()
}

/// After Ctrl-C or SIGTERM the run stops at the step that was interrupted (the others would
/// fail one after the other); what finished is kept.
fn stop_if_interrupted() -> Result<()> {
    match crate::process::interrupted() {
        Some(sig) => Err(Error::Interrupted(sig)),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_longest_query_comes_first_and_ties_keep_their_order() {
        assert_eq!(
            longest_first(&[34.8, 48.4, 69.8, 30.6, 41.2, 74.8]),
            [5, 2, 1, 4, 0, 3]
        );
        assert_eq!(longest_first(&[10.0, 0.0, 10.0, 20.0]), [3, 0, 2, 1]);
        assert!(longest_first(&[]).is_empty());
    }
}
