//! `raul study CONFIG... --out DIR --scheduler slurm`: the study as Slurm jobs. Per phantom one
//! job for its own steps (`raul run CONFIG --reference-only`: reference, CT registration,
//! centerline), then a job array with one task per query (`raul run CONFIG --query ID`:
//! localize, metrics, evaluate) that starts when it succeeded (`afterok`), then one job for
//! the study and its report (`raul study CONFIG... --out DIR`) after every array.
//!
//! The sbatch scripts are written to `DIR/slurm/` (a person can read and resubmit them), the
//! job ids of every submission to `DIR/slurm/jobs.json`, the jobs' logs to `DIR/slurm/logs/`.
//! Submitting again after failures submits only what is not done: a phantom whose reference
//! steps are current gets no reference job, a query whose latest task succeeded (after the
//! reference it used was made) gets no array task. Nothing is submitted while jobs of an
//! earlier submission are still queued or running.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic::{read_json, write_atomic, write_json_atomic};
use crate::config::PhantomConfig;
use crate::error::{io_err, Error, Result};
use crate::process::{output, ToolCommand, ToolError};
use crate::workspace::{now_unix_s, Workspace};

/// What the jobs ask of Slurm (each given only when set; the site's defaults otherwise).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    pub account: Option<String>,
    /// Time limit of each job (Slurm's forms: `MM`, `HH:MM:SS`, `D-HH`).
    pub time: Option<String>,
    /// CPUs of each job (`--cpus-per-task`); RAUL's threads and COLMAP's follow it.
    pub cpus: Option<u32>,
    /// Memory of each job (`--mem`, e.g. `8G`).
    pub mem: Option<String>,
    /// Write the scripts, submit nothing.
    pub dry_run: bool,
}

/// `queries/<id>/task.json`: the outcome of the latest `raul run CONFIG --query ID`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QueryTask {
    pub query_id: String,
    pub ok: bool,
    pub exit_code: i32,
    /// The failed step's message (or the error that stopped the task).
    pub error: Option<String>,
    pub finished_unix_s: u64,
    pub slurm_job: Option<String>,
}

/// Where a query's task record is.
pub fn task_json(ws: &Workspace, query_id: &str) -> PathBuf {
    ws.query_dir(query_id).join("task.json")
}

/// Record the outcome of a query run (`raul run --query`).
pub fn write_task(ws: &Workspace, task: &QueryTask) -> Result<()> {
    write_json_atomic(&task_json(ws, &task.query_id), task)
}

