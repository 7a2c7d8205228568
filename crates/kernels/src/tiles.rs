//! Small bf16 matrix products on AMX tiles, for operands that change every
//! call: fast mode's attention (a head's queries x keys, probabilities x
//! values, about 150 x 64 each).
//!
//! [`crate::PackedLinear`] lays its weights out once at load; here both
//! operands are packed per call from f32 rows, rounded to bf16 by the
//! CPU's `vcvtne2ps2bf16` (nearest, ties to even, as
//! [`crate::f32_to_bf16_bits`] except that f32 denormals become zero: one
//! instruction per 32 values, where packing is most of the cost), and
//! multiplied with f32 accumulation. Layouts (bf16 bits, zero padded):
//! - A tiles `[mt][kt][16][32]`: the left operand's rows, 32 values of k
//!   per tile row ([`a_len`]);
//! - B tiles `[kt][nt][16][16][2]`: tile row `r` holds k = `2r, 2r + 1` of
//!   16 columns side by side ([`b_len`]).
//!
//! Every function needs [`available`] (AMX-BF16 with the OS's tile
//! permission, and AVX-512F for the packing) and panics without it.

use crate::cpu::cpu_features;

/// Rows per tile (of A and of the product).
pub const TILE_ROWS: usize = 16;
/// Values of k per tile row of A (and per tile of B).
pub const TILE_K: usize = 32;
/// Columns per tile of B and of the product.
pub const TILE_COLS: usize = 16;
/// u16 values per tile.
const TILE: usize = 512;

/// Whether this module's functions can run here: the CPU has AMX-BF16,
/// AVX-512F and AVX512-BF16 (every AMX CPU so far has both), and Linux
/// granted the tile state (see [`crate::CpuFeatures`]).
pub fn available() -> bool {
    let f = cpu_features();
    f.avx512f && f.avx512_bf16 && f.amx_bf16 && f.amx_permitted
}

/// The checks every packing does before its unsafe part: tiles usable,
/// `dst` holds `need` values, and `line(i)` (checked as it is read) at
/// least `len` values; `what` names the function and the kind of line.
fn checked_lines<'a>(
    (what, line_kind): (&'static str, &'static str),
    dst: &[u16],
    need: usize,
    len: usize,
    line: impl Fn(usize) -> &'a [f32],
) -> impl Fn(usize) -> &'a [f32] {
    require();
    assert!(
        dst.len() >= need,
        "{what}: dst holds {} values, needs {need}",
        dst.len()
    );
    move |i: usize| {
        let s = line(i);
        assert!(
            s.len() >= len,
            "{what}: {line_kind} {i} has {} values, needs {len}",
            s.len()
        );
        s
    }
}

fn require() {
    assert!(
        available(),
        "mgdt_kernels::tiles needs AMX-BF16 (with tile permission), AVX-512F and AVX512-BF16; check tiles::available() first"
    );
}

/// u16 values of the A tiles of an `m x k` matrix (the weight kernels'
/// one-part input layout).
pub fn a_len(m: usize, k: usize) -> usize {
    crate::amx::tile_values::<1>(m, k)
}

/// u16 values of the B tiles of a `k x n` matrix.
pub fn b_len(k: usize, n: usize) -> usize {
    k.div_ceil(TILE_K) * n.div_ceil(TILE_COLS) * TILE
}

/// Packs the `m x k` matrix whose row `i` is `row(i)[..k]` into A tiles at
/// `dst` (`a_len(m, k)` values, the padding zero).
///
/// # Panics
/// Without [`available`], when `dst` is shorter than `a_len(m, k)` or a row
/// shorter than `k`.
pub fn pack_a<'a>(m: usize, k: usize, row: impl Fn(usize) -> &'a [f32], dst: &mut [u16]) {
    pack_a_scaled(m, k, 1.0, row, dst)
}

