//! The model's weights laid out once for the kernels.

use std::sync::Mutex;

use mgdt::model::LAYER_NORM_EPS;
use mgdt::{Config, Error, MultiGameDecisionTransformer, Result, TokenLayout, Weights};
use mgdt_kernels::{cpu_features, Kernel, PackedLinear, Pool, Precision, MAX_KEY_SIZE};

use crate::workspace::Workspace;

/// A LayerNorm's parameters as plain vectors.
#[derive(Debug)]
pub(crate) struct Norm {
    scale: Vec<f32>,
    offset: Vec<f32>,
}

impl Norm {
    fn new(ln: &mgdt::LayerNorm) -> Result<Self> {
        Ok(Norm {
            scale: ln.scale().to_vec1()?,
            offset: ln.offset().to_vec1()?,
        })
    }

    /// The kernel's view, with the reference's epsilon.
    pub(crate) fn kernel(&self) -> mgdt_kernels::LayerNorm<'_> {
        mgdt_kernels::LayerNorm {
            scale: &self.scale,
            offset: &self.offset,
            eps: LAYER_NORM_EPS as f32,
        }
    }
}

/// One transformer block, packed: `key` and `value` are one layer `[d, 2
/// attn]` (keys in the first half), so both come from one pass over the input.
#[derive(Debug)]
pub(crate) struct Block {
    pub(crate) ln_1: Norm,
    pub(crate) query: PackedLinear,
    pub(crate) kv: PackedLinear,
    pub(crate) out: PackedLinear,
    pub(crate) ln_2: Norm,
    pub(crate) up: PackedLinear,
    pub(crate) down: PackedLinear,
}

/// The embedding tables as plain row-major vectors, and the patch projection.
#[derive(Debug)]
pub(crate) struct Embeddings {
    pub(crate) image_emb: PackedLinear,
    pub(crate) image_pos_enc: Vec<f32>,
    pub(crate) ret: Vec<f32>,
    pub(crate) act: Vec<f32>,
    pub(crate) rew: Option<Vec<f32>>,
    pub(crate) positional: Vec<f32>,
}

/// The Multi-Game Decision Transformer on the packed kernels: the full
/// forward pass and the agent step's two policy passes ([`Self::first_pass`],
/// [`Self::second_pass`], [`Self::second_pass_and_next_first`]).
///
/// ```
/// use mgdt::{Config, Weights};
/// use mgdt_packed::{PackedModel, Precision};
/// let config = Config::tiny();
/// let model = PackedModel::new(&Weights::random(&config, 7)?, Precision::F32, 1)?;
/// let first = model.first_pass(1, &vec![0u8; config.frame_len()])?;
/// assert_eq!(first.return_logits.dims(), &[1, config.num_returns]);
/// # Ok::<(), mgdt::Error>(())
/// ```
#[derive(Debug)]
pub struct PackedModel {
    pub(crate) config: Config,
    pub(crate) layout: TokenLayout,
    pub(crate) embed: Embeddings,
    pub(crate) blocks: Vec<Block>,
    pub(crate) ln_f: Norm,
    pub(crate) ret: PackedLinear,
    pub(crate) act: PackedLinear,
    pub(crate) rew: Option<PackedLinear>,
    pub(crate) pool: Pool,
    /// The kernel of the transformer blocks' matmuls.
    pub(crate) kernel: Kernel,
    /// Reused buffers of the passes.
    pub(crate) workspace: Mutex<Workspace>,
}

impl PackedModel {
    /// Packs `weights` for the CPU's best kernel of `precision`
    /// ([`mgdt_kernels::CpuFeatures::kernel_for`]), with `threads` worker
    /// threads (0: one per available core).
    pub fn new(weights: &Weights, precision: Precision, threads: usize) -> Result<Self> {
        Self::with_kernel(weights, cpu_features().kernel_for(precision), threads)
    }

