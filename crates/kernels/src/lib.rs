//! # mgdt-kernels: the hot matmuls of the MGDT forward pass
//!
//! Inside step four of the engine's data flow (emulator -> preprocessing ->
//! window -> **model** -> target-return strategy -> action -> emulator): the
//! model's 40 weight matmuls per forward pass (per layer QKV, attention out,
//! MLP up and down) are ~98% of a step's arithmetic. This crate does exactly
//! those: `out[m, n] = x[m, k] @ w[k, n] + b` with weights fixed at load.
//!
//! - [`PackedLinear`]: one linear layer, its weights laid out once at load
//!   for the kernel that runs it; [`PackedLinear::forward_with`] also
//!   applies an [`Epilogue`] (GELU, residual add) before storing, so the
//!   model never re-reads a matmul's output.
//! - [`gelu_tanh`], [`gelu_tanh_inplace`]: the model's tanh GELU, the same
//!   bits on every path.
//! - [`LayerNorm`]: the model's LayerNorm on plain rows (one pass per row).
//! - [`attention`]: masked multi-head attention over a cached prefix of
//!   keys and values plus a segment's own rows ([`AttentionJob`],
//!   [`AttentionMask`]); in fast mode on AMX its products run on bf16 tiles.
//! - [`Pool`]: the persistent worker threads the kernels run on.
//! - [`cpu_features`]: what the CPU offers and which [`Kernel`] each
//!   [`Precision`] uses; every choice is made at run time.
//!
//! Kernels: [`Precision::F32`] (exact mode) runs AMX on operands split
//! into three bf16 parts ([`Kernel::F32AmxSplit`], f32 accuracy) where the
//! CPU has AMX, else an AVX-512 kernel where it has AVX-512F, else an AVX2 +
//! FMA kernel where it has those, else the portable `gemm` crate.
//! [`Precision::Bf16`]
//! (fast mode: weights and activations rounded to bf16, f32 accumulation)
//! runs AMX `tdpbf16ps` where the CPU has AMX (and AVX-512F) and Linux
//! grants the tile state, else computes in f32 on the bf16-rounded numbers
//! (AVX-512, AVX2 or portable), which gives AMX's numbers up to f32
//! summation order.
//!
//! ```
//! use mgdt_kernels::{PackedLinear, Pool, Precision};
//! let (k, n) = (3, 2);
//! let w = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]; // [k, n] row-major
//! let layer = PackedLinear::new(&w, Some(&[0.5, -0.5]), k, n, Precision::F32);
//! let pool = Pool::new(2)?;
//! let mut out = [0.0f32; 2];
//! layer.forward(&[1.0, 2.0, 3.0], 1, &mut out, &pool);
//! assert_eq!(out, [4.5, 4.5]);
//! # Ok::<(), mgdt_kernels::KernelError>(())
//! ```

mod activation;
mod amx;
mod attention;
mod avx2;
mod avx512;
mod bf16;
mod cpu;
mod norm;
mod pool;
mod portable;
mod scratch;
#[cfg(target_arch = "x86_64")]
mod simd;
// Fast mode's attention on AMX, an x86-only path.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
mod tiles;
mod util;

use std::fmt;

pub use activation::{gelu_tanh, gelu_tanh_inplace};
pub use attention::{attention, AttentionJob, AttentionMask, HeadRows, MAX_KEY_SIZE};
pub use bf16::{bf16_bits_to_f32, f32_to_bf16_bits, round_to_bf16};
pub use cpu::{cpu_features, CpuFeatures};
pub use norm::LayerNorm;
pub use pool::Pool;

#[cfg(target_arch = "x86_64")]
use amx::{Input, Output};
use scratch::AVec;

/// The number format of a layer's weights and products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    /// f32 weights, activations and accumulation: exact mode.
    F32,
    /// bf16 weights and activations (rounded to nearest even), f32
    /// accumulation: fast mode.
    Bf16,
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        })
    }
}

