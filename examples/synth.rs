//! Time `raul::synth::generate` without the CLI:
//! `cargo run --release --example synth -- tiny 7 /tmp/synth-tiny [--contact-sheet]`.

use std::path::PathBuf;
use std::time::Instant;

use raul::synth::{generate, Preset, SynthOptions};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset: Preset = args
        .first()
        .map(|s| s.parse())
        .unwrap_or(Ok(Preset::Tiny))
        .unwrap_or_else(|e| {
            eprintln!("{e}");
            std::process::exit(2)
        });
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(7);
    let out = PathBuf::from(
        args.get(2)
            .cloned()
            .unwrap_or_else(|| format!("/tmp/synth-{preset}")),
    );
    let opts = SynthOptions {
        preset,
        seed,
        out,
        contact_sheet: args.iter().any(|a| a == "--contact-sheet"),
        phantoms: None,
        queries: None,
        severity: None,
        reference_skip: Vec::new(),
        trajectories_only: false,
        episode_scale: None,
    };
    let t = Instant::now();
    let last = std::cell::Cell::new(String::new());
    let summary = generate(&opts, &|stage: &str, done: u64, total: u64| {
        if stage != last.take() || done == total {
            eprintln!("{stage}: {done}/{total}");
        }
        last.set(stage.to_string());
    });
    match summary {
        Ok(s) => {
            println!("{}", serde_json::to_string_pretty(&s.seconds).unwrap());
            for p in &s.phantoms {
                for v in &p.videos {
                    println!(
                        "{} {} frames blurred {} rolled {}",
                        v.id, v.frames, v.blurred_frames, v.rolled_frames
                    );
                }
                println!(
                    "calyces {} centerline {:.1} mm, {} triangles",
                    p.calyces, p.centerline_length_mm, p.mesh_triangles
                );
            }
            println!("total {:.2} s", t.elapsed().as_secs_f64());
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(e.exit_code());
        }
    }
}
