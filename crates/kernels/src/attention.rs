//! Attention of packed policy passes on plain `f32` buffers, on the kernel
//! [`Pool`]: one job per (window, segment, head), each
//! `softmax(mask(q k^T / sqrt(key_size))) v` over a cached prefix of keys
//! and values followed by the segment's own rows.
//!
//! The loops are written once, `#[inline(always)]`, and instantiated for
//! AVX-512 (with hand-vectorised helpers: the auto-vectoriser turned the
//! 4-query blocks into scalar code), AVX2 + FMA and portable builds, chosen
//! at run time ([`Isa`]); all do the same IEEE operations in the same
//! order except that the x86 builds fuse multiply-adds. In fast mode on a
//! CPU with AMX the products run on bf16 tiles ([`attend_head_tiles`]).

use std::ops::Range;

use crate::activation::exp_nonpositive;
use crate::pool::Pool;
use crate::util::{madd, Isa};

/// The value masked logits are set to: the reference's -1e30 (not -inf),
/// so a masked key weighs exactly 0 next to any real logit.
const MASK_VALUE: f32 = -1e30;

/// Lanes of the logit vectors (one zmm of f32).
const LANES: usize = 16;

/// Which keys each query may see, over the key rows prefix-then-own
/// ([`AttentionJob::keys`]).
///
/// Kept as, per query, one past its last allowed key (keys past it are all
/// masked) and the masked keys before that (none in the model's policy
/// passes, but the mask is general), so the attention skips the masked tail.
///
/// ```
/// use mgdt_kernels::AttentionMask;
/// // Causal over three keys.
/// let allowed = [true, false, false, true, true, false, true, true, true];
/// let mask = AttentionMask::new(&allowed, 3);
/// assert_eq!((mask.queries(), mask.keys()), (3, 3));
/// ```
#[derive(Debug, Clone)]
pub struct AttentionMask {
    keys: usize,
    len: Vec<usize>,
    masked: Vec<Vec<u32>>,
}

impl AttentionMask {
    /// The mask of `allowed` (`[queries][keys]` row-major, true where the
    /// query may see the key).
    ///
    /// # Panics
    /// If `allowed` is not whole rows of `keys` values.
    pub fn new(allowed: &[bool], keys: usize) -> Self {
        assert!(
            keys > 0 && allowed.len().is_multiple_of(keys),
            "AttentionMask::new: {} values are not rows of {keys} keys",
            allowed.len()
        );
        let mut len = Vec::with_capacity(allowed.len() / keys);
        let mut masked = Vec::with_capacity(allowed.len() / keys);
        for row in allowed.chunks_exact(keys) {
            let end = row.iter().rposition(|&a| a).map_or(0, |i| i + 1);
            len.push(end);
            masked.push((0..end as u32).filter(|&j| !row[j as usize]).collect());
        }
        AttentionMask { keys, len, masked }
    }

    /// Number of query rows.
    pub fn queries(&self) -> usize {
        self.len.len()
    }

    /// Number of keys each query row covers.
    pub fn keys(&self) -> usize {
        self.keys
    }
}

/// Rows of one head in a row-major buffer: row `i` is the `key_size`
/// values at `data[start + i * stride..]`.
#[derive(Debug, Clone, Copy)]
pub struct HeadRows<'a> {
    /// The buffer.
    pub data: &'a [f32],
    /// Offset of row 0's first value (the head's first column).
    pub start: usize,
    /// Number of rows.
    pub rows: usize,
    /// Values from one row to the next.
    pub stride: usize,
}

impl HeadRows<'_> {
    /// No rows.
    pub const EMPTY: HeadRows<'static> = HeadRows {
        data: &[],
        start: 0,
        rows: 0,
        stride: 0,
    };

    /// Panics unless every row's `key_size` values lie inside `data`.
    fn check(&self, key_size: usize, what: &str) {
        if self.rows == 0 {
            return;
        }
        let end = self.start + (self.rows - 1) * self.stride + key_size;
        assert!(
            end <= self.data.len(),
            "attention: {what} rows reach value {end}, the buffer holds {}",
            self.data.len()
        );
    }

    fn raw(&self) -> Rows {
        if self.rows == 0 {
            return Rows::EMPTY;
        }
        Rows {
            ptr: self.data[self.start..].as_ptr(),
            rows: self.rows,
            stride: self.stride,
        }
    }
}

