//! The synthetic phantom (`raul::synth`, issue 3): one `tiny` phantom is generated per test
//! run and shared by the tests; they check it with the real ffmpeg and COLMAP.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use raul::config::PhantomConfig;
use raul::geometry::mesh::TriMesh;
use raul::synth::{self, em, Preset, SynthOptions, SynthSummary};

const SEED: u64 = 7;

fn target_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).join(name)
}

fn generate(out: &Path) -> SynthSummary {
    let _ = std::fs::remove_dir_all(out);
    let opts = SynthOptions {
        preset: Preset::Tiny,
        seed: SEED,
        out: out.to_path_buf(),
        contact_sheet: true,
        phantoms: None,
        queries: None,
        severity: None,
        reference_skip: Vec::new(),
        trajectories_only: false,
        episode_scale: None,
    };
    synth::generate(&opts, &|_, _, _| {}).unwrap_or_else(|e| panic!("{e}"))
}

/// The shared tiny phantom (generated once per test run, for every test binary).
fn fixture() -> &'static SynthSummary {
    static FIXTURE: OnceLock<SynthSummary> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = common::tiny_phantom();
        let text = std::fs::read_to_string(dir.join("synth_summary.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    })
}

struct Pose {
    t: f64,
    p: Vector3<f64>,
    q: UnitQuaternion<f64>,
}

fn read_poses(path: &Path) -> Vec<Pose> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("frame,t_s,tx,ty,tz,qw,qx,qy,qz"));
    lines
        .enumerate()
        .map(|(i, l)| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            assert_eq!(v[0] as usize, i);
            Pose {
                t: v[1],
                p: Vector3::new(v[2], v[3], v[4]),
                q: UnitQuaternion::from_quaternion(Quaternion::new(v[5], v[6], v[7], v[8])),
            }
        })
        .collect()
}

fn pose_at(poses: &[Pose], fps: f64, t: f64) -> Option<(Vector3<f64>, UnitQuaternion<f64>)> {
    let u = t * fps;
    if u < 0.0 || u > (poses.len() - 1) as f64 {
        return None;
    }
    let i = (u.floor() as usize).min(poses.len() - 2);
    let f = u - i as f64;
    let (a, b) = (&poses[i], &poses[i + 1]);
    Some((
        a.p + (b.p - a.p) * f,
        a.q.try_slerp(&b.q, f, 1e-12).unwrap_or(a.q),
    ))
}

#[test]
fn same_seed_gives_same_bytes() {
    let a = fixture();
    let b = generate(&target_dir("synth-tiny-again"));
    let dir_a = &a.phantoms[0].dir;
    let dir_b = &b.phantoms[0].dir;
    for (va, vb) in a.phantoms[0].videos.iter().zip(&b.phantoms[0].videos) {
        assert_eq!(va.frames, vb.frames, "{}", va.id);
        assert_eq!(
            va.frames_sha256, vb.frames_sha256,
            "raw frames of {}",
            va.id
        );
    }
    let mut files = vec![
        "phantom.toml".to_string(),
        "ct/surface.stl".into(),
        "ct/surface.ply".into(),
        "truth/centerline.json".into(),
        "truth/em_truth.json".into(),
        "truth/appearance.json".into(),
        "contact_sheet.png".into(),
    ];
    for v in &a.phantoms[0].videos {
        files.push(format!("videos/{}.mp4", v.id));
        files.push(format!("truth/{}_poses.csv", v.id));
        if v.em.is_some() {
            files.push(format!("em/{}.csv", v.id));
        }
    }
    // The contact sheet labels each tile under it (video and time): light text on the dark
    // strip below the first tile, none in the strip's far end.
    let sheet = image::open(dir_a.join("contact_sheet.png"))
        .unwrap()
        .to_rgb8();
    let size = (sheet.width() - 4) / 6 - 4; // six tiles a row, 4 px apart
    let lit = |x0: u32, x1: u32| {
        (x0..x1)
            .flat_map(|x| (size + 6..size + 20).map(move |y| (x, y)))
            .filter(|&(x, y)| sheet.get_pixel(x, y).0[0] > 150)
            .count()
    };
    assert!(lit(6, 120) > 30, "a label under the first tile");
    assert_eq!(
        lit(size - 30, size),
        0,
        "the label is short: {}",
        lit(size - 30, size)
    );
    for f in &files {
        let x = std::fs::read(dir_a.join(f)).unwrap();
        let y = std::fs::read(dir_b.join(f)).unwrap();
        assert!(x == y, "{f} differs between two runs with one seed");
    }
    // Another seed is another kidney.
    let c1 = synth::phantom_anatomy(Preset::Tiny, SEED, 0).unwrap();
    let c2 = synth::phantom_anatomy(Preset::Tiny, SEED + 1, 0).unwrap();
    assert_ne!(
        serde_json::to_string(&c1.centerline).unwrap(),
        serde_json::to_string(&c2.centerline).unwrap()
    );
}

