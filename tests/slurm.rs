//! A study run as Slurm jobs on a real one-node Slurm (slurmctld + slurmd + munged, started by
//! `scripts/slurm-cluster start DIR`; `.ci/run` starts it and sets `RAUL_SLURM_TEST=1` and
//! `SLURM_CONF`). Without `RAUL_SLURM_TEST=1` the test says so and passes without running.
//!
//! 1. The tiny phantom's study through `raul study --scheduler slurm` gives the trajectories
//!    and metrics of `raul run` + `raul study` on one machine, with the two query tasks running
//!    at once (the workspace lock does not serialise the array).
//! 2. One array task killed (`scancel` of one index): `raul status` reports it failed, the study
//!    job does not run, and submitting again runs only that query, recomputing nothing done.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn slurm_wanted() -> bool {
    std::env::var("RAUL_SLURM_TEST").is_ok_and(|v| v == "1")
}

/// `raul --json status DIR`, parsed.
fn status(dir: &Path) -> serde_json::Value {
    let (code, out, err) = common::raul_run(&["--json", "status", dir.to_str().unwrap()]);
    assert_eq!(code, 0, "raul status: {out}\n{err}");
    serde_json::from_str::<serde_json::Value>(&out).unwrap()["status"].clone()
}

fn state(v: &serde_json::Value) -> String {
    v["state"].as_str().unwrap_or("").to_string()
}

