//! RAUL's benchmark (run through `scripts/bench`): every phantom of a synthetic preset end to
//! end — reference, CT registration, each query under the three configurations of the paper's
//! Table I — each against a baseline measured in the same run, reported as ratios.
//!
//! `cargo run --release --example bench -- [--preset tiny|demo|bench] [--seed N] [--out DIR]
//!  [--phantoms N] [--queries N] [--mapper] [--exhaustive | --no-exhaustive]
//!  [--exhaustive-sample N] [--resume]`
//!
//! Lines:
//! - per phantom, reference: seconds per frame for extraction, retrieval, matching,
//!   verification, mapping; the same reference with COLMAP's `exhaustive_matcher` instead of
//!   RAUL's pairs and matching (the ratio to beat). Its time grows with the square of the
//!   frames, so by default it runs whole only for references of at most 200 frames; above
//!   (or with `--exhaustive-sample N`), COLMAP's matcher + verification runs on N (default
//!   1000) of the n(n−1)/2 pairs drawn at random, and its time is scaled to all of them (an
//!   estimate, printed as one, with no mapping). `--exhaustive` runs it whole at any size;
//!   the CT registration's accuracy;
//! - per query: coverage of the plain-SfM baseline, reference-assisted (no rotation
//!   refinement) and with rotation refinement by the configured strategy (`extend`), and
//!   with rotation refinement by `register` (and by `mapper` with `--mapper`);
//!   seconds per frame by stage; for each phantom's first query, RAUL's matching +
//!   verification against COLMAP's matcher + verification on the same pairs;
//! - Table I over all queries (`raul ablation` on the same workspaces: `table1.md/csv/json`),
//!   next to the paper's values;
//! - one summary line: coverage, translation RMSE and seconds per frame of the full
//!   configuration.
//!
//! `--phantoms` and `--queries` render and run only the first ones (each exactly as in the
//! whole preset). Every run starts from a fresh workspace, except with `--resume`: then the
//! stages an interrupted bench finished are kept, and their lines show the seconds recorded
//! when they ran.

use std::path::{Path, PathBuf};
use std::time::Instant;

use raul::colmap::runner::{Colmap, ColmapCommand};
use raul::config::{LocalizationStrategy, PhantomConfig};
use raul::pipeline::localize::{self, LocalizeRequest, QueryPaths};
use raul::pipeline::{ablation, baseline, evaluate, reference, register, Progress};
use raul::workspace::Workspace;
use serde_json::json;

const PAPER_TABLE_I: &str = "\
| configuration (paper, 9 phantoms, EM) | translation RMSE (mm) | rotation RMSE (°) | coverage (%) | mean point error (mm) | HD95 (mm) |
|---|---:|---:|---:|---:|---:|
| SfM pipeline | 0.6 ± 0.2 | 6.3 ± 1.8 | 50.5 ± 14.9 | 0.8 ± 0.2 | 37.8 ± 21.8 |
| reference-assisted | 0.5 ± 0.1 | 7.2 ± 1.8 | 80.2 ± 10.0 | 0.8 ± 0.1 | 19.9 ± 20.0 |
| reference-assisted + rotation refinement (RAUL) | 0.5 ± 0.1 | 7.6 ± 1.6 | 86.1 ± 7.2 | 0.8 ± 0.2 | 20.0 ± 20.0 |
";

