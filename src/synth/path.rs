//! Explorations: where the scope goes and how it is held.
//!
//! A walk over the centerline tree (segments travelled forwards or backwards, pauses) becomes a
//! dense list of key poses with nominal durations (arc length / speed + turn angle / turn rate +
//! pauses). The camera always looks distally along the lumen ("looking ahead", also while
//! pulling back), as a ureteroscope does. Real time maps to nominal time through a speed factor
//! (band-limited variation, sudden darts), then band-limited wobble, gaze jitter and roll are
//! added, including the sudden ~180° rolls held for a while that break plain SfM.

use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::anatomy::{Anatomy, Centerline, SegmentKind};
use super::noise::BandNoise;

type V3 = Vector3<f64>;

/// Internal sampling rate of trajectories.
pub const TRAJECTORY_HZ: f64 = 100.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SkillGroup {
    Reference,
    Expert,
    HighPgy,
    LowPgy,
}

impl SkillGroup {
    pub fn name(self) -> &'static str {
        match self {
            SkillGroup::Reference => "reference",
            SkillGroup::Expert => "expert",
            SkillGroup::HighPgy => "high_pgy",
            SkillGroup::LowPgy => "low_pgy",
        }
    }
}

/// How an exploration moves.
#[derive(Debug, Clone, Serialize)]
pub struct Skill {
    pub group: SkillGroup,
    pub speed_mm_s: f64,
    pub turn_deg_s: f64,
    pub dwell_s: f64,
    /// Lateral wobble as a fraction of the local lumen radius.
    pub wobble_frac: f64,
    pub gaze_jitter_deg: f64,
    pub roll_jitter_deg: f64,
    /// Relative speed variation (band-limited).
    pub speed_var: f64,
    /// Frequency band of the jerk noise.
    pub jerk_band_hz: (f64, f64),
    /// Chance of going back to a calyx already seen after each visit.
    pub revisit_prob: f64,
    /// Sudden ~180° rolls per minute (at least `min_rolls`).
    pub rolls_per_min: f64,
    pub min_rolls: usize,
    pub roll_hold_s: (f64, f64),
    /// Sudden fast pushes per minute.
    pub darts_per_min: f64,
    /// Exposure time, seconds (motion blur).
    pub shutter_s: f64,
}

impl Skill {
    pub fn for_group(group: SkillGroup) -> Skill {
        match group {
            SkillGroup::Reference => Skill {
                group,
                speed_mm_s: 5.0,
                turn_deg_s: 40.0,
                dwell_s: 0.6,
                wobble_frac: 0.08,
                gaze_jitter_deg: 1.5,
                roll_jitter_deg: 3.0,
                speed_var: 0.1,
                jerk_band_hz: (0.1, 0.6),
                revisit_prob: 0.0,
                rolls_per_min: 0.0,
                min_rolls: 0,
                roll_hold_s: (0.0, 0.0),
                darts_per_min: 0.0,
                shutter_s: 0.008,
            },
            SkillGroup::Expert => Skill {
                group,
                speed_mm_s: 7.0,
                turn_deg_s: 60.0,
                dwell_s: 0.5,
                wobble_frac: 0.12,
                gaze_jitter_deg: 2.5,
                roll_jitter_deg: 5.0,
                speed_var: 0.2,
                jerk_band_hz: (0.2, 1.0),
                revisit_prob: 0.05,
                rolls_per_min: 1.0,
                min_rolls: 1,
                roll_hold_s: (1.5, 3.0),
                darts_per_min: 0.5,
                shutter_s: 0.012,
            },
            SkillGroup::HighPgy => Skill {
                group,
                speed_mm_s: 8.0,
                turn_deg_s: 70.0,
                dwell_s: 0.4,
                wobble_frac: 0.2,
                gaze_jitter_deg: 4.0,
                roll_jitter_deg: 8.0,
                speed_var: 0.35,
                jerk_band_hz: (0.3, 1.8),
                revisit_prob: 0.25,
                rolls_per_min: 2.0,
                min_rolls: 1,
                roll_hold_s: (1.5, 4.0),
                darts_per_min: 2.0,
                shutter_s: 0.016,
            },
            SkillGroup::LowPgy => Skill {
                group,
                speed_mm_s: 10.0,
                turn_deg_s: 90.0,
                dwell_s: 0.3,
                wobble_frac: 0.3,
                gaze_jitter_deg: 6.0,
                roll_jitter_deg: 12.0,
                speed_var: 0.5,
                jerk_band_hz: (0.5, 3.0),
                revisit_prob: 0.5,
                rolls_per_min: 3.0,
                min_rolls: 1,
                roll_hold_s: (2.0, 5.0),
                darts_per_min: 4.0,
                shutter_s: 0.022,
            },
        }
    }
}