/// `DIR/slurm/jobs.json`: every submission of the study, oldest first.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct JobsFile {
    pub configs: Vec<PathBuf>,
    pub submissions: Vec<Submission>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Submission {
    pub submitted_unix_s: u64,
    pub dry_run: bool,
    pub options: SlurmOptions,
    pub jobs: Vec<JobRecord>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    Reference,
    Queries,
    Study,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobRecord {
    pub kind: JobKind,
    /// The phantom (not for the study job).
    pub phantom: Option<String>,
    pub config: Option<PathBuf>,
    pub script: PathBuf,
    /// Slurm's job id (`None` for a dry run).
    pub job_id: Option<String>,
    /// For an array: (task index, query id) of each task submitted.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tasks: Vec<(usize, String)>,
    /// The jobs this one waits for (`afterok`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub after: Vec<String>,
}

pub fn slurm_dir(out: &Path) -> PathBuf {
    out.join("slurm")
}

pub fn jobs_json(out: &Path) -> PathBuf {
    slurm_dir(out).join("jobs.json")
}

pub fn logs_dir(out: &Path) -> PathBuf {
    slurm_dir(out).join("logs")
}

/// The log of an array task as the queries script names it.
pub fn task_log(out: &Path, phantom_index: usize, array_job: &str, task: usize) -> PathBuf {
    logs_dir(out).join(format!("{phantom_index:02}-queries-{array_job}_{task}.out"))
}

/// The log of a single job (reference or study) as its script names it.
pub fn job_log(out: &Path, stem: &str, job: &str) -> PathBuf {
    logs_dir(out).join(format!("{stem}-{job}.out"))
}

/// What one submission did.
#[derive(Debug, Clone, Serialize)]
pub struct SubmitSummary {
    pub out: PathBuf,
    pub scripts: Vec<PathBuf>,
    pub jobs: Vec<JobRecord>,
    /// Queries not submitted because their latest task succeeded, per phantom.
    pub already_done: Vec<(String, Vec<String>)>,
    pub dry_run: bool,
}

/// One phantom of the study, as the scripts need it.
struct Phantom {
    index: usize,
    config: PhantomConfig,
    ws: Workspace,
}

/// Write the scripts and submit (or not, `dry_run`) what is not done.
pub fn submit(configs: &[PathBuf], out: &Path, options: &SlurmOptions) -> Result<SubmitSummary> {
    if configs.is_empty() {
        return Err(Error::input(out, "no phantom config given"));
    }
    super::check_out(out)?;
    let out = crate::workspace::absolute(out);
    let raul = std::env::current_exe().map_err(|e| Error::Internal(e.to_string()))?;
    let mut phantoms = Vec::new();
    for (k, c) in configs.iter().enumerate() {
        let config = PhantomConfig::load(c)?;
        let ws = Workspace::new(&config.phantom.workspace);
        phantoms.push(Phantom {
            index: k + 1,
            config,
            ws,
        });
    }
    let jobs_path = jobs_json(&out);
    let mut history: JobsFile = if jobs_path.is_file() {
        read_json(&jobs_path)?
    } else {
        JobsFile::default()
    };
    if !options.dry_run {
        let active = active_jobs(&history)?;
        if !active.is_empty() {
            return Err(Error::input(
                &jobs_path,
                format!(
                    "jobs of an earlier submission are still queued or running ({}); wait for them (`raul status {}`) or cancel them with scancel, then submit again",
                    active.join(", "),
                    out.display()
                ),
            ));
        }
    }
    std::fs::create_dir_all(logs_dir(&out)).map_err(io_err(logs_dir(&out)))?;
    let mut sub = Submitter {
        raul,
        dir: slurm_dir(&out),
        out: out.clone(),
        options,
        scripts: Vec::new(),
        jobs: Vec::new(),
    };
    let mut already_done = Vec::new();
    let mut study_after = Vec::new();
    for p in &phantoms {
        let (done, after) = sub.phantom(p)?;
        already_done.push((p.config.phantom.name.clone(), done));
        study_after.extend(after);
    }
    let configs_abs: Vec<PathBuf> = phantoms
        .iter()
        .map(|p| crate::workspace::absolute(&p.config.source))
        .collect();
    sub.study(&configs_abs, study_after)?;
    history.configs = configs_abs;
    history.submissions.push(Submission {
        submitted_unix_s: now_unix_s(),
        dry_run: options.dry_run,
        options: options.clone(),
        jobs: sub.jobs.clone(),
    });
    write_json_atomic(&jobs_path, &history)?;
    Ok(SubmitSummary {
        out,
        scripts: sub.scripts,
        jobs: sub.jobs,
        already_done,
        dry_run: options.dry_run,
    })
}

/// The scripts written and the jobs submitted so far.
struct Submitter<'a> {
    raul: PathBuf,
    out: PathBuf,
    dir: PathBuf,
    options: &'a SlurmOptions,
    scripts: Vec<PathBuf>,
    jobs: Vec<JobRecord>,
}

