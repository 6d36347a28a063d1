//! Anatomy from the CT surface: the collecting system's centerline tree, whose length
//! normalises path length and duration (L_norm, T_adj).

pub mod centerline;
pub mod inscribed;

pub use centerline::{
    centerline_from_file, extract_centerline, Centerline, CenterlineNode, CenterlineOptions,
    CenterlinePaths,
};
