//! Anatomy-aware metrics of one trajectory in the CT frame (issue #20): which calyces the scope
//! reached, in which order, how deep and for how long; and how close its tip came to the wall.
//!
//! **Visits.** Every localized frame is placed in a calyx or none ([`CalyxMap::calyx_at`]) and
//! on the centerline tree ([`CalyxMap::locate`]); a run of frames inside one calyx is a visit, and visits of a calyx less than `merge_s` apart
//! are one (as the synthetic truth counts them). Entry time is the first frame inside, exit the
//! last. A calyx is *inspected* when, from inside it, the scope looked towards its cup: the
//! optical axis within `inspect_angle_deg` of the direction to the cup's centre.
//!
//! **Gaps are not visits.** A calyx no localized frame was inside is *unknown* when some
//! stretch of unlocalized frames (a gap, or the start or the end of the video) was long enough
//! to go from the frame before it to where the calyx begins (`calyx_entry` along its branch
//! from the fork) and back to the frame after it along the tree at `max_speed_mm_s`;
//! otherwise it is *missed*. The gaps that could hold a visit are
//! listed.
//!
//! **Order and backtracking.** `order` lists the calyces by first entry; `reentries` counts the
//! entries after a calyx's first; `pelvis_crossings` the returns to the pelvis between visits
//! of two different calyces.
//!
//! **Wall proximity.** The tip is the camera centre moved `tip_offset_mm` along the optical
//! axis; its distance to the CT surface per frame, the time and the episodes (runs of
//! consecutive localized frames) closer than `wall_threshold_mm`, and the minimum per calyx.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::calyces::{CalyxMap, TreeLocation};
use crate::geometry::mesh::MeshSurface;
use crate::trajectory::Trajectory;

/// Options of the anatomy metrics (config `[anatomy]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AnatomyOptions {
    /// The scope is inside a calyx while the nearest point of the centerline tree lies on the
    /// calyx's end branch at least this fraction of the branch's length from its fork.
    pub calyx_entry: f64,
    /// Visits of one calyx closer in time than this are one visit (s).
    pub merge_s: f64,
    /// From inside a calyx, the cup counts as inspected when the optical axis points within
    /// this angle of the cup's centre (degrees).
    pub inspect_angle_deg: f64,
    /// The fastest the scope is assumed to move along the tree during a gap (mm/s): how far
    /// it could have gone while it was not localized. 12: above the fastest net displacement
    /// over 2 s of every synthetic trainee (p99 9.2, max 11.6 mm/s; bench seeds 2–4, study
    /// seed 2).
    pub max_speed_mm_s: f64,
    /// Closer to the wall than this counts as a contact (mm; a collision proxy).
    pub wall_threshold_mm: f64,
    /// The tip lies this far in front of the camera centre along the optical axis (mm).
    pub tip_offset_mm: f64,
    /// Inspected surface: the wall counts as seen from at most this far (mm)…
    pub inspect_max_distance_mm: f64,
    /// …and when the viewing ray meets it within this angle of its normal (degrees).
    pub inspect_max_incidence_deg: f64,
    /// Frames at most this often are used for the inspected surface (s; 0: none).
    pub inspect_every_s: f64,
}

impl Default for AnatomyOptions {
    fn default() -> Self {
        AnatomyOptions {
            calyx_entry: 0.55,
            merge_s: 0.3,
            inspect_angle_deg: 45.0,
            max_speed_mm_s: 12.0,
            wall_threshold_mm: 1.0,
            tip_offset_mm: 0.0,
            inspect_max_distance_mm: 20.0,
            inspect_max_incidence_deg: 75.0,
            inspect_every_s: 0.5,
        }
    }
}

/// What RAUL can say about one calyx.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CalyxStatus {
    Visited,
    Missed,
    /// Not seen inside, but a stretch without localization could have held a visit.
    Unknown,
}

impl CalyxStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            CalyxStatus::Visited => "visited",
            CalyxStatus::Missed => "missed",
            CalyxStatus::Unknown => "unknown",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Visit {
    pub enter_s: f64,
    pub exit_s: f64,
    /// Deepest point reached, as a fraction of the branch length from the fork.
    pub max_depth: f64,
}

