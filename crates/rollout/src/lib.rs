//! # rollout: the Atari environment MGDT plays in, and the batched episode loop
//!
//! Where this crate sits in mtro's data flow:
//!
//! **emulator** (ALE 0.6, [`ale`]) -> **preprocessing** (dopamine's, [`preprocess`],
//! [`AtariEnv`]) -> **window** ([`window::Window`]) -> model (crate `mgdt`) ->
//! target-return strategy (crate `mtro`) -> **action** (mapped to the game's
//! minimal set, [`games::Game::to_minimal`]) -> **emulator**.
//!
//! [`run_episodes`] plays many episodes at once: all live episodes are shown to
//! an [`Agent`] in one call (one model call per step for the whole batch) and
//! the environments step in parallel threads. [`RandomAgent`] is included.
//!
//! Preprocessing works on frames from any source:
//!
//! ```
//! use rollout::preprocess::Preprocessor;
//! let mut pre = Preprocessor::new(true).unwrap(); // JPEG round trip on
//! let rgb = vec![128u8; 210 * 160 * 3];
//! let frame = pre.rgb(&rgb, 160, 210).unwrap();
//! assert_eq!(frame.len(), 84 * 84);
//! ```
//!
//! ## ALE 0.6 and today's ale-py
//!
//! The emulator is ALE 0.6, the core the DQN Replay Dataset was recorded
//! with; the ROMs come from the ale-py wheel. Against ale-py 0.12.1 (a newer
//! ALE), the same 2,000 random actions give the same screens, rewards, lives
//! and game overs in 45 of the 60 games at seed 1 (`tests/ale_py.rs`, which
//! also lists the other 15 and what was measured about them). ALE 0.6 draws
//! the initial console RAM from its seeded random generator, so in some games
//! the emulator seed ([`episode_seed`]) changes an episode even without sticky
//! actions, which it never does in ale-py 0.12.1.
//!
//! Playing a real game needs the ROMs (`tools/setup.sh` installs them):
//!
//! ```no_run
//! use rollout::{games, AtariEnv, EnvConfig};
//! let game = games::lookup("Pong").unwrap();
//! let mut env = AtariEnv::new(game, &EnvConfig::default()).unwrap();
//! let first = env.reset(rollout::episode_seed(0, 0)).unwrap();
//! let out = env.step(1).unwrap(); // FIRE
//! assert_eq!((first.len(), out.frame.len()), (84 * 84, 84 * 84));
//! ```

#![warn(missing_docs)]

pub mod ale;
pub mod env;
pub mod error;
pub mod games;
pub mod preprocess;
pub mod record;
pub mod roms;
pub mod runner;
pub mod snapshot;
pub mod window;

pub use env::{
    episode_seed, AtariEnv, EnvConfig, EnvState, StepOutcome, STICKY_ACTION_PROBABILITY,
};
pub use error::{Result, RolloutError};
pub use games::Game;
pub use record::RecordConfig;
pub use runner::{
    run_episodes, Agent, EpisodeJob, EpisodeResult, EpisodeStart, RandomAgent, RunConfig, RunError,
    RunEvent, StepView,
};
pub use snapshot::EpisodeSnapshot;
