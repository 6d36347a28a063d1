//! How the skill metrics move when frames are lost (issue #18, "metrics checked against the
//! truth"): every exploration of a `raul synth --trajectories-only` folder loses frames in the
//! patterns RAUL loses them — bursts (turbid fluid, a view the reference lacks) or the fastest
//! moves — down to a coverage, and its metrics under several `max_gap_s` are compared with
//! those of its complete truth. No rendering, no COLMAP.
//!
//! `cargo run --example truth_gaps -- SYNTH_DIR [--seed N]`

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use raul::config::MetricsOptions;
use raul::metrics::{compute_metrics, Metrics};
use raul::synth::truth::{read_poses, trajectory};
use raul::synth::SynthSummary;
use raul::trajectory::Trajectory;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Pattern {
    Bursts,
    Fast,
    Episodes,
}

/// `traj` with frames dropped until at most `coverage` of them are left.
fn drop_frames(
    traj: &Trajectory,
    pattern: Pattern,
    coverage: f64,
    rng: &mut ChaCha8Rng,
) -> Trajectory {
    let n = traj.frames.len();
    let target = ((1.0 - coverage) * n as f64).round() as usize;
    let mut keep = vec![true; n];
    match pattern {
        Pattern::Bursts | Pattern::Episodes => {
            let dt = traj.frame_interval_s().unwrap_or(0.1);
            let mut dropped = 0;
            // Short losses (a dart, a brief flush) or whole episodes (a turbid burst, wall
            // contact: what RAUL loses on the demo and bench2, 3–8 s).
            let (lo, hi) = if pattern == Pattern::Episodes {
                (3.0, 8.0)
            } else {
                (0.3, 3.0)
            };
            while dropped < target {
                let len = ((rng.gen_range(lo..hi) / dt).round() as usize).max(1);
                let start = rng.gen_range(0..n);
                for k in keep.iter_mut().skip(start).take(len) {
                    if *k && dropped < target {
                        *k = false;
                        dropped += 1;
                    }
                }
            }
        }
        Pattern::Fast => {
            let s = traj.localized_samples().unwrap();
            let mut speed: Vec<(f64, usize)> = (0..n)
                .map(|i| {
                    let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
                    let d = (s[b].position - s[a].position).norm() / (s[b].t_s - s[a].t_s);
                    let w = s[a].rotation.angle_to(&s[b].rotation) / (s[b].t_s - s[a].t_s);
                    // Fast translation or fast turning (0.1 rad/s counted as 1 mm/s).
                    (d + 10.0 * w, i)
                })
                .collect();
            speed.sort_by(|a, b| b.0.total_cmp(&a.0));
            for &(_, i) in speed.iter().take(target) {
                keep[i] = false;
            }
        }
    }
    let mut t = traj.clone();
    for (f, k) in t.frames.iter_mut().zip(keep) {
        if !k {
            f.localization = None;
        }
    }
    t
}

fn values(m: &Metrics) -> [f64; 4] {
    [
        m.ldlj_t.unwrap_or(f64::NAN),
        m.ldlj_a.unwrap_or(f64::NAN),
        m.path_length_norm.unwrap_or(f64::NAN),
        m.duration_adj_s_per_mm.unwrap_or(f64::NAN),
    ]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(args.first().expect("SYNTH_DIR"));
    let seed: u64 = args
        .iter()
        .position(|a| a == "--seed")
        .map(|i| args[i + 1].parse().unwrap())
        .unwrap_or(1);
    let summary: SynthSummary =
        serde_json::from_slice(&std::fs::read(dir.join("synth_summary.json")).unwrap()).unwrap();
    let mut queries: Vec<(Trajectory, f64)> = Vec::new();
    for p in &summary.phantoms {
        for v in p.videos.iter().filter(|v| v.id != "reference") {
            queries.push((
                trajectory(&read_poses(&v.poses).unwrap()),
                p.centerline_length_mm,
            ));
        }
    }
    let gaps = [0.5, 2.0, 5.0, 10.0];
    println!(
        "{} explorations; error of the metric on the trajectory with frames lost against its \
         complete truth: mean error (bias) / mean absolute error; L_norm and T_adj in % of the \
         truth's",
        queries.len()
    );
    println!(
        "{:<7} {:>5} {:>7} | {:>15} | {:>15} | {:>15} | {:>15}",
        "pattern", "cov", "max_gap", "LDLJ_t", "LDLJ_a", "L_norm %", "T_adj %"
    );
    for pattern in [Pattern::Bursts, Pattern::Episodes, Pattern::Fast] {
        for coverage in [0.95, 0.85, 0.75, 0.6] {
            for max_gap_s in gaps {
                let options = MetricsOptions {
                    max_gap_s,
                    ..MetricsOptions::default()
                };
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut err: Vec<[f64; 4]> = Vec::new();
                for (t, lc) in &queries {
                    let truth = values(&compute_metrics(t, Some(*lc), &options).unwrap());
                    let lost = drop_frames(t, pattern, coverage, &mut rng);
                    let got = values(&compute_metrics(&lost, Some(*lc), &options).unwrap());
                    err.push(std::array::from_fn(|k| {
                        let d = got[k] - truth[k];
                        if k >= 2 {
                            100.0 * d / truth[k]
                        } else {
                            d
                        }
                    }));
                }
                let cell = |k: usize| {
                    let v: Vec<f64> = err.iter().map(|e| e[k]).filter(|x| x.is_finite()).collect();
                    let n = v.len().max(1) as f64;
                    format!(
                        "{:+6.2} / {:5.2}",
                        v.iter().sum::<f64>() / n,
                        v.iter().map(|x| x.abs()).sum::<f64>() / n
                    )
                };
                println!(
                    "{:<7} {:>5.2} {:>7.2} | {} | {} | {} | {}",
                    format!("{pattern:?}"),
                    coverage,
                    max_gap_s,
                    cell(0),
                    cell(1),
                    cell(2),
                    cell(3)
                );
            }
        }
    }
}