impl Submitter<'_> {
    /// A phantom's reference job (unless its steps are current) and its query array (the
    /// queries not done since the reference was made). Returns the queries already done and
    /// the jobs the study must wait for.
    fn phantom(&mut self, p: &Phantom) -> Result<(Vec<String>, Vec<String>)> {
        let name = &p.config.phantom.name;
        let config_abs = crate::workspace::absolute(&p.config.source);
        // The phantom's own steps, unless they are current.
        let ready = crate::pipeline::run::check_reference_ready(&p.config, &p.ws).is_ok();
        let stem = format!("{:02}-reference", p.index);
        let script = self.dir.join(format!("{stem}.sbatch"));
        write_atomic(
            &script,
            reference_script(
                &self.raul,
                &config_abs,
                &self.out,
                &stem,
                name,
                self.options,
            )
            .as_bytes(),
        )?;
        self.scripts.push(script.clone());
        let mut after = Vec::new();
        if !ready {
            let job_id = sbatch(&script, &[], self.options.dry_run)?;
            if let Some(j) = &job_id {
                after.push(j.clone());
            }
            self.jobs.push(JobRecord {
                kind: JobKind::Reference,
                phantom: Some(name.clone()),
                config: Some(config_abs.clone()),
                script,
                job_id,
                tasks: Vec::new(),
                after: Vec::new(),
            });
        }
        let (todo, done) = queries_to_do(p, ready);
        let stem = format!("{:02}-queries", p.index);
        let script = self.dir.join(format!("{stem}.sbatch"));
        let ids: Vec<&str> = p.config.query.iter().map(|q| q.id.as_str()).collect();
        write_atomic(
            &script,
            queries_script(
                &self.raul,
                &config_abs,
                &self.out,
                &stem,
                name,
                &ids,
                self.options,
            )
            .as_bytes(),
        )?;
        self.scripts.push(script.clone());
        if todo.is_empty() {
            return Ok((done, after));
        }
        let indices: Vec<String> = todo.iter().map(|(i, _)| i.to_string()).collect();
        let mut args = vec![format!("--array={}", indices.join(","))];
        if !after.is_empty() {
            args.push(format!("--dependency=afterok:{}", after.join(":")));
            args.push("--kill-on-invalid-dep=yes".into());
        }
        let job_id = sbatch(&script, &args, self.options.dry_run)?;
        self.jobs.push(JobRecord {
            kind: JobKind::Queries,
            phantom: Some(name.clone()),
            config: Some(config_abs),
            script,
            job_id: job_id.clone(),
            tasks: todo,
            after,
        });
        Ok((done, job_id.into_iter().collect()))
    }

    /// The study job, after every job in `after`.
    fn study(&mut self, configs_abs: &[PathBuf], after: Vec<String>) -> Result<()> {
        let script = self.dir.join("study.sbatch");
        write_atomic(
            &script,
            study_script(&self.raul, configs_abs, &self.out, self.options).as_bytes(),
        )?;
        self.scripts.push(script.clone());
        let mut args = Vec::new();
        if !after.is_empty() {
            args.push(format!("--dependency=afterok:{}", after.join(":")));
            args.push("--kill-on-invalid-dep=yes".into());
        }
        let job_id = sbatch(&script, &args, self.options.dry_run)?;
        self.jobs.push(JobRecord {
            kind: JobKind::Study,
            phantom: None,
            config: None,
            script,
            job_id,
            tasks: Vec::new(),
            after,
        });
        Ok(())
    }
}

/// The queries whose latest task did not succeed after the reference was made (their index
/// in the config and id), and the ids of those that did.
fn queries_to_do(p: &Phantom, ready: bool) -> (Vec<(usize, String)>, Vec<String>) {
    let reference_made = reference_finished_unix_s(&p.ws);
    let mut todo = Vec::new();
    let mut done = Vec::new();
    for (i, q) in p.config.query.iter().enumerate() {
        let finished = read_json::<QueryTask>(&task_json(&p.ws, &q.id))
            .ok()
            .filter(|t| t.ok && ready && reference_made.is_some_and(|r| t.finished_unix_s >= r));
        if finished.is_some() {
            done.push(q.id.clone());
        } else {
            todo.push((i, q.id.clone()));
        }
    }
    (todo, done)
}

/// When the reference model the queries are localized against was made (its stage record).
fn reference_finished_unix_s(ws: &Workspace) -> Option<u64> {
    let record: serde_json::Value =
        read_json(&ws.stages_dir().join("reference__model.json")).ok()?;
    record.get("finished_unix_s")?.as_u64()
}

