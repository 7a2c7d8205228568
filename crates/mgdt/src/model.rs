//! The reference forward pass on candle, one struct per Haiku module of the
//! reference (module names in the doc comments), as `spec/mgdt.md`
//! describes it. The fast path of the agent step is the packed engine
//! (crate `mgdt-packed`); this one serves the parity tests, `mgdt-forward`
//! and the "candle" benchmark column.

use candle_core::{Device, Tensor, D};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::layout::TokenLayout;
use crate::weights::{Weights, EMBED, ROOT, SEQUENCE};

/// LayerNorm epsilon of the reference (Haiku's default is 1e-5 with
/// `create_scale` and `create_offset`).
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// The value masked attention logits are set to (the reference uses -1e30, not -inf).
pub const MASK_VALUE: f64 = -1e30;

/// `hk.Linear`: `y = x @ w + b`, with `w` stored `[in, out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    w: Tensor,
    b: Tensor,
}

impl Linear {
    fn load(weights: &Weights, module: &str) -> Result<Self> {
        Ok(Self {
            w: weights.get(&format!("{module}/w"))?.clone(),
            b: weights.get(&format!("{module}/b"))?.clone(),
        })
    }

    /// Applies the layer over the last axis of `x` (any leading shape).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let inner = dims[dims.len() - 1];
        let y = x
            .reshape((rows, inner))?
            .matmul(&self.w)?
            .broadcast_add(&self.b)?;
        let mut out = dims;
        *out.last_mut().expect("non-empty dims") = self.w.dim(1)?;
        Ok(y.reshape(out)?)
    }

    /// The weight matrix `[in, out]`.
    pub fn weight(&self) -> &Tensor {
        &self.w
    }

    /// The bias `[out]`.
    pub fn bias(&self) -> &Tensor {
        &self.b
    }
}

/// `hk.LayerNorm(axis=-1, create_scale=True, create_offset=True, eps=1e-5)`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    scale: Tensor,
    offset: Tensor,
}

impl LayerNorm {
    fn load(weights: &Weights, module: &str) -> Result<Self> {
        Ok(Self {
            scale: weights.get(&format!("{module}/scale"))?.clone(),
            offset: weights.get(&format!("{module}/offset"))?.clone(),
        })
    }

    /// Normalises over the last axis, then scales and offsets.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centered = x.broadcast_sub(&mean)?;
        let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centered.broadcast_div(&(var + LAYER_NORM_EPS)?.sqrt()?)?;
        Ok(normed
            .broadcast_mul(&self.scale)?
            .broadcast_add(&self.offset)?)
    }

    /// The learned scale.
    pub fn scale(&self) -> &Tensor {
        &self.scale
    }

    /// The learned offset.
    pub fn offset(&self) -> &Tensor {
        &self.offset
    }
}

/// `hN_attn`: multi-head attention with query/key/value projections (with
/// bias) and the output projection `linear`.
#[derive(Debug, Clone)]
pub struct Attention {
    query: Linear,
    key: Linear,
    value: Linear,
    linear: Linear,
    num_heads: usize,
    key_size: usize,
}

impl Attention {
    fn load(weights: &Weights, module: &str, c: &Config) -> Result<Self> {
        Ok(Self {
            query: Linear::load(weights, &format!("{module}/query"))?,
            key: Linear::load(weights, &format!("{module}/key"))?,
            value: Linear::load(weights, &format!("{module}/value"))?,
            linear: Linear::load(weights, &format!("{module}/linear"))?,
            num_heads: c.num_heads,
            key_size: c.key_size,
        })
    }

