//! XFeat against COLMAP's SIFT (issue #26), run through `scripts/bench --features`: the same
//! phantoms reconstructed and localized twice in one invocation, once per extractor, each
//! phantom's config as it is but for `[features] extractor`.
//!
//! `cargo run --release --example features -- [--preset bench] [--seed 1] [--phantoms 2]
//!  [--queries 2] [--out DIR] [--resume] [--extraction-only]`
//!
//! Per phantom and extractor: the reference (frames registered, points, reprojection error,
//! its camera centres against the truth after the CT registration), every query (coverage,
//! EM translation and rotation RMSE), and time per frame for extraction and for matching
//! (reference and queries). The totals line gives XFeat's extraction time per frame as a
//! ratio to SIFT's of the same run (issue #26's target: ≥ 3× faster at equal or better
//! coverage and accuracy). Every run starts from fresh workspaces unless `--resume`.
//! `--extraction-only` times the extractors alone on each phantom's reference frames, back to
//! back (see [`extraction_only`]).

use std::path::{Path, PathBuf};

use raul::colmap::model::Reconstruction;
use raul::colmap::runner::Colmap;
use raul::config::PhantomConfig;
use raul::pipeline::run::{self as run_all, RunSummary, Scope};
use raul::pipeline::Progress;
use raul::synth::Preset;
use raul::video::FrameSet;
use raul::workspace::Workspace;
use serde_json::json;

mod support;
use support::arg;

const EXTRACTORS: [&str; 2] = ["sift", "xfeat"];

fn main() {
    if let Err(e) = run() {
        eprintln!("features: {e}");
        std::process::exit(1);
    }
}

/// One phantom run with one extractor, and what the table shows of it.
struct Row {
    phantom: String,
    extractor: &'static str,
    summary: RunSummary,
    reference_truth_rmse_mm: Option<f64>,
    extraction_s_per_frame: (f64, f64),
    matching_s_per_frame: (f64, f64),
}

fn run() -> raul::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (preset, seed) = support::preset_and_seed(&args, "bench")?;
    let phantoms: usize = arg(&args, "--phantoms")
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let queries: usize = arg(&args, "--queries")
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let resume = args.iter().any(|a| a == "--resume");
    let out = PathBuf::from(
        arg(&args, "--out").unwrap_or_else(|| format!("target/bench/features-{preset}-{seed}")),
    );
    raul::features::models::verify_xfeat_weights(&raul::features::xfeat::default_weights_path())?;
    let colmap = Colmap::find()?;
    let synth = support::phantoms_once(preset, seed, &out, Some(phantoms), Some(queries), false)?;
    if args.iter().any(|a| a == "--extraction-only") {
        return extraction_only(&synth, &out, &colmap);
    }
    let mut rows = Vec::new();
    for phantom in &synth.phantoms {
        let dir = support::phantom_dir(&synth, phantom, &out);
        for extractor in EXTRACTORS {
            let config = write_config(&dir, extractor)?;
            let ws = Workspace::new(&config.phantom.workspace);
            if !resume {
                let _ = std::fs::remove_dir_all(ws.root());
            }
            eprintln!("{}: {extractor}", phantom.name);
            let summary = run_all::run(
                &config,
                &ws,
                &colmap,
                false,
                1,
                Scope::All,
                &Progress::none(),
            )?;
            rows.push(Row {
                phantom: phantom.name.clone(),
                extractor,
                reference_truth_rmse_mm: reference_truth_rmse(&dir, &ws),
                extraction_s_per_frame: per_frame(&summary, |s| s.extraction, |q| q.extraction),
                matching_s_per_frame: per_frame(&summary, |s| s.matching, |q| q.matching),
                summary,
            });
        }
    }
    print_table(preset, seed, &rows);
    let value: Vec<_> = rows
        .iter()
        .map(|r| {
            json!({
                "phantom": r.phantom,
                "extractor": r.extractor,
                "reference": r.summary.reference,
                "reference_truth_rmse_mm": r.reference_truth_rmse_mm,
                "extraction_s_per_frame": { "reference": r.extraction_s_per_frame.0, "queries": r.extraction_s_per_frame.1 },
                "matching_s_per_frame": { "reference": r.matching_s_per_frame.0, "queries": r.matching_s_per_frame.1 },
                "queries": r.summary.queries.iter().map(|q| json!({
                    "id": q.id,
                    "coverage_pct": q.localization.as_ref().map(|l| l.coverage_pct),
                    "em_rmse_mm": q.evaluation.as_ref().map(|e| e.translation_rmse_mm),
                    "em_rotation_rmse_deg": q.evaluation.as_ref().map(|e| e.rotation_rmse_deg),
                })).collect::<Vec<_>>(),
                "seconds": r.summary.seconds,
            })
        })
        .collect();
    let path = out.join("features.json");
    raul::atomic::write_json_atomic(
        &path,
        &json!({ "preset": preset.to_string(), "seed": seed, "rows": value }),
    )?;
    println!("\n(written to {})", path.display());
    Ok(())
}

