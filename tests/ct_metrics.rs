//! CT registration, centerline and navigation metrics end to end on the shared `tiny`
//! synthetic phantom (real COLMAP for the localization): register → centerline → localize →
//! metrics, against the phantom's truth.

mod common;

use raul::colmap::model::Reconstruction;
use raul::config::PhantomConfig;
use raul::geometry::sim3::Sim3;
use raul::pipeline::localize::{self, LocalizeRequest};
use raul::pipeline::{baseline, centerline, metrics, register, Progress};
use raul::trajectory::Trajectory;
use raul::video::FrameSet;
use raul::workspace::Workspace;

/// How far the reference reconstruction itself is from the truth: RMSE (mm) of its camera
/// centres after the truth similarity, and the extent of the truth centres.
fn reference_quality(config: &PhantomConfig, truth: &Sim3) -> (f64, f64) {
    let ws = Workspace::new(&config.phantom.workspace);
    let model = Reconstruction::read(&ws.reference_model()).unwrap();
    let set = FrameSet::load(&ws.frames_dir("reference")).unwrap();
    let tp = common::truth_poses(&common::tiny_phantom(), "reference");
    let (mut est, mut gt) = (Vec::new(), Vec::new());
    for f in &set.frames {
        if let Some(im) = model.image_by_name(&set.colmap_name(f)) {
            est.push(im.center());
            gt.push(common::truth_at(&tp, f.t_s));
        }
    }
    (
        raul::geometry::sim3::alignment_rmse(truth, &est, &gt),
        common::extent(&gt),
    )
}

/// The registration against the truth: scale and rotation close to the truth similarity, the
/// registered points on the surface.
fn check_registration(config: &PhantomConfig, r: &register::RegisterSummary) {
    let reg = &r.file.registration;
    let sim = reg.model_to_ct();
    let truth = common::model_to_ct_truth(config);
    let (ref_rmse, extent) = reference_quality(config, &truth);
    let scale_err = 100.0 * (sim.scale / truth.scale - 1.0).abs();
    let rot_err = sim.rotation.angle_to(&truth.rotation).to_degrees();
    println!(
        "register: scale {:.5} vs truth {:.5} ({scale_err:.3}%), rotation error {rot_err:.3} deg \
         (reference vs truth: RMSE {ref_rmse:.3} mm over {extent:.1} mm), {} iterations, fitness \
         {:.3}, inlier RMSE {:.3} mm, mean point error {:.3} mm, HD95 {:.3} mm (points->surface \
         {:.3}), landmark RMSE {:.3} -> {:.3} mm, {} of {} points",
        sim.scale,
        truth.scale,
        reg.icp.iterations,
        reg.icp.fitness,
        reg.icp.inlier_rmse_mm,
        reg.accuracy.mean_point_error_mm,
        reg.accuracy.hd95_mm,
        reg.accuracy.hd95_points_to_surface_mm,
        reg.landmarks.rmse_mm,
        r.file.landmark_rmse_after_icp_mm.unwrap_or(f64::NAN),
        r.file.model_points_used,
        r.file.model_points_total
    );
    assert!(reg.icp.converged);
    assert!(reg.accuracy.mean_point_error_mm < 0.05 * extent);
    // The reference itself must be close to the truth (tests/reference.rs asserts the same),
    // otherwise no similarity is the right one.
    assert!(
        ref_rmse < 0.02 * extent,
        "reference {ref_rmse} mm off the truth over {extent} mm"
    );
    assert!(scale_err < 3.0, "scale error {scale_err}%");
    assert!(rot_err < 3.0, "rotation error {rot_err} deg");
}

/// Every number in a JSON value is finite (serde_json writes NaN and ∞ as null: no nulls
/// allowed in the listed keys either).
fn all_finite(v: &serde_json::Value, path: &str, bad: &mut Vec<String>) {
    match v {
        serde_json::Value::Number(n) if !n.as_f64().is_some_and(f64::is_finite) => {
            bad.push(path.to_string());
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                all_finite(x, &format!("{path}[{i}]"), bad);
            }
        }
        serde_json::Value::Object(o) => {
            for (k, x) in o {
                all_finite(x, &format!("{path}.{k}"), bad);
            }
        }
        serde_json::Value::Null => bad.push(format!("{path} (null)")),
        _ => {}
    }
}

