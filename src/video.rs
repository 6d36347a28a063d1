//! Frames from a video (ffprobe/ffmpeg) or a folder of images: extracted at `video.fps`, each
//! with its presentation timestamp, optionally cropped and scaled, plus the FOV mask.
//!
//! Output folder (`frames/<video-id>/`): `000000.png …`, `timestamps.csv` (`frame,t_s`),
//! `frames.json` (size, camera of the extracted frames, mask) and `fov_mask.png` if masked.

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::atomic::{fresh_temp_dir, replace_dir, write_atomic, write_json_atomic};
use crate::colmap::camera::Camera;
use crate::config::{FovMask, FovMode, VideoOptions, VideoSource};
use crate::error::{io_err, Error, Result};
use crate::process::{run_blocking, Stream, ToolError};
use crate::tools::Tool;

/// What ffprobe says about a video.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VideoInfo {
    pub duration_s: f64,
    pub fps: f64,
    pub width: u32,
    pub height: u32,
    pub codec: String,
    /// Frames in the stream, when the container says.
    pub frame_count: Option<u64>,
}

/// Probe a video file with ffprobe. Missing, unreadable or video-less files are input errors.
pub fn probe(video: &Path) -> Result<VideoInfo> {
    if !video.is_file() {
        return Err(Error::input(video, "video file does not exist"));
    }
    let cmd = Tool::Ffprobe.command()?.args([
        "-v".as_ref(),
        "error".as_ref(),
        "-select_streams".as_ref(),
        "v:0".as_ref(),
        "-show_entries".as_ref(),
        "stream=codec_name,width,height,avg_frame_rate,r_frame_rate,nb_frames,duration:format=duration".as_ref(),
        "-of".as_ref(),
        "json".as_ref(),
        video.as_os_str(),
    ]);
    let mut json = String::new();
    let mut errors = Vec::new();
    let result = run_blocking(&cmd, &mut |stream, line| match stream {
        Stream::Stdout => {
            json.push_str(line);
            json.push('\n');
        }
        Stream::Stderr => errors.push(line.to_string()),
    });
    if let Err(e) = result {
        return Err(match e {
            ToolError::Failed { .. } => Error::input(
                video,
                format!(
                    "not a readable video (ffprobe: {})",
                    errors.last().map(String::as_str).unwrap_or("failed")
                ),
            ),
            other => other.into(),
        });
    }
    parse_probe_json(&json).ok_or_else(|| {
        Error::input(
            video,
            format!(
                "not a readable video: ffprobe found no video stream{}",
                errors.last().map(|e| format!(" ({e})")).unwrap_or_default()
            ),
        )
    })
}

fn parse_probe_json(json: &str) -> Option<VideoInfo> {
    let v: serde_json::Value = serde_json::from_str(json).ok()?;
    let s = v.get("streams")?.as_array()?.first()?;
    let rate = |key: &str| -> Option<f64> {
        let r = s.get(key)?.as_str()?;
        let (n, d) = r.split_once('/').unwrap_or((r, "1"));
        let (n, d): (f64, f64) = (n.parse().ok()?, d.parse().ok()?);
        (d > 0.0 && n > 0.0).then_some(n / d)
    };
    let fps = rate("avg_frame_rate").or_else(|| rate("r_frame_rate"))?;
    let num = |x: Option<&serde_json::Value>| -> Option<f64> { x?.as_str()?.parse().ok() };
    let duration_s = num(s.get("duration"))
        .or_else(|| num(v.get("format").and_then(|f| f.get("duration"))))
        .unwrap_or(0.0);
    Some(VideoInfo {
        duration_s,
        fps,
        width: s.get("width")?.as_u64()? as u32,
        height: s.get("height")?.as_u64()? as u32,
        codec: s
            .get("codec_name")
            .and_then(|c| c.as_str())
            .unwrap_or("")
            .to_string(),
        frame_count: s
            .get("nb_frames")
            .and_then(|n| n.as_str())
            .and_then(|n| n.parse().ok()),
    })
}

/// One extracted frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// File name inside the frames folder, e.g. `000042.png`.
    pub name: String,
    /// Presentation time in the source video (seconds).
    pub t_s: f64,
    /// The image it was read from, for an image folder (file name inside the folder).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
}

/// A circle in extracted-frame pixels (COLMAP convention: pixel centres at +0.5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Circle {
    pub cx: f64,
    pub cy: f64,
    pub radius: f64,
}

/// The extracted frames of one video.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameSet {
    pub video_id: String,
    pub source: PathBuf,
    pub fps: f64,
    pub width: u32,
    pub height: u32,
    /// The camera of the extracted frames (crop and scale applied to the configured one).
    pub camera: Camera,
    /// The field of view kept by the mask, if it is a circle.
    pub fov: Option<Circle>,
    /// How the mask was made, when it is not only `fov`'s circle (auto, file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<MaskInfo>,
    pub frames: Vec<Frame>,
    /// Image folder: how many images it offered (all of them, before `fps` subsampling).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_images: Option<usize>,
    /// Image folder: files that are not frames of this video (another extension or naming
    /// pattern than most of the folder's images, or outside the glob), left out.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub left_out: Vec<String>,
}

/// The mask of an `auto` or `file` field of view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaskInfo {
    /// `auto` or `file`.
    pub source: String,
    /// Share of the frame the mask keeps (%).
    pub kept_pct: f64,
    /// `auto`: share of the fitted circle that is black in every sampled frame (%), left out
    /// of the mask. Large values mean the disc is not round (flattened, notched).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub black_in_circle_pct: Option<f64>,
}

