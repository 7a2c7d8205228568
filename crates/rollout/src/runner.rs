//! The batched episode loop: every live episode shows its window to the agent
//! in one [`Agent::act`] call (one model call for the whole batch), then the
//! environments step in parallel worker threads. When an episode ends, its
//! slot takes the next pending episode; each finished episode is reported as
//! it ends.

use std::collections::VecDeque;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{episode_seed, AtariEnv, EnvConfig};
use crate::error::RolloutError;
use crate::games::{Game, NUM_FULL_ACTIONS};
use crate::record::{GifRecorder, PngDumper, RecordConfig};
use crate::window::Window;

/// What the agent learns when a slot starts an episode.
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
}

/// One finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeResult {
    /// Canonical game name.
    pub game: &'static str,
    /// Episode index within the run.
    pub episode_index: u64,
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
    /// Wall time from reset to the last step.
    pub wall_time: Duration,
}

/// One episode to play.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeJob {
    /// The game.
    pub game: &'static Game,
    /// Episode index (selects the seed and the recordings).
    pub episode_index: u64,
}

/// Settings of a run.
#[derive(Clone, Debug)]
pub struct RunConfig {
    /// Environment settings shared by all episodes.
    pub env: EnvConfig,
    /// Episodes to play, started in this order.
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
}

