//! The AMX kernels: `tdpbf16ps` through stable `asm!` (Rust's AMX
//! intrinsics are nightly-only), in two layouts:
//!
//! - `P = 1` ([`crate::Kernel::Bf16Amx`], fast mode): weights and
//!   activations rounded to bf16;
//! - `P = 3` ([`crate::Kernel::F32AmxSplit`], exact mode): every f32 weight
//!   and activation split into three bf16 parts that sum to it exactly
//!   ([`split`]), and the six products of parts that carry f32's 24 bits
//!   per k. The three left out are below 2^-25 of `a b`; products of bf16
//!   values are exact in the f32 accumulator, so the result is as accurate
//!   as an f32 FMA loop (`tests/correctness.rs` holds it to the f32 `gemm`
//!   crate's own error against f64) at six times the tile work, which AMX
//!   still does faster than the FMA units (measurements: docs/benchmarks.md,
//!   "Kernel design measurements").
//!
//! Design:
//! - all 8 tiles are 16 rows x 64 bytes: C tiles tmm0-3 (16 x 16 f32),
//!   A tiles tmm4-5 (16 rows x 32 bf16), B tiles tmm6-7 (16 k-pairs x 16
//!   columns, the "VNNI" pair layout `tdpbf16ps` expects);
//! - `P = 1`: one row tile x the 32 columns of two panels per tile call
//!   (4 C tiles; each A tile, read from L2, feeds four products, the B
//!   tiles come from L1), a 2 x 2 block of row tiles x one panel for a
//!   group's last odd panel (1 x 2 for a last odd row tile), faster than
//!   2 x 2 everywhere;
//! - `P = 3`: 2 x 2 row tiles x one panel, the six part products per
//!   k-block in an order that reloads two of the four operand tiles between
//!   groups of four products, each load right after the last product that
//!   reads its tile (tiles are not renamed), faster than the plain order;
//! - weights packed once into `[panel of 32 cols][k-block of 32][P parts][2
//!   tiles]` 1 KiB tiles in 2 MiB huge pages (see `scratch`);
//! - activations rounded to bf16 (AVX-512, the rounding of
//!   [`crate::f32_to_bf16_bits`]) and packed per call into
//!   `[row tile][k-block][P][16][32]` 1 KiB tiles, by both threads in parts
//!   of one row tile x 512 values of k, or given packed
//!   ([`crate::Staged`]): a layer can also round its finished blocks
//!   straight into the next layer's tiles, so the MLP's hidden layer is
//!   never written in f32;
//! - work units of up to 16 pairs of row tiles x a group of column panels,
//!   taken dynamically. Inside a unit: K chunk (8 k-blocks = 256 values,
//!   4 for `P = 3`) outermost, then panel, then row tiles, so the chunk's
//!   activations stay in L2 across the unit's panels and a panel's chunk of
//!   weights stays in L1 across the row tiles; f32 partial sums wait in a
//!   per-thread buffer (at most 512 KiB) between chunks, and the last chunk
//!   finishes each 32 x 32 block (bias, epilogue, AVX-512) into the output
//!   while it is hot;
//! - every tile call `prefetcht1`s its share of the weights two panel-chunks
//!   ahead, so the DRAM stream never waits for a whole chunk;
//! - the column group is ~1/8 of the panels where the activations stay in
//!   L2 anyway (one row block of <= 768 KiB), else as wide as the partial-sum
//!   budget allows (M = 152, K = 5120: 1.6 MB of activations per unit).
//!
//! Why this shape: it is bound by the weight stream at small M (hence
//! `prefetcht1`, which keeps more misses in flight) and by memory traffic at
//! large M (hence the chunk order); the measurements and what was tried and
//! not kept are in docs/benchmarks.md, "Kernel design measurements".
//!
//! Tile configuration is per thread: each thread loads it before its first
//! work unit of a job and releases the tiles at the end, so a pool thread
//! never holds AMX state between jobs.

use crate::bf16::{bf16_bits_to_f32, f32_to_bf16_bits};
use crate::scratch::AVec;

/// Columns per weight panel (two 16-column tiles).
pub(crate) const NP: usize = 32;
/// k values per tile (32 bf16 = 64 bytes per tile row).
pub(crate) const KB: usize = 32;

/// Packs `w` (`[k, n]` row-major f32) into the AMX B-tile layout, as `P`
/// bf16 parts per weight (ties to even): `P = 1` is the weight rounded to
/// bf16 (fast mode); `P = 3` is the split of [`split`] (exact mode), the
/// parts of one (panel, k-block) side by side, part-major.
pub(crate) fn pack_weights<const P: usize>(w: &[f32], k: usize, n: usize) -> AVec<u16> {
    let panels = n.div_ceil(NP);
    let kblocks = k.div_ceil(KB);
    let mut packed = AVec::<u16>::zeroed(panels * kblocks * P * 2 * 16 * 32);
    let dst = packed.as_mut_slice();
    for p in 0..k {
        let (kb, kk) = (p / KB, p % KB);
        let (rr, e) = (kk / 2, kk % 2);
        let row = &w[p * n..(p + 1) * n];
        for (j, &v) in row.iter().enumerate() {
            let (jp, jj) = (j / NP, j % NP);
            let (t, c) = (jj / 16, jj % 16);
            let parts = split::<P>(v);
            for (part, &bits) in parts.iter().enumerate() {
                let idx = (((((jp * kblocks + kb) * P + part) * 2 + t) * 16 + rr) * 16 + c) * 2 + e;
                dst[idx] = bits;
            }
        }
    }
    packed
}