mod support;
use support::arg;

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
    let (preset, seed) = support::preset_and_seed(&args, "demo")?;
    let max_phantoms: Option<usize> = arg(&args, "--phantoms").and_then(|s| s.parse().ok());
    let max_queries: Option<usize> = arg(&args, "--queries").and_then(|s| s.parse().ok());
    let limits = match (max_phantoms, max_queries) {
        (None, None) => String::new(),
        (p, q) => format!(
            "-p{}q{}",
            p.map_or("all".into(), |n| n.to_string()),
            q.map_or("all".into(), |n| n.to_string())
        ),
    };
    let out = PathBuf::from(
        arg(&args, "--out").unwrap_or_else(|| format!("target/bench/{preset}-{seed}{limits}")),
    );
    // Strategies measured besides the configured one (`extend`): `register` always (the
    // earlier default), `mapper` with --mapper.
    let mut also = vec![LocalizationStrategy::Register];
    if args.iter().any(|a| a == "--mapper") {
        also.push(LocalizationStrategy::Mapper);
    }
    let resume = args.iter().any(|a| a == "--resume");
    let exhaustive = if args.iter().any(|a| a == "--exhaustive") {
        Some(true)
    } else if args.iter().any(|a| a == "--no-exhaustive") {
        Some(false)
    } else {
        None
    };
    let exhaustive_sample: Option<usize> =
        arg(&args, "--exhaustive-sample").and_then(|s| s.parse().ok());
    let colmap = Colmap::find()?;
    let bench_t = Instant::now();

    // The phantoms (generated once per preset, seed and limits, kept between runs).
    let synth = support::phantoms_once(preset, seed, &out, max_phantoms, max_queries, true)?;

    let mut report = json!({
        "preset": preset.to_string(), "seed": seed, "phantoms": [],
    });
    let mut bench_configs = Vec::new();
    let mut full_s = 0.0;
    let mut full_frames = 0usize;
    for phantom in &synth.phantoms {
        let dir = support::phantom_dir(&synth, phantom, &out);
        let (config, ws) = bench_workspace(&dir.join("phantom.toml"), max_queries, resume)?;
        println!("# phantom {}", config.phantom.name);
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
        let mut phantom_report = json!({
            "name": config.phantom.name, "reference": { "raul": r, "raul_total_s": raul_total },
            "queries": [],
        });

        // ---- reference: COLMAP exhaustive matcher on the same features ----
        let raul_assoc = s.vocabulary + s.retrieval + s.matching + s.verification;
        let whole = exhaustive.unwrap_or(exhaustive_sample.is_none() && r.frames <= 200);
        if whole {
            let (registered, matching_s, mapping_s, failed) =
                exhaustive_reference(&colmap, &config, &ws, &bench_dir(&config, "exhaustive"))?;
            println!(
                "COLMAP exhaustive: {}/{} registered{}, s/frame: matching+verification {:.3}, mapping {:.3}",
                registered,
                r.frames,
                if failed { " (mapper failed)" } else { "" },
                matching_s / n,
                mapping_s / n
            );
            println!(
                "ratio: RAUL pairs+matching+verification / COLMAP exhaustive matching = {:.3} ({:.1} s vs {:.1} s)",
                raul_assoc / matching_s.max(1e-9),
                raul_assoc,
                matching_s
            );
            phantom_report["reference"]["colmap_exhaustive"] = json!({
                "registered": registered, "matching_s": matching_s, "mapping_s": mapping_s });
        } else if exhaustive.is_none() {
            let e = exhaustive_estimate(
                &colmap,
                &ws,
                &bench_dir(&config, "exhaustive-sample"),
                exhaustive_sample.unwrap_or(1000),
                seed,
            )?;
            println!(
                "COLMAP exhaustive (estimated: {} of {} pairs matched + verified in {:.1} s, {:.4} s/pair): matching+verification {:.0} s, s/frame {:.3}; not mapped",
                e.sampled_pairs,
                e.all_pairs,
                e.sample_s,
                e.sample_s / e.sampled_pairs as f64,
                e.estimated_s,
                e.estimated_s / n
            );
            println!(
                "ratio: RAUL pairs+matching+verification / COLMAP exhaustive matching (estimated) = {:.4} ({:.1} s vs ~{:.0} s)",
                raul_assoc / e.estimated_s.max(1e-9),
                raul_assoc,
                e.estimated_s
            );
            phantom_report["reference"]["colmap_exhaustive_estimate"] = json!(e);
        } else {
            println!(
                "COLMAP exhaustive: skipped ({} frames; --exhaustive runs it)",
                r.frames
            );
        }

        // ---- CT registration ----
        let t = Instant::now();
        register::run(&config, &ws, false, &none)?;
        if let Some(a) = evaluate::reconstruction_accuracy(&ws)? {
            println!(
                "CT registration: mean point error {:.3} mm, HD95 {:.3} mm ({:.1} s)",
                a.mean_point_error_mm,
                a.hd95_mm,
                secs(t)
            );
            phantom_report["reference"]["accuracy"] = json!(a);
        }

        // ---- queries ----
        for (qi, q) in config.query.iter().enumerate() {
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
            let configured = config.localization.strategy;
            let mut strategies = vec![configured];
            strategies.extend(also.iter().copied().filter(|s| *s != configured));
            for strategy in strategies {
                // The paper's no-rotation row for the configured strategy only.
                let rotations: &[bool] = if strategy == configured {
                    &[false, true]
                } else {
                    &[true]
                };
                for &rotation in rotations {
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
                        "{}{}: {}/{} ({:.1}%; {} initial, {} rotation-refined, {} indirect, {} mapped, {} untrusted), s/frame: extraction {:.3}, retrieval {:.3}, matching {:.3}, verification {:.3}, rotation {:.3}, localization {:.3}; total {:.1} s",
                        strategy.as_str(),
                        if rotation { " + rotation refinement" } else { " reference-assisted" },
                        s.localized, s.frames, s.coverage_pct, s.initial, s.rotation_refined, s.indirect, s.mapped, s.untrusted,
                        sec.extraction / k, sec.retrieval / k, sec.matching / k, sec.verification / k, sec.rotation_refinement / k, sec.localization / k, wall
                    );
                    if strategy == configured && rotation {
                        // Recorded by the localization itself (also right for resumed stages).
                        full_s += s.seconds_per_frame * k;
                        full_frames += s.frames;
                    }
                    if strategy == configured && !rotation && qi == 0 {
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
                        let qp = QueryPaths::new(&ws, &config, &req);
                        let (cv_s, rv_s, agree) = raul::pipeline::reference::compare_verifiers(
                            &colmap,
                            &qp.database(),
                            &qp.pairs(),
                            &config,
                            &qp.dir.join("bench-verify"),
                        )?;
                        println!(
                            "ratio: RAUL / COLMAP verification of the same raw matches = {:.3} ({:.1} s vs {:.1} s); verified pairs RAUL {}, COLMAP {}, both {}; inlier Jaccard {:.3}",
                            rv_s / cv_s.max(1e-9), rv_s, cv_s,
                            agree.verified_b, agree.verified_a, agree.verified_both, agree.inlier_jaccard
                        );
                        variants.push(json!({
                            "colmap_matcher_s": colmap_s, "raul_matching_s": raul_s,
                            "colmap_verification_s": cv_s, "raul_verification_s": rv_s,
                            "verification_agreement": agree,
                        }));
                    }
                    variants.push(json!({ "summary": s, "wall_s": wall }));
                }
            }
            phantom_report["queries"]
                .as_array_mut()
                .unwrap()
                .push(json!({
                "id": id, "group": q.group,
                "baseline": base.as_ref().ok(), "baseline_s": base_s, "localization": variants }));
        }
        report["phantoms"]
            .as_array_mut()
            .unwrap()
            .push(phantom_report);
        bench_configs.push(config.source.clone());
    }

    let p = out.join("bench.json");
    if full_frames == 0 {
        // `--queries 0`: the reference lines only.
        raul::atomic::write_json_atomic(&p, &report)?;
        println!("written {}; no query, so no Table I", p.display());
        return Ok(());
    }
    // ---- Table I (the stages above are done; `raul ablation` evaluates them) ----
    let table_dir = out.join("table1");
    let t = Instant::now();
    let table = ablation::run(
        &bench_configs,
        &table_dir,
        &colmap,
        &also,
        false,
        &Progress::none(),
    )?;
    println!(
        "## Table I ({} phantom(s), seed {seed}; {:.1} s)",
        bench_configs.len(),
        secs(t)
    );
    print!(
        "{}",
        std::fs::read_to_string(&table.markdown).map_err(raul::error::io_err(&table.markdown))?
    );
    println!("\nThe paper's Table I (real phantoms, for comparison):\n{PAPER_TABLE_I}");
    report["table1"] = json!(table);
    raul::atomic::write_json_atomic(&p, &report)?;
    println!("written {} and {}", p.display(), table.markdown.display());
    let full = table
        .table
        .iter()
        .find(|r| r.configuration == ablation::CONFIGURATIONS[2]);
    let show = |m: Option<&ablation::MeanSd>, d: usize| {
        m.map_or("–".to_string(), |m| format!("{:.d$}", m.mean))
    };
    println!(
        "bench {preset} seed {seed}: RAUL coverage {}%, translation RMSE {} mm, {:.2} s per query frame ({} explorations, {} frames); whole bench {:.0} s",
        show(full.and_then(|r| r.coverage_pct.as_ref()), 1),
        show(full.and_then(|r| r.translation_rmse_mm.as_ref()), 3),
        full_s / full_frames.max(1) as f64,
        full.map_or(0, |r| r.explorations),
        full_frames,
        secs(bench_t)
    );
    Ok(())
}

