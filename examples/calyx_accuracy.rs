//! Calyx visitation against the synthetic truth (issue #20's targets): for every query of the
//! given phantom folders (`raul synth` output; rendered or `--trajectories-only`), RAUL's calyx
//! statuses and entry times — from the truth trajectory itself (sampled at `--fps`, default 10,
//! the analysis rate) and, where the phantom's workspace has one, from RAUL's trajectory — are
//! compared with `truth/<id>_calyces.json`. Calyces are paired by their tips (RAUL's centerline
//! end nearest to each truth cup centre).
//!
//! A pair is right when both say visited, both say missed, or RAUL says unknown and the truth
//! entered the calyx only while RAUL had no localization. "Missed while localized" counts the
//! worst error: RAUL says missed and the truth entered the calyx at a localized frame.
//!
//! Wall proximity, where RAUL's trajectory exists: the truth's episodes closer than
//! `wall_threshold_mm` at RAUL's localized frames found by RAUL's within ±0.3 s (by how close
//! the truth came), RAUL's episodes the truth has, and RAUL's wall distance minus the truth's
//! per frame (mean, spread, frame-to-frame change).
//!
//! `cargo run --release --example calyx_accuracy -- PHANTOM_DIR... [--fps F]`
//!
//! Environment: `ENTRY=f` and `VMAX=v` override `[anatomy] calyx_entry` and `max_speed_mm_s`;
//! `DROP=c` also scores every truth trajectory with stretches lost down to coverage `c`
//! (three draws each; "missed but entered in a gap" must stay 0); `WAVEFRONT=1` takes the
//! calyces from the wavefront tree; `TIPS=1` prints each RAUL branch against the truth's (cup
//! centre and fork offsets, lengths, where RAUL's entry falls on the truth's segment). Without
//! a workspace, the tree computed from `ct/surface.*` is kept in
//! `PHANTOM_DIR/calyx_tree.cache.json` for the next run.

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use raul::anatomy::visits::{AnatomyMetrics, FramePlace};
use raul::anatomy::{anatomy_metrics, centerline_from_file, AnatomyOptions, CalyxMap, CalyxStatus};
use raul::config::AnatomicalFrame;
use raul::geometry::mesh::MeshSurface;
use raul::synth::truth::{read_poses, trajectory_at_frames};
use raul::trajectory::{Trajectory, TrajectoryFrame};
use serde_json::Value;

#[derive(Default)]
struct Tally {
    pairs: usize,
    right: usize,
    missed_while_localized: usize,
    /// RAUL says missed and the truth entered only while RAUL had no localization: a
    /// silent miss, what the gap rule must never give.
    missed_in_gap: usize,
    unknown_wrong: usize,
    visited_wrong: usize,
    entry_errors: Vec<f64>,
    wall_truth: usize,
    wall_found: usize,
    /// Per localized frame: the query's index (frame-to-frame changes are taken within a
    /// query only), the truth's wall distance and RAUL's minus it (mm).
    wall_errors: Vec<(usize, f64, f64)>,
    queries: usize,
    /// Episodes RAUL reports where the truth at its frames has none within ±0.3 s.
    wall_raul: usize,
    /// Per truth episode: the truth's closest distance in it (mm) and whether RAUL found it.
    wall_episode_depths: Vec<(f64, bool)>,
    wall_raul_true: usize,
    /// Pairs both call visited, and those with as many entries (visits) as the truth's.
    entries_pairs: usize,
    entries_equal: usize,
}