/// `--extraction-only`: the reference frames of each phantom (from an earlier whole run's
/// SIFT workspace) through SIFT as the reference has it, XFeat, and SIFT at `first_octave = 0`
/// (the queries' usual setting), twice over (the second pass of each is the one reported, so
/// all start with the frames in the page cache), into scratch databases: the time per frame of
/// extraction alone, with nothing else in the run.
fn extraction_only(
    synth: &raul::synth::SynthSummary,
    out: &Path,
    colmap: &Colmap,
) -> raul::Result<()> {
    println!("\n| phantom | frames | SIFT s/frame (reference: first_octave -1) | SIFT, first_octave 0 (queries) | XFeat | SIFT / XFeat | SIFT octave 0 / XFeat | keypoints SIFT / octave 0 / XFeat |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for phantom in &synth.phantoms {
        let dir = support::phantom_dir(synth, phantom, out);
        let config = write_config(&dir, "sift")?;
        let ws = Workspace::new(&config.phantom.workspace);
        // The frames of an earlier whole run (`scripts/bench --features` without the flag).
        let set = FrameSet::load(&ws.frames_dir("reference"))?;
        let scratch = ws.root().join("tmp/extraction-only");
        std::fs::create_dir_all(&scratch).map_err(raul::error::io_err(&scratch))?;
        let mut last = std::collections::HashMap::new();
        // "sift0": SIFT at first_octave 0, what the queries use when the reference's frames
        // allow it (`[sift] query_first_octave = "auto"`).
        for extractor in ["sift", "xfeat", "sift0", "sift", "xfeat", "sift0"] {
            let mut config = write_config(&dir, extractor.trim_end_matches('0'))?;
            if extractor == "sift0" {
                config.sift.first_octave = 0;
            }
            let db = scratch.join(format!("{extractor}.db"));
            let _ = std::fs::remove_file(&db);
            colmap.create_database(&db)?;
            let t = std::time::Instant::now();
            let summary = raul::features::extract::extract(
                colmap,
                &db,
                &ws.frames_root(),
                &set,
                config.extraction(),
                raul::features::extract::CameraSource::New {
                    camera: &set.camera,
                    calibrated: config.camera.calibrated,
                },
                &mut |_, _| {},
            )?;
            last.insert(
                extractor,
                (
                    t.elapsed().as_secs_f64() / set.frames.len() as f64,
                    summary.mean_keypoints,
                ),
            );
        }
        let (s, x, s0) = (last["sift"], last["xfeat"], last["sift0"]);
        println!(
            "| {} | {} | {:.4} | {:.4} | {:.4} | {:.2}× | {:.2}× | {:.0} / {:.0} / {:.0} |",
            phantom.name,
            set.frames.len(),
            s.0,
            s0.0,
            x.0,
            s.0 / x.0,
            s0.0 / x.0,
            s.1,
            s0.1,
            x.1
        );
    }
    Ok(())
}

/// The phantom's config with `[features] extractor` and its own workspace.
fn write_config(dir: &Path, extractor: &str) -> raul::Result<PhantomConfig> {
    let src = dir.join("phantom.toml");
    let text = std::fs::read_to_string(&src).map_err(raul::error::io_err(&src))?;
    let mut doc: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| raul::Error::artifact(&src, e.to_string()))?;
    if let Some(toml::Value::Table(p)) = doc.get_mut("phantom") {
        p.insert(
            "workspace".into(),
            toml::Value::String(format!("workspace-{extractor}")),
        );
    }
    let features = doc
        .entry("features")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(f) = features {
        f.insert("extractor".into(), extractor.into());
    }
    let path = dir.join(format!("phantom-{extractor}.toml"));
    raul::atomic::write_atomic(&path, doc.to_string().as_bytes())?;
    PhantomConfig::load(&path)
}

