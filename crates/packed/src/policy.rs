//! The passes the engine runs: the full forward, and the two passes of one
//! agent step that compute only what the reference's action pick reads
//! (`spec/mgdt.md`, "How the reference picks an action"):
//!
//! 1. the return logits of window timestep 0, which depend on that frame's
//!    patch tokens alone (they attend only to each other), so the first pass
//!    runs those tokens only and keeps their keys and values;
//! 2. after the target return is written into timestep 0, the action logits of
//!    the last timestep: the second pass runs only the later tokens, reusing the
//!    first pass's keys and values, skips the return tokens that
//!    single_return_token drops (they are never keys and no head reads them),
//!    except the last one, whose slot the action head reads, and in the last
//!    block computes that one row only.
//!
//! The results equal the full forward up to f32 summation order (the parity
//! tests hold both to the reference).

use std::borrow::Cow;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use mgdt::{Error, Inputs, Outputs, Result};
use mgdt_kernels::Epilogue::Store;
use mgdt_kernels::{Input, Output, PackedLinear};

use crate::cache::{FirstPass, PrefixCache};
use crate::model::PackedModel;
use crate::segments::{Segment, SegmentOutput};
use crate::workspace::KV_FREE_MAX;

impl PackedModel {
    /// The full forward pass: the three heads for every timestep, as
    /// [`mgdt::MultiGameDecisionTransformer::forward`] computes them.
    pub fn forward(&self, x: &Inputs<'_>) -> Result<Outputs> {
        let c = &self.config;
        x.check(c)?;
        let (b, t, d) = (x.batch, c.window, c.d_model);
        let l = &self.layout;
        // Read rows: every timestep's return slot, then action, then reward.
        let mut reads: Vec<usize> = (0..t).map(|t| l.return_read_slot(t)).collect();
        reads.extend((0..t).map(|t| l.action_read_slot(t)));
        reads.extend((0..t).filter_map(|t| l.reward_read_slot(t)));
        let seg = Segment {
            frames: Cow::Borrowed(x.observations),
            t_first: 0,
            tokens: Some(*x),
            slots: l.all_slots(),
            prefix: None,
            reads: reads.clone(),
            keep_kv: false,
        };
        let out = self.run_segments(b, &[seg])?.remove(0);
        let nr = reads.len();
        // Head `k` (0 return, 1 action, 2 reward) over its rows of every window.
        let head = |k: usize, layer: &PackedLinear| -> Result<Tensor> {
            let rows: Vec<f32> = (0..b)
                .flat_map(|w| {
                    let at = (w * nr + k * t) * d;
                    out.h[at..at + t * d].iter().copied()
                })
                .collect();
            let n = layer.n();
            let mut v = vec![0f32; b * t * n];
            layer.run(Input::Rows(&rows), Output::Rows(&mut v), Store, &self.pool);
            Ok(Tensor::from_vec(v, (b, t, n), &Device::Cpu)?)
        };
        Ok(Outputs {
            return_logits: head(0, &self.ret)?,
            action_logits: head(1, &self.act)?,
            reward_logits: self.rew.as_ref().map(|r| head(2, r)).transpose()?,
        })
    }

    /// Pass 1 of a step: the return logits of window timestep 0 from its frame.
    ///
    /// `first_frames` holds timestep 0's frame of each window, `[B, H, W, C]`.
    pub fn first_pass(&self, batch: usize, first_frames: &[u8]) -> Result<FirstPass> {
        let seg = self.first_pass_segment(batch, first_frames)?;
        let out = self.run_segments(batch, &[seg])?.remove(0);
        self.finish_first_pass(batch, out)
    }

    /// Pass 2 of a step: the action logits of the window's last timestep, `[B,
    /// num_actions]`, for windows whose timestep-0 return holds the target.
    ///
    /// `first` must come from [`Self::first_pass`] over the same windows' first frames.
    pub fn second_pass(&self, x: &Inputs<'_>, first: &FirstPass) -> Result<Tensor> {
        let seg = self.second_pass_segment(x, first)?;
        let out = self.run_segments(x.batch, &[seg])?.remove(0);
        self.head_logits(&self.act, x.batch, &out.h)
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
        let segs = [
            self.second_pass_segment(x, first)?,
            self.first_pass_segment(x.batch, next_first_frames)?,
        ];
        let mut out = self.run_segments(x.batch, &segs)?;
        let next = out.pop().expect("two segments");
        let this = out.pop().expect("two segments");
        Ok((
            self.head_logits(&self.act, x.batch, &this.h)?,
            self.finish_first_pass(x.batch, next)?,
        ))
    }

    /// Hands a first pass the caller is done with back to the model: the
    /// key-value buffers no other copy of `first` still shares are reused by
    /// the next pass, so a steady stream of steps does not allocate them
    /// anew (3.7 MB per window for the 200M model).
    pub fn recycle(&self, first: FirstPass) {
        let Ok(mut ws) = self.workspace.lock() else {
            return; // a pass panicked: nothing worth reusing
        };
        for w in first.cache.windows {
            if ws.kv_free.len() >= KV_FREE_MAX {
                break;
            }
            if let Ok(v) = Arc::try_unwrap(w) {
                ws.kv_free.push(v);
            }
        }
    }

    fn first_pass_segment<'a>(&self, batch: usize, first_frames: &'a [u8]) -> Result<Segment<'a>> {
        let c = &self.config;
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
        let slots = self.layout.first_pass_slots();
        Ok(Segment {
            frames: Cow::Borrowed(first_frames),
            t_first: 0,
            tokens: None,
            reads: vec![slots.len() - 1], // the last patch
            slots,
            prefix: None,
            keep_kv: true,
        })
    }

    fn second_pass_segment<'a>(&self, x: &Inputs<'a>, first: &'a FirstPass) -> Result<Segment<'a>> {
        let c = &self.config;
        x.check(c)?;
        first.cache.check(c, x.batch)?;
        let slots = self.layout.second_pass_slots();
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
            reads: vec![slots.len() - 1], // the last action read slot
            slots,
            prefix: Some(&first.cache),
            keep_kv: false,
        })
    }

    /// `head` over rows `[B, d]`, as a `[B, n]` tensor.
    fn head_logits(&self, head: &PackedLinear, batch: usize, h: &[f32]) -> Result<Tensor> {
        let n = head.n();
        let mut out = vec![0f32; batch * n];
        head.run(Input::Rows(h), Output::Rows(&mut out), Store, &self.pool);
        Ok(Tensor::from_vec(out, (batch, n), &Device::Cpu)?)
    }

    fn finish_first_pass(&self, batch: usize, out: SegmentOutput) -> Result<FirstPass> {
        let c = &self.config;
        Ok(FirstPass {
            return_logits: self.head_logits(&self.ret, batch, &out.h)?,
            cache: PrefixCache {
                slots: self.layout.first_pass_slots(),
                layers: c.num_layers,
                attn: c.attn_size(),
                windows: out.kv.into_iter().map(Arc::new).collect(),
            },
        })
    }
}