/// One concrete kernel. [`PackedLinear::new`] picks the best the CPU has;
/// [`PackedLinear::with_kernel`] forces one (tests, benchmarks).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// f32, AVX-512F 12 x 32 register-blocked kernel.
    F32Avx512,
    /// f32, AVX2 + FMA 6 x 16 register-blocked kernel (x86-64 CPUs without
    /// AVX-512).
    F32Avx2,
    /// f32, the `gemm` crate (AVX2/FMA, NEON or scalar, chosen by `gemm`).
    F32Portable,
    /// f32 on AMX: every weight and activation split into three bf16 parts
    /// whose sum is the f32 value, and the six tile products that carry
    /// its 24 significant bits (`a1 b1, a2 b1, a1 b2, a3 b1, a2 b2, a1 b3`)
    /// accumulated in f32. The products left out are below 2^-25 of each
    /// `a b`, under f32's own rounding, so this is an exact-mode kernel;
    /// it does six times the tile work of [`Kernel::Bf16Amx`] and reads
    /// 6 bytes per weight. (An infinite input splits into `inf` and NaN
    /// parts, so it gives NaN where an FMA kernel gives `inf` or NaN; the
    /// model's activations are finite.)
    F32AmxSplit,
    /// bf16 weights in AMX tile layout, `tdpbf16ps` (packing and epilogues
    /// use AVX-512F, which every AMX CPU has).
    Bf16Amx,
    /// bf16-rounded weights and activations, multiplied by the AVX-512 f32
    /// kernel (weights stored widened to f32).
    Bf16Avx512,
    /// bf16-rounded weights and activations, multiplied by the AVX2 f32
    /// kernel (weights stored widened to f32).
    Bf16Avx2,
    /// bf16-rounded weights and activations, multiplied by `gemm` in f32.
    Bf16Portable,
}

impl Kernel {
    /// Every kernel, in order of preference within each precision.
    pub const ALL: [Kernel; 8] = [
        Kernel::F32AmxSplit,
        Kernel::F32Avx512,
        Kernel::F32Avx2,
        Kernel::F32Portable,
        Kernel::Bf16Amx,
        Kernel::Bf16Avx512,
        Kernel::Bf16Avx2,
        Kernel::Bf16Portable,
    ];

    /// The precision this kernel computes in.
    pub fn precision(self) -> Precision {
        match self {
            Kernel::F32Avx512 | Kernel::F32Avx2 | Kernel::F32Portable | Kernel::F32AmxSplit => {
                Precision::F32
            }
            Kernel::Bf16Amx | Kernel::Bf16Avx512 | Kernel::Bf16Avx2 | Kernel::Bf16Portable => {
                Precision::Bf16
            }
        }
    }

    /// A short stable name (`f32-avx512`, `bf16-amx`, ...) for logs and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::F32Avx512 => "f32-avx512",
            Kernel::F32Avx2 => "f32-avx2",
            Kernel::F32Portable => "f32-portable",
            Kernel::F32AmxSplit => "f32-amx-split",
            Kernel::Bf16Amx => "bf16-amx",
            Kernel::Bf16Avx512 => "bf16-avx512",
            Kernel::Bf16Avx2 => "bf16-avx2",
            Kernel::Bf16Portable => "bf16-portable",
        }
    }
}

impl fmt::Display for Kernel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What happens to `x @ w + b` before it is stored
/// ([`PackedLinear::forward_with`]). The sum `x @ w + b` is always formed
/// first, exactly as [`Epilogue::Store`] stores it; the epilogue is then
/// applied to that f32 value, so every kernel gives the numbers of
/// `Store` followed by the same element-wise operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Epilogue {
    /// `out = x @ w + b`.
    Store,
    /// `out = gelu_tanh(x @ w + b)` ([`gelu_tanh`]).
    Gelu,
    /// `out = out + (x @ w + b)`: `out` holds the residual stream on entry
    /// (the reference's `h + f(h)`).
    AddTo,
}

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum KernelError {
    /// [`PackedLinear::with_kernel`] asked for a kernel this CPU cannot run.
    #[error("kernel {kernel} is not available on this machine: {reason}")]
    Unsupported {
        /// The kernel asked for.
        kernel: Kernel,
        /// Why it cannot run.
        reason: &'static str,
    },
    /// [`Pool::new`] was asked for zero threads.
    #[error("a kernel pool needs at least 1 thread, got 0")]
    ZeroThreads,
    /// The OS could not start a pool worker.
    #[error("could not start kernel pool worker thread {index}: {source}")]
    Spawn {
        /// Which worker (1-based; 0 is the caller).
        index: usize,
        /// The OS error.
        source: std::io::Error,
    },
}

