//! Navigation metrics of one trajectory in the CT frame (paper §Navigation Metrics, DESIGN.md
//! §5): duration T, path length L, L_norm = L / L_centerline, T_adj = T / L_centerline, and the
//! log dimensionless jerk of translation (LDLJ_t) and rotation (LDLJ_a).
//!
//! Pipeline, each step recorded in the output ([`Conventions`]):
//! 1. localized frames only; frames with a repeated timestamp are dropped;
//! 2. jump rejection: a frame reached faster than `max_speed_mm_s` from the last accepted one is
//!    an outlier if a later frame (within [`MAX_OUTLIER_RUN`]) is consistent with the past again;
//!    then it is rejected and counted. Otherwise the jump persists (the trajectory really moved
//!    on, or the past was wrong): it becomes a break that is never differenced across, counted as
//!    a discontinuity;
//! 3. gaps: consecutive accepted frames further apart than `max_gap_s` split the trajectory into
//!    segments; shorter gaps are bridged by the interpolation and their length is reported;
//! 4. per segment, a natural cubic spline through the samples (positions, and the cumulative
//!    body-frame rotation vector θ with θ̇ = ω) is resampled on a uniform grid at ≥ `resample_hz`
//!    and ≥ [`MIN_GRID_POINTS_PER_SAMPLE`] points per sample interval,
//!    optionally low-pass filtered forward and backward (zero phase), and differentiated by third
//!    finite differences;
//! 5. `LDLJ = ln( T⁵ / D² · ∫ ‖d³x/dt³‖² dt )` with T, D and the integral summed over the
//!    segments. RAUL's sign: positive, lower = smoother; a minimum-jerk point-to-point movement
//!    gives ln 720 ≈ 6.579.

use std::path::Path;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::atomic::{write_atomic, write_json_atomic};
use crate::config::MetricsOptions;
use crate::error::{Error, Result};
use crate::trajectory::{cumulative_rotation_vectors, resample_uniform, PoseSample, Trajectory};

/// How many consecutive frames after a jump are searched for one consistent with the past.
pub const MAX_OUTLIER_RUN: usize = 5;

/// Grid points per (median) sample interval at least. Finite differences on a grid no finer
/// than the samples smear the spline's jerk, by an amount that depends on the video's frame
/// rate; at 10 points per interval the grid resolves the spline, so the result is the same for
/// a slower or faster replay of the same path (time-scale invariance, as the formula is).
pub const MIN_GRID_POINTS_PER_SAMPLE: f64 = 10.0;

/// Metrics that could not be computed because the inputs are unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    #[error("metrics option {key}: {message}")]
    Option { key: &'static str, message: String },
    #[error("centerline length must be a positive number of mm, found {0}")]
    CenterlineLength(f64),
    /// The trajectory is not in the CT frame (the reference is not registered yet).
    #[error(transparent)]
    MissingCtPose(#[from] crate::trajectory::MissingCtPose),
}

impl MetricsError {
    /// As the error of a run on the trajectory file `path`: a missing CT pose is a user
    /// error naming the file and the command that fixes it (exit code 2).
    pub fn for_trajectory(self, path: &Path) -> Error {
        match self {
            MetricsError::MissingCtPose(e) => Error::input(path, e.to_string()),
            other => other.into(),
        }
    }
}

impl From<MetricsError> for Error {
    fn from(e: MetricsError) -> Self {
        Error::Internal(e.to_string())
    }
}

/// Frame counts.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameCounts {
    /// Frames of the video.
    pub total: usize,
    pub localized: usize,
    /// Localized frames that entered the metrics.
    pub used: usize,
    /// Isolated implausible jumps (speed > max_speed_mm_s), rejected.
    pub rejected_jumps: usize,
    /// Persistent implausible jumps: kept, but never differenced across.
    pub discontinuities: usize,
    /// Localized frames with the same timestamp as the previous one, dropped.
    pub duplicate_timestamps: usize,
}

/// Time without a localized frame, and what was done with it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GapStats {
    /// Gaps ≤ max_gap_s (longer than 1.5 frame intervals) bridged by interpolation.
    pub interpolated_gaps: usize,
    /// Seconds without a localized frame inside those gaps (gap length − one frame interval).
    pub interpolated_s: f64,
    /// Gaps > max_gap_s that split the trajectory.
    pub split_gaps: usize,
    pub split_s: f64,
    /// Straight-line distance across split gaps and discontinuities: not part of L.
    pub split_chord_mm: f64,
    /// The video's frame interval the gap lengths are measured against.
    pub frame_interval_s: Option<f64>,
}

/// What the smoothness integrals were computed over.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SmoothnessInputs {
    pub segments: usize,
    /// Segments long enough for a third difference (≥ 4 resampled points).
    pub segments_used: usize,
    /// Segments short enough that the filter was skipped (fewer than 4 resampled points of
    /// padding room).
    pub segments_unfiltered: usize,
    /// T of the LDLJ formulas: summed duration of the used segments.
    pub duration_s: f64,
    /// D of LDLJ_t: path length of the used segments.
    pub path_length_mm: f64,
    /// Θ of LDLJ_a: accumulated geodesic angle of the used segments.
    pub rotation_rad: f64,
    /// ∫ ‖d³p/dt³‖² dt, mm²/s⁵.
    pub jerk_integral: f64,
    /// ∫ ‖d³θ/dt³‖² dt, rad²/s⁵.
    pub angular_jerk_integral: f64,
    /// Rates of the uniform grids the segments were differentiated on (min, max), Hz.
    pub grid_hz: Option<[f64; 2]>,
}

/// The low-pass filter applied before differentiation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterConvention {
    pub kind: String,
    pub order: u32,
    pub cutoff_hz: f64,
    pub zero_phase: String,
}

/// Every choice the numbers depend on, written into each metrics file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Conventions {
    pub ldlj: String,
    pub ldlj_sign: String,
    pub duration: String,
    pub path_length: String,
    pub angular: String,
    pub derivatives: String,
    pub resample_hz: f64,
    pub max_gap_s: f64,
    pub max_speed_mm_s: f64,
    pub lowpass: Option<FilterConvention>,
    pub gaps: String,
    pub jumps: String,
}

