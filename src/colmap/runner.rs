//! Running COLMAP commands: the argument list (always CPU, always logging to stderr), output
//! streamed to `tracing`, progress lines understood, failures typed with COLMAP's last lines.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use crate::error::Result;
use crate::process::{self, Stream, ToolCommand, ToolOutput};
use crate::tools::Tool;

/// Progress COLMAP reports on stdout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ColmapProgress {
    /// `Processed file [i/N]` (feature_extractor).
    ProcessedFile { done: u64, total: u64 },
    /// `Matching block [i/N]` (matches_importer), `Matching block [a/A, b/B]` (exhaustive),
    /// `Matching image [i/N]` (sequential, vocab tree).
    Matching { done: u64, total: u64 },
    /// `Registering image #id (n)`: n = images registered in the current model incl. this one.
    RegisteringImage { image_id: u32, num_registered: u64 },
    /// `Triangulating image #id (i)`.
    TriangulatingImage { image_id: u32, index: u64 },
    /// `  Features:        N` after a processed file.
    Features(u64),
}

/// Understand one line of COLMAP's stdout.
pub fn parse_progress(line: &str) -> Option<ColmapProgress> {
    let l = line.trim();
    if let Some(rest) = l.strip_prefix("Processed file [") {
        let (done, total) = fraction(rest)?;
        return Some(ColmapProgress::ProcessedFile { done, total });
    }
    if let Some(rest) = l
        .strip_prefix("Matching block [")
        .or_else(|| l.strip_prefix("Matching image ["))
    {
        // `[a/A, b/B]` counts a·B + b blocks done out of A·B.
        let inner = rest.split(']').next()?;
        let parts: Vec<(u64, u64)> = inner
            .split(',')
            .filter_map(|p| fraction(p.trim()))
            .collect();
        return match parts.as_slice() {
            [(d, t)] => Some(ColmapProgress::Matching {
                done: *d,
                total: *t,
            }),
            [(a, na), (b, nb)] => Some(ColmapProgress::Matching {
                done: (a - 1) * nb + b,
                total: na * nb,
            }),
            _ => None,
        };
    }
    if let Some(rest) = l.strip_prefix("Registering image #") {
        let (id, n) = id_and_paren(rest)?;
        return Some(ColmapProgress::RegisteringImage {
            image_id: id,
            num_registered: n,
        });
    }
    if let Some(rest) = l.strip_prefix("Triangulating image #") {
        let (id, n) = id_and_paren(rest)?;
        return Some(ColmapProgress::TriangulatingImage {
            image_id: id,
            index: n,
        });
    }
    if let Some(rest) = l.strip_prefix("Features:") {
        return rest.trim().parse().ok().map(ColmapProgress::Features);
    }
    None
}