/// A single-quoted shell word.
fn sh(s: impl AsRef<std::ffi::OsStr>) -> String {
    let s = s.as_ref().to_string_lossy();
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The `#SBATCH` lines every job shares.
fn header(job_name: &str, log: &str, options: &SlurmOptions) -> String {
    let mut h = format!(
        "#!/bin/bash\n#SBATCH --job-name={job_name}\n#SBATCH --output={log}\n#SBATCH --open-mode=append\n"
    );
    if let Some(p) = &options.partition {
        h += &format!("#SBATCH --partition={p}\n");
    }
    if let Some(a) = &options.account {
        h += &format!("#SBATCH --account={a}\n");
    }
    if let Some(t) = &options.time {
        h += &format!("#SBATCH --time={t}\n");
    }
    if let Some(c) = options.cpus {
        h += &format!("#SBATCH --cpus-per-task={c}\n");
    }
    if let Some(m) = &options.mem {
        h += &format!("#SBATCH --mem={m}\n");
    }
    h
}

/// A job name Slurm shows: `raul-<what>-<phantom>` with only safe characters.
fn job_name(what: &str, phantom: &str) -> String {
    let clean: String = phantom
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("raul-{what}-{clean}")
}

fn reference_script(
    raul: &Path,
    config: &Path,
    out: &Path,
    stem: &str,
    phantom: &str,
    options: &SlurmOptions,
) -> String {
    let log = logs_dir(out).join(format!("{stem}-%j.out"));
    format!(
        "{}\
# The phantom's own steps: reference, CT registration, centerline (RAUL skips what is current).\n\
set -euo pipefail\n\
exec {} run {} --reference-only\n",
        header(
            &job_name("reference", phantom),
            &log.to_string_lossy(),
            options
        ),
        sh(raul),
        sh(config)
    )
}

fn queries_script(
    raul: &Path,
    config: &Path,
    out: &Path,
    stem: &str,
    phantom: &str,
    ids: &[&str],
    options: &SlurmOptions,
) -> String {
    let log = logs_dir(out).join(format!("{stem}-%A_%a.out"));
    let words: Vec<String> = ids.iter().map(sh).collect();
    format!(
        "{}\
# One array task per query (the task index is the query's place in the config): localize,\n\
# metrics, evaluate. Submit with --array=INDICES; each task writes only queries/<id>/.\n\
set -euo pipefail\n\
queries=({})\n\
id=\"${{queries[$SLURM_ARRAY_TASK_ID]}}\"\n\
exec {} run {} --query \"$id\"\n",
        header(
            &job_name("queries", phantom),
            &log.to_string_lossy(),
            options
        ),
        words.join(" "),
        sh(raul),
        sh(config)
    )
}

fn study_script(raul: &Path, configs: &[PathBuf], out: &Path, options: &SlurmOptions) -> String {
    let log = logs_dir(out).join("study-%j.out");
    let configs: Vec<String> = configs.iter().map(sh).collect();
    let mut s = header("raul-study", &log.to_string_lossy(), options);
    s += "# After every query task: each phantom's metrics.csv, then the study and its report.\n";
    s += "set -euo pipefail\n";
    for c in &configs {
        s += &format!("{} metrics {}\n", sh(raul), c);
    }
    s += &format!(
        "exec {} study {} --out {}\n",
        sh(raul),
        configs.join(" "),
        sh(out)
    );
    s
}

/// Submit `script` with `args` before it; Slurm's job id (`None` for a dry run).
fn sbatch(script: &Path, args: &[String], dry_run: bool) -> Result<Option<String>> {
    if dry_run {
        return Ok(None);
    }
    let cmd = ToolCommand::new("sbatch", "slurm-client")
        .arg("--parsable")
        .args(args)
        .arg(script);
    let text = output(&cmd).map_err(|e| match e {
        ToolError::NotFound { source, .. } => Error::input(
            script,
            format!("cannot run sbatch ({source}): is Slurm installed and on PATH here?"),
        ),
        e @ ToolError::Failed { .. } => Error::input(script, format!("sbatch refused it: {e}")),
    })?;
    // `--parsable`: "JOBID" or "JOBID;CLUSTER".
    let id = text.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        return Err(Error::Internal(format!(
            "sbatch printed no job id for {}: {text:?}",
            script.display()
        )));
    }
    Ok(Some(id))
}

/// A job's state as Slurm reports it (`squeue -t all`, one line per array task).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct JobState {
    /// `JOB` or `ARRAYJOB_TASK`.
    pub id: String,
    pub state: String,
}

/// Every job Slurm still knows of (queued, running, and recently ended ones), by id; `None`
/// when squeue cannot be run.
pub fn squeue() -> Option<Vec<JobState>> {
    let cmd =
        ToolCommand::new("squeue", "slurm-client").args(["-h", "-r", "-t", "all", "-o", "%i|%T"]);
    output(&cmd).ok().map(|text| parse_squeue(&text))
}

