//! `raul synth`: a synthetic kidney phantom with full ground truth (DESIGN.md §8, issue 3).
//!
//! One call of [`generate`] writes a complete phantom folder that the other commands run on:
//!
//! ```text
//! DIR/phantom.toml                 the phantom config (src/config.rs schema)
//! DIR/videos/<id>.mp4              reference and query explorations (H.264)
//! DIR/ct/surface.stl, surface.ply  CT surface, mm, closed (marching tetrahedra of the SDF)
//! DIR/ct/segmentation.seg.nrrd     the same anatomy as a Slicer segmentation (LPS voxels)
//! DIR/phantom-segmentation.toml    a config with only that segmentation (no mesh, landmarks)
//! DIR/truth/centerline.json        centerline tree: nodes, segments with radii, total length
//! DIR/truth/<id>_poses.csv         camera-to-CT pose of every video frame
//! DIR/truth/em_truth.json          tracker-to-CT transform, time offset, sensor, dropped frames
//! DIR/truth/appearance.json        per-video skill profile and appearance parameters
//! DIR/truth/README.md              the conventions of these files
//! DIR/em/<id>.csv                  NDI Track CSV export of each query (5-DOF, 40 Hz)
//! DIR/contact_sheet.png            sample frames (with --contact-sheet)
//! DIR/synth_summary.json           what was written, frame counts, seconds per part
//! ```
//!
//! The `bench`, `bench2` and `study` presets write several phantoms, each in
//! `DIR/phantom-NN/` with that layout.
//! Everything is a function of the seed: same seed, same bytes (ffmpeg runs single-threaded
//! with bit-exact flags).

pub mod anatomy;
pub mod em;
mod encode;
pub mod mesh;
pub mod noise;
pub mod path;
pub mod render;
pub mod truth;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::atomic::write_atomic;
use crate::colmap::camera::{Camera, CameraModel};
use crate::error::{io_err, Error, Result};
use anatomy::{Anatomy, AnatomyParams, SdfGrid};
use em::{EmPose, EmSample, EM_RATE_HZ};
use path::{ExplorationStyle, Plan, Skill, SkillGroup, Trajectory};
use render::{Appearance, EpisodeRates, VideoRenderer, WallTexture};

/// Size presets of `raul synth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// About 190 px frames, ~120 reference frames, 2 short queries: seconds (tests).
    Tiny,
    /// One phantom, 288 px, a reference and six 20–30 s queries across the three groups.
    Demo,
    /// Several phantoms, 60 s+ queries at 30 fps across the groups, EM for all.
    Bench,
    /// The skill study (issue #18): several phantoms, many explorations per group (each
    /// enters every calyx or gives up; duration is an outcome), demo-sized frames. Meant for
    /// `--trajectories-only`, with a rendered subset through `--queries`.
    Study,
    /// The second bench (issue #27): explorations filmed with the reference's equipment (only
    /// what differs between two sessions differs), made hard by episodes (turbid bursts,
    /// bubbles, the tip on the wall, glare, darts, rolls, defocus when too close). Frozen and
    /// versioned ([`BENCH2_VERSION`]).
    Bench2,
}

impl Preset {
    pub fn name(self) -> &'static str {
        match self {
            Preset::Tiny => "tiny",
            Preset::Demo => "demo",
            Preset::Bench => "bench",
            Preset::Study => "study",
            Preset::Bench2 => "bench2",
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "tiny" => Ok(Preset::Tiny),
            "demo" => Ok(Preset::Demo),
            "bench" => Ok(Preset::Bench),
            "study" => Ok(Preset::Study),
            "bench2" => Ok(Preset::Bench2),
            _ => Err(format!(
                "unknown preset \"{s}\"; expected tiny, demo, bench, bench2 or study"
            )),
        }
    }
}

#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub preset: Preset,
    pub seed: u64,
    /// Output folder (created; existing files in it are overwritten).
    pub out: PathBuf,
    pub contact_sheet: bool,
    /// Only the first this many phantoms of the preset (the same bytes as without the limit).
    pub phantoms: Option<usize>,
    /// Only the first this many queries of each phantom (the same bytes as without the limit).
    pub queries: Option<usize>,
    /// The appearance gap instead of the preset's (0..=1).
    pub severity: Option<f32>,
    /// Segments of the truth centerline (`truth/centerline.json` ids: a calyx, or an
    /// infundibulum with all its calyces) the reference video leaves out; the queries still
    /// go there. Empty: the reference explores every calyx.
    pub reference_skip: Vec<usize>,
    /// Only the truth (trajectories, calyx visits, centerline, CT mesh): no videos, no EM,
    /// no config. The trajectories are the same as those of the rendered phantom.
    pub trajectories_only: bool,
    /// bench2 only: the episode rates times this instead of the preset's (for calibrating;
    /// the result is then not the frozen preset, and `synth_summary.json` says so).
    pub episode_scale: Option<f64>,
}

/// What one preset renders.
#[derive(Debug, Clone)]
struct Spec {
    phantoms: usize,
    size_px: u32,
    render_fps: f64,
    /// `[video] fps` of the config (frame names count at this rate).
    extract_fps: f64,
    /// Reference speed and turn rate relative to the reference skill profile.
    reference_speed_scale: f64,
    reference_turn_scale: f64,
    /// How each skill group moves in this preset's fixed-length queries (explorations take
    /// theirs from their level, see `explore`).
    query_skill: fn(SkillGroup) -> Skill,
    /// Group and duration range of each query (the range is not used by explorations).
    queries: Vec<(SkillGroup, (f64, f64))>,
    /// Queries are explorations of the whole collecting system (issue #18), their duration
    /// an outcome, each at a proficiency level drawn this far (uniformly) around its group's
    /// (`path::group_level`; pace and style from `Skill::for_exploration_level` and
    /// `ExplorationStyle::at_level`); otherwise walks of a drawn duration.
    explore: Option<f64>,
    /// Queries start this far below the pelvis in the ureter.
    query_start_back_mm: f64,
    /// Appearance gap between reference and queries, 0..1.
    severity: f32,
    anatomy: AnatomyParams,
    grid_h_mm: f64,
    mesh_h_mm: f64,
    /// Queries filmed with the reference's equipment (bench2): their look from
    /// [`Appearance::same_equipment`] instead of `severity`, their difficulty from episodes
    /// at these rates (by proficiency level) times `episode_scale`.
    same_equipment: Option<fn(f64) -> EpisodeRates>,
    episode_scale: f64,
    /// Version of a frozen preset (written to `synth_summary.json`).
    version: Option<&'static str>,
}

/// The frozen bench2 preset. Changing anything it renders means a new name.
pub const BENCH2_VERSION: &str = "bench2-1";