enum Weights {
    /// `[panel][k][32]` f32 (rounded to bf16 values for `Bf16Avx512`).
    Avx512(AVec<f32>),
    /// `[panel][k][16]` f32 (rounded to bf16 values for `Bf16Avx2`).
    Avx2(AVec<f32>),
    /// `[k, n]` row-major f32 (rounded for `Bf16Portable`).
    RowMajor(Vec<f32>),
    /// AMX B-tile layout, bf16 bits (three parts per weight for
    /// `F32AmxSplit`).
    Amx(AVec<u16>),
}

/// A linear layer `x @ w + b` with its weights packed once for one kernel.
///
/// Packing happens at construction; [`PackedLinear::forward`] then allocates
/// nothing (its scratch space lives in the [`Pool`] and only grows).
pub struct PackedLinear {
    k: usize,
    n: usize,
    kernel: Kernel,
    weights: Weights,
    /// `n` values, zero padded to a multiple of 32 (zeros without a bias).
    bias: Vec<f32>,
    has_bias: bool,
}

impl fmt::Debug for PackedLinear {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PackedLinear")
            .field("k", &self.k)
            .field("n", &self.n)
            .field("kernel", &self.kernel)
            .field("has_bias", &self.has_bias)
            .finish()
    }
}

impl PackedLinear {
    /// Packs `w` (`[k, n]` row-major: the Haiku layout, `x @ w + b`) and the
    /// optional bias `b` (`n` values) for the best kernel of `precision` on
    /// this CPU ([`CpuFeatures::kernel_for`]).
    ///
    /// # Panics
    /// If `k == 0`, `n == 0`, `w.len() != k * n` or `b.len() != n`
    /// (programmer errors: the shapes come from the model's config).
    pub fn new(w: &[f32], b: Option<&[f32]>, k: usize, n: usize, precision: Precision) -> Self {
        let kernel = cpu_features().kernel_for(precision);
        Self::build(w, b, k, n, kernel)
    }

    /// As [`PackedLinear::new`], but with an explicit kernel.
    ///
    /// # Errors
    /// [`KernelError::Unsupported`] if this CPU cannot run `kernel`.
    ///
    /// # Panics
    /// As [`PackedLinear::new`].
    pub fn with_kernel(
        w: &[f32],
        b: Option<&[f32]>,
        k: usize,
        n: usize,
        kernel: Kernel,
    ) -> Result<Self, KernelError> {
        cpu_features()
            .supports(kernel)
            .map_err(|reason| KernelError::Unsupported { kernel, reason })?;
        Ok(Self::build(w, b, k, n, kernel))
    }

    fn build(w: &[f32], b: Option<&[f32]>, k: usize, n: usize, kernel: Kernel) -> Self {
        assert!(
            k > 0 && n > 0,
            "PackedLinear needs k > 0 and n > 0, got k={k} n={n}"
        );
        assert_eq!(
            w.len(),
            k * n,
            "PackedLinear weights: expected k*n = {k}*{n} = {} values, got {}",
            k * n,
            w.len()
        );
        if let Some(b) = b {
            assert_eq!(
                b.len(),
                n,
                "PackedLinear bias: expected n = {n} values, got {}",
                b.len()
            );
        }
        let mut bias = vec![0.0f32; n.div_ceil(32) * 32];
        if let Some(b) = b {
            bias[..n].copy_from_slice(b);
        }
        // The bias stays f32 in every precision: it is added, not multiplied.
        let weights = match kernel {
            Kernel::F32Avx512 => Weights::Avx512(util::pack_panels(w, k, n, avx512::NR, false)),
            Kernel::Bf16Avx512 => Weights::Avx512(util::pack_panels(w, k, n, avx512::NR, true)),
            Kernel::F32Avx2 => Weights::Avx2(util::pack_panels(w, k, n, avx2::NR, false)),
            Kernel::Bf16Avx2 => Weights::Avx2(util::pack_panels(w, k, n, avx2::NR, true)),
            Kernel::F32Portable => Weights::RowMajor(w.to_vec()),
            Kernel::Bf16Portable => {
                Weights::RowMajor(w.iter().map(|&v| round_to_bf16(v)).collect())
            }
            Kernel::Bf16Amx => Weights::Amx(amx::pack_weights::<1>(w, k, n)),
            Kernel::F32AmxSplit => Weights::Amx(amx::pack_weights::<3>(w, k, n)),
        };
        PackedLinear {
            k,
            n,
            kernel,
            weights,
            bias,
            has_bias: b.is_some(),
        }
    }

