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
    // `Targets` reads the `target=level,...` lists RUST_LOG is written with in practice
    // (without EnvFilter's span and field directives, and the regex engine they need).
    let filter = std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| v.parse::<tracing_subscriber::filter::Targets>().ok())
        .unwrap_or_else(|| {
            format!("raul={level},colmap={level},ffmpeg={level}")
                .parse()
                .expect("a valid target list")
        });
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(terminal)
        .with_target(false);
    let _ = tracing_subscriber::registry()
        .with(fmt)
        .with(filter)
        .try_init();
}
