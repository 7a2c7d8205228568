//! LayerNorm on plain `f32` rows, on the kernel [`Pool`]: one pass per row
//! (candle runs about nine, on its own thread pool, which competed with the
//! kernel pool for the cores).
//!
//! The row loop is written once, `#[inline(always)]`, and instantiated in
//! an `"avx512f,fma"` wrapper, an `"avx2,fma"` one (chosen at run time, see
//! [`Isa`]) and plain. All do the same IEEE operations in the same order,
//! except that the x86 builds fuse `a + b * c`; within one machine the
//! results never depend on the thread count.

use crate::pool::Pool;
use crate::util::{madd, Isa, SendPtr};

/// A LayerNorm's parameters (`hk.LayerNorm` with scale and offset): row
/// `x` of `scale.len()` values becomes `(x - mean) * (1 / sqrt(var + eps))
/// * scale + offset`.
///
/// ```
/// use mgdt_kernels::{LayerNorm, Pool};
/// let ln = LayerNorm { scale: &[1.0, 1.0], offset: &[0.0, 0.5], eps: 0.0 };
/// let mut out = [0.0f32; 4];
/// ln.rows(&Pool::new(1)?, &[1.0, 3.0, 5.0, 7.0], &mut out);
/// assert_eq!(out, [-1.0, 1.5, -1.0, 1.5]);
/// # Ok::<(), mgdt_kernels::KernelError>(())
/// ```
#[derive(Debug, Clone, Copy)]
pub struct LayerNorm<'a> {
    /// The learned scale, one value per column.
    pub scale: &'a [f32],
    /// The learned offset, one value per column.
    pub offset: &'a [f32],
    /// Added to the variance before the square root.
    pub eps: f32,
}

/// Lanes of the partial sums (one zmm of f32).
const LANES: usize = 16;

/// Partial sums per row reduction: four vectors, so the adds of a row are
/// four independent chains instead of one (LayerNorm was latency-bound).
const PARTIALS: usize = 4 * LANES;

#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; PARTIALS];
    let mut chunks = x.chunks_exact(PARTIALS);
    for c in &mut chunks {
        for l in 0..PARTIALS {
            acc[l] += c[l];
        }
    }
    let mut s = chunks.remainder().iter().sum::<f32>();
    for a in acc {
        s += a;
    }
    s
}

#[inline(always)]
fn sum_sq_dev<const FMA: bool>(x: &[f32], mean: f32) -> f32 {
    let mut acc = [0f32; PARTIALS];
    let mut chunks = x.chunks_exact(PARTIALS);
    for c in &mut chunks {
        for l in 0..PARTIALS {
            let d = c[l] - mean;
            acc[l] = madd::<FMA>(acc[l], d, d);
        }
    }
    let mut s = 0f32;
    for &v in chunks.remainder() {
        let d = v - mean;
        s = madd::<FMA>(s, d, d);
    }
    for a in acc {
        s += a;
    }
    s
}

/// One row: `(x - mean) * (scale / sqrt(var + eps)) + offset`.
#[inline(always)]
fn norm_row<const FMA: bool>(ln: &LayerNorm<'_>, x: &[f32], out: &mut [f32]) {
    let d = x.len() as f32;
    let mean = sum(x) / d;
    let var = sum_sq_dev::<FMA>(x, mean) / d;
    let inv = 1.0 / (var + ln.eps).sqrt();
    for i in 0..x.len() {
        out[i] = madd::<FMA>(ln.offset[i], (x[i] - mean) * inv, ln.scale[i]);
    }
}

