//! The command line of `mtro-run` (clap).

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};
use mtro::{KappaRule, StrategyParams};
use mtro_engine::Sampling;

use super::summary::ReportFlags;
use super::work::Shard;

/// Default weights file (the converted release checkpoint, see `weights/README.md`).
pub const DEFAULT_WEIGHTS: &str = "weights/mgdt-200m.safetensors";

/// Default `--snapshot-every`: the measured cost is in docs/mtro-run.md.
pub const DEFAULT_SNAPSHOT_EVERY: u64 = 100;

/// `mtro-run`: plays Atari episodes with MGDT and a target-return strategy
/// and writes the numbers a paper reports.
#[derive(Debug, Parser)]
#[command(
    name = "mtro-run",
    version,
    about = "Evaluate the Multi-Game Decision Transformer with a target-return strategy (MTRO, ...) on Atari",
    long_about = "Plays Atari episodes with MGDT and one or more target-return strategies side by side \
                  on the same episode seeds, appends one line per finished episode to DIR/episodes.jsonl \
                  and writes DIR/summary.json and DIR/summary.md (raw scores, human-normalized scores, \
                  IQM, the paper's numbers). `mtro-run report DIR...` merges the shards of a sharded run.",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
pub struct Cli {
    /// `report`; without a subcommand, a run.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// The run's flags.
    #[command(flatten)]
    pub run: RunArgs,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Merge the episodes.jsonl of several output folders (the shards of one run) into one summary.
    Report(ReportArgs),
}

/// `mtro-run report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Output folders of `mtro-run` (each with run.json and episodes.jsonl).
    #[arg(required = true, value_name = "DIR")]
    pub dirs: Vec<PathBuf>,
    /// Folder for the merged episodes.jsonl, run.json, summary.json and summary.md.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Also draw the summary's charts into OUT/plots (PNG, SVG and CSV).
    #[arg(long)]
    pub plot: bool,
    /// The summary's statistics.
    #[command(flatten)]
    pub summary: ReportFlags,
    /// Merge even when work items of the inputs' run.json are missing (listed on stderr).
    #[arg(long)]
    pub allow_partial: bool,
}

/// Size of a `--weights random` model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RandomSize {
    /// d_model 128, 2 layers (smoke runs, tests).
    Tiny,
    /// The released architecture (200M parameters; benchmarks).
    #[value(name = "200m")]
    Released,
}

impl RandomSize {
    /// The flag's spelling.
    pub fn name(self) -> &'static str {
        match self {
            RandomSize::Tiny => "tiny",
            RandomSize::Released => "200m",
        }
    }

    /// The model configuration.
    pub fn config(self) -> mgdt::Config {
        match self {
            RandomSize::Tiny => mgdt::Config::tiny(),
            RandomSize::Released => mgdt::Config::released(),
        }
    }
}

/// Numeric precision of the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Precision {
    /// float32 everywhere (exact mode: the reference's numbers).
    F32,
    /// Fast mode: bf16 weights and activations with f32 accumulation (AMX
    /// where the CPU has it); its measured accuracy cost is in the README.
    Bf16,
    /// int8 mode (W8A8): the transformer blocks' matmuls on int8 weights
    /// (per output channel) and int8 activations (per row) with exact i32
    /// sums; its measured accuracy cost and speed are in the README.
    Int8,
}

impl Precision {
    /// The flag's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Int8 => "int8",
        }
    }

    /// The model backend for this precision, with `threads` matmul threads (0: all cores).
    pub fn backend(self, threads: usize) -> mtro_engine::MatmulBackend {
        let precision = match self {
            Precision::F32 => mtro_engine::Precision::F32,
            Precision::Bf16 => mtro_engine::Precision::Bf16,
            Precision::Int8 => mtro_engine::Precision::Int8,
        };
        mtro_engine::MatmulBackend::Packed { precision, threads }
    }
}

