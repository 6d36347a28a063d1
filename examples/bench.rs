//! RAUL's benchmark (run through `scripts/bench`): the reference reconstruction and every
//! query's localization on a synthetic phantom, each against a baseline measured in the same
//! run, reported as ratios.
//!
//! `cargo run --release --example bench -- [--preset tiny|demo|bench] [--seed N] [--out DIR]
//!  [--queries N] [--mapper]`
//!
//! Lines:
//! - reference: seconds per frame for extraction, retrieval, matching, verification, mapping;
//!   the same reference with COLMAP's `exhaustive_matcher` instead of RAUL's pairs and matching
//!   (the ratio to beat);
//! - per query: coverage of the plain-SfM baseline, reference-assisted (no rotation refinement)
//!   and + rotation refinement (and the `mapper` strategy with `--mapper`); seconds per frame by
//!   stage; RAUL's matching + verification against COLMAP's matcher + verification on the same
//!   pairs (`matches_importer` matching from descriptors).

use std::path::{Path, PathBuf};
use std::time::Instant;

use raul::colmap::runner::{Colmap, ColmapCommand};
use raul::config::{LocalizationStrategy, PhantomConfig};
use raul::pipeline::localize::{self, LocalizeRequest, QueryPaths};
use raul::pipeline::{baseline, reference, Progress};
use raul::synth::{generate, Preset, SynthOptions};
use raul::workspace::Workspace;
use serde_json::json;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("bench: {e}");
        std::process::exit(1);
    }
}

fn secs(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

fn run() -> raul::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset: Preset = arg(&args, "--preset")
        .unwrap_or_else(|| "demo".into())
        .parse()
        .map_err(|e: String| raul::Error::Internal(e))?;
    let seed: u64 = arg(&args, "--seed")
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let out = PathBuf::from(
        arg(&args, "--out").unwrap_or_else(|| format!("target/bench/{preset}-{seed}")),
    );
    let max_queries: usize = arg(&args, "--queries")
        .and_then(|s| s.parse().ok())
        .unwrap_or(usize::MAX);
    let with_mapper = args.iter().any(|a| a == "--mapper");
    let colmap = Colmap::find()?;

    // The phantom (generated once per preset and seed, kept between runs).
    let t = Instant::now();
    if !out.join("phantom.toml").is_file() {
        eprintln!("generating the {preset} phantom in {}", out.display());
        generate(
            &SynthOptions {
                preset,
                seed,
                out: out.clone(),
                contact_sheet: true,
            },
            &|_, _, _| {},
        )?;
        eprintln!("  {:.1} s", secs(t));
    }
    let config_path = out.join("phantom.toml");
    let config = PhantomConfig::load(&config_path)?;
    // A fresh workspace every run: everything below is measured, not skipped.
    let ws_dir = out.join("bench-workspace");
    let _ = std::fs::remove_dir_all(&ws_dir);
    let text = std::fs::read_to_string(&config_path).map_err(raul::error::io_err(&config_path))?;
    let bench_cfg = out.join("phantom-bench.toml");
    std::fs::write(
        &bench_cfg,
        text.replace(
            "workspace = \"workspace\"",
            &format!("workspace = \"{}\"", ws_dir.display()),
        ),
    )
    .map_err(raul::error::io_err(&bench_cfg))?;
    let config = PhantomConfig::load(&bench_cfg).unwrap_or(config);
    let ws = Workspace::new(&config.phantom.workspace);
    let none = Progress::none();

    // ---- reference: RAUL ----
    let t = Instant::now();
    let r = reference::run(&config, &ws, &colmap, false, &none)?;
    let raul_total = secs(t);
    let n = r.frames as f64;
    let s = &r.seconds;
    println!("## reference ({} frames)", r.frames);
    println!(
        "RAUL:   {}/{} registered ({:.1}%), s/frame: extraction {:.3}, vocabulary {:.3}, retrieval {:.3}, matching {:.3}, verification {:.3}, mapping {:.3}; total {:.1} s",
        r.registered, r.frames, r.registered_pct, s.extraction / n, s.vocabulary / n, s.retrieval / n, s.matching / n, s.verification / n, s.mapping / n, raul_total
    );

    // ---- reference: COLMAP exhaustive matcher on the same features ----
    let ex_dir = out.join("bench-exhaustive");
    let _ = std::fs::remove_dir_all(&ex_dir);
    std::fs::create_dir_all(ex_dir.join("sparse")).map_err(raul::error::io_err(&ex_dir))?;
    let db = ex_dir.join("database.db");
    std::fs::copy(ws.reference_dir().join("features.db"), &db).map_err(raul::error::io_err(&db))?;
    let t = Instant::now();
    colmap.run_quiet(&ColmapCommand::new("exhaustive_matcher").path("database_path", &db))?;
    let ex_match = secs(t);
    let t = Instant::now();
    let mapped = colmap.run_quiet(&reference::mapper_command(
        &config,
        &db,
        &ws.frames_root(),
        &ex_dir.join("sparse"),
    ));
    let ex_map = secs(t);
    let ex_registered = largest_model(&ex_dir.join("sparse"));
    let raul_assoc = s.vocabulary + s.retrieval + s.matching + s.verification;
    println!(
        "COLMAP exhaustive: {}/{} registered{}, s/frame: matching+verification {:.3}, mapping {:.3}",
        ex_registered,
        r.frames,
        if mapped.is_err() { " (mapper failed)" } else { "" },
        ex_match / n,
        ex_map / n
    );
    println!(
        "ratio: RAUL pairs+matching+verification / COLMAP exhaustive matching = {:.3} ({:.1} s vs {:.1} s)",
        raul_assoc / ex_match.max(1e-9),
        raul_assoc,
        ex_match
    );
    let mut report = json!({
        "preset": preset.to_string(), "seed": seed,
        "reference": { "raul": r, "raul_total_s": raul_total, "colmap_exhaustive": {
            "registered": ex_registered, "matching_s": ex_match, "mapping_s": ex_map } },
        "queries": [],
    });

    // ---- queries ----
    for q in config.query.iter().take(max_queries) {
        let id = &q.id;
        println!("## query {id} ({})", q.group);
        let t = Instant::now();
        let base = baseline::run(&config, &ws, &colmap, id, false, &none);
        let base_s = secs(t);
        match &base {
            Ok(b) => println!(
                "baseline (SfM alone): {}/{} ({:.1}%) in {:.1} s",
                b.registered, b.frames, b.registered_pct, base_s
            ),
            Err(e) => println!("baseline (SfM alone): failed: {e}"),
        }
        let mut variants = Vec::new();
        let mut strategies = vec![LocalizationStrategy::Register];
        if with_mapper {
            strategies.push(LocalizationStrategy::Mapper);
        }
        for strategy in strategies {
            for rotation in [false, true] {
                let req = LocalizeRequest {
                    query_id: id.clone(),
                    rotation_refinement: rotation,
                    strategy,
                };
                let t = Instant::now();
                let s = localize::run(&config, &ws, &colmap, &req, false, &none)?;
                let wall = secs(t);
                let k = s.frames as f64;
                let sec = &s.seconds;
                println!(
                    "{:?}{}: {}/{} ({:.1}%; {} initial, {} rotation-refined, {} indirect), s/frame: extraction {:.3}, retrieval {:.3}, matching {:.3}, verification {:.3}, rotation {:.3}, localization {:.3}; total {:.1} s",
                    strategy,
                    if rotation { " + rotation refinement" } else { " reference-assisted" },
                    s.localized, s.frames, s.coverage_pct, s.initial, s.rotation_refined, s.indirect,
                    sec.extraction / k, sec.retrieval / k, sec.matching / k, sec.verification / k, sec.rotation_refinement / k, sec.localization / k, wall
                );
                if strategy == LocalizationStrategy::Register && !rotation {
                    let (colmap_s, raul_s) = colmap_matcher_on_same_pairs(
                        &colmap,
                        &QueryPaths::new(&ws, &config, &req),
                        sec.matching + sec.verification,
                    )?;
                    println!(
                        "ratio: COLMAP matcher+verification / RAUL matching+verification on the same {} pairs = {:.2} ({:.1} s vs {:.1} s)",
                        s.pairs_query_query + s.pairs_query_reference,
                        colmap_s / raul_s.max(1e-9),
                        colmap_s,
                        raul_s
                    );
                    variants
                        .push(json!({ "colmap_matcher_s": colmap_s, "raul_matching_s": raul_s }));
                }
                variants.push(json!({ "summary": s, "wall_s": wall }));
            }
        }
        report["queries"].as_array_mut().unwrap().push(json!({
            "id": id, "group": q.group,
            "baseline": base.as_ref().ok(), "baseline_s": base_s, "localization": variants }));
    }
    let p = out.join("bench.json");
    raul::workspace::write_json_atomic(&p, &report)?;
    println!("written {}", p.display());
    Ok(())
}

