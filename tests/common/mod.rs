//! Shared helpers of the integration tests: the real `colmap`/`ffmpeg`, a scratch folder.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

use raul::colmap::runner::{Colmap, ColmapCommand};

/// A fresh folder under `target/` for one test (kept after the test for inspection).
pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn colmap() -> Colmap {
    Colmap::find()
        .expect("colmap must be installed for the integration tests (scripts/test installs it)")
}

pub fn run_colmap(cmd: ColmapCommand) {
    colmap().run_quiet(&cmd).unwrap_or_else(|e| panic!("{e}"));
}

/// The `raul` binary of this build.
pub fn raul() -> Command {
    Command::new(env!("CARGO_BIN_EXE_raul"))
}

/// Run `raul` with `args`; returns (exit code, stdout, stderr).
pub fn raul_run(args: &[&str]) -> (i32, String, String) {
    let out = raul().args(args).output().expect("raul runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Make a test video with ffmpeg's `testsrc` at `rate` fps for `seconds`.
pub fn testsrc_video(path: &Path, size: &str, rate: u32, seconds: f64) {
    let status = Command::new("ffmpeg")
        .args(["-nostdin", "-loglevel", "error", "-y", "-f", "lavfi", "-i"])
        .arg(format!("testsrc=size={size}:rate={rate}"))
        .args([
            "-t",
            &seconds.to_string(),
            "-pix_fmt",
            "yuv420p",
            "-c:v",
            "libx264",
        ])
        .arg(path)
        .status()
        .expect("ffmpeg runs");
    assert!(status.success());
}
