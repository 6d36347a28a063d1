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
use serde::{Deserialize, Serialize};

use super::anatomy::{Anatomy, Centerline, SegmentKind};
use super::noise::BandNoise;

type V3 = Vector3<f64>;

/// Internal sampling rate of trajectories.
pub const TRAJECTORY_HZ: f64 = 100.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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
#[derive(Debug, Clone, Serialize, Deserialize)]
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

impl Skill {
    /// How each group moves in the exploring presets (`demo`, `study`; issue #18), where the
    /// duration is an outcome of the [`ExplorationStyle`]. Calibrated with it against the
    /// paper's Table II on the truth trajectories (README).
    ///
    /// Against the small presets' profiles: everyone moves faster between stops (the expert
    /// finishes a whole kidney in about 0.28 s per mm of centerline, as in the paper), and the
    /// wobble, gaze and roll noise reach higher frequencies (up to 3.5–4 Hz, below the 5 Hz
    /// Nyquist limit of 10 fps truth), which is where the jerk of a hand-held scope lies; the
    /// trainees' wobble is kept near the expert's, or its path length would swamp that of
    /// their detours. Measured with `examples/calibrate.rs` (README).
    pub fn for_exploration(group: SkillGroup) -> Skill {
        let base = Skill::for_group(group);
        match group {
            SkillGroup::Expert => Skill {
                speed_mm_s: 9.0,
                turn_deg_s: 80.0,
                jerk_band_hz: (0.4, 3.5),
                wobble_frac: 0.08,
                darts_per_min: 2.0,
                ..base
            },
            SkillGroup::HighPgy => Skill {
                speed_mm_s: 9.5,
                turn_deg_s: 85.0,
                jerk_band_hz: (0.5, 4.0),
                wobble_frac: 0.1,
                ..base
            },
            SkillGroup::LowPgy => Skill {
                speed_mm_s: 10.0,
                jerk_band_hz: (0.6, 4.0),
                wobble_frac: 0.1,
                ..base
            },
            SkillGroup::Reference => base,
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

/// How a trainee does the study's task, entering every calyx (DESIGN.md §8, issue #18): the
/// route and its detours, mistakes and pauses. Together with the [`Skill`]'s pace they make the
/// duration and path length of an exploration, which are outcomes, not inputs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExplorationStyle {
    /// Proficiency of this style ([`group_level`]: 0 expert, 1 high PGY, 2 low PGY).
    pub level: f64,
    /// Chance that the next infundibulum, and the order of its calyces, follow the planned
    /// route (pole to pole, calyces around the fan); otherwise one is picked at random among
    /// those not yet done, and its calyces are shuffled.
    pub planned: f64,
    /// Chance of overlooking a calyx of the infundibulum being explored: it is never entered.
    pub miss_prob: f64,
    /// Chance, before each calyx, of a wrong turn: partway into a neighbouring branch, and back.
    pub wrong_turn_prob: f64,
    /// Chance after each visit of going back to a calyx already visited.
    pub revisit_prob: f64,
    /// Chance after each visit of pulling back into the pelvis before the next calyx (a loop
    /// even when the next calyx is on the same infundibulum).
    pub pelvis_return_prob: f64,
    /// Chance of entering the same calyx again right after leaving it.
    pub reentry_prob: f64,
    /// Back-and-forth strokes inside a cup (inclusive range) and their length (mm).
    pub inspect_strokes: (usize, usize),
    pub stroke_mm: (f64, f64),
    /// How far short of the cup centre a visit stops, in cup radii.
    pub stop_short: (f64, f64),
    /// Pause in a cup, seconds.
    pub dwell_s: (f64, f64),
    /// Chance per travel longer than 3 mm of a stop-and-start: a pause, a small pull-back.
    pub hesitation_prob: f64,
    pub hesitation_s: (f64, f64),
    /// Gives up when the walk so far would take longer than this (nominal seconds, travel at
    /// the skill's speed plus pauses): the calyces not yet entered are missed.
    pub give_up_s: f64,
}

impl ExplorationStyle {
    /// The skill groups of the exploring presets (`demo`, `study`). Calibrated so that the
    /// metrics of the truth trajectories follow the paper's Table II (README, issue #18).
    pub fn for_group(group: SkillGroup) -> ExplorationStyle {
        match group {
            SkillGroup::Reference | SkillGroup::Expert => ExplorationStyle {
                level: 0.0,
                planned: 0.95,
                miss_prob: 0.0,
                wrong_turn_prob: 0.03,
                revisit_prob: 0.03,
                pelvis_return_prob: 0.0,
                reentry_prob: 0.05,
                inspect_strokes: (0, 1),
                stroke_mm: (0.8, 1.5),
                stop_short: (0.5, 0.9),
                dwell_s: (0.6, 1.2),
                hesitation_prob: 0.05,
                hesitation_s: (0.3, 0.6),
                give_up_s: 300.0,
            },
            SkillGroup::HighPgy => ExplorationStyle {
                level: 1.0,
                planned: 0.7,
                miss_prob: 0.03,
                wrong_turn_prob: 0.1,
                revisit_prob: 0.06,
                pelvis_return_prob: 0.08,
                reentry_prob: 0.1,
                inspect_strokes: (0, 2),
                stroke_mm: (1.0, 2.0),
                stop_short: (0.4, 0.9),
                dwell_s: (0.8, 1.4),
                hesitation_prob: 0.25,
                hesitation_s: (0.4, 0.9),
                give_up_s: 200.0,
            },
            SkillGroup::LowPgy => ExplorationStyle {
                level: 2.0,
                planned: 0.35,
                miss_prob: 0.1,
                wrong_turn_prob: 0.2,
                revisit_prob: 0.1,
                pelvis_return_prob: 0.1,
                reentry_prob: 0.25,
                inspect_strokes: (1, 2),
                stroke_mm: (1.0, 2.5),
                stop_short: (0.3, 0.9),
                dwell_s: (1.5, 2.8),
                hesitation_prob: 0.6,
                hesitation_s: (1.0, 2.5),
                // Rarely reached (nominal time runs ahead of the clock only in the longest
                // wanderings): the worst low-PGY explorations stop before every calyx is seen.
                give_up_s: 90.0,
            },
        }
    }
}

/// A trainee's proficiency on the scale of the exploring groups' profiles: 0 the expert, 1
/// high PGY, 2 low PGY. Participants of one group differ (the paper's SDs are a third to a
/// half of its means), so each exploration of the exploring presets is drawn at a level
/// around its group's, and its profiles are interpolated (or extrapolated, past the ends)
/// between the groups' ([`Skill::interpolate`], [`ExplorationStyle::interpolate`]).
pub fn group_level(group: SkillGroup) -> f64 {
    match group {
        SkillGroup::Reference | SkillGroup::Expert => 0.0,
        SkillGroup::HighPgy => 1.0,
        SkillGroup::LowPgy => 2.0,
    }
}

/// The two profiles around `level` and the fraction from the first to the second (below 0 or
/// above 1 past the ends).
fn bracket<T>(anchors: [&T; 3], level: f64) -> (&T, &T, f64) {
    if level < 1.0 {
        (anchors[0], anchors[1], level)
    } else {
        (anchors[1], anchors[2], level - 1.0)
    }
}

fn mix(a: f64, b: f64, f: f64) -> f64 {
    if f == 0.0 {
        a
    } else if f == 1.0 {
        b
    } else {
        a + (b - a) * f
    }
}

fn mix_min(a: f64, b: f64, f: f64, min: f64) -> f64 {
    mix(a, b, f).max(min)
}

fn mix_prob(a: f64, b: f64, f: f64) -> f64 {
    mix(a, b, f).clamp(0.0, 1.0)
}

fn mix_range(a: (f64, f64), b: (f64, f64), f: f64, min: f64) -> (f64, f64) {
    let lo = mix_min(a.0, b.0, f, min);
    (lo, mix(a.1, b.1, f).max(lo))
}

fn mix_count(a: usize, b: usize, f: f64) -> usize {
    mix(a as f64, b as f64, f).round().max(0.0) as usize
}

impl Skill {
    /// The pace of a trainee at proficiency `level` ([`group_level`]), labelled `group`:
    /// linear between the profiles `anchors` (expert, high PGY, low PGY), beyond them past
    /// the ends, clamped to valid values.
    pub fn interpolate(anchors: [&Skill; 3], group: SkillGroup, level: f64) -> Skill {
        let (a, b, f) = bracket(anchors, level);
        Skill {
            group,
            speed_mm_s: mix_min(a.speed_mm_s, b.speed_mm_s, f, 1.0),
            turn_deg_s: mix_min(a.turn_deg_s, b.turn_deg_s, f, 10.0),
            dwell_s: mix_min(a.dwell_s, b.dwell_s, f, 0.0),
            wobble_frac: mix_min(a.wobble_frac, b.wobble_frac, f, 0.0),
            gaze_jitter_deg: mix_min(a.gaze_jitter_deg, b.gaze_jitter_deg, f, 0.0),
            roll_jitter_deg: mix_min(a.roll_jitter_deg, b.roll_jitter_deg, f, 0.0),
            speed_var: mix(a.speed_var, b.speed_var, f).clamp(0.0, 0.9),
            jerk_band_hz: mix_range(a.jerk_band_hz, b.jerk_band_hz, f, 0.05),
            revisit_prob: mix_prob(a.revisit_prob, b.revisit_prob, f),
            rolls_per_min: mix_min(a.rolls_per_min, b.rolls_per_min, f, 0.0),
            min_rolls: mix_count(a.min_rolls, b.min_rolls, f),
            roll_hold_s: mix_range(a.roll_hold_s, b.roll_hold_s, f, 0.0),
            darts_per_min: mix_min(a.darts_per_min, b.darts_per_min, f, 0.0),
            shutter_s: mix_min(a.shutter_s, b.shutter_s, f, 0.001),
        }
    }

    /// [`Skill::for_exploration`] at proficiency `level`.
    pub fn for_exploration_level(group: SkillGroup, level: f64) -> Skill {
        let [e, h, l] = EXPLORING.map(Skill::for_exploration);
        Skill::interpolate([&e, &h, &l], group, level)
    }
}

impl ExplorationStyle {
    /// The style of a trainee at proficiency `level` ([`group_level`]): linear between the
    /// styles `anchors` (expert, high PGY, low PGY), beyond them past the ends, clamped.
    pub fn interpolate(anchors: [&ExplorationStyle; 3], level: f64) -> ExplorationStyle {
        let (a, b, f) = bracket(anchors, level);
        let strokes_lo = mix_count(a.inspect_strokes.0, b.inspect_strokes.0, f);
        ExplorationStyle {
            level,
            planned: mix_prob(a.planned, b.planned, f),
            miss_prob: mix_prob(a.miss_prob, b.miss_prob, f),
            wrong_turn_prob: mix_prob(a.wrong_turn_prob, b.wrong_turn_prob, f),
            revisit_prob: mix_prob(a.revisit_prob, b.revisit_prob, f),
            pelvis_return_prob: mix_prob(a.pelvis_return_prob, b.pelvis_return_prob, f),
            reentry_prob: mix_prob(a.reentry_prob, b.reentry_prob, f),
            inspect_strokes: (
                strokes_lo,
                mix_count(a.inspect_strokes.1, b.inspect_strokes.1, f).max(strokes_lo),
            ),
            stroke_mm: mix_range(a.stroke_mm, b.stroke_mm, f, 0.1),
            stop_short: mix_range(a.stop_short, b.stop_short, f, 0.0),
            dwell_s: mix_range(a.dwell_s, b.dwell_s, f, 0.0),
            hesitation_prob: mix_prob(a.hesitation_prob, b.hesitation_prob, f),
            hesitation_s: mix_range(a.hesitation_s, b.hesitation_s, f, 0.0),
            give_up_s: mix_min(a.give_up_s, b.give_up_s, f, 30.0),
        }
    }

    /// [`ExplorationStyle::for_group`] at proficiency `level`.
    pub fn at_level(level: f64) -> ExplorationStyle {
        let [e, h, l] = EXPLORING.map(ExplorationStyle::for_group);
        ExplorationStyle::interpolate([&e, &h, &l], level)
    }
}

/// The groups whose profiles anchor the proficiency scale, in its order.
pub const EXPLORING: [SkillGroup; 3] =
    [SkillGroup::Expert, SkillGroup::HighPgy, SkillGroup::LowPgy];

/// What an exploration planned and did (`truth/<id>_calyces.json`, `plan`). Segment ids are
/// those of `truth/centerline.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct WalkLog {
    /// Calyx segments in the order the trainee meant to visit them.
    pub planned_order: Vec<usize>,
    /// Calyx segments overlooked on the way (never headed for).
    pub overlooked: Vec<usize>,
    /// Calyx segments not reached because the trainee gave up.
    pub abandoned: Vec<usize>,
    pub gave_up: bool,
    pub wrong_turns: usize,
    pub revisits: usize,
    pub reentries: usize,
    pub pelvis_returns: usize,
    pub hesitations: usize,
    pub inspect_strokes: usize,
}

fn range_f(rng: &mut ChaCha8Rng, r: (f64, f64)) -> f64 {
    if r.1 > r.0 {
        rng.gen_range(r.0..r.1)
    } else {
        r.0
    }
}

/// Nominal seconds of `moves` (travel at `speed`, plus pauses; turns left out).
fn nominal_s(moves: &[Move], speed_mm_s: f64) -> f64 {
    moves
        .iter()
        .map(|m| match *m {
            Move::Travel { from, to, .. } => (to - from).abs() / speed_mm_s,
            Move::Dwell { s } => s,
        })
        .sum()
}

/// Into calyx `seg`, look around the cup (strokes back and forth, pauses), and out again to
/// its branch.
fn inspect(
    cl: &Centerline,
    seg: usize,
    style: &ExplorationStyle,
    rng: &mut ChaCha8Rng,
    brief: bool,
    log: &mut WalkLog,
    moves: &mut Vec<Move>,
) {
    let sg = &cl.segments[seg];
    let rc = *sg.radii_mm.last().unwrap_or(&2.5);
    let stop = (sg.length_mm - rc * range_f(rng, style.stop_short)).max(sg.length_mm * 0.6);
    moves.push(Move::Travel {
        seg,
        from: 0.0,
        to: stop,
    });
    let dwell = range_f(rng, style.dwell_s);
    if brief {
        moves.push(Move::Dwell { s: 0.5 * dwell });
    } else {
        moves.push(Move::Dwell { s: dwell });
        let strokes = rng.gen_range(style.inspect_strokes.0..=style.inspect_strokes.1);
        for _ in 0..strokes {
            let back = (stop - range_f(rng, style.stroke_mm)).max(0.5 * stop);
            moves.push(Move::Travel {
                seg,
                from: stop,
                to: back,
            });
            moves.push(Move::Travel {
                seg,
                from: back,
                to: stop,
            });
            moves.push(Move::Dwell { s: 0.3 * dwell });
        }
        log.inspect_strokes += strokes;
    }
    moves.push(Move::Travel {
        seg,
        from: stop,
        to: 0.0,
    });
}

/// A wrong turn on the way from node `at` to calyx `target`: partway into a sibling calyx or
/// a sibling infundibulum of the target's, and back to where it branches off.
fn wrong_turn(
    cl: &Centerline,
    at: usize,
    target: usize,
    rng: &mut ChaCha8Rng,
    moves: &mut Vec<Move>,
) -> usize {
    let branch = cl.segments[target].from;
    let mut candidates: Vec<usize> = cl
        .child_segments(branch)
        .filter(|s| s.id != target)
        .map(|s| s.id)
        .collect();
    if let Some(parent) = cl.parent_segment(branch) {
        candidates.extend(
            cl.child_segments(parent.from)
                .filter(|s| s.to != branch)
                .map(|s| s.id),
        );
    }
    let Some(&wrong) = candidates.choose(rng) else {
        return at;
    };
    let from = cl.segments[wrong].from;
    route(cl, at, from, moves);
    let depth = cl.segments[wrong].length_mm * rng.gen_range(0.25..0.5);
    moves.push(Move::Travel {
        seg: wrong,
        from: 0.0,
        to: depth,
    });
    moves.push(Move::Dwell {
        s: rng.gen_range(0.2..0.6),
    });
    moves.push(Move::Travel {
        seg: wrong,
        from: depth,
        to: 0.0,
    });
    from
}

/// Stop-and-start: a travel longer than 3 mm is, by chance, interrupted by a pause and a
/// small pull-back.
fn add_hesitations(
    moves: Vec<Move>,
    style: &ExplorationStyle,
    rng: &mut ChaCha8Rng,
    log: &mut WalkLog,
) -> Vec<Move> {
    let mut out = Vec::with_capacity(moves.len());
    for m in moves {
        match m {
            Move::Travel { seg, from, to }
                if (to - from).abs() > 3.0 && rng.gen_bool(style.hesitation_prob) =>
            {
                let mid = from + (to - from) * rng.gen_range(0.3..0.7);
                let back = mid - (to - from).signum() * rng.gen_range(0.5..1.5);
                let back = back.clamp(from.min(to), from.max(to));
                out.push(Move::Travel { seg, from, to: mid });
                out.push(Move::Dwell {
                    s: range_f(rng, style.hesitation_s),
                });
                out.push(Move::Travel {
                    seg,
                    from: mid,
                    to: back,
                });
                out.push(Move::Travel {
                    seg,
                    from: back,
                    to,
                });
                log.hesitations += 1;
            }
            other => out.push(other),
        }
    }
    out
}

/// An exploration: up the ureter into the pelvis, then infundibulum by infundibulum into
/// every calyx, in the manner of `style`, and back to the pelvis.
fn exploration_walk(
    cl: &Centerline,
    skill: &Skill,
    style: &ExplorationStyle,
    rng: &mut ChaCha8Rng,
    start_back_mm: f64,
) -> (Vec<Move>, WalkLog) {
    let mut log = WalkLog::default();
    let mut moves = Vec::new();
    let ureter = 0usize;
    let lu = cl.segments[ureter].length_mm;
    moves.push(Move::Travel {
        seg: ureter,
        from: (lu - start_back_mm).max(0.0),
        to: lu,
    });
    let pelvis = cl.segments[ureter].to;
    // The plan: calyces grouped by the node they branch from, pole to pole.
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for seg in calyx_segments_dfs(cl) {
        match groups.last_mut() {
            Some(g) if cl.segments[g[0]].from == cl.segments[seg].from => g.push(seg),
            _ => groups.push(vec![seg]),
        }
    }
    if rng.gen_bool(0.5) {
        groups.reverse();
    }
    log.planned_order = groups.iter().flatten().copied().collect();
    let mut at = pelvis;
    let mut visited: Vec<usize> = Vec::new();
    while !groups.is_empty() {
        let g = if rng.gen_bool(style.planned) {
            0
        } else {
            rng.gen_range(0..groups.len())
        };
        let mut calyces = groups.remove(g);
        if !rng.gen_bool(style.planned) {
            calyces.shuffle(rng);
        }
        for (k, &seg) in calyces.iter().enumerate() {
            if nominal_s(&moves, skill.speed_mm_s) > style.give_up_s {
                log.gave_up = true;
                log.abandoned.extend(&calyces[k..]);
                log.abandoned.extend(groups.iter().flatten());
                groups.clear();
                break;
            }
            if rng.gen_bool(style.miss_prob) {
                log.overlooked.push(seg);
                continue;
            }
            if rng.gen_bool(style.wrong_turn_prob) {
                at = wrong_turn(cl, at, seg, rng, &mut moves);
                log.wrong_turns += 1;
            }
            let branch = cl.segments[seg].from;
            route(cl, at, branch, &mut moves);
            inspect(cl, seg, style, rng, false, &mut log, &mut moves);
            at = branch;
            visited.push(seg);
            if rng.gen_bool(style.reentry_prob) {
                inspect(cl, seg, style, rng, true, &mut log, &mut moves);
                log.reentries += 1;
            }
            if visited.len() > 1 && rng.gen_bool(style.revisit_prob) {
                let earlier = visited[rng.gen_range(0..visited.len() - 1)];
                let b = cl.segments[earlier].from;
                route(cl, at, b, &mut moves);
                inspect(cl, earlier, style, rng, true, &mut log, &mut moves);
                at = b;
                log.revisits += 1;
            }
            if at != pelvis && rng.gen_bool(style.pelvis_return_prob) {
                route(cl, at, pelvis, &mut moves);
                at = pelvis;
                log.pelvis_returns += 1;
            }
        }
    }
    route(cl, at, pelvis, &mut moves);
    let moves = add_hesitations(moves, style, rng, &mut log);
    (moves, log)
}

/// One stay of the camera inside a calyx.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalyxVisit {
    pub enter_s: f64,
    pub exit_s: f64,
    /// Deepest point of the stay along the calyx segment (mm from its branch).
    pub max_depth_mm: f64,
}

