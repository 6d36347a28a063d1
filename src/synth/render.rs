//! Rendering a ureteroscope frame from inside the lumen.
//!
//! Per pixel: the viewing ray through the (distorted) OPENCV camera, sphere tracing on the SDF
//! grid, a solid 3-D wall texture (multi-octave Perlin mottling plus branching vessel-like
//! iso-lines, colours of a pink silicone phantom), a headlight at the camera with 1/r² falloff,
//! Lambert plus specular, irrigation-fluid turbidity and backscatter. Per frame: floating
//! particles (debris, bubbles), automatic gain, white balance, vignetting, the circular field of
//! view, optional defocus, sensor noise; motion blur averages sub-frames over the shutter time.
//! Everything is a pure function of (scene, pose, appearance, frame index): rayon only splits
//! pixels, and the frame's reductions run sequentially, so output bytes are deterministic.

use nalgebra::{Point2, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::anatomy::{Anatomy, SdfGrid};
use super::noise::{gauss, hash3, NoiseTile};
use super::path::Trajectory;
use crate::colmap::camera::Camera;

type V3 = Vector3<f64>;
type V3f = Vector3<f32>;

/// How one video looks: the gap between reference and query videos lives here.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Appearance {
    /// Multiplies the auto-gain target.
    pub exposure: f32,
    pub white_balance: [f32; 3],
    /// Extinction of the irrigation fluid, 1/mm.
    pub turbidity_per_mm: f32,
    /// Strength of the headlight's backscatter veil.
    pub backscatter: f32,
    pub fluid_color: [f32; 3],
    /// Floating particles (debris and bubbles) in the explored volume.
    pub particles: usize,
    /// Up to this fraction of wall contrast is lost in places (a slow 3-D field).
    pub contrast_loss: f32,
    pub specular: f32,
    /// Gaussian defocus, pixels.
    pub defocus_px: f32,
    /// Read noise, digital numbers (0-255).
    pub noise_dn: f32,
    /// x264 constant rate factor of the encoded video.
    pub crf: u32,
    /// Largest number of sub-frames averaged for motion blur.
    pub max_blur_samples: usize,
    /// Stretches of turbid irrigation (queries only; none for the reference).
    pub bursts: Vec<Burst>,
    /// Other episodes that spoil the view for a moment (bench2 queries; issue #27).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub episodes: Vec<Episode>,
    /// The scope's depth of field: the image blurs when the wall in the middle of the view is
    /// nearer than [`NEAR_FOCUS_MM`] (bench2).
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub near_defocus: bool,
}

/// A moment of a query video in which something other than the fluid or the motion spoils the
/// view (bench2, issue #27); turbid bursts are [`Burst`]s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeKind {
    /// A cloud of bubbles released in front of the tip (irrigation, a stone fragment): bright
    /// discs that move on their own and cover the wall.
    Bubbles,
    /// The tip pressed against the wall: a pink, featureless, defocused frame.
    WallContact,
    /// The specular highlights saturate (the light too strong for a wet wall at this angle,
    /// the gain overshooting).
    Glare,
}

/// One episode: its kind, video time span and strength at its middle (0..1); it ramps in and
/// out over [`EPISODE_RAMP_S`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Episode {
    pub kind: EpisodeKind,
    pub start_s: f64,
    pub end_s: f64,
    pub strength: f32,
}

/// How often each episode happens (per minute of query video) and how long it lasts (s).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EpisodeRates {
    pub turbid_per_min: f64,
    pub bubbles_per_min: f64,
    pub wall_contact_per_min: f64,
    pub glare_per_min: f64,
}

impl EpisodeRates {
    /// Every rate times `k`.
    pub fn scaled(self, k: f64) -> EpisodeRates {
        EpisodeRates {
            turbid_per_min: self.turbid_per_min * k,
            bubbles_per_min: self.bubbles_per_min * k,
            wall_contact_per_min: self.wall_contact_per_min * k,
            glare_per_min: self.glare_per_min * k,
        }
    }
}

/// Wall nearer than this (mm, median over the middle of the view) is out of focus.
pub const NEAR_FOCUS_MM: f32 = 2.5;
/// Gaussian sigma (px) of the near blur per unit of `NEAR_FOCUS_MM / depth - 1`, and its cap.
const NEAR_BLUR_PX: f32 = 1.5;
const NEAR_BLUR_MAX_PX: f32 = 4.0;
/// A wall contact at full strength: this much extra blur (px).
const CONTACT_BLUR_PX: f32 = 6.0;
/// Glare at full strength multiplies the specular highlights and the gain target by these.
const GLARE_SPECULAR: f32 = 7.0;
const GLARE_EXPOSURE: f32 = 1.8;
/// Bubbles released by one cloud at full strength.
const CLOUD_BUBBLES: f64 = 150.0;
const EPISODE_RAMP_S: f64 = 0.25;
/// Length ranges (s) of each episode kind. bench2's turbid bursts last until the irrigation
/// clears them (4–12 s, bench's 2.5–5 s), from a haze through which some of the wall
/// shows to 1.6 times as dense as bench's (`TURBID_STRENGTH`, a factor on bench's burst at
/// full strength).
const BUBBLES_S: (f64, f64) = (1.5, 3.0);
const WALL_CONTACT_S: (f64, f64) = (0.8, 2.0);
const GLARE_S: (f64, f64) = (0.5, 1.5);
const TURBID_S: (f64, f64) = (4.0, 12.0);
const TURBID_STRENGTH: (f32, f32) = (0.6, 1.6);

/// A stretch of a query video in which the irrigation turns turbid (a cloud of debris,
/// blood-tinged fluid, a burst of bubbles): the wall fades into a bright veil for a few
/// seconds. On real trainee videos this is where plain SfM breaks a video into several models
/// (a reference-assisted localization picks each piece up again).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Burst {
    pub start_s: f64,
    pub end_s: f64,
    /// 0..1 of the full extra turbidity and veil at the burst's middle.
    pub strength: f32,
}

/// Extra extinction (1/mm) and veil of a burst at full strength.
const BURST_TURBIDITY_PER_MM: f32 = 0.3;
const BURST_BACKSCATTER: f32 = 0.12;
/// Bursts per minute of query video at severity 1 (none at or below severity 0.3).
const BURSTS_PER_MIN: f64 = 3.0;
const BURST_RAMP_S: f64 = 0.6;

