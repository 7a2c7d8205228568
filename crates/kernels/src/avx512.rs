//! The AVX-512 f32 kernel (also the bf16 path of CPUs with AVX-512 but no
//! AMX, which feeds it bf16-rounded weights and activations).
//!
//! Design (GotoBLAS-style, sized for Sapphire Rapids: 32 zmm registers,
//! 48 KiB L1d, 2 MiB L2):
//! - weights packed once into column panels of `NR = 32` (two zmm) x all of
//!   K, `[panel][k][32]`, zero padded past `n`, in huge pages;
//! - activations packed per call into row blocks of `MR = 12`,
//!   `[block][k][12]`, so the micro-kernel broadcasts from one pointer;
//! - micro-kernel: 12 x 32 accumulators (24 zmm, no spills: the loop is
//!   2 B loads, 12 `vbroadcastss`, 24 FMAs), one FMA chain per output
//!   element and K block, in k order, then added to the running sum;
//! - K blocked by `KC = 128` (a 16 KiB weight micro-panel stays in L1 while
//!   all row blocks pass over it), rows blocked by `MC = 192`;
//! - each micro-kernel call `prefetcht1`s its share of the unit's next
//!   micro-panel, which comes from DRAM;
//! - work units of `MC` rows x 4 panels (128 columns), taken dynamically;
//!   wider (up to 16 panels) where the packed activations exceed 1 MiB
//!   (M = 152, K = 5120), 8 panels at large M, so each unit's re-read of
//!   the activations is shared by more columns;
//! - partial K sums live in a compact per-thread buffer (<= 96 KiB per
//!   unit at 4 panels), not in `out`: `out` rows are n floats apart, so
//!   reloading partials there every K block cost a TLB page per row and, at
//!   large M, DRAM traffic. `out` is written once, finished, with the
//!   epilogue applied in registers (AddTo reads the residual there only then).
//!
//! The micro-kernel runs within ~10% of a register-only FMA loop; the
//! measurements behind each choice are in docs/benchmarks.md, "Kernel design
//! measurements".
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
pub(crate) const MR: usize = 12;
pub(crate) const NR: usize = 32;
#[cfg(target_arch = "x86_64")]
const KC: usize = 128;
#[cfg(target_arch = "x86_64")]
const MC: usize = 16 * MR;
/// Column panels per work unit (128 columns).
#[cfg(target_arch = "x86_64")]
const GROUP: usize = 4;
/// At most this many column panels per work unit (512 columns).
#[cfg(target_arch = "x86_64")]
const MAX_GROUP: usize = 16;
/// Packed activations up to this size stay in L2 from one unit to the
/// next.
#[cfg(target_arch = "x86_64")]
const A_RESIDENT: usize = 1 << 20;

/// Computes `out = x @ w + bias` with the packed weights on the pool.
/// `bias` is padded to a multiple of `NR`; `round` rounds activations to bf16
/// while packing them.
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
    // Column panels per work unit. Each unit streams its rows' packed
    // activations once per K block; where they outgrow L2 (M = 152,
    // K = 5120: 3.1 MB) wider units cut those re-reads, and at large M
    // (several row chunks) units of 256 columns halve them.
    let group = if blocks * MR > MC {
        2 * GROUP
    } else if blocks * k * MR * 4 > A_RESIDENT {
        div_ceil(panels, 2 * pool.threads()).clamp(GROUP, MAX_GROUP)
    } else {
        GROUP
    };
    let ldp = group * NR;
    let slot = MC.min(blocks * MR) * ldp;
    // Partial K sums between K blocks: in each thread's own compact slot
    // (L2-resident), not in `out`, whose rows are n floats apart (a TLB
    // page per row and, at large M, lines that come back from DRAM every
    // K block); AddTo needs it anyway, `out` holds the residual until the
    // finished sum is added. `out` is written once, finished.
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
    // Work units: MC rows x GROUP panels; small enough that a descheduled
    // thread holds up little, big enough to amortise the hand-out.
    let row_chunks = div_ceil(blocks, MC / MR);
    let col_groups = div_ceil(panels, group);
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
            unsafe {
                pack_block(xs.get(), m, k, blk, apack.get().add(blk * k * MR), round);
            }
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
            let rows = rc * (MC / MR)..((rc + 1) * (MC / MR)).min(blocks);
            let cols = cg * group..((cg + 1) * group).min(panels);
            // SAFETY: the CPU has AVX-512F (checked when the kernel was
            // chosen); pointers and sizes come from checked slices.
            unsafe {
                compute(
                    apack.get(),
                    bp.get(),
                    biasp.get(),
                    outp.get(),
                    part,
                    ldp,
                    m,
                    k,
                    n,
                    rows,
                    cols,
                    epi,
                );
            }
        }
    });
}

