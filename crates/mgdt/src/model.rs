//! The forward pass, one struct per block of the reference (Haiku module
//! names in the doc comments), as `spec/mgdt.md` describes it.

use std::sync::Arc;

use candle_core::{Device, Tensor, D};
pub use mgdt_kernels::Epilogue;
pub use mgdt_kernels::Precision;
use mgdt_kernels::{Kernel, PackedLinear, Pool};

/// `w` (`[k, n]`) and `b` packed for `kernel`.
fn packed_linear(w: &[f32], b: &[f32], k: usize, n: usize, kernel: Kernel) -> Result<PackedLinear> {
    PackedLinear::with_kernel(w, Some(b), k, n, kernel).map_err(|e| Error::Config(e.to_string()))
}

use crate::config::Config;
use crate::error::{Error, Result};
use crate::weights::{Weights, EMBED, ROOT, SEQUENCE};

/// LayerNorm epsilon of the reference (Haiku's default is 1e-5 with
/// `create_scale` and `create_offset`).
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// The value masked attention logits are set to (the reference uses -1e30, not -inf).
pub const MASK_VALUE: f64 = -1e30;

/// How the weight matmuls of the model run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulBackend {
    /// candle's own matmul on the weights as stored (the plain reference path).
    Candle,
    /// The weights packed once at load for the `mgdt-kernels` kernels:
    /// `F32` is exact (AMX on operands split into three bf16 parts where
    /// the CPU has AMX, else AVX-512, else AVX2 + FMA, else a portable
    /// kernel), `Bf16` is
    /// the fast mode (bf16 weights and activations, f32
    /// accumulation; AMX where the CPU has it). On AMX the agent step's
    /// attention (the policy passes) multiplies in bf16 too: queries,
    /// keys, softmax weights and values rounded, the softmax in f32;
    /// without AMX it stays f32.
    Packed {
        /// Arithmetic of the matmuls.
        precision: Precision,
        /// Worker threads (0: one per available core).
        threads: usize,
    },
}

impl MatmulBackend {
    /// The exact packed backend on every core.
    pub fn exact() -> Self {
        MatmulBackend::Packed {
            precision: Precision::F32,
            threads: 0,
        }
    }
}

#[derive(Clone)]
struct Packed {
    linear: Arc<PackedLinear>,
    pool: Arc<Pool>,
}

impl std::fmt::Debug for Packed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.linear.fmt(f)
    }
}

/// `hk.Linear`: `y = x @ w + b`, with `w` stored `[in, out]`.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `None` once the layer is packed: the packed copy is then the only
    /// one kept, so a packed model holds its weights once.
    w: Option<Tensor>,
    b: Tensor,
    packed: Option<Packed>,
}

impl Linear {
    fn load(weights: &Weights, module: &str) -> Result<Self> {
        Ok(Self {
            w: Some(weights.get(&format!("{module}/w"))?.clone()),
            b: weights.get(&format!("{module}/b"))?.clone(),
            packed: None,
        })
    }

    /// The candle weights (present unless packed or fused into another layer).
    fn w(&self) -> Result<&Tensor> {
        self.w.as_ref().ok_or_else(|| {
            Error::Config("a packed layer's candle weights were released at packing".into())
        })
    }

    fn pack(&mut self, kernel: Kernel, pool: &Arc<Pool>) -> Result<()> {
        let (k, n) = self.w()?.dims2()?;
        let w: Vec<f32> = self.w()?.flatten_all()?.to_vec1()?;
        let b: Vec<f32> = self.b.to_vec1()?;
        self.packed = Some(Packed {
            linear: Arc::new(packed_linear(&w, &b, k, n, kernel)?),
            pool: pool.clone(),
        });
        self.w = None;
        Ok(())
    }

