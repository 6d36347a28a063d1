//! Where every artifact of a phantom lives, how it is written (atomically), and when a stage
//! can be skipped (its record matches the inputs and options it would be computed from).

use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::atomic::write_json_atomic;
use crate::error::{io_err, Error, Result};

pub use crate::paths::{absolute, relative_to, resolve_from};

/// The folder of one phantom's artifacts (DESIGN.md §1).
#[derive(Debug, Clone)]
pub struct Workspace {
    root: PathBuf,
}

impl Workspace {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Workspace { root: root.into() }
    }

    /// Create the workspace if needed and take its lock for the lifetime of the guard: the
    /// whole workspace, for a command that may write anywhere in it. Refused while a query
    /// task ([`Workspace::lock_query`]) holds a query of it.
    pub fn lock(&self, command: &str) -> Result<WorkspaceLock> {
        fs::create_dir_all(&self.root).map_err(|e| self.unwritable(e))?;
        let lock = WorkspaceLock::acquire(&self.workspace_lock_path(), command)
            .map_err(|e| self.lock_error(e))?;
        // Taken first, then looked for the other kind: of two that race, at most one wins.
        if let Some((path, holder)) = self.live_query_locks().into_iter().next() {
            drop(lock);
            return Err(Error::Locked {
                message: format!(
                    "{} is in use by a query task: {} (`{}`). Wait for it to finish; if that process is gone, delete {}.",
                    path.parent().unwrap_or(&path).display(),
                    holder.describe(),
                    holder.command,
                    path.display()
                ),
                path,
            });
        }
        let (n, bytes) = self.remove_leftovers();
        if n > 0 {
            tracing::info!(
                entries = n,
                mb = format!("{:.1}", bytes as f64 / 1e6),
                "removed what interrupted runs left in the workspace"
            );
        }
        Ok(lock)
    }

    /// The lock of one query (`queries/<id>/.raul.lock`), for a command that writes only in
    /// that query's folder and its stage records (`raul run --query`, one task of a cluster
    /// array): tasks of different queries run at once, a second task of the same query and
    /// any whole-workspace run ([`Workspace::lock`]) are refused while it is held. What a dead
    /// task of this query left is removed, nothing of the others'.
    pub fn lock_query(&self, query_id: &str, command: &str) -> Result<WorkspaceLock> {
        let dir = self.query_dir(query_id);
        fs::create_dir_all(&dir).map_err(|e| self.unwritable(e))?;
        let lock = WorkspaceLock::acquire(&dir.join(LOCK_FILE), command)
            .map_err(|e| self.lock_error(e))?;
        let whole = self.workspace_lock_path();
        if let Some(holder) = live_holder(&whole) {
            drop(lock);
            return Err(Error::Locked {
                message: format!(
                    "{} is in use by a run of the whole phantom: {} (`{}`); a query runs after it (a cluster's query tasks wait for the reference job). If that process is gone, delete {}.",
                    self.root.display(),
                    holder.describe(),
                    holder.command,
                    whole.display()
                ),
                path: whole,
            });
        }
        let (n, _) = self.remove_query_leftovers(query_id);
        if n > 0 {
            tracing::info!(
                query = query_id,
                entries = n,
                "removed what an interrupted run of this query left"
            );
        }
        Ok(lock)
    }

    fn workspace_lock_path(&self) -> PathBuf {
        self.root.join(LOCK_FILE)
    }

    fn lock_error(&self, e: Error) -> Error {
        match e {
            Error::Io { source, .. } if not_writable(&source) => self.unwritable(source),
            e => e,
        }
    }

    /// The query locks held by a live process (or by one on another host, which cannot be
    /// checked from here).
    fn live_query_locks(&self) -> Vec<(PathBuf, LockInfo)> {
        let Ok(entries) = fs::read_dir(self.root.join("queries")) else {
            return Vec::new();
        };
        let mut held: Vec<(PathBuf, LockInfo)> = entries
            .flatten()
            .map(|e| e.path().join(LOCK_FILE))
            .filter_map(|p| live_holder(&p).map(|h| (p, h)))
            .collect();
        held.sort_by(|a, b| a.0.cmp(&b.0));
        held
    }

    /// Who holds the lock of query `id` now, if a live process does.
    pub fn query_lock_holder(&self, query_id: &str) -> Option<LockHolder> {
        live_holder(&self.query_dir(query_id).join(LOCK_FILE)).map(LockHolder::from)
    }

    /// Who holds the whole workspace now, if a live process does.
    pub fn lock_holder(&self) -> Option<LockHolder> {
        live_holder(&self.workspace_lock_path()).map(LockHolder::from)
    }

    /// [`Workspace::remove_leftovers`] for one query: dead temporaries under its folder, its
    /// stage records' and its scratch folders in `tmp/` (named after `queries/<id>/…`).
    fn remove_query_leftovers(&self, query_id: &str) -> (usize, u64) {
        let mut found = Vec::new();
        walk_dead_temps(&self.query_dir(query_id), 5, &mut found);
        let record_prefix = format!(".queries__{query_id}__");
        if let Ok(entries) = fs::read_dir(self.stages_dir()) {
            found.extend(entries.flatten().filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                (name.starts_with(&record_prefix) && is_dead_temp(&name)).then(|| e.path())
            }));
        }
        let scratch = format!("-queries_{query_id}_");
        let scratch_end = format!("-queries_{query_id}");
        if let Ok(entries) = fs::read_dir(self.tmp_dir()) {
            found.extend(entries.flatten().filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                (name.contains(&scratch) || name.ends_with(&scratch_end)).then(|| e.path())
            }));
        }
        remove_all(found)
    }

    /// Whether the finished stage `name` was computed from `input` as it is now: `Some(true)`
    /// when its record holds an input of this path (or, for older records, of any path) with
    /// the file's current content, `Some(false)` when it holds another content, `None` when
    /// there is no record or the file cannot be read.
    pub fn computed_from_current(&self, name: &str, input: &Path) -> Option<bool> {
        let record_path = self
            .stages_dir()
            .join(format!("{}.json", name.replace('/', "__")));
        let record: StageRecord =
            serde_json::from_str(&fs::read_to_string(record_path).ok()?).ok()?;
        let now = InputFingerprint::of(input).ok()?;
        let rel = relative_to(&self.root, input);
        let mine: Vec<&InputFingerprint> = record
            .inputs
            .iter()
            .filter(|f| f.path == rel || absolute(&f.path) == absolute(input))
            .collect();
        Some(if mine.is_empty() {
            record.inputs.iter().any(|f| f.sha256 == now.sha256)
        } else {
            mine.iter().any(|f| f.sha256 == now.sha256)
        })
    }

    /// Remove what runs that died left behind: temporary siblings (`.NAME.tmp-PID`,
    /// `.NAME.old-PID`) whose process is gone, and the stages' scratch folders in `tmp/`.
    /// Called with the lock held, so no other run is using them. Returns (entries, bytes).
    pub fn remove_leftovers(&self) -> (usize, u64) {
        let mut found = Vec::new();
        walk_dead_temps(&self.root, 5, &mut found);
        if let Ok(entries) = fs::read_dir(self.tmp_dir()) {
            found.extend(entries.flatten().map(|e| e.path()));
        }
        remove_all(found)
    }

    /// A workspace RAUL may not write to is an input error that says what to do.
    fn unwritable(&self, e: std::io::Error) -> Error {
        if not_writable(&e) {
            Error::input(
                &self.root,
                format!(
                    "the workspace is not writable ({e}): set [phantom] workspace to a folder you can write to, or fix its permissions"
                ),
            )
        } else {
            io_err(&self.root)(e)
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// All extracted frames, one folder per video id (COLMAP's `--image_path`).
    pub fn frames_root(&self) -> PathBuf {
        self.root.join("frames")
    }
    pub fn frames_dir(&self, video_id: &str) -> PathBuf {
        self.frames_root().join(video_id)
    }
    pub fn timestamps_csv(&self, video_id: &str) -> PathBuf {
        self.frames_dir(video_id).join("timestamps.csv")
    }
    pub fn frames_json(&self, video_id: &str) -> PathBuf {
        self.frames_dir(video_id).join("frames.json")
    }
    pub fn fov_mask(&self, video_id: &str) -> PathBuf {
        self.frames_dir(video_id).join("fov_mask.png")
    }

    pub fn reference_dir(&self) -> PathBuf {
        self.root.join("reference")
    }
    pub fn reference_database(&self) -> PathBuf {
        self.reference_dir().join("database.db")
    }
    pub fn reference_model(&self) -> PathBuf {
        self.reference_dir().join("model")
    }

    pub fn model_to_ct_json(&self) -> PathBuf {
        self.root.join("registration").join("model_to_ct.json")
    }
    /// The CT surface RAUL made from `ct.segmentation`, and its record.
    pub fn ct_surface_ply(&self) -> PathBuf {
        self.root.join("anatomy").join("surface.ply")
    }
    pub fn ct_surface_json(&self) -> PathBuf {
        self.root.join("anatomy").join("surface.json")
    }
    pub fn centerline_json(&self) -> PathBuf {
        self.root.join("anatomy").join("centerline.json")
    }

    pub fn query_dir(&self, query_id: &str) -> PathBuf {
        self.root.join("queries").join(query_id)
    }
    pub fn query_database(&self, query_id: &str) -> PathBuf {
        self.query_dir(query_id).join("database.db")
    }
    pub fn query_model(&self, query_id: &str) -> PathBuf {
        self.query_dir(query_id).join("model")
    }
    pub fn trajectory_csv(&self, query_id: &str) -> PathBuf {
        self.query_dir(query_id).join("trajectory.csv")
    }
    pub fn trajectory_tum(&self, query_id: &str) -> PathBuf {
        self.query_dir(query_id).join("trajectory.tum")
    }
    pub fn metrics_json(&self, query_id: &str) -> PathBuf {
        self.query_dir(query_id).join("metrics.json")
    }
    pub fn evaluation_json(&self, query_id: &str) -> PathBuf {
        self.query_dir(query_id).join("evaluation.json")
    }

    /// Records of finished stages.
    pub fn stages_dir(&self) -> PathBuf {
        self.root.join("stages")
    }

    /// Scratch space for one stage (deleted and recreated by the stage as it likes).
    pub fn tmp_dir(&self) -> PathBuf {
        self.root.join("tmp")
    }

    /// A stage computed from `inputs` (files or folders) with `options`.
    pub fn stage(&self, name: &str, inputs: &[&Path], options: &impl Serialize) -> Result<Stage> {
        let mut fingerprints = Vec::with_capacity(inputs.len());
        for p in inputs {
            let mut f = InputFingerprint::of(p)?;
            f.path = absolute(&f.path);
            fingerprints.push(f);
        }
        let options = serde_json::to_value(options).map_err(|e| Error::Internal(e.to_string()))?;
        let mut record = StageRecord {
            stage: name.to_string(),
            raul_version: env!("CARGO_PKG_VERSION").to_string(),
            inputs: fingerprints,
            options,
            outputs: Vec::new(),
            finished_unix_s: 0,
        };
        // Paths relative to the workspace (`../videos/p01.mp4` for the phantom's video): a
        // phantom folder copied or moved whole stays up to date.
        record.relativize(&self.root);
        Ok(Stage {
            record_path: self
                .stages_dir()
                .join(format!("{}.json", name.replace('/', "__"))),
            record,
            root: self.root.clone(),
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputFingerprint {
    pub path: PathBuf,
    pub bytes: u64,
    pub sha256: String,
}

impl InputFingerprint {
    /// Content hash of a file, or of every file in a folder (names and contents, sorted).
    pub fn of(path: &Path) -> Result<Self> {
        let mut hasher = Sha256::new();
        let mut bytes = 0u64;
        if path.is_dir() {
            let mut entries: Vec<PathBuf> = fs::read_dir(path)
                .map_err(io_err(path))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file())
                .collect();
            entries.sort();
            for e in entries {
                hasher.update(e.file_name().unwrap_or_default().as_encoded_bytes());
                bytes += hash_file(&e, &mut hasher)?;
            }
        } else {
            bytes = hash_file(path, &mut hasher)?;
        }
        Ok(InputFingerprint {
            path: path.to_path_buf(),
            bytes,
            sha256: format!("{:x}", hasher.finalize()),
        })
    }
}

fn hash_file(path: &Path, hasher: &mut Sha256) -> Result<u64> {
    let mut f = File::open(path).map_err(io_err(path))?;
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(io_err(path))?;
        if n == 0 {
            return Ok(total);
        }
        hasher.update(&buf[..n]);
        total += n as u64;
    }
}

/// What a finished stage was computed from, and what it wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    pub stage: String,
    pub raul_version: String,
    pub inputs: Vec<InputFingerprint>,
    pub options: serde_json::Value,
    /// Artifacts, relative to the workspace root.
    pub outputs: Vec<PathBuf>,
    pub finished_unix_s: u64,
}

impl StageRecord {
    /// Every absolute path in the record (inputs, and strings of the options) relative to the
    /// workspace `root`, as records are written.
    fn relativize(&mut self, root: &Path) {
        for f in &mut self.inputs {
            if f.path.is_absolute() {
                f.path = relative_to(root, &f.path);
            }
        }
        fn walk(v: &mut serde_json::Value, root: &Path) {
            match v {
                serde_json::Value::String(s) if Path::new(s.as_str()).is_absolute() => {
                    *s = relative_to(root, Path::new(s.as_str()))
                        .to_string_lossy()
                        .into_owned();
                }
                serde_json::Value::Array(a) => a.iter_mut().for_each(|x| walk(x, root)),
                serde_json::Value::Object(o) => o.values_mut().for_each(|x| walk(x, root)),
                _ => {}
            }
        }
        walk(&mut self.options, root);
    }

    /// The same stage of the same version on inputs of the same content with the same
    /// options. Where an input lies and the paths in the options do not count: a phantom
    /// folder copied or moved (whole, or its workspace alone) stays up to date, and a record
    /// written before paths were relative still matches.
    fn same_computation(&self, other: &StageRecord) -> bool {
        fn without_paths(v: &serde_json::Value) -> serde_json::Value {
            use serde_json::Value;
            match v {
                Value::String(s) if Path::new(s.as_str()).is_absolute() || s.starts_with("..") => {
                    Value::String("<path>".into())
                }
                Value::Array(a) => Value::Array(a.iter().map(without_paths).collect()),
                Value::Object(o) => Value::Object(
                    o.iter()
                        .map(|(k, x)| (k.clone(), without_paths(x)))
                        .collect(),
                ),
                other => other.clone(),
            }
        }
        self.stage == other.stage
            && self.raul_version == other.raul_version
            && self.inputs.len() == other.inputs.len()
            && self
                .inputs
                .iter()
                .zip(&other.inputs)
                .all(|(a, b)| a.bytes == b.bytes && a.sha256 == b.sha256)
            && without_paths(&self.options) == without_paths(&other.options)
    }
}

#[derive(Debug)]
pub struct Stage {
    record_path: PathBuf,
    record: StageRecord,
    root: PathBuf,
}

/// Why a stage has to run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StageStatus {
    Done,
    NeverRun,
    Changed,
    OutputMissing(PathBuf),
}

impl Stage {
    pub fn status(&self) -> StageStatus {
        let Ok(text) = fs::read_to_string(&self.record_path) else {
            return StageStatus::NeverRun;
        };
        let Ok(old) = serde_json::from_str::<StageRecord>(&text) else {
            return StageStatus::Changed;
        };
        if !old.same_computation(&self.record) {
            return StageStatus::Changed;
        }
        for out in &old.outputs {
            let p = self.root.join(out);
            if !p.exists() {
                return StageStatus::OutputMissing(p);
            }
        }
        StageStatus::Done
    }

    pub fn is_done(&self) -> bool {
        self.status() == StageStatus::Done
    }

    /// Forget a finished state before the artifacts are replaced, so a run that dies half way
    /// is redone next time.
    pub fn invalidate(&self) -> Result<()> {
        match fs::remove_file(&self.record_path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io_err(&self.record_path)(e)),
            _ => Ok(()),
        }
    }

    /// Record the stage as finished with these artifacts (absolute or workspace-relative).
    pub fn finish(mut self, outputs: &[&Path]) -> Result<StageRecord> {
        self.record.outputs = outputs
            .iter()
            .map(|p| p.strip_prefix(&self.root).unwrap_or(p).to_path_buf())
            .collect();
        self.record.finished_unix_s = now_unix_s();
        write_json_atomic(&self.record_path, &self.record)?;
        Ok(self.record)
    }

    pub fn name(&self) -> &str {
        &self.record.stage
    }
}