fn fraction(s: &str) -> Option<(u64, u64)> {
    let s = s.split(']').next()?;
    let (a, b) = s.split_once('/')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

fn id_and_paren(s: &str) -> Option<(u32, u64)> {
    let (id, rest) = s.split_once(' ')?;
    let n = rest.trim().strip_prefix('(')?.strip_suffix(')')?;
    Some((id.parse().ok()?, n.parse().ok()?))
}

/// One COLMAP subcommand with its options.
#[derive(Debug, Clone)]
pub struct ColmapCommand {
    pub subcommand: String,
    pub options: Vec<(String, OsString)>,
}

impl ColmapCommand {
    pub fn new(subcommand: &str) -> Self {
        ColmapCommand {
            subcommand: subcommand.to_string(),
            options: Vec::new(),
        }
    }

    /// `--name value`; `name` without the leading dashes.
    pub fn opt(mut self, name: &str, value: impl Into<OsString>) -> Self {
        self.set(name, value);
        self
    }

    pub fn path(self, name: &str, value: &Path) -> Self {
        self.opt(name, value.as_os_str())
    }

    /// Set an option, replacing an earlier value of the same name.
    pub fn set(&mut self, name: &str, value: impl Into<OsString>) {
        let value = value.into();
        match self.options.iter_mut().find(|(n, _)| n == name) {
            Some(slot) => slot.1 = value,
            None => self.options.push((name.to_string(), value)),
        }
    }

    /// Every `*.num_threads` option capped at `n` (-1, COLMAP's "all cores", becomes `n`).
    /// The option is added where the subcommand has one and it was not given (COLMAP's
    /// default is all cores).
    pub fn with_max_threads(&self, n: usize) -> ColmapCommand {
        let mut c = self.clone();
        let own = match self.subcommand.as_str() {
            "feature_extractor" => Some("SiftExtraction.num_threads"),
            "exhaustive_matcher" | "sequential_matcher" | "spatial_matcher"
            | "transitive_matcher" | "vocab_tree_matcher" | "matches_importer" => {
                Some("SiftMatching.num_threads")
            }
            "mapper" | "image_registrator" | "point_triangulator" | "hierarchical_mapper" => {
                Some("Mapper.num_threads")
            }
            _ => None,
        };
        if let Some(name) = own {
            if !c.options.iter().any(|(o, _)| o == name) {
                c.set(name, "-1");
            }
        }
        for (name, value) in &mut c.options {
            if !name.ends_with(".num_threads") {
                continue;
            }
            let asked = value.to_str().and_then(|v| v.trim().parse::<i64>().ok());
            if asked.is_none_or(|a| a < 1 || a as usize > n) {
                *value = n.to_string().into();
            }
        }
        c
    }

    /// The argument list COLMAP gets: CPU only (the GPU default aborts headless) and glog to
    /// stderr (otherwise it litters the temp dir with log files).
    pub fn args(&self) -> Vec<OsString> {
        let mut c = self.clone();
        match self.subcommand.as_str() {
            "feature_extractor" => c.set("SiftExtraction.use_gpu", "0"),
            "exhaustive_matcher" | "sequential_matcher" | "spatial_matcher"
            | "transitive_matcher" | "vocab_tree_matcher" | "matches_importer" => {
                c.set("SiftMatching.use_gpu", "0")
            }
            _ => {}
        }
        c.set("log_to_stderr", "1");
        let mut args = vec![OsString::from(&self.subcommand)];
        for (name, value) in c.options {
            args.push(format!("--{name}").into());
            args.push(value);
        }
        args
    }
}

/// Wall time of the COLMAP calls of this process, per subcommand: what a profile of a run
/// (`scripts/bench`) reads. Kept process-wide because every stage runs its own commands.
static CALLS: Mutex<BTreeMap<String, CallTime>> = Mutex::new(BTreeMap::new());

/// Calls of one COLMAP subcommand and their summed wall time.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CallTime {
    pub calls: u64,
    pub seconds: f64,
}

/// The COLMAP calls made so far by this process (failed ones included), by subcommand.
pub fn call_profile() -> BTreeMap<String, CallTime> {
    CALLS.lock().map(|m| m.clone()).unwrap_or_default()
}

/// Forget the calls recorded so far (a profile of the next step starts at zero).
pub fn reset_call_profile() {
    if let Ok(mut m) = CALLS.lock() {
        m.clear();
    }
}

fn record_call(subcommand: &str, seconds: f64) {
    if let Ok(mut m) = CALLS.lock() {
        let c = m.entry(subcommand.to_string()).or_default();
        c.calls += 1;
        c.seconds += seconds;
    }
}

/// The COLMAP binary, with the timeout and cancellation every command gets.
#[derive(Debug, Clone)]
pub struct Colmap {
    pub program: PathBuf,
    pub timeout: Option<Duration>,
    pub cancel: Option<CancellationToken>,
    /// At most this many threads per command (`raul run --jobs`: each job its share of the
    /// cores): every `*.num_threads` option that asks for more, or for all (-1), gets this.
    pub max_threads: Option<usize>,
}

impl Colmap {
    /// COLMAP from `RAUL_COLMAP` or `PATH`, or an error with the install command.
    pub fn find() -> Result<Colmap> {
        Ok(Colmap {
            program: Tool::Colmap.require()?,
            timeout: None,
            cancel: None,
            // Under a batch scheduler, the CPUs the job was given.
            max_threads: crate::process::allotted_cpus(),
        })
    }

    /// The same binary with at most `n` threads per command.
    pub fn with_max_threads(&self, n: usize) -> Colmap {
        Colmap {
            max_threads: Some(n.max(1)),
            ..self.clone()
        }
    }

    fn tool_command(&self, cmd: &ColmapCommand) -> ToolCommand {
        let args = match self.max_threads {
            Some(n) => cmd.with_max_threads(n).args(),
            None => cmd.args(),
        };
        let mut t = ToolCommand::new(&self.program, "colmap").args(args);
        // COLMAP links Qt; without a display it must not try to open one.
        t = t.env("QT_QPA_PLATFORM", "offscreen");
        t.display = format!("colmap {}", cmd.subcommand);
        t.timeout = self.timeout;
        t.cancel = self.cancel.clone();
        t
    }