fn parse_squeue(text: &str) -> Vec<JobState> {
    text.lines()
        .filter_map(|l| {
            let (id, state) = l.trim().split_once('|')?;
            Some(JobState {
                id: id.trim().to_string(),
                state: state.trim().to_string(),
            })
        })
        .collect()
}

/// Whether a Slurm state is one of a job not yet ended.
pub fn is_active(state: &str) -> bool {
    crate::process::slurm_state_active(state)
}

/// The jobs of the latest submission that Slurm still has queued or running.
fn active_jobs(history: &JobsFile) -> Result<Vec<String>> {
    let Some(last) = history.submissions.iter().rev().find(|s| !s.dry_run) else {
        return Ok(Vec::new());
    };
    let ids: Vec<&str> = last
        .jobs
        .iter()
        .filter_map(|j| j.job_id.as_deref())
        .collect();
    if ids.is_empty() {
        return Ok(Vec::new());
    }
    let Some(states) = squeue() else {
        return Err(Error::input(
            "squeue",
            "cannot run squeue to see whether the earlier submission's jobs still run",
        ));
    };
    Ok(states
        .into_iter()
        .filter(|s| is_active(&s.state) && ids.contains(&s.id.split('_').next().unwrap_or("")))
        .map(|s| format!("{} {}", s.id, s.state.to_lowercase()))
        .collect())
}

/// `raul status DIR`: a study submitted to Slurm, per phantom and query.
#[derive(Debug, Clone, Serialize)]
pub struct StudyStatus {
    pub out: PathBuf,
    /// Whether squeue could be asked (else only RAUL's own records speak).
    pub squeue: bool,
    pub phantoms: Vec<PhantomStatus>,
    pub study: ItemStatus,
}

#[derive(Debug, Clone, Serialize)]
pub struct PhantomStatus {
    pub name: String,
    pub config: PathBuf,
    pub reference: ItemStatus,
    pub queries: Vec<(String, ItemStatus)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ItemStatus {
    /// done, pending, running, failed, not_submitted.
    pub state: String,
    pub job: Option<String>,
    /// What went wrong, for a failed one.
    pub detail: Option<String>,
    pub log: Option<PathBuf>,
}

impl ItemStatus {
    fn new(state: &str) -> Self {
        ItemStatus {
            state: state.into(),
            job: None,
            detail: None,
            log: None,
        }
    }
}

/// Counts of the queries by state ("3 done, 1 failed").
pub fn query_counts(s: &StudyStatus) -> String {
    let mut counts: std::collections::BTreeMap<&str, usize> = Default::default();
    for p in &s.phantoms {
        for (_, q) in &p.queries {
            *counts.entry(q.state.as_str()).or_default() += 1;
        }
    }
    counts
        .iter()
        .map(|(k, n)| format!("{n} {}", k.replace('_', " ")))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The state of every job of the study from `DIR/slurm/jobs.json`, squeue and RAUL's records.
pub fn status(out: &Path) -> Result<StudyStatus> {
    let out = crate::workspace::absolute(out);
    let jobs_path = jobs_json(&out);
    if !jobs_path.is_file() {
        return Err(Error::input(
            &out,
            "no slurm/jobs.json: not a study submitted with `raul study ... --scheduler slurm`",
        ));
    }
    let history: JobsFile = read_json(&jobs_path)?;
    let records = Records {
        out: &out,
        queue: squeue(),
        submissions: history.submissions.iter().filter(|s| !s.dry_run).collect(),
    };
    let mut phantoms = Vec::new();
    for (k, config_path) in history.configs.iter().enumerate() {
        let index = k + 1;
        let config = PhantomConfig::load(config_path)?;
        let ws = Workspace::new(&config.phantom.workspace);
        let reference = records.reference(index, config_path, &config, &ws);
        let reference_made = reference_finished_unix_s(&ws);
        let queries = config
            .query
            .iter()
            .enumerate()
            .map(|(i, q)| {
                let st = records.query(index, config_path, &ws, (i, &q.id), reference_made);
                (q.id.clone(), st)
            })
            .collect();
        phantoms.push(PhantomStatus {
            name: config.phantom.name.clone(),
            config: config_path.clone(),
            reference,
            queries,
        });
    }
    Ok(StudyStatus {
        squeue: records.queue.is_some(),
        study: records.study(),
        out,
        phantoms,
    })
}

/// What `raul status` reads: the study folder, squeue's states (`None`: squeue cannot be
/// run) and the real (not dry-run) submissions.
struct Records<'a> {
    out: &'a Path,
    queue: Option<Vec<JobState>>,
    submissions: Vec<&'a Submission>,
}

impl Records<'_> {
    /// Slurm's state of job `id`, if squeue knows it.
    fn state_of(&self, id: &str) -> Option<String> {
        self.queue
            .as_ref()?
            .iter()
            .find(|s| s.id == id)
            .map(|s| s.state.clone())
    }