/// `v` as `P` bf16 values (bits) whose sum is `v`: the first is `v` rounded
/// to bf16, each next one the rounded remainder. With `P = 3` the sum is
/// exact for every finite f32 whose third part is a normal bf16 (|v| above
/// ~1e-33): 8 + 8 + 8 significant bits cover f32's 24, and each remainder
/// is exact in f32.
pub(crate) fn split<const P: usize>(v: f32) -> [u16; P] {
    let mut parts = [0u16; P];
    let mut r = v;
    for part in parts.iter_mut() {
        *part = f32_to_bf16_bits(r);
        r -= bf16_bits_to_f32(*part);
    }
    parts
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::{configure_tiles, forward, pack_input, release_tiles, stage_with};

/// A matmul's input: f32 rows, or A tiles already packed.
#[cfg(target_arch = "x86_64")]
pub(crate) enum Input<'a> {
    Rows(&'a [f32]),
    Tiles(&'a [u16]),
}

/// A matmul's output: f32 rows, or the A tiles of the next layer's input.
#[cfg(target_arch = "x86_64")]
pub(crate) enum Output<'a> {
    Rows(&'a mut [f32]),
    Tiles(&'a mut [u16]),
}

/// u16 values of the `P`-part A tiles of an `m x k` input: row tiles of 16
/// and k-blocks of 32, both zero padded.
pub(crate) fn tile_values<const P: usize>(m: usize, k: usize) -> usize {
    m.div_ceil(16) * k.div_ceil(KB) * 512 * P
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{tile_values, Input, Output, KB, NP};
    use crate::kind::Epilogue;
    use crate::pool::wait_until;
    use crate::pool::Pool;
    use crate::scratch::AVec;
    use crate::util::{div_ceil, SendPtr};
    use std::arch::asm;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// At most this many pairs of row tiles per work unit (512 rows): the
    /// unit's activations for one K chunk (16 KiB per pair) stay in L2
    /// while the unit's column panels pass over them.
    const MAX_PAIRS: usize = 16;
    /// k-blocks per activation packing part (512 values of k).
    const PACK_KB: usize = 16;
    /// At most this many column panels per work unit (1024 columns).
    const MAX_GROUP: usize = 32;
    /// At most this many column panels per unit where the activations stay
    /// in L2 anyway (narrow units balance better).
    const RESIDENT_GROUP: usize = 8;
    /// Bytes of partial sums per thread (pairs x panels x 4 KiB): they stay
    /// in L2 between K chunks.
    const CBUF_MAX: usize = 512 << 10;
    /// A row block's packed activations up to this size stay in L2 from
    /// one unit to the next.
    const A_RESIDENT: usize = 768 << 10;
    /// k-blocks per chunk (256 values of k): one panel's 16 KiB of weights
    /// for a chunk stay in L1 while every pair of row tiles passes over
    /// them. 8 was faster than 16 in a register-only microbenchmark (2.0
    /// vs 1.85 TFLOP/s on one core: with 16, A and B no longer share L1).
    const KCH: usize = 8;
    /// k-blocks per chunk for the three-part (exact) layout: a panel's
    /// chunk of weights is three times as large per k-block.
    const KCH3: usize = 4;
    /// f32 accumulator row stride in bytes (32 columns).
    const CSTRIDE: usize = NP * 4;
    /// Which block ahead of the current one (in a unit's order) the tile
    /// calls prefetch.
    const PF_AHEAD: usize = 2;
    /// Bytes of one (panel, k-block) of packed weights: two 1 KiB tiles.
    const BKB: usize = 2048;

    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    const CONFIG: TileConfig = {
        let mut colsb = [0u16; 16];
        let mut rows = [0u8; 16];
        let mut i = 0;
        while i < 8 {
            colsb[i] = 64;
            rows[i] = 16;
            i += 1;
        }
        TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb,
            rows,
        }
    };

    /// How one call's output is cut into work units.
    #[derive(Clone, Copy)]
    struct Plan {
        m: usize,
        n: usize,
        kblocks: usize,
        mtiles: usize,
        pairs: usize,
        panels: usize,
        /// Pairs of row tiles per row block.
        mb: usize,
        /// Panels per column group.
        group: usize,
        row_blocks: usize,
        col_groups: usize,
    }

    impl Plan {
        fn new(m: usize, n: usize, k: usize, threads: usize) -> Plan {
            let kblocks = div_ceil(k, KB);
            let mtiles = div_ceil(m, 16);
            let pairs = div_ceil(mtiles, 2);
            let panels = div_ceil(n, NP);
            let row_blocks = div_ceil(pairs, MAX_PAIRS);
            // Even row blocks (38 pairs -> 13 + 13 + 12, not 16 + 16 + 6).
            let mb = div_ceil(pairs, row_blocks);
            // A unit reads its row block's activations once (K chunk
            // outermost). Where they stay in L2 across units (one row block
            // of at most A_RESIDENT bytes) narrow groups are free, and ~4
            // units per thread keep the dynamic hand-out balanced when a
            // thread is descheduled. Otherwise wide groups cut the re-reads
            // (M = 152, K = 5120: 1.6 MB of activations per unit), up to the
            // partial-sum budget of CBUF_MAX bytes per thread.
            let a_block = mb * 2 * kblocks * 1024;
            let cap = (CBUF_MAX / (mb * 4096)).clamp(1, MAX_GROUP);
            let group = if row_blocks == 1 && a_block <= A_RESIDENT {
                (panels / (4 * threads)).clamp(1, RESIDENT_GROUP.min(cap))
            } else {
                div_ceil(panels, 2 * threads).clamp(1, cap)
            };
            let col_groups = div_ceil(panels, group);
            Plan {
                m,
                n,
                kblocks,
                mtiles,
                pairs,
                panels,
                mb,
                group,
                row_blocks,
                col_groups,
            }
        }

        fn units(&self) -> usize {
            self.row_blocks * self.col_groups
        }

        /// f32 values of one thread's partial sums.
        fn cslot(&self) -> usize {
            self.mb * self.group * 32 * NP
        }
    }

    /// `out = epi(x @ w + bias)` on AMX, with `P` bf16 parts per weight and
    /// per activation (`packed` from [`super::pack_weights`] with the same
    /// `P`). `P = 1`: one product per k (fast mode). `P = 3`: the six
    /// products of parts whose exponents sum to at most two steps below the
    /// leading one (`a1 b1, a2 b1, a1 b2, a3 b1, a2 b2, a1 b3`), which leave
    /// out terms below 2^-25 of each `a b` (exact mode: f32 accuracy).
    /// `bias` is padded to a multiple of 32.
    ///
    /// Only called when [`crate::cpu_features`] found AMX and the OS granted
    /// tile permission.
    ///
    /// `input` is `m x k` f32 rows (packed here) or tiles already packed
    /// ([`pack_input`]); `output` is `m x n` f32 rows or the tiles of the
    /// next layer's input ([`Output::Tiles`]).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward<const P: usize>(
        packed: &AVec<u16>,
        bias: &[f32],
        k: usize,
        n: usize,
        input: Input<'_>,
        m: usize,
        output: Output<'_>,
        pool: &Pool,
        epi: Epilogue,
    ) {
        let plan = Plan::new(m, n, k, pool.threads());
        let mut scratch = pool.lock_scratch();
        let (apack, xs) = match input {
            Input::Rows(x) => (
                SendPtr::new(scratch.a.ensure(tile_values::<P>(m, k) * 2) as *mut u16),
                Some(SendPtr::from_const(x.as_ptr())),
            ),
            Input::Tiles(t) => (SendPtr::from_const(t.as_ptr()), None),
        };
        let cslot = plan.cslot();
        let cbuf = SendPtr::new(scratch.c.ensure(pool.threads() * cslot * 4) as *mut f32);
        let sink = match output {
            Output::Rows(out) => Sink::Rows(SendPtr::new(out.as_mut_ptr())),
            Output::Tiles(t) => Sink::Tiles(SendPtr::new(t.as_mut_ptr())),
        };
        let bp = SendPtr::from_const(packed.as_ptr());
        let biasp = SendPtr::from_const(bias.as_ptr());
        let next_pack = AtomicUsize::new(0);
        let packed_parts = AtomicUsize::new(0);
        let next_unit = AtomicUsize::new(0);
        let slots = AtomicUsize::new(0);
        let units = plan.units();
        let parts = if xs.is_some() { pack_parts(m, k) } else { 0 };
        pool.run_job(&|| {
            // Rows are packed first; pre-packed tiles skip this.
            while let Some(xs) = xs {
                let part = next_pack.fetch_add(1, Ordering::Relaxed);
                if part >= parts {
                    break;
                }
                // SAFETY: each part of the scratch is written by the one
                // thread that took it; x holds m*k floats; the scratch holds
                // tile_values(m, k); the AMX kernel is only chosen on CPUs
                // with AVX-512F.
                unsafe { pack_part::<P>(xs.get(), m, k, part, apack.get()) };
                packed_parts.fetch_add(1, Ordering::Release);
            }
            wait_until(|| packed_parts.load(Ordering::Acquire) == parts);
            let slot = slots.fetch_add(1, Ordering::Relaxed);
            // SAFETY: each joining thread gets its own slot (a thread joins a
            // job at most once, so slot < threads).
            let c = unsafe { cbuf.get().add(slot * cslot) };
            let mut configured = false;
            loop {
                let u = next_unit.fetch_add(1, Ordering::Relaxed);
                if u >= units {
                    break;
                }
                let (rb, cg) = (u / plan.col_groups, u % plan.col_groups);
                let prs = rb * plan.mb..((rb + 1) * plan.mb).min(plan.pairs);
                let pans = cg * plan.group..((cg + 1) * plan.group).min(plan.panels);
                // SAFETY: AMX is available and permitted (checked when the
                // kernel was chosen); tiles are configured for this thread
                // before the first tile instruction; each unit writes
                // disjoint output tiles; `c` holds this thread's cslot.
                unsafe {
                    if !configured {
                        configure_tiles();
                        configured = true;
                    }
                    compute::<P>(
                        &plan,
                        apack.get(),
                        bp.get(),
                        biasp.get(),
                        sink,
                        c,
                        prs,
                        pans,
                        epi,
                    );
                }
            }
            if configured {
                // SAFETY: tiles were configured on this thread.
                unsafe { release_tiles() };
            }
        });
    }

    /// Where [`compute`] writes finished blocks.
    #[derive(Clone, Copy)]
    enum Sink {
        /// `m x n` f32 rows.
        Rows(SendPtr<f32>),
        /// The A tiles (`P` parts) of a next layer whose input width is `n`.
        Tiles(SendPtr<u16>),
    }

    /// Packs `x` (`m x k` f32 rows) into `P`-part A tiles at `dst`
    /// ([`super::tile_values`] values), as [`forward`] does before its
    /// tiles run.
    pub(crate) fn pack_input<const P: usize>(
        x: &[f32],
        m: usize,
        k: usize,
        dst: &mut [u16],
        pool: &Pool,
    ) {
        assert!(x.len() >= m * k && dst.len() >= super::tile_values::<P>(m, k));
        let parts = pack_parts(m, k);
        let next = AtomicUsize::new(0);
        let xs = SendPtr::from_const(x.as_ptr());
        let dp = SendPtr::new(dst.as_mut_ptr());
        pool.run_job(&|| loop {
            let part = next.fetch_add(1, Ordering::Relaxed);
            if part >= parts {
                break;
            }
            // SAFETY: as in `forward`'s packing: disjoint parts, sizes
            // checked above, AVX-512F present where AMX is.
            unsafe { pack_part::<P>(xs.get(), m, k, part, dp.get()) };
        });
    }

    /// Packs the `m x k` input whose row `i` `fill(i, row)` writes into
    /// `P`-part A tiles at `dst`, one row tile at a time per thread: the
    /// rows pass through a per-thread 16-row buffer (in L1/L2) instead of
    /// an `m x k` f32 matrix.
    pub(crate) fn stage_with<const P: usize>(
        m: usize,
        k: usize,
        dst: &mut [u16],
        pool: &Pool,
        fill: &(dyn Fn(usize, &mut [f32]) + Sync),
    ) {
        assert!(dst.len() >= super::tile_values::<P>(m, k));
        let (tiles, kblocks) = (div_ceil(m, 16), div_ceil(k, KB));
        let mut scratch = pool.lock_scratch();
        let buf = SendPtr::new(scratch.c.ensure(pool.threads() * 16 * k * 4) as *mut f32);
        let dp = SendPtr::new(dst.as_mut_ptr());
        let (next, slots) = (AtomicUsize::new(0), AtomicUsize::new(0));
        pool.run_job(&|| {
            let slot = slots.fetch_add(1, Ordering::Relaxed);
            // SAFETY: each joining thread gets its own 16 rows of the
            // buffer (a thread joins a job at most once: slot < threads).
            let rows = unsafe { buf.get().add(slot * 16 * k) };
            loop {
                let t = next.fetch_add(1, Ordering::Relaxed);
                if t >= tiles {
                    break;
                }
                let n = (m - t * 16).min(16);
                for r in 0..n {
                    // SAFETY: row r of this thread's 16 rows.
                    fill(t * 16 + r, unsafe {
                        std::slice::from_raw_parts_mut(rows.add(r * k), k)
                    });
                }
                // SAFETY: the n rows were just written (k floats each); row
                // tile t of dst is written by this thread alone and holds
                // kblocks * 512 * P values; AVX-512F is present where AMX is.
                unsafe {
                    pack_rows_avx512::<P>(
                        rows,
                        n,
                        k,
                        0,
                        0..kblocks,
                        dp.get().add(t * kblocks * 512 * P),
                    )
                };
            }
        });
    }

    /// Packing parts of an `m x k` input: a row tile x PACK_KB k-blocks each,
    /// so that even 3 row tiles (M = 36) split evenly between the threads.
    fn pack_parts(m: usize, k: usize) -> usize {
        div_ceil(m, 16) * div_ceil(div_ceil(k, KB), PACK_KB)
    }

    /// Packs part `part` (of [`pack_parts`]) of `x` (`m x k` f32 rows) into
    /// the `P`-part A tiles at `tiles`.
    ///
    /// # Safety
    /// As [`pack_rows_avx512`]; `tiles` holds [`super::tile_values`]`(m, k)`
    /// values and no other thread writes this part.
    unsafe fn pack_part<const P: usize>(
        x: *const f32,
        m: usize,
        k: usize,
        part: usize,
        tiles: *mut u16,
    ) {
        let kblocks = div_ceil(k, KB);
        let kparts = div_ceil(kblocks, PACK_KB);
        let (mt, kp) = (part / kparts, part % kparts);
        let kbs = kp * PACK_KB..((kp + 1) * PACK_KB).min(kblocks);
        pack_rows_avx512::<P>(x, m, k, mt, kbs, tiles.add(mt * kblocks * 512 * P))
    }

    /// As [`finish`], but rounds `epi(c + bias)` into the `P`-part A tiles
    /// of a next layer whose input is this layer's `n` columns: the block of
    /// panel `jp` is that input's k-block `jp`. Rows from `m` up to the end
    /// of the last row tile and columns from `n` to the end of the k-block
    /// are written as zeros, as [`pack_rows_avx512`] pads them.
    ///
    /// # Safety
    /// AVX-512F present; `tiles` holds [`super::tile_values`]`(m, n)`
    /// values; `bias` has 32 values from `jp * 32`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn finish_tiles<const P: usize>(
        c: *const f32,
        bias: *const f32,
        tiles: *mut u16,
        m: usize,
        n: usize,
        mtiles: usize,
        row0: usize,
        jp: usize,
        epi: Epilogue,
    ) {
        use crate::activation::x86::{gelu16, tail_mask};
        use std::arch::x86_64::*;
        let col0 = jp * NP;
        let kblocks = div_ceil(n, KB);
        let cols = NP.min(n - col0);
        let (m0, m1) = (tail_mask(cols), tail_mask(cols.saturating_sub(16)));
        let b0 = _mm512_loadu_ps(bias.add(col0));
        let b1 = _mm512_loadu_ps(bias.add(col0 + 16));
        let end = (row0 + 32).min(mtiles * 16);
        for row in row0..end {
            let (rt, rr) = (row / 16, row % 16);
            let dst = tiles.add((rt * kblocks + jp) * 512 * P + rr * 32) as *mut __m256i;
            if row >= m {
                for part in 0..P {
                    _mm256_store_si256(dst.add(part * 32), _mm256_setzero_si256());
                    _mm256_store_si256(dst.add(part * 32 + 1), _mm256_setzero_si256());
                }
                continue;
            }
            let acc = c.add((row - row0) * NP);
            for (h, b, mk) in [(0, b0, m0), (1, b1, m1)] {
                let s = _mm512_add_ps(_mm512_load_ps(acc.add(h * 16)), b);
                let v = match epi {
                    Epilogue::Store => s,
                    Epilogue::Gelu => gelu16(s),
                    Epilogue::AddTo => unreachable!("tile outputs have no f32 residual"),
                };
                store_parts::<P>(_mm512_maskz_mov_ps(mk, v), dst.add(h));
            }
        }
    }

    /// 16 floats rounded to bf16 bits, ties to even, NaN quieted (the
    /// rounding of [`crate::f32_to_bf16_bits`]).
    #[inline(always)]
    unsafe fn round16(v: std::arch::x86_64::__m512) -> std::arch::x86_64::__m256i {
        use std::arch::x86_64::*;
        let bits = _mm512_castps_si512(v);
        let hi = _mm512_srli_epi32::<16>(bits);
        let lsb = _mm512_and_si512(hi, _mm512_set1_epi32(1));
        let rounded = _mm512_srli_epi32::<16>(_mm512_add_epi32(
            _mm512_add_epi32(bits, _mm512_set1_epi32(0x7fff)),
            lsb,
        ));
        let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
        let quiet = _mm512_or_si512(hi, _mm512_set1_epi32(0x0040));
        _mm512_cvtepi32_epi16(_mm512_mask_blend_epi32(nan, rounded, quiet))
    }

    /// Stores the `P` parts of `v` ([`super::split`]) at `dst`, `dst + 512`,
    /// ... (u16s).
    #[inline(always)]
    unsafe fn store_parts<const P: usize>(
        mut v: std::arch::x86_64::__m512,
        dst: *mut std::arch::x86_64::__m256i,
    ) {
        use std::arch::x86_64::*;
        for part in 0..P {
            let r = round16(v);
            _mm256_store_si256(dst.add(part * 32), r);
            if part + 1 < P {
                let back = _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(r));
                v = _mm512_sub_ps(v, _mm512_castsi512_ps(back));
            }
        }
    }

    /// Loads the tile configuration (all 8 tiles 16 x 64 B) on this thread.
    ///
    /// # Safety
    /// AMX present and permitted.
    pub(crate) unsafe fn configure_tiles() {
        asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly));
    }

    /// Returns this thread's tile state to the init state, so an idle pool
    /// thread carries no AMX state through context switches.
    ///
    /// # Safety
    /// AMX present and permitted.
    pub(crate) unsafe fn release_tiles() {
        asm!("tilerelease", options(nostack, nomem));
    }

    /// Rounds and packs the 16 rows of row tile `mt` into `[kb][P][16][32]`
    /// at `tile`, 16 values at a time, with the rounding of
    /// [`crate::f32_to_bf16_bits`] (ties to even, NaN quieted; not the
    /// hardware `vcvtne2ps2bf16`, which flushes denormals); with `P > 1`
    /// each next part is the rounded remainder, as [`super::split`].
    ///
    /// # Safety
    /// AVX-512F present; `x` holds `m * k` floats; `tile` has room for
    /// `kblocks * 512 * P` values, 32-byte aligned; packs k-blocks `kbs`.
    #[target_feature(enable = "avx512f")]
    unsafe fn pack_rows_avx512<const P: usize>(
        x: *const f32,
        m: usize,
        k: usize,
        mt: usize,
        kbs: std::ops::Range<usize>,
        tile: *mut u16,
    ) {
        use crate::activation::x86::tail_mask;
        use std::arch::x86_64::*;
        for r in 0..16 {
            let row = mt * 16 + r;
            if row + 1 < m && r < 15 {
                // The next row's run starts far away: ask for it early.
                let next = x.add((row + 1) * k + kbs.start * KB) as *const i8;
                _mm_prefetch::<_MM_HINT_T0>(next);
                _mm_prefetch::<_MM_HINT_T0>(next.add(64));
            }
            for kb in kbs.clone() {
                // A part is 512 u16 = 32 __m256i further on.
                let dst = tile.add(kb * 512 * P + r * 32) as *mut __m256i;
                if row < m {
                    let src = x.add(row * k + kb * KB);
                    let left = k - kb * KB;
                    let lo = _mm512_maskz_loadu_ps(tail_mask(left), src);
                    let hi = _mm512_maskz_loadu_ps(tail_mask(left.saturating_sub(16)), src.add(16));
                    store_parts::<P>(lo, dst);
                    store_parts::<P>(hi, dst.add(1));
                } else {
                    for part in 0..P {
                        _mm256_store_si256(dst.add(part * 32), _mm256_setzero_si256());
                        _mm256_store_si256(dst.add(part * 32 + 1), _mm256_setzero_si256());
                    }
                }
            }
        }
    }

    /// One work unit: row tiles of `pairs` x the columns of `panels`.
    ///
    /// Order: K chunk outermost, then panel, then pair, so a chunk's
    /// activations for the unit stay in L2 across its panels and a panel's
    /// chunk of weights stays in L1 across its pairs; partial sums go to
    /// `cbuf` between chunks, and the last chunk finishes each 32 x 32
    /// block into `out` while it is hot.
    ///
    /// The weights are read from DRAM once per call; each tile call also
    /// prefetches (into L2) its share of the next panel-chunk of weights,
    /// so the stream runs at DRAM speed while the tiles compute.
    #[allow(clippy::too_many_arguments)]
    unsafe fn compute<const P: usize>(
        plan: &Plan,
        apack: *const u16,
        bpack: *const u16,
        bias: *const f32,
        sink: Sink,
        cbuf: *mut f32,
        pairs: std::ops::Range<usize>,
        panels: std::ops::Range<usize>,
        epi: Epilogue,
    ) {
        let (m, n, kblocks, mtiles) = (plan.m, plan.n, plan.kblocks, plan.mtiles);
        let t0 = pairs.start * 2;
        let t1 = (pairs.end * 2).min(mtiles);
        let calls = pairs.len();
        // Lines of the next panel-chunk each tile call prefetches per
        // k-block, so that all calls of a block together cover its 32
        // lines per k-block.
        // The finished 32 x 32 block of sums at `c` whose top-left output
        // element is row `row0` of panel `jp`, into the sink.
        let finish_block = |c: *const f32, row0: usize, jp: usize| match sink {
            Sink::Rows(out) => finish(c, bias, out.get(), m, n, row0, jp * NP, epi),
            Sink::Tiles(dst) => finish_tiles::<P>(c, bias, dst.get(), m, n, mtiles, row0, jp, epi),
        };
        let kchunk = if P == 1 { KCH } else { KCH3 };
        let npf = div_ceil(BKB * P / 64, calls);
        let bbase = bpack as *const u8;
        let block = |jp: usize, kc0: usize| bbase.add((jp * kblocks + kc0) * BKB * P);
        let gw = panels.len();
        let nblocks = div_ceil(kblocks, kchunk) * gw;
        // Block `i` of the unit's order (chunk-major, then panel).
        let block_at =
            |i: usize| (i < nblocks).then(|| block(panels.start + i % gw, (i / gw) * kchunk));
        let mut kc0 = 0;
        while kc0 < kblocks {
            let kch = kchunk.min(kblocks - kc0);
            let first = kc0 == 0;
            let last = kc0 + kch == kblocks;
            let mut gi = 0;
            while gi < gw {
                let jp = panels.start + gi;
                if P == 1 && gi + 1 < gw {
                    // Two panels at once, one row tile per call: each A
                    // tile (from L2) feeds four products instead of two.
                    let rows = t1 - t0;
                    let npf1 = div_ceil(BKB / 64, rows);
                    let (b0, b1) = (block(jp, kc0), block(jp + 1, kc0));
                    let base = (kc0 / kchunk) * gw + gi + PF_AHEAD;
                    let (next0, next1) = (block_at(base), block_at(base + 1));
                    for (call, t) in (t0..t1).enumerate() {
                        let (pair, half) = ((t - t0) / 2, (t - t0) % 2);
                        let a = apack.add((t * kblocks + kc0) * 512);
                        let c0 = cbuf.add((pair * gw + gi) * 32 * NP + half * 16 * NP);
                        let c1 = cbuf.add((pair * gw + gi + 1) * 32 * NP + half * 16 * NP);
                        let pf = |nb: Option<*const u8>| match nb {
                            Some(nb) => (nb.add(call * npf1 * kch * 64), npf1),
                            None => (b0, 0),
                        };
                        let ((pf0, np0), (pf1, np1)) = (pf(next0), pf(next1));
                        tile_1x4(
                            a,
                            [b0 as *const u16, b1 as *const u16],
                            [c0, c1],
                            kch,
                            first,
                            [pf0, pf1],
                            np0.min(np1),
                        );
                    }
                    if last {
                        for pair in 0..div_ceil(rows, 2) {
                            for g in [gi, gi + 1] {
                                let c = cbuf.add((pair * gw + g) * 32 * NP);
                                finish_block(c, (t0 + 2 * pair) * 16, panels.start + g);
                            }
                        }
                    }
                    gi += 2;
                    continue;
                }
                let b = block(jp, kc0);
                let next = block_at((kc0 / kchunk) * gw + gi + PF_AHEAD);
                let mut t = t0;
                let mut call = 0;
                while t < t1 {
                    let pair = (t - t0) / 2;
                    let a0 = apack.add((t * kblocks + kc0) * 512 * P);
                    let c = cbuf.add((pair * gw + gi) * 32 * NP);
                    let (pf, np) = match next {
                        Some(nb) => (nb.add(call * npf * kch * 64), npf),
                        None => (b, 0),
                    };
                    let two = t + 1 < t1;
                    let b = b as *const u16;
                    match (two, P) {
                        (true, 1) => {
                            let a1 = apack.add(((t + 1) * kblocks + kc0) * 512);
                            tile_2x2(a0, a1, b, c, kch, first, pf, np);
                        }
                        (false, 1) => tile_1x2(a0, b, c, kch, first, pf, np),
                        (true, _) => {
                            let a1 = apack.add(((t + 1) * kblocks + kc0) * 512 * P);
                            tile3_2x2(a0, a1, b, c, kch, first, pf, np);
                        }
                        (false, _) => tile3_1x2(a0, b, c, kch, first, pf, np),
                    }
                    if last {
                        finish_block(c, t * 16, jp);
                    }
                    t += if two { 2 } else { 1 };
                    call += 1;
                }
                gi += 1;
            }
            kc0 += kch;
        }
    }

    /// Writes the valid part of one 32 x 32 block of sums (`c`, stride 32)
    /// whose top-left output element is `(row0, col0)`: `epi(c + bias)`.
    ///
    /// # Safety
    /// AVX-512F present; `out` is `m x n`, `bias` has 32 values from `col0`.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn finish(
        c: *const f32,
        bias: *const f32,
        out: *mut f32,
        m: usize,
        n: usize,
        row0: usize,
        col0: usize,
        epi: Epilogue,
    ) {
        use crate::activation::x86::{gelu16, tail_mask};
        use std::arch::x86_64::*;
        let cols = NP.min(n - col0);
        let (m0, m1) = (tail_mask(cols), tail_mask(cols.saturating_sub(16)));
        let b0 = _mm512_loadu_ps(bias.add(col0));
        let b1 = _mm512_loadu_ps(bias.add(col0 + 16));
        let rows = (row0 + 32).min(m) - row0;
        // One loop per epilogue, so the row loop has no branch.
        macro_rules! rows {
            (|$s:ident, $d:ident, $mk:ident| $v:expr) => {
                for r in 0..rows {
                    let acc = c.add(r * NP);
                    let dst = out.add((row0 + r) * n + col0);
                    for (h, b, $mk) in [(0, b0, m0), (16, b1, m1)] {
                        let $s = _mm512_add_ps(_mm512_load_ps(acc.add(h)), b);
                        let $d = dst.add(h);
                        _mm512_mask_storeu_ps($d, $mk, $v);
                    }
                }
            };
        }
        match epi {
            Epilogue::Store => rows!(|s, _d, _m| s),
            Epilogue::Gelu => rows!(|s, _d, _m| gelu16(s)),
            Epilogue::AddTo => rows!(|s, d, mk| _mm512_add_ps(_mm512_maskz_loadu_ps(mk, d), s)),
        }
    }

    /// C (32 x 32 f32 at `c`, row stride 128 B) (+)= A0/A1 tiles x B tiles
    /// over `kch` k-blocks, issuing `np` `prefetcht1` lines from `pf` per
    /// k-block (into L2: a core keeps more L2 misses than L1 misses in
    /// flight, and DRAM streaming with two threads measured 22-23 GB/s with
    /// `prefetcht1` against 16-19 GB/s with `prefetcht0`).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn tile_2x2(
        a0: *const u16,
        a1: *const u16,
        b: *const u16,
        c: *mut f32,
        kch: usize,
        zero: bool,
        pf: *const u8,
        np: usize,
    ) {
        asm!(
            "test {zero:e}, {zero:e}",
            "jz 2f",
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            "jmp 3f",
            "2:",
            "tileloadd tmm0, [{c} + {cs}*1]",
            "tileloadd tmm1, [{c} + {cs}*1 + 64]",
            "tileloadd tmm2, [{c} + {cs}*1 + 2048]",
            "tileloadd tmm3, [{c} + {cs}*1 + 2112]",
            "3:",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tileloadd tmm6, [{b} + {s}*1]",
            "tileloadd tmm5, [{a1} + {s}*1]",
            "tileloadd tmm7, [{b} + {s}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "mov {t}, {np}",
            "test {t}, {t}",
            "jz 5f",
            "4:",
            "prefetcht1 [{pf}]",
            "add {pf}, 64",
            "dec {t}",
            "jnz 4b",
            "5:",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 1024",
            "add {a1}, 1024",
            "add {b}, 2048",
            "dec {n}",
            "jnz 3b",
            "tilestored [{c} + {cs}*1], tmm0",
            "tilestored [{c} + {cs}*1 + 64], tmm1",
            "tilestored [{c} + {cs}*1 + 2048], tmm2",
            "tilestored [{c} + {cs}*1 + 2112], tmm3",
            zero = in(reg) zero as u32,
            c = in(reg) c,
            cs = in(reg) CSTRIDE,
            s = in(reg) 64usize,
            np = in(reg) np,
            t = out(reg) _,
            pf = inout(reg) pf => _,
            a0 = inout(reg) a0 => _,
            a1 = inout(reg) a1 => _,
            b = inout(reg) b => _,
            n = inout(reg) kch => _,
            options(nostack),
        );
    }

    /// As [`tile_2x2`] for a single row tile (16 x 32 f32 at `c`).
    #[inline(always)]
    unsafe fn tile_1x2(
        a0: *const u16,
        b: *const u16,
        c: *mut f32,
        kch: usize,
        zero: bool,
        pf: *const u8,
        np: usize,
    ) {
        asm!(
            "test {zero:e}, {zero:e}",
            "jz 2f",
            "tilezero tmm0",
            "tilezero tmm1",
            "jmp 3f",
            "2:",
            "tileloadd tmm0, [{c} + {cs}*1]",
            "tileloadd tmm1, [{c} + {cs}*1 + 64]",
            "3:",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tileloadd tmm6, [{b} + {s}*1]",
            "tileloadd tmm7, [{b} + {s}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "mov {t}, {np}",
            "test {t}, {t}",
            "jz 5f",
            "4:",
            "prefetcht1 [{pf}]",
            "add {pf}, 64",
            "dec {t}",
            "jnz 4b",
            "5:",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "add {a0}, 1024",
            "add {b}, 2048",
            "dec {n}",
            "jnz 3b",
            "tilestored [{c} + {cs}*1], tmm0",
            "tilestored [{c} + {cs}*1 + 64], tmm1",
            zero = in(reg) zero as u32,
            c = in(reg) c,
            cs = in(reg) CSTRIDE,
            s = in(reg) 64usize,
            np = in(reg) np,
            t = out(reg) _,
            pf = inout(reg) pf => _,
            a0 = inout(reg) a0 => _,
            b = inout(reg) b => _,
            n = inout(reg) kch => _,
            options(nostack),
        );
    }

    /// C (one row tile x the 32 columns of two panels: `c[0]`, `c[1]`,
    /// 16 x 32 f32 each, row stride 128 B) (+)= the A tile x 4 B tiles over
    /// `kch` k-blocks, prefetching `np` lines per k-block from each of
    /// `pf`. Against [`tile_2x2`]: 5 tile loads per 4 products instead of
    /// 4, but one A tile (from L2) per 4 products instead of two, and the B
    /// tiles come from L1.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn tile_1x4(
        a: *const u16,
        b: [*const u16; 2],
        c: [*mut f32; 2],
        kch: usize,
        zero: bool,
        pf: [*const u8; 2],
        np: usize,
    ) {
        asm!(
            "test {zero:e}, {zero:e}",
            "jz 2f",
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            "jmp 3f",
            "2:",
            "tileloadd tmm0, [{c0} + {s}*2]",
            "tileloadd tmm1, [{c0} + {s}*2 + 64]",
            "tileloadd tmm2, [{c1} + {s}*2]",
            "tileloadd tmm3, [{c1} + {s}*2 + 64]",
            "3:",
            "tileloadd tmm4, [{a} + {s}*1]",
            "tileloadd tmm6, [{b0} + {s}*1]",
            "tileloadd tmm7, [{b0} + {s}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tileloadd tmm5, [{b1} + {s}*1]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tileloadd tmm6, [{b1} + {s}*1 + 1024]",
            "tdpbf16ps tmm2, tmm4, tmm5",
            "tdpbf16ps tmm3, tmm4, tmm6",
            "mov {t}, {np}",
            "test {t}, {t}",
            "jz 5f",
            "4:",
            "prefetcht1 [{pf0}]",
            "prefetcht1 [{pf1}]",
            "add {pf0}, 64",
            "add {pf1}, 64",
            "dec {t}",
            "jnz 4b",
            "5:",
            "add {a}, 1024",
            "add {b0}, 2048",
            "add {b1}, 2048",
            "dec {n}",
            "jnz 3b",
            "tilestored [{c0} + {s}*2], tmm0",
            "tilestored [{c0} + {s}*2 + 64], tmm1",
            "tilestored [{c1} + {s}*2], tmm2",
            "tilestored [{c1} + {s}*2 + 64], tmm3",
            zero = in(reg) zero as u32,
            c0 = in(reg) c[0],
            c1 = in(reg) c[1],
            s = in(reg) 64usize,
            np = in(reg) np,
            t = out(reg) _,
            pf0 = inout(reg) pf[0] => _,
            pf1 = inout(reg) pf[1] => _,
            a = inout(reg) a => _,
            b0 = inout(reg) b[0] => _,
            b1 = inout(reg) b[1] => _,
            n = inout(reg) kch => _,
            options(nostack),
        );
    }

    /// As [`tile_2x2`] on the three-part layout (`a*` tiles `[kb][3][16][32]`,
    /// `b` `[kb][3][2 tiles]`): per k-block the six products of
    /// [`forward`]'s `P = 3`, smallest first, in an order that reloads
    /// only two of the four operand tiles between most of them (14 tile
    /// loads per 24 products), each load placed right after the last
    /// product that reads the tile it replaces and the next products
    /// starting with the tile loaded first (the tiles are not renamed, so
    /// a load waits for the readers of its tile).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn tile3_2x2(
        a0: *const u16,
        a1: *const u16,
        b: *const u16,
        c: *mut f32,
        kch: usize,
        zero: bool,
        pf: *const u8,
        np: usize,
    ) {
        asm!(
            "test {zero:e}, {zero:e}",
            "jz 2f",
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            "jmp 3f",
            "2:",
            "tileloadd tmm0, [{c} + {cs}*1]",
            "tileloadd tmm1, [{c} + {cs}*1 + 64]",
            "tileloadd tmm2, [{c} + {cs}*1 + 2048]",
            "tileloadd tmm3, [{c} + {cs}*1 + 2112]",
            "3:",
            // a3 b1 (the last products of the previous k-block read
            // all four operand tiles: these loads wait for them)
            "tileloadd tmm4, [{a0} + {s}*1 + 2048]",
            "tileloadd tmm6, [{b} + {s}*1]",
            "tileloadd tmm5, [{a1} + {s}*1 + 2048]",
            "tileloadd tmm7, [{b} + {s}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tileloadd tmm4, [{a0} + {s}*1 + 1024]",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "tileloadd tmm5, [{a1} + {s}*1 + 1024]",
            // a2 b1
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tileloadd tmm6, [{b} + {s}*1 + 2048]",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "tileloadd tmm7, [{b} + {s}*1 + 3072]",
            "mov {t}, {np}",
            "test {t}, {t}",
            "jz 5f",
            "4:",
            "prefetcht1 [{pf}]",
            "add {pf}, 64",
            "dec {t}",
            "jnz 4b",
            "5:",
            // a2 b2
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "tileloadd tmm5, [{a1} + {s}*1]",
            // a1 b2
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tileloadd tmm6, [{b} + {s}*1 + 4096]",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "tileloadd tmm7, [{b} + {s}*1 + 5120]",
            // a1 b3
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tileloadd tmm6, [{b} + {s}*1]",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "tileloadd tmm7, [{b} + {s}*1 + 1024]",
            // a1 b1
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "add {a0}, 3072",
            "add {a1}, 3072",
            "add {b}, 6144",
            "dec {n}",
            "jnz 3b",
            "tilestored [{c} + {cs}*1], tmm0",
            "tilestored [{c} + {cs}*1 + 64], tmm1",
            "tilestored [{c} + {cs}*1 + 2048], tmm2",
            "tilestored [{c} + {cs}*1 + 2112], tmm3",
            zero = in(reg) zero as u32,
            c = in(reg) c,
            cs = in(reg) CSTRIDE,
            s = in(reg) 64usize,
            np = in(reg) np,
            t = out(reg) _,
            pf = inout(reg) pf => _,
            a0 = inout(reg) a0 => _,
            a1 = inout(reg) a1 => _,
            b = inout(reg) b => _,
            n = inout(reg) kch => _,
            options(nostack),
        );
    }

    /// As [`tile3_2x2`] for a single row tile (16 x 32 f32 at `c`).
    #[inline(always)]
    unsafe fn tile3_1x2(
        a0: *const u16,
        b: *const u16,
        c: *mut f32,
        kch: usize,
        zero: bool,
        pf: *const u8,
        np: usize,
    ) {
        asm!(
            "test {zero:e}, {zero:e}",
            "jz 2f",
            "tilezero tmm0",
            "tilezero tmm1",
            "jmp 3f",
            "2:",
            "tileloadd tmm0, [{c} + {cs}*1]",
            "tileloadd tmm1, [{c} + {cs}*1 + 64]",
            "3:",
            "tileloadd tmm4, [{a0} + {s}*1 + 2048]",
            "tileloadd tmm6, [{b} + {s}*1]",
            "tileloadd tmm7, [{b} + {s}*1 + 1024]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tileloadd tmm5, [{a0} + {s}*1 + 1024]",
            "tdpbf16ps tmm0, tmm5, tmm6",
            "tdpbf16ps tmm1, tmm5, tmm7",
            "mov {t}, {np}",
            "test {t}, {t}",
            "jz 5f",
            "4:",
            "prefetcht1 [{pf}]",
            "add {pf}, 64",
            "dec {t}",
            "jnz 4b",
            "5:",
            "tileloadd tmm2, [{b} + {s}*1 + 2048]",
            "tileloadd tmm3, [{b} + {s}*1 + 3072]",
            "tdpbf16ps tmm0, tmm5, tmm2",
            "tdpbf16ps tmm1, tmm5, tmm3",
            "tileloadd tmm4, [{a0} + {s}*1]",
            "tdpbf16ps tmm0, tmm4, tmm2",
            "tdpbf16ps tmm1, tmm4, tmm3",
            "tileloadd tmm2, [{b} + {s}*1 + 4096]",
            "tileloadd tmm3, [{b} + {s}*1 + 5120]",
            "tdpbf16ps tmm0, tmm4, tmm2",
            "tdpbf16ps tmm1, tmm4, tmm3",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "add {a0}, 3072",
            "add {b}, 6144",
            "dec {n}",
            "jnz 3b",
            "tilestored [{c} + {cs}*1], tmm0",
            "tilestored [{c} + {cs}*1 + 64], tmm1",
            zero = in(reg) zero as u32,
            c = in(reg) c,
            cs = in(reg) CSTRIDE,
            s = in(reg) 64usize,
            np = in(reg) np,
            t = out(reg) _,
            pf = inout(reg) pf => _,
            a0 = inout(reg) a0 => _,
            b = inout(reg) b => _,
            n = inout(reg) kch => _,
            options(nostack),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::split;
    use crate::bf16::bf16_bits_to_f32;

    /// The three parts add up to the f32 value exactly (in f64), over
    /// every exponent the model's numbers can have and both signs.
    #[test]
    fn three_parts_sum_to_the_value() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        for i in 0..200_000u32 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let mantissa = (state >> 41) as u32; // 23 bits
            let exp = 127 - 60 + (i % 120); // 2^-60 .. 2^59
            let sign = (i & 1) << 31;
            let v = f32::from_bits(sign | (exp << 23) | mantissa);
            let parts = split::<3>(v);
            let sum: f64 = parts.iter().map(|&p| bf16_bits_to_f32(p) as f64).sum();
            assert_eq!(sum, v as f64, "{v:e} split into {parts:?}");
        }
        // Two parts are not enough for a full f32 mantissa.
        let v = f32::from_bits(0x3f80_5555); // a 15-bit remainder after the first part
        let two: f64 = split::<2>(v)
            .iter()
            .map(|&p| bf16_bits_to_f32(p) as f64)
            .sum();
        assert_ne!(two, v as f64);
    }
}