    /// As [`Self::new`] with the matmuls on `kernel` (tests and benchmarks
    /// that pin one). An int8 kernel runs the transformer blocks' matmuls;
    /// the patch embedding and the heads stay on the CPU's f32 kernel
    /// (they are under 0.2% of the work).
    pub fn with_kernel(weights: &Weights, kernel: Kernel, threads: usize) -> Result<Self> {
        let c = weights.config().clone();
        if c.key_size > MAX_KEY_SIZE {
            return Err(Error::Config(format!(
                "the packed engine supports key_size up to {MAX_KEY_SIZE}, the model has {}",
                c.key_size
            )));
        }
        let pool = match threads {
            0 => Pool::with_default_threads(),
            t => Pool::new(t),
        }
        .map_err(|e| Error::Runtime(format!("cannot start the matmul worker threads: {e}")))?;
        // The reference model names and shapes every tensor; pack from it.
        let model = MultiGameDecisionTransformer::new(weights)?;
        let pack_for = |l: &mgdt::Linear, kernel: Kernel| -> Result<PackedLinear> {
            let (k, n) = l.weight().dims2()?;
            let w: Vec<f32> = l.weight().flatten_all()?.to_vec1()?;
            packed(&w, &l.bias().to_vec1::<f32>()?, k, n, kernel)
        };
        let pack = |l: &mgdt::Linear| pack_for(l, kernel);
        let outer = head_kernel(kernel);
        let pack_outer = |l: &mgdt::Linear| pack_for(l, outer);
        let blocks = model
            .blocks()
            .iter()
            .map(|b| -> Result<Block> {
                let (ln_1, attn, ln_2, mlp) = b.parts();
                let [query, key, value, out] = attn.projections();
                let [up, down] = mlp.layers();
                // Keys then values in each row of the fused layer.
                let (k, n) = key.weight().dims2()?;
                let (wk, wv): (Vec<f32>, Vec<f32>) = (
                    key.weight().flatten_all()?.to_vec1()?,
                    value.weight().flatten_all()?.to_vec1()?,
                );
                let mut w = Vec::with_capacity(2 * k * n);
                for r in 0..k {
                    w.extend_from_slice(&wk[r * n..(r + 1) * n]);
                    w.extend_from_slice(&wv[r * n..(r + 1) * n]);
                }
                let mut bias: Vec<f32> = key.bias().to_vec1()?;
                bias.extend(value.bias().to_vec1::<f32>()?);
                Ok(Block {
                    ln_1: Norm::new(ln_1)?,
                    query: pack(query)?,
                    kv: packed(&w, &bias, k, 2 * n, kernel)?,
                    out: pack(out)?,
                    ln_2: Norm::new(ln_2)?,
                    up: pack(up)?,
                    down: pack(down)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let e = model.embeddings();
        let flat =
            |t: &candle_core::Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1()?) };
        let (ret, act, rew) = e.tables();
        let embed = Embeddings {
            image_emb: pack_outer(e.image_emb())?,
            image_pos_enc: flat(e.image_pos_enc())?,
            ret: flat(ret)?,
            act: flat(act)?,
            rew: rew.map(flat).transpose()?,
            positional: flat(e.positional_embeddings())?,
        };
        let (ret_linear, act_linear, rew_linear) = model.heads();
        Ok(PackedModel {
            layout: model.layout().clone(),
            embed,
            blocks,
            ln_f: Norm::new(model.final_norm())?,
            ret: pack_outer(ret_linear)?,
            act: pack_outer(act_linear)?,
            rew: rew_linear.map(&pack_outer).transpose()?,
            pool,
            kernel,
            workspace: Mutex::default(),
            config: c,
        })
    }

    /// The model's config.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The kernel the transformer blocks' weight matmuls run on.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// The precision of the weight matmuls.
    pub fn precision(&self) -> Precision {
        self.kernel().precision()
    }
}

/// The kernel of the patch embedding and the heads for blocks on `kernel`:
/// the same, except in int8 mode, where they stay f32. They are under 0.2%
/// of a step's multiply-adds, so int8 saved no measurable time there, but
/// it raised the 200M model's KL against exact mode by ~40%
/// (`docs/benchmarks.md`).
pub(crate) fn head_kernel(kernel: Kernel) -> Kernel {
    match kernel.precision() {
        Precision::Int8 => cpu_features().kernel_for(Precision::F32),
        _ => kernel,
    }
}

/// `w` (`[k, n]`) and `b` packed for `kernel`.
fn packed(w: &[f32], b: &[f32], k: usize, n: usize, kernel: Kernel) -> Result<PackedLinear> {
    PackedLinear::with_kernel(w, Some(b), k, n, kernel).map_err(|e| Error::Runtime(e.to_string()))
}
