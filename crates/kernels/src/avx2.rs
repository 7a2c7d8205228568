//! The AVX2 + FMA f32 kernel: the best path of x86-64 CPUs without
//! AVX-512 (AMD Zen 1-3, Intel before Skylake-X and most laptops), and
//! the bf16 path there too (fed bf16-rounded weights and activations).
//!
//! Same design as the AVX-512 kernel ([`crate::avx512`]), sized for 16 ymm
//! registers and a 32 KiB L1d:
//! - weights packed once into column panels of `NR = 16` (two ymm) x all
//!   of K, `[panel][k][16]`, zero padded past `n`;
//! - activations packed per call into row blocks of `MR = 6`, `[block][k][6]`;
//! - micro-kernel: 6 x 16 accumulators (12 ymm; with the two weight vectors
//!   and one broadcast, 15 of the 16 registers, no spills), one FMA chain
//!   per output element and K block, in k order, then added to the running
//!   sum;
//! - K blocked by `KC = 256` (a 16 KiB weight micro-panel stays in L1
//!   while the unit's row blocks pass over it), rows by `MC = 96`;
//! - work units of `MC` rows x 4 panels (64 columns), taken dynamically;
//!   partial K sums in a compact per-thread buffer, `out` written once,
//!   finished, with the epilogue applied in registers.
//!
//! It beats the `gemm` crate at the step's small M and ties at large M
//! (measurements, and what was tried and not kept: docs/benchmarks.md,
//! "Kernel design measurements").
//!
//! Each output element is computed by exactly one thread as the same sum
//! `((b + S_0) + S_1) + ...` of K-block FMA chains `S_i`, so results are
//! identical for every thread count.

#[cfg(target_arch = "x86_64")]
use crate::bf16::round_to_bf16;
#[cfg(target_arch = "x86_64")]
use crate::kind::Epilogue;
#[cfg(target_arch = "x86_64")]
use crate::pool::wait_until;
#[cfg(target_arch = "x86_64")]
use crate::pool::Pool;
#[cfg(target_arch = "x86_64")]
use crate::scratch::AVec;
#[cfg(target_arch = "x86_64")]
use crate::util::{div_ceil, SendPtr};
#[cfg(target_arch = "x86_64")]
use std::sync::atomic::{AtomicUsize, Ordering};

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) const MR: usize = 6;
pub(crate) const NR: usize = 16;
#[cfg(target_arch = "x86_64")]
const KC: usize = 256;
#[cfg(target_arch = "x86_64")]
const MC: usize = 16 * MR;
/// Column panels per work unit (64 columns).
#[cfg(target_arch = "x86_64")]
const GROUP: usize = 4;