    /// `[B, N, heads * key_size]` to `[B, heads, N, key_size]`.
    fn heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        Ok(x.reshape((b, n, self.num_heads, self.key_size))?
            .transpose(1, 2)?
            .contiguous()?)
    }

    /// Self-attention of `x` `[B, N, d]` under `allowed` `[N, N]` (1 where a
    /// query may see a key, 0 elsewhere) and `masked_fill` (`MASK_VALUE`
    /// where `allowed` is 0, else 0).
    pub fn forward(&self, x: &Tensor, allowed: &Tensor, masked_fill: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let q = self.heads(&self.query.forward(x)?)?;
        let k = self.heads(&self.key.forward(x)?)?;
        let v = self.heads(&self.value.forward(x)?)?;
        let logits = (q.matmul(&k.t()?.contiguous()?)? / (self.key_size as f64).sqrt())?;
        // Where the mask is off the logit is *set* to MASK_VALUE, as the reference does.
        let logits = logits.broadcast_mul(allowed)?.broadcast_add(masked_fill)?;
        let weights = candle_nn::ops::softmax_last_dim(&logits)?;
        let out =
            weights
                .matmul(&v)?
                .transpose(1, 2)?
                .reshape((b, n, self.num_heads * self.key_size))?;
        self.linear.forward(&out)
    }

    /// The query, key, value and output projections.
    pub fn projections(&self) -> [&Linear; 4] {
        [&self.query, &self.key, &self.value, &self.linear]
    }
}

/// `hN_mlp`: `linear` (d -> 4d), tanh-approximated GELU, `linear_1` (4d -> d).
#[derive(Debug, Clone)]
pub struct Mlp {
    linear: Linear,
    linear_1: Linear,
}

impl Mlp {
    fn load(weights: &Weights, module: &str) -> Result<Self> {
        Ok(Self {
            linear: Linear::load(weights, &format!("{module}/linear"))?,
            linear_1: Linear::load(weights, &format!("{module}/linear_1"))?,
        })
    }

    /// Applies the MLP over the last axis (candle's `gelu` is the tanh
    /// approximation the reference uses).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.linear_1.forward(&self.linear.forward(x)?.gelu()?)
    }

    /// The two layers.
    pub fn layers(&self) -> [&Linear; 2] {
        [&self.linear, &self.linear_1]
    }
}

/// One pre-LayerNorm transformer block: `h += attn(ln_1(h)); h += mlp(ln_2(h))`.
#[derive(Debug, Clone)]
pub struct Block {
    ln_1: LayerNorm,
    attn: Attention,
    ln_2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    fn load(weights: &Weights, i: usize, c: &Config) -> Result<Self> {
        let h = format!("{SEQUENCE}/h{i}");
        Ok(Self {
            ln_1: LayerNorm::load(weights, &format!("{h}_ln_1"))?,
            attn: Attention::load(weights, &format!("{h}_attn"), c)?,
            ln_2: LayerNorm::load(weights, &format!("{h}_ln_2"))?,
            mlp: Mlp::load(weights, &format!("{h}_mlp"))?,
        })
    }

    /// Runs the block over `h` `[B, N, d]`.
    pub fn forward(&self, h: &Tensor, allowed: &Tensor, masked_fill: &Tensor) -> Result<Tensor> {
        let h = (h + self
            .attn
            .forward(&self.ln_1.forward(h)?, allowed, masked_fill)?)?;
        Ok((&h + self.mlp.forward(&self.ln_2.forward(&h)?)?)?)
    }

    /// The block's parts, in order: `ln_1`, `attn`, `ln_2`, `mlp`.
    pub fn parts(&self) -> (&LayerNorm, &Attention, &LayerNorm, &Mlp) {
        (&self.ln_1, &self.attn, &self.ln_2, &self.mlp)
    }
}

/// `~_embed_inputs` plus the position embeddings: frames, returns, actions and
/// rewards to the token sequence.
#[derive(Debug, Clone)]
pub struct Embeddings {
    /// The 14 x 14 stride-14 patch convolution as a matmul over flattened
    /// `[kh, kw, in]` patches.
    image_emb: Linear,
    /// `[P, d]`.
    image_pos_enc: Tensor,
    returns: Tensor,
    actions: Tensor,
    rewards: Option<Tensor>,
    /// `[N, d]`.
    positional: Tensor,
    /// `[N, 1]`: 1 for kept slots, 0 for dropped return tokens.
    keep: Tensor,
}