#[test]
fn register_centerline_localize_metrics_on_the_tiny_phantom() {
    let config = common::tiny_workspace("ct_metrics", |t| t);
    let ws = Workspace::new(&config.phantom.workspace);
    let phantom = common::tiny_phantom();
    let cfg = config.source.to_str().unwrap().to_string();

    // Localize first: the trajectory is in the model frame only, and metrics refuse it.
    let req = LocalizeRequest::from_config(&config, "p01");
    let s = localize::run(
        &config,
        &ws,
        &common::colmap(),
        &req,
        false,
        &Progress::none(),
    )
    .unwrap_or_else(|e| panic!("localize p01: {e}"));
    println!("p01: {}/{} frames localized", s.localized, s.frames);
    let traj = Trajectory::read_csv(&ws.trajectory_csv("p01")).unwrap();
    assert_eq!(traj.num_localized(), s.localized);
    assert!(!traj.has_ct_poses());
    let e = metrics::run(&config, &ws, Some("p01"), false).unwrap_err();
    assert_eq!(e.exit_code(), 2);
    assert!(
        e.to_string().contains("trajectory.csv") && e.to_string().contains("raul register"),
        "{e}"
    );

    // Register: scale and rotation against the truth similarity.
    let r = register::run(&config, &ws, false, &Progress::none())
        .unwrap_or_else(|e| panic!("register: {e}"));
    check_registration(&config, &r);
    assert!(ws.model_to_ct_json().is_file());
    assert!(ws
        .model_to_ct_json()
        .with_file_name("model_points_ct.ply")
        .is_file());
    // The existing trajectory got its CT poses, close to the truth.
    assert_eq!(r.trajectories_updated, vec![ws.trajectory_csv("p01")]);
    let traj = Trajectory::read_csv(&ws.trajectory_csv("p01")).unwrap();
    assert!(traj.has_ct_poses());
    let truth_p01 = common::truth_poses(&phantom, "p01");
    let samples = traj.localized_samples().unwrap();
    let gt: Vec<_> = samples
        .iter()
        .map(|s| common::truth_at(&truth_p01, s.t_s))
        .collect();
    let rmse = (samples
        .iter()
        .zip(&gt)
        .map(|(s, g)| (s.position - g).norm_squared())
        .sum::<f64>()
        / samples.len() as f64)
        .sqrt();
    let extent = common::extent(&gt);
    println!("p01 in CT: centre RMSE {rmse:.3} mm over a {extent:.1} mm extent");
    // Through the estimated registration (landmarks + ICP), not the truth similarity: the
    // registration's own error adds to the localization's. Under a millimetre in CT.
    assert!(
        rmse < 1.0,
        "p01 centre RMSE in CT {rmse} mm over {extent} mm"
    );
    // Up to date the second time; the trajectory is not rewritten.
    let again = register::run(&config, &ws, false, &Progress::none()).unwrap();
    assert!(again.up_to_date && again.trajectories_updated.is_empty());

    // Centerline against the truth.
    let c = centerline::run(&config, &ws, false, &Progress::none()).unwrap();
    let truth_cl: serde_json::Value =
        serde_json::from_slice(&std::fs::read(phantom.join("truth/centerline.json")).unwrap())
            .unwrap();
    let truth_len = truth_cl["total_length_mm"].as_f64().unwrap();
    let cl_err = 100.0 * (c.total_length_mm - truth_len).abs() / truth_len;
    println!(
        "centerline: {:.2} mm vs truth {truth_len:.2} mm ({cl_err:.1}%), {} ends vs {} calyces",
        c.total_length_mm,
        c.end_points_mm.len(),
        truth_cl["calyx_tips"].as_array().map_or(0, |a| a.len())
    );
    assert!(ws.centerline_json().is_file() && c.ply.is_file());
    // The tiny preset's kidney comes out 6–10% long (its generator skeleton detours through
    // the pelvis centre; see `synthetic_phantom_centerline_within_5_percent`, which holds
    // the demo and bench kidneys to 5%), with one end per calyx.
    assert!(cl_err < 12.0, "{cl_err}%");
    assert_eq!(
        Some(c.end_points_mm.len()),
        truth_cl["calyx_tips"].as_array().map(|a| a.len())
    );

    // Metrics: every field finite.
    let m = metrics::run(&config, &ws, None, false).unwrap();
    assert_eq!(m.queries.len(), 1);
    assert_eq!(m.not_localized, vec!["p02".to_string()]);
    let q = &m.queries[0];
    println!("{}", metrics::table(&m));
    let mut bad = Vec::new();
    all_finite(
        &serde_json::to_value(&q.metrics).unwrap(),
        "metrics",
        &mut bad,
    );
    // An unfiltered run has no filter convention, a calyx never entered no entry time and no
    // closest wall distance inside it: the only nulls allowed.
    bad.retain(|p| !allowed_null(p));
    assert_calyx_nulls_are_unvisited(&q.metrics);
    // The inspected surface from the localized frames (the camera of frames.json), and its
    // coloured mesh; the truth of the same frames sees at least about as much.
    let a = q.metrics.anatomy.as_ref().unwrap();
    let seen = a.inspected_surface.as_ref().expect("inspected surface");
    let truth_seen = q.metrics.truth.as_ref().unwrap().anatomy.as_ref().unwrap();
    let truth_seen = truth_seen.inspected_surface.as_ref().unwrap();
    println!(
        "inspected: {:.1}% of the wall (truth of all frames {:.1}%), {} frames used",
        seen.seen_pct, truth_seen.seen_pct, seen.frames_used
    );
    assert!(seen.seen_pct > 5.0 && seen.seen_pct <= 100.0, "{seen:?}");
    assert!(truth_seen.seen_pct >= seen.seen_pct - 5.0);
    assert!(q.json.with_file_name("seen.ply").is_file());
    assert!(q.json.with_file_name("anatomy.csv").is_file());
    // The trajectory for 3D Slicer: read back by RAUL's own markups reader (in the other
    // coordinate system too), one control point per localized frame at its CT position.
    let traj = raul::trajectory::Trajectory::read_csv(&ws.trajectory_csv("p01")).unwrap();
    let centres: Vec<nalgebra::Point3<f64>> = traj
        .frames
        .iter()
        .filter_map(|f| {
            f.localization
                .and_then(|l| l.camera_to_ct)
                .map(|p| p.center())
        })
        .collect();
    let frame = config.ct.as_ref().unwrap().mesh_coordinates;
    let curve = metrics::markups_curve(&ws, "p01");
    let points = raul::slicer::read_markups(&curve, frame).unwrap();
    assert_eq!(points.len(), centres.len());
    for (p, c) in points.iter().zip(&centres) {
        assert!((p.position_mm - c).norm() < 1e-9, "{p:?} vs {c}");
    }
    assert!(points[0].label.ends_with(" s"), "{:?}", points[0]);
    let other = match frame {
        raul::config::AnatomicalFrame::Ras => raul::config::AnatomicalFrame::Lps,
        raul::config::AnatomicalFrame::Lps => raul::config::AnatomicalFrame::Ras,
    };
    let flipped = raul::slicer::read_markups(&curve, other).unwrap();
    assert!((flipped[0].position_mm.x + centres[0].x).abs() < 1e-9);
    assert!(metrics::path_ply(&ws, "p01").is_file());
    assert!(register::reference_path_ply(&ws).is_file());
    assert!(bad.is_empty(), "not finite: {bad:?}");
    assert!(q.metrics.path_length_mm > 0.0 && q.metrics.duration_s > 0.0);
    assert!(q.json.is_file());
    let csv = std::fs::read_to_string(&m.csv).unwrap();
    assert_eq!(csv.lines().count(), 2, "{csv}");
    assert!(csv.lines().nth(1).unwrap().starts_with("p01,"), "{csv}");

    // Through the binary: the commands are wired, --json works, and a second run is up to date.
    let (rc, out, err) = common::raul_run(&["metrics", &cfg, "--query", "p01", "--json"]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["summary"]["queries"][0]["up_to_date"], true);
    let (rc, out, err) = common::raul_run(&["register", &cfg]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("scale") && out.contains("HD95"), "{out}");
    let scratch = common::scratch("ct_metrics_mesh");
    let out_json = scratch.join("surface.centerline.json");
    let (rc, out, err) = common::raul_run(&[
        "centerline",
        "--mesh",
        phantom.join("ct/surface.stl").to_str().unwrap(),
        "--out",
        out_json.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("total length"), "{out}");
    assert!(out_json.is_file() && out_json.with_extension("ply").is_file());
    // Without --out: into the current folder, not beside the CT input.
    let cwd = common::scratch("ct_metrics_mesh_cwd");
    let before = std::fs::read_dir(phantom.join("ct")).unwrap().count();
    let o = common::raul()
        .current_dir(&cwd)
        .args([
            "centerline",
            "--mesh",
            phantom.join("ct/surface.stl").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(cwd.join("surface.centerline.json").is_file());
    assert_eq!(
        std::fs::read_dir(phantom.join("ct")).unwrap().count(),
        before
    );
    // Inscribed paths through the binary: the convention is in the JSON, one end per calyx.
    let out_insc = scratch.join("surface.inscribed.json");
    let (rc, out, err) = common::raul_run(&[
        "centerline",
        "--mesh",
        phantom.join("ct/surface.stl").to_str().unwrap(),
        "--paths",
        "inscribed",
        "--out",
        out_insc.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    assert!(out.contains("(inscribed paths)"), "{out}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out_insc).unwrap()).unwrap();
    assert_eq!(v["paths"], "inscribed");
    assert_eq!(
        v["end_points"].as_array().map(|a| a.len()),
        truth_cl["calyx_tips"].as_array().map(|a| a.len())
    );
    println!(
        "inscribed centerline: {:.2} mm (wavefront {:.2})",
        v["total_length_mm"], v["wavefront_length_mm"]
    );
    let (rc, _, err) = common::raul_run(&[
        "centerline",
        "--mesh",
        phantom.join("ct/surface.stl").to_str().unwrap(),
        "--origin",
        "1,2",
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("--origin"), "{err}");
}

#[test]
fn register_refuses_bad_landmarks_with_their_key() {
    // An unknown frame.
    let config = common::tiny_workspace("ct_bad_frame", |t| {
        let i = t.find("frame = \"").unwrap();
        let j = i + t[i..].find('\n').unwrap();
        format!("{}frame = \"999999.png\"{}", &t[..i], &t[j..])
    });
    let ws = Workspace::new(&config.phantom.workspace);
    let e = register::run(&config, &ws, false, &Progress::none()).unwrap_err();
    assert_eq!(e.exit_code(), 2);
    let m = e.to_string();
    assert!(
        m.contains("ct.landmarks[0].frame") && m.contains("999999.png"),
        "{m}"
    );

    // Colinear landmarks: three model points on a line.
    let config = common::tiny_workspace("ct_colinear", |t| {
        let start = t.find("[[ct.landmarks]]").unwrap();
        let end = t[start..].find("[[query]]").map_or(t.len(), |k| start + k);
        let lm: String = (0..3)
            .map(|i| {
                format!(
                    "[[ct.landmarks]]\nmodel_xyz = [{i}.0, 0.0, 0.0]\nct_mm = [{}.0, 0.0, 0.0]\n\n",
                    2 * i
                )
            })
            .collect();
        format!("{}{lm}{}", &t[..start], &t[end..])
    });
    let ws = Workspace::new(&config.phantom.workspace);
    let e = register::run(&config, &ws, false, &Progress::none()).unwrap_err();
    assert_eq!(e.exit_code(), 2);
    let m = e.to_string();
    assert!(m.contains("ct.landmarks") && m.contains("one line"), "{m}");
    assert!(!ws.model_to_ct_json().exists());
}

/// Register → centerline → metrics without a localization: the reference frames' own poses
/// stand in for p01's trajectory (stage `reference`), so this runs without `localize`.
#[test]
fn register_and_metrics_on_the_reference_trajectory() {
    use raul::trajectory::LocalizationStage;
    let config = common::tiny_workspace("ct_reference_traj", |t| t);
    let ws = Workspace::new(&config.phantom.workspace);
    let model = Reconstruction::read(&ws.reference_model()).unwrap();
    let set = FrameSet::load(&ws.frames_dir("reference")).unwrap();
    let traj = baseline::model_trajectory(&set, &model, LocalizationStage::Reference);
    std::fs::create_dir_all(ws.query_dir("p01")).unwrap();
    traj.write_csv(&ws.trajectory_csv("p01")).unwrap();

    let r = register::run(&config, &ws, false, &Progress::none())
        .unwrap_or_else(|e| panic!("register: {e}"));
    check_registration(&config, &r);
    assert_eq!(r.trajectories_updated, vec![ws.trajectory_csv("p01")]);
    let traj = Trajectory::read_csv(&ws.trajectory_csv("p01")).unwrap();
    assert!(traj.has_ct_poses());
    assert!(ws.trajectory_tum("p01").is_file());

    let c = centerline::run(&config, &ws, false, &Progress::none()).unwrap();
    let truth_cl: serde_json::Value = serde_json::from_slice(
        &std::fs::read(common::tiny_phantom().join("truth/centerline.json")).unwrap(),
    )
    .unwrap();
    let truth_len = truth_cl["total_length_mm"].as_f64().unwrap();
    println!(
        "centerline: {:.2} mm vs truth {truth_len:.2} mm ({:+.1}%), {} ends",
        c.total_length_mm,
        100.0 * (c.total_length_mm - truth_len) / truth_len,
        c.end_points_mm.len()
    );

    let m = metrics::run(&config, &ws, Some("p01"), false).unwrap();
    println!("{}", metrics::table(&m));
    let mut bad = Vec::new();
    all_finite(
        &serde_json::to_value(&m.queries[0].metrics).unwrap(),
        "metrics",
        &mut bad,
    );
    bad.retain(|p| !allowed_null(p));
    assert_calyx_nulls_are_unvisited(&m.queries[0].metrics);
    assert!(bad.is_empty(), "not finite: {bad:?}");
}

/// Nulls that mean "none" rather than a failed computation.
fn allowed_null(p: &str) -> bool {
    p.ends_with("conventions.lowpass (null)")
        || (p.contains(".anatomy.calyces[")
            && (p.ends_with(".first_entry_s (null)") || p.ends_with(".min_wall_mm (null)")))
}

/// A calyx without an entry time was never entered.
fn assert_calyx_nulls_are_unvisited(m: &raul::metrics::Metrics) {
    let a = m
        .anatomy
        .as_ref()
        .expect("the centerline is there: anatomy metrics");
    for c in &a.calyces {
        assert_eq!(c.first_entry_s.is_none(), c.entries == 0, "{c:?}");
        assert!(c.min_wall_mm.is_none() || c.entries > 0, "{c:?}");
    }
}

/// The `[[ct.landmarks]]` entries of a phantom config's text, and the text without them.
fn split_landmarks(text: &str) -> (Vec<String>, String) {
    let mut blocks = Vec::new();
    let mut rest = String::new();
    let mut lines = text.lines().peekable();
    while let Some(l) = lines.next() {
        if l.trim() == "[[ct.landmarks]]" {
            let mut b = format!("{l}\n");
            while let Some(n) = lines.peek() {
                if n.starts_with('[') || n.trim().is_empty() {
                    break;
                }
                b += &format!("{}\n", lines.next().unwrap());
            }
            blocks.push(b);
        } else {
            rest += &format!("{l}\n");
        }
    }
    (blocks, rest)
}

#[test]
fn without_landmarks_the_tiny_reference_lands_where_the_landmarks_put_it() {
    let with = common::tiny_workspace("register_with_landmarks", |t| t);
    let without = common::tiny_workspace("register_without_landmarks", |t| {
        let (blocks, rest) = split_landmarks(&t);
        assert!(blocks.len() >= 3, "{t}");
        rest
    });
    assert!(without.ct.as_ref().unwrap().landmarks.is_empty());
    let a = register::run(
        &with,
        &Workspace::new(&with.phantom.workspace),
        false,
        &Progress::none(),
    )
    .unwrap();
    let check = a
        .file
        .landmark_check
        .as_ref()
        .expect("the landmarks are checked");
    println!("with landmarks: {}", check.note);
    assert_eq!(check.agrees, Some(true), "{check:?}");
    let (code, out, err) = common::raul_run(&["register", without.source.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}\n{err}");
    println!("{out}");
    assert!(out.contains("without landmarks"), "{out}");
    let b = register::RegistrationFile::read(
        &Workspace::new(&without.phantom.workspace).model_to_ct_json(),
    )
    .unwrap();
    let g = b
        .registration
        .global
        .as_ref()
        .expect("the search is recorded");
    assert!(!g.ambiguous && b.landmark_pairs.is_empty() && b.landmark_rmse_after_icp_mm.is_none());
    // Mean distance between where the two put the reference's reliable points.
    let ws = Workspace::new(&with.phantom.workspace);
    let model = raul::colmap::model::Reconstruction::read(&ws.reference_model()).unwrap();
    let rg = &with.registration;
    let points =
        register::reliable_points(&model, rg.min_track_length, rg.max_reprojection_error_px);
    let (sa, sb) = (
        a.file.registration.model_to_ct(),
        b.registration.model_to_ct(),
    );
    let d = points
        .iter()
        .map(|p| (sa.apply(p) - sb.apply(p)).norm())
        .sum::<f64>()
        / points.len() as f64;
    println!(
        "without vs with landmarks: {d:.4} mm mean over {} points",
        points.len()
    );
    assert!(d < 1.0, "{d} mm");
    // And the truth agrees with both.
    let truth = common::model_to_ct_truth(&with);
    let dt = points
        .iter()
        .map(|p| (truth.apply(p) - sb.apply(p)).norm())
        .sum::<f64>()
        / points.len() as f64;
    assert!(dt < 1.0, "{dt} mm from the truth");
}

#[test]
fn swapped_landmarks_are_caught_by_the_landmark_free_check() {
    let config = common::tiny_workspace("register_swapped_landmarks", |t| {
        let (blocks, _) = split_landmarks(&t);
        let ct = |b: &str| {
            b.lines()
                .find(|l| l.starts_with("ct_mm"))
                .unwrap()
                .to_string()
        };
        let (first, fourth) = (ct(&blocks[0]), ct(&blocks[3]));
        let swapped0 = blocks[0].replace(&first, &fourth);
        let swapped3 = blocks[3].replace(&fourth, &first);
        t.replace(&blocks[0], &swapped0)
            .replace(&blocks[3], &swapped3)
    });
    let (code, out, err) = common::raul_run(&["register", config.source.to_str().unwrap()]);
    assert_eq!(code, 2, "{out}\n{err}");
    // Either ICP from them converges elsewhere and the two disagree, or it fails: both say so.
    assert!(
        err.contains("ct.landmarks")
            && err.contains("landmark-free registration")
            && err.contains("probably wrong"),
        "{err}"
    );
    assert!(
        !Workspace::new(&config.phantom.workspace)
            .model_to_ct_json()
            .exists(),
        "no registration is written from wrong landmarks"
    );
}
