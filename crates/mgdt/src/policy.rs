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
                        slots: self.cache.slots.clone(),
                        kv: self
                            .cache
                            .kv
                            .iter()
                            .map(|(k, v)| {
                                Ok((
                                    k.narrow(0, i, 1)?.contiguous()?,
                                    v.narrow(0, i, 1)?.contiguous()?,
                                ))
                            })
                            .collect::<Result<_>>()?,
                    },
                })
            })
            .collect()
    }

    /// Joins per-window passes (of the same model) into one batched pass.
    pub fn concat(parts: &[&FirstPass]) -> Result<FirstPass> {
        let first = parts.first().ok_or_else(|| {
            crate::Error::Config("FirstPass::concat needs at least one pass".into())
        })?;
        let logits: Vec<&Tensor> = parts.iter().map(|p| &p.return_logits).collect();
        let kv = (0..first.cache.kv.len())
            .map(|l| {
                let ks: Vec<&Tensor> = parts.iter().map(|p| &p.cache.kv[l].0).collect();
                let vs: Vec<&Tensor> = parts.iter().map(|p| &p.cache.kv[l].1).collect();
                Ok((Tensor::cat(&ks, 0)?, Tensor::cat(&vs, 0)?))
            })
            .collect::<Result<_>>()?;
        Ok(FirstPass {
            return_logits: Tensor::cat(&logits, 0)?,
            cache: PrefixCache {
                slots: first.cache.slots.clone(),
                kv,
            },
        })
    }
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

/// One independent token sequence of a fused model call: its rows, their
/// token slots, the cached rows before them, and the row whose output is read.
struct Segment<'a> {
    h: Tensor,
    slots: Vec<usize>,
    prefix: Option<&'a PrefixCache>,
    out_row: usize,
}

/// A segment's output: the final-LayerNorm output of its `out_row`, `[B, 1, d]`,
/// and each block's keys and values (prefix included).
type SegmentOutput = (Tensor, Vec<(Tensor, Tensor)>);

impl MultiGameDecisionTransformer {
    /// Pass 1 of a step: the return logits of window timestep 0 from its frame.
    ///
    /// `first_frames` holds timestep 0's frame of each window, `[B, H, W, C]`.
    pub fn first_pass(&self, batch: usize, first_frames: &[u8]) -> Result<FirstPass> {
        let seg = self.first_pass_segment(batch, first_frames)?;
        let (h, kv) = self.run_segments(vec![seg])?.remove(0);
        self.finish_first_pass(h, kv)
    }

    /// Pass 2 of a step: the action logits of the window's last timestep, `[B,
    /// num_actions]`, for windows whose timestep-0 return holds the target.
    ///
    /// `first` must come from [`Self::first_pass`] over the same windows' first frames.
    pub fn second_pass(&self, x: &Inputs<'_>, first: &FirstPass) -> Result<Tensor> {
        let seg = self.second_pass_segment(x, first)?;
        let (h, _) = self.run_segments(vec![seg])?.remove(0);
        Ok(self.heads().1.forward(&h)?.squeeze(1)?)
    }

    /// Pass 2 of this step fused with pass 1 of the next: the next window's
    /// timestep-0 frame is this window's timestep-1 frame, already known, and
    /// its patch tokens are independent of everything else, so their rows
    /// ride along in this pass's matmuls and the weights stream from memory
    /// once per step instead of twice. `next_first_frames` holds timestep 1's
    /// frame of each window; the numbers equal a separate
    /// [`Self::first_pass`] over those frames.
    pub fn second_pass_and_next_first(
        &self,
        x: &Inputs<'_>,
        first: &FirstPass,
        next_first_frames: &[u8],
    ) -> Result<(Tensor, FirstPass)> {
        let segs = vec![
            self.second_pass_segment(x, first)?,
            self.first_pass_segment(x.batch, next_first_frames)?,
        ];
        let mut out = self.run_segments(segs)?;
        let (h_next, kv_next) = out.pop().expect("two segments");
        let (h, _) = out.pop().expect("two segments");
        Ok((
            self.heads().1.forward(&h)?.squeeze(1)?,
            self.finish_first_pass(h_next, kv_next)?,
        ))
    }