impl Embeddings {
    fn load(weights: &Weights, c: &Config, layout: &TokenLayout) -> Result<Self> {
        let patch_in = c.patch_size * c.patch_size * c.image_channels;
        let conv = weights.get(&format!("{EMBED}/image_emb/w"))?;
        let n = layout.num_tokens();
        let keep: Vec<f32> = (0..n)
            .map(|s| f32::from(u8::from(layout.kept(s))))
            .collect();
        Ok(Self {
            image_emb: Linear {
                w: conv.reshape((patch_in, c.d_model))?,
                b: weights.get(&format!("{EMBED}/image_emb/b"))?.clone(),
            },
            image_pos_enc: weights
                .get(&format!("{ROOT}/image_pos_enc"))?
                .reshape((c.num_patches(), c.d_model))?,
            returns: weights.get(&format!("{EMBED}/embed/embeddings"))?.clone(),
            actions: weights.get(&format!("{EMBED}/embed_1/embeddings"))?.clone(),
            rewards: if c.predict_reward {
                Some(weights.get(&format!("{EMBED}/embed_2/embeddings"))?.clone())
            } else {
                None
            },
            positional: weights
                .get(&format!("{ROOT}/positional_embeddings"))?
                .clone(),
            keep: Tensor::from_vec(keep, (n, 1), &Device::Cpu)?,
        })
    }

    /// The token sequence `[B, N, d]` of checked inputs: per timestep the
    /// projected patches plus `image_pos_enc`, then the return, action and
    /// reward embeddings; then the position embeddings; dropped return
    /// tokens zeroed.
    fn forward(&self, c: &Config, x: &Inputs<'_>) -> Result<Tensor> {
        let (b, t, p, d) = (x.batch, c.window, c.num_patches(), c.d_model);
        let mut patches = Vec::new();
        extract_patches(c, x.observations, &mut patches);
        let patch_in = patches.len() / (b * t * p);
        let patches = Tensor::from_vec(patches, (b * t * p, patch_in), &Device::Cpu)?;
        let frames = self
            .image_emb
            .forward(&patches)?
            .reshape((b, t, p, d))?
            .broadcast_add(&self.image_pos_enc)?;
        let lookup = |table: &Tensor, ids: Vec<u32>| -> Result<Tensor> {
            let ids = Tensor::from_vec(ids, b * t, &Device::Cpu)?;
            Ok(table.index_select(&ids, 0)?.reshape((b, t, 1, d))?)
        };
        let mut parts = vec![
            frames,
            lookup(
                &self.returns,
                x.returns
                    .iter()
                    .map(|&r| c.return_token(r) as u32)
                    .collect(),
            )?,
            lookup(&self.actions, x.actions.iter().map(|&a| a as u32).collect())?,
        ];
        if let Some(rewards) = &self.rewards {
            let ids = x.rewards.iter().map(|&r| Config::reward_token(r) as u32);
            parts.push(lookup(rewards, ids.collect())?);
        }
        let tokens = Tensor::cat(&parts, 2)?.reshape((b, t * c.tokens_per_step(), d))?;
        Ok(tokens
            .broadcast_add(&self.positional)?
            .broadcast_mul(&self.keep)?)
    }

    /// The patch projection (`image_emb`, as a `[patch values, d]` layer).
    pub fn image_emb(&self) -> &Linear {
        &self.image_emb
    }

    /// The per-patch position encoding `[P, d]`.
    pub fn image_pos_enc(&self) -> &Tensor {
        &self.image_pos_enc
    }

    /// The return, action and (with `predict_reward`) reward tables, `[classes, d]`.
    pub fn tables(&self) -> (&Tensor, &Tensor, Option<&Tensor>) {
        (&self.returns, &self.actions, self.rewards.as_ref())
    }

    /// The learned position embedding of every token slot, `[N, d]`.
    pub fn positional_embeddings(&self) -> &Tensor {
        &self.positional
    }
}

/// A batch of windows, as flat row-major slices.
///
/// Shapes (B = batch, T = the model's window): `observations` u8
/// `[B, T, H, W, C]`, `returns`, `actions` `[B, T]`, `rewards` `[B, T]`.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// Number of windows.
    pub batch: usize,
    /// Frames, `[B, T, H, W, C]` u8 (scaled by 1/255 inside the model).
    pub observations: &'a [u8],
    /// Returns-to-go (clipped and clamped to the return grid by the model).
    pub returns: &'a [i32],
    /// Actions in the full action set.
    pub actions: &'a [i32],
    /// Raw environment rewards (encoded by sign).
    pub rewards: &'a [f32],
}

