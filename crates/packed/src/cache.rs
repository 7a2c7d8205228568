//! What the first pass of an agent step leaves for the second: the return
//! logits of timestep 0 and the keys and values of its patch tokens.

use std::sync::Arc;

use candle_core::Tensor;
use mgdt::{Config, Error, Result};

/// The keys and values of the first timestep's patch tokens, per block, kept
/// between the two passes of one step.
///
/// Stored per window (shared, immutable), so splitting a batched pass into
/// per-agent passes and joining them again copies no keys or values.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    pub(crate) slots: Vec<usize>,
    pub(crate) layers: usize,
    pub(crate) attn: usize,
    /// Per window: per block its keys then its values, `[L][2][n][attn]`.
    pub(crate) windows: Vec<Arc<Vec<f32>>>,
}

impl PrefixCache {
    /// The token slots whose keys and values are cached.
    pub fn slots(&self) -> &[usize] {
        &self.slots
    }

    /// Keys and values of window `w` in block `layer`, each `[n, attn_size]`.
    pub(crate) fn layer(&self, w: usize, layer: usize) -> (&[f32], &[f32]) {
        let per = self.slots.len() * self.attn;
        let base = layer * 2 * per;
        let v = &self.windows[w];
        (&v[base..base + per], &v[base + per..base + 2 * per])
    }

    /// Checks that this cache belongs to a pass over `batch` windows of `c`.
    pub(crate) fn check(&self, c: &Config, batch: usize) -> Result<()> {
        if self.windows.len() != batch || self.layers != c.num_layers || self.attn != c.attn_size()
        {
            return Err(Error::Runtime(format!(
                "the first pass covers {} window(s) of a {}-block model, this pass has {batch} window(s) of a {}-block model",
                self.windows.len(),
                self.layers,
                c.num_layers
            )));
        }
        Ok(())
    }

    fn clone_empty(&self) -> PrefixCache {
        PrefixCache {
            slots: self.slots.clone(),
            layers: self.layers,
            attn: self.attn,
            windows: Vec::new(),
        }
    }
}

/// Result of the first pass.
#[derive(Debug, Clone)]
pub struct FirstPass {
    /// Return logits of window timestep 0, `[B, num_returns]`.
    pub return_logits: Tensor,
    /// What the second pass reuses.
    pub cache: PrefixCache,
}

impl FirstPass {
    /// Number of windows.
    pub fn batch(&self) -> Result<usize> {
        Ok(self.return_logits.dim(0)?)
    }

    /// Splits a batched pass into one pass per window (to cache them per agent).
    pub fn split(&self) -> Result<Vec<FirstPass>> {
        (0..self.batch()?)
            .map(|i| {
                Ok(FirstPass {
                    return_logits: self.return_logits.narrow(0, i, 1)?,
                    cache: PrefixCache {
                        windows: vec![self.cache.windows[i].clone()],
                        ..self.cache.clone_empty()
                    },
                })
            })
            .collect()
    }

    /// Joins per-window passes (of the same model) into one batched pass.
    pub fn concat(parts: &[&FirstPass]) -> Result<FirstPass> {
        let first = parts
            .first()
            .ok_or_else(|| Error::Runtime("FirstPass::concat needs at least one pass".into()))?;
        let same = |c: &PrefixCache| {
            c.slots == first.cache.slots
                && c.layers == first.cache.layers
                && c.attn == first.cache.attn
        };
        if let Some(p) = parts.iter().find(|p| !same(&p.cache)) {
            return Err(Error::Runtime(format!(
                "FirstPass::concat: passes of different models ({} and {} blocks)",
                first.cache.layers, p.cache.layers
            )));
        }
        let logits: Vec<&Tensor> = parts.iter().map(|p| &p.return_logits).collect();
        Ok(FirstPass {
            return_logits: Tensor::cat(&logits, 0)?,
            cache: PrefixCache {
                windows: parts
                    .iter()
                    .flat_map(|p| p.cache.windows.iter().cloned())
                    .collect(),
                ..first.cache.clone_empty()
            },
        })
    }
}
