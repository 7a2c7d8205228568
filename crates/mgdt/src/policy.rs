//! The two model passes of one agent step, computing only what the reference's
//! action pick reads (`spec/mgdt.md`, "How the reference picks an action"):
//!
//! 1. the return logits of window timestep 0, which depend on that frame's
//!    patch tokens alone (they attend only to each other), so the first pass
//!    runs those tokens only and keeps their keys and values;
//! 2. after the target return is written into timestep 0, the action logits of
//!    the last timestep: the second pass runs only the later tokens, reusing the
//!    first pass's keys and values, skips the return tokens that
//!    single_return_token drops (they are never keys and no head reads them),
//!    except the last one, whose slot the action head reads, and in the last
//!    block computes the attention output and MLP of that one row only.
//!
//! The results equal the full [`MultiGameDecisionTransformer::forward`] up to
//! f32 summation order (the tests hold them to 1e-5).

use candle_core::{Device, Tensor};

use crate::config::Config;
use crate::error::Result;
use crate::model::{attention_allowed, Inputs, MultiGameDecisionTransformer, MASK_VALUE};

/// The keys and values of the first timestep's patch tokens, per block, kept
/// between the two passes of one step.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    slots: Vec<usize>,
    /// Per block: keys and values `[B, heads, n, key_size]`.
    kv: Vec<(Tensor, Tensor)>,
}

/// Result of the first pass.
#[derive(Debug, Clone)]
pub struct FirstPass {
    /// Return logits of window timestep 0, `[B, num_returns]`.
    pub return_logits: Tensor,
    /// What the second pass reuses.
    pub cache: PrefixCache,
}

/// Token slots of the first pass: the patches of timestep 0.
pub fn first_pass_slots(c: &Config) -> Vec<usize> {
    (0..c.num_patches()).collect()
}

/// Token slots of the second pass: every later slot up to the last timestep's
/// return slot, without the dropped return tokens except that last one.
pub fn second_pass_slots(c: &Config) -> Vec<usize> {
    let keep = crate::model::token_keep(c);
    let last = action_slot(c);
    (c.num_patches()..=last)
        .filter(|&s| keep[s] || s == last)
        .collect()
}

/// The slot whose output the action head reads for the last timestep.
pub fn action_slot(c: &Config) -> usize {
    (c.window - 1) * c.tokens_per_step() + c.num_patches()
}

impl MultiGameDecisionTransformer {
    /// Pass 1 of a step: the return logits of window timestep 0 from its frame.
    ///
    /// `first_frames` holds timestep 0's frame of each window, `[B, H, W, C]`.
    pub fn first_pass(&self, batch: usize, first_frames: &[u8]) -> Result<FirstPass> {
        let c = self.config();
        let slots = first_pass_slots(c);
        let h = self.embed_slots(batch, first_frames, 0, None, &slots)?;
        let out_row = slots.len() - 1; // the last patch
        let (h, kv) = self.run_blocks(h, &slots, None, out_row)?;
        Ok(FirstPass {
            return_logits: self.heads().0.forward(&h)?.squeeze(1)?,
            cache: PrefixCache { slots, kv },
        })
    }

    /// Pass 2 of a step: the action logits of the window's last timestep, `[B,
    /// num_actions]`, for windows whose timestep-0 return holds the target.
    ///
    /// `first` must come from [`Self::first_pass`] over the same windows' first frames.
    pub fn second_pass(&self, x: &Inputs<'_>, first: &FirstPass) -> Result<Tensor> {
        self.check_inputs(x)?;
        let c = self.config();
        let slots = second_pass_slots(c);
        // Timestep 0's patches are in the cache: embed the later frames only.
        let later: Vec<u8> = if c.window > 1 {
            x.observations
                .chunks_exact(c.window * c.frame_len())
                .flat_map(|w| w[c.frame_len()..].iter().copied())
                .collect()
        } else {
            Vec::new()
        };
        let h = self.embed_slots(x.batch, &later, 1, Some(x), &slots)?;
        let (h, _) = self.run_blocks(h, &slots, Some(&first.cache), slots.len() - 1)?;
        Ok(self.heads().1.forward(&h)?.squeeze(1)?)
    }