impl Tally {
    fn print(&self, what: &str) {
        let mut e = self.entry_errors.clone();
        e.sort_by(f64::total_cmp);
        let within = e.iter().filter(|x| **x <= 0.5).count();
        println!(
            "{what}: {} (query, calyx) pairs, {} right ({:.1}%); missed while localized {}, missed \
             but entered in a gap {}, unknown but truth missed {}, visited but truth missed {}; \
             entry time within 0.5 s {} of {} (median {:.2} s, max {:.2} s)",
            self.pairs,
            self.right,
            100.0 * self.right as f64 / self.pairs.max(1) as f64,
            self.missed_while_localized,
            self.missed_in_gap,
            self.unknown_wrong,
            self.visited_wrong,
            within,
            e.len(),
            e.get(e.len() / 2).copied().unwrap_or(f64::NAN),
            e.last().copied().unwrap_or(f64::NAN),
        );
        println!(
            "  entries: as many as the truth's in {} of {} calyces both call visited",
            self.entries_equal, self.entries_pairs
        );
        if self.wall_truth > 0 {
            println!(
                "  wall episodes < 1 mm of the truth trajectory found by this one: {} of {} ({:.0}%)",
                self.wall_found,
                self.wall_truth,
                100.0 * self.wall_found as f64 / self.wall_truth as f64
            );
        }
        if !self.wall_episode_depths.is_empty() {
            let bins = [(0.0, 0.5), (0.5, 0.8), (0.8, 1.0)];
            let parts: Vec<String> = bins
                .iter()
                .map(|(lo, hi)| {
                    let inb: Vec<bool> = self
                        .wall_episode_depths
                        .iter()
                        .filter(|(d, _)| *d >= *lo && *d < *hi)
                        .map(|(_, f)| *f)
                        .collect();
                    format!(
                        "closest {lo}–{hi} mm: {} of {}",
                        inb.iter().filter(|f| **f).count(),
                        inb.len()
                    )
                })
                .collect();
            println!(
                "  found by the truth's closest distance: {}",
                parts.join(", ")
            );
        }
        if self.wall_raul > 0 {
            println!(
                "  wall episodes < 1 mm of this trajectory that the truth has within ±0.3 s: {} of {} ({:.0}%)",
                self.wall_raul_true,
                self.wall_raul,
                100.0 * self.wall_raul_true as f64 / self.wall_raul as f64
            );
        }
        if !self.wall_errors.is_empty() {
            let stats = |near: f64| {
                let e: Vec<f64> = self
                    .wall_errors
                    .iter()
                    .filter(|w| w.1 < near)
                    .map(|w| w.2)
                    .collect();
                let n = e.len().max(1) as f64;
                let mean = e.iter().sum::<f64>() / n;
                let sd = (e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
                (e.len(), mean, sd)
            };
            // Frame to frame: jitter (what smoothing could remove) against a slow offset.
            let steps: Vec<f64> = self
                .wall_errors
                .windows(2)
                .filter(|w| w[0].0 == w[1].0)
                .map(|w| w[1].2 - w[0].2)
                .collect();
            let step_rms =
                (steps.iter().map(|d| d * d).sum::<f64>() / steps.len().max(1) as f64).sqrt();
            let (n, mean, sd) = stats(f64::INFINITY);
            let (n2, mean2, sd2) = stats(2.0);
            println!(
                "  wall distance, this trajectory minus the truth at its frames: {n} frames, mean {mean:+.3} mm, sd {sd:.3} mm, frame-to-frame change RMS {step_rms:.3} mm; where the truth is within 2 mm: {n2} frames, mean {mean2:+.3} mm, sd {sd2:.3} mm"
            );
        }
    }
}

/// Every `step`-th truth frame, as a trajectory of the analysis rate.
fn sampled(poses: &[raul::synth::truth::TruthPose], fps: f64) -> Trajectory {
    let t_end = poses.last().map_or(0.0, |p| p.t_s);
    let n = (t_end * fps).floor() as usize + 1;
    let frames = Trajectory::new(
        (0..n)
            .map(|i| TrajectoryFrame {
                frame: format!("{i:06}.png"),
                t_s: i as f64 / fps,
                localization: None,
            })
            .collect(),
    );
    trajectory_at_frames(poses, &frames).expect("truth covers its own span")
}

fn localized_at(traj: &Trajectory, t: f64) -> bool {
    // The frame nearest to t.
    traj.frames
        .iter()
        .min_by(|a, b| (a.t_s - t).abs().total_cmp(&(b.t_s - t).abs()))
        .is_some_and(|f| f.localization.and_then(|l| l.camera_to_ct).is_some())
}

#[allow(clippy::too_many_arguments)]
fn compare(
    tally: &mut Tally,
    label: &str,
    traj: &Trajectory,
    got: &AnatomyMetrics,
    truth: &Value,
    pairing: &[usize],
    verbose: bool,
) {
    for tc in truth["calyces"].as_array().into_iter().flatten() {
        let ti = tc["calyx"].as_u64().unwrap() as usize;
        let k = pairing[ti];
        let c = &got.calyces[k];
        let enters: Vec<f64> = tc["visits"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|v| v["enter_s"].as_f64())
            .collect();
        let exits: Vec<f64> = tc["visits"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|v| v["exit_s"].as_f64())
            .collect();
        let visited = !enters.is_empty();
        // Entered at a localized frame: some localized frame lies inside a truth visit.
        let seen = enters.iter().zip(&exits).any(|(&a, &b)| {
            traj.frames.iter().any(|f| {
                f.t_s >= a && f.t_s <= b && f.localization.and_then(|l| l.camera_to_ct).is_some()
            }) || localized_at(traj, a)
        });
        tally.pairs += 1;
        let right = match (c.status, visited) {
            (CalyxStatus::Visited, true) | (CalyxStatus::Missed, false) => true,
            (CalyxStatus::Unknown, true) => !seen,
            _ => false,
        };
        if right {
            tally.right += 1;
        }
        match (c.status, visited) {
            (CalyxStatus::Missed, true) if seen => tally.missed_while_localized += 1,
            (CalyxStatus::Missed, true) => tally.missed_in_gap += 1,
            (CalyxStatus::Unknown, false) => tally.unknown_wrong += 1,
            (CalyxStatus::Visited, false) => tally.visited_wrong += 1,
            _ => {}
        }
        if let (CalyxStatus::Visited, Some(t0), Some(r0)) =
            (c.status, enters.first(), c.first_entry_s)
        {
            tally.entry_errors.push((t0 - r0).abs());
            tally.entries_pairs += 1;
            if c.entries == enters.len() {
                tally.entries_equal += 1;
            }
        }
        if verbose || !right {
            println!(
                "  {label} truth calyx {ti} = {} ({}): truth {} {:?}, RAUL {} {:?}{}",
                c.id,
                c.name,
                if visited { "visited" } else { "missed" },
                enters
                    .iter()
                    .map(|t| (t * 100.0).round() / 100.0)
                    .collect::<Vec<_>>(),
                c.status.as_str(),
                c.visits
                    .iter()
                    .map(|v| (v.enter_s * 100.0).round() / 100.0)
                    .collect::<Vec<_>>(),
                if right { "" } else { "  <- wrong" }
            );
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut fps = 10.0;
    let mut verbose = false;
    let mut dirs = Vec::new();
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--fps" => {
                fps = args[i + 1].parse().unwrap();
                i += 1;
            }
            "-v" => verbose = true,
            d => dirs.push(PathBuf::from(d)),
        }
        i += 1;
    }
    let mut opts = AnatomyOptions::default();
    if let Ok(f) = std::env::var("ENTRY") {
        opts.calyx_entry = f.parse().unwrap();
    }
    if let Ok(v) = std::env::var("VMAX") {
        opts.max_speed_mm_s = v.parse().unwrap();
    }
    let mut on_truth = Tally::default();
    let mut on_raul = Tally::default();
    let mut on_dropped = Tally::default();
    // DROP=c: every truth trajectory also loses stretches (0.1–1 s or 2–8 s, at random)
    // down to coverage c, three times, to check the gap rule (no silent misses).
    let drop: Option<f64> = std::env::var("DROP").ok().map(|c| c.parse().unwrap());
    for dir in &dirs {
        let truth_dir = dir.join("truth");
        let ws_centerline = dir.join(if std::env::var("WAVEFRONT").is_ok() {
            "workspace/anatomy/centerline.json"
        } else {
            "workspace/anatomy/calyx_tree.json"
        });
        let mesh = ["ct/surface.ply", "ct/surface.stl"]
            .iter()
            .map(|m| dir.join(m))
            .find(|p| p.is_file())
            .expect("ct/surface.ply or .stl");
        let centerline = if ws_centerline.is_file() {
            serde_json::from_str(&std::fs::read_to_string(&ws_centerline).unwrap()).unwrap()
        } else {
            // The tree the metrics read the calyces from (`anatomy/calyx_tree.json`);
            // WAVEFRONT=1: the wavefront tree instead.
            let mut o = raul::anatomy::CenterlineOptions::default();
            if std::env::var("WAVEFRONT").is_err() {
                o.paths = raul::anatomy::CenterlinePaths::Inscribed;
            }
            let cache = dir.join(format!(
                "calyx_tree.cache{}.json",
                if std::env::var("WAVEFRONT").is_ok() {
                    "-wavefront"
                } else {
                    ""
                }
            ));
            if cache.is_file() {
                serde_json::from_str(&std::fs::read_to_string(&cache).unwrap()).unwrap()
            } else {
                let c = centerline_from_file(&mesh, None, &o).unwrap();
                std::fs::write(&cache, serde_json::to_string(&c).unwrap()).unwrap();
                c
            }
        };
        let surface = MeshSurface::read(&mesh).unwrap();
        let map = CalyxMap::new(&centerline, opts.calyx_entry, AnatomicalFrame::Ras);
        let tc: Value = serde_json::from_str(
            &std::fs::read_to_string(truth_dir.join("centerline.json")).unwrap(),
        )
        .unwrap();
        let point = |p: &Value| {
            Point3::new(
                p[0].as_f64().unwrap(),
                p[1].as_f64().unwrap(),
                p[2].as_f64().unwrap(),
            )
        };
        let node_pos = |n: u64| point(&tc["nodes"][n as usize]["position_mm"]);
        // Each truth calyx's tip node and the segment that ends there.
        let truth_tips: Vec<(u64, &Value)> = tc["calyx_tips"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| {
                let tip = i.as_u64().unwrap();
                let segment = tc["segments"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|s| s["to"].as_u64() == Some(tip))
                    .unwrap();
                (tip, segment)
            })
            .collect();
        let tips: Vec<Point3<f64>> = truth_tips.iter().map(|(t, _)| node_pos(*t)).collect();
        let truth_fork: Vec<Point3<f64>> = truth_tips
            .iter()
            .map(|(_, s)| node_pos(s["from"].as_u64().unwrap()))
            .collect();
        let truth_len: Vec<f64> = truth_tips
            .iter()
            .map(|(_, s)| s["length_mm"].as_f64().unwrap())
            .collect();
        let pairing: Vec<usize> = tips
            .iter()
            .map(|t| {
                (0..map.calyces.len())
                    .min_by(|&a, &b| {
                        let da = (Point3::from(map.calyces[a].tip_mm) - t).norm();
                        let db = (Point3::from(map.calyces[b].tip_mm) - t).norm();
                        da.total_cmp(&db)
                    })
                    .unwrap()
            })
            .collect();
        if std::env::var("TIPS").is_ok() {
            for (i, t) in tips.iter().enumerate() {
                let c = &map.calyces[pairing[i]];
                let tip = Point3::from(c.tip_mm);
                let fork = Point3::from(centerline.nodes[c.branch_node].position_mm);
                let u = (tip - fork).normalize();
                let off = t - tip;
                // RAUL's entry on the truth's calyx segment (the truth enters at 0.45 of it).
                let e = map.entry_location(pairing[i]);
                let node = &centerline.nodes[e.node];
                let b = Point3::from(node.position_mm);
                let a = node
                    .parent
                    .map_or(b, |p| Point3::from(centerline.nodes[p].position_mm));
                let entry = if (b - a).norm() > 0.0 {
                    a + (b - a).normalize() * e.offset_mm
                } else {
                    a
                };
                let (_, seg) = truth_tips[i];
                let pts: Vec<Point3<f64>> = seg["points_mm"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(point)
                    .collect();
                let (mut best, mut acc) = ((f64::MAX, 0.0), 0.0);
                for w in pts.windows(2) {
                    let ab = w[1] - w[0];
                    let l = ab.norm();
                    let f = if l > 0.0 {
                        ((entry - w[0]).dot(&ab) / (l * l)).clamp(0.0, 1.0)
                    } else {
                        0.0
                    };
                    let d = (w[0] + ab * f - entry).norm();
                    if d < best.0 {
                        best = (d, acc + f * l);
                    }
                    acc += l;
                }
                println!(
                    "  entry at {:.3} of the truth's segment ({:+.2} mm from its 0.45; {:.2} mm off it)",
                    best.1 / truth_len[i],
                    best.1 - 0.45 * truth_len[i],
                    best.0
                );
                println!(
                    "  tip offset {:.2} mm, along fork->tip {:+.2}, branch {:.2} (truth {:.2}), fork offset {:.2}, wall at RAUL tip {:.2}, at truth tip {:.2}",
                    off.norm(),
                    off.dot(&u),
                    c.length_mm,
                    truth_len[i],
                    (fork - truth_fork[i]).norm(),
                    surface.distance(&tip),
                    surface.distance(t)
                );
            }
        }
        println!(
            "{}: {} truth calyces, {} RAUL calyces, pairing {:?}",
            dir.display(),
            tips.len(),
            map.calyces.len(),
            pairing
        );
        let mut ids: Vec<String> = std::fs::read_dir(&truth_dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let n = e.file_name().to_string_lossy().into_owned();
                n.strip_suffix("_calyces.json").map(String::from)
            })
            .filter(|n| n != "reference")
            .collect();
        ids.sort();
        for id in &ids {
            let truth: Value = serde_json::from_str(
                &std::fs::read_to_string(truth_dir.join(format!("{id}_calyces.json"))).unwrap(),
            )
            .unwrap();
            let poses = read_poses(&truth_dir.join(format!("{id}_poses.csv"))).unwrap();
            let full = sampled(&poses, fps);
            let (m, _) = anatomy_metrics(&full, &map, Some(&surface), &opts);
            compare(
                &mut on_truth,
                &format!("{id} truth"),
                &full,
                &m,
                &truth,
                &pairing,
                verbose,
            );
            if let Some(coverage) = drop {
                let mut rng = ChaCha8Rng::seed_from_u64(
                    dir.to_string_lossy()
                        .bytes()
                        .chain(id.bytes())
                        .fold(17u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64)),
                );
                for run in 0..3 {
                    let lossy = drop_stretches(&full, coverage, &mut rng);
                    let (m, _) = anatomy_metrics(&lossy, &map, Some(&surface), &opts);
                    compare(
                        &mut on_dropped,
                        &format!("{id} dropped {run}"),
                        &lossy,
                        &m,
                        &truth,
                        &pairing,
                        verbose,
                    );
                }
            }
            let traj_path: &Path = &dir.join(format!("workspace/queries/{id}/trajectory.csv"));
            if traj_path.is_file() {
                let traj = Trajectory::read_csv(traj_path).unwrap();
                let (r, rp) = anatomy_metrics(&traj, &map, Some(&surface), &opts);
                compare(
                    &mut on_raul,
                    &format!("{id} RAUL"),
                    &traj,
                    &r,
                    &truth,
                    &pairing,
                    verbose,
                );
                // Wall episodes: those of the truth at RAUL's localized frames, found by RAUL's.
                let mut truth_at = trajectory_at_frames(&poses, &traj).unwrap();
                for (t, f) in truth_at.frames.iter_mut().zip(&traj.frames) {
                    if f.localization.and_then(|l| l.camera_to_ct).is_none() {
                        t.localization = None;
                    }
                }
                let (_, tp) = anatomy_metrics(&truth_at, &map, Some(&surface), &opts);
                let threshold = opts.wall_threshold_mm;
                let raul_close = close_times(&rp, threshold);
                for (t, closest) in wall_episodes(&tp, threshold) {
                    // A truth episode: found if RAUL is close within ±0.3 s of its start.
                    let found = raul_close.iter().any(|c| (c - t).abs() <= 0.3);
                    on_raul.wall_truth += 1;
                    on_raul.wall_found += found as usize;
                    on_raul.wall_episode_depths.push((closest, found));
                    if !found && verbose {
                        let near: Vec<String> = rp
                            .iter()
                            .filter(|r| (r.t_s - t).abs() <= 0.3)
                            .map(|r| format!("{:.1}s {:.2}", r.t_s, r.wall_mm.unwrap_or(f64::NAN)))
                            .collect();
                        println!(
                            "  {id}: truth wall episode at {t:.1} s (closest {closest:.2} mm) not found; RAUL within ±0.3 s: {}",
                            near.join(", ")
                        );
                    }
                }
                // And the other way: RAUL's episodes the truth at its frames has.
                let truth_close = close_times(&tp, threshold);
                for (t, _) in wall_episodes(&rp, threshold) {
                    on_raul.wall_raul += 1;
                    on_raul.wall_raul_true +=
                        truth_close.iter().any(|c| (c - t).abs() <= 0.3) as usize;
                }
                let truth_wall: std::collections::HashMap<&str, f64> = tp
                    .iter()
                    .filter_map(|p| p.wall_mm.map(|w| (p.frame.as_str(), w)))
                    .collect();
                let q = on_raul.queries;
                on_raul.queries += 1;
                for p in &rp {
                    if let (Some(w), Some(t)) = (p.wall_mm, truth_wall.get(p.frame.as_str())) {
                        on_raul.wall_errors.push((q, *t, w - t));
                    }
                }
            }
        }
    }
    on_truth.print("RAUL's rule on the truth trajectories");
    if on_dropped.pairs > 0 {
        on_dropped.print(&format!(
            "RAUL's rule on the truth trajectories with stretches lost (coverage {:.2}, 3 times)",
            drop.unwrap_or(1.0)
        ));
    }
    if on_raul.pairs > 0 {
        on_raul.print("RAUL's trajectories");
    }
}

