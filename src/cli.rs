//! Command-line definitions (clap). Only commands that work exist.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "raul",
    version,
    about = "Ureteroscope trajectories from endoscopic video alone, and navigation-skill metrics",
    long_about = None
)]
pub struct Cli {
    /// More log output (-v: debug, -vv: trace, including every COLMAP line).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// Only errors; no progress bars.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    pub quiet: bool,
    /// Print one JSON object on stdout instead of text (errors too); no progress bars.
    #[arg(long, global = true)]
    pub json: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Check that colmap, ffmpeg and ffprobe are installed and the workspace is writable.
    Doctor(DoctorArgs),
    /// Phantom config files.
    #[command(subcommand)]
    Config(ConfigCommand),
    /// Extract the frames of a video (reference or a query) into the workspace.
    Frames(FramesArgs),
    /// Reconstruct the reference video (SIFT, retrieval, matching, verification, mapper).
    Reference(StageArgs),
    /// Plain structure from motion on one query video alone (the paper's baseline).
    Baseline(BaselineArgs),
    /// Localize query videos against the fixed reference (with rotation refinement).
    Localize(LocalizeArgs),
}

#[derive(Debug, Args)]
pub struct LocalizeArgs {
    /// The phantom config (TOML).
    pub config: PathBuf,
    /// One query video id.
    #[arg(long, required_unless_present = "all", conflicts_with = "all")]
    pub query: Option<String>,
    /// Every query of the phantom.
    #[arg(long)]
    pub all: bool,
    /// Skip Stage 2 (the paper's "reference-assisted" ablation row).
    #[arg(long)]
    pub no_rotation_refinement: bool,
    /// Override `localization.strategy` of the config.
    #[arg(long, value_enum)]
    pub strategy: Option<StrategyArg>,
    /// Redo even what is up to date.
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum StrategyArg {
    Register,
    Mapper,
}

#[derive(Debug, Args)]
pub struct StageArgs {
    /// The phantom config (TOML).
    pub config: PathBuf,
    /// Redo even what is up to date.
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct BaselineArgs {
    /// The phantom config (TOML).
    pub config: PathBuf,
    /// The query video id.
    #[arg(long)]
    pub query: String,
    /// Redo even what is up to date.
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// A phantom config whose workspace is checked (default: the current folder).
    pub config: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
pub enum ConfigCommand {
    /// Validate a phantom config and print the resolved paths.
    Check {
        /// The phantom config (TOML).
        file: PathBuf,
    },
}

#[derive(Debug, Args)]
pub struct FramesArgs {
    /// The phantom config (TOML).
    pub config: PathBuf,
    /// Video id: `reference` or a query id from the config.
    #[arg(long, required_unless_present = "all", conflicts_with = "all")]
    pub video: Option<String>,
    /// Every video of the phantom.
    #[arg(long)]
    pub all: bool,
    /// Redo even if the frames are up to date.
    #[arg(long)]
    pub force: bool,
}
