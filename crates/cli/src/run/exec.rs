//! Running an evaluation: every check first (games, strategies, output
//! folder, weights, statistics, strategies against the weights, ROMs), then
//! the (game, strategy) groups one after another through
//! [`rollout::run_episodes`], appending each finished episode to
//! `episodes.jsonl`, then the summary.
//!
//! Interruption (Ctrl-C, SIGTERM): the handler only sets a flag; the agent
//! sees it before its next batched step and stops the run. A line being
//! written when the signal came is finished first (the flag is never checked
//! inside a write), episodes still in flight are lost (they have no line and
//! `--resume` plays them again from their start, with the same seeds), the
//! summary of the episodes done so far is written, and the process exits
//! with status 130.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use mtro::stats::OfflineStats;
use mtro::StrategyKind;
use mtro_engine::{Engine, EvalAgent, StrategySpec};
use rollout::games::Game;
use rollout::runner::{EpisodeStart, StepView};
use rollout::{EnvConfig, EpisodeJob, EpisodeResult, RecordConfig, RunConfig, RunError};

use super::args::{RunArgs, DEFAULT_WEIGHTS};
use super::charts::{self, TargetTrace};
use super::episodes::{self, EpisodeLog, EpisodeRecord, ItemKey, EPISODES_FILE};
use super::media;
use super::settings::{self, RunFile, RunSettings, StatsId, WeightsId, RUN_FILE, RUN_FORMAT};
use super::summary;
use super::work::{self, Shard, WorkItem};
use crate::write_atomic;

/// How a run ended (errors are `Err`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Every work item of this invocation is in `episodes.jsonl`.
    Completed,
    /// Stopped by Ctrl-C / SIGTERM; `--resume` continues.
    Interrupted,
}

/// Exit status of an interrupted run (128 + SIGINT, the shell's convention).
pub const INTERRUPTED_EXIT: i32 = 130;

/// Logs to stderr, through the progress bar when one is drawn.
fn log(bar: Option<&ProgressBar>, msg: &str) {
    match bar {
        Some(b) => b.println(format!("mtro-run: {msg}")),
        None => eprintln!("mtro-run: {msg}"),
    }
}

/// Progress of one (game, strategy) group.
struct Progress {
    bar: Option<ProgressBar>,
    label: String,
    total: u64,
    done: u64,
    steps: u64,
    score_sum: f64,
    started: Instant,
    last_draw: Instant,
    last_heartbeat: Instant,
}

fn fmt_duration(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s % 3600 / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

impl Progress {
    fn new(label: String, total: u64, tty: bool) -> Progress {
        let bar = tty.then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            let style = ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} episodes, {msg}, ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
            b.set_style(style);
            b.set_prefix(label.clone());
            b.set_message("starting");
            b
        });
        let now = Instant::now();
        Progress {
            bar,
            label,
            total,
            done: 0,
            steps: 0,
            score_sum: 0.0,
            started: now,
            last_draw: now,
            last_heartbeat: now,
        }
    }

    fn rate(&self) -> f64 {
        self.steps as f64 / self.started.elapsed().as_secs_f64().max(1e-9)
    }

    fn message(&self) -> String {
        let mean = if self.done > 0 {
            format!("mean score {:.2}", self.score_sum / self.done as f64)
        } else {
            "mean score -".to_string()
        };
        format!("{:.0} steps/s, {mean}", self.rate())
    }

    fn add_steps(&mut self, n: u64) {
        self.steps += n;
        if let Some(b) = &self.bar {
            if self.last_draw.elapsed() >= Duration::from_millis(250) {
                b.set_message(self.message());
                self.last_draw = Instant::now();
            }
        } else if self.last_heartbeat.elapsed() >= Duration::from_secs(60) {
            eprintln!(
                "mtro-run: [{}] {} of {} episodes done, {} steps, {}",
                self.label,
                self.done,
                self.total,
                self.steps,
                self.message()
            );
            self.last_heartbeat = Instant::now();
        }
    }

    fn episode_done(&mut self, r: &EpisodeRecord) {
        self.done += 1;
        self.score_sum += r.score;
        match &self.bar {
            Some(b) => {
                b.set_message(self.message());
                b.inc(1);
            }
            None => {
                let el = self.started.elapsed();
                let eta = el.mul_f64((self.total - self.done) as f64 / self.done as f64);
                eprintln!(
                    "mtro-run: [{}] episode {} done ({}/{}): score {}, {} steps{}; {}, ETA {}",
                    self.label,
                    r.episode,
                    self.done,
                    self.total,
                    r.score,
                    r.steps,
                    if r.capped { " (step cap)" } else { "" },
                    self.message(),
                    fmt_duration(eta)
                );
                self.last_heartbeat = Instant::now();
            }
        }
    }

    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        eprintln!(
            "mtro-run: [{}] {} episodes in {}, {} steps, {}",
            self.label,
            self.done,
            fmt_duration(self.started.elapsed()),
            self.steps,
            self.message()
        );
    }
}