/// Computes `out = epi(x @ w + bias)` with the packed weights (`[panel][k][NR]`)
/// on the pool. `bias` is padded to a multiple of `NR`; `round` rounds
/// activations to bf16 while packing them.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward(
    packed: &AVec<f32>,
    bias: &[f32],
    k: usize,
    n: usize,
    x: &[f32],
    m: usize,
    out: &mut [f32],
    pool: &Pool,
    round: bool,
    epi: Epilogue,
) {
    let blocks = div_ceil(m, MR);
    let panels = div_ceil(n, NR);
    let mut scratch = pool.lock_scratch();
    let apack = SendPtr::new(scratch.a.ensure(blocks * k * MR * 4) as *mut f32);
    let ldp = GROUP * NR;
    let slot = MC.min(blocks * MR) * ldp;
    // Partial K sums between K blocks live in each thread's compact slot
    // (L2-resident), not in `out`, whose rows are n floats apart.
    let partials = if k > KC {
        SendPtr::new(scratch.c.ensure(pool.threads() * slot * 4) as *mut f32)
    } else {
        SendPtr::new(std::ptr::null_mut())
    };
    let slots = AtomicUsize::new(0);
    let xs = SendPtr::from_const(x.as_ptr());
    let outp = SendPtr::new(out.as_mut_ptr());
    let bp = SendPtr::from_const(packed.as_ptr());
    let biasp = SendPtr::from_const(bias.as_ptr());
    let row_chunks = div_ceil(blocks, MC / MR);
    let col_groups = div_ceil(panels, GROUP);
    let units = row_chunks * col_groups;
    let next_pack = AtomicUsize::new(0);
    let packed_blocks = AtomicUsize::new(0);
    let next_unit = AtomicUsize::new(0);
    pool.run_job(&|| {
        // Phase 1: pack row blocks of the activations.
        loop {
            let blk = next_pack.fetch_add(1, Ordering::Relaxed);
            if blk >= blocks {
                break;
            }
            // SAFETY: block `blk` of the scratch (k*MR floats) is written by
            // the one thread that took it; x holds m*k floats (checked by
            // the caller).
            unsafe { pack_block(xs.get(), m, k, blk, apack.get().add(blk * k * MR), round) };
            packed_blocks.fetch_add(1, Ordering::Release);
        }
        wait_until(|| packed_blocks.load(Ordering::Acquire) == blocks);
        let part = if partials.get().is_null() {
            None
        } else {
            // SAFETY: one slot per joining thread (each joins at most once).
            Some(unsafe {
                partials
                    .get()
                    .add(slots.fetch_add(1, Ordering::Relaxed) * slot)
            })
        };
        // Phase 2: output tiles; every unit writes its own rows x columns.
        loop {
            let u = next_unit.fetch_add(1, Ordering::Relaxed);
            if u >= units {
                break;
            }
            let (rc, cg) = (u / col_groups, u % col_groups);
            let unit = Unit {
                blocks: rc * (MC / MR)..((rc + 1) * (MC / MR)).min(blocks),
                panels: cg * GROUP..((cg + 1) * GROUP).min(panels),
            };
            // SAFETY: the CPU has AVX2 and FMA (checked when the kernel was
            // chosen); pointers and sizes come from checked slices.
            unsafe {
                compute(
                    apack.get(),
                    bp.get(),
                    biasp.get(),
                    outp.get(),
                    part,
                    ldp,
                    [m, k, n],
                    unit,
                    epi,
                )
            };
        }
    });
}

/// Packs rows `blk*MR ..` of `x` into `[k][MR]`, zero rows past `m`.
///
/// # Safety
/// `x` holds `m * k` floats, `dst` has room for `k * MR`.
#[cfg(target_arch = "x86_64")]
unsafe fn pack_block(x: *const f32, m: usize, k: usize, blk: usize, dst: *mut f32, round: bool) {
    let dst = std::slice::from_raw_parts_mut(dst, k * MR);
    for r in 0..MR {
        let row = blk * MR + r;
        if row < m {
            let src = std::slice::from_raw_parts(x.add(row * k), k);
            for (p, &v) in src.iter().enumerate() {
                dst[p * MR + r] = if round { round_to_bf16(v) } else { v };
            }
        } else {
            for p in 0..k {
                dst[p * MR + r] = 0.0;
            }
        }
    }
}

/// One work unit: row blocks x column panels.
#[cfg(target_arch = "x86_64")]
struct Unit {
    blocks: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
}

/// Where a micro-kernel call sits in the K loop and what its last call
/// stores.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Finish {
    /// First K block: start from the bias instead of the partials.
    first: bool,
    /// Last K block: apply `epi` and store into the destination.
    last: bool,
    epi: Epilogue,
    /// Valid columns of this panel (1..=NR): the rest is padding.
    cols: usize,
}

/// # Safety
/// AVX2 and FMA present; the pointers cover the unit (see [`forward`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn compute(
    apack: *const f32,
    bpack: *const f32,
    bias: *const f32,
    out: *mut f32,
    partials: Option<*mut f32>,
    ldp: usize,
    [m, k, n]: [usize; 3],
    unit: Unit,
    epi: Epilogue,
) {
    let row0 = unit.blocks.start * MR;
    let row1 = (unit.blocks.end * MR).min(m);
    let mut pc = 0;
    while pc < k {
        let kc = KC.min(k - pc);
        for jp in unit.panels.clone() {
            let b = bpack.add((jp * k + pc) * NR);
            let bi = bias.add(jp * NR);
            let f = Finish {
                first: pc == 0,
                last: pc + kc == k,
                epi,
                cols: NR.min(n - jp * NR),
            };
            let mut row = row0;
            while row < row1 {
                let rows = MR.min(row1 - row);
                let a = apack.add((row / MR) * k * MR + pc * MR);
                let d = out.add(row * n + jp * NR);
                let (c, ldc) = match partials {
                    Some(p) => (
                        p.add((row - row0) * ldp + (jp - unit.panels.start) * NR),
                        ldp,
                    ),
                    None => (d, n),
                };
                match rows {
                    6 => ukr::<6>(kc, a, b, c, ldc, d, n, bi, f),
                    5 => ukr::<5>(kc, a, b, c, ldc, d, n, bi, f),
                    4 => ukr::<4>(kc, a, b, c, ldc, d, n, bi, f),
                    3 => ukr::<3>(kc, a, b, c, ldc, d, n, bi, f),
                    2 => ukr::<2>(kc, a, b, c, ldc, d, n, bi, f),
                    1 => ukr::<1>(kc, a, b, c, ldc, d, n, bi, f),
                    _ => unreachable!("row count {rows} outside 1..=MR"),
                }
                row += MR;
            }
        }
        pc += kc;
    }
}

