//! The transformer over independent token segments at once, on plain
//! row-major buffers: every segment's rows of every window sit in one
//! `[rows, d]` buffer so each weight matrix streams once per block; keys and
//! values come from one fused matmul; LayerNorm and attention run on the
//! kernel pool; the last block computes only the rows that are read.

use std::borrow::Cow;
use std::sync::Arc;

use mgdt::{Error, Inputs, Result};
use mgdt_kernels::Epilogue::{AddTo, Gelu, Store};
use mgdt_kernels::{attention, AttentionJob, AttentionMask, HeadRows, Input, Output, Precision};

use crate::cache::PrefixCache;
use crate::embed::RowLayout;
use crate::model::PackedModel;
use crate::workspace::grow;

/// One independent token sequence of a model call: what to embed, the
/// cached rows before it, and the rows whose output is read.
pub(crate) struct Segment<'a> {
    /// Per window, the frames of timesteps `t_first..` that its patch slots need.
    pub(crate) frames: Cow<'a, [u8]>,
    pub(crate) t_first: usize,
    /// The windows' returns, actions and rewards, when a slot needs them.
    pub(crate) tokens: Option<Inputs<'a>>,
    /// The token slots (ascending).
    pub(crate) slots: Vec<usize>,
    pub(crate) prefix: Option<&'a PrefixCache>,
    /// Indices into `slots` whose final-LayerNorm output is read, in order.
    pub(crate) reads: Vec<usize>,
    /// Whether the caller needs this segment's keys and values.
    pub(crate) keep_kv: bool,
}

/// A segment's output: the final-LayerNorm output of its read rows,
/// `[B][reads][d]`, and (with `keep_kv`) per window each block's keys and
/// values of its own rows, `[L][2][n][attn_size]`.
pub(crate) struct SegmentOutput {
    pub(crate) h: Vec<f32>,
    pub(crate) kv: Vec<Vec<f32>>,
}

/// Start of each part of `lens` in their concatenation.
fn offsets(lens: &[usize]) -> Vec<usize> {
    lens.iter()
        .scan(0, |acc, &n| {
            let o = *acc;
            *acc += n;
            Some(o)
        })
        .collect()
}

/// The row function of a LayerNorm over `h` (`[rows, d]`), for staging a
/// matmul's input as it is made: row `i` normalised into `row`.
fn norm_rows<'a>(
    h: &'a [f32],
    d: usize,
    ln: mgdt_kernels::LayerNorm<'a>,
) -> impl Fn(usize, &mut [f32]) + Sync + 'a {
    move |i, row| ln.row(&h[i * d..(i + 1) * d], row)
}

