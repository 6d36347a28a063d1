//! Accuracy against EM tracking end to end on the shared `tiny` synthetic phantom (real
//! COLMAP): register → localize p01 (the full configuration: reference-assisted with rotation
//! refinement) → evaluate against the phantom's synthetic NDI export, whose truth
//! (`truth/em_truth.json`) is the tracker-to-CT transform, the time offset and the sensor tilt.

mod common;

use std::path::Path;
use std::process::Command;

use raul::pipeline::localize::{self, LocalizeRequest};
use raul::pipeline::{evaluate, register, Progress};
use raul::trajectory::Trajectory;
use raul::workspace::Workspace;

/// Run a copy of this build's `raul` taken when the test started: the target folder may be
/// shared with other checkouts, whose builds replace `target/debug/raul` while COLMAP runs.
fn raul_copy(bin: &Path, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(bin).args(args).output().expect("raul runs");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn evaluate_the_full_configuration_on_the_tiny_phantom() {
    let bin = common::scratch("evaluate_tiny_bin").join("raul");
    std::fs::copy(env!("CARGO_BIN_EXE_raul"), &bin).unwrap();
    let config = common::tiny_workspace("evaluate_tiny", |t| t);
    let ws = Workspace::new(&config.phantom.workspace);
    let phantom = common::tiny_phantom();
    let cfg = config.source.to_str().unwrap().to_string();

    register::run(&config, &ws, false, &Progress::none())
        .unwrap_or_else(|e| panic!("register: {e}"));
    let req = LocalizeRequest::from_config(&config, "p01");
    assert!(req.rotation_refinement, "the full configuration");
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
    assert!(Trajectory::read_csv(&ws.trajectory_csv("p01"))
        .unwrap()
        .has_ct_poses());

    // Every query with an EM export: p02 is not localized.
    let summary = evaluate::run(&config, &ws, None, false).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(summary.not_localized, vec!["p02".to_string()]);
    assert_eq!(summary.queries.len(), 1);
    print!("{}", evaluate::table(&summary));
    let e = &summary.queries[0].evaluation;
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(phantom.join("truth/em_truth.json")).unwrap())
            .unwrap();
    let t = truth
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["query"] == "p01")
        .unwrap();
    let truth_offset = t["em_time_offset_s"].as_f64().unwrap();
    let truth_axis: Vec<f64> = t["sensor_axis_in_camera"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let truth_axis = nalgebra::Vector3::new(truth_axis[0], truth_axis[1], truth_axis[2]);
    let axis_err = nalgebra::Vector3::from(e.sensor_to_camera.sensor_axis_in_camera)
        .angle(&truth_axis)
        .to_degrees();
    println!(
        "p01 full configuration: translation RMSE {:.3} mm (max {:.3} mm, sim3 {:.3} mm at scale \
         {:.4}), rotation RMSE {:.2} deg, coverage {:.1}% ({} of {} frames matched to EM); \
         offset configured {:.3} s, estimated {:?} s (truth {truth_offset}), correlation {:?}; \
         sensor axis {:.2} deg from the optical axis, {axis_err:.2} deg from the truth; \
         reconstruction {:?}",
        e.translation_rmse_mm,
        e.translation_max_mm,
        e.sim3.translation_error_mm.rmse,
        e.sim3.scale,
        e.rotation_rmse_deg,
        100.0 * e.coverage,
        e.frames.matched_to_em,
        e.frames.total,
        e.time_offset.configured_s,
        e.time_offset.estimated_s,
        e.time_offset.correlation,
        e.sensor_to_camera.angle_to_optical_axis_deg,
        e.reconstruction
    );
    for w in &e.warnings {
        println!("warning: {w}");
    }
    assert!(
        e.translation_rmse_mm < 1.0,
        "translation RMSE {} mm",
        e.translation_rmse_mm
    );
    assert!(e.coverage >= 0.85, "coverage {}", e.coverage);
    assert!(e.frames.matched_to_em >= e.frames.localized * 9 / 10);
    assert!(e.reconstruction.is_some());
    assert_eq!(e.time_offset.configured_s, truth_offset);
    let est = e.time_offset.estimated_s.expect("an offset estimate");
    assert!((est - truth_offset).abs() < 0.1, "estimated offset {est}");
    assert!(ws.evaluation_json("p01").is_file());
    let csv = std::fs::read_to_string(evaluate::evaluation_csv(&ws, "p01")).unwrap();
    assert_eq!(csv.lines().count(), e.frames.total + 1);

    // Through the binary: wired, --json, up to date the second time; a query without a
    // trajectory is an input error naming what to run.
    let (rc, out, err) = raul_copy(&bin, &["evaluate", &cfg, "--query", "p01", "--json"]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["summary"]["queries"][0]["up_to_date"], true);
    assert!(v["summary"]["queries"][0]["evaluation"]["translation_rmse_mm"].is_number());
    let (rc, out, err) = raul_copy(&bin, &["evaluate", &cfg, "--query", "p02"]);
    assert_eq!(rc, 2, "{out}");
    assert!(err.contains("raul localize"), "{err}");
}
