//! # mgdt-packed: the Multi-Game Decision Transformer on the packed kernels
//!
//! The engine's fast path of step four (emulator -> preprocessing -> window
//! -> **model** -> target-return strategy -> action): [`PackedModel`] holds
//! the weights laid out once for the `mgdt-kernels` matmuls and runs the
//! full forward pass and the agent step's two policy passes
//! ([`PackedModel::first_pass`] with its [`PrefixCache`],
//! [`PackedModel::second_pass`], the fused
//! [`PackedModel::second_pass_and_next_first`], [`PackedModel::recycle`]) on
//! plain buffers in a reused workspace.
//!
//! Why a crate of its own: the reference model in `mgdt` stays candle alone
//! and reads like the spec, and everything tied to the kernels' layouts
//! (packing, staging, the workspace, the fused passes) sits here, on the
//! reference's [`mgdt::Config`], [`mgdt::Weights`] and
//! [`mgdt::TokenLayout`]. The parity tests hold both to the NumPy reference;
//! `tests/policy_bits.rs` pins the policy outputs bit for bit.
//!
//! [`Precision::F32`] is exact (within 1e-4 of the reference),
//! [`Precision::Bf16`] the fast mode (bf16 weights and activations, f32
//! accumulation; on AMX the policy passes' attention multiplies in bf16 too),
//! [`Precision::Int8`] the int8 mode (the blocks' matmuls W8A8: int8
//! weights per output channel, int8 activations per row, exact i32 sums;
//! the patch embedding, the heads, LayerNorm, softmax, attention and the
//! residual stream stay f32).

mod cache;
mod embed;
mod model;
mod policy;
mod segments;
mod workspace;

pub use cache::{FirstPass, PrefixCache};
pub use mgdt_kernels::{Kernel, Precision};
pub use model::PackedModel;
