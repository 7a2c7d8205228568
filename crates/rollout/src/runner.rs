//! The batched episode loop: every live episode shows its window to the agent
//! in one [`Agent::act`] call (one model call for the whole batch), then the
//! environments step in parallel worker threads. When an episode ends, its
//! slot takes the next pending episode, whatever its game (a batch mixes
//! games and the caller's tags freely); each finished episode is reported as
//! it ends.
//!
//! With [`RunConfig::snapshot_every`], every live episode is saved
//! ([`EpisodeSnapshot`]) every that many batched steps and when
//! [`RunConfig::stop`] is raised, and [`RunConfig::resume`] continues saved
//! episodes exactly where they were.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{episode_seed, AtariEnv, EnvConfig, EnvState};
use crate::error::RolloutError;
use crate::games::{Game, NUM_FULL_ACTIONS};
use crate::record::{GifRecorder, PngDumper, RecordConfig};
use crate::snapshot::EpisodeSnapshot;
use crate::window::Window;

/// What the agent learns when a slot starts (or resumes) an episode.
#[derive(Clone, Debug)]
pub struct EpisodeStart {
    /// Batch slot the episode plays in.
    pub slot: usize,
    /// Episode index within the run.
    pub episode_index: u64,
    /// Emulator seed ([`episode_seed`] of the run seed and the index).
    pub seed: u32,
    /// The game.
    pub game: &'static Game,
    /// The job's tag ([`EpisodeJob::tag`]).
    pub tag: u32,
}

/// One live episode as the agent sees it before choosing an action.
#[derive(Clone, Copy, Debug)]
pub struct StepView<'a> {
    /// Batch slot.
    pub slot: usize,
    /// Episode index within the run.
    pub episode_index: u64,
    /// Agent step about to be taken, from 1.
    pub step: u64,
    /// The episode's window (the newest frame is the current observation).
    pub window: &'a Window,
    /// The game.
    pub game: &'static Game,
    /// The job's tag ([`EpisodeJob::tag`]).
    pub tag: u32,
}

/// An agent playing a batch of episodes.
pub trait Agent {
    /// The agent's error type, propagated as [`RunError::Agent`].
    type Error: std::error::Error + Send + Sync + 'static;

    /// A new episode starts in `slot` (forget the slot's previous episode).
    fn begin_episode(&mut self, slot: usize, info: &EpisodeStart) -> Result<(), Self::Error>;

    /// Chooses one full-set action (0..18) per view, into `actions_out`
    /// (same length and order as `batch`).
    fn act(&mut self, batch: &[StepView<'_>], actions_out: &mut [u8]) -> Result<(), Self::Error>;

    /// The step of `slot` gave `reward`; `done` when its episode ended.
    fn after_step(&mut self, _slot: usize, _reward: f32, _done: bool) {}

    /// The agent's state of the episode in `slot`, between two steps, as
    /// bytes for [`Agent::resume_episode`]; `None` (the default): this
    /// agent cannot save episodes, and a run with snapshots fails.
    fn save_episode(&mut self, _slot: usize) -> Result<Option<Vec<u8>>, Self::Error> {
        Ok(None)
    }

    /// Continues a saved episode in `slot` (instead of
    /// [`Agent::begin_episode`]) from the bytes [`Agent::save_episode`]
    /// returned; `false` (the default): this agent cannot.
    fn resume_episode(
        &mut self,
        _slot: usize,
        _info: &EpisodeStart,
        _state: &[u8],
    ) -> Result<bool, Self::Error> {
        Ok(false)
    }
}

/// One finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeResult {
    /// Canonical game name.
    pub game: &'static str,
    /// Episode index within the run.
    pub episode_index: u64,
    /// The job's tag ([`EpisodeJob::tag`]).
    pub tag: u32,
    /// The batch slot it played in (its agent state is still there while
    /// the result is reported).
    pub slot: usize,
    /// Emulator seed.
    pub seed: u32,
    /// Raw (unclipped) score: sum of rewards.
    pub score: f64,
    /// Agent steps.
    pub steps: u64,
    /// Emulator frames.
    pub frames: u64,
    /// Lives lost during the episode.
    pub lives_lost: u32,
    /// The step cap ended the episode (not a game over).
    pub capped: bool,
    /// Wall time from reset to the last step (over all resumed parts).
    pub wall_time: Duration,
}

/// One episode to play.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeJob {
    /// The game.
    pub game: &'static Game,
    /// Episode index (selects the seed and the recordings).
    pub episode_index: u64,
    /// The caller's label, passed through to the agent and the result
    /// (`mtro-run`: which strategy plays); 0 when unused.
    pub tag: u32,
}