/// The navigation metrics of one video (`queries/<id>/metrics.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// T: last minus first accepted localized frame time (s).
    pub duration_s: f64,
    /// L (mm).
    pub path_length_mm: f64,
    pub centerline_length_mm: Option<f64>,
    /// L_norm = L / L_centerline.
    pub path_length_norm: Option<f64>,
    /// T_adj = T / L_centerline (s/mm).
    pub duration_adj_s_per_mm: Option<f64>,
    /// LDLJ_t; `None` when no segment could be differentiated or nothing moved.
    pub ldlj_t: Option<f64>,
    /// LDLJ_a; `None` when no segment could be differentiated or nothing rotated.
    pub ldlj_a: Option<f64>,
    /// Θ over the whole trajectory (rad), across segments as L is.
    pub rotation_total_rad: f64,
    pub frames: FrameCounts,
    pub gaps: GapStats,
    pub smoothness: SmoothnessInputs,
    pub conventions: Conventions,
    pub warnings: Vec<String>,
    /// On a synthetic query: every metric on the ground-truth trajectory of the same frames
    /// (every frame of the video, localized or not, at its timestamp), with the same options
    /// and centerline length; see [`with_truth`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<Box<Metrics>>,
    /// Calyx visits and wall proximity (issue #20), when the centerline is there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anatomy: Option<crate::anatomy::AnatomyMetrics>,
}

/// `metrics` with `truth` (the metrics of the truth trajectory of the same frames) attached.
pub fn with_truth(mut metrics: Metrics, mut truth: Metrics) -> Metrics {
    truth.truth = None;
    metrics.truth = Some(Box::new(truth));
    metrics
}

fn check_options(o: &MetricsOptions) -> std::result::Result<(), MetricsError> {
    let positive = |key, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(MetricsError::Option {
                key,
                message: format!("expected a number > 0, found {v}"),
            })
        }
    };
    positive("resample_hz", o.resample_hz)?;
    positive("max_gap_s", o.max_gap_s)?;
    positive("max_speed_mm_s", o.max_speed_mm_s)?;
    if let Some(fc) = o.lowpass_hz {
        if !(fc > 0.0 && fc < o.resample_hz / 2.0) {
            return Err(MetricsError::Option {
                key: "lowpass_hz",
                message: format!("expected 0 < cut-off < resample_hz / 2, found {fc}"),
            });
        }
        if !matches!(o.lowpass_order, 2 | 4 | 6 | 8) {
            return Err(MetricsError::Option {
                key: "lowpass_order",
                message: format!("expected 2, 4, 6 or 8, found {}", o.lowpass_order),
            });
        }
    }
    Ok(())
}

fn conventions(o: &MetricsOptions) -> Conventions {
    Conventions {
        ldlj: "LDLJ_t = ln(T^5 / D^2 * integral |d3p/dt3|^2 dt), LDLJ_a = ln(T^5 / Theta^2 * \
               integral |d3theta/dt3|^2 dt) (paper eqs.; amplitude normalised by path length D \
               and accumulated angle Theta, not by peak speed)"
            .into(),
        ldlj_sign: "positive, lower = smoother (= minus the canonical LDLJ of Balasubramanian \
                    et al. 2015); minimum-jerk point-to-point movement = ln 720 = 6.579"
            .into(),
        duration: "T = t_last - t_first of the accepted localized frames; the LDLJ T is the \
                   summed duration of the differentiated segments (smoothness.duration_s)"
            .into(),
        path_length: "L = sum |p_i - p_(i-1)| over consecutive accepted localized frames (raw, \
                      unfiltered), not across gaps > max_gap_s or implausible jumps (their \
                      chords: gaps.split_chord_mm)"
            .into(),
        angular: "theta = cumulative body-frame rotation vector sum Log(R_k^-1 R_(k+1)), so \
                  dtheta/dt = body angular velocity omega; Theta = sum of geodesic angles \
                  between consecutive orientations"
            .into(),
        derivatives: "per segment: natural cubic spline through the samples, uniform grid of \
                      ceil(duration * rate) equal steps with rate = max(resample_hz, 10 / \
                      median sample interval), optional zero-phase low-pass, \
                      third forward differences d3x = Delta^3 x / dt^3; integral = sum d3x^2 * w \
                      with nearest-sample weights (dt inside, 2 dt at both ends) adding up to \
                      the segment duration"
            .into(),
        resample_hz: o.resample_hz,
        max_gap_s: o.max_gap_s,
        max_speed_mm_s: o.max_speed_mm_s,
        lowpass: o.lowpass_hz.map(|fc| FilterConvention {
            kind: "butterworth".into(),
            order: o.lowpass_order,
            cutoff_hz: fc,
            zero_phase: "forward-backward (filtfilt) over cascaded biquads, odd-extension \
                         padding of 3 * (2 * sections + 1) samples, steady-state initial \
                         conditions; the order is that of one pass"
                .into(),
        }),
        gaps: "accepted frames further apart than max_gap_s start a new segment (never \
               differenced across); shorter gaps are interpolated by the spline"
            .into(),
        jumps: format!(
            "a frame whose speed from the last accepted frame exceeds max_speed_mm_s is rejected \
             if one of the next {MAX_OUTLIER_RUN} frames is consistent with the last accepted \
             one, else kept as a discontinuity (new segment)"
        ),
    }
}

/// An accepted sample and whether a break (discontinuity) precedes it.
struct Accepted {
    sample: PoseSample,
    break_before: bool,
}

fn speed(a: &PoseSample, b: &PoseSample) -> f64 {
    let dt = b.t_s - a.t_s;
    (b.position - a.position).norm() / dt
}

