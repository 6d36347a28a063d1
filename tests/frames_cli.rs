//! Frames through the real ffmpeg, and the `raul` binary's commands, exit codes and messages.

mod common;

use std::path::Path;

use raul::config::PhantomConfig;
use raul::pipeline::frames::{self, Outcome};
use raul::workspace::Workspace;

fn write_config(dir: &Path, video: &str, extra: &str) -> std::path::PathBuf {
    let p = dir.join("phantom.toml");
    std::fs::write(
        &p,
        format!(
            r#"[phantom]
name = "test"
workspace = "ws"

[camera]
model = "PINHOLE"
params = [150.0, 150.0, 80.0, 60.0]
width = 160
height = 120
fov = {{ mode = "none" }}

[reference]
video = "{video}"
{extra}
"#
        ),
    )
    .unwrap();
    p
}

#[test]
fn video_frames_have_the_expected_count_and_timestamps() {
    let dir = common::scratch("frames_video");
    common::testsrc_video(&dir.join("ref.mp4"), "160x120", 25, 2.0);
    let cfg_path = write_config(&dir, "ref.mp4", "[video]\nfps = 5.0\n");
    let config = PhantomConfig::load(&cfg_path).unwrap();
    let ws = Workspace::new(&config.phantom.workspace);

    let mut calls = 0;
    let (set, outcome) =
        frames::run(&config, &ws, "reference", false, &mut |_, _| calls += 1).unwrap();
    assert_eq!(outcome, Outcome::Computed);
    assert!(calls > 0, "progress was reported");
    assert_eq!(set.frames.len(), 10, "2 s at 5 fps");
    // Every 0.2 s, each at the time of one of the video's frames (1/25 s apart), the first
    // within the first 0.2 s (which of the five frames of a slot: see the test below).
    assert!(
        (0.0..0.2).contains(&set.frames[0].t_s),
        "{:?}",
        set.frames[0]
    );
    for (i, f) in set.frames.iter().enumerate() {
        let d = f.t_s - set.frames[0].t_s - i as f64 * 0.2;
        assert!(d.abs() < 1e-6, "frame {i} at {}", f.t_s);
        assert!(((f.t_s * 25.0).round() - f.t_s * 25.0).abs() < 1e-6);
        assert!(ws.frames_dir("reference").join(&f.name).is_file());
    }
    assert_eq!((set.width, set.height), (160, 120));
    let csv = std::fs::read_to_string(ws.timestamps_csv("reference")).unwrap();
    assert_eq!(csv.lines().next(), Some("frame,t_s"));
    assert_eq!(
        csv.lines().nth(3),
        Some(format!("000002.png,{:.6}", set.frames[2].t_s).as_str())
    );

    // Same inputs and options: skipped. Other options: redone.
    let (_, outcome) = frames::run(&config, &ws, "reference", false, &mut |_, _| {}).unwrap();
    assert_eq!(outcome, Outcome::UpToDate);
    let config2 = PhantomConfig::from_toml(
        &std::fs::read_to_string(&cfg_path)
            .unwrap()
            .replace("fps = 5.0", "fps = 10.0\nmax_side = 80"),
        &cfg_path,
    )
    .unwrap();
    let (set, outcome) = frames::run(&config2, &ws, "reference", false, &mut |_, _| {}).unwrap();
    assert_eq!(outcome, Outcome::Computed);
    assert_eq!(set.frames.len(), 20);
    assert_eq!((set.width, set.height), (80, 60));
    // The camera follows the scaling.
    assert_eq!(set.camera.params, vec![75.0, 75.0, 40.0, 30.0]);
    let png = image::image_dimensions(ws.frames_dir("reference").join("000000.png")).unwrap();
    assert_eq!(png, (80, 60));
}

