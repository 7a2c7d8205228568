//! W8A8 linear layers, the int8 kernels of [`crate::PackedLinear`]
//! ([`crate::Precision::Int8`]): int8 weights (symmetric, one scale per
//! output channel, quantized once) times int8 activations (symmetric, one
//! scale per row, quantized on every call), accumulated exactly in i32 and
//! finished in f32 (`acc * (row scale * column scale) + bias`, then the
//! [`crate::Epilogue`]).
//!
//! One integer kernel per instruction set, chosen at run time
//! ([`crate::CpuFeatures::kernel_for`]):
//!
//! | kernel | instruction | operands |
//! |---|---|---|
//! | [`Kernel::Int8Amx`] | `tdpbssd` (AMX-INT8) | s8 x s8 |
//! | [`Kernel::Int8Avx512Vnni`] | `vpdpbusd` zmm | u8 (`a + 128`) x s8 |
//! | [`Kernel::Int8AvxVnni`] | `vpdpbusd` ymm (VEX) | u8 (`a + 128`) x s8 |
//! | [`Kernel::Int8Avx2`] | `vpsignb` + `vpmaddubsw` + `vpmaddwd` + `vpaddd` | u8 (`abs a`) x s8 (`w * sign a`) |
//! | [`Kernel::Int8Neon`] | `sdot` (ARMv8.2 dotprod) | s8 x s8 |
//! | [`Kernel::Int8Portable`] | scalar i32 | s8 x s8 |
//!
//! Every kernel computes the same integers `sum_k a[i, k] * w[k, j]`
//! exactly (the `vpdpbusd` kernels subtract `128 * sum_k w[k, j]` again),
//! and the f32 finish is the same code for all of them, so every kernel
//! gives the same output bits for the same input. This module's public
//! items are the two quantizers, so callers can reproduce the numbers.
//!
//! ```
//! use mgdt_kernels::{Epilogue, Input, Output, PackedLinear, Pool, Precision};
//! let (k, n) = (4, 2);
//! // w[k, n] row-major: column 0 sums the inputs, column 1 takes -x[3].
//! let w = [1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, -1.0];
//! let layer = PackedLinear::new(&w, Some(&[0.5, 0.0]), k, n, Precision::Int8);
//! let pool = Pool::new(2)?;
//! let mut out = [0.0f32; 2];
//! let x = [1.0, 2.0, 3.0, 4.0];
//! layer.run(Input::Rows(&x), Output::Rows(&mut out), Epilogue::Store, &pool);
//! // The weights lie on the int8 grid; x = [1, 2, 3, 4] rounds to
//! // [32, 64, 95, 127] x 4/127, so out[0] = 10.516, out[1] = -4.
//! assert!((out[0] - 10.5).abs() < 0.05 && (out[1] + 4.0).abs() < 0.05);
//! # Ok::<(), mgdt_kernels::KernelError>(())
//! ```

use std::sync::atomic::{AtomicUsize, Ordering};

use crate::activation::epilogue_row;
use crate::pool::wait_until;
use crate::scratch::AVec;
use crate::util::SendPtr;
use crate::{Epilogue, Kernel, Pool};

mod amx;
mod avx2;
mod avx512vnni;
mod avxvnni;
mod neon;
mod portable;

/// Columns per weight panel.
const NR: usize = 16;
/// Panels per work unit (64 columns); the packed weights are padded to
/// whole groups so every micro-kernel call sees four full panels.
const GROUP: usize = 4;
/// Columns per work unit.
const UNIT_COLS: usize = NR * GROUP;
/// Rows per activation block of the vector kernels.
const MR: usize = 4;
/// Rows per activation block of the AMX kernel (one tile).
const MR_AMX: usize = 16;
/// Rows per work unit (a multiple of both block heights).
const MC: usize = 96;
/// k groups of 4 per K block of the vector kernels (1024 values of k): a
/// panel's 16 KiB micro-panel of weights stays in L1 while the unit's
/// row blocks pass over it.
const KCQ: usize = 256;
/// The K padding: weights and activations are zero padded to a multiple
/// of 64 values of k (one AMX tile row), which every kernel reads.
const KPAD: usize = 64;
/// Largest K: the `vpdpbusd` kernels' sums `sum_k (a + 128) w` reach
/// `K * 255 * 127`, which must stay below 2^31.
pub const MAX_K: usize = 65_536;

