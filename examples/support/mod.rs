//! What the benchmark examples (`bench`, `speed`) share: their argument reading and the
//! synthetic phantoms they generate once and keep between runs.

use std::path::{Path, PathBuf};

use raul::synth::{generate, PhantomSummary, Preset, SynthOptions, SynthSummary};

/// The value after `name` in `args`, if any.
pub fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// `--preset` (default `default_preset`) and `--seed` (default 1) of `args`.
pub fn preset_and_seed(args: &[String], default_preset: &str) -> raul::Result<(Preset, u64)> {
    let preset: Preset = arg(args, "--preset")
        .unwrap_or_else(|| default_preset.into())
        .parse()
        .map_err(|e: String| raul::Error::Internal(e))?;
    let seed = arg(args, "--seed")
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    Ok((preset, seed))
}

/// The `preset` phantoms of `seed` in `out`: generated when `out` has none yet (`phantoms` and
/// `queries` limit them, as `raul synth` does), then read from its `synth_summary.json`.
pub fn phantoms_once(
    preset: Preset,
    seed: u64,
    out: &Path,
    phantoms: Option<usize>,
    queries: Option<usize>,
    contact_sheet: bool,
) -> raul::Result<SynthSummary> {
    let summary_path = out.join("synth_summary.json");
    if !summary_path.is_file() {
        eprintln!("generating the {preset} phantom(s) in {}", out.display());
        let t = std::time::Instant::now();
        generate(
            &SynthOptions {
                preset,
                seed,
                out: out.to_path_buf(),
                contact_sheet,
                phantoms,
                queries,
                severity: None,
                reference_skip: Vec::new(),
                trajectories_only: false,
                episode_scale: None,
            },
            &|_, _, _| {},
        )?;
        println!("synth: {:.1} s", t.elapsed().as_secs_f64());
    }
    let text =
        std::fs::read_to_string(&summary_path).map_err(raul::error::io_err(&summary_path))?;
    serde_json::from_str(&text).map_err(|e| raul::Error::artifact(&summary_path, e.to_string()))
}

/// A phantom's folder under `out` (the summary's paths are relative to where it ran).
pub fn phantom_dir(synth: &SynthSummary, phantom: &PhantomSummary, out: &Path) -> PathBuf {
    match phantom.dir.file_name() {
        Some(name) if phantom.dir != synth.out => out.join(name),
        _ => out.to_path_buf(),
    }
}