impl FrameSet {
    /// Whether `fov_mask.png` exists for these frames (a circle, an auto or a file mask).
    pub fn has_mask(&self) -> bool {
        self.fov.is_some() || self.mask.is_some()
    }

    pub fn load(dir: &Path) -> Result<FrameSet> {
        let p = dir.join("frames.json");
        let text = fs::read_to_string(&p).map_err(|e| {
            Error::input(
                &p,
                format!("no extracted frames here ({e}); run `raul frames` first"),
            )
        })?;
        let mut set: FrameSet = serde_json::from_str(&text)
            .map_err(|e| Error::input(&p, format!("unreadable frames.json: {e}")))?;
        // Stored relative to the frames folder (older folders: absolute).
        set.source = crate::paths::resolve_from(dir, &set.source);
        Ok(set)
    }

    /// Name of the frame in COLMAP's image list, relative to the frames root: `<id>/<name>`.
    pub fn colmap_name(&self, frame: &Frame) -> String {
        format!("{}/{}", self.video_id, frame.name)
    }
}

/// Everything that decides what `extract_frames` writes.
#[derive(Debug, Clone, Serialize)]
pub struct ExtractRequest<'a> {
    pub video_id: &'a str,
    pub source: &'a VideoSource,
    /// The configured camera (native video resolution).
    pub camera: &'a Camera,
    pub options: &'a VideoOptions,
    pub fov: &'a FovMask,
}

