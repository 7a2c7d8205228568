//! # mtro-engine: MGDT + MTRO agents for your own Rust loop
//!
//! The engine ties the crates together along the data flow
//! emulator -> preprocessing -> window -> model -> target-return strategy -> action:
//!
//! - [`rollout`]: the ALE emulator, dopamine's preprocessing, the 4-step window
//!   and the batched episode loop;
//! - [`mgdt`]: the Multi-Game Decision Transformer (the candle reference,
//!   config, weights, token layout), and [`mgdt_packed`], the same model on
//!   the packed kernels that [`Engine`] runs by default;
//! - [`mtro`]: the target-return strategies (MGDT's expert prior, MTRO = DERD +
//!   BARP, the ablations) and the offline statistics;
//! - this crate: [`Engine`] (the model, loaded once, shared) hands out
//!   [`Agent`]s (each with its own window, strategy state and random draws),
//!   steps many of them in one model call ([`Engine::step_batch`]), and plugs
//!   into the rollout loop ([`EvalAgent`]).
//!
//! ```
//! use mtro_engine::{AgentSpec, Engine, Frame, Observation, StrategyKind, StrategySpec};
//!
//! let engine = Engine::random(&mgdt::Config::tiny(), 0)?; // or Engine::load("weights/mgdt-200m.safetensors")?
//! let mut agent = engine.agent(AgentSpec::new("Pong", StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(1))?;
//! let screen = vec![0u8; 210 * 160]; // your environment's grayscale frame, any size >= 84 x 84
//! let mut reward = 0.0;
//! for _ in 0..3 {
//!     let action = agent.step(Observation { frame: Frame::Gray { data: &screen, width: 160, height: 210 }, reward })?;
//!     // send `action.ale` (or `action.minimal_index`) to your emulator, get the reward back
//!     reward = if action.full == 1 { 1.0 } else { 0.0 };
//! }
//! let d = agent.last_decision().unwrap();
//! println!("target return {} from {:?}", d.target_return, &d.target.p_target[..4]);
//! # Ok::<(), mtro_engine::Error>(())
//! ```

pub mod agent;
pub mod engine;
pub mod error;
pub mod eval;
pub mod policy;

pub use agent::{Agent, Frame, Observation};
pub use engine::{Engine, MatmulBackend};
pub use error::{Error, Result};
pub use eval::{EvalAgent, StepHook, StrategyChoice, TraceSink};
pub use mgdt_packed::Precision;
pub use mtro::StrategyKind;
pub use policy::{
    Action, AgentSpec, Decision, PolicyState, Sampling, StrategyFactory, StrategySpec,
};

pub use mgdt;
pub use mgdt_packed;
pub use mtro;
pub use rollout;