impl Appearance {
    /// The reference look (severity 0), and a query drawn at `severity` in [0, 1].
    pub fn draw(rng: &mut ChaCha8Rng, severity: f32, is_reference: bool) -> Appearance {
        let s = severity.clamp(0.0, 1.0);
        let jitter = |rng: &mut ChaCha8Rng, amount: f32| 1.0 + amount * rng.gen_range(-1.0..1.0f32);
        if is_reference {
            return Appearance {
                exposure: 1.0,
                white_balance: [1.0, 1.0, 1.0],
                turbidity_per_mm: 0.004,
                backscatter: 0.01,
                fluid_color: [0.9, 0.8, 0.7],
                particles: 10,
                contrast_loss: 0.1,
                specular: 0.35,
                defocus_px: 0.0,
                noise_dn: 1.2,
                crf: 18,
                max_blur_samples: 2,
                bursts: Vec::new(),
                episodes: Vec::new(),
                near_defocus: false,
            };
        }
        Appearance {
            exposure: jitter(rng, 0.35 * s),
            white_balance: [
                jitter(rng, 0.12 * s),
                jitter(rng, 0.08 * s),
                jitter(rng, 0.15 * s),
            ],
            turbidity_per_mm: 0.004 + s * rng.gen_range(0.02..0.06),
            backscatter: 0.01 + s * rng.gen_range(0.07..0.11),
            fluid_color: [0.9, rng.gen_range(0.7..0.85), rng.gen_range(0.55..0.75)],
            particles: 10 + (s * rng.gen_range(60.0..200.0)) as usize,
            contrast_loss: 0.1 + s * rng.gen_range(0.35..0.5),
            specular: 0.35 * jitter(rng, 0.5 * s),
            defocus_px: s * rng.gen_range(0.3..1.1),
            noise_dn: 1.2 + s * rng.gen_range(1.0..3.0),
            crf: 18 + (s * rng.gen_range(6.0..14.0)) as u32,
            max_blur_samples: 2 + (s * 1.5).floor() as usize,
            bursts: Vec::new(),
            episodes: Vec::new(),
            near_defocus: false,
        }
    }

    /// The reference of a lab that films every recording with the same equipment (bench2):
    /// the small presets' reference look, with the scope's depth of field and a finer
    /// motion-blur simulation (up to 4 sub-frames) that its queries share.
    pub fn same_equipment_reference() -> Appearance {
        Appearance {
            max_blur_samples: SAME_EQUIPMENT_BLUR_SAMPLES,
            near_defocus: true,
            ..Appearance::draw(&mut ChaCha8Rng::seed_from_u64(0), 0.0, true)
        }
    }

    /// A second recording with the same scope, light source, irrigation and recorder as
    /// `reference` (bench2, issue #27): only what changes between two sessions with the same
    /// equipment changes, within [`SAME_EQUIPMENT`]. Sensor noise and encoder settings are the
    /// reference's (same recorder).
    pub fn same_equipment(rng: &mut ChaCha8Rng, reference: &Appearance) -> Appearance {
        let r = &SAME_EQUIPMENT;
        let mut u = |range: (f32, f32)| rng.gen_range(range.0..=range.1);
        let exposure = reference.exposure * u(r.exposure);
        let wb = reference.white_balance;
        let white_balance = [
            wb[0] * u(r.white_balance),
            wb[1] * u(r.white_balance),
            wb[2] * u(r.white_balance),
        ];
        let turbidity_per_mm = reference.turbidity_per_mm * u(r.turbidity);
        let backscatter = reference.backscatter * u(r.backscatter);
        let fluid_color = [
            reference.fluid_color[0],
            reference.fluid_color[1] * u(r.fluid_color),
            reference.fluid_color[2] * u(r.fluid_color),
        ];
        let particles = (reference.particles as f32 * u(r.particles)).round() as usize;
        let contrast_loss = reference.contrast_loss * u(r.contrast_loss);
        let specular = reference.specular * u(r.specular);
        Appearance {
            exposure,
            white_balance,
            turbidity_per_mm,
            backscatter,
            fluid_color,
            particles,
            contrast_loss,
            specular,
            ..reference.clone()
        }
    }

    /// The episodes of a query of `duration_s` at `rates` (bench2), from their own seed:
    /// turbid bursts (returned first) and the others, each kind Poisson-like (the expected
    /// count plus a uniform draw, floored), none overlapping another (1 s apart) or in the
    /// video's first and last 2 s.
    pub fn draw_episodes(
        seed: u64,
        duration_s: f64,
        rates: &EpisodeRates,
    ) -> (Vec<Burst>, Vec<Episode>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let minutes = duration_s / 60.0;
        let kinds = [
            (None, rates.turbid_per_min, TURBID_S, TURBID_STRENGTH),
            (
                Some(EpisodeKind::Bubbles),
                rates.bubbles_per_min,
                BUBBLES_S,
                (0.6, 1.0),
            ),
            (
                Some(EpisodeKind::WallContact),
                rates.wall_contact_per_min,
                WALL_CONTACT_S,
                (0.85, 1.0),
            ),
            (
                Some(EpisodeKind::Glare),
                rates.glare_per_min,
                GLARE_S,
                (0.6, 1.0),
            ),
        ];
        let mut spans: Vec<(f64, f64)> = Vec::new();
        let mut bursts = Vec::new();
        let mut episodes = Vec::new();
        for (kind, per_min, (l0, l1), (s0, s1)) in kinds {
            let count = (per_min * minutes + rng.gen_range(0.0..1.0)).floor() as usize;
            for _ in 0..count {
                for _try in 0..50 {
                    let len = rng.gen_range(l0..l1);
                    if duration_s - 4.0 - len <= 0.0 {
                        break;
                    }
                    let start = rng.gen_range(2.0..duration_s - 2.0 - len);
                    let end = start + len;
                    let strength = rng.gen_range(s0..s1);
                    if spans.iter().all(|&(a, b)| start > b + 1.0 || end < a - 1.0) {
                        spans.push((start, end));
                        match kind {
                            None => bursts.push(Burst {
                                start_s: start,
                                end_s: end,
                                strength,
                            }),
                            Some(kind) => episodes.push(Episode {
                                kind,
                                start_s: start,
                                end_s: end,
                                strength,
                            }),
                        }
                        break;
                    }
                }
            }
        }
        bursts.sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
        episodes.sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
        (bursts, episodes)
    }

    /// Strength (0..1) of the strongest episode of `kind` at video time `t`.
    pub fn episode_at(&self, kind: EpisodeKind, t: f64) -> f32 {
        self.episodes
            .iter()
            .filter(|e| e.kind == kind)
            .map(|e| e.strength * ramp(t, e.start_s, e.end_s, EPISODE_RAMP_S))
            .fold(0.0, f32::max)
    }