#[derive(Default)]
struct EpisodeAcc {
    fallback_steps: u64,
    rewards: Vec<f32>,
    /// BARP's (alpha, kl) once set.
    barp: Option<(f64, f64)>,
}

/// What the agent wrapper and the episode callback share within a group.
struct GroupState {
    slot_episode: Vec<Option<u64>>,
    live: HashMap<u64, EpisodeAcc>,
    gif_episodes: BTreeSet<u64>,
    target: Option<TargetTrace>,
    progress: Progress,
    fallback_logged: bool,
    label: String,
}

#[derive(Debug, thiserror::Error)]
enum AgentError {
    #[error("interrupted")]
    Interrupted,
    #[error(transparent)]
    Engine(#[from] mtro_engine::Error),
}

/// [`EvalAgent`] plus what `mtro-run` needs on the side: the stop flag,
/// per-episode fallback counts and rewards, the target returns to plot,
/// and the step counter of the progress display.
struct RunAgent {
    inner: EvalAgent,
    state: Rc<RefCell<GroupState>>,
    stop: Arc<AtomicBool>,
}

impl rollout::Agent for RunAgent {
    type Error = AgentError;

    fn begin_episode(&mut self, slot: usize, info: &EpisodeStart) -> Result<(), AgentError> {
        self.inner.begin_episode(slot, info)?;
        let mut st = self.state.borrow_mut();
        if st.slot_episode.len() <= slot {
            st.slot_episode.resize(slot + 1, None);
        }
        st.slot_episode[slot] = Some(info.episode_index);
        st.live.insert(info.episode_index, EpisodeAcc::default());
        Ok(())
    }

    fn act(&mut self, batch: &[StepView<'_>], actions_out: &mut [u8]) -> Result<(), AgentError> {
        if self.stop.load(Ordering::SeqCst) {
            return Err(AgentError::Interrupted);
        }
        self.inner.act(batch, actions_out)?;
        let mut st = self.state.borrow_mut();
        let st = &mut *st;
        for (v, d) in batch.iter().zip(self.inner.last_decisions()) {
            if let Some(acc) = st.live.get_mut(&v.episode_index) {
                acc.fallback_steps += u64::from(d.target.fallback);
                if let (Some(a), Some(k)) = (d.target.alpha, d.target.kl) {
                    acc.barp = Some((a, k));
                }
            }
            if let Some(t) = st.target.as_mut() {
                t.push(v.episode_index, v.step, &d.target, d.target_return);
            }
        }
        st.progress.add_steps(batch.len() as u64);
        if !st.fallback_logged && self.inner.fallback_steps() > 0 {
            st.fallback_logged = true;
            log(
                st.progress.bar.as_ref(),
                &format!(
                    "[{}] the strategy fell back to mgdt (its target distribution had no finite \
                     entry: e.g. no expert episode reaches a return the model supports); each \
                     such step is marked in the trace and counted in episodes.jsonl \
                     (fallback_steps)",
                    st.label
                ),
            );
        }
        Ok(())
    }

    fn after_step(&mut self, slot: usize, reward: f32, done: bool) {
        self.inner.after_step(slot, reward, done);
        let mut st = self.state.borrow_mut();
        let st = &mut *st;
        if let Some(Some(ep)) = st.slot_episode.get(slot) {
            if st.gif_episodes.contains(ep) {
                if let Some(acc) = st.live.get_mut(ep) {
                    acc.rewards.push(reward);
                }
            }
        }
    }
}

/// The default output folder: `runs/<games>-<strategies>-seed<seed>[-shard<I>of<N>]`.
pub fn default_out(
    games: &str,
    strategies: &[StrategyKind],
    seed: u64,
    shard: Option<Shard>,
) -> PathBuf {
    let clean = |s: &str| -> String {
        s.chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else if c == ',' {
                    '+'
                } else {
                    '_'
                }
            })
            .collect()
    };
    let mut g = clean(games.trim());
    if g.len() > 48 {
        g = format!("{}games", games.split(',').count());
    }
    let s: Vec<&str> = strategies.iter().map(|k| k.name()).collect();
    let mut name = format!("{g}-{}-seed{seed}", s.join("+"));
    if let Some(sh) = shard {
        name.push_str(&format!("-shard{}of{}", sh.index, sh.count));
    }
    PathBuf::from("runs").join(name)
}