/// How the activations are laid out for an int8 kernel.
fn layout(kernel: Kernel) -> ALayout {
    match kernel {
        Kernel::Int8Amx => ALayout::Tiles,
        Kernel::Int8Avx2 => ALayout::Blocks(Second::Abs),
        Kernel::Int8Avx512Vnni | Kernel::Int8AvxVnni => ALayout::Blocks(Second::Shifted),
        _ => ALayout::Blocks(Second::None),
    }
}

/// The second activation copy a block kernel reads next to the signed
/// values.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Second {
    /// None (s8 x s8 kernels).
    None,
    /// `|a|` as u8, the unsigned operand of `vpmaddubsw`.
    Abs,
    /// `a + 128` as u8, the unsigned operand of `vpdpbusd`.
    Shifted,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum ALayout {
    /// Blocks of `MR` rows: per k group of 4, the 4 rows' 4 bytes
    /// (`[block][part][k / 4][MR][4]`; part 1 is the [`Second`] copy).
    Blocks(Second),
    /// Row-major tiles of `MR_AMX` rows x the padded K.
    Tiles,
}

/// Quantizes one row symmetrically to int8: returns the scale
/// `s = max |x| / 127` and writes `q[i] = round_ties_even(x[i] * (127 /
/// max |x|))`, so `x[i] ~ q[i] * s` with `|x[i] - q[i] * s| <= s / 2` (up
/// to one f32 rounding). An all-zero row gets scale 0 and zeros.
///
/// This is exactly the quantization an int8 [`crate::PackedLinear`]
/// applies to every input row (it uses this function). Rows must be finite: a NaN or
/// infinity gives unspecified (but memory-safe) values.
///
/// # Panics
/// If `q.len() != x.len()`.
///
/// ```
/// let mut q = [0i8; 3];
/// let s = mgdt_kernels::int8::quantize_row(&[0.5, -1.0, 0.25], &mut q);
/// assert_eq!(q, [64, -127, 32]); // 63.5 ties to even 64, 31.75 -> 32
/// assert_eq!(s, 1.0 / 127.0);
/// ```
pub fn quantize_row(x: &[f32], q: &mut [i8]) -> f32 {
    assert_eq!(
        q.len(),
        x.len(),
        "quantize_row: {} outputs for {} inputs",
        q.len(),
        x.len()
    );
    #[cfg(target_arch = "x86_64")]
    if crate::cpu_features().avx2_fma {
        // SAFETY: AVX2 checked just above.
        return unsafe { avx2::quantize_row(x, q) };
    }
    quantize_row_scalar(x, q)
}

/// [`quantize_row`]'s definition; the AVX2 build gives the same bits
/// (tested).
fn quantize_row_scalar(x: &[f32], q: &mut [i8]) -> f32 {
    let max = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let (scale, inv) = row_scale(max);
    for (d, &v) in q.iter_mut().zip(x) {
        *d = (v * inv).round_ties_even().clamp(-127.0, 127.0) as i8;
    }
    scale
}

/// The scale and the multiplier of a row (or column) whose largest
/// magnitude is `max`.
fn row_scale(max: f32) -> (f32, f32) {
    if max > 0.0 {
        (max / 127.0, 127.0 / max)
    } else {
        (0.0, 0.0)
    }
}

/// Quantizes `w` (`[k, n]` row-major f32) per output column: returns the
/// `[k, n]` int8 values and the `n` column scales, with the rule of
/// [`quantize_row`] applied to each column (`|q| <= 127`, never -128).
///
/// # Panics
/// If `w.len() != k * n`.
pub fn quantize_weights(w: &[f32], k: usize, n: usize) -> (Vec<i8>, Vec<f32>) {
    assert_eq!(
        w.len(),
        k * n,
        "quantize_weights: expected k*n = {k}*{n} values"
    );
    let mut max = vec![0.0f32; n];
    for row in w.chunks_exact(n) {
        for (m, v) in max.iter_mut().zip(row) {
            *m = m.max(v.abs());
        }
    }
    let (scales, invs): (Vec<f32>, Vec<f32>) = max.iter().map(|&m| row_scale(m)).unzip();
    let mut q = vec![0i8; k * n];
    for (qr, row) in q.chunks_exact_mut(n).zip(w.chunks_exact(n)) {
        for ((d, &v), &inv) in qr.iter_mut().zip(row).zip(&invs) {
            *d = (v * inv).round_ties_even().clamp(-127.0, 127.0) as i8;
        }
    }
    (q, scales)
}

