//! The stages of the pipeline, each a function from artifacts to one artifact (DESIGN.md §1).
//! A stage skips work whose record says it is up to date, unless forced.

pub mod ablation;
pub mod baseline;
pub mod centerline;
pub mod evaluate;
pub mod frames;
pub mod localize;
pub mod metrics;
pub mod reference;
pub mod register;
pub mod run;

type ReportFn = dyn Fn(&str, u64, u64) + Send + Sync;

/// Where a long stage reports how far it is: `(phase, done, total)`.
#[derive(Clone)]
pub struct Progress {
    report: std::sync::Arc<ReportFn>,
}

impl Progress {
    pub fn new(report: impl Fn(&str, u64, u64) + Send + Sync + 'static) -> Self {
        Progress {
            report: std::sync::Arc::new(report),
        }
    }

    /// Reports nowhere.
    pub fn none() -> Self {
        Progress::new(|_, _, _| {})
    }

    /// The same display, every phase prefixed (`"[3/9] localize p01: SIFT"`).
    pub fn prefixed(&self, prefix: String) -> Progress {
        let inner = self.report.clone();
        Progress::new(move |phase, done, total| inner(&format!("{prefix}: {phase}"), done, total))
    }

    pub fn update(&self, phase: &str, done: u64, total: u64) {
        (self.report)(phase, done, total)
    }
}