/// Extract the frames of one video into `out_dir` (replaced atomically once complete).
/// `progress(done, total)` is called as frames are written.
pub fn extract_frames(
    req: &ExtractRequest,
    out_dir: &Path,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<FrameSet> {
    let src = &req.source.video;
    let folder = image_folder(src);
    let listing = folder
        .as_ref()
        .map(|(dir, pattern)| list_images(dir, pattern.as_deref()))
        .transpose()?;
    let (native_w, native_h) = native_size(req.source)?;
    if (native_w, native_h) != (req.camera.width, req.camera.height) {
        return Err(Error::input(
            src,
            format!(
                "frames are {native_w}x{native_h} pixels but [camera] says {}x{}; camera.width/height and params must describe the native video",
                req.camera.width, req.camera.height
            ),
        ));
    }
    let crop = req.options.crop.map(|[x, y, w, h]| (x, y, w, h));
    let (cw, ch) = crop
        .map(|(_, _, w, h)| (w, h))
        .unwrap_or((native_w, native_h));
    let (out_w, out_h) = scaled_size(cw, ch, req.options.max_side);
    let camera = req.camera.cropped_and_resized(crop, out_w, out_h);
    let file_mask = match (req.fov.mode, &req.fov.file) {
        (FovMode::File, Some(path)) => Some(read_mask_file(
            path,
            (native_w, native_h),
            crop,
            (out_w, out_h),
        )?),
        _ => None,
    };

    let tmp = fresh_temp_dir(out_dir)?;
    let frames = if let Some(listing) = &listing {
        let rate = req.source.image_fps.unwrap_or(req.options.fps);
        extract_from_folder(
            &listing.images,
            rate,
            req.options.fps,
            crop,
            (out_w, out_h),
            &tmp,
            progress,
        )?
    } else {
        let (frames, info) =
            extract_from_video(src, req.options.fps, crop, (out_w, out_h), &tmp, progress)?;
        if let Err(e) = check_complete(src, &info, frames.len(), req.options) {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
        frames
    };
    if frames.is_empty() {
        let _ = fs::remove_dir_all(&tmp);
        return Err(Error::input(src, "no frames could be extracted"));
    }

    // The field of view: a circle (given or fitted), and the mask COLMAP reads.
    let shrink = |c: Circle| Circle {
        radius: (c.radius - req.fov.margin_px).max(1.0),
        ..c
    };
    let (fov, mask, black_in_circle_pct) = match req.fov.mode {
        FovMode::None => (None, None, None),
        FovMode::File => (None, file_mask.map(|m| erode(&m, req.fov.margin_px)), None),
        FovMode::Circle => {
            let [cx, cy] = req.fov.center.unwrap_or([0.0, 0.0]);
            let (x0, y0) = crop
                .map(|(x, y, _, _)| (f64::from(x), f64::from(y)))
                .unwrap_or((0.0, 0.0));
            let sx = f64::from(out_w) / f64::from(cw);
            let sy = f64::from(out_h) / f64::from(ch);
            let c = shrink(Circle {
                cx: (cx - x0) * sx,
                cy: (cy - y0) * sy,
                radius: req.fov.radius.unwrap_or(0.0) * 0.5 * (sx + sy),
            });
            (Some(c), Some(circle_mask(out_w, out_h, &c)), None)
        }
        FovMode::Auto => match detect_fov(&tmp, &frames)? {
            Some((c, max_img)) => {
                let c = shrink(c);
                let (m, black_pct) = auto_mask(&c, &max_img, req.fov.margin_px, req.video_id);
                (Some(c), Some(m), Some(black_pct))
            }
            None => {
                tracing::info!(
                    video = req.video_id,
                    "no black border found: frames are not masked"
                );
                (None, None, None)
            }
        },
    };
    let mask_info = match (req.fov.mode, &mask) {
        (FovMode::Auto | FovMode::File, Some(m)) => Some(MaskInfo {
            source: if req.fov.mode == FovMode::File {
                "file"
            } else {
                "auto"
            }
            .into(),
            kept_pct: 100.0 * m.pixels().filter(|p| p.0[0] > 0).count() as f64
                / f64::from(out_w * out_h),
            black_in_circle_pct,
        }),
        _ => None,
    };
    if let Some(m) = &mask {
        let p = tmp.join("fov_mask.png");
        m.save(&p).map_err(Error::write(&p))?;
    }

    write_atomic(
        &tmp.join("timestamps.csv"),
        timestamps_csv(&frames, listing.is_some()).as_bytes(),
    )?;
    let set = FrameSet {
        video_id: req.video_id.to_string(),
        source: src.clone(),
        fps: req.options.fps,
        width: out_w,
        height: out_h,
        camera,
        fov,
        mask: mask_info,
        frames,
        source_images: listing.as_ref().map(|l| l.images.len()),
        left_out: listing.map(|l| l.left_out).unwrap_or_default(),
    };
    // The source relative to the frames folder: a phantom folder copied whole holds the same
    // bytes, so what was computed from these frames stays up to date.
    let stored = FrameSet {
        source: crate::paths::relative_to(out_dir, &set.source),
        ..set.clone()
    };
    write_json_atomic(&tmp.join("frames.json"), &stored)?;
    replace_dir(&tmp, out_dir)?;
    Ok(set)
}

/// `timestamps.csv`: every frame's name and time; an image folder's frames also name the
/// image each came from.
fn timestamps_csv(frames: &[Frame], from_images: bool) -> String {
    let mut csv = String::from(if from_images {
        "frame,t_s,source\n"
    } else {
        "frame,t_s\n"
    });
    for f in frames {
        match &f.source {
            Some(source) => csv.push_str(&format!("{},{:.6},{source}\n", f.name, f.t_s)),
            None => csv.push_str(&format!("{},{:.6}\n", f.name, f.t_s)),
        }
    }
    csv
}

/// Size after scaling the longest side down to `max_side` (never up).
pub fn scaled_size(w: u32, h: u32, max_side: Option<u32>) -> (u32, u32) {
    match max_side {
        Some(m) if w.max(h) > m => {
            let s = f64::from(m) / f64::from(w.max(h));
            (
                ((f64::from(w) * s).round() as u32).max(1),
                ((f64::from(h) * s).round() as u32).max(1),
            )
        }
        _ => (w, h),
    }
}

/// A video that decodes to fewer frames than its container's duration promises (more than
/// two missing at the extraction rate) is refused: a truncated or damaged file would give the
/// metrics of part of an exploration. `[video] accept_early_end` takes what decodes.
fn check_complete(
    video: &Path,
    info: &VideoInfo,
    decoded: usize,
    options: &VideoOptions,
) -> Result<()> {
    // Above the video's own rate every frame is taken once.
    let rate = if info.fps > 0.0 {
        options.fps.min(info.fps)
    } else {
        options.fps
    };
    let Some(expected) = expected_frames(info.duration_s, rate) else {
        return Ok(());
    };
    if decoded as u64 + 2 >= expected {
        return Ok(());
    }
    let decoded_s = decoded as f64 / rate;
    if options.accept_early_end {
        tracing::warn!(
            video = %video.display(),
            decoded,
            expected,
            "the video ends early ([video] accept_early_end): using what decodes"
        );
        return Ok(());
    }
    Err(Error::input(
        video,
        format!(
            "the video ends early: {decoded} frames decode at {} fps ({decoded_s:.1} s), but its \
             container says {:.1} s ({expected} frames). A truncated or damaged file? Copy it \
             again from the recorder; to use what decodes, set [video] accept_early_end = true",
            rate, info.duration_s
        ),
    ))
}

/// Frames a video of `duration_s` gives at `fps` (none when the container gives no duration).
fn expected_frames(duration_s: f64, fps: f64) -> Option<u64> {
    (duration_s > 0.0 && fps > 0.0).then(|| (duration_s * fps).round() as u64)
}

fn frame_name(i: usize) -> String {
    format!("{i:06}.png")
}

fn extract_from_video(
    video: &Path,
    fps: f64,
    crop: Option<(u32, u32, u32, u32)>,
    (out_w, out_h): (u32, u32),
    out: &Path,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<(Vec<Frame>, VideoInfo)> {
    let info = probe(video)?;
    // The first showinfo sees every decoded frame (its presentation time and checksum), the
    // second the frames the fps filter passes on: their checksums say which decoded frame each
    // is, and so the time it shows. (The fps filter stamps its output on its own grid, n / fps,
    // and passes the last frame that rounds to a grid slot: at 30 → 10 fps source frame 3n + 1,
    // 1/30 s later than its stamp.)
    let mut filters = vec![
        "showinfo".to_string(),
        format!("fps={fps}"),
        "showinfo".to_string(),
    ];
    if let Some((x, y, w, h)) = crop {
        filters.push(format!("crop={w}:{h}:{x}:{y}"));
    }
    let (cw, ch) = crop
        .map(|(_, _, w, h)| (w, h))
        .unwrap_or((info.width, info.height));
    if (out_w, out_h) != (cw, ch) {
        filters.push(format!("scale={out_w}:{out_h}:flags=area"));
    }
    let pattern = out.join("%06d.png");
    let cmd = Tool::Ffmpeg.command()?.args([
        "-nostdin".as_ref(),
        "-hide_banner".as_ref(),
        "-loglevel".as_ref(),
        "info".as_ref(),
        "-i".as_ref(),
        video.as_os_str(),
        "-vf".as_ref(),
        filters.join(",").as_ref(),
        "-fps_mode".as_ref(),
        "passthrough".as_ref(),
        "-start_number".as_ref(),
        "0".as_ref(),
        pattern.as_os_str(),
    ]);
    let expected = expected_frames(info.duration_s, fps).unwrap_or(1).max(1);
    let mut decoded: Vec<(f64, String)> = Vec::new();
    let mut passed: Vec<String> = Vec::new();
    // The decoded frames' time base: their time is pts × it (showinfo's pts_time has six
    // significant digits, a millisecond after 100 s).
    let mut time_base: Option<(i64, i64)> = None;
    run_blocking(&cmd, &mut |stream, line| {
        if stream == Stream::Stderr {
            match parse_showinfo(line) {
                Some(ShowInfo::Frame {
                    filter: 0,
                    pts,
                    pts_time,
                    checksum,
                }) => {
                    let t = match time_base {
                        Some((n, d)) => pts as f64 * n as f64 / d as f64,
                        None => pts_time,
                    };
                    decoded.push((t, checksum));
                }
                Some(ShowInfo::Frame {
                    filter: 2,
                    checksum,
                    ..
                }) => {
                    passed.push(checksum);
                    progress(passed.len() as u64, expected.max(passed.len() as u64));
                }
                Some(ShowInfo::TimeBase {
                    filter: 0,
                    num,
                    den,
                }) => time_base = Some((num, den)),
                _ => tracing::trace!(target: "ffmpeg", "{line}"),
            }
        }
    })?;
    let Some(sources) = source_frames(&decoded, &passed) else {
        return Err(Error::artifact(
            out,
            "ffmpeg passed on a frame that is none of the decoded ones (showinfo checksums)",
        ));
    };
    // A frame passed on twice (fps above the video's rate) is kept once; names stay
    // consecutive.
    let mut frames: Vec<Frame> = Vec::with_capacity(sources.len());
    let mut last: Option<usize> = None;
    for (i, &src) in sources.iter().enumerate() {
        let written = out.join(frame_name(i));
        if !written.is_file() {
            return Err(Error::artifact(
                written,
                "ffmpeg reported this frame but did not write it",
            ));
        }
        if last == Some(src) {
            std::fs::remove_file(&written).map_err(io_err(&written))?;
            continue;
        }
        last = Some(src);
        let name = frame_name(frames.len());
        if name != frame_name(i) {
            let to = out.join(&name);
            std::fs::rename(&written, &to).map_err(io_err(&written))?;
        }
        frames.push(Frame {
            name,
            t_s: decoded[src].0,
            source: None,
        });
    }
    Ok((frames, info))
}

/// For every frame the fps filter passed on (by checksum, in order), the decoded frame it is:
/// the first one with that checksum at or after the previous frame's (identical pixels are
/// the same picture). `None` when one has none.
fn source_frames(decoded: &[(f64, String)], passed: &[String]) -> Option<Vec<usize>> {
    let mut from = 0;
    passed
        .iter()
        .map(|c| {
            let i = from + decoded[from..].iter().position(|(_, d)| d == c)?;
            from = i;
            Some(i)
        })
        .collect()
}

/// What a showinfo filter (`Parsed_showinfo_K`, K its index in the chain) says.
#[derive(Debug, Clone, PartialEq)]
enum ShowInfo {
    /// A frame: its presentation timestamp (in the time base), that as seconds (six
    /// significant digits), and its checksum.
    Frame {
        filter: usize,
        pts: i64,
        pts_time: f64,
        checksum: String,
    },
    /// `config in time_base: num/den`.
    TimeBase { filter: usize, num: i64, den: i64 },
}

fn parse_showinfo(line: &str) -> Option<ShowInfo> {
    const TAG: &str = "[Parsed_showinfo_";
    let rest = &line[line.find(TAG)? + TAG.len()..];
    let filter = rest[..rest.find(' ')?].parse().ok()?;
    let field = |key: &str| -> Option<&str> {
        let at = line.find(key)? + key.len();
        line[at..].split_whitespace().next()
    };
    if let Some(tb) = field("config in time_base:") {
        let (num, den) = tb.trim_end_matches(',').split_once('/')?;
        let (num, den) = (num.parse().ok()?, den.parse().ok()?);
        return (num > 0 && den > 0).then_some(ShowInfo::TimeBase { filter, num, den });
    }
    if !line.contains(" n:") {
        return None;
    }
    Some(ShowInfo::Frame {
        filter,
        pts: field(" pts:")?.parse().ok()?,
        pts_time: parse_showinfo_pts_time(line)?,
        checksum: field(" checksum:")?.to_string(),
    })
}

/// `pts_time:1.2` from an ffmpeg showinfo line.
fn parse_showinfo_pts_time(line: &str) -> Option<f64> {
    if !line.contains("showinfo") || !line.contains(" n:") {
        return None;
    }
    let rest = &line[line.find("pts_time:")? + "pts_time:".len()..];
    rest.split_whitespace().next()?.parse().ok()
}

/// The native frame size of a video file (ffprobe) or image folder (its first image).
pub fn native_size(source: &VideoSource) -> Result<(u32, u32)> {
    match image_folder(&source.video) {
        Some((dir, pattern)) => {
            let first = &list_images(&dir, pattern.as_deref())?.images[0];
            image::image_dimensions(first)
                .map_err(|e| Error::input(first, format!("not a readable image: {e}")))
        }
        None => probe(&source.video).map(|i| (i.width, i.height)),
    }
}

/// A folder of images, or a glob inside one (`frames/*.jpg`): the folder and the pattern.
pub fn image_folder(src: &Path) -> Option<(PathBuf, Option<String>)> {
    if src.is_dir() {
        return Some((src.to_path_buf(), None));
    }
    let name = src.file_name()?.to_str()?;
    let parent = src.parent()?;
    (name.contains(['*', '?']) && parent.is_dir())
        .then(|| (parent.to_path_buf(), Some(name.to_string())))
}

/// The images of a folder source, in natural order (`img_2` before `img_10`).
#[derive(Debug, Clone, PartialEq)]
pub struct ImageListing {
    pub images: Vec<PathBuf>,
    /// File names of the folder that are not taken (see [`FrameSet::left_out`]).
    pub left_out: Vec<String>,
}

const IMAGE_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "bmp", "tif", "tiff"];

/// The frames of an image folder. With a glob, the images it matches. Without one, the
/// images that share the folder's dominant extension and naming pattern (digit runs count
/// as one: `frame_0001.png` and `frame_0420.png` share `frame_#.png`): a dataset folder's
/// `mask.bmp` or `preview.jpg` is not a frame.
pub fn list_images(dir: &Path, pattern: Option<&str>) -> Result<ImageListing> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .map_err(io_err(dir))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .collect();
    names.sort_by(|a, b| natural_cmp(a, b));
    let is_image = |n: &str| {
        Path::new(n)
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
    };
    let taken: Vec<String> = match pattern {
        Some(p) => names
            .iter()
            .filter(|n| wildcard_match(p, n) && is_image(n))
            .cloned()
            .collect(),
        None => {
            let mut counts: Vec<(String, usize)> = Vec::new();
            for n in names.iter().filter(|n| is_image(n)) {
                let key = name_pattern(n);
                match counts.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, c)) => *c += 1,
                    None => counts.push((key, 1)),
                }
            }
            // The most frequent pattern; on a tie, the first in name order.
            let best = counts
                .iter()
                .enumerate()
                .max_by_key(|(i, (_, c))| (*c, std::cmp::Reverse(*i)))
                .map(|(_, (k, _))| k.clone());
            names
                .iter()
                .filter(|n| is_image(n) && Some(name_pattern(n)) == best)
                .cloned()
                .collect()
        }
    };
    if taken.is_empty() {
        return Err(Error::input(
            dir,
            match pattern {
                Some(p) => format!("no image (png, jpg, bmp, tif) in this folder matches \"{p}\""),
                None => "folder has no images (png, jpg, bmp, tif)".to_string(),
            },
        ));
    }
    let left_out = names
        .iter()
        .filter(|n| !taken.contains(n))
        .cloned()
        .collect();
    Ok(ImageListing {
        images: taken.iter().map(|n| dir.join(n)).collect(),
        left_out,
    })
}

