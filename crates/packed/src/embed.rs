//! Token rows straight from the embedding tables, into the pass's buffer.

use mgdt::model::extract_patches;
use mgdt::{Config, Error, Inputs, Result, Token};
use mgdt_kernels::{Epilogue, Input, Output};

use crate::model::PackedModel;
use crate::workspace::grow;

/// Where a segment's token rows go in a buffer shared by several segments:
/// window `w`'s `i`-th row is `w * per_window + offset + i`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RowLayout {
    pub(crate) per_window: usize,
    pub(crate) offset: usize,
}

impl PackedModel {
    /// Writes the embedded token rows of `slots` (ascending) of each of
    /// `batch` windows into `out`: window `w`'s `i`-th slot goes to row `w *
    /// rows.per_window + rows.offset + i`. Position embeddings are added and
    /// dropped return tokens are zero.
    ///
    /// `frames` holds, per window, the frames of timesteps `t_first..` (as
    /// many as it has) that the patch slots need; `tokens` holds the full
    /// `[B, T]` returns, actions and rewards when a slot needs them.
    /// `scratch` holds the patches and their projections between calls.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn embed_rows(
        &self,
        batch: usize,
        frames: &[u8],
        t_first: usize,
        tokens: Option<&Inputs<'_>>,
        slots: &[usize],
        out: &mut [f32],
        rows: RowLayout,
        scratch: &mut (Vec<f32>, Vec<f32>),
    ) -> Result<()> {
        let c = &self.config;
        let (t, d, p) = (c.window, c.d_model, c.num_patches());
        let tab = &self.embed;
        let nt = frames.len() / (batch * c.frame_len());
        let (patches, projected) = scratch;
        if nt > 0 {
            extract_patches(c, frames, patches);
            let n = batch * nt * p;
            grow(projected, n * d);
            let out = Output::Rows(&mut projected[..n * d]);
            tab.image_emb
                .run(Input::Rows(patches), out, Epilogue::Store, &self.pool);
        }
        for w in 0..batch {
            for (i, &s) in slots.iter().enumerate() {
                let row = (w * rows.per_window + rows.offset + i) * d;
                let dst = &mut out[row..row + d];
                if !self.layout.kept(s) {
                    dst.fill(0.0);
                    continue;
                }
                let pos = &tab.positional[s * d..(s + 1) * d];
                let x = || {
                    tokens.ok_or_else(|| {
                        Error::Runtime(format!("token slot {s} needs returns, actions and rewards"))
                    })
                };
                let (table, id) = match self.layout.token(s) {
                    Token::Patch { t: ts, index: j } => {
                        let src = ((w * nt + ts - t_first) * p + j) * d;
                        let patch = &projected[src..src + d];
                        let ipe = &tab.image_pos_enc[j * d..(j + 1) * d];
                        for k in 0..d {
                            dst[k] = (patch[k] + ipe[k]) + pos[k];
                        }
                        continue;
                    }
                    Token::Return(ts) => (&tab.ret, c.return_token(x()?.returns[w * t + ts])),
                    Token::Action(ts) => (&tab.act, x()?.actions[w * t + ts] as usize),
                    Token::Reward(ts) => {
                        let rew = tab.rew.as_ref().ok_or_else(|| {
                            Error::Runtime(format!(
                                "slot {s} holds a reward, the model has no reward table"
                            ))
                        })?;
                        (rew, Config::reward_token(x()?.rewards[w * t + ts]))
                    }
                };
                let emb = &table[id * d..(id + 1) * d];
                for k in 0..d {
                    dst[k] = emb[k] + pos[k];
                }
            }
        }
        Ok(())
    }
}