    /// Applies the layer over the last axis of `x` (any leading shape).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(p) = &self.packed {
            let (dims, v) = self.forward_packed(x, p)?;
            return Ok(Tensor::from_vec(v, dims, &Device::Cpu)?);
        }
        let dims = x.dims().to_vec();
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let inner = dims[dims.len() - 1];
        let y = x
            .reshape((rows, inner))?
            .matmul(self.w()?)?
            .broadcast_add(&self.b)?;
        let mut out = dims;
        *out.last_mut().expect("non-empty dims") = self.w()?.dim(1)?;
        Ok(y.reshape(out)?)
    }

    /// `out[m, out] = x[m, in] @ w + b` on plain row-major slices: the packed
    /// kernel where the layer is packed, else candle's matmul.
    pub fn forward_rows(&self, x: &[f32], m: usize, out: &mut [f32]) -> Result<()> {
        self.forward_rows_with(x, m, out, Epilogue::Store)
    }

    /// [`Self::forward_rows`], then `epi` on the way out: the GELU, or an add
    /// into `out` (the residual stream), without another pass over `out`.
    pub fn forward_rows_with(
        &self,
        x: &[f32],
        m: usize,
        out: &mut [f32],
        epi: Epilogue,
    ) -> Result<()> {
        if let Some(p) = &self.packed {
            p.linear.forward_with(x, m, out, &p.pool, epi);
            return Ok(());
        }
        let (k, n) = self.w()?.dims2()?;
        let y: Vec<f32> = Tensor::from_slice(x, (m, k), &Device::Cpu)?
            .matmul(self.w()?)?
            .broadcast_add(&self.b)?
            .flatten_all()?
            .to_vec1()?;
        let out = &mut out[..m * n];
        match epi {
            Epilogue::Store => out.copy_from_slice(&y),
            Epilogue::Gelu => {
                for (o, v) in out.iter_mut().zip(y) {
                    *o = mgdt_kernels::gelu_tanh(v);
                }
            }
            Epilogue::AddTo => {
                for (o, v) in out.iter_mut().zip(y) {
                    *o += v;
                }
            }
        }
        Ok(())
    }

    /// The packed layer, where the backend packed it.
    pub(crate) fn packed(&self) -> Option<&PackedLinear> {
        self.packed.as_ref().map(|p| &*p.linear)
    }

    /// The packed kernel's output as a plain vector, with its shape.
    fn forward_packed(&self, x: &Tensor, p: &Packed) -> Result<(Vec<usize>, Vec<f32>)> {
        let mut dims = x.dims().to_vec();
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let n = p.linear.n();
        let xs: Vec<f32> = x.flatten_all()?.to_vec1()?;
        let mut out = vec![0f32; rows * n];
        p.linear.forward(&xs, rows, &mut out, &p.pool);
        *dims.last_mut().expect("non-empty dims") = n;
        Ok((dims, out))
    }

    /// The weight matrix `[in, out]`; `None` once packed (the kernel's
    /// layout is then the only copy).
    pub fn weight(&self) -> Option<&Tensor> {
        self.w.as_ref()
    }

    /// The bias `[out]`.
    pub fn bias(&self) -> &Tensor {
        &self.b
    }

    /// The kernel the layer runs on, when packed.
    pub fn kernel(&self) -> Option<mgdt_kernels::Kernel> {
        self.packed.as_ref().map(|p| p.linear.kernel())
    }
}

/// `hk.LayerNorm(axis=-1, create_scale=True, create_offset=True, eps=1e-5)`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    scale: Tensor,
    offset: Tensor,
    /// The same numbers as plain vectors, for the packed passes.
    pub(crate) scale_v: Vec<f32>,
    pub(crate) offset_v: Vec<f32>,
}

impl LayerNorm {
    fn load(weights: &Weights, module: &str) -> Result<Self> {
        let scale = weights.get(&format!("{module}/scale"))?.clone();
        let offset = weights.get(&format!("{module}/offset"))?.clone();
        Ok(Self {
            scale_v: scale.to_vec1()?,
            offset_v: offset.to_vec1()?,
            scale,
            offset,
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
    /// Packed backends: `key` and `value` as one layer `[in, 2 * attn]`
    /// (keys in the first half), so both come from one pass over the input.
    kv: Option<Packed>,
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
            kv: None,
            num_heads: c.num_heads,
            key_size: c.key_size,
        })
    }

