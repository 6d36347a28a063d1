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
    /// One bar for a multi-phase stage: the message follows the phase. Steps that run at
    /// the same time (`raul run --jobs`) report in lanes, and each lane has a bar.
    pub fn progress(&self, title: &str) -> (raul::pipeline::Progress, Bars) {
        let multi = indicatif::MultiProgress::with_draw_target(ProgressDrawTarget::stderr());
        if self.quiet || self.json {
            multi.set_draw_target(ProgressDrawTarget::hidden());
        }
        let first = multi.add(self.bar(title));
        let bars = Bars {
            multi: multi.clone(),
            bars: std::sync::Arc::new(std::sync::Mutex::new(vec![first])),
        };
        let shared = bars.bars.clone();
        let ui = *self;
        let title = title.to_string();
        // Without a terminal there is no bar to watch: each phase is a log line instead.
        let log_phases = !self.quiet && !std::io::stderr().is_terminal();
        let progress = raul::pipeline::Progress::with_lanes(move |lane, phase, done, total| {
            let msg = format!("{title}: {phase}");
            let Ok(mut bars) = shared.lock() else {
                return;
            };
            while bars.len() <= lane {
                let b = multi.add(ui.bar(&title));
                bars.push(b);
            }
            let bar = &bars[lane];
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
        (progress, bars)
    }
}

/// The bars of [`Ui::progress`].
pub struct Bars {
    multi: indicatif::MultiProgress,
    bars: std::sync::Arc<std::sync::Mutex<Vec<ProgressBar>>>,
}

impl Bars {
    /// Take every bar off the terminal.
    pub fn finish_and_clear(&self) {
        if let Ok(bars) = self.bars.lock() {
            for b in bars.iter() {
                b.finish_and_clear();
            }
        }
        let _ = self.multi.clear();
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