/// A file name with every run of digits as `#` and the extension in lower case.
fn name_pattern(name: &str) -> String {
    let (stem, ext) = match name.rsplit_once('.') {
        Some((s, e)) => (s, e.to_ascii_lowercase()),
        None => (name, String::new()),
    };
    let mut out = String::new();
    for c in stem.chars() {
        if c.is_ascii_digit() {
            if !out.ends_with('#') {
                out.push('#');
            }
        } else {
            out.push(c);
        }
    }
    format!("{out}.{ext}")
}

/// `*` any run of characters, `?` one character; everything else literally.
fn wildcard_match(pattern: &str, name: &str) -> bool {
    let (p, n): (Vec<char>, Vec<char>) = (pattern.chars().collect(), name.chars().collect());
    let (mut pi, mut ni) = (0, 0);
    let mut star: Option<(usize, usize)> = None;
    while ni < n.len() {
        if pi < p.len() && (p[pi] == '?' || p[pi] == n[ni]) {
            pi += 1;
            ni += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some((pi, ni));
            pi += 1;
        } else if let Some((sp, sn)) = star {
            pi = sp + 1;
            ni = sn + 1;
            star = Some((sp, sn + 1));
        } else {
            return false;
        }
    }
    p[pi..].iter().all(|&c| c == '*')
}

