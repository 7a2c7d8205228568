//! Buffers the passes reuse between calls (sizes only grow), so a steady
//! stream of same-sized steps allocates nothing in the blocks.

use std::sync::Arc;

use mgdt::TokenLayout;
use mgdt_kernels::{AttentionMask, Staged};

/// At most this many spare key-value buffers are kept.
pub(crate) const KV_FREE_MAX: usize = 256;

/// Grows `v` to at least `n` values (never shrinks: buffers are reused).
pub(crate) fn grow<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        v.resize(n, T::default());
    }
}

/// Buffers reused between calls (sizes only grow).
#[derive(Debug, Default)]
pub(crate) struct Workspace {
    /// Residual stream `[rows, d]`.
    pub(crate) h: Vec<f32>,
    /// Queries `[rows, attn]`.
    pub(crate) q: Vec<f32>,
    /// Keys and values `[rows, 2 attn]`.
    pub(crate) kv: Vec<f32>,
    /// Attention output `[rows, attn]`.
    pub(crate) attn: Vec<f32>,
    /// MLP hidden layer `[rows, 4d]`, laid out as the down projection's
    /// input (bf16 tiles on AMX: the up projection writes no f32 copy).
    pub(crate) hidden: Staged,
    /// A LayerNorm's output laid out as its matmuls' input: the first
    /// one's for the query and key-value matmuls (same kernel, same
    /// input), then the second one's for the MLP.
    pub(crate) x_staged: Staged,
    /// Patches and their projections (embedding).
    pub(crate) patches: (Vec<f32>, Vec<f32>),
    /// The read rows of the last block: residual, LayerNorm output.
    pub(crate) h_out: Vec<f32>,
    pub(crate) x_out: Vec<f32>,
    /// Attention masks by (query slots, key slots), built on first use.
    masks: Vec<(Vec<usize>, Vec<usize>, Arc<AttentionMask>)>,
    /// Key-value buffers of first passes the caller is done with
    /// ([`crate::PackedModel::recycle`]): the next pass fills them instead
    /// of allocating its own (3.7 MB per window for 200M).
    pub(crate) kv_free: Vec<Vec<f32>>,
}

impl Workspace {
    /// An empty buffer for `size` key-value values: a recycled one where
    /// one is large enough, else a new one.
    pub(crate) fn take_kv(&mut self, size: usize) -> Vec<f32> {
        if size == 0 {
            return Vec::new();
        }
        match self.kv_free.iter().position(|v| v.capacity() >= size) {
            Some(i) => {
                let mut v = self.kv_free.swap_remove(i);
                v.clear();
                v
            }
            None => Vec::with_capacity(size),
        }
    }

    /// The attention mask of `queries` over `keys`, from the token layout.
    pub(crate) fn mask(
        &mut self,
        layout: &TokenLayout,
        queries: &[usize],
        keys: &[usize],
    ) -> Arc<AttentionMask> {
        if let Some((_, _, m)) = self
            .masks
            .iter()
            .find(|(q, k, _)| q == queries && k == keys)
        {
            return m.clone();
        }
        let m = Arc::new(AttentionMask::new(&layout.mask(queries, keys), keys.len()));
        self.masks
            .push((queries.to_vec(), keys.to_vec(), m.clone()));
        m
    }
}
