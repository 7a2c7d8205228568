//! The AVX2 int8 kernel: `vpmaddubsw` (u8 x s8 -> pairs summed into
//! saturating i16) + `vpmaddwd` by ones (i16 pairs -> i32) + `vpaddd`.
//!
//! Signedness: `vpmaddubsw` multiplies an unsigned byte by a signed one.
//! The activations are quantized signed (`|a| <= 127` from
//! [`super::quantize_row`]; the integer-core tests also use -128) and the
//! weights signed with `|w| <= 127` (never -128); the kernel feeds `|a|`
//! as the unsigned operand and `w * sign(a)` (`vpsignb`) as the signed
//! one, so each byte product is `a * w`.
//!
//! No saturation: each i16 lane is `|a0| w0' + |a1| w1'` with `|a| <= 128`
//! and `|w'| = |w| <= 127`, so its magnitude is at most `2 * 128 * 127 =
//! 32512 <= 32767`. (The alternative, `a + 128` as u8, reaches
//! `2 * 255 * 127 = 64770` and saturates; keeping it in range would cost
//! weights or activations one bit.) The extra `vpsignb` runs on a vector
//! ALU port next to `vpaddd`, not on the two multiply ports that bound
//! the loop. `vpmaddwd` then sums two such lanes exactly into i32, and
//! `vpaddd` accumulates: `|sum| <= K * 128 * 127 < 2^31` for `K <=
//! MAX_K`.
//!
//! Register block: 4 rows x 16 columns, 8 ymm accumulators of 8 i32 (the
//! accumulation chain is the one-cycle `vpaddd`, so eight chains hide
//! every latency), two weight vectors per group of four k, the ones
//! vector and the row's two broadcasts: 14 of the 16 registers.

// A `#[target_feature]` unsafe fn coerces to the `unsafe fn` pointer type.
#[cfg(target_arch = "x86_64")]
pub(super) const UKR: super::Ukr = ukr;
#[cfg(not(target_arch = "x86_64"))]
pub(super) const UKR: super::Ukr = super::portable::ukr;

/// See [`super::Ukr`]; `a2` holds `|a|`.
///
/// # Safety
/// AVX2 present; `a`, `a2` hold `kq * 16` bytes, `b` `kq * 64` (32-byte
/// aligned), `c` 4 rows of 16 i32 at stride 64.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn ukr(kq: usize, a: *const u8, a2: *const u8, b: *const i8, c: *mut i32, first: bool) {
    use std::arch::x86_64::*;
    let ones = _mm256_set1_epi16(1);
    let mut acc0 = [_mm256_setzero_si256(); 4];
    let mut acc1 = [_mm256_setzero_si256(); 4];
    let (mut a, mut a2, mut b) = (a, a2, b);
    for _ in 0..kq {
        let w0 = _mm256_load_si256(b as *const __m256i);
        let w1 = _mm256_load_si256(b.add(32) as *const __m256i);
        for r in 0..4 {
            let s = _mm256_set1_epi32((a.add(r * 4) as *const i32).read_unaligned());
            let u = _mm256_set1_epi32((a2.add(r * 4) as *const i32).read_unaligned());
            let p0 = _mm256_maddubs_epi16(u, _mm256_sign_epi8(w0, s));
            let p1 = _mm256_maddubs_epi16(u, _mm256_sign_epi8(w1, s));
            acc0[r] = _mm256_add_epi32(acc0[r], _mm256_madd_epi16(p0, ones));
            acc1[r] = _mm256_add_epi32(acc1[r], _mm256_madd_epi16(p1, ones));
        }
        a = a.add(16);
        a2 = a2.add(16);
        b = b.add(64);
    }
    for r in 0..4 {
        let d = c.add(r * super::UNIT_COLS) as *mut __m256i;
        if first {
            _mm256_storeu_si256(d, acc0[r]);
            _mm256_storeu_si256(d.add(1), acc1[r]);
        } else {
            _mm256_storeu_si256(d, _mm256_add_epi32(acc0[r], _mm256_loadu_si256(d)));
            _mm256_storeu_si256(
                d.add(1),
                _mm256_add_epi32(acc1[r], _mm256_loadu_si256(d.add(1))),
            );
        }
    }
}

/// [`super::quantize_row`] with AVX2: the same max, products, ties-to-even
/// rounding (`vcvtps2dq` under the default MXCSR) and clamp as the scalar
/// definition, so the same bits.
///
/// # Safety
/// AVX2 present; `q.len() == x.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn quantize_row(x: &[f32], q: &mut [i8]) -> f32 {
    use std::arch::x86_64::*;
    let len = x.len();
    let p = x.as_ptr();
    let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fff_ffff));
    let mut mv = _mm256_setzero_ps();
    let mut i = 0;
    while i + 8 <= len {
        mv = _mm256_max_ps(mv, _mm256_and_ps(_mm256_loadu_ps(p.add(i)), abs_mask));
        i += 8;
    }
    let mut lanes = [0.0f32; 8];
    _mm256_storeu_ps(lanes.as_mut_ptr(), mv);
    let mut max = lanes.iter().fold(0.0f32, |m, &v| m.max(v));
    for &v in &x[i..] {
        max = max.max(v.abs());
    }
    let (scale, inv) = super::row_scale(max);
    let vinv = _mm256_set1_ps(inv);
    let (lo, hi) = (_mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
    // packs_epi32 / packs_epi16 interleave the two 128-bit halves; this
    // permutation puts the 32 bytes back in order.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    let d = q.as_mut_ptr();
    let mut i = 0;
    while i + 32 <= len {
        let conv = |o: usize| {
            let v = _mm256_mul_ps(_mm256_loadu_ps(p.add(i + o)), vinv);
            _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(v, lo), hi))
        };
        let w01 = _mm256_packs_epi32(conv(0), conv(8));
        let w23 = _mm256_packs_epi32(conv(16), conv(24));
        let bytes = _mm256_permutevar8x32_epi32(_mm256_packs_epi16(w01, w23), order);
        _mm256_storeu_si256(d.add(i) as *mut __m256i, bytes);
        i += 32;
    }
    for (d, &v) in q[i..].iter_mut().zip(&x[i..]) {
        *d = (v * inv).round_ties_even().clamp(-127.0, 127.0) as i8;
    }
    scale
}