/// A temporary sibling left by a process that is gone: `.NAME.tmp-PID` or `.NAME.old-PID`
/// (also SQLite's `-wal`/`-shm`/`-journal` beside such a database), PID not alive and not this
/// process.
pub fn is_dead_temp(name: &str) -> bool {
    let Some(rest) = name.strip_prefix('.') else {
        return false;
    };
    // `.NAME.tmp-PID`, and SQLite's `-wal`/`-shm`/`-journal` files beside it.
    [".tmp-", ".old-"].iter().any(|tag| {
        rest.rsplit_once(tag)
            .and_then(|(_, pid)| {
                let digits: String = pid.chars().take_while(|c| c.is_ascii_digit()).collect();
                digits.parse::<u32>().ok()
            })
            .is_some_and(|pid| {
                pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists()
            })
    })
}

/// The dead temporaries ([`is_dead_temp`]) under `dir`, `depth` folders down.
fn walk_dead_temps(dir: &Path, depth: usize, found: &mut Vec<PathBuf>) {
    let Ok(entries) = fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let is_dir = e.file_type().map(|t| t.is_dir()).unwrap_or(false);
        if is_dead_temp(&name) {
            found.push(e.path());
        } else if is_dir && depth > 0 {
            walk_dead_temps(&e.path(), depth - 1, found);
        }
    }
}