#[test]
fn a_query_limit_keeps_the_kept_videos_identical() {
    let a = fixture();
    let out = target_dir("synth-tiny-one-query");
    let _ = std::fs::remove_dir_all(&out);
    let b = synth::generate(
        &SynthOptions {
            preset: Preset::Tiny,
            seed: SEED,
            out: out.clone(),
            contact_sheet: false,
            phantoms: Some(1),
            queries: Some(1),
            severity: None,
            reference_skip: Vec::new(),
            trajectories_only: false,
            episode_scale: None,
        },
        &|_, _, _| {},
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let (va, vb) = (&a.phantoms[0].videos, &b.phantoms[0].videos);
    assert_eq!(va.len(), 3, "tiny: a reference and two queries");
    assert_eq!(vb.len(), 2, "the reference and the first query only");
    for (x, y) in va.iter().zip(vb) {
        assert_eq!(x.id, y.id);
        assert_eq!(x.frames_sha256, y.frames_sha256, "raw frames of {}", x.id);
        for f in [
            format!("videos/{}.mp4", x.id),
            format!("truth/{}_poses.csv", x.id),
        ] {
            let p = std::fs::read(a.phantoms[0].dir.join(&f)).unwrap();
            let q = std::fs::read(out.join(&f)).unwrap();
            assert!(p == q, "{f} differs with a query limit");
        }
    }
    let config = PhantomConfig::load(&out.join("phantom.toml")).unwrap();
    let ids: Vec<&str> = config.query.iter().map(|q| q.id.as_str()).collect();
    assert_eq!(ids, [va[1].id.as_str()]);
}

#[test]
fn config_runs_as_is_and_matches_the_truth() {
    let s = fixture();
    let p = &s.phantoms[0];
    let config = PhantomConfig::load(p.config.as_ref().unwrap()).unwrap_or_else(|e| panic!("{e}"));
    let (camera, radius) = synth::preset_camera(Preset::Tiny);
    assert_eq!(config.camera().unwrap().params, camera.params);
    assert_eq!(config.camera.model, "OPENCV");
    assert_eq!(config.camera.fov.radius, Some(radius));
    let reference = &p.videos[0];
    assert_eq!(
        config.video.fps, reference.fps,
        "frame names count at the render rate"
    );
    let ct = config.ct.as_ref().expect("[ct]");
    assert!(ct.mesh.is_file());
    assert!(ct.landmarks.len() >= 3);
    let poses = read_poses(&reference.poses);
    for l in &ct.landmarks {
        let frame = l.frame.as_deref().expect("landmarks name reference frames");
        let index: usize = frame.trim_end_matches(".png").parse().unwrap();
        assert_eq!(frame, format!("{index:06}.png"));
        let ct_mm = l.ct_mm.expect("landmarks give ct_mm");
        let d = (poses[index].p - Vector3::from(ct_mm)).norm();
        assert!(d < 1e-3, "landmark {frame} is {d} mm off its frame's pose");
    }
    assert_eq!(config.query.len(), p.videos.len() - 1);
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p.em_truth).unwrap()).unwrap();
    for (q, v) in config.query.iter().zip(&p.videos[1..]) {
        assert_eq!(q.id, v.id);
        assert!(q.em.as_ref().unwrap().is_file());
        let t = truth
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["query"] == q.id.as_str())
            .unwrap();
        assert_eq!(q.em_time_offset_s, t["em_time_offset_s"].as_f64().unwrap());
    }
    let groups: Vec<&str> = config.query.iter().map(|q| q.group.as_str()).collect();
    assert_eq!(groups, ["expert", "low_pgy"]);
}

