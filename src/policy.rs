//! What an agent step decides on and with: the sampling settings, the
//! strategy choice, the per-episode policy state, the decision and the
//! action. [`crate::Engine::decide`] turns windows and policy states into
//! decisions; [`crate::Agent`] wraps both for one episode at a time.

use std::sync::Arc;

use mtro::{StrategyKind, StrategyParams, Target, TargetReturnStrategy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rollout::games::Game;

use crate::error::{Error, Result};

/// How the action is drawn from the action logits: the reference's
/// settings are inverse temperature 1.0 and top percentile 50 (keep the
/// logits strictly above the median).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sampling {
    /// Multiplies the kept action logits.
    pub action_inv_temp: f64,
    /// Only logits strictly above this percentile of the logits are kept.
    pub top_percentile: f64,
}

impl Default for Sampling {
    fn default() -> Self {
        Self {
            action_inv_temp: 1.0,
            top_percentile: 50.0,
        }
    }
}

/// Makes a user's own strategy, once per agent (and once per slot in a rollout).
pub type StrategyFactory = Arc<dyn Fn() -> Box<dyn TargetReturnStrategy> + Send + Sync>;

/// Which target-return strategy an agent uses.
#[derive(Clone)]
pub enum StrategySpec {
    /// A built-in strategy (`mgdt`, `naive`, `mtro-no-barp`, `mtro-no-derd`,
    /// `mtro`, `notebook`, `fixed`), with its parameters and, for the
    /// strategies that need them, the game's offline statistics.
    Builtin {
        /// Which strategy.
        kind: StrategyKind,
        /// kappa, l, temperatures, ...; the return grid is taken from the model.
        params: StrategyParams,
        /// The game's offline statistics (`mtro-stats build`).
        stats: Option<Arc<mtro::stats::OfflineStats>>,
    },
    /// A user's own strategy.
    Custom(StrategyFactory),
}

impl std::fmt::Debug for StrategySpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StrategySpec::Builtin { kind, .. } => write!(f, "Builtin({kind})"),
            StrategySpec::Custom(_) => write!(f, "Custom"),
        }
    }
}

impl From<StrategyKind> for StrategySpec {
    fn from(kind: StrategyKind) -> Self {
        StrategySpec::builtin(kind)
    }
}

impl StrategySpec {
    /// A built-in strategy with default parameters and no statistics
    /// (a name from the command line: `"mtro".parse::<StrategyKind>()?`).
    pub fn builtin(kind: StrategyKind) -> Self {
        StrategySpec::Builtin {
            kind,
            params: StrategyParams::default(),
            stats: None,
        }
    }

    /// Builds one instance for `game` on a model with `grid`.
    pub fn build(
        &self,
        game: &Game,
        grid: mtro::ReturnGrid,
    ) -> Result<Box<dyn TargetReturnStrategy>> {
        match self {
            StrategySpec::Builtin {
                kind,
                params,
                stats,
            } => {
                if let Some(s) = stats {
                    if !s.game.eq_ignore_ascii_case(game.name) {
                        return Err(Error::StatsGame {
                            expected: game.name.to_string(),
                            found: s.game.clone(),
                        });
                    }
                }
                let mut params = params.clone();
                params.grid = grid;
                Ok(Box::new(mtro::BuiltinStrategy::new(
                    *kind,
                    &params,
                    stats.as_deref(),
                )?))
            }
            StrategySpec::Custom(make) => Ok(make()),
        }
    }
}

/// Everything an agent needs besides the model.
#[derive(Debug, Clone)]
pub struct AgentSpec {
    /// The game, by its MGDT name (for the action set and the statistics).
    pub game: String,
    /// The target-return strategy.
    pub strategy: StrategySpec,
    /// Seed of the agent's random draws (target returns and actions).
    pub seed: u64,
    /// Action sampling parameters.
    pub sampling: Sampling,
    /// Round-trip raw frames through JPEG quality 95, as the training data was.
    pub jpeg: bool,
}

impl AgentSpec {
    /// An agent for `game` with `strategy`, seed 0, the reference's sampling and JPEG on.
    pub fn new(game: &str, strategy: StrategySpec) -> Self {
        Self {
            game: game.to_string(),
            strategy,
            seed: 0,
            sampling: Sampling::default(),
            jpeg: true,
        }
    }

    /// The same spec with another seed.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
}

/// The per-episode policy state of one agent: its strategy, its random
/// number generator and its step counter.
pub struct PolicyState {
    pub(crate) game: &'static Game,
    pub(crate) strategy: Box<dyn TargetReturnStrategy>,
    pub(crate) rng: ChaCha8Rng,
    pub(crate) sampling: Sampling,
    pub(crate) step: u64,
    /// The model's first pass over the frame the next step's window starts
    /// with, computed during this step's second pass, keyed by that frame.
    pub(crate) next_first: Option<(Vec<u8>, mgdt_packed::FirstPass)>,
}

impl PolicyState {
    /// A fresh state (call [`PolicyState::reset`] at each episode start).
    pub fn new(
        game: &'static Game,
        strategy: Box<dyn TargetReturnStrategy>,
        seed: u64,
        sampling: Sampling,
    ) -> Self {
        Self {
            game,
            strategy,
            rng: ChaCha8Rng::seed_from_u64(seed),
            sampling,
            step: 0,
            next_first: None,
        }
    }

    /// Starts a new episode: the strategy forgets its per-episode state; with
    /// `reseed`, the random draws restart from that seed.
    pub fn reset(&mut self, reseed: Option<u64>) {
        self.strategy.reset();
        self.step = 0;
        self.next_first = None;
        if let Some(seed) = reseed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
    }

    /// The raw reward of the environment step that followed the last action.
    pub fn observe_reward(&mut self, reward: f32) {
        self.strategy.observe_reward(reward);
    }

    /// The strategy's name.
    pub fn strategy_name(&self) -> &str {
        self.strategy.name()
    }

    /// The game.
    pub fn game(&self) -> &'static Game {
        self.game
    }
}

/// What one agent step decided, with everything a researcher wants to look at.
#[derive(Debug, Clone)]
pub struct Decision {
    /// Step within the episode, from 1.
    pub step: u64,
    /// The model's return logits of window timestep 0 (before any temperature).
    pub return_logits: Vec<f32>,
    /// The strategy's output: P_model, the target distribution, alpha, KL, fallback.
    pub target: Target,
    /// The sampled target return.
    pub target_return: i32,
    /// The action logits of the window's last timestep.
    pub action_logits: Vec<f32>,
    /// The distribution the action was drawn from (after the top-percentile filter).
    pub p_action: Vec<f32>,
    /// The chosen action.
    pub action: Action,
}

/// An action, in the three spellings a user loop may want.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Action {
    /// Index in the full 18-action set (what the model predicts).
    pub full: u8,
    /// The ALE action id sent to the emulator (the full action if the game
    /// has it, else NOOP).
    pub ale: u8,
    /// Position of `ale` in the game's minimal action set.
    pub minimal_index: usize,
}

impl Action {
    /// Maps a full-set action to the game's minimal set.
    pub fn for_game(game: &Game, full: u8) -> Self {
        let ale = game.to_minimal(full);
        Action {
            full,
            ale,
            minimal_index: game.minimal_index(ale).unwrap_or(0),
        }
    }
}

impl std::fmt::Debug for PolicyState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyState")
            .field("game", &self.game.name)
            .field("strategy", &self.strategy.name())
            .field("step", &self.step)
            .finish()
    }
}