/// The queries' states of the first phantom, in config order.
fn query_states(s: &serde_json::Value) -> Vec<(String, String)> {
    s["phantoms"][0]["queries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|q| (q[0].as_str().unwrap().to_string(), state(&q[1])))
        .collect()
}

/// Wait (at most `limit`) until the study job is no longer pending or running; its status.
fn wait_for_study(dir: &Path, limit: Duration) -> serde_json::Value {
    let started = Instant::now();
    loop {
        let s = status(dir);
        let st = state(&s["study"]);
        if st != "pending" && st != "running" && st != "completing" && st != "configuring" {
            return s;
        }
        assert!(
            started.elapsed() < limit,
            "the study's jobs did not end within {limit:?}: {s:#}"
        );
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// `raul study CONFIG --out DIR --scheduler slurm --cpus 1 --mem 2G`: its stdout.
fn submit(config: &Path, out: &Path) -> String {
    let (code, stdout, err) = common::raul_run(&[
        "study",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--scheduler",
        "slurm",
        "--cpus",
        "1",
        "--mem",
        "2G",
    ]);
    assert_eq!(code, 0, "raul study --scheduler slurm: {stdout}\n{err}");
    println!("{stdout}");
    stdout
}

/// The first and last log timestamps (RFC 3339, UTC: they sort as text) of a task's log.
fn log_span(log: &Path) -> (String, String) {
    let text = std::fs::read_to_string(log).unwrap_or_else(|e| panic!("{}: {e}", log.display()));
    let stamps: Vec<&str> = text
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|w| w.len() > 20 && w.starts_with("20") && w.ends_with('Z'))
        .collect();
    assert!(stamps.len() >= 2, "{}: {text}", log.display());
    (stamps[0].to_string(), stamps[stamps.len() - 1].to_string())
}

fn modified(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p)
        .and_then(|m| m.modified())
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn a_study_on_slurm_gives_the_local_results_and_resumes_after_a_killed_task() {
    if !slurm_wanted() {
        println!(
            "skipped: needs a running Slurm and RAUL_SLURM_TEST=1 (.ci/run starts one with scripts/slurm-cluster)"
        );
        return;
    }
    // The same phantom twice, with the shared reference in each workspace.
    let local = common::tiny_workspace("slurm_local", |t| t);
    let cluster = common::tiny_workspace("slurm_cluster", |t| t);
    assert!(local.query.len() >= 2, "an array of more than one task");

    let t = Instant::now();
    let (code, out, err) = common::raul_run(&["run", local.source.to_str().unwrap()]);
    assert_eq!(code, 0, "raul run: {out}\n{err}");
    let local_study = common::scratch("slurm_local_study");
    let (code, out, err) = common::raul_run(&[
        "study",
        local.source.to_str().unwrap(),
        "--out",
        local_study.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "raul study: {out}\n{err}");
    let local_s = t.elapsed().as_secs_f64();

    // --- 1. the whole study on Slurm ---
    let study = common::scratch("slurm_study");
    let t = Instant::now();
    let printed = submit(&cluster.source, &study);
    assert!(printed.contains("reference of"), "{printed}");
    let s = wait_for_study(&study, Duration::from_secs(900));
    let cluster_s = t.elapsed().as_secs_f64();
    println!("local run + study {local_s:.1} s, Slurm {cluster_s:.1} s\n{s:#}");
    assert_eq!(state(&s["study"]), "done", "{s:#}");
    assert_eq!(state(&s["phantoms"][0]["reference"]), "done", "{s:#}");
    for (id, st) in query_states(&s) {
        assert_eq!(st, "done", "query {id}: {s:#}");
    }
    for name in [
        "01-reference.sbatch",
        "01-queries.sbatch",
        "study.sbatch",
        "jobs.json",
    ] {
        assert!(study.join("slurm").join(name).is_file(), "slurm/{name}");
    }
    assert!(study.join("report.html").is_file() && study.join("study.json").is_file());
    // The same trajectories and metrics as the local run.
    for q in &local.query {
        let rel = format!("queries/{}/trajectory.csv", q.id);
        common::assert_same_localization(
            &local.phantom.workspace.join(&rel),
            &cluster.phantom.workspace.join(&rel),
            &format!("{}: local vs Slurm", q.id),
        );
    }
    let metrics = |dir: &Path| -> Vec<Vec<String>> {
        std::fs::read_to_string(dir.join("metrics.csv"))
            .unwrap()
            .lines()
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect()
    };
    let (ml, mc) = (metrics(&local_study), metrics(&study));
    assert_eq!(ml.len(), mc.len());
    assert_eq!(ml[0], mc[0], "the same columns");
    for (a, b) in ml.iter().zip(&mc).skip(1) {
        for ((col, x), y) in ml[0].iter().zip(a).zip(b) {
            match (x.parse::<f64>(), y.parse::<f64>()) {
                // Localization varies slightly run to run (see assert_same_localization).
                (Ok(x), Ok(y)) => assert!(
                    (x - y).abs() <= 0.02 * x.abs().max(y.abs()).max(1.0),
                    "{col}: local {x} vs Slurm {y}"
                ),
                _ => assert_eq!(x, y, "{col}"),
            }
        }
    }
    // The two query tasks ran at the same time.
    let logs: Vec<PathBuf> = s["phantoms"][0]["queries"]
        .as_array()
        .unwrap()
        .iter()
        .map(|q| PathBuf::from(q[1]["log"].as_str().unwrap()))
        .collect();
    let (a, b) = (log_span(&logs[0]), log_span(&logs[1]));
    assert!(
        a.0 < b.1 && b.0 < a.1,
        "the tasks overlap in time: {a:?} {b:?}"
    );

    // A lock left on the shared disk by a task of another node that was killed outright: its
    // Slurm job has ended, so the lock is stale and taken over.
    let ws = &cluster.phantom.workspace;
    let first_task = s["phantoms"][0]["queries"][0][1]["job"]
        .as_str()
        .unwrap()
        .to_string();
    let stale = ws
        .join("queries")
        .join(&cluster.query[0].id)
        .join(".raul.lock");
    std::fs::write(
        &stale,
        serde_json::json!({
            "pid": 1, "host": "another-node", "command": "raul run --query",
            "started_unix_s": 0, "slurm_job": first_task
        })
        .to_string(),
    )
    .unwrap();
    let (code, out, err) = common::raul_run(&[
        "run",
        cluster.source.to_str().unwrap(),
        "--query",
        &cluster.query[0].id,
    ]);
    assert_eq!(code, 0, "a dead node's lock is taken over: {out}\n{err}");
    assert!(!stale.exists());

    // --- 2. one array task killed, then the study submitted again ---
    for q in &cluster.query {
        std::fs::remove_dir_all(ws.join("queries").join(&q.id)).unwrap();
    }
    let printed = submit(&cluster.source, &study);
    assert!(
        !printed.contains("reference of"),
        "the reference is done: {printed}"
    );
    let jobs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(study.join("slurm/jobs.json")).unwrap())
            .unwrap();
    let last = &jobs["submissions"].as_array().unwrap().last().unwrap()["jobs"];
    let array = last
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["kind"] == "queries")
        .unwrap()["job_id"]
        .as_str()
        .unwrap()
        .to_string();
    // The second query's task, killed once RAUL works on it (its lock is taken).
    let victim = &cluster.query[1].id;
    let lock = ws.join("queries").join(victim).join(".raul.lock");
    let t = Instant::now();
    while !lock.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(300),
            "task 1 never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let ok = Command::new("scancel")
        .arg(format!("{array}_1"))
        .status()
        .unwrap();
    assert!(ok.success());
    let s = wait_for_study(&study, Duration::from_secs(600));
    println!("after scancel {array}_1:\n{}", {
        let (_, out, _) = common::raul_run(&["status", study.to_str().unwrap()]);
        out
    });
    let states = query_states(&s);
    assert_eq!(states[0].1, "done", "{s:#}");
    assert_eq!(states[1].1, "failed", "the killed task: {s:#}");
    assert_ne!(
        state(&s["study"]),
        "done",
        "no study without every query: {s:#}"
    );
    assert!(!lock.exists(), "the killed task released its query's lock");
    let first = ws.join("queries").join(&cluster.query[0].id);
    let kept = modified(&first.join("trajectory.csv"));

    let printed = submit(&cluster.source, &study);
    assert!(
        printed.contains(&format!("1 query of {}", cluster.phantom.name))
            && printed.contains(&format!("({victim})")),
        "only the killed query again: {printed}"
    );
    assert!(printed.contains("already done"), "{printed}");
    let s = wait_for_study(&study, Duration::from_secs(600));
    assert_eq!(state(&s["study"]), "done", "{s:#}");
    for (id, st) in query_states(&s) {
        assert_eq!(st, "done", "query {id}: {s:#}");
    }
    assert_eq!(
        modified(&first.join("trajectory.csv")),
        kept,
        "the query that was done was not recomputed"
    );
    common::assert_same_localization(
        &local
            .phantom
            .workspace
            .join(format!("queries/{victim}/trajectory.csv")),
        &ws.join(format!("queries/{victim}/trajectory.csv")),
        "the resubmitted query: local vs Slurm",
    );
}

#[test]
fn a_query_run_needs_the_reference_steps_and_writes_only_its_query() {
    // The shared reference, not yet registered to the CT (no registration/ in the copy).
    let config = common::tiny_workspace("slurm_query_only", |t| t);
    let cfg = config.source.to_str().unwrap();
    let ws = &config.phantom.workspace;
    let id = &config.query[0].id;
    let (code, out, err) = common::raul_run(&["run", cfg, "--query", id]);
    assert_eq!(code, 2, "{out}\n{err}");
    assert!(
        err.contains("CT registration is missing") && err.contains("--reference-only"),
        "says what to run first: {err}"
    );
    let task = |id: &str| -> serde_json::Value {
        let p = ws.join("queries").join(id).join("task.json");
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    assert_eq!(task(id)["ok"], false, "the refused task is on record");
    let (code, out, err) = common::raul_run(&["run", cfg, "--reference-only"]);
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(
        out.contains("register") && !out.contains("localize"),
        "{out}"
    );
    for q in &config.query {
        assert!(
            !ws.join("queries").join(&q.id).join("features").exists(),
            "{}: no query's features are extracted by the reference job",
            q.id
        );
    }
    let (code, out, err) = common::raul_run(&["run", cfg, "--query", id]);
    assert_eq!(code, 0, "{out}\n{err}");
    println!("{out}");
    for step in ["localize", "metrics", "evaluate"] {
        assert!(out.contains(&format!("{step} {id}")), "{out}");
    }
    let q = ws.join("queries").join(id);
    for f in ["trajectory.csv", "metrics.json", "task.json"] {
        assert!(q.join(f).is_file(), "{f}");
    }
    let others: Vec<String> = std::fs::read_dir(ws.join("queries"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(others, std::slice::from_ref(id), "only its own folder");
    assert!(
        !ws.join("metrics.csv").exists(),
        "the phantom's metrics.csv is the study's to write"
    );
    assert_eq!(task(id)["ok"], true, "{}", task(id));
}

#[test]
fn a_dry_run_writes_readable_scripts_and_submits_nothing() {
    let config = common::tiny_workspace("slurm_dry_run", |t| t);
    let out = common::scratch("slurm_dry_run_study");
    let (code, stdout, err) = common::raul_run(&[
        "study",
        config.source.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--scheduler",
        "slurm",
        "--dry-run",
        "--partition",
        "short",
        "--time",
        "01:00:00",
        "--cpus",
        "2",
    ]);
    assert_eq!(code, 0, "{stdout}\n{err}");
    assert!(stdout.contains("not submitted (--dry-run)"), "{stdout}");
    let read = |name: &str| std::fs::read_to_string(out.join("slurm").join(name)).unwrap();
    let reference = read("01-reference.sbatch");
    assert!(
        reference.contains("#SBATCH --partition=short\n"),
        "{reference}"
    );
    assert!(
        reference.contains("#SBATCH --time=01:00:00\n"),
        "{reference}"
    );
    assert!(
        reference.contains("#SBATCH --cpus-per-task=2\n"),
        "{reference}"
    );
    assert!(reference.contains("--reference-only"), "{reference}");
    let queries = read("01-queries.sbatch");
    let ids: Vec<String> = config.query.iter().map(|q| format!("'{}'", q.id)).collect();
    assert!(
        queries.contains(&format!("queries=({})", ids.join(" "))),
        "{queries}"
    );
    assert!(queries.contains("--query \"$id\""), "{queries}");
    let study = read("study.sbatch");
    assert!(
        study.contains(" metrics ") && study.contains(" study "),
        "{study}"
    );
    let jobs: serde_json::Value = serde_json::from_str(&read("jobs.json")).unwrap();
    let last = &jobs["submissions"][0];
    assert_eq!(last["dry_run"], true);
    assert!(last["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .all(|j| j["job_id"].is_null()));
    // A folder holding only slurm/ is one `raul study` may write into.
    assert!(!out.join("study.json").exists());
}