/// A stretch of video without localization.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gap {
    pub start_s: f64,
    pub end_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalyxReport {
    pub id: String,
    pub name: String,
    /// The cup's centre (the centerline end), CT mm.
    pub tip_mm: [f64; 3],
    pub status: CalyxStatus,
    pub first_entry_s: Option<f64>,
    pub time_s: f64,
    pub entries: usize,
    pub max_depth: f64,
    pub inspected: bool,
    pub visits: Vec<Visit>,
    /// For an unknown calyx, the gaps that could have held a visit.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub gaps: Vec<Gap>,
    /// Closest the tip came to the wall while inside (mm).
    pub min_wall_mm: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WallProximity {
    pub threshold_mm: f64,
    pub tip_offset_mm: f64,
    pub min_mm: Option<f64>,
    pub median_mm: Option<f64>,
    /// Time closer than the threshold (localized frames, one frame interval each).
    pub close_s: f64,
    pub close_episodes: usize,
    /// Localized frames closer than the threshold.
    pub close_frames: usize,
}

/// The anatomy metrics of one trajectory (`metrics.json`'s `anatomy`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnatomyMetrics {
    pub calyces_total: usize,
    pub calyces_visited: usize,
    pub calyces_missed: usize,
    pub calyces_unknown: usize,
    pub calyces_inspected: usize,
    /// Calyx ids by first entry.
    pub order: Vec<String>,
    pub reentries: usize,
    pub pelvis_crossings: usize,
    pub calyces: Vec<CalyxReport>,
    pub wall: Option<WallProximity>,
    /// Which share of the wall the scope saw (with the CT surface and the camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inspected_surface: Option<super::inspected::InspectedSurface>,
    pub conventions: String,
}

/// Per localized frame: where it is (written to `anatomy.csv`).
#[derive(Debug, Clone, PartialEq)]
pub struct FramePlace {
    pub frame: String,
    pub t_s: f64,
    pub calyx: Option<usize>,
    pub depth: Option<f64>,
    pub in_pelvis: bool,
    pub wall_mm: Option<f64>,
}

pub const CONVENTIONS: &str = "calyx = end branch of the centerline tree; inside while the \
nearest point of the tree is on its branch at least calyx_entry of the branch length from the fork; depth = that fraction; visits < merge_s apart are one; unknown = not \
seen inside but a localization gap was long enough to reach the calyx's entry and back at \
max_speed_mm_s along the tree; \
inspected = optical axis within inspect_angle_deg of the cup centre from inside; wall distance \
from the tip (camera centre + tip_offset_mm along the optical axis) to the CT surface";

/// A localized frame placed on the tree.
struct Sample {
    t: f64,
    loc: TreeLocation,
    /// The calyx it is in, and how deep.
    calyx: Option<(usize, f64)>,
    /// From inside its calyx, looking into the cup.
    looks_in: bool,
    wall: Option<f64>,
}

/// A stretch without localization between the samples `before` and `after` (`None`: the start
/// or the end of the video).
struct GapRec {
    before: Option<usize>,
    after: Option<usize>,
    start: f64,
    end: f64,
}