    fn first_pass_segment(&self, batch: usize, first_frames: &[u8]) -> Result<Segment<'static>> {
        let slots = first_pass_slots(self.config());
        Ok(Segment {
            h: self.embed_slots(batch, first_frames, 0, None, &slots)?,
            out_row: slots.len() - 1, // the last patch
            slots,
            prefix: None,
        })
    }

    fn finish_first_pass(&self, h: Tensor, kv: Vec<(Tensor, Tensor)>) -> Result<FirstPass> {
        Ok(FirstPass {
            return_logits: self.heads().0.forward(&h)?.squeeze(1)?,
            cache: PrefixCache {
                slots: first_pass_slots(self.config()),
                kv,
            },
        })
    }

    fn second_pass_segment<'a>(&self, x: &Inputs<'_>, first: &'a FirstPass) -> Result<Segment<'a>> {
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
        Ok(Segment {
            h: self.embed_slots(x.batch, &later, 1, Some(x), &slots)?,
            out_row: slots.len() - 1,
            slots,
            prefix: Some(&first.cache),
        })
    }

    /// Runs every block over independent segments at once: the weight
    /// matmuls see all segments' rows together, attention stays within each
    /// segment (and its cached prefix). The last block keeps only each
    /// segment's `out_row`.
    fn run_segments(&self, segs: Vec<Segment<'_>>) -> Result<Vec<SegmentOutput>> {
        let c = self.config();
        let scale = (c.key_size as f64).sqrt();
        let lens: Vec<usize> = segs.iter().map(|s| s.slots.len()).collect();
        let offsets: Vec<usize> = lens
            .iter()
            .scan(0, |acc, &n| {
                let o = *acc;
                *acc += n;
                Some(o)
            })
            .collect();
        let mut masks = Vec::with_capacity(segs.len());
        for s in &segs {
            let mut key_slots: Vec<usize> = s.prefix.map(|p| p.slots.clone()).unwrap_or_default();
            key_slots.extend_from_slice(&s.slots);
            let (allowed, fill) = mask_for(c, &s.slots, &key_slots)?;
            let out_index = Tensor::new(&[s.out_row as u32], &Device::Cpu)?;
            let last = (
                allowed.index_select(&out_index, 0)?,
                fill.index_select(&out_index, 0)?,
            );
            masks.push(((allowed, fill), last));
        }
        let hs: Vec<&Tensor> = segs.iter().map(|s| &s.h).collect();
        let mut h = Tensor::cat(&hs, 1)?;
        let split = |t: Tensor| -> Result<Tensor> {
            let (b, n, _) = t.dims3()?;
            Ok(t.reshape((b, n, c.num_heads, c.key_size))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let mut kvs: Vec<Vec<(Tensor, Tensor)>> =
            vec![Vec::with_capacity(c.num_layers); segs.len()];
        for (i, block) in self.blocks().iter().enumerate() {
            let (ln_1, attn, ln_2, mlp) = block.parts();
            let [query, key, value, linear] = attn.projections();
            let x = ln_1.forward(&h)?;
            let k_all = split(key.forward(&x)?)?;
            let v_all = split(value.forward(&x)?)?;
            let last = i + 1 == c.num_layers;
            let (x_q, h_in) = if last {
                let rows: Vec<u32> = segs
                    .iter()
                    .zip(&offsets)
                    .map(|(s, o)| (o + s.out_row) as u32)
                    .collect();
                let rows = Tensor::from_vec(rows, segs.len(), &Device::Cpu)?;
                (x.index_select(&rows, 1)?, h.index_select(&rows, 1)?)
            } else {
                (x, h)
            };
            let q_all = split(query.forward(&x_q)?)?;
            let mut outs = Vec::with_capacity(segs.len());
            for (j, s) in segs.iter().enumerate() {
                let mut k = k_all.narrow(2, offsets[j], lens[j])?;
                let mut v = v_all.narrow(2, offsets[j], lens[j])?;
                if let Some(p) = s.prefix {
                    k = Tensor::cat(&[&p.kv[i].0, &k], 2)?;
                    v = Tensor::cat(&[&p.kv[i].1, &v], 2)?;
                }
                let (q, (allowed, fill)) = if last {
                    (q_all.narrow(2, j, 1)?, &masks[j].1)
                } else {
                    (q_all.narrow(2, offsets[j], lens[j])?, &masks[j].0)
                };
                let logits = (q.matmul(&k.t()?.contiguous()?)? / scale)?
                    .broadcast_mul(allowed)?
                    .broadcast_add(fill)?;
                let w = candle_nn::ops::softmax_last_dim(&logits)?;
                let (b, _, n, _) = q.dims4()?;
                outs.push(w.matmul(&v.contiguous()?)?.transpose(1, 2)?.reshape((
                    b,
                    n,
                    c.attn_size(),
                ))?);
                kvs[j].push((k, v));
            }
            let o = Tensor::cat(&outs, 1)?;
            let h1 = (h_in + linear.forward(&o)?)?;
            h = (&h1 + mlp.forward(&ln_2.forward(&h1)?)?)?;
        }
        let h = self.final_norm().forward(&h)?;
        kvs.into_iter()
            .enumerate()
            .map(|(j, kv)| Ok((h.narrow(1, j, 1)?, kv)))
            .collect()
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
