//! # mgdt-kernels: the hot matmuls of the MGDT forward pass
//!
//! Inside step four of the engine's data flow (emulator -> preprocessing ->
//! window -> **model** -> target-return strategy -> action -> emulator): the
//! model's 40 weight matmuls per forward pass (per layer QKV, attention out,
//! MLP up and down) are ~98% of a step's arithmetic. This crate does exactly
//! those: `out[m, n] = x[m, k] @ w[k, n] + b` with weights fixed at load.
//!
//! - [`PackedLinear`]: one linear layer, its weights laid out once at load
//!   for the kernel that runs it; [`PackedLinear::run`] is its one entry
//!   point ([`Input`] f32 rows, rows made on the fly or a [`Staged`]
//!   input; [`Output`] f32 rows or the next layer's input) and applies an
//!   [`Epilogue`] (GELU, residual add) before storing, so the model never
//!   re-reads a matmul's output.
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
//! summation order. [`Precision::Int8`] (int8 mode, W8A8: int8 weights per
//! output channel, int8 activations per row, exact i32 sums, f32 finish;
//! see [`int8`]) runs AMX-INT8, AVX-512 VNNI, AVX-VNNI, AVX2, NEON `sdot`
//! or portable scalar code, the first the CPU has; every int8 kernel gives
//! the same bits.
//!
//! ```
//! use mgdt_kernels::{Epilogue, Input, Output, PackedLinear, Pool, Precision};
//! let (k, n) = (3, 2);
//! let w = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]; // [k, n] row-major
//! let layer = PackedLinear::new(&w, Some(&[0.5, -0.5]), k, n, Precision::F32);
//! let pool = Pool::new(2)?;
//! let mut out = [0.0f32; 2];
//! layer.run(Input::Rows(&[1.0, 2.0, 3.0]), Output::Rows(&mut out), Epilogue::Store, &pool);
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
pub mod int8;
mod kind;
mod linear;
mod norm;
mod pool;
mod portable;
pub mod require_isa;
mod scratch;
#[cfg(target_arch = "x86_64")]
mod simd;
// Fast mode's attention on AMX, an x86-only path.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
mod tiles;
mod util;

pub use activation::{gelu_tanh, gelu_tanh_inplace};
pub use attention::{attention, AttentionJob, AttentionMask, HeadRows, MAX_KEY_SIZE};
pub use bf16::{bf16_bits_to_f32, f32_to_bf16_bits, round_to_bf16};
pub use cpu::{cpu_features, CpuFeatures};
pub use kind::{Epilogue, Kernel, KernelError, Precision};
pub use linear::{Input, Output, PackedLinear, Staged};
pub use norm::LayerNorm;
pub use pool::Pool;