impl EpisodeJob {
    /// Episode `episode_index` of `game`, tag 0.
    pub fn new(game: &'static Game, episode_index: u64) -> EpisodeJob {
        EpisodeJob {
            game,
            episode_index,
            tag: 0,
        }
    }
}

/// Settings of a run.
#[derive(Clone, Debug)]
pub struct RunConfig {
    /// Environment settings shared by all episodes.
    pub env: EnvConfig,
    /// Episodes to play from their start, in this order (after the resumed ones).
    pub jobs: Vec<EpisodeJob>,
    /// Episodes played at once (the agent's batch size).
    pub batch: usize,
    /// Worker threads stepping environments.
    pub threads: usize,
    /// Run seed; episode seeds derive from it and the episode index.
    pub run_seed: u64,
    /// Window length T (4 for the released model).
    pub window: usize,
    /// Recordings.
    pub record: RecordConfig,
    /// Save every live episode every this many batched steps, and when
    /// `stop` is raised ([`RunEvent::Snapshot`]); 0: never. Needs an agent
    /// that saves episodes. Recordings continue too: a resumed episode's
    /// GIF and frames are those of the uninterrupted episode.
    pub snapshot_every: u64,
    /// Saved episodes to continue, started before `jobs`.
    pub resume: Vec<EpisodeSnapshot>,
    /// Raised from outside (a signal handler): the run stops before its
    /// next batched step with [`RunError::Interrupted`].
    pub stop: Option<Arc<AtomicBool>>,
}

impl RunConfig {
    /// `episodes` episodes (indices 0..episodes) of one game, batch 1, one
    /// thread, window 4, no recording, no snapshots.
    pub fn new(game: &'static Game, episodes: u64, env: EnvConfig) -> RunConfig {
        RunConfig {
            env,
            jobs: (0..episodes).map(|i| EpisodeJob::new(game, i)).collect(),
            batch: 1,
            threads: 1,
            run_seed: 0,
            window: 4,
            record: RecordConfig::default(),
            snapshot_every: 0,
            resume: Vec::new(),
            stop: None,
        }
    }
}

