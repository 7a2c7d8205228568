//! The policy passes of the packed backends on plain row-major buffers.
//!
//! The same computation as the candle path in `policy` (the parity tests
//! hold both to the reference), laid out for speed: every segment's rows of
//! every window sit in one `[rows, d]` buffer so each weight matrix streams
//! once per block; keys and values come from one fused matmul; the
//! element-wise work and attention run in `ops` on the kernel pool; every
//! intermediate lives in a [`Workspace`] that only grows, so a steady
//! stream of same-sized steps allocates nothing in the blocks.

use std::sync::Arc;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::{attention_allowed, grow, LayerNorm, MultiGameDecisionTransformer, RowLayout};
use crate::ops::{self, HeadJob, KeyRows, Rows, SegmentMask};
use crate::policy::{offsets, Segment, SegmentOutput};
use mgdt_kernels::Epilogue::{AddTo, Gelu, Store};
use mgdt_kernels::Staged;

/// Buffers reused between calls (sizes only grow).
#[derive(Debug, Default)]
pub(crate) struct Workspace {
    /// Residual stream `[rows, d]`.
    h: Vec<f32>,
    /// Queries `[rows, attn]`.
    q: Vec<f32>,
    /// Keys and values `[rows, 2 attn]`.
    kv: Vec<f32>,
    /// Attention output `[rows, attn]`.
    attn: Vec<f32>,
    /// MLP hidden layer `[rows, 4d]`, laid out as the down projection's
    /// input (bf16 tiles on AMX: the up projection writes no f32 copy).
    hidden: Staged,
    /// A LayerNorm's output laid out as its matmuls' input: the first
    /// one's for the query and key-value matmuls (same kernel, same
    /// input), then the second one's for the MLP.
    x_staged: Staged,
    /// Patches and their projections (embedding).
    patches: (Vec<f32>, Vec<f32>),
    /// The read rows of the last block: residual, LayerNorm output.
    h_out: Vec<f32>,
    x_out: Vec<f32>,
    /// Attention masks by (query slots, cached key slots); a policy pass
    /// has two kinds of segment, so this holds two entries.
    masks: Vec<(Vec<usize>, Vec<usize>, Arc<SegmentMask>)>,
    /// Key-value buffers of first passes the caller is done with
    /// ([`MultiGameDecisionTransformer::recycle`]): the next pass fills
    /// them instead of allocating its own (3.7 MB per window for 200M).
    pub(crate) kv_free: Vec<Vec<f32>>,
}

/// At most this many spare key-value buffers are kept.
pub(crate) const KV_FREE_MAX: usize = 256;

impl Workspace {
    /// An empty buffer for `size` key-value values: a recycled one where
    /// one is large enough, else a new one.
    fn take_kv(&mut self, size: usize) -> Vec<f32> {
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

    /// `ln` over the first `len` values of the read rows' residual
    /// (`h_out`) into `x_out`.
    fn norm_read_rows(&mut self, pool: &mgdt_kernels::Pool, len: usize, ln: &LayerNorm) {
        ops::layer_norm(
            pool,
            &self.h_out[..len],
            &ln.scale_v,
            &ln.offset_v,
            &mut self.x_out[..len],
        );
    }

    /// The mask of `seg`, computed on first use.
    fn mask(&mut self, c: &Config, seg: &Segment<'_>) -> Arc<SegmentMask> {
        let prefix = seg.prefix.map_or(&[][..], |p| p.slots());
        if let Some((_, _, m)) = self
            .masks
            .iter()
            .find(|(s, p, _)| *s == seg.slots && p == prefix)
        {
            return m.clone();
        }
        let m = Arc::new(segment_mask(c, seg));
        self.masks
            .push((seg.slots.clone(), prefix.to_vec(), m.clone()));
        m
    }
}

/// Which keys each query row of a segment may see, over the key rows
/// prefix-then-own, from the model's attention mask.
fn segment_mask(c: &Config, seg: &Segment<'_>) -> SegmentMask {
    let n = c.num_tokens();
    let full = attention_allowed(c);
    let mut key_slots: Vec<usize> = seg.prefix.map(|p| p.slots().to_vec()).unwrap_or_default();
    key_slots.extend_from_slice(&seg.slots);
    let mut len = Vec::with_capacity(seg.slots.len());
    let mut masked = Vec::with_capacity(seg.slots.len());
    for &q in &seg.slots {
        let row: Vec<bool> = key_slots.iter().map(|&k| full[q * n + k]).collect();
        let end = row.iter().rposition(|&a| a).map_or(0, |i| i + 1);
        len.push(end);
        masked.push((0..end as u32).filter(|&j| !row[j as usize]).collect());
    }
    SegmentMask { len, masked }
}

/// The row producer of a LayerNorm over `h` (`[rows, d]`) for
/// [`mgdt_kernels::PackedLinear::stage_with`]: row `i` normalised into `row`.
fn layer_norm_rows<'a>(
    h: &'a [f32],
    d: usize,
    scale: &'a [f32],
    offset: &'a [f32],
) -> impl Fn(usize, &mut [f32]) + Sync + 'a {
    move |i, row| ops::layer_norm_one(&h[i * d..(i + 1) * d], scale, offset, row)
}

