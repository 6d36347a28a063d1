//! Dijkstra's queue entry, shared by the two centerline extractors (the wavefront tree in
//! `centerline.rs` and the inscribed paths in `inscribed.rs`).

use std::cmp::Ordering;

/// A Dijkstra queue entry (distance, index), smallest distance first.
#[derive(Clone, Copy, PartialEq)]
pub(crate) struct Queued(pub(crate) f64, pub(crate) u32);

impl Eq for Queued {}

impl Ord for Queued {
    fn cmp(&self, other: &Self) -> Ordering {
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}

impl PartialOrd for Queued {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