    fn heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        Ok(x.reshape((b, n, self.num_heads, self.key_size))?
            .transpose(1, 2)?
            .contiguous()?)
    }

    fn pack(&mut self, kernel: Kernel, pool: &Arc<Pool>) -> Result<()> {
        self.query.pack(kernel, pool)?;
        self.linear.pack(kernel, pool)?;
        let (k, n) = self.key.w()?.dims2()?;
        let (wk, wv): (Vec<f32>, Vec<f32>) = (
            self.key.w()?.flatten_all()?.to_vec1()?,
            self.value.w()?.flatten_all()?.to_vec1()?,
        );
        let mut w = Vec::with_capacity(2 * k * n);
        for r in 0..k {
            w.extend_from_slice(&wk[r * n..(r + 1) * n]);
            w.extend_from_slice(&wv[r * n..(r + 1) * n]);
        }
        let mut b: Vec<f32> = self.key.b.to_vec1()?;
        b.extend(self.value.b.to_vec1::<f32>()?);
        self.kv = Some(Packed {
            linear: Arc::new(packed_linear(&w, &b, k, 2 * n, kernel)?),
            pool: pool.clone(),
        });
        // The fused layer replaces both.
        self.key.w = None;
        self.value.w = None;
        Ok(())
    }

    /// The fused key-value layer of the packed backends.
    pub(crate) fn packed_kv(&self) -> Option<&PackedLinear> {
        self.kv.as_ref().map(|p| &*p.linear)
    }

    /// Keys and values of `x` `[B, N, d]`, each `[B, N, attn]`.
    fn key_value(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let Some(p) = &self.kv else {
            return Ok((self.key.forward(x)?, self.value.forward(x)?));
        };
        let (b, n, _) = x.dims3()?;
        let a = p.linear.n() / 2;
        let xs: Vec<f32> = x.flatten_all()?.to_vec1()?;
        let mut out = vec![0f32; b * n * 2 * a];
        p.linear.forward(&xs, b * n, &mut out, &p.pool);
        let kv = Tensor::from_vec(out, (b, n, 2 * a), &Device::Cpu)?;
        Ok((kv.narrow(2, 0, a)?, kv.narrow(2, a, a)?))
    }

    /// Self-attention of `x` `[B, N, d]` under `allowed` `[N, N]` (1 where a
    /// query may see a key, 0 elsewhere).
    pub fn forward(&self, x: &Tensor, allowed: &Tensor, masked_fill: &Tensor) -> Result<Tensor> {
        let (b, n, _) = x.dims3()?;
        let q = self.heads(&self.query.forward(x)?)?;
        let (k, v) = self.key_value(x)?;
        let (k, v) = (self.heads(&k)?, self.heads(&v)?);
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

    /// Applies the MLP over the last axis.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let hidden = match &self.linear.packed {
            // candle's `gelu` is the tanh approximation the reference uses.
            None => self.linear.forward(x)?.gelu()?,
            Some(p) => {
                let (dims, mut v) = self.linear.forward_packed(x, p)?;
                mgdt_kernels::gelu_tanh_inplace(&mut v, &p.pool);
                Tensor::from_vec(v, dims, &Device::Cpu)?
            }
        };
        self.linear_1.forward(&hidden)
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
    positional_embeddings: Tensor,
    /// Plain copies of the tables above, for building token rows directly.
    tables: EmbeddingTables,
}

/// The embedding tables as plain row-major vectors.
#[derive(Debug, Clone)]
struct EmbeddingTables {
    image_pos_enc: Vec<f32>,
    ret: Vec<f32>,
    act: Vec<f32>,
    rew: Option<Vec<f32>>,
    positional: Vec<f32>,
}

impl Embeddings {
    fn load(weights: &Weights, c: &Config) -> Result<Self> {
        let patch_in = c.patch_size * c.patch_size * c.image_channels;
        let conv = weights.get(&format!("{EMBED}/image_emb/w"))?;
        let image_pos_enc = weights
            .get(&format!("{ROOT}/image_pos_enc"))?
            .reshape((c.num_patches(), c.d_model))?;
        let ret_embed = weights.get(&format!("{EMBED}/embed/embeddings"))?.clone();
        let act_embed = weights.get(&format!("{EMBED}/embed_1/embeddings"))?.clone();
        let rew_embed = if c.predict_reward {
            Some(weights.get(&format!("{EMBED}/embed_2/embeddings"))?.clone())
        } else {
            None
        };
        let positional_embeddings = weights
            .get(&format!("{ROOT}/positional_embeddings"))?
            .clone();
        let flat = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1()?) };
        let tables = EmbeddingTables {
            image_pos_enc: flat(&image_pos_enc)?,
            ret: flat(&ret_embed)?,
            act: flat(&act_embed)?,
            rew: rew_embed.as_ref().map(flat).transpose()?,
            positional: flat(&positional_embeddings)?,
        };
        Ok(Self {
            image_emb: Linear {
                w: Some(conv.reshape((patch_in, c.d_model))?),
                b: weights.get(&format!("{EMBED}/image_emb/b"))?.clone(),
                packed: None,
            },
            positional_embeddings,
            tables,
        })
    }

    /// The learned position embedding of every token slot, `[N, d]`.
    pub fn positional_embeddings(&self) -> &Tensor {
        &self.positional_embeddings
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
    backend: MatmulBackend,
    /// The kernels' worker threads (packed backends only).
    pool: Option<Arc<Pool>>,
    /// Reused buffers of the packed policy passes.
    workspace: Arc<std::sync::Mutex<crate::sliced::Workspace>>,
}