fn reject_jumps(samples: &[PoseSample], max_speed: f64, counts: &mut FrameCounts) -> Vec<Accepted> {
    let mut out: Vec<Accepted> = Vec::with_capacity(samples.len());
    let mut k = 0;
    while k < samples.len() {
        let s = samples[k];
        let Some(last) = out.last().map(|a| a.sample) else {
            out.push(Accepted {
                sample: s,
                break_before: false,
            });
            k += 1;
            continue;
        };
        if speed(&last, &s) <= max_speed {
            out.push(Accepted {
                sample: s,
                break_before: false,
            });
            k += 1;
            continue;
        }
        let back = (k + 1..samples.len().min(k + 1 + MAX_OUTLIER_RUN))
            .find(|&j| speed(&last, &samples[j]) <= max_speed);
        match back {
            Some(j) => {
                counts.rejected_jumps += j - k;
                k = j;
            }
            None => {
                counts.discontinuities += 1;
                out.push(Accepted {
                    sample: s,
                    break_before: true,
                });
                k += 1;
            }
        }
    }
    out
}

/// Compute the metrics of `trajectory` (poses in the CT frame, mm). `centerline_length_mm`
/// gives L_norm and T_adj. Too few localized frames are not an error: the metrics that need
/// them are `None` and `warnings` says why.
pub fn compute_metrics(
    trajectory: &Trajectory,
    centerline_length_mm: Option<f64>,
    options: &MetricsOptions,
) -> std::result::Result<Metrics, MetricsError> {
    check_options(options)?;
    if let Some(c) = centerline_length_mm {
        if !(c.is_finite() && c > 0.0) {
            return Err(MetricsError::CenterlineLength(c));
        }
    }
    let mut warnings = Vec::new();
    let mut frames = FrameCounts {
        total: trajectory.frames.len(),
        localized: trajectory.num_localized(),
        ..Default::default()
    };
    let samples = usable_samples(trajectory, &mut frames, &mut warnings)?;
    let accepted = reject_jumps(&samples, options.max_speed_mm_s, &mut frames);
    frames.used = accepted.len();
    let frame_interval = trajectory
        .frame_interval_s()
        .or_else(|| median_interval(&accepted));
    let paths = Segments::split(&accepted, options.max_gap_s, frame_interval);

    let duration = match (accepted.first(), accepted.last()) {
        (Some(a), Some(b)) => b.sample.t_s - a.sample.t_s,
        _ => 0.0,
    };
    if accepted.len() < 2 {
        warnings.push(format!(
            "{} usable localized frame(s): no motion to measure",
            accepted.len()
        ));
    }
    let sm = smoothness(&paths.segments, options);
    let ldlj = |amplitude: f64, integral: f64| -> Option<f64> {
        let v = sm.duration_s.powi(5) / (amplitude * amplitude) * integral;
        (amplitude > 0.0 && integral > 0.0 && v.is_finite()).then(|| v.ln())
    };
    let ldlj_t = ldlj(sm.path_length_mm, sm.jerk_integral);
    let ldlj_a = ldlj(sm.rotation_rad, sm.angular_jerk_integral);
    if sm.segments_used == 0 && accepted.len() >= 2 {
        warnings.push(format!(
            "no segment has the 4 resampled points a third derivative needs (resample_hz {})",
            options.resample_hz
        ));
    }
    if frames.rejected_jumps + frames.discontinuities > 0 {
        warnings.push(format!(
            "{} implausible jump(s) rejected, {} discontinuit(ies) kept as breaks",
            frames.rejected_jumps, frames.discontinuities
        ));
    }
    let path_length = paths.path_length_mm;
    Ok(Metrics {
        duration_s: duration,
        path_length_mm: path_length,
        centerline_length_mm,
        path_length_norm: centerline_length_mm.map(|c| path_length / c),
        duration_adj_s_per_mm: centerline_length_mm.map(|c| duration / c),
        ldlj_t,
        ldlj_a,
        rotation_total_rad: paths.rotation_total_rad,
        frames,
        gaps: paths.gaps,
        smoothness: sm,
        conventions: conventions(options),
        warnings,
        truth: None,
        anatomy: None,
    })
}

/// The localized samples in time order: a non-finite one is dropped with a warning, one not
/// after the previous is counted as a duplicate timestamp.
fn usable_samples(
    trajectory: &Trajectory,
    frames: &mut FrameCounts,
    warnings: &mut Vec<String>,
) -> std::result::Result<Vec<PoseSample>, MetricsError> {
    let mut samples: Vec<PoseSample> = Vec::with_capacity(frames.localized);
    for s in trajectory.localized_samples()? {
        let finite = s.t_s.is_finite()
            && s.position.iter().all(|v| v.is_finite())
            && s.rotation.coords.iter().all(|v| v.is_finite());
        if !finite {
            warnings.push(format!(
                "a localized frame at t = {} s is not finite; dropped",
                s.t_s
            ));
            continue;
        }
        match samples.last() {
            Some(p) if s.t_s <= p.t_s => frames.duplicate_timestamps += 1,
            _ => samples.push(s),
        }
    }
    Ok(samples)
}

/// The median time between accepted samples (for a trajectory without a frame rate).
fn median_interval(accepted: &[Accepted]) -> Option<f64> {
    let mut d: Vec<f64> = accepted
        .windows(2)
        .map(|w| w[1].sample.t_s - w[0].sample.t_s)
        .collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).copied()
}

/// The accepted samples cut into segments at breaks and at gaps longer than `max_gap_s`,
/// with the path length and rotation within them (L and Θ) and the gaps.
struct Segments {
    segments: Vec<Vec<PoseSample>>,
    path_length_mm: f64,
    rotation_total_rad: f64,
    gaps: GapStats,
}

impl Segments {
    fn split(accepted: &[Accepted], max_gap_s: f64, frame_interval: Option<f64>) -> Segments {
        let mut gaps = GapStats {
            frame_interval_s: frame_interval,
            ..Default::default()
        };
        let mut segments: Vec<Vec<PoseSample>> = Vec::new();
        let mut path_length = 0.0;
        let mut rotation_total = 0.0;
        for (i, a) in accepted.iter().enumerate() {
            let s = a.sample;
            if i == 0 {
                segments.push(vec![s]);
                continue;
            }
            let prev = accepted[i - 1].sample;
            let dt = s.t_s - prev.t_s;
            let step = (s.position - prev.position).norm();
            if a.break_before || dt > max_gap_s {
                if !a.break_before {
                    gaps.split_gaps += 1;
                    gaps.split_s += dt;
                }
                gaps.split_chord_mm += step;
                segments.push(vec![s]);
                continue;
            }
            if let Some(fi) = frame_interval {
                if dt > 1.5 * fi {
                    gaps.interpolated_gaps += 1;
                    gaps.interpolated_s += dt - fi;
                }
            }
            path_length += step;
            rotation_total += prev.rotation.angle_to(&s.rotation);
            segments.push_or_extend(s);
        }
        Segments {
            segments,
            path_length_mm: path_length,
            rotation_total_rad: rotation_total,
            gaps,
        }
    }
}