impl Skill {
    /// The `bench` preset's queries: the expert at a clinically realistic pace (the paper's
    /// EM-tracked expert queries, whose plain SfM kept 50.5 ± 14.9%; as fast as high_pgy, with
    /// more rolls, darts and blur than the careful expert of the small presets), and both
    /// trainees' turning, gaze jitter, darts and blur a notch below the small presets' (whose
    /// trainees lost 60–80% of a 60 s query to plain SfM), so that plain SfM keeps 40–70% of
    /// every group's video (issue #3). The groups keep their order in every motion parameter.
    pub fn for_bench(group: SkillGroup) -> Skill {
        let base = Skill::for_group(group);
        match group {
            SkillGroup::Expert => Skill {
                speed_mm_s: 8.0,
                rolls_per_min: 1.5,
                darts_per_min: 1.5,
                shutter_s: 0.015,
                ..base
            },
            SkillGroup::HighPgy => Skill {
                turn_deg_s: 65.0,
                gaze_jitter_deg: 3.5,
                darts_per_min: 1.5,
                shutter_s: 0.015,
                ..base
            },
            SkillGroup::LowPgy => Skill {
                speed_mm_s: 8.5,
                turn_deg_s: 80.0,
                gaze_jitter_deg: 5.0,
                darts_per_min: 2.5,
                shutter_s: 0.017,
                ..base
            },
            _ => base,
        }
    }
}

/// One step of a walk over the centerline tree.
#[derive(Debug, Clone, Copy)]
enum Move {
    /// Along segment `seg` from arc length `from` to `to` (mm; either direction).
    Travel {
        seg: usize,
        from: f64,
        to: f64,
    },
    Dwell {
        s: f64,
    },
}

/// A point and the distal tangent of a segment at arc length `s`.
fn along(cl: &Centerline, seg: usize, s: f64) -> (V3, V3, f64) {
    let sg = &cl.segments[seg];
    let pts: Vec<V3> = sg.points_mm.iter().map(|p| V3::from(*p)).collect();
    let mut acc = 0.0;
    for i in 0..pts.len() - 1 {
        let l = (pts[i + 1] - pts[i]).norm();
        if s <= acc + l || i == pts.len() - 2 {
            let f = ((s - acc) / l.max(1e-9)).clamp(0.0, 1.0);
            let p = pts[i] + (pts[i + 1] - pts[i]) * f;
            let r = sg.radii_mm[i] + (sg.radii_mm[i + 1] - sg.radii_mm[i]) * f;
            return (p, (pts[i + 1] - pts[i]).normalize(), r);
        }
        acc += l;
    }
    unreachable!("segments have at least two points")
}

/// Where along a calyx segment a visit stops: short of the cup centre, so the papilla is a
/// few millimetres ahead.
fn calyx_stop(cl: &Centerline, seg: usize, depth: f64) -> f64 {
    let sg = &cl.segments[seg];
    let rc = *sg.radii_mm.last().unwrap_or(&2.5);
    (sg.length_mm - rc * depth).max(sg.length_mm * 0.3)
}

/// Segments from the root to `node` (root first).
fn root_path(cl: &Centerline, node: usize) -> Vec<usize> {
    let mut path = Vec::new();
    let mut n = node;
    while let Some(s) = cl.parent_segment(n) {
        path.push(s.id);
        n = s.from;
    }
    path.reverse();
    path
}

