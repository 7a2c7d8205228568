//! The vocabulary of the crate: number formats, kernels, epilogues, errors.

use std::fmt;

/// The number format of a layer's weights and products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    /// f32 weights, activations and accumulation: exact mode.
    F32,
    /// bf16 weights and activations (rounded to nearest even), f32
    /// accumulation: fast mode.
    Bf16,
    /// int8 weights (symmetric, one scale per output channel, quantized
    /// once at load) times int8 activations (symmetric, one scale per row,
    /// quantized on every call), summed exactly in i32 and finished in
    /// f32: int8 mode (W8A8).
    Int8,
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
            Precision::Int8 => "int8",
        })
    }
}

/// One concrete kernel. [`crate::PackedLinear::new`] picks the best the CPU has;
/// [`crate::PackedLinear::with_kernel`] forces one (tests, benchmarks).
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
    /// int8 on AMX-INT8 `tdpbssd` tiles (s8 x s8).
    Int8Amx,
    /// int8 on AVX-512 VNNI `vpdpbusd` zmm (u8 `a + 128` x s8).
    Int8Avx512Vnni,
    /// int8 on AVX-VNNI `vpdpbusd` ymm (u8 `a + 128` x s8).
    Int8AvxVnni,
    /// int8 on AVX2 `vpmaddubsw` + `vpmaddwd` (u8 `|a|` x s8 `w * sign a`).
    Int8Avx2,
    /// int8 on NEON `sdot` (aarch64 with the dotprod extension).
    Int8Neon,
    /// int8 in scalar i32 arithmetic (every target).
    Int8Portable,
}

impl Kernel {
    /// Every kernel, in order of preference within each precision.
    pub const ALL: [Kernel; 14] = [
        Kernel::F32AmxSplit,
        Kernel::F32Avx512,
        Kernel::F32Avx2,
        Kernel::F32Portable,
        Kernel::Bf16Amx,
        Kernel::Bf16Avx512,
        Kernel::Bf16Avx2,
        Kernel::Bf16Portable,
        Kernel::Int8Amx,
        Kernel::Int8Avx512Vnni,
        Kernel::Int8AvxVnni,
        Kernel::Int8Avx2,
        Kernel::Int8Neon,
        Kernel::Int8Portable,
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
            Kernel::Int8Amx
            | Kernel::Int8Avx512Vnni
            | Kernel::Int8AvxVnni
            | Kernel::Int8Avx2
            | Kernel::Int8Neon
            | Kernel::Int8Portable => Precision::Int8,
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
            Kernel::Int8Amx => "int8-amx",
            Kernel::Int8Avx512Vnni => "int8-avx512vnni",
            Kernel::Int8AvxVnni => "int8-avxvnni",
            Kernel::Int8Avx2 => "int8-avx2",
            Kernel::Int8Neon => "int8-neon",
            Kernel::Int8Portable => "int8-portable",
        }
    }
}

impl fmt::Display for Kernel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What happens to `x @ w + b` before it is stored
/// ([`crate::PackedLinear::run`]). The sum `x @ w + b` is always formed
/// first, exactly as [`Epilogue::Store`] stores it; the epilogue is then
/// applied to that f32 value, so every kernel gives the numbers of
/// `Store` followed by the same element-wise operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Epilogue {
    /// `out = x @ w + b`.
    Store,
    /// `out = gelu_tanh(x @ w + b)` ([`crate::gelu_tanh`]).
    Gelu,
    /// `out = out + (x @ w + b)`: `out` holds the residual stream on entry
    /// (the reference's `h + f(h)`).
    AddTo,
}

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum KernelError {
    /// [`crate::PackedLinear::with_kernel`] asked for a kernel this CPU cannot run.
    #[error("kernel {kernel} is not available on this machine: {reason}")]
    Unsupported {
        /// The kernel asked for.
        kernel: Kernel,
        /// Why it cannot run.
        reason: &'static str,
    },
    /// [`crate::Pool::new`] was asked for zero threads.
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
