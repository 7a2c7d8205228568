//! Which implementation runs the model's weight matmuls.

pub use mgdt_kernels::Precision;

/// How the weight matmuls of the model run: the choice an engine makes
/// between the candle reference ([`crate::MultiGameDecisionTransformer`])
/// and the packed engine (crate `mgdt-packed`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulBackend {
    /// candle's own matmul on the weights as stored (the plain reference path).
    Candle,
    /// The weights packed once at load for the `mgdt-kernels` kernels:
    /// `F32` is exact (AMX on operands split into three bf16 parts where
    /// the CPU has AMX, else AVX-512, else AVX2 + FMA, else a portable
    /// kernel), `Bf16` is the fast mode (bf16 weights and activations, f32
    /// accumulation; AMX where the CPU has it). On AMX the agent step's
    /// attention (the policy passes) multiplies in bf16 too: queries,
    /// keys, softmax weights and values rounded, the softmax in f32;
    /// without AMX it stays f32.
    Packed {
        /// Arithmetic of the matmuls.
        precision: Precision,
        /// Worker threads (0: one per available core).
        threads: usize,
    },
}

impl MatmulBackend {
    /// The exact packed backend on every core.
    pub fn exact() -> Self {
        MatmulBackend::Packed {
            precision: Precision::F32,
            threads: 0,
        }
    }
}
