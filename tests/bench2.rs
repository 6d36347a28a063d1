//! The `bench2` preset (issue #27): queries filmed with the reference's equipment, made hard by
//! episodes. Its appearance records (`truth/appearance.json`, the same with or without
//! rendering) are checked against the documented between-recording ranges, and it is seeded.

mod common;

use std::path::Path;

use serde_json::Value;

/// `raul synth --preset bench2 --trajectories-only` into `out`; returns the summary.
fn synth(out: &Path, seed: u64, extra: &[&str]) -> Value {
    let seed = seed.to_string();
    let mut args = vec![
        "synth",
        "--preset",
        "bench2",
        "--seed",
        &seed,
        "--trajectories-only",
        "-q",
        "--out",
    ];
    let out_s = out.to_str().unwrap();
    args.push(out_s);
    args.extend_from_slice(extra);
    let (rc, _, err) = common::raul_run(&args);
    assert_eq!(rc, 0, "{err}");
    serde_json::from_str(&std::fs::read_to_string(out.join("synth_summary.json")).unwrap()).unwrap()
}

fn read(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn f(v: &Value, key: &str) -> f64 {
    v[key]
        .as_f64()
        .unwrap_or_else(|| panic!("{key} missing in {v}"))
}

/// The table of `SameEquipment` (src/synth/render.rs), written out again here: a change of
/// the preset's ranges must change this test too.
const RANGES: [(&str, f64, f64); 6] = [
    ("exposure", 0.8, 1.2),
    ("turbidity_per_mm", 0.5, 2.0),
    ("backscatter", 0.5, 2.0),
    ("particles", 0.5, 2.0),
    ("contrast_loss", 0.8, 1.25),
    ("specular", 0.9, 1.1),
];

#[test]
fn queries_differ_from_the_reference_only_within_the_documented_ranges() {
    let dir = common::scratch("bench2_ranges");
    let summary = synth(&dir, 4, &[]);
    assert_eq!(summary["preset_version"], "bench2-1");
    assert_eq!(summary["episode_scale"], 1.0);
    let mut episodes = std::collections::BTreeMap::<String, usize>::new();
    let mut groups = std::collections::BTreeSet::new();
    for phantom in summary["phantoms"].as_array().unwrap() {
        let records =
            read(&Path::new(phantom["dir"].as_str().unwrap()).join("truth/appearance.json"));
        let records = records.as_array().unwrap();
        let reference = &records[0]["appearance"];
        assert_eq!(records[0]["id"], "reference");
        assert!(reference["bursts"].as_array().unwrap().is_empty());
        assert!(reference.get("episodes").is_none());
        for rec in &records[1..] {
            let q = &rec["appearance"];
            let id = rec["id"].as_str().unwrap();
            groups.insert(rec["group"].as_str().unwrap().to_string());
            for (key, lo, hi) in RANGES {
                let ratio = f(q, key) / f(reference, key);
                // Particles are a whole number: allow its rounding.
                let slack = if key == "particles" {
                    0.5 / f(reference, key)
                } else {
                    1e-6
                };
                assert!(
                    ratio >= lo - slack && ratio <= hi + slack,
                    "{id} {key}: {ratio:.3} of the reference, outside {lo}–{hi}"
                );
            }
            for k in 0..3 {
                let wb = q["white_balance"][k].as_f64().unwrap()
                    / reference["white_balance"][k].as_f64().unwrap();
                assert!(
                    (0.95 - 1e-6..=1.05 + 1e-6).contains(&wb),
                    "{id} white balance {wb}"
                );
            }
            for k in 1..3 {
                let c = q["fluid_color"][k].as_f64().unwrap()
                    / reference["fluid_color"][k].as_f64().unwrap();
                assert!(
                    (0.97 - 1e-6..=1.03 + 1e-6).contains(&c),
                    "{id} fluid colour {c}"
                );
            }
            // The same sensor, recorder and optics.
            for key in [
                "noise_dn",
                "crf",
                "defocus_px",
                "max_blur_samples",
                "near_defocus",
            ] {
                assert_eq!(q[key], reference[key], "{id} {key}");
            }
            for b in q["bursts"].as_array().unwrap() {
                assert!(f(b, "start_s") >= 2.0);
                *episodes.entry("turbid".into()).or_default() += 1;
            }
            for e in q["episodes"].as_array().into_iter().flatten() {
                assert!(f(e, "end_s") > f(e, "start_s"));
                *episodes
                    .entry(e["kind"].as_str().unwrap().to_string())
                    .or_default() += 1;
            }
        }
    }
    println!("episodes over the preset's 18 queries: {episodes:?}");
    assert_eq!(groups.len(), 3, "{groups:?}");
    for kind in ["turbid", "bubbles", "wall_contact", "glare"] {
        assert!(
            episodes.get(kind).copied().unwrap_or(0) > 0,
            "no {kind}: {episodes:?}"
        );
    }
}

fn tree_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().unwrap() != "synth_summary.json" {
                let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_same_truth_and_a_changed_preset_says_so() {
    let a = common::scratch("bench2_seed_a");
    let b = common::scratch("bench2_seed_b");
    synth(&a, 2, &["--phantoms", "1"]);
    synth(&b, 2, &["--phantoms", "1"]);
    let (ta, tb) = (tree_bytes(&a), tree_bytes(&b));
    assert!(ta.len() > 10, "{}", ta.len());
    assert_eq!(ta, tb, "same seed, same bytes");
    // Another seed: other explorations.
    let c = common::scratch("bench2_seed_c");
    synth(&c, 3, &["--phantoms", "1"]);
    assert_ne!(tree_bytes(&c), ta);

    // A calibration factor is recorded and leaves the trajectories alone.
    let d = common::scratch("bench2_seed_d");
    let s = synth(&d, 2, &["--phantoms", "1", "--episodes", "2"]);
    assert_eq!(s["preset_version"], "bench2-1+episodes-x2");
    assert_eq!(s["episode_scale"], 2.0);
    let poses = |t: &[(String, Vec<u8>)]| {
        t.iter()
            .filter(|(n, _)| n.ends_with("_poses.csv"))
            .cloned()
            .collect::<Vec<_>>()
    };
    let td = tree_bytes(&d);
    assert_eq!(poses(&td), poses(&ta));
    assert_ne!(td, ta, "twice the episodes, another appearance record");

    // Only bench2 has episodes.
    let (rc, _, err) = common::raul_run(&[
        "synth",
        "--preset",
        "tiny",
        "--trajectories-only",
        "--episodes",
        "2",
        "--out",
        common::scratch("bench2_tiny_episodes").to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(
        err.contains("--episodes") && err.contains("bench2"),
        "{err}"
    );

    // A limit above what the preset has is refused, not quietly ignored.
    for (flag, n, has) in [
        ("--queries", "5", "2 per phantom"),
        ("--phantoms", "3", "1 per study"),
    ] {
        let (rc, _, err) = common::raul_run(&[
            "synth",
            "--preset",
            "tiny",
            "--trajectories-only",
            flag,
            n,
            "--out",
            common::scratch("tiny_too_many").to_str().unwrap(),
        ]);
        assert_eq!(rc, 2, "{err}");
        assert!(
            err.contains(&format!("{flag} {n}")) && err.contains(has),
            "{err}"
        );
    }
}
