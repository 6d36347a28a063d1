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

// ---- the shared `tiny` synthetic phantom and its reference (one per test run) ----

use raul::config::PhantomConfig;
use raul::workspace::Workspace;

/// Seed of the shared tiny phantom.
pub const TINY_SEED: u64 = 7;

fn fixtures_root() -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).join("fixtures")
}

/// A cross-process mutex (tests run as separate processes under nextest): a directory that
/// only one process can create. A holder that died is detected by its pid.
fn with_mutex<T>(lock: &Path, f: impl FnOnce() -> T) -> T {
    std::fs::create_dir_all(lock.parent().unwrap()).unwrap();
    loop {
        match std::fs::create_dir(lock) {
            Ok(()) => break,
            Err(_) => {
                let holder = std::fs::read_to_string(lock.join("pid"))
                    .ok()
                    .and_then(|p| p.trim().parse::<u32>().ok());
                if let Some(pid) = holder {
                    if !Path::new(&format!("/proc/{pid}")).exists() {
                        let _ = std::fs::remove_dir_all(lock);
                        continue;
                    }
                }
                std::thread::sleep(std::time::Duration::from_millis(200));
            }
        }
    }
    std::fs::write(lock.join("pid"), std::process::id().to_string()).unwrap();
    struct Release<'a>(&'a Path);
    impl Drop for Release<'_> {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(self.0);
        }
    }
    let _release = Release(lock);
    f()
}

/// A key that changes when the synthetic phantom's code changes, so a stale cached phantom
/// is never used.
fn synth_key() -> String {
    use sha2::Digest;
    let mut h = sha2::Sha256::new();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/synth");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    // This file too: it holds the options the fixture is generated with.
    files.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/common/mod.rs"));
    for f in files {
        h.update(std::fs::read(&f).unwrap_or_default());
    }
    format!("{:x}", h.finalize())[..12].to_string()
}

/// The shared `tiny` phantom folder (generated once, cached under `target/`).
pub fn tiny_phantom() -> PathBuf {
    let dir = fixtures_root().join(format!("tiny-{TINY_SEED}-{}", synth_key()));
    generate_tiny_once(&dir, true, Vec::new());
    dir
}

/// Generate the tiny phantom (seed [`TINY_SEED`]) into `dir` unless a complete one is there,
/// one process at a time.
fn generate_tiny_once(dir: &Path, contact_sheet: bool, reference_skip: Vec<usize>) {
    with_mutex(&dir.with_extension("lock"), || {
        if dir.join(".complete").is_file() {
            return;
        }
        let _ = std::fs::remove_dir_all(dir);
        let opts = raul::synth::SynthOptions {
            preset: raul::synth::Preset::Tiny,
            seed: TINY_SEED,
            out: dir.to_path_buf(),
            contact_sheet,
            phantoms: None,
            queries: None,
            severity: None,
            reference_skip,
            trajectories_only: false,
            episode_scale: None,
        };
        raul::synth::generate(&opts, &|_, _, _| {}).unwrap_or_else(|e| panic!("raul synth: {e}"));
        std::fs::write(dir.join(".complete"), "").unwrap();
    });
}

/// The shared tiny phantom with its reference reconstructed (cached like the phantom).
pub fn tiny_reference() -> PhantomConfig {
    let dir = tiny_phantom();
    let path = dir.join("phantom.toml");
    with_mutex(&dir.join(".reference.lock"), || {
        let config = PhantomConfig::load(&path).unwrap();
        let ws = Workspace::new(&config.phantom.workspace);
        raul::pipeline::reference::run(
            &config,
            &ws,
            &colmap(),
            false,
            &raul::pipeline::Progress::none(),
        )
        .unwrap_or_else(|e| panic!("raul reference on the tiny phantom: {e}"));
    });
    PhantomConfig::load(&path).unwrap()
}

/// A private workspace for one test with the shared reference in it (frames, reference and
/// stage records copied), and the phantom config pointing at it, with `extra` TOML appended
/// to the given sections by simple text replacement.
pub fn tiny_workspace(name: &str, edit: impl Fn(String) -> String) -> PhantomConfig {
    let shared = tiny_reference();
    let dir = tiny_phantom();
    let ws = scratch(name);
    for sub in ["frames", "reference", "stages"] {
        copy_dir(&shared.phantom.workspace.join(sub), &ws.join(sub));
    }
    let text = std::fs::read_to_string(dir.join("phantom.toml")).unwrap();
    let text = text.replace(
        "workspace = \"workspace\"",
        &format!("workspace = \"{}\"", ws.display()),
    );
    let cfg = dir.join(format!("phantom-{name}.toml"));
    std::fs::write(&cfg, edit(text)).unwrap();
    PhantomConfig::load(&cfg).unwrap()
}

pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// The reference model's camera centres of `config`'s workspace and the tiny phantom's truth
/// centres at the same frames' times (registered frames only, in frame order).
pub fn reference_centres_and_truth(
    config: &PhantomConfig,
) -> (Vec<nalgebra::Point3<f64>>, Vec<nalgebra::Point3<f64>>) {
    let ws = Workspace::new(&config.phantom.workspace);
    let model = raul::colmap::model::Reconstruction::read(&ws.reference_model()).unwrap();
    let set = raul::video::FrameSet::load(&ws.frames_dir("reference")).unwrap();
    let truth = truth_poses(&tiny_phantom(), "reference");
    let (mut est, mut gt) = (Vec::new(), Vec::new());
    for f in &set.frames {
        if let Some(im) = model.image_by_name(&set.colmap_name(f)) {
            est.push(im.center());
            gt.push(truth_at(&truth, f.t_s));
        }
    }
    (est, gt)
}

/// Truth poses of a video: (t_s, camera centre in CT mm, camera-to-CT rotation).
pub fn truth_poses(
    phantom: &Path,
    video: &str,
) -> Vec<(f64, nalgebra::Point3<f64>, nalgebra::UnitQuaternion<f64>)> {
    let text =
        std::fs::read_to_string(phantom.join("truth").join(format!("{video}_poses.csv"))).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.trim().parse().unwrap()).collect();
            (
                v[1],
                nalgebra::Point3::new(v[2], v[3], v[4]),
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    v[5], v[6], v[7], v[8],
                )),
            )
        })
        .collect()
}

/// A trajectory in the CT frame (the model frame is the CT frame) from (t_s, centre, rotation)
/// poses, the frames in `gap` not localized.
pub fn ct_trajectory(
    poses: &[(f64, nalgebra::Point3<f64>, nalgebra::UnitQuaternion<f64>)],
    gap: std::ops::Range<usize>,
) -> raul::trajectory::Trajectory {
    use raul::geometry::pose::CameraToWorld;
    use raul::trajectory::{LocalizationStage, Localized, Trajectory, TrajectoryFrame};
    Trajectory::new(
        poses
            .iter()
            .enumerate()
            .map(|(i, (t, p, q))| TrajectoryFrame {
                frame: format!("{i:06}.png"),
                t_s: *t,
                localization: (!gap.contains(&i)).then(|| {
                    let c2w = CameraToWorld::from_center_rotation(*p, *q);
                    Localized {
                        stage: LocalizationStage::Initial,
                        inliers: 100,
                        quality: Default::default(),
                        world_to_camera: c2w.inverse(),
                        camera_to_ct: Some(c2w),
                    }
                }),
            })
            .collect(),
    )
}

/// The truth pose nearest in time to `t_s`.
pub fn truth_at(
    truth: &[(f64, nalgebra::Point3<f64>, nalgebra::UnitQuaternion<f64>)],
    t_s: f64,
) -> nalgebra::Point3<f64> {
    truth
        .iter()
        .min_by(|a, b| (a.0 - t_s).abs().total_cmp(&(b.0 - t_s).abs()))
        .map(|x| x.1)
        .unwrap()
}

/// Bounding-box diagonal.
pub fn extent(points: &[nalgebra::Point3<f64>]) -> f64 {
    let lo = points
        .iter()
        .fold(nalgebra::Vector3::repeat(f64::MAX), |a, p| a.inf(&p.coords));
    let hi = points
        .iter()
        .fold(nalgebra::Vector3::repeat(f64::MIN), |a, p| a.sup(&p.coords));
    (hi - lo).norm()
}

/// The tiny phantom's config with only query p01 (a run with one query is enough here).
pub fn only_p01(text: String) -> String {
    match text.find("[[query]]\nid = \"p02\"") {
        Some(i) => {
            let rest = &text[i + 1..];
            let end = rest
                .find("\n[")
                .map(|j| i + 1 + j + 1)
                .unwrap_or(text.len());
            format!("{}{}", &text[..i], &text[end..])
        }
        None => text,
    }
}

/// The similarity that puts the reference model into CT, from the reference's truth poses.
pub fn model_to_ct_truth(config: &PhantomConfig) -> raul::geometry::sim3::Sim3 {
    model_to_ct_truth_of(config, &tiny_phantom())
}

