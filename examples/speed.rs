//! RAUL's speed benchmark (run through `scripts/bench --speed`): how long a query takes to
//! localize against a fixed reference, stage by stage and COLMAP call by COLMAP call, and how
//! that grows with the query's length, next to the targets of issue #19.
//!
//! `cargo run --release --example speed -- [--preset bench] [--seed N] [--out DIR]
//!  [--phantom K] [--queries N] [--lengths 150,300,600,1200] [--resume]`
//!
//! The phantoms are generated once into `--out` with the first N queries each (default 3:
//! `bench`'s p01 + p02 + p03, 2017 frames, enough for every default cut; the rendered videos
//! are the same as with all six). An `--out` generated earlier is used as it is.
//!
//! What it does, on phantom K (default 1) of the preset:
//! 1. the reference (and its CT registration), timed: seconds per frame by step, mapping the
//!    largest, with the COLMAP calls;
//! 2. one long query cut from the phantom's query videos put end to end (their extracted
//!    frames, as an image folder at the analysis rate): prefixes of 150, 300, 600 and 1200
//!    frames, each localized with the phantom's config as it is (the default strategy,
//!    rotation refinement on), printed in seconds per frame and per stage;
//! 3. the 600-frame query profiled: wall time per stage and per COLMAP subcommand; the same
//!    query localized with the earlier default (queries' SIFT at `first_octave = -1`) as the
//!    baseline of the same run, both evaluated against the EM export of the query they were
//!    cut from where they lie inside it (coverage, translation RMSE);
//! 4. the targets side by side: ≤ 60 s (stretch ≤ 30 s) for the 600-frame query, s/frame
//!    flat in the length, the ratio to the paper's hour per query.
//!
//! Every run starts from a fresh workspace unless `--resume` (then the finished stages are
//! kept and their recorded seconds shown). Times are wall clock on this machine; ratios are
//! between runs of this invocation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use raul::colmap::runner::{self, CallTime, Colmap};
use raul::config::PhantomConfig;
use raul::pipeline::localize::{self, LocalizeRequest, LocalizeSummary};
use raul::pipeline::{evaluate, frames, reference, register, Progress};
use raul::video::FrameSet;
use raul::workspace::Workspace;
use serde_json::json;

/// The paper's time per query (about an hour on a desktop PC, for 1–2 minute explorations).
const PAPER_SECONDS_PER_QUERY: f64 = 3600.0;
/// Issue #19's target for a 60 s (600-frame) query, and its stretch goal.
const TARGET_600_S: f64 = 60.0;
const STRETCH_600_S: f64 = 30.0;

mod support;
use support::arg;

fn main() {
    if let Err(e) = run() {
        eprintln!("speed: {e}");
        std::process::exit(1);
    }
}