/// Packs rows `blk*MR ..` of `x` into `[k][MR]`, zero rows past `m`.
///
/// # Safety
/// `x` holds `m * k` floats, `dst` has room for `k * MR`.
#[cfg(target_arch = "x86_64")]
unsafe fn pack_block(x: *const f32, m: usize, k: usize, blk: usize, dst: *mut f32, round: bool) {
    if !round {
        // SAFETY: this kernel only runs where the CPU has AVX-512F.
        return pack_block_f32(x, m, k, blk, dst);
    }
    let dst = std::slice::from_raw_parts_mut(dst, k * MR);
    for r in 0..MR {
        let row = blk * MR + r;
        if row < m {
            let src = std::slice::from_raw_parts(x.add(row * k), k);
            if round {
                for (p, &v) in src.iter().enumerate() {
                    dst[p * MR + r] = round_to_bf16(v);
                }
            } else {
                for (p, &v) in src.iter().enumerate() {
                    dst[p * MR + r] = v;
                }
            }
        } else {
            for p in 0..k {
                dst[p * MR + r] = 0.0;
            }
        }
    }
}

/// [`pack_block`] without rounding: 16 values of k of the block's rows at a
/// time through a register transpose (the scalar loop was ~5% of the f32
/// kernel's time at M = 152).
///
/// # Safety
/// As [`pack_block`], and AVX-512F present.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pack_block_f32(x: *const f32, m: usize, k: usize, blk: usize, dst: *mut f32) {
    use std::arch::x86_64::*;
    const _: () = assert!(MR <= 16);
    let rows = MR.min(m - blk * MR);
    let src = x.add(blk * MR * k);
    let keep: u16 = (1 << MR) - 1;
    let mut p0 = 0;
    while p0 + 16 <= k {
        let r: [__m512; 16] = std::array::from_fn(|i| {
            if i < rows {
                _mm512_loadu_ps(src.add(i * k + p0))
            } else {
                _mm512_setzero_ps()
            }
        });
        let cols = crate::simd::transpose16(r);
        // Column c holds value p0 + c of every row: one MR-float row of the
        // packed block (rows past `rows` are the zero vectors).
        for (c, col) in cols.iter().enumerate() {
            _mm512_mask_storeu_ps(dst.add((p0 + c) * MR), keep, *col);
        }
        p0 += 16;
    }
    for p in p0..k {
        for r in 0..MR {
            *dst.add(p * MR + r) = if r < rows { *src.add(r * k + p) } else { 0.0 };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn compute(
    apack: *const f32,
    bpack: *const f32,
    bias: *const f32,
    out: *mut f32,
    partials: Option<*mut f32>,
    ldp: usize,
    m: usize,
    k: usize,
    n: usize,
    blocks: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
    epi: Epilogue,
) {
    let row0 = blocks.start * MR;
    let row1 = (blocks.end * MR).min(m);
    let mut ic = row0;
    while ic < row1 {
        // A unit spans at most MC rows; the loop stays general.
        let mc = MC.min(row1 - ic);
        let mut pc = 0;
        while pc < k {
            let kc = KC.min(k - pc);
            for jp in panels.clone() {
                let nv = NR.min(n - jp * NR);
                let m0: u16 = if nv >= 16 { 0xffff } else { (1u16 << nv) - 1 };
                let m1: u16 = if nv >= 32 {
                    0xffff
                } else if nv > 16 {
                    (1u16 << (nv - 16)) - 1
                } else {
                    0
                };
                let b = bpack.add((jp * k + pc) * NR);
                let bi = bias.add(jp * NR);
                // The next micro-panel of this unit comes from DRAM: each
                // call of this one prefetches its share of it (into L2).
                let next = if jp + 1 < panels.end {
                    Some(bpack.add(((jp + 1) * k + pc) * NR))
                } else if pc + kc < k {
                    Some(bpack.add((panels.start * k + pc + kc) * NR))
                } else {
                    None
                };
                let calls = div_ceil(mc, MR);
                let lines = div_ceil(KC * NR * 4 / 64, calls);
                let mut call = 0;
                let mut ib = 0;
                while ib < mc {
                    if let Some(nb) = next {
                        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
                        let p = nb as *const i8;
                        for l in call * lines..(call + 1) * lines {
                            _mm_prefetch::<_MM_HINT_T1>(p.add(l * 64));
                        }
                    }
                    call += 1;
                    let rows = MR.min(mc - ib);
                    let row = ic + ib;
                    let a = apack.add((row / MR) * k * MR + pc * MR);
                    let d = out.add(row * n + jp * NR);
                    let (c, ldc) = match partials {
                        Some(p) => (p.add((row - row0) * ldp + (jp - panels.start) * NR), ldp),
                        None => (d, n),
                    };
                    let f = Finish {
                        first: pc == 0,
                        last: pc + kc == k,
                        epi,
                    };
                    ukr_dispatch(rows, kc, a, b, c, ldc, d, n, bi, f, m0, m1);
                    ib += MR;
                }
            }
            pc += kc;
        }
        ic += mc;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn ukr_dispatch(
    rows: usize,
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    d: *mut f32,
    ldd: usize,
    bias: *const f32,
    f: Finish,
    m0: u16,
    m1: u16,
) {
    match rows {
        12 => ukr::<12>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        11 => ukr::<11>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        10 => ukr::<10>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        9 => ukr::<9>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        8 => ukr::<8>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        7 => ukr::<7>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        6 => ukr::<6>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        5 => ukr::<5>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        4 => ukr::<4>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        3 => ukr::<3>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        2 => ukr::<2>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        1 => ukr::<1>(kc, a, b, c, ldc, d, ldd, bias, f, m0, m1),
        _ => unreachable!("row count {rows} outside 1..=MR"),
    }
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
}

/// `R` rows x 32 columns over `kc` steps of k: partial sums are read from
/// and written to `c` (stride `ldc`), except that the last K block writes
/// the finished value into `d` (stride `ldd`; `d` may equal `c`).
///
/// # Safety
/// AVX-512F present; `a` holds `kc * MR` floats, `b` holds `kc * NR` floats
/// (64-byte aligned), `bias` 32 floats, and `c`/`d` rows `0..R` are
/// readable and writable where the masks are set.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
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
    m0: u16,
    m1: u16,
) {
    use crate::activation::x86::apply;
    use std::arch::x86_64::*;
    // Each K block is summed from zero and then added to the running total
    // (bias for the first block): blocked summation keeps the rounding error
    // near (KC + K/KC) ulps instead of K ulps for K = 5120.
    let mut c0 = [_mm512_setzero_ps(); R];
    let mut c1 = [_mm512_setzero_ps(); R];
    let mut a = a;
    let mut b = b;
    for _ in 0..kc {
        let b0 = _mm512_load_ps(b);
        let b1 = _mm512_load_ps(b.add(16));
        for r in 0..R {
            let av = _mm512_set1_ps(*a.add(r));
            c0[r] = _mm512_fmadd_ps(av, b0, c0[r]);
            c1[r] = _mm512_fmadd_ps(av, b1, c1[r]);
        }
        a = a.add(MR);
        b = b.add(NR);
    }
    if f.first {
        let b0 = _mm512_loadu_ps(bias);
        let b1 = _mm512_loadu_ps(bias.add(16));
        for r in 0..R {
            c0[r] = _mm512_add_ps(c0[r], b0);
            c1[r] = _mm512_add_ps(c1[r], b1);
        }
    } else {
        for r in 0..R {
            c0[r] = _mm512_add_ps(c0[r], _mm512_maskz_loadu_ps(m0, c.add(r * ldc)));
            c1[r] = _mm512_add_ps(c1[r], _mm512_maskz_loadu_ps(m1, c.add(r * ldc + 16)));
        }
    }
    if f.last {
        for r in 0..R {
            let (d0, d1) = (d.add(r * ldd), d.add(r * ldd + 16));
            _mm512_mask_storeu_ps(d0, m0, apply(f.epi, c0[r], d0, m0));
            _mm512_mask_storeu_ps(d1, m1, apply(f.epi, c1[r], d1, m1));
        }
    } else {
        for r in 0..R {
            _mm512_mask_storeu_ps(c.add(r * ldc), m0, c0[r]);
            _mm512_mask_storeu_ps(c.add(r * ldc + 16), m1, c1[r]);
        }
    }
}