/// Each extracted frame carries the time the video shows it: in a video whose frame k is
/// grey level 4k, a frame stamped t is grey 4 · (t · 30).
#[test]
fn a_frame_is_stamped_with_the_time_the_video_shows_it() {
    let dir = common::scratch("frames_source_time");
    let status = std::process::Command::new("ffmpeg")
        .args(["-nostdin", "-loglevel", "error", "-y", "-f", "lavfi", "-i"])
        .arg("color=c=black:s=160x120:r=30:d=2,format=gray,geq=lum='4*N'")
        .args(["-c:v", "libx264", "-qp", "0", "-pix_fmt", "yuv444p"])
        .arg(dir.join("ref.mp4"))
        .status()
        .expect("ffmpeg runs");
    assert!(status.success());
    for (fps, n) in [(10.0, 20), (7.0, 14), (30.0, 60), (60.0, 60)] {
        let cfg_path = write_config(&dir, "ref.mp4", &format!("[video]\nfps = {fps}\n"));
        let config = PhantomConfig::load(&cfg_path).unwrap();
        let ws = Workspace::new(&config.phantom.workspace);
        let (set, _) = frames::run(&config, &ws, "reference", false, &mut |_, _| {}).unwrap();
        // Above the video's rate (60 fps) each of its frames once.
        assert_eq!(set.frames.len(), n, "2 s at {fps} fps");
        let mut last = -1.0;
        for (i, f) in set.frames.iter().enumerate() {
            assert_eq!(f.name, format!("{i:06}.png"));
            let img = image::open(ws.frames_dir("reference").join(&f.name))
                .unwrap()
                .to_luma8();
            let grey = img.get_pixel(80, 60)[0] as f64;
            let shown = (grey / 4.0).round() / 30.0;
            assert!(
                (f.t_s - shown).abs() < 1e-6,
                "{fps} fps: frame {i} stamped {:.4} s shows the video's frame at {shown:.4} s",
                f.t_s
            );
            // And on the requested grid, to within half a slot and one of the video's frames.
            let off = (f.t_s - i as f64 / fps).abs();
            assert!(
                off < 0.5 / fps + 1.0 / 30.0 + 1e-6 || fps > 30.0,
                "{fps}: {i} {off}"
            );
            assert!(f.t_s > last);
            last = f.t_s;
        }
    }
}

#[test]
fn a_truncated_video_is_refused_unless_accepted() {
    let dir = common::scratch("frames_truncated");
    // 4 s whose index is at the front (as recorders that stream write it): cut in half, the
    // file still says 4 s and decodes to its first part without an error from ffmpeg.
    let full = dir.join("full.mp4");
    let status = std::process::Command::new("ffmpeg")
        .args(["-nostdin", "-loglevel", "error", "-y", "-f", "lavfi", "-i"])
        .arg("testsrc=size=160x120:rate=25")
        .args(["-t", "4", "-pix_fmt", "yuv420p", "-c:v", "libx264"])
        .args(["-movflags", "+faststart"])
        .arg(&full)
        .status()
        .unwrap();
    assert!(status.success());
    let bytes = std::fs::read(&full).unwrap();
    std::fs::write(dir.join("ref.mp4"), &bytes[..bytes.len() / 2]).unwrap();
    let cfg = write_config(&dir, "ref.mp4", "[video]\nfps = 10.0\n");
    let (code, _, err) =
        common::raul_run(&["frames", cfg.to_str().unwrap(), "--video", "reference"]);
    println!("{err}");
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("ref.mp4") && err.contains("ends early") && err.contains("4.0 s (40 frames)"),
        "names the file and both numbers: {err}"
    );
    assert!(
        !dir.join("ws/frames/reference/frames.json").exists(),
        "no frames written"
    );
    // The whole file passes; the cut one with the override too.
    std::fs::copy(&full, dir.join("whole.mp4")).unwrap();
    let ok = write_config(&dir, "whole.mp4", "[video]\nfps = 10.0\n");
    let (code, _, err) =
        common::raul_run(&["frames", ok.to_str().unwrap(), "--video", "reference"]);
    assert_eq!(code, 0, "{err}");
    let cfg = write_config(
        &dir,
        "ref.mp4",
        "[video]\nfps = 10.0\naccept_early_end = true\n",
    );
    let (code, _, err) =
        common::raul_run(&["frames", cfg.to_str().unwrap(), "--video", "reference"]);
    assert_eq!(code, 0, "{err}");
    let set = raul::video::FrameSet::load(&dir.join("ws/frames/reference")).unwrap();
    println!("accepted: {} frames of the promised 40", set.frames.len());
    assert!(set.frames.len() < 38, "{} frames", set.frames.len());
}