/// Names compared with their digit runs as numbers: `img_2.png` < `img_10.png`.
fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    let (mut a, mut b) = (a, b);
    loop {
        match (a.chars().next(), b.chars().next()) {
            (None, None) => return std::cmp::Ordering::Equal,
            (None, _) => return std::cmp::Ordering::Less,
            (_, None) => return std::cmp::Ordering::Greater,
            (Some(x), Some(y)) if x.is_ascii_digit() && y.is_ascii_digit() => {
                let da = a.find(|c: char| !c.is_ascii_digit()).unwrap_or(a.len());
                let db = b.find(|c: char| !c.is_ascii_digit()).unwrap_or(b.len());
                let (na, nb) = (
                    a[..da].trim_start_matches('0'),
                    b[..db].trim_start_matches('0'),
                );
                let ord = na
                    .len()
                    .cmp(&nb.len())
                    .then_with(|| na.cmp(nb))
                    .then(da.cmp(&db));
                if ord != std::cmp::Ordering::Equal {
                    return ord;
                }
                (a, b) = (&a[da..], &b[db..]);
            }
            (Some(x), Some(y)) => {
                if x != y {
                    return x.cmp(&y);
                }
                (a, b) = (&a[x.len_utf8()..], &b[y.len_utf8()..]);
            }
        }
    }
}

