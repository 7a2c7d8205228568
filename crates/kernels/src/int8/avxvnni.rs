//! The AVX-VNNI int8 kernel: `vpdpbusd` on ymm (VEX encoding: Alder Lake
//! and later, Zen 5), u8 x s8 products summed four at a time straight
//! into i32, without the i16 saturation of `vpmaddubsw`.
//!
//! Signedness: the activations go in as `a + 128` (u8, the packed second
//! copy), the weights as s8; the raw sum `sum (a + 128) w` exceeds `sum a
//! w` by `128 * sum_k w[k, j]`, which the layer subtracts per column
//! (`correction`). `|raw| <= K * 255 * 127 < 2^31` for `K <= MAX_K`.
//!
//! Block: 4 rows x 16 columns, two accumulator sets (even and odd groups
//! of four k): 16 independent `vpdpbusd` chains against its 5-cycle
//! latency.

// A `#[target_feature]` unsafe fn coerces to the `unsafe fn` pointer type.
#[cfg(target_arch = "x86_64")]
pub(super) const UKR: super::Ukr = ukr;
#[cfg(not(target_arch = "x86_64"))]
pub(super) const UKR: super::Ukr = super::portable::ukr;

/// See [`super::Ukr`]; `a2` holds `a + 128`, `kq` is even (K is padded to
/// a multiple of 64).
///
/// # Safety
/// AVX2 and AVX-VNNI present; `a2` holds `kq * 16` bytes, `b` `kq * 64`
/// (32-byte aligned), `c` 4 rows of 16 i32 at stride 64.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,avxvnni")]
unsafe fn ukr(kq: usize, _a: *const u8, a2: *const u8, b: *const i8, c: *mut i32, first: bool) {
    use std::arch::x86_64::*;
    let z = _mm256_setzero_si256();
    let mut acc = [[z; 4]; 4];
    let (mut a2, mut b) = (a2, b);
    for _ in 0..kq / 2 {
        for (h, set) in [0usize, 2].into_iter().enumerate() {
            let w0 = _mm256_load_si256(b.add(h * 64) as *const __m256i);
            let w1 = _mm256_load_si256(b.add(h * 64 + 32) as *const __m256i);
            for (r, accr) in acc.iter_mut().enumerate() {
                let u = _mm256_set1_epi32((a2.add(h * 16 + r * 4) as *const i32).read_unaligned());
                accr[set] = _mm256_dpbusd_avx_epi32(accr[set], u, w0);
                accr[set + 1] = _mm256_dpbusd_avx_epi32(accr[set + 1], u, w1);
            }
        }
        a2 = a2.add(32);
        b = b.add(128);
    }
    for (r, acc) in acc.iter().enumerate() {
        let d = c.add(r * super::UNIT_COLS) as *mut __m256i;
        let mut s0 = _mm256_add_epi32(acc[0], acc[2]);
        let mut s1 = _mm256_add_epi32(acc[1], acc[3]);
        if !first {
            s0 = _mm256_add_epi32(s0, _mm256_loadu_si256(d));
            s1 = _mm256_add_epi32(s1, _mm256_loadu_si256(d.add(1)));
        }
        _mm256_storeu_si256(d, s0);
        _mm256_storeu_si256(d.add(1), s1);
    }
}
