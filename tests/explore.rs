//! Trainees who explore the whole kidney (issue #18), without rendering: `raul synth
//! --trajectories-only` writes the truth of every exploration, and `raul study --truth` makes
//! the skill study on it. The calibration's contract: with the seeds fixed, the groups' means
//! are ordered expert < high PGY < low PGY.

mod common;

use std::path::{Path, PathBuf};

use raul::synth::{self, Preset, SynthOptions, SynthSummary};

fn synth_cli(args: &[&str]) -> SynthSummary {
    let (rc, out, err) = common::raul_run(args);
    assert_eq!(rc, 0, "{out}\n{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    serde_json::from_value(v["synth"].clone()).unwrap()
}

fn mean(study: &serde_json::Value, group: &str, metric: &str) -> f64 {
    study["groups"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["group"] == group)
        .unwrap()["metrics"][metric]["mean"]
        .as_f64()
        .unwrap()
}

#[test]
fn explorations_order_the_groups_on_their_truth() {
    let scratch = common::scratch("explore_study");
    let dir = scratch.join("synth");
    // Two phantoms of the study preset: 12 explorations per group.
    let s = synth_cli(&[
        "--json",
        "synth",
        "--preset",
        "study",
        "--trajectories-only",
        "--seed",
        "5",
        "--phantoms",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(s.trajectories_only);
    assert_eq!(s.phantoms.len(), 2);
    let mut missed_by = std::collections::BTreeMap::<String, usize>::new();
    for p in &s.phantoms {
        assert!(p.config.is_none() && !p.dir.join("videos").exists());
        assert_eq!(p.videos.len(), 19, "a reference and 18 explorations");
        for v in &p.videos {
            assert!(v.video.is_none() && v.frames_sha256.is_none());
            let calyces: serde_json::Value =
                serde_json::from_slice(&std::fs::read(v.calyces.as_ref().unwrap()).unwrap())
                    .unwrap();
            let records = calyces["calyces"].as_array().unwrap();
            assert_eq!(records.len(), p.calyces);
            let missed = calyces["missed"].as_array().unwrap();
            *missed_by.entry(v.group.clone()).or_default() += missed.len();
            if v.group == "reference" {
                assert!(
                    missed.is_empty(),
                    "{}: the reference misses a calyx",
                    p.name
                );
                continue;
            }
            // The duration is an outcome: it is the exploration's, not a drawn one.
            assert!((calyces["duration_s"].as_f64().unwrap() - v.duration_s).abs() < 1e-9);
            // A calyx the truth says was missed is one the walk overlooked or abandoned:
            // every visit it meant to make is seen entering the calyx.
            let plan = &calyces["plan"];
            assert_eq!(plan["planned_order"].as_array().unwrap().len(), p.calyces);
            let skipped: Vec<&serde_json::Value> = plan["overlooked"]
                .as_array()
                .unwrap()
                .iter()
                .chain(plan["abandoned"].as_array().unwrap())
                .collect();
            for m in missed {
                let segment = &records[m.as_u64().unwrap() as usize]["segment"];
                assert!(
                    skipped.contains(&segment),
                    "{} {}: calyx {m} missed though visited by plan",
                    p.name,
                    v.id
                );
            }
        }
    }
    println!("calyces missed per group: {missed_by:?}");
    assert!(missed_by["expert"] < missed_by["low_pgy"]);
    let out = scratch.join("study");
    let (rc, text, err) = common::raul_run(&[
        "--json",
        "study",
        "--truth",
        dir.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{text}\n{err}");
    let study: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("study.json")).unwrap()).unwrap();
    for g in ["expert", "high_pgy", "low_pgy"] {
        let n = study["groups"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["group"] == g)
            .unwrap()["queries"]
            .as_u64()
            .unwrap();
        assert_eq!(n, 12, "{g}");
    }
    for metric in [
        "duration_adj_s_per_mm",
        "path_length_norm",
        "ldlj_t",
        "ldlj_a",
    ] {
        let (e, h, l) = (
            mean(&study, "expert", metric),
            mean(&study, "high_pgy", metric),
            mean(&study, "low_pgy", metric),
        );
        println!("{metric}: expert {e:.3} < high {h:.3} < low {l:.3}");
        assert!(e < h && h < l, "{metric}: {e} {h} {l}");
    }
    for c in study["comparisons"].as_array().unwrap() {
        // Without a CT centerline the anatomy metrics have no values, and no test.
        if ["calyces_missed", "wall_close_s", "inspected_pct"]
            .contains(&c["metric"].as_str().unwrap())
        {
            continue;
        }
        let p = c["test"]["p_value"].as_f64().unwrap();
        let r = c["test"]["rank_biserial"].as_f64().unwrap();
        println!("{}: p = {p:.2e}, r = {r:+.2}", c["metric"]);
        if c["metric"] == "duration_adj_s_per_mm" || c["metric"] == "path_length_norm" {
            assert!(p < 0.05 && r > 0.0, "{}: p {p}", c["metric"]);
        }
    }
    assert!(std::fs::read_to_string(out.join("table2.md"))
        .unwrap()
        .contains("Centerline-adjusted duration"));
}

#[test]
fn trajectories_only_writes_the_truth_of_the_rendered_phantom() {
    let rendered = common::tiny_phantom();
    let out = common::scratch("explore_tiny_truth");
    let s = synth::generate(
        &SynthOptions {
            preset: Preset::Tiny,
            seed: common::TINY_SEED,
            out: out.clone(),
            contact_sheet: false,
            phantoms: None,
            queries: None,
            severity: None,
            trajectories_only: true,
            episode_scale: None,
            reference_skip: Vec::new(),
        },
        &|_, _, _| {},
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let mut files: Vec<PathBuf> = vec!["truth/centerline.json".into(), "ct/surface.stl".into()];
    for v in &s.phantoms[0].videos {
        files.push(format!("truth/{}_poses.csv", v.id).into());
        files.push(format!("truth/{}_calyces.json", v.id).into());
    }
    for f in &files {
        let a = std::fs::read(rendered.join(f)).unwrap();
        let b = std::fs::read(out.join(f)).unwrap();
        assert!(
            a == b,
            "{} differs from the rendered phantom's",
            f.display()
        );
    }
    assert!(!out.join("videos").exists() && !out.join("phantom.toml").exists());
}

#[test]
fn a_study_on_truth_names_what_is_wrong() {
    let scratch = common::scratch("explore_bad_input");
    let (rc, _, err) = common::raul_run(&[
        "study",
        "--truth",
        scratch.to_str().unwrap(),
        "--out",
        scratch.join("out").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("synth_summary.json"), "{err}");

    let dir = scratch.join("synth");
    synth_cli(&[
        "--json",
        "synth",
        "--preset",
        "tiny",
        "--trajectories-only",
        "--seed",
        "3",
        "--out",
        dir.to_str().unwrap(),
    ]);
    let poses = dir.join("truth/p01_poses.csv");
    let text = std::fs::read_to_string(&poses).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    // Line 5 of the file: its tx is not a number.
    let mut cells: Vec<&str> = lines[4].split(',').collect();
    cells[2] = "nan";
    lines[4] = cells.join(",");
    std::fs::write(&poses, lines.join("\n")).unwrap();
    let (rc, _, err) = common::raul_run(&[
        "study",
        "--truth",
        dir.to_str().unwrap(),
        "--out",
        scratch.join("out").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("p01_poses.csv") && err.contains("line 5") && err.contains("field"),
        "{err}"
    );
    assert!(!Path::new(&scratch.join("out")).exists(), "no half study");
}
