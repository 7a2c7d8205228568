//! Small AVX-512 building blocks shared by the kernels and the model's
//! attention (x86_64 only).

use std::arch::x86_64::*;

/// The 16 x 16 transpose of 16 vectors: `out[c]` lane `r` is `r[r]` lane `c`.
///
/// # Safety
/// The CPU must have AVX-512F: call it from a function with
/// `#[target_feature(enable = "avx512f")]`, or in `unsafe` after checking.
#[inline]
#[target_feature(enable = "avx512f")]
pub fn transpose16(r: [__m512; 16]) -> [__m512; 16] {
    // Pairs of rows interleaved by 32 bits, then by 64 bits: `u[4g + i]`
    // holds, in 128-bit block k, column 4k + i of rows 4g..4g + 4.
    let mut u = [_mm512_setzero_ps(); 16];
    for g in 0..4 {
        let r0 = r[4 * g];
        let (r1, r2, r3) = (r[4 * g + 1], r[4 * g + 2], r[4 * g + 3]);
        let t0 = _mm512_castps_pd(_mm512_unpacklo_ps(r0, r1));
        let t1 = _mm512_castps_pd(_mm512_unpackhi_ps(r0, r1));
        let t2 = _mm512_castps_pd(_mm512_unpacklo_ps(r2, r3));
        let t3 = _mm512_castps_pd(_mm512_unpackhi_ps(r2, r3));
        u[4 * g] = _mm512_castpd_ps(_mm512_unpacklo_pd(t0, t2));
        u[4 * g + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(t0, t2));
        u[4 * g + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(t1, t3));
        u[4 * g + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(t1, t3));
    }
    // Gather block k of the four row groups: column 4k + i.
    let mut out = [_mm512_setzero_ps(); 16];
    for i in 0..4 {
        let v0 = _mm512_shuffle_f32x4::<0x88>(u[i], u[4 + i]);
        let v1 = _mm512_shuffle_f32x4::<0xDD>(u[i], u[4 + i]);
        let w0 = _mm512_shuffle_f32x4::<0x88>(u[8 + i], u[12 + i]);
        let w1 = _mm512_shuffle_f32x4::<0xDD>(u[8 + i], u[12 + i]);
        out[i] = _mm512_shuffle_f32x4::<0x88>(v0, w0);
        out[8 + i] = _mm512_shuffle_f32x4::<0xDD>(v0, w0);
        out[4 + i] = _mm512_shuffle_f32x4::<0x88>(v1, w1);
        out[12 + i] = _mm512_shuffle_f32x4::<0xDD>(v1, w1);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transpose16_transposes() {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            crate::require_isa::skip_or_fail(
                crate::require_isa::Isa::Avx512,
                "transpose16_transposes",
                "this CPU has no AVX-512F",
            );
            return;
        }
        let m: Vec<f32> = (0..256).map(|i| i as f32).collect();
        // SAFETY: AVX-512F checked above; every load reads 16 of the 256 values.
        let out = unsafe {
            let rows: [__m512; 16] =
                std::array::from_fn(|r| _mm512_loadu_ps(m.as_ptr().add(16 * r)));
            transpose16(rows)
        };
        for (c, v) in out.iter().enumerate() {
            let mut lanes = [0f32; 16];
            // SAFETY: as above.
            unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), *v) };
            for (r, &x) in lanes.iter().enumerate() {
                assert_eq!(x, m[16 * r + c], "column {c}, row {r}");
            }
        }
    }
}