impl RunConfig {
    /// `episodes` episodes (indices 0..episodes) of one game, batch 1, one
    /// thread, window 4, no recording.
    pub fn new(game: &'static Game, episodes: u64, env: EnvConfig) -> RunConfig {
        RunConfig {
            env,
            jobs: (0..episodes)
                .map(|episode_index| EpisodeJob {
                    game,
                    episode_index,
                })
                .collect(),
            batch: 1,
            threads: 1,
            run_seed: 0,
            window: 4,
            record: RecordConfig::default(),
        }
    }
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
    /// The per-episode callback asked to stop.
    #[error("episode callback failed: {0}")]
    Callback(#[source] Box<dyn std::error::Error + Send + Sync>),
}

enum Cmd {
    Start {
        slot: usize,
        job: EpisodeJob,
        seed: u32,
    },
    Step {
        slot: usize,
        action: u8,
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
    Failed(RolloutError),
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
    seed: u32,
    score: f64,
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
            Cmd::Step { slot, action } => step(&mut slots, slot, action, cfg),
        };
        let failed = matches!(reply, Reply::Failed(_));
        if tx.send(reply).is_err() || failed {
            return;
        }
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
        if slots.len() <= slot {
            slots.resize_with(slot + 1, || None);
        }
        // Keep the slot's emulator when the game stays the same.
        let env = match slots[slot].take() {
            Some(ws) if ws.job.game.name == job.game.name => ws.env,
            _ => AtariEnv::new(job.game, &cfg.env)?,
        };
        let mut ws = WorkerSlot {
            env,
            job,
            seed,
            score: 0.0,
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
                &cfg.record.gif_path(job.game.name, job.episode_index),
                w,
                h,
                cfg.env.frame_skip,
            )?;
            ws.env.ale().screen_rgb(&mut ws.rgb)?;
            gif.push_rgb(&ws.rgb)?;
            ws.gif = Some(gif);
        }
        if cfg.record.png_episodes.contains(&job.episode_index) {
            let mut png = PngDumper::create(&cfg.record.png_dir(job.game.name, job.episode_index))?;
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

fn step(slots: &mut [Option<WorkerSlot>], slot: usize, action: u8, _cfg: &RunConfig) -> Reply {
    let Some(Some(ws)) = slots.get_mut(slot) else {
        return Reply::Failed(RolloutError::Worker(format!("slot {slot} has no episode")));
    };
    let res = (|| -> Result<Reply, RolloutError> {
        let out = ws.env.step(action)?;
        ws.score += out.reward as f64;
        if let Some(gif) = ws.gif.as_mut() {
            ws.env.ale().screen_rgb(&mut ws.rgb)?;
            gif.push_rgb(&ws.rgb)?;
        }
        if let Some(png) = ws.png.as_mut() {
            png.push(&out.frame)?;
        }
        let done = out.done().then(|| EpisodeResult {
            game: ws.job.game.name,
            episode_index: ws.job.episode_index,
            seed: ws.seed,
            score: ws.score,
            steps: ws.env.steps(),
            frames: ws.env.frames(),
            lives_lost: ws.env.lives_lost(),
            capped: out.capped,
            wall_time: ws.started.elapsed(),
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

/// Plays every job of `cfg` with `agent`, calling `on_episode` as each episode
/// ends, and returns all results in the order they finished.
///
/// ```no_run
/// use rollout::{games, run_episodes, EnvConfig, RandomAgent, RunConfig};
/// let game = games::lookup("Breakout").unwrap();
/// let mut cfg = RunConfig::new(game, 4, EnvConfig::default());
/// cfg.batch = 4;
/// cfg.threads = 2;
/// let mut agent = RandomAgent::new(0);
/// let results = run_episodes(&cfg, &mut agent, |r| {
///     println!("{} ep {}: {}", r.game, r.episode_index, r.score);
///     Ok(())
/// })
/// .unwrap();
/// assert_eq!(results.len(), 4);
/// ```
pub fn run_episodes<A, F>(
    cfg: &RunConfig,
    agent: &mut A,
    mut on_episode: F,
) -> Result<Vec<EpisodeResult>, RunError<A::Error>>
where
    A: Agent,
    F: FnMut(&EpisodeResult) -> Result<(), Box<dyn std::error::Error + Send + Sync>>,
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
    let slots_n = cfg.batch.min(cfg.jobs.len());
    if slots_n == 0 {
        return Ok(Vec::new());
    }
    let threads = cfg.threads.min(slots_n);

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

        let mut pending: VecDeque<EpisodeJob> = cfg.jobs.iter().copied().collect();
        let mut live: Vec<Option<Live>> = (0..slots_n).map(|_| None).collect();
        let mut results = Vec::with_capacity(cfg.jobs.len());

        // Starts the next pending episode in each of `free` slots.
        let start_slots = |free: &[usize],
                           live: &mut Vec<Option<Live>>,
                           pending: &mut VecDeque<EpisodeJob>,
                           agent: &mut A|
         -> Result<(), RunError<A::Error>> {
            let mut started = Vec::new();
            for &slot in free {
                if let Some(job) = pending.pop_front() {
                    let seed = episode_seed(cfg.run_seed, job.episode_index);
                    send(Cmd::Start { slot, job, seed }, slot)?;
                    started.push((slot, job, seed));
                }
            }
            for _ in 0..started.len() {
                let Reply::Started { slot, frame } = recv()? else {
                    return Err(RolloutError::Worker("unexpected worker reply".into()).into());
                };
                let (_, job, seed) = *started
                    .iter()
                    .find(|(s, _, _)| *s == slot)
                    .ok_or_else(|| RolloutError::Worker("reply for an idle slot".into()))?;
                let mut window = Window::new(cfg.window)?;
                window.reset(&frame)?;
                agent
                    .begin_episode(
                        slot,
                        &EpisodeStart {
                            slot,
                            episode_index: job.episode_index,
                            seed,
                            game: job.game,
                        },
                    )
                    .map_err(RunError::Agent)?;
                live[slot] = Some(Live {
                    job,
                    seed,
                    window,
                    step: 1,
                });
            }
            Ok(())
        };

        let all: Vec<usize> = (0..slots_n).collect();
        start_slots(&all, &mut live, &mut pending, agent)?;
        let mut actions = vec![0u8; slots_n];
        loop {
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
            let mut replies = Vec::with_capacity(order.len());
            for _ in 0..order.len() {
                replies.push(recv()?);
            }
            // Handle replies in slot order so callbacks and the agent see a
            // deterministic sequence whatever the threads' timing.
            replies.sort_by_key(|r| match r {
                Reply::Stepped { slot, .. } | Reply::Started { slot, .. } => *slot,
                Reply::Failed(_) => usize::MAX,
            });
            let mut freed = Vec::new();
            for r in replies {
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
                    on_episode(&res).map_err(RunError::Callback)?;
                    results.push(res);
                    live[slot] = None;
                    freed.push(slot);
                }
            }
            if !freed.is_empty() && !pending.is_empty() {
                start_slots(&freed, &mut live, &mut pending, agent)?;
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
}
