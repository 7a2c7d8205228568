//! The MGDT agent in the rollout loop: [`EvalAgent`] implements
//! [`rollout::Agent`], so `rollout::run_episodes` plays whole batches of
//! episodes with one model call per pass and step, whatever game and
//! strategy each episode of the batch plays.

use std::sync::Arc;

use mtro::TraceRecord;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rollout::env::splitmix64;
use rollout::runner::{EpisodeStart, StepView};

use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::policy::{Decision, PolicyState, Sampling, StrategySpec};

/// Receives one trace record per agent step, after the environment step.
pub type TraceSink = Box<dyn FnMut(&TraceRecord) -> std::io::Result<()> + Send>;

/// Picks the strategy of an episode from its start (its game and its job's
/// tag): how one batch plays several strategies.
pub type StrategyChoice = Arc<dyn Fn(&EpisodeStart) -> Result<StrategySpec> + Send + Sync>;

/// What a caller of [`EvalAgent`] sees of every step besides the actions:
/// the decision of each episode of the batch, then its reward. The default
/// methods do nothing; `()` is the hook that wants nothing.
pub trait StepHook {
    /// One episode's decision, after the batched model call and before the
    /// environment step.
    fn decided(&mut self, _view: &StepView<'_>, _decision: &Decision) {}
    /// The environment step of `episode` gave `reward`; `done` when it ended.
    fn stepped(&mut self, _episode: &EpisodeStart, _reward: f32, _done: bool) {}
}

impl StepHook for () {}

struct Slot {
    state: PolicyState,
    start: EpisodeStart,
    pending: Option<TraceRecord>,
    /// Steps of this episode at which the strategy fell back to `mgdt`.
    fallback_steps: u64,
}

/// A batched MGDT agent for [`rollout::run_episodes`]: one policy state per
/// batch slot, set up at each episode start with the strategy
/// [`StrategyChoice`] picks for it.
///
/// Each episode's draws (target returns, actions) are seeded from the run
/// seed and the episode index alone, so an episode replays the same whatever
/// batch it ran in (the model computes each row of a batch independently).
pub struct EvalAgent<H: StepHook = ()> {
    engine: Engine,
    choice: StrategyChoice,
    sampling: Sampling,
    run_seed: u64,
    slots: Vec<Option<Slot>>,
    trace: Option<TraceSink>,
    trace_error: Option<std::io::Error>,
    fallback_steps: u64,
    last_decisions: Vec<Decision>,
    hook: H,
}

impl EvalAgent<()> {
    /// The seed of an episode's draws.
    pub fn episode_rng_seed(run_seed: u64, episode_index: u64) -> u64 {
        // A different mix than the emulator's seed, so the two streams are unrelated.
        splitmix64(splitmix64(run_seed ^ 0x6d74_726f_6167_656e) ^ episode_index)
    }

    /// An agent playing every episode with `strategy`; `run_seed` is the run's seed.
    pub fn new(engine: Engine, strategy: StrategySpec, sampling: Sampling, run_seed: u64) -> Self {
        Self::with_choice(
            engine,
            Arc::new(move |_: &EpisodeStart| Ok(strategy.clone())),
            sampling,
            run_seed,
        )
    }

    /// An agent playing each episode with the strategy `choice` picks for it.
    pub fn with_choice(
        engine: Engine,
        choice: StrategyChoice,
        sampling: Sampling,
        run_seed: u64,
    ) -> Self {
        Self {
            engine,
            choice,
            sampling,
            run_seed,
            slots: Vec::new(),
            trace: None,
            trace_error: None,
            fallback_steps: 0,
            last_decisions: Vec::new(),
            hook: (),
        }
    }
}

impl<H: StepHook> EvalAgent<H> {
    /// Sends every step's trace record (`mtro.md`'s fields) to `sink`.
    pub fn with_trace(mut self, sink: TraceSink) -> Self {
        self.trace = Some(sink);
        self
    }

    /// The same agent reporting every step to `hook`.
    pub fn with_hook<H2: StepHook>(self, hook: H2) -> EvalAgent<H2> {
        EvalAgent {
            engine: self.engine,
            choice: self.choice,
            sampling: self.sampling,
            run_seed: self.run_seed,
            slots: self.slots,
            trace: self.trace,
            trace_error: self.trace_error,
            fallback_steps: self.fallback_steps,
            last_decisions: self.last_decisions,
            hook,
        }
    }

    /// The hook.
    pub fn hook(&self) -> &H {
        &self.hook
    }

    /// The hook, mutably (e.g. from `run_episodes`' callback).
    pub fn hook_mut(&mut self) -> &mut H {
        &mut self.hook
    }

    /// Steps at which a strategy took the spec's fallback to `mgdt` so far,
    /// over all episodes.
    pub fn fallback_steps(&self) -> u64 {
        self.fallback_steps
    }

    /// Fallback steps of the episode in `slot` (also once it has ended,
    /// until the slot's next episode starts).
    pub fn episode_fallback_steps(&self, slot: usize) -> u64 {
        self.slots
            .get(slot)
            .and_then(Option::as_ref)
            .map_or(0, |s| s.fallback_steps)
    }

