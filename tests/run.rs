//! `raul run` on the shared `tiny` phantom with the real COLMAP: every stage in order, and an
//! interrupted run (killed during localization) that resumes to the same trajectory.

mod common;

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

fn trajectory(ws: &Path) -> String {
    std::fs::read_to_string(ws.join("queries/p01/trajectory.csv"))
        .unwrap_or_else(|e| panic!("{}: {e}", ws.display()))
}

#[test]
fn interrupted_run_resumes_to_the_same_trajectory() {
    let whole = common::tiny_workspace("run_whole", common::only_p01);
    let cut = common::tiny_workspace("run_interrupted", common::only_p01);
    assert_eq!(whole.query.len(), 1, "the config keeps only p01");

    // Uninterrupted.
    let (code, out, err) = common::raul_run(&["run", whole.source.to_str().unwrap()]);
    assert_eq!(code, 0, "raul run: {out}\n{err}");
    println!("{out}");
    for step in [
        "reference",
        "register",
        "centerline",
        "localize p01",
        "metrics",
    ] {
        assert!(out.contains(step), "summary names step {step}: {out}");
    }
    assert!(!out.contains("FAILED"), "{out}");
    let ws = &whole.phantom.workspace;
    for f in [
        "registration/model_to_ct.json",
        "anatomy/centerline.json",
        "queries/p01/trajectory.csv",
        "queries/p01/metrics.json",
        "metrics.csv",
    ] {
        assert!(ws.join(f).is_file(), "{f} written");
    }
    let a = trajectory(ws);
    // Run again: nothing to redo, and it says so per step instead of "done 0.1 s".
    let (code, again, err) = common::raul_run(&["run", whole.source.to_str().unwrap()]);
    assert_eq!(code, 0, "raul run again: {again}\n{err}");
    println!("{again}");
    common::assert_up_to_date(
        &again,
        &[
            "reference",
            "register",
            "centerline",
            "localize p01",
            "metrics",
        ],
        "",
    );
    assert!(
        again.contains("localized") && again.contains("computed"),
        "{again}"
    );
    assert!(!again.contains(" done"), "{again}");

    // The phantom folder copied whole (config, videos, CT, EM, truth and the finished
    // workspace) to another place: `raul run` there finds everything up to date.
    let phantom = whole.source.parent().unwrap();
    let copy = common::scratch("run_copied");
    for e in std::fs::read_dir(phantom).unwrap().flatten() {
        let name = e.file_name();
        if e.path().is_dir() && name != "workspace" {
            common::copy_dir(&e.path(), &copy.join(&name));
        }
    }
    common::copy_dir(ws, &copy.join("workspace"));
    std::fs::remove_file(copy.join("workspace/.raul.lock")).ok();
    let text = std::fs::read_to_string(&whole.source).unwrap().replace(
        &format!("workspace = \"{}\"", ws.display()),
        "workspace = \"workspace\"",
    );
    assert!(text.contains("workspace = \"workspace\""), "{text}");
    std::fs::write(copy.join("phantom.toml"), text).unwrap();
    let (code, there, err) =
        common::raul_run(&["run", copy.join("phantom.toml").to_str().unwrap()]);
    assert_eq!(code, 0, "raul run on the copy: {there}\n{err}");
    println!("{there}");
    common::assert_up_to_date(
        &there,
        &[
            "reference",
            "register",
            "centerline",
            "localize p01",
            "metrics",
        ],
        "copied folder, ",
    );
    assert_eq!(
        trajectory(&copy.join("workspace")),
        a,
        "the copy's trajectory is the original's"
    );

    // There, p01's video replaced by a broken one: its localization fails, the earlier
    // results stay on disk marked superseded, and nothing presents them as current.
    let cfg = copy.join("phantom.toml");
    let video = copy.join("videos/p01.mp4");
    let good = std::fs::read(&video).unwrap();
    std::fs::write(&video, b"not a video").unwrap();
    let (code, out, err) = common::raul_run(&["run", cfg.to_str().unwrap()]);
    assert_ne!(code, 0, "a failed localization fails the run: {out}\n{err}");
    println!("{out}");
    assert!(out.contains("FAILED"), "{out}");
    let ws_copy = copy.join("workspace");
    assert!(
        ws_copy.join("queries/p01/failed.json").is_file(),
        "marked superseded"
    );
    assert_eq!(trajectory(&ws_copy), a, "the earlier trajectory is kept");
    let (code, _, err) = common::raul_run(&["metrics", cfg.to_str().unwrap(), "--query", "p01"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("latest localization failed"), "{err}");
    // The video back: the run recomputes the frames and finds the rest up to date.
    std::fs::write(&video, good).unwrap();
    let (code, out, err) = common::raul_run(&["run", cfg.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(
        !ws_copy.join("queries/p01/failed.json").exists(),
        "a success removes the mark"
    );
    assert_eq!(trajectory(&ws_copy), a);
    // A synthetic query: the metrics also hold those of the truth of the same frames.
    let m: raul::metrics::Metrics =
        serde_json::from_slice(&std::fs::read(ws.join("queries/p01/metrics.json")).unwrap())
            .unwrap();
    let t = m.truth.as_ref().expect("metrics.json has a truth block");
    for (what, v) in [
        ("ldlj_t", t.ldlj_t),
        ("ldlj_a", t.ldlj_a),
        ("path_length_norm", t.path_length_norm),
        ("duration_adj_s_per_mm", t.duration_adj_s_per_mm),
    ] {
        assert!(v.is_some_and(f64::is_finite), "truth {what}: {v:?}");
    }
    assert_eq!(t.frames.total, m.frames.total);
    println!(
        "p01 localized vs truth: LDLJ_t {:?} / {:?}, L_norm {:?} / {:?}",
        m.ldlj_t, t.ldlj_t, m.path_length_norm, t.path_length_norm
    );

    // Killed in the middle of p01's localization (its SIFT done, its matching begun: the
    // event is the run's own log line), then run again.
    let mut child = common::raul()
        .args(["-v", "run", cut.source.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let mut sent = false;
        // Read to the end, so the run never blocks on a full pipe.
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(|l| l.ok())
        {
            if !sent && line.contains("localize p01: matching") {
                let _ = tx.send(());
                sent = true;
            }
        }
    });
    if rx.recv_timeout(Duration::from_secs(600)).is_err() {
        let status = child.try_wait().unwrap();
        panic!("p01's matching did not start (run status {status:?})");
    }
    let finished_early = child.try_wait().unwrap().is_some();
    child.kill().unwrap();
    child.wait().unwrap();
    reader.join().unwrap();
    assert!(!finished_early, "the run was still localizing when killed");
    assert!(
        !cut.phantom
            .workspace
            .join("queries/p01/trajectory.csv")
            .exists(),
        "no trajectory from the killed run"
    );
    let (code, out, err) = common::raul_run(&["run", cut.source.to_str().unwrap()]);
    assert_eq!(code, 0, "resumed raul run: {out}\n{err}");
    let b = trajectory(&cut.phantom.workspace);
    assert_eq!(a.lines().count(), b.lines().count(), "{a}\n---\n{b}");
    let (ta, tb) = (
        whole.phantom.workspace.join("queries/p01/trajectory.csv"),
        cut.phantom.workspace.join("queries/p01/trajectory.csv"),
    );
    common::assert_same_localization(&ta, &tb, "uninterrupted vs resumed");
}

#[test]
fn two_jobs_localize_every_query_as_one_at_a_time() {
    let one = common::tiny_workspace("run_jobs_1", |t| t);
    let two = common::tiny_workspace("run_jobs_2", |t| t);
    assert!(
        one.query.len() >= 2,
        "the tiny phantom has queries to share out"
    );
    let (code, out1, err) = common::raul_run(&["run", one.source.to_str().unwrap()]);
    assert_eq!(code, 0, "raul run: {out1}\n{err}");
    let (code, out2, err) =
        common::raul_run(&["run", two.source.to_str().unwrap(), "--jobs", "2", "-v"]);
    assert_eq!(code, 0, "raul run --jobs 2: {out2}\n{err}");
    println!("{out2}");
    assert!(
        err.contains("jobs=2") && err.contains("threads_each"),
        "the run says how it shares the cores: {err}"
    );
    // Every query's step, in the config's order, as one at a time reports them.
    let steps = |out: &str| -> Vec<String> {
        out.lines()
            .filter_map(|l| l.trim_start().strip_prefix("localize "))
            .map(|l| l.split_whitespace().next().unwrap_or("").to_string())
            .collect()
    };
    let ids: Vec<String> = one.query.iter().map(|q| q.id.clone()).collect();
    assert_eq!(steps(&out1), ids, "{out1}");
    assert_eq!(steps(&out2), ids, "{out2}");
    assert!(!out2.contains("FAILED"), "{out2}");
    for q in &one.query {
        let rel = format!("queries/{}/trajectory.csv", q.id);
        common::assert_same_localization(
            &one.phantom.workspace.join(&rel),
            &two.phantom.workspace.join(&rel),
            &format!("{}: one at a time vs two jobs", q.id),
        );
    }
    let m1 = std::fs::read_to_string(one.phantom.workspace.join("metrics.csv")).unwrap();
    let m2 = std::fs::read_to_string(two.phantom.workspace.join("metrics.csv")).unwrap();
    assert_eq!(m1.lines().count(), m2.lines().count(), "{m1}\n{m2}");
}

#[test]
fn query_features_are_extracted_while_the_reference_is_mapped() {
    // The shared reference without its model: `raul run` maps it, and meanwhile extracts
    // p01's features (they need only the reference's database).
    let config = common::tiny_workspace("run_features_ahead", common::only_p01);
    let ws = config.phantom.workspace.clone();
    for d in ["reference/model", "reference/other_models"] {
        std::fs::remove_dir_all(ws.join(d)).unwrap();
    }
    for f in ["reference/summary.json", "stages/reference__model.json"] {
        std::fs::remove_file(ws.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    let (code, out, err) = common::raul_run(&["run", config.source.to_str().unwrap(), "-v"]);
    assert_eq!(code, 0, "raul run: {out}\n{err}");
    println!("{out}");
    let ahead: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("features extracted while the reference is mapped"))
        .collect();
    assert!(
        ahead.len() == 1 && ahead[0].contains("p01") && ahead[0].contains("ran=true"),
        "p01's features extracted ahead, once: {ahead:?}\n{err}"
    );
    // ... and not again by its localization, which used them.
    let extracted = err.lines().filter(|l| l.contains("query features")).count();
    assert_eq!(extracted, 1, "{err}");
    assert!(
        common::step_line(&out, "reference").contains("done"),
        "{out}"
    );
    assert!(!out.contains("FAILED"), "{out}");
    let s: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(ws.join("queries/p01/localization.json")).unwrap(),
    )
    .unwrap();
    let coverage = s["coverage_pct"].as_f64().unwrap();
    println!("p01 localized {coverage:.1}% after the features ahead");
    assert!(coverage > 80.0, "{coverage}");
    // A rerun finds everything up to date (and extracts nothing ahead: the model is current).
    let (code, again, err) = common::raul_run(&["run", config.source.to_str().unwrap(), "-v"]);
    assert_eq!(code, 0, "{again}\n{err}");
    common::assert_up_to_date(&again, &["reference", "localize p01"], "");
    assert!(
        !err.contains("features extracted while the reference is mapped"),
        "{err}"
    );
}

/// The pids of running `colmap` processes whose command line mentions `needle`.
fn colmap_children(needle: &str) -> Vec<(u32, String)> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if cmd.contains("colmap ") && cmd.contains(needle) {
            found.push((pid, cmd));
        }
    }
    found
}

#[test]
fn ctrl_c_stops_colmap_releases_the_lock_and_the_run_resumes() {
    let config = common::tiny_workspace("run_sigint", common::only_p01);
    let ws = config.phantom.workspace.clone();
    let child = common::raul()
        .args(["run", config.source.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for a COLMAP child working on this workspace's query (registration or mapping).
    let needle = ws.join("tmp").to_string_lossy().into_owned();
    let t = Instant::now();
    let mut seen = String::new();
    while t.elapsed() < Duration::from_secs(600) {
        if let Some((_, cmd)) = colmap_children(&needle)
            .into_iter()
            .find(|(_, c)| c.contains("image_registrator") || c.contains("mapper"))
        {
            seen = cmd;
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!seen.is_empty(), "no COLMAP registration or mapper started");
    println!("interrupting during: {}", &seen[..seen.len().min(120)]);
    let status = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    let last = err.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("interrupted; run the same command again"),
        "{last}"
    );
    assert!(!ws.join(".raul.lock").exists(), "the lock is released");
    assert!(
        colmap_children(&needle).is_empty(),
        "COLMAP was stopped with it"
    );
    // Run again: it resumes (the reference and the query's matching are not redone), and what
    // the interrupted run left in tmp/ is gone.
    let (code, again, err) = common::raul_run(&["run", config.source.to_str().unwrap()]);
    assert_eq!(code, 0, "{again}\n{err}");
    println!("{again}");
    let line = common::step_line(&again, "reference");
    assert!(line.contains("up to date"), "{line}");
    assert!(ws.join("queries/p01/trajectory.csv").is_file());
    let left: Vec<_> = std::fs::read_dir(ws.join("tmp"))
        .map(|r| r.flatten().map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "left in tmp/: {left:?}");
}

#[test]
fn a_failed_registration_is_named_by_the_steps_it_stops() {
    let config = common::tiny_workspace("run_bad_register", |t| {
        common::only_p01(t).replacen("frame = \"000045.png\"", "frame = \"000999.png\"", 1)
    });
    let (code, out, err) = common::raul_run(&["run", config.source.to_str().unwrap()]);
    println!("{out}");
    assert_ne!(code, 0, "{out}\n{err}");
    let line = |step: &str| common::step_line(&out, step).to_string();
    assert!(line("register").contains("FAILED"), "{out}");
    assert!(
        line("register").contains("000999.png"),
        "names the landmark: {out}"
    );
    for step in ["metrics", "evaluate"] {
        let l = line(step);
        assert!(l.contains("the CT registration failed"), "{step}: {l}");
        assert!(!l.contains("not registered"), "{step}: {l}");
    }
}