impl MultiGameDecisionTransformer {
    /// Builds the model from checked weights, on candle's matmul (the plain
    /// reference path; see [`Self::with_backend`] for the packed kernels).
    pub fn new(weights: &Weights) -> Result<Self> {
        Self::with_backend(weights, MatmulBackend::Candle)
    }

    /// Builds the model with its weight matmuls on `backend`; packing happens
    /// here, once.
    pub fn with_backend(weights: &Weights, backend: MatmulBackend) -> Result<Self> {
        match backend {
            MatmulBackend::Candle => Self::build(weights),
            MatmulBackend::Packed { precision, threads } => Self::with_kernel(
                weights,
                mgdt_kernels::cpu_features().kernel_for(precision),
                threads,
            ),
        }
    }

    /// Builds the model with every weight matmul packed for `kernel` (tests
    /// and benchmarks that pin one kernel; [`Self::with_backend`] picks the
    /// CPU's best).
    pub fn with_kernel(weights: &Weights, kernel: Kernel, threads: usize) -> Result<Self> {
        let mut model = Self::build(weights)?;
        let precision = kernel.precision();
        {
            let ks = model.config.key_size;
            if ks > crate::ops::MAX_KS {
                return Err(Error::Config(format!(
                    "the packed backends support key_size up to {}, the model has {ks}",
                    crate::ops::MAX_KS
                )));
            }
            let pool = match threads {
                0 => Pool::with_default_threads(),
                t => Pool::new(t),
            }
            .map_err(|e| Error::Config(format!("cannot start the matmul worker threads: {e}")))?;
            let pool = Arc::new(pool);
            model.embed.image_emb.pack(kernel, &pool)?;
            for block in &mut model.blocks {
                block.attn.pack(kernel, &pool)?;
                block.mlp.linear.pack(kernel, &pool)?;
                block.mlp.linear_1.pack(kernel, &pool)?;
            }
            model.pool = Some(pool.clone());
            model.ret_linear.pack(kernel, &pool)?;
            model.act_linear.pack(kernel, &pool)?;
            if let Some(r) = &mut model.rew_linear {
                r.pack(kernel, &pool)?;
            }
            model.backend = MatmulBackend::Packed { precision, threads };
        }
        Ok(model)
    }

    /// The backend the weight matmuls run on.
    pub fn backend(&self) -> MatmulBackend {
        self.backend
    }

    /// The kernel pool of a packed backend.
    pub(crate) fn pool(&self) -> Option<&Arc<Pool>> {
        self.pool.as_ref()
    }

    /// The packed passes' reusable buffers.
    pub(crate) fn workspace(&self) -> &std::sync::Mutex<crate::sliced::Workspace> {
        &self.workspace
    }

    fn build(weights: &Weights) -> Result<Self> {
        let c = weights.config().clone();
        let blocks = (0..c.num_layers)
            .map(|i| Block::load(weights, i, &c))
            .collect::<Result<Vec<_>>>()?;
        let n = c.num_tokens();
        let allowed_v = attention_allowed(&c);
        let allowed = Tensor::from_vec(
            allowed_v.iter().map(|&a| f32::from(u8::from(a))).collect(),
            (n, n),
            &Device::Cpu,
        )?;
        let masked_fill = Tensor::from_vec(
            allowed_v
                .iter()
                .map(|&a| if a { 0.0 } else { MASK_VALUE as f32 })
                .collect(),
            (n, n),
            &Device::Cpu,
        )?;
        Ok(Self {
            embed: Embeddings::load(weights, &c)?,
            blocks,
            ln_f: LayerNorm::load(weights, &format!("{SEQUENCE}/ln_f"))?,
            ret_linear: Linear::load(weights, &format!("{ROOT}/ret_linear"))?,
            act_linear: Linear::load(weights, &format!("{ROOT}/act_linear"))?,
            rew_linear: if c.predict_reward {
                Some(Linear::load(weights, &format!("{ROOT}/rew_linear"))?)
            } else {
                None
            },
            allowed,
            masked_fill,
            backend: MatmulBackend::Candle,
            pool: None,
            workspace: Default::default(),
            config: c,
        })
    }

