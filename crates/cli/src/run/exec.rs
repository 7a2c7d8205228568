//! Running an evaluation in three steps with plain data between them:
//!
//! - [`plan`]: every check first (games, strategies, numbers, the output
//!   folder and its lock, weights, statistics, strategies against the
//!   weights, ROMs), what an earlier run left (`--resume`: the episodes
//!   done, the in-flight checkpoint), `run.json`; the result is a [`Plan`];
//! - [`play`]: the work of the plan through one [`rollout::run_episodes`]
//!   call whose batch mixes every game and strategy of the shard (one model
//!   call serves them all), appending each finished episode to
//!   `episodes.jsonl` and writing the in-flight checkpoint every
//!   `--snapshot-every` steps; the result is [`Played`];
//! - [`finish`]: the summary, the plots and the closing messages.
//!
//! Interruption (SIGINT, SIGTERM): the signal thread only sets a flag; the
//! run stops before its next batched step, saves the episodes in flight
//! (with snapshots on), writes the summary of the episodes done and returns
//! [`Outcome::Interrupted`] (the binary exits with 128 + the signal).

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context, Result};
use mtro::stats::OfflineStats;
use mtro::StrategyKind;
use mtro_engine::{Decision, Engine, EvalAgent, StepHook, StrategySpec};
use rollout::games::Game;
use rollout::runner::{EpisodeStart, StepView};
use rollout::{
    EnvConfig, EpisodeJob, EpisodeResult, EpisodeSnapshot, RecordConfig, RunConfig, RunError,
    RunEvent,
};
use sha2::{Digest, Sha256};

use super::args::{ReportArgs, RunArgs, DEFAULT_WEIGHTS};
use super::charts::{self, TargetTrace};
use super::episodes::{self, EpisodeLog, EpisodeRecord, ItemKey, EPISODES_FILE};
use super::inflight::{self, Checkpoint};
use super::media;
use super::progress::{log, Progress};
use super::settings::{
    self, RunFile, RunSettings, StatsId, WeightsId, WorkList, RUN_FILE, RUN_FORMAT,
};
use super::summary;
use super::work::{self, Shard, WorkItem};
use crate::{runtime, temp_name, write_atomic, FolderLock};

/// How a run ended (errors are `Err`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Every work item of this invocation is in `episodes.jsonl`.
    Completed,
    /// Stopped by SIGINT / SIGTERM; `--resume` continues.
    Interrupted,
}

/// Runs the evaluation of `args`; `stop` is set by the signal handler.
/// Errors of [`plan`] are user errors (exit 2), those of [`play`] and
/// [`finish`] runtime failures (exit 1).
pub fn run(args: &RunArgs, stop: Arc<AtomicBool>) -> Result<Outcome> {
    let plan = plan(args)?;
    let played = play(args, &plan, stop).map_err(runtime)?;
    finish(args, &plan, &played).map_err(runtime)?;
    Ok(played.outcome)
}