fn run() -> raul::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (preset, seed) = support::preset_and_seed(&args, "bench")?;
    let lengths: Vec<usize> = arg(&args, "--lengths")
        .unwrap_or_else(|| "150,300,600,1200".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let resume = args.iter().any(|a| a == "--resume");
    let which: usize = arg(&args, "--phantom")
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
        .max(1);
    let out = PathBuf::from(
        arg(&args, "--out").unwrap_or_else(|| format!("target/bench/speed-{preset}-{seed}")),
    );
    let colmap = Colmap::find()?;
    let started = Instant::now();

    // ---- the phantom (generated once, kept between runs) ----
    let queries: usize = arg(&args, "--queries")
        .and_then(|s| s.parse().ok())
        .unwrap_or(3)
        .max(1);
    let synth = support::phantoms_once(preset, seed, &out, Some(which), Some(queries), false)?;
    let summary_path = out.join("synth_summary.json");
    let phantom = synth
        .phantoms
        .get(which - 1)
        .ok_or_else(|| raul::Error::input(&summary_path, format!("has no phantom {which}")))?;
    let dir = support::phantom_dir(&synth, phantom, &out);
    let original = PhantomConfig::load(&dir.join("phantom.toml"))?;
    let ws_dir = dir.join("speed-workspace");
    if !resume {
        let _ = std::fs::remove_dir_all(&ws_dir);
    }
    let none = Progress::none();

    // ---- the frames of the source queries, in the speed workspace ----
    let base_cfg = write_config(&dir, "phantom-speed-frames.toml", &original, &[])?;
    let ws = Workspace::new(&base_cfg.phantom.workspace);
    let mut long: Vec<PathBuf> = Vec::new();
    for q in &original.query {
        let (set, _) = frames::run(&base_cfg, &ws, &q.id, false, &mut |_, _| {})?;
        let folder = ws.frames_dir(&q.id);
        long.extend(set.frames.iter().map(|f| folder.join(&f.name)));
    }
    let first = &original.query[0];
    let first_frames = FrameSet::load(&ws.frames_dir(&first.id))?.frames.len();
    let lengths: Vec<usize> = lengths.into_iter().filter(|&n| n <= long.len()).collect();
    println!(
        "# speed: {preset} seed {seed}, phantom {}; one long query of {} frames ({} end to end), cut into {:?}",
        original.phantom.name,
        long.len(),
        original
            .query
            .iter()
            .map(|q| q.id.as_str())
            .collect::<Vec<_>>()
            .join(" + "),
        lengths
    );

    // The cut queries as image folders (links to the extracted frames).
    let cuts = dir.join("speed-queries");
    let mut queries = Vec::new();
    for &n in &lengths {
        let id = format!("q{n}");
        let folder = cuts.join(&id);
        let _ = std::fs::remove_dir_all(&folder);
        std::fs::create_dir_all(&folder).map_err(raul::error::io_err(&folder))?;
        for (i, src) in long.iter().take(n).enumerate() {
            let link = folder.join(format!("{i:06}.png"));
            std::os::unix::fs::symlink(src, &link).map_err(raul::error::io_err(&link))?;
        }
        // Inside the first source query: its EM export (same clock) measures the accuracy.
        let em = (n <= first_frames).then_some(first);
        queries.push(CutQuery {
            id,
            folder,
            em: em.and_then(|q| q.em.clone().map(|p| (p, q.em_time_offset_s))),
            first_octave: None,
        });
    }
    // The baseline of this run: the 600-frame cut with the earlier default (queries' SIFT on
    // the doubled image, as the reference).
    let profiled = lengths
        .iter()
        .position(|&n| n == 600)
        .unwrap_or(lengths.len().saturating_sub(1));
    let mut before = queries[profiled].clone();
    before.id = format!("{}_octave-1", before.id);
    before.first_octave = Some(-1);
    let mut all = queries.clone();
    all.push(before.clone());
    let config = write_config(&dir, "phantom-speed.toml", &original, &all)?;

    // ---- reference ----
    runner::reset_call_profile();
    let t = Instant::now();
    let r = reference::run(&config, &ws, &colmap, false, &none)?;
    let ref_wall = t.elapsed().as_secs_f64();
    let ref_calls = runner::call_profile();
    register::run(&config, &ws, false, &none)?;
    let n = r.frames as f64;
    let s = &r.seconds;
    println!(
        "## reference ({} frames, {:.0} keypoints each)",
        r.frames, r.mean_keypoints
    );
    println!(
        "{}/{} registered; s/frame: extraction {:.3}, vocabulary {:.3}, retrieval {:.3}, matching {:.3}, verification {:.3}, mapping {:.3}; total {:.1} s ({:.2} s/frame){}",
        r.registered, r.frames, s.extraction / n, s.vocabulary / n, s.retrieval / n, s.matching / n,
        s.verification / n, s.mapping / n, ref_wall, ref_wall / n,
        if r.up_to_date { " [resumed: recorded seconds]" } else { "" }
    );
    print_calls(&ref_calls);

    // ---- the cut queries ----
    println!("## localization by query length (default config)");
    println!("| frames | localized | s / frame | extraction | retrieval | matching | verification | rotation | placement | wall (s) |");
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut rows = Vec::new();
    let mut profile = None;
    for (k, q) in all.iter().enumerate() {
        runner::reset_call_profile();
        let req = LocalizeRequest::from_config(&config, &q.id);
        let t = Instant::now();
        let sum = localize::run(&config, &ws, &colmap, &req, false, &none)?;
        let wall = t.elapsed().as_secs_f64();
        let calls = runner::call_profile();
        let f = sum.frames as f64;
        let sec = &sum.seconds;
        if k < queries.len() {
            println!(
                "| {} | {:.1}% | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} |",
                sum.frames,
                sum.coverage_pct,
                sum.seconds_per_frame,
                sec.extraction / f,
                sec.retrieval / f,
                sec.matching / f,
                sec.verification / f,
                sec.rotation_refinement / f,
                sec.localization / f,
                wall
            );
        }
        if k == profiled {
            profile = Some(calls.clone());
        }
        rows.push((q.clone(), sum, wall, calls));
    }
    let growth = stage_growth(&rows[..queries.len()]);
    println!("growth of each stage's time with the query's length (slope of log time on log frames over the cuts; 1 = linear; share of the longest cut's time):");
    for (stage, g, share) in &growth {
        println!("  {stage}: {g:.2} ({:.0}%)", 100.0 * share);
    }

    // ---- accuracy where the cut lies inside an EM-tracked query ----
    let ev = evaluate::run(&config, &ws, None, false)?;
    let accuracy: BTreeMap<String, (f64, f64)> = ev
        .queries
        .iter()
        .map(|q| {
            (
                q.query_id.clone(),
                (
                    q.evaluation.coverage * 100.0,
                    q.evaluation.translation_rmse_mm,
                ),
            )
        })
        .collect();

    // ---- the profile of the 600-frame query and its baseline ----
    let (pq, psum, pwall, _) = &rows[profiled];
    let (bq, bsum, bwall, bcalls) = rows.last().expect("the baseline row");
    println!(
        "## profile of {} ({} frames): where the wall time goes",
        pq.id, psum.frames
    );
    let sec = &psum.seconds;
    let total: f64 = sec.extraction
        + sec.retrieval
        + sec.matching
        + sec.verification
        + sec.rotation_refinement
        + sec.localization;
    for (name, v) in [
        ("SIFT extraction (COLMAP)", sec.extraction),
        ("retrieval", sec.retrieval),
        ("matching (Rust)", sec.matching),
        ("verification", sec.verification),
        (
            "rotation refinement (copies, SIFT, matching)",
            sec.rotation_refinement,
        ),
        ("placement (registration rounds, mapper)", sec.localization),
    ] {
        println!("  {name}: {v:.1} s ({:.0}%)", 100.0 * v / total.max(1e-9));
    }
    if let Some(calls) = &profile {
        print_calls(calls);
    }
    println!(
        "## baseline of this run: {} (queries' SIFT at first_octave = -1)",
        bq.id
    );
    print_calls(bcalls);
    let acc = |id: &str| {
        accuracy.get(id).map_or("no EM".to_string(), |(c, e)| {
            format!("{c:.1}% against EM, {e:.3} mm")
        })
    };
    println!(
        "| configuration | frames | localized | s / frame | wall (s) | coverage and RMSE against EM |\n|---|---:|---:|---:|---:|---|\n| default (query_first_octave = auto: {}) | {} | {:.1}% | {:.3} | {:.1} | {} |\n| earlier default (first_octave -1) | {} | {:.1}% | {:.3} | {:.1} | {} |",
        psum.sift_first_octave.map_or("?".to_string(), |o| o.to_string()),
        psum.frames, psum.coverage_pct, psum.seconds_per_frame, pwall, acc(&pq.id),
        bsum.frames, bsum.coverage_pct, bsum.seconds_per_frame, bwall, acc(&bq.id),
    );
    println!(
        "ratio default / earlier default: {:.3} of the time",
        pwall / bwall.max(1e-9)
    );

    // ---- targets ----
    // End to end (frames included) when it ran now; the recorded stage seconds if resumed.
    let recorded_600 = if psum.up_to_date {
        psum.seconds_per_frame * psum.frames as f64
    } else {
        *pwall
    };
    // Judged on the stages that take at least 5% of the longest cut (the others are fixed
    // costs and noise of a few seconds; all are printed above).
    let (worst_stage, worst_growth) = growth
        .iter()
        .filter(|(name, _, share)| name != "whole" && *share >= 0.05)
        .map(|(name, g, _)| (name.clone(), *g))
        .fold(
            ("none".to_string(), 0.0),
            |a, b| if b.1 > a.1 { b } else { a },
        );
    println!("## targets (issue #19)");
    println!("| target | measured | met |\n|---|---|---|");
    println!(
        "| {}-frame query end to end ≤ {TARGET_600_S:.0} s (≤ 0.1 s/frame) | {recorded_600:.1} s ({:.3} s/frame) | {} |",
        psum.frames,
        psum.seconds_per_frame,
        yes(recorded_600 <= TARGET_600_S * psum.frames as f64 / 600.0)
    );
    println!(
        "| stretch: ≤ {STRETCH_600_S:.0} s | {recorded_600:.1} s | {} |",
        yes(recorded_600 <= STRETCH_600_S * psum.frames as f64 / 600.0)
    );
    if lengths.len() < 2 {
        // One length gives no slope (NaN above): say so rather than "none, yes".
        println!(
            "| no stage faster than linear in the frames (stages ≥ 5% of the time) | not measured: one length ({}) | - |",
            lengths.first().copied().unwrap_or(0)
        );
    } else {
        println!(
            "| no stage faster than linear in the frames (stages ≥ 5% of the time) | steepest: {worst_stage}, slope {worst_growth:.2} (1 = linear) | {} |",
            yes(worst_growth <= 1.1)
        );
    }
    println!(
        "| faster than the paper's hour per query | ratio {:.4} ({recorded_600:.0} s vs {PAPER_SECONDS_PER_QUERY:.0} s) | {} |",
        recorded_600 / PAPER_SECONDS_PER_QUERY,
        yes(recorded_600 < PAPER_SECONDS_PER_QUERY)
    );
    println!(
        "| reference mapping time per frame | {:.3} s/frame ({:.0} s for {} frames) | (reported) |",
        r.seconds.mapping / n,
        r.seconds.mapping,
        r.frames
    );
    let demo = demo_timing(Path::new("demo/demo/demo_timing.json"));
    println!(
        "| the demo (`scripts/demo`, fresh clone) ≤ 600 s | {} |",
        demo.0
    );

    let report = json!({
        "preset": preset.to_string(), "seed": seed, "phantom": original.phantom.name,
        "demo_timing": demo.1,
        "reference": { "summary": r, "wall_s": ref_wall, "colmap_calls": ref_calls },
        "queries": rows.iter().map(|(q, s, w, c)| json!({
            "id": q.id, "first_octave": q.first_octave, "summary": s, "wall_s": w,
            "colmap_calls": c, "accuracy": accuracy.get(&q.id),
        })).collect::<Vec<_>>(),
        "stage_growth": growth,
        "whole_s": started.elapsed().as_secs_f64(),
    });
    let p = out.join("speed.json");
    raul::atomic::write_json_atomic(&p, &report)?;
    println!(
        "written {} ({:.0} s in all)",
        p.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

#[derive(Debug, Clone)]
struct CutQuery {
    id: String,
    folder: PathBuf,
    /// The EM export of the query it was cut from, and its time offset.
    em: Option<(PathBuf, f64)>,
    /// This query's own `sift.first_octave` (the run's baseline).
    first_octave: Option<i32>,
}

/// The COLMAP calls, largest first.
fn print_calls(calls: &BTreeMap<String, CallTime>) {
    let mut v: Vec<(&String, &CallTime)> = calls.iter().collect();
    v.sort_by(|a, b| b.1.seconds.total_cmp(&a.1.seconds));
    let line: Vec<String> = v
        .iter()
        .map(|(k, c)| format!("{k} {:.1} s ({} calls)", c.seconds, c.calls))
        .collect();
    println!(
        "  COLMAP calls: {}",
        if line.is_empty() {
            "none (resumed)".to_string()
        } else {
            line.join(", ")
        }
    );
}

/// Per stage: the least-squares slope of log(time) against log(frames) over the cuts (1 =
/// linear, 2 = quadratic), and the stage's share of the longest cut's time (a stage of a few
/// percent is dominated by fixed costs and noise).
fn stage_growth(
    rows: &[(CutQuery, LocalizeSummary, f64, BTreeMap<String, CallTime>)],
) -> Vec<(String, f64, f64)> {
    let stages = |s: &LocalizeSummary| {
        let x = &s.seconds;
        [
            ("extraction", x.extraction),
            ("retrieval", x.retrieval),
            ("matching", x.matching),
            ("verification", x.verification),
            ("rotation refinement", x.rotation_refinement),
            ("placement", x.localization),
            ("whole", s.seconds_per_frame * s.frames as f64),
        ]
    };
    let Some(last) = rows.last() else {
        return Vec::new();
    };
    let last_total = last.1.seconds_per_frame * last.1.frames as f64;
    (0..7)
        .map(|k| {
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .map(|r| {
                    (
                        (r.1.frames.max(1) as f64).ln(),
                        stages(&r.1)[k].1.max(1e-6).ln(),
                    )
                })
                .collect();
            let n = pts.len() as f64;
            let (mx, my) = (
                pts.iter().map(|p| p.0).sum::<f64>() / n,
                pts.iter().map(|p| p.1).sum::<f64>() / n,
            );
            let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
            let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
            let slope = if sxx > 0.0 { sxy / sxx } else { f64::NAN };
            let share = stages(&last.1)[k].1 / last_total.max(1e-9);
            (stages(&last.1)[k].0.to_string(), slope, share)
        })
        .collect()
}

/// The phantom's config with its own workspace and `queries` as its [[query]] list.
fn write_config(
    dir: &Path,
    name: &str,
    original: &PhantomConfig,
    queries: &[CutQuery],
) -> raul::Result<PhantomConfig> {
    let src = dir.join("phantom.toml");
    let text = std::fs::read_to_string(&src).map_err(raul::error::io_err(&src))?;
    let mut doc: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| raul::Error::artifact(&src, e.to_string()))?;
    if let Some(toml::Value::Table(p)) = doc.get_mut("phantom") {
        p.insert(
            "workspace".into(),
            toml::Value::String("speed-workspace".into()),
        );
    }
    if !queries.is_empty() {
        let fps = original.video.fps;
        let list: Vec<toml::Value> = queries
            .iter()
            .map(|q| {
                let mut t = toml::Table::new();
                t.insert("id".into(), q.id.clone().into());
                t.insert("video".into(), q.folder.display().to_string().into());
                t.insert("image_fps".into(), fps.into());
                t.insert("participant".into(), "speed".into());
                t.insert("group".into(), original.query[0].group.clone().into());
                if let Some((em, offset)) = &q.em {
                    t.insert("em".into(), em.display().to_string().into());
                    t.insert("em_time_offset_s".into(), (*offset).into());
                }
                if let Some(o) = q.first_octave {
                    let mut s = toml::Table::new();
                    s.insert("first_octave".into(), i64::from(o).into());
                    t.insert("sift".into(), s.into());
                }
                toml::Value::Table(t)
            })
            .collect();
        doc.insert("query".into(), toml::Value::Array(list));
    }
    let path = dir.join(name);
    let text = toml::to_string(&doc).map_err(|e| raul::Error::Internal(e.to_string()))?;
    raul::atomic::write_atomic(&path, text.as_bytes())?;
    PhantomConfig::load(&path)
}

/// The targets-table cells for the demo, from the timing `scripts/demo` records (its last run
/// in this checkout), and the record itself. Only a run that generated the phantom counts as a
/// whole demo; the build is whole only from a fresh clone, which the record cannot tell.
fn demo_timing(path: &Path) -> (String, serde_json::Value) {
    let Ok(text) = std::fs::read_to_string(path) else {
        return (
            format!(
                "not measured: no {} (run `scripts/demo` from a fresh clone) | - ",
                path.display()
            ),
            serde_json::Value::Null,
        );
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return (
            format!("unreadable {} | - ", path.display()),
            serde_json::Value::Null,
        );
    };
    let num = |k: &str| v.get(k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
    let whole = v.get("synth_ran").and_then(|x| x.as_bool()) == Some(true);
    let cell = format!(
        "{:.0} s (build {:.0}, phantom {:.0}, run and study {:.0}; {} at {}){} | {} ",
        num("seconds"),
        num("build_s"),
        num("synth_s"),
        num("run_and_study_s"),
        v.get("date").and_then(|x| x.as_str()).unwrap_or("?"),
        v.get("commit").and_then(|x| x.as_str()).unwrap_or("?"),
        if whole {
            ""
        } else {
            ", a rerun that reused the phantom"
        },
        if !whole {
            "-"
        } else if num("seconds") <= 600.0 {
            "yes"
        } else {
            "no"
        }
    );
    (cell, v)
}
