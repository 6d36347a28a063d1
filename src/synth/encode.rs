//! H.264 encoding with the real ffmpeg, fed raw RGB frames on stdin. Run deterministically:
//! one thread, fixed preset and CRF, bit-exact flags, no metadata.

use std::path::{Path, PathBuf};

use crate::error::{io_err, Error, Result};
use crate::process::{Fed, ToolCommand, ToolError};

pub struct Encoder {
    /// `None` once ffmpeg failed (the error was returned) or finished.
    ffmpeg: Option<Fed>,
    tmp: PathBuf,
    out: PathBuf,
    log: PathBuf,
}

impl Encoder {
    pub fn start(out: &Path, width: u32, height: u32, fps: f64, crf: u32) -> Result<Encoder> {
        let tmp = crate::atomic::temp_path_for(out);
        let log = out.with_extension("ffmpeg.log");
        let size = format!("{width}x{height}");
        let (fps, crf) = (format!("{fps}"), crf.to_string());
        // -nostdin is for interaction; frames still come through pipe:0.
        let args = [
            "-hide_banner",
            "-nostdin",
            "-loglevel",
            "error",
            "-y",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-s",
            &size,
            "-r",
            &fps,
            "-i",
            "pipe:0",
            "-c:v",
            "libx264",
            "-preset",
            "fast",
            "-crf",
            &crf,
            "-pix_fmt",
            "yuv420p",
            "-threads",
            "1",
            "-x264-params",
            "threads=1",
            "-fflags",
            "+bitexact",
            "-flags:v",
            "+bitexact",
            "-map_metadata",
            "-1",
            "-f",
            "mp4",
        ];
        let cmd = ToolCommand::new("ffmpeg", "ffmpeg").args(args).arg(&tmp);
        let log_file = std::fs::File::create(&log).map_err(io_err(&log))?;
        let ffmpeg = Fed::start(&cmd, log_file, &log).map_err(Error::Tool)?;
        Ok(Encoder {
            ffmpeg: Some(ffmpeg),
            tmp,
            out: out.to_path_buf(),
            log,
        })
    }

    fn failed(&mut self, e: ToolError) -> Error {
        let _ = std::fs::remove_file(&self.tmp);
        Error::Tool(e)
    }

    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        let Some(ffmpeg) = self.ffmpeg.as_mut() else {
            return Err(Error::Internal(format!(
                "frames pushed to the encoder of {} after ffmpeg failed",
                self.out.display()
            )));
        };
        if let Err(e) = ffmpeg.write(rgb) {
            self.ffmpeg = None;
            return Err(self.failed(e));
        }
        Ok(())
    }

    /// Close the stream, wait for ffmpeg and move the video into place.
    pub fn finish(mut self) -> Result<PathBuf> {
        let Some(ffmpeg) = self.ffmpeg.take() else {
            return Err(Error::Internal(format!(
                "the encoder of {} is finished after ffmpeg failed",
                self.out.display()
            )));
        };
        ffmpeg.finish().map_err(|e| self.failed(e))?;
        std::fs::rename(&self.tmp, &self.out).map_err(io_err(&self.out))?;
        let _ = std::fs::remove_file(&self.log);
        Ok(self.out.clone())
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        // On an early return: our ffmpeg is stopped (by `Fed`'s drop) and no partial file is
        // left behind.
        if self.ffmpeg.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
