//! Running an external program, RAUL's one process runner: every tool (COLMAP, ffmpeg,
//! ffprobe, sbatch, squeue) is a [`ToolCommand`] and fails as a [`ToolError`] (not installed,
//! with the package to install; or how it failed, with its last lines of output). Three ways
//! to run one:
//! - [`run`] / [`run_blocking`]: its output streamed line by line to a callback, the tail kept
//!   for error messages, a timeout and cancellation (COLMAP, ffmpeg extracting frames);
//! - [`output`]: run to completion, its standard output returned whole (`sbatch --parsable`,
//!   `squeue`);
//! - [`Fed::start`]: fed bytes on its standard input while its messages go to a log file
//!   (ffmpeg encoding the synthetic phantom's rendered frames).

use std::collections::VecDeque;
use std::ffi::OsString;
use std::fmt;
use std::path::PathBuf;
use std::process::Stdio;
use std::time::Duration;

use tokio::io::{AsyncBufReadExt, BufReader};
use tokio_util::sync::CancellationToken;

/// Lines of output kept for an error message.
const TAIL_LINES: usize = 25;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Stdout,
    Stderr,
}

/// How a tool run went wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Failure {
    /// An internal assertion of the tool (COLMAP's glog `Check failed:`, rc 134 / SIGABRT).
    CheckFailed(String),
    /// The tool rejected its options (COLMAP: `Failed to parse options`).
    BadOptions(String),
    ExitCode(i32),
    Signal(i32),
    Timeout(Duration),
    Cancelled,
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Failure::CheckFailed(line) => write!(f, "internal check failed: {line}"),
            Failure::BadOptions(line) => write!(f, "options rejected: {line}"),
            Failure::ExitCode(rc) => write!(f, "exit code {rc}"),
            Failure::Signal(sig) => write!(f, "killed by signal {sig}"),
            Failure::Timeout(d) => write!(f, "timed out after {:.0} s", d.as_secs_f64()),
            Failure::Cancelled => write!(f, "cancelled"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ToolError {
    #[error("`{program}` was not found or could not start ({source}). Install it with: apt-get install -y {package}")]
    NotFound {
        program: String,
        package: String,
        #[source]
        source: std::io::Error,
    },
    #[error("`{command}` failed: {failure}{}", format_tail(.last_lines))]
    Failed {
        /// e.g. `colmap mapper`
        command: String,
        failure: Failure,
        /// The tool's last lines of output (stdout and stderr, in arrival order).
        last_lines: Vec<String>,
    },
}

fn format_tail(lines: &[String]) -> String {
    if lines.is_empty() {
        return String::new();
    }
    let mut s = String::from("\nlast lines of its output:");
    for l in lines {
        s.push_str("\n  | ");
        s.push_str(l);
    }
    s
}

impl ToolError {
    pub fn failure(&self) -> Option<&Failure> {
        match self {
            ToolError::Failed { failure, .. } => Some(failure),
            _ => None,
        }
    }
}

/// One invocation of an external program.
#[derive(Debug, Clone)]
pub struct ToolCommand {
    pub program: PathBuf,
    /// Debian package that provides it, for the install hint.
    pub package: String,
    /// How the command is named in messages, e.g. `colmap mapper`.
    pub display: String,
    pub args: Vec<OsString>,
    pub env: Vec<(OsString, OsString)>,
    pub current_dir: Option<PathBuf>,
    pub timeout: Option<Duration>,
    pub cancel: Option<CancellationToken>,
}

impl ToolCommand {
    pub fn new(program: impl Into<PathBuf>, package: &str) -> Self {
        let program = program.into();
        let display = program
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        ToolCommand {
            program,
            package: package.to_string(),
            display,
            args: Vec::new(),
            env: Vec::new(),
            current_dir: None,
            timeout: None,
            cancel: None,
        }
    }

    pub fn arg(mut self, a: impl Into<OsString>) -> Self {
        self.args.push(a.into());
        self
    }

    pub fn args<I, S>(mut self, args: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<OsString>,
    {
        self.args.extend(args.into_iter().map(Into::into));
        self
    }

    pub fn env(mut self, k: impl Into<OsString>, v: impl Into<OsString>) -> Self {
        self.env.push((k.into(), v.into()));
        self
    }

    /// The process to start, with these standard streams. If RAUL is killed outright
    /// (SIGKILL, no chance to stop its children), the kernel stops the program too, instead
    /// of leaving it running on into a workspace that the next run cleans up.
    fn std_command(&self, stdin: Stdio, stdout: Stdio, stderr: Stdio) -> std::process::Command {
        use std::os::unix::process::CommandExt;
        let mut command = std::process::Command::new(&self.program);
        command
            .args(&self.args)
            .stdin(stdin)
            .stdout(stdout)
            .stderr(stderr);
        for (k, v) in &self.env {
            command.env(k, v);
        }
        if let Some(dir) = &self.current_dir {
            command.current_dir(dir);
        }
        // SAFETY: prctl is async-signal-safe and touches only the new process.
        unsafe {
            command.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        command
    }

    /// The full command line, shell-quoted enough to paste for debugging.
    pub fn command_line(&self) -> String {
        let mut s = self.program.to_string_lossy().into_owned();
        for a in &self.args {
            let a = a.to_string_lossy();
            s.push(' ');
            if a.is_empty() || a.contains([' ', '"', '\'']) {
                s.push_str(&format!("'{}'", a.replace('\'', "'\\''")));
            } else {
                s.push_str(&a);
            }
        }
        s
    }
}

/// What a successful run printed (the tails; full output went to the line callback).
#[derive(Debug, Clone, Default)]
pub struct ToolOutput {
    pub last_lines: Vec<String>,
}

/// Run `cmd`, calling `on_line` for every line of stdout and stderr as it arrives.
pub async fn run(
    cmd: &ToolCommand,
    on_line: &mut (dyn FnMut(Stream, &str) + Send),
) -> Result<ToolOutput, ToolError> {
    tracing::debug!(command = %cmd.command_line(), "running");
    let mut command = tokio::process::Command::from(cmd.std_command(
        Stdio::null(),
        Stdio::piped(),
        Stdio::piped(),
    ));
    command.kill_on_drop(true);
    let mut child = command.spawn().map_err(|source| ToolError::NotFound {
        program: cmd.program.to_string_lossy().into_owned(),
        package: cmd.package.clone(),
        source,
    })?;

    let mut out = BufReader::new(child.stdout.take().expect("piped stdout"));
    let mut err = BufReader::new(child.stderr.take().expect("piped stderr"));
    let mut tail: VecDeque<String> = VecDeque::with_capacity(TAIL_LINES + 1);
    let mut push = |stream: Stream, line: &str, tail: &mut VecDeque<String>| {
        on_line(stream, line);
        if tail.len() == TAIL_LINES {
            tail.pop_front();
        }
        tail.push_back(line.to_string());
    };

    let cancel = cmd.cancel.clone().unwrap_or_default();
    let interrupt = interrupt_token();
    let deadline = async {
        match cmd.timeout {
            Some(d) => tokio::time::sleep(d).await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(deadline);

    let (mut out_buf, mut err_buf) = (Vec::new(), Vec::new());
    let (mut out_open, mut err_open) = (true, true);
    let mut stopped: Option<Failure> = None;
    while out_open || err_open {
        tokio::select! {
            r = out.read_until(b'\n', &mut out_buf), if out_open => {
                match r {
                    Ok(0) | Err(_) => out_open = false,
                    Ok(_) => {
                        let line = String::from_utf8_lossy(&out_buf);
                        push(Stream::Stdout, line.trim_end_matches(['\n', '\r']), &mut tail);
                        out_buf.clear();
                    }
                }
            }
            r = err.read_until(b'\n', &mut err_buf), if err_open => {
                match r {
                    Ok(0) | Err(_) => err_open = false,
                    Ok(_) => {
                        let line = String::from_utf8_lossy(&err_buf);
                        push(Stream::Stderr, line.trim_end_matches(['\n', '\r']), &mut tail);
                        err_buf.clear();
                    }
                }
            }
            _ = &mut deadline => {
                stopped = Some(Failure::Timeout(cmd.timeout.unwrap_or_default()));
                break;
            }
            _ = cancel.cancelled() => {
                stopped = Some(Failure::Cancelled);
                break;
            }
            _ = interrupt.cancelled() => {
                stopped = Some(Failure::Cancelled);
                break;
            }
        }
    }
    let last_lines: Vec<String> = tail.into_iter().collect();
    if let Some(failure) = stopped {
        let _ = child.start_kill();
        let _ = child.wait().await;
        return Err(ToolError::Failed {
            command: cmd.display.clone(),
            failure,
            last_lines,
        });
    }
    let status = child.wait().await.map_err(|e| ToolError::Failed {
        command: cmd.display.clone(),
        failure: Failure::ExitCode(-1),
        last_lines: vec![format!("waiting for the process failed: {e}")],
    })?;
    if status.success() {
        return Ok(ToolOutput { last_lines });
    }
    Err(ToolError::Failed {
        command: cmd.display.clone(),
        failure: classify(status, &last_lines),
        last_lines,
    })
}

/// Name the failure from the exit status and what the tool said last.
fn classify(status: std::process::ExitStatus, lines: &[String]) -> Failure {
    use std::os::unix::process::ExitStatusExt;
    let find = |needle: &str| lines.iter().rev().find(|l| l.contains(needle)).cloned();
    let aborted = status.code() == Some(134) || status.signal() == Some(6);
    if aborted {
        if let Some(line) = find("Check failed") {
            return Failure::CheckFailed(line.trim().to_string());
        }
    }
    if let Some(line) = find("Failed to parse options") {
        return Failure::BadOptions(line.trim().to_string());
    }
    match (status.code(), status.signal()) {
        (Some(rc), _) => Failure::ExitCode(rc),
        (None, Some(sig)) => Failure::Signal(sig),
        (None, None) => Failure::ExitCode(-1),
    }
}

// ---- Ctrl-C and SIGTERM ----

static INTERRUPT: std::sync::OnceLock<CancellationToken> = std::sync::OnceLock::new();
static SIGNAL: std::sync::atomic::AtomicI32 = std::sync::atomic::AtomicI32::new(0);
static HELD_LOCKS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// Cancelled when the process gets SIGINT or SIGTERM: every running tool is stopped.
pub fn interrupt_token() -> CancellationToken {
    INTERRUPT.get_or_init(CancellationToken::new).clone()
}

/// The signal (2: SIGINT, 15: SIGTERM) that interrupted this process, if one did.
pub fn interrupted() -> Option<i32> {
    match SIGNAL.load(std::sync::atomic::Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// Whether a Slurm job state is one of a job not yet ended.
pub fn slurm_state_active(state: &str) -> bool {
    matches!(
        state,
        "PENDING"
            | "RUNNING"
            | "CONFIGURING"
            | "COMPLETING"
            | "SUSPENDED"
            | "REQUEUED"
            | "RESIZING"
            | "SIGNALING"
            | "STAGE_OUT"
            | "REQUEUE_HOLD"
            | "REQUEUE_FED"
    )
}

/// Whether Slurm job `job` (`JOB` or `ARRAYJOB_TASK`) is still queued or running, by
/// `squeue`: `None` when squeue cannot tell (not installed, no controller).
pub fn slurm_job_active(job: &str) -> Option<bool> {
    let cmd =
        ToolCommand::new("squeue", "slurm-client").args(["-h", "-t", "all", "-o", "%T", "-j", job]);
    match output(&cmd) {
        Ok(stdout) => Some(stdout.lines().any(|l| slurm_state_active(l.trim()))),
        // A job Slurm has forgotten has ended.
        Err(ToolError::Failed { last_lines, .. }) => last_lines
            .iter()
            .any(|l| l.contains("Invalid job id"))
            .then_some(false),
        Err(ToolError::NotFound { .. }) => None,
    }
}

/// The CPUs a batch scheduler gave this process (`SLURM_CPUS_PER_TASK`), if any: RAUL's
/// threads and COLMAP's keep to them (a node's other CPUs belong to other jobs).
pub fn allotted_cpus() -> Option<usize> {
    std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
}

/// The CPUs this process may use: [`allotted_cpus`], else the machine's.
pub fn cpus() -> usize {
    allotted_cpus().unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|c| c.get())
            .unwrap_or(1)
    })
}

/// A workspace lock file this process holds (removed by an interrupt that cannot wait).
pub fn hold_lock(path: &std::path::Path) {
    if let Ok(mut l) = HELD_LOCKS.lock() {
        l.push(path.to_path_buf());
    }
}

/// The lock file was released.
pub fn release_lock(path: &std::path::Path) {
    if let Ok(mut l) = HELD_LOCKS.lock() {
        l.retain(|p| p != path);
    }
}

/// Catch SIGINT and SIGTERM: the running COLMAP or ffmpeg is stopped (its step fails, the
/// error unwinds, locks are released on the way and `main` ends with one line and exit code
/// 128 + signal). A step of RAUL's own code that does not finish within `grace` is not
/// waited for: the held locks are removed and the process exits with the same line (what it
/// left in the workspace is removed by the next run). `line` is that line.
pub fn handle_interrupts(grace: Duration, line: &'static str) {
    let Ok(rt) = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    else {
        return;
    };
    use tokio::signal::unix::{signal, SignalKind};
    let Ok((mut int, mut term)) = rt.block_on(async {
        Ok::<_, std::io::Error>((
            signal(SignalKind::interrupt())?,
            signal(SignalKind::terminate())?,
        ))
    }) else {
        return;
    };
    std::thread::spawn(move || {
        rt.block_on(async move {
            let sig = tokio::select! {
                _ = int.recv() => 2,
                _ = term.recv() => 15,
            };
            SIGNAL.store(sig, std::sync::atomic::Ordering::SeqCst);
            interrupt_token().cancel();
            tokio::time::sleep(grace).await;
            if let Ok(l) = HELD_LOCKS.lock() {
                for p in l.iter() {
                    let _ = std::fs::remove_file(p);
                }
            }
            eprintln!("{line}");
            std::process::exit(128 + sig);
        })
    });
}

/// Run `cmd` to completion from synchronous code.
pub fn run_blocking(
    cmd: &ToolCommand,
    on_line: &mut (dyn FnMut(Stream, &str) + Send),
) -> Result<ToolOutput, ToolError> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a tokio runtime");
    rt.block_on(run(cmd, on_line))
}

/// Run `cmd` to completion from synchronous code and return its standard output (its standard
/// error is in the error's last lines when it fails).
pub fn output(cmd: &ToolCommand) -> Result<String, ToolError> {
    let mut stdout = String::new();
    run_blocking(cmd, &mut |stream, line| {
        if stream == Stream::Stdout {
            stdout.push_str(line);
            stdout.push('\n');
        }
    })?;
    Ok(stdout)
}

/// A program fed on its standard input ([`Fed::start`]); its standard error goes to a log file
/// whose last lines name a failure. Dropped before [`Fed::finish`], the program is killed.
pub struct Fed {
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
    display: String,
    log: PathBuf,
}

impl Fed {
    /// Start `cmd` with its standard input piped from RAUL and its standard error written to
    /// `log_file`, opened by the caller at `log`.
    pub fn start(
        cmd: &ToolCommand,
        log_file: std::fs::File,
        log: &std::path::Path,
    ) -> Result<Fed, ToolError> {
        let not_started = |source| ToolError::NotFound {
            program: cmd.program.to_string_lossy().into_owned(),
            package: cmd.package.clone(),
            source,
        };
        let mut command = cmd.std_command(Stdio::piped(), Stdio::null(), Stdio::from(log_file));
        let mut child = command.spawn().map_err(not_started)?;
        let stdin = child.stdin.take();
        Ok(Fed {
            child,
            stdin,
            display: cmd.command_line(),
            log: log.to_path_buf(),
        })
    }

    /// Write `bytes` to the program; when it has stopped reading (it failed), wait for it and
    /// say how it failed.
    pub fn write(&mut self, bytes: &[u8]) -> Result<(), ToolError> {
        use std::io::Write;
        let ok = match self.stdin.as_mut() {
            Some(s) => s.write_all(bytes).is_ok(),
            None => false,
        };
        if ok {
            return Ok(());
        }
        self.stdin = None;
        let status = self.child.wait();
        Err(self.failed(status))
    }

    /// Close its input and wait for it to end; it must succeed.
    pub fn finish(mut self) -> Result<(), ToolError> {
        drop(self.stdin.take());
        let status = self.child.wait();
        match status {
            Ok(s) if s.success() => Ok(()),
            other => Err(self.failed(other)),
        }
    }

    fn failed(&self, status: std::io::Result<std::process::ExitStatus>) -> ToolError {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let last_lines: Vec<String> = lines[lines.len().saturating_sub(TAIL_LINES)..]
            .iter()
            .map(|l| l.to_string())
            .collect();
        let failure = match status {
            Ok(s) => classify(s, &last_lines),
            Err(_) => Failure::ExitCode(-1),
        };
        ToolError::Failed {
            command: self.display.clone(),
            failure,
            last_lines,
        }
    }
}

impl Drop for Fed {
    fn drop(&mut self) {
        // Not finished (an early return): stop the program, do not leave it waiting on input.
        if self.stdin.take().is_some() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Find `program` on `PATH` (or take it as given if it contains a slash).
pub fn which(program: &str) -> Option<PathBuf> {
    if program.contains('/') {
        let p = PathBuf::from(program);
        return p.is_file().then_some(p);
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join(program))
        .find(|p| is_executable(p))
}

fn is_executable(p: &std::path::Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    p.metadata()
        .map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
        .unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(script: &str) -> ToolCommand {
        let mut c = ToolCommand::new("/bin/sh", "dash").arg("-c").arg(script);
        c.display = "sh".into();
        c
    }

    #[test]
    fn output_is_the_whole_standard_output() {
        let out = output(&sh("echo one; echo noise >&2; echo two")).unwrap();
        assert_eq!(out, "one\ntwo\n");
        let e = output(&sh("echo job; echo 'Invalid job id' >&2; exit 1")).unwrap_err();
        assert_eq!(e.failure(), Some(&Failure::ExitCode(1)));
        match &e {
            ToolError::Failed { last_lines, .. } => {
                assert!(last_lines.iter().any(|l| l == "Invalid job id"))
            }
            other => panic!("{other:?}"),
        }
        let missing = ToolCommand::new("/nonexistent/raul-no-such-tool", "nothing");
        assert!(matches!(output(&missing), Err(ToolError::NotFound { .. })));
    }

    #[test]
    fn a_fed_program_gets_its_input_and_its_failure_is_named() {
        let d = tempfile::tempdir().unwrap();
        let (log, copy) = (d.path().join("log"), d.path().join("copy"));
        let cat = sh(&format!("cat > '{}'", copy.display()));
        let mut fed = Fed::start(&cat, std::fs::File::create(&log).unwrap(), &log).unwrap();
        fed.write(b"abc").unwrap();
        fed.write(b"def").unwrap();
        fed.finish().unwrap();
        assert_eq!(std::fs::read(&copy).unwrap(), b"abcdef");
        // A program that stops reading and fails: the writes fail or `finish` does, with its
        // exit code and the last lines of its log.
        let failing = sh("echo 'bad frame size' >&2; exit 3");
        let mut fed = Fed::start(&failing, std::fs::File::create(&log).unwrap(), &log).unwrap();
        let big = vec![0u8; 1 << 20];
        let e = match (0..64).find_map(|_| fed.write(&big).err()) {
            Some(e) => e,
            None => fed.finish().unwrap_err(),
        };
        assert_eq!(e.failure(), Some(&Failure::ExitCode(3)), "{e}");
        assert!(e.to_string().contains("bad frame size"), "{e}");
        // Dropped before `finish`: the program is stopped, not left waiting for input.
        let waiting = Fed::start(
            &sh("cat > /dev/null"),
            std::fs::File::create(&log).unwrap(),
            &log,
        )
        .unwrap();
        let pid = waiting.child.id();
        drop(waiting);
        assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists());
    }

    #[test]
    fn streams_lines_and_succeeds() {
        let mut seen = Vec::new();
        let out = run_blocking(&sh("echo one; echo two >&2; echo three"), &mut |s, l| {
            seen.push((s, l.to_string()))
        })
        .unwrap();
        assert_eq!(seen.len(), 3);
        assert!(seen.contains(&(Stream::Stderr, "two".to_string())));
        assert_eq!(out.last_lines.len(), 3);
    }

    #[test]
    fn check_failure_is_typed_and_quoted() {
        let script =
            "echo 'F20260101 colmap.cc:1] Check failed: a == b (1 vs. 2)' >&2; kill -ABRT $$";
        let e = run_blocking(&sh(script), &mut |_, _| {}).unwrap_err();
        match e.failure() {
            Some(Failure::CheckFailed(l)) => assert!(l.contains("a == b")),
            other => panic!("{other:?}"),
        }
        assert!(e.to_string().contains("Check failed: a == b"), "{e}");
    }

    #[test]
    fn exit_code_and_option_errors() {
        let e = run_blocking(&sh("exit 3"), &mut |_, _| {}).unwrap_err();
        assert_eq!(e.failure(), Some(&Failure::ExitCode(3)));
        let e = run_blocking(
            &sh("echo 'ERROR: Failed to parse options - unrecognised option'; exit 1"),
            &mut |_, _| {},
        )
        .unwrap_err();
        assert!(matches!(e.failure(), Some(Failure::BadOptions(_))));
    }

    #[test]
    fn timeout_and_cancel_stop_the_process() {
        let mut c = sh("sleep 30");
        c.timeout = Some(Duration::from_millis(200));
        let e = run_blocking(&c, &mut |_, _| {}).unwrap_err();
        assert!(matches!(e.failure(), Some(Failure::Timeout(_))));

        let token = CancellationToken::new();
        let mut c = sh("sleep 30");
        c.cancel = Some(token.clone());
        token.cancel();
        let e = run_blocking(&c, &mut |_, _| {}).unwrap_err();
        assert_eq!(e.failure(), Some(&Failure::Cancelled));
    }

    #[test]
    fn missing_program_names_the_package() {
        let c = ToolCommand::new("/nonexistent/colmap", "colmap");
        let e = run_blocking(&c, &mut |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("apt-get install -y colmap"), "{e}");
    }
}
