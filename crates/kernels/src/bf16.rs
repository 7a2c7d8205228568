//! f32 <-> bf16 conversion, round-to-nearest-even.
//!
//! One scalar definition is used by every path (weights at load, activations
//! per call), so the AMX kernel and the f32 fallbacks multiply exactly the
//! same bf16 numbers. The hardware `vcvtneps2bf16` is not used: it flushes
//! denormal inputs to zero, which would make paths disagree on tiny values.

/// Rounds `x` to the nearest bf16 (ties to even) and returns its bits.
/// NaN stays NaN (quieted); overflow rounds to infinity as IEEE requires.
///
/// ```
/// use mgdt_kernels::{bf16_bits_to_f32, f32_to_bf16_bits};
/// assert_eq!(f32_to_bf16_bits(1.0), 0x3f80);
/// // 1 + 2^-8 is halfway between two bf16 numbers: ties go to the even one.
/// assert_eq!(bf16_bits_to_f32(f32_to_bf16_bits(1.0 + 1.0 / 256.0)), 1.0);
/// ```
#[inline]
pub fn f32_to_bf16_bits(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x0040) as u16;
    }
    // Adding 0x7fff plus the lowest kept bit rounds half to even; no
    // overflow: the largest non-NaN pattern is 0xff80_0000.
    ((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16
}

/// Widens bf16 bits to the f32 with the same value (exact).
#[inline]
pub fn bf16_bits_to_f32(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// `x` rounded to bf16 and widened back: the value the bf16 kernels use.
#[inline]
pub fn round_to_bf16(x: f32) -> f32 {
    bf16_bits_to_f32(f32_to_bf16_bits(x))
}