/// Remove files and folders; (how many went, their bytes).
fn remove_all(paths: Vec<PathBuf>) -> (usize, u64) {
    fn size(p: &Path) -> u64 {
        if p.is_dir() {
            fs::read_dir(p)
                .map(|r| r.flatten().map(|e| size(&e.path())).sum())
                .unwrap_or(0)
        } else {
            fs::metadata(p).map(|m| m.len()).unwrap_or(0)
        }
    }
    let (mut n, mut bytes) = (0, 0);
    for p in paths {
        let b = size(&p);
        let gone = if p.is_dir() {
            fs::remove_dir_all(&p)
        } else {
            fs::remove_file(&p)
        };
        if gone.is_ok() {
            n += 1;
            bytes += b;
        }
    }
    (n, bytes)
}

/// The name of a lock file: the workspace's (at its root) and each query's (in its folder).
pub const LOCK_FILE: &str = ".raul.lock";

#[derive(Debug, Clone, Serialize, Deserialize)]
struct LockInfo {
    pid: u32,
    host: String,
    command: String,
    started_unix_s: u64,
    /// The Slurm job (`SLURM_JOB_ID`, with `_TASK` for an array task) the holder runs in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    slurm_job: Option<String>,
}

impl LockInfo {
    fn describe(&self) -> String {
        let host = if self.host.is_empty() {
            "this machine"
        } else {
            &self.host
        };
        match &self.slurm_job {
            Some(j) => format!("process {} on {host}, Slurm job {j}", self.pid),
            None => format!("process {} on {host}", self.pid),
        }
    }
}

