//! Geometry with frames in the types: poses, similarities.

pub mod epipolar;
pub mod global;
pub mod icp;
pub mod isosurface;
pub mod labelmap;
pub mod mesh;
pub mod ply;
pub mod pose;
pub mod sim3;
