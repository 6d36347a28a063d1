//! Fault injection: `raul run` of the tiny phantom (p01 only) from an empty workspace, killed
//! with SIGKILL at a seeded random moment in each of its steps (reference SIFT, matching and
//! mapping, register, the query's SIFT, matching and registration, metrics), each time
//! followed by a resume, then let finish. The finished workspace must be whole: nothing left in `tmp/` or as a temporary
//! sibling, no lock, every stage up to date on the next run, and the reference model the same
//! as an uninterrupted reconstruction of the same phantom.

mod common;

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use raul::colmap::model::Reconstruction;

/// Temporary siblings (`.NAME.tmp-PID`, `.NAME.old-PID`) anywhere under `dir`.
fn leftovers(dir: &Path, out: &mut Vec<String>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') && (name.contains(".tmp-") || name.contains(".old-")) {
            out.push(e.path().display().to_string());
        } else if e.path().is_dir() {
            leftovers(&e.path(), out);
        }
    }
}

#[test]
fn killed_at_random_moments_and_resumed_the_run_ends_whole() {
    let shared = common::tiny_reference();
    let dir = common::tiny_phantom();
    let ws = common::scratch("faults");
    let text = std::fs::read_to_string(dir.join("phantom.toml")).unwrap();
    let text = common::only_p01(text.replace(
        "workspace = \"workspace\"",
        &format!("workspace = \"{}\"", ws.display()),
    ));
    let cfg = dir.join("phantom-faults.toml");
    std::fs::write(&cfg, text).unwrap();

    // One kill in each of these steps (the log line a step starts with), a seeded random
    // moment after it starts; then a run that is let finish.
    let targets = [
        "reference: SIFT",
        "reference: matching",
        "reference: mapping",
        "register",
        "localize p01: SIFT",
        "localize p01: matching",
        "localize p01: registration",
        "metrics",
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut kills = Vec::new();
    let mut finished = false;
    for attempt in 0..=targets.len() {
        let log = ws.with_extension(format!("attempt{attempt}.log"));
        let mut child = common::raul()
            .args(["run", cfg.to_str().unwrap()])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let target = targets.get(attempt).map(|t| format!("] {t}"));
        // The reference's steps take seconds, the later ones a fraction of one.
        let most = if attempt < 3 { 2.0 } else { 0.3 };
        let delay = Duration::from_secs_f64(rng.gen_range(0.0..most));
        let t = Instant::now();
        let mut seen: Option<Instant> = None;
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break Some(s);
            }
            if let Some(target) = &target {
                if seen.is_none()
                    && std::fs::read_to_string(&log)
                        .unwrap_or_default()
                        .contains(target.as_str())
                {
                    seen = Some(Instant::now());
                }
                if seen.is_some_and(|s| s.elapsed() >= delay) {
                    child.kill().unwrap();
                    child.wait().unwrap();
                    break None;
                }
            }
            assert!(
                t.elapsed() < Duration::from_secs(900),
                "attempt {attempt} hangs"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        match status {
            None => kills.push(format!(
                "{} +{:.1} s",
                targets[attempt],
                delay.as_secs_f64()
            )),
            // Finished before the step was reached (it was up to date): no kill this time.
            Some(s) if target.is_some() => {
                assert!(
                    s.success(),
                    "attempt {attempt} failed: see {}",
                    log.display()
                );
                kills.push(format!("{} (finished first)", targets[attempt]));
            }
            Some(s) => {
                assert!(s.success(), "the last run failed: see {}", log.display());
                finished = true;
            }
        }
    }
    println!("killed {} times: {}", kills.len(), kills.join("; "));
    assert!(finished, "the run never finished");
    let landed = kills
        .iter()
        .filter(|k| !k.contains("finished first"))
        .count();
    println!("{landed} of {} kills landed", targets.len());
    assert!(
        landed >= targets.len() / 2,
        "too few kills landed: {kills:?}"
    );

    // Whole: no lock, nothing temporary, nothing to redo.
    assert!(!ws.join(".raul.lock").exists());
    let mut left = Vec::new();
    leftovers(&ws, &mut left);
    assert!(left.is_empty(), "temporary files left: {left:?}");
    let tmp: Vec<_> = std::fs::read_dir(ws.join("tmp"))
        .map(|r| r.flatten().map(|e| e.file_name()).collect())
        .unwrap_or_default();
    assert!(tmp.is_empty(), "left in tmp/: {tmp:?}");
    let (code, again, err) = common::raul_run(&["run", cfg.to_str().unwrap()]);
    assert_eq!(code, 0, "{again}\n{err}");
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
    // The reference model: the same frames at the same places as the uninterrupted one.
    let a = Reconstruction::read(&shared.phantom.workspace.join("reference/model")).unwrap();
    let b = Reconstruction::read(&ws.join("reference/model")).unwrap();
    assert_eq!(a.images.len(), b.images.len());
    let mut worst = 0.0f64;
    for im in a.images.values() {
        let other = b
            .image_by_name(&im.name)
            .unwrap_or_else(|| panic!("{} missing after the kills", im.name));
        worst = worst.max((im.center() - other.center()).norm());
    }
    let centres: Vec<_> = a.images.values().map(|im| im.center()).collect();
    let extent = common::extent(&centres);
    println!(
        "reference: {} frames, camera centres within {worst:.2e} of the uninterrupted model (extent {extent:.2})",
        b.images.len()
    );
    // Not bit for bit: the reference mapper's bundle adjustment runs on every core, and its
    // threads' sums round in the order they finish, which the queries' features extracted
    // beside it (`raul run`) can change (seen once: 6.9e-4). A kill that damaged the model
    // would move frames by far more than 1% of the extent (missing ones fail above).
    assert!(
        worst < 1e-2 * extent,
        "reference camera centres differ by {worst} (extent {extent})"
    );
    assert!(ws.join("queries/p01/trajectory.csv").is_file());
}