impl Spec {
    fn of(preset: Preset) -> Spec {
        use SkillGroup::*;
        match preset {
            Preset::Tiny => Spec {
                phantoms: 1,
                size_px: 192,
                render_fps: 10.0,
                extract_fps: 10.0,
                reference_speed_scale: 1.6,
                reference_turn_scale: 2.5,
                query_skill: Skill::for_group,
                queries: vec![(Expert, (4.5, 4.5)), (LowPgy, (4.5, 4.5))],
                explore: None,
                query_start_back_mm: 4.0,
                severity: 0.15,
                anatomy: AnatomyParams::small(),
                grid_h_mm: 0.25,
                mesh_h_mm: 0.5,
                same_equipment: None,
                episode_scale: 1.0,
                version: None,
            },
            Preset::Demo => Spec {
                phantoms: 1,
                size_px: 288,
                render_fps: 10.0,
                extract_fps: 10.0,
                reference_speed_scale: 1.2,
                reference_turn_scale: 1.5,
                query_skill: Skill::for_exploration,
                queries: explorations(2),
                explore: Some(EXPLORATION_LEVEL_SPREAD),
                query_start_back_mm: 12.0,
                severity: 0.5,
                anatomy: AnatomyParams::full(),
                grid_h_mm: 0.25,
                mesh_h_mm: 0.4,
                same_equipment: None,
                episode_scale: 1.0,
                version: None,
            },
            Preset::Bench => Spec {
                phantoms: 3,
                size_px: 320,
                render_fps: 30.0,
                extract_fps: 10.0,
                reference_speed_scale: 1.0,
                reference_turn_scale: 1.0,
                query_skill: Skill::for_bench,
                queries: vec![
                    (Expert, (60.0, 80.0)),
                    (HighPgy, (60.0, 80.0)),
                    (LowPgy, (60.0, 80.0)),
                    (Expert, (60.0, 80.0)),
                    (HighPgy, (60.0, 80.0)),
                    (LowPgy, (60.0, 80.0)),
                ],
                explore: None,
                query_start_back_mm: 1e3,
                // Plain SfM should keep 40–70% of a bench query (issue #3; the paper's real
                // expert videos 50.5 ± 14.9%). Measured on phantom 1 (`raul baseline`, largest
                // model, p01 expert / p02 high_pgy / p03 low_pgy): with `Skill::for_bench`
                // 64.0 / 69.5 / 45.4% (mean 59.6%); with its earlier, faster trainees 64.1 /
                // 36.7 / 34.9%; with the small presets' skills 84.9 / 36.7 / 21.1% at 0.825
                // with the turbid bursts, 36.8 / 42.4 / 21.2% at 0.85 before the bursts, p01
                // 85.1% at 0.8 with bursts and 93.7% before. The appearance sets the mean, the
                // skills the spread: the careful expert kept most of its video up to 0.825 and
                // broke up from 0.85, the fastest trainee lost ~80% at either. At this
                // balance the query's appearance limits RAUL more than its motion limits SfM
                // (RAUL 71.1 / 50.7 / 56.1%); p02 at 0.7: SfM 78.6%, RAUL 83.7%.
                severity: 0.825,
                anatomy: AnatomyParams::full(),
                grid_h_mm: 0.25,
                mesh_h_mm: 0.4,
                same_equipment: None,
                episode_scale: 1.0,
                version: None,
            },
            Preset::Study => Spec {
                phantoms: 4,
                queries: explorations(6),
                ..Spec::of(Preset::Demo)
            },
            // Frozen as bench2-1. Between-recording ranges: `render::SAME_EQUIPMENT` (exposure
            // 0.8–1.2, white balance 0.95–1.05, turbidity / backscatter / particles 0.5–2,
            // fluid colour 0.97–1.03, contrast loss 0.8–1.25, specular 0.9–1.1; noise, CRF and
            // optics equal). Episodes: `bench2_rates`, `Appearance::draw_episodes`.
            // Calibrated on plain SfM only (`raul baseline`, largest model, full size), seeds
            // 1–5, phantom 1, queries p01 expert / p02 high PGY / p03 low PGY:
            //   seed 1: 56.0 / 70.0 / 38.1%   seed 2: 85.6 / 27.6 / 37.8%
            //   seed 3: 52.4 / 59.9 / 23.8%   seed 4: 64.4 / 26.4 / 43.6%
            //   seed 5: 60.8 / 59.0 / 26.3%
            // 48.8 ± 18.6% over the 15 (paper 50.5 ± 14.9%); expert 63.8, high 48.6, low 33.9.
            // At 1.7 times these rates: 33.8 ± 21.4% (seeds 1–2); with bench's 2.5–5 s bursts
            // and a third of the rates, seed 1 p01 / p02 100 / 92.5%.
            Preset::Bench2 => Spec {
                phantoms: 3,
                size_px: 288,
                render_fps: 10.0,
                extract_fps: 10.0,
                reference_speed_scale: 1.0,
                reference_turn_scale: 1.0,
                query_skill: Skill::for_exploration,
                queries: explorations(2),
                explore: Some(EXPLORATION_LEVEL_SPREAD),
                query_start_back_mm: 12.0,
                severity: 0.0,
                anatomy: AnatomyParams::full(),
                grid_h_mm: 0.25,
                mesh_h_mm: 0.4,
                same_equipment: Some(bench2_rates),
                episode_scale: 1.0,
                version: Some(BENCH2_VERSION),
            },
        }
    }
}

/// bench2's episode rates at proficiency `level` (expert 0, high PGY 1, low PGY 2; clamped to
/// −0.5..2.5), per minute of video. Trainees stir up more debris and touch the wall more
/// often; glare depends on the light, not the hand. Darts, rolls and motion blur come from
/// the exploring trainees' own skill profile (`Skill::for_exploration_level`, issue #18).
pub fn bench2_rates(level: f64) -> EpisodeRates {
    let l = level.clamp(-0.5, 2.5);
    EpisodeRates {
        turbid_per_min: 1.9 + 0.4 * l,
        bubbles_per_min: 1.0 + 0.3 * l,
        wall_contact_per_min: 1.9 + 0.7 * l,
        glare_per_min: 0.7,
    }
}

/// How far the proficiency of an exploration is drawn around its group's (1 = the distance
/// between two groups): participants of a group differ, and the groups overlap at their edges.
const EXPLORATION_LEVEL_SPREAD: f64 = 0.5;

/// `per_group` explorations of each group, interleaved (expert, high, low, expert, ...).
fn explorations(per_group: usize) -> Vec<(SkillGroup, (f64, f64))> {
    use SkillGroup::*;
    (0..per_group)
        .flat_map(|_| [Expert, HighPgy, LowPgy])
        .map(|g| (g, (0.0, 0.0)))
        .collect()
}

