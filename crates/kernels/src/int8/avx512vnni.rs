//! The AVX-512 VNNI int8 kernel: `vpdpbusd` on zmm (Ice Lake, Sapphire
//! Rapids, Zen 4 and later): 64 u8 x s8 products into 16 i32 per
//! instruction, no intermediate saturation.
//!
//! Signedness as in the AVX-VNNI kernel ([`super::avxvnni`]): `a + 128`
//! as u8 times s8 weights, the `128 * sum_k w` excess subtracted per
//! column by the layer.
//!
//! Block: 4 rows x 16 columns (one zmm per row), four accumulator sets
//! over consecutive groups of four k: 16 independent chains.

// A `#[target_feature]` unsafe fn coerces to the `unsafe fn` pointer type.
#[cfg(target_arch = "x86_64")]
pub(super) const UKR: super::Ukr = ukr;
#[cfg(not(target_arch = "x86_64"))]
pub(super) const UKR: super::Ukr = super::portable::ukr;

/// See [`super::Ukr`]; `a2` holds `a + 128`, `kq` is a multiple of 4 (K
/// is padded to a multiple of 64, K blocks are multiples of 16 groups).
///
/// # Safety
/// AVX-512F and AVX512-VNNI present; `a2` holds `kq * 16` bytes, `b`
/// `kq * 64` (64-byte aligned), `c` 4 rows of 16 i32 at stride 64.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
unsafe fn ukr(kq: usize, _a: *const u8, a2: *const u8, b: *const i8, c: *mut i32, first: bool) {
    use std::arch::x86_64::*;
    let z = _mm512_setzero_si512();
    let mut acc = [[z; 4]; 4];
    let (mut a2, mut b) = (a2, b);
    for _ in 0..kq / 4 {
        for set in 0..4 {
            let w = _mm512_load_si512(b.add(set * 64) as *const __m512i);
            for (r, acc) in acc.iter_mut().enumerate() {
                let u =
                    _mm512_set1_epi32((a2.add(set * 16 + r * 4) as *const i32).read_unaligned());
                acc[set] = _mm512_dpbusd_epi32(acc[set], u, w);
            }
        }
        a2 = a2.add(64);
        b = b.add(256);
    }
    for (r, acc) in acc.iter().enumerate() {
        let d = c.add(r * super::UNIT_COLS) as *mut __m512i;
        let mut s = _mm512_add_epi32(
            _mm512_add_epi32(acc[0], acc[1]),
            _mm512_add_epi32(acc[2], acc[3]),
        );
        if !first {
            s = _mm512_add_epi32(s, _mm512_loadu_si512(d));
        }
        _mm512_storeu_si512(d, s);
    }
}