    /// The model's config.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The transformer blocks.
    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    /// Checks input shapes and ranges.
    pub fn check_inputs(&self, x: &Inputs<'_>) -> Result<()> {
        let c = &self.config;
        let bt = x.batch * c.window;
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
        if x.batch == 0 {
            return Err(Error::Input {
                name: "observations",
                problem: "batch must be at least 1".into(),
            });
        }
        let shape = format!(
            "[{}, {}, {}, {}, {}]",
            x.batch, c.window, c.image_height, c.image_width, c.image_channels
        );
        check(
            "observations",
            x.observations.len(),
            bt * c.frame_len(),
            &shape,
        )?;
        let bt_shape = format!("[{}, {}]", x.batch, c.window);
        check("returns", x.returns.len(), bt, &bt_shape)?;
        check("actions", x.actions.len(), bt, &bt_shape)?;
        check("rewards", x.rewards.len(), bt, &bt_shape)?;
        if let Some(a) = x
            .actions
            .iter()
            .find(|&&a| a < 0 || a as usize >= c.num_actions)
        {
            return Err(Error::Input {
                name: "actions",
                problem: format!("action {a} is outside 0..{}", c.num_actions),
            });
        }
        if let Some(r) = x.rewards.iter().find(|r| !r.is_finite()) {
            return Err(Error::Input {
                name: "rewards",
                problem: format!("reward {r} is not finite"),
            });
        }
        Ok(())
    }

    /// Embeds a batch into the token sequence `[B, N, d]` (position embeddings
    /// added, dropped return tokens zeroed).
    pub fn embed(&self, x: &Inputs<'_>) -> Result<Tensor> {
        self.check_inputs(x)?;
        let all: Vec<usize> = (0..self.config.num_tokens()).collect();
        self.embed_slots(x.batch, x.observations, 0, Some(x), &all)
    }

    /// Embeds only the token `slots` (ascending) of each window, `[B, len, d]`.
    ///
    /// `frames` holds, per window, the frames of timesteps `t_first..` (as
    /// many as it has) that the patch slots in `slots` need; `tokens` holds the full
    /// `[B, T]` returns, actions and rewards when a slot needs them.
    pub(crate) fn embed_slots(
        &self,
        batch: usize,
        frames: &[u8],
        t_first: usize,
        tokens: Option<&Inputs<'_>>,
        slots: &[usize],
    ) -> Result<Tensor> {
        let d = self.config.d_model;
        let mut out = vec![0f32; batch * slots.len() * d];
        let mut scratch = (Vec::new(), Vec::new());
        let rows = RowLayout {
            per_window: slots.len(),
            offset: 0,
        };
        self.embed_rows(
            batch,
            frames,
            t_first,
            tokens,
            slots,
            &mut out,
            rows,
            &mut scratch,
        )?;
        Ok(Tensor::from_vec(
            out,
            (batch, slots.len(), d),
            &Device::Cpu,
        )?)
    }