impl PackedModel {
    /// Runs every block over independent segments at once: the weight
    /// matmuls see all segments' rows together, attention stays within each
    /// segment (and its cached prefix). The last block keeps only the read
    /// rows.
    pub(crate) fn run_segments(
        &self,
        batch: usize,
        segs: &[Segment<'_>],
    ) -> Result<Vec<SegmentOutput>> {
        let c = &self.config;
        let pool = &self.pool;
        let (d, a, ks, nh) = (c.d_model, c.attn_size(), c.key_size, c.num_heads);
        let lens: Vec<usize> = segs.iter().map(|s| s.slots.len()).collect();
        let offs = offsets(&lens);
        let total: usize = lens.iter().sum();
        let m = batch * total;
        let nreads: Vec<usize> = segs.iter().map(|s| s.reads.len()).collect();
        let read_offs = offsets(&nreads);
        let reads_total: usize = nreads.iter().sum();
        let r = batch * reads_total;
        for s in segs {
            if let Some(p) = s.prefix {
                p.check(c, batch)?;
            }
        }
        let mut guard = self
            .workspace
            .lock()
            .map_err(|_| Error::Runtime("a previous pass panicked inside the model".into()))?;
        let ws = &mut *guard;
        // Per segment: the mask of all its rows and of its read rows, over
        // its keys (the cached prefix, then its own rows).
        let masks: Vec<(Arc<AttentionMask>, Arc<AttentionMask>)> = segs
            .iter()
            .map(|s| {
                let mut keys = s.prefix.map(|p| p.slots().to_vec()).unwrap_or_default();
                keys.extend_from_slice(&s.slots);
                let read: Vec<usize> = s.reads.iter().map(|&i| s.slots[i]).collect();
                (
                    ws.mask(&self.layout, &s.slots, &keys),
                    ws.mask(&self.layout, &read, &keys),
                )
            })
            .collect();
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
        // The read rows of every (window, segment), window-major.
        let out_rows: Vec<usize> = (0..batch)
            .flat_map(|w| {
                segs.iter()
                    .zip(&offs)
                    .flat_map(move |(s, o)| s.reads.iter().map(move |i| w * total + o + i))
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
        for (i, block) in self.blocks.iter().enumerate() {
            let last = i + 1 == c.num_layers;
            let bf16 = block.kv.precision() == Precision::Bf16;

            // The first LayerNorm goes straight into the query and
            // key-value matmuls' input layout, row tile by row tile.
            let ln_1 = norm_rows(&ws.h[..m * d], d, block.ln_1.kernel());
            let input = Input::Fill {
                rows: m,
                fill: &ln_1,
                staged: &mut ws.x_staged,
            };
            let kv = Output::Rows(&mut ws.kv[..m * 2 * a]);
            block.kv.run(input, kv, Store, pool);
            drop(ln_1);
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
                block
                    .ln_1
                    .kernel()
                    .rows(pool, &ws.h_out[..r * d], &mut ws.x_out[..r * d]);
                let (x, q) = (&ws.x_out[..r * d], &mut ws.q[..r * a]);
                block
                    .query
                    .run(Input::Rows(x), Output::Rows(q), Store, pool);
                r
            } else {
                let (x, q) = (&ws.x_staged, &mut ws.q[..m * a]);
                block
                    .query
                    .run(Input::Staged(x), Output::Rows(q), Store, pool);
                m
            };
            let mut jobs = Vec::with_capacity(batch * segs.len() * nh);
            for w in 0..batch {
                for (s, seg) in segs.iter().enumerate() {
                    let own_row = w * total + offs[s];
                    // This segment's first query row in `q` and `attn`.
                    let (q_row, nq, mask): (usize, usize, &AttentionMask) = if last {
                        (w * reads_total + read_offs[s], nreads[s], &masks[s].1)
                    } else {
                        (own_row, lens[s], &masks[s].0)
                    };
                    for head in 0..nh {
                        let col = head * ks;
                        let (prefix_k, prefix_v) = match seg.prefix {
                            Some(p) => {
                                let (pk, pv) = p.layer(w, i);
                                let at = |t| HeadRows {
                                    data: t,
                                    start: col,
                                    rows: p.slots().len(),
                                    stride: a,
                                };
                                (at(pk), at(pv))
                            }
                            None => (HeadRows::EMPTY, HeadRows::EMPTY),
                        };
                        let own = |off: usize| HeadRows {
                            data: &ws.kv[..m * 2 * a],
                            start: own_row * 2 * a + off + col,
                            rows: lens[s],
                            stride: 2 * a,
                        };
                        jobs.push(AttentionJob {
                            keys: [prefix_k, own(0)],
                            values: [prefix_v, own(a)],
                            mask,
                            queries: 0..nq,
                            q: HeadRows {
                                data: &ws.q[..q_rows * a],
                                start: q_row * a + col,
                                rows: nq,
                                stride: a,
                            },
                            out_row: q_row,
                            out_col: col,
                        });
                    }
                }
            }
            attention(pool, ks, &jobs, &mut ws.attn[..q_rows * a], a, bf16);
            drop(jobs);

            // Out projection, residual, MLP, residual (only the read rows in
            // the last block: h_out holds them since the queries above).
            let (h, rows) = if last {
                (&mut ws.h_out, r)
            } else {
                (&mut ws.h, m)
            };
            let (x, out) = (&ws.attn[..rows * a], &mut h[..rows * d]);
            block
                .out
                .run(Input::Rows(x), Output::Rows(out), AddTo, pool);
            // The second LayerNorm straight into the up projection's input
            // layout (the first one's buffer: its matmuls are done).
            let ln_2 = norm_rows(&h[..rows * d], d, block.ln_2.kernel());
            let input = Input::Fill {
                rows,
                fill: &ln_2,
                staged: &mut ws.x_staged,
            };
            let hidden = Output::Staged {
                next: &block.down,
                staged: &mut ws.hidden,
            };
            block.up.run(input, hidden, Gelu, pool);
            drop(ln_2);
            let out = Output::Rows(&mut h[..rows * d]);
            block.down.run(Input::Staged(&ws.hidden), out, AddTo, pool);
        }
        self.ln_f
            .kernel()
            .rows(pool, &ws.h_out[..r * d], &mut ws.x_out[..r * d]);
        Ok(kv_out
            .into_iter()
            .enumerate()
            .map(|(s, kv)| SegmentOutput {
                h: (0..batch)
                    .flat_map(|w| {
                        let row = w * reads_total + read_offs[s];
                        ws.x_out[row * d..(row + nreads[s]) * d].iter().copied()
                    })
                    .collect(),
                kv,
            })
            .collect())
    }
}