/// Seconds spent per part (summed over phantoms).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Timings {
    pub anatomy_s: f64,
    pub mesh_s: f64,
    pub trajectories_s: f64,
    pub render_s: f64,
    /// Waiting for ffmpeg after the last frame.
    pub encode_wait_s: f64,
    pub truth_s: f64,
    pub contact_sheet_s: f64,
    pub total_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct VideoSummary {
    pub id: String,
    pub group: String,
    pub participant: String,
    /// `None` with `--trajectories-only`.
    pub video: Option<PathBuf>,
    /// Truth pose of every frame the video has (or would have).
    pub poses: PathBuf,
    /// Which calyx was entered when (`truth/<id>_calyces.json`).
    #[serde(default)]
    pub calyces: Option<PathBuf>,
    pub em: Option<PathBuf>,
    pub frames: usize,
    pub fps: f64,
    pub duration_s: f64,
    /// SHA-256 of all raw RGB frames in order (before encoding); `None` when not rendered.
    pub frames_sha256: Option<String>,
    /// Frames rendered with more than one motion-blur sub-frame.
    pub blurred_frames: usize,
    /// Frames more than 90° into a sudden-roll event.
    pub rolled_frames: usize,
    /// Frames in a turbid-irrigation burst at more than half its strength.
    #[serde(default)]
    pub burst_frames: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PhantomSummary {
    pub name: String,
    pub dir: PathBuf,
    /// `None` with `--trajectories-only` (no videos to configure).
    pub config: Option<PathBuf>,
    pub mesh_stl: PathBuf,
    pub mesh_ply: PathBuf,
    pub centerline: PathBuf,
    pub em_truth: PathBuf,
    pub contact_sheet: Option<PathBuf>,
    pub calyces: usize,
    pub centerline_length_mm: f64,
    pub mesh_triangles: usize,
    pub videos: Vec<VideoSummary>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SynthSummary {
    pub preset: Preset,
    /// Version of a frozen preset (bench2: [`BENCH2_VERSION`]; with a suffix when an option
    /// changed what it renders).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset_version: Option<String>,
    /// bench2: the factor on its episode rates that was rendered.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_scale: Option<f64>,
    pub seed: u64,
    /// Only the truth was written (no videos, EM or configs).
    #[serde(default)]
    pub trajectories_only: bool,
    /// The appearance gap between reference and queries that was rendered (0..=1).
    pub severity: f32,
    /// Centerline segments the reference left out (`SynthOptions::reference_skip`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub reference_skip: Vec<usize>,
    pub out: PathBuf,
    pub summary: PathBuf,
    pub phantoms: Vec<PhantomSummary>,
    pub seconds: Timings,
}

/// The anatomy of phantom `index` of a preset and seed (what [`generate`] rendered).
pub fn phantom_anatomy(preset: Preset, seed: u64, index: usize) -> Result<Anatomy> {
    Anatomy::generate(&Spec::of(preset).anatomy, phantom_seed(seed, index))
}

fn phantom_seed(seed: u64, index: usize) -> u64 {
    noise::hash3(seed, 0xA7A7, index as u64)
}

/// The camera written to the config of a preset: OPENCV, square frames, mild barrel
/// distortion, principal point at the image centre. Also returns the field-of-view radius.
pub fn preset_camera(preset: Preset) -> (Camera, f64) {
    let s = Spec::of(preset).size_px;
    let w = f64::from(s);
    let cam = Camera::new(
        CameraModel::Opencv,
        s,
        s,
        vec![
            0.52 * w,
            0.52 * w,
            w / 2.0,
            w / 2.0,
            -0.18,
            0.03,
            0.0005,
            -0.0004,
        ],
    );
    (cam, (0.47 * w).round())
}

fn mkdir(path: &Path) -> Result<()> {
    std::fs::create_dir_all(path).map_err(io_err(path))
}

fn json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut text = serde_json::to_string_pretty(value)
        .map_err(|e| Error::Internal(format!("cannot serialise {}: {e}", path.display())))?;
    text.push('\n');
    write_atomic(path, text.as_bytes())
}

/// Generate the phantom folder(s) of `opts`. `progress(stage, done, total)` is called as work
/// advances.
pub fn generate(opts: &SynthOptions, progress: &dyn Fn(&str, u64, u64)) -> Result<SynthSummary> {
    let t0 = Instant::now();
    let mut spec = Spec::of(opts.preset);
    if let Some(s) = opts.severity {
        spec.severity = s.clamp(0.0, 1.0);
    }
    let mut version = spec.version.map(str::to_string);
    if let Some(k) = opts.episode_scale {
        if spec.same_equipment.is_none() || !(k.is_finite() && k >= 0.0) {
            return Err(Error::input(
                &opts.out,
                format!(
                    "--episodes {k}: expected a factor ≥ 0 for a preset with episodes (bench2), got preset {}",
                    opts.preset
                ),
            ));
        }
        if k != spec.episode_scale {
            version = version.map(|v| format!("{v}+episodes-x{k}"));
        }
        spec.episode_scale = k;
    }
    // A limit is a subset of the preset's videos (the same bytes), never more of them.
    for (flag, asked, has) in [
        ("--queries", opts.queries, spec.queries.len()),
        ("--phantoms", opts.phantoms, spec.phantoms),
    ] {
        if let Some(n) = asked.filter(|&n| n == 0 || n > has) {
            return Err(Error::input(
                &opts.out,
                format!(
                    "{flag} {n}: the {} preset has {has} per {}; expected 1 to {has}",
                    opts.preset,
                    if flag == "--queries" {
                        "phantom"
                    } else {
                        "study"
                    }
                ),
            ));
        }
    }
    mkdir(&opts.out)?;
    let mut timings = Timings::default();
    let mut phantoms = Vec::new();
    for index in 0..spec
        .phantoms
        .min(opts.phantoms.unwrap_or(usize::MAX).max(1))
    {
        let (dir, name) = if spec.phantoms == 1 {
            (
                opts.out.clone(),
                format!("synth-{}-{}", opts.preset, opts.seed),
            )
        } else {
            let n = format!("phantom-{:02}", index + 1);
            (
                opts.out.join(&n),
                format!("synth-{}-{}-{n}", opts.preset, opts.seed),
            )
        };
        let p = generate_phantom(opts, &spec, index, &dir, &name, &mut timings, progress)?;
        phantoms.push(p);
    }
    timings.total_s = t0.elapsed().as_secs_f64();
    let summary_path = opts.out.join("synth_summary.json");
    let summary = SynthSummary {
        preset: opts.preset,
        preset_version: version,
        episode_scale: spec.same_equipment.map(|_| spec.episode_scale),
        trajectories_only: opts.trajectories_only,
        severity: spec.severity,
        reference_skip: opts.reference_skip.clone(),
        seed: opts.seed,
        out: opts.out.clone(),
        summary: summary_path.clone(),
        phantoms,
        seconds: timings,
    };
    json(&summary_path, &summary)?;
    Ok(summary)
}

struct VideoPlan {
    id: String,
    participant: String,
    skill: Skill,
    plan: Plan,
    appearance: Appearance,
    rng: ChaCha8Rng,
}

#[derive(Serialize)]
struct AppearanceRecord<'a> {
    id: &'a str,
    group: &'a str,
    skill: &'a Skill,
    #[serde(skip_serializing_if = "Option::is_none")]
    exploration: Option<&'a ExplorationStyle>,
    appearance: &'a Appearance,
}

