//! The tanh-approximated GELU and the epilogues the kernels apply to
//! `x @ w + b` before it is stored, so the model never re-reads an output.
//!
//! `0.5 x (1 + tanh(u))` is evaluated as the equal `x sigmoid(2u)`, i.e.
//! `x w / (1 + e)` with `e = exp(-2|u|)` (from a range-reduced degree-7
//! polynomial) and `w = e` for `u < 0`, `1` otherwise: one exponential and
//! one division, no cancellation near 0 and none for large `|x|`. Its
//! absolute error is below 1e-6 (tested against f64). There is one scalar
//! definition ([`gelu_tanh`]) and, on x86-64, an AVX-512 version that
//! performs the same IEEE operations in the same order, multiply-adds fused
//! in both, so every kernel's GELU gives bit-identical numbers (tested).
//! Fused multiply-adds halve the GELU's instruction count: it is the
//! largest elementwise cost of a large-batch step (a quarter of a billion
//! values per 32 windows).

use std::sync::atomic::{AtomicUsize, Ordering};

use crate::kind::Epilogue;
use crate::pool::Pool;
use crate::util::SendPtr;

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
/// `sqrt(2/pi) * 0.044715`: `u = x (sqrt(2/pi) + this x^2)`.
const SQRT_2_OVER_PI_C: f32 = 0.035_677_407;
const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// Adding and subtracting 1.5 * 2^23 rounds to the nearest integer (ties to
/// even) without a libm call, for |x| < 2^22.
const MAGIC: f32 = 12_582_912.0;
/// Below this `exp` is ~0 in f32 and `2^k` would leave the normal range.
const EXP_MIN: f32 = -87.0;
const P2: f32 = 0.5;
const P3: f32 = 1.0 / 6.0;
const P4: f32 = 1.0 / 24.0;
const P5: f32 = 1.0 / 120.0;
const P6: f32 = 1.0 / 720.0;
const P7: f32 = 1.0 / 5040.0;

/// `exp(z)` for `z <= 0`, accurate to a few ulp, vectorisable; `z` below
/// -87 gives exactly 0 (so masked attention logits weigh nothing, as with
/// libm's `exp`). Shared by the GELU here and the attention's softmax.
#[inline(always)]
pub fn exp_nonpositive(z: f32) -> f32 {
    let tiny = z < EXP_MIN;
    let z = z.max(EXP_MIN);
    // Adding MAGIC leaves the integer k in the low mantissa bits, so it is
    // read from the bits: an `as i32` cast saturates, which the compiler
    // cannot vectorise.
    let kf = z * LOG2E + MAGIC;
    let ki = kf.to_bits() as i32 - MAGIC.to_bits() as i32;
    let k = kf - MAGIC;
    let r = (z - k * LN2_HI) - k * LN2_LO;
    // exp(r) on |r| <= ln2/2: Taylor to degree 7 (relative error < 2e-9).
    let p = 1.0 + r * (1.0 + r * (P2 + r * (P3 + r * (P4 + r * (P5 + r * (P6 + r * P7))))));
    let scale = f32::from_bits(((ki + 127) as u32) << 23);
    if tiny {
        0.0
    } else {
        p * scale
    }
}