    /// The latest submitted job of `kind` for `config` (and the query's index for an array).
    fn latest(
        &self,
        kind: JobKind,
        config: Option<&Path>,
        task: Option<usize>,
    ) -> Option<&JobRecord> {
        self.submissions.iter().rev().find_map(|s| {
            s.jobs.iter().find(|j| {
                j.kind == kind
                    && j.config.as_deref() == config
                    && task.is_none_or(|t| j.tasks.iter().any(|(i, _)| *i == t))
            })
        })
    }

    /// The reference job of phantom `index`: done when its steps are current.
    fn reference(
        &self,
        index: usize,
        config_path: &Path,
        config: &PhantomConfig,
        ws: &Workspace,
    ) -> ItemStatus {
        let ready = crate::pipeline::run::check_reference_ready(config, ws);
        match self.latest(JobKind::Reference, Some(config_path), None) {
            _ if ready.is_ok() => ItemStatus::new("done"),
            Some(j) => {
                let id = j.job_id.clone().unwrap_or_default();
                let log = job_log(self.out, &format!("{index:02}-reference"), &id);
                match self.state_of(&id) {
                    Some(st) if is_active(&st) => ItemStatus {
                        job: Some(id),
                        log: Some(log),
                        ..ItemStatus::new(&st.to_lowercase())
                    },
                    st => ItemStatus {
                        job: Some(id),
                        detail: Some(match st {
                            Some(st) => format!("Slurm: {}", st.to_lowercase()),
                            None => ready.err().map(|e| e.to_string()).unwrap_or_default(),
                        }),
                        log: Some(log),
                        ..ItemStatus::new("failed")
                    },
                }
            }
            None => ItemStatus {
                detail: ready.err().map(|e| e.to_string()),
                ..ItemStatus::new("not_submitted")
            },
        }
    }

    /// Query `i` (`id`) of phantom `index`: from Slurm, its lock and its task record (done
    /// only when it finished after the reference was made).
    fn query(
        &self,
        index: usize,
        config_path: &Path,
        ws: &Workspace,
        (i, id): (usize, &str),
        reference_made: Option<u64>,
    ) -> ItemStatus {
        let task = read_json::<QueryTask>(&task_json(ws, id)).ok();
        let job = self.latest(JobKind::Queries, Some(config_path), Some(i));
        let slurm_id = job
            .and_then(|j| j.job_id.clone())
            .map(|a| format!("{a}_{i}"));
        let log = job
            .and_then(|j| j.job_id.as_deref())
            .map(|a| task_log(self.out, index, a, i));
        let slurm_state = slurm_id.as_deref().and_then(|s| self.state_of(s));
        let holder = ws.query_lock_holder(id);
        let st = match (&slurm_state, &task) {
            (Some(st), _) if is_active(st) => ItemStatus::new(&st.to_lowercase()),
            _ if holder.is_some() => ItemStatus::new("running"),
            (_, Some(t)) if t.ok && reference_made.is_some_and(|r| t.finished_unix_s >= r) => {
                ItemStatus::new("done")
            }
            (_, Some(t)) if !t.ok => ItemStatus {
                detail: t.error.clone(),
                ..ItemStatus::new("failed")
            },
            (Some(st), _) => ItemStatus {
                detail: Some(format!(
                    "Slurm: {}, no record of its end",
                    st.to_lowercase()
                )),
                ..ItemStatus::new("failed")
            },
            (None, _) if job.is_some() => ItemStatus {
                detail: Some("ended without a record (killed?)".into()),
                ..ItemStatus::new("failed")
            },
            _ => ItemStatus::new("not_submitted"),
        };
        ItemStatus {
            job: slurm_id,
            log,
            ..st
        }
    }

