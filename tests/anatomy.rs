//! Calyx visitation and wall proximity (issue #20) on the tiny phantom's truth: RAUL's calyces
//! come from the centerline it extracts from the CT mesh, the truth's from the generator's own
//! tree; they are paired by their cup centres. No COLMAP: the trajectories are the truth's.

mod common;

use std::collections::BTreeSet;
use std::path::Path;

use nalgebra::Point3;
use raul::anatomy::{anatomy_metrics, centerline_from_file, CalyxMap, CalyxStatus};
use raul::config::AnatomicalFrame;
use raul::geometry::mesh::MeshSurface;
use raul::synth::truth::{read_poses, trajectory_at_frames};
use raul::trajectory::{Trajectory, TrajectoryFrame};
use serde_json::Value;

fn json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// The truth of `video` at 10 frames/s (the analysis rate).
fn truth_at_10fps(phantom: &Path, video: &str) -> Trajectory {
    let poses = read_poses(&phantom.join(format!("truth/{video}_poses.csv"))).unwrap();
    let n = (poses.last().unwrap().t_s * 10.0).floor() as usize + 1;
    let frames = Trajectory::new(
        (0..n)
            .map(|i| TrajectoryFrame {
                frame: format!("{i:06}.png"),
                t_s: i as f64 / 10.0,
                localization: None,
            })
            .collect(),
    );
    trajectory_at_frames(&poses, &frames).unwrap()
}

/// RAUL's calyx map of the phantom, and for each truth calyx the RAUL calyx at its cup.
fn calyces(phantom: &Path) -> (CalyxMap, MeshSurface, Vec<usize>) {
    let mesh = phantom.join("ct/surface.ply");
    // As the metrics do: the calyces from the inscribed tree (`anatomy/calyx_tree.json`).
    let options = raul::anatomy::CenterlineOptions {
        paths: raul::anatomy::CenterlinePaths::Inscribed,
        ..Default::default()
    };
    let centerline = centerline_from_file(&mesh, None, &options).unwrap();
    let map = CalyxMap::new(
        &centerline,
        raul::anatomy::AnatomyOptions::default().calyx_entry,
        AnatomicalFrame::Ras,
    );
    let tc = json(&phantom.join("truth/centerline.json"));
    let pairing: Vec<usize> = tc["calyx_tips"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            let p = &tc["nodes"][i.as_u64().unwrap() as usize]["position_mm"];
            let t = Point3::new(
                p[0].as_f64().unwrap(),
                p[1].as_f64().unwrap(),
                p[2].as_f64().unwrap(),
            );
            let (k, d) = map
                .calyces
                .iter()
                .enumerate()
                .map(|(k, c)| (k, (Point3::from(c.tip_mm) - t).norm()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            assert!(
                d < 3.0,
                "no RAUL calyx within 3 mm of truth cup {i}: {d:.2} mm"
            );
            k
        })
        .collect();
    let distinct: BTreeSet<usize> = pairing.iter().copied().collect();
    assert_eq!(
        distinct.len(),
        pairing.len(),
        "one RAUL calyx per truth cup: {pairing:?}"
    );
    assert_eq!(map.calyces.len(), pairing.len());
    (map, surface_of(&mesh), pairing)
}

fn surface_of(mesh: &Path) -> MeshSurface {
    MeshSurface::read(mesh).unwrap()
}

/// The truth's visited calyces of `video`, as RAUL calyx indices.
fn truth_visited(phantom: &Path, video: &str, pairing: &[usize]) -> BTreeSet<usize> {
    let t = json(&phantom.join(format!("truth/{video}_calyces.json")));
    t["calyces"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| !c["visits"].as_array().unwrap().is_empty())
        .map(|c| pairing[c["calyx"].as_u64().unwrap() as usize])
        .collect()
}

#[test]
fn the_truth_of_each_tiny_query_gives_the_truths_visited_calyces() {
    let phantom = common::tiny_phantom();
    let (map, surface, pairing) = calyces(&phantom);
    for video in ["p01", "p02"] {
        let traj = truth_at_10fps(&phantom, video);
        let (m, places) = anatomy_metrics(&traj, &map, Some(&surface), &Default::default());
        let got: BTreeSet<usize> = m
            .calyces
            .iter()
            .enumerate()
            .filter(|(_, c)| c.status == CalyxStatus::Visited)
            .map(|(k, _)| k)
            .collect();
        let want = truth_visited(&phantom, video, &pairing);
        println!(
            "{video}: visited {:?} (truth {:?}), order {:?}, wall min {:?} mm",
            got,
            want,
            m.order,
            m.wall.as_ref().and_then(|w| w.min_mm)
        );
        assert_eq!(got, want, "{video}");
        // Fully localized: nothing is unknown; every frame has a place and a wall distance
        // inside the lumen's size.
        assert_eq!(m.calyces_unknown, 0);
        assert_eq!(places.len(), traj.frames.len());
        assert!(places
            .iter()
            .all(|p| p.wall_mm.is_some_and(|w| (0.0..10.0).contains(&w))));
    }
}

#[test]
fn a_calyx_whose_frames_are_lost_is_unknown_not_missed() {
    let phantom = common::tiny_phantom();
    let (map, surface, pairing) = calyces(&phantom);
    let mut checked = 0;
    for video in ["p01", "p02"] {
        let full = truth_at_10fps(&phantom, video);
        for k in truth_visited(&phantom, video, &pairing) {
            // Drop every frame inside calyx k (and 0.2 s either side).
            let inside: Vec<f64> = full
                .frames
                .iter()
                .filter(|f| {
                    let c = f.localization.unwrap().camera_to_ct.unwrap().center();
                    map.calyx_at(&map.locate(&c).unwrap())
                        .is_some_and(|(j, _)| j == k)
                })
                .map(|f| f.t_s)
                .collect();
            let mut traj = full.clone();
            for f in &mut traj.frames {
                if inside.iter().any(|t| (f.t_s - t).abs() <= 0.2) {
                    f.localization = None;
                }
            }
            let (m, _) = anatomy_metrics(&traj, &map, Some(&surface), &Default::default());
            let c = &m.calyces[k];
            println!(
                "{video}: {} ({}) without its {} frames: {} through {:?}",
                c.id,
                c.name,
                inside.len(),
                c.status.as_str(),
                c.gaps
            );
            assert_eq!(c.status, CalyxStatus::Unknown, "{video} {}", c.id);
            assert!(!c.gaps.is_empty());
            checked += 1;
        }
    }
    assert!(checked > 0, "the tiny queries visit no calyx");
}