#[derive(Serialize)]
struct EmTruth {
    query: String,
    csv: PathBuf,
    port: String,
    rate_hz: f64,
    /// EM time of a row, seconds.
    em_time: String,
    /// EM time = video time + this.
    em_time_offset_s: f64,
    /// Maps tracker coordinates to CT: p_ct = R p_tracker + t.
    ct_from_tracker: RigidRecord,
    tracker_from_ct: RigidRecord,
    /// The sensor's rotation in camera coordinates (the sensor sits at the camera centre).
    camera_from_sensor_wxyz: [f64; 4],
    sensor_axis_in_camera: [f64; 3],
    position_noise_rms_mm: f64,
    angle_noise_rms_deg: f64,
    missing_frames: Vec<u64>,
}

#[derive(Serialize)]
struct RigidRecord {
    rotation_wxyz: [f64; 4],
    translation_mm: [f64; 3],
    /// Row-major 4x4.
    matrix: [[f64; 4]; 4],
}

impl RigidRecord {
    fn of(iso: &Isometry3<f64>) -> Self {
        let q = iso.rotation.quaternion();
        let m = iso.to_homogeneous();
        RigidRecord {
            rotation_wxyz: [q.w, q.i, q.j, q.k],
            translation_mm: [iso.translation.x, iso.translation.y, iso.translation.z],
            matrix: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn generate_phantom(
    opts: &SynthOptions,
    spec: &Spec,
    index: usize,
    dir: &Path,
    name: &str,
    timings: &mut Timings,
    progress: &dyn Fn(&str, u64, u64),
) -> Result<PhantomSummary> {
    let subs: &[&str] = if opts.trajectories_only {
        &["ct", "truth"]
    } else {
        &["videos", "ct", "truth", "em"]
    };
    for sub in subs {
        mkdir(&dir.join(*sub))?;
    }
    let pseed = phantom_seed(opts.seed, index);
    let mut rng = ChaCha8Rng::seed_from_u64(pseed);

    progress("anatomy", 0, 1);
    let t = Instant::now();
    let anatomy = Anatomy::generate(&spec.anatomy, pseed)?;
    check_reference_skip(opts, &anatomy, name)?;
    // Drawn in either mode, so the plans below (and the trajectories) are the same.
    let texture_seed = rng.gen();
    let render_assets = (!opts.trajectories_only).then(|| {
        (
            SdfGrid::build(&anatomy, spec.grid_h_mm),
            WallTexture::new(texture_seed),
        )
    });
    timings.anatomy_s += t.elapsed().as_secs_f64();
    let centerline_path = dir.join("truth/centerline.json");
    json(&centerline_path, &anatomy.centerline)?;

    progress("ct mesh", 0, 1);
    let t = Instant::now();
    let mesh = mesh::ct_surface(&anatomy, spec.mesh_h_mm)?;
    let stl = dir.join("ct/surface.stl");
    let ply = dir.join("ct/surface.ply");
    mesh.write_stl(&stl, mesh::SURFACE_HEADER)?;
    mesh.write_ply_with(&ply, &[mesh::SURFACE_HEADER])?;
    write_segmentation(&anatomy, spec.mesh_h_mm, &dir.join(SEGMENTATION))?;
    timings.mesh_s += t.elapsed().as_secs_f64();

    // Plans: the reference, then the queries.
    let t = Instant::now();
    let mut plans = draw_plans(opts, spec, pseed, &mut rng);
    let mut trajectories = plan_trajectories(&anatomy, spec, pseed, &mut plans);
    // Every plan is drawn before the limit applies, so the kept videos do not change.
    if let Some(n) = opts.queries {
        plans.truncate(n + 1);
        trajectories.truncate(n + 1);
    }
    timings.trajectories_s += t.elapsed().as_secs_f64();

    let t = Instant::now();
    for (vp, traj) in plans.iter().zip(&trajectories) {
        write_calyces(dir, vp, traj, &anatomy)?;
    }
    timings.truth_s += t.elapsed().as_secs_f64();
    let Some((grid, texture)) = render_assets else {
        return trajectories_only_phantom(
            dir,
            name,
            spec,
            &anatomy,
            &plans,
            &trajectories,
            (stl, ply, centerline_path),
            mesh.triangles().len(),
            timings,
        );
    };

    let (camera, fov_radius) = preset_camera(opts.preset);
    let rays = render::camera_rays(&camera, fov_radius);
    let scene = Scene {
        anatomy: &anatomy,
        grid: &grid,
        texture: &texture,
        camera: &camera,
        rays: &rays,
        fov_radius,
    };
    let mut videos = Vec::new();
    let mut samples_for_sheet: Vec<(String, Vec<u8>)> = Vec::new();
    let mut em_truths = Vec::new();
    let mut landmarks = Vec::new();
    for (vi, (vp, traj)) in plans.iter_mut().zip(&trajectories).enumerate() {
        let sheet = opts.contact_sheet.then_some(&mut samples_for_sheet);
        let stage = format!("render {name}/{}", vp.id);
        let mut video =
            scene.render_video(dir, spec, (vi, vp, traj), &stage, sheet, timings, progress)?;
        let t = Instant::now();
        if vi == 0 {
            landmarks = pick_landmarks(traj, video.frames, spec);
        } else {
            let p = dir.join(format!("em/{}.csv", vp.id));
            let truth = write_em(&p, &vp.id, traj, &mut vp.rng)?;
            em_truths.push(truth);
            video.em = Some(p);
        }
        timings.truth_s += t.elapsed().as_secs_f64();
        videos.push(video);
    }

    let em_truth_path = dir.join("truth/em_truth.json");
    json(&em_truth_path, &em_truths)?;
    write_truth_records(dir, &plans)?;
    let config_path = write_configs(
        dir,
        name,
        (&camera, fov_radius),
        spec,
        &landmarks,
        &videos,
        &em_truths,
    )?;

    let contact_sheet = if opts.contact_sheet {
        let t = Instant::now();
        let p = dir.join("contact_sheet.png");
        write_contact_sheet(&p, &samples_for_sheet, camera.width, camera.height)?;
        timings.contact_sheet_s += t.elapsed().as_secs_f64();
        Some(p)
    } else {
        None
    };

    Ok(PhantomSummary {
        name: name.to_string(),
        dir: dir.to_path_buf(),
        config: Some(config_path),
        mesh_stl: stl,
        mesh_ply: ply,
        centerline: centerline_path,
        em_truth: em_truth_path,
        contact_sheet,
        calyces: anatomy.calyx_count(),
        centerline_length_mm: anatomy.centerline.total_length_mm,
        mesh_triangles: mesh.triangles().len(),
        videos,
    })
}

/// `--reference-skip` names calyx or infundibulum segments of this phantom's centerline.
fn check_reference_skip(opts: &SynthOptions, anatomy: &Anatomy, name: &str) -> Result<()> {
    for &seg in &opts.reference_skip {
        let kind = anatomy.centerline.segments.get(seg).map(|s| s.kind);
        if !matches!(
            kind,
            Some(anatomy::SegmentKind::Calyx | anatomy::SegmentKind::Infundibulum)
        ) {
            return Err(Error::input(
                &opts.out,
                format!(
                    "--reference-skip {seg}: expected the id of a calyx or infundibulum segment of {name}'s centerline (truth/centerline.json: {}), found {}",
                    anatomy
                        .centerline
                        .segments
                        .iter()
                        .filter(|s| s.kind != anatomy::SegmentKind::Ureter)
                        .map(|s| format!("{} {:?}", s.id, s.kind).to_lowercase())
                        .collect::<Vec<_>>()
                        .join(", "),
                    kind.map_or("no such segment".to_string(), |k| format!("{k:?}").to_lowercase())
                ),
            ));
        }
    }
    Ok(())
}

/// The seed of query `q`'s bursts (and episodes) on the phantom of seed `pseed`.
fn burst_seed(pseed: u64, q: usize) -> u64 {
    pseed ^ 0xB0B5_0000 ^ ((q as u64 + 1) << 40)
}

/// The videos' plans drawn from the phantom's `rng`, in this order: the reference, then the
/// queries (an exploration's bursts wait for its duration: `plan_trajectories`).
fn draw_plans(
    opts: &SynthOptions,
    spec: &Spec,
    pseed: u64,
    rng: &mut ChaCha8Rng,
) -> Vec<VideoPlan> {
    let mut plans = vec![VideoPlan {
        id: crate::config::REFERENCE_ID.to_string(),
        participant: "REF".into(),
        skill: Skill::for_group(SkillGroup::Reference),
        plan: Plan::Reference {
            speed_scale: spec.reference_speed_scale,
            turn_scale: spec.reference_turn_scale,
            skip: opts.reference_skip.clone(),
        },
        appearance: if spec.same_equipment.is_some() {
            Appearance::same_equipment_reference()
        } else {
            Appearance::draw(rng, 0.0, true)
        },
        rng: ChaCha8Rng::seed_from_u64(rng.gen()),
    }];
    let reference_look = plans[0].appearance.clone();
    for (q, (group, (d0, d1))) in spec.queries.iter().enumerate() {
        let (plan, bursts, skill) = match spec.explore {
            // The bursts need the duration: drawn once the trajectory is made.
            Some(spread) => {
                let level = path::group_level(*group) + spread * rng.gen_range(-1.0..=1.0);
                (
                    Plan::Explore {
                        start_back_mm: spec.query_start_back_mm,
                        style: ExplorationStyle::at_level(level),
                    },
                    Vec::new(),
                    Skill::for_exploration_level(*group, level),
                )
            }
            None => {
                let duration_s = if d1 > d0 {
                    rng.gen_range(*d0..=*d1)
                } else {
                    *d0
                };
                let duration_s = (duration_s * spec.render_fps).round() / spec.render_fps;
                (
                    Plan::Query {
                        duration_s,
                        start_back_mm: spec.query_start_back_mm,
                    },
                    Appearance::draw_bursts(burst_seed(pseed, q), duration_s, spec.severity),
                    (spec.query_skill)(*group),
                )
            }
        };
        plans.push(VideoPlan {
            id: format!("p{:02}", q + 1),
            participant: format!("P{:02}", q + 1),
            skill,
            plan,
            appearance: Appearance {
                bursts,
                ..if spec.same_equipment.is_some() {
                    Appearance::same_equipment(rng, &reference_look)
                } else {
                    Appearance::draw(rng, spec.severity, false)
                }
            },
            rng: ChaCha8Rng::seed_from_u64(rng.gen()),
        });
    }
    plans
}

/// Each plan's trajectory (from the plan's own rng), then the explorations' bursts and
/// episodes, which need its duration.
fn plan_trajectories(
    anatomy: &Anatomy,
    spec: &Spec,
    pseed: u64,
    plans: &mut [VideoPlan],
) -> Vec<Trajectory> {
    let trajectories: Vec<Trajectory> = plans
        .iter_mut()
        .map(|v| path::explore(anatomy, &v.skill, &v.plan, &mut v.rng, 0.45))
        .collect();
    for (q, (vp, traj)) in plans.iter_mut().zip(&trajectories).skip(1).enumerate() {
        if let Plan::Explore { style, .. } = &vp.plan {
            match spec.same_equipment {
                Some(rates) => {
                    let rates = rates(style.level).scaled(spec.episode_scale);
                    let (bursts, episodes) =
                        Appearance::draw_episodes(burst_seed(pseed, q), traj.duration_s, &rates);
                    vp.appearance.bursts = bursts;
                    vp.appearance.episodes = episodes;
                }
                None => {
                    vp.appearance.bursts = Appearance::draw_bursts(
                        burst_seed(pseed, q),
                        traj.duration_s,
                        spec.severity,
                    )
                }
            }
        }
    }
    trajectories
}

/// What every video of a phantom is rendered from.
struct Scene<'a> {
    anatomy: &'a Anatomy,
    grid: &'a SdfGrid,
    texture: &'a WallTexture,
    camera: &'a Camera,
    rays: &'a [Option<Vector3<f32>>],
    fov_radius: f64,
}

impl Scene<'_> {
    /// Video `vi` (0: the reference) rendered and encoded with its truth poses
    /// (`truth/<id>_poses.csv`); samples for the contact sheet into `sheet` when asked for.
    /// The summary's `em` is left for the caller.
    #[allow(clippy::too_many_arguments)]
    fn render_video(
        &self,
        dir: &Path,
        spec: &Spec,
        (vi, vp, traj): (usize, &mut VideoPlan, &Trajectory),
        stage: &str,
        mut sheet: Option<&mut Vec<(String, Vec<u8>)>>,
        timings: &mut Timings,
        progress: &dyn Fn(&str, u64, u64),
    ) -> Result<VideoSummary> {
        let n_frames = (traj.duration_s * spec.render_fps).floor() as usize + 1;
        let video_path = dir.join(format!("videos/{}.mp4", vp.id));
        let poses_path = dir.join(format!("truth/{}_poses.csv", vp.id));
        let t = Instant::now();
        let mut renderer = VideoRenderer::new(
            self.anatomy,
            self.grid,
            self.texture,
            self.camera,
            self.rays,
            self.fov_radius,
            vp.appearance.clone(),
            traj,
            &mut vp.rng,
        );
        let mut enc = encode::Encoder::start(
            &video_path,
            self.camera.width,
            self.camera.height,
            spec.render_fps,
            vp.appearance.crf,
        )?;
        let shutter_s = vp.skill.shutter_s;
        let mut hasher = Sha256::new();
        let mut csv = String::from("frame,t_s,tx,ty,tz,qw,qx,qy,qz\n");
        let sheet_every = if vi == 0 { n_frames / 6 } else { n_frames / 3 }.max(1);
        let mut blurred = 0;
        let mut rolled = 0;
        let mut in_burst = 0;
        for f in 0..n_frames {
            let time = f as f64 / spec.render_fps;
            let rgb = renderer.render_frame(traj, time, shutter_s, f as u64);
            if renderer.blur_samples(traj, time, shutter_s) > 1 {
                blurred += 1;
            }
            if traj.event_roll_at(time).abs() > 90.0 {
                rolled += 1;
            }
            if vp.appearance.burst_at(time) > 0.5 {
                in_burst += 1;
            }
            hasher.update(&rgb);
            enc.push(&rgb)?;
            if let Some(sheet) = sheet.as_deref_mut() {
                if f % sheet_every == sheet_every / 2 {
                    sheet.push((format!("{} t = {time:.1} s", vp.id), rgb));
                }
            }
            pose_row(&mut csv, f, time, traj);
            progress(stage, f as u64 + 1, n_frames as u64);
        }
        timings.render_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        enc.finish()?;
        timings.encode_wait_s += t.elapsed().as_secs_f64();
        write_atomic(&poses_path, csv.as_bytes())?;
        Ok(VideoSummary {
            id: vp.id.clone(),
            group: vp.skill.group.name().to_string(),
            participant: vp.participant.clone(),
            video: Some(video_path),
            poses: poses_path,
            calyces: Some(calyces_path(dir, &vp.id)),
            em: None,
            frames: n_frames,
            fps: spec.render_fps,
            duration_s: traj.duration_s,
            frames_sha256: Some(format!("{:x}", hasher.finalize())),
            blurred_frames: blurred,
            rolled_frames: rolled,
            burst_frames: in_burst,
        })
    }
}

/// `phantom.toml`, and `phantom-segmentation.toml`: the same phantom as a lab would hand it
/// over from 3D Slicer (the segmentation instead of the mesh, and no landmarks). The first's
/// path.
fn write_configs(
    dir: &Path,
    name: &str,
    (camera, fov_radius): (&Camera, f64),
    spec: &Spec,
    landmarks: &[(String, [f64; 3])],
    videos: &[VideoSummary],
    em_truths: &[EmTruth],
) -> Result<PathBuf> {
    let config_path = dir.join("phantom.toml");
    let config = phantom_toml(name, camera, fov_radius, spec, landmarks, videos, em_truths);
    write_atomic(&config_path, config.as_bytes())?;
    let seg_config = phantom_toml(name, camera, fov_radius, spec, &[], videos, em_truths)
        .replace(
            "workspace = \"workspace\"",
            "workspace = \"workspace-segmentation\"",
        )
        .replace(
            "mesh = \"ct/surface.stl\"",
            &format!("segmentation = \"{SEGMENTATION}\"\nsegment = \"collecting system\""),
        );
    write_atomic(
        &dir.join("phantom-segmentation.toml"),
        seg_config.as_bytes(),
    )?;
    Ok(config_path)
}

/// The phantom's collecting system as a 3D Slicer segmentation, relative to its folder.
pub const SEGMENTATION: &str = "ct/segmentation.seg.nrrd";

/// The anatomy as a labelmap (segment "collecting system", value 1) on a grid of `h` mm:
/// a voxel is inside when its centre is (the SDF is negative there). Written in LPS, as
/// Slicer writes segmentations.
fn write_segmentation(anatomy: &anatomy::Anatomy, h: f64, path: &Path) -> Result<()> {
    use rayon::prelude::*;
    let (lo, hi) = anatomy.bounds(2.0 * h + 1.0);
    let size = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / h).ceil() as usize + 1);
    let plane = size[0] * size[1];
    let mut values = vec![0u8; plane * size[2]];
    values
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(z, slab)| {
            for y in 0..size[1] {
                for x in 0..size[0] {
                    let p = lo + Vector3::new(x as f64, y as f64, z as f64) * h;
                    slab[y * size[0] + x] = u8::from(anatomy.sdf(&p) < 0.0);
                }
            }
        });
    crate::geometry::labelmap::write_seg_nrrd(
        path,
        size,
        &nalgebra::Matrix3::from_diagonal_element(h),
        &lo,
        &values,
        &[("collecting system", 1)],
    )
}