/// What LDLJ is computed from, summed over the segments long enough for a third derivative.
fn smoothness(segments: &[Vec<PoseSample>], options: &MetricsOptions) -> SmoothnessInputs {
    let mut sm = SmoothnessInputs {
        segments: segments.len(),
        ..Default::default()
    };
    for seg in segments {
        if seg.len() < 2 {
            continue;
        }
        let t: Vec<f64> = seg.iter().map(|s| s.t_s).collect();
        let p: Vec<Vector3<f64>> = seg.iter().map(|s| s.position.coords).collect();
        let rots: Vec<_> = seg.iter().map(|s| s.rotation).collect();
        let theta = cumulative_rotation_vectors(&rots);
        let mut steps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
        steps.sort_by(f64::total_cmp);
        let rate = options
            .resample_hz
            .max(MIN_GRID_POINTS_PER_SAMPLE / steps[steps.len() / 2]);
        let (grid, mut pr) = resample_uniform(&t, &p, rate);
        let (_, mut thr) = resample_uniform(&t, &theta, rate);
        if grid.len() < 4 {
            continue;
        }
        let dt = (grid[grid.len() - 1] - grid[0]) / (grid.len() - 1) as f64;
        if let Some(fc) = options.lowpass_hz {
            match Butterworth::new(options.lowpass_order, fc, 1.0 / dt) {
                Some(f) if grid.len() > 4 => {
                    pr = f.filtfilt(&pr);
                    thr = f.filtfilt(&thr);
                }
                _ => sm.segments_unfiltered += 1,
            }
        }
        sm.segments_used += 1;
        sm.grid_hz = Some(match sm.grid_hz {
            None => [1.0 / dt, 1.0 / dt],
            Some([lo, hi]) => [lo.min(1.0 / dt), hi.max(1.0 / dt)],
        });
        sm.duration_s += t[t.len() - 1] - t[0];
        sm.path_length_mm += seg
            .windows(2)
            .map(|w| (w[1].position - w[0].position).norm())
            .sum::<f64>();
        sm.rotation_rad += seg
            .windows(2)
            .map(|w| w[0].rotation.angle_to(&w[1].rotation))
            .sum::<f64>();
        sm.jerk_integral += jerk_integral(&pr, dt);
        sm.angular_jerk_integral += jerk_integral(&thr, dt);
    }
    sm
}

trait PushOrExtend {
    fn push_or_extend(&mut self, s: PoseSample);
}

impl PushOrExtend for Vec<Vec<PoseSample>> {
    fn push_or_extend(&mut self, s: PoseSample) {
        match self.last_mut() {
            Some(seg) => seg.push(s),
            None => self.push(vec![s]),
        }
    }
}

/// `∫ ‖d³x/dt³‖² dt` of uniformly sampled `x` (n ≥ 4): third forward differences, each
/// standing for the time nearest to it; the two end differences also cover the 1.5 dt they
/// cannot reach, so the weights add up to the duration (n − 1)·dt.
fn jerk_integral(x: &[Vector3<f64>], dt: f64) -> f64 {
    let n = x.len();
    if n < 4 {
        return 0.0;
    }
    let m = n - 3;
    let dt3 = dt * dt * dt;
    let mut sum = 0.0;
    for k in 0..m {
        let j = (x[k + 3] - x[k + 2] * 3.0 + x[k + 1] * 3.0 - x[k]) / dt3;
        let w = if m == 1 {
            3.0
        } else if k == 0 || k == m - 1 {
            2.0
        } else {
            1.0
        };
        sum += j.norm_squared() * w * dt;
    }
    sum
}

// ---------------------------------------------------------------------------------------------
// Zero-phase Butterworth low-pass

/// One second-order section `(b0, b1, b2, a1, a2)` with `a0 = 1`.
#[derive(Debug, Clone, Copy)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
}

/// A digital Butterworth low-pass (bilinear transform with pre-warping) as cascaded biquads.
#[derive(Debug, Clone)]
pub struct Butterworth {
    sections: Vec<Biquad>,
}

impl Butterworth {
    /// Even `order` (2–8) and `0 < cutoff_hz < fs_hz / 2`; `None` otherwise.
    pub fn new(order: u32, cutoff_hz: f64, fs_hz: f64) -> Option<Butterworth> {
        let valid = (2..=8).contains(&order)
            && order.is_multiple_of(2)
            && cutoff_hz > 0.0
            && fs_hz.is_finite()
            && cutoff_hz < fs_hz / 2.0;
        if !valid {
            return None;
        }
        let n = order as f64;
        // Pre-warped analog cut-off, normalised by 2 fs: K = tan(π fc / fs).
        let k = (std::f64::consts::PI * cutoff_hz / fs_hz).tan();
        let sections = (0..order / 2)
            .map(|i| {
                // Analog poles of the normalised prototype come in conjugate pairs at angles
                // π(2i + n + 1)/(2n); each pair is s² + 2ζ s + 1 with 2ζ = −2 cos(angle).
                let angle = std::f64::consts::PI * (2.0 * i as f64 + n + 1.0) / (2.0 * n);
                let two_zeta = -2.0 * angle.cos();
                let k2 = k * k;
                let a0 = 1.0 + two_zeta * k + k2;
                Biquad {
                    b: [k2 / a0, 2.0 * k2 / a0, k2 / a0],
                    a: [2.0 * (k2 - 1.0) / a0, (1.0 - two_zeta * k + k2) / a0],
                }
            })
            .collect();
        Some(Butterworth { sections })
    }

