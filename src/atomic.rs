//! Files written whole or not at all: a temporary sibling, fsync, rename, fsync of the folder;
//! folders replaced only once the new one is complete. The bottom layer every artifact writer
//! uses (it knows nothing of workspaces or stages).

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::{io_err, Error, Result};

/// A temporary sibling of `path`, unique to this process.
pub fn temp_path_for(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // The counter keeps two threads of one process (`raul run --jobs`) apart.
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp-{}-{k}", std::process::id()))
}

/// Write a file atomically: temp file in the same folder, fsync, rename, fsync the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// Like [`write_atomic`], with the content produced by `fill`.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut std::io::BufWriter<&mut File>) -> std::io::Result<()>,
) -> Result<()> {
    if let Some(dir) = path.parent() {
        fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    let tmp = temp_path_for(path);
    let result = (|| -> std::io::Result<()> {
        let mut f = File::create(&tmp)?;
        {
            let mut w = std::io::BufWriter::new(&mut f);
            fill(&mut w)?;
            w.flush()?;
        }
        f.sync_all()?;
        fs::rename(&tmp, path)?;
        sync_dir(path.parent());
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(io_err(path))
}

pub fn write_json_atomic(path: &Path, value: &impl Serialize) -> Result<()> {
    let mut text = serde_json::to_vec_pretty(value).map_err(|e| Error::Internal(e.to_string()))?;
    text.push(b'\n');
    write_atomic(path, &text)
}

/// Read a JSON artifact this program wrote.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = fs::read_to_string(path).map_err(io_err(path))?;
    serde_json::from_str(&text).map_err(|e| Error::artifact(path, format!("unreadable: {e}")))
}

pub(crate) fn sync_dir(dir: Option<&Path>) {
    if let Some(d) = dir {
        if let Ok(f) = File::open(d) {
            let _ = f.sync_all();
        }
    }
}

/// A fresh, empty temporary folder next to `final_dir`, to be moved into place with
/// [`replace_dir`].
pub fn fresh_temp_dir(final_dir: &Path) -> Result<PathBuf> {
    let tmp = temp_path_for(final_dir);
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    Ok(tmp)
}

/// Move a finished folder into place, replacing an older one only once the new one is whole.
pub fn replace_dir(tmp_dir: &Path, final_dir: &Path) -> Result<()> {
    let old = final_dir.with_file_name(format!(
        ".{}.old-{}",
        final_dir.file_name().unwrap_or_default().to_string_lossy(),
        std::process::id()
    ));
    if final_dir.exists() {
        fs::rename(final_dir, &old).map_err(io_err(final_dir))?;
    }
    fs::rename(tmp_dir, final_dir).map_err(io_err(final_dir))?;
    sync_dir(final_dir.parent());
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replace_dir_swaps_whole_folders() {
        let d = tempfile::tempdir().unwrap();
        let fin = d.path().join("frames");
        fs::create_dir_all(&fin).unwrap();
        fs::write(fin.join("old.png"), "old").unwrap();
        let tmp = fresh_temp_dir(&fin).unwrap();
        fs::write(tmp.join("new.png"), "new").unwrap();
        replace_dir(&tmp, &fin).unwrap();
        assert!(fin.join("new.png").exists());
        assert!(!fin.join("old.png").exists());
        assert_eq!(fs::read_dir(d.path()).unwrap().count(), 1);
    }
}
