//! The stages of the pipeline, each a function from artifacts to one artifact (DESIGN.md §1).
//! A stage skips work whose record says it is up to date, unless forced.

pub mod frames;