/// The anatomy metrics of `traj` (CT poses; frames without one count as unlocalized), and
/// the place of every localized frame.
pub fn anatomy_metrics(
    traj: &Trajectory,
    map: &CalyxMap,
    surface: Option<&MeshSurface>,
    opts: &AnatomyOptions,
) -> (AnatomyMetrics, Vec<FramePlace>) {
    let dt = traj.frame_interval_s().unwrap_or(0.1);
    let (samples, places, gaps) = place_frames(traj, map, surface, opts);
    let visits = collect_visits(&samples, map.calyces.len(), opts.merge_s);
    let (order, reentries, pelvis_crossings) = order_and_crossings(&visits, &samples, map);
    let calyces: Vec<CalyxReport> = map
        .calyces
        .iter()
        .enumerate()
        .map(|(k, c)| {
            let vs = &visits.per_calyx[k];
            let possible = if vs.is_empty() {
                gaps_that_could_hide(k, &gaps, &samples, map, opts.max_speed_mm_s)
            } else {
                Vec::new()
            };
            let status = match (vs.is_empty(), possible.is_empty()) {
                (false, _) => CalyxStatus::Visited,
                (true, true) => CalyxStatus::Missed,
                (true, false) => CalyxStatus::Unknown,
            };
            CalyxReport {
                id: c.id.clone(),
                name: c.name.clone(),
                tip_mm: c.tip_mm,
                status,
                first_entry_s: vs.first().map(|v| v.enter_s),
                time_s: vs.iter().map(|v| v.exit_s - v.enter_s + dt).sum::<f64>() + 0.0,
                entries: vs.len(),
                max_depth: vs.iter().map(|v| v.max_depth).fold(0.0, f64::max),
                inspected: visits.inspected[k],
                visits: vs.clone(),
                gaps: possible,
                min_wall_mm: visits.min_wall[k],
            }
        })
        .collect();
    let wall = surface.map(|_| wall_proximity(&samples, dt, opts));
    let count = |st: CalyxStatus| calyces.iter().filter(|c| c.status == st).count();
    let metrics = AnatomyMetrics {
        calyces_total: map.calyces.len(),
        calyces_visited: count(CalyxStatus::Visited),
        calyces_missed: count(CalyxStatus::Missed),
        calyces_unknown: count(CalyxStatus::Unknown),
        calyces_inspected: calyces.iter().filter(|c| c.inspected).count(),
        order,
        reentries,
        pelvis_crossings,
        calyces,
        wall,
        inspected_surface: None,
        conventions: CONVENTIONS.to_string(),
    };
    (metrics, places)
}

/// Every localized frame on the tree (with its calyx, gaze and wall distance), its row of
/// `anatomy.csv`, and the stretches without localization between them.
fn place_frames(
    traj: &Trajectory,
    map: &CalyxMap,
    surface: Option<&MeshSurface>,
    opts: &AnatomyOptions,
) -> (Vec<Sample>, Vec<FramePlace>, Vec<GapRec>) {
    let mut samples: Vec<Sample> = Vec::new();
    let mut places = Vec::new();
    let mut gaps: Vec<GapRec> = Vec::new();
    let mut in_gap = false;
    let first_t = traj.frames.first().map_or(0.0, |f| f.t_s);
    let last_t = traj.frames.last().map_or(0.0, |f| f.t_s);
    // A gap ending before sample `after` (`None`: at the end of the video).
    let gap = |samples: &[Sample], after: Option<usize>, end: f64| {
        let before = samples.len().checked_sub(1);
        GapRec {
            before,
            after,
            start: before.map_or(first_t, |i| samples[i].t),
            end,
        }
    };
    for f in &traj.frames {
        let pose = f.localization.and_then(|l| l.camera_to_ct);
        let located = pose.and_then(|p| Some((p, map.locate(&p.center())?)));
        let Some((pose, loc)) = located else {
            in_gap = true;
            continue;
        };
        if std::mem::take(&mut in_gap) {
            gaps.push(gap(&samples, Some(samples.len()), f.t_s));
        }
        let c = pose.center();
        let z: Vector3<f64> = pose.rotation() * Vector3::z();
        let calyx = map.calyx_at(&loc);
        let looks_in = calyx.is_some_and(|(k, _)| {
            let to = Point3::from(map.calyces[k].tip_mm) - c;
            to.norm() < 1e-6
                || to.normalize().dot(&z).clamp(-1.0, 1.0).acos().to_degrees()
                    <= opts.inspect_angle_deg
        });
        let wall = surface.map(|s| s.distance(&(c + z * opts.tip_offset_mm)));
        places.push(FramePlace {
            frame: f.frame.clone(),
            t_s: f.t_s,
            calyx: calyx.map(|c| c.0),
            depth: calyx.map(|c| c.1),
            in_pelvis: map.in_pelvis(&loc),
            wall_mm: wall,
        });
        samples.push(Sample {
            t: f.t_s,
            loc,
            calyx,
            looks_in,
            wall,
        });
    }
    if in_gap {
        gaps.push(gap(&samples, None, last_t));
    }
    (samples, places, gaps)
}

/// The visits of every calyx, and the visits in time order.
struct Visits {
    per_calyx: Vec<Vec<Visit>>,
    inspected: Vec<bool>,
    min_wall: Vec<Option<f64>>,
    /// (calyx, index into its visits) of every visit, by entry time.
    in_order: Vec<(usize, usize)>,
}