    /// Turbid stretches of a query of `duration_s` at `severity`, from their own seed (so the
    /// rest of the video's draws do not move): on average `BURSTS_PER_MIN · (s − 0.3) / 0.7`
    /// a minute, 2.5–5 s each, apart from each other and from the video's first and last 2 s.
    pub fn draw_bursts(seed: u64, duration_s: f64, severity: f32) -> Vec<Burst> {
        let s = f64::from(severity.clamp(0.0, 1.0));
        let expected = BURSTS_PER_MIN * ((s - 0.3) / 0.7).max(0.0) * duration_s / 60.0;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let count = (expected + rng.gen_range(0.0..1.0)).floor() as usize;
        let mut bursts: Vec<Burst> = Vec::new();
        for _ in 0..count {
            for _try in 0..50 {
                let len = rng.gen_range(2.5..5.0);
                if duration_s - 4.0 - len <= 2.0 {
                    break;
                }
                let start = rng.gen_range(2.0..duration_s - 2.0 - len);
                let b = Burst {
                    start_s: start,
                    end_s: start + len,
                    strength: rng.gen_range(0.7..1.0),
                };
                if bursts
                    .iter()
                    .all(|o| b.start_s > o.end_s + 3.0 || b.end_s < o.start_s - 3.0)
                {
                    bursts.push(b);
                    break;
                }
            }
        }
        bursts.sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
        bursts
    }

    /// How turbid the fluid is at video time `t`: 0 (clear) to 1 (a full burst), with
    /// smooth ramps at a burst's ends.
    pub fn burst_at(&self, t: f64) -> f32 {
        self.bursts
            .iter()
            .map(|b| {
                let up = smoothstep(0.0, 1.0, ((t - b.start_s) / BURST_RAMP_S) as f32);
                let down = smoothstep(0.0, 1.0, ((b.end_s - t) / BURST_RAMP_S) as f32);
                b.strength * up.min(down)
            })
            .fold(0.0, f32::max)
    }
}

/// 1 inside `[start, end]`, smooth ramps of `ramp_s` at both ends, 0 outside.
fn ramp(t: f64, start: f64, end: f64, ramp_s: f64) -> f32 {
    let up = smoothstep(0.0, 1.0, ((t - start) / ramp_s) as f32);
    let down = smoothstep(0.0, 1.0, ((end - t) / ramp_s) as f32);
    up.min(down)
}

/// Motion-blur sub-frames of every bench2 video.
const SAME_EQUIPMENT_BLUR_SAMPLES: usize = 4;

/// Ranges of what differs between two recordings made with the same equipment on the same
/// phantom (bench2, issue #27), each a factor on the reference's value drawn uniformly:
///
/// | parameter            | range        | why                                               |
/// |----------------------|--------------|---------------------------------------------------|
/// | exposure (AGC target)| 0.80–1.20    | a different gain setting or light level (±20%)    |
/// | white balance, each  | 0.95–1.05    | re-done white balance (±5%)                       |
/// | turbidity            | 0.5–2        | fresh irrigation: the same order as the reference |
/// | backscatter          | 0.5–2        | follows the turbidity                             |
/// | particles            | 0.5–2        | debris of the same order                          |
/// | fluid colour (g, b)  | 0.97–1.03    | the same saline                                   |
/// | contrast loss        | 0.8–1.25     | the same phantom wall, wetted differently         |
/// | specular             | 0.9–1.1      | the same light guide, slightly aged               |
/// | noise, CRF, defocus  | equal        | the same sensor, recorder and optics              |
///
/// A global light-source factor (ageing, a different lamp power) is removed by the scope's
/// automatic gain except through the exposure target, so it lives in the exposure range.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SameEquipment {
    pub exposure: (f32, f32),
    pub white_balance: (f32, f32),
    pub turbidity: (f32, f32),
    pub backscatter: (f32, f32),
    pub particles: (f32, f32),
    pub fluid_color: (f32, f32),
    pub contrast_loss: (f32, f32),
    pub specular: (f32, f32),
}

/// The table above.
pub const SAME_EQUIPMENT: SameEquipment = SameEquipment {
    exposure: (0.8, 1.2),
    white_balance: (0.95, 1.05),
    turbidity: (0.5, 2.0),
    backscatter: (0.5, 2.0),
    particles: (0.5, 2.0),
    fluid_color: (0.97, 1.03),
    contrast_loss: (0.8, 1.25),
    specular: (0.9, 1.1),
};

/// The wall's solid texture (fixed per phantom) and a per-video contrast field.
pub struct WallTexture {
    mottle: NoiseTile,
    vessels: NoiseTile,
}

#[inline]
fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

impl WallTexture {
    pub fn new(seed: u64) -> Self {
        WallTexture {
            mottle: NoiseTile::new(seed ^ 0x11),
            vessels: NoiseTile::new(seed ^ 0x22),
        }
    }

    /// Albedo at `p` (mm). `footprint` is the pixel's size on the wall (mm): detail finer
    /// than two pixels fades out instead of aliasing.
    #[inline]
    pub fn albedo(&self, p: [f32; 3], footprint: f32, contrast: f32) -> ([f32; 3], f32) {
        let lod = |wavelength: f32| smoothstep(1.5 * footprint, 3.0 * footprint, wavelength);
        // Mottling: four octaves, 2 mm down to 0.25 mm wavelength.
        let mut m = 0.0f32;
        let mut low = 0.0f32;
        let (mut f, mut a) = (0.5f32, 1.0f32);
        for o in 0..4 {
            let w = lod(1.0 / f);
            if w <= 0.0 {
                break;
            }
            let n = self.mottle.noise(p[0] * f, p[1] * f, p[2] * f);
            if o == 0 {
                low = n;
            }
            m += a * w * n;
            f *= 2.0;
            a *= 0.75;
        }
        // Vessels: iso-lines of domain-warped noise; a coarse and two finer layers.
        let w1 = 1.2
            * self
                .vessels
                .noise(p[0] * 0.2 + 5.3, p[1] * 0.2 + 9.1, p[2] * 0.2 + 2.7);
        let wp = [p[0] + w1, p[1] - w1, p[2] + 0.5 * w1];
        let mut v = 0.0f32;
        for (freq, width, strength) in [
            (0.22f32, 0.05f32, 0.9f32),
            (0.6, 0.06, 0.7),
            (1.5, 0.07, 0.5),
        ] {
            let w = lod(0.25 / freq);
            if w <= 0.0 {
                break;
            }
            let n = self
                .vessels
                .noise(wp[0] * freq + freq * 31.0, wp[1] * freq, wp[2] * freq)
                .abs();
            let line = 1.0 - smoothstep(width * 0.4, width, n);
            v = v.max(line * strength * w);
        }
        let m = m * contrast;
        let v = v * contrast;
        // Pink-orange silicone; darker patches are redder.
        let base = [0.78f32, 0.42, 0.36];
        let mut c = [
            base[0] * (1.0 + 0.3 * m),
            base[1] * (1.0 + 0.6 * m),
            base[2] * (1.0 + 0.65 * m),
        ];
        let vessel = [0.42f32, 0.07, 0.08];
        for k in 0..3 {
            c[k] = (c[k] * (1.0 - v) + vessel[k] * v).max(0.0);
        }
        (c, low)
    }
}

