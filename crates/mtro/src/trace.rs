//! The per-step trace record (one JSON object per agent step, one per line).

use serde::{Deserialize, Serialize};

use crate::Target;

/// One agent step of the trace, with exactly the spec's fields; the CLI
/// writes one per line (JSON lines). See the crate docs for the format.
///
/// The strategy's part comes from [`TraceRecord::from_target`]; the agent
/// fills in the action part (`p_action`, `action`, `ale_action`) and the
/// environment's (`reward`, `done`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraceRecord {
    /// The game's name (e.g. `Breakout`).
    pub game: String,
    /// The strategy's registry name.
    pub strategy: String,
    /// Episode index of the run (as the agent counts them).
    pub episode: u64,
    /// Step within the episode, counted from 1.
    pub step: u64,
    /// P_model over the return classes (index k is return `return_min + k`).
    pub p_model: Vec<f32>,
    /// The target distribution sampled from.
    pub p_target: Vec<f32>,
    /// The sampled target return.
    pub target_return: i32,
    /// The BARP weight used at this step (`null` for strategies without BARP).
    pub alpha: Option<f64>,
    /// The KL divergence alpha came from (`null` before it exists).
    pub kl: Option<f64>,
    /// Whether the spec's fallback to `mgdt` was taken at this step.
    pub fallback: bool,
    /// The action distribution actually sampled from (18 numbers).
    pub p_action: Vec<f32>,
    /// The sampled action in the full 18-action set.
    pub action: u32,
    /// The ALE action sent to the emulator (after the minimal-set mapping).
    pub ale_action: i32,
    /// The raw reward of the environment step that followed.
    pub reward: f32,
    /// Whether the episode ended with this step.
    pub done: bool,
}

impl TraceRecord {
    /// The strategy's part of a record; the action and environment fields
    /// start empty (`p_action` empty, zeros, `done` false) for the agent to fill.
    pub fn from_target(
        game: &str,
        strategy: &str,
        episode: u64,
        step: u64,
        target: &Target,
        target_return: i32,
    ) -> TraceRecord {
        TraceRecord {
            game: game.into(),
            strategy: strategy.into(),
            episode,
            step,
            p_model: target.p_model.iter().map(|&v| v as f32).collect(),
            p_target: target.p_target.iter().map(|&v| v as f32).collect(),
            target_return,
            alpha: target.alpha,
            kl: target.kl,
            fallback: target.fallback,
            p_action: Vec::new(),
            action: 0,
            ale_action: 0,
            reward: 0.0,
            done: false,
        }
    }

    /// The record as one line of JSON (no trailing newline).
    pub fn to_json_line(&self) -> String {
        serde_json::to_string(self).expect("a TraceRecord always serialises")
    }
}