/// [`pack_a`] of the rows multiplied by `factor` (before rounding): the
/// attention's `q / sqrt(key_size)` costs no pass of its own.
///
/// # Panics
/// As [`pack_a`].
pub fn pack_a_scaled<'a>(
    m: usize,
    k: usize,
    factor: f32,
    row: impl Fn(usize) -> &'a [f32],
    dst: &mut [u16],
) {
    let checked = checked_lines(("pack_a", "row"), dst, a_len(m, k), k, row);
    // SAFETY: AVX-512F and AVX512-BF16 checked (require); every line holds
    // the values read (checked) and loads are masked to them; dst holds
    // the tiles (checked).
    unsafe { x86::pack_a(m, k, factor, &checked, dst) }
}

/// Packs the `k x n` matrix whose row `i` is `row(i)[..n]` into B tiles at
/// `dst` (`b_len(k, n)` values, the padding zero).
///
/// # Panics
/// As [`pack_a`].
pub fn pack_b_rows<'a>(k: usize, n: usize, row: impl Fn(usize) -> &'a [f32], dst: &mut [u16]) {
    let checked = checked_lines(("pack_b_rows", "row"), dst, b_len(k, n), n, row);
    // SAFETY: as in pack_a_scaled.
    unsafe { x86::pack_b_rows(k, n, &checked, dst) }
}

/// Packs the `k x n` matrix whose column `j` is `col(j)[..k]` (the
/// transpose of the `n x k` matrix with those rows: keys for `q k^T`) into B
/// tiles at `dst` (`b_len(k, n)` values, the padding zero).
///
/// # Panics
/// As [`pack_a`] (a column shorter than `k`).
pub fn pack_b_columns<'a>(k: usize, n: usize, col: impl Fn(usize) -> &'a [f32], dst: &mut [u16]) {
    let checked = checked_lines(("pack_b_columns", "column"), dst, b_len(k, n), k, col);
    // SAFETY: as in pack_a_scaled.
    unsafe { x86::pack_b_columns(k, n, &checked, dst) }
}