/// The fluid between the scope and the wall for one frame.
#[derive(Debug, Clone, Copy)]
struct Fluid {
    turbidity_per_mm: f32,
    backscatter: f32,
    /// Multiplies the appearance's specular strength (glare episodes).
    specular_gain: f32,
}

/// A floating particle in the fluid (CT frame).
#[derive(Debug, Clone)]
struct Particle {
    p0: V3,
    velocity: V3,
    radius_mm: f64,
    bubble: bool,
    /// Video time span in which the particle exists and its strength (bubble clouds);
    /// `None`: the whole video.
    life: Option<(f64, f64, f32)>,
}

/// Per-video render state.
pub struct VideoRenderer<'a> {
    pub anatomy: &'a Anatomy,
    pub grid: &'a SdfGrid,
    pub texture: &'a WallTexture,
    pub camera: &'a Camera,
    pub appearance: Appearance,
    /// Per-pixel ray in camera coordinates; `None` outside the circular field of view.
    rays: &'a [Option<V3f>],
    /// Radius of the field of view, pixels.
    pub fov_radius: f64,
    contrast_field: NoiseTile,
    particles: Vec<Particle>,
    noise_seed: u64,
    gain: Option<f32>,
    /// Vignetting times the field of view's soft edge, per pixel.
    vignette: Vec<f32>,
    tone_lut: Vec<f32>,
}

/// Tone curve (soft shoulder) and display gamma, 0..255, tabulated over [0, TONE_MAX).
const TONE_MAX: f32 = 8.0;
const TONE_STEPS: usize = 4096;

fn tone_table() -> Vec<f32> {
    (0..=TONE_STEPS)
        .map(|i| {
            let v = i as f32 / TONE_STEPS as f32 * TONE_MAX;
            (1.0 - (-1.6 * v).exp()).powf(1.0 / 2.2) * 255.0
        })
        .collect()
}

/// `m * v` as nalgebra computes it (per row, the column terms added left to right), written
/// out so it inlines into the render loop without link-time optimization.
#[inline(always)]
fn mat3_mul(m: &nalgebra::Matrix3<f32>, v: &V3f) -> V3f {
    V3f::new(
        m[(0, 0)] * v.x + m[(0, 1)] * v.y + m[(0, 2)] * v.z,
        m[(1, 0)] * v.x + m[(1, 1)] * v.y + m[(1, 2)] * v.z,
        m[(2, 0)] * v.x + m[(2, 1)] * v.y + m[(2, 2)] * v.z,
    )
}

#[inline]
fn tone_map(lut: &[f32], v: f32) -> f32 {
    let u = (v.max(0.0) / TONE_MAX * TONE_STEPS as f32).min(TONE_STEPS as f32 - 1.0);
    let i = u as usize;
    let f = u - i as f32;
    lut[i] + (lut[i + 1] - lut[i]) * f
}

