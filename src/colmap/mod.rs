//! Everything about talking to COLMAP 3.8: the process runner, its SQLite database and its
//! model files. Facts and quirks: `shared/reference/colmap-3.8.md`.

pub mod camera;
pub mod database;
pub mod model;
pub mod runner;
pub mod triangulate;