#[test]
fn image_folder_input_with_auto_fov_mask() {
    let dir = common::scratch("frames_folder");
    let imgs = dir.join("imgs");
    std::fs::create_dir_all(&imgs).unwrap();
    let (cx, cy, r) = (82.0, 58.0, 50.0);
    for i in 0..12u32 {
        let img = image::RgbImage::from_fn(160, 120, |x, y| {
            let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
            if dx * dx + dy * dy <= r * r {
                let v = 60 + ((x * 7 + y * 13 + i * 5) % 150) as u8;
                image::Rgb([v, v / 2, v / 3])
            } else {
                image::Rgb([0, 0, 0])
            }
        });
        img.save(imgs.join(format!("img_{i:03}.png"))).unwrap();
    }
    let p = write_config(&dir, "imgs", "image_fps = 30.0\n[video]\nfps = 10.0\n");
    let text = std::fs::read_to_string(&p).unwrap().replace(
        "fov = { mode = \"none\" }",
        "fov = { mode = \"auto\", margin_px = 2.0 }",
    );
    std::fs::write(&p, text).unwrap();
    let config = PhantomConfig::load(&p).unwrap();
    let ws = Workspace::new(&config.phantom.workspace);
    let (set, _) = frames::run(&config, &ws, "reference", false, &mut |_, _| {}).unwrap();
    assert_eq!(set.frames.len(), 4, "12 images at 30 fps, taken at 10 fps");
    assert!((set.frames[1].t_s - 0.1).abs() < 1e-9);
    let fov = set.fov.expect("a black border gives a mask");
    assert!(
        (fov.cx - cx).abs() < 1.0 && (fov.cy - cy).abs() < 1.0,
        "{fov:?}"
    );
    assert!((fov.radius - (r - 2.0)).abs() < 1.5, "{fov:?}");
    let mask = image::open(ws.fov_mask("reference")).unwrap().to_luma8();
    assert_eq!(mask.get_pixel(82, 58).0[0], 255);
    assert_eq!(mask.get_pixel(2, 2).0[0], 0);
}