#[test]
fn mesh_is_closed_and_on_the_implicit_surface() {
    let p = &fixture().phantoms[0];
    // Read back by the reader every stage uses.
    let mesh = TriMesh::read(&p.mesh_ply).unwrap();
    assert!(mesh.triangles().len() > 1000);
    assert_eq!(
        mesh.edges().iter().filter(|(_, n)| *n != 2).count(),
        0,
        "every edge in exactly two triangles"
    );
    let stl = std::fs::read(&p.mesh_stl).unwrap();
    let n = u32::from_le_bytes([stl[80], stl[81], stl[82], stl[83]]) as usize;
    assert_eq!(n, mesh.triangles().len());
    assert_eq!(stl.len(), 84 + 50 * n);
    assert_eq!(TriMesh::read(&p.mesh_stl).unwrap().triangles().len(), n);
    let anatomy = synth::phantom_anatomy(Preset::Tiny, SEED, 0).unwrap();
    let voxel = 0.5;
    let worst = mesh
        .vertices()
        .iter()
        .map(|v| anatomy.sdf(&v.coords).abs())
        .fold(0.0, f64::max);
    assert!(worst < voxel, "a vertex is {worst} mm off the surface");
    println!(
        "mesh: {} triangles, worst |sdf| {worst:.4} mm",
        mesh.triangles().len()
    );
}

#[test]
fn centerline_adds_up_and_calyx_tips_are_inside() {
    let p = &fixture().phantoms[0];
    let cl: synth::anatomy::Centerline =
        serde_json::from_str(&std::fs::read_to_string(&p.centerline).unwrap()).unwrap();
    let sum: f64 = cl.segments.iter().map(|s| s.length_mm).sum();
    assert!((sum - cl.total_length_mm).abs() < 1e-9);
    for s in &cl.segments {
        let l = synth::anatomy::polyline_length(&s.points_mm);
        assert!((l - s.length_mm).abs() < 1e-9);
        assert_eq!(s.points_mm.len(), s.radii_mm.len());
    }
    assert!((6..=10).contains(&cl.calyx_tips.len()));
    let anatomy = synth::phantom_anatomy(Preset::Tiny, SEED, 0).unwrap();
    for &t in &cl.calyx_tips {
        let d = anatomy.sdf(&cl.node_position(t));
        assert!(d < 0.0, "calyx tip {t} is outside the surface ({d} mm)");
    }
}

#[test]
fn every_truth_camera_is_inside_the_lumen() {
    let p = &fixture().phantoms[0];
    let anatomy = synth::phantom_anatomy(Preset::Tiny, SEED, 0).unwrap();
    for v in &p.videos {
        let poses = read_poses(&v.poses);
        assert_eq!(poses.len(), v.frames);
        for (i, pose) in poses.iter().enumerate() {
            assert!((pose.t - i as f64 / v.fps).abs() < 1e-6);
            let d = anatomy.sdf(&pose.p);
            assert!(
                d < 0.0,
                "{} frame {i}: camera {d} mm outside the wall",
                v.id
            );
        }
    }
    // The queries have the paper's failure mode: a sudden roll held for a while.
    for v in &p.videos[1..] {
        assert!(v.rolled_frames > 0, "{} has no sudden roll", v.id);
    }
}