    /// Runs every block over the rows `h` `[B, n, d]` at token `slots`, after
    /// the cached `prefix` rows; the last block keeps only row `out_row`, whose
    /// final-LayerNorm output is returned `[B, 1, d]` with each block's keys and
    /// values (prefix included).
    fn run_blocks(
        &self,
        mut h: Tensor,
        slots: &[usize],
        prefix: Option<&PrefixCache>,
        out_row: usize,
    ) -> Result<(Tensor, Vec<(Tensor, Tensor)>)> {
        let c = self.config();
        let mut key_slots: Vec<usize> = prefix.map(|p| p.slots.clone()).unwrap_or_default();
        key_slots.extend_from_slice(slots);
        let (allowed, fill) = mask_for(c, slots, &key_slots)?;
        let out_index = Tensor::new(&[out_row as u32], &Device::Cpu)?;
        let last_allowed = allowed.index_select(&out_index, 0)?;
        let last_fill = fill.index_select(&out_index, 0)?;
        let scale = (c.key_size as f64).sqrt();
        let mut kvs = Vec::with_capacity(c.num_layers);
        for (i, block) in self.blocks().iter().enumerate() {
            let (ln_1, attn, ln_2, mlp) = block.parts();
            let [query, key, value, linear] = attn.projections();
            let x = ln_1.forward(&h)?;
            let split = |t: Tensor| -> Result<Tensor> {
                let (b, n, _) = t.dims3()?;
                Ok(t.reshape((b, n, c.num_heads, c.key_size))?
                    .transpose(1, 2)?
                    .contiguous()?)
            };
            let mut k = split(key.forward(&x)?)?;
            let mut v = split(value.forward(&x)?)?;
            if let Some(p) = prefix {
                k = Tensor::cat(&[&p.kv[i].0, &k], 2)?;
                v = Tensor::cat(&[&p.kv[i].1, &v], 2)?;
            }
            let last = i + 1 == c.num_layers;
            let (x, h_in, allowed, fill) = if last {
                (
                    x.narrow(1, out_row, 1)?,
                    h.narrow(1, out_row, 1)?,
                    &last_allowed,
                    &last_fill,
                )
            } else {
                (x, h.clone(), &allowed, &fill)
            };
            let q = split(query.forward(&x)?)?;
            let logits = (q.matmul(&k.t()?.contiguous()?)? / scale)?
                .broadcast_mul(allowed)?
                .broadcast_add(fill)?;
            let w = candle_nn::ops::softmax_last_dim(&logits)?;
            let (b, n, _) = x.dims3()?;
            let o = w
                .matmul(&v)?
                .transpose(1, 2)?
                .reshape((b, n, c.attn_size()))?;
            let h1 = (h_in + linear.forward(&o)?)?;
            h = (&h1 + mlp.forward(&ln_2.forward(&h1)?)?)?;
            kvs.push((k, v));
        }
        Ok((self.final_norm().forward(&h)?, kvs))
    }
}

/// The attention mask restricted to query `slots` x `key_slots`: multiplier and fill.
fn mask_for(c: &Config, slots: &[usize], key_slots: &[usize]) -> Result<(Tensor, Tensor)> {
    let n = c.num_tokens();
    let full = attention_allowed(c);
    let mut mul = Vec::with_capacity(slots.len() * key_slots.len());
    let mut fill = Vec::with_capacity(slots.len() * key_slots.len());
    for &q in slots {
        for &k in key_slots {
            let a = full[q * n + k];
            mul.push(if a { 1f32 } else { 0.0 });
            fill.push(if a { 0f32 } else { MASK_VALUE as f32 });
        }
    }
    let shape = (slots.len(), key_slots.len());
    Ok((
        Tensor::from_vec(mul, shape, &Device::Cpu)?,
        Tensor::from_vec(fill, shape, &Device::Cpu)?,
    ))
}