fn extract_from_folder(
    files: &[PathBuf],
    image_fps: f64,
    fps: f64,
    crop: Option<(u32, u32, u32, u32)>,
    (out_w, out_h): (u32, u32),
    out: &Path,
    progress: &mut (dyn FnMut(u64, u64) + Send),
) -> Result<Vec<Frame>> {
    let picks = subsample_indices(files.len(), image_fps, fps);
    let mut frames = Vec::with_capacity(picks.len());
    for (k, &i) in picks.iter().enumerate() {
        let path = &files[i];
        let mut img = image::open(path)
            .map_err(|e| Error::input(path, format!("not a readable image: {e}")))?
            .to_rgb8();
        if let Some((x, y, w, h)) = crop {
            img = image::imageops::crop_imm(&img, x, y, w, h).to_image();
        }
        if img.dimensions() != (out_w, out_h) {
            img =
                image::imageops::resize(&img, out_w, out_h, image::imageops::FilterType::Triangle);
        }
        let name = frame_name(k);
        let p = out.join(&name);
        img.save(&p).map_err(Error::write(&p))?;
        frames.push(Frame {
            name,
            t_s: i as f64 / image_fps,
            source: path
                .file_name()
                .and_then(|n| n.to_str())
                .map(str::to_string),
        });
        progress(k as u64 + 1, picks.len() as u64);
    }
    Ok(frames)
}

/// Indices of `n` images recorded at `image_fps` nearest to a `fps` grid from t = 0.
pub fn subsample_indices(n: usize, image_fps: f64, fps: f64) -> Vec<usize> {
    if fps >= image_fps {
        return (0..n).collect();
    }
    let mut picks = Vec::new();
    let mut k = 0u64;
    loop {
        let i = (k as f64 * image_fps / fps).round() as usize;
        if i >= n {
            break;
        }
        if picks.last() != Some(&i) {
            picks.push(i);
        }
        k += 1;
    }
    picks
}

/// Find the circular field of view from the black border: the brightest value each pixel
/// takes over a sample of frames, thresholded, and a least-squares circle through the edge
/// of the lit region. `None` if there is no border.
/// `camera.fov.file` at the native size, cropped and scaled like the frames, as 0 / 255.
fn read_mask_file(
    path: &Path,
    native: (u32, u32),
    crop: Option<(u32, u32, u32, u32)>,
    (out_w, out_h): (u32, u32),
) -> Result<image::GrayImage> {
    let m = image::open(path)
        .map_err(|e| Error::input(path, format!("camera.fov.file: not a readable image: {e}")))?
        .to_luma8();
    if m.dimensions() != native {
        return Err(Error::input(
            path,
            format!(
                "camera.fov.file: the mask is {}x{} pixels, the video {}x{}; expected the native video size",
                m.width(),
                m.height(),
                native.0,
                native.1
            ),
        ));
    }
    let m = match crop {
        Some((x, y, w, h)) => image::imageops::crop_imm(&m, x, y, w, h).to_image(),
        None => m,
    };
    let m = image::imageops::resize(&m, out_w, out_h, image::imageops::FilterType::Nearest);
    Ok(image::GrayImage::from_fn(out_w, out_h, |x, y| {
        image::Luma([if m.get_pixel(x, y).0[0] > 127 { 255 } else { 0 }])
    }))
}

/// The `auto` mask: the fitted circle `c` (already inside the margin), less every pixel that
/// is dark in `max_img` (the brightest value over the sampled frames) and the margin around
/// those. Also the share of the circle that was dark (%).
fn auto_mask(
    c: &Circle,
    max_img: &image::GrayImage,
    margin_px: f64,
    video_id: &str,
) -> (image::GrayImage, f64) {
    let (w, h) = max_img.dimensions();
    let circle = circle_mask(w, h, c);
    let dark = |x: u32, y: u32| max_img.get_pixel(x, y).0[0] <= FOV_THRESHOLD;
    let inside = circle.pixels().filter(|p| p.0[0] > 0).count();
    let black = circle
        .enumerate_pixels()
        .filter(|(x, y, p)| p.0[0] > 0 && dark(*x, *y))
        .count();
    let black_pct = 100.0 * black as f64 / inside.max(1) as f64;
    if black == 0 {
        return (circle, black_pct);
    }
    if black_pct > 1.0 {
        tracing::warn!(
            video = video_id,
            "the fitted FOV circle takes in {black} black pixels ({black_pct:.1}% of it): the disc is not round; the mask leaves them out"
        );
    }
    let lit =
        image::GrayImage::from_fn(w, h, |x, y| image::Luma([if dark(x, y) { 0 } else { 255 }]));
    let lit = erode(&lit, margin_px);
    let mask = image::GrayImage::from_fn(w, h, |x, y| {
        image::Luma([circle.get_pixel(x, y).0[0].min(lit.get_pixel(x, y).0[0])])
    });
    (mask, black_pct)
}

/// Grey level at or below which a pixel of the brightest-over-frames image is border.
const FOV_THRESHOLD: u8 = 24;

