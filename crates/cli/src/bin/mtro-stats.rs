//! `mtro-stats`: builds, shows and plots the offline statistics that DERD
//! and BARP need, from one run of the DQN Replay Dataset.
//!
//! ```text
//! mtro-stats build --replay-dir DIR --game Breakout [--run 1] --out stats/Breakout.json [--expert-fraction 0.1]
//! mtro-stats show stats/Breakout.json
//! mtro-stats plot stats/Breakout.json --out Breakout.png [--kappa 10]
//! ```
//!
//! `DIR` is the folder holding the run's `$store$_*_ckpt.<i>.gz` files
//! (the dataset's `<game>/<run>/replay_logs`). Errors print one paragraph
//! naming the file or flag and exit with status 2; progress goes to stderr.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use mtro::stats::OfflineStats;
use mtro_cli::plot::{Figure, Panel, Series};
use mtro_replay::{build_from_replay_dir, BuildConfig};

#[derive(Parser)]
#[command(
    name = "mtro-stats",
    version,
    about = "Offline statistics of the DQN Replay Dataset for MTRO (DERD + BARP)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Read a run's replay logs (reward and terminal arrays only) and write the statistics JSON.
    Build {
        /// Folder with the run's `$store$_reward_ckpt.<i>.gz`, `$store$_terminal_ckpt.<i>.gz`, `add_count_ckpt.<i>.gz`.
        #[arg(long, value_name = "DIR")]
        replay_dir: PathBuf,
        /// The game's name, recorded in the file (e.g. Breakout).
        #[arg(long)]
        game: String,
        /// The DQN run's number, recorded in the file.
        #[arg(long, default_value_t = 1)]
        run: u32,
        /// Output JSON file.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        /// Fraction of the final complete episodes labelled expert.
        #[arg(long, default_value_t = 0.1)]
        expert_fraction: f64,
    },
    /// Print the return histogram and P_offline(expert | R).
    Show {
        /// A statistics JSON file.
        file: PathBuf,
    },
    /// Draw N(R), P_offline(expert | R) and the MGDT prior side by side as PNG.
    Plot {
        /// A statistics JSON file.
        file: PathBuf,
        /// Output PNG file.
        #[arg(long, value_name = "FIG.png")]
        out: PathBuf,
        /// MGDT's expert weight kappa of the prior exp(kappa k / (K - 1)).
        #[arg(long, default_value_t = 10.0)]
        kappa: f64,
    },
}

fn main() {
    let cli = Cli::parse();
    mtro_cli::exit_on_error(run(cli));
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Build {
            replay_dir,
            game,
            run,
            out,
            expert_fraction,
        } => build(&replay_dir, &game, run, &out, expert_fraction),
        Command::Show { file } => {
            let s = load(&file)?;
            print!("{}", show(&s));
            Ok(())
        }
        Command::Plot { file, out, kappa } => plot(&load(&file)?, &out, kappa),
    }
}

fn load(file: &Path) -> Result<OfflineStats> {
    OfflineStats::load(file)
        .context("cannot load the statistics (write them with `mtro-stats build`)")
}

fn build(dir: &Path, game: &str, run: u32, out: &Path, fraction: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&fraction) {
        bail!("--expert-fraction: expected a number in [0, 1], found {fraction}");
    }
    if game.trim().is_empty() {
        bail!("--game: expected a game name (e.g. Breakout), found an empty string");
    }
    if !dir.is_dir() {
        bail!(
            "--replay-dir {}: expected a folder with the run's replay logs, found no such folder",
            dir.display()
        );
    }
    let config = BuildConfig {
        expert_fraction: fraction,
        ..BuildConfig::new(game, run)
    };
    let stats = build_from_replay_dir(dir, &config, &mut |p| {
        let what = if p.pass == 1 {
            "counting episodes"
        } else {
            "labelling episodes"
        };
        eprintln!(
            "mtro-stats: pass {}/2 ({what}): checkpoint {} of {} read, {} complete episodes so far",
            p.pass,
            p.checkpoint + 1,
            p.checkpoints,
            p.episodes
        );
    })
    .with_context(|| {
        format!(
            "cannot build statistics from --replay-dir {}",
            dir.display()
        )
    })?;
    for g in stats.replay.iter().flat_map(|r| &r.gaps) {
        eprintln!(
            "mtro-stats: warning: {} transitions before checkpoint {} are in no checkpoint \
             (the logger skipped the save of cycle {:?}); dropped {} episodes cut by the gap \
             ({} transitions); every other complete episode counts",
            g.lost_transitions,
            g.before_checkpoint,
            g.lost_cycles,
            g.dropped_episodes,
            g.dropped_transitions
        );
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| {
            format!(
                "--out {}: cannot create the folder {}",
                out.display(),
                parent.display()
            )
        })?;
    }
    let text = serde_json::to_string_pretty(&stats)? + "\n";
    mtro_cli::write_atomic(out, text.as_bytes())
        .with_context(|| format!("--out {}", out.display()))?;
    eprintln!(
        "mtro-stats: wrote {} ({} complete episodes, {} expert)",
        out.display(),
        stats.episodes,
        stats.expert_episodes
    );
    Ok(())
}