/// One row of `truth/<id>_poses.csv`.
fn pose_row(csv: &mut String, f: usize, time: f64, traj: &Trajectory) {
    let (p, q) = traj.at(time);
    let qq = q.quaternion();
    let _ = writeln!(
        csv,
        "{f},{time:.6},{:.6},{:.6},{:.6},{:.9},{:.9},{:.9},{:.9}",
        p.x, p.y, p.z, qq.w, qq.i, qq.j, qq.k
    );
}

fn calyces_path(dir: &Path, id: &str) -> PathBuf {
    dir.join(format!("truth/{id}_calyces.json"))
}

#[derive(Serialize)]
struct CalyxTruth<'a> {
    video: &'a str,
    group: &'a str,
    duration_s: f64,
    /// What the exploration meant and did (explorations only).
    plan: Option<&'a path::WalkLog>,
    #[serde(flatten)]
    visits: path::CalyxVisits,
}

fn write_calyces(dir: &Path, vp: &VideoPlan, traj: &Trajectory, anatomy: &Anatomy) -> Result<()> {
    let record = CalyxTruth {
        video: &vp.id,
        group: vp.skill.group.name(),
        duration_s: traj.duration_s,
        plan: traj.walk.as_ref(),
        visits: path::calyx_visits(&anatomy.centerline, traj),
    };
    json(&calyces_path(dir, &vp.id), &record)
}