/// Rays through every pixel centre of `camera` inside the field-of-view circle.
pub fn camera_rays(camera: &Camera, fov_radius: f64) -> Vec<Option<V3f>> {
    let (_, _, cx, cy) = camera.pinhole();
    let (w, h) = (camera.width as usize, camera.height as usize);
    (0..w * h)
        .into_par_iter()
        .map(|i| {
            let px = Point2::new((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            if ((px.x - cx).powi(2) + (px.y - cy).powi(2)).sqrt() > fov_radius + 0.5 {
                return None;
            }
            camera
                .ray(&px)
                .map(|r| V3f::new(r.x as f32, r.y as f32, r.z as f32))
        })
        .collect()
}

/// Rays marched side by side ([`VideoRenderer::march`]).
const PACKET: usize = 8;
/// Rays that reach no wall within this many millimetres are black.
const MAX_T: f32 = 60.0;

struct Sample {
    rgb: [f32; 3],
    depth: f32,
}

impl<'a> VideoRenderer<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        anatomy: &'a Anatomy,
        grid: &'a SdfGrid,
        texture: &'a WallTexture,
        camera: &'a Camera,
        rays: &'a [Option<V3f>],
        fov_radius: f64,
        appearance: Appearance,
        trajectory: &Trajectory,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let mut particles = Vec::new();
        let n = trajectory.positions.len();
        let mut tries = 0;
        while particles.len() < appearance.particles && tries < appearance.particles * 20 {
            tries += 1;
            let c = trajectory.positions[rng.gen_range(0..n)];
            let off = V3::new(
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-3.0..3.0),
            );
            let p = c + off;
            if anatomy.sdf(&p) > -0.2 {
                continue;
            }
            let bubble = rng.gen_bool(0.4);
            particles.push(Particle {
                p0: p,
                velocity: V3::new(
                    rng.gen_range(-0.4..0.4),
                    rng.gen_range(-0.4..0.4),
                    rng.gen_range(-0.4..0.4),
                ),
                radius_mm: if bubble {
                    rng.gen_range(0.04..0.2)
                } else {
                    rng.gen_range(0.03..0.12)
                },
                bubble,
                life: None,
            });
        }
        let contrast_field = NoiseTile::new(rng.gen());
        let noise_seed = rng.gen();
        for (i, e) in appearance.episodes.iter().enumerate() {
            if e.kind == EpisodeKind::Bubbles {
                bubble_cloud(
                    anatomy,
                    trajectory,
                    e,
                    hash3(noise_seed, 0xB0BB, i as u64),
                    &mut particles,
                );
            }
        }
        let (_, _, cx, cy) = camera.pinhole();
        let w = camera.width as usize;
        let vignette = (0..rays.len())
            .map(|i| {
                let dx = (i % w) as f64 + 0.5 - cx;
                let dy = (i / w) as f64 + 0.5 - cy;
                let rho = (dx * dx + dy * dy).sqrt() / fov_radius;
                let edge = (fov_radius - rho * fov_radius + 0.5).clamp(0.0, 1.0);
                ((1.0 - 0.45 * rho * rho).max(0.0) * edge) as f32
            })
            .collect();
        VideoRenderer {
            vignette,
            tone_lut: tone_table(),
            anatomy,
            grid,
            texture,
            camera,
            appearance,
            rays,
            fov_radius,
            contrast_field,
            particles,
            noise_seed,
            gain: None,
        }
    }

    /// Sphere-trace a packet of up to [`PACKET`] rays from `o` on the coarse grid (it stays
    /// in cache; its trilinear error is ~0.01 mm): where each ray's march stopped, `(t, p)`.
    /// Each ray takes exactly the steps it would take alone; the rays of a packet are marched
    /// side by side only so the CPU overlaps their independent chains of grid reads (a lone
    /// ray waits on every read before the next step can start).
    fn march(&self, o: V3f, dirs: &[V3f], pixel_angle: f32) -> [(f32, V3f); PACKET] {
        let coarse = self.grid.coarse();
        let n = dirs.len();
        debug_assert!(n <= PACKET);
        let mut out = [(0.0f32, o); PACKET];
        // Every ray's first sample is at the camera centre itself.
        let s0 = coarse.sample([o.x, o.y, o.z]);
        let mut active: u32 = (1 << n) - 1;
        for step in 0..160 {
            if active == 0 {
                break;
            }
            for (k, dir) in dirs.iter().enumerate() {
                if active & (1 << k) == 0 {
                    continue;
                }
                let (t, p) = &mut out[k];
                *p = o + dir * *t;
                let s = if step == 0 {
                    s0
                } else {
                    coarse.sample([p.x, p.y, p.z])
                };
                // Stop within a fraction of the pixel's footprint: finer is invisible.
                if s > -(0.003 + 0.3 * *t * pixel_angle) {
                    active &= !(1 << k);
                    continue;
                }
                *t += (-s * 0.95).max(0.004);
                if *t > MAX_T {
                    active &= !(1 << k);
                }
            }
        }
        out
    }

    /// The colour and depth of one ray whose march stopped at `(t, p)`: settle on the fine
    /// grid, whose gradient also gives the shading normal, and shade.
    fn shade(
        &self,
        o: V3f,
        dir: V3f,
        (mut t, mut p): (f32, V3f),
        pixel_angle: f32,
        fluid: Fluid,
    ) -> Sample {
        let g = self.grid;
        let max_t = MAX_T;
        for _ in 0..2 {
            let s = g.sample([p.x, p.y, p.z]);
            if s.abs() < 0.003 {
                break;
            }
            t = (t - s * 0.9).max(0.0);
            p = o + dir * t;
        }
        if t > max_t {
            return Sample {
                rgb: [0.0; 3],
                depth: max_t,
            };
        }
        let gr = g.gradient([p.x, p.y, p.z]);
        let n = V3f::from(gr);
        let n = if n.norm() > 1e-6 { n.normalize() } else { -dir };
        let cos = n.dot(&dir).max(0.0);
        let app = &self.appearance;
        let contrast = {
            let c = self
                .contrast_field
                .noise(p.x * 0.09, p.y * 0.09, p.z * 0.09);
            1.0 - app.contrast_loss * smoothstep(-0.3, 0.4, c)
        };
        let footprint = (t * pixel_angle / cos.max(0.25)).max(1e-4);
        let (albedo, low) = self.texture.albedo([p.x, p.y, p.z], footprint, contrast);
        let fall = 1.0 / (t * t + 0.4);
        // Wet surface: specular strength varies over the wall.
        let wet = (0.6 + 0.8 * low).clamp(0.0, 1.0);
        let spec = app.specular * fluid.specular_gain * wet * cos.powi(40) * fall * 3.0;
        let ambient = 0.012;
        let trans = (-fluid.turbidity_per_mm * t).exp();
        let mut rgb = [0f32; 3];
        for k in 0..3 {
            let surf = albedo[k] * (cos * fall + ambient) + spec;
            rgb[k] = surf * trans + fluid.backscatter * app.fluid_color[k] * (1.0 - trans) * 0.6;
        }
        Sample { rgb, depth: t }
    }

    /// Linear radiance and depth of every pixel for one pose.
    fn render_pose(
        &self,
        position: &V3,
        rotation: &UnitQuaternion<f64>,
        fluid: Fluid,
    ) -> (Vec<[f32; 3]>, Vec<f32>) {
        let r = rotation.to_rotation_matrix();
        let m = r.matrix().map(|v| v as f32);
        let origin = [position.x as f32, position.y as f32, position.z as f32];
        let (fx, _, _, _) = self.camera.pinhole();
        let pixel_angle = (1.0 / fx) as f32;
        let o = V3f::from(origin);
        // Written in place, a packet of pixels per task (no per-pixel iterator to inline).
        let n_px = self.rays.len();
        let mut rgb = vec![[0f32; 3]; n_px];
        let mut depth = vec![0f32; n_px];
        rgb.par_chunks_mut(PACKET)
            .zip(depth.par_chunks_mut(PACKET))
            .zip(self.rays.par_chunks(PACKET))
            .with_min_len(256 / PACKET)
            .for_each(|((rgb, depth), rays)| {
                let mut dirs = [V3f::zeros(); PACKET];
                let mut n = 0;
                for d in rays.iter().flatten() {
                    dirs[n] = mat3_mul(&m, d);
                    n += 1;
                }
                let stops = self.march(o, &dirs[..n], pixel_angle);
                let mut k = 0;
                for (j, ray) in rays.iter().enumerate() {
                    if ray.is_some() {
                        let s = self.shade(o, dirs[k], stops[k], pixel_angle, fluid);
                        rgb[j] = s.rgb;
                        depth[j] = s.depth;
                        k += 1;
                    }
                }
            });
        (rgb, depth)
    }

    /// Pixels of image motion over the shutter interval around `t`.
    fn blur_px(&self, traj: &Trajectory, t: f64, shutter_s: f64) -> f64 {
        let (p0, q0) = traj.at(t - shutter_s / 2.0);
        let (p1, q1) = traj.at(t + shutter_s / 2.0);
        let (fx, _, _, _) = self.camera.pinhole();
        // Rotation moves the whole image; translation moves a wall ~4 mm away.
        q0.angle_to(&q1) * fx + (p1 - p0).norm() * fx / 4.0
    }

    /// Sub-frames averaged for the frame at `t`: about one per 4 px of image motion.
    pub fn blur_samples(&self, traj: &Trajectory, t: f64, shutter_s: f64) -> usize {
        let blur = self.blur_px(traj, t, shutter_s);
        ((blur / 4.0).ceil() as usize).clamp(1, self.appearance.max_blur_samples.max(1))
    }

    /// Render frame `index` at time `t`: RGB bytes, row-major.
    pub fn render_frame(
        &mut self,
        traj: &Trajectory,
        t: f64,
        shutter_s: f64,
        index: u64,
    ) -> Vec<u8> {
        let w = self.camera.width as usize;
        let h = self.camera.height as usize;
        let n_sub = self.blur_samples(traj, t, shutter_s);
        let burst = self.appearance.burst_at(t);
        let glare = self.appearance.episode_at(EpisodeKind::Glare, t);
        let contact = self.appearance.episode_at(EpisodeKind::WallContact, t);
        let fluid = Fluid {
            turbidity_per_mm: self.appearance.turbidity_per_mm + burst * BURST_TURBIDITY_PER_MM,
            backscatter: self.appearance.backscatter + burst * BURST_BACKSCATTER,
            specular_gain: 1.0 + glare * (GLARE_SPECULAR - 1.0),
        };
        let mut acc = vec![[0f32; 3]; w * h];
        let mut depth = Vec::new();
        for k in 0..n_sub {
            let ts = if n_sub == 1 {
                t
            } else {
                t - shutter_s / 2.0 + shutter_s * (k as f64 + 0.5) / n_sub as f64
            };
            let (p, q) = traj.at(ts);
            let (rgb, d) = self.render_pose(&p, &q, fluid);
            for (a, c) in acc.iter_mut().zip(&rgb) {
                for j in 0..3 {
                    a[j] += c[j] / n_sub as f32;
                }
            }
            if k == n_sub / 2 {
                depth = d;
            }
        }
        let (pos, rot) = traj.at(t);
        self.splat_particles(&mut acc, &depth, &pos, &rot, t);
        if contact > 0.0 {
            // The tip on the wall: the view fills with the wall's colour, lit evenly at the
            // frame's brightness.
            let pink = [0.78f32, 0.42, 0.36];
            let scale = self.mean_luma(&acc) / (0.3 * pink[0] + 0.59 * pink[1] + 0.11 * pink[2]);
            for a in acc.iter_mut() {
                for k in 0..3 {
                    a[k] = a[k] * (1.0 - contact) + pink[k] * scale * contact;
                }
            }
        }

        // Auto gain (as a scope's AGC) on the vignetted image, smoothed over frames. The sum
        // runs in pixel order so the result does not depend on thread scheduling.
        let vig = &self.vignette;
        let mut sum = 0f64;
        let mut count = 0usize;
        for (a, v) in acc.iter().zip(vig.iter()) {
            if *v > 0.6 {
                sum += f64::from((0.3 * a[0] + 0.59 * a[1] + 0.11 * a[2]) * v);
                count += 1;
            }
        }
        let mean = (sum / count.max(1) as f64) as f32;
        let target = 0.42 * self.appearance.exposure * (1.0 + glare * (GLARE_EXPOSURE - 1.0));
        let raw_gain = target / mean.max(1e-6);
        let gain = match self.gain {
            None => raw_gain,
            Some(g) => g * 0.6 + raw_gain * 0.4,
        };
        self.gain = Some(gain);
        let wb = self.appearance.white_balance;
        let tone = &self.tone_lut;
        let mut img = vec![[0f32; 3]; acc.len()];
        img.par_chunks_mut(512)
            .zip(acc.par_chunks(512).zip(vig.par_chunks(512)))
            .for_each(|(out, (acc, vig))| {
                for ((o, a), v) in out.iter_mut().zip(acc).zip(vig) {
                    *o = std::array::from_fn(|k| tone_map(tone, a[k] * gain * wb[k] * v));
                }
            });
        let near = if self.appearance.near_defocus {
            near_blur_px(&depth, w, h)
        } else {
            0.0
        };
        let sigma = (self.appearance.defocus_px.powi(2)
            + near.powi(2)
            + (CONTACT_BLUR_PX * contact).powi(2))
        .sqrt();
        if sigma > 0.25 {
            img = gaussian_blur(&img, w, h, sigma);
        }
        let sigma = self.appearance.noise_dn;
        let seed = self.noise_seed;
        let rays = self.rays;
        const CHUNK: usize = 512;
        let mut out = vec![0u8; img.len() * 3];
        out.par_chunks_mut(CHUNK * 3)
            .enumerate()
            .for_each(|(c, out)| {
                for (j, px) in out.chunks_exact_mut(3).enumerate() {
                    let i = c * CHUNK + j;
                    if rays[i].is_none() {
                        continue;
                    }
                    let o = &img[i];
                    for (k, b) in px.iter_mut().enumerate() {
                        let hsh = hash3(seed, index, (i * 3 + k) as u64);
                        // Read noise plus shot noise.
                        let s = (sigma * sigma + 0.04 * o[k]).sqrt();
                        *b = (o[k] + s * gauss(hsh)).round().clamp(0.0, 255.0) as u8;
                    }
                }
            });
        out
    }

    /// Mean luminance of the vignetted image (pixel order: deterministic).
    fn mean_luma(&self, acc: &[[f32; 3]]) -> f32 {
        let mut sum = 0f64;
        let mut count = 0usize;
        for (a, v) in acc.iter().zip(self.vignette.iter()) {
            if *v > 0.6 {
                sum += f64::from(0.3 * a[0] + 0.59 * a[1] + 0.11 * a[2]);
                count += 1;
            }
        }
        (sum / count.max(1) as f64) as f32
    }

    fn splat_particles(
        &self,
        img: &mut [[f32; 3]],
        depth: &[f32],
        pos: &V3,
        rot: &UnitQuaternion<f64>,
        t: f64,
    ) {
        if depth.is_empty() {
            return;
        }
        let w = self.camera.width as i64;
        let h = self.camera.height as i64;
        let (fx, _, _, _) = self.camera.pinhole();
        let inv = rot.inverse();
        for part in &self.particles {
            let fade = match part.life {
                None => 1.0,
                Some((a, b, strength)) if t >= a - EPISODE_RAMP_S && t <= b + EPISODE_RAMP_S => {
                    strength * ramp(t, a, b, EPISODE_RAMP_S)
                }
                Some(_) => continue,
            };
            if fade <= 0.0 {
                continue;
            }
            let p = part.p0 + part.velocity * t;
            let pc = inv * (p - pos);
            if pc.z < 0.6 || pc.z > 14.0 {
                continue;
            }
            let Some(px) = self.camera.project(&pc) else {
                continue;
            };
            let rp = (fx * part.radius_mm / pc.z).min(14.0);
            if rp < 0.5 {
                continue;
            }
            // Close particles are out of focus: a softer edge.
            let soft = (1.0 + 3.0 / pc.z).min(4.0);
            let light = (1.0 / (pc.z * pc.z + 0.4)) as f32;
            let reach = (rp + soft).ceil() as i64;
            let (x0, y0) = (px.x.floor() as i64, px.y.floor() as i64);
            for y in (y0 - reach).max(0)..=(y0 + reach).min(h - 1) {
                for x in (x0 - reach).max(0)..=(x0 + reach).min(w - 1) {
                    let i = (y * w + x) as usize;
                    if self.rays[i].is_none() || f64::from(depth[i]) < pc.z {
                        continue;
                    }
                    let dx = x as f64 + 0.5 - px.x;
                    let dy = y as f64 + 0.5 - px.y;
                    let rr = (dx * dx + dy * dy).sqrt();
                    let cover = ((rp + soft * 0.5 - rr) / soft).clamp(0.0, 1.0) as f32;
                    if cover <= 0.0 {
                        continue;
                    }
                    let (alpha, col) = if part.bubble {
                        let u = (rr / rp).min(1.0) as f32;
                        (0.25 + 0.6 * u.powi(4), [0.95f32, 0.95, 0.95])
                    } else {
                        (0.75, [0.35f32, 0.28, 0.2])
                    };
                    let a = alpha * cover * fade;
                    for k in 0..3 {
                        img[i][k] = img[i][k] * (1.0 - a) + col[k] * light * a;
                    }
                }
            }
        }
    }
}