/// Registered images of the largest model under `sparse/`.
fn largest_model(sparse: &Path) -> usize {
    std::fs::read_dir(sparse)
        .map(|d| {
            d.flatten()
                .filter_map(|e| raul::colmap::model::Reconstruction::read(&e.path()).ok())
                .map(|m| m.images.len())
                .max()
                .unwrap_or(0)
        })
        .unwrap_or(0)
}

/// COLMAP's own matching (from descriptors) + verification on the pairs RAUL matched, on a
/// copy of the query database with those pairs' matches removed. Returns (COLMAP s, RAUL s).
fn colmap_matcher_on_same_pairs(
    colmap: &Colmap,
    q: &QueryPaths,
    raul_s: f64,
) -> raul::Result<(f64, f64)> {
    let db = q.dir.join("bench-colmap-matching.db");
    std::fs::copy(q.database(), &db).map_err(raul::error::io_err(&db))?;
    let conn = rusqlite::Connection::open(&db).map_err(raul::Error::db(&db))?;
    let ids: std::collections::HashMap<String, i64> = {
        let mut st = conn
            .prepare("SELECT name, image_id FROM images")
            .map_err(raul::Error::db(&db))?;
        let rows = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(raul::Error::db(&db))?;
        rows.flatten().collect()
    };
    let pairs = std::fs::read_to_string(q.pairs()).map_err(raul::error::io_err(q.pairs()))?;
    for l in pairs.lines() {
        let mut it = l.split_whitespace();
        if let (Some(a), Some(b)) = (it.next(), it.next()) {
            let (a, b) = (ids[a], ids[b]);
            let pid = 2147483647 * a.min(b) + a.max(b);
            conn.execute("DELETE FROM matches WHERE pair_id = ?1", [pid])
                .map_err(raul::Error::db(&db))?;
            conn.execute("DELETE FROM two_view_geometries WHERE pair_id = ?1", [pid])
                .map_err(raul::Error::db(&db))?;
        }
    }
    drop(conn);
    let t = Instant::now();
    colmap.run_quiet(
        &ColmapCommand::new("matches_importer")
            .path("database_path", &db)
            .path("match_list_path", &q.pairs())
            .opt("match_type", "pairs"),
    )?;
    let colmap_s = secs(t);
    let _ = std::fs::remove_file(&db);
    Ok((colmap_s, raul_s))
}
