//! The entry point: load the weights once, hand out agents.

use std::path::Path;
use std::sync::Arc;

use mgdt::{Config, Inputs, MultiGameDecisionTransformer, Weights};
use mgdt_packed::{FirstPass, Kernel, PackedModel, Precision};
use rollout::games::{self, Game};
use rollout::window::Window;

use crate::error::{Error, Result};
use crate::policy::{Action, AgentSpec, Decision, PolicyState};

/// Which implementation runs the model: the candle reference
/// ([`MultiGameDecisionTransformer`]) or the packed engine
/// ([`PackedModel`]). The choice lives here, in the crate that holds both,
/// so that `mgdt` stays the candle model alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulBackend {
    /// candle's own matmul on the weights as stored (the plain reference
    /// path: each policy pass is a full forward read at the rows it needs).
    Candle,
    /// The weights packed once at load for the `mgdt-kernels` kernels:
    /// `F32` is exact (AMX on operands split into three bf16 parts where
    /// the CPU has AMX, else AVX-512, else AVX2 + FMA, else a portable
    /// kernel), `Bf16` is the fast mode (bf16 weights and activations, f32
    /// accumulation; AMX where the CPU has it). On AMX the agent step's
    /// attention (the policy passes) multiplies in bf16 too: queries,
    /// keys, softmax weights and values rounded, the softmax in f32;
    /// without AMX it stays f32. `Int8` is the int8 mode: the transformer
    /// blocks' matmuls on int8 weights (per output channel) and
    /// int8 activations (per row) with exact i32 sums; the patch
    /// embedding, the heads, LayerNorm, softmax, attention and the residual
    /// stream stay f32.
    Packed {
        /// Arithmetic of the matmuls.
        precision: Precision,
        /// Worker threads (0: one per available core).
        threads: usize,
    },
}

impl MatmulBackend {
    /// The exact packed backend on every core.
    ///
    /// ```
    /// use mtro_engine::{MatmulBackend, Precision};
    /// assert_eq!(
    ///     MatmulBackend::exact(),
    ///     MatmulBackend::Packed { precision: Precision::F32, threads: 0 }
    /// );
    /// ```
    pub fn exact() -> Self {
        MatmulBackend::Packed {
            precision: Precision::F32,
            threads: 0,
        }
    }
}

/// The loaded model, shared by any number of agents (`Clone` is cheap: an
/// `Arc`; `Send + Sync`).
#[derive(Clone)]
pub struct Engine {
    model: Arc<Model>,
}

/// The model an engine runs: the packed engine, or the candle reference,
/// on which each policy pass is a full forward pass read at the rows it needs.
enum Model {
    Reference(Box<MultiGameDecisionTransformer>),
    Packed(Box<PackedModel>),
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("config", self.config())
            .finish()
    }
}

