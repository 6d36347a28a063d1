//! Geometry with frames in the types: poses, similarities.

pub mod pose;
pub mod sim3;
