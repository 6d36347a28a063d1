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
pub mod report;
pub mod run;
pub mod surface;

type ReportFn = dyn Fn(usize, &str, u64, u64) + Send + Sync;

/// Where a long stage reports how far it is: `(phase, done, total)`, in a lane (steps that
/// run at the same time, `raul run --jobs`, report in lanes of their own; 0 otherwise).
#[derive(Clone)]
pub struct Progress {
    report: std::sync::Arc<ReportFn>,
    lane: usize,
}

impl Progress {
    pub fn new(report: impl Fn(&str, u64, u64) + Send + Sync + 'static) -> Self {
        Progress::with_lanes(move |_, phase, done, total| report(phase, done, total))
    }

    /// A display that tells the lanes apart: `report(lane, phase, done, total)`.
    pub fn with_lanes(report: impl Fn(usize, &str, u64, u64) + Send + Sync + 'static) -> Self {
        Progress {
            report: std::sync::Arc::new(report),
            lane: 0,
        }
    }

    /// Reports nowhere.
    pub fn none() -> Self {
        Progress::new(|_, _, _| {})
    }

    /// The same display, in lane `lane`.
    pub fn in_lane(&self, lane: usize) -> Progress {
        Progress {
            report: self.report.clone(),
            lane,
        }
    }

    /// The same display, every phase prefixed (`"[3/9] localize p01: SIFT"`).
    pub fn prefixed(&self, prefix: String) -> Progress {
        let inner = self.report.clone();
        Progress {
            report: std::sync::Arc::new(move |lane, phase: &str, done, total| {
                inner(lane, &format!("{prefix}: {phase}"), done, total)
            }),
            lane: self.lane,
        }
    }

    pub fn update(&self, phase: &str, done: u64, total: u64) {
        (self.report)(self.lane, phase, done, total)
    }
}
