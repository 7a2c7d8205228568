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
//!
//! Two implementations of the same passes: on candle tensors here (the
//! unpacked backend), and on plain buffers in `sliced` for the packed
//! backends (every window's rows in one matrix per block, fused key-value
//! matmul, the element-wise work and attention in `ops`, a reused
//! workspace). The parity tests hold both to the reference.

use std::borrow::Cow;
use std::sync::Arc;

use candle_core::{Device, Tensor};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::{attention_allowed, Inputs, MultiGameDecisionTransformer, MASK_VALUE};

/// The keys and values of the first timestep's patch tokens, per block, kept
/// between the two passes of one step.
///
/// Stored per window (shared, immutable), so splitting a batched pass into
/// per-agent passes and joining them again copies no keys or values.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    slots: Vec<usize>,
    layers: usize,
    attn: usize,
    /// Per window: per block its keys then its values, `[L][2][n][attn]`.
    windows: Vec<Arc<Vec<f32>>>,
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
            return Err(Error::Config(format!(
                "the first pass covers {} window(s) of a {}-block model, this pass has {batch} window(s) of a {}-block model",
                self.windows.len(),
                self.layers,
                c.num_layers
            )));
        }
        Ok(())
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
            .ok_or_else(|| Error::Config("FirstPass::concat needs at least one pass".into()))?;
        let same = |c: &PrefixCache| {
            c.slots == first.cache.slots
                && c.layers == first.cache.layers
                && c.attn == first.cache.attn
        };
        if let Some(p) = parts.iter().find(|p| !same(&p.cache)) {
            return Err(Error::Config(format!(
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

impl PrefixCache {
    fn clone_empty(&self) -> PrefixCache {
        PrefixCache {
            slots: self.slots.clone(),
            layers: self.layers,
            attn: self.attn,
            windows: Vec::new(),
        }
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

/// One independent token sequence of a fused model call: what to embed,
/// the cached rows before it, and the row whose output is read.
pub(crate) struct Segment<'a> {
    /// Per window, the frames of timesteps `t_first..` that its patch slots need.
    pub(crate) frames: Cow<'a, [u8]>,
    pub(crate) t_first: usize,
    /// The windows' returns, actions and rewards, when a slot needs them.
    pub(crate) tokens: Option<Inputs<'a>>,
    pub(crate) slots: Vec<usize>,
    pub(crate) prefix: Option<&'a PrefixCache>,
    pub(crate) out_row: usize,
    /// Whether the caller needs this segment's keys and values.
    pub(crate) keep_kv: bool,
}

/// A segment's output: the final-LayerNorm output of its `out_row` per
/// window, `[B, d]`, and (with `keep_kv`) per window each block's keys and
/// values of its own rows, `[L][2][n][attn_size]`.
pub(crate) struct SegmentOutput {
    pub(crate) h: Vec<f32>,
    pub(crate) kv: Vec<Vec<f32>>,
}

impl MultiGameDecisionTransformer {
    /// Pass 1 of a step: the return logits of window timestep 0 from its frame.
    ///
    /// `first_frames` holds timestep 0's frame of each window, `[B, H, W, C]`.
    pub fn first_pass(&self, batch: usize, first_frames: &[u8]) -> Result<FirstPass> {
        let seg = self.first_pass_segment(batch, first_frames)?;
        let out = self.run_segments(batch, vec![seg])?.remove(0);
        self.finish_first_pass(batch, out)
    }

    /// Pass 2 of a step: the action logits of the window's last timestep, `[B,
    /// num_actions]`, for windows whose timestep-0 return holds the target.
    ///
    /// `first` must come from [`Self::first_pass`] over the same windows' first frames.
    pub fn second_pass(&self, x: &Inputs<'_>, first: &FirstPass) -> Result<Tensor> {
        let seg = self.second_pass_segment(x, first)?;
        let out = self.run_segments(x.batch, vec![seg])?.remove(0);
        self.head_logits(self.heads().1, x.batch, &out.h)
    }

    /// Hands a first pass the caller is done with back to the model: the
    /// key-value buffers no other copy of `first` still shares are reused by
    /// the next pass of a packed backend, so a steady stream of steps does
    /// not allocate them anew (3.7 MB per window for the 200M model).
    pub fn recycle(&self, first: FirstPass) {
        if self.pool().is_none() {
            return; // the candle path allocates its own
        }
        let Ok(mut ws) = self.workspace().lock() else {
            return; // a pass panicked: nothing worth reusing
        };
        for w in first.cache.windows {
            if ws.kv_free.len() >= crate::sliced::KV_FREE_MAX {
                break;
            }
            if let Ok(v) = Arc::try_unwrap(w) {
                ws.kv_free.push(v);
            }
        }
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
        let mut out = self.run_segments(x.batch, segs)?;
        let next = out.pop().expect("two segments");
        let this = out.pop().expect("two segments");
        Ok((
            self.head_logits(self.heads().1, x.batch, &this.h)?,
            self.finish_first_pass(x.batch, next)?,
        ))
    }

    fn first_pass_segment<'a>(&self, batch: usize, first_frames: &'a [u8]) -> Result<Segment<'a>> {
        let c = self.config();
        if batch == 0 || first_frames.len() != batch * c.frame_len() {
            return Err(Error::Input {
                name: "first_frames",
                problem: format!(
                    "expected {batch} frames of {} values, found {} values",
                    c.frame_len(),
                    first_frames.len()
                ),
            });
        }
        let slots = first_pass_slots(c);
        Ok(Segment {
            frames: Cow::Borrowed(first_frames),
            t_first: 0,
            tokens: None,
            out_row: slots.len() - 1, // the last patch
            slots,
            prefix: None,
            keep_kv: true,
        })
    }

    /// `head` over rows `[B, d]`, as a `[B, n]` tensor.
    fn head_logits(&self, head: &crate::model::Linear, batch: usize, h: &[f32]) -> Result<Tensor> {
        let n = head.bias().dim(0)?;
        let mut out = vec![0f32; batch * n];
        head.forward_rows(h, batch, &mut out)?;
        Ok(Tensor::from_vec(out, (batch, n), &Device::Cpu)?)
    }

    fn finish_first_pass(&self, batch: usize, out: SegmentOutput) -> Result<FirstPass> {
        Ok(FirstPass {
            return_logits: self.head_logits(self.heads().0, batch, &out.h)?,
            cache: PrefixCache {
                slots: first_pass_slots(self.config()),
                layers: self.config().num_layers,
                attn: self.config().attn_size(),
                windows: out.kv.into_iter().map(Arc::new).collect(),
            },
        })
    }

    fn second_pass_segment<'a>(&self, x: &Inputs<'a>, first: &'a FirstPass) -> Result<Segment<'a>> {
        self.check_inputs(x)?;
        let c = self.config();
        first.cache.check(c, x.batch)?;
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
            frames: Cow::Owned(later),
            t_first: 1,
            tokens: Some(*x),
            out_row: slots.len() - 1,
            slots,
            prefix: Some(&first.cache),
            keep_kv: false,
        })
    }

    /// Runs every block over independent segments at once: the weight
    /// matmuls see all segments' rows together, attention stays within each
    /// segment (and its cached prefix). The last block keeps only each
    /// segment's `out_row`.
    fn run_segments(&self, batch: usize, segs: Vec<Segment<'_>>) -> Result<Vec<SegmentOutput>> {
        if self.pool().is_some() {
            return self.run_segments_packed(batch, &segs);
        }
        self.run_segments_candle(batch, segs)
    }

    /// [`Self::run_segments`] on candle tensors (the unpacked reference path).
    fn run_segments_candle(
        &self,
        batch: usize,
        segs: Vec<Segment<'_>>,
    ) -> Result<Vec<SegmentOutput>> {
        let c = self.config();
        let (nh, ks) = (c.num_heads, c.key_size);
        let scale = (c.key_size as f64).sqrt();
        let lens: Vec<usize> = segs.iter().map(|s| s.slots.len()).collect();
        let offsets = offsets(&lens);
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
        let hs = segs
            .iter()
            .map(|s| self.embed_slots(batch, &s.frames, s.t_first, s.tokens.as_ref(), &s.slots))
            .collect::<Result<Vec<_>>>()?;
        let mut h = Tensor::cat(&hs, 1)?;
        let split = |t: Tensor| -> Result<Tensor> {
            let (b, n, _) = t.dims3()?;
            Ok(t.reshape((b, n, nh, ks))?.transpose(1, 2)?.contiguous()?)
        };
        // [B, n, attn] plain rows <-> [B, heads, n, key_size] tensors.
        let to_heads = |v: &[f32]| -> Result<Tensor> {
            let n = v.len() / (batch * nh * ks);
            Ok(Tensor::from_slice(v, (batch, n, nh, ks), &Device::Cpu)?
                .transpose(1, 2)?
                .contiguous()?)
        };
        let to_rows = |t: &Tensor| -> Result<Vec<f32>> {
            Ok(t.transpose(1, 2)?.contiguous()?.flatten_all()?.to_vec1()?)
        };
        // Per segment and window: [L][2][n][attn].
        let mut kvs: Vec<Vec<Vec<f32>>> = segs
            .iter()
            .map(|s| {
                let n = if s.keep_kv { s.slots.len() } else { 0 };
                vec![Vec::with_capacity(c.num_layers * 2 * n * c.attn_size()); batch]
            })
            .collect();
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
                let own_k = k_all.narrow(2, offsets[j], lens[j])?;
                let own_v = v_all.narrow(2, offsets[j], lens[j])?;
                if s.keep_kv {
                    let per = lens[j] * c.attn_size();
                    let (k, v) = (to_rows(&own_k)?, to_rows(&own_v)?);
                    for (w, dst) in kvs[j].iter_mut().enumerate() {
                        dst.extend_from_slice(&k[w * per..(w + 1) * per]);
                        dst.extend_from_slice(&v[w * per..(w + 1) * per]);
                    }
                }
                let (k, v) = match s.prefix {
                    Some(p) => {
                        let (mut pk, mut pv) = (Vec::new(), Vec::new());
                        for w in 0..batch {
                            let (k, v) = p.layer(w, i);
                            pk.extend_from_slice(k);
                            pv.extend_from_slice(v);
                        }
                        (
                            Tensor::cat(&[&to_heads(&pk)?, &own_k], 2)?,
                            Tensor::cat(&[&to_heads(&pv)?, &own_v], 2)?,
                        )
                    }
                    None => (own_k, own_v),
                };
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
            }
            let o = Tensor::cat(&outs, 1)?;
            let h1 = (h_in + linear.forward(&o)?)?;
            h = (&h1 + mlp.forward(&ln_2.forward(&h1)?)?)?;
        }
        if c.num_layers == 0 {
            let rows: Vec<u32> = segs
                .iter()
                .zip(&offsets)
                .map(|(s, o)| (o + s.out_row) as u32)
                .collect();
            h = h.index_select(&Tensor::from_vec(rows, segs.len(), &Device::Cpu)?, 1)?;
        }
        let h = self.final_norm().forward(&h)?;
        kvs.into_iter()
            .enumerate()
            .map(|(j, kv)| {
                Ok(SegmentOutput {
                    h: h.narrow(1, j, 1)?.flatten_all()?.to_vec1()?,
                    kv,
                })
            })
            .collect()
    }
}

/// Start of each segment's rows within a window's rows.
pub(crate) fn offsets(lens: &[usize]) -> Vec<usize> {
    lens.iter()
        .scan(0, |acc, &n| {
            let o = *acc;
            *acc += n;
            Some(o)
        })
        .collect()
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