    /// Forward pass over `x` starting in the steady state of a constant input `x[0]`.
    fn filter(&self, x: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        let mut y = x.to_vec();
        for s in &self.sections {
            let [b0, b1, b2] = s.b;
            let [a1, a2] = s.a;
            let x0 = y[0];
            let gain = (b0 + b1 + b2) / (1.0 + a1 + a2);
            // Transposed direct form II state for a constant input x0.
            let mut z1 = x0 * (gain - b0);
            let mut z2 = x0 * (b2 - a2 * gain);
            for v in y.iter_mut() {
                let input = *v;
                let out = input * b0 + z1;
                z1 = input * b1 - out * a1 + z2;
                z2 = input * b2 - out * a2;
                *v = out;
            }
        }
        y
    }

    /// Zero-phase filtering (forward, then backward) with odd-extension padding at both ends.
    pub fn filtfilt(&self, x: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        let n = x.len();
        if n < 2 {
            return x.to_vec();
        }
        let pad = (3 * (2 * self.sections.len() + 1)).min(n - 1);
        let mut ext = Vec::with_capacity(n + 2 * pad);
        for i in (1..=pad).rev() {
            ext.push(x[0] * 2.0 - x[i]);
        }
        ext.extend_from_slice(x);
        for i in 1..=pad {
            ext.push(x[n - 1] * 2.0 - x[n - 1 - i]);
        }
        let mut y = self.filter(&ext);
        y.reverse();
        let mut y = self.filter(&y);
        y.reverse();
        y[pad..pad + n].to_vec()
    }
}

// ---------------------------------------------------------------------------------------------
// Output

/// Write `metrics.json` atomically.
pub fn write_metrics_json(path: &Path, metrics: &Metrics) -> Result<()> {
    write_json_atomic(path, metrics)
}

/// One query of a phantom in `metrics.csv`.
#[derive(Debug, Clone, Copy)]
pub struct MetricsRow<'a> {
    pub query_id: &'a str,
    pub participant: &'a str,
    pub group: &'a str,
    pub metrics: &'a Metrics,
}

/// The columns of `metrics.csv`, in order.
pub const METRICS_CSV_COLUMNS: [&str; 37] = [
    "query",
    "participant",
    "group",
    "duration_s",
    "path_length_mm",
    "centerline_length_mm",
    "path_length_norm",
    "duration_adj_s_per_mm",
    "ldlj_t",
    "ldlj_a",
    "rotation_total_rad",
    "frames_total",
    "frames_localized",
    "frames_used",
    "rejected_jumps",
    "interpolated_s",
    "split_s",
    // The same metrics on the ground truth of the same frames (synthetic queries only).
    "truth_duration_s",
    "truth_path_length_mm",
    "truth_path_length_norm",
    "truth_duration_adj_s_per_mm",
    "truth_ldlj_t",
    "truth_ldlj_a",
    // Calyx visits and wall proximity (empty without a centerline; wall without the CT mesh).
    "calyces_total",
    "calyces_visited",
    "calyces_missed",
    "calyces_unknown",
    "calyces_inspected",
    "calyx_reentries",
    "pelvis_crossings",
    "wall_min_mm",
    "wall_close_s",
    "wall_close_episodes",
    "truth_calyces_visited",
    "truth_calyces_missed",
    "inspected_pct",
    "truth_inspected_pct",
];

/// The cells of `metrics` in `metrics.csv`: the columns after query, participant and group
/// (empty for metrics that could not be computed).
pub fn metrics_csv_fields(m: &Metrics) -> Vec<String> {
    let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
    let mut cells = vec![
        m.duration_s.to_string(),
        m.path_length_mm.to_string(),
        opt(m.centerline_length_mm),
        opt(m.path_length_norm),
        opt(m.duration_adj_s_per_mm),
        opt(m.ldlj_t),
        opt(m.ldlj_a),
        m.rotation_total_rad.to_string(),
        m.frames.total.to_string(),
        m.frames.localized.to_string(),
        m.frames.used.to_string(),
        m.frames.rejected_jumps.to_string(),
        m.gaps.interpolated_s.to_string(),
        m.gaps.split_s.to_string(),
        opt(m.truth.as_ref().map(|t| t.duration_s)),
        opt(m.truth.as_ref().map(|t| t.path_length_mm)),
        opt(m.truth.as_ref().and_then(|t| t.path_length_norm)),
        opt(m.truth.as_ref().and_then(|t| t.duration_adj_s_per_mm)),
        opt(m.truth.as_ref().and_then(|t| t.ldlj_t)),
        opt(m.truth.as_ref().and_then(|t| t.ldlj_a)),
    ];
    let a = m.anatomy.as_ref();
    let count = |f: fn(&crate::anatomy::AnatomyMetrics) -> usize| {
        a.map(|a| f(a).to_string()).unwrap_or_default()
    };
    let wall = a.and_then(|a| a.wall.as_ref());
    let truth = m.truth.as_ref().and_then(|t| t.anatomy.as_ref());
    cells.extend([
        count(|a| a.calyces_total),
        count(|a| a.calyces_visited),
        count(|a| a.calyces_missed),
        count(|a| a.calyces_unknown),
        count(|a| a.calyces_inspected),
        count(|a| a.reentries),
        count(|a| a.pelvis_crossings),
        opt(wall.and_then(|w| w.min_mm)),
        opt(wall.map(|w| w.close_s)),
        wall.map(|w| w.close_episodes.to_string())
            .unwrap_or_default(),
        truth
            .map(|t| t.calyces_visited.to_string())
            .unwrap_or_default(),
        truth
            .map(|t| t.calyces_missed.to_string())
            .unwrap_or_default(),
        opt(a
            .and_then(|a| a.inspected_surface.as_ref())
            .map(|i| i.seen_pct)),
        opt(truth
            .and_then(|a| a.inspected_surface.as_ref())
            .map(|i| i.seen_pct)),
    ]);
    cells
}