/// The flags of a run.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Games: a name, a comma list, or the sets train41, paper39 (the paper's 39 games), heldout5, all.
    #[arg(long, required = true, value_name = "GAMES")]
    pub game: Option<String>,
    /// Target-return strategies, one or a comma list (mgdt, naive, mtro-no-barp, mtro-no-derd, mtro, notebook, fixed), played side by side on the same episode seeds.
    #[arg(long, default_value = "mtro", value_name = "NAMES")]
    pub strategy: String,
    /// Episodes per game and strategy (the paper: 50).
    #[arg(long, default_value_t = 50)]
    pub episodes: u64,
    /// Run seed: episode i of every game and strategy plays emulator seed f(seed, i).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Agent steps after which an episode is cut (27,000 = 108,000 frames, the reference's cap).
    #[arg(long, default_value_t = 27_000)]
    pub max_steps: u64,
    /// Episodes in flight (one model call per step for all of them).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Threads stepping the emulators, and the model's matrix threads (its kernel pool; candle's attention products via RAYON_NUM_THREADS); default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Converted weights (safetensors), or `random` for a randomly initialised model whose scores mean nothing.
    #[arg(long, default_value = DEFAULT_WEIGHTS, value_name = "FILE|random")]
    pub weights: String,
    /// Size of the `--weights random` model.
    #[arg(long, value_enum, default_value_t = RandomSize::Tiny)]
    pub random_size: RandomSize,
    /// Seed of the `--weights random` model.
    #[arg(long, default_value_t = 0)]
    pub random_seed: u64,
    /// Model precision.
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    pub precision: Precision,
    /// Offline statistics (`mtro-stats build`): one game's JSON file, or a folder of GAME.json files (e.g. stats/Breakout.json).
    #[arg(long, default_value = "stats", value_name = "FILE|DIR")]
    pub stats: PathBuf,
    /// Output folder (default: runs/GAMES-STRATEGIES-seedSEED, plus -shardIofN with --shard).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Continue the run in --out: skip the episodes already in its episodes.jsonl.
    #[arg(long)]
    pub resume: bool,
    /// Save every in-flight episode's whole state to DIR/inflight every N batched steps (and on SIGINT/SIGTERM), so --resume continues it exactly; 0: never.
    #[arg(long, default_value_t = DEFAULT_SNAPSHOT_EVERY, value_name = "N")]
    pub snapshot_every: u64,
    /// Run only work item k (game, strategy, episode) with k mod N == I (I from 0).
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
    /// Append the per-step trace (mtro.md's fields) to FILE as JSON lines.
    #[arg(long, value_name = "FILE.jsonl")]
    pub trace: Option<PathBuf>,
    /// Record GIFs (with the score drawn) of episodes 0..N of each game and strategy into DIR/videos.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub record: u64,
    /// Dump the exact 84x84 model frames of episodes 0..N as PNG into DIR/frames/GAME-STRATEGY-EPISODE/STEP.png.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub dump_frames: u64,
    /// Draw charts into DIR/plots (PNG, SVG and the numbers as CSV): scores, HNS, rliable's interval estimates and performance profiles, the paper's Figures 2 and 3, target returns.
    #[arg(long)]
    pub plot: bool,
    /// The summary's statistics.
    #[command(flatten)]
    pub summary: ReportFlags,
    /// MGDT's expert weight kappa (mgdt, mtro-no-derd).
    #[arg(long, default_value_t = StrategyParams::default().kappa)]
    pub kappa: f64,
    /// Where mgdt's prior enters: `paper` (kappa added after the return inverse
    /// temperature, one draw) or `notebook` (the public notebook's opt_weight:
    /// added to the raw logits, then the temperature, largest of --notebook-samples draws).
    #[arg(long, default_value_t = StrategyParams::default().kappa_rule, value_parser = parse_kappa_rule)]
    pub kappa_rule: KappaRule,
    /// BARP's l: steps 1..=l keep alpha = 1, alpha is set after step l.
    #[arg(long, visible_alias = "l", default_value_t = StrategyParams::default().barp_steps)]
    pub barp_steps: usize,
    /// Inverse temperature multiplying the return logits.
    #[arg(long, default_value_t = StrategyParams::default().return_inv_temp)]
    pub return_inv_temp: f64,
    /// Floor replacing zeros of the offline distribution in BARP's KL.
    #[arg(long, default_value_t = StrategyParams::default().kl_floor)]
    pub kl_floor: f64,
    /// Samples whose maximum the `notebook` strategy uses.
    #[arg(long, default_value_t = StrategyParams::default().notebook_samples)]
    pub notebook_samples: u32,
    /// Initial return of the `fixed` strategy (required by it).
    #[arg(long, allow_hyphen_values = true)]
    pub fixed_initial_return: Option<i32>,
    /// Inverse temperature of the kept action logits.
    #[arg(long, default_value_t = Sampling::default().action_inv_temp)]
    pub action_inv_temp: f64,
    /// Only action logits strictly above this percentile are kept.
    #[arg(long, default_value_t = Sampling::default().top_percentile)]
    pub top_percentile: f64,
    /// Sticky actions (repeat probability 0.25 per frame; the reference: off).
    #[arg(long)]
    pub sticky_actions: bool,
    /// Skip the JPEG round trip of the model frames (the reference: on).
    #[arg(long)]
    pub no_jpeg: bool,
    /// Folder of ROM files (ROM.bin, e.g. breakout.bin); default: MTRO_ROM_DIR, then the installed ale_py.
    #[arg(long, value_name = "DIR")]
    pub rom_dir: Option<PathBuf>,
}

fn parse_kappa_rule(s: &str) -> Result<KappaRule, String> {
    s.parse().map_err(|e: mtro::Error| e.to_string())
}

impl RunArgs {
    /// The strategy parameters of the flags (the grid is the model's).
    pub fn strategy_params(&self) -> StrategyParams {
        StrategyParams {
            kappa: self.kappa,
            barp_steps: self.barp_steps,
            return_inv_temp: self.return_inv_temp,
            kl_floor: self.kl_floor,
            notebook_samples: self.notebook_samples,
            fixed_initial_return: self.fixed_initial_return,
            kappa_rule: self.kappa_rule,
            ..StrategyParams::default()
        }
    }

    /// The action sampling of the flags.
    pub fn sampling(&self) -> Sampling {
        Sampling {
            action_inv_temp: self.action_inv_temp,
            top_percentile: self.top_percentile,
        }
    }
}