    /// Writes the embedded token rows of `slots` (see [`Self::embed_slots`])
    /// into `out`: window `w`'s `i`-th slot goes to row `w *
    /// rows.per_window + rows.offset + i`. Position embeddings are added and
    /// dropped return tokens are zero. `scratch` holds the patches and their
    /// projections between calls.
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
        let (t, d, p, tps) = (c.window, c.d_model, c.num_patches(), c.tokens_per_step());
        let tab = &self.embed.tables;
        let nt = frames.len() / (batch * c.frame_len());
        let (patches, projected) = scratch;
        if nt > 0 {
            extract_patches(c, frames, patches);
            let n = batch * nt * p;
            grow(projected, n * d);
            self.embed
                .image_emb
                .forward_rows(patches, n, &mut projected[..n * d])?;
        }
        let keep = token_keep(c);
        for w in 0..batch {
            for (i, &s) in slots.iter().enumerate() {
                let row = (w * rows.per_window + rows.offset + i) * d;
                let dst = &mut out[row..row + d];
                if !keep[s] {
                    dst.fill(0.0);
                    continue;
                }
                let (ts, j) = (s / tps, s % tps);
                let pos = &tab.positional[s * d..(s + 1) * d];
                if j < p {
                    let src = ((w * nt + ts - t_first) * p + j) * d;
                    let patch = &projected[src..src + d];
                    let ipe = &tab.image_pos_enc[j * d..(j + 1) * d];
                    for k in 0..d {
                        dst[k] = (patch[k] + ipe[k]) + pos[k];
                    }
                    continue;
                }
                let x = tokens.ok_or_else(|| {
                    Error::Config(format!("token slot {s} needs returns, actions and rewards"))
                })?;
                let (table, id) = match j - p {
                    0 => (&tab.ret, c.return_token(x.returns[w * t + ts])),
                    1 => (&tab.act, x.actions[w * t + ts] as usize),
                    _ => (
                        tab.rew
                            .as_ref()
                            .expect("reward slots exist only with predict_reward"),
                        Config::reward_token(x.rewards[w * t + ts]),
                    ),
                };
                let emb = &table[id * d..(id + 1) * d];
                for k in 0..d {
                    dst[k] = emb[k] + pos[k];
                }
            }
        }
        Ok(())
    }

    /// The return, action and (optional) reward heads.
    pub fn heads(&self) -> (&Linear, &Linear, Option<&Linear>) {
        (&self.ret_linear, &self.act_linear, self.rew_linear.as_ref())
    }

    /// The final LayerNorm `ln_f`.
    pub fn final_norm(&self) -> &LayerNorm {
        &self.ln_f
    }

    /// The full forward pass: the three heads for every timestep.
    pub fn forward(&self, x: &Inputs<'_>) -> Result<Outputs> {
        let c = &self.config;
        let mut h = self.embed(x)?;
        for block in &self.blocks {
            h = block.forward(&h, &self.allowed, &self.masked_fill)?;
        }
        let h = self.ln_f.forward(&h)?;
        let (tps, p) = (c.tokens_per_step(), c.num_patches());
        let slots = |offset: usize| {
            Tensor::from_vec(
                (0..c.window)
                    .map(|t| (t * tps + offset) as u32)
                    .collect::<Vec<_>>(),
                c.window,
                &Device::Cpu,
            )
        };
        let read = |offset: usize, head: &Linear| -> Result<Tensor> {
            head.forward(&h.index_select(&slots(offset)?, 1)?)
        };
        Ok(Outputs {
            return_logits: read(p - 1, &self.ret_linear)?,
            action_logits: read(p, &self.act_linear)?,
            reward_logits: match &self.rew_linear {
                Some(head) => Some(read(p + 1, head)?),
                None => None,
            },
        })
    }
}

/// Which token slots survive single_return_token (all, without it).
pub fn token_keep(c: &Config) -> Vec<bool> {
    let (tps, p) = (c.tokens_per_step(), c.num_patches());
    (0..c.num_tokens())
        .map(|i| !(c.single_return_token && i >= tps && i % tps == p))
        .collect()
}

/// The attention mask `[N, N]` row-major (query, key): causal, every patch of
/// a frame sees every patch of the same frame, and dropped return tokens are
/// never keys (not even for themselves).
pub fn attention_allowed(c: &Config) -> Vec<bool> {
    let (n, tps, p) = (c.num_tokens(), c.tokens_per_step(), c.num_patches());
    let keep = token_keep(c);
    let is_patch = |i: usize| i % tps < p;
    let mut allowed = vec![false; n * n];
    for q in 0..n {
        for k in 0..n {
            let same_frame = is_patch(q) && is_patch(k) && q / tps == k / tps;
            allowed[q * n + k] = keep[k] && (k <= q || same_frame);
        }
    }
    allowed
}

/// Grows `v` to at least `n` values (never shrinks: buffers are reused).
pub(crate) fn grow<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        v.resize(n, T::default());
    }
}

/// Where a segment's token rows go in a buffer shared by several segments:
/// window `w`'s `i`-th row is `w * per_window + offset + i`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RowLayout {
    pub(crate) per_window: usize,
    pub(crate) offset: usize,
}

/// Flattens each frame into row-major patches of `[kh, kw, c]` values
/// scaled by 1/255, into `out` (cleared first).
fn extract_patches(c: &Config, observations: &[u8], out: &mut Vec<f32>) {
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