/// Runs of samples inside one calyx, merged when less than `merge_s` apart.
fn collect_visits(samples: &[Sample], n_calyces: usize, merge_s: f64) -> Visits {
    let mut v = Visits {
        per_calyx: vec![Vec::new(); n_calyces],
        inspected: vec![false; n_calyces],
        min_wall: vec![None; n_calyces],
        in_order: Vec::new(),
    };
    let mut current: Option<usize> = None;
    for s in samples {
        let Some((k, depth)) = s.calyx else {
            current = None;
            continue;
        };
        v.inspected[k] |= s.looks_in;
        if let Some(w) = s.wall {
            v.min_wall[k] = Some(v.min_wall[k].map_or(w, |m: f64| m.min(w)));
        }
        let list = &mut v.per_calyx[k];
        let merged = current.is_none() && list.last().is_some_and(|l| s.t - l.exit_s < merge_s);
        match list.last_mut() {
            Some(last) if current == Some(k) || merged => {
                last.exit_s = s.t;
                last.max_depth = last.max_depth.max(depth);
            }
            _ => {
                list.push(Visit {
                    enter_s: s.t,
                    exit_s: s.t,
                    max_depth: depth,
                });
                v.in_order.push((k, list.len() - 1));
            }
        }
        current = Some(k);
    }
    v
}

/// Calyx ids by first entry, the entries after a first, and the returns to the pelvis between
/// visits of two different calyces (a localized frame in the pelvis between them).
fn order_and_crossings(
    visits: &Visits,
    samples: &[Sample],
    map: &CalyxMap,
) -> (Vec<String>, usize, usize) {
    let mut order: Vec<String> = Vec::new();
    let mut reentries = 0;
    for &(k, _) in &visits.in_order {
        let id = &map.calyces[k].id;
        if order.contains(id) {
            reentries += 1;
        } else {
            order.push(id.clone());
        }
    }
    let visit = |&(k, i): &(usize, usize)| &visits.per_calyx[k][i];
    let pelvis_crossings = visits
        .in_order
        .windows(2)
        .filter(|w| w[0].0 != w[1].0)
        .filter(|w| {
            let (from, to) = (visit(&w[0]).exit_s, visit(&w[1]).enter_s);
            samples
                .iter()
                .any(|s| s.t > from && s.t < to && map.in_pelvis(&s.loc))
        })
        .count();
    (order, reentries, pelvis_crossings)
}

/// The gaps long enough to go from the frame before them to where calyx `k` begins (its
/// entry on the branch: a visit has to get that far) and back to the frame after them along
/// the tree at `max_speed_mm_s`.
fn gaps_that_could_hide(
    k: usize,
    gaps: &[GapRec],
    samples: &[Sample],
    map: &CalyxMap,
    max_speed_mm_s: f64,
) -> Vec<Gap> {
    let entrance = map.entry_location(k);
    let way = |i: Option<usize>| i.map_or(0.0, |i| map.tree_distance(&samples[i].loc, &entrance));
    gaps.iter()
        .filter(|g| way(g.before) + way(g.after) <= max_speed_mm_s * (g.end - g.start))
        .map(|g| Gap {
            start_s: g.start,
            end_s: g.end,
        })
        .collect()
}