    /// Input width (rows of `w`).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output width (columns of `w`).
    pub fn n(&self) -> usize {
        self.n
    }

    /// The kernel this layer was packed for.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// The precision it computes in.
    pub fn precision(&self) -> Precision {
        self.kernel.precision()
    }

    /// Bytes held by the packed weights (padding included).
    pub fn weight_bytes(&self) -> usize {
        match &self.weights {
            Weights::Avx512(v) | Weights::Avx2(v) => v.len() * 4,
            Weights::RowMajor(v) => v.len() * 4,
            Weights::Amx(v) => v.len() * 2,
        }
    }

    /// `out[m, n] = x[m, k] @ w + b`, `x` and `out` row-major and
    /// contiguous; runs on `pool`. `m == 0` does nothing.
    ///
    /// Results are bitwise identical for every thread count of `pool`.
    ///
    /// # Panics
    /// If `x.len() != m * k` or `out.len() != m * n`, or when called from
    /// inside a job of `pool`.
    pub fn forward(&self, x: &[f32], m: usize, out: &mut [f32], pool: &Pool) {
        self.forward_with(x, m, out, pool, Epilogue::Store);
    }

    /// As [`PackedLinear::forward`], with `epi` applied to `x @ w + b`
    /// before it is stored: [`Epilogue::Store`] is `forward`,
    /// [`Epilogue::Gelu`] stores `gelu_tanh(x @ w + b)`, [`Epilogue::AddTo`]
    /// stores `out + (x @ w + b)` (so `out` must hold the residual on entry).
    ///
    /// Results are bitwise identical for every thread count of `pool`, and
    /// equal `forward` followed by the element-wise operation.
    ///
    /// # Panics
    /// As [`PackedLinear::forward`].
    ///
    /// ```
    /// use mgdt_kernels::{gelu_tanh, Epilogue, PackedLinear, Pool, Precision};
    /// let layer = PackedLinear::new(&[2.0, -1.0], Some(&[0.25, 0.5]), 1, 2, Precision::F32);
    /// let pool = Pool::new(1)?;
    /// let mut h = [10.0f32, 20.0];
    /// layer.forward_with(&[1.0], 1, &mut h, &pool, Epilogue::AddTo);
    /// assert_eq!(h, [12.25, 19.5]);
    /// layer.forward_with(&[1.0], 1, &mut h, &pool, Epilogue::Gelu);
    /// assert_eq!(h, [gelu_tanh(2.25), gelu_tanh(-0.5)]);
    /// # Ok::<(), mgdt_kernels::KernelError>(())
    /// ```
    pub fn forward_with(&self, x: &[f32], m: usize, out: &mut [f32], pool: &Pool, epi: Epilogue) {
        let (k, n) = (self.k, self.n);
        assert_eq!(
            x.len(),
            m * k,
            "PackedLinear::forward input: expected m*k = {m}*{k} = {} values, got {}",
            m * k,
            x.len()
        );
        assert_eq!(
            out.len(),
            m * n,
            "PackedLinear::forward output: expected m*n = {m}*{n} = {} values, got {}",
            m * n,
            out.len()
        );
        if m == 0 {
            return;
        }
        match (&self.weights, self.kernel) {
            #[cfg(target_arch = "x86_64")]
            (Weights::Avx512(p), kernel) => {
                let round = kernel == Kernel::Bf16Avx512;
                avx512::forward(p, &self.bias, k, n, x, m, out, pool, round, epi)
            }
            #[cfg(target_arch = "x86_64")]
            (Weights::Avx2(p), kernel) => {
                let round = kernel == Kernel::Bf16Avx2;
                avx2::forward(p, &self.bias, k, n, x, m, out, pool, round, epi)
            }
            #[cfg(target_arch = "x86_64")]
            (Weights::Amx(_), _) => self.amx(Input::Rows(x), m, Output::Rows(out), pool, epi),
            (Weights::RowMajor(w), kernel) => {
                let round = kernel == Kernel::Bf16Portable;
                portable::forward(w, &self.bias[..n], k, n, x, m, out, pool, round, epi)
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("x86 kernels are never selected on this architecture"),
        }
    }
}

impl PackedLinear {
    /// The AMX kernels' driver for this layer's part count.
    #[cfg(target_arch = "x86_64")]
    fn amx(&self, input: Input<'_>, m: usize, output: Output<'_>, pool: &Pool, epi: Epilogue) {
        let Weights::Amx(p) = &self.weights else {
            unreachable!("only AMX layers have tiles")
        };
        let (k, n) = (self.k, self.n);
        match self.kernel {
            Kernel::F32AmxSplit => {
                amx::forward::<3>(p, &self.bias, k, n, input, m, output, pool, epi)
            }
            _ => amx::forward::<1>(p, &self.bias, k, n, input, m, output, pool, epi),
        }
    }