fn write_truth_records(dir: &Path, plans: &[VideoPlan]) -> Result<()> {
    let records: Vec<AppearanceRecord> = plans
        .iter()
        .map(|p| AppearanceRecord {
            id: &p.id,
            group: p.skill.group.name(),
            skill: &p.skill,
            exploration: match &p.plan {
                Plan::Explore { style, .. } => Some(style),
                _ => None,
            },
            appearance: &p.appearance,
        })
        .collect();
    json(&dir.join("truth/appearance.json"), &records)?;
    write_atomic(&dir.join("truth/README.md"), TRUTH_README.as_bytes())
}

/// `--trajectories-only`: the truth of every video, without rendering it.
#[allow(clippy::too_many_arguments)]
fn trajectories_only_phantom(
    dir: &Path,
    name: &str,
    spec: &Spec,
    anatomy: &Anatomy,
    plans: &[VideoPlan],
    trajectories: &[Trajectory],
    (mesh_stl, mesh_ply, centerline): (PathBuf, PathBuf, PathBuf),
    mesh_triangles: usize,
    timings: &mut Timings,
) -> Result<PhantomSummary> {
    let t = Instant::now();
    let mut videos = Vec::new();
    for (vp, traj) in plans.iter().zip(trajectories) {
        let n_frames = (traj.duration_s * spec.render_fps).floor() as usize + 1;
        let poses = dir.join(format!("truth/{}_poses.csv", vp.id));
        let mut csv = String::from("frame,t_s,tx,ty,tz,qw,qx,qy,qz\n");
        for f in 0..n_frames {
            pose_row(&mut csv, f, f as f64 / spec.render_fps, traj);
        }
        write_atomic(&poses, csv.as_bytes())?;
        videos.push(VideoSummary {
            id: vp.id.clone(),
            group: vp.skill.group.name().to_string(),
            participant: vp.participant.clone(),
            video: None,
            poses,
            calyces: Some(calyces_path(dir, &vp.id)),
            em: None,
            frames: n_frames,
            fps: spec.render_fps,
            duration_s: traj.duration_s,
            frames_sha256: None,
            blurred_frames: 0,
            rolled_frames: 0,
            burst_frames: 0,
        });
    }
    let em_truth = dir.join("truth/em_truth.json");
    json(&em_truth, &Vec::<EmTruth>::new())?;
    write_truth_records(dir, plans)?;
    timings.truth_s += t.elapsed().as_secs_f64();
    Ok(PhantomSummary {
        name: name.to_string(),
        dir: dir.to_path_buf(),
        config: None,
        mesh_stl,
        mesh_ply,
        centerline,
        em_truth,
        contact_sheet: None,
        calyces: anatomy.calyx_count(),
        centerline_length_mm: anatomy.centerline.total_length_mm,
        mesh_triangles,
        videos,
    })
}

