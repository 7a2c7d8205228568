//! The tanh-approximated GELU over plain slices, for the packed backend.
//!
//! candle computes `tanh` one element at a time through libm, which costs
//! more than the MLP's matmuls in the fast mode. This version evaluates
//! `tanh(u) = sign(u) (1 - e) / (1 + e)` with `e = exp(-2|u|)` from a
//! range-reduced polynomial that the compiler vectorises; its absolute error
//! is below 1e-6 (tested against f64), far inside the engine's 1e-4 parity
//! bound, which the parity tests check end to end.

const SQRT_2_OVER_PI: f32 = 0.797_884_6;

/// `exp(z)` for `z <= 0`, accurate to a few ulp; `z` below -87 gives ~0.
#[inline(always)]
fn exp_nonpositive(z: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Round to nearest without a libm call (valid for |x| < 2^22).
    const MAGIC: f32 = 12_582_912.0;
    let z = z.max(-87.0);
    let k = (z * LOG2E + MAGIC) - MAGIC;
    let r = (z - k * LN2_HI) - k * LN2_LO;
    // exp(r) on |r| <= ln2/2: Taylor to degree 7 (relative error < 2e-9).
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    let scale = f32::from_bits(((k as i32 + 127) as u32) << 23);
    p * scale
}

/// `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))` for one value.
#[inline(always)]
pub fn gelu_tanh(x: f32) -> f32 {
    let u = SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x);
    let e = exp_nonpositive(-2.0 * u.abs());
    let t = ((1.0 - e) / (1.0 + e)).copysign(u);
    0.5 * x * (1.0 + t)
}

/// Applies [`gelu_tanh`] in place, split over `threads` scoped threads.
pub fn gelu_tanh_inplace(v: &mut [f32], threads: usize) {
    let threads = threads.max(1);
    if threads == 1 || v.len() < 1 << 15 {
        v.iter_mut().for_each(|x| *x = gelu_tanh(*x));
        return;
    }
    let chunk = v.len().div_ceil(threads);
    std::thread::scope(|s| {
        for part in v.chunks_mut(chunk) {
            s.spawn(move || part.iter_mut().for_each(|x| *x = gelu_tanh(*x)));
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gelu_f64(x: f64) -> f64 {
        let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
        0.5 * x * (1.0 + u.tanh())
    }

    #[test]
    fn matches_the_f64_formula() {
        let mut worst = 0f64;
        let mut x = -30.0f32;
        while x <= 30.0 {
            let err = (f64::from(gelu_tanh(x)) - gelu_f64(f64::from(x))).abs();
            // Absolute error, relative to the output's scale for large |x|.
            worst = worst.max(err / f64::from(x.abs()).max(1.0));
            x += 0.000_37;
        }
        assert!(worst < 1e-6, "worst scaled error {worst}");
        for x in [0.0f32, -0.0, 1e-30, -1e-30, 100.0, -100.0, 1e4, -1e4] {
            let (got, want) = (gelu_tanh(x), gelu_f64(f64::from(x)));
            assert!(
                (f64::from(got) - want).abs() <= 1e-6 * want.abs().max(1.0),
                "{x}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn threaded_and_serial_agree() {
        let v: Vec<f32> = (0..100_000).map(|i| (i as f32 - 50_000.0) * 1e-4).collect();
        let (mut a, mut b) = (v.clone(), v);
        gelu_tanh_inplace(&mut a, 1);
        gelu_tanh_inplace(&mut b, 3);
        assert_eq!(a, b);
    }
}
