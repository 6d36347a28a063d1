//! RAUL: ureteroscope trajectories from endoscopic video alone, and navigation-skill metrics.
//!
//! The modules follow the pipeline (DESIGN.md §1): phantom [`config`] → [`workspace`] →
//! [`video`] frames → [`colmap`] (runner, database, models) → [`pipeline`] stages.

pub mod anatomy;
pub mod atomic;
pub mod colmap;
pub mod config;
pub mod doctor;
pub mod error;
pub mod evaluation;
pub mod features;
pub mod geometry;
pub mod metrics;
pub mod paths;
pub mod pipeline;
pub mod process;
pub mod slicer;
pub mod stats;
pub mod study;
pub mod synth;
pub mod tools;
pub mod trajectory;
pub mod video;
pub mod view3d;
pub mod workspace;

pub use error::{Error, Result};