/// Moves from node `a` to node `b` through the tree.
fn route(cl: &Centerline, a: usize, b: usize, moves: &mut Vec<Move>) {
    let pa = root_path(cl, a);
    let pb = root_path(cl, b);
    let common = pa.iter().zip(&pb).take_while(|(x, y)| x == y).count();
    for &s in pa[common..].iter().rev() {
        moves.push(Move::Travel {
            seg: s,
            from: cl.segments[s].length_mm,
            to: 0.0,
        });
    }
    for &s in &pb[common..] {
        moves.push(Move::Travel {
            seg: s,
            from: 0.0,
            to: cl.segments[s].length_mm,
        });
    }
}

/// Calyx segments in depth-first order.
fn calyx_segments_dfs(cl: &Centerline) -> Vec<usize> {
    let mut out = Vec::new();
    let mut stack = vec![0usize];
    while let Some(n) = stack.pop() {
        let children: Vec<_> = cl.child_segments(n).collect();
        for s in children.iter().rev() {
            if s.kind == SegmentKind::Calyx {
                out.push(s.id);
            } else {
                stack.push(s.to);
            }
        }
    }
    // The stack visits the last-pushed branch first; keep calyces grouped per branch.
    out
}

fn visit(cl: &Centerline, seg: usize, depth: f64, dwell: f64, moves: &mut Vec<Move>) {
    let stop = calyx_stop(cl, seg, depth);
    moves.push(Move::Travel {
        seg,
        from: 0.0,
        to: stop,
    });
    moves.push(Move::Dwell { s: dwell });
    moves.push(Move::Travel {
        seg,
        from: stop,
        to: 0.0,
    });
}

/// The reference: up the ureter, then every calyx depth-first, pausing at each cup — except
/// the calyces at or below a segment of `skip` (the expert left that part of the tree out).
fn reference_walk(cl: &Centerline, skill: &Skill, skip: &[usize]) -> Vec<Move> {
    let mut moves = Vec::new();
    let mut at = 0usize;
    for seg in calyx_segments_dfs(cl) {
        if root_path(cl, cl.segments[seg].to)
            .iter()
            .any(|s| skip.contains(s))
        {
            continue;
        }
        let branch = cl.segments[seg].from;
        route(cl, at, branch, &mut moves);
        visit(cl, seg, 0.8, skill.dwell_s, &mut moves);
        at = branch;
    }
    moves
}

/// A query: a start in the ureter, then calyces in a skill-dependent order with revisits.
fn query_walk(
    cl: &Centerline,
    skill: &Skill,
    rng: &mut ChaCha8Rng,
    start_back_mm: f64,
    min_len_mm: f64,
) -> Vec<Move> {
    let mut moves = Vec::new();
    let ureter = cl.segments[0].id;
    let lu = cl.segments[ureter].length_mm;
    moves.push(Move::Travel {
        seg: ureter,
        from: (lu - start_back_mm).max(0.0),
        to: lu,
    });
    let mut order = calyx_segments_dfs(cl);
    if skill.group == SkillGroup::LowPgy || rng.gen_bool(0.5) {
        // Less systematic: infundibula (and calyces within) in another order.
        order.shuffle(rng);
    } else if rng.gen_bool(0.5) {
        order.reverse();
    }
    let mut at = cl.segments[ureter].to;
    let mut seen: Vec<usize> = Vec::new();
    let mut travelled = lu.min(start_back_mm);
    let mut i = 0usize;
    while travelled < min_len_mm && i < 200 {
        let seg = if !seen.is_empty() && rng.gen_bool(skill.revisit_prob) {
            *seen.choose(rng).unwrap_or(&order[0])
        } else {
            order[i % order.len()]
        };
        i += 1;
        let branch = cl.segments[seg].from;
        let before = moves.len();
        route(cl, at, branch, &mut moves);
        let depth = rng.gen_range(0.6..1.3);
        visit(
            cl,
            seg,
            depth,
            skill.dwell_s * rng.gen_range(0.5..1.5),
            &mut moves,
        );
        if rng.gen_bool(skill.revisit_prob * 0.5) {
            // A quick in-and-out loop in the same calyx.
            visit(cl, seg, depth + 0.3, 0.1, &mut moves);
        }
        for m in &moves[before..] {
            if let Move::Travel { from, to, .. } = m {
                travelled += (to - from).abs();
            }
        }
        at = branch;
        seen.push(seg);
    }
    moves
}

