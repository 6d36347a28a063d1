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

    // Killed once the localization of p01 has started, then run again.
    let mut child = common::raul()
        .args(["-q", "run", cut.source.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The localization's scratch database appears once it has started.
    let work = cut
        .phantom
        .workspace
        .join("tmp/localize-queries_p01/database.db");
    let t = Instant::now();
    while !work.exists() && t.elapsed() < Duration::from_secs(600) {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("raul run ended ({status}) before localization started");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(3));
    let finished_early = child.try_wait().unwrap().is_some();
    child.kill().unwrap();
    child.wait().unwrap();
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
    let rows = |s: &str| s.lines().count() - 1;
    println!(
        "uninterrupted and resumed trajectories: {} and {} rows",
        rows(&a),
        rows(&b)
    );
    assert_eq!(a, b, "the resumed run gives the same trajectory");
}
