//! # mtro: choosing the target return
//!
//! Where this crate sits in the engine's data flow:
//!
//! ```text
//! emulator -> preprocessing -> window -> model -> [target-return strategy] -> action -> emulator
//!                                          |            ^            |
//!                                          |   offline statistics    +-- the action rule
//!                                          +-- return logits (timestep 0), action logits
//! ```
//!
//! The model (crate `mgdt`) predicts a distribution over return classes for
//! the first timestep of its window. A **strategy** ([`TargetReturnStrategy`])
//! turns those logits into the distribution the target return is sampled
//! from; the agent writes that return into the window and runs the model
//! again for the action logits, which [`action::action_distribution`] turns
//! into the action distribution the reference samples from.
//!
//! The crate works on plain `&[f32]` logits (no tensor library): the return
//! class grid is [`ReturnGrid`] (`return_min .. return_min + num_returns`,
//! -20..99 for the released model).
//!
//! ## Strategies (the MTRO paper's Table 1, plus two extras)
//!
//! With `logp_model` = log-softmax of `return_inv_temp x logits`,
//! `log_kappa[k] = kappa k / (K - 1)`, `log_derd = log(n_expert / N)`,
//! `log_prior_offline = log(N / N_total)` and BARP's `alpha`:
//!
//! | name | `log p[R]` (then normalised with log-sum-exp) |
//! |---|---|
//! | `mgdt` | `log_kappa + logp_model` |
//! | `naive` | `log_derd + logp_model / alpha` |
//! | `mtro-no-barp` | `log_derd + logp_model` |
//! | `mtro-no-derd` | `log_kappa + logp_model / alpha + (1 - 1/alpha) log_prior_offline` |
//! | `mtro` | `log_derd + logp_model / alpha + (1 - 1/alpha) log_prior_offline` |
//! | `notebook` | the law of the largest of `notebook_samples` (128) draws from P_model |
//! | `fixed` | a point mass at the current return `R_t`, `R_{t+1} = R_t - clip(r_t, -1, 1)` |
//!
//! Decisions (documented where the spec leaves room):
//! - **BARP**: steps count from 1 within the episode; steps `1..=l` use
//!   `alpha = 1` and add their P_model to a sum; at step `l + 1`,
//!   `alpha = 1 + KL(mean P_model || Q)` (nats), with `Q = N / N_total`
//!   whose zeros are replaced by `kl_floor` and renormalised (no episodes at
//!   all: Q is uniform); that alpha holds for the rest of the episode.
//!   [`TargetReturnStrategy::reset`] starts over. A weight of 0 leaves its
//!   term out (`0 x -inf = 0`).
//! - **Fallback**: when a distribution has no finite entry (no expert
//!   episode, no overlap of DERD with the model's support where logits are
//!   `-inf`, no offline episode), that step uses `mgdt`'s distribution and
//!   [`Target::fallback`] is true. BARP's state still advances on such steps.
//! - **notebook**: the notebook draws 128 samples from
//!   softmax(0.75 x logits) and keeps the largest. The law of that maximum
//!   is known exactly, `P(max <= k) = CDF(k)^128`, so `p_target` is that
//!   law ([`strategy::log_max_of_n`]) and one draw from it is equivalent in
//!   law to the notebook's 128 draws (not draw-for-draw identical with the
//!   same RNG). kappa is not used (the notebook's kappa is 0).
//! - **fixed**: rewards are clipped to `[-1, 1]` (DQN clipping, the same
//!   clipping the offline returns use) before being subtracted; the current
//!   return is rounded to the nearest integer (halves away from zero) and
//!   clamped to the grid to pick the class.
//!
//! Offline statistics ([`stats`]) are built from the DQN Replay Dataset by
//! `mtro-stats build`; a strategy that needs them and gets none is an error
//! when it is built ([`build_strategy`]), before any step.
//!
//! ## The trace (JSON lines)
//!
//! One [`TraceRecord`] per agent step, serialised as one JSON object per line:
//!
//! | field | type | meaning |
//! |---|---|---|
//! | `game` | string | the game |
//! | `strategy` | string | the strategy's registry name |
//! | `episode` | integer | episode index of the run |
//! | `step` | integer | step within the episode, from 1 |
//! | `p_model` | 120 floats | P_model (index k = return k - 20) |
//! | `p_target` | 120 floats | the target distribution sampled from |
//! | `target_return` | integer | the sampled target return (-20..99) |
//! | `alpha` | float or null | BARP's weight at this step; null for strategies without BARP |
//! | `kl` | float or null | the KL alpha came from; null before step l + 1 |
//! | `fallback` | bool | the spec's fallback to `mgdt` was taken |
//! | `p_action` | 18 floats | the action distribution sampled from (after the top-percentile filter) |
//! | `action` | integer | the sampled action in the full 18-action set |
//! | `ale_action` | integer | the ALE action sent to the emulator |
//! | `reward` | float | the raw reward of the environment step that followed |
//! | `done` | bool | whether the episode ended with this step |
//!
//! ## Example
//!
//! ```
//! use mtro::{build_strategy, StrategyParams, TargetReturnStrategy};
//! use mtro::stats::OfflineStats;
//! use rand::SeedableRng;
//!
//! let grid = mtro::ReturnGrid::default();
//! let mut n = vec![0u64; 120];
//! let mut n_expert = vec![0u64; 120];
//! n[30] = 8; n[40] = 2; n_expert[40] = 1;
//! let stats = OfflineStats::from_counts("Pong", grid, n, n_expert).unwrap();
//! let mut s = build_strategy("mtro", &StrategyParams::default(), Some(&stats)).unwrap();
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! s.reset();
//! let target = s.target_distribution(&[0.5f32; 120]).unwrap();
//! // DERD only proposes returns that expert episodes reached: class 40 is return 20
//! assert_eq!(target.sample_return(&mut rng).unwrap(), 20);
//! ```

pub mod action;
mod error;
mod grid;
pub mod logspace;
pub mod sampling;
pub mod stats;
pub mod strategy;
mod trace;

pub use error::Error;
pub use grid::ReturnGrid;
pub use strategy::{
    build_strategy, BuiltinStrategy, KappaRule, StrategyKind, StrategyParams, Target,
    TargetReturnStrategy, STRATEGY_NAMES,
};
pub use trace::TraceRecord;