/// Seconds per frame of one step: the reference's, and all queries' together.
fn per_frame(
    s: &RunSummary,
    reference: impl Fn(&raul::pipeline::reference::StageSeconds) -> f64,
    query: impl Fn(&raul::pipeline::localize::LocalizeSeconds) -> f64,
) -> (f64, f64) {
    let r = s
        .reference
        .as_ref()
        .map(|r| reference(&r.seconds) / r.frames.max(1) as f64)
        .unwrap_or(f64::NAN);
    let (mut secs, mut frames) = (0.0, 0usize);
    for l in s.queries.iter().filter_map(|q| q.localization.as_ref()) {
        secs += query(&l.seconds);
        frames += l.frames;
    }
    (r, secs / frames.max(1) as f64)
}

/// RMSE (mm) of the registered reference frames' camera centres, in the CT frame by RAUL's
/// registration, against the truth's at the same times.
fn reference_truth_rmse(dir: &Path, ws: &Workspace) -> Option<f64> {
    let sim = raul::pipeline::register::load_model_to_ct(ws).ok()??;
    let model = Reconstruction::read(&ws.reference_model()).ok()?;
    let set = FrameSet::load(&ws.frames_dir("reference")).ok()?;
    let truth = raul::synth::truth::read_poses(&dir.join("truth/reference_poses.csv")).ok()?;
    let (mut sum, mut n) = (0.0, 0usize);
    for f in &set.frames {
        if let Some(im) = model.image_by_name(&set.colmap_name(f)) {
            let est = sim.apply(&im.center());
            let (gt, _) = raul::synth::truth::pose_at(&truth, f.t_s)?;
            sum += (est - gt).norm_squared();
            n += 1;
        }
    }
    (n > 0).then(|| (sum / n as f64).sqrt())
}

fn print_table(preset: Preset, seed: u64, rows: &[Row]) {
    println!("\n## XFeat vs SIFT — preset {preset}, seed {seed}\n");
    println!("| phantom | extractor | reference registered | points | reproj. px | reference vs truth mm | extraction s/frame ref / queries | matching s/frame ref / queries | queries: coverage %, EM RMSE mm, rot. RMSE ° |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---|");
    for r in rows {
        let s = &r.summary;
        let (reg, pts, rep) = s
            .reference
            .as_ref()
            .map(|x| {
                (
                    format!("{}/{} ({:.1}%)", x.registered, x.frames, x.registered_pct),
                    x.points.to_string(),
                    format!("{:.2}", x.mean_reprojection_error_px),
                )
            })
            .unwrap_or_else(|| ("failed".into(), "-".into(), "-".into()));
        let queries: Vec<String> = s
            .queries
            .iter()
            .map(|q| {
                let cov = q
                    .localization
                    .as_ref()
                    .map(|l| format!("{:.1}", l.coverage_pct))
                    .unwrap_or_else(|| "-".into());
                let em = q
                    .evaluation
                    .as_ref()
                    .map(|e| format!("{:.3}, {:.2}", e.translation_rmse_mm, e.rotation_rmse_deg))
                    .unwrap_or_else(|| "-".into());
                format!("{} {cov}, {em}", q.id)
            })
            .collect();
        println!(
            "| {} | {} | {reg} | {pts} | {rep} | {} | {:.4} / {:.4} | {:.4} / {:.4} | {} |",
            r.phantom,
            r.extractor,
            r.reference_truth_rmse_mm
                .map(|v| format!("{v:.3}"))
                .unwrap_or_else(|| "-".into()),
            r.extraction_s_per_frame.0,
            r.extraction_s_per_frame.1,
            r.matching_s_per_frame.0,
            r.matching_s_per_frame.1,
            queries.join("; ")
        );
    }
    // Extraction ratio over all phantoms, SIFT's time per frame over XFeat's.
    let mean = |ex: &str, f: fn(&Row) -> f64| {
        let v: Vec<f64> = rows
            .iter()
            .filter(|r| r.extractor == ex)
            .map(f)
            .filter(|v| v.is_finite())
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    for (what, f) in [
        (
            "reference extraction",
            (|r: &Row| r.extraction_s_per_frame.0) as fn(&Row) -> f64,
        ),
        ("query extraction", |r: &Row| r.extraction_s_per_frame.1),
        ("reference matching", |r: &Row| r.matching_s_per_frame.0),
        ("query matching", |r: &Row| r.matching_s_per_frame.1),
    ] {
        let (s, x) = (mean("sift", f), mean("xfeat", f));
        println!(
            "{what}: SIFT {s:.4} s/frame, XFeat {x:.4} s/frame: XFeat {:.2}× faster (target for extraction ≥ 3×)",
            s / x
        );
    }
}
