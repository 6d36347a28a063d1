//! How the binary talks to a person: progress bars (hidden for `--quiet`, `--json` and
//! non-terminals) and the log subscriber.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

#[derive(Debug, Clone, Copy)]
pub struct Ui {
    pub quiet: bool,
    pub json: bool,
}

impl Ui {
    /// A progress bar for `what`, drawn on stderr when a person is watching.
    pub fn bar(&self, what: &str) -> ProgressBar {
        let pb = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr());
        if self.quiet || self.json {
            pb.set_draw_target(ProgressDrawTarget::hidden());
        }
        pb.set_style(
            ProgressStyle::with_template(
                "{msg:>18} [{bar:30}] {pos}/{len} {elapsed_precise} (eta {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        pb.set_message(what.to_string());
        pb
    }
}

impl Ui {
    /// One bar for a multi-phase stage: the message follows the phase.
    pub fn progress(&self, title: &str) -> (crate::pipeline::Progress, ProgressBar) {
        let pb = self.bar(title);
        let bar = pb.clone();
        let title = title.to_string();
        // Without a terminal there is no bar to watch: each phase is a log line instead.
        let log_phases = !self.quiet && !std::io::stderr().is_terminal();
        let progress = crate::pipeline::Progress::new(move |phase, done, total| {
            let msg = format!("{title}: {phase}");
            if bar.message() != msg {
                if log_phases {
                    tracing::info!("{msg}");
                }
                bar.set_message(msg);
                bar.reset();
            }
            bar.set_length(total);
            bar.set_position(done);
        });
        (progress, pb)
    }
}

/// Log to stderr: warnings by default, info with -v, debug -vv, trace -vvv; errors only
/// with --quiet. When stderr is not a terminal (a log file, CI, a batch job) there are no
/// progress bars, so the default is info (a line per stage and phase), without colour codes.
/// `RUST_LOG` overrides.
pub fn init_logging(verbose: u8, quiet: bool) {
    let terminal = std::io::stderr().is_terminal();
    let level = if quiet {
        "error"
    } else {
        match verbose {
            0 if !terminal => "info",
            0 => "warn",
            1 => "info",
            2 => "debug",
            _ => "trace",
        }
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(format!("raul={level},colmap={level},ffmpeg={level}"))
    });
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(terminal)
        .with_target(false)
        .try_init();
}