/// Closest, median, and the time and episodes closer than the threshold (a gap longer than
/// a frame or two ends an episode).
fn wall_proximity(samples: &[Sample], dt: f64, opts: &AnatomyOptions) -> WallProximity {
    let mut sorted: Vec<f64> = samples.iter().filter_map(|s| s.wall).collect();
    sorted.sort_by(f64::total_cmp);
    let mut episodes = 0;
    let mut close_frames = 0;
    let mut prev: Option<(bool, f64)> = None;
    for s in samples {
        let close = s.wall.is_some_and(|w| w < opts.wall_threshold_mm);
        let joined = prev.is_some_and(|(c, t)| c && s.t - t <= 2.5 * dt);
        if close {
            close_frames += 1;
            if !joined {
                episodes += 1;
            }
        }
        prev = Some((close, s.t));
    }
    WallProximity {
        threshold_mm: opts.wall_threshold_mm,
        tip_offset_mm: opts.tip_offset_mm,
        min_mm: sorted.first().copied(),
        median_mm: (!sorted.is_empty()).then(|| crate::stats::quantile_sorted(&sorted, 0.5)),
        close_s: close_frames as f64 * dt,
        close_episodes: episodes,
        close_frames,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anatomy::calyces::tests::y_tree;
    use crate::config::AnatomicalFrame;
    use crate::geometry::mesh::test_meshes::{capsule, marching_tetrahedra};
    use crate::synth::truth::{trajectory, TruthPose};
    use nalgebra::UnitQuaternion;

    /// Up the trunk of the Y to the fork, 7 mm into the upper arm looking along it, back to
    /// the fork; 10 frames/s at 5 mm/s.
    fn into_upper_arm() -> Vec<TruthPose> {
        let arm = Vector3::new(0.6, 0.0, 0.8);
        let fork = Point3::new(0.0, 0.0, 10.0);
        let mut pts: Vec<(Point3<f64>, Vector3<f64>)> = Vec::new();
        for k in 0..=20 {
            pts.push((Point3::new(0.0, 0.0, 0.5 * k as f64), Vector3::z()));
        }
        for k in 1..=14 {
            pts.push((fork + arm * (0.5 * k as f64), arm));
        }
        for k in (0..14).rev() {
            pts.push((fork + arm * (0.5 * k as f64), arm));
        }
        pts.iter()
            .enumerate()
            .map(|(i, (p, look))| TruthPose {
                frame: i,
                t_s: i as f64 * 0.1,
                position: *p,
                rotation: UnitQuaternion::rotation_between(&Vector3::z(), look)
                    .unwrap_or_else(UnitQuaternion::identity),
            })
            .collect()
    }

    #[test]
    fn a_visit_is_seen_with_its_entry_and_the_other_calyx_is_missed() {
        let map = CalyxMap::new(&y_tree(), 0.0, AnatomicalFrame::Ras);
        let poses = into_upper_arm();
        let (m, places) = anatomy_metrics(&trajectory(&poses), &map, None, &Default::default());
        assert_eq!(places.len(), poses.len());
        let c1 = &m.calyces[0];
        assert_eq!(c1.status, CalyxStatus::Visited);
        assert_eq!(c1.entries, 1);
        assert!(c1.inspected);
        // The ball of C1 (8 mm around its tip) reaches the fork: entered at the fork, 2.0 s.
        assert!((c1.first_entry_s.unwrap() - 2.0).abs() < 0.15, "{c1:?}");
        assert!(c1.max_depth > 0.8);
        assert_eq!(
            m.calyces[1].status,
            CalyxStatus::Missed,
            "{:?}",
            m.calyces[1]
        );
        assert_eq!(m.order, vec!["C1".to_string()]);
        assert_eq!(
            (m.calyces_visited, m.calyces_missed, m.calyces_unknown),
            (1, 1, 0)
        );
        assert!(m.wall.is_none());
    }

    #[test]
    fn a_calyx_entered_only_while_unlocalized_is_unknown_not_missed() {
        let map = CalyxMap::new(&y_tree(), 0.0, AnatomicalFrame::Ras);
        let mut traj = trajectory(&into_upper_arm());
        for f in traj.frames.iter_mut() {
            let c = f.localization.unwrap().camera_to_ct.unwrap().center();
            if map
                .calyx_at(&map.locate(&c).unwrap())
                .is_some_and(|(k, _)| k == 0)
            {
                f.localization = None;
            }
        }
        let (m, _) = anatomy_metrics(&traj, &map, None, &Default::default());
        let c1 = &m.calyces[0];
        assert_eq!(c1.status, CalyxStatus::Unknown, "{c1:?}");
        assert_eq!(c1.gaps.len(), 1);
        assert!(c1.gaps[0].end_s - c1.gaps[0].start_s > 2.0);
        // The same gap could as well have held C2 (it hangs from the same fork).
        assert_eq!(m.calyces[1].status, CalyxStatus::Unknown);
    }

    /// Up the trunk of the Y to z = 2 and back (4 s, 10 frames/s), frames `from..to` without
    /// localization.
    fn up_and_back_with_gap(from: usize, to: usize) -> Trajectory {
        let poses: Vec<TruthPose> = (0..=40)
            .map(|i| TruthPose {
                frame: i,
                t_s: i as f64 * 0.1,
                position: Point3::new(0.0, 0.0, 2.0 - (i as f64 * 0.1 - 2.0).abs()),
                rotation: UnitQuaternion::identity(),
            })
            .collect();
        let mut t = trajectory(&poses);
        for f in &mut t.frames[from..to] {
            f.localization = None;
        }
        t
    }

    #[test]
    fn a_gap_too_short_to_reach_a_calyx_leaves_it_missed() {
        let map = CalyxMap::new(&y_tree(), 0.0, AnatomicalFrame::Ras);
        // Up the trunk to z = 2 and back, 10 frames/s; the fork (both calyces' entrance) is
        // 8 mm on, 16 mm there and back.
        // 12 mm/s.
        let opts = AnatomyOptions::default();
        // 0.3 s without localization: 3.6 mm of budget for 16.3 mm, not enough.
        let (m, _) = anatomy_metrics(&up_and_back_with_gap(19, 21), &map, None, &opts);
        assert_eq!((m.calyces_missed, m.calyces_unknown), (2, 0));
        // 1.7 s: 20.4 mm for 17.7, enough to have gone to the fork and back.
        let (m, _) = anatomy_metrics(&up_and_back_with_gap(12, 28), &map, None, &opts);
        assert_eq!((m.calyces_missed, m.calyces_unknown), (0, 2));
        assert!((m.calyces[0].gaps[0].start_s - 1.1).abs() < 1e-9);
    }

    #[test]
    fn a_gap_must_reach_the_calyx_entry_not_only_its_fork() {
        // Entry half way along the 8 mm arms: 4 mm past the fork (z = 10).
        let map = CalyxMap::new(&y_tree(), 0.5, AnatomicalFrame::Ras);
        let opts = AnatomyOptions::default();
        // 1.7 s at 12 mm/s: 20.4 mm, enough for the fork and back (17.7) but not for the
        // entry and back (25.7).
        let (m, _) = anatomy_metrics(&up_and_back_with_gap(12, 28), &map, None, &opts);
        assert_eq!((m.calyces_missed, m.calyces_unknown), (2, 0));
        // 3.1 s: 37.2 mm for 27.1.
        let (m, _) = anatomy_metrics(&up_and_back_with_gap(5, 35), &map, None, &opts);
        assert_eq!((m.calyces_missed, m.calyces_unknown), (0, 2));
    }

    #[test]
    fn wall_distance_is_the_analytic_one_inside_a_capsule() {
        let (a, b, r) = (
            Point3::new(0.0, 0.0, -2.0),
            Point3::new(0.0, 0.0, 12.0),
            3.0,
        );
        let mesh = marching_tetrahedra(
            |p| capsule(p, &a, &b, r),
            Point3::new(-4.0, -4.0, -6.0),
            Point3::new(4.0, 4.0, 16.0),
            0.2,
        );
        let surface = MeshSurface::new(mesh);
        let map = CalyxMap::new(&y_tree(), 0.0, AnatomicalFrame::Ras);
        // Along the trunk, 0 to 2.7 mm off the axis; tip 1 mm ahead of the camera.
        let poses: Vec<TruthPose> = (0..=9)
            .map(|i| TruthPose {
                frame: i,
                t_s: i as f64 * 0.1,
                position: Point3::new(0.3 * i as f64, 0.0, 4.0),
                rotation: UnitQuaternion::identity(),
            })
            .collect();
        let opts = AnatomyOptions {
            tip_offset_mm: 1.0,
            ..Default::default()
        };
        let (m, places) = anatomy_metrics(&trajectory(&poses), &map, Some(&surface), &opts);
        for (p, pose) in places.iter().zip(&poses) {
            let want = r - pose.position.x;
            let got = p.wall_mm.unwrap();
            assert!(
                (got - want).abs() < 0.03,
                "{} mm off axis: {got} vs {want}",
                pose.position.x
            );
        }
        // Closer than 1 mm from 2.1 mm off the axis on: 3 frames, one episode.
        let w = m.wall.unwrap();
        assert_eq!((w.close_frames, w.close_episodes), (3, 1));
        assert!((w.min_mm.unwrap() - 0.3).abs() < 0.03);
    }
}
