//! The AMX bf16 kernel: `tdpbf16ps` through stable `asm!` (Rust's AMX
//! intrinsics are nightly-only).
//!
//! Design (the one perf-notes measured at 35-38 ms per 200M step):
//! - all 8 tiles are 16 rows x 64 bytes: C tiles tmm0-3 (16 x 16 f32),
//!   A tiles tmm4-5 (16 rows x 32 bf16), B tiles tmm6-7 (16 k-pairs x 16
//!   columns, the "VNNI" pair layout `tdpbf16ps` expects);
//! - a 2 x 2 block of C tiles (32 rows x 32 columns) per micro-kernel call,
//!   1 x 2 for a last odd row tile;
//! - weights packed once into `[panel of 32 cols][k-block of 32][2 tiles]`
//!   1 KiB tiles, so each part streams its slice of the weights from DRAM
//!   exactly once, in address order;
//! - activations rounded to bf16 and packed per call into
//!   `[row tile][k-block][16][32]` 1 KiB tiles (hot in L2);
//! - K chunked by `KCH` blocks (256 values): the 16 KiB of weights of one
//!   chunk stay in L1 while every row block passes over it; f32 partial sums
//!   live in a per-part accumulator buffer between chunks;
//! - all buffers 4 KiB aligned.
//!
//! Tile configuration is per thread: each thread loads it before its first
//! work unit of a job and releases the tiles at the end, so a pool thread
//! never holds AMX state between jobs.

use crate::bf16::f32_to_bf16_bits;
use crate::scratch::AVec;

/// Columns per weight panel (two 16-column tiles).
pub(crate) const NP: usize = 32;
/// k values per tile (32 bf16 = 64 bytes per tile row).
pub(crate) const KB: usize = 32;

/// Packs `w` (`[k, n]` row-major f32) into the AMX B-tile layout, rounding
/// each weight to bf16 (ties to even).
pub(crate) fn pack_weights(w: &[f32], k: usize, n: usize) -> AVec<u16> {
    let panels = n.div_ceil(NP);
    let kblocks = k.div_ceil(KB);
    let mut packed = AVec::<u16>::zeroed(panels * kblocks * 2 * 16 * 32);
    let dst = packed.as_mut_slice();
    for p in 0..k {
        let (kb, kk) = (p / KB, p % KB);
        let (rr, e) = (kk / 2, kk % 2);
        let row = &w[p * n..(p + 1) * n];
        for (j, &v) in row.iter().enumerate() {
            let (jp, jj) = (j / NP, j % NP);
            let (t, c) = (jj / 16, jj % 16);
            let idx = ((((jp * kblocks + kb) * 2 + t) * 16 + rr) * 16 + c) * 2 + e;
            dst[idx] = f32_to_bf16_bits(v);
        }
    }
    packed
}