#[test]
fn fov_of_a_flattened_disc_and_from_a_mask_file() {
    // A disc flattened at top and bottom by black bands (as many endoscope images are).
    let dir = common::scratch("frames_flat_fov");
    let imgs = dir.join("imgs");
    std::fs::create_dir_all(&imgs).unwrap();
    let (cx, cy, r) = (80.0, 60.0, 55.0);
    let lit = |x: u32, y: u32| {
        let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
        dx * dx + dy * dy <= r * r && (18..102).contains(&y)
    };
    for i in 0..10u32 {
        let img = image::RgbImage::from_fn(160, 120, |x, y| {
            if lit(x, y) {
                let v = 60 + ((x * 7 + y * 13 + i * 5) % 150) as u8;
                image::Rgb([v, v / 2, v / 3])
            } else {
                image::Rgb([0, 0, 0])
            }
        });
        img.save(imgs.join(format!("f{i:02}.png"))).unwrap();
    }
    let p = write_config(&dir, "imgs", "image_fps = 10.0\n");
    let text = std::fs::read_to_string(&p).unwrap().replace(
        "fov = { mode = \"none\" }",
        "fov = { mode = \"auto\", margin_px = 2.0 }",
    );
    std::fs::write(&p, &text).unwrap();
    let (rc, _, err) = common::raul_run(&["frames", p.to_str().unwrap(), "--video", "reference"]);
    assert_eq!(rc, 0, "{err}");
    let set = raul::video::FrameSet::load(&dir.join("ws/frames/reference")).unwrap();
    let info = set.mask.clone().expect("auto mask info");
    let mask = image::open(dir.join("ws/frames/reference/fov_mask.png"))
        .unwrap()
        .to_luma8();
    let (mut kept_black, mut kept, mut lit_n) = (0, 0, 0);
    for (x, y, p) in mask.enumerate_pixels() {
        lit_n += usize::from(lit(x, y));
        if p.0[0] > 0 {
            kept += 1;
            kept_black += usize::from(!lit(x, y));
        }
    }
    println!("auto mask: {info:?}, {kept} kept of {lit_n} lit, {kept_black} black kept");
    assert_eq!(kept_black, 0, "no black pixel in the mask");
    // Measured: 7484 of 8236 (the 2 px margin shaved from both the arcs and the bands; a fit
    // pulled in by the bands' chords kept 6836).
    assert!(kept as f64 > 0.88 * lit_n as f64, "{kept} of {lit_n}");
    assert!(
        info.black_in_circle_pct.unwrap() > 1.0,
        "the black bands inside the circle are reported: {info:?}"
    );

    // The same disc from a mask file, at the native size.
    let m = image::GrayImage::from_fn(160, 120, |x, y| {
        image::Luma([if lit(x, y) { 255 } else { 0 }])
    });
    m.save(dir.join("mask.png")).unwrap();
    let text2 = text.replace(
        "fov = { mode = \"auto\", margin_px = 2.0 }",
        "fov = { mode = \"file\", file = \"mask.png\", margin_px = 0.0 }",
    );
    std::fs::write(&p, &text2).unwrap();
    let (rc, _, err) = common::raul_run(&["frames", p.to_str().unwrap(), "--video", "reference"]);
    assert_eq!(rc, 0, "{err}");
    let got = image::open(dir.join("ws/frames/reference/fov_mask.png"))
        .unwrap()
        .to_luma8();
    assert_eq!(got, m, "margin 0: the file's mask as it is");
    let set = raul::video::FrameSet::load(&dir.join("ws/frames/reference")).unwrap();
    assert_eq!(set.mask.as_ref().map(|m| m.source.as_str()), Some("file"));
    // A mask of another size: exit 2, naming the field.
    image::GrayImage::new(80, 60)
        .save(dir.join("mask.png"))
        .unwrap();
    let (rc, _, err) = common::raul_run(&["frames", p.to_str().unwrap(), "--video", "reference"]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("camera.fov.file") && err.contains("80x60"),
        "{err}"
    );
}