/// Key pose: position, distal look direction, local radius, nominal time.
#[derive(Debug, Clone, Copy)]
struct Key {
    p: V3,
    look: V3,
    radius: f64,
    tau: f64,
}

fn keys_from_moves(cl: &Centerline, moves: &[Move], skill: &Skill) -> Vec<Key> {
    const STEP_MM: f64 = 0.2;
    const LOOKAHEAD_MM: f64 = 1.5;
    /// Turns at a junction spread over this much travel on either side.
    const TURN_WINDOW_MM: f64 = 2.5;
    // (position, look, radius, pause before this key)
    let mut raw: Vec<(V3, V3, f64, f64)> = Vec::new();
    for m in moves {
        match *m {
            Move::Travel { seg, from, to } => {
                let len = cl.segments[seg].length_mm;
                let n = ((to - from).abs() / STEP_MM).ceil().max(1.0) as usize;
                for i in 0..=n {
                    let s = from + (to - from) * i as f64 / n as f64;
                    let (p, _, r) = along(cl, seg, s);
                    // Look ahead distally along the segment (and into the cup at its end).
                    let (ahead, tangent, _) = along(cl, seg, (s + LOOKAHEAD_MM).min(len));
                    let look = if (ahead - p).norm() > 0.3 {
                        (ahead - p).normalize()
                    } else {
                        tangent
                    };
                    raw.push((p, look, r, 0.0));
                }
            }
            Move::Dwell { s } => {
                if let Some(k) = raw.last().copied() {
                    raw.push((k.0, k.1, k.2, s));
                }
            }
        }
    }
    // Where the walk switches segments the look jumps; average it over nearby travel, so the
    // scope turns while it pulls back and advances instead of on the spot.
    let mut arc = Vec::with_capacity(raw.len());
    let mut acc = 0.0;
    for i in 0..raw.len() {
        if i > 0 {
            acc += (raw[i].0 - raw[i - 1].0).norm();
        }
        arc.push(acc);
    }
    let mut lo = 0usize;
    let mut hi = 0usize;
    let mut looks = Vec::with_capacity(raw.len());
    for i in 0..raw.len() {
        while arc[lo] < arc[i] - TURN_WINDOW_MM {
            lo += 1;
        }
        while hi + 1 < raw.len() && arc[hi + 1] <= arc[i] + TURN_WINDOW_MM {
            hi += 1;
        }
        let sum: V3 = raw[lo..=hi].iter().map(|k| k.1).sum();
        looks.push(if sum.norm() > 1e-6 {
            sum.normalize()
        } else {
            raw[i].1
        });
    }
    let mut keys: Vec<Key> = Vec::with_capacity(raw.len());
    for (i, (p, _, radius, pause)) in raw.iter().enumerate() {
        let look = looks[i];
        let tau = match keys.last() {
            None => 0.0,
            Some(k) => {
                let ds = (p - k.p).norm();
                let dth = k.look.angle(&look).to_degrees();
                // The scope bends while it advances: the slower of the two sets the pace.
                k.tau + (ds / skill.speed_mm_s).max(dth / skill.turn_deg_s) + pause
            }
        };
        keys.push(Key {
            p: *p,
            look,
            radius: *radius,
            tau,
        });
    }
    keys
}

/// Interpolate keys at nominal time `tau`.
fn key_at(keys: &[Key], tau: f64) -> (V3, V3, f64) {
    let i = keys.partition_point(|k| k.tau <= tau);
    if i == 0 {
        return (keys[0].p, keys[0].look, keys[0].radius);
    }
    if i >= keys.len() {
        let k = keys[keys.len() - 1];
        return (k.p, k.look, k.radius);
    }
    let (a, b) = (keys[i - 1], keys[i]);
    let f = ((tau - a.tau) / (b.tau - a.tau).max(1e-12)).clamp(0.0, 1.0);
    let look = slerp_dir(&a.look, &b.look, f);
    (
        a.p + (b.p - a.p) * f,
        look,
        a.radius + (b.radius - a.radius) * f,
    )
}