    /// The decisions of the last batched step, in batch order.
    pub fn last_decisions(&self) -> &[Decision] {
        &self.last_decisions
    }

    /// A fresh slot for the episode `info` starts.
    fn new_slot(&self, info: &EpisodeStart) -> Result<Slot> {
        let seed = EvalAgent::episode_rng_seed(self.run_seed, info.episode_index);
        let strategy = (self.choice)(info)?.build(info.game, self.engine.return_grid())?;
        let mut state = PolicyState::new(info.game, strategy, seed, self.sampling);
        state.reset(Some(seed));
        Ok(Slot {
            state,
            start: info.clone(),
            pending: None,
            fallback_steps: 0,
        })
    }

    fn put_slot(&mut self, slot: usize, s: Slot) {
        if self.slots.len() <= slot {
            self.slots.resize_with(slot + 1, || None);
        }
        self.slots[slot] = Some(s);
    }
}

/// Magic of [`EvalAgent`]'s saved episode state.
const SAVED_MAGIC: &[u8; 8] = b"MTROAG01";

fn bad_state(what: &str) -> Error {
    Error::Usage(format!("saved agent state: {what}"))
}

impl<H: StepHook> rollout::Agent for EvalAgent<H> {
    type Error = Error;

    fn begin_episode(&mut self, slot: usize, info: &EpisodeStart) -> Result<()> {
        let s = self.new_slot(info)?;
        self.put_slot(slot, s);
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
                    s.fallback_steps += 1;
                    self.fallback_steps += 1;
                }
                self.hook.decided(v, d);
                if self.trace.is_some() {
                    let mut r = TraceRecord::from_target(
                        v.game.name,
                        s.state.strategy_name(),
                        s.start.episode_index,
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
        self.hook.stepped(&s.start, reward, done);
        if let (Some(mut r), Some(sink)) = (s.pending.take(), self.trace.as_mut()) {
            r.reward = reward;
            r.done = done;
            if let Err(e) = sink(&r) {
                self.trace_error.get_or_insert(e);
            }
        }
    }

    /// The step, the fallback count, the random generator's position and
    /// the strategy's state ([`mtro::TargetReturnStrategy::save_state`]);
    /// `None` for a strategy that cannot save its state. The cached first
    /// pass of the next step is not saved: it is recomputed, with the same
    /// numbers.
    fn save_episode(&mut self, slot: usize) -> Result<Option<Vec<u8>>> {
        let s = self
            .slots
            .get(slot)
            .and_then(Option::as_ref)
            .ok_or_else(|| Error::Usage(format!("slot {slot} has no episode to save")))?;
        let Some(strategy) = s.state.strategy.save_state() else {
            return Ok(None);
        };
        let mut b = Vec::with_capacity(96 + 8 * strategy.len());
        b.extend_from_slice(SAVED_MAGIC);
        b.extend_from_slice(&s.state.step.to_le_bytes());
        b.extend_from_slice(&s.fallback_steps.to_le_bytes());
        b.extend_from_slice(&s.state.rng.get_seed());
        b.extend_from_slice(&s.state.rng.get_stream().to_le_bytes());
        b.extend_from_slice(&s.state.rng.get_word_pos().to_le_bytes());
        b.extend_from_slice(&(strategy.len() as u64).to_le_bytes());
        for v in strategy {
            b.extend_from_slice(&v.to_le_bytes());
        }
        Ok(Some(b))
    }

    fn resume_episode(&mut self, slot: usize, info: &EpisodeStart, state: &[u8]) -> Result<bool> {
        let mut s = self.new_slot(info)?;
        let body = state
            .strip_prefix(SAVED_MAGIC.as_slice())
            .ok_or_else(|| bad_state("expected the magic MTROAG01"))?;
        let mut at = 0usize;
        let mut take = |n: usize| -> Result<&[u8]> {
            let b = body.get(at..at + n).ok_or_else(|| bad_state("truncated"))?;
            at += n;
            Ok(b)
        };
        let u64_of = |b: &[u8]| u64::from_le_bytes(b.try_into().expect("8 bytes"));
        let step = u64_of(take(8)?);
        let fallback = u64_of(take(8)?);
        let seed: [u8; 32] = take(32)?.try_into().expect("32 bytes");
        let stream = u64_of(take(8)?);
        let word_pos = u128::from_le_bytes(take(16)?.try_into().expect("16 bytes"));
        let n = u64_of(take(8)?) as usize;
        let values: Vec<u64> = (0..n).map(|_| take(8).map(u64_of)).collect::<Result<_>>()?;
        if at != body.len() {
            return Err(bad_state("trailing bytes"));
        }
        s.state.strategy.restore_state(&values)?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(stream);
        rng.set_word_pos(word_pos);
        s.state.rng = rng;
        s.state.step = step;
        s.fallback_steps = fallback;
        self.put_slot(slot, s);
        Ok(true)
    }
}