/// `mask` with every kept pixel within `radius` px of a dropped one (or of the frame's edge
/// where the mask touches it) dropped too.
fn erode(mask: &image::GrayImage, radius: f64) -> image::GrayImage {
    let (w, h) = mask.dimensions();
    let r = radius.max(0.0).ceil() as i64;
    let r2 = radius * radius;
    image::GrayImage::from_fn(w, h, |x, y| {
        if mask.get_pixel(x, y).0[0] == 0 {
            return image::Luma([0]);
        }
        for dy in -r..=r {
            for dx in -r..=r {
                if (dx * dx + dy * dy) as f64 > r2 {
                    continue;
                }
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                if mask.get_pixel(nx as u32, ny as u32).0[0] == 0 {
                    return image::Luma([0]);
                }
            }
        }
        image::Luma([255])
    })
}

/// The FOV circle and the brightest-over-frames image it was fitted to.
fn detect_fov(dir: &Path, frames: &[Frame]) -> Result<Option<(Circle, image::GrayImage)>> {
    let step = (frames.len() / 20).max(1);
    let mut max_img: Option<image::GrayImage> = None;
    for f in frames.iter().step_by(step) {
        let p = dir.join(&f.name);
        let img = image::open(&p)
            .map_err(|e| Error::input(&p, format!("unreadable frame: {e}")))?
            .to_luma8();
        match &mut max_img {
            None => max_img = Some(img),
            Some(m) => m
                .pixels_mut()
                .zip(img.pixels())
                .for_each(|(a, b)| a.0[0] = a.0[0].max(b.0[0])),
        }
    }
    Ok(max_img.and_then(|m| fit_fov_circle(&m, FOV_THRESHOLD).map(|c| (c, m))))
}

/// Least-squares (Kåsa) circle through the boundary between lit (> threshold) and dark
/// pixels, ignoring the frame's own edges.
pub fn fit_fov_circle(img: &image::GrayImage, threshold: u8) -> Option<Circle> {
    let (w, h) = img.dimensions();
    let lit = |x: u32, y: u32| img.get_pixel(x, y).0[0] > threshold;
    let lit_count = img.pixels().filter(|p| p.0[0] > threshold).count();
    let total = (w * h) as usize;
    if lit_count == 0 || lit_count * 100 > total * 99 {
        return None;
    }
    let mut points = Vec::new();
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            if !lit(x, y) {
                continue;
            }
            if lit(x - 1, y) && lit(x + 1, y) && lit(x, y - 1) && lit(x, y + 1) {
                continue;
            }
            points.push((f64::from(x) + 0.5, f64::from(y) + 0.5));
        }
    }
    let mut c = kasa_circle(&points)?;
    // A disc flattened by black bands (or notched) has border points on chords, inside the
    // circle: drop those well inside and fit again, until only the arcs are left.
    for _ in 0..5 {
        let kept: Vec<(f64, f64)> = points
            .iter()
            .copied()
            .filter(|(x, y)| ((x - c.cx).powi(2) + (y - c.cy).powi(2)).sqrt() > c.radius - 2.0)
            .collect();
        if kept.len() == points.len() || kept.len() < 20 {
            break;
        }
        points = kept;
        c = kasa_circle(&points)?;
    }
    Some(c)
}

/// Least-squares (Kåsa) circle through `points`: normal equations of
/// x² + y² + D x + E y + F = 0. `None` for fewer than 20 points or a degenerate fit.
fn kasa_circle(points: &[(f64, f64)]) -> Option<Circle> {
    if points.len() < 20 {
        return None;
    }
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    for &(px, py) in points {
        let row = nalgebra::Vector3::new(px, py, 1.0);
        a += row * row.transpose();
        b -= row * (px * px + py * py);
    }
    let s = a.lu().solve(&b)?;
    let (cx, cy) = (-s[0] / 2.0, -s[1] / 2.0);
    let r2 = cx * cx + cy * cy - s[2];
    (r2 > 0.0).then(|| Circle {
        cx,
        cy,
        radius: r2.sqrt(),
    })
}