    /// Panics unless `x` was staged for this layer's kernel and width
    /// (`what`: the calling method, for the message).
    fn check_staged(&self, x: &Staged, what: &str) {
        assert!(
            x.k == self.k && x.parts == self.input_parts(),
            "PackedLinear::{what}: input staged as {} values x {} part(s), this layer reads {} x {}",
            x.k,
            x.parts,
            self.k,
            self.input_parts()
        );
    }

    /// Panics unless `next` reads this layer's output width and `epi`
    /// needs no f32 residual (a staged output has none).
    fn check_next(&self, next: &PackedLinear, epi: Epilogue, what: &str) {
        assert_eq!(
            next.k, self.n,
            "PackedLinear::{what}: the next layer reads {} values per row, this one writes {}",
            next.k, self.n
        );
        assert_ne!(
            epi,
            Epilogue::AddTo,
            "PackedLinear::{what} cannot add to a residual"
        );
    }

    /// bf16 parts per value of this layer's packed input (0: f32 rows).
    fn input_parts(&self) -> usize {
        match self.kernel {
            Kernel::Bf16Amx => 1,
            Kernel::F32AmxSplit => 3,
            _ => 0,
        }
    }

    /// Lays out `x` (`m x k` row-major) as this layer's input once, so
    /// several layers of the same kernel that read the same rows (the
    /// model's query and key-value matmuls) pack them once.
    ///
    /// # Panics
    /// If `x.len() != m * k`, or when called from inside a job of `pool`.
    // Only the AMX packers use the pool.
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
    pub fn stage(&self, x: &[f32], m: usize, out: &mut Staged, pool: &Pool) {
        let k = self.k;
        assert_eq!(
            x.len(),
            m * k,
            "PackedLinear::stage input: expected m*k = {m}*{k} = {} values, got {}",
            m * k,
            x.len()
        );
        out.set(m, k, self.input_parts());
        match out.parts {
            0 => out.rows[..m * k].copy_from_slice(x),
            #[cfg(target_arch = "x86_64")]
            1 => amx::pack_input::<1>(x, m, k, out.tiles_mut(), pool),
            #[cfg(target_arch = "x86_64")]
            3 => amx::pack_input::<3>(x, m, k, out.tiles_mut(), pool),
            p => unreachable!("no kernel packs {p} parts"),
        }
    }

    /// As [`PackedLinear::stage`] of the `m` rows that `fill` writes:
    /// `fill(i, row)` writes input row `i` (this layer's `k` values) into
    /// `row`. Each thread lays out the rows it fills 16 at a time, so the
    /// `m x k` f32 matrix is never written whole (the model's LayerNorms
    /// feed their matmuls this way). The staged numbers are exactly those
    /// of [`PackedLinear::stage`] on the same rows.
    ///
    /// `fill` runs on the pool's threads, each row once, in no fixed order.
    ///
    /// # Panics
    /// When called from inside a job of `pool`; a panic of `fill` is
    /// re-raised.
    ///
    /// ```
    /// use mgdt_kernels::{Epilogue, PackedLinear, Pool, Precision, Staged};
    /// let layer = PackedLinear::new(&[1.0, 2.0], None, 2, 1, Precision::Bf16);
    /// let pool = Pool::new(2)?;
    /// let mut x = Staged::default();
    /// // Row i is [i, 1].
    /// layer.stage_with(3, &mut x, &pool, &|i, row| row.copy_from_slice(&[i as f32, 1.0]));
    /// let mut out = [0.0f32; 3];
    /// layer.forward_from_staged(&x, &mut out, &pool, Epilogue::Store);
    /// assert_eq!(out, [2.0, 3.0, 4.0]);
    /// # Ok::<(), mgdt_kernels::KernelError>(())
    /// ```
    pub fn stage_with(
        &self,
        m: usize,
        out: &mut Staged,
        pool: &Pool,
        fill: &(dyn Fn(usize, &mut [f32]) + Sync),
    ) {
        let k = self.k;
        out.set(m, k, self.input_parts());
        match out.parts {
            0 => {
                let rows = util::SendPtr::new(out.rows.as_mut_ptr());
                pool.run(m.div_ceil(16), |t| {
                    for i in t * 16..((t + 1) * 16).min(m) {
                        // SAFETY: rows holds m * k values (set above) and
                        // row i belongs to this part alone.
                        fill(i, unsafe {
                            std::slice::from_raw_parts_mut(rows.get().add(i * k), k)
                        });
                    }
                });
            }
            #[cfg(target_arch = "x86_64")]
            1 => amx::stage_with::<1>(m, k, out.tiles_mut(), pool, fill),
            #[cfg(target_arch = "x86_64")]
            3 => amx::stage_with::<3>(m, k, out.tiles_mut(), pool, fill),
            p => unreachable!("no kernel packs {p} parts"),
        }
    }