impl Engine {
    /// Loads converted weights (`tools/convert_checkpoint.py` output) in
    /// exact mode (f32 on the packed kernels).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_weights(&Weights::load(path)?)
    }

    /// Loads converted weights with the matmuls on `backend` (e.g. the bf16
    /// fast mode: `MatmulBackend::Packed { precision: Precision::Bf16, threads: 0 }`).
    pub fn load_with(path: impl AsRef<Path>, backend: MatmulBackend) -> Result<Self> {
        Self::with_backend(&Weights::load(path)?, backend)
    }

    /// Builds the engine from weights already in memory, in exact mode.
    pub fn from_weights(weights: &Weights) -> Result<Self> {
        Self::with_backend(weights, MatmulBackend::exact())
    }

    /// Builds the engine from weights already in memory, on `backend`.
    pub fn with_backend(weights: &Weights, backend: MatmulBackend) -> Result<Self> {
        let c = weights.config();
        if (c.image_height, c.image_width, c.image_channels)
            != (
                rollout::preprocess::MODEL_FRAME_SIZE,
                rollout::preprocess::MODEL_FRAME_SIZE,
                1,
            )
        {
            return Err(Error::Usage(format!(
                "the agent feeds 84 x 84 grayscale frames, but the model expects {} x {} x {}",
                c.image_height, c.image_width, c.image_channels
            )));
        }
        let model = match backend {
            MatmulBackend::Candle => {
                Model::Reference(Box::new(MultiGameDecisionTransformer::new(weights)?))
            }
            MatmulBackend::Packed { precision, threads } => {
                Model::Packed(Box::new(PackedModel::new(weights, precision, threads)?))
            }
        };
        Ok(Self {
            model: Arc::new(model),
        })
    }

    /// A randomly initialised model of `config` (smoke runs, benchmarks; its
    /// scores mean nothing).
    pub fn random(config: &Config, seed: u64) -> Result<Self> {
        Self::from_weights(&Weights::random(config, seed)?)
    }

    /// The model's config.
    pub fn config(&self) -> &Config {
        match &*self.model {
            Model::Reference(m) => m.config(),
            Model::Packed(m) => m.config(),
        }
    }

    /// The packed model (tensors in, tensors out), unless the engine runs
    /// on the candle reference.
    pub fn packed(&self) -> Option<&PackedModel> {
        match &*self.model {
            Model::Packed(m) => Some(m.as_ref()),
            Model::Reference(_) => None,
        }
    }

    /// The kernel the weight matmuls run on (`None` on the candle reference).
    pub fn kernel(&self) -> Option<Kernel> {
        self.packed().map(PackedModel::kernel)
    }

    /// The return grid of the model (`return_min`, `num_returns`).
    pub fn return_grid(&self) -> mtro::ReturnGrid {
        mtro::ReturnGrid {
            return_min: self.config().return_min,
            num_returns: self.config().num_returns,
        }
    }

    /// A game by its MGDT name (error with close matches otherwise).
    pub fn game(&self, name: &str) -> Result<&'static Game> {
        Ok(games::lookup(name)?)
    }

    /// A fresh policy state for `spec` (what [`Agent`](crate::Agent) and the rollout agent
    /// hold; with [`Self::decide`], for loops that keep their own windows,
    /// such as `mgdt-bench`'s timed steps).
    pub fn policy_state(&self, spec: &AgentSpec) -> Result<PolicyState> {
        let game = self.game(&spec.game)?;
        let strategy = spec.strategy.build(game, self.return_grid())?;
        Ok(PolicyState::new(game, strategy, spec.seed, spec.sampling))
    }

    /// The reference's action pick for a batch of windows, one model call
    /// per pass: the return logits of timestep 0 (all returns zero), a target
    /// return from each state's strategy, then the last timestep's action
    /// logits with that return in timestep 0, and the top-percentile action
    /// draw. `states[i]` belongs to `windows[i]`. [`Engine::step_batch`](crate::Engine::step_batch) is
    /// this plus the agents' preprocessing; `mgdt-bench` times this call.
    pub fn decide(
        &self,
        windows: &[&Window],
        states: &mut [&mut PolicyState],
    ) -> Result<Vec<Decision>> {
        let c = self.config();
        let (b, t, fl) = (windows.len(), c.window, c.frame_len());
        if b == 0 || states.len() != b {
            return Err(Error::Usage(format!(
                "decide needs one state per window and at least one window, got {b} windows and {} states",
                states.len()
            )));
        }
        let mut observations = Vec::with_capacity(b * t * fl);
        let mut actions = Vec::with_capacity(b * t);
        let mut rewards = Vec::with_capacity(b * t);
        for w in windows {
            if w.len() != t {
                return Err(Error::Usage(format!(
                    "window of {} timesteps, the model's window is {t}",
                    w.len()
                )));
            }
            observations.extend_from_slice(w.frames());
            actions.extend(w.actions().iter().map(|&a| i32::from(a)));
            rewards.extend_from_slice(w.rewards());
        }
        let mut returns = vec![0i32; b * t];
        let zero = Inputs {
            batch: b,
            observations: &observations,
            returns: &returns,
            actions: &actions,
            rewards: &rewards,
        };
        let (return_logits, first) = self.pass_one(windows, states, &zero)?;

        let mut targets = Vec::with_capacity(b);
        for (i, state) in states.iter_mut().enumerate() {
            state.step += 1;
            let target = state.strategy.target_distribution(&return_logits[i])?;
            let r = target.sample_return(&mut state.rng)?;
            // Only timestep 0's return is read by the released model
            // (single_return_token); a model that reads them all gets the
            // same target at every timestep.
            let n = if c.single_return_token { 1 } else { t };
            returns[i * t..i * t + n].fill(r);
            targets.push((target, r));
        }
        let inputs = Inputs {
            batch: b,
            observations: &observations,
            returns: &returns,
            actions: &actions,
            rewards: &rewards,
        };
        let action_logits = self.pass_two(windows, states, &inputs, first)?;

        let mut out = Vec::with_capacity(b);
        for (i, ((target, target_return), logits)) in
            targets.into_iter().zip(action_logits).enumerate()
        {
            let state = &mut states[i];
            let s = state.sampling;
            let p_action =
                mtro::action::action_distribution(&logits, s.action_inv_temp, s.top_percentile)?;
            let full = mtro::action::sample_action(&p_action, &mut state.rng)? as u8;
            out.push(Decision {
                step: state.step,
                return_logits: return_logits[i].clone(),
                target,
                target_return,
                action_logits: logits,
                p_action,
                action: Action::for_game(state.game, full),
            });
        }
        Ok(out)
    }

    /// Pass 1 over windows whose returns are all zero (`x`): per window the
    /// return logits of timestep 0 and, on the packed engine, the first pass
    /// the second reuses.
    fn pass_one(
        &self,
        windows: &[&Window],
        states: &mut [&mut PolicyState],
        x: &Inputs<'_>,
    ) -> Result<(Vec<Vec<f32>>, Option<FirstPass>)> {
        let m = match &*self.model {
            Model::Reference(m) => {
                return Ok((timestep_rows(&m.forward(x)?.return_logits, 0)?, None));
            }
            Model::Packed(m) => m,
        };
        // Reuse what the previous step computed for this window's first
        // frame where it can; run the rest in one call.
        let cached: Vec<Option<FirstPass>> = windows
            .iter()
            .zip(states.iter_mut())
            .map(|(w, s)| match s.next_first.take() {
                Some((frame, fp)) if frame.as_slice() == w.frame(0) => Some(fp),
                _ => None,
            })
            .collect();
        let missing: Vec<usize> = (0..windows.len())
            .filter(|&i| cached[i].is_none())
            .collect();
        let mut fresh = if missing.is_empty() {
            Vec::new()
        } else {
            let frames: Vec<u8> = missing
                .iter()
                .flat_map(|&i| windows[i].frame(0).iter().copied())
                .collect();
            m.first_pass(missing.len(), &frames)?.split()?
        }
        .into_iter();
        let per_window: Vec<FirstPass> = cached
            .into_iter()
            .map(|c| c.or_else(|| fresh.next()))
            .collect::<Option<_>>()
            .ok_or_else(|| Error::Runtime("first pass count mismatch".into()))?;
        let first = FirstPass::concat(&per_window.iter().collect::<Vec<_>>())?;
        // `first` now shares every window's keys and values: once it is
        // recycled after pass 2 they are the model's to reuse.
        drop(per_window);
        let logits = first.return_logits.to_vec2().map_err(mgdt::Error::from)?;
        Ok((logits, Some(first)))
    }

    /// Pass 2 over windows with the target returns in (`x`): per window the
    /// last timestep's action logits. On the packed engine it is fused with
    /// the next step's pass 1 over timestep 1's frame (the next window's
    /// timestep 0), so the weights stream once per step.
    fn pass_two(
        &self,
        windows: &[&Window],
        states: &mut [&mut PolicyState],
        x: &Inputs<'_>,
        first: Option<FirstPass>,
    ) -> Result<Vec<Vec<f32>>> {
        let t = self.config().window;
        let (m, first) = match (&*self.model, first) {
            (Model::Reference(m), _) => {
                return timestep_rows(&m.forward(x)?.action_logits, t - 1);
            }
            (Model::Packed(m), Some(first)) => (m, first),
            (Model::Packed(_), None) => {
                return Err(Error::Runtime(
                    "the packed engine's pass 2 needs pass 1".into(),
                ))
            }
        };
        let action_logits = if t > 1 {
            let next_frames: Vec<u8> = windows
                .iter()
                .flat_map(|w| w.frame(1).iter().copied())
                .collect();
            let (logits, next) = m.second_pass_and_next_first(x, &first, &next_frames)?;
            for ((w, s), fp) in windows.iter().zip(states.iter_mut()).zip(next.split()?) {
                s.next_first = Some((w.frame(1).to_vec(), fp));
            }
            logits
        } else {
            m.second_pass(x, &first)?
        };
        let action_logits = action_logits.to_vec2().map_err(mgdt::Error::from)?;
        m.recycle(first);
        Ok(action_logits)
    }
}

/// Timestep `ts` of `[B, T, n]` logits, one row per window.
fn timestep_rows(logits: &candle_core::Tensor, ts: usize) -> Result<Vec<Vec<f32>>> {
    let rows = logits
        .narrow(1, ts, 1)
        .and_then(|l| l.squeeze(1))
        .and_then(|l| l.to_vec2());
    Ok(rows.map_err(mgdt::Error::from)?)
}