/// Landmarks: reference frames where the scope pauses (calyx cups), spread over the video;
/// only frames that fall on the config's extraction grid.
fn pick_landmarks(traj: &Trajectory, n_frames: usize, spec: &Spec) -> Vec<(String, [f64; 3])> {
    let ratio = (spec.render_fps / spec.extract_fps).round().max(1.0) as usize;
    let speed = |f: usize| {
        let t = f as f64 / spec.render_fps;
        let (a, _) = traj.at(t - 0.1);
        let (b, _) = traj.at(t + 0.1);
        (b - a).norm() / 0.2
    };
    let mut out = Vec::new();
    let k = 5;
    for i in 0..k {
        let centre = n_frames * (2 * i + 1) / (2 * k);
        let lo = centre.saturating_sub(n_frames / (2 * k));
        let hi = (centre + n_frames / (2 * k)).min(n_frames - 1);
        let best = (lo..=hi)
            .filter(|f| f % ratio == 0)
            .min_by(|a, b| speed(*a).total_cmp(&speed(*b)));
        if let Some(f) = best {
            let (p, _) = traj.at(f as f64 / spec.render_fps);
            out.push((format!("{:06}.png", f / ratio), [p.x, p.y, p.z]));
        }
    }
    out.dedup_by(|a, b| a.0 == b.0);
    out
}

fn write_em(path: &Path, id: &str, traj: &Trajectory, rng: &mut ChaCha8Rng) -> Result<EmTruth> {
    // The tracker's field generator sits beside the phantom in its own frame.
    let axis = nalgebra::Unit::new_normalize(Vector3::new(
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
    ));
    let tracker_from_ct = Isometry3::from_parts(
        Translation3::new(
            rng.gen_range(-60.0..60.0),
            rng.gen_range(-60.0..60.0),
            rng.gen_range(-260.0..-140.0),
        ),
        UnitQuaternion::from_axis_angle(&axis, rng.gen_range(0.0..std::f64::consts::PI)),
    );
    let tilt_axis = nalgebra::Unit::new_normalize(Vector3::new(
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
        0.0,
    ));
    let camera_from_sensor =
        UnitQuaternion::from_axis_angle(&tilt_axis, rng.gen_range(2.0f64..6.0).to_radians());
    let offset_s = (rng.gen_range(1.5..4.0f64) * 1000.0).round() / 1000.0;
    let pos_sigma = 0.2 / 3f64.sqrt();
    let ang_sigma = 0.5f64.to_radians() / 2f64.sqrt();
    let n = ((traj.duration_s + offset_s + 1.0) * EM_RATE_HZ).floor() as u64 + 1;
    let burst_start = rng.gen_range(n / 4..3 * n / 4);
    let burst_len = rng.gen_range(3..8);
    let gauss = |rng: &mut ChaCha8Rng| -> f64 {
        // Box-Muller.
        let u1: f64 = rng.gen_range(1e-12..1.0);
        let u2: f64 = rng.gen();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    let mut samples = Vec::with_capacity(n as usize);
    let mut missing = Vec::new();
    for frame in 0..n {
        let t_video = frame as f64 / EM_RATE_HZ - offset_s;
        let dropped =
            rng.gen_bool(0.01) || (frame >= burst_start && frame < burst_start + burst_len);
        let noise_p = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * pos_sigma;
        let noise_r = Vector3::new(gauss(rng), gauss(rng), 0.0) * ang_sigma;
        let err: f64 = rng.gen_range(0.05..0.3);
        if dropped {
            missing.push(frame);
            samples.push(EmSample {
                frame,
                time_s: None,
                pose: None,
                state: "Missing".into(),
            });
            continue;
        }
        let (p, q) = traj.at(t_video);
        let sensor_axis_ct = q * (camera_from_sensor * Vector3::z());
        let axis_tr = tracker_from_ct.rotation * sensor_axis_ct;
        let noisy_axis = UnitQuaternion::from_scaled_axis(
            crate::geometry::pose::rotation_from_axis(&axis_tr) * noise_r,
        ) * axis_tr;
        samples.push(EmSample {
            frame,
            time_s: None,
            pose: Some(EmPose {
                rotation: crate::geometry::pose::rotation_from_axis(&noisy_axis),
                position_mm: (tracker_from_ct * nalgebra::Point3::from(p)).coords + noise_p,
                error: err,
            }),
            state: "OK".into(),
        });
    }
    let port = "Port 0x0A: Aurora 5DOF s/n:3A57C11E".to_string();
    write_atomic(path, em::write_ndi_csv(&port, &samples).as_bytes())?;
    let cs = camera_from_sensor.quaternion();
    let axis_cam = camera_from_sensor * Vector3::z();
    Ok(EmTruth {
        query: id.to_string(),
        csv: PathBuf::from(format!("em/{id}.csv")),
        port,
        rate_hz: EM_RATE_HZ,
        em_time: "Frame / 40 (s); video time = EM time - em_time_offset_s".into(),
        em_time_offset_s: offset_s,
        ct_from_tracker: RigidRecord::of(&tracker_from_ct.inverse()),
        tracker_from_ct: RigidRecord::of(&tracker_from_ct),
        camera_from_sensor_wxyz: [cs.w, cs.i, cs.j, cs.k],
        sensor_axis_in_camera: [axis_cam.x, axis_cam.y, axis_cam.z],
        position_noise_rms_mm: 0.2,
        angle_noise_rms_deg: 0.5,
        missing_frames: missing,
    })
}

fn toml_str(s: &str) -> String {
    format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\""))
}

