//! Registration without landmarks against the landmark-based one and the truth (issue #24):
//! for each phantom config (its reference reconstructed), the landmark-free search
//! (`geometry::global`) and the configured ICP from its best candidate, compared with the
//! landmark + ICP registration of the same reference points and, for a synthetic phantom, with
//! the true similarity (Umeyama of the model's camera centres to the truth reference poses).
//! Distances are the mean over the reliable model points of where two registrations put them.
//!
//! `cargo run --release --example landmark_free -- CONFIG...`

use std::path::Path;
use std::time::Instant;

use nalgebra::Point3;
use raul::colmap::model::Reconstruction;
use raul::config::PhantomConfig;
use raul::geometry::global::{global_similarity, mean_distance_mm, GlobalOptions};
use raul::geometry::icp::{register_model_to_ct, register_model_to_ct_global, Registration};
use raul::geometry::mesh::MeshSurface;
use raul::geometry::sim3::{umeyama, Sim3};
use raul::workspace::Workspace;

/// The true model → CT similarity of a synthetic phantom (`truth/reference_poses.csv`).
fn truth_similarity(config: &PhantomConfig, model: &Reconstruction) -> Option<Sim3> {
    let dir = config.source.parent()?;
    let poses = raul::synth::truth::read_poses(&dir.join("truth/reference_poses.csv")).ok()?;
    let ws = Workspace::new(&config.phantom.workspace);
    let set = raul::video::FrameSet::load(&ws.frames_dir("reference")).ok()?;
    let (mut est, mut gt) = (Vec::new(), Vec::new());
    for f in &set.frames {
        if let Some(im) = model.image_by_name(&set.colmap_name(f)) {
            let p = poses
                .iter()
                .min_by(|a, b| (a.t_s - f.t_s).abs().total_cmp(&(b.t_s - f.t_s).abs()))?;
            est.push(im.center());
            gt.push(p.position);
        }
    }
    umeyama(&est, &gt, true)
}

fn main() {
    let configs: Vec<String> = std::env::args().skip(1).collect();
    if configs.is_empty() {
        eprintln!("usage: landmark_free CONFIG...");
        std::process::exit(2);
    }
    println!(
        "| phantom | points | landmark-free vs landmarks (mm) | vs truth (mm) | landmarks vs truth (mm) | best / second residual (mm) | ratio | inside | s | verdict |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    for c in &configs {
        let config = match PhantomConfig::load(Path::new(c)) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("{c}: {e}");
                continue;
            }
        };
        let ws = Workspace::new(&config.phantom.workspace);
        let Ok(model) = Reconstruction::read(&ws.reference_model()) else {
            eprintln!("{c}: no reference model");
            continue;
        };
        let ct = config.ct.as_ref().expect("a [ct] section");
        let surface = MeshSurface::read(&ct.mesh).unwrap();
        let rg = &config.registration;
        let points = raul::pipeline::register::reliable_points(
            &model,
            rg.min_track_length,
            rg.max_reprojection_error_px,
        );
        let centres: Vec<Point3<f64>> = model.images.values().map(|im| im.center()).collect();
        let icp = rg.clone();
        let frames_dir = ws.frames_dir("reference");
        let landmark =
            raul::pipeline::register::resolve_landmarks(&config, ct, &model, &frames_dir)
                .ok()
                .and_then(|pairs| {
                    let lm: Vec<(Point3<f64>, Point3<f64>)> = pairs
                        .iter()
                        .map(|p| (Point3::from(p.model), Point3::from(p.ct_mm)))
                        .collect();
                    register_model_to_ct(&surface, &points, &lm, &icp).ok()
                });
        let truth = truth_similarity(&config, &model);
        let t = Instant::now();
        let mut go = GlobalOptions::default();
        let env = |k: &str| std::env::var(k).ok();
        if let Some(v) = env("REFINE") {
            go.refine = v.parse().unwrap();
        }
        if let Some(v) = env("ITER") {
            go.iterations = v.parse().unwrap();
        }
        if let Some(v) = env("COARSE") {
            go.coarse_points = v.parse().unwrap();
        }
        let search = global_similarity(&surface, &points, &centres, &icp, &go);
        let free: Result<Registration, _> =
            register_model_to_ct_global(&surface, &points, &centres, &icp);
        let seconds = t.elapsed().as_secs_f64() / 2.0;
        let f = |v: Option<f64>| v.map_or("–".to_string(), |x| format!("{x:.3}"));
        let lt = landmark.as_ref().map(|r| r.model_to_ct());
        let ft = free.as_ref().ok().map(|r| r.model_to_ct());
        let d = |a: Option<Sim3>, b: Option<Sim3>| match (a, b) {
            (Some(a), Some(b)) => Some(mean_distance_mm(&a, &b, &points)),
            _ => None,
        };
        let (best, second, ratio, inside) = match &search {
            Ok(g) => (
                Some(g.best.rmse_mm),
                g.second.as_ref().map(|s| s.rmse_mm),
                g.residual_ratio,
                Some(g.best.inside),
            ),
            Err(_) => (None, None, None, None),
        };
        if std::env::var("DEBUG").is_ok() {
            if let Ok(g) = &search {
                for cand in g.candidates.iter().take(12) {
                    eprintln!(
                        "  start {:>2}: rmse {:.3} inside {:.2} scale {:.4} vs landmarks {}",
                        cand.start,
                        cand.rmse_mm,
                        cand.inside,
                        cand.model_to_ct.scale,
                        f(d(Some(cand.transform()), lt))
                    );
                }
                let mut fs = g.failures.clone();
                fs.sort();
                fs.dedup();
                eprintln!("  {} failed: {:?}", g.failed_starts, fs);
                if let Some(l) = &landmark {
                    eprintln!(
                        "  landmark scale {:.4} icp rmse {:.3}",
                        l.model_to_ct.scale, l.icp.inlier_rmse_mm
                    );
                }
            }
        }
        let verdict = match (&free, d(ft, lt)) {
            (Err(e), _) => format!("refused: {e}"),
            (Ok(_), Some(x)) if x <= 1.0 => "agrees".into(),
            (Ok(_), Some(x)) => format!("WRONG ({x:.1} mm)"),
            (Ok(_), None) => "no landmark result".into(),
        };
        println!(
            "| {} | {} | {} | {} | {} | {} / {} | {} | {} | {seconds:.1} | {verdict} |",
            config.phantom.name,
            points.len(),
            f(d(ft, lt)),
            f(d(ft, truth)),
            f(d(lt, truth)),
            f(best),
            f(second),
            f(ratio),
            f(inside),
        );
    }
}