fn slerp_dir(a: &V3, b: &V3, f: f64) -> V3 {
    let ua = Unit::new_normalize(*a);
    let ub = Unit::new_normalize(*b);
    match ua.try_slerp(&ub, f, 1e-9) {
        Some(u) => u.into_inner(),
        // Opposite directions: turn through any perpendicular.
        None => {
            let axis = Unit::new_normalize(a.cross(&perp(a)));
            Rotation3::from_axis_angle(&axis, std::f64::consts::PI * f) * a
        }
    }
}

fn perp(d: &V3) -> V3 {
    let a = if d.x.abs() < 0.8 { V3::x() } else { V3::y() };
    d.cross(&a).normalize()
}

fn gaussian_smooth(xs: &[V3], sigma_samples: f64) -> Vec<V3> {
    let r = (3.0 * sigma_samples).ceil() as isize;
    let w: Vec<f64> = (-r..=r)
        .map(|i| (-(i as f64).powi(2) / (2.0 * sigma_samples * sigma_samples)).exp())
        .collect();
    let n = xs.len() as isize;
    (0..n)
        .map(|i| {
            let mut acc = V3::zeros();
            let mut ws = 0.0;
            for (j, wj) in (-r..=r).zip(&w) {
                let k = (i + j).clamp(0, n - 1) as usize;
                acc += xs[k] * *wj;
                ws += wj;
            }
            acc / ws
        })
        .collect()
}

/// A camera trajectory sampled at [`TRAJECTORY_HZ`]: camera-to-CT poses (COLMAP camera axes:
/// x right, y down, z forward).
#[derive(Debug, Clone)]
pub struct Trajectory {
    pub positions: Vec<V3>,
    pub rotations: Vec<UnitQuaternion<f64>>,
    /// Roll of the sudden-roll events at each sample (degrees; 0 outside events).
    pub event_roll_deg: Vec<f64>,
    pub duration_s: f64,
}

impl Trajectory {
    /// Pose at time `t` (clamped to the trajectory).
    pub fn at(&self, t: f64) -> (V3, UnitQuaternion<f64>) {
        let u = (t * TRAJECTORY_HZ).clamp(0.0, (self.positions.len() - 1) as f64);
        let i = (u.floor() as usize).min(self.positions.len() - 1);
        let j = (i + 1).min(self.positions.len() - 1);
        let f = u - i as f64;
        let p = self.positions[i] + (self.positions[j] - self.positions[i]) * f;
        let q = self.rotations[i]
            .try_slerp(&self.rotations[j], f, 1e-12)
            .unwrap_or(self.rotations[i]);
        (p, q)
    }

    pub fn event_roll_at(&self, t: f64) -> f64 {
        let i = ((t * TRAJECTORY_HZ).round() as usize).min(self.event_roll_deg.len() - 1);
        self.event_roll_deg[i]
    }
}

/// What to generate.
pub enum Plan {
    /// Every calyx but those at or below the `skip` segments (ids of the centerline's
    /// segments), at the reference skill's speed and turn rate times these scales.
    Reference {
        speed_scale: f64,
        turn_scale: f64,
        skip: Vec<usize>,
    },
    /// A query of `duration_s`, starting `start_back_mm` below the pelvis in the ureter.
    Query { duration_s: f64, start_back_mm: f64 },
}