/// `R` rows x 16 columns over `kc` steps of k: partial sums are read from
/// and written to `c` (stride `ldc`, always 16 columns: the partials slot
/// is padded), except that the last K block writes the finished value's
/// `f.cols` valid columns into `d` (stride `ldd`; `d` may equal `c`).
///
/// # Safety
/// AVX2 and FMA present; `a` holds `kc * MR` floats, `b` `kc * NR` floats
/// (32-byte aligned), `bias` 16 floats; `c` rows `0..R` hold 16 floats
/// (when not both first and last), `d` rows `0..R` hold `f.cols`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn ukr<const R: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    d: *mut f32,
    ldd: usize,
    bias: *const f32,
    f: Finish,
) {
    use std::arch::x86_64::*;
    // Each K block is summed from zero and then added to the running total
    // (bias for the first block): blocked summation keeps the rounding error
    // near (KC + K/KC) ulps instead of K ulps for K = 5120.
    let mut c0 = [_mm256_setzero_ps(); R];
    let mut c1 = [_mm256_setzero_ps(); R];
    let mut a = a;
    let mut b = b;
    for _ in 0..kc {
        let b0 = _mm256_load_ps(b);
        let b1 = _mm256_load_ps(b.add(8));
        for r in 0..R {
            let av = _mm256_broadcast_ss(&*a.add(r));
            c0[r] = _mm256_fmadd_ps(av, b0, c0[r]);
            c1[r] = _mm256_fmadd_ps(av, b1, c1[r]);
        }
        a = a.add(MR);
        b = b.add(NR);
    }
    if f.first {
        let b0 = _mm256_loadu_ps(bias);
        let b1 = _mm256_loadu_ps(bias.add(8));
        for r in 0..R {
            c0[r] = _mm256_add_ps(c0[r], b0);
            c1[r] = _mm256_add_ps(c1[r], b1);
        }
    } else {
        for r in 0..R {
            c0[r] = _mm256_add_ps(c0[r], _mm256_loadu_ps(c.add(r * ldc)));
            c1[r] = _mm256_add_ps(c1[r], _mm256_loadu_ps(c.add(r * ldc + 8)));
        }
    }
    if f.last {
        for r in 0..R {
            finish_row(d.add(r * ldd), c0[r], c1[r], f.cols, f.epi);
        }
    } else {
        for r in 0..R {
            _mm256_storeu_ps(c.add(r * ldc), c0[r]);
            _mm256_storeu_ps(c.add(r * ldc + 8), c1[r]);
        }
    }
}

/// Stores `epi` of the finished sums `s0 | s1` into the first `cols`
/// floats of `d`.
///
/// # Safety
/// AVX2 and FMA present; `d` holds `cols <= 16` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn finish_row(
    d: *mut f32,
    s0: std::arch::x86_64::__m256,
    s1: std::arch::x86_64::__m256,
    cols: usize,
    epi: Epilogue,
) {
    use crate::activation::x86::avx2::apply;
    use std::arch::x86_64::*;
    if cols == NR {
        _mm256_storeu_ps(d, apply(epi, s0, d));
        _mm256_storeu_ps(d.add(8), apply(epi, s1, d.add(8)));
        return;
    }
    // A partial panel (the layer's last 1-15 columns) goes through a
    // stack row, so no load or store leaves `d`.
    let mut row = [0.0f32; NR];
    std::ptr::copy_nonoverlapping(d, row.as_mut_ptr(), cols);
    let p = row.as_mut_ptr();
    _mm256_storeu_ps(p, apply(epi, s0, p));
    _mm256_storeu_ps(p.add(8), apply(epi, s1, p.add(8)));
    std::ptr::copy_nonoverlapping(p, d, cols);
}