impl Inputs<'_> {
    /// Checks shapes and ranges against the model config `c`.
    pub fn check(&self, c: &Config) -> Result<()> {
        let bt = self.batch * c.window;
        let check = |name: &'static str, found: usize, want: usize, what: &str| {
            if found == want {
                Ok(())
            } else {
                Err(Error::Input {
                    name,
                    problem: format!("expected {want} values ({what}), found {found}"),
                })
            }
        };
        if self.batch == 0 {
            return Err(Error::Input {
                name: "observations",
                problem: "batch must be at least 1".into(),
            });
        }
        let shape = format!(
            "[{}, {}, {}, {}, {}]",
            self.batch, c.window, c.image_height, c.image_width, c.image_channels
        );
        check(
            "observations",
            self.observations.len(),
            bt * c.frame_len(),
            &shape,
        )?;
        let bt_shape = format!("[{}, {}]", self.batch, c.window);
        check("returns", self.returns.len(), bt, &bt_shape)?;
        check("actions", self.actions.len(), bt, &bt_shape)?;
        check("rewards", self.rewards.len(), bt, &bt_shape)?;
        if let Some(a) = self
            .actions
            .iter()
            .find(|&&a| a < 0 || a as usize >= c.num_actions)
        {
            return Err(Error::Input {
                name: "actions",
                problem: format!("action {a} is outside 0..{}", c.num_actions),
            });
        }
        if let Some(r) = self.rewards.iter().find(|r| !r.is_finite()) {
            return Err(Error::Input {
                name: "rewards",
                problem: format!("reward {r} is not finite"),
            });
        }
        Ok(())
    }
}

/// The three heads' logits for every timestep of every window.
#[derive(Debug, Clone)]
pub struct Outputs {
    /// `[B, T, num_returns]`, read at each timestep's last patch slot.
    pub return_logits: Tensor,
    /// `[B, T, num_actions]`, read at each timestep's return slot.
    pub action_logits: Tensor,
    /// `[B, T, num_rewards]`, read at each timestep's action slot (absent
    /// without `predict_reward`).
    pub reward_logits: Option<Tensor>,
}

/// The Multi-Game Decision Transformer (`decision_transformer`).
///
/// ```
/// use mgdt::{Config, Inputs, MultiGameDecisionTransformer, Weights};
/// let config = Config::tiny();
/// let model = MultiGameDecisionTransformer::new(&Weights::random(&config, 7)?)?;
/// let t = config.window;
/// let obs = vec![0u8; t * config.frame_len()];
/// let (ret, act, rew) = (vec![0i32; t], vec![0i32; t], vec![0f32; t]);
/// let out = model.forward(&Inputs { batch: 1, observations: &obs, returns: &ret, actions: &act, rewards: &rew })?;
/// assert_eq!(out.action_logits.dims(), &[1, t, 18]);
/// # Ok::<(), mgdt::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct MultiGameDecisionTransformer {
    config: Config,
    layout: TokenLayout,
    embed: Embeddings,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    ret_linear: Linear,
    act_linear: Linear,
    rew_linear: Option<Linear>,
    /// `[N, N]`, 1 where a query may attend to a key.
    allowed: Tensor,
    /// `[N, N]`, MASK_VALUE where `allowed` is 0, else 0.
    masked_fill: Tensor,
}

impl MultiGameDecisionTransformer {
    /// Builds the model from checked weights.
    pub fn new(weights: &Weights) -> Result<Self> {
        let c = weights.config().clone();
        let layout = TokenLayout::new(&c);
        let blocks = (0..c.num_layers)
            .map(|i| Block::load(weights, i, &c))
            .collect::<Result<Vec<_>>>()?;
        let n = layout.num_tokens();
        let all = layout.all_slots();
        let allowed = layout.mask(&all, &all);
        let mask = |on: f32, off: f32| -> Result<Tensor> {
            let v = allowed.iter().map(|&a| if a { on } else { off }).collect();
            Ok(Tensor::from_vec(v, (n, n), &Device::Cpu)?)
        };
        Ok(Self {
            embed: Embeddings::load(weights, &c, &layout)?,
            blocks,
            ln_f: LayerNorm::load(weights, &format!("{SEQUENCE}/ln_f"))?,
            ret_linear: Linear::load(weights, &format!("{ROOT}/ret_linear"))?,
            act_linear: Linear::load(weights, &format!("{ROOT}/act_linear"))?,
            rew_linear: if c.predict_reward {
                Some(Linear::load(weights, &format!("{ROOT}/rew_linear"))?)
            } else {
                None
            },
            allowed: mask(1.0, 0.0)?,
            masked_fill: mask(0.0, MASK_VALUE as f32)?,
            layout,
            config: c,
        })
    }

