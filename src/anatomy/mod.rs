//! Anatomy from the CT surface: the collecting system's centerline tree, whose length
//! normalises path length and duration (L_norm, T_adj); its calyces as named regions, and what
//! a trajectory did in them (visits, wall proximity).

pub mod calyces;
pub mod centerline;
mod dijkstra;
pub mod inscribed;
pub mod inspected;
pub mod visits;

pub use calyces::{Calyx, CalyxMap};
pub use centerline::{
    centerline_from_file, extract_centerline, Centerline, CenterlineNode, CenterlineOptions,
    CenterlinePaths,
};
pub use visits::{anatomy_metrics, AnatomyMetrics, AnatomyOptions, CalyxStatus};