#[test]
fn image_folder_takes_its_frames_only_and_names_their_sources() {
    // A dataset folder: twelve frames named without padding, plus a mask, a preview and notes.
    let dir = common::scratch("frames_dataset");
    let imgs = dir.join("imgs");
    std::fs::create_dir_all(&imgs).unwrap();
    for i in 1..=12u32 {
        let img = image::RgbImage::from_fn(160, 120, |x, y| {
            let v = 40 + ((x * 3 + y * 5 + i * 11) % 180) as u8;
            image::Rgb([v, v, v])
        });
        img.save(imgs.join(format!("frame_{i}.png"))).unwrap();
    }
    image::GrayImage::new(160, 120)
        .save(imgs.join("undistorted_mask.bmp"))
        .unwrap();
    image::RgbImage::new(160, 120)
        .save(imgs.join("preview.jpg"))
        .unwrap();
    std::fs::write(imgs.join("notes.txt"), "recorded 2026-11-02").unwrap();

    // No [video] fps: the folder is taken whole, at its own rate.
    let p = write_config(&dir, "imgs", "image_fps = 30.0\n");
    let (rc, out, err) = common::raul_run(&[
        "--json",
        "frames",
        p.to_str().unwrap(),
        "--video",
        "reference",
    ]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let r = &v["videos"][0];
    assert_eq!(r["frames"], 12, "{r}");
    assert_eq!(r["fps"], 30.0, "{r}");
    assert_eq!(r["source_images"], 12, "{r}");
    let left: Vec<&str> = r["left_out"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap())
        .collect();
    assert_eq!(left, ["notes.txt", "preview.jpg", "undistorted_mask.bmp"]);
    let csv = std::fs::read_to_string(dir.join("ws/frames/reference/timestamps.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], "frame,t_s,source");
    // Natural order: frame_2 before frame_10.
    assert_eq!(lines[2], "000001.png,0.033333,frame_2.png");
    assert_eq!(lines[12], "000011.png,0.366667,frame_12.png");
    let set = raul::video::FrameSet::load(&dir.join("ws/frames/reference")).unwrap();
    assert_eq!(set.frames[9].source.as_deref(), Some("frame_10.png"));

    // A glob picks exactly its files; [video] fps below image_fps says what it dropped.
    let p = write_config(
        &dir,
        "imgs/frame_1*.png",
        "image_fps = 30.0\n[video]\nfps = 10.0\n",
    );
    let (rc, out, err) = common::raul_run(&["frames", p.to_str().unwrap(), "--video", "reference"]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("reference: 2 frames (of 4 images)"), "{out}");
    let csv = std::fs::read_to_string(dir.join("ws/frames/reference/timestamps.csv")).unwrap();
    let sources: Vec<&str> = csv
        .lines()
        .skip(1)
        .map(|l| l.rsplit(',').next().unwrap())
        .collect();
    assert_eq!(
        sources,
        ["frame_1.png", "frame_12.png"],
        "frame_1, 10, 11, 12 at 30 fps taken at 10 fps"
    );

    // A glob that matches nothing: exit 2 naming the field.
    let p = write_config(&dir, "imgs/*.tif", "image_fps = 30.0\n");
    let (rc, _, err) = common::raul_run(&["config", "check", p.to_str().unwrap()]);
    assert_eq!(rc, 2);
    assert!(
        err.contains("reference.video") && err.contains("matches \"*.tif\""),
        "{err}"
    );
}

#[test]
fn cli_exit_codes_and_messages() {
    let dir = common::scratch("cli");
    common::testsrc_video(&dir.join("ref.mp4"), "160x120", 25, 1.0);
    let cfg = write_config(&dir, "ref.mp4", "");
    let cfg_s = cfg.to_str().unwrap();

    let (rc, out, _) = common::raul_run(&["config", "check", cfg_s]);
    assert_eq!(rc, 0);
    assert!(out.contains("valid phantom config"), "{out}");

    let (rc, out, _) = common::raul_run(&["--json", "frames", cfg_s, "--video", "reference"]);
    assert_eq!(rc, 0, "{out}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["videos"][0]["frames"], 10);
    assert_eq!(v["videos"][0]["outcome"], "computed");

    // The baseline is a query's own SfM: "reference" is not one (as for `localize`).
    let (rc, _, err) = common::raul_run(&["baseline", cfg_s, "--query", "reference"]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("no query with id \"reference\""), "{err}");

    // Unknown video id: bad input, exit 2.
    let (rc, _, err) = common::raul_run(&["frames", cfg_s, "--video", "nope"]);
    assert_eq!(rc, 2);
    assert!(err.contains("no video with id \"nope\""), "{err}");

    // Bad config: exit 2, names file and key.
    let bad = dir.join("bad.toml");
    std::fs::write(
        &bad,
        std::fs::read_to_string(&cfg)
            .unwrap()
            .replace("width = 160", "widht = 160"),
    )
    .unwrap();
    let (rc, _, err) = common::raul_run(&["config", "check", bad.to_str().unwrap()]);
    assert_eq!(rc, 2);
    assert!(
        err.contains("bad.toml") && err.contains("camera") && err.contains("widht"),
        "{err}"
    );
    let (rc, out, _) = common::raul_run(&["--json", "config", "check", bad.to_str().unwrap()]);
    assert_eq!(rc, 2);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["exit_code"], 2);

    // A corrupt video: one clear error, exit 2, and the frames already extracted survive.
    std::fs::write(dir.join("ref.mp4"), b"this is not a video").unwrap();
    let (rc, _, err) = common::raul_run(&["frames", cfg_s, "--video", "reference", "--force"]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("ref.mp4") && err.contains("not a readable video"),
        "{err}"
    );
    // Not a terminal: the log says what ran (info lines, no colour codes), then one error.
    assert!(
        !err.contains('\x1b'),
        "no ANSI codes when not a terminal: {err:?}"
    );
    assert!(
        err.contains("INFO") && err.contains("extracting frames"),
        "{err}"
    );
    let not_log: Vec<&str> = err.lines().filter(|l| !l.contains(" INFO ")).collect();
    assert_eq!(not_log.len(), 1, "one error line: {err}");
    assert!(not_log[0].starts_with("error: "), "{err}");
    let kept = std::fs::read_dir(dir.join("ws/frames/reference"))
        .unwrap()
        .count();
    assert!(kept >= 10, "earlier frames are kept");

    // A camera that is not the video's size is caught before any extraction.
    common::testsrc_video(&dir.join("ref.mp4"), "160x120", 25, 1.0);
    let wrong = dir.join("wrong_size.toml");
    std::fs::write(
        &wrong,
        std::fs::read_to_string(&cfg)
            .unwrap()
            .replace("width = 160", "width = 320"),
    )
    .unwrap();
    let (rc, _, err) = common::raul_run(&["config", "check", wrong.to_str().unwrap()]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("camera.width") && err.contains("320x120") && err.contains("160x120"),
        "{err}"
    );

    // A missing config file.
    let (rc, _, err) = common::raul_run(&["config", "check", "/nonexistent/x.toml"]);
    assert_eq!(rc, 2);
    assert!(err.contains("/nonexistent/x.toml"), "{err}");
}

#[test]
fn a_locked_workspace_names_the_other_run() {
    let dir = common::scratch("cli_lock");
    common::testsrc_video(&dir.join("ref.mp4"), "160x120", 25, 0.5);
    let cfg = write_config(&dir, "ref.mp4", "");
    let ws = Workspace::new(dir.join("ws"));
    let _held = ws.lock("raul run phantom.toml").unwrap();
    let (rc, _, err) = common::raul_run(&["frames", cfg.to_str().unwrap(), "--video", "reference"]);
    assert_eq!(rc, 1);
    assert!(
        err.contains(&format!("process {}", std::process::id()))
            && err.contains("raul run phantom.toml"),
        "{err}"
    );
}

#[test]
fn doctor_finds_both_tools() {
    let dir = common::scratch("doctor");
    // A reader that goes away (`raul --json doctor | head -c 0`): no panic, success.
    let mut child = common::raul()
        .args(["--json", "doctor"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(o.status.success(), "{:?} {err}", o.status);
    // A bad RAUL_COLMAP is named; a program that is not COLMAP is not "ready".
    for (value, expect) in [
        (
            "/nonexistent/colmap",
            "RAUL_COLMAP=/nonexistent/colmap is not an executable program",
        ),
        ("/bin/true", "could not read COLMAP's version"),
    ] {
        let o = common::raul()
            .env("RAUL_COLMAP", value)
            .arg("doctor")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&o.stdout);
        assert_eq!(o.status.code(), Some(1), "{text}");
        assert!(
            text.contains(expect) && !text.contains("RAUL is ready"),
            "{text}"
        );
    }
    let (rc, out, err) = common::raul_run(&["--json", "doctor"]);
    assert_eq!(rc, 0, "{out}{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let tools = v["tools"].as_array().unwrap();
    assert_eq!(tools.len(), 3);
    assert!(
        tools[0]["version"]
            .as_str()
            .unwrap()
            .starts_with("COLMAP 3.8"),
        "{v}"
    );
    assert!(
        tools[1]["version"]
            .as_str()
            .unwrap()
            .starts_with("ffmpeg version"),
        "{v}"
    );
    // A tool that is not there: reported with the install command, exit 1.
    let out = common::raul()
        .args(["doctor"])
        .current_dir(&dir)
        .env("RAUL_COLMAP", "/nonexistent/colmap")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1));
    assert!(text.contains("apt-get install -y colmap ffmpeg"), "{text}");
}