fn check_out_dir(out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| {
        format!(
            "--out {}: cannot create the output folder (expected a writable folder)",
            out.display()
        )
    })?;
    let probe = out.join(format!(".mtro-run-probe-{}", std::process::id()));
    File::create(&probe)
        .and_then(|mut f| f.write_all(b"probe"))
        .with_context(|| {
            format!(
                "--out {}: the output folder is not writable (expected a folder this user can \
                 write files in)",
                out.display()
            )
        })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

fn missing_weights(path: &Path) -> anyhow::Error {
    let default = path == Path::new(DEFAULT_WEIGHTS);
    anyhow::anyhow!(
        "--weights {}: {}file not found. The released MGDT checkpoint is not part of the \
         repository; fetch and convert it once (about 790 MB, see weights/README.md): `curl -L -o \
         weights/checkpoint_38274228.pkl \
         https://storage.googleapis.com/rl-infra-public/multi_game_dt/checkpoint_38274228.pkl` \
         (or `gsutil cp gs://rl-infra-public/multi_game_dt/checkpoint_38274228.pkl weights/`), \
         then `python3 tools/convert_checkpoint.py weights/checkpoint_38274228.pkl {}`. For a \
         smoke run without it: --weights random --random-size tiny (its scores mean nothing)",
        path.display(),
        if default { "the default weights " } else { "" },
        path.display()
    )
}

fn load_engine(args: &RunArgs) -> Result<(Engine, WeightsId)> {
    if args.weights == "random" {
        let config = args.random_size.config();
        let weights = mgdt::Weights::random(&config, args.random_seed);
        let backend = args.precision.backend(args.threads.unwrap_or(0));
        let engine = weights
            .map_err(mtro_engine::Error::from)
            .and_then(|w| Engine::with_backend(&w, backend))
            .with_context(|| {
                format!(
                    "--weights random --random-size {}: cannot build the model",
                    args.random_size.name()
                )
            })?;
        return Ok((
            engine,
            WeightsId {
                kind: "random".into(),
                file: None,
                bytes: None,
                random_size: Some(args.random_size.name().into()),
                random_seed: Some(args.random_seed),
                config,
            },
        ));
    }
    let path = PathBuf::from(&args.weights);
    if !path.exists() {
        return Err(missing_weights(&path));
    }
    let w = mgdt::Weights::load(&path).with_context(|| {
        format!(
            "--weights {}: cannot load the model (expected a safetensors file written by \
             tools/convert_checkpoint.py; a truncated or damaged file must be converted again)",
            path.display()
        )
    })?;
    let engine = Engine::with_backend(&w, args.precision.backend(args.threads.unwrap_or(0)))
        .with_context(|| {
            format!(
                "--weights {}: the model's configuration does not fit the evaluation",
                path.display()
            )
        })?;
    let bytes = std::fs::metadata(&path).map(|m| m.len()).ok();
    Ok((
        engine,
        WeightsId {
            kind: "file".into(),
            file: path.file_name().map(|f| f.to_string_lossy().into_owned()),
            bytes,
            random_size: None,
            random_seed: None,
            config: w.config().clone(),
        },
    ))
}

/// The statistics file of `game` under `--stats`.
fn stats_path(stats: &Path, game: &Game, n_games: usize) -> Result<PathBuf> {
    let is_file = stats.is_file() || stats.extension().is_some_and(|e| e == "json");
    if !is_file {
        return Ok(stats.join(format!("{}.json", game.name)));
    }
    if n_games > 1 {
        bail!(
            "--stats {}: a single statistics file holds one game, but the run plays {n_games} \
             games; pass a folder holding <Game>.json for each game (e.g. --stats stats)",
            stats.display()
        );
    }
    Ok(stats.to_path_buf())
}

