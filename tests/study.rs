//! `raul study` on two `tiny` synthetic phantoms, without COLMAP: each query's trajectory is the
//! phantom's TRUTH (truth/<id>_poses.csv, camera-to-CT in mm) written in the trajectory format,
//! with a few frames marked as not localized; then the real `raul centerline` and `raul metrics`
//! run on it, and `raul study` reads what they wrote.

mod common;

use std::path::{Path, PathBuf};

use raul::trajectory::Trajectory;

/// A config of `phantom_dir` (written next to its `phantom.toml`, so relative paths resolve)
/// with its workspace in `workspace`, and `edit` applied to the text.
fn config_with_workspace(
    phantom_dir: &Path,
    name: &str,
    workspace: &Path,
    edit: impl Fn(String) -> String,
) -> PathBuf {
    let text = std::fs::read_to_string(phantom_dir.join("phantom.toml")).unwrap();
    let text = text.replace(
        "workspace = \"workspace\"",
        &format!("workspace = \"{}\"", workspace.display()),
    );
    let path = phantom_dir.join(format!("phantom-{name}.toml"));
    std::fs::write(&path, edit(text)).unwrap();
    path
}

/// The truth poses of `video` as a trajectory in the CT frame (the model frame is the CT frame
/// here), frames `gap` not localized.
fn truth_trajectory(phantom_dir: &Path, video: &str, gap: std::ops::Range<usize>) -> Trajectory {
    common::ct_trajectory(&common::truth_poses(phantom_dir, video), gap)
}

/// Trajectories from the truth, then the real `raul centerline` and `raul metrics`.
fn prepare(config: &Path, phantom_dir: &Path, gaps: &[std::ops::Range<usize>]) {
    let c = raul::config::PhantomConfig::load(config).unwrap();
    let ws = raul::workspace::Workspace::new(&c.phantom.workspace);
    for (q, gap) in c.query.iter().zip(gaps) {
        let t = truth_trajectory(phantom_dir, &q.id, gap.clone());
        t.write_csv(&ws.trajectory_csv(&q.id)).unwrap();
    }
    let cfg = config.to_str().unwrap();
    let (rc, _, err) = common::raul_run(&["centerline", cfg]);
    assert_eq!(rc, 0, "{err}");
    let (rc, out, err) = common::raul_run(&["metrics", cfg]);
    assert_eq!(rc, 0, "{err}");
    println!("{out}");
}

