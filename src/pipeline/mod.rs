//! The stages of the pipeline, each a function from artifacts to one artifact (DESIGN.md §1).
//! A stage skips work whose record says it is up to date, unless forced.

pub mod baseline;
pub mod centerline;
pub mod evaluate;
pub mod frames;
pub mod localize;
pub mod metrics;
pub mod reference;
pub mod register;

type ReportFn = dyn Fn(&str, u64, u64) + Send + Sync;

/// Where a long stage reports how far it is: `(phase, done, total)`.
pub struct Progress {
    report: Box<ReportFn>,
}

impl Progress {
    pub fn new(report: impl Fn(&str, u64, u64) + Send + Sync + 'static) -> Self {
        Progress {
            report: Box::new(report),
        }
    }

    /// Reports nowhere.
    pub fn none() -> Self {
        Progress::new(|_, _, _| {})
    }

    pub fn update(&self, phase: &str, done: u64, total: u64) {
        (self.report)(phase, done, total)
    }
}