/// [`model_to_ct_truth`] for the phantom in `phantom`.
pub fn model_to_ct_truth_of(config: &PhantomConfig, phantom: &Path) -> raul::geometry::sim3::Sim3 {
    let ws = raul::workspace::Workspace::new(&config.phantom.workspace);
    let model = raul::colmap::model::Reconstruction::read(&ws.reference_model()).unwrap();
    let set = raul::video::FrameSet::load(&ws.frames_dir("reference")).unwrap();
    let truth = truth_poses(phantom, "reference");
    let (mut est, mut gt) = (Vec::new(), Vec::new());
    for f in &set.frames {
        if let Some(im) = model.image_by_name(&set.colmap_name(f)) {
            est.push(im.center());
            gt.push(truth_at(&truth, f.t_s));
        }
    }
    raul::geometry::sim3::umeyama(&est, &gt, true).unwrap()
}

// ---- a tiny phantom whose reference skips a calyx the queries visit ----

/// Per truth pose of `video`: the calyx segment of `truth/centerline.json` it is inside (its
/// nearest centerline point lies on a calyx segment, past 30% of its length), or `None`.
pub fn calyx_of_frames(phantom: &Path, video: &str) -> Vec<(f64, Option<usize>)> {
    let text = std::fs::read_to_string(phantom.join("truth/centerline.json")).unwrap();
    let cl: serde_json::Value = serde_json::from_str(&text).unwrap();
    let segments: Vec<(usize, bool, Vec<nalgebra::Point3<f64>>)> = cl["segments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let pts = s["points_mm"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| {
                    let v: Vec<f64> = p
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|x| x.as_f64().unwrap())
                        .collect();
                    nalgebra::Point3::new(v[0], v[1], v[2])
                })
                .collect();
            (
                s["id"].as_u64().unwrap() as usize,
                s["kind"] == "calyx",
                pts,
            )
        })
        .collect();
    truth_poses(phantom, video)
        .into_iter()
        .map(|(t, c, _)| {
            let mut best = (f64::MAX, 0usize, 0.0f64, false);
            for (id, calyx, pts) in &segments {
                for (i, p) in pts.iter().enumerate() {
                    let d = (p - c).norm();
                    if d < best.0 {
                        best = (d, *id, i as f64 / (pts.len() - 1).max(1) as f64, *calyx);
                    }
                }
            }
            (t, (best.3 && best.2 > 0.3).then_some(best.1))
        })
        .collect()
}

/// The tiny phantom again, with the reference leaving out the calyx in which query p01 spends
/// the most frames (the queries are byte-identical to the shared tiny phantom's). Returns the
/// folder and the skipped segment. Cached like [`tiny_phantom`].
pub fn tiny_skip_phantom() -> (PathBuf, usize) {
    let mut counts = std::collections::BTreeMap::new();
    for (_, seg) in calyx_of_frames(&tiny_phantom(), "p01") {
        if let Some(s) = seg {
            *counts.entry(s).or_insert(0usize) += 1;
        }
    }
    let (&skip, _) = counts
        .iter()
        .max_by_key(|(s, n)| (**n, std::cmp::Reverse(**s)))
        .expect("p01 of the tiny phantom enters a calyx");
    let dir = fixtures_root().join(format!("tiny-{TINY_SEED}-skip{skip}-{}", synth_key()));
    generate_tiny_once(&dir, false, vec![skip]);
    (dir, skip)
}

/// Every file under `dir` with its bytes, sorted: two calls compare a folder bit for bit.
pub fn dir_digest(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(dir_digest(&p));
        } else {
            out.push((p.display().to_string(), std::fs::read(&p).unwrap()));
        }
    }
    out.sort();
    out
}

/// The line of `raul run`'s summary for `step` (e.g. "localize p01").
pub fn step_line<'a>(summary: &'a str, step: &str) -> &'a str {
    summary
        .lines()
        .find(|l| l.trim_start().starts_with(step))
        .unwrap_or_else(|| panic!("no line for {step}: {summary}"))
}

/// Every one of `steps` is reported up to date in `raul run`'s summary.
pub fn assert_up_to_date(summary: &str, steps: &[&str], context: &str) {
    for step in steps {
        let line = step_line(summary, step);
        assert!(line.contains("up to date"), "{context}{step}: {line}");
    }
}