/// Blur (px) of a frame whose wall is this near: the median depth over the middle third of the
/// view against [`NEAR_FOCUS_MM`].
fn near_blur_px(depth: &[f32], w: usize, h: usize) -> f32 {
    let mut mid: Vec<f32> = (h / 3..2 * h / 3)
        .flat_map(|y| (w / 3..2 * w / 3).map(move |x| y * w + x))
        .filter_map(|i| depth.get(i).copied())
        .filter(|d| *d > 0.0)
        .collect();
    if mid.is_empty() {
        return 0.0;
    }
    let k = mid.len() / 2;
    let (_, median, _) = mid.select_nth_unstable_by(k, f32::total_cmp);
    (NEAR_BLUR_PX * (NEAR_FOCUS_MM / median.max(0.05) - 1.0)).clamp(0.0, NEAR_BLUR_MAX_PX)
}

/// The bubbles of one cloud episode: released in front of the tip over the episode, rising
/// through the fluid, each alive (and fading) with the episode.
fn bubble_cloud(
    anatomy: &Anatomy,
    trajectory: &Trajectory,
    e: &Episode,
    seed: u64,
    out: &mut Vec<Particle>,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = (CLOUD_BUBBLES * f64::from(e.strength)).round() as usize;
    // Buoyancy: one direction per cloud (the phantom's "up" is not known to the camera).
    let up = V3::new(
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-1.0..1.0),
    )
    .try_normalize(1e-9)
    .unwrap_or_else(V3::z);
    let mut made = 0;
    for _ in 0..n * 3 {
        if made >= n {
            break;
        }
        let t0 = rng.gen_range(e.start_s..e.end_s.max(e.start_s + 1e-3));
        let (pos, rot) = trajectory.at(t0);
        let z: f64 = rng.gen_range(0.6..3.5);
        let local = V3::new(
            rng.gen_range(-0.6..0.6) * z,
            rng.gen_range(-0.6..0.6) * z,
            z,
        );
        let p = pos + rot * local;
        if anatomy.sdf(&p) > -0.1 {
            continue;
        }
        let velocity = up * rng.gen_range(0.5..2.0)
            + V3::new(
                rng.gen_range(-0.3..0.3),
                rng.gen_range(-0.3..0.3),
                rng.gen_range(-0.3..0.3),
            );
        out.push(Particle {
            p0: p - velocity * t0,
            velocity,
            radius_mm: rng.gen_range(0.1..0.6),
            bubble: true,
            life: Some((e.start_s, e.end_s, e.strength)),
        });
        made += 1;
    }
}