fn load_stats(
    args: &RunArgs,
    games: &[&'static Game],
    strategies: &[StrategyKind],
) -> Result<BTreeMap<&'static str, (PathBuf, Arc<OfflineStats>)>> {
    let mut out = BTreeMap::new();
    let Some(needy) = strategies.iter().find(|k| k.needs_stats()) else {
        return Ok(out);
    };
    let mut missing = Vec::new();
    for g in games {
        let p = stats_path(&args.stats, g, games.len())?;
        if !p.is_file() {
            missing.push((g.name, p));
            continue;
        }
        let s = OfflineStats::load(&p).with_context(|| {
            format!(
                "--stats {}: cannot read the offline statistics",
                p.display()
            )
        })?;
        if !s.game.eq_ignore_ascii_case(g.name) {
            bail!(
                "--stats {}: this file holds the offline statistics of {}, but it was taken for \
                 {}; build {}'s with `mtro-stats build --replay-dir <dqn-replay>/{}/1/replay_logs \
                 --game {} --out {}`",
                p.display(),
                s.game,
                g.name,
                g.name,
                g.name,
                g.name,
                p.display()
            );
        }
        out.insert(g.name, (p, Arc::new(s)));
    }
    if let Some((first, first_path)) = missing.first() {
        let names: Vec<&str> = missing.iter().map(|(g, _)| *g).collect();
        let dir = if args.stats.extension().is_some_and(|e| e == "json") {
            first_path
                .parent()
                .map(Path::to_path_buf)
                .unwrap_or_else(|| PathBuf::from("stats"))
        } else {
            args.stats.clone()
        };
        bail!(
            "strategy {} needs the offline statistics of {} (no {} found). mtro never makes them \
             up: build them from one run of the DQN Replay Dataset (gs://atari-replay-datasets/dqn) \
             with `mtro-stats build --replay-dir <dqn-replay>/{first}/1/replay_logs --game {first} \
             --out {}`{} and pass --stats {} (a folder of <Game>.json files, the default `stats`) \
             or --stats FILE for one game; `--strategy mgdt` needs no statistics",
            needy,
            names.join(", "),
            first_path.display(),
            dir.join(format!("{first}.json")).display(),
            if missing.len() > 1 {
                " (and the same for each game listed)"
            } else {
                ""
            },
            dir.display()
        );
    }
    Ok(out)
}

fn spec_for(
    kind: StrategyKind,
    game: &Game,
    params: &mtro::StrategyParams,
    stats: &BTreeMap<&'static str, (PathBuf, Arc<OfflineStats>)>,
) -> StrategySpec {
    StrategySpec::Builtin {
        name: kind.name().to_string(),
        params: params.clone(),
        stats: kind
            .needs_stats()
            .then(|| stats.get(game.name).map(|(_, s)| s.clone()))
            .flatten(),
    }
}

fn check_numbers(args: &RunArgs, threads: usize) -> Result<()> {
    let positive = [
        ("--episodes", args.episodes),
        ("--max-steps", args.max_steps),
        ("--batch", args.batch as u64),
        ("--threads", threads as u64),
    ];
    for (flag, v) in positive {
        if v == 0 {
            bail!("{flag}: expected at least 1, found 0");
        }
    }
    if !(args.action_inv_temp.is_finite() && args.action_inv_temp > 0.0) {
        bail!(
            "--action-inv-temp: expected a finite number > 0, found {}",
            args.action_inv_temp
        );
    }
    if !(0.0..=100.0).contains(&args.top_percentile) {
        bail!(
            "--top-percentile: expected a number in [0, 100], found {}",
            args.top_percentile
        );
    }
    Ok(())
}

type TraceWriter = Arc<Mutex<BufWriter<File>>>;

fn open_trace(path: &Path, append: bool) -> Result<TraceWriter> {
    if let Some(p) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(p)
            .with_context(|| format!("--trace {}: cannot create its folder", path.display()))?;
    }
    let f = OpenOptions::new()
        .create(true)
        .write(true)
        .append(append)
        .truncate(!append)
        .open(path)
        .with_context(|| format!("--trace {}: cannot create the trace file", path.display()))?;
    Ok(Arc::new(Mutex::new(BufWriter::new(f))))
}