/// The same frames localized the same way, at the same place. Poses agree closely but not bit
/// for bit: some of COLMAP's localization still varies from run to run.
pub fn assert_same_localization(a: &Path, b: &Path, what: &str) {
    let ta = raul::trajectory::Trajectory::read_csv(a).unwrap();
    let tb = raul::trajectory::Trajectory::read_csv(b).unwrap();
    assert_eq!(ta.frames.len(), tb.frames.len(), "{what}");
    let mut worst_mm = 0.0f64;
    let mut worst_deg = 0.0f64;
    for (fa, fb) in ta.frames.iter().zip(&tb.frames) {
        assert_eq!(fa.frame, fb.frame);
        assert_eq!(fa.localized(), fb.localized(), "{what}: frame {}", fa.frame);
        let (Some(la), Some(lb)) = (fa.localization, fb.localization) else {
            continue;
        };
        assert_eq!(la.stage, lb.stage, "{what}: frame {}", fa.frame);
        let (pa, pb) = (la.camera_to_ct.unwrap(), lb.camera_to_ct.unwrap());
        worst_mm = worst_mm.max((pa.center() - pb.center()).norm());
        worst_deg = worst_deg.max(pa.rotation().angle_to(&pb.rotation()).to_degrees());
    }
    println!(
        "{what}: {} frames each, largest centre difference {worst_mm:.2e} mm, rotation {worst_deg:.2e} deg",
        ta.frames.len()
    );
    // Measured over four pairs of runs: 3e-3 mm / 0.04 deg twice, 0.055 mm / 0.54 deg twice
    // (two outcomes for some frame; the EM error of this query is 0.18 mm). Any run-to-run
    // change in localization shows up here; the bound keeps one of that size from failing.
    assert!(worst_mm < 0.1, "{what}: centres differ by {worst_mm} mm");
    assert!(
        worst_deg < 1.0,
        "{what}: rotations differ by {worst_deg} deg"
    );
}

// ---- a real browser ----

/// What headless Chromium made of a page: the DOM after its scripts ran, every console
/// message it printed (RAUL's pages print none), and the screenshot's path.
pub struct BrowserRun {
    pub dom: String,
    pub console: Vec<String>,
    pub screenshot: PathBuf,
}

/// Debian's `chromium` (or `chromium-browser`, `google-chrome`); the tests that need it fail
/// with this message when none is installed.
fn chromium_binary() -> String {
    for b in ["chromium", "chromium-browser", "google-chrome"] {
        if Command::new("sh")
            .args(["-c", &format!("command -v {b}")])
            .output()
            .is_ok_and(|o| o.status.success())
        {
            return b.to_string();
        }
    }
    panic!("headless Chromium is needed to test report.html (scripts/install-deps --browser installs Debian's chromium)")
}

/// Load `page` in headless Chromium twice: once for the DOM and the console, once for a
/// screenshot (`screenshot`, 1000 × `height` px).
pub fn chromium(page: &Path, screenshot: &Path, height: u32) -> BrowserRun {
    let bin = chromium_binary();
    let url = format!("file://{}", page.canonicalize().unwrap().display());
    let profile = tempfile::tempdir().unwrap();
    let common = [
        "--headless".to_string(),
        "--no-sandbox".into(),
        "--disable-gpu".into(),
        "--no-first-run".into(),
        format!("--user-data-dir={}", profile.path().display()),
        "--virtual-time-budget=5000".into(),
    ];
    let out = Command::new(&bin)
        .args(&common)
        .args(["--enable-logging=stderr", "--v=0", "--dump-dom"])
        .arg(&url)
        .output()
        .expect("chromium runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let console = stderr
        .lines()
        .filter(|l| l.contains(":CONSOLE"))
        .map(str::to_string)
        .collect();
    let _ = std::fs::remove_file(screenshot);
    let shot = Command::new(&bin)
        .args(&common)
        .arg(format!("--window-size=1000,{height}"))
        .arg(format!("--screenshot={}", screenshot.display()))
        .arg(&url)
        .output()
        .expect("chromium runs");
    assert!(
        screenshot.is_file(),
        "no screenshot: {}",
        String::from_utf8_lossy(&shot.stderr)
    );
    BrowserRun {
        dom: String::from_utf8_lossy(&out.stdout).into_owned(),
        console,
        screenshot: screenshot.to_path_buf(),
    }
}

/// The `data-drawn` (or `data-error`) attribute of the 3-D view `id` in a dumped DOM.
pub fn view_attribute(dom: &str, id: &str, attribute: &str) -> Option<String> {
    let start = dom.find(&format!("id=\"{id}\""))?;
    let tag_start = dom[..start].rfind('<')?;
    let tag = &dom[tag_start..tag_start + dom[tag_start..].find('>')?];
    let key = format!("{attribute}=\"");
    let i = tag.find(&key)? + key.len();
    Some(tag[i..i + tag[i..].find('"')?].to_string())
}