    /// The model's config.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The token layout and attention rule of a window.
    pub fn layout(&self) -> &TokenLayout {
        &self.layout
    }

    /// The embeddings.
    pub fn embeddings(&self) -> &Embeddings {
        &self.embed
    }

    /// The transformer blocks.
    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    /// The return, action and (optional) reward heads.
    pub fn heads(&self) -> (&Linear, &Linear, Option<&Linear>) {
        (&self.ret_linear, &self.act_linear, self.rew_linear.as_ref())
    }

    /// The final LayerNorm `ln_f`.
    pub fn final_norm(&self) -> &LayerNorm {
        &self.ln_f
    }

    /// Embeds a batch into the token sequence `[B, N, d]` (position embeddings
    /// added, dropped return tokens zeroed).
    pub fn embed(&self, x: &Inputs<'_>) -> Result<Tensor> {
        x.check(&self.config)?;
        self.embed.forward(&self.config, x)
    }

    /// The full forward pass: the three heads for every timestep.
    pub fn forward(&self, x: &Inputs<'_>) -> Result<Outputs> {
        let mut h = self.embed(x)?;
        for block in &self.blocks {
            h = block.forward(&h, &self.allowed, &self.masked_fill)?;
        }
        let h = self.ln_f.forward(&h)?;
        let t = self.config.window;
        let read = |slot: &dyn Fn(usize) -> usize, head: &Linear| -> Result<Tensor> {
            let slots: Vec<u32> = (0..t).map(|t| slot(t) as u32).collect();
            let slots = Tensor::from_vec(slots, t, &Device::Cpu)?;
            head.forward(&h.index_select(&slots, 1)?)
        };
        let l = &self.layout;
        Ok(Outputs {
            return_logits: read(&|t| l.return_read_slot(t), &self.ret_linear)?,
            action_logits: read(&|t| l.action_read_slot(t), &self.act_linear)?,
            reward_logits: match (&self.rew_linear, l.reward_read_slot(0)) {
                (Some(head), Some(_)) => Some(read(
                    &|t| l.reward_read_slot(t).expect("reward slots"),
                    head,
                )?),
                _ => None,
            },
        })
    }
}

/// Flattens each frame of `observations` into row-major patches of `[kh,
/// kw, c]` values scaled by 1/255, into `out` (cleared first): the input
/// rows of the patch projection, in [`crate::Token::Patch`] order.
pub fn extract_patches(c: &Config, observations: &[u8], out: &mut Vec<f32>) {
    let (h, w, ch, ps) = (
        c.image_height,
        c.image_width,
        c.image_channels,
        c.patch_size,
    );
    let (rows, cols) = (h / ps, w / ps);
    out.clear();
    for frame in observations.chunks_exact(c.frame_len()) {
        for pr in 0..rows {
            for pc in 0..cols {
                for y in pr * ps..(pr + 1) * ps {
                    let start = (y * w + pc * ps) * ch;
                    out.extend(
                        frame[start..start + ps * ch]
                            .iter()
                            .map(|&v| v as f32 / 255.0),
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::Token;

    /// The token layout's slot kinds match the order the embedding
    /// concatenates them in.
    #[test]
    fn embedding_order_matches_the_layout() {
        let c = Config::tiny();
        let l = TokenLayout::new(&c);
        let tps = c.tokens_per_step();
        assert_eq!(l.token(0), Token::Patch { t: 0, index: 0 });
        assert_eq!(l.token(c.num_patches()), Token::Return(0));
        assert_eq!(l.token(tps + c.num_patches() + 1), Token::Action(1));
        assert_eq!(l.token(tps - 1), Token::Reward(0));
    }
}
