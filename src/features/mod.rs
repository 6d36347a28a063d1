//! Data association, done in Rust: SIFT via COLMAP's extractor, visual-word retrieval,
//! descriptor matching, and (later) rotated-frame features.

pub mod matching;
pub mod retrieval;
pub mod rotate;
pub mod sift;
pub mod verify;
