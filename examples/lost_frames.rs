//! Where a localization loses its frames (issue #17, "report where the frames still lost are"):
//! every frame of every query of a synthetic phantom that RAUL localized (its workspace) is put,
//! from the truth, in the first of these classes that applies, and the table says how many
//! frames of each class there are and how many of them were lost:
//!
//! 1. `burst`: inside a turbid burst or another episode of `truth/appearance.json` (±0.2 s);
//! 2. `unseen`: no reference frame within 5 mm looks the same way (optical axes within 45°):
//!    a view the reference never had;
//! 3. `sideways`: the nearest such reference view is rolled by 45–135° about the optical axis
//!    against the frame (upright SIFT descriptors differ, and the rotated copies are 180°);
//! 4. `upside_down`: rolled by more than 135° (what the rotated copies are for);
//! 5. `fast`: the camera moves faster than 15 mm/s or turns faster than 60°/s (truth, ±0.1 s);
//! 6. `other`.
//!
//! `cargo run --release --example lost_frames -- PHANTOM_DIR [--variant NAME]`, where the
//! trajectory is `workspace/queries/<id>/trajectory.csv`, or with `--variant` the one in
//! `variants/NAME/`. No COLMAP; reads the truth and the trajectories only.

use std::path::{Path, PathBuf};

use nalgebra::{Point3, UnitQuaternion, Vector3};
use raul::synth::truth::{pose_at, read_poses, TruthPose};
use raul::trajectory::Trajectory;
use serde_json::Value;

const CLASSES: [&str; 6] = [
    "burst",
    "unseen",
    "sideways",
    "upside_down",
    "fast",
    "other",
];
const MARGIN_S: f64 = 0.2;
const NEAR_MM: f64 = 5.0;
const SAME_VIEW_DEG: f64 = 45.0;
const ROLL_DEG: f64 = 45.0;
const FAST_MM_S: f64 = 15.0;
const FAST_DEG_S: f64 = 60.0;

fn axis(q: &UnitQuaternion<f64>, v: Vector3<f64>) -> Vector3<f64> {
    q * v
}

/// Episodes of `id` in `appearance.json`: (start, end) in video seconds.
fn episodes(appearance: &Value, id: &str) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    for v in appearance.as_array().into_iter().flatten() {
        if v["id"] != id {
            continue;
        }
        for key in ["bursts", "episodes"] {
            for e in v["appearance"][key].as_array().into_iter().flatten() {
                if let (Some(a), Some(b)) = (e["start_s"].as_f64(), e["end_s"].as_f64()) {
                    out.push((a, b));
                }
            }
        }
    }
    out
}