    /// Run a command; every output line goes to `tracing` (target `colmap`), recognised
    /// progress lines also to `progress`.
    pub fn run(
        &self,
        cmd: &ColmapCommand,
        progress: &mut (dyn FnMut(ColmapProgress) + Send),
    ) -> Result<ToolOutput> {
        let t = self.tool_command(cmd);
        tracing::debug!(target: "colmap", "{}", t.command_line());
        let started = Instant::now();
        let out = process::run_blocking(&t, &mut |stream, line| {
            match stream {
                Stream::Stdout => tracing::trace!(target: "colmap", "{line}"),
                Stream::Stderr => tracing::trace!(target: "colmap", stderr = true, "{line}"),
            }
            if let Some(p) = parse_progress(line) {
                progress(p);
            }
        });
        record_call(&cmd.subcommand, started.elapsed().as_secs_f64());
        Ok(out?)
    }

    /// Run without caring about progress.
    pub fn run_quiet(&self, cmd: &ColmapCommand) -> Result<ToolOutput> {
        self.run(cmd, &mut |_| {})
    }

    /// `colmap database_creator`: a new, empty database with COLMAP's own schema.
    pub fn create_database(&self, path: &Path) -> Result<()> {
        self.run_quiet(&ColmapCommand::new("database_creator").path("database_path", path))?;
        if !path.is_file() {
            return Err(crate::Error::artifact(
                path,
                "colmap database_creator returned 0 but wrote no database",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_thread_cap_limits_every_num_threads_option() {
        let cmd = ColmapCommand::new("feature_extractor")
            .opt("SiftExtraction.num_threads", "-1")
            .opt("SiftExtraction.peak_threshold", "0.002");
        let capped = cmd.with_max_threads(1);
        assert!(capped
            .options
            .contains(&("SiftExtraction.num_threads".to_string(), "1".into())));
        assert!(capped
            .options
            .contains(&("SiftExtraction.peak_threshold".to_string(), "0.002".into())));
        // Absent: COLMAP would take every core, so the cap is added.
        let m = ColmapCommand::new("matches_importer").with_max_threads(2);
        assert!(m
            .options
            .contains(&("SiftMatching.num_threads".to_string(), "2".into())));
        // Fewer than the cap: kept.
        let r = ColmapCommand::new("point_triangulator")
            .opt("Mapper.num_threads", "1")
            .with_max_threads(4);
        assert!(r
            .options
            .contains(&("Mapper.num_threads".to_string(), "1".into())));
        // Not a threaded command: nothing added.
        let d = ColmapCommand::new("database_creator").with_max_threads(1);
        assert!(d.options.is_empty());
    }

    use super::*;

    #[test]
    fn progress_lines() {
        assert_eq!(
            parse_progress("Processed file [3/120]"),
            Some(ColmapProgress::ProcessedFile {
                done: 3,
                total: 120
            })
        );
        assert_eq!(
            parse_progress("Matching block [2/45] in 0.010s"),
            Some(ColmapProgress::Matching { done: 2, total: 45 })
        );
        assert_eq!(
            parse_progress("Matching block [2/3, 1/3] in 1.2s"),
            Some(ColmapProgress::Matching { done: 4, total: 9 })
        );
        assert_eq!(
            parse_progress("Matching image [7/80] in 0.3s"),
            Some(ColmapProgress::Matching { done: 7, total: 80 })
        );
        assert_eq!(
            parse_progress("Registering image #12 (5)"),
            Some(ColmapProgress::RegisteringImage {
                image_id: 12,
                num_registered: 5
            })
        );
        assert_eq!(
            parse_progress("Triangulating image #3 (0)"),
            Some(ColmapProgress::TriangulatingImage {
                image_id: 3,
                index: 0
            })
        );
        assert_eq!(
            parse_progress("  Features:        1401"),
            Some(ColmapProgress::Features(1401))
        );
        assert_eq!(parse_progress("Elapsed time: 0.1 [minutes]"), None);
    }

    #[test]
    fn args_always_cpu_and_stderr() {
        let a = ColmapCommand::new("matches_importer")
            .opt("database_path", "db")
            .opt("SiftMatching.use_gpu", "1")
            .args();
        let s: Vec<String> = a.iter().map(|x| x.to_string_lossy().into_owned()).collect();
        assert_eq!(s[0], "matches_importer");
        let gpu = s
            .iter()
            .position(|x| x == "--SiftMatching.use_gpu")
            .unwrap();
        assert_eq!(s[gpu + 1], "0");
        assert_eq!(
            s.iter().filter(|x| *x == "--SiftMatching.use_gpu").count(),
            1
        );
        assert!(s
            .windows(2)
            .any(|w| w[0] == "--log_to_stderr" && w[1] == "1"));
    }
}