/// One head of one segment of one window: for the `n`-th query (mask row
/// `queries.start + n`), `out = softmax(mask(q k^T / sqrt(key_size))) v`.
#[derive(Debug, Clone)]
pub struct AttentionJob<'a> {
    /// The keys: a cached prefix, then the segment's own rows.
    pub keys: [HeadRows<'a>; 2],
    /// The values, in the keys' order.
    pub values: [HeadRows<'a>; 2],
    /// Which keys each query may see.
    pub mask: &'a AttentionMask,
    /// The queries' rows of `mask`.
    pub queries: Range<usize>,
    /// The queries' vectors, one row per query (`rows` is `queries.len()`).
    pub q: HeadRows<'a>,
    /// Row of the output matrix that the first query's output goes to (the
    /// others follow).
    pub out_row: usize,
    /// Column of the output matrix where this head's values start (a
    /// multiple of `key_size`).
    pub out_col: usize,
}

/// Runs every job on `pool`: job outputs go to `out`, a row-major matrix of
/// `out_stride` values per row. With `bf16` (fast mode) on a CPU with AMX
/// the products run on bf16 tiles (queries, keys, weights and values
/// rounded to bf16, f32 accumulation and softmax); otherwise in f32.
///
/// # Panics
/// If a job's rows lie outside their buffers, its key or value count
/// differs from its mask's, its queries are not rows of the mask, its
/// output is outside `out`, `key_size` is 0 or above 256, or two jobs
/// write the same output values.
pub fn attention(
    pool: &Pool,
    key_size: usize,
    jobs: &[AttentionJob<'_>],
    out: &mut [f32],
    out_stride: usize,
    bf16: bool,
) {
    assert!(
        (1..=MAX_KS).contains(&key_size),
        "attention: key size {key_size} outside 1..={MAX_KS}"
    );
    let mut regions = Vec::with_capacity(jobs.len());
    for job in jobs {
        let (nq, m) = (job.queries.len(), job.mask);
        for (rows, what) in job.keys.iter().zip(["prefix key", "key"]) {
            rows.check(key_size, what);
        }
        for (rows, what) in job.values.iter().zip(["prefix value", "value"]) {
            rows.check(key_size, what);
        }
        let nk = job.keys[0].rows + job.keys[1].rows;
        assert!(
            nk == m.keys && job.values[0].rows + job.values[1].rows == m.keys,
            "attention: {nk} keys for a mask over {}",
            m.keys
        );
        assert!(
            job.queries.end <= m.queries() && job.q.rows == nq,
            "attention: queries {:?} ({} vectors) of a mask with {} rows",
            job.queries,
            job.q.rows,
            m.queries()
        );
        job.q.check(key_size, "query");
        assert!(
            job.out_col.is_multiple_of(key_size)
                && job.out_col + key_size <= out_stride
                && (nq == 0 || (job.out_row + nq) * out_stride <= out.len()),
            "attention: output rows {}..{} at column {} outside {} rows of {out_stride}",
            job.out_row,
            job.out_row + nq,
            job.out_col,
            out.len() / out_stride.max(1)
        );
        if nq > 0 {
            regions.push((job.out_col, job.out_row, job.out_row + nq));
        }
    }
    // Jobs write whole head columns of their rows: disjoint unless two of
    // one column share a row.
    regions.sort_unstable();
    for w in regions.windows(2) {
        assert!(
            w[0].0 != w[1].0 || w[0].2 <= w[1].1,
            "attention: two jobs write rows {}..{} and {}..{} of column {}",
            w[0].1,
            w[0].2,
            w[1].1,
            w[1].2,
            w[0].0
        );
    }
    let base = out.as_mut_ptr();
    let raw: Vec<HeadJob<'_>> = jobs
        .iter()
        .map(|job| HeadJob {
            keys: KeyRows {
                prefix: job.keys[0].raw(),
                own: job.keys[1].raw(),
            },
            values: KeyRows {
                prefix: job.values[0].raw(),
                own: job.values[1].raw(),
            },
            mask: job.mask,
            queries: job.queries.clone(),
            q: job.q.raw(),
            out: Rows {
                // In bounds (checked above); only this job writes there.
                ptr: base.wrapping_add(job.out_row * out_stride + job.out_col) as *const f32,
                rows: 0,
                stride: out_stride,
            },
        })
        .collect();
    // SAFETY: every pointer was bounds-checked above against a buffer that
    // outlives this call, the masks' lengths are at most the key counts, and
    // no two jobs write the same output values.
    unsafe { run_jobs(pool, key_size, &raw, bf16) }
}

/// Where one head's keys (or values) are: up to two runs of rows (the cached
/// prefix, then the segment's own rows), each `rows` rows at `stride` floats,
/// the head's `key_size` values starting at the pointer.
#[derive(Clone, Copy)]
struct Rows {
    ptr: *const f32,
    rows: usize,
    stride: usize,
}

impl Rows {
    const EMPTY: Rows = Rows {
        ptr: std::ptr::null(),
        rows: 0,
        stride: 0,
    };
}

/// The key rows of one segment: `prefix` then `own`.
#[derive(Clone, Copy)]
struct KeyRows {
    prefix: Rows,
    own: Rows,
}

impl KeyRows {
    fn len(&self) -> usize {
        self.prefix.rows + self.own.rows
    }
    /// Row `j` (prefix first).
    ///
    /// # Safety
    /// `j < self.len()` and the runs are valid for reads of `key_size` values.
    #[inline(always)]
    unsafe fn row(&self, j: usize, key_size: usize) -> &[f32] {
        let (r, j) = if j < self.prefix.rows {
            (self.prefix, j)
        } else {
            (self.own, j - self.prefix.rows)
        };
        std::slice::from_raw_parts(r.ptr.add(j * r.stride), key_size)
    }
}

thread_local! {
    /// Per-thread scratch of the attention: the head's keys transposed and
    /// one query's logits. Grows to the largest segment, then stays.
    static ATTN_SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// One head of one segment: for the `n`-th query `qi` of `job.queries`
/// (indices into the mask's rows), `out(n) = softmax(mask_qi(q(n) k^T /
/// sqrt(key_size))) v`.
///
/// The `n`-th query's values and output are at `job.q` and `job.out` row `n`.
/// `FMA` fuses the multiply-adds; `AVX512` uses the hand-vectorised
/// AVX-512 helpers (with `FMA`). `KS` is the key size when known at compile
/// time (64, the released model's), so the head's vectors live in
/// registers; 0 means "read `key_size`". `ACC` (`KS`, or [`MAX_KS`] with
/// `KS = 0`) sizes the accumulators.
#[inline(always)]
unsafe fn attend_head<const FMA: bool, const AVX512: bool, const KS: usize, const ACC: usize>(
    key_size: usize,
    job: &HeadJob<'_>,
    kt: &mut Vec<f32>,
    s: &mut Vec<f32>,
) {
    let key_size = if KS > 0 { KS } else { key_size };
    let (keys, values, mask, queries) = (job.keys, job.values, job.mask, job.queries.clone());
    let q_ptr = |n: usize| job.q.ptr.add(n * job.q.stride);
    let out_ptr = |n: usize| (job.out.ptr as *mut f32).add(n * job.out.stride);
    let nk = keys.len();
    let nkp = nk.div_ceil(LANES) * LANES;
    if kt.len() < key_size * nkp {
        kt.resize(key_size * nkp, 0.0);
    }
    if s.len() < QB * nkp {
        s.resize(QB * nkp, 0.0);
    }
    // Keys transposed, `[key_size][nkp]` (zero past `nk`), so the logits of
    // 16 keys are one vector accumulated over the head's dimensions.
    #[cfg(target_arch = "x86_64")]
    let transposed = AVX512 && key_size % LANES == 0;
    #[cfg(not(target_arch = "x86_64"))]
    let transposed = false;
    if transposed {
        #[cfg(target_arch = "x86_64")]
        x86::transpose_keys(&keys, nk, key_size, kt.as_mut_ptr(), nkp);
    } else {
        for j in 0..nk {
            let k = keys.row(j, key_size);
            for (d, &v) in k.iter().enumerate() {
                *kt.get_unchecked_mut(d * nkp + j) = v;
            }
        }
        for d in 0..key_size {
            kt[d * nkp + nk..d * nkp + nkp].fill(0.0);
        }
    }
    let scale = (key_size as f32).sqrt();
    let mask_value = MASK_VALUE;
    // Queries in blocks of QB: each key and value vector loaded feeds QB
    // FMA chains instead of one.
    for (block, q0) in queries.clone().step_by(QB).enumerate() {
        let nq = QB.min(queries.end - q0);
        let qis: [usize; QB] = std::array::from_fn(|b| q0 + b);
        let lens: [usize; QB] = std::array::from_fn(|b| if b < nq { mask.len[qis[b]] } else { 0 });
        let len = lens.iter().copied().max().unwrap_or(0);
        let lenp = len.div_ceil(LANES) * LANES;
        let qs: [&[f32]; QB] = std::array::from_fn(|b| {
            std::slice::from_raw_parts(q_ptr(block * QB + b.min(nq - 1)), key_size)
        });
        // Logits of 16 keys per vector, for QB queries at once.
        #[cfg(target_arch = "x86_64")]
        if AVX512 && key_size % LANES == 0 {
            let qp: [*const f32; QB] = std::array::from_fn(|b| qs[b].as_ptr());
            x86::logits(kt.as_ptr(), nkp, lenp, &qp, key_size, scale, s.as_mut_ptr());
        } else {
            logits_portable::<FMA>(kt, nkp, lenp, &qs, key_size, scale, s);
        }
        #[cfg(not(target_arch = "x86_64"))]
        logits_portable::<FMA>(kt, nkp, lenp, &qs, key_size, scale, s);
        // Per query: as the reference, masked logits are set to MASK_VALUE
        // (not -inf); keys past the query's `len` are all masked, and so are
        // the padding lanes, so their weights below are exactly 0.
        let mut totals = [0f32; QB];
        for b in 0..nq {
            let sv = &mut s[b * nkp..b * nkp + lenp];
            totals[b] = softmax_row(sv, &mask.masked[qis[b]], lens[b], mask_value);
        }
        // Weighted values, QB queries per value row.
        let mut acc = [[0f32; ACC]; QB];
        #[cfg(target_arch = "x86_64")]
        let vectorised = AVX512 && key_size % LANES == 0;
        #[cfg(not(target_arch = "x86_64"))]
        let vectorised = false;
        if vectorised {
            #[cfg(target_arch = "x86_64")]
            x86::weighted_values(&values, len, key_size, s.as_ptr(), nkp, &mut acc);
        } else {
            for j in 0..len {
                let v = values.row(j, key_size);
                for (b, acc) in acc.iter_mut().enumerate() {
                    let p = s[b * nkp + j];
                    for d in 0..key_size {
                        acc[d] = madd::<FMA>(acc[d], p, v[d]);
                    }
                }
            }
        }
        for b in 0..nq {
            let out = std::slice::from_raw_parts_mut(out_ptr(block * QB + b), key_size);
            let inv = 1.0 / totals[b];
            for d in 0..key_size {
                out[d] = acc[b][d] * inv;
            }
        }
    }
}

/// One query's logits `sv` (a multiple of 16 long) to unnormalised
/// softmax weights in place, as the reference masks them: keys in `masked`
/// and from `len` on get `MASK_VALUE` (not -inf), so their weights are
/// exactly 0 next to any real logit. Returns the weights' sum.
#[inline(always)]
fn softmax_row(sv: &mut [f32], masked: &[u32], len: usize, mask_value: f32) -> f32 {
    for &j in masked {
        sv[j as usize] = mask_value;
    }
    sv[len..].fill(mask_value);
    let mut mx = [f32::NEG_INFINITY; LANES];
    for c in sv.chunks_exact(LANES) {
        for l in 0..LANES {
            mx[l] = if c[l] > mx[l] { c[l] } else { mx[l] };
        }
    }
    let max = mx.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let mut tot = [0f32; LANES];
    for c in sv.chunks_exact_mut(LANES) {
        for l in 0..LANES {
            let e = exp_nonpositive(c[l] - max);
            c[l] = e;
            tot[l] += e;
        }
    }
    tot.iter().sum::<f32>()
}

/// The logits of QB queries against keys `0..lenp` (`kt` is `[key_size][nkp]`),
/// divided by `scale`, into `s[b * nkp + j]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn logits_portable<const FMA: bool>(
    kt: &[f32],
    nkp: usize,
    lenp: usize,
    qs: &[&[f32]; QB],
    key_size: usize,
    scale: f32,
    s: &mut [f32],
) {
    for j0 in (0..lenp).step_by(LANES) {
        for (b, q) in qs.iter().enumerate() {
            let mut acc = [0f32; LANES];
            for (d, &qd) in q[..key_size].iter().enumerate() {
                let row = &kt[d * nkp + j0..d * nkp + j0 + LANES];
                for l in 0..LANES {
                    acc[l] = madd::<FMA>(acc[l], qd, row[l]);
                }
            }
            for l in 0..LANES {
                s[b * nkp + j0 + l] = acc[l] / scale;
            }
        }
    }
}

/// The attention's two hot loops in AVX-512 intrinsics (the auto-vectoriser
/// turned the 4-query blocks into scalar code).
#[cfg(target_arch = "x86_64")]
// Index loops over register arrays read like the math and unroll fully.
#[allow(clippy::needless_range_loop)]
mod x86 {
    use super::{KeyRows, LANES, QB};
    use std::arch::x86_64::*;

    /// `kt[d * nkp + j] = key_j[d]` for `j < nkp` (zero past `nk`), 16 x 16
    /// blocks at a time through registers; `key_size` a multiple of 16.
    ///
    /// # Safety
    /// AVX-512F; `keys` valid for `nk` rows of `key_size`; `kt` holds
    /// `key_size * nkp` values; `nkp` a multiple of 16, at least `nk`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transpose_keys(
        keys: &KeyRows,
        nk: usize,
        key_size: usize,
        kt: *mut f32,
        nkp: usize,
    ) {
        for j0 in (0..nkp).step_by(LANES) {
            for d0 in (0..key_size).step_by(LANES) {
                let rows: [__m512; LANES] = std::array::from_fn(|l| {
                    if j0 + l < nk {
                        _mm512_loadu_ps(keys.row(j0 + l, key_size).as_ptr().add(d0))
                    } else {
                        _mm512_setzero_ps()
                    }
                });
                let cols = crate::simd::transpose16(rows);
                for (c, col) in cols.iter().enumerate() {
                    _mm512_storeu_ps(kt.add((d0 + c) * nkp + j0), *col);
                }
            }
        }
    }

    /// As `logits_portable`, with FMA; `key_size` a multiple of 16.
    ///
    /// # Safety
    /// AVX-512F; `kt` holds `key_size * nkp` values, each `qs[b]` `key_size`,
    /// `s` `QB * nkp`; `lenp <= nkp`, both multiples of 16.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn logits(
        kt: *const f32,
        nkp: usize,
        lenp: usize,
        qs: &[*const f32; QB],
        key_size: usize,
        scale: f32,
        s: *mut f32,
    ) {
        let sc = _mm512_set1_ps(scale);
        let mut j0 = 0;
        // 2 key vectors x QB queries: 8 independent FMA chains.
        while j0 + 2 * LANES <= lenp {
            let mut acc = [[_mm512_setzero_ps(); 2]; QB];
            for d in 0..key_size {
                let r0 = _mm512_loadu_ps(kt.add(d * nkp + j0));
                let r1 = _mm512_loadu_ps(kt.add(d * nkp + j0 + LANES));
                for b in 0..QB {
                    let q = _mm512_set1_ps(*qs[b].add(d));
                    acc[b][0] = _mm512_fmadd_ps(q, r0, acc[b][0]);
                    acc[b][1] = _mm512_fmadd_ps(q, r1, acc[b][1]);
                }
            }
            for (b, acc) in acc.iter().enumerate() {
                _mm512_storeu_ps(s.add(b * nkp + j0), _mm512_div_ps(acc[0], sc));
                _mm512_storeu_ps(s.add(b * nkp + j0 + LANES), _mm512_div_ps(acc[1], sc));
            }
            j0 += 2 * LANES;
        }
        if j0 < lenp {
            let mut acc = [_mm512_setzero_ps(); QB];
            for d in 0..key_size {
                let r0 = _mm512_loadu_ps(kt.add(d * nkp + j0));
                for b in 0..QB {
                    let q = _mm512_set1_ps(*qs[b].add(d));
                    acc[b] = _mm512_fmadd_ps(q, r0, acc[b]);
                }
            }
            for (b, acc) in acc.iter().enumerate() {
                _mm512_storeu_ps(s.add(b * nkp + j0), _mm512_div_ps(*acc, sc));
            }
        }
    }

    /// `acc[b][d] += sum_j s[b * nkp + j] * v_j[d]` over `j < len`, with
    /// FMA; `key_size` a multiple of 16, at most `ACC`.
    ///
    /// # Safety
    /// AVX-512F; `values` valid for `len` rows of `key_size`; `s` holds
    /// `QB * nkp` values.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn weighted_values<const ACC: usize>(
        values: &KeyRows,
        len: usize,
        key_size: usize,
        s: *const f32,
        nkp: usize,
        acc: &mut [[f32; ACC]; QB],
    ) {
        let mut d0 = 0;
        while d0 < key_size {
            match (key_size - d0) / LANES {
                1 => chunk::<1, ACC>(values, len, key_size, s, nkp, acc, d0),
                2 => chunk::<2, ACC>(values, len, key_size, s, nkp, acc, d0),
                3 => chunk::<3, ACC>(values, len, key_size, s, nkp, acc, d0),
                _ => chunk::<4, ACC>(values, len, key_size, s, nkp, acc, d0),
            }
            d0 += 4 * LANES;
        }
    }

    /// Dimensions `d0..d0 + 16 NV` of [`weighted_values`]: QB x NV
    /// accumulators in registers.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn chunk<const NV: usize, const ACC: usize>(
        values: &KeyRows,
        len: usize,
        key_size: usize,
        s: *const f32,
        nkp: usize,
        acc: &mut [[f32; ACC]; QB],
        d0: usize,
    ) {
        let mut a = [[_mm512_setzero_ps(); NV]; QB];
        for j in 0..len {
            let v = values.row(j, key_size).as_ptr().add(d0);
            let vs: [__m512; NV] = std::array::from_fn(|c| _mm512_loadu_ps(v.add(c * LANES)));
            for b in 0..QB {
                let p = _mm512_set1_ps(*s.add(b * nkp + j));
                for c in 0..NV {
                    a[b][c] = _mm512_fmadd_ps(p, vs[c], a[b][c]);
                }
            }
        }
        for b in 0..QB {
            for c in 0..NV {
                _mm512_storeu_ps(acc[b].as_mut_ptr().add(d0 + c * LANES), a[b][c]);
            }
        }
    }
}