/// 255 inside the circle, 0 outside (COLMAP drops keypoints on 0).
pub fn circle_mask(w: u32, h: u32, c: &Circle) -> image::GrayImage {
    image::GrayImage::from_fn(w, h, |x, y| {
        let (dx, dy) = (f64::from(x) + 0.5 - c.cx, f64::from(y) + 0.5 - c.cy);
        image::Luma([if dx * dx + dy * dy <= c.radius * c.radius {
            255
        } else {
            0
        }])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn showinfo_lines_give_pts_time() {
        let l = "[Parsed_showinfo_1 @ 0x55d] n:   3 pts:      3 pts_time:0.6     duration:      1 duration_time:0.2";
        assert_eq!(parse_showinfo_pts_time(l), Some(0.6));
        assert_eq!(
            parse_showinfo_pts_time("[Parsed_showinfo_1 @ 0x5] config in time_base: 1/5"),
            None
        );
    }

    #[test]
    fn showinfo_lines_give_filter_time_and_checksum() {
        let l = "frame=    1 fps=0.0 q=-0.0 size=N/A time=00:00:00.10 bitrate=N/A speed=23.9x    [Parsed_showinfo_0 @ 0x55bac10ba280] n:   3 pts:   1536 pts_time:0.1     pos:      680 fmt:yuv444p sar:0/1 s:64x64 i:P iskey:0 type:P checksum:9533510E plane_checksum:[3D9E501E C0690078 C0690078] mean:[37 128 128] stdev:[0.0 0.0 0.0]";
        let frame = |filter, pts, pts_time, c: &str| ShowInfo::Frame {
            filter,
            pts,
            pts_time,
            checksum: c.to_string(),
        };
        assert_eq!(parse_showinfo(l), Some(frame(0, 1536, 0.1, "9533510E")));
        let l = "[Parsed_showinfo_2 @ 0x55bac10baa80] n:   1 pts:      1 pts_time:0.1     pos:      704 fmt:yuv444p sar:0/1 s:64x64 i:P iskey:0 type:P checksum:A642B10E plane_checksum:[9A9EB01E C0690078 C0690078]";
        assert_eq!(parse_showinfo(l), Some(frame(2, 1, 0.1, "A642B10E")));
        assert_eq!(
            parse_showinfo(
                "[Parsed_showinfo_0 @ 0x5576f2a91680] config in time_base: 1/15360, frame_rate: 30/1"
            ),
            Some(ShowInfo::TimeBase {
                filter: 0,
                num: 1,
                den: 15360
            })
        );
        assert_eq!(
            parse_showinfo("[Parsed_showinfo_0 @ 0x55] config out time_base: 0/0, frame_rate: 0/0"),
            None
        );
    }

    #[test]
    fn passed_frames_are_found_among_the_decoded_ones() {
        let d: Vec<(f64, String)> = ["a", "b", "c", "d", "a", "e"]
            .iter()
            .enumerate()
            .map(|(i, c)| (i as f64 / 30.0, c.to_string()))
            .collect();
        let p = |cs: &[&str]| cs.iter().map(|c| c.to_string()).collect::<Vec<_>>();
        assert_eq!(source_frames(&d, &p(&["b", "e"])), Some(vec![1, 5]));
        // Later identical pictures are found after the previous one; a repeat is the same one.
        assert_eq!(source_frames(&d, &p(&["c", "a", "a"])), Some(vec![2, 4, 4]));
        assert_eq!(source_frames(&d, &p(&["c", "b"])), None);
    }

    #[test]
    fn expected_frames_of_a_duration() {
        assert_eq!(expected_frames(4.6, 10.0), Some(46));
        assert_eq!(expected_frames(0.0, 10.0), None);
    }

    #[test]
    fn probe_json_parses() {
        let j = r#"{"streams":[{"codec_name":"h264","width":320,"height":240,"r_frame_rate":"25/1","avg_frame_rate":"25/1","duration":"2.000000","nb_frames":"50"}],"format":{"duration":"2.0"}}"#;
        let i = parse_probe_json(j).unwrap();
        assert_eq!(
            (i.width, i.height, i.fps, i.frame_count),
            (320, 240, 25.0, Some(50))
        );
        assert!(parse_probe_json(r#"{"streams":[]}"#).is_none());
    }

    #[test]
    fn scaling_keeps_aspect() {
        assert_eq!(scaled_size(960, 720, Some(480)), (480, 360));
        assert_eq!(scaled_size(320, 240, Some(480)), (320, 240));
        assert_eq!(scaled_size(320, 240, None), (320, 240));
    }

    #[test]
    fn folder_names_patterns_and_order() {
        assert!(wildcard_match("*.jpg", "a.jpg"));
        assert!(wildcard_match("frame_1*.png", "frame_1.png"));
        assert!(wildcard_match("f?_*", "f1_x"));
        assert!(!wildcard_match("*.jpg", "a.jpeg"));
        assert!(!wildcard_match("frame_1*.png", "frame_2.png"));
        assert_eq!(name_pattern("frame_0042.PNG"), "frame_#.png");
        assert_eq!(name_pattern("cam2_000013.jpg"), "cam#_#.jpg");
        let mut names = vec!["img_10.png", "img_2.png", "img_1.png", "img_02b.png"];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            names,
            ["img_1.png", "img_2.png", "img_02b.png", "img_10.png"]
        );
        assert_eq!(natural_cmp("a01", "a1"), std::cmp::Ordering::Greater);
    }

    #[test]
    fn folder_subsampling() {
        assert_eq!(subsample_indices(10, 30.0, 10.0), vec![0, 3, 6, 9]);
        assert_eq!(subsample_indices(4, 10.0, 30.0), vec![0, 1, 2, 3]);
    }

    #[test]
    fn fov_circle_is_found_from_the_border() {
        let truth = Circle {
            cx: 80.3,
            cy: 70.7,
            radius: 55.0,
        };
        let m = circle_mask(160, 150, &truth);
        let c = fit_fov_circle(&m, 24).unwrap();
        assert!(
            (c.cx - truth.cx).abs() < 0.7 && (c.cy - truth.cy).abs() < 0.7,
            "{c:?}"
        );
        assert!((c.radius - truth.radius).abs() < 1.0, "{c:?}");
        // Flattened at top and bottom by black bands: the chords do not pull the circle in.
        let flat = image::GrayImage::from_fn(160, 150, |x, y| {
            let lit = m.get_pixel(x, y).0[0] > 0 && (30..112).contains(&y);
            image::Luma([if lit { 200 } else { 0 }])
        });
        let c = fit_fov_circle(&flat, 24).unwrap();
        assert!(
            (c.cx - truth.cx).abs() < 1.0
                && (c.cy - truth.cy).abs() < 1.0
                && (c.radius - truth.radius).abs() < 1.0,
            "flattened: {c:?}"
        );
        // No border at all: no mask.
        let full = image::GrayImage::from_pixel(50, 50, image::Luma([200]));
        assert!(fit_fov_circle(&full, 24).is_none());
    }
}