/// What [`plan`] decided: everything [`play`] and [`finish`] need.
pub struct Plan {
    /// The output folder.
    pub out: PathBuf,
    /// Held for the whole run.
    _lock: FolderLock,
    /// The model.
    pub engine: Engine,
    /// The outcome-deciding settings (as written to `run.json`).
    pub settings: RunSettings,
    /// The strategies; a job's tag is its strategy's index here.
    pub strategies: Vec<StrategyKind>,
    /// The strategy of every (game, strategy) of the run.
    pub specs: HashMap<(&'static str, StrategyKind), StrategySpec>,
    /// Episodes to play from their start, in work-list order.
    pub fresh: Vec<WorkItem>,
    /// Episodes to continue from the checkpoint (tags mapped to `strategies`).
    pub resumed: Vec<EpisodeSnapshot>,
    /// Emulator threads.
    pub threads: usize,
    /// Batched steps between snapshots (0: none).
    pub snapshot_every: u64,
    /// Per game with offline statistics, its counts N(R) (the paper's
    /// Figure 2 and 3 views draw them).
    pub offline: HashMap<&'static str, Vec<u64>>,
}

impl Plan {
    fn log_path(&self) -> PathBuf {
        self.out.join(EPISODES_FILE)
    }
}

/// What [`play`] did.
pub struct Played {
    /// Completed or interrupted.
    pub outcome: Outcome,
    /// The target returns to plot (`--plot`).
    pub targets: Vec<TargetTrace>,
}

/// SHA-256 of bytes, as hex.
fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// SHA-256 of a safetensors file's header: its 8-byte length and the JSON
/// (every tensor's name, dtype, shape and offsets), not the tensor data.
fn weights_header_sha256(path: &Path) -> Result<String> {
    use std::io::Read;
    let mut f = File::open(path).with_context(|| format!("--weights {}", path.display()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .with_context(|| format!("--weights {}: no safetensors header", path.display()))?;
    let n = u64::from_le_bytes(len);
    let mut header = Vec::with_capacity(8 + n.min(1 << 26) as usize);
    header.extend_from_slice(&len);
    f.take(n)
        .read_to_end(&mut header)
        .with_context(|| format!("--weights {}: cannot read the header", path.display()))?;
    Ok(sha256_hex(&header))
}

/// Checks everything and decides the work: see the module doc. Every error
/// here is a user error, raised before any episode starts.
pub fn plan(args: &RunArgs) -> Result<Plan> {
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

    // The output folder, its lock, and what an earlier run left there.
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| default_out(game_spec, &strategies, args.seed, args.shard));
    check_out_dir(&out)?;
    let lock = FolderLock::acquire(&out, &format!("--out {}", out.display()))?;
    let log_path = out.join(EPISODES_FILE);
    let mut existing = episodes::read_log(&log_path)?;
    let prev = settings::read_run_file(&out)?;
    let has_checkpoint = inflight::path(&out).exists();
    if !args.resume && (existing.complete_len > 0 || existing.partial_tail > 0 || has_checkpoint) {
        bail!(
            "--out {}: the folder already holds {} with {} episodes{}; pass --resume to continue \
             that run (the same flags), or choose another --out",
            out.display(),
            EPISODES_FILE,
            existing.records.len(),
            if has_checkpoint {
                " and episodes in flight"
            } else {
                ""
            }
        );
    }
    if args.resume && prev.is_none() && (!existing.records.is_empty() || has_checkpoint) {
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
    let offline: HashMap<&'static str, Vec<u64>> = stats
        .iter()
        .map(|(g, (_, s, _))| (*g, s.n.clone()))
        .collect();
    let mut specs = HashMap::new();
    for g in &games {
        for &k in &strategies {
            let spec = spec_for(k, g, &params, &stats);
            spec.build(g, engine.return_grid()).with_context(|| {
                format!(
                    "strategy {k} for {} (weights {weights_name}{}) cannot be set up",
                    g.name,
                    stats
                        .get(g.name)
                        .filter(|_| k.needs_stats())
                        .map(|(p, _, _)| format!(", statistics {}", p.display()))
                        .unwrap_or_default()
                )
            })?;
            specs.insert((g.name, k), spec);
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
            .map(|(g, (p, s, sha))| {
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
                        sha256: sha.clone(),
                    },
                )
            })
            .collect(),
    };
    if let (true, Some(p)) = (args.resume, &prev) {
        let diffs = run_settings.differences(&p.settings);
        if !diffs.is_empty() {
            bail!(
                "--resume: {} was run with other settings ({}); resume with the same flags and \
                 files, or choose another --out",
                out.display(),
                diffs.join("; ")
            );
        }
        run_settings.absorb_stats(&p.settings);
    }

    // Back to the last checkpoint: a consistent cut of episodes.jsonl, the
    // trace and the episodes in flight.
    let checkpoint = if args.resume {
        Checkpoint::read(&out)?
    } else {
        None
    };
    if let Some(cp) = &checkpoint {
        if cp.episodes_len > existing.complete_len {
            bail!(
                "--resume: {} is shorter ({} bytes) than when its in-flight checkpoint was \
                 written ({} bytes): the folder was changed by hand; delete {} to play those \
                 episodes from their start",
                log_path.display(),
                existing.complete_len,
                cp.episodes_len,
                out.join(inflight::INFLIGHT_DIR).display()
            );
        }
        if let (Some(t), Some(len)) = (&args.trace, cp.trace_len) {
            let cur = std::fs::metadata(t).map_or(0, |m| m.len());
            if cur < len {
                bail!(
                    "--trace {}: the trace is shorter ({cur} bytes) than at the last snapshot \
                     ({len} bytes); resume with the run's own trace file",
                    t.display()
                );
            }
            if cur > len {
                episodes::truncate_to(t, len)?;
            }
        }
        let total = existing.complete_len + existing.partial_tail;
        if total > cp.episodes_len {
            episodes::truncate_to(&log_path, cp.episodes_len)?;
            let before = existing.records.len();
            existing = episodes::read_log(&log_path)?;
            eprintln!(
                "mtro-run: back to the last snapshot: {} episodes that ended after it are played \
                 again from it (same seeds, same outcome)",
                before - existing.records.len()
            );
        }
    } else if args.resume && existing.partial_tail > 0 {
        episodes::truncate_to(&log_path, existing.complete_len)?;
        eprintln!(
            "mtro-run: cut a partial last line ({} bytes) off {} (an interrupted write)",
            existing.partial_tail,
            log_path.display()
        );
    }

    let all = work::work_items(&games, &strategies, args.episodes);
    let mine = shard.slice(&all);
    let run_file = RunFile {
        format: RUN_FORMAT.into(),
        settings: run_settings.clone(),
        work: Some(WorkList {
            games: games.iter().map(|g| g.name.to_string()).collect(),
            strategies: strategies.iter().map(|k| k.name().to_string()).collect(),
            episodes: args.episodes,
            shard: shard.to_string(),
        }),
        invocation: serde_json::json!({
            "command": "run",
            "argv": std::env::args().collect::<Vec<_>>(),
            "batch": args.batch,
            "threads": threads,
        }),
    };
    write_atomic(
        &out.join(RUN_FILE),
        serde_json::to_string_pretty(&run_file)?.as_bytes(),
    )?;

    // The work of this invocation: what is not done, the saved episodes first.
    let key = |w: &WorkItem| -> ItemKey {
        (
            w.game.name.to_string(),
            w.strategy.name().to_string(),
            w.episode,
        )
    };
    let done: HashSet<ItemKey> = existing.records.iter().map(EpisodeRecord::key).collect();
    let todo: Vec<WorkItem> = mine
        .iter()
        .filter(|w| !done.contains(&key(w)))
        .copied()
        .collect();
    let snapshot_every = args.snapshot_every;
    let mut resumed = Vec::new();
    let mut resumed_keys = HashSet::new();
    if let Some(cp) = checkpoint {
        let todo_keys: HashSet<ItemKey> = todo.iter().map(key).collect();
        let mut dropped = 0;
        for (kind, mut snap) in cp.episodes {
            let k = (
                snap.game.name.to_string(),
                kind.name().to_string(),
                snap.episode_index,
            );
            match strategies.iter().position(|&s| s == kind) {
                Some(tag) if todo_keys.contains(&k) && snapshot_every > 0 => {
                    snap.tag = tag as u32;
                    resumed_keys.insert(k);
                    resumed.push(snap);
                }
                _ => dropped += 1,
            }
        }
        if dropped > 0 {
            eprintln!(
                "mtro-run: {dropped} saved episodes are not continued (not in this invocation's \
                 work, or snapshots are off): they play from their start if they are"
            );
        }
    }
    let fresh: Vec<WorkItem> = todo
        .iter()
        .filter(|w| !resumed_keys.contains(&key(w)))
        .copied()
        .collect();
    if args.resume {
        eprintln!(
            "mtro-run: resuming {}: {} of this invocation's {} episodes already done, {} to \
             play{}",
            out.display(),
            mine.len() - todo.len(),
            mine.len(),
            todo.len(),
            if resumed.is_empty() {
                String::new()
            } else {
                format!(" ({} continued from their saved step)", resumed.len())
            }
        );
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
    Ok(Plan {
        out,
        _lock: lock,
        engine,
        settings: run_settings,
        strategies,
        specs,
        fresh,
        resumed,
        threads,
        snapshot_every,
        offline,
    })
}

/// What `mtro-run` watches of every step ([`StepHook`] of its
/// [`EvalAgent`]): the progress display, the first fallback of each game
/// and strategy, the target returns to plot, the rewards of recorded
/// episodes (for the GIF's score band). Fallback steps themselves are
/// counted by the agent.
struct RunHook {
    strategies: Vec<StrategyKind>,
    progress: Progress,
    target_episode: HashMap<(&'static str, u32), u64>,
    targets: BTreeMap<(&'static str, u32), TargetTrace>,
    fallback_logged: HashSet<(&'static str, u32)>,
    /// BARP's (alpha, kl) of each live episode once set.
    barp: HashMap<(&'static str, u32, u64), (f64, f64)>,
}

impl StepHook for RunHook {
    fn decided(&mut self, v: &StepView<'_>, d: &Decision) {
        self.progress.add_steps(1);
        let key = (v.game.name, v.tag);
        if d.target.fallback && self.fallback_logged.insert(key) {
            log(
                self.progress.bar.as_ref(),
                &format!(
                    "[{} / {}] the strategy fell back to mgdt (its target distribution had no \
                     finite entry: e.g. no expert episode reaches a return the model supports); \
                     each such step is marked in the trace and counted in episodes.jsonl \
                     (fallback_steps)",
                    v.game.name, self.strategies[v.tag as usize]
                ),
            );
        }
        if let (Some(a), Some(k)) = (d.target.alpha, d.target.kl) {
            self.barp
                .insert((v.game.name, v.tag, v.episode_index), (a, k));
        }
        if let Some(t) = self.targets.get_mut(&key) {
            t.push(v.episode_index, v.step, &d.target, d.target_return);
        }
    }
}

/// Plays the plan's work: one [`rollout::run_episodes`] call over every
/// saved and fresh episode of the invocation, any game and strategy in one
/// batch. Episodes are appended to `episodes.jsonl` as they end; the
/// in-flight checkpoint is written at every snapshot.
pub fn play(args: &RunArgs, plan: &Plan, stop: Arc<AtomicBool>) -> Result<Played> {
    let out = &plan.out;
    let trace = match &args.trace {
        Some(p) => Some(open_trace(p, args.resume)?),
        None => None,
    };
    let mut log_file = EpisodeLog::open_append(&plan.log_path())?;
    // Recordings in the making; a resumed episode continues its own there.
    let scratch = out.join(".partial");
    if scratch.exists() && plan.resumed.is_empty() {
        std::fs::remove_dir_all(&scratch)
            .with_context(|| format!("cannot clear {}", scratch.display()))?;
    }
    if plan.snapshot_every == 0 {
        // A checkpoint this invocation will not renew would cut later episodes off.
        Checkpoint::remove(out)?;
    }
    let strategies = plan.strategies.clone();
    let tag = |k: StrategyKind| strategies.iter().position(|&s| s == k).unwrap_or(0) as u32;
    let jobs: Vec<EpisodeJob> = plan
        .fresh
        .iter()
        .map(|w| EpisodeJob {
            game: w.game,
            episode_index: w.episode,
            tag: tag(w.strategy),
        })
        .collect();
    let record = RecordConfig {
        dir: scratch.clone(),
        gif_episodes: (0..args.record.min(args.episodes)).collect(),
        png_episodes: (0..args.dump_frames.min(args.episodes)).collect(),
        score_band: true,
    };
    // A run killed between moving a finished episode's recording into place
    // and logging the episode replays it from its snapshot: move it back.
    for snap in &plan.resumed {
        let job = EpisodeJob {
            game: snap.game,
            episode_index: snap.episode_index,
            tag: snap.tag,
        };
        let name = strategies[snap.tag as usize].name();
        let idx = snap.episode_index;
        let (gif, png) = (record.gif_path(&job), record.png_dir(&job));
        let (gif_out, png_out) = (
            media::gif_path(out, snap.game.name, name, idx),
            media::frames_dir(out, snap.game.name, name, idx),
        );
        if record.gif_episodes.contains(&idx) && !gif.exists() && gif_out.exists() {
            media::move_into_place(&gif_out, &gif)?;
        }
        if record.png_episodes.contains(&idx) && !png.exists() && png_out.exists() {
            media::move_into_place(&png_out, &png)?;
        }
    }

    let specs = Arc::new(plan.specs.clone());
    let choice_strategies = strategies.clone();
    let choice: mtro_engine::StrategyChoice = Arc::new(move |info: &EpisodeStart| {
        choice_strategies
            .get(info.tag as usize)
            .and_then(|k| specs.get(&(info.game.name, *k)))
            .cloned()
            .ok_or_else(|| {
                mtro_engine::Error::Usage(format!(
                    "no strategy for {} with tag {}",
                    info.game.name, info.tag
                ))
            })
    });
    let mut agent = EvalAgent::with_choice(plan.engine.clone(), choice, args.sampling(), args.seed);
    if let Some(t) = &trace {
        let t = t.clone();
        agent = agent.with_trace(Box::new(move |r| {
            let mut w = t
                .lock()
                .map_err(|_| std::io::Error::other("trace writer poisoned"))?;
            serde_json::to_writer(&mut *w, r).map_err(std::io::Error::other)?;
            w.write_all(b"\n")
        }));
    }
    let total = (plan.fresh.len() + plan.resumed.len()) as u64;
    let games: BTreeSet<&str> = plan.specs.keys().map(|(g, _)| *g).collect();
    let label = if games.len() == 1 && strategies.len() == 1 {
        format!("{} / {}", games.first().unwrap_or(&""), strategies[0])
    } else {
        format!("{} games x {} strategies", games.len(), strategies.len())
    };
    let mut hook = RunHook {
        strategies: strategies.clone(),
        progress: Progress::new(label, total, std::io::stderr().is_terminal()),
        target_episode: HashMap::new(),
        targets: BTreeMap::new(),
        fallback_logged: HashSet::new(),
        barp: HashMap::new(),
    };
    if args.plot {
        for j in &jobs {
            let key = (j.game.name, j.tag);
            if hook.target_episode.contains_key(&key) {
                continue;
            }
            hook.target_episode.insert(key, j.episode_index);
            hook.targets.insert(
                key,
                TargetTrace {
                    game: j.game.name.into(),
                    strategy: strategies[j.tag as usize].name().into(),
                    episode: j.episode_index,
                    return_min: plan.engine.return_grid().return_min,
                    barp_steps: plan.settings.strategy_params.barp_steps,
                    offline: plan.offline.get(j.game.name).cloned(),
                    ..TargetTrace::default()
                },
            );
        }
    }
    let mut agent = agent.with_hook(hook);
    let cfg = RunConfig {
        env: EnvConfig {
            sticky_actions: args.sticky_actions,
            max_steps: args.max_steps,
            jpeg: !args.no_jpeg,
            rom_dir: args.rom_dir.clone(),
            ..EnvConfig::default()
        },
        jobs,
        batch: args.batch,
        threads: plan.threads,
        run_seed: args.seed,
        window: plan.engine.config().window,
        record: record.clone(),
        snapshot_every: plan.snapshot_every,
        resume: plan.resumed.clone(),
        stop: Some(stop),
    };
    let trace_path = args.trace.clone();
    let result = rollout::run_episodes(&cfg, &mut agent, |event, agent| {
        match event {
            RunEvent::Finished(res) => {
                let kind = strategies[res.tag as usize];
                let job = EpisodeJob {
                    game: rollout::games::lookup(res.game)?,
                    episode_index: res.episode_index,
                    tag: res.tag,
                };
                // Media first: once an episode's line exists, so do its files.
                if record.png_episodes.contains(&res.episode_index) {
                    media::move_into_place(
                        &record.png_dir(&job),
                        &media::frames_dir(out, res.game, kind.name(), res.episode_index),
                    )?;
                }
                if record.gif_episodes.contains(&res.episode_index) {
                    media::move_into_place(
                        &record.gif_path(&job),
                        &media::gif_path(out, res.game, kind.name(), res.episode_index),
                    )?;
                }
                let barp = agent
                    .hook_mut()
                    .barp
                    .remove(&(res.game, res.tag, res.episode_index));
                let rec = record_of(res, kind, agent.episode_fallback_steps(res.slot), barp);
                log_file.append(&rec)?;
                agent.hook_mut().progress.episode_done(&rec);
            }
            RunEvent::Snapshot(snaps) => {
                let trace_len = match (&trace, &trace_path) {
                    (Some(t), Some(p)) => {
                        let mut w = t
                            .lock()
                            .map_err(|_| anyhow::anyhow!("trace writer poisoned"))?;
                        w.flush()
                            .with_context(|| format!("--trace {}: cannot write", p.display()))?;
                        Some(w.get_ref().metadata()?.len())
                    }
                    _ => None,
                };
                Checkpoint {
                    episodes_len: log_file.len(),
                    trace_len,
                    episodes: snaps
                        .iter()
                        .map(|s| (strategies[s.tag as usize], s.clone()))
                        .collect(),
                }
                .write(out)?;
            }
        }
        Ok(())
    });
    let hook = agent.hook_mut();
    hook.progress.finish();
    let targets: Vec<TargetTrace> = std::mem::take(&mut hook.targets)
        .into_values()
        .filter(|t| !t.per_step.is_empty())
        .collect();
    if agent.fallback_steps() > 0 {
        eprintln!(
            "mtro-run: the strategies fell back to mgdt at {} steps in total",
            agent.fallback_steps()
        );
    }
    if let (Some(t), Some(p)) = (&trace, &args.trace) {
        let mut w = t
            .lock()
            .map_err(|_| anyhow::anyhow!("trace writer poisoned"))?;
        w.flush()
            .with_context(|| format!("--trace {}: cannot write", p.display()))?;
    }
    let outcome = match result {
        Ok(_) => {
            Checkpoint::remove(out)?;
            // Kept otherwise: the saved episodes' recordings continue from it.
            if scratch.exists() {
                let _ = std::fs::remove_dir_all(&scratch);
            }
            Outcome::Completed
        }
        Err(RunError::Interrupted) => Outcome::Interrupted,
        Err(e) => return Err(anyhow::Error::new(e).context("the run failed")),
    };
    Ok(Played { outcome, targets })
}

/// The `episodes.jsonl` line of a finished episode.
fn record_of(
    res: &EpisodeResult,
    kind: StrategyKind,
    fallback_steps: u64,
    barp: Option<(f64, f64)>,
) -> EpisodeRecord {
    EpisodeRecord {
        game: res.game.to_string(),
        strategy: kind.name().to_string(),
        episode: res.episode_index,
        seed: res.seed,
        score: res.score,
        steps: res.steps,
        frames: res.frames,
        lives_lost: res.lives_lost,
        capped: res.capped,
        fallback_steps,
        wall_time_s: res.wall_time.as_secs_f64(),
        alpha: barp.map(|b| b.0),
        kl: barp.map(|b| b.1),
    }
}

/// The summary of every episode in the folder, the plots, the closing
/// messages.
pub fn finish(args: &RunArgs, plan: &Plan, played: &Played) -> Result<()> {
    let out = &plan.out;
    let log_path = plan.log_path();
    let all_records = episodes::read_log(&log_path)?.records;
    let s = summary::build(&all_records, &plan.settings, &args.summary.options());
    write_summary(out, &s)?;
    if args.plot {
        for p in charts::save_charts(&out.join("plots"), &all_records, &s, &played.targets)? {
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
    if plan.settings.random_weights() {
        eprintln!("mtro-run: WARNING: {}", summary::RANDOM_WEIGHTS_WARNING);
    }
    if played.outcome == Outcome::Interrupted {
        eprintln!(
            "mtro-run: interrupted: the episodes finished so far are in {} (every line \
             complete); {}; continue with the same command plus --resume (--out {})",
            log_path.display(),
            if plan.snapshot_every > 0 {
                format!(
                    "the episodes in flight were saved to {} and continue from their step",
                    inflight::path(out).display()
                )
            } else {
                "episodes that were in flight are lost and will be played again".to_string()
            },
            out.display()
        );
    }
    Ok(())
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
    let probe = out.join(temp_name("probe"));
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
                header_sha256: None,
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
    let header_sha256 = Some(weights_header_sha256(&path)?);
    Ok((
        engine,
        WeightsId {
            kind: "file".into(),
            file: path.file_name().map(|f| f.to_string_lossy().into_owned()),
            bytes,
            random_size: None,
            random_seed: None,
            header_sha256,
            config: w.config().clone(),
        },
    ))
}

/// Each game's statistics: the file, its contents, its SHA-256.
type StatsMap = BTreeMap<&'static str, (PathBuf, Arc<OfflineStats>, String)>;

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
) -> Result<StatsMap> {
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
        let bytes = std::fs::read(&p).with_context(|| format!("--stats {}", p.display()))?;
        out.insert(g.name, (p, Arc::new(s), sha256_hex(&bytes)));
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
    stats: &StatsMap,
) -> StrategySpec {
    StrategySpec::Builtin {
        kind,
        params: params.clone(),
        stats: kind
            .needs_stats()
            .then(|| stats.get(game.name).map(|(_, s, _)| s.clone()))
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
/// were run with the same settings (statistics and weights by SHA-256 too)
/// and that every work item of their `run.json` work lists is present
/// (listing what is missing; `--allow-partial` merges anyway), and writes
/// OUT/episodes.jsonl (merged, sorted), OUT/run.json and the summary.
pub fn report(r: &ReportArgs) -> Result<()> {
    let (dirs, out) = (&r.dirs, &r.out);
    let mut sources = Vec::new();
    let mut merged_settings: Option<(PathBuf, RunSettings)> = None;
    let mut expected: BTreeMap<ItemKey, String> = BTreeMap::new();
    let mut no_work_list = Vec::new();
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
        match &rf.work {
            Some(w) => {
                let shard: Shard = w.shard.parse().unwrap_or_default();
                let games = w
                    .games
                    .iter()
                    .map(|g| rollout::games::lookup(g))
                    .collect::<std::result::Result<Vec<_>, _>>()
                    .with_context(|| format!("{}: its {RUN_FILE} names", d.display()))?;
                let strategies = work::parse_strategies(&w.strategies.join(","))
                    .with_context(|| format!("{}: its {RUN_FILE} names", d.display()))?;
                let all = work::work_items(&games, &strategies, w.episodes);
                for (k, item) in all.iter().enumerate() {
                    expected
                        .entry((
                            item.game.name.to_string(),
                            item.strategy.name().to_string(),
                            item.episode,
                        ))
                        .or_insert_with(|| format!("shard {}/{}", k % shard.count, shard.count));
                }
            }
            None => no_work_list.push(d.display().to_string()),
        }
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
    let present: HashSet<ItemKey> = records.iter().map(EpisodeRecord::key).collect();
    let missing: Vec<(&ItemKey, &String)> = expected
        .iter()
        .filter(|(k, _)| !present.contains(*k))
        .collect();
    if !missing.is_empty() || !no_work_list.is_empty() {
        let mut by_shard: BTreeMap<&String, usize> = BTreeMap::new();
        for (_, s) in &missing {
            *by_shard.entry(*s).or_default() += 1;
        }
        let list: Vec<String> = missing
            .iter()
            .take(20)
            .map(|((g, s, e), sh)| format!("{g} / {s} / episode {e} ({sh})"))
            .collect();
        let msg = format!(
            "{} of the {} work items in the inputs' {RUN_FILE} are missing{}{}{}{}",
            missing.len(),
            expected.len(),
            if missing.is_empty() { "" } else { ": " },
            list.join(", "),
            if missing.len() > list.len() {
                format!(" and {} more", missing.len() - list.len())
            } else {
                String::new()
            },
            if by_shard.is_empty() {
                String::new()
            } else {
                format!(
                    " (by shard: {})",
                    by_shard
                        .iter()
                        .map(|(s, n)| format!("{s}: {n}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            }
        ) + &if no_work_list.is_empty() {
            String::new()
        } else {
            format!(
                "; {} has no work list (written by an older mtro-run), so its completeness is \
                 unknown",
                no_work_list.join(", ")
            )
        };
        if !r.allow_partial {
            bail!(
                "report: {msg}; run the missing shards (or resume them), or pass --allow-partial \
                 to merge what is there"
            );
        }
        eprintln!("mtro-run report: WARNING (--allow-partial): {msg}");
    }

    std::fs::create_dir_all(out)
        .with_context(|| format!("report --out {}: cannot create the folder", out.display()))?;
    let _lock = FolderLock::acquire(out, &format!("report --out {}", out.display()))?;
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
    (|| -> Result<()> {
        let mut lines = Vec::new();
        for r in &records {
            serde_json::to_writer(&mut lines, r)?;
            lines.push(b'\n');
        }
        write_atomic(&out.join(EPISODES_FILE), &lines)?;
        let rf = RunFile {
            format: RUN_FORMAT.into(),
            settings: settings.clone(),
            work: None,
            invocation: serde_json::json!({
                "command": "report",
                "inputs": dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>(),
                "missing": missing.len(),
            }),
        };
        write_atomic(
            &out.join(RUN_FILE),
            serde_json::to_string_pretty(&rf)?.as_bytes(),
        )?;
        let s = summary::build(&records, &settings, &r.summary.options());
        write_summary(out, &s)?;
        if r.plot {
            for p in charts::save_charts(&out.join("plots"), &records, &s, &[])? {
                eprintln!("mtro-run report: wrote {}", p.display());
            }
        }
        print!("{}", s.to_markdown());
        Ok(())
    })()
    .map_err(runtime)?;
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