#[test]
fn em_export_parses_and_matches_the_truth() {
    let p = &fixture().phantoms[0];
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p.em_truth).unwrap()).unwrap();
    for v in &p.videos[1..] {
        let t = truth
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["query"] == v.id.as_str())
            .unwrap();
        let tools = raul::evaluation::em::read_em_export(v.em.as_ref().unwrap())
            .unwrap()
            .tools;
        assert_eq!(tools.len(), 1);
        let samples = &tools[0].samples;
        let offset = t["em_time_offset_s"].as_f64().unwrap();
        let m = &t["ct_from_tracker"]["matrix"];
        let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j].as_f64().unwrap());
        let tr = Vector3::new(
            m[0][3].as_f64().unwrap(),
            m[1][3].as_f64().unwrap(),
            m[2][3].as_f64().unwrap(),
        );
        let axis_cam = Vector3::from_iterator(
            t["sensor_axis_in_camera"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap()),
        );
        let missing: Vec<u64> = t["missing_frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap())
            .collect();
        assert!(!missing.is_empty(), "a few samples are dropped");
        let poses = read_poses(&v.poses);
        let (mut dp, mut da) = (Vec::new(), Vec::new());
        for s in samples {
            let Some(pose) = &s.pose else {
                assert!(
                    missing.contains(&s.frame),
                    "frame {} missing but not in the truth",
                    s.frame
                );
                assert_eq!(s.state, "Missing");
                continue;
            };
            let t_video = s.frame as f64 / em::EM_RATE_HZ - offset;
            let Some((p_ct, q_ct)) = pose_at(&poses, v.fps, t_video) else {
                continue;
            };
            dp.push((r * pose.position_mm + tr - p_ct).norm());
            da.push((r * pose.axis()).angle(&(q_ct * axis_cam)).to_degrees());
        }
        let median = |x: &mut Vec<f64>| {
            x.sort_by(f64::total_cmp);
            x[x.len() / 2]
        };
        assert!(dp.len() > 100, "{} usable samples", dp.len());
        let (mp, ma) = (median(&mut dp), median(&mut da));
        println!(
            "{}: {} EM samples, median position error {mp:.3} mm, axis {ma:.2} deg",
            v.id,
            dp.len()
        );
        // 0.2 mm / 0.5 deg noise plus the linear interpolation between 10 fps truth frames.
        assert!(mp < 0.5, "median position error {mp} mm");
        assert!(ma < 2.0, "median axis error {ma} deg");
    }
}

/// SIFT and mapping through RAUL's own path (`raul reference`: COLMAP SIFT with RAUL's
/// default options, retrieval, Rust matching, COLMAP verification and mapper), shared with the
/// other integration tests.
fn reference() -> (
    raul::features::extract::ExtractionSummary,
    raul::pipeline::reference::SfmSummary,
) {
    let config = common::tiny_reference();
    let dir = config.phantom.workspace.join("reference");
    (
        raul::atomic::read_json(&dir.join("features.json")).unwrap(),
        raul::atomic::read_json(&dir.join("summary.json")).unwrap(),
    )
}

#[test]
fn sift_finds_the_wall_texture() {
    let (features, _) = reference();
    assert_eq!(features.images, fixture().phantoms[0].videos[0].frames);
    println!(
        "SIFT (RAUL defaults): {:.1} keypoints per tiny reference frame on average (min {}, {} frames)",
        features.mean_keypoints, features.min_keypoints, features.images
    );
    assert!(features.mean_keypoints >= 300.0, "{features:?}");
}

#[test]
fn mapper_registers_the_reference() {
    let (_, summary) = reference();
    println!(
        "mapper: {}/{} reference frames ({:.1}%) in the largest model; other models {:?}",
        summary.registered, summary.frames, summary.registered_pct, summary.other_models
    );
    assert!(summary.registered_pct >= 90.0, "{summary:?}");
}