/// Queries per attention block.
const QB: usize = 4;
/// The largest key size the attention supports (its accumulators live on the stack).
const MAX_KS: usize = 256;

/// The largest key size [`attention`] supports.
pub const MAX_KEY_SIZE: usize = MAX_KS;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn attend_head_avx512(
    key_size: usize,
    job: &HeadJob<'_>,
    kt: &mut Vec<f32>,
    s: &mut Vec<f32>,
) {
    if key_size == 64 {
        attend_head::<true, true, 64, 64>(key_size, job, kt, s)
    } else {
        attend_head::<true, true, 0, MAX_KS>(key_size, job, kt, s)
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_head_avx2(
    key_size: usize,
    job: &HeadJob<'_>,
    kt: &mut Vec<f32>,
    s: &mut Vec<f32>,
) {
    if key_size == 64 {
        attend_head::<true, false, 64, 64>(key_size, job, kt, s)
    } else {
        attend_head::<true, false, 0, MAX_KS>(key_size, job, kt, s)
    }
}

/// Per-thread packed operands of [`attend_head_tiles`]: queries, keys,
/// weights and values as bf16 tiles, logits, outputs and weight sums in
/// f32. Grows to the largest head job, then stays.
#[cfg(target_arch = "x86_64")]
#[derive(Default)]
struct TileScratch {
    q: Vec<u16>,
    k: Vec<u16>,
    p: Vec<u16>,
    v: Vec<u16>,
    s: Vec<f32>,
    o: Vec<f32>,
    totals: Vec<f32>,
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    static TILE_SCRATCH: std::cell::RefCell<TileScratch> =
        std::cell::RefCell::new(TileScratch::default());
}

/// [`attend_head`] in fast mode on AMX tiles: queries, keys, the
/// unnormalised softmax weights and values are rounded to bf16 (as fast
/// mode's matmuls round their operands) and multiplied with f32
/// accumulation; masking and the softmax stay in f32 as in [`attend_head`].
///
/// # Safety
/// As [`attention`]; [`crate::tiles::available`] and AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn attend_head_tiles(key_size: usize, job: &HeadJob<'_>, ts: &mut TileScratch) {
    use crate::tiles;
    use crate::util::grow;
    let (keys, values, mask, queries) = (job.keys, job.values, job.mask, job.queries.clone());
    let (nq, nk) = (queries.len(), keys.len());
    let (mt, nt) = (nq.div_ceil(tiles::TILE_ROWS), nk.div_ceil(tiles::TILE_COLS));
    let ldc = nt * tiles::TILE_COLS;
    let q_row = |n: usize| std::slice::from_raw_parts(job.q.ptr.add(n * job.q.stride), key_size);
    grow(&mut ts.q, tiles::a_len(nq, key_size));
    grow(&mut ts.k, tiles::b_len(key_size, nk));
    grow(&mut ts.s, mt * tiles::TILE_ROWS * ldc);
    // The 1 / sqrt(key_size) goes into the queries (exact for the
    // released key size 64, a power of two).
    let scale = (key_size as f32).sqrt();
    tiles::pack_a_scaled(nq, key_size, 1.0 / scale, q_row, &mut ts.q);
    tiles::pack_b_columns(key_size, nk, |j| keys.row(j, key_size), &mut ts.k);
    let dims = [mt, key_size.div_ceil(tiles::TILE_K), nt];
    tiles::matmul(&ts.q, &ts.k, dims, &mut ts.s, ldc);
    let mask_value = MASK_VALUE;
    grow(&mut ts.totals, nq);
    for (n, total) in ts.totals[..nq].iter_mut().enumerate() {
        let qi = queries.start + n;
        let len = mask.len[qi];
        let lenp = len.div_ceil(LANES) * LANES;
        let row = &mut ts.s[n * ldc..(n + 1) * ldc];
        *total = softmax_row(&mut row[..lenp], &mask.masked[qi], len, mask_value);
        // Keys past the query's range weigh exactly 0 in the product.
        row[lenp..].fill(0.0);
    }
    let s = &ts.s;
    grow(&mut ts.p, tiles::a_len(nq, nk));
    grow(&mut ts.v, tiles::b_len(nk, key_size));
    tiles::pack_a(nq, nk, |n| &s[n * ldc..n * ldc + nk], &mut ts.p);
    tiles::pack_b_rows(nk, key_size, |j| values.row(j, key_size), &mut ts.v);
    let dt = key_size.div_ceil(tiles::TILE_COLS);
    let ldo = dt * tiles::TILE_COLS;
    grow(&mut ts.o, mt * tiles::TILE_ROWS * ldo);
    tiles::matmul(
        &ts.p,
        &ts.v,
        [mt, nk.div_ceil(tiles::TILE_K), dt],
        &mut ts.o,
        ldo,
    );
    for (n, total) in ts.totals[..nq].iter().enumerate() {
        let out = std::slice::from_raw_parts_mut(
            (job.out.ptr as *mut f32).add(n * job.out.stride),
            key_size,
        );
        let inv = 1.0 / total;
        for (o, &a) in out.iter_mut().zip(&ts.o[n * ldo..n * ldo + key_size]) {
            *o = a * inv;
        }
    }
}

/// One attention job: a head of one segment of one window.
struct HeadJob<'a> {
    keys: KeyRows,
    values: KeyRows,
    mask: &'a AttentionMask,
    queries: std::ops::Range<usize>,
    /// The `n`-th query's head values at `ptr + n * stride` (`rows` unused).
    q: Rows,
    /// Where the `n`-th query's output goes (`rows` unused).
    out: Rows,
}