/// `traj` with stretches of frames lost (0.1–1 s or 2–8 s long, equally often, anywhere)
/// until at most `coverage` of its frames are left.
fn drop_stretches(traj: &Trajectory, coverage: f64, rng: &mut ChaCha8Rng) -> Trajectory {
    let n = traj.frames.len();
    let dt = traj.frame_interval_s().unwrap_or(0.1);
    let target = ((1.0 - coverage) * n as f64).round() as usize;
    let mut keep = vec![true; n];
    let mut dropped = 0;
    for _ in 0..100_000 {
        if dropped >= target || n == 0 {
            break;
        }
        let len_s: f64 = if rng.gen_bool(0.5) {
            rng.gen_range(0.1..1.0)
        } else {
            rng.gen_range(2.0..8.0)
        };
        let len = ((len_s / dt).round() as usize).clamp(1, n);
        let start = rng.gen_range(0..=n - len);
        for k in &mut keep[start..start + len] {
            dropped += *k as usize;
            *k = false;
        }
    }
    Trajectory::new(
        traj.frames
            .iter()
            .zip(&keep)
            .map(|(f, &k)| {
                let mut f = f.clone();
                if !k {
                    f.localization = None;
                }
                f
            })
            .collect(),
    )
}

/// The times of the frames closer to the wall than `threshold` (mm).
fn close_times(places: &[FramePlace], threshold: f64) -> Vec<f64> {
    places
        .iter()
        .filter(|p| p.wall_mm.is_some_and(|w| w < threshold))
        .map(|p| p.t_s)
        .collect()
}

/// The wall episodes of `places`: runs of frames closer than `threshold` (mm) less than
/// 0.25 s apart, each as its start (s) and its closest distance (mm).
fn wall_episodes(places: &[FramePlace], threshold: f64) -> Vec<(f64, f64)> {
    let mut episodes: Vec<(f64, f64)> = Vec::new();
    let mut prev: Option<f64> = None;
    for p in places {
        let Some(w) = p.wall_mm.filter(|w| *w < threshold) else {
            continue;
        };
        match episodes.last_mut() {
            Some(last) if prev.is_some_and(|t| p.t_s - t <= 0.25) => last.1 = last.1.min(w),
            _ => episodes.push((p.t_s, w)),
        }
        prev = Some(p.t_s);
    }
    episodes
}
