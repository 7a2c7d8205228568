//! The MGDT agent in the rollout loop: [`EvalAgent`] implements
//! [`rollout::Agent`], so `rollout::run_episodes` plays whole batches of
//! episodes with one model call per pass and step.

use mtro::TraceRecord;
use rollout::env::splitmix64;
use rollout::runner::{EpisodeStart, StepView};

use crate::agent::{Decision, PolicyState, Sampling, StrategySpec};
use crate::engine::Engine;
use crate::error::{Error, Result};

/// Receives one trace record per agent step, after the environment step.
pub type TraceSink = Box<dyn FnMut(&TraceRecord) -> std::io::Result<()> + Send>;

struct Slot {
    state: PolicyState,
    episode: u64,
    pending: Option<TraceRecord>,
}

/// A batched MGDT agent for [`rollout::run_episodes`]: one policy state per
/// batch slot, reset at each episode start.
///
/// Each episode's draws (target returns, actions) are seeded from the run
/// seed and the episode index alone, so an episode replays the same whatever
/// batch it ran in (up to f32 rounding differences between batch sizes).
pub struct EvalAgent {
    engine: Engine,
    strategy: StrategySpec,
    sampling: Sampling,
    run_seed: u64,
    slots: Vec<Option<Slot>>,
    trace: Option<TraceSink>,
    trace_error: Option<std::io::Error>,
    fallback_steps: u64,
    last_decisions: Vec<Decision>,
}

impl EvalAgent {
    /// An agent playing with `strategy`; `run_seed` is the run's seed.
    pub fn new(engine: Engine, strategy: StrategySpec, sampling: Sampling, run_seed: u64) -> Self {
        Self {
            engine,
            strategy,
            sampling,
            run_seed,
            slots: Vec::new(),
            trace: None,
            trace_error: None,
            fallback_steps: 0,
            last_decisions: Vec::new(),
        }
    }

    /// Sends every step's trace record (`mtro.md`'s fields) to `sink`.
    pub fn with_trace(mut self, sink: TraceSink) -> Self {
        self.trace = Some(sink);
        self
    }

    /// Steps at which a strategy took the spec's fallback to `mgdt` so far.
    pub fn fallback_steps(&self) -> u64 {
        self.fallback_steps
    }

    /// The decisions of the last batched step, in batch order.
    pub fn last_decisions(&self) -> &[Decision] {
        &self.last_decisions
    }

    /// The seed of an episode's draws.
    pub fn episode_rng_seed(run_seed: u64, episode_index: u64) -> u64 {
        // A different mix than the emulator's seed, so the two streams are unrelated.
        splitmix64(splitmix64(run_seed ^ 0x6d74_726f_6167_656e) ^ episode_index)
    }
}

impl rollout::Agent for EvalAgent {
    type Error = Error;

    fn begin_episode(&mut self, slot: usize, info: &EpisodeStart) -> Result<()> {
        if self.slots.len() <= slot {
            self.slots.resize_with(slot + 1, || None);
        }
        let seed = Self::episode_rng_seed(self.run_seed, info.episode_index);
        match &mut self.slots[slot] {
            Some(s) if s.state.game().name == info.game.name => {
                s.state.reset(Some(seed));
                s.episode = info.episode_index;
                s.pending = None;
            }
            other => {
                let strategy = self.strategy.build(info.game, self.engine.return_grid())?;
                let mut state = PolicyState::new(info.game, strategy, seed, self.sampling);
                state.reset(Some(seed));
                *other = Some(Slot {
                    state,
                    episode: info.episode_index,
                    pending: None,
                });
            }
        }
        Ok(())
    }

    fn act(&mut self, batch: &[StepView<'_>], actions_out: &mut [u8]) -> Result<()> {
        if let Some(e) = self.trace_error.take() {
            return Err(Error::Usage(format!("writing the trace failed: {e}")));
        }
        let mut taken: Vec<Slot> = Vec::with_capacity(batch.len());
        for v in batch {
            let slot = self
                .slots
                .get_mut(v.slot)
                .and_then(Option::take)
                .ok_or_else(|| {
                    Error::Usage(format!("slot {} acted before its episode began", v.slot))
                })?;
            taken.push(slot);
        }
        let windows: Vec<_> = batch.iter().map(|v| v.window).collect();
        let result = {
            let mut states: Vec<&mut PolicyState> =
                taken.iter_mut().map(|s| &mut s.state).collect();
            self.engine.decide(&windows, &mut states)
        };
        if let Ok(decisions) = &result {
            for ((d, v), s) in decisions.iter().zip(batch).zip(taken.iter_mut()) {
                if d.target.fallback {
                    self.fallback_steps += 1;
                }
                if self.trace.is_some() {
                    let mut r = TraceRecord::from_target(
                        v.game.name,
                        s.state.strategy_name(),
                        s.episode,
                        d.step,
                        &d.target,
                        d.target_return,
                    );
                    r.p_action = d.p_action.clone();
                    r.action = u32::from(d.action.full);
                    r.ale_action = i32::from(d.action.ale);
                    s.pending = Some(r);
                }
            }
        }
        for (v, s) in batch.iter().zip(taken) {
            self.slots[v.slot] = Some(s);
        }
        let decisions = result?;
        for (out, d) in actions_out.iter_mut().zip(&decisions) {
            *out = d.action.full;
        }
        self.last_decisions = decisions;
        Ok(())
    }

    fn after_step(&mut self, slot: usize, reward: f32, done: bool) {
        let Some(Some(s)) = self.slots.get_mut(slot) else {
            return;
        };
        s.state.observe_reward(reward);
        if let (Some(mut r), Some(sink)) = (s.pending.take(), self.trace.as_mut()) {
            r.reward = reward;
            r.done = done;
            if let Err(e) = sink(&r) {
                self.trace_error.get_or_insert(e);
            }
        }
    }
}