fn phantom_toml(
    name: &str,
    camera: &Camera,
    fov_radius: f64,
    spec: &Spec,
    landmarks: &[(String, [f64; 3])],
    videos: &[VideoSummary],
    em: &[EmTruth],
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Synthetic kidney phantom written by `raul synth`. Ground truth is in truth/."
    );
    let _ = writeln!(
        s,
        "\n[phantom]\nname = {}\nworkspace = \"workspace\"",
        toml_str(name)
    );
    let params: Vec<String> = camera.params.iter().map(|p| format!("{p}")).collect();
    let (_, _, cx, cy) = camera.pinhole();
    let _ = writeln!(
        s,
        "\n[camera]\nmodel = \"{}\"\nparams = [{}]\nwidth = {}\nheight = {}\ncalibrated = true",
        camera.model.name(),
        params.join(", "),
        camera.width,
        camera.height
    );
    let _ = writeln!(
        s,
        "\n[camera.fov]\nmode = \"circle\"\ncenter = [{cx:?}, {cy:?}]\nradius = {fov_radius:?}"
    );
    let _ = writeln!(s, "\n[reference]\nvideo = \"videos/reference.mp4\"");
    let _ = writeln!(s, "\n[video]\nfps = {:?}", spec.extract_fps);
    let _ = writeln!(s, "\n[ct]\nmesh = \"ct/surface.stl\"");
    for (frame, p) in landmarks {
        let _ = writeln!(
            s,
            "\n[[ct.landmarks]]\nframe = {}\nct_mm = [{:.4}, {:.4}, {:.4}]",
            toml_str(frame),
            p[0],
            p[1],
            p[2]
        );
    }
    for v in videos.iter().skip(1) {
        let _ = writeln!(
            s,
            "\n[[query]]\nid = {}\nvideo = \"videos/{}.mp4\"\nparticipant = {}\ngroup = {}",
            toml_str(&v.id),
            v.id,
            toml_str(&v.participant),
            toml_str(&v.group)
        );
        if let Some(e) = em.iter().find(|e| e.query == v.id) {
            let _ = writeln!(
                s,
                "em = \"em/{}.csv\"\nem_time_offset_s = {:?}",
                v.id, e.em_time_offset_s
            );
        }
    }
    s
}

/// Sample frames in a grid, each labelled under it with its video and time.
fn write_contact_sheet(path: &Path, frames: &[(String, Vec<u8>)], w: u32, h: u32) -> Result<()> {
    let cols = 6u32.min(frames.len().max(1) as u32);
    let rows = (frames.len() as u32).div_ceil(cols).max(1);
    let gap = 4;
    let label_h = 18;
    let sw = cols * (w + gap) + gap;
    let sh = rows * (h + label_h + gap) + gap;
    let mut sheet = image::RgbImage::from_pixel(sw, sh, image::Rgb([40, 40, 40]));
    let mut labels = Vec::new();
    for (i, (label, f)) in frames.iter().enumerate() {
        let (c, r) = (i as u32 % cols, i as u32 / cols);
        let (ox, oy) = (gap + c * (w + gap), gap + r * (h + label_h + gap));
        for y in 0..h {
            for x in 0..w {
                let k = ((y * w + x) * 3) as usize;
                sheet.put_pixel(ox + x, oy + y, image::Rgb([f[k], f[k + 1], f[k + 2]]));
            }
        }
        labels.push((ox as i32 + 2, (oy + h + 2) as i32, label.clone()));
    }
    let (sw, sh) = sheet.dimensions();
    let mut rgb = sheet.into_raw();
    crate::study::figures::draw_labels(&mut rgb, (sw, sh), &labels, 13.0)?;
    let sheet = image::RgbImage::from_raw(sw, sh, rgb)
        .ok_or_else(|| Error::Internal("contact sheet buffer size".into()))?;
    let tmp = crate::atomic::temp_path_for(path);
    sheet
        .save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(Error::write(path))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

const TRUTH_README: &str = "# Ground truth of a synthetic phantom (`raul synth`)

All coordinates are millimetres in the CT frame (the frame of `ct/surface.stl`).

- `<video>_poses.csv`: `frame,t_s,tx,ty,tz,qw,qx,qy,qz`, one row per rendered video frame.
  `frame` is the 0-based index of the frame in the mp4, `t_s = frame / fps`. The pose is
  camera-to-CT: `(tx, ty, tz)` is the camera centre, the unit quaternion `(qw, qx, qy, qz)`
  rotates camera coordinates into CT. Camera axes are COLMAP's: x right, y down, z forward.
- `centerline.json`: the centerline tree rooted at the ureter entrance (node 0). Segments run
  from `from` (proximal) to `to` (distal) as polylines with a radius per point;
  `total_length_mm` is the sum of the segments' `length_mm`. `calyx_tips` are the cup centres.
- `em_truth.json`: per query, the NDI export in `em/<id>.csv` (40 Hz, tracker frame, 5-DOF).
  EM time of a row = `Frame / 40` s, and EM time = video time + `em_time_offset_s`.
  `ct_from_tracker` maps tracker positions into CT. The sensor sits at the camera centre,
  tilted by `camera_from_sensor_wxyz`; its axis in camera coordinates is
  `sensor_axis_in_camera`. Reported rotations are the shortest arc from tracker z to the noisy
  sensor axis (roll is not measured). Noise: 0.2 mm RMS position, 0.5 degrees RMS axis.
  `missing_frames` were written with state `Missing` and values -3.697314E28.
- `<video>_calyces.json`: which calyx the camera was inside when: per calyx (index into
  `centerline.json`'s `calyx_tips`, its segment and tip node) the visits with `enter_s`,
  `exit_s` (video time) and the deepest point; `missed` lists calyces never entered,
  `first_entry_order` the order of first entries, `reentries` the entries after a first. The
  camera is inside a calyx while the nearest centerline point is on that calyx's segment past
  the neck (`rule`). For explorations, `plan` is what the trainee meant and did on the way:
  the planned order, overlooked and abandoned calyces, wrong turns, revisits, re-entries,
  returns to the pelvis, hesitations.
- `appearance.json`: the skill profile (and, for explorations, the exploration style) and
  appearance parameters each video was rendered with.
";
