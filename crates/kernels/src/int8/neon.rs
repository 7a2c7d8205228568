//! The NEON int8 kernel for aarch64 with the dotprod extension (ARMv8.2+:
//! Neoverse, Graviton 2+, Apple M1+): `sdot` by element, s8 x s8 products
//! summed four at a time into i32 lanes (no saturation, no sign tricks).
//!
//! Rust 1.95's `vdotq_s32` / `vdotq_laneq_s32` are unstable
//! (`stdarch_neon_dotprod`), so the instruction is written with `asm!`
//! inside a `#[target_feature(enable = "dotprod")]` function; the layer
//! runs it only where `is_aarch64_feature_detected!("dotprod")`.
//!
//! Block: 4 rows x 16 columns. Per group of four k, one 16-byte load
//! holds the block's four rows (4 bytes each) and four loads the panel's
//! 16 columns; `sdot v_acc.4s, v_w.16b, v_a.4b[r]` multiplies row `r`'s
//! four bytes into four columns: 16 accumulators, 21 of 32 registers.

// A `#[target_feature]` unsafe fn coerces to the `unsafe fn` pointer type.
#[cfg(target_arch = "aarch64")]
pub(super) const UKR: super::Ukr = ukr;
#[cfg(not(target_arch = "aarch64"))]
pub(super) const UKR: super::Ukr = super::portable::ukr;

/// `acc += w . a.4b[R]` (`sdot` by element).
#[cfg(target_arch = "aarch64")]
macro_rules! sdot_lane {
    ($acc:expr, $w:expr, $a:expr, $r:literal) => {
        std::arch::asm!(
            concat!("sdot {acc:v}.4s, {w:v}.16b, {a:v}.4b[", $r, "]"),
            acc = inout(vreg) $acc,
            w = in(vreg) $w,
            a = in(vreg) $a,
            options(pure, nomem, nostack, preserves_flags)
        )
    };
}

/// See [`super::Ukr`]; reads the signed copy `a` only.
///
/// # Safety
/// dotprod present; `a` holds `kq * 16` bytes, `b` `kq * 64`, `c` 4 rows
/// of 16 i32 at stride 64.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "dotprod")]
unsafe fn ukr(kq: usize, a: *const u8, _a2: *const u8, b: *const i8, c: *mut i32, first: bool) {
    use std::arch::aarch64::*;
    let mut acc = [[vdupq_n_s32(0); 4]; 4];
    let (mut a, mut b) = (a as *const i8, b);
    for _ in 0..kq {
        let av = vld1q_s8(a);
        let w = [
            vld1q_s8(b),
            vld1q_s8(b.add(16)),
            vld1q_s8(b.add(32)),
            vld1q_s8(b.add(48)),
        ];
        for (j, &wj) in w.iter().enumerate() {
            sdot_lane!(acc[0][j], wj, av, 0);
            sdot_lane!(acc[1][j], wj, av, 1);
            sdot_lane!(acc[2][j], wj, av, 2);
            sdot_lane!(acc[3][j], wj, av, 3);
        }
        a = a.add(16);
        b = b.add(64);
    }
    for (r, accr) in acc.iter().enumerate() {
        let d = c.add(r * super::UNIT_COLS);
        for (j, &s) in accr.iter().enumerate() {
            let p = d.add(j * 4);
            let v = if first { s } else { vaddq_s32(s, vld1q_s32(p)) };
            vst1q_s32(p, v);
        }
    }
}