/// A linear layer `x @ w + b` with int8 weights packed once for one int8
/// [`Kernel`] (W8A8: see the [module docs](self)); the int8 weights of a
/// [`crate::PackedLinear`].
///
/// Weights are `[panel of 16 columns][k / 4][16][4]` bytes, padded to
/// whole groups of four panels and to a multiple of 64 values of k: the
/// vector kernels stream each panel linearly, and a panel's 16 groups of
/// four k are exactly one AMX B tile.
pub(crate) struct QuantLinear {
    k: usize,
    n: usize,
    /// `k` padded to a multiple of [`KPAD`].
    kp: usize,
    kernel: Kernel,
    weights: AVec<i8>,
    /// Column scales, padded with zeros to whole groups.
    scales: Vec<f32>,
    /// Per column, what the kernel's raw sum exceeds `sum_k a w` by:
    /// `128 * sum_k w[k, j]` for the shifted-activation kernels, else 0.
    correction: Vec<i32>,
    /// The bias (zeros without one), padded like `scales`.
    bias: Vec<f32>,
}

/// What a call reads.
#[derive(Clone, Copy)]
enum Input<'a> {
    /// f32 rows, quantized per row on the way in.
    F32(&'a [f32]),
    /// Already quantized rows (the integer core's tests).
    #[cfg_attr(not(test), allow(dead_code))]
    I8(&'a [i8]),
}

/// What a call writes.
enum Output<'a> {
    /// `epi(acc * (row scale * column scale) + bias)`.
    F32(&'a mut [f32], Epilogue),
    /// The exact integer sums.
    #[cfg_attr(not(test), allow(dead_code))]
    I32(&'a mut [i32]),
}

impl QuantLinear {
    /// Quantizes `w` (`[k, n]` row-major, `x @ w + b`) per output channel
    /// ([`quantize_weights`]) and packs it, with the optional f32 bias `b`
    /// (`n` values), for the int8 `kernel` (which the caller checked this
    /// CPU runs).
    ///
    /// # Panics
    /// If `k == 0`, `n == 0`, `k > MAX_K`, `w.len() != k * n`, `b.len() !=
    /// n` (programmer errors: shapes come from the model) or `kernel` is
    /// not an int8 kernel.
    pub(crate) fn new(w: &[f32], b: Option<&[f32]>, k: usize, n: usize, kernel: Kernel) -> Self {
        assert_eq!(
            kernel.precision(),
            crate::Precision::Int8,
            "QuantLinear: {kernel} is not an int8 kernel"
        );
        assert!(
            k > 0 && n > 0 && k <= MAX_K,
            "QuantLinear needs 0 < k <= {MAX_K} and n > 0, got k={k} n={n}"
        );
        assert_eq!(
            w.len(),
            k * n,
            "QuantLinear weights: expected k*n = {k}*{n} = {} values, got {}",
            k * n,
            w.len()
        );
        if let Some(b) = b {
            assert_eq!(
                b.len(),
                n,
                "QuantLinear bias: expected n = {n} values, got {}",
                b.len()
            );
        }
        let (q, col_scales) = quantize_weights(w, k, n);
        let kp = k.next_multiple_of(KPAD);
        let kq = kp / 4;
        let ncols = n.next_multiple_of(UNIT_COLS);
        let mut weights = AVec::<i8>::zeroed(ncols * kp);
        let dst = weights.as_mut_slice();
        for p in 0..k {
            for j in 0..n {
                let (panel, c) = (j / NR, j % NR);
                dst[((panel * kq + p / 4) * NR + c) * 4 + p % 4] = q[p * n + j];
            }
        }
        let shift = layout(kernel) == ALayout::Blocks(Second::Shifted);
        let mut correction = vec![0i32; ncols];
        if shift {
            for (j, c) in correction[..n].iter_mut().enumerate() {
                *c = 128 * (0..k).map(|p| i32::from(q[p * n + j])).sum::<i32>();
            }
        }
        let mut scales = vec![0.0f32; ncols];
        scales[..n].copy_from_slice(&col_scales);
        let mut bias = vec![0.0f32; ncols];
        if let Some(b) = b {
            bias[..n].copy_from_slice(b);
        }
        QuantLinear {
            k,
            n,
            kp,
            kernel,
            weights,
            scales,
            correction,
            bias,
        }
    }

    /// Bytes of packed weights (padding included).
    pub(crate) fn weight_bytes(&self) -> usize {
        self.weights.len()
    }

    /// `out = epi(dequant(quant(x) @ quant(w)) + b)` for `m` rows of `x`
    /// (`m x k` row-major) into `out` (`m x n`), on the pool's threads:
    /// each row is quantized with [`quantize_row`] (scale `s_i`), the
    /// products are summed exactly in i32 (`acc[i, j]`), and the f32 value
    /// `acc[i, j] as f32 * (s_i * t_j) + b[j]` (`t_j` the column scale) is
    /// finished by `epi` exactly as in [`crate::PackedLinear::run`].
    /// Results do not depend on the kernel or the thread count.
    ///
    /// # Panics
    /// If `x.len() != m * k` or `out.len() != m * n`, or when called from
    /// inside a job of `pool`.
    pub(crate) fn forward(&self, x: &[f32], m: usize, out: &mut [f32], pool: &Pool, epi: Epilogue) {
        assert_eq!(
            x.len(),
            m * self.k,
            "QuantLinear::forward input: expected m*k = {m}*{} values, got {}",
            self.k,
            x.len()
        );
        assert_eq!(
            out.len(),
            m * self.n,
            "QuantLinear::forward output: expected m*n = {m}*{} values, got {}",
            self.n,
            out.len()
        );
        self.run(Input::F32(x), m, Output::F32(out, epi), pool);
    }

    /// The integer core alone: `out[i, j] = sum_k a[i, k] * q[k, j]` for
    /// already quantized rows `a` (`m x k`, any i8 values) and this
    /// layer's quantized weights `q` ([`quantize_weights`] of the f32
    /// weights), exactly, by this layer's kernel.
    ///
    /// # Panics
    /// If `a.len() != m * k` or `out.len() != m * n`, or when called from
    /// inside a job of `pool`.
    #[cfg(test)]
    pub(crate) fn gemm_i32(&self, a: &[i8], m: usize, out: &mut [i32], pool: &Pool) {
        assert_eq!(
            a.len(),
            m * self.k,
            "QuantLinear::gemm_i32 input: expected m*k = {m}*{} values, got {}",
            self.k,
            a.len()
        );
        assert_eq!(
            out.len(),
            m * self.n,
            "QuantLinear::gemm_i32 output: expected m*n = {m}*{} values, got {}",
            self.n,
            out.len()
        );
        self.run(Input::I8(a), m, Output::I32(out), pool);
    }

    /// The driver: phase 1 quantizes and packs the activations block by
    /// block, phase 2 computes work units of `MC` rows x 64 columns (taken
    /// dynamically in the order of [`unit_at`], so the threads share each
    /// group's weights in cache), each finished and written once.
    fn run(&self, input: Input<'_>, m: usize, output: Output<'_>, pool: &Pool) {
        if m == 0 {
            return;
        }
        let (k, kp) = (self.k, self.kp);
        let layout = layout(self.kernel);
        let (rows_per_block, block_bytes) = match layout {
            ALayout::Blocks(Second::None) => (MR, MR * kp),
            ALayout::Blocks(_) => (MR, 2 * MR * kp),
            ALayout::Tiles => (MR_AMX, MR_AMX * kp),
        };
        let blocks = m.div_ceil(rows_per_block);
        let scale_bytes = (m * 4).next_multiple_of(64);
        let mut scratch = pool.lock_scratch();
        let abuf = scratch.a.ensure(scale_bytes + blocks * block_bytes);
        let scales = SendPtr::new(abuf as *mut f32);
        // SAFETY: inside the buffer just ensured.
        let apack = SendPtr::new(unsafe { abuf.add(scale_bytes) });
        // Per thread: `MC` rows x 64 columns of i32 sums.
        let slot = MC * UNIT_COLS;
        let partials = SendPtr::new(scratch.c.ensure(pool.threads() * slot * 4) as *mut i32);
        let slots = AtomicUsize::new(0);
        let (out_f32, out_i32, epi) = match output {
            Output::F32(o, e) => (
                SendPtr::new(o.as_mut_ptr()),
                SendPtr::new(std::ptr::null_mut()),
                e,
            ),
            Output::I32(o) => (
                SendPtr::new(std::ptr::null_mut()),
                SendPtr::new(o.as_mut_ptr()),
                Epilogue::Store,
            ),
        };
        let row_chunks = m.div_ceil(MC);
        let groups = self.n.div_ceil(UNIT_COLS);
        let units = row_chunks * groups;
        let next_pack = AtomicUsize::new(0);
        let packed = AtomicUsize::new(0);
        let next_unit = AtomicUsize::new(0);
        pool.run_job(&|| {
            let mut row_q = vec![0i8; k];
            loop {
                let blk = next_pack.fetch_add(1, Ordering::Relaxed);
                if blk >= blocks {
                    break;
                }
                // SAFETY: block `blk` (block_bytes) and its rows' scales
                // are written by this thread alone; the input holds m*k
                // values (checked by the callers).
                unsafe {
                    let dst = std::slice::from_raw_parts_mut(
                        apack.get().add(blk * block_bytes),
                        block_bytes,
                    );
                    for r in 0..rows_per_block {
                        let row = blk * rows_per_block + r;
                        let q: &[i8] = if row >= m {
                            row_q.fill(0);
                            &row_q
                        } else {
                            match input {
                                Input::F32(x) => {
                                    let s = quantize_row(&x[row * k..(row + 1) * k], &mut row_q);
                                    *scales.get().add(row) = s;
                                    &row_q
                                }
                                Input::I8(a) => &a[row * k..(row + 1) * k],
                            }
                        };
                        pack_row(layout, q, kp, r, dst);
                    }
                }
                packed.fetch_add(1, Ordering::Release);
            }
            wait_until(|| packed.load(Ordering::Acquire) == blocks);
            // SAFETY: one slot per joining thread (each joins at most once).
            let c = unsafe {
                partials
                    .get()
                    .add(slots.fetch_add(1, Ordering::Relaxed) * slot)
            };
            let mut started = false;
            loop {
                let u = next_unit.fetch_add(1, Ordering::Relaxed);
                if u >= units {
                    break;
                }
                let (g, rc) = unit_at(u, row_chunks, groups);
                let (row0, row1) = (rc * MC, ((rc + 1) * MC).min(m));
                if !started {
                    // SAFETY: the kernel was checked to run on this CPU.
                    unsafe { self.begin_thread() };
                    started = true;
                }
                // SAFETY: the unit's blocks were packed above; `c` holds
                // `MC x 64` sums; the weights cover every group.
                unsafe {
                    self.compute_unit(apack.get(), block_bytes, row0, row1, g, c);
                    self.finish_unit(
                        c,
                        row0,
                        row1,
                        g,
                        scales.get(),
                        input,
                        out_f32.get(),
                        out_i32.get(),
                        epi,
                    );
                }
            }
            if started {
                // SAFETY: as begin_thread.
                unsafe { self.end_thread() };
            }
        });
    }

    /// Per-thread set-up of a kernel (AMX: load the tile configuration).
    unsafe fn begin_thread(&self) {
        #[cfg(target_arch = "x86_64")]
        if self.kernel == Kernel::Int8Amx {
            crate::amx::configure_tiles();
        }
    }

    /// Undoes [`QuantLinear::begin_thread`].
    unsafe fn end_thread(&self) {
        #[cfg(target_arch = "x86_64")]
        if self.kernel == Kernel::Int8Amx {
            crate::amx::release_tiles();
        }
    }

    /// The raw sums of rows `row0..row1` x column group `g` into `c`
    /// (`MC x 64` i32, row stride 64; rows past `row1` in the last block
    /// are computed on zero rows and ignored).
    ///
    /// # Safety
    /// The kernel runs on this CPU; `apack` holds the unit's packed blocks.
    unsafe fn compute_unit(
        &self,
        apack: *const u8,
        block_bytes: usize,
        row0: usize,
        row1: usize,
        g: usize,
        c: *mut i32,
    ) {
        let kq = self.kp / 4;
        let w = self.weights.as_ptr();
        if self.kernel == Kernel::Int8Amx {
            let mut row = row0;
            while row < row1 {
                let a = apack.add(row / MR_AMX * block_bytes) as *const i8;
                let b = w.add(g * GROUP * kq * NR * 4);
                amx::tile_1x4(a, self.kp, b, kq * NR * 4, c.add((row - row0) * UNIT_COLS));
                row += MR_AMX;
            }
            return;
        }
        let ukr: Ukr = match self.kernel {
            Kernel::Int8Avx2 => avx2::UKR,
            Kernel::Int8AvxVnni => avxvnni::UKR,
            Kernel::Int8Avx512Vnni => avx512vnni::UKR,
            Kernel::Int8Neon => neon::UKR,
            _ => portable::ukr,
        };
        let mut pq = 0;
        while pq < kq {
            let kc = KCQ.min(kq - pq);
            for jp in 0..GROUP {
                let b = w.add(((g * GROUP + jp) * kq + pq) * NR * 4);
                let mut row = row0;
                while row < row1 {
                    let blk = apack.add(row / MR * block_bytes + pq * MR * 4);
                    let cc = c.add((row - row0) * UNIT_COLS + jp * NR);
                    // The second copy lies `kq` groups on (absent, and unread,
                    // for the s8 x s8 kernels).
                    ukr(kc, blk, blk.wrapping_add(kq * MR * 4), b, cc, pq == 0);
                    row += MR;
                }
            }
            pq += kc;
        }
    }

    /// Writes the finished unit: the exact sums (`out_i32`) or their
    /// dequantized epilogue (`out_f32`).
    ///
    /// # Safety
    /// `c` holds the unit's sums; the output pointer holds `m x n` values.
    #[allow(clippy::too_many_arguments)]
    unsafe fn finish_unit(
        &self,
        c: *const i32,
        row0: usize,
        row1: usize,
        g: usize,
        scales: *const f32,
        input: Input<'_>,
        out_f32: *mut f32,
        out_i32: *mut i32,
        epi: Epilogue,
    ) {
        let n = self.n;
        let col0 = g * UNIT_COLS;
        let cols = UNIT_COLS.min(n - col0);
        let corr = &self.correction[col0..col0 + cols];
        for row in row0..row1 {
            let sums = std::slice::from_raw_parts(c.add((row - row0) * UNIT_COLS), cols);
            if !out_i32.is_null() {
                let d = std::slice::from_raw_parts_mut(out_i32.add(row * n + col0), cols);
                for ((d, &s), &k) in d.iter_mut().zip(sums).zip(corr) {
                    *d = s.wrapping_sub(k);
                }
                continue;
            }
            let sa = match input {
                Input::F32(_) => *scales.add(row),
                Input::I8(_) => 1.0,
            };
            let mut acc = [0.0f32; UNIT_COLS];
            for (((a, &s), &k), &t) in acc
                .iter_mut()
                .zip(sums)
                .zip(corr)
                .zip(&self.scales[col0..col0 + cols])
            {
                *a = s.wrapping_sub(k) as f32 * (sa * t);
            }
            let d = std::slice::from_raw_parts_mut(out_f32.add(row * n + col0), cols);
            epilogue_row(d, &acc[..cols], &self.bias[col0..col0 + cols], epi);
        }
    }
}

/// Row chunks per super block of [`unit_at`]: 768 rows, whose packed
/// activations (at most 768 x 5120 x 2 bytes = 7.9 MB for the model) stay
/// in a 32 MiB L3 while every column group passes over them.
const SUPER_CHUNKS: usize = 8;

/// Work unit `u` as (column group, row chunk): super blocks of
/// [`SUPER_CHUNKS`] row chunks in turn, column group major inside each, so
/// at large M the activations are read from cache once per group and the
/// weights streamed once per super block (rather than all the packed rows
/// once per column group).
fn unit_at(u: usize, row_chunks: usize, groups: usize) -> (usize, usize) {
    let sb = u / (SUPER_CHUNKS * groups);
    let first = sb * SUPER_CHUNKS;
    let chunks = SUPER_CHUNKS.min(row_chunks - first);
    let rem = u - first * groups;
    (rem / chunks, first + rem % chunks)
}

/// A vector micro-kernel: 4 rows (one packed block) x 16 columns (one
/// panel) over `kq` groups of four k. `a` points at the block's signed
/// bytes for the first group, `a2` at its second copy ([`Second`]), `b`
/// at the panel's weights for the first group; `c` (row stride 64 i32)
/// receives the sums, added to what it holds unless `first`.
type Ukr =
    unsafe fn(kq: usize, a: *const u8, a2: *const u8, b: *const i8, c: *mut i32, first: bool);

/// Writes quantized row `q` as row `r` of a packed block `dst`.
fn pack_row(layout: ALayout, q: &[i8], kp: usize, r: usize, dst: &mut [u8]) {
    match layout {
        ALayout::Tiles => {
            let row = &mut dst[r * kp..(r + 1) * kp];
            for (d, &v) in row.iter_mut().zip(q) {
                *d = v as u8;
            }
            row[q.len()..].fill(0);
        }
        ALayout::Blocks(second) => {
            let kq = kp / 4;
            let (first, rest) = dst.split_at_mut(kq * MR * 4);
            let mut words = q.chunks_exact(4);
            for g in 0..kq {
                let mut w = [0u8; 4];
                match words.next() {
                    Some(c) => w.iter_mut().zip(c).for_each(|(d, &v)| *d = v as u8),
                    None => {
                        let tail = words.remainder();
                        if g * 4 < q.len() {
                            w.iter_mut().zip(tail).for_each(|(d, &v)| *d = v as u8);
                        }
                    }
                }
                let at = (g * MR + r) * 4;
                first[at..at + 4].copy_from_slice(&w);
                match second {
                    Second::None => {}
                    Second::Abs => {
                        rest[at..at + 4].copy_from_slice(&w.map(|b| (b as i8).unsigned_abs()))
                    }
                    Second::Shifted => rest[at..at + 4].copy_from_slice(&w.map(|b| b ^ 0x80)),
                }
            }
        }
    }
}

#[cfg(test)]
mod core_tests;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units_cover_every_pair_once() {
        for (row_chunks, groups) in [(1, 1), (3, 5), (8, 2), (9, 4), (41, 20), (17, 1)] {
            let mut seen = vec![false; row_chunks * groups];
            for u in 0..row_chunks * groups {
                let (g, rc) = unit_at(u, row_chunks, groups);
                assert!(g < groups && rc < row_chunks, "{u}: ({g}, {rc})");
                assert!(!seen[rc * groups + g], "{u}: ({g}, {rc}) twice");
                seen[rc * groups + g] = true;
            }
        }
        // Small M (one super block): column group major, as before.
        assert_eq!(unit_at(5, 3, 4), (1, 2));
    }

    #[test]
    fn quantize_row_avx2_matches_scalar() {
        let mut x: Vec<f32> = (0..1031)
            .map(|i| ((i * 7919) % 2003) as f32 / 97.0 - 10.0)
            .collect();
        // Exact ties of x * 127 / max.
        x.extend([12.7, -12.7, 0.05, -0.05, 0.0, -0.0, 1e-30]);
        let mut a = vec![0i8; x.len()];
        let mut b = vec![0i8; x.len()];
        let sa = quantize_row(&x, &mut a);
        let sb = quantize_row_scalar(&x, &mut b);
        assert_eq!(sa.to_bits(), sb.to_bits());
        assert_eq!(a, b);
        for len in 0..40 {
            let y = &x[..len];
            let (mut a, mut b) = (vec![0i8; len], vec![0i8; len]);
            assert_eq!(
                quantize_row(y, &mut a).to_bits(),
                quantize_row_scalar(y, &mut b).to_bits()
            );
            assert_eq!(a, b, "len {len}");
        }
    }
}
