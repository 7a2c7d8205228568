//! The agent: window -> model -> target-return strategy -> action, for one
//! episode at a time ([`Agent`]) or many in one model call
//! ([`Engine::step_batch`], [`Engine::decide`]).

use rollout::games::Game;
use rollout::preprocess::Preprocessor;
use rollout::window::Window;

use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::policy::{Action, AgentSpec, Decision, PolicyState};

/// A frame from a user's environment.
#[derive(Debug, Clone, Copy)]
pub enum Frame<'a> {
    /// Interleaved RGB, `height x width x 3`, any size of at least 84 x 84.
    Rgb {
        /// The pixels.
        data: &'a [u8],
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
    },
    /// Grayscale, `height x width`, any size of at least 84 x 84.
    Gray {
        /// The pixels.
        data: &'a [u8],
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
    },
    /// Already the model's 84 x 84 grayscale frame (used as is).
    Preprocessed(&'a [u8]),
}

/// What a user's loop hands the agent each step: the current frame and the
/// reward of the previous step (ignored on the first step of an episode).
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// The current frame.
    pub frame: Frame<'a>,
    /// The raw reward the previous action earned.
    pub reward: f32,
}

/// One agent: its own window, strategy state and random draws, sharing the
/// engine's model.
///
/// ```
/// use mtro_engine::{AgentSpec, Engine, Frame, Observation, StrategyKind, StrategySpec};
/// let engine = Engine::random(&mgdt::Config::tiny(), 0)?;
/// let mut agent = engine.agent(AgentSpec::new("Breakout", StrategySpec::builtin(StrategyKind::Mgdt)))?;
/// let frame = vec![0u8; 210 * 160 * 3];
/// let obs = Observation { frame: Frame::Rgb { data: &frame, width: 160, height: 210 }, reward: 0.0 };
/// let action = agent.step(obs)?;
/// assert!(engine.game("Breakout")?.minimal_actions.contains(&action.ale));
/// # Ok::<(), mtro_engine::Error>(())
/// ```
pub struct Agent {
    pub(crate) engine: Engine,
    pub(crate) state: PolicyState,
    pub(crate) window: Window,
    pub(crate) preprocessor: Preprocessor,
    pub(crate) last: Option<Decision>,
    pub(crate) started: bool,
}

impl Agent {
    /// Starts a new episode; the next [`Agent::step`] takes its first frame.
    ///
    /// The random draws continue where the last episode left them, so an
    /// episode's draws depend on how long the earlier ones were. For
    /// episodes that replay one by one, use [`Agent::reset_episode`].
    pub fn reset(&mut self) {
        self.state.reset(None);
        self.last = None;
        self.started = false;
    }

    /// Starts episode `episode_index` of a run seeded `run_seed`: as
    /// [`Agent::reset`], and the draws restart from
    /// [`EvalAgent::episode_rng_seed`]`(run_seed, episode_index)`, the seed
    /// `mtro-run --seed run_seed` gives that episode. Episode `k` then draws
    /// the same numbers whatever came before it (given the same frames and
    /// rewards); call it before every episode, the first included.
    ///
    /// [`EvalAgent::episode_rng_seed`]: crate::EvalAgent::episode_rng_seed
    pub fn reset_episode(&mut self, run_seed: u64, episode_index: u64) {
        let seed = crate::EvalAgent::episode_rng_seed(run_seed, episode_index);
        self.state.reset(Some(seed));
        self.last = None;
        self.started = false;
    }

    /// One step: takes the current frame and the previous step's reward,
    /// returns the action to take.
    pub fn step(&mut self, obs: Observation<'_>) -> Result<Action> {
        self.prepare(obs)?;
        let engine = self.engine.clone();
        let mut decided = engine.decide(&[&self.window], &mut [&mut self.state])?;
        let d = decided
            .pop()
            .ok_or_else(|| Error::Usage("no decision".into()))?;
        let action = d.action;
        self.last = Some(d);
        Ok(action)
    }

    /// Writes the observation into the window (before a decision).
    pub(crate) fn prepare(&mut self, obs: Observation<'_>) -> Result<()> {
        let frame = match obs.frame {
            Frame::Rgb {
                data,
                width,
                height,
            } => self.preprocessor.rgb(data, width, height)?,
            Frame::Gray {
                data,
                width,
                height,
            } => self.preprocessor.gray(data, width, height)?,
            Frame::Preprocessed(f) => f.to_vec(),
        };
        if self.started {
            let prev = self
                .last
                .as_ref()
                .map(|d| d.action.full)
                .ok_or_else(|| Error::Usage("step called without a decision".into()))?;
            self.window.push(prev, obs.reward, &frame)?;
            self.state.observe_reward(obs.reward);
        } else {
            self.window.reset(&frame)?;
            self.started = true;
        }
        Ok(())
    }

    /// What the last step decided: return distribution, target return, action probabilities.
    pub fn last_decision(&self) -> Option<&Decision> {
        self.last.as_ref()
    }

    /// The window the model saw at the last step.
    pub fn window(&self) -> &Window {
        &self.window
    }

    /// The agent's game.
    pub fn game(&self) -> &'static Game {
        self.state.game
    }
}

impl std::fmt::Debug for Agent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agent")
            .field("state", &self.state)
            .field("started", &self.started)
            .finish()
    }
}

impl Engine {
    /// A new agent.
    pub fn agent(&self, spec: AgentSpec) -> Result<Agent> {
        Ok(Agent {
            state: self.policy_state(&spec)?,
            window: Window::new(self.config().window)?,
            preprocessor: Preprocessor::new(spec.jpeg)?,
            engine: self.clone(),
            last: None,
            started: false,
        })
    }

    /// Steps many agents with one model call per pass: `observations[i]` goes
    /// to `agents[i]`.
    pub fn step_batch(
        &self,
        agents: &mut [&mut Agent],
        observations: &[Observation<'_>],
    ) -> Result<Vec<Action>> {
        if agents.len() != observations.len() {
            return Err(Error::Usage(format!(
                "step_batch got {} agents but {} observations",
                agents.len(),
                observations.len()
            )));
        }
        for (a, o) in agents.iter_mut().zip(observations) {
            a.prepare(*o)?;
        }
        let (windows, mut states): (Vec<&Window>, Vec<&mut PolicyState>) =
            agents.iter_mut().map(|a| (&a.window, &mut a.state)).unzip();
        let decisions = self.decide(&windows, &mut states)?;
        let mut actions = Vec::with_capacity(decisions.len());
        for (a, d) in agents.iter_mut().zip(decisions) {
            actions.push(d.action);
            a.last = Some(d);
        }
        Ok(actions)
    }
}