/// `c = a x b` for A tiles `a` (`mt x kt` tiles) and B tiles `b` (`kt x nt`):
/// `dims = [mt, kt, nt]`; `c` is row-major with row stride `ldc` floats and
/// receives `16 mt` rows of `16 nt` values (padding rows and columns
/// included).
///
/// # Panics
/// Without [`available`], when `ldc < 16 nt` or a slice is too short.
pub fn matmul(a: &[u16], b: &[u16], dims: [usize; 3], c: &mut [f32], ldc: usize) {
    require();
    let [mt, kt, nt] = dims;
    assert!(
        a.len() >= mt * kt * TILE,
        "matmul: a holds {} values, needs {}",
        a.len(),
        mt * kt * TILE
    );
    assert!(
        b.len() >= kt * nt * TILE,
        "matmul: b holds {} values, needs {}",
        b.len(),
        kt * nt * TILE
    );
    assert!(
        ldc >= nt * TILE_COLS,
        "matmul: ldc {ldc} < {}",
        nt * TILE_COLS
    );
    if mt == 0 || nt == 0 {
        return;
    }
    let need = (mt * TILE_ROWS - 1) * ldc + nt * TILE_COLS;
    assert!(
        c.len() >= need,
        "matmul: c holds {} values, needs {need}",
        c.len()
    );
    // SAFETY: AMX present and permitted (require); the asserts above keep
    // every tile load inside a and b and every store inside c.
    unsafe { x86::matmul(a.as_ptr(), b.as_ptr(), dims, c.as_mut_ptr(), ldc) };
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{TILE, TILE_COLS, TILE_K, TILE_ROWS};
    use crate::activation::x86::tail_mask;
    use crate::amx::{configure_tiles, release_tiles};
    use std::arch::asm;
    use std::arch::x86_64::*;

    /// Values `from..from + 32` of `s` (zero from `len` on) times `factor`,
    /// as 32 bf16 values in order (`vcvtne2ps2bf16`: nearest even).
    #[inline(always)]
    unsafe fn bf16x32(s: &[f32], from: usize, len: usize, factor: __m512) -> __m512i {
        let p = s.as_ptr().wrapping_add(from);
        let lo = _mm512_maskz_loadu_ps(tail_mask(len.saturating_sub(from)), p);
        let hi =
            _mm512_maskz_loadu_ps(tail_mask(len.saturating_sub(from + 16)), p.wrapping_add(16));
        let v = _mm512_cvtne2ps_pbh(_mm512_mul_ps(hi, factor), _mm512_mul_ps(lo, factor));
        std::mem::transmute::<__m512bh, __m512i>(v)
    }

    /// See [`super::pack_a_scaled`].
    ///
    /// # Safety
    /// AVX-512F and AVX512-BF16; rows hold `k` values; `dst` `a_len(m, k)`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn pack_a<'a>(
        m: usize,
        k: usize,
        factor: f32,
        row: &impl Fn(usize) -> &'a [f32],
        dst: &mut [u16],
    ) {
        let kt = k.div_ceil(TILE_K);
        let f = _mm512_set1_ps(factor);
        let d = dst.as_mut_ptr();
        for t in 0..m.div_ceil(TILE_ROWS) {
            for r in 0..TILE_ROWS {
                let i = t * TILE_ROWS + r;
                let s = (i < m).then(|| row(i));
                for kb in 0..kt {
                    let at = ((t * kt + kb) * TILE_ROWS + r) * TILE_K;
                    let v = match s {
                        Some(s) => bf16x32(s, kb * TILE_K, k, f),
                        None => _mm512_setzero_si512(),
                    };
                    _mm512_storeu_si512(d.add(at) as *mut __m512i, v);
                }
            }
        }
    }

    /// See [`super::pack_b_rows`].
    ///
    /// # Safety
    /// AVX-512F and AVX512-BF16; rows hold `n` values; `dst` `b_len(k, n)`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn pack_b_rows<'a>(
        k: usize,
        n: usize,
        row: &impl Fn(usize) -> &'a [f32],
        dst: &mut [u16],
    ) {
        let nt = n.div_ceil(TILE_COLS);
        // Lane 2c takes value c of the even row, lane 2c + 1 value c of the
        // odd row (held 16 lanes up).
        let pairs = _mm512_set_epi16(
            31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8, 23, 7, 22, 6, 21, 5, 20,
            4, 19, 3, 18, 2, 17, 1, 16, 0,
        );
        let d = dst.as_mut_ptr();
        for kb in 0..k.div_ceil(TILE_K) {
            for r in 0..TILE_K / 2 {
                let take = |i: usize| (i < k).then(|| row(i));
                let (s0, s1) = (take(kb * TILE_K + 2 * r), take(kb * TILE_K + 2 * r + 1));
                for jt in 0..nt {
                    let from = jt * TILE_COLS;
                    let half = |s: Option<&[f32]>| match s {
                        Some(s) => _mm512_maskz_loadu_ps(
                            tail_mask(n.saturating_sub(from)),
                            s.as_ptr().wrapping_add(from),
                        ),
                        None => _mm512_setzero_ps(),
                    };
                    let (e, o) = (half(s0), half(s1));
                    let both = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(o, e));
                    let at = ((kb * nt + jt) * 16 + r) * 32;
                    _mm512_storeu_si512(
                        d.add(at) as *mut __m512i,
                        _mm512_permutexvar_epi16(pairs, both),
                    );
                }
            }
        }
    }

    /// See [`super::pack_b_columns`]: per tile, each of its 16 columns' 32
    /// values become 16 pairs (one 32-bit word per tile row), transposed.
    ///
    /// # Safety
    /// AVX-512F and AVX512-BF16; columns hold `k` values; `dst` `b_len(k, n)`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn pack_b_columns<'a>(
        k: usize,
        n: usize,
        col: &impl Fn(usize) -> &'a [f32],
        dst: &mut [u16],
    ) {
        let (kt, nt) = (k.div_ceil(TILE_K), n.div_ceil(TILE_COLS));
        let one = _mm512_set1_ps(1.0);
        let d = dst.as_mut_ptr();
        for jt in 0..nt {
            let cols: [Option<&[f32]>; TILE_COLS] = std::array::from_fn(|c| {
                let j = jt * TILE_COLS + c;
                (j < n).then(|| col(j))
            });
            for kb in 0..kt {
                let words: [__m512; TILE_COLS] = std::array::from_fn(|c| match cols[c] {
                    Some(s) => _mm512_castsi512_ps(bf16x32(s, kb * TILE_K, k, one)),
                    None => _mm512_setzero_ps(),
                });
                let rows = crate::simd::transpose16(words);
                let out = d.add((kb * nt + jt) * TILE);
                for (r, v) in rows.iter().enumerate() {
                    _mm512_storeu_ps(out.add(r * 32) as *mut f32, *v);
                }
            }
        }
    }

    /// [`super::matmul`] on the tiles, two product tiles at a time.
    ///
    /// # Safety
    /// AMX present and permitted; `a`, `b` and `c` as [`super::matmul`]
    /// checks.
    pub(super) unsafe fn matmul(
        a: *const u16,
        b: *const u16,
        dims: [usize; 3],
        c: *mut f32,
        ldc: usize,
    ) {
        let [mt, kt, nt] = dims;
        let cs = ldc * 4;
        configure_tiles();
        for i in 0..mt {
            let mut j = 0;
            while j < nt {
                let two = j + 1 < nt;
                asm!("tilezero tmm0", "tilezero tmm1", options(nostack, nomem));
                for kk in 0..kt {
                    let at = a.add((i * kt + kk) * TILE);
                    let bt = b.add((kk * nt + j) * TILE);
                    if two {
                        asm!(
                            "tileloadd tmm2, [{a} + {s}*1]",
                            "tileloadd tmm3, [{b} + {s}*1]",
                            "tileloadd tmm4, [{b} + {s}*1 + 1024]",
                            "tdpbf16ps tmm0, tmm2, tmm3",
                            "tdpbf16ps tmm1, tmm2, tmm4",
                            a = in(reg) at,
                            b = in(reg) bt,
                            s = in(reg) 64usize,
                            options(nostack, readonly),
                        );
                    } else {
                        asm!(
                            "tileloadd tmm2, [{a} + {s}*1]",
                            "tileloadd tmm3, [{b} + {s}*1]",
                            "tdpbf16ps tmm0, tmm2, tmm3",
                            a = in(reg) at,
                            b = in(reg) bt,
                            s = in(reg) 64usize,
                            options(nostack, readonly),
                        );
                    }
                }
                let ct = c.add(i * TILE_ROWS * ldc + j * TILE_COLS);
                asm!("tilestored [{c} + {s}*1], tmm0", c = in(reg) ct, s = in(reg) cs, options(nostack));
                if two {
                    asm!(
                        "tilestored [{c} + {s}*1], tmm1",
                        c = in(reg) ct.add(TILE_COLS),
                        s = in(reg) cs,
                        options(nostack),
                    );
                }
                j += 2;
            }
        }
        release_tiles();
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod x86 {
    //! Never reached: [`super::available`] is false off x86-64.
    pub(super) unsafe fn pack_a<'a>(
        _: usize,
        _: usize,
        _: f32,
        _: &impl Fn(usize) -> &'a [f32],
        _: &mut [u16],
    ) {
        unreachable!()
    }
    pub(super) unsafe fn pack_b_rows<'a>(
        _: usize,
        _: usize,
        _: &impl Fn(usize) -> &'a [f32],
        _: &mut [u16],
    ) {
        unreachable!()
    }
    pub(super) unsafe fn pack_b_columns<'a>(
        _: usize,
        _: usize,
        _: &impl Fn(usize) -> &'a [f32],
        _: &mut [u16],
    ) {
        unreachable!()
    }
    pub(super) unsafe fn matmul(
        _: *const u16,
        _: *const u16,
        _: [usize; 3],
        _: *mut f32,
        _: usize,
    ) {
        unreachable!()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bf16::{bf16_bits_to_f32, f32_to_bf16_bits};

    fn noise(i: usize, seed: usize) -> f32 {
        let x = (i as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (seed as u64) << 32;
        let x = (x ^ (x >> 29)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        ((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    fn rounded(v: f32) -> f64 {
        f64::from(bf16_bits_to_f32(f32_to_bf16_bits(v)))
    }

    /// Every packing and the product against an f64 product of the same
    /// bf16-rounded values: products of two bf16 values are exact in f32,
    /// so the only error is f32 accumulation (bound 1e-5 of the sum of
    /// |terms|). Shapes with partial tiles on every axis.
    #[test]
    fn products_match_f64_on_rounded_values() {
        if !available() {
            let isa = crate::require_isa::Isa::Amx;
            crate::require_isa::skip_or_fail(isa, "tiles test", cpu_features());
            return;
        }
        for &(m, k, n) in &[
            (1, 1, 1),
            (16, 32, 16),
            (17, 33, 15),
            (116, 64, 152),
            (36, 152, 64),
            (5, 70, 40),
        ] {
            // A (m x k), B (k x n) given as rows, B' = B given as columns.
            let a_rows: Vec<Vec<f32>> = (0..m)
                .map(|i| (0..k).map(|j| noise(i * k + j, 1) * 3.0).collect())
                .collect();
            let b_rows: Vec<Vec<f32>> = (0..k)
                .map(|i| (0..n).map(|j| noise(i * n + j, 2)).collect())
                .collect();
            let b_cols: Vec<Vec<f32>> = (0..n)
                .map(|j| (0..k).map(|i| b_rows[i][j]).collect())
                .collect();
            let mut a = vec![0u16; a_len(m, k)];
            let mut br = vec![0u16; b_len(k, n)];
            let mut bc = vec![7u16; b_len(k, n)];
            pack_a(m, k, |i| &a_rows[i][..], &mut a);
            pack_b_rows(k, n, |i| &b_rows[i][..], &mut br);
            pack_b_columns(k, n, |j| &b_cols[j][..], &mut bc);
            assert_eq!(
                br, bc,
                "({m}, {k}, {n}): B packed from rows and from columns differ"
            );
            let eighth: Vec<Vec<f32>> = a_rows
                .iter()
                .map(|r| r.iter().map(|v| v * 0.125).collect())
                .collect();
            let (mut a1, mut a2) = (vec![1u16; a_len(m, k)], vec![2u16; a_len(m, k)]);
            pack_a_scaled(m, k, 0.125, |i| &a_rows[i][..], &mut a1);
            pack_a(m, k, |i| &eighth[i][..], &mut a2);
            assert_eq!(
                a1, a2,
                "({m}, {k}, {n}): pack_a_scaled(1/8) is not pack_a of the rows / 8"
            );
            let dims = [m.div_ceil(16), k.div_ceil(32), n.div_ceil(16)];
            let ldc = dims[2] * 16 + 3;
            let mut c = vec![f32::NAN; dims[0] * 16 * ldc];
            matmul(&a, &br, dims, &mut c, ldc);
            for i in 0..dims[0] * 16 {
                for j in 0..dims[2] * 16 {
                    let (mut want, mut scale) = (0f64, 0f64);
                    if i < m && j < n {
                        for p in 0..k {
                            let t = rounded(a_rows[i][p]) * rounded(b_rows[p][j]);
                            want += t;
                            scale += t.abs();
                        }
                    }
                    let got = f64::from(c[i * ldc + j]);
                    assert!(
                        (got - want).abs() <= 1e-5 * scale,
                        "({m}, {k}, {n}) c[{i}][{j}] = {got}, want {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn short_inputs_are_refused() {
        if !available() {
            let isa = crate::require_isa::Isa::Amx;
            crate::require_isa::skip_or_fail(isa, "tiles test", cpu_features());
            return;
        }
        let row = [1.0f32; 3];
        let r = std::panic::catch_unwind(|| {
            let mut dst = vec![0u16; a_len(1, 4)];
            pack_a(1, 4, |_| &row[..], &mut dst);
        });
        assert!(r.is_err(), "a row of 3 values for k = 4 must panic");
        let r = std::panic::catch_unwind(|| {
            let mut c = vec![0f32; 16 * 16 - 1];
            matmul(&[0; 512], &[0; 512], [1, 1, 1], &mut c, 16);
        });
        assert!(r.is_err(), "a product buffer one value short must panic");
    }
}
