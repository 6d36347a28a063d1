//! Data association, done in Rust: SIFT via COLMAP's extractor or XFeat in Rust, visual-word
//! retrieval, descriptor matching, rotated-frame features.

pub mod extract;
pub mod matching;
pub mod models;
pub mod retrieval;
pub mod rotate;
pub mod sift;
pub mod verify;
pub mod xfeat;