    /// The study job: done when Slurm says so or, once Slurm forgot it, when study.json was
    /// written after its submission.
    fn study(&self) -> ItemStatus {
        let Some(j) = self.latest(JobKind::Study, None, None) else {
            return ItemStatus::new("not_submitted");
        };
        let id = j.job_id.clone().unwrap_or_default();
        let log = job_log(self.out, "study", &id);
        let submitted = self
            .submissions
            .iter()
            .rev()
            .find(|s| s.jobs.iter().any(|x| x.job_id.as_deref() == Some(&id)))
            .map(|s| s.submitted_unix_s)
            .unwrap_or(0);
        let written = std::fs::metadata(self.out.join("study.json"))
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_secs());
        let st = match self.state_of(&id) {
            Some(st) if is_active(&st) => ItemStatus::new(&st.to_lowercase()),
            Some(st) if st == "COMPLETED" => ItemStatus::new("done"),
            Some(st) => ItemStatus {
                detail: Some(format!("Slurm: {}", st.to_lowercase())),
                ..ItemStatus::new("failed")
            },
            // Slurm no longer knows the job: study.json written after the submission.
            None if written.is_some_and(|w| w > submitted) => ItemStatus::new("done"),
            None => ItemStatus {
                detail: Some("ended without writing study.json".into()),
                ..ItemStatus::new("failed")
            },
        };
        ItemStatus {
            job: Some(id),
            log: Some(log),
            ..st
        }
    }
}

/// `raul status` as text: one line per phantom's reference, query and the study.
pub fn status_text(s: &StudyStatus) -> String {
    let line = |what: &str, st: &ItemStatus| {
        let mut l = format!("  {what:<22} {:<13}", st.state.replace('_', " "));
        if let Some(j) = &st.job {
            l += &format!(" job {j}");
        }
        if let Some(d) = &st.detail {
            l += &format!("  {d}");
        }
        if st.state != "done" {
            if let Some(p) = &st.log {
                l += &format!("\n  {:<22} log {}", "", p.display());
            }
        }
        l + "\n"
    };
    let mut out = format!("study {}\n", s.out.display());
    if !s.squeue {
        out += "  (squeue cannot be run here: states from RAUL's records only)\n";
    }
    for p in &s.phantoms {
        out += &format!("{} ({})\n", p.name, p.config.display());
        out += &line("reference", &p.reference);
        for (id, q) in &p.queries {
            out += &line(&format!("query {id}"), q);
        }
    }
    out += &line("study and report", &s.study);
    out += &format!("queries: {}\n", query_counts(s));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squeue_lines_are_read_per_array_task() {
        let s = parse_squeue("12_0|COMPLETED\n12_1|RUNNING\n12_[2-3]|PENDING\n13|PENDING\n\n");
        assert_eq!(s.len(), 4);
        assert_eq!(s[1].id, "12_1");
        assert_eq!(s[1].state, "RUNNING");
        assert!(is_active(&s[1].state) && !is_active(&s[0].state));
    }

    #[test]
    fn shell_words_survive_quotes_and_spaces() {
        assert_eq!(sh("a b"), "'a b'");
        assert_eq!(sh("it's"), r"'it'\''s'");
    }

    #[test]
    fn a_query_script_maps_the_task_index_to_the_query() {
        let s = queries_script(
            Path::new("/usr/bin/raul"),
            Path::new("/data/my phantom/phantom.toml"),
            Path::new("/data/study"),
            "01-queries",
            "kidney A",
            &["p01", "p02"],
            &SlurmOptions {
                cpus: Some(2),
                mem: Some("4G".into()),
                ..Default::default()
            },
        );
        assert!(s.starts_with("#!/bin/bash\n"));
        assert!(
            s.contains("#SBATCH --job-name=raul-queries-kidney_A\n"),
            "{s}"
        );
        assert!(
            s.contains("#SBATCH --cpus-per-task=2\n#SBATCH --mem=4G\n"),
            "{s}"
        );
        assert!(!s.contains("--partition"), "{s}");
        assert!(s.contains("queries=('p01' 'p02')"), "{s}");
        assert!(
            s.contains("exec '/usr/bin/raul' run '/data/my phantom/phantom.toml' --query \"$id\""),
            "{s}"
        );
        assert!(
            s.contains("/data/study/slurm/logs/01-queries-%A_%a.out"),
            "{s}"
        );
    }
}