fn gaussian_blur(img: &[[f32; 3]], w: usize, h: usize, sigma: f32) -> Vec<[f32; 3]> {
    let r = (2.5 * sigma).ceil() as isize;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let ks: f32 = k.iter().sum();
    let pass = |src: &[[f32; 3]], horizontal: bool| -> Vec<[f32; 3]> {
        (0..w * h)
            .into_par_iter()
            .with_min_len(512)
            .map(|i| {
                let (x, y) = ((i % w) as isize, (i / w) as isize);
                let mut o = [0f32; 3];
                for (j, kj) in (-r..=r).zip(&k) {
                    let (xx, yy) = if horizontal {
                        ((x + j).clamp(0, w as isize - 1), y)
                    } else {
                        (x, (y + j).clamp(0, h as isize - 1))
                    };
                    let s = src[(yy as usize) * w + xx as usize];
                    for c in 0..3 {
                        o[c] += s[c] * kj / ks;
                    }
                }
                o
            })
            .collect()
    };
    let tmp = pass(img, true);
    pass(&tmp, false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::colmap::camera::CameraModel;
    use crate::synth::anatomy::AnatomyParams;
    use crate::synth::path::{explore, Plan, Skill, SkillGroup};
    use sha2::{Digest, Sha256};

    /// Luminance mean inside the field of view, and the texture: mean absolute difference
    /// between horizontal neighbours (both inside).
    fn luma_stats(rgb: &[u8], rays: &[Option<V3f>], w: usize) -> (f64, f64) {
        let luma = |i: usize| {
            0.3 * f64::from(rgb[3 * i])
                + 0.59 * f64::from(rgb[3 * i + 1])
                + 0.11 * f64::from(rgb[3 * i + 2])
        };
        let inside: Vec<usize> = (0..rays.len()).filter(|i| rays[*i].is_some()).collect();
        let mean = inside.iter().map(|i| luma(*i)).sum::<f64>() / inside.len() as f64;
        let pairs: Vec<f64> = inside
            .iter()
            .filter(|i| (*i + 1) % w != 0 && rays[*i + 1].is_some())
            .map(|i| (luma(*i + 1) - luma(*i)).abs())
            .collect();
        (mean, pairs.iter().sum::<f64>() / pairs.len() as f64)
    }

    #[test]
    fn episodes_render_what_they_claim_and_deterministically() {
        let anatomy = Anatomy::generate(&AnatomyParams::small(), 3).unwrap();
        let grid = SdfGrid::build(&anatomy, 0.25);
        let texture = WallTexture::new(9);
        let camera = Camera::new(
            CameraModel::Opencv,
            96,
            96,
            vec![50.0, 50.0, 48.0, 48.0, -0.18, 0.03, 0.0, 0.0],
        );
        let rays = camera_rays(&camera, 45.0);
        let traj = explore(
            &anatomy,
            &Skill::for_group(SkillGroup::Expert),
            &Plan::Query {
                duration_s: 12.0,
                start_back_mm: 4.0,
            },
            &mut ChaCha8Rng::seed_from_u64(5),
            0.45,
        );
        let reference = Appearance::same_equipment_reference();
        let mut look = Appearance::same_equipment(&mut ChaCha8Rng::seed_from_u64(2), &reference);
        let ep = |kind, start_s: f64| Episode {
            kind,
            start_s,
            end_s: start_s + 1.5,
            strength: 1.0,
        };
        look.episodes = vec![
            ep(EpisodeKind::WallContact, 3.0),
            ep(EpisodeKind::Bubbles, 6.0),
            ep(EpisodeKind::Glare, 9.0),
        ];
        let render = |look: &Appearance, t: f64| {
            let mut r = VideoRenderer::new(
                &anatomy,
                &grid,
                &texture,
                &camera,
                &rays,
                45.0,
                look.clone(),
                &traj,
                &mut ChaCha8Rng::seed_from_u64(11),
            );
            // Settle the auto gain on the frames before, as in a video.
            for k in (1..=4).rev() {
                r.render_frame(&traj, t - 0.1 * k as f64, 0.012, 0);
            }
            r.render_frame(&traj, t, 0.012, 7)
        };
        let plain = Appearance {
            episodes: Vec::new(),
            ..look.clone()
        };
        let mut pixels = Sha256::new();
        for (t, what) in [(3.75, "contact"), (6.75, "bubbles"), (9.75, "glare")] {
            let a = render(&look, t);
            pixels.update(&a);
            assert_eq!(a, render(&look, t), "{what}: same inputs, same bytes");
            let b = render(&plain, t);
            let (ma, sa) = luma_stats(&a, &rays, 96);
            let (mb, sb) = luma_stats(&b, &rays, 96);
            println!("{what}: mean {ma:.1} texture {sa:.2} vs without {mb:.1} texture {sb:.2}");
            match what {
                // Pink nothing: what is left between neighbours is mostly sensor noise.
                "contact" => assert!(sa < 0.5 * sb, "{sa} vs {sb}"),
                "bubbles" => {
                    let changed = a
                        .iter()
                        .zip(&b)
                        .filter(|(x, y)| x.abs_diff(**y) > 40)
                        .count();
                    assert!(changed > a.len() / 50, "{changed} of {}", a.len());
                }
                _ => {
                    // The auto gain holds the mean; the highlights burn out.
                    let sat = |img: &[u8]| img.iter().filter(|v| **v >= 250).count();
                    println!("saturated: {} vs {}", sat(&a), sat(&b));
                    assert!(sat(&a) > 2 * sat(&b) + 20, "{} vs {}", sat(&a), sat(&b));
                }
            }
        }
        // Outside every episode the episodes change nothing.
        let a = render(&look, 1.0);
        assert_eq!(a, render(&plain, 1.0));
        pixels.update(&a);
        // The frozen bench2 preset renders through this code: a change of any pixel needs a
        // new `BENCH2_VERSION` (and this hash, after checking that the change was meant).
        assert_eq!(format!("{:x}", pixels.finalize()), FROZEN_PIXELS_SHA256);
    }

    /// The four frames above as rendered at commit 63f0b2a (bench2-1 unchanged since issue #27).
    const FROZEN_PIXELS_SHA256: &str =
        "d805974b985c1a8c849e30f984140503a5f4efd0d225bb017f503fb5e53e62ee";

    #[test]
    fn episodes_are_seeded_apart_and_inside_the_video() {
        let rates = EpisodeRates {
            turbid_per_min: 1.0,
            bubbles_per_min: 1.0,
            wall_contact_per_min: 1.0,
            glare_per_min: 1.0,
        };
        let mut counts = [0usize; 4];
        for seed in 0..200 {
            let (bursts, eps) = Appearance::draw_episodes(seed, 60.0, &rates);
            assert_eq!(
                (bursts.clone(), eps.clone()),
                Appearance::draw_episodes(seed, 60.0, &rates)
            );
            let mut spans: Vec<(f64, f64)> = bursts.iter().map(|b| (b.start_s, b.end_s)).collect();
            spans.extend(eps.iter().map(|e| (e.start_s, e.end_s)));
            spans.sort_by(|a, b| a.0.total_cmp(&b.0));
            for w in spans.windows(2) {
                assert!(w[1].0 > w[0].1 + 1.0, "{w:?}");
            }
            for (a, b) in &spans {
                assert!(*a >= 2.0 && *b <= 58.0);
            }
            counts[0] += bursts.len();
            for e in &eps {
                counts[1 + e.kind as usize] += 1;
            }
        }
        // About one of each a minute (a little less for the long bursts, which collide most).
        for (k, c) in counts.iter().enumerate() {
            let per_min = *c as f64 / 200.0;
            assert!((0.75..=1.1).contains(&per_min), "kind {k}: {per_min}");
        }
        let none = Appearance::draw_episodes(1, 60.0, &rates.scaled(0.0));
        assert!(none.0.is_empty() && none.1.is_empty());
    }

    #[test]
    fn bursts_are_seeded_scale_with_severity_and_ramp() {
        // None at low severity (tests' tiny preset), about 2 a minute at the bench's 0.8.
        let none: usize = (0..200)
            .map(|s| Appearance::draw_bursts(s, 70.0, 0.3).len())
            .sum();
        assert_eq!(none, 0);
        let n: usize = (0..200)
            .map(|s| Appearance::draw_bursts(s, 60.0, 0.8).len())
            .sum();
        let per_min = n as f64 / 200.0;
        println!("severity 0.8: {per_min:.2} bursts a minute");
        assert!((per_min - 3.0 * 0.5 / 0.7).abs() < 0.25, "{per_min}");
        assert_eq!(
            Appearance::draw_bursts(7, 70.0, 0.8),
            Appearance::draw_bursts(7, 70.0, 0.8)
        );
        for s in 0..50 {
            let b = Appearance::draw_bursts(s, 70.0, 1.0);
            for w in b.windows(2) {
                assert!(w[1].start_s > w[0].end_s + 3.0);
            }
            for x in &b {
                assert!(x.start_s >= 2.0 && x.end_s <= 68.0);
                assert!((2.5..5.0).contains(&(x.end_s - x.start_s)));
            }
        }
        let mut a = Appearance::draw(&mut ChaCha8Rng::seed_from_u64(1), 0.8, false);
        a.bursts = vec![Burst {
            start_s: 10.0,
            end_s: 14.0,
            strength: 0.8,
        }];
        assert_eq!(a.burst_at(9.9), 0.0);
        assert_eq!(a.burst_at(14.1), 0.0);
        assert!((a.burst_at(12.0) - 0.8).abs() < 1e-6);
        let ramp = a.burst_at(10.3);
        assert!(ramp > 0.0 && ramp < 0.8, "{ramp}");
    }
}