// SAFETY: the pointers are read-only views of buffers that outlive the pool
// job, except `out`, whose rows x head columns are disjoint between jobs.
unsafe impl Send for HeadJob<'_> {}
unsafe impl Sync for HeadJob<'_> {}

/// Runs every head job on the pool. With `bf16` (fast mode) and AMX
/// usable, on tiles ([`attend_head_tiles`]); otherwise in f32 (AVX-512,
/// AVX2 + FMA or portable: [`Isa`]).
///
/// # Safety
/// Every job's pointers are valid for the rows its mask and queries name,
/// and no two jobs write the same output values.
unsafe fn run_jobs(pool: &Pool, key_size: usize, jobs: &[HeadJob<'_>], bf16: bool) {
    let isa = Isa::get();
    #[cfg(target_arch = "x86_64")]
    if bf16 && isa == Isa::Avx512 && crate::tiles::available() {
        pool.run(jobs.len(), |i| {
            TILE_SCRATCH.with(|cell| attend_head_tiles(key_size, &jobs[i], &mut cell.borrow_mut()));
        });
        return;
    }
    let _ = bf16;
    pool.run(jobs.len(), |i| {
        let job = &jobs[i];
        ATTN_SCRATCH.with(|cell| {
            let (kt, s) = &mut *cell.borrow_mut();
            #[cfg(target_arch = "x86_64")]
            match isa {
                Isa::Avx512 => return attend_head_avx512(key_size, job, kt, s),
                Isa::Avx2 => return attend_head_avx2(key_size, job, kt, s),
                Isa::Portable => {}
            }
            let _ = isa;
            attend_head::<false, false, 0, MAX_KS>(key_size, job, kt, s);
        });
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reproducible value in [-1, 1).
    fn noise(i: usize, seed: usize) -> f32 {
        let x = (i as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (seed as u64 * 0xbf58_476d);
        let x = (x ^ (x >> 29)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((x >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }

    /// Every build of the attention (the dispatched one, the AVX2 one where
    /// the CPU has it, and the portable one, forced) against an f64
    /// computation, over a
    /// cached prefix plus own rows, with masked keys inside a query's range.
    #[test]
    fn attention_matches_f64_on_every_build() {
        let pool = Pool::new(2).unwrap();
        for (ks, nq, np) in [
            (64usize, 23usize, 7usize),
            (32, 9, 0),
            (48, 5, 3),
            (24, 6, 2),
        ] {
            let nk = np + nq;
            let stride = 3 * ks; // rows wider than one head, as in the model
            let own: Vec<f32> = (0..nq * stride).map(|i| noise(i, ks) * 2.0).collect();
            let prefix: Vec<f32> = (0..np * 2 * ks).map(|i| noise(i, ks + 1) * 2.0).collect();
            // own row r: q = [0, ks), k = [ks, 2ks), v = [2ks, 3ks); prefix row: k then v.
            let mask = AttentionMask {
                keys: nk,
                len: (0..nq).map(|q| (np + q + 1 + q % 3).min(nk)).collect(),
                masked: (0..nq)
                    .map(|q| {
                        if q % 4 == 1 {
                            vec![0, (np + q) as u32]
                        } else {
                            vec![]
                        }
                    })
                    .collect(),
            };
            let keys = KeyRows {
                prefix: Rows {
                    ptr: prefix.as_ptr(),
                    rows: np,
                    stride: 2 * ks,
                },
                own: Rows {
                    ptr: own[ks..].as_ptr(),
                    rows: nq,
                    stride,
                },
            };
            let values = KeyRows {
                prefix: Rows {
                    ptr: prefix.as_ptr().wrapping_add(ks),
                    rows: np,
                    stride: 2 * ks,
                },
                own: Rows {
                    ptr: own[2 * ks..].as_ptr(),
                    rows: nq,
                    stride,
                },
            };
            // Key (or value) j: prefix row j holds k then v; own row r holds q, k, v.
            let key = |j: usize, v: bool| -> Vec<f64> {
                let at = if j < np {
                    j * 2 * ks + usize::from(v) * ks
                } else {
                    (j - np) * stride + ks + usize::from(v) * ks
                };
                let rows = if j < np { &prefix } else { &own };
                rows[at..at + ks].iter().map(|&x| x as f64).collect()
            };
            let mut want = vec![0f64; nq * ks];
            for q in 0..nq {
                let qv: Vec<f64> = own[q * stride..q * stride + ks]
                    .iter()
                    .map(|&x| x as f64)
                    .collect();
                let logits: Vec<f64> = (0..nk)
                    .map(|j| {
                        let ok = j < mask.len[q] && !mask.masked[q].contains(&(j as u32));
                        if ok {
                            qv.iter()
                                .zip(key(j, false))
                                .map(|(a, b)| a * b)
                                .sum::<f64>()
                                / (ks as f64).sqrt()
                        } else {
                            -1e30
                        }
                    })
                    .collect();
                let max = logits.iter().cloned().fold(f64::MIN, f64::max);
                let e: Vec<f64> = logits.iter().map(|l| (l - max).exp()).collect();
                let tot: f64 = e.iter().sum();
                for (j, ej) in e.iter().enumerate() {
                    for (d, v) in key(j, true).iter().enumerate() {
                        want[q * ks + d] += ej / tot * v;
                    }
                }
            }
            let run = |build: usize| -> Vec<f32> {
                let mut out = vec![f32::NAN; nq * ks];
                let job = HeadJob {
                    keys,
                    values,
                    mask: &mask,
                    queries: 0..nq,
                    q: Rows {
                        ptr: own.as_ptr(),
                        rows: 0,
                        stride,
                    },
                    out: Rows {
                        ptr: out.as_mut_ptr(),
                        rows: 0,
                        stride: ks,
                    },
                };
                // SAFETY: the buffers above hold every row the job names.
                unsafe {
                    match build {
                        0 => run_jobs(&pool, ks, std::slice::from_ref(&job), false),
                        2 => run_jobs(&pool, ks, std::slice::from_ref(&job), true),
                        #[cfg(target_arch = "x86_64")]
                        3 => {
                            let (mut kt, mut s) = (Vec::new(), Vec::new());
                            attend_head_avx2(ks, &job, &mut kt, &mut s);
                        }
                        _ => {
                            let (mut kt, mut s) = (Vec::new(), Vec::new());
                            attend_head::<false, false, 0, MAX_KS>(ks, &job, &mut kt, &mut s);
                        }
                    }
                }
                out
            };
            // Build 3, the AVX2 one, also where the dispatch (build 0)
            // picks AVX-512.
            let avx2 = cfg!(target_arch = "x86_64") && crate::cpu::cpu_features().avx2_fma;
            if !avx2 {
                let isa = crate::require_isa::Isa::Avx2;
                crate::require_isa::skip_or_fail(isa, "AVX2 build", "no AVX2 + FMA");
            }
            for build in [0, 1, 3] {
                if build == 3 && !avx2 {
                    continue;
                }
                let got = run(build);
                for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (g as f64 - w).abs() < 1e-5,
                        "key size {ks}, build {build}, value {i}: {g} vs {w}"
                    );
                }
            }
            // Fast mode on AMX: queries, keys, weights and values rounded
            // to bf16 (relative 2^-9 each). With |q|, |k|, |v| <= 2 a logit
            // moves by at most 2 * 2^-9 * ks * 4 / sqrt(ks) = 0.25 at ks = 64
            // in the worst case but ~0.02 typically; the outputs (|v| <= 2)
            // are held to 0.05, about eight times what this test measures, and must
            // differ from f32 somewhere (or the tiles did not run).
            if crate::tiles::available() {
                let got = run(2);
                let worst = got
                    .iter()
                    .zip(&want)
                    .map(|(&g, &w)| (g as f64 - w).abs())
                    .fold(0f64, f64::max);
                assert!(worst < 0.05, "key size {ks}, tiles: max error {worst}");
                assert!(
                    worst > 1e-6,
                    "key size {ks}: tiles gave f32's numbers ({worst})"
                );
                eprintln!("key size {ks}: bf16 tiles max abs error {worst:.2e}");
            } else {
                let isa = crate::require_isa::Isa::Amx;
                let f = crate::cpu::cpu_features();
                crate::require_isa::skip_or_fail(isa, "AMX tiles build", f);
            }
        }
    }
}
