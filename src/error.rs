//! One error type for the library, with the exit code the binary maps it to.
//!
//! Exit codes: 0 ok, 2 bad input or configuration (the user can fix it), 1 anything else
//! (an external tool failed, an I/O or internal error).

use std::path::{Path, PathBuf};

use crate::process::ToolError;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A phantom config is wrong: names the file, the key path and what was expected.
    #[error("{}: {key}: {message}", file.display())]
    Config {
        file: PathBuf,
        key: String,
        message: String,
    },

    /// An input file (video, image folder, mesh, model, database) is missing or unreadable.
    #[error("{}: {message}", path.display())]
    Input { path: PathBuf, message: String },

    /// Another run holds the workspace.
    #[error("{}", message)]
    Locked { path: PathBuf, message: String },

    /// COLMAP, ffmpeg or ffprobe failed.
    #[error(transparent)]
    Tool(#[from] ToolError),

    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{}: SQLite: {source}", path.display())]
    Database {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },

    /// A COLMAP artifact is missing or not what it should be after a command returned 0.
    #[error("{}: {message}", path.display())]
    Artifact { path: PathBuf, message: String },

    /// An output could not be written (disk full, no permission, an encoder's error); keeps
    /// the cause.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },

    /// The fixed reference model changed while a query was placed in it (a COLMAP option or
    /// version that does not hold existing images fixed).
    #[error("{}: {message}", path.display())]
    ReferenceMoved { path: PathBuf, message: String },

    /// Stopped by Ctrl-C or SIGTERM; what finished is kept.
    #[error("interrupted by signal {0}")]
    Interrupted(i32),

    /// A bug: something that cannot happen did.
    #[error("internal error: {0}")]
    Internal(String),
}

impl Error {
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Config { .. } | Error::Input { .. } => 2,
            _ => 1,
        }
    }

    pub fn input(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Input {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    pub fn config(
        file: impl AsRef<Path>,
        key: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::Config {
            file: file.as_ref().to_path_buf(),
            key: key.into(),
            message: message.into(),
        }
    }

    pub fn artifact(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Artifact {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    /// `save(&p).map_err(Error::write(&p))`: an output that could not be written, with its
    /// cause.
    pub fn write<E: Into<Box<dyn std::error::Error + Send + Sync>>>(
        path: impl AsRef<Path>,
    ) -> impl FnOnce(E) -> Self {
        let path = path.as_ref().to_path_buf();
        move |source| Error::Write {
            path,
            source: source.into(),
        }
    }

    pub fn db(path: impl AsRef<Path>) -> impl FnOnce(rusqlite::Error) -> Self {
        let path = path.as_ref().to_path_buf();
        move |source| Error::Database { path, source }
    }
}

/// Attach a path to an `io::Error`: `fs::read(&p).map_err(io_err(&p))`.
pub fn io_err(path: impl AsRef<Path>) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.as_ref().to_path_buf();
    move |source| Error::Io { path, source }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_names_the_file_and_keeps_its_cause() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("missing-folder/frame.png");
        let e = image::GrayImage::new(2, 2)
            .save(&p)
            .map_err(Error::write(&p))
            .unwrap_err();
        let text = e.to_string();
        assert!(
            text.starts_with(&format!("cannot write {}: ", p.display())),
            "{text}"
        );
        assert!(!text.contains("internal error"), "{text}");
        assert!(std::error::Error::source(&e).is_some(), "the cause is kept");
        assert_eq!(e.exit_code(), 1);
    }
}