#[test]
fn study_of_two_tiny_phantoms_writes_every_file() {
    let scratch = common::scratch("study");
    // Phantom A: the shared tiny phantom (seed 7; its cached workspace is left alone).
    let a_dir = common::tiny_phantom();
    let a_cfg = config_with_workspace(&a_dir, "study", &scratch.join("ws-a"), |t| t);
    // Phantom B: another seed, through the CLI; its expert query relabelled high PGY so the
    // study has all three groups (labels are config data).
    let b_dir = scratch.join("phantom-b");
    let (rc, _, err) = common::raul_run(&[
        "synth",
        "--preset",
        "tiny",
        "--seed",
        "8",
        "--out",
        b_dir.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let b_cfg = config_with_workspace(&b_dir, "study", &scratch.join("ws-b"), |t| {
        t.replacen("group = \"expert\"", "group = \"high_pgy\"", 1)
    });
    prepare(&a_cfg, &a_dir, &[10..14, 20..23]);
    prepare(&b_cfg, &b_dir, &[5..9, 30..31]);

    let out = scratch.join("study-out");
    let (rc, stdout, err) = common::raul_run(&[
        "study",
        a_cfg.to_str().unwrap(),
        b_cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["ok"], true);
    let study = &v["study"];
    assert_eq!(study["queries"].as_array().unwrap().len(), 4);

    // Every file.
    for f in ["study.json", "metrics.csv", "table2.md", "report.html"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let figures: Vec<String> = study["files"]["figures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap().to_string())
        .collect();
    // 7 box plots (Table II's four, calyces missed, time near the wall, wall inspected) + 4
    // trajectories, PNG and SVG each.
    assert_eq!(figures.len(), 22, "{figures:?}");
    for f in &figures {
        let p = out.join(f);
        assert!(
            p.is_file() && std::fs::metadata(&p).unwrap().len() > 1000,
            "{f}"
        );
    }
    // report.html embeds every PNG and names every figure.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    // The calyx table of every query (issue #20), and the new metrics compared by group.
    assert_eq!(html.matches("<h3>").count(), 4, "one calyx table per query");
    assert!(html.contains("Calyces reached and missed"));
    let keys: Vec<&str> = study["comparisons"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["metric"].as_str().unwrap())
        .collect();
    assert!(
        keys.contains(&"calyces_missed") && keys.contains(&"wall_close_s"),
        "{keys:?}"
    );
    for f in figures.iter().filter(|f| f.ends_with(".png")) {
        assert!(
            html.contains(&format!("data-file=\"{f}\"")),
            "{f} not in report"
        );
        let svg = f.trim_end_matches(".png").to_string() + ".svg";
        assert!(html.contains(&svg), "{svg} not in report");
    }
    assert_eq!(
        html.matches("src=\"data:image/png;base64,").count(),
        figures.len() / 2,
        "every PNG embedded"
    );
    // No NaN or infinity in the text (the base64 images and the 3-D view's script and data
    // left out).
    let without_scripts: String = html
        .split("<script")
        .map(|part| part.split_once("</script>").map_or(part, |(_, rest)| rest))
        .collect();
    let text: String = without_scripts
        .split("base64,")
        .map(|part| part.split_once('"').map_or(part, |(_, rest)| rest))
        .collect();
    assert!(!text.contains("NaN") && !text.contains("inf"), "{text}");
    for h in ["Table II", "Conventions", "Coverage", "Mann-Whitney"] {
        assert!(html.contains(h), "{h}");
    }
    // One 3-D view per phantom, each drawing its two queries' trajectories in a real browser.
    assert_eq!(html.matches("<div class=\"view3d\"").count(), 2);
    let browser = common::chromium(&out.join("report.html"), &scratch.join("report.png"), 1400);
    assert!(browser.console.is_empty(), "console: {:?}", browser.console);
    for id in ["view-0", "view-1"] {
        let drawn = common::view_attribute(&browser.dom, id, "data-drawn")
            .unwrap_or_else(|| panic!("{id} did not draw"));
        println!("{id}: {drawn}");
        assert!(!drawn.contains(" 0 points"), "{id}: {drawn}");
    }
    // Whether to trust it: the accuracy section, when and with what it was made.
    assert!(
        html.contains("<h2>Can these trajectories be trusted?</h2>"),
        "accuracy section"
    );
    assert!(
        html.contains("no EM export: accuracy not measured"),
        "queries without EM say so"
    );
    let made = html
        .split("<p class=\"made\">Made ")
        .nth(1)
        .expect("a made line");
    let today = raul::study::utc_iso8601(raul::workspace::now_unix_s());
    assert!(
        made.starts_with(&today[..10]),
        "dated today: {}",
        &made[..40]
    );
    assert!(
        made.contains(&format!("RAUL {}", env!("CARGO_PKG_VERSION"))),
        "{}",
        &made[..60]
    );
    let sha = {
        use sha2::{Digest, Sha256};
        format!("{:x}", Sha256::digest(std::fs::read(&a_cfg).unwrap()))
    };
    assert!(
        html.contains(&format!("title=\"{sha}\"")),
        "config hash of phantom A"
    );
    assert!(html.contains("How to read them") && html.contains("lower is smoother"));
    assert!(
        html.contains("<b>Split (s)</b>"),
        "the columns are explained"
    );
    // No internal keys in what a person reads: text outside tags, <code>, <style> and images.
    let mut visible = String::new();
    let mut rest = text.as_str();
    while let Some(i) = rest.find('<') {
        let tag_end = rest[i..].find('>').map_or(rest.len(), |j| i + j + 1);
        visible.push_str(&rest[..i]);
        let tag = &rest[i..tag_end];
        rest = &rest[tag_end..];
        for (open, close) in [("<code", "</code>"), ("<style", "</style>")] {
            if tag.starts_with(open) {
                rest = rest.find(close).map_or("", |j| &rest[j + close.len()..]);
            }
        }
        visible.push(' ');
    }
    visible.push_str(rest);
    for key in [
        "duration_adj_s_per_mm",
        "path_length_norm",
        "ldlj_t",
        "ldlj_a",
    ] {
        assert!(!visible.contains(key), "internal key {key} in visible text");
    }

    // metrics.csv: one row per query, with phantom, group and coverage.
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 5, "{csv}");
    assert!(lines[0].starts_with("phantom,query,participant,group,"));
    assert!(lines[0].ends_with(",coverage"));
    assert!(lines.iter().any(|l| l.contains(",high_pgy,")));
    // Coverage of A's p01: frames 10..14 are not localized.
    let a_p01 = &study["queries"][0];
    let total = a_p01["metrics"]["frames"]["total"].as_f64().unwrap();
    let cov = a_p01["coverage"].as_f64().unwrap();
    assert!(((total - 4.0) / total - cov).abs() < 1e-9, "{cov}");

    // Table II: three groups, single-member groups said so, and the U test (1 high vs 2 low:
    // exact, p can not be small).
    let table = std::fs::read_to_string(out.join("table2.md")).unwrap();
    println!("{table}");
    assert!(table.contains("Expert (n = 1)") && table.contains("High PGY (n = 1)"));
    assert!(table.contains("Low PGY (n = 2)"));
    assert!(table.contains("no SD"), "{table}");
    assert!(!table.contains("NaN"));
    let cmp = &study["comparisons"][0];
    assert_eq!(cmp["metric"], "ldlj_t");
    assert_eq!(cmp["first_group"], "low_pgy");
    assert_eq!(
        (cmp["n_first"].as_u64(), cmp["n_second"].as_u64()),
        (Some(2), Some(1))
    );
    assert_eq!(cmp["test"]["method"], "exact");
    let p = cmp["test"]["p_value"].as_f64().unwrap();
    assert!(p > 0.5 && p <= 1.0, "{p}");

    // The queries are synthetic: their metrics carry the truth of the same frames, and the
    // study reports the error of every metric against it (the gaps above are short enough to
    // be bridged, so the localized path is the truth's with chords across them: shorter).
    let check = &study["truth_check"];
    assert_eq!(check["queries"], 4);
    let errors = check["errors"].as_array().unwrap();
    // Table II's four and the three anatomy metrics.
    assert_eq!(errors.len(), 7);
    for e in errors {
        // These workspaces have trajectories but no frames, so no camera: no inspected
        // surface.
        if e["metric"] == "inspected_pct" {
            assert_eq!(e["n"], 0, "{e}");
            continue;
        }
        assert_eq!(e["n"], 4, "{e}");
        let (bias, mae) = (e["bias"].as_f64().unwrap(), e["mae"].as_f64().unwrap());
        assert!(mae >= bias.abs() && mae.is_finite(), "{e}");
    }
    let l = errors
        .iter()
        .find(|e| e["metric"] == "path_length_norm")
        .unwrap();
    assert!(l["bias"].as_f64().unwrap() < 0.0, "{l}");
    assert!(table.contains("Against the ground truth (4 synthetic queries)"));
    assert!(html.contains("Against the ground truth"));

    // A leftover of a killed run (its pid is gone) is cleaned up by the next run.
    let stale = scratch.join(".study-out.tmp-999999999");
    std::fs::create_dir_all(stale.join("figures")).unwrap();

    // Again into the same folder: replaced whole. A folder that is not a study is refused.
    let (rc, _, err) = common::raul_run(&[
        "study",
        a_cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 0, "{err}");
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3);
    assert!(!out.join("figures/trajectory_synth-tiny-8_p01.png").exists());
    assert!(!stale.exists());
    let (rc, _, err) = common::raul_run(&[
        "study",
        a_cfg.to_str().unwrap(),
        "--out",
        scratch.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2);
    assert!(err.contains("not a RAUL study folder"), "{err}");

    // A file of the user's in an earlier study folder: refused, named, kept.
    std::fs::write(out.join("my_notes.txt"), "mine").unwrap();
    let (rc, _, err) = common::raul_run(&[
        "study",
        a_cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("my_notes.txt"), "{err}");
    assert_eq!(
        std::fs::read_to_string(out.join("my_notes.txt")).unwrap(),
        "mine"
    );
    std::fs::remove_file(out.join("my_notes.txt")).unwrap();

    // A query localized again (here: fewer frames) after its metrics: the study refuses the
    // old metrics, naming the query, until `raul metrics` has run on the new trajectory.
    let c = raul::config::PhantomConfig::load(&a_cfg).unwrap();
    let ws = raul::workspace::Workspace::new(&c.phantom.workspace);
    let q = &c.query[0].id;
    let relocalized = truth_trajectory(&a_dir, q, 0..20);
    relocalized.write_csv(&ws.trajectory_csv(q)).unwrap();
    // An old modification time does not hide it (the check is on content).
    let old = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
    std::fs::File::options()
        .write(true)
        .open(ws.trajectory_csv(q))
        .unwrap()
        .set_modified(old)
        .unwrap();
    let (rc, _, err) = common::raul_run(&[
        "study",
        a_cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "stale metrics used: {err}");
    assert!(
        err.contains(&format!("query {q}")) && err.contains("raul metrics"),
        "{err}"
    );
    let (rc, _, err) = common::raul_run(&["metrics", a_cfg.to_str().unwrap()]);
    assert_eq!(rc, 0, "{err}");
    let (rc, stdout, err) = common::raul_run(&[
        "study",
        a_cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(rc, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let cov = v["study"]["queries"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["query"] == q.as_str())
        .map(|x| x["coverage"].as_f64().unwrap())
        .unwrap();
    let expected = relocalized.coverage();
    println!("after raul metrics: coverage {cov:.3} (the new trajectory's {expected:.3})");
    assert!((cov - expected).abs() < 1e-9, "{cov} vs {expected}");
}

#[test]
fn study_without_metrics_is_a_clear_error_and_writes_nothing() {
    let scratch = common::scratch("study_no_metrics");
    let a_dir = common::tiny_phantom();
    let cfg = config_with_workspace(&a_dir, "study-empty", &scratch.join("ws"), |t| t);
    let out = scratch.join("out");
    let (rc, _, err) = common::raul_run(&[
        "study",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(rc, 2, "{err}");
    assert!(err.contains("raul metrics"), "{err}");
    assert!(!out.exists());
    // No leftover temporary folder either.
    let left: Vec<_> = std::fs::read_dir(&scratch)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("out"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
