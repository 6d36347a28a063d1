//! H.264 encoding with the real ffmpeg, fed raw RGB frames on stdin. Run deterministically:
//! one thread, fixed preset and CRF, bit-exact flags, no metadata.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use crate::error::{io_err, Error, Result};
use crate::process::{Failure, ToolError};

pub struct Encoder {
    child: Child,
    stdin: Option<ChildStdin>,
    tmp: PathBuf,
    out: PathBuf,
    log: PathBuf,
    command: String,
}

impl Encoder {
    pub fn start(out: &Path, width: u32, height: u32, fps: f64, crf: u32) -> Result<Encoder> {
        let tmp = crate::atomic::temp_path_for(out);
        let log = out.with_extension("ffmpeg.log");
        let log_file = std::fs::File::create(&log).map_err(io_err(&log))?;
        let args: Vec<String> = vec![
            "-hide_banner".into(),
            "-nostdin".into(),
            "-loglevel".into(),
            "error".into(),
            "-y".into(),
            "-f".into(),
            "rawvideo".into(),
            "-pix_fmt".into(),
            "rgb24".into(),
            "-s".into(),
            format!("{width}x{height}"),
            "-r".into(),
            format!("{fps}"),
            "-i".into(),
            "pipe:0".into(),
            "-c:v".into(),
            "libx264".into(),
            "-preset".into(),
            "fast".into(),
            "-crf".into(),
            crf.to_string(),
            "-pix_fmt".into(),
            "yuv420p".into(),
            "-threads".into(),
            "1".into(),
            "-x264-params".into(),
            "threads=1".into(),
            "-fflags".into(),
            "+bitexact".into(),
            "-flags:v".into(),
            "+bitexact".into(),
            "-map_metadata".into(),
            "-1".into(),
            "-f".into(),
            "mp4".into(),
        ];
        let command = format!("ffmpeg {} {}", args.join(" "), tmp.display());
        let child = Command::new("ffmpeg")
            .args(&args)
            .arg(&tmp)
            // -nostdin is for interaction; frames still come through pipe:0.
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log_file))
            .spawn()
            .map_err(|source| {
                Error::Tool(ToolError::NotFound {
                    program: "ffmpeg".into(),
                    package: "ffmpeg".into(),
                    source,
                })
            })?;
        let mut child = child;
        let stdin = child.stdin.take();
        Ok(Encoder {
            child,
            stdin,
            tmp,
            out: out.to_path_buf(),
            log,
            command,
        })
    }

    fn failed(&mut self, failure: Failure) -> Error {
        let last_lines = std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .rev()
            .take(20)
            .map(str::to_string)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect();
        let _ = std::fs::remove_file(&self.tmp);
        Error::Tool(ToolError::Failed {
            command: self.command.clone(),
            failure,
            last_lines,
        })
    }

    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        let ok = match self.stdin.as_mut() {
            Some(s) => s.write_all(rgb).is_ok(),
            None => false,
        };
        if !ok {
            self.stdin = None;
            let status = self.child.wait().map_err(io_err(&self.tmp))?;
            return Err(self.failed(Failure::ExitCode(status.code().unwrap_or(-1))));
        }
        Ok(())
    }

    /// Close the stream, wait for ffmpeg and move the video into place.
    pub fn finish(mut self) -> Result<PathBuf> {
        drop(self.stdin.take());
        let status = self.child.wait().map_err(io_err(&self.tmp))?;
        if !status.success() {
            return Err(self.failed(Failure::ExitCode(status.code().unwrap_or(-1))));
        }
        std::fs::rename(&self.tmp, &self.out).map_err(io_err(&self.out))?;
        let _ = std::fs::remove_file(&self.log);
        Ok(self.out.clone())
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        // On an early return: stop our own ffmpeg child and leave no partial file behind.
        if self.stdin.is_some() {
            drop(self.stdin.take());
            let _ = self.child.kill();
            let _ = self.child.wait();
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