/// A copy of the phantom's config with its own workspace (fresh unless `resume`: everything
/// is measured, nothing skipped) and only the first `max_queries` queries.
fn bench_workspace(
    config_path: &Path,
    max_queries: Option<usize>,
    resume: bool,
) -> raul::Result<(PhantomConfig, Workspace)> {
    let dir = config_path.parent().unwrap_or(Path::new("."));
    let ws_dir = dir.join("bench-workspace");
    if !resume {
        let _ = std::fs::remove_dir_all(&ws_dir);
    }
    let text = std::fs::read_to_string(config_path).map_err(raul::error::io_err(config_path))?;
    let mut doc: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| raul::Error::artifact(config_path, e.to_string()))?;
    if let Some(toml::Value::Table(p)) = doc.get_mut("phantom") {
        p.insert(
            "workspace".into(),
            toml::Value::String("bench-workspace".into()),
        );
    }
    if let (Some(n), Some(toml::Value::Array(q))) = (max_queries, doc.get_mut("query")) {
        q.truncate(n);
    }
    let bench_cfg = dir.join("phantom-bench.toml");
    let text = toml::to_string(&doc).map_err(|e| raul::Error::Internal(e.to_string()))?;
    raul::atomic::write_atomic(&bench_cfg, text.as_bytes())?;
    let config = PhantomConfig::load(&bench_cfg)?;
    let ws = Workspace::new(&config.phantom.workspace);
    Ok((config, ws))
}