/// The tanh-approximated GELU `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`
/// (absolute error < 1e-6 against the f64 formula; relative to |x| for
/// |x| > 1).
///
/// ```
/// use mgdt_kernels::gelu_tanh;
/// assert_eq!(gelu_tanh(0.0), 0.0);
/// assert!((gelu_tanh(1.0) - 0.841_192).abs() < 1e-6);
/// assert!(gelu_tanh(-10.0).abs() < 1e-6);
/// ```
#[inline]
pub fn gelu_tanh(x: f32) -> f32 {
    // `mul_add` is one instruction only where the CPU has FMA and the code
    // is compiled for it; elsewhere it is libm's (correctly rounded, so the
    // same bits, slower).
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: FMA checked just above.
        return unsafe { gelu_tanh_fma(x) };
    }
    gelu_tanh_fused(x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
unsafe fn gelu_tanh_fma(x: f32) -> f32 {
    gelu_tanh_fused(x)
}

/// [`gelu_tanh`]'s operations; `x86::gelu16` performs the same ones.
#[inline(always)]
fn gelu_tanh_fused(x: f32) -> f32 {
    let u = x * (x * x).mul_add(SQRT_2_OVER_PI_C, SQRT_2_OVER_PI);
    // max(NaN, -87) is -87, as _mm512_max_ps(NaN, -87).
    let z = (-2.0 * u.abs()).max(EXP_MIN);
    let kf = z.mul_add(LOG2E, MAGIC);
    let ki = kf.to_bits() as i32 - MAGIC.to_bits() as i32;
    let k = kf - MAGIC;
    let r = (-k).mul_add(LN2_LO, (-k).mul_add(LN2_HI, z));
    let p = r.mul_add(P7, P6);
    let p = r.mul_add(p, P5);
    let p = r.mul_add(p, P4);
    let p = r.mul_add(p, P3);
    let p = r.mul_add(p, P2);
    let p = r.mul_add(p, 1.0);
    let p = r.mul_add(p, 1.0);
    // k is an integer in [-126, 0]: 2^k is a normal float.
    let e = p * f32::from_bits(((ki + 127) as u32) << 23);
    let w = if u < 0.0 { e } else { 1.0 };
    x * w / (1.0 + e)
}

/// Elements per part of [`gelu_tanh_inplace`]: big enough that handing out
/// a part costs little next to it, small enough to share 1-2 MB among 2.
const GELU_PART: usize = 1 << 14;

/// [`gelu_tanh`] over a slice in place, on the pool (fixed-size parts taken
/// by whichever thread is free, like the kernels' work units). The result is
/// the same for every thread count and CPU path: each element is one
/// [`gelu_tanh`].
///
/// # Panics
/// When called from inside a job of `pool`.
///
/// ```
/// use mgdt_kernels::{gelu_tanh, gelu_tanh_inplace, Pool};
/// let pool = Pool::new(2)?;
/// let mut v = vec![-1.0f32, 0.5, 3.0];
/// gelu_tanh_inplace(&mut v, &pool);
/// assert_eq!(v, [gelu_tanh(-1.0), gelu_tanh(0.5), gelu_tanh(3.0)]);
/// # Ok::<(), mgdt_kernels::KernelError>(())
/// ```
pub fn gelu_tanh_inplace(v: &mut [f32], pool: &Pool) {
    let len = v.len();
    if len == 0 {
        return;
    }
    let parts = len.div_ceil(GELU_PART);
    let vp = SendPtr::new(v.as_mut_ptr());
    let next = AtomicUsize::new(0);
    pool.run_job(&|| loop {
        let part = next.fetch_add(1, Ordering::Relaxed);
        if part >= parts {
            break;
        }
        let lo = part * GELU_PART;
        let hi = (lo + GELU_PART).min(len);
        // SAFETY: parts are disjoint ranges of `v`, each taken by one thread.
        let s = unsafe { std::slice::from_raw_parts_mut(vp.get().add(lo), hi - lo) };
        gelu_slice(s);
    });
}

/// [`gelu_tanh`] over `s` in place, vectorised where the CPU allows.
fn gelu_slice(s: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::cpu_features().avx512f {
        // SAFETY: AVX-512F checked just above.
        unsafe { x86::gelu_slice(s) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::cpu_features().avx2_fma {
        // SAFETY: AVX2 and FMA checked just above.
        unsafe { x86::avx2::gelu_slice(s) };
        return;
    }
    s.iter_mut().for_each(|x| *x = gelu_tanh(*x));
}

/// Writes the epilogue of one row segment: `acc` holds `x @ w` (no bias),
/// `bias` the matching bias values; `dst` receives `acc + bias` (Store),
/// `gelu(acc + bias)` (Gelu) or `dst + (acc + bias)` (AddTo).
pub(crate) fn epilogue_row(dst: &mut [f32], acc: &[f32], bias: &[f32], epi: Epilogue) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::cpu_features().avx512f {
        // SAFETY: AVX-512F checked just above.
        unsafe { x86::epilogue_row(dst, acc, bias, epi) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::cpu_features().avx2_fma {
        // SAFETY: AVX2 and FMA checked just above.
        unsafe { x86::avx2::epilogue_row(dst, acc, bias, epi) };
        return;
    }
    epilogue_row_scalar(dst, acc, bias, epi);
}

fn epilogue_row_scalar(dst: &mut [f32], acc: &[f32], bias: &[f32], epi: Epilogue) {
    let it = dst.iter_mut().zip(acc).zip(bias);
    match epi {
        Epilogue::Store => it.for_each(|((d, &a), &b)| *d = a + b),
        Epilogue::Gelu => it.for_each(|((d, &a), &b)| *d = gelu_tanh(a + b)),
        Epilogue::AddTo => it.for_each(|((d, &a), &b)| *d += a + b),
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    use super::*;
    use std::arch::x86_64::*;

    /// [`gelu_tanh`] on 16 lanes: the same operations in the same order, so
    /// the same bits.
    ///
    /// # Safety
    /// AVX-512F present.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn gelu16(x: __m512) -> __m512 {
        let set = _mm512_set1_ps;
        let t = _mm512_fmadd_ps(
            _mm512_mul_ps(x, x),
            set(SQRT_2_OVER_PI_C),
            set(SQRT_2_OVER_PI),
        );
        let u = _mm512_mul_ps(x, t);
        let uabs = _mm512_castsi512_ps(_mm512_andnot_si512(
            _mm512_set1_epi32(i32::MIN),
            _mm512_castps_si512(u),
        ));
        // max(NaN, -87) is -87 here as in f32::max.
        let z = _mm512_max_ps(_mm512_mul_ps(set(-2.0), uabs), set(EXP_MIN));
        let kf = _mm512_fmadd_ps(z, set(LOG2E), set(MAGIC));
        let ki = _mm512_sub_epi32(
            _mm512_castps_si512(kf),
            _mm512_set1_epi32(MAGIC.to_bits() as i32),
        );
        let k = _mm512_sub_ps(kf, set(MAGIC));
        let r = _mm512_fnmadd_ps(k, set(LN2_LO), _mm512_fnmadd_ps(k, set(LN2_HI), z));
        let h = |c: f32, acc: __m512| _mm512_fmadd_ps(r, acc, set(c));
        let p = _mm512_fmadd_ps(r, set(P7), set(P6));
        let p = h(P5, p);
        let p = h(P4, p);
        let p = h(P3, p);
        let p = h(P2, p);
        let p = h(1.0, p);
        let p = h(1.0, p);
        let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(
            ki,
            _mm512_set1_epi32(127),
        )));
        let one = set(1.0);
        let e = _mm512_mul_ps(p, scale);
        // NaN < 0 is false, as in the scalar comparison.
        let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(u, _mm512_setzero_ps());
        let w = _mm512_mask_blend_ps(neg, one, e);
        _mm512_div_ps(_mm512_mul_ps(x, w), _mm512_add_ps(one, e))
    }

    /// [`super::gelu_slice`] with 16 lanes at a time (masked tail).
    ///
    /// # Safety
    /// AVX-512F present.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn gelu_slice(s: &mut [f32]) {
        let p = s.as_mut_ptr();
        let mut i = 0;
        while i < s.len() {
            let m = tail_mask(s.len() - i);
            let v = _mm512_maskz_loadu_ps(m, p.add(i));
            _mm512_mask_storeu_ps(p.add(i), m, gelu16(v));
            i += 16;
        }
    }

    /// Mask of the first `min(left, 16)` lanes.
    #[inline(always)]
    pub(crate) fn tail_mask(left: usize) -> u16 {
        if left >= 16 {
            0xffff
        } else {
            (1u16 << left) - 1
        }
    }

    /// [`super::epilogue_row`] 16 lanes at a time.
    ///
    /// # Safety
    /// AVX-512F present.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn epilogue_row(dst: &mut [f32], acc: &[f32], bias: &[f32], epi: Epilogue) {
        let len = dst.len().min(acc.len()).min(bias.len());
        let (d, a, b) = (dst.as_mut_ptr(), acc.as_ptr(), bias.as_ptr());
        let mut i = 0;
        while i < len {
            let m = tail_mask(len - i);
            let s = _mm512_add_ps(
                _mm512_maskz_loadu_ps(m, a.add(i)),
                _mm512_maskz_loadu_ps(m, b.add(i)),
            );
            let v = apply(epi, s, d.add(i), m);
            _mm512_mask_storeu_ps(d.add(i), m, v);
            i += 16;
        }
    }

    /// The AVX2 + FMA versions (CPUs without AVX-512): the same operations
    /// in the same order on 8 lanes, so the same bits again.
    pub(crate) mod avx2 {
        use super::super::*;
        use std::arch::x86_64::*;

        /// [`gelu_tanh`] on 8 lanes.
        ///
        /// # Safety
        /// AVX2 and FMA present.
        #[target_feature(enable = "avx2,fma")]
        #[inline]
        pub(crate) unsafe fn gelu8(x: __m256) -> __m256 {
            let set = _mm256_set1_ps;
            let t = _mm256_fmadd_ps(
                _mm256_mul_ps(x, x),
                set(SQRT_2_OVER_PI_C),
                set(SQRT_2_OVER_PI),
            );
            let u = _mm256_mul_ps(x, t);
            let uabs = _mm256_andnot_ps(set(-0.0), u);
            // max(NaN, -87) is -87 here (maxps returns the second operand
            // when one is NaN) as in f32::max.
            let z = _mm256_max_ps(_mm256_mul_ps(set(-2.0), uabs), set(EXP_MIN));
            let kf = _mm256_fmadd_ps(z, set(LOG2E), set(MAGIC));
            let ki = _mm256_sub_epi32(
                _mm256_castps_si256(kf),
                _mm256_set1_epi32(MAGIC.to_bits() as i32),
            );
            let k = _mm256_sub_ps(kf, set(MAGIC));
            let r = _mm256_fnmadd_ps(k, set(LN2_LO), _mm256_fnmadd_ps(k, set(LN2_HI), z));
            let h = |c: f32, acc: __m256| _mm256_fmadd_ps(r, acc, set(c));
            let p = _mm256_fmadd_ps(r, set(P7), set(P6));
            let p = h(P5, p);
            let p = h(P4, p);
            let p = h(P3, p);
            let p = h(P2, p);
            let p = h(1.0, p);
            let p = h(1.0, p);
            let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
                ki,
                _mm256_set1_epi32(127),
            )));
            let one = set(1.0);
            let e = _mm256_mul_ps(p, scale);
            // NaN < 0 is false, as in the scalar comparison.
            let neg = _mm256_cmp_ps::<_CMP_LT_OQ>(u, _mm256_setzero_ps());
            let w = _mm256_blendv_ps(one, e, neg);
            _mm256_div_ps(_mm256_mul_ps(x, w), _mm256_add_ps(one, e))
        }

        /// [`super::super::gelu_slice`] 8 lanes at a time (scalar tail: the
        /// same bits).
        ///
        /// # Safety
        /// AVX2 and FMA present.
        #[target_feature(enable = "avx2,fma")]
        pub(crate) unsafe fn gelu_slice(s: &mut [f32]) {
            let mut chunks = s.chunks_exact_mut(8);
            for c in &mut chunks {
                let p = c.as_mut_ptr();
                _mm256_storeu_ps(p, gelu8(_mm256_loadu_ps(p)));
            }
            for x in chunks.into_remainder() {
                *x = gelu_tanh_fused(*x);
            }
        }

        /// [`super::super::epilogue_row`] 8 lanes at a time.
        ///
        /// # Safety
        /// AVX2 and FMA present.
        #[target_feature(enable = "avx2,fma")]
        pub(crate) unsafe fn epilogue_row(
            dst: &mut [f32],
            acc: &[f32],
            bias: &[f32],
            epi: Epilogue,
        ) {
            let len = dst.len().min(acc.len()).min(bias.len());
            let (d, a, b) = (dst.as_mut_ptr(), acc.as_ptr(), bias.as_ptr());
            let mut i = 0;
            while i + 8 <= len {
                let s = _mm256_add_ps(_mm256_loadu_ps(a.add(i)), _mm256_loadu_ps(b.add(i)));
                _mm256_storeu_ps(d.add(i), apply(epi, s, d.add(i)));
                i += 8;
            }
            epilogue_row_fma(&mut dst[i..len], &acc[i..len], &bias[i..len], epi);
        }

        /// The value to store for the finished sum `s` (bias included) whose
        /// destination is `d`.
        ///
        /// # Safety
        /// AVX2 and FMA present; `d` holds 8 floats (read for AddTo).
        #[target_feature(enable = "avx2,fma")]
        #[inline]
        pub(crate) unsafe fn apply(epi: Epilogue, s: __m256, d: *const f32) -> __m256 {
            match epi {
                Epilogue::Store => s,
                Epilogue::Gelu => gelu8(s),
                Epilogue::AddTo => _mm256_add_ps(_mm256_loadu_ps(d), s),
            }
        }

        /// The scalar epilogue with [`gelu_tanh_fused`] inlined (FMA).
        #[target_feature(enable = "avx2,fma")]
        fn epilogue_row_fma(dst: &mut [f32], acc: &[f32], bias: &[f32], epi: Epilogue) {
            let it = dst.iter_mut().zip(acc).zip(bias);
            match epi {
                Epilogue::Store => it.for_each(|((d, &a), &b)| *d = a + b),
                Epilogue::Gelu => it.for_each(|((d, &a), &b)| *d = gelu_tanh_fused(a + b)),
                Epilogue::AddTo => it.for_each(|((d, &a), &b)| *d += a + b),
            }
        }
    }

    /// The value to store for the finished sum `s` (bias included) whose
    /// destination is `d` (lanes `m`).
    ///
    /// # Safety
    /// AVX-512F present; `d` readable where `m` is set (AddTo).
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn apply(epi: Epilogue, s: __m512, d: *const f32, m: u16) -> __m512 {
        match epi {
            Epilogue::Store => s,
            Epilogue::Gelu => gelu16(s),
            Epilogue::AddTo => _mm512_add_ps(_mm512_maskz_loadu_ps(m, d), s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_and_exactly_zero_far_below() {
        let mut z = -87.0f32;
        while z <= 0.0 {
            let (got, want) = (exp_nonpositive(z) as f64, (z as f64).exp());
            assert!(
                (got - want).abs() <= 1e-6 * want,
                "exp({z}) = {got}, want {want}"
            );
            z += 0.0137;
        }
        for z in [-87.01f32, -100.0, -1e30, f32::NEG_INFINITY] {
            assert_eq!(exp_nonpositive(z), 0.0, "exp({z})");
        }
    }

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

    /// The vector path must give exactly the scalar bits, specials included.
    #[test]
    fn vector_and_scalar_agree_bitwise() {
        let mut v: Vec<f32> = (0..200_001)
            .map(|i| (i as f32 - 100_000.0) * 3e-4)
            .collect();
        v.extend([
            0.0,
            -0.0,
            1e-30,
            -1e-30,
            1e-40,
            -1e-40,
            f32::MIN_POSITIVE,
            100.0,
            -100.0,
            1e4,
            -1e4,
            3e13,
            -3e13,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MAX,
            f32::MIN,
        ]);
        let want: Vec<f32> = v.iter().map(|&x| gelu_tanh(x)).collect();
        let mut got = v.clone();
        gelu_slice(&mut got);
        for ((x, g), w) in v.iter().zip(&got).zip(&want) {
            assert!(
                g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                "gelu({x:e}): vector {g:e} vs scalar {w:e}"
            );
        }
    }

    /// The AVX2 build too, wherever the CPU has it (also on AVX-512 CPUs,
    /// whose dispatch never picks it).
    #[test]
    fn avx2_and_scalar_agree_bitwise() {
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::cpu_features().avx2_fma {
            let mut v: Vec<f32> = (0..100_003).map(|i| (i as f32 - 50_000.0) * 7e-4).collect();
            v.extend([
                0.0,
                -0.0,
                1e-40,
                -1e-40,
                1e4,
                -1e4,
                3e13,
                -3e13,
                f32::MAX,
                f32::MIN,
            ]);
            v.extend([f32::INFINITY, f32::NEG_INFINITY, f32::NAN]);
            let want: Vec<f32> = v.iter().map(|&x| gelu_tanh(x)).collect();
            let mut got = v.clone();
            // SAFETY: AVX2 and FMA checked above.
            unsafe { x86::avx2::gelu_slice(&mut got) };
            for ((x, g), w) in v.iter().zip(&got).zip(&want) {
                assert!(
                    g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                    "gelu({x:e}): avx2 {g:e} vs scalar {w:e}"
                );
            }
            let n = 29;
            let acc: Vec<f32> = (0..n).map(|i| (i as f32 - 14.0) * 0.41).collect();
            let bias: Vec<f32> = (0..n).map(|i| (i as f32) * 0.013 - 0.2).collect();
            for epi in [Epilogue::Store, Epilogue::Gelu, Epilogue::AddTo] {
                let mut a: Vec<f32> = (0..n).map(|i| 1e3 + i as f32).collect();
                let mut b = a.clone();
                // SAFETY: as above.
                unsafe { x86::avx2::epilogue_row(&mut a, &acc, &bias, epi) };
                epilogue_row_scalar(&mut b, &acc, &bias, epi);
                assert_eq!(a, b, "{epi:?}");
            }
            return;
        }
        let isa = crate::require_isa::Isa::Avx2;
        crate::require_isa::skip_or_fail(isa, "avx2 GELU", "the CPU has no AVX2 + FMA");
    }

    #[test]
    fn pooled_and_serial_agree() {
        let v: Vec<f32> = (0..100_003).map(|i| (i as f32 - 50_000.0) * 1e-4).collect();
        let want: Vec<f32> = v.iter().map(|&x| gelu_tanh(x)).collect();
        for threads in 1..=3 {
            let pool = Pool::new(threads).unwrap();
            let mut a = v.clone();
            gelu_tanh_inplace(&mut a, &pool);
            assert_eq!(a, want, "{threads} threads");
        }
    }

    #[test]
    fn epilogue_rows_follow_their_definitions() {
        let n = 37;
        let acc: Vec<f32> = (0..n).map(|i| (i as f32 - 18.0) * 0.37).collect();
        let bias: Vec<f32> = (0..n).map(|i| (i as f32) * 0.011 - 0.2).collect();
        let resid: Vec<f32> = (0..n).map(|i| 1e3 + i as f32 * 1e-3).collect();
        for epi in [Epilogue::Store, Epilogue::Gelu, Epilogue::AddTo] {
            let want: Vec<f32> = (0..n)
                .map(|i| {
                    let s = acc[i] + bias[i];
                    match epi {
                        Epilogue::Store => s,
                        Epilogue::Gelu => gelu_tanh(s),
                        Epilogue::AddTo => resid[i] + s,
                    }
                })
                .collect();
            let mut a = resid.clone();
            epilogue_row(&mut a, &acc, &bias, epi);
            let mut b = resid.clone();
            epilogue_row_scalar(&mut b, &acc, &bias, epi);
            assert_eq!(a, want, "{epi:?} dispatched");
            assert_eq!(b, want, "{epi:?} scalar");
        }
    }
}