/// The visits of one calyx.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalyxRecord {
    /// Index in `centerline.json`'s `calyx_tips`.
    pub calyx: usize,
    pub segment: usize,
    pub tip_node: usize,
    pub visits: Vec<CalyxVisit>,
}

/// Which calyx was entered when, from the camera positions of a trajectory
/// (`truth/<id>_calyces.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalyxVisits {
    pub rule: String,
    pub calyces: Vec<CalyxRecord>,
    /// Calyces (indices into `calyces`) in the order they were first entered.
    pub first_entry_order: Vec<usize>,
    /// Calyces never entered.
    pub missed: Vec<usize>,
    /// Entries of a calyx after its first.
    pub reentries: usize,
}

/// A camera is inside a calyx when the centerline point nearest to it lies on that calyx's
/// segment at least this fraction of the segment's length from its branch (past the neck).
pub const CALYX_ENTRY_FRACTION: f64 = 0.45;
/// Stays closer together than this are one visit (s).
pub const CALYX_VISIT_MERGE_S: f64 = 0.3;

/// Nearest point of the centerline to `p`: (segment, arc length along it, distance).
fn nearest_on_centerline(cl: &Centerline, p: &V3) -> (usize, f64, f64) {
    let mut best = (0usize, 0.0f64, f64::MAX);
    for sg in &cl.segments {
        let mut acc = 0.0;
        for w in sg.points_mm.windows(2) {
            let (a, b) = (V3::from(w[0]), V3::from(w[1]));
            let ab = b - a;
            let l = ab.norm();
            let f = if l > 1e-12 {
                ((p - a).dot(&ab) / (l * l)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let d = (a + ab * f - p).norm();
            if d < best.2 {
                best = (sg.id, acc + f * l, d);
            }
            acc += l;
        }
    }
    best
}

/// The calyx visits of `traj` (every sample at [`TRAJECTORY_HZ`]).
pub fn calyx_visits(cl: &Centerline, traj: &Trajectory) -> CalyxVisits {
    let dt = 1.0 / TRAJECTORY_HZ;
    let mut calyces: Vec<CalyxRecord> = cl
        .calyx_tips
        .iter()
        .enumerate()
        .map(|(k, &tip)| CalyxRecord {
            calyx: k,
            segment: cl.parent_segment(tip).map_or(usize::MAX, |s| s.id),
            tip_node: tip,
            visits: Vec::new(),
        })
        .collect();
    let mut open: Option<(usize, CalyxVisit)> = None;
    let close = |open: &mut Option<(usize, CalyxVisit)>, calyces: &mut Vec<CalyxRecord>| {
        if let Some((k, v)) = open.take() {
            let visits = &mut calyces[k].visits;
            match visits.last_mut() {
                Some(last) if v.enter_s - last.exit_s < CALYX_VISIT_MERGE_S => {
                    last.exit_s = v.exit_s;
                    last.max_depth_mm = last.max_depth_mm.max(v.max_depth_mm);
                }
                _ => visits.push(v),
            }
        }
    };
    for (i, p) in traj.positions.iter().enumerate() {
        let t = i as f64 * dt;
        let (seg, s, _) = nearest_on_centerline(cl, p);
        let inside = calyces.iter().position(|c| {
            c.segment == seg && s >= CALYX_ENTRY_FRACTION * cl.segments[seg].length_mm
        });
        match (inside, &mut open) {
            (Some(k), Some((ko, v))) if *ko == k => {
                v.exit_s = t;
                v.max_depth_mm = v.max_depth_mm.max(s);
            }
            (Some(k), _) => {
                close(&mut open, &mut calyces);
                open = Some((
                    k,
                    CalyxVisit {
                        enter_s: t,
                        exit_s: t,
                        max_depth_mm: s,
                    },
                ));
            }
            (None, _) => close(&mut open, &mut calyces),
        }
    }
    close(&mut open, &mut calyces);
    let mut first: Vec<(f64, usize)> = calyces
        .iter()
        .filter_map(|c| c.visits.first().map(|v| (v.enter_s, c.calyx)))
        .collect();
    first.sort_by(|a, b| a.0.total_cmp(&b.0));
    CalyxVisits {
        rule: format!(
            "the camera is inside a calyx while the nearest point of the centerline lies on \
             that calyx's segment at least {CALYX_ENTRY_FRACTION} of its length from the \
             branch (past the neck); stays less than {CALYX_VISIT_MERGE_S} s apart are one \
             visit; times in seconds of video time, sampled at {TRAJECTORY_HZ} Hz"
        ),
        missed: calyces
            .iter()
            .filter(|c| c.visits.is_empty())
            .map(|c| c.calyx)
            .collect(),
        reentries: calyces
            .iter()
            .map(|c| c.visits.len().saturating_sub(1))
            .sum(),
        first_entry_order: first.into_iter().map(|f| f.1).collect(),
        calyces,
    }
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
    /// What an exploration planned and did on the way (not for the reference and fixed-length
    /// queries).
    pub walk: Option<WalkLog>,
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
    /// A trainee doing the study's task: enter every calyx, starting `start_back_mm` below
    /// the pelvis, in the manner of `style`; the duration is an outcome.
    Explore {
        start_back_mm: f64,
        style: ExplorationStyle,
    },
}

/// Build a trajectory. `clearance_mm`: the camera is pushed at least this far inside the wall.
/// The draws from `rng` come in a fixed order (the walk, the time warp, the perturbations,
/// the rolls), so a seed gives the same trajectory.
pub fn explore(
    anatomy: &Anatomy,
    skill: &Skill,
    plan: &Plan,
    rng: &mut ChaCha8Rng,
    clearance_mm: f64,
) -> Trajectory {
    let cl = &anatomy.centerline;
    let (skill, moves, duration, walk_log) = plan_moves(cl, skill, plan, rng);
    let keys = keys_from_moves(cl, &moves, &skill);
    let tau_end = keys.last().map(|k| k.tau).unwrap_or(0.0);
    // Darts and rolls are spread over the query's length: the fixed duration of a query, the
    // nominal length of an exploration (its real length is known only after the time warp);
    // the reference has none.
    let events_s = match plan {
        Plan::Explore { .. } => tau_end,
        _ => duration,
    };
    let taus = time_warp(&skill, rng, duration, tau_end, events_s);
    let n = taus.len();
    let dt = 1.0 / TRAJECTORY_HZ;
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
    let rolls = roll_events(&skill, rng, events_s);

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
        let p =
            pos[i] + (right * wob[0].at(t) + down * wob[1].at(t)) * (skill.wobble_frac * r_local);
        let g = skill.gaze_jitter_deg.to_radians();
        let dir = (look + right * (g * gaze[0].at(t)) + down * (g * gaze[1].at(t))).normalize();
        let ev = event_roll(&rolls, t);
        let roll = (skill.roll_jitter_deg * roll_noise.at(t) + ev).to_radians();
        let dn = (down - dir * down.dot(&dir)).normalize();
        let rt = dn.cross(&dir);
        let m = Matrix3::from_columns(&[rt, dn, dir]);
        let base_rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        let q = base_rot * UnitQuaternion::from_axis_angle(&V3::z_axis(), roll);
        positions.push(inside_lumen(anatomy, p, clearance_mm));
        rotations.push(q);
        event_roll_deg.push(ev);
    }
    Trajectory {
        positions,
        rotations,
        event_roll_deg,
        duration_s,
        walk: walk_log,
    }
}

/// The plan's moves through the tree, with the skill it is done with (the reference's
/// scaled), its fixed duration (NaN: as long as the walk takes) and, for an exploration, what
/// the trainee did.
fn plan_moves(
    cl: &Centerline,
    skill: &Skill,
    plan: &Plan,
    rng: &mut ChaCha8Rng,
) -> (Skill, Vec<Move>, f64, Option<WalkLog>) {
    let mut skill = skill.clone();
    match plan {
        Plan::Reference {
            speed_scale,
            turn_scale,
            skip,
        } => {
            skill.speed_mm_s *= speed_scale;
            skill.turn_deg_s *= turn_scale;
            skill.dwell_s /= speed_scale;
            let moves = reference_walk(cl, &skill, skip);
            (skill, moves, f64::NAN, None)
        }
        Plan::Query {
            duration_s,
            start_back_mm,
        } => {
            let len = skill.speed_mm_s * duration_s * 1.6;
            let moves = query_walk(cl, &skill, rng, *start_back_mm, len);
            (skill, moves, *duration_s, None)
        }
        Plan::Explore {
            start_back_mm,
            style,
        } => {
            let (moves, log) = exploration_walk(cl, &skill, style, rng, *start_back_mm);
            (skill, moves, f64::NAN, Some(log))
        }
    }
}

/// Real time → nominal time (the walk's τ) at `TRAJECTORY_HZ` through a speed factor: band
/// noise plus darts (short bursts of speed) spread over `events_s`. Until `duration` (NaN:
/// until the walk's end `tau_end`).
fn time_warp(
    skill: &Skill,
    rng: &mut ChaCha8Rng,
    duration: f64,
    tau_end: f64,
    events_s: f64,
) -> Vec<f64> {
    let dt = 1.0 / TRAJECTORY_HZ;
    let speed_noise = BandNoise::new(
        rng,
        skill.jerk_band_hz.0 * 0.5,
        skill.jerk_band_hz.1 * 0.5,
        5,
    );
    let n_darts_hint = (skill.darts_per_min * events_s.max(0.0) / 60.0).round() as usize;
    let darts: Vec<(f64, f64)> = (0..n_darts_hint)
        .map(|_| {
            (
                rng.gen_range(0.05..0.95) * events_s,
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
    taus
}

/// A roll of the scope: (start, ramp, hold, angle in degrees).
type RollEvent = (f64, f64, f64, f64);

/// The ~180° rolls of a query or exploration, one per slot of `events_s` (none for the
/// reference, whose `events_s` is NaN).
fn roll_events(skill: &Skill, rng: &mut ChaCha8Rng, events_s: f64) -> Vec<RollEvent> {
    let mut events = Vec::new();
    if events_s.is_nan() {
        return events;
    }
    let n_rolls = ((skill.rolls_per_min * events_s / 60.0).round() as usize).max(skill.min_rolls);
    let slot = events_s / n_rolls.max(1) as f64;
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
    events
}

/// The roll of the events at time `t` (degrees): each ramps up smoothly, holds, ramps back.
fn event_roll(events: &[RollEvent], t: f64) -> f64 {
    let mut r = 0.0;
    for &(s, ramp, hold, ang) in events {
        let smooth = |x: f64| {
            let x = x.clamp(0.0, 1.0);
            x * x * (3.0 - 2.0 * x)
        };
        let up = smooth((t - s) / ramp);
        let down = smooth((t - (s + ramp + hold)) / ramp);
        r += ang * (up - down);
    }
    r
}

/// `p` pushed along the anatomy's SDF gradient until it is at least `clearance_mm` inside
/// the lumen (at most 8 steps).
fn inside_lumen(anatomy: &Anatomy, mut p: V3, clearance_mm: f64) -> V3 {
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
    p
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// In every preset's skills, a less experienced group moves at least as fast, as blurred and
    /// as abruptly as a more experienced one (the metrics' group differences rest on it).
    #[test]
    fn skill_groups_keep_their_order() {
        let groups = [SkillGroup::Expert, SkillGroup::HighPgy, SkillGroup::LowPgy];
        for skills in [Skill::for_group, Skill::for_bench, Skill::for_exploration] {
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

    /// The proficiency scale passes through the groups' profiles and runs between them.
    #[test]
    fn levels_interpolate_the_group_profiles() {
        for g in EXPLORING {
            let l = group_level(g);
            let a = serde_json::to_value(ExplorationStyle::at_level(l)).unwrap();
            let b = serde_json::to_value(ExplorationStyle::for_group(g)).unwrap();
            assert_eq!(a, b, "{}", g.name());
            let a = serde_json::to_value(Skill::for_exploration_level(g, l)).unwrap();
            let b = serde_json::to_value(Skill::for_exploration(g)).unwrap();
            assert_eq!(a, b, "{}", g.name());
        }
        let (e, h) = (
            ExplorationStyle::for_group(SkillGroup::Expert),
            ExplorationStyle::for_group(SkillGroup::HighPgy),
        );
        let m = ExplorationStyle::at_level(0.5);
        assert!((m.revisit_prob - 0.5 * (e.revisit_prob + h.revisit_prob)).abs() < 1e-12);
        // Past the expert: better still, never a negative chance.
        let s = ExplorationStyle::at_level(-0.5);
        assert!(s.planned >= e.planned && s.pelvis_return_prob == 0.0);
        assert!(s.hesitation_prob <= e.hesitation_prob && s.hesitation_prob >= 0.0);
        let k = Skill::for_exploration_level(SkillGroup::LowPgy, 2.6);
        assert_eq!(k.group, SkillGroup::LowPgy);
        assert!(k.jerk_band_hz.0 <= k.jerk_band_hz.1 && k.speed_var <= 0.9);
    }

    /// A less experienced group plans less and errs, loops and hesitates at least as often.
    #[test]
    fn exploration_styles_keep_their_order() {
        let groups = [SkillGroup::Expert, SkillGroup::HighPgy, SkillGroup::LowPgy];
        let s: Vec<ExplorationStyle> = groups
            .iter()
            .map(|&g| ExplorationStyle::for_group(g))
            .collect();
        for w in s.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            assert!(a.planned >= b.planned);
            for (what, x, y) in [
                ("miss", a.miss_prob, b.miss_prob),
                ("wrong turn", a.wrong_turn_prob, b.wrong_turn_prob),
                ("revisit", a.revisit_prob, b.revisit_prob),
                ("pelvis return", a.pelvis_return_prob, b.pelvis_return_prob),
                ("re-entry", a.reentry_prob, b.reentry_prob),
                ("hesitation", a.hesitation_prob, b.hesitation_prob),
                ("hesitation length", a.hesitation_s.1, b.hesitation_s.1),
                ("dwell", a.dwell_s.1, b.dwell_s.1),
            ] {
                assert!(x <= y, "{what}: {x} > {y}");
            }
            assert!(a.give_up_s >= b.give_up_s);
        }
    }

    fn explored(
        preset: crate::synth::Preset,
        phantom_seed: u64,
        group: SkillGroup,
        seed: u64,
    ) -> (Anatomy, Trajectory, CalyxVisits) {
        let anatomy = crate::synth::phantom_anatomy(preset, phantom_seed, 0).unwrap();
        let plan = Plan::Explore {
            start_back_mm: 4.0,
            style: ExplorationStyle::for_group(group),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let t = explore(
            &anatomy,
            &Skill::for_exploration(group),
            &plan,
            &mut rng,
            0.45,
        );
        let v = calyx_visits(&anatomy.centerline, &t);
        (anatomy, t, v)
    }

    /// The tiny phantom (the tests' seed 7): an expert exploration enters every calyx, with
    /// entry times in order; a seeded low-PGY one misses or re-enters at least one.
    #[test]
    fn an_expert_enters_every_calyx_and_a_low_pgy_trainee_misses_or_revisits() {
        use crate::synth::Preset;
        for seed in 1..=4 {
            let (anatomy, t, v) = explored(Preset::Tiny, 7, SkillGroup::Expert, seed);
            assert_eq!(v.calyces.len(), anatomy.calyx_count());
            assert!(v.missed.is_empty(), "seed {seed}: missed {:?}", v.missed);
            for c in &v.calyces {
                let first = c.visits[0];
                assert!(first.enter_s > 0.0 && first.exit_s > first.enter_s);
                assert!(first.exit_s <= t.duration_s + 1e-9);
                assert!(
                    first.max_depth_mm
                        >= CALYX_ENTRY_FRACTION * anatomy.centerline.segments[c.segment].length_mm
                );
            }
            assert_eq!(v.first_entry_order.len(), anatomy.calyx_count());
            let log = t.walk.as_ref().unwrap();
            assert!(log.overlooked.is_empty() && !log.gave_up);
        }
        let (_, t, v) = explored(Preset::Tiny, 7, SkillGroup::LowPgy, 3);
        println!(
            "low PGY seed 3: missed {:?}, re-entries {}",
            v.missed, v.reentries
        );
        assert!(!v.missed.is_empty() || v.reentries > 0);
        assert!(t.walk.unwrap().hesitations > 0);
    }

    /// A walked-out plan: the calyces planned are those of the tree, and an overlooked calyx
    /// is really never entered.
    #[test]
    fn overlooked_calyces_are_missed_in_the_truth() {
        use crate::synth::Preset;
        let mut seen_overlooked = 0;
        for seed in 0..12 {
            let (anatomy, t, v) = explored(Preset::Study, 11, SkillGroup::LowPgy, seed);
            let log = t.walk.unwrap();
            assert_eq!(log.planned_order.len(), anatomy.calyx_count());
            for seg in log.overlooked.iter().chain(&log.abandoned) {
                let c = v.calyces.iter().find(|c| c.segment == *seg).unwrap();
                // Passing by on the way to a sibling may dip into it; a deliberate visit would
                // not be missed. Overlooked calyces are missed unless a wrong turn or revisit
                // took the scope there.
                if log.wrong_turns == 0 && log.revisits == 0 {
                    assert!(
                        c.visits.is_empty(),
                        "seed {seed}: calyx {} entered",
                        c.calyx
                    );
                }
                seen_overlooked += 1;
            }
        }
        assert!(
            seen_overlooked > 0,
            "no overlooked calyx in 12 low-PGY explorations"
        );
    }
}