fn bench_dir(config: &PhantomConfig, name: &str) -> PathBuf {
    config.dir().join(format!("bench-{name}"))
}

/// The reference with COLMAP's `exhaustive_matcher` on RAUL's features, then the same mapper.
/// Returns (registered frames, matching s, mapping s, mapper failed).
fn exhaustive_reference(
    colmap: &Colmap,
    config: &PhantomConfig,
    ws: &Workspace,
    dir: &Path,
) -> raul::Result<(usize, f64, f64, bool)> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir.join("sparse")).map_err(raul::error::io_err(dir))?;
    let db = dir.join("database.db");
    std::fs::copy(ws.reference_dir().join("features.db"), &db).map_err(raul::error::io_err(&db))?;
    let t = Instant::now();
    colmap.run_quiet(&ColmapCommand::new("exhaustive_matcher").path("database_path", &db))?;
    let matching_s = secs(t);
    let t = Instant::now();
    let mapped = colmap.run_quiet(&reference::mapper_command(
        config,
        &db,
        &ws.frames_root(),
        &dir.join("sparse"),
    ));
    let mapping_s = secs(t);
    Ok((
        largest_model(&dir.join("sparse")),
        matching_s,
        mapping_s,
        mapped.is_err(),
    ))
}

#[derive(Debug, serde::Serialize)]
struct ExhaustiveEstimate {
    sampled_pairs: usize,
    all_pairs: usize,
    sample_s: f64,
    /// `sample_s` scaled by all pairs / sampled pairs (the process start and database load,
    /// about a second, are in `sample_s`: the estimate errs towards COLMAP being slower by
    /// that second times the scale factor over the sample's count).
    estimated_s: f64,
    convention: &'static str,
}

/// COLMAP's matcher + verification (`matches_importer`, the same per-pair work as
/// `exhaustive_matcher`) on `sample` of the reference's n(n−1)/2 frame pairs drawn uniformly
/// (seeded), timed and scaled to all pairs.
fn exhaustive_estimate(
    colmap: &Colmap,
    ws: &Workspace,
    dir: &Path,
    sample: usize,
    seed: u64,
) -> raul::Result<ExhaustiveEstimate> {
    use rand::seq::index::sample as draw;
    use rand::SeedableRng;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).map_err(raul::error::io_err(dir))?;
    let db = dir.join("database.db");
    std::fs::copy(ws.reference_dir().join("features.db"), &db).map_err(raul::error::io_err(&db))?;
    let names: Vec<String> = raul::colmap::database::Database::open(&db)?
        .images()?
        .into_iter()
        .map(|i| i.name)
        .collect();
    let n = names.len();
    let all_pairs = n * n.saturating_sub(1) / 2;
    let k = sample.min(all_pairs);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xE4A5);
    let mut lines = String::new();
    for p in draw(&mut rng, all_pairs, k).into_iter() {
        // The p-th pair (i < j) in row-major order of the upper triangle.
        let (mut i, mut rest) = (0, p);
        while rest >= n - 1 - i {
            rest -= n - 1 - i;
            i += 1;
        }
        let j = i + 1 + rest;
        lines += &format!("{} {}\n", names[i], names[j]);
    }
    let pairs = dir.join("pairs.txt");
    raul::atomic::write_atomic(&pairs, lines.as_bytes())?;
    let t = Instant::now();
    colmap.run_quiet(
        &ColmapCommand::new("matches_importer")
            .path("database_path", &db)
            .path("match_list_path", &pairs)
            .opt("match_type", "pairs"),
    )?;
    let sample_s = secs(t);
    let _ = std::fs::remove_file(&db);
    Ok(ExhaustiveEstimate {
        sampled_pairs: k,
        all_pairs,
        sample_s,
        estimated_s: sample_s * all_pairs as f64 / k.max(1) as f64,
        convention: "matches_importer --match_type pairs on uniformly drawn frame pairs of the \
                     reference's features, wall time scaled by all pairs / drawn pairs",
    })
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