#[cfg(target_arch = "x86_64")]
pub(crate) use x86::forward;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{KB, NP};
    use crate::bf16::f32_to_bf16_bits;
    use crate::pool::wait_until;
    use crate::scratch::AVec;
    use crate::util::{div_ceil, SendPtr};
    use crate::Pool;
    use std::arch::asm;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Pairs of row tiles per work unit (512 rows).
    const ROW_PAIRS: usize = 16;
    /// Column panels per work unit (64 columns).
    const GROUP: usize = 2;

    /// k-blocks per chunk (256 values of k).
    const KCH: usize = 8;
    /// How far ahead (bytes) in the weight stream the kernel prefetches
    /// (`prefetcht0`, every line, 8 k-blocks ahead). On the loaded 2-vCPU
    /// VM it was faster than no prefetch in 3 of 3 paired runs at M = 36,
    /// where the step is bound by streaming weights; a prefetch past the
    /// end of the buffer is harmless (prefetches never fault).
    const PREFETCH: usize = 8 * 2048;
    /// f32 accumulator row stride in bytes (32 columns).
    const CSTRIDE: usize = NP * 4;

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

    /// `out = x @ w + bias` on AMX. `bias` is padded to a multiple of 32.
    ///
    /// Only called when [`crate::cpu_features`] found AMX and the OS granted
    /// tile permission.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(
        packed: &AVec<u16>,
        bias: &[f32],
        k: usize,
        n: usize,
        x: &[f32],
        m: usize,
        out: &mut [f32],
        pool: &Pool,
    ) {
        let kblocks = div_ceil(k, KB);
        let mtiles = div_ceil(m, 16);
        let pairs = div_ceil(mtiles, 2);
        let panels = div_ceil(n, NP);
        let mut scratch = pool.lock_scratch();
        let tile_elems = 16 * 32;
        let apack = SendPtr::new(scratch.a.ensure(mtiles * kblocks * tile_elems * 2) as *mut u16);
        // Work units: up to ROW_PAIRS pairs of row tiles x GROUP panels.
        let row_chunks = div_ceil(pairs, ROW_PAIRS);
        let col_groups = div_ceil(panels, GROUP);
        let units = row_chunks * col_groups;
        // One accumulator buffer per joining thread (at most `threads`).
        let cslot = ROW_PAIRS.min(pairs) * 32 * NP;
        let cbuf = SendPtr::new(scratch.c.ensure(pool.threads() * cslot * 4) as *mut f32);
        let xs = SendPtr::from_const(x.as_ptr());
        let outp = SendPtr::new(out.as_mut_ptr());
        let bp = SendPtr::from_const(packed.as_ptr());
        let biasp = SendPtr::from_const(bias.as_ptr());
        let next_pack = AtomicUsize::new(0);
        let packed_tiles = AtomicUsize::new(0);
        let next_unit = AtomicUsize::new(0);
        let slots = AtomicUsize::new(0);
        pool.run_job(&|| {
            loop {
                let mt = next_pack.fetch_add(1, Ordering::Relaxed);
                if mt >= mtiles {
                    break;
                }
                // SAFETY: row tile `mt` of the scratch is written by the one
                // thread that took it; x holds m*k floats.
                unsafe { pack_rows(xs.get(), m, k, mt, kblocks, apack.get()) };
                packed_tiles.fetch_add(1, Ordering::Release);
            }
            wait_until(|| packed_tiles.load(Ordering::Acquire) == mtiles);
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
                let (rc, cg) = (u / col_groups, u % col_groups);
                let prs = rc * ROW_PAIRS..((rc + 1) * ROW_PAIRS).min(pairs);
                let pans = cg * GROUP..((cg + 1) * GROUP).min(panels);
                // SAFETY: AMX is available and permitted (checked when the
                // kernel was chosen); tiles are configured for this thread
                // before the first tile instruction; each unit writes
                // disjoint output tiles.
                unsafe {
                    if !configured {
                        configure_tiles();
                        configured = true;
                    }
                    compute(
                        apack.get(),
                        bp.get(),
                        biasp.get(),
                        outp.get(),
                        c,
                        m,
                        n,
                        kblocks,
                        mtiles,
                        prs,
                        pans,
                    );
                }
            }
            if configured {
                // SAFETY: tiles were configured on this thread.
                unsafe { release_tiles() };
            }
        });
    }

    /// Loads the tile configuration (all 8 tiles 16 x 64 B) on this thread.
    ///
    /// # Safety
    /// AMX present and permitted.
    unsafe fn configure_tiles() {
        asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly));
    }

    /// Returns this thread's tile state to the init state, so an idle pool
    /// thread carries no AMX state through context switches.
    ///
    /// # Safety
    /// AMX present and permitted.
    unsafe fn release_tiles() {
        asm!("tilerelease", options(nostack, nomem));
    }

    /// Rounds and packs the 16 rows of row tile `mt` into `[kb][16][32]`.
    ///
    /// # Safety
    /// `x` holds `m * k` floats; `apack` holds all row tiles.
    unsafe fn pack_rows(
        x: *const f32,
        m: usize,
        k: usize,
        mt: usize,
        kblocks: usize,
        apack: *mut u16,
    ) {
        let tile = std::slice::from_raw_parts_mut(apack.add(mt * kblocks * 512), kblocks * 512);
        for r in 0..16 {
            let row = mt * 16 + r;
            if row < m {
                let src = std::slice::from_raw_parts(x.add(row * k), k);
                for kb in 0..kblocks {
                    let dst = &mut tile[kb * 512 + r * 32..kb * 512 + r * 32 + 32];
                    let lo = kb * KB;
                    let hi = (lo + KB).min(k);
                    for (d, &s) in dst.iter_mut().zip(&src[lo..hi]) {
                        *d = f32_to_bf16_bits(s);
                    }
                    for d in dst.iter_mut().skip(hi - lo) {
                        *d = 0;
                    }
                }
            } else {
                for kb in 0..kblocks {
                    tile[kb * 512 + r * 32..kb * 512 + r * 32 + 32].fill(0);
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    unsafe fn compute(
        apack: *const u16,
        bpack: *const u16,
        bias: *const f32,
        out: *mut f32,
        cbuf: *mut f32,
        m: usize,
        n: usize,
        kblocks: usize,
        mtiles: usize,
        pairs: std::ops::Range<usize>,
        panels: std::ops::Range<usize>,
    ) {
        let t0 = pairs.start * 2;
        let t1 = (pairs.end * 2).min(mtiles);
        for jp in panels {
            let bpanel = bpack.add(jp * kblocks * 1024);
            let mut kc0 = 0;
            while kc0 < kblocks {
                let kch = KCH.min(kblocks - kc0);
                let b = bpanel.add(kc0 * 1024);
                let mut t = t0;
                while t < t1 {
                    let a0 = apack.add((t * kblocks + kc0) * 512);
                    let c = cbuf.add((t - t0) * 16 * NP);
                    if t + 1 < t1 {
                        let a1 = apack.add(((t + 1) * kblocks + kc0) * 512);
                        tile_2x2(a0, a1, b, c, kch, kc0 == 0);
                        t += 2;
                    } else {
                        tile_1x2(a0, b, c, kch, kc0 == 0);
                        t += 1;
                    }
                }
                kc0 += kch;
            }
            // Epilogue: bias and the valid rows/columns into `out`.
            let c0 = jp * NP;
            let cols = NP.min(n - c0);
            let bias = std::slice::from_raw_parts(bias.add(c0), cols);
            for row in t0 * 16..(t1 * 16).min(m) {
                let acc = std::slice::from_raw_parts(cbuf.add((row - t0 * 16) * NP), cols);
                let dst = std::slice::from_raw_parts_mut(out.add(row * n + c0), cols);
                for ((d, &a), &b) in dst.iter_mut().zip(acc).zip(bias) {
                    *d = a + b;
                }
            }
        }
    }

    /// C (32 x 32 f32 at `c`, row stride 128 B) (+)= A0/A1 tiles x B tiles
    /// over `kch` k-blocks.
    #[inline(always)]
    unsafe fn tile_2x2(
        a0: *const u16,
        a1: *const u16,
        b: *const u16,
        c: *mut f32,
        kch: usize,
        zero: bool,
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
            "prefetcht0 [{b} + {pf} + 0]",
            "prefetcht0 [{b} + {pf} + 64]",
            "prefetcht0 [{b} + {pf} + 128]",
            "prefetcht0 [{b} + {pf} + 192]",
            "prefetcht0 [{b} + {pf} + 256]",
            "prefetcht0 [{b} + {pf} + 320]",
            "prefetcht0 [{b} + {pf} + 384]",
            "prefetcht0 [{b} + {pf} + 448]",
            "prefetcht0 [{b} + {pf} + 512]",
            "prefetcht0 [{b} + {pf} + 576]",
            "prefetcht0 [{b} + {pf} + 640]",
            "prefetcht0 [{b} + {pf} + 704]",
            "prefetcht0 [{b} + {pf} + 768]",
            "prefetcht0 [{b} + {pf} + 832]",
            "prefetcht0 [{b} + {pf} + 896]",
            "prefetcht0 [{b} + {pf} + 960]",
            "prefetcht0 [{b} + {pf} + 1024]",
            "prefetcht0 [{b} + {pf} + 1088]",
            "prefetcht0 [{b} + {pf} + 1152]",
            "prefetcht0 [{b} + {pf} + 1216]",
            "prefetcht0 [{b} + {pf} + 1280]",
            "prefetcht0 [{b} + {pf} + 1344]",
            "prefetcht0 [{b} + {pf} + 1408]",
            "prefetcht0 [{b} + {pf} + 1472]",
            "prefetcht0 [{b} + {pf} + 1536]",
            "prefetcht0 [{b} + {pf} + 1600]",
            "prefetcht0 [{b} + {pf} + 1664]",
            "prefetcht0 [{b} + {pf} + 1728]",
            "prefetcht0 [{b} + {pf} + 1792]",
            "prefetcht0 [{b} + {pf} + 1856]",
            "prefetcht0 [{b} + {pf} + 1920]",
            "prefetcht0 [{b} + {pf} + 1984]",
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
            pf = in(reg) PREFETCH,
            a0 = inout(reg) a0 => _,
            a1 = inout(reg) a1 => _,
            b = inout(reg) b => _,
            n = inout(reg) kch => _,
            options(nostack),
        );
    }

    /// As [`tile_2x2`] for a single row tile (16 x 32 f32 at `c`).
    #[inline(always)]
    unsafe fn tile_1x2(a0: *const u16, b: *const u16, c: *mut f32, kch: usize, zero: bool) {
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
            "prefetcht0 [{b} + {pf} + 0]",
            "prefetcht0 [{b} + {pf} + 64]",
            "prefetcht0 [{b} + {pf} + 128]",
            "prefetcht0 [{b} + {pf} + 192]",
            "prefetcht0 [{b} + {pf} + 256]",
            "prefetcht0 [{b} + {pf} + 320]",
            "prefetcht0 [{b} + {pf} + 384]",
            "prefetcht0 [{b} + {pf} + 448]",
            "prefetcht0 [{b} + {pf} + 512]",
            "prefetcht0 [{b} + {pf} + 576]",
            "prefetcht0 [{b} + {pf} + 640]",
            "prefetcht0 [{b} + {pf} + 704]",
            "prefetcht0 [{b} + {pf} + 768]",
            "prefetcht0 [{b} + {pf} + 832]",
            "prefetcht0 [{b} + {pf} + 896]",
            "prefetcht0 [{b} + {pf} + 960]",
            "prefetcht0 [{b} + {pf} + 1024]",
            "prefetcht0 [{b} + {pf} + 1088]",
            "prefetcht0 [{b} + {pf} + 1152]",
            "prefetcht0 [{b} + {pf} + 1216]",
            "prefetcht0 [{b} + {pf} + 1280]",
            "prefetcht0 [{b} + {pf} + 1344]",
            "prefetcht0 [{b} + {pf} + 1408]",
            "prefetcht0 [{b} + {pf} + 1472]",
            "prefetcht0 [{b} + {pf} + 1536]",
            "prefetcht0 [{b} + {pf} + 1600]",
            "prefetcht0 [{b} + {pf} + 1664]",
            "prefetcht0 [{b} + {pf} + 1728]",
            "prefetcht0 [{b} + {pf} + 1792]",
            "prefetcht0 [{b} + {pf} + 1856]",
            "prefetcht0 [{b} + {pf} + 1920]",
            "prefetcht0 [{b} + {pf} + 1984]",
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
            pf = in(reg) PREFETCH,
            a0 = inout(reg) a0 => _,
            b = inout(reg) b => _,
            n = inout(reg) kch => _,
            options(nostack),
        );
    }
}
