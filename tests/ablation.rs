//! `raul ablation` (the paper's Table I) on the shared `tiny` phantom with the real COLMAP:
//! plain SfM, reference-assisted and + rotation refinement on query p01, evaluated against
//! its synthetic EM export.

mod common;

#[test]
fn ablation_writes_table_one_and_the_full_configuration_is_accurate() {
    let config = common::tiny_workspace("ablation_tiny", common::only_p01);
    let cfg = config.source.to_str().unwrap().to_string();
    let (code, out, err) = common::raul_run(&["-q", "register", &cfg]);
    assert_eq!(code, 0, "raul register: {out}\n{err}");
    let dir = config.phantom.workspace.join("ablation");
    let (code, out, err) = common::raul_run(&["ablation", &cfg, "--out", dir.to_str().unwrap()]);
    assert_eq!(code, 0, "raul ablation: {out}\n{err}");
    println!("{out}");
    for f in ["table1.md", "table1.csv", "table1.json"] {
        assert!(dir.join(f).is_file(), "{f} written");
    }
    let md = std::fs::read_to_string(dir.join("table1.md")).unwrap();
    let (main, routes) = md.split_once("By route").expect("a table by route");
    for c in ["| sfm |", "| reference |", "| reference+rotation |"] {
        assert_eq!(main.matches(c).count(), 1, "one row {c} in\n{md}");
        assert!(routes.contains(c), "{c} by route in\n{md}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("table1.json")).unwrap()).unwrap();
    let rows = json["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3, "p01 under three configurations");
    let full = rows
        .iter()
        .find(|r| r["configuration"] == "reference+rotation")
        .unwrap();
    let rmse = full["translation_rmse_mm"].as_f64().unwrap();
    let coverage = full["coverage_pct"].as_f64().unwrap();
    println!("full configuration on p01: translation RMSE {rmse:.3} mm, coverage {coverage:.1}%");
    assert!(rmse < 1.0, "translation RMSE {rmse} mm");
    assert!(coverage >= 85.0, "coverage {coverage}%");
    let sfm = rows.iter().find(|r| r["configuration"] == "sfm").unwrap();
    assert_eq!(sfm["alignment"], "sim3");
    let (in_sfm, missed) = (
        sfm["sfm_all_models"].as_u64().unwrap(),
        full["sfm_all_models"].as_u64().unwrap(),
    );
    println!("plain SfM's models hold {in_sfm} frames; the full configuration misses {missed}");
    assert!(
        in_sfm >= sfm["localized"].as_u64().unwrap() && missed <= in_sfm,
        "{in_sfm} frames in all of plain SfM's models, {missed} missed"
    );
    assert!(
        sfm["mean_point_error_mm"].is_null(),
        "the baseline has no CT accuracy"
    );
    for r in rows {
        for k in ["translation_rmse_mm", "rotation_rmse_deg", "coverage_pct"] {
            assert!(
                r[k].as_f64().unwrap().is_finite(),
                "{k} of {}",
                r["configuration"]
            );
        }
    }
}