fn show(s: &OfflineStats) -> String {
    use std::fmt::Write;
    let mut o = String::new();
    let grid = s.grid();
    let _ = writeln!(
        o,
        "game {}, run {}: {} complete episodes",
        s.game, s.run, s.episodes
    );
    if let Some(r) = &s.replay {
        let _ = writeln!(
            o,
            "read {} checkpoints of capacity {}: {} transitions; trailing incomplete episode: {} transitions (dropped){}",
            r.checkpoints,
            r.capacity,
            r.transitions,
            r.trailing_incomplete_transitions,
            r.final_cursor.map(|c| format!("; final checkpoint cursor {c}")).unwrap_or_default()
        );
    }
    let _ = writeln!(
        o,
        "expert: the final {} of episodes = {} episodes",
        s.expert_fraction, s.expert_episodes
    );
    let _ = writeln!(
        o,
        "returns {}..{} ({} classes; the top class also holds higher returns)",
        grid.return_min,
        grid.return_max(),
        grid.num_returns
    );
    let _ = writeln!(
        o,
        "{:>7} {:>9} {:>9} {:>12}  N(R)",
        "return", "N", "n_expert", "P(exp|R)"
    );
    let max = s.n.iter().copied().max().unwrap_or(0).max(1);
    let pe = s.p_expert_given_return();
    for (k, p) in pe.iter().enumerate() {
        if s.n[k] == 0 {
            continue;
        }
        let bar = "#".repeat(((s.n[k] as f64 / max as f64) * 40.0).ceil() as usize);
        let _ = writeln!(
            o,
            "{:>7} {:>9} {:>9} {:>12.4}  {bar}",
            grid.return_of_class(k),
            s.n[k],
            s.n_expert[k],
            p.unwrap_or(0.0)
        );
    }
    if s.episodes == 0 {
        let _ = writeln!(o, "(no complete episode)");
    }
    o
}

fn plot(s: &OfflineStats, out: &Path, kappa: f64) -> Result<()> {
    if !kappa.is_finite() {
        bail!("--kappa: expected a finite number, found {kappa}");
    }
    let grid = s.grid();
    let start = grid.return_min as f64 - 0.5;
    let n: Vec<f64> = s.n.iter().map(|&v| v as f64).collect();
    let pe: Vec<f64> = s
        .p_expert_given_return()
        .into_iter()
        .map(|v| v.unwrap_or(f64::NAN))
        .collect();
    let k = grid.num_returns;
    let w: Vec<f64> = (0..k).map(|i| kappa * i as f64 / (k - 1) as f64).collect();
    let m = w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let z: f64 = w.iter().map(|v| (v - m).exp()).sum();
    let prior: Vec<(f64, f64)> = w
        .iter()
        .enumerate()
        .map(|(i, v)| (grid.return_of_class(i) as f64, (v - m).exp() / z))
        .collect();
    let mut fig = Figure::new(&format!("{} (run {}): offline statistics", s.game, s.run))
        .with_panel(Panel::histogram(
            &format!("N(R), {} episodes", s.episodes),
            "return R",
            "episodes",
            start,
            1.0,
            n,
        ))
        .with_panel(Panel::histogram(
            "P_offline(expert | R)",
            &format!("return R (expert: final {} of episodes)", s.expert_fraction),
            "probability",
            start,
            1.0,
            pe.clone(),
        ))
        .with_panel(Panel::lines(
            &format!("MGDT prior, kappa {kappa}"),
            "return R",
            "probability",
            vec![Series::new("", prior)],
        ));
    if pe.iter().all(|v| !v.is_finite()) {
        // no episode at all: keep the figure, with an explicit empty panel
        fig.panels[1] = Panel::lines(
            "P_offline(expert | R): no episodes",
            "return R",
            "probability",
            vec![Series::new("", vec![(start, 0.0), (start + k as f64, 0.0)])],
        );
    }
    if s.episodes == 0 {
        fig.panels[0] = Panel::histogram(
            "N(R): no episodes",
            "return R",
            "episodes",
            start,
            1.0,
            vec![0.0; k],
        );
    }
    for f in fig
        .save(out)
        .with_context(|| format!("--out {}", out.display()))?
    {
        eprintln!("mtro-stats: wrote {}", f.display());
    }
    Ok(())
}