/// Runs the evaluation of `args`; `stop` is set by the signal handler.
pub fn run(args: &RunArgs, stop: Arc<AtomicBool>) -> Result<Outcome> {
    let game_spec = args.game.as_deref().context("--game: required")?;
    let games = work::parse_games(game_spec)?;
    let strategies = work::parse_strategies(&args.strategy)?;
    let threads = args.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    check_numbers(args, threads)?;
    let params = args.strategy_params();
    params
        .validate()
        .context("strategy parameters (--kappa, --barp-steps, --return-inv-temp, --kl-floor, --notebook-samples)")?;
    if strategies.contains(&StrategyKind::Fixed) && args.fixed_initial_return.is_none() {
        bail!("--strategy fixed needs its initial return: pass --fixed-initial-return R (e.g. 20)");
    }
    let shard = args.shard.unwrap_or_default();

    // The output folder, and what an earlier run left there.
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| default_out(game_spec, &strategies, args.seed, args.shard));
    check_out_dir(&out)?;
    let log_path = out.join(EPISODES_FILE);
    let existing = episodes::read_log(&log_path)?;
    let prev = settings::read_run_file(&out)?;
    if !args.resume && (existing.complete_len > 0 || existing.partial_tail > 0) {
        bail!(
            "--out {}: the folder already holds {} with {} episodes; pass --resume to continue \
             that run (the same flags), or choose another --out",
            out.display(),
            EPISODES_FILE,
            existing.records.len()
        );
    }
    if args.resume && prev.is_none() && !existing.records.is_empty() {
        bail!(
            "--resume: {} holds {} but no {RUN_FILE}; it was not written by mtro-run, so its \
             settings are unknown",
            out.display(),
            EPISODES_FILE
        );
    }

    // The model, the statistics, and every strategy built once against them.
    let (engine, weights) = load_engine(args)?;
    let weights_name = match &weights.file {
        Some(f) => f.clone(),
        None => format!("random {}", args.random_size.name()),
    };
    let stats = load_stats(args, &games, &strategies)?;
    for g in &games {
        for &k in &strategies {
            spec_for(k, g, &params, &stats)
                .build(g, engine.return_grid())
                .with_context(|| {
                    format!(
                        "strategy {k} for {} (weights {weights_name}{}) cannot be set up",
                        g.name,
                        stats
                            .get(g.name)
                            .filter(|_| k.needs_stats())
                            .map(|(p, _)| format!(", statistics {}", p.display()))
                            .unwrap_or_default()
                    )
                })?;
        }
    }
    for g in &games {
        rollout::roms::find_rom(g, args.rom_dir.as_deref())
            .with_context(|| format!("the ROM of {}", g.name))?;
    }

    let mut run_settings = RunSettings {
        seed: args.seed,
        max_steps: args.max_steps,
        sticky_actions: args.sticky_actions,
        jpeg: !args.no_jpeg,
        frame_skip: EnvConfig::default().frame_skip,
        precision: args.precision.name().into(),
        weights,
        strategy_params: mtro::StrategyParams {
            grid: engine.return_grid(),
            ..params.clone()
        },
        action_inv_temp: args.action_inv_temp,
        top_percentile: args.top_percentile,
        stats: stats
            .iter()
            .map(|(g, (p, s))| {
                (
                    g.to_string(),
                    StatsId {
                        file: p
                            .file_name()
                            .map(|f| f.to_string_lossy().into_owned())
                            .unwrap_or_default(),
                        run: s.run,
                        expert_fraction: s.expert_fraction,
                        episodes: s.episodes,
                        n_total: s.n_total,
                    },
                )
            })
            .collect(),
    };
    if let (true, Some(p)) = (args.resume, &prev) {
        let diffs = run_settings.differences(&p.settings);
        if !diffs.is_empty() {
            bail!(
                "--resume: {} was run with other settings ({}); resume with the same flags, or \
                 choose another --out",
                out.display(),
                diffs.join("; ")
            );
        }
        run_settings.absorb_stats(&p.settings);
    }
    let invocation = serde_json::json!({
        "command": "run",
        "argv": std::env::args().collect::<Vec<_>>(),
        "games": games.iter().map(|g| g.name).collect::<Vec<_>>(),
        "strategies": strategies.iter().map(|k| k.name()).collect::<Vec<_>>(),
        "episodes": args.episodes,
        "shard": shard.to_string(),
        "batch": args.batch,
        "threads": threads,
    });
    let run_file = RunFile {
        format: RUN_FORMAT.into(),
        settings: run_settings.clone(),
        invocation,
    };
    write_atomic(
        &out.join(RUN_FILE),
        serde_json::to_string_pretty(&run_file)?.as_bytes(),
    )?;

    // The work of this invocation.
    let all = work::work_items(&games, &strategies, args.episodes);
    let mine = shard.slice(&all);
    let done: HashSet<ItemKey> = existing.records.iter().map(EpisodeRecord::key).collect();
    let todo: Vec<WorkItem> = mine
        .iter()
        .filter(|w| {
            !done.contains(&(
                w.game.name.to_string(),
                w.strategy.name().to_string(),
                w.episode,
            ))
        })
        .copied()
        .collect();
    if args.resume {
        eprintln!(
            "mtro-run: resuming {}: {} of this invocation's {} episodes already done, {} to play",
            out.display(),
            mine.len() - todo.len(),
            mine.len(),
            todo.len()
        );
        if existing.partial_tail > 0 {
            episodes::truncate_to(&log_path, existing.complete_len)?;
            eprintln!(
                "mtro-run: cut a partial last line ({} bytes) off {} (an interrupted write)",
                existing.partial_tail,
                log_path.display()
            );
        }
    }
    if shard.count > 1 {
        eprintln!(
            "mtro-run: shard {shard}: {} of {} work items",
            mine.len(),
            all.len()
        );
    }
    if run_settings.random_weights() {
        eprintln!("mtro-run: WARNING: {}", summary::RANDOM_WEIGHTS_WARNING);
    }

    let trace = match &args.trace {
        Some(p) => Some(open_trace(p, args.resume)?),
        None => None,
    };
    let mut log_file = EpisodeLog::open_append(&log_path)?;
    let scratch = out.join(".partial");
    if scratch.exists() {
        std::fs::remove_dir_all(&scratch)
            .with_context(|| format!("cannot clear {}", scratch.display()))?;
    }
    let tty = std::io::stderr().is_terminal();
    let sampling = args.sampling();
    let mut targets: Vec<TargetTrace> = Vec::new();
    let mut outcome = Outcome::Completed;

    let mut groups: Vec<Vec<WorkItem>> = Vec::new();
    for w in todo {
        match groups.last_mut() {
            Some(g) if g[0].game.name == w.game.name && g[0].strategy == w.strategy => g.push(w),
            _ => groups.push(vec![w]),
        }
    }
    for group in &groups {
        if stop.load(Ordering::SeqCst) {
            outcome = Outcome::Interrupted;
            break;
        }
        let (game, kind) = (group[0].game, group[0].strategy);
        let label = format!("{} / {}", game.name, kind.name());
        let spec = spec_for(kind, game, &params, &stats);
        let mut inner = EvalAgent::new(engine.clone(), spec, sampling, args.seed);
        if let Some(t) = &trace {
            let t = t.clone();
            inner = inner.with_trace(Box::new(move |r| {
                let mut w = t
                    .lock()
                    .map_err(|_| std::io::Error::other("trace writer poisoned"))?;
                serde_json::to_writer(&mut *w, r).map_err(std::io::Error::other)?;
                w.write_all(b"\n")
            }));
        }
        let record = RecordConfig {
            dir: scratch.join(format!("{}-{}", game.name, kind.name())),
            gif_episodes: group
                .iter()
                .map(|w| w.episode)
                .filter(|&e| e < args.record)
                .collect(),
            png_episodes: group
                .iter()
                .map(|w| w.episode)
                .filter(|&e| e < args.dump_frames)
                .collect(),
        };
        let cfg = RunConfig {
            env: EnvConfig {
                sticky_actions: args.sticky_actions,
                max_steps: args.max_steps,
                jpeg: !args.no_jpeg,
                rom_dir: args.rom_dir.clone(),
                ..EnvConfig::default()
            },
            jobs: group
                .iter()
                .map(|w| EpisodeJob {
                    game,
                    episode_index: w.episode,
                })
                .collect(),
            batch: args.batch,
            threads,
            run_seed: args.seed,
            window: engine.config().window,
            record: record.clone(),
        };
        let state = Rc::new(RefCell::new(GroupState {
            slot_episode: Vec::new(),
            live: HashMap::new(),
            gif_episodes: record.gif_episodes.clone(),
            target: args.plot.then(|| TargetTrace {
                game: game.name.into(),
                strategy: kind.name().into(),
                episode: group[0].episode,
                return_min: engine.return_grid().return_min,
                barp_steps: params.barp_steps,
                offline: stats.get(game.name).map(|(_, s)| s.n.clone()),
                ..TargetTrace::default()
            }),
            progress: Progress::new(label.clone(), group.len() as u64, tty),
            fallback_logged: false,
            label: label.clone(),
        }));
        let mut agent = RunAgent {
            inner,
            state: state.clone(),
            stop: stop.clone(),
        };
        let result = rollout::run_episodes(&cfg, &mut agent, |res: &EpisodeResult| {
            let acc = state
                .borrow_mut()
                .live
                .remove(&res.episode_index)
                .unwrap_or_default();
            // Media first: once an episode's line exists, so do its files.
            if record.png_episodes.contains(&res.episode_index) {
                media::move_frames(
                    &record.png_dir(game.name, res.episode_index),
                    &media::frames_dir(&out, game.name, kind.name(), res.episode_index),
                )?;
            }
            if record.gif_episodes.contains(&res.episode_index) {
                media::gif_with_score(
                    &record.gif_path(game.name, res.episode_index),
                    &media::gif_path(&out, game.name, kind.name(), res.episode_index),
                    &acc.rewards,
                )?;
            }
            let rec = EpisodeRecord {
                game: res.game.to_string(),
                strategy: kind.name().to_string(),
                episode: res.episode_index,
                seed: res.seed,
                score: res.score,
                steps: res.steps,
                frames: res.frames,
                lives_lost: res.lives_lost,
                capped: res.capped,
                fallback_steps: acc.fallback_steps,
                wall_time_s: res.wall_time.as_secs_f64(),
                alpha: acc.barp.map(|b| b.0),
                kl: acc.barp.map(|b| b.1),
            };
            log_file.append(&rec)?;
            state.borrow_mut().progress.episode_done(&rec);
            Ok(())
        });
        let mut st = state.borrow_mut();
        st.progress.finish();
        if agent.inner.fallback_steps() > 0 {
            eprintln!(
                "mtro-run: [{label}] fell back to mgdt at {} steps in total",
                agent.inner.fallback_steps()
            );
        }
        if let Some(t) = st.target.take().filter(|t| !t.per_step.is_empty()) {
            targets.push(t);
        }
        drop(st);
        match result {
            Ok(_) => {}
            Err(RunError::Agent(AgentError::Interrupted)) => {
                outcome = Outcome::Interrupted;
                break;
            }
            Err(e) => return Err(anyhow::Error::new(e).context(format!("{label}: the run failed"))),
        }
    }

    if let Some(t) = &trace {
        let mut w = t
            .lock()
            .map_err(|_| anyhow::anyhow!("trace writer poisoned"))?;
        w.flush().with_context(|| {
            format!(
                "--trace {}: cannot write",
                args.trace.as_deref().unwrap_or(Path::new("")).display()
            )
        })?;
    }
    if scratch.exists() {
        let _ = std::fs::remove_dir_all(&scratch);
    }

    let all_records = episodes::read_log(&log_path)?.records;
    let s = summary::build(&all_records, &run_settings, &args.summary.options());
    write_summary(&out, &s)?;
    if args.plot {
        for p in charts::save_charts(&out.join("plots"), &all_records, &s, &targets)? {
            eprintln!("mtro-run: wrote {}", p.display());
        }
    }
    print!("{}", s.to_markdown());
    eprintln!(
        "mtro-run: {} episodes in {}; wrote {} and {}",
        all_records.len(),
        log_path.display(),
        out.join("summary.json").display(),
        out.join("summary.md").display()
    );
    if run_settings.random_weights() {
        eprintln!("mtro-run: WARNING: {}", summary::RANDOM_WEIGHTS_WARNING);
    }
    if outcome == Outcome::Interrupted {
        eprintln!(
            "mtro-run: interrupted: the episodes finished so far are in {} (every line complete; \
             episodes that were in flight are lost and will be played again); continue with the \
             same command plus --resume (--out {})",
            log_path.display(),
            out.display()
        );
    }
    Ok(outcome)
}