/// Build a trajectory. `clearance_mm`: the camera is pushed at least this far inside the wall.
pub fn explore(
    anatomy: &Anatomy,
    skill: &Skill,
    plan: &Plan,
    rng: &mut ChaCha8Rng,
    clearance_mm: f64,
) -> Trajectory {
    let cl = &anatomy.centerline;
    let mut skill = skill.clone();
    let (moves, duration) = match plan {
        Plan::Reference {
            speed_scale,
            turn_scale,
            skip,
        } => {
            skill.speed_mm_s *= speed_scale;
            skill.turn_deg_s *= turn_scale;
            skill.dwell_s /= speed_scale;
            (reference_walk(cl, &skill, skip), f64::NAN)
        }
        Plan::Query {
            duration_s,
            start_back_mm,
        } => {
            let len = skill.speed_mm_s * duration_s * 1.6;
            (
                query_walk(cl, &skill, rng, *start_back_mm, len),
                *duration_s,
            )
        }
    };
    let keys = keys_from_moves(cl, &moves, &skill);
    let tau_end = keys.last().map(|k| k.tau).unwrap_or(0.0);

    // Real time -> nominal time through the speed factor.
    let dt = 1.0 / TRAJECTORY_HZ;
    let speed_noise = BandNoise::new(
        rng,
        skill.jerk_band_hz.0 * 0.5,
        skill.jerk_band_hz.1 * 0.5,
        5,
    );
    let n_darts_hint = (skill.darts_per_min * duration.max(0.0) / 60.0).round() as usize;
    let darts: Vec<(f64, f64)> = (0..n_darts_hint)
        .map(|_| {
            (
                rng.gen_range(0.05..0.95) * duration,
                rng.gen_range(0.3..0.6),
            )
        })
        .collect();
    let mut taus = Vec::new();
    let (mut t, mut tau) = (0.0f64, 0.0f64);
    loop {
        taus.push(tau.min(tau_end));
        let limit_reached = if duration.is_nan() {
            tau >= tau_end
        } else {
            t + dt > duration + 1e-9
        };
        if limit_reached {
            break;
        }
        let mut factor = 1.0 + skill.speed_var * speed_noise.at(t);
        for (t0, len) in &darts {
            if t >= *t0 && t < t0 + len {
                let x = (t - t0) / len;
                factor += 1.8 * (std::f64::consts::PI * x).sin();
            }
        }
        tau += factor.max(0.15) * dt;
        t += dt;
    }
    let n = taus.len();
    let duration_s = (n - 1) as f64 * dt;

    let base: Vec<(V3, V3, f64)> = taus.iter().map(|&s| key_at(&keys, s)).collect();
    let sigma = 0.12 * TRAJECTORY_HZ;
    let pos = gaussian_smooth(&base.iter().map(|b| b.0).collect::<Vec<_>>(), sigma);
    let looks: Vec<V3> = gaussian_smooth(&base.iter().map(|b| b.1).collect::<Vec<_>>(), sigma)
        .into_iter()
        .map(|l| l.normalize())
        .collect();

    // Perturbations.
    let (f_lo, f_hi) = skill.jerk_band_hz;
    let wob: Vec<BandNoise> = (0..2).map(|_| BandNoise::new(rng, f_lo, f_hi, 4)).collect();
    let gaze: Vec<BandNoise> = (0..2).map(|_| BandNoise::new(rng, f_lo, f_hi, 4)).collect();
    let roll_noise = BandNoise::new(rng, f_lo * 0.5, f_hi * 0.5, 4);
    let mut events: Vec<(f64, f64, f64, f64)> = Vec::new(); // start, ramp, hold, angle
    if !duration.is_nan() {
        let n_rolls =
            ((skill.rolls_per_min * duration / 60.0).round() as usize).max(skill.min_rolls);
        let slot = duration / n_rolls.max(1) as f64;
        for k in 0..n_rolls {
            // Short videos (tiny) keep most frames unrolled.
            let hold = rng
                .gen_range(skill.roll_hold_s.0..=skill.roll_hold_s.1)
                .min(0.25 * slot);
            let ramp = rng.gen_range(0.25..0.5);
            let span = (slot - hold - 2.0 * ramp).max(0.0);
            let start = k as f64 * slot + rng.gen_range(0.15..0.85) * span;
            let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            events.push((start, ramp, hold, sign * rng.gen_range(165.0..195.0)));
        }
    }
    let event_roll = |t: f64| -> f64 {
        let mut r = 0.0;
        for &(s, ramp, hold, ang) in &events {
            let smooth = |x: f64| {
                let x = x.clamp(0.0, 1.0);
                x * x * (3.0 - 2.0 * x)
            };
            let up = smooth((t - s) / ramp);
            let down = smooth((t - (s + ramp + hold)) / ramp);
            r += ang * (up - down);
        }
        r
    };

    // Parallel-transported camera "down" axis, so the image does not twist on its own.
    let mut down = perp(&looks[0]);
    if down.dot(&V3::new(0.0, 0.0, -1.0)) < 0.0 {
        down = -down;
    }
    let mut positions = Vec::with_capacity(n);
    let mut rotations = Vec::with_capacity(n);
    let mut event_roll_deg = Vec::with_capacity(n);
    for i in 0..n {
        let t = i as f64 * dt;
        let look = looks[i];
        down = (down - look * down.dot(&look)).normalize();
        let right = down.cross(&look);
        let r_local = base[i].2;
        let mut p =
            pos[i] + (right * wob[0].at(t) + down * wob[1].at(t)) * (skill.wobble_frac * r_local);
        let g = skill.gaze_jitter_deg.to_radians();
        let dir = (look + right * (g * gaze[0].at(t)) + down * (g * gaze[1].at(t))).normalize();
        // Keep the camera inside the lumen with some clearance.
        for _ in 0..8 {
            let d = anatomy.sdf(&p);
            if d < -clearance_mm {
                break;
            }
            let e = 1e-3;
            let grad = V3::new(
                anatomy.sdf(&(p + V3::x() * e)) - anatomy.sdf(&(p - V3::x() * e)),
                anatomy.sdf(&(p + V3::y() * e)) - anatomy.sdf(&(p - V3::y() * e)),
                anatomy.sdf(&(p + V3::z() * e)) - anatomy.sdf(&(p - V3::z() * e)),
            ) / (2.0 * e);
            p -= grad.normalize() * (d + clearance_mm + 0.05);
        }
        let ev = event_roll(t);
        let roll = (skill.roll_jitter_deg * roll_noise.at(t) + ev).to_radians();
        let dn = (down - dir * down.dot(&dir)).normalize();
        let rt = dn.cross(&dir);
        let m = Matrix3::from_columns(&[rt, dn, dir]);
        let base_rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        let q = base_rot * UnitQuaternion::from_axis_angle(&V3::z_axis(), roll);
        positions.push(p);
        rotations.push(q);
        event_roll_deg.push(ev);
    }
    Trajectory {
        positions,
        rotations,
        event_roll_deg,
        duration_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// In every preset's skills, a less experienced group moves at least as fast, as blurred and
    /// as abruptly as a more experienced one (the metrics' group differences rest on it).
    #[test]
    fn skill_groups_keep_their_order() {
        let groups = [SkillGroup::Expert, SkillGroup::HighPgy, SkillGroup::LowPgy];
        for skills in [Skill::for_group, Skill::for_bench] {
            let s: Vec<Skill> = groups.iter().map(|&g| skills(g)).collect();
            for w in s.windows(2) {
                let (a, b) = (&w[0], &w[1]);
                let pairs = [
                    ("speed", a.speed_mm_s, b.speed_mm_s),
                    ("turn", a.turn_deg_s, b.turn_deg_s),
                    ("wobble", a.wobble_frac, b.wobble_frac),
                    ("gaze jitter", a.gaze_jitter_deg, b.gaze_jitter_deg),
                    ("roll jitter", a.roll_jitter_deg, b.roll_jitter_deg),
                    ("speed variation", a.speed_var, b.speed_var),
                    ("revisits", a.revisit_prob, b.revisit_prob),
                    ("rolls", a.rolls_per_min, b.rolls_per_min),
                    ("darts", a.darts_per_min, b.darts_per_min),
                    ("shutter", a.shutter_s, b.shutter_s),
                ];
                for (what, x, y) in pairs {
                    assert!(
                        x <= y,
                        "{what}: {} {x} > {} {y}",
                        a.group.name(),
                        b.group.name()
                    );
                }
                assert!(a.dwell_s >= b.dwell_s, "dwell");
            }
        }
    }
}