impl MultiGameDecisionTransformer {
    /// `run_segments` for a packed backend.
    pub(crate) fn run_segments_packed(
        &self,
        batch: usize,
        segs: &[Segment<'_>],
    ) -> Result<Vec<SegmentOutput>> {
        let c = self.config();
        let pool = self.pool().expect("packed backends have a pool").clone();
        let (d, a, ks, nh) = (c.d_model, c.attn_size(), c.key_size, c.num_heads);
        let lens: Vec<usize> = segs.iter().map(|s| s.slots.len()).collect();
        let offs = offsets(&lens);
        let total: usize = lens.iter().sum();
        let m = batch * total;
        let r = batch * segs.len();
        for s in segs {
            if let Some(p) = s.prefix {
                p.check(c, batch)?;
            }
        }
        let mut guard = self
            .workspace()
            .lock()
            .map_err(|_| Error::Config("a previous pass panicked inside the model".into()))?;
        let ws = &mut *guard;
        let masks: Vec<Arc<SegmentMask>> = segs.iter().map(|s| ws.mask(c, s)).collect();
        grow(&mut ws.h, m * d);
        grow(&mut ws.q, m * a);
        grow(&mut ws.kv, m * 2 * a);
        grow(&mut ws.attn, m * a);
        grow(&mut ws.h_out, r * d);
        grow(&mut ws.x_out, r * d);
        for (s, seg) in segs.iter().enumerate() {
            let rows = RowLayout {
                per_window: total,
                offset: offs[s],
            };
            self.embed_rows(
                batch,
                &seg.frames,
                seg.t_first,
                seg.tokens.as_ref(),
                &seg.slots,
                &mut ws.h,
                rows,
                &mut ws.patches,
            )?;
        }
        // Per kept segment and window: [L][2][n][attn].
        let mut kv_out: Vec<Vec<Vec<f32>>> = segs
            .iter()
            .zip(&lens)
            .map(|(s, &n)| {
                let size = if s.keep_kv {
                    c.num_layers * 2 * n * a
                } else {
                    0
                };
                (0..batch).map(|_| ws.take_kv(size)).collect()
            })
            .collect();
        // The out rows of every (window, segment), window-major.
        let out_rows: Vec<usize> = (0..batch)
            .flat_map(|w| {
                segs.iter()
                    .zip(&offs)
                    .map(move |(s, o)| w * total + o + s.out_row)
            })
            .collect();
        let gather = |src: &[f32], dst: &mut [f32]| {
            for (i, &row) in out_rows.iter().enumerate() {
                dst[i * d..(i + 1) * d].copy_from_slice(&src[row * d..(row + 1) * d]);
            }
        };
        if c.num_layers == 0 {
            gather(&ws.h, &mut ws.h_out);
        }
        let missing = |what: &str| Error::Config(format!("packed backend without a packed {what}"));
        for (i, block) in self.blocks().iter().enumerate() {
            let (ln_1, attn, ln_2, mlp) = block.parts();
            let [query, _, _, linear] = attn.projections();
            let [up, down] = mlp.layers();
            let kv_layer = attn.packed_kv().ok_or_else(|| missing("key-value layer"))?;
            let last = i + 1 == c.num_layers;
            let bf16 = kv_layer.precision() == mgdt_kernels::Precision::Bf16;

            // The first LayerNorm goes straight into the query and
            // key-value matmuls' input layout, row tile by row tile.
            let ln_1_rows = layer_norm_rows(&ws.h[..m * d], d, &ln_1.scale_v, &ln_1.offset_v);
            kv_layer.stage_with(m, &mut ws.x_staged, &pool, &ln_1_rows);
            drop(ln_1_rows);
            kv_layer.forward_from_staged(&ws.x_staged, &mut ws.kv[..m * 2 * a], &pool, Store);
            for (s, seg) in segs.iter().enumerate() {
                if !seg.keep_kv {
                    continue;
                }
                let rows = |w: usize| w * total + offs[s]..w * total + offs[s] + lens[s];
                for (w, dst) in kv_out[s].iter_mut().enumerate() {
                    for half in [0, a] {
                        for row in rows(w) {
                            let at = row * 2 * a + half;
                            dst.extend_from_slice(&ws.kv[at..at + a]);
                        }
                    }
                }
            }
            // Queries: every row, or in the last block only the read rows.
            let q_rows = if last {
                gather(&ws.h, &mut ws.h_out);
                ws.norm_read_rows(&pool, r * d, ln_1);
                query.forward_rows(&ws.x_out[..r * d], r, &mut ws.q[..r * a])?;
                r
            } else {
                let q = query.packed().ok_or_else(|| missing("query layer"))?;
                q.forward_from_staged(&ws.x_staged, &mut ws.q[..m * a], &pool, Store);
                m
            };
            let mut jobs = Vec::with_capacity(batch * segs.len() * nh);
            for w in 0..batch {
                for (s, seg) in segs.iter().enumerate() {
                    let own_row = w * total + offs[s];
                    // Row of this segment's first query in `q` and `attn`.
                    let q_row = if last { w * segs.len() + s } else { own_row };
                    for head in 0..nh {
                        let col = head * ks;
                        let (prefix_k, prefix_v) = match seg.prefix {
                            Some(p) => {
                                let (pk, pv) = p.layer(w, i);
                                let n = p.slots().len();
                                let at = |t: &[f32]| Rows {
                                    ptr: t[col..].as_ptr(),
                                    rows: n,
                                    stride: a,
                                };
                                (at(pk), at(pv))
                            }
                            None => (Rows::EMPTY, Rows::EMPTY),
                        };
                        let own = |off: usize| Rows {
                            ptr: ws.kv[own_row * 2 * a + off + col..].as_ptr(),
                            rows: lens[s],
                            stride: 2 * a,
                        };
                        jobs.push(HeadJob {
                            keys: KeyRows {
                                prefix: prefix_k,
                                own: own(0),
                            },
                            values: KeyRows {
                                prefix: prefix_v,
                                own: own(a),
                            },
                            mask: &masks[s],
                            queries: if last {
                                seg.out_row..seg.out_row + 1
                            } else {
                                0..lens[s]
                            },
                            q: Rows {
                                ptr: ws.q[q_row * a + col..].as_ptr(),
                                rows: 0,
                                stride: a,
                            },
                            out: Rows {
                                ptr: ws.attn[q_row * a + col..].as_mut_ptr(),
                                rows: 0,
                                stride: a,
                            },
                        });
                    }
                }
            }
            // SAFETY: every pointer above points into a buffer sized for
            // `q_rows` (queries, outputs), `m` (own keys/values) or the
            // checked cache, none is resized while the jobs run, and each job
            // writes only its own rows x head columns of `attn`.
            unsafe { ops::attention(&pool, ks, &jobs, bf16) };
            drop(jobs);

            // Out projection, residual, MLP, residual (only the read rows in
            // the last block).
            let (h, rows) = if last {
                // h_out holds the read rows since the queries above.
                (&mut ws.h_out, r)
            } else {
                (&mut ws.h, m)
            };
            debug_assert_eq!(rows, q_rows);
            linear.forward_rows_with(&ws.attn[..rows * a], rows, &mut h[..rows * d], AddTo)?;
            let (up, down) = (
                up.packed().ok_or_else(|| missing("MLP layer"))?,
                down.packed().ok_or_else(|| missing("MLP layer"))?,
            );
            // The second LayerNorm straight into the up projection's input
            // layout (the first one's buffer: its matmuls are done).
            let ln_2_rows = layer_norm_rows(&h[..rows * d], d, &ln_2.scale_v, &ln_2.offset_v);
            up.stage_with(rows, &mut ws.x_staged, &pool, &ln_2_rows);
            drop(ln_2_rows);
            up.forward_staged_from(&ws.x_staged, down, &mut ws.hidden, &pool, Gelu);
            down.forward_from_staged(&ws.hidden, &mut h[..rows * d], &pool, AddTo);
        }
        ws.norm_read_rows(&pool, r * d, self.final_norm());
        Ok(kv_out
            .into_iter()
            .enumerate()
            .map(|(s, kv)| SegmentOutput {
                h: (0..batch)
                    .flat_map(|w| {
                        let row = w * segs.len() + s;
                        ws.x_out[row * d..(row + 1) * d].iter().copied()
                    })
                    .collect(),
                kv,
            })
            .collect())
    }
}
