//! Paths of RAUL's artifacts, lexically: made absolute, stored relative to the file that holds
//! them (so a finished phantom folder can be moved or copied) and read back. A bottom layer,
//! beside `atomic`: it knows nothing of workspaces or stages.

use std::path::{Path, PathBuf};

/// `path` made absolute against the current folder and lexically normalised (`.` dropped,
/// `a/..` folded; symbolic links are not followed).
pub fn absolute(path: &Path) -> PathBuf {
    use std::path::Component;
    let joined = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().unwrap_or_default().join(path)
    };
    let mut out = PathBuf::new();
    for c in joined.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                if !out.pop() {
                    out.push(c);
                }
            }
            other => out.push(other),
        }
    }
    out
}

/// `path` relative to the folder `base` (e.g. `../videos/p01.mp4`), lexically.
pub fn relative_to(base: &Path, path: &Path) -> PathBuf {
    let (base, path) = (absolute(base), absolute(path));
    let b: Vec<_> = base.components().collect();
    let p: Vec<_> = path.components().collect();
    let common = b.iter().zip(&p).take_while(|(x, y)| x == y).count();
    if common == 0 {
        return path;
    }
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &p[common..] {
        out.push(c);
    }
    if out.as_os_str().is_empty() {
        out.push(".");
    }
    out
}

/// A path stored by [`relative_to`]`(base, …)` read back: `base` joined and normalised
/// (absolute paths, as older artifacts hold them, are returned as they are).
pub fn resolve_from(base: &Path, stored: &Path) -> PathBuf {
    if stored.is_absolute() {
        stored.to_path_buf()
    } else {
        absolute(&base.join(stored))
    }
}