/// The nearest reference view of a camera at `p` looking along `q`'s z: (angle between the
/// optical axes, roll about it) in degrees, among reference frames within `NEAR_MM`.
fn nearest_view(
    reference: &[TruthPose],
    p: &Point3<f64>,
    q: &UnitQuaternion<f64>,
) -> Option<(f64, f64)> {
    let z = axis(q, Vector3::z());
    let x = axis(q, Vector3::x());
    reference
        .iter()
        .filter(|r| (r.position - p).norm() <= NEAR_MM)
        .map(|r| {
            let rz = axis(&r.rotation, Vector3::z());
            let view = z.dot(&rz).clamp(-1.0, 1.0).acos().to_degrees();
            // Roll: the angle between the x axes once the reference's is carried onto this
            // frame's optical axis by the shortest arc.
            let carry =
                UnitQuaternion::rotation_between(&rz, &z).unwrap_or_else(UnitQuaternion::identity);
            let rx = carry * axis(&r.rotation, Vector3::x());
            let roll = x.dot(&rx).clamp(-1.0, 1.0).acos().to_degrees();
            (view, roll)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

fn speeds(poses: &[TruthPose], t: f64) -> (f64, f64) {
    let h = 0.1;
    match (pose_at(poses, t - h), pose_at(poses, t + h)) {
        (Some((pa, qa)), Some((pb, qb))) => (
            (pb - pa).norm() / (2.0 * h),
            qa.angle_to(&qb).to_degrees() / (2.0 * h),
        ),
        _ => (0.0, 0.0),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = PathBuf::from(
        args.first()
            .expect("usage: lost_frames PHANTOM_DIR [--variant NAME]"),
    );
    let variant = args
        .iter()
        .position(|a| a == "--variant")
        .and_then(|i| args.get(i + 1).cloned());
    let truth = dir.join("truth");
    let appearance: Value =
        serde_json::from_str(&std::fs::read_to_string(truth.join("appearance.json")).unwrap())
            .unwrap();
    let reference = read_poses(&truth.join("reference_poses.csv")).unwrap();
    let queries = dir.join("workspace/queries");
    let mut ids: Vec<String> = std::fs::read_dir(&queries)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    ids.sort();
    println!(
        "{} ({}): frames / lost per class; classes in order {:?}",
        dir.display(),
        variant.as_deref().unwrap_or("default"),
        CLASSES
    );
    let mut pooled = [[0usize; 2]; 6];
    for id in &ids {
        let q_dir = queries.join(id);
        let csv: PathBuf = match &variant {
            Some(v) => q_dir.join("variants").join(v).join("trajectory.csv"),
            None => q_dir.join("trajectory.csv"),
        };
        if !Path::new(&csv).exists() {
            continue;
        }
        let traj = Trajectory::read_csv(&csv).unwrap();
        let poses = read_poses(&truth.join(format!("{id}_poses.csv"))).unwrap();
        let eps = episodes(&appearance, id);
        let mut counts = [[0usize; 2]; 6];
        // Stretches of lost frames: (first t, last t, frames per class).
        let mut stretches: Vec<(f64, f64, [usize; 6])> = Vec::new();
        let mut open = false;
        for f in &traj.frames {
            let Some((p, q)) = pose_at(&poses, f.t_s) else {
                continue;
            };
            let class = if eps
                .iter()
                .any(|&(a, b)| f.t_s >= a - MARGIN_S && f.t_s <= b + MARGIN_S)
            {
                0
            } else {
                match nearest_view(&reference, &p, &q) {
                    None => 1,
                    Some((view, _)) if view > SAME_VIEW_DEG => 1,
                    Some((_, roll)) if roll > 180.0 - ROLL_DEG => 3,
                    Some((_, roll)) if roll > ROLL_DEG => 2,
                    _ => {
                        let (v, w) = speeds(&poses, f.t_s);
                        if v > FAST_MM_S || w > FAST_DEG_S {
                            4
                        } else {
                            5
                        }
                    }
                }
            };
            counts[class][0] += 1;
            if !f.localized() {
                counts[class][1] += 1;
                if !open {
                    stretches.push((f.t_s, f.t_s, [0; 6]));
                    open = true;
                }
                let s = stretches.last_mut().unwrap();
                s.1 = f.t_s;
                s.2[class] += 1;
            } else {
                open = false;
            }
        }
        let (n, lost): (usize, usize) =
            counts.iter().fold((0, 0), |(a, b), c| (a + c[0], b + c[1]));
        let cells: Vec<String> = counts
            .iter()
            .map(|c| format!("{} / {}", c[0], c[1]))
            .collect();
        println!(
            "{id}: {n} frames, {lost} lost ({:.1}% localized); {}",
            100.0 * (n - lost) as f64 / n.max(1) as f64,
            cells.join(", ")
        );
        for (a, b, c) in stretches.iter().filter(|s| s.1 - s.0 >= 1.0) {
            let named: Vec<String> = c
                .iter()
                .zip(CLASSES)
                .filter(|(n, _)| **n > 0)
                .map(|(n, name)| format!("{name} {n}"))
                .collect();
            println!("  lost {a:.1}–{b:.1} s: {}", named.join(", "));
        }
        for k in 0..6 {
            pooled[k][0] += counts[k][0];
            pooled[k][1] += counts[k][1];
        }
    }
    let lost: usize = pooled.iter().map(|c| c[1]).sum();
    for (k, name) in CLASSES.iter().enumerate() {
        println!(
            "pooled {name}: {} frames, {} lost ({:.0}% of the class, {:.0}% of all lost)",
            pooled[k][0],
            pooled[k][1],
            100.0 * pooled[k][1] as f64 / pooled[k][0].max(1) as f64,
            100.0 * pooled[k][1] as f64 / lost.max(1) as f64
        );
    }
}
