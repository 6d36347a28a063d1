//! Calibration of the exploring trainees (issue #18): explorations of the `study` preset's
//! kidneys by every group, with the skill profile and exploration style of each group
//! optionally overridden by a JSON file, and the metrics of their truth trajectories per group
//! against the paper's Table II. No rendering.
//!
//! `cargo run --example calibrate -- [--seeds N] [--fps F] [--spread S] [overrides.json]`,
//! where the JSON is `{"expert": {"skill": {...}, "style": {...}}, "high_pgy": ...,
//! "low_pgy": ...}` with any fields of `Skill` / `ExplorationStyle` (the groups' anchor
//! profiles); `--spread` draws each exploration's proficiency level that far around its
//! group's, as the presets do (default: the presets' 0.5).

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use raul::config::MetricsOptions;
use raul::metrics::compute_metrics;
use raul::synth::path::{explore, group_level, ExplorationStyle, Plan, Skill, SkillGroup};
use raul::synth::truth::{trajectory, TruthPose};
use raul::synth::{phantom_anatomy, Preset};
use serde_json::Value;

fn merged<T: serde::Serialize + serde::de::DeserializeOwned>(base: &T, over: Option<&Value>) -> T {
    let mut v = serde_json::to_value(base).unwrap();
    if let (Some(Value::Object(o)), Value::Object(b)) = (over, &mut v) {
        for (k, x) in o {
            assert!(b.contains_key(k), "unknown field {k}");
            b.insert(k.clone(), x.clone());
        }
    }
    serde_json::from_value(v).unwrap()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut seeds = 8u64;
    let mut fps = 10.0;
    let mut spread = 0.5;
    let mut file = None;
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--seeds" => {
                seeds = args[i + 1].parse().unwrap();
                i += 1;
            }
            "--fps" => {
                fps = args[i + 1].parse().unwrap();
                i += 1;
            }
            "--spread" => {
                spread = args[i + 1].parse().unwrap();
                i += 1;
            }
            f => file = Some(f.to_string()),
        }
        i += 1;
    }
    let over: Value = file
        .map(|f| serde_json::from_str(&std::fs::read_to_string(f).unwrap()).unwrap())
        .unwrap_or(Value::Null);
    let groups = [SkillGroup::Expert, SkillGroup::HighPgy, SkillGroup::LowPgy];
    let paper = [
        [32.9, 25.9, 0.29, 0.28],
        [34.1, 27.2, 0.40, 0.38],
        [37.2, 30.1, 0.57, 0.68],
    ];
    let options = MetricsOptions::default();
    let skills: Vec<Skill> = groups
        .iter()
        .map(|g| {
            let o = over.get(g.name()).and_then(|o| o.get("skill"));
            merged(&Skill::for_exploration(*g), o)
        })
        .collect();
    let styles: Vec<ExplorationStyle> = groups
        .iter()
        .map(|g| {
            let o = over.get(g.name()).and_then(|o| o.get("style"));
            merged(&ExplorationStyle::for_group(*g), o)
        })
        .collect();
    let mut all: Vec<Vec<[f64; 7]>> = Vec::new();
    for (gi, g) in groups.iter().enumerate() {
        let mut rows: Vec<[f64; 7]> = Vec::new();
        for seed in 0..seeds {
            let anatomy =
                phantom_anatomy(Preset::Study, 1000 + seed / 4, (seed % 4) as usize).unwrap();
            let lc = anatomy.centerline.total_length_mm;
            let mut rng = ChaCha8Rng::seed_from_u64(seed * 31 + gi as u64);
            let level = group_level(*g) + spread * rng.gen_range(-1.0..=1.0);
            let skill = Skill::interpolate([&skills[0], &skills[1], &skills[2]], *g, level);
            let style = ExplorationStyle::interpolate([&styles[0], &styles[1], &styles[2]], level);
            let plan = Plan::Explore {
                start_back_mm: 12.0,
                style,
            };
            let t = explore(&anatomy, &skill, &plan, &mut rng, 0.45);
            let n = (t.duration_s * fps).floor() as usize + 1;
            let poses: Vec<TruthPose> = (0..n)
                .map(|f| {
                    let (p, q) = t.at(f as f64 / fps);
                    TruthPose {
                        frame: f,
                        t_s: f as f64 / fps,
                        position: p.into(),
                        rotation: q,
                    }
                })
                .collect();
            let m = compute_metrics(&trajectory(&poses), Some(lc), &options).unwrap();
            let visits = raul::synth::path::calyx_visits(&anatomy.centerline, &t);
            rows.push([
                m.ldlj_t.unwrap_or(f64::NAN),
                m.ldlj_a.unwrap_or(f64::NAN),
                m.path_length_norm.unwrap(),
                m.duration_adj_s_per_mm.unwrap(),
                m.duration_s,
                m.path_length_mm,
                visits.missed.len() as f64,
            ]);
        }
        let mean = |k: usize| rows.iter().map(|r| r[k]).sum::<f64>() / rows.len() as f64;
        let sd = |k: usize| {
            let m = mean(k);
            (rows.iter().map(|r| (r[k] - m).powi(2)).sum::<f64>() / (rows.len() - 1) as f64).sqrt()
        };
        println!(
            "{:<9} LDLJ_t {:5.1}±{:3.1} ({:4.1}) LDLJ_a {:5.1}±{:3.1} ({:4.1}) L_norm {:4.2}±{:4.2} ({:4.2}) T_adj {:4.2}±{:4.2} ({:4.2})  T {:5.1} s  L {:5.0} mm  v {:4.1} mm/s  missed {:3.1}",
            g.name(),
            mean(0), sd(0), paper[gi][0],
            mean(1), sd(1), paper[gi][1],
            mean(2), sd(2), paper[gi][2],
            mean(3), sd(3), paper[gi][3],
            mean(4), mean(5), mean(5) / mean(4), mean(6)
        );
        all.push(rows);
    }
    let col = |g: usize, k: usize| all[g].iter().map(|r| r[k]).collect::<Vec<f64>>();
    for (k, name) in ["LDLJ_t", "LDLJ_a", "L_norm", "T_adj"].iter().enumerate() {
        let t = raul::stats::mann_whitney_u(&col(2, k), &col(1, k)).unwrap();
        print!(
            "{name}: low vs high p {:.1e} r {:+.2}   ",
            t.p_value, t.rank_biserial
        );
    }
    println!();
}
