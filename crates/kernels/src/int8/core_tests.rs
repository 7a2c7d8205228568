//! The integer core of every int8 kernel against a scalar i32 reference,
//! with exact equality. Unit tests because the core (already quantized
//! rows in, i32 sums out) is not public: [`crate::PackedLinear::run`] is
//! the one matmul entry point. A kernel this CPU lacks is skipped with a
//! message ([`crate::require_isa`]); the portable kernel never skips.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{quantize_weights, QuantLinear, MAX_K};
use crate::require_isa::runnable_kernels;
use crate::{Kernel, Pool, Precision};

/// The int8 kernels this machine runs (the others reported as skipped).
fn available(what: &str) -> Vec<Kernel> {
    let v = runnable_kernels(Precision::Int8, what);
    assert!(
        v.contains(&Kernel::Int8Portable),
        "the portable kernel must always run"
    );
    v
}

fn gaussian(rng: &mut ChaCha8Rng, len: usize, sd: f32) -> Vec<f32> {
    (0..len)
        .map(|_| {
            // Box-Muller: enough for test data.
            let u: f32 = rng.random_range(1e-7f32..1.0);
            let v: f32 = rng.random_range(0.0f32..1.0);
            sd * (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
        })
        .collect()
}

/// `sum_k a[i, k] * q[k, j]` in i64, checked to fit i32.
fn reference_i32(a: &[i8], q: &[i8], m: usize, k: usize, n: usize) -> Vec<i32> {
    let mut out = vec![0i32; m * n];
    for i in 0..m {
        for j in 0..n {
            let s: i64 = (0..k)
                .map(|p| i64::from(a[i * k + p]) * i64::from(q[p * n + j]))
                .sum();
            out[i * n + j] = i32::try_from(s).expect("reference sum fits i32");
        }
    }
    out
}

/// Shapes around every block edge: rows 1..MR+1 and past a 96-row unit,
/// k not a multiple of 4 or 64 and past a 1024-value K block, columns
/// past a 16-column panel and a 64-column group.
const SHAPES: [(usize, usize, usize); 10] = [
    (1, 1, 1),
    (3, 5, 17),
    (4, 64, 16),
    (5, 100, 65),
    (17, 260, 130),
    (33, 1030, 64),
    (97, 300, 200),
    (154, 1280, 70),
    (16, 2051, 31),
    (113, 5120, 48),
];

#[test]
fn integer_core_is_exact_for_every_kernel() {
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    let pools: Vec<Pool> = [1, 2, 3].iter().map(|&t| Pool::new(t).unwrap()).collect();
    for kernel in available("integer core") {
        for &(m, k, n) in &SHAPES {
            let w = gaussian(&mut rng, k * n, 0.02);
            let (q, _) = quantize_weights(&w, k, n);
            // Any i8, -128 included (the AVX2 proof allows |a| <= 128).
            let a: Vec<i8> = (0..m * k).map(|_| rng.random::<i8>()).collect();
            let want = reference_i32(&a, &q, m, k, n);
            let layer = QuantLinear::new(&w, None, k, n, kernel);
            for pool in &pools {
                let mut got = vec![7i32; m * n];
                layer.gemm_i32(&a, m, &mut got, pool);
                assert!(
                    got == want,
                    "{kernel} m={m} k={k} n={n} threads={}: first mismatch at {:?}",
                    pool.threads(),
                    got.iter().zip(&want).position(|(g, w)| g != w)
                );
            }
        }
    }
}

/// The largest sums the kernels can meet: every pair of products at
/// +-128 x +-127 with the same sign (the bound of the AVX2 kernel's i16
/// pair sums), over the longest K of the model and over K = MAX_K.
#[test]
fn extreme_operands_do_not_saturate() {
    let pool = Pool::new(2).unwrap();
    for kernel in available("extreme operands") {
        for k in [5120, MAX_K] {
            let n = 32;
            // Columns alternate all +1 / all -1 weights (quantized to +-127)
            // and mixed signs.
            let w: Vec<f32> = (0..k * n)
                .map(|i| {
                    let (p, j) = (i / n, i % n);
                    let plus = match j % 4 {
                        0 => true,
                        1 => false,
                        2 => p % 2 == 0,
                        _ => (p / 2) % 2 == 1,
                    };
                    if plus {
                        1.0
                    } else {
                        -1.0
                    }
                })
                .collect();
            let (q, _) = quantize_weights(&w, k, n);
            assert!(q.iter().all(|&v| v == 127 || v == -127));
            let layer = QuantLinear::new(&w, None, k, n, kernel);
            for fill in [[-128i8, -128], [127, 127], [-128, 127], [127, -128]] {
                let m = 5;
                let a: Vec<i8> = (0..m * k).map(|i| fill[(i % k) % 2]).collect();
                let want = reference_i32(&a, &q, m, k, n);
                let mut got = vec![0i32; m * n];
                layer.gemm_i32(&a, m, &mut got, &pool);
                assert_eq!(got, want, "{kernel} k={k} activations {fill:?}");
            }
        }
    }
}
