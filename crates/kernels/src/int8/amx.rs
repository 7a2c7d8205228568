//! The AMX-INT8 kernel: `tdpbssd` (s8 x s8 -> i32) on tiles, through
//! stable `asm!` (Rust's AMX intrinsics are nightly-only), with the tile
//! configuration and release of the bf16 kernels ([`crate::amx`]: eight
//! tiles of 16 rows x 64 bytes, which is also the int8 shape: an A tile
//! is 16 rows x 64 k, a B tile 16 groups of four k x 16 columns, a C
//! tile 16 x 16 i32).
//!
//! The activations are row-major tiles (16 rows x the padded K, so an A
//! tile is a 64-byte column slice at stride K); a weight panel's 16
//! groups of four k (1 KiB) are one B tile as packed. One call: a row
//! tile x the unit's four panels, C in tmm0-3, A in tmm4, B in tmm5-7
//! (tmm5 reused for the fourth panel), the whole of K accumulated in the
//! tiles.

/// C (16 rows x 64 columns of i32 at `c`, row stride 256 bytes) = the
/// row tile at `a` (16 rows, stride `lda` bytes, `lda / 64` k-blocks) x
/// four panels at `b`, `b + ps`, ... (`ps` bytes apart).
///
/// # Safety
/// AMX-INT8 present, permitted and configured on this thread
/// ([`crate::amx::configure_tiles`]); `a` holds 16 rows of `lda` bytes,
/// each panel `lda / 64` KiB, `c` 16 rows of 256 bytes.
#[cfg(target_arch = "x86_64")]
pub(super) unsafe fn tile_1x4(a: *const i8, lda: usize, b: *const i8, ps: usize, c: *mut i32) {
    std::arch::asm!(
        "tilezero tmm0",
        "tilezero tmm1",
        "tilezero tmm2",
        "tilezero tmm3",
        "2:",
        "tileloadd tmm4, [{a} + {lda}*1]",
        "tileloadd tmm5, [{b} + {s}*1]",
        "tdpbssd tmm0, tmm4, tmm5",
        "tileloadd tmm6, [{b1} + {s}*1]",
        "tdpbssd tmm1, tmm4, tmm6",
        "tileloadd tmm7, [{b2} + {s}*1]",
        "tdpbssd tmm2, tmm4, tmm7",
        "tileloadd tmm5, [{b3} + {s}*1]",
        "tdpbssd tmm3, tmm4, tmm5",
        "add {a}, 64",
        "add {b}, 1024",
        "add {b1}, 1024",
        "add {b2}, 1024",
        "add {b3}, 1024",
        "dec {n}",
        "jnz 2b",
        "tilestored [{c} + {cs}*1], tmm0",
        "tilestored [{c} + {cs}*1 + 64], tmm1",
        "tilestored [{c} + {cs}*1 + 128], tmm2",
        "tilestored [{c} + {cs}*1 + 192], tmm3",
        a = inout(reg) a => _,
        lda = in(reg) lda,
        b = inout(reg) b => _,
        b1 = inout(reg) b.add(ps) => _,
        b2 = inout(reg) b.add(2 * ps) => _,
        b3 = inout(reg) b.add(3 * ps) => _,
        s = in(reg) 64usize,
        n = inout(reg) lda / 64 => _,
        c = in(reg) c,
        cs = in(reg) super::UNIT_COLS * 4,
        options(nostack),
    );
}

#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn tile_1x4(_a: *const i8, _lda: usize, _b: *const i8, _ps: usize, _c: *mut i32) {
    unreachable!("AMX is never selected on this architecture")
}