/// What [`run_episodes`] reports as it runs.
#[derive(Debug)]
pub enum RunEvent<'a> {
    /// An episode ended.
    Finished(&'a EpisodeResult),
    /// Every live episode, saved between two steps (slot order).
    Snapshot(&'a [EpisodeSnapshot]),
}

/// Why a run stopped.
#[derive(Debug, thiserror::Error)]
pub enum RunError<E: std::error::Error + Send + Sync + 'static> {
    /// The environment, ROM lookup or recording failed.
    #[error(transparent)]
    Env(#[from] RolloutError),
    /// The agent failed.
    #[error("agent failed: {0}")]
    Agent(#[source] E),
    /// The event callback asked to stop.
    #[error("episode callback failed: {0}")]
    Callback(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// [`RunConfig::stop`] was raised.
    #[error("interrupted")]
    Interrupted,
}

enum Cmd {
    Start {
        slot: usize,
        job: EpisodeJob,
        seed: u32,
    },
    Restore {
        slot: usize,
        snap: Box<EpisodeSnapshot>,
    },
    Step {
        slot: usize,
        action: u8,
    },
    Save {
        slot: usize,
    },
}

enum Reply {
    Started {
        slot: usize,
        frame: Vec<u8>,
    },
    Stepped {
        slot: usize,
        reward: f32,
        frame: Vec<u8>,
        done: Option<EpisodeResult>,
    },
    Saved {
        slot: usize,
        env: EnvState,
        gif_bytes: Option<u64>,
        score: f64,
        elapsed: Duration,
    },
    Failed(RolloutError),
}

impl Reply {
    fn slot(&self) -> usize {
        match self {
            Reply::Started { slot, .. }
            | Reply::Stepped { slot, .. }
            | Reply::Saved { slot, .. } => *slot,
            Reply::Failed(_) => usize::MAX,
        }
    }
}

struct Live {
    job: EpisodeJob,
    seed: u32,
    window: Window,
    step: u64,
}

struct WorkerSlot {
    env: AtariEnv,
    job: EpisodeJob,
    slot: usize,
    seed: u32,
    score: f64,
    /// Wall time of the episode's earlier (resumed) parts.
    before: Duration,
    started: Instant,
    gif: Option<GifRecorder>,
    png: Option<PngDumper>,
    rgb: Vec<u8>,
}

fn worker(cfg: &RunConfig, rx: mpsc::Receiver<Cmd>, tx: mpsc::Sender<Reply>) {
    let mut slots: Vec<Option<WorkerSlot>> = Vec::new();
    for cmd in rx {
        let reply = match cmd {
            Cmd::Start { slot, job, seed } => start(cfg, &mut slots, slot, job, seed),
            Cmd::Restore { slot, snap } => restore(cfg, &mut slots, slot, &snap),
            Cmd::Step { slot, action } => step(&mut slots, slot, action),
            Cmd::Save { slot } => save(&mut slots, slot),
        };
        let failed = matches!(reply, Reply::Failed(_));
        if tx.send(reply).is_err() || failed {
            return;
        }
    }
}

/// The slot's environment for `job`: its current one when the game stays the same.
fn slot_env(
    cfg: &RunConfig,
    slots: &mut Vec<Option<WorkerSlot>>,
    slot: usize,
    job: &EpisodeJob,
) -> Result<AtariEnv, RolloutError> {
    if slots.len() <= slot {
        slots.resize_with(slot + 1, || None);
    }
    match slots[slot].take() {
        Some(ws) if ws.job.game.name == job.game.name => Ok(ws.env),
        _ => AtariEnv::new(job.game, &cfg.env),
    }
}

fn start(
    cfg: &RunConfig,
    slots: &mut Vec<Option<WorkerSlot>>,
    slot: usize,
    job: EpisodeJob,
    seed: u32,
) -> Reply {
    let res = (|| -> Result<Vec<u8>, RolloutError> {
        let env = slot_env(cfg, slots, slot, &job)?;
        let mut ws = WorkerSlot {
            env,
            job,
            slot,
            seed,
            score: 0.0,
            before: Duration::ZERO,
            started: Instant::now(),
            gif: None,
            png: None,
            rgb: Vec::new(),
        };
        let frame = ws.env.reset(seed)?;
        if cfg.record.gif_episodes.contains(&job.episode_index) {
            let (w, h) = (ws.env.ale().width(), ws.env.ale().height());
            ws.rgb = vec![0; w * h * 3];
            let mut gif = GifRecorder::create(
                &cfg.record.gif_path(&job),
                w,
                h,
                cfg.env.frame_skip,
                cfg.record.score_band,
            )?;
            ws.env.ale().screen_rgb(&mut ws.rgb)?;
            gif.push_rgb(&ws.rgb, 0.0, 0)?;
            ws.gif = Some(gif);
        }
        if cfg.record.png_episodes.contains(&job.episode_index) {
            let mut png = PngDumper::create(&cfg.record.png_dir(&job))?;
            png.push(&frame)?;
            ws.png = Some(png);
        }
        slots[slot] = Some(ws);
        Ok(frame)
    })();
    match res {
        Ok(frame) => Reply::Started { slot, frame },
        Err(e) => Reply::Failed(e),
    }
}

fn restore(
    cfg: &RunConfig,
    slots: &mut Vec<Option<WorkerSlot>>,
    slot: usize,
    snap: &EpisodeSnapshot,
) -> Reply {
    let res = (|| -> Result<(), RolloutError> {
        let job = EpisodeJob {
            game: snap.game,
            episode_index: snap.episode_index,
            tag: snap.tag,
        };
        let mut env = slot_env(cfg, slots, slot, &job)?;
        env.restore_state(snap.seed, &snap.env)?;
        let (w, h) = (env.ale().width(), env.ale().height());
        let (gif, rgb) = if cfg.record.gif_episodes.contains(&job.episode_index) {
            let path = cfg.record.gif_path(&job);
            let bytes = snap.gif_bytes.ok_or_else(|| RolloutError::Record {
                path: path.clone(),
                reason: "cannot continue the recording: the episode was saved without one".into(),
            })?;
            let gif = GifRecorder::resume(
                &path,
                bytes,
                w,
                h,
                cfg.env.frame_skip,
                cfg.record.score_band,
            )?;
            (Some(gif), vec![0; w * h * 3])
        } else {
            (None, Vec::new())
        };
        let png = if cfg.record.png_episodes.contains(&job.episode_index) {
            // Frames 0..step-1 were written before the snapshot.
            Some(PngDumper::resume(&cfg.record.png_dir(&job), snap.step)?)
        } else {
            None
        };
        slots[slot] = Some(WorkerSlot {
            env,
            job,
            slot,
            seed: snap.seed,
            score: snap.score,
            before: snap.elapsed,
            started: Instant::now(),
            gif,
            png,
            rgb,
        });
        Ok(())
    })();
    match res {
        Ok(()) => Reply::Started {
            slot,
            frame: Vec::new(),
        },
        Err(e) => Reply::Failed(e),
    }
}

fn save(slots: &mut [Option<WorkerSlot>], slot: usize) -> Reply {
    let Some(Some(ws)) = slots.get_mut(slot) else {
        return Reply::Failed(RolloutError::Worker(format!("slot {slot} has no episode")));
    };
    let res = (|| -> Result<Reply, RolloutError> {
        Ok(Reply::Saved {
            slot,
            env: ws.env.save_state()?,
            gif_bytes: ws.gif.as_mut().map(GifRecorder::save).transpose()?,
            score: ws.score,
            elapsed: ws.before + ws.started.elapsed(),
        })
    })();
    res.unwrap_or_else(Reply::Failed)
}

fn step(slots: &mut [Option<WorkerSlot>], slot: usize, action: u8) -> Reply {
    let Some(Some(ws)) = slots.get_mut(slot) else {
        return Reply::Failed(RolloutError::Worker(format!("slot {slot} has no episode")));
    };
    let res = (|| -> Result<Reply, RolloutError> {
        let out = ws.env.step(action)?;
        ws.score += out.reward as f64;
        if let Some(gif) = ws.gif.as_mut() {
            ws.env.ale().screen_rgb(&mut ws.rgb)?;
            gif.push_rgb(&ws.rgb, ws.score, ws.env.steps())?;
        }
        if let Some(png) = ws.png.as_mut() {
            png.push(&out.frame)?;
        }
        let done = out.done().then(|| EpisodeResult {
            game: ws.job.game.name,
            episode_index: ws.job.episode_index,
            tag: ws.job.tag,
            slot: ws.slot,
            seed: ws.seed,
            score: ws.score,
            steps: ws.env.steps(),
            frames: ws.env.frames(),
            lives_lost: ws.env.lives_lost(),
            capped: out.capped,
            wall_time: ws.before + ws.started.elapsed(),
        });
        if done.is_some() {
            // Finish the GIF file now rather than when the slot is reused.
            ws.gif = None;
            ws.png = None;
        }
        Ok(Reply::Stepped {
            slot,
            reward: out.reward,
            frame: out.frame,
            done,
        })
    })();
    res.unwrap_or_else(Reply::Failed)
}

/// An episode waiting for a slot.
enum Next {
    Fresh(EpisodeJob),
    Resume(Box<EpisodeSnapshot>),
}

/// Plays every job of `cfg` with `agent` (first the saved episodes of
/// `cfg.resume`, then `cfg.jobs` from their start), calling `on_event` as
/// each episode ends and at each snapshot, and returns all results in the
/// order they finished. The callback gets the agent too (the finished
/// episode's state is still in its slot).
///
/// ```no_run
/// use rollout::{games, run_episodes, EnvConfig, RandomAgent, RunConfig, RunEvent};
/// let game = games::lookup("Breakout").unwrap();
/// let mut cfg = RunConfig::new(game, 4, EnvConfig::default());
/// cfg.batch = 4;
/// cfg.threads = 2;
/// let mut agent = RandomAgent::new(0);
/// let results = run_episodes(&cfg, &mut agent, |e, _| {
///     if let RunEvent::Finished(r) = e {
///         println!("{} ep {}: {}", r.game, r.episode_index, r.score);
///     }
///     Ok(())
/// })
/// .unwrap();
/// assert_eq!(results.len(), 4);
/// ```
pub fn run_episodes<A, F>(
    cfg: &RunConfig,
    agent: &mut A,
    mut on_event: F,
) -> Result<Vec<EpisodeResult>, RunError<A::Error>>
where
    A: Agent,
    F: FnMut(RunEvent<'_>, &mut A) -> Result<(), Box<dyn std::error::Error + Send + Sync>>,
{
    cfg.env.validate()?;
    if cfg.batch == 0 || cfg.threads == 0 {
        return Err(RolloutError::InvalidInput(format!(
            "run: expected batch >= 1 and threads >= 1, found batch {} and threads {}",
            cfg.batch, cfg.threads
        ))
        .into());
    }
    Window::new(cfg.window)?;
    let total = cfg.jobs.len() + cfg.resume.len();
    let slots_n = cfg.batch.min(total);
    if slots_n == 0 {
        return Ok(Vec::new());
    }
    let threads = cfg.threads.min(slots_n);
    let stopped = || cfg.stop.as_ref().is_some_and(|s| s.load(Ordering::SeqCst));

    std::thread::scope(|scope| {
        let (reply_tx, reply_rx) = mpsc::channel::<Reply>();
        let mut cmd_txs = Vec::with_capacity(threads);
        for _ in 0..threads {
            let (tx, rx) = mpsc::channel::<Cmd>();
            let rtx = reply_tx.clone();
            scope.spawn(move || worker(cfg, rx, rtx));
            cmd_txs.push(tx);
        }
        drop(reply_tx);
        let send = |cmd: Cmd, slot: usize| -> Result<(), RolloutError> {
            cmd_txs[slot % threads]
                .send(cmd)
                .map_err(|_| RolloutError::Worker("environment worker exited".into()))
        };
        let recv = || -> Result<Reply, RolloutError> {
            match reply_rx.recv() {
                Ok(Reply::Failed(e)) => Err(e),
                Ok(r) => Ok(r),
                Err(_) => Err(RolloutError::Worker("environment worker exited".into())),
            }
        };
        // `n` replies, in slot order so callbacks and the agent see a
        // deterministic sequence whatever the threads' timing.
        let recv_n = |n: usize| -> Result<Vec<Reply>, RolloutError> {
            let mut v = (0..n).map(|_| recv()).collect::<Result<Vec<_>, _>>()?;
            v.sort_by_key(Reply::slot);
            Ok(v)
        };

        let mut pending: VecDeque<Next> = cfg
            .resume
            .iter()
            .map(|s| Next::Resume(Box::new(s.clone())))
            .chain(cfg.jobs.iter().map(|&j| Next::Fresh(j)))
            .collect();
        let mut live: Vec<Option<Live>> = (0..slots_n).map(|_| None).collect();
        let mut results = Vec::with_capacity(total);

        // Starts (or resumes) the next pending episode in each of `free` slots.
        let start_slots = |free: &[usize],
                           live: &mut Vec<Option<Live>>,
                           pending: &mut VecDeque<Next>,
                           agent: &mut A|
         -> Result<(), RunError<A::Error>> {
            let mut started = Vec::new();
            for &slot in free {
                let Some(next) = pending.pop_front() else {
                    break;
                };
                let job = match &next {
                    Next::Fresh(job) => {
                        let seed = episode_seed(cfg.run_seed, job.episode_index);
                        send(
                            Cmd::Start {
                                slot,
                                job: *job,
                                seed,
                            },
                            slot,
                        )?;
                        *job
                    }
                    Next::Resume(s) => {
                        send(
                            Cmd::Restore {
                                slot,
                                snap: s.clone(),
                            },
                            slot,
                        )?;
                        EpisodeJob {
                            game: s.game,
                            episode_index: s.episode_index,
                            tag: s.tag,
                        }
                    }
                };
                started.push((slot, job, next));
            }
            for r in recv_n(started.len())? {
                let Reply::Started { slot, frame } = r else {
                    return Err(RolloutError::Worker("unexpected worker reply".into()).into());
                };
                let (_, job, next) = started
                    .iter()
                    .find(|(s, _, _)| *s == slot)
                    .ok_or_else(|| RolloutError::Worker("reply for an idle slot".into()))?;
                let (seed, window, step) = match next {
                    Next::Fresh(_) => {
                        let mut window = Window::new(cfg.window)?;
                        window.reset(&frame)?;
                        (episode_seed(cfg.run_seed, job.episode_index), window, 1)
                    }
                    Next::Resume(s) => (s.seed, s.window.clone(), s.step),
                };
                let info = EpisodeStart {
                    slot,
                    episode_index: job.episode_index,
                    seed,
                    game: job.game,
                    tag: job.tag,
                };
                match next {
                    Next::Fresh(_) => agent.begin_episode(slot, &info).map_err(RunError::Agent)?,
                    Next::Resume(s) => {
                        if !agent
                            .resume_episode(slot, &info, &s.agent)
                            .map_err(RunError::Agent)?
                        {
                            return Err(RolloutError::InvalidInput(
                                "run: the agent cannot resume saved episodes".into(),
                            )
                            .into());
                        }
                    }
                }
                live[slot] = Some(Live {
                    job: *job,
                    seed,
                    window,
                    step,
                });
            }
            Ok(())
        };

        // Saves every live episode and hands the snapshots to the callback.
        let snapshot = |live: &[Option<Live>],
                        agent: &mut A,
                        on_event: &mut F|
         -> Result<(), RunError<A::Error>> {
            let order: Vec<usize> = (0..slots_n).filter(|&s| live[s].is_some()).collect();
            if order.is_empty() {
                return Ok(());
            }
            for &slot in &order {
                send(Cmd::Save { slot }, slot)?;
            }
            let mut snaps = Vec::with_capacity(order.len());
            for r in recv_n(order.len())? {
                let Reply::Saved {
                    slot,
                    env,
                    gif_bytes,
                    score,
                    elapsed,
                } = r
                else {
                    return Err(RolloutError::Worker("unexpected worker reply".into()).into());
                };
                let l = live[slot].as_ref().expect("live slot");
                let bytes = agent
                    .save_episode(slot)
                    .map_err(RunError::Agent)?
                    .ok_or_else(|| {
                        RolloutError::InvalidInput("run: the agent cannot save episodes".into())
                    })?;
                snaps.push(EpisodeSnapshot {
                    game: l.job.game,
                    tag: l.job.tag,
                    episode_index: l.job.episode_index,
                    seed: l.seed,
                    step: l.step,
                    score,
                    elapsed,
                    window: l.window.clone(),
                    env,
                    gif_bytes,
                    agent: bytes,
                });
            }
            on_event(RunEvent::Snapshot(&snaps), agent).map_err(RunError::Callback)
        };

        let all: Vec<usize> = (0..slots_n).collect();
        start_slots(&all, &mut live, &mut pending, agent)?;
        let mut actions = vec![0u8; slots_n];
        let mut batched_steps = 0u64;
        loop {
            if stopped() {
                if cfg.snapshot_every > 0 {
                    snapshot(&live, agent, &mut on_event)?;
                }
                return Err(RunError::Interrupted);
            }
            let order: Vec<usize> = (0..slots_n).filter(|&s| live[s].is_some()).collect();
            if order.is_empty() {
                break;
            }
            let views: Vec<StepView<'_>> = order
                .iter()
                .map(|&s| {
                    let l = live[s].as_ref().expect("live slot");
                    StepView {
                        slot: s,
                        episode_index: l.job.episode_index,
                        step: l.step,
                        window: &l.window,
                        game: l.job.game,
                        tag: l.job.tag,
                    }
                })
                .collect();
            let acts = &mut actions[..order.len()];
            acts.fill(0);
            agent.act(&views, acts).map_err(RunError::Agent)?;
            drop(views);
            for (&slot, &action) in order.iter().zip(acts.iter()) {
                if action as usize >= NUM_FULL_ACTIONS {
                    return Err(RolloutError::InvalidAction { action }.into());
                }
                send(Cmd::Step { slot, action }, slot)?;
            }
            let mut freed = Vec::new();
            for r in recv_n(order.len())? {
                let Reply::Stepped {
                    slot,
                    reward,
                    frame,
                    done,
                } = r
                else {
                    return Err(RolloutError::Worker("unexpected worker reply".into()).into());
                };
                let idx = order
                    .iter()
                    .position(|&s| s == slot)
                    .ok_or_else(|| RolloutError::Worker("reply for an idle slot".into()))?;
                let l = live[slot].as_mut().expect("live slot");
                l.window.push(actions[idx], reward, &frame)?;
                l.step += 1;
                agent.after_step(slot, reward, done.is_some());
                if let Some(res) = done {
                    debug_assert_eq!(res.seed, l.seed);
                    on_event(RunEvent::Finished(&res), agent).map_err(RunError::Callback)?;
                    results.push(res);
                    live[slot] = None;
                    freed.push(slot);
                }
            }
            if !freed.is_empty() && !pending.is_empty() {
                start_slots(&freed, &mut live, &mut pending, agent)?;
            }
            batched_steps += 1;
            if cfg.snapshot_every > 0 && batched_steps.is_multiple_of(cfg.snapshot_every) {
                snapshot(&live, agent, &mut on_event)?;
            }
        }
        drop(cmd_txs);
        Ok(results)
    })
}

/// A uniformly random policy over each game's minimal action set (what the
/// published random-policy scores used), seeded per episode from its seed and
/// the episode index, so its play does not depend on batching or threads.
#[derive(Debug)]
pub struct RandomAgent {
    seed: u64,
    rngs: Vec<Option<(ChaCha8Rng, &'static Game)>>,
}

impl RandomAgent {
    /// A random agent with base seed `seed`.
    pub fn new(seed: u64) -> RandomAgent {
        RandomAgent {
            seed,
            rngs: Vec::new(),
        }
    }
}

impl Agent for RandomAgent {
    type Error = std::convert::Infallible;

    fn begin_episode(&mut self, slot: usize, info: &EpisodeStart) -> Result<(), Self::Error> {
        if self.rngs.len() <= slot {
            self.rngs.resize_with(slot + 1, || None);
        }
        let s = crate::env::splitmix64(self.seed ^ crate::env::splitmix64(info.episode_index));
        self.rngs[slot] = Some((ChaCha8Rng::seed_from_u64(s), info.game));
        Ok(())
    }

    fn act(&mut self, batch: &[StepView<'_>], actions_out: &mut [u8]) -> Result<(), Self::Error> {
        for (v, out) in batch.iter().zip(actions_out.iter_mut()) {
            let (rng, game) = self.rngs[v.slot]
                .as_mut()
                .expect("begin_episode precedes act");
            let set = game.minimal_actions;
            *out = set[rng.random_range(0..set.len())];
        }
        Ok(())
    }

    fn save_episode(&mut self, slot: usize) -> Result<Option<Vec<u8>>, Self::Error> {
        Ok(self
            .rngs
            .get(slot)
            .and_then(Option::as_ref)
            .map(|(rng, _)| rng.get_word_pos().to_le_bytes().to_vec()))
    }

    fn resume_episode(
        &mut self,
        slot: usize,
        info: &EpisodeStart,
        state: &[u8],
    ) -> Result<bool, Self::Error> {
        let Ok(pos) = <[u8; 16]>::try_from(state) else {
            return Ok(false);
        };
        self.begin_episode(slot, info)?;
        if let Some((rng, _)) = self.rngs[slot].as_mut() {
            rng.set_word_pos(u128::from_le_bytes(pos));
        }
        Ok(true)
    }
}
