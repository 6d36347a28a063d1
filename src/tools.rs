//! Finding the external programs RAUL drives (`colmap`, `ffmpeg`, `ffprobe`) and their versions.
//!
//! `RAUL_COLMAP`, `RAUL_FFMPEG` and `RAUL_FFPROBE` override the programs found on `PATH`.

use std::path::PathBuf;

use serde::Serialize;

use crate::error::Result;
use crate::process::{run_blocking, which, ToolCommand, ToolError};

pub const INSTALL_HINT: &str = "apt-get install -y colmap ffmpeg";

/// The COLMAP version RAUL is written against.
pub const COLMAP_VERSION: &str = "3.8";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Tool {
    Colmap,
    Ffmpeg,
    Ffprobe,
}

impl Tool {
    pub const ALL: [Tool; 3] = [Tool::Colmap, Tool::Ffmpeg, Tool::Ffprobe];

    pub fn program(self) -> &'static str {
        match self {
            Tool::Colmap => "colmap",
            Tool::Ffmpeg => "ffmpeg",
            Tool::Ffprobe => "ffprobe",
        }
    }

    /// The Debian package that provides it.
    pub fn package(self) -> &'static str {
        match self {
            Tool::Colmap => "colmap",
            Tool::Ffmpeg | Tool::Ffprobe => "ffmpeg",
        }
    }

    fn env_override(self) -> &'static str {
        match self {
            Tool::Colmap => "RAUL_COLMAP",
            Tool::Ffmpeg => "RAUL_FFMPEG",
            Tool::Ffprobe => "RAUL_FFPROBE",
        }
    }

    /// The override variable and its value, when set (`RAUL_COLMAP=/opt/colmap/bin/colmap`).
    pub fn override_setting(self) -> Option<String> {
        match std::env::var(self.env_override()) {
            Ok(p) if !p.is_empty() => Some(format!("{}={p}", self.env_override())),
            _ => None,
        }
    }

    /// Where the program is, if anywhere.
    pub fn locate(self) -> Option<PathBuf> {
        match std::env::var(self.env_override()) {
            Ok(p) if !p.is_empty() => which(&p),
            _ => which(self.program()),
        }
    }

    /// The program's path, or an error that says how to install it.
    pub fn require(self) -> Result<PathBuf> {
        self.locate().ok_or_else(|| {
            ToolError::NotFound {
                program: match self.override_setting() {
                    Some(o) => format!("{} ({o} is not an executable program)", self.program()),
                    None => self.program().to_string(),
                },
                package: self.package().to_string(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "not on PATH"),
            }
            .into()
        })
    }

    /// A command for this tool, named for messages.
    pub fn command(self) -> Result<ToolCommand> {
        let mut c = ToolCommand::new(self.require()?, self.package());
        c.display = self.program().to_string();
        Ok(c)
    }

    /// The first line the program prints about its version.
    pub fn version(self) -> Result<String> {
        let cmd = self.command()?.arg(match self {
            Tool::Colmap => "help",
            Tool::Ffmpeg | Tool::Ffprobe => "-version",
        });
        let mut first = None;
        run_blocking(&cmd, &mut |_, line| {
            if first.is_none() && !line.trim().is_empty() {
                first = Some(line.trim().to_string());
            }
        })?;
        Ok(first.unwrap_or_default())
    }
}

/// `3.8` from `COLMAP 3.8 -- Structure-from-Motion and Multi-View Stereo`.
pub fn colmap_version_number(line: &str) -> Option<&str> {
    line.strip_prefix("COLMAP ")?.split_whitespace().next()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_colmap_version_line() {
        assert_eq!(
            colmap_version_number("COLMAP 3.8 -- Structure-from-Motion and Multi-View Stereo"),
            Some("3.8")
        );
        assert_eq!(colmap_version_number("ffmpeg version 5.1"), None);
    }
}