/// Writes `summary.json` and `summary.md` atomically.
pub fn write_summary(out: &Path, s: &summary::Summary) -> Result<()> {
    write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(s)?.as_bytes(),
    )?;
    write_atomic(&out.join("summary.md"), s.to_markdown().as_bytes())
}

/// `mtro-run report DIR... --out OUT`: merges the shards' episode logs
/// (identical duplicates once, conflicting ones an error), checks that they
/// were run with the same settings, and writes OUT/episodes.jsonl (merged,
/// sorted), OUT/run.json and the summary.
pub fn report(
    dirs: &[PathBuf],
    out: &Path,
    plot: bool,
    options: &summary::ReportOptions,
) -> Result<()> {
    let mut sources = Vec::new();
    let mut merged_settings: Option<(PathBuf, RunSettings)> = None;
    for d in dirs {
        if d == out {
            bail!(
                "report --out {}: also an input folder; write the merged summary to a new folder",
                out.display()
            );
        }
        let rf = settings::read_run_file(d)?.with_context(|| {
            format!(
                "{}: no {RUN_FILE}; expected an output folder of mtro-run (with {RUN_FILE} and {EPISODES_FILE})",
                d.display()
            )
        })?;
        let log = episodes::read_log(&d.join(EPISODES_FILE))?;
        if log.partial_tail > 0 {
            eprintln!(
                "mtro-run report: {}: ignored a partial last line ({} bytes; an interrupted write)",
                d.join(EPISODES_FILE).display(),
                log.partial_tail
            );
        }
        eprintln!(
            "mtro-run report: {}: {} episodes",
            d.display(),
            log.records.len()
        );
        match &mut merged_settings {
            None => merged_settings = Some((d.clone(), rf.settings)),
            Some((first, s)) => {
                let diffs = s.differences(&rf.settings);
                if !diffs.is_empty() {
                    bail!(
                        "cannot merge {} and {}: they were run with different settings ({})",
                        first.display(),
                        d.display(),
                        diffs.join("; ")
                    );
                }
                s.absorb_stats(&rf.settings);
            }
        }
        sources.push((d.join(EPISODES_FILE), log.records));
    }
    let (_, settings) = merged_settings.context("report: expected at least one folder")?;
    let records = episodes::merge(&sources)?;

    std::fs::create_dir_all(out)
        .with_context(|| format!("report --out {}: cannot create the folder", out.display()))?;
    if let Some(rf) = settings::read_run_file(out)? {
        if rf.invocation.get("command").and_then(|c| c.as_str()) != Some("report") {
            bail!(
                "report --out {}: the folder holds a run (its {RUN_FILE} is not a report's); \
                 choose a new folder",
                out.display()
            );
        }
    } else if out.join(EPISODES_FILE).exists() {
        bail!(
            "report --out {}: the folder already holds {EPISODES_FILE}; choose a new folder",
            out.display()
        );
    }
    let mut lines = Vec::new();
    for r in &records {
        serde_json::to_writer(&mut lines, r)?;
        lines.push(b'\n');
    }
    write_atomic(&out.join(EPISODES_FILE), &lines)?;
    let rf = RunFile {
        format: RUN_FORMAT.into(),
        settings: settings.clone(),
        invocation: serde_json::json!({
            "command": "report",
            "inputs": dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>(),
        }),
    };
    write_atomic(
        &out.join(RUN_FILE),
        serde_json::to_string_pretty(&rf)?.as_bytes(),
    )?;
    let s = summary::build(&records, &settings, options);
    write_summary(out, &s)?;
    if plot {
        for p in charts::save_charts(&out.join("plots"), &records, &s, &[])? {
            eprintln!("mtro-run report: wrote {}", p.display());
        }
    }
    print!("{}", s.to_markdown());
    eprintln!(
        "mtro-run report: {} episodes from {} folders; wrote {} and {}",
        records.len(),
        dirs.len(),
        out.join("summary.json").display(),
        out.join("summary.md").display()
    );
    if settings.random_weights() {
        eprintln!(
            "mtro-run report: WARNING: {}",
            summary::RANDOM_WEIGHTS_WARNING
        );
    }
    Ok(())
}