/// Who holds a lock (for `raul status`).
#[derive(Debug, Clone, Serialize)]
pub struct LockHolder {
    pub pid: u32,
    pub host: String,
    pub command: String,
    pub started_unix_s: u64,
    pub slurm_job: Option<String>,
}

impl From<LockInfo> for LockHolder {
    fn from(i: LockInfo) -> Self {
        LockHolder {
            pid: i.pid,
            host: i.host,
            command: i.command,
            started_unix_s: i.started_unix_s,
            slurm_job: i.slurm_job,
        }
    }
}

/// The holder of the lock file `path` if it is alive: a process of this host that exists, or
/// a process of another host (which cannot be checked from here) unless squeue says the Slurm
/// job it ran in has ended. `None` for no lock, a dead holder's or an unreadable one.
fn live_holder(path: &Path) -> Option<LockInfo> {
    let info: LockInfo = serde_json::from_str(&fs::read_to_string(path).ok()?).ok()?;
    let alive = if info.host == hostname() {
        Path::new(&format!("/proc/{}", info.pid)).exists()
    } else {
        // Another node's process: alive unless it ran in a Slurm job that has ended (a task
        // killed outright leaves its lock on the shared disk).
        match &info.slurm_job {
            Some(job) => crate::process::slurm_job_active(job) != Some(false),
            None => true,
        }
    };
    alive.then_some(info)
}