    /// `epi(x @ w + b)` stored as the input of `next` (whose `k` must be
    /// this layer's `n`), so `next` skips packing it: where both layers
    /// run the same AMX kernel the finished blocks are rounded straight
    /// into `next`'s tiles (no f32 copy of the output is ever written).
    /// The numbers `next` then sees are exactly those of
    /// [`PackedLinear::forward_with`] followed by [`PackedLinear::stage`].
    ///
    /// # Panics
    /// If `x.len() != m * k`, `next.k() != self.n()`, `epi` is
    /// [`Epilogue::AddTo`] (a staged output has no residual to add to), or
    /// when called from inside a job of `pool`.
    pub fn forward_staged(
        &self,
        x: &[f32],
        m: usize,
        next: &PackedLinear,
        out: &mut Staged,
        pool: &Pool,
        epi: Epilogue,
    ) {
        let (k, n) = (self.k, self.n);
        assert_eq!(
            x.len(),
            m * k,
            "PackedLinear::forward_staged input: expected m*k = {m}*{k} = {} values, got {}",
            m * k,
            x.len()
        );
        self.check_next(next, epi, "forward_staged");
        let parts = next.input_parts();
        if m > 0 && parts > 0 && parts == self.input_parts() {
            out.set(m, n, parts);
            #[cfg(target_arch = "x86_64")]
            self.amx(Input::Rows(x), m, Output::Tiles(out.tiles_mut()), pool, epi);
            return;
        }
        if parts == 0 {
            // `next` reads f32 rows: write them in place.
            out.set(m, n, 0);
            self.forward_with(x, m, &mut out.rows[..m * n], pool, epi);
            return;
        }
        self.stage_via_rows(m, next, out, pool, |rows| {
            self.forward_with(x, m, rows, pool, epi)
        });
    }

    /// As [`PackedLinear::forward_staged`] on an input staged for this
    /// layer ([`PackedLinear::stage`], [`PackedLinear::stage_with`]): the
    /// model's MLP, whose input comes from a LayerNorm and whose hidden
    /// layer goes to the down projection, writes no f32 matrix on AMX.
    ///
    /// # Panics
    /// As [`PackedLinear::forward_staged`], and if `x` was staged for
    /// another kernel or width.
    pub fn forward_staged_from(
        &self,
        x: &Staged,
        next: &PackedLinear,
        out: &mut Staged,
        pool: &Pool,
        epi: Epilogue,
    ) {
        let (m, k, n) = (x.m, self.k, self.n);
        self.check_staged(x, "forward_staged_from");
        if x.parts == 0 {
            return self.forward_staged(&x.rows[..m * k], m, next, out, pool, epi);
        }
        self.check_next(next, epi, "forward_staged_from");
        let parts = next.input_parts();
        if m > 0 && parts == self.input_parts() {
            out.set(m, n, parts);
            #[cfg(target_arch = "x86_64")]
            self.amx(
                Input::Tiles(x.tiles()),
                m,
                Output::Tiles(out.tiles_mut()),
                pool,
                epi,
            );
            return;
        }
        self.stage_via_rows(m, next, out, pool, |rows| {
            self.forward_from_staged(x, rows, pool, epi)
        });
    }

    /// The staged forwards' route where `next` reads another layout:
    /// `write` computes this layer's `m x n` output rows into `out`'s f32
    /// scratch, then `next` stages them.
    fn stage_via_rows(
        &self,
        m: usize,
        next: &PackedLinear,
        out: &mut Staged,
        pool: &Pool,
        write: impl FnOnce(&mut [f32]),
    ) {
        let mut rows = std::mem::take(&mut out.scratch);
        rows.resize(m * self.n, 0.0);
        write(&mut rows);
        next.stage(&rows, m, out, pool);
        out.scratch = rows;
    }