/// Rows `lo..hi` of `x` into `out` (which holds just those rows).
#[inline(always)]
fn norm_rows<const FMA: bool>(
    ln: &LayerNorm<'_>,
    x: &[f32],
    out: &mut [f32],
    lo: usize,
    hi: usize,
) {
    let d = ln.scale.len();
    for r in lo..hi {
        norm_row::<FMA>(
            ln,
            &x[r * d..(r + 1) * d],
            &mut out[(r - lo) * d..(r - lo + 1) * d],
        );
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn norm_rows_avx512(ln: &LayerNorm<'_>, x: &[f32], out: &mut [f32], lo: usize, hi: usize) {
    norm_rows::<true>(ln, x, out, lo, hi)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn norm_row_avx512(ln: &LayerNorm<'_>, x: &[f32], out: &mut [f32]) {
    norm_row::<true>(ln, x, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn norm_rows_avx2(ln: &LayerNorm<'_>, x: &[f32], out: &mut [f32], lo: usize, hi: usize) {
    norm_rows::<true>(ln, x, out, lo, hi)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn norm_row_avx2(ln: &LayerNorm<'_>, x: &[f32], out: &mut [f32]) {
    norm_row::<true>(ln, x, out)
}

/// Runs `f(lo, hi)` over `0..n` in chunks of `chunk` on the pool.
fn par_chunks(pool: &Pool, n: usize, chunk: usize, f: impl Fn(usize, usize) + Sync) {
    let parts = n.div_ceil(chunk.max(1));
    if parts <= 1 {
        f(0, n);
        return;
    }
    pool.run(parts, |p| f(p * chunk, ((p + 1) * chunk).min(n)));
}

impl LayerNorm<'_> {
    /// One row (`x.len() == scale.len()` values) into `out`, with the
    /// numbers of [`LayerNorm::rows`]: for producers that lay out each row
    /// as it is made ([`crate::Input::Fill`]).
    ///
    /// # Panics
    /// If `x`, `out`, `scale` and `offset` differ in length.
    pub fn row(&self, x: &[f32], out: &mut [f32]) {
        self.check(x.len(), out.len());
        #[cfg(target_arch = "x86_64")]
        match Isa::get() {
            // SAFETY: the CPU has AVX-512F and FMA (checked).
            Isa::Avx512 => return unsafe { norm_row_avx512(self, x, out) },
            // SAFETY: the CPU has AVX2 and FMA (checked).
            Isa::Avx2 => return unsafe { norm_row_avx2(self, x, out) },
            Isa::Portable => {}
        }
        norm_row::<false>(self, x, out);
    }

    /// Every row of `x` (`[rows, d]`, `d = scale.len()`) into `out`, on
    /// `pool`.
    ///
    /// # Panics
    /// If `x` and `out` differ in length or are not whole rows, or
    /// `scale` and `offset` differ in length.
    pub fn rows(&self, pool: &Pool, x: &[f32], out: &mut [f32]) {
        let d = self.scale.len();
        self.check(d, d);
        assert!(
            x.len() == out.len() && x.len().is_multiple_of(d.max(1)),
            "LayerNorm::rows: {} input and {} output values for rows of {d}",
            x.len(),
            out.len()
        );
        let rows = x.len() / d.max(1);
        let isa = Isa::get();
        let outp = SendPtr::new(out.as_mut_ptr());
        par_chunks(pool, rows, 16, |lo, hi| {
            // SAFETY: rows lo..hi of `out` belong to this chunk alone.
            let out =
                unsafe { std::slice::from_raw_parts_mut(outp.get().add(lo * d), (hi - lo) * d) };
            #[cfg(target_arch = "x86_64")]
            match isa {
                // SAFETY: the CPU has AVX-512F and FMA (checked above).
                Isa::Avx512 => return unsafe { norm_rows_avx512(self, x, out, lo, hi) },
                // SAFETY: the CPU has AVX2 and FMA (checked above).
                Isa::Avx2 => return unsafe { norm_rows_avx2(self, x, out, lo, hi) },
                Isa::Portable => {}
            }
            let _ = isa;
            norm_rows::<false>(self, x, out, lo, hi);
        });
    }

    fn check(&self, x: usize, out: usize) {
        let d = self.scale.len();
        assert!(
            self.offset.len() == d && x == d && out == d,
            "LayerNorm: rows of {x} in, {out} out, {d} scales and {} offsets",
            self.offset.len()
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_norm_matches_f64() {
        let pool = Pool::new(2).unwrap();
        // 37: remainder only; 150: two 64-wide partial-sum chunks and a remainder.
        for d in [37usize, 150] {
            let rows = 40;
            let x: Vec<f32> = (0..rows * d)
                .map(|i| ((i * 7919) % 113) as f32 * 0.1 - 5.0)
                .collect();
            let scale: Vec<f32> = (0..d).map(|i| 0.5 + i as f32 * 0.03).collect();
            let offset: Vec<f32> = (0..d).map(|i| i as f32 * -0.01).collect();
            let ln = LayerNorm {
                scale: &scale,
                offset: &offset,
                eps: 1e-5,
            };
            // The build this CPU dispatches to, on the pool, row by row, the
            // portable one and, where the CPU has it, the AVX2 one.
            let mut pooled = vec![0f32; rows * d];
            ln.rows(&pool, &x, &mut pooled);
            let mut one = vec![0f32; rows * d];
            for (r, o) in one.chunks_exact_mut(d).enumerate() {
                ln.row(&x[r * d..(r + 1) * d], o);
            }
            assert_eq!(pooled, one, "d {d}: row() differs from rows()");
            let mut portable = vec![0f32; rows * d];
            norm_rows::<false>(&ln, &x, &mut portable, 0, rows);
            #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
            let mut builds = vec![("dispatched", pooled), ("portable", portable)];
            #[cfg(target_arch = "x86_64")]
            if crate::cpu::cpu_features().avx2_fma {
                let mut avx2 = vec![0f32; rows * d];
                // SAFETY: AVX2 and FMA checked above.
                unsafe { norm_rows_avx2(&ln, &x, &mut avx2, 0, rows) };
                builds.push(("avx2", avx2));
            } else {
                let isa = crate::require_isa::Isa::Avx2;
                crate::require_isa::skip_or_fail(isa, "AVX2 layer norm", "no AVX2 + FMA");
            }
            for (build, out) in &builds {
                for r in 0..rows {
                    let row: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                    let mean = row.iter().sum::<f64>() / d as f64;
                    let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
                    for i in 0..d {
                        let want = (row[i] - mean) / (var + 1e-5).sqrt() * scale[i] as f64
                            + offset[i] as f64;
                        let got = out[r * d + i] as f64;
                        assert!(
                            (got - want).abs() < 1e-5,
                            "{build}, d {d}, row {r} col {i}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