/// The Slurm job this process runs in, if any (`JOB`, or `ARRAYJOB_TASK` for an array task).
pub fn slurm_job() -> Option<String> {
    let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    match (var("SLURM_ARRAY_JOB_ID"), var("SLURM_ARRAY_TASK_ID")) {
        (Some(j), Some(t)) => Some(format!("{j}_{t}")),
        _ => var("SLURM_JOB_ID"),
    }
}

/// Held while a run writes a workspace (or one query of it); removed on drop.
#[derive(Debug)]
pub struct WorkspaceLock {
    path: PathBuf,
}

fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

impl WorkspaceLock {
    fn acquire(path: &Path, command: &str) -> Result<WorkspaceLock> {
        let info = LockInfo {
            pid: std::process::id(),
            host: hostname(),
            command: command.to_string(),
            started_unix_s: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            slurm_job: slurm_job(),
        };
        // Written whole beside it, then linked into place: the lock file never exists
        // without its content (a hard link fails if the name exists, also on NFS).
        let tmp = crate::atomic::temp_path_for(path);
        let text = serde_json::to_string(&info).unwrap_or_default();
        fs::write(&tmp, text.as_bytes()).map_err(io_err(&tmp))?;
        let taken = Self::link(&tmp, path, &text);
        let _ = fs::remove_file(&tmp);
        taken
    }

    fn link(tmp: &Path, path: &Path, text: &str) -> Result<WorkspaceLock> {
        for _ in 0..2 {
            let linked = match fs::hard_link(tmp, path) {
                // A filesystem without hard links: created exclusively, then written.
                Err(e) if e.kind() != std::io::ErrorKind::AlreadyExists => fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .open(path)
                    .and_then(|mut f| f.write_all(text.as_bytes())),
                r => r,
            };
            match linked {
                Ok(()) => {
                    crate::process::hold_lock(path);
                    return Ok(WorkspaceLock {
                        path: path.to_path_buf(),
                    });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    if let Some(o) = live_holder(path) {
                        return Err(Error::Locked {
                            path: path.to_path_buf(),
                            message: format!(
                                "{} is in use by another run: {} (`{}`). Wait for it to finish; if that process is gone, delete {}.",
                                path.parent().unwrap_or(path).display(),
                                o.describe(),
                                o.command,
                                path.display()
                            ),
                        });
                    }
                    // The process that held it is gone (or the file is unreadable
                    // half-written garbage): take it over.
                    tracing::warn!(lock = %path.display(), "removing a stale lock");
                    fs::remove_file(path).map_err(io_err(path))?;
                }
                Err(e) => return Err(io_err(path)(e)),
            }
        }
        Err(Error::Locked {
            path: path.to_path_buf(),
            message: format!("could not take the lock {}", path.display()),
        })
    }
}