    /// As [`PackedLinear::forward_with`] on an input staged for this layer
    /// ([`PackedLinear::stage`], [`PackedLinear::forward_staged`]).
    ///
    /// # Panics
    /// If `x` was staged for another kernel or width, `out.len() != m * n`,
    /// or when called from inside a job of `pool`.
    pub fn forward_from_staged(&self, x: &Staged, out: &mut [f32], pool: &Pool, epi: Epilogue) {
        let (m, k, n) = (x.m, self.k, self.n);
        self.check_staged(x, "forward_from_staged");
        assert_eq!(
            out.len(),
            m * n,
            "PackedLinear::forward_from_staged output: expected m*n = {m}*{n} = {} values, got {}",
            m * n,
            out.len()
        );
        if m == 0 {
            return;
        }
        match x.parts {
            0 => self.forward_with(&x.rows[..m * k], m, out, pool, epi),
            #[cfg(target_arch = "x86_64")]
            _ => self.amx(Input::Tiles(x.tiles()), m, Output::Rows(out), pool, epi),
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("x86 kernels are never selected on this architecture"),
        }
    }
}

/// A matmul input laid out once for the kernel that reads it
/// ([`PackedLinear::stage`], [`PackedLinear::forward_staged`],
/// [`PackedLinear::forward_from_staged`]): f32 rows for the FMA kernels,
/// bf16 AMX tiles for the AMX ones. Its buffers only grow, so a reused
/// `Staged` allocates nothing in the steady state.
///
/// ```
/// use mgdt_kernels::{Epilogue, PackedLinear, Pool, Precision, Staged};
/// let up = PackedLinear::new(&[1.0, -1.0], None, 1, 2, Precision::Bf16);
/// let down = PackedLinear::new(&[2.0, 3.0], None, 2, 1, Precision::Bf16);
/// let pool = Pool::new(1)?;
/// let mut hidden = Staged::default();
/// up.forward_staged(&[1.5], 1, &down, &mut hidden, &pool, Epilogue::Store);
/// let mut out = [0.0f32];
/// down.forward_from_staged(&hidden, &mut out, &pool, Epilogue::Store);
/// assert_eq!(out, [1.5 * 2.0 - 1.5 * 3.0]);
/// # Ok::<(), mgdt_kernels::KernelError>(())
/// ```
#[derive(Default)]
pub struct Staged {
    m: usize,
    k: usize,
    /// bf16 parts per value in `tiles`; 0: the values are f32 `rows`.
    parts: usize,
    rows: Vec<f32>,
    #[cfg(target_arch = "x86_64")]
    tiles: Option<AVec<u16>>,
    /// f32 output of a layer whose kernel cannot write tiles directly.
    scratch: Vec<f32>,
}

impl fmt::Debug for Staged {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Staged")
            .field("m", &self.m)
            .field("k", &self.k)
            .field("parts", &self.parts)
            .finish()
    }
}

impl Staged {
    /// Rows staged.
    pub fn rows(&self) -> usize {
        self.m
    }

    /// Values per row.
    pub fn width(&self) -> usize {
        self.k
    }

    fn set(&mut self, m: usize, k: usize, parts: usize) {
        (self.m, self.k, self.parts) = (m, k, parts);
        if parts == 0 {
            if self.rows.len() < m * k {
                self.rows.resize(m * k, 0.0);
            }
        } else {
            #[cfg(target_arch = "x86_64")]
            {
                let need = match parts {
                    1 => amx::tile_values::<1>(m, k),
                    _ => amx::tile_values::<3>(m, k),
                };
                if self.tiles.as_ref().is_none_or(|t| t.len() < need) {
                    self.tiles = Some(AVec::zeroed(need.next_power_of_two()));
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn tiles(&self) -> &[u16] {
        self.tiles.as_ref().map(|t| t.as_slice()).unwrap_or(&[])
    }

    #[cfg(target_arch = "x86_64")]
    fn tiles_mut(&mut self) -> &mut [u16] {
        self.tiles
            .as_mut()
            .map(|t| t.as_mut_slice())
            .unwrap_or(&mut [])
    }
}