/// `metrics.csv` of many queries (one row each, with participant and group); empty cells for
/// metrics that could not be computed.
pub fn write_metrics_csv(path: &Path, rows: &[MetricsRow]) -> Result<()> {
    let csv_err = |e: csv::Error| Error::write(path)(e);
    let mut buf = Vec::new();
    {
        let mut w = csv::Writer::from_writer(&mut buf);
        w.write_record(METRICS_CSV_COLUMNS).map_err(csv_err)?;
        for r in rows {
            let mut record = vec![
                r.query_id.to_string(),
                r.participant.to_string(),
                r.group.to_string(),
            ];
            record.extend(metrics_csv_fields(r.metrics));
            w.write_record(&record).map_err(csv_err)?;
        }
        w.flush().map_err(Error::write(path))?;
    }
    write_atomic(path, &buf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::CameraToWorld;
    use crate::trajectory::{LocalizationStage, Localized, TrajectoryFrame};
    use nalgebra::{Point3, UnitQuaternion};
    use rand::{Rng, SeedableRng};

    fn options(rate: f64) -> MetricsOptions {
        MetricsOptions {
            resample_hz: rate,
            max_gap_s: 0.5,
            max_speed_mm_s: 1.0e6,
            lowpass_hz: None,
            lowpass_order: 4,
        }
    }

    fn trajectory(
        times: &[f64],
        pose: impl Fn(f64) -> (Point3<f64>, UnitQuaternion<f64>),
    ) -> Trajectory {
        Trajectory::new(
            times
                .iter()
                .enumerate()
                .map(|(i, &t)| {
                    let (p, q) = pose(t);
                    TrajectoryFrame {
                        frame: format!("{i:06}.png"),
                        t_s: t,
                        localization: Some({
                            let c2w = CameraToWorld::from_center_rotation(p, q);
                            Localized {
                                stage: LocalizationStage::Initial,
                                inliers: 100,
                                quality: Default::default(),
                                // The model frame is the CT frame at 1/10 scale.
                                world_to_camera: CameraToWorld::from_center_rotation(
                                    Point3::from(p.coords / 10.0),
                                    q,
                                )
                                .inverse(),
                                camera_to_ct: Some(c2w),
                            }
                        }),
                    }
                })
                .collect(),
        )
    }

    fn times(duration: f64, rate: f64) -> Vec<f64> {
        let n = (duration * rate).round() as usize;
        (0..=n).map(|k| k as f64 / rate).collect()
    }

    /// Minimum-jerk reach of `d` mm over `big_t` s along `dir`, with a minimum-jerk rotation
    /// of `angle` rad about `axis`.
    fn min_jerk(t: f64, big_t: f64, d: f64, angle: f64) -> (Point3<f64>, UnitQuaternion<f64>) {
        let s = (t / big_t).clamp(0.0, 1.0);
        let m = 10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5);
        let dir = Vector3::new(1.0, 2.0, -0.5).normalize();
        let axis = nalgebra::Unit::new_normalize(Vector3::new(0.2, 1.0, 0.3));
        (
            Point3::from(dir * d * m),
            UnitQuaternion::from_axis_angle(&axis, angle * m),
        )
    }

    #[test]
    fn minimum_jerk_gives_ln_720() {
        let big_t = 2.0;
        let traj = trajectory(&times(big_t, 1000.0), |t| min_jerk(t, big_t, 40.0, 1.2));
        let m = compute_metrics(&traj, Some(80.0), &options(1000.0)).unwrap();
        let ln720 = 720f64.ln();
        let (lt, la) = (m.ldlj_t.unwrap(), m.ldlj_a.unwrap());
        println!("LDLJ_t = {lt:.6}, LDLJ_a = {la:.6}, ln 720 = {ln720:.6}");
        assert!((lt - ln720).abs() < 1e-3, "LDLJ_t {lt}");
        // About a fixed axis the rotation vector is the angle: the same profile.
        assert!((la - ln720).abs() < 1e-3, "LDLJ_a {la}");
        assert!((m.path_length_mm - 40.0).abs() < 1e-6);
        assert!((m.rotation_total_rad - 1.2).abs() < 1e-6);
        assert!((m.duration_s - big_t).abs() < 1e-12);
        assert!((m.path_length_norm.unwrap() - 0.5).abs() < 1e-6);
        assert!((m.duration_adj_s_per_mm.unwrap() - big_t / 80.0).abs() < 1e-12);
        // A coarser, video-like rate is still close (spline resampling).
        let coarse = trajectory(&times(big_t, 30.0), |t| min_jerk(t, big_t, 40.0, 1.2));
        let mc = compute_metrics(&coarse, None, &options(30.0)).unwrap();
        println!("30 Hz: LDLJ_t = {:.4}", mc.ldlj_t.unwrap());
        assert!((mc.ldlj_t.unwrap() - ln720).abs() < 0.1);
        assert!(mc.path_length_norm.is_none());
    }

    /// A wandering, jerky exploration (sum of sines) with noise, at video rate.
    type Poses = Vec<(Point3<f64>, UnitQuaternion<f64>)>;

    fn exploration(seed: u64) -> (Vec<f64>, Poses) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let ts = times(20.0, 10.0);
        let poses = ts
            .iter()
            .map(|&t| {
                let p = Point3::new(
                    10.0 * (0.3 * t).sin() + rng.gen_range(-0.2..0.2),
                    6.0 * (0.7 * t + 1.0).sin() + rng.gen_range(-0.2..0.2),
                    3.0 * t + rng.gen_range(-0.2..0.2),
                );
                let q = UnitQuaternion::from_euler_angles(
                    0.5 * (0.4 * t).sin() + rng.gen_range(-0.01..0.01),
                    0.3 * t,
                    0.2 * (1.1 * t).cos(),
                );
                (p, q)
            })
            .collect();
        (ts, poses)
    }

    fn from_samples(ts: &[f64], poses: &[(Point3<f64>, UnitQuaternion<f64>)]) -> Trajectory {
        let lookup = |t: f64| poses[ts.iter().position(|&x| x == t).unwrap()];
        trajectory(ts, lookup)
    }

    #[test]
    fn ldlj_is_invariant_to_rigid_motion_position_scale_and_time_scale() {
        let (ts, poses) = exploration(1);
        let o = options(30.0);
        let base = compute_metrics(&from_samples(&ts, &poses), None, &o).unwrap();
        let (bt, ba) = (base.ldlj_t.unwrap(), base.ldlj_a.unwrap());
        println!("exploration: LDLJ_t = {bt:.4}, LDLJ_a = {ba:.4}");
        assert!(bt > 6.0 && ba > 6.0);

        // Rigid motion of the whole trajectory (world frame) and of the camera frame.
        let g =
            nalgebra::Isometry3::new(Vector3::new(5.0, -3.0, 100.0), Vector3::new(0.4, -1.0, 2.2));
        let c = UnitQuaternion::from_euler_angles(0.3, 0.2, -0.1);
        let moved: Vec<_> = poses
            .iter()
            .map(|(p, q)| (g * p, g.rotation * q * c))
            .collect();
        let m = compute_metrics(&from_samples(&ts, &moved), None, &o).unwrap();
        assert!((m.ldlj_t.unwrap() - bt).abs() < 1e-9, "{:?}", m.ldlj_t);
        assert!((m.ldlj_a.unwrap() - ba).abs() < 1e-9, "{:?}", m.ldlj_a);

        // Scaling positions (e.g. a different reconstruction scale).
        let scaled: Vec<_> = poses
            .iter()
            .map(|(p, q)| (Point3::from(p.coords * 3.7), *q))
            .collect();
        let m = compute_metrics(&from_samples(&ts, &scaled), None, &o).unwrap();
        assert!((m.ldlj_t.unwrap() - bt).abs() < 1e-9);
        assert!((m.path_length_mm - 3.7 * base.path_length_mm).abs() < 1e-9);

        // Scaling time (a slower or faster replay of the same path): the grid follows the
        // samples (MIN_GRID_POINTS_PER_SAMPLE), so this is exact too.
        for factor in [0.5, 2.5] {
            let ts2: Vec<f64> = ts.iter().map(|t| t * factor).collect();
            let mut o2 = o.clone();
            o2.max_gap_s = o.max_gap_s * factor;
            let m = compute_metrics(&from_samples(&ts2, &poses), None, &o2).unwrap();
            let (dt, da) = (
                (m.ldlj_t.unwrap() - bt).abs(),
                (m.ldlj_a.unwrap() - ba).abs(),
            );
            println!("time x{factor}: |dLDLJ_t| = {dt:.2e}, |dLDLJ_a| = {da:.2e}");
            assert!(dt < 1e-9 && da < 1e-9);
        }
        // A noisier copy is less smooth: the metric can move.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let noisy: Vec<_> = poses
            .iter()
            .map(|(p, q)| (p + Vector3::new(rng.gen_range(-1.0..1.0), 0.0, 0.0), *q))
            .collect();
        let m = compute_metrics(&from_samples(&ts, &noisy), None, &o).unwrap();
        assert!(m.ldlj_t.unwrap() > bt + 0.5);
    }

    #[test]
    fn long_gaps_are_never_differenced_across() {
        // Two smooth halves with a long gap in between, during which the scope "moved" far.
        let ts: Vec<f64> = times(10.0, 10.0);
        let pose = |t: f64| {
            let p = if t < 4.0 {
                Point3::new(t, 0.0, 0.0)
            } else {
                Point3::new(t + 30.0, 0.0, 0.0)
            };
            (p, UnitQuaternion::from_euler_angles(0.0, 0.1 * t, 0.0))
        };
        let mut traj = trajectory(&ts, pose);
        for f in &mut traj.frames {
            if f.t_s > 3.05 && f.t_s < 4.95 {
                f.localization = None;
            }
        }
        let o = options(30.0);
        let m = compute_metrics(&traj, None, &o).unwrap();
        assert_eq!(m.gaps.split_gaps, 1);
        assert!((m.gaps.split_s - 2.0).abs() < 1e-9, "{}", m.gaps.split_s);
        assert_eq!(m.smoothness.segments, 2);
        assert_eq!(m.smoothness.segments_used, 2);
        // L excludes the 32 mm chord across the gap; each half moves 1 mm/s.
        assert!(
            (m.path_length_mm - 8.0).abs() < 1e-9,
            "{}",
            m.path_length_mm
        );
        assert!((m.gaps.split_chord_mm - 32.0).abs() < 1e-9);
        // Linear motion in each half: had the gap been differenced, the jerk would be huge.
        assert!(
            m.smoothness.jerk_integral < 1e-9,
            "{}",
            m.smoothness.jerk_integral
        );
        assert!(m.ldlj_t.is_none_or(|v| v < 0.0), "{:?}", m.ldlj_t);
        // The same trajectory with a generous max_gap_s is differenced across and is jerky.
        let mut wide = o.clone();
        wide.max_gap_s = 5.0;
        let m2 = compute_metrics(&traj, None, &wide).unwrap();
        assert_eq!(m2.gaps.split_gaps, 0);
        assert_eq!(m2.gaps.interpolated_gaps, 1);
        assert!(
            (m2.gaps.interpolated_s - 1.9).abs() < 1e-9,
            "{}",
            m2.gaps.interpolated_s
        );
        assert!(m2.smoothness.jerk_integral > 1.0);
    }

    #[test]
    fn a_single_outlier_jump_is_rejected_and_counted() {
        let big_t = 4.0;
        let ts = times(big_t, 30.0);
        let clean = trajectory(&ts, |t| min_jerk(t, big_t, 20.0, 0.5));
        let mut o = options(30.0);
        o.max_speed_mm_s = 100.0;
        let reference = compute_metrics(&clean, None, &o).unwrap();
        assert_eq!(reference.frames.rejected_jumps, 0);
        let mut traj = clean.clone();
        let k = 50;
        let l = traj.frames[k].localization.as_mut().unwrap();
        l.camera_to_ct.as_mut().unwrap().0.translation.vector += Vector3::new(25.0, 0.0, 0.0);
        let m = compute_metrics(&traj, None, &o).unwrap();
        assert_eq!(m.frames.rejected_jumps, 1);
        assert_eq!(m.frames.discontinuities, 0);
        assert_eq!(m.frames.used, ts.len() - 1);
        assert!(m.warnings.iter().any(|w| w.contains("rejected")));
        // Rejecting it restores nearly the clean metrics (one frame is interpolated).
        assert!((m.path_length_mm - reference.path_length_mm).abs() < 1e-3);
        assert!((m.ldlj_t.unwrap() - reference.ldlj_t.unwrap()).abs() < 0.05);
        // Without rejection the outlier would dominate.
        o.max_speed_mm_s = 1.0e9;
        let kept = compute_metrics(&traj, None, &o).unwrap();
        assert!(kept.path_length_mm > reference.path_length_mm + 45.0);
        assert!(kept.ldlj_t.unwrap() > reference.ldlj_t.unwrap() + 3.0);
    }

    #[test]
    fn a_persistent_jump_is_a_counted_discontinuity() {
        let ts = times(6.0, 10.0);
        let traj = trajectory(&ts, |t| {
            let x = if t < 3.0 { t } else { t + 200.0 };
            (Point3::new(x, 0.0, 0.0), UnitQuaternion::identity())
        });
        let mut o = options(30.0);
        o.max_speed_mm_s = 100.0;
        let m = compute_metrics(&traj, None, &o).unwrap();
        assert_eq!(m.frames.rejected_jumps, 0);
        assert_eq!(m.frames.discontinuities, 1);
        assert_eq!(m.smoothness.segments, 2);
        assert!(
            (m.path_length_mm - 5.9).abs() < 1e-9,
            "{}",
            m.path_length_mm
        );
    }

    #[test]
    fn a_trajectory_without_ct_poses_is_refused() {
        let mut traj = trajectory(&times(2.0, 10.0), |t| min_jerk(t, 2.0, 10.0, 0.2));
        traj.frames[3].localization.as_mut().unwrap().camera_to_ct = None;
        let e = compute_metrics(&traj, Some(50.0), &options(30.0)).unwrap_err();
        assert!(matches!(e, MetricsError::MissingCtPose(_)), "{e}");
        let e = e.for_trajectory(Path::new("queries/p01/trajectory.csv"));
        assert_eq!(e.exit_code(), 2);
        let m = e.to_string();
        assert!(
            m.contains("queries/p01/trajectory.csv") && m.contains("raul register"),
            "{m}"
        );
    }

    #[test]
    fn degenerate_trajectories_do_not_fail() {
        let o = options(30.0);
        let empty = compute_metrics(&Trajectory::default(), Some(50.0), &o).unwrap();
        assert_eq!(empty.duration_s, 0.0);
        assert!(empty.ldlj_t.is_none() && !empty.warnings.is_empty());
        let still = trajectory(&times(2.0, 10.0), |_| {
            (Point3::origin(), UnitQuaternion::identity())
        });
        let m = compute_metrics(&still, None, &o).unwrap();
        assert!(m.ldlj_t.is_none() && m.ldlj_a.is_none());
        assert_eq!(m.path_length_mm, 0.0);
        assert!(compute_metrics(&still, Some(0.0), &o).is_err());
        let mut bad = o.clone();
        bad.resample_hz = 0.0;
        assert!(compute_metrics(&still, None, &bad).is_err());
    }

    #[test]
    fn butterworth_passes_slow_and_removes_fast_motion_without_lag() {
        let fs = 30.0;
        let f = Butterworth::new(4, 2.0, fs).unwrap();
        let n = 300;
        let slow: Vec<Vector3<f64>> = (0..n)
            .map(|k| {
                Vector3::new(
                    (2.0 * std::f64::consts::PI * 0.3 * k as f64 / fs).sin(),
                    5.0,
                    0.0,
                )
            })
            .collect();
        let fast: Vec<Vector3<f64>> = (0..n)
            .map(|k| {
                Vector3::new(
                    (2.0 * std::f64::consts::PI * 8.0 * k as f64 / fs).sin(),
                    0.0,
                    0.0,
                )
            })
            .collect();
        let ys = f.filtfilt(&slow);
        let yf = f.filtfilt(&fast);
        // Zero phase: the slow sine comes back in place (interior), constants stay constant.
        for k in 60..n - 60 {
            assert!(
                (ys[k] - slow[k]).norm() < 2e-3,
                "{k}: {}",
                (ys[k] - slow[k]).norm()
            );
        }
        let worst = yf[60..n - 60].iter().map(|v| v.x.abs()).fold(0.0, f64::max);
        assert!(worst < 1e-3, "8 Hz residue {worst}");
        assert!(Butterworth::new(3, 2.0, fs).is_none());
        assert!(Butterworth::new(4, 16.0, fs).is_none());
        // The filter smooths a noisy exploration: lower LDLJ, and it is recorded.
        let (ts, poses) = exploration(2);
        let mut o = options(30.0);
        let raw = compute_metrics(&from_samples(&ts, &poses), None, &o).unwrap();
        o.lowpass_hz = Some(2.0);
        let filtered = compute_metrics(&from_samples(&ts, &poses), None, &o).unwrap();
        assert!(filtered.ldlj_t.unwrap() < raw.ldlj_t.unwrap() - 0.5);
        assert_eq!(filtered.conventions.lowpass.as_ref().unwrap().order, 4);
    }

    #[test]
    fn metrics_files_are_written() {
        let d = tempfile::tempdir().unwrap();
        let (ts, poses) = exploration(3);
        let m = compute_metrics(&from_samples(&ts, &poses), Some(120.0), &options(30.0)).unwrap();
        let json = d.path().join("q/metrics.json");
        write_metrics_json(&json, &m).unwrap();
        let back: Metrics = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        assert_eq!(back, m);
        let empty = compute_metrics(&Trajectory::default(), None, &options(30.0)).unwrap();
        let csv_path = d.path().join("metrics.csv");
        write_metrics_csv(
            &csv_path,
            &[
                MetricsRow {
                    query_id: "p01",
                    participant: "P01",
                    group: "expert",
                    metrics: &m,
                },
                MetricsRow {
                    query_id: "p02",
                    participant: "P02",
                    group: "low_pgy",
                    metrics: &empty,
                },
            ],
        )
        .unwrap();
        let text = std::fs::read_to_string(&csv_path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[0], METRICS_CSV_COLUMNS.join(","));
        assert!(lines[1].starts_with("p01,P01,expert,20,"));
        let cells: Vec<&str> = lines[2].split(',').collect();
        assert_eq!(cells.len(), METRICS_CSV_COLUMNS.len());
        assert_eq!(
            cells[8], "",
            "LDLJ_t of an empty trajectory is an empty cell"
        );
    }
}