impl Drop for WorkspaceLock {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.path);
        crate::process::release_lock(&self.path);
    }
}

/// "computed 2 days ago" for a result made at `unix_s` ("computed earlier" if unknown).
pub fn computed_ago(unix_s: u64) -> String {
    match ago(unix_s, now_unix_s()) {
        a if a.is_empty() => "computed earlier".into(),
        a => format!("computed {a}"),
    }
}

fn not_writable(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::ReadOnlyFilesystem
    )
}

/// Seconds since 1970 (0 if the clock is before it).
pub fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// How long ago `unix_s` was, as a person says it: "just now", "5 min ago", "3 h ago",
/// "2 days ago" ("" for an unknown time, 0).
pub fn ago(unix_s: u64, now_unix_s: u64) -> String {
    if unix_s == 0 {
        return String::new();
    }
    let d = now_unix_s.saturating_sub(unix_s);
    match d {
        0..=59 => "just now".into(),
        60..=3599 => format!("{} min ago", d / 60),
        3600..=86_399 => format!("{} h ago", d / 3600),
        86_400..=172_799 => "1 day ago".into(),
        _ => format!("{} days ago", d / 86_400),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::atomic::write_atomic;

    #[test]
    fn a_copied_workspace_keeps_its_finished_stages() {
        let d = tempfile::tempdir().unwrap();
        let ws = Workspace::new(d.path().join("a"));
        let input = ws.root().join("frames/in.txt");
        fs::create_dir_all(input.parent().unwrap()).unwrap();
        fs::write(&input, "a").unwrap();
        let out = ws.root().join("out.txt");
        write_atomic(&out, b"result").unwrap();
        ws.stage("demo", &[&input], &1)
            .unwrap()
            .finish(&[&out])
            .unwrap();
        // Copy the whole workspace elsewhere.
        let b = Workspace::new(d.path().join("b"));
        for f in ["frames/in.txt", "out.txt", "stages/demo.json"] {
            let to = b.root().join(f);
            fs::create_dir_all(to.parent().unwrap()).unwrap();
            fs::copy(ws.root().join(f), to).unwrap();
        }
        let input_b = b.root().join("frames/in.txt");
        assert!(b.stage("demo", &[&input_b], &1).unwrap().is_done());
    }

    #[test]
    fn stage_is_skipped_until_inputs_or_options_change() {
        let d = tempfile::tempdir().unwrap();
        let ws = Workspace::new(d.path().join("ws"));
        let input = d.path().join("in.txt");
        fs::write(&input, "a").unwrap();
        let out = ws.root().join("out.txt");

        let s = ws.stage("demo", &[&input], &("opt", 1)).unwrap();
        assert_eq!(s.status(), StageStatus::NeverRun);
        write_atomic(&out, b"result").unwrap();
        s.finish(&[&out]).unwrap();
        assert!(ws.stage("demo", &[&input], &("opt", 1)).unwrap().is_done());

        assert_eq!(
            ws.stage("demo", &[&input], &("opt", 2)).unwrap().status(),
            StageStatus::Changed
        );
        fs::write(&input, "b").unwrap();
        assert_eq!(
            ws.stage("demo", &[&input], &("opt", 1)).unwrap().status(),
            StageStatus::Changed
        );
        fs::write(&input, "a").unwrap();
        fs::remove_file(&out).unwrap();
        assert!(matches!(
            ws.stage("demo", &[&input], &("opt", 1)).unwrap().status(),
            StageStatus::OutputMissing(_)
        ));
    }

    #[test]
    fn paths_relative_to_a_folder_and_back() {
        let base = Path::new("/data/phantom/workspace");
        for (p, rel) in [
            ("/data/phantom/videos/p01.mp4", "../videos/p01.mp4"),
            ("/data/phantom/workspace/frames/p01", "frames/p01"),
            ("/data/phantom/workspace", "."),
            ("/other/ct.stl", "../../../other/ct.stl"),
            ("/data/phantom/./videos/../ct/x.stl", "../ct/x.stl"),
        ] {
            assert_eq!(relative_to(base, Path::new(p)), Path::new(rel), "{p}");
            assert_eq!(
                resolve_from(base, &relative_to(base, Path::new(p))),
                absolute(Path::new(p)),
                "{p}"
            );
        }
        assert_eq!(resolve_from(base, Path::new("/abs/x")), Path::new("/abs/x"));
    }

    #[test]
    fn a_workspace_copied_whole_with_its_inputs_stays_up_to_date() {
        let d = tempfile::tempdir().unwrap();
        let a = d.path().join("a");
        fs::create_dir_all(a.join("videos")).unwrap();
        fs::write(a.join("videos/p01.mp4"), "video").unwrap();
        let ws = Workspace::new(a.join("workspace"));
        let video = a.join("videos/p01.mp4");
        let opts = serde_json::json!({ "source": video, "fps": 10 });
        let stage = ws.stage("frames/p01", &[&video], &opts).unwrap();
        assert_eq!(stage.status(), StageStatus::NeverRun);
        fs::create_dir_all(ws.root().join("frames/p01")).unwrap();
        stage.finish(&[&ws.root().join("frames/p01")]).unwrap();
        let text = fs::read_to_string(ws.stages_dir().join("frames__p01.json")).unwrap();
        assert!(
            !text.contains(&*d.path().to_string_lossy()),
            "no absolute path in the record: {text}"
        );
        // Copy the phantom folder elsewhere: the same stage is done there.
        let b = d.path().join("b");
        copy_tree(&a, &b);
        let ws_b = Workspace::new(b.join("workspace"));
        let video_b = b.join("videos/p01.mp4");
        let opts_b = serde_json::json!({ "source": video_b, "fps": 10 });
        assert_eq!(
            ws_b.stage("frames/p01", &[&video_b], &opts_b)
                .unwrap()
                .status(),
            StageStatus::Done
        );
        // The workspace alone copied elsewhere, the inputs where they were: done too.
        let ws_c = Workspace::new(d.path().join("elsewhere/deeper/workspace"));
        copy_tree(ws.root(), ws_c.root());
        assert_eq!(
            ws_c.stage("frames/p01", &[&video], &opts).unwrap().status(),
            StageStatus::Done
        );
        // Other options are a change.
        let other = serde_json::json!({ "source": video_b, "fps": 5 });
        assert_eq!(
            ws_b.stage("frames/p01", &[&video_b], &other)
                .unwrap()
                .status(),
            StageStatus::Changed
        );
        // A different video there is a change.
        fs::write(&video_b, "other").unwrap();
        assert_eq!(
            ws_b.stage("frames/p01", &[&video_b], &opts_b)
                .unwrap()
                .status(),
            StageStatus::Changed
        );
        // A record written with absolute paths (before they were relative) still matches.
        let mut old: StageRecord = serde_json::from_str(&text).unwrap();
        old.inputs[0].path = video.clone();
        old.options = opts.clone();
        fs::write(
            ws.stages_dir().join("frames__p01.json"),
            serde_json::to_string(&old).unwrap(),
        )
        .unwrap();
        assert_eq!(
            ws.stage("frames/p01", &[&video], &opts).unwrap().status(),
            StageStatus::Done
        );
    }

    fn copy_tree(from: &Path, to: &Path) {
        fs::create_dir_all(to).unwrap();
        for e in fs::read_dir(from).unwrap().flatten() {
            let t = to.join(e.file_name());
            if e.path().is_dir() {
                copy_tree(&e.path(), &t);
            } else {
                fs::copy(e.path(), t).unwrap();
            }
        }
    }

    #[test]
    fn leftovers_of_dead_runs_are_removed_when_the_lock_is_taken() {
        let d = tempfile::tempdir().unwrap();
        let ws = Workspace::new(d.path().join("ws"));
        let dead = 4_000_000_000u32; // no such process
        let own = std::process::id();
        let q = ws.root().join("queries/p01");
        fs::create_dir_all(q.join(format!(".model.tmp-{dead}"))).unwrap();
        fs::write(
            q.join(format!(".model.tmp-{dead}/images.bin")),
            vec![0u8; 1000],
        )
        .unwrap();
        fs::create_dir_all(ws.root().join("reference")).unwrap();
        fs::write(
            ws.root().join(format!("reference/.features.db.tmp-{dead}")),
            "x",
        )
        .unwrap();
        fs::write(q.join(format!(".trajectory.csv.tmp-{own}")), "mine").unwrap();
        fs::write(q.join("trajectory.csv"), "kept").unwrap();
        fs::write(q.join(".hidden.tmp-notapid"), "kept").unwrap();
        fs::write(
            ws.root()
                .join(format!("reference/.database.db.tmp-{dead}-wal")),
            "x",
        )
        .unwrap();
        fs::create_dir_all(ws.tmp_dir().join("match-queries_p01_matched")).unwrap();
        let _lock = ws.lock("test").unwrap();
        assert!(!q.join(format!(".model.tmp-{dead}")).exists());
        assert!(!ws
            .root()
            .join(format!("reference/.features.db.tmp-{dead}"))
            .exists());
        assert!(!ws.tmp_dir().join("match-queries_p01_matched").exists());
        assert!(
            q.join(format!(".trajectory.csv.tmp-{own}")).exists(),
            "this run's own"
        );
        assert!(q.join("trajectory.csv").exists());
        assert!(q.join(".hidden.tmp-notapid").exists());
    }

    #[test]
    fn query_locks_let_queries_run_together_but_not_beside_a_whole_run() {
        let d = tempfile::tempdir().unwrap();
        let ws = Workspace::new(d.path());
        let p01 = ws.lock_query("p01", "raul run a.toml --query p01").unwrap();
        let p02 = ws.lock_query("p02", "raul run a.toml --query p02").unwrap();
        // The same query twice, or the whole workspace, is refused while they hold.
        let e = ws.lock_query("p01", "again").unwrap_err().to_string();
        assert!(e.contains("--query p01"), "{e}");
        let e = ws.lock("raul run a.toml").unwrap_err().to_string();
        assert!(e.contains("query task") && e.contains("--query p01"), "{e}");
        // The refused whole-workspace lock left no lock of its own behind.
        assert!(!ws.root().join(LOCK_FILE).exists());
        // A dead task's scratch and temporaries of its own query are removed when the query
        // is taken again; the other query's are left alone.
        let mine = ws.tmp_dir().join("match-queries_p03_matched");
        let theirs = ws.tmp_dir().join("match-queries_p02_matched");
        let dead = ws.query_dir("p03").join(".trajectory.csv.tmp-4000000000");
        for p in [&mine, &theirs] {
            fs::create_dir_all(p).unwrap();
        }
        fs::create_dir_all(dead.parent().unwrap()).unwrap();
        fs::write(&dead, "x").unwrap();
        let p03 = ws.lock_query("p03", "raul run a.toml --query p03").unwrap();
        assert!(!mine.exists() && !dead.exists());
        assert!(theirs.exists(), "p02's scratch is p02's");
        drop((p01, p02, p03));
        let whole = ws.lock("raul run a.toml").unwrap();
        let e = ws.lock_query("p01", "x").unwrap_err().to_string();
        assert!(e.contains("run of the whole phantom"), "{e}");
        assert!(!ws.query_dir("p01").join(LOCK_FILE).exists());
        drop(whole);
        assert!(ws.lock_query("p01", "x").is_ok());
    }

    #[test]
    fn second_lock_names_the_holder_and_stale_locks_are_taken_over() {
        let d = tempfile::tempdir().unwrap();
        let ws = Workspace::new(d.path());
        let held = ws.lock("raul frames a.toml").unwrap();
        let e = ws.lock("raul frames b.toml").unwrap_err().to_string();
        assert!(
            e.contains(&format!("process {}", std::process::id())),
            "{e}"
        );
        assert!(e.contains("raul frames a.toml"), "{e}");
        drop(held);
        let _again = ws.lock("x").unwrap();
        drop(_again);
        // A lock left by a process that no longer exists.
        let stale = LockInfo {
            slurm_job: None,
            pid: u32::MAX - 1,
            host: hostname(),
            command: "gone".into(),
            started_unix_s: 0,
        };
        fs::write(
            d.path().join(".raul.lock"),
            serde_json::to_string(&stale).unwrap(),
        )
        .unwrap();
        assert!(ws.lock("y").is_ok());
    }

    #[test]
    fn an_unwritable_workspace_says_what_to_do() {
        let ws = Workspace::new("/srv/ws");
        let e = ws.unwritable(std::io::Error::from(std::io::ErrorKind::PermissionDenied));
        assert_eq!(e.exit_code(), 2);
        let m = e.to_string();
        assert!(
            m.contains("/srv/ws")
                && m.contains("not writable")
                && m.contains("[phantom] workspace"),
            "{m}"
        );
        let e = ws.unwritable(std::io::Error::from(std::io::ErrorKind::NotFound));
        assert!(!e.to_string().contains("not writable"));
    }

    #[test]
    fn ages_read_as_a_person_says_them() {
        let now = 1_800_000_000;
        assert_eq!(ago(0, now), "");
        assert_eq!(ago(now - 5, now), "just now");
        assert_eq!(ago(now - 300, now), "5 min ago");
        assert_eq!(ago(now - 3 * 3600 - 10, now), "3 h ago");
        assert_eq!(ago(now - 86_400 - 1, now), "1 day ago");
        assert_eq!(ago(now - 2 * 86_400, now), "2 days ago");
        assert_eq!(ago(now + 100, now), "just now");
    }
}
