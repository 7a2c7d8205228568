//! The int8 (W8A8) precision of [`PackedLinear`]: the f32 finish against
//! an f64 computation of the dequantized product, every kernel and thread
//! count giving the same bits, the whole layer against the f32 product
//! within the quantization error. (Each kernel's integer core is held to
//! a scalar i32 reference with exact equality by the crate's unit tests,
//! `src/int8/core_tests.rs`.)
//!
//! A kernel this CPU lacks is skipped with a message
//! ([`mgdt_kernels::require_isa`]); the portable kernel never skips.

use mgdt_kernels::int8::{quantize_row, quantize_weights};
use mgdt_kernels::require_isa::runnable_kernels;
use mgdt_kernels::{
    cpu_features, gelu_tanh, Epilogue, Input, Kernel, KernelError, Output, PackedLinear, Pool,
    Precision, Staged,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn int8_kernels() -> impl Iterator<Item = Kernel> {
    Kernel::ALL
        .into_iter()
        .filter(|k| k.precision() == Precision::Int8)
}

/// The int8 kernels this machine runs (the skipped ones reported).
fn available() -> Vec<Kernel> {
    let v = runnable_kernels(Precision::Int8, "layer test");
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

/// `sum_k a[i, k] * q[k, j]` in i64.
fn reference_i64(a: &[i8], q: &[i8], m: usize, k: usize, n: usize) -> Vec<i64> {
    let mut out = vec![0i64; m * n];
    for i in 0..m {
        for j in 0..n {
            out[i * n + j] = (0..k)
                .map(|p| i64::from(a[i * k + p]) * i64::from(q[p * n + j]))
                .sum();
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

fn run(l: &PackedLinear, x: &[f32], out: &mut [f32], pool: &Pool, epi: Epilogue) {
    l.run(Input::Rows(x), Output::Rows(out), epi, pool);
}

/// The f32 finish: `acc as f32 * (s_row * s_col) + b` is within 3 f32
/// roundings of the f64 value of the dequantized product (the conversion
/// of `acc`, the scale product, the multiply, then the bias add: each
/// relative 2^-24 of its result), Gelu and AddTo give exactly
/// `gelu_tanh` of / the residual plus the Store value, and every kernel
/// and thread count gives the same bits.
#[test]
fn dequantized_epilogue_matches_f64() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let pools: Vec<Pool> = [1, 3].iter().map(|&t| Pool::new(t).unwrap()).collect();
    let kernels = available();
    for &(m, k, n) in &SHAPES {
        let w = gaussian(&mut rng, k * n, 0.03);
        let b = gaussian(&mut rng, n, 0.5);
        let x = gaussian(&mut rng, m * k, 1.0);
        let (q, cs) = quantize_weights(&w, k, n);
        let mut a = vec![0i8; m * k];
        let rs: Vec<f32> = (0..m)
            .map(|i| quantize_row(&x[i * k..(i + 1) * k], &mut a[i * k..(i + 1) * k]))
            .collect();
        let acc = reference_i64(&a, &q, m, k, n);
        let portable = PackedLinear::with_kernel(&w, Some(&b), k, n, Kernel::Int8Portable).unwrap();
        let mut store = vec![0.0f32; m * n];
        run(&portable, &x, &mut store, &pools[0], Epilogue::Store);
        for i in 0..m {
            for j in 0..n {
                let exact = acc[i * n + j] as f64 * f64::from(rs[i]) * f64::from(cs[j]);
                let want = exact + f64::from(b[j]);
                let bound =
                    3.0 * f64::from(f32::EPSILON / 2.0) * (exact.abs() + want.abs()) + 1e-30;
                let got = f64::from(store[i * n + j]);
                assert!(
                    (got - want).abs() <= bound,
                    "m={m} k={k} n={n} at ({i}, {j}): {got} vs f64 {want} (bound {bound:e})"
                );
            }
        }
        let resid = gaussian(&mut rng, m * n, 10.0);
        for &kernel in &kernels {
            let layer = PackedLinear::with_kernel(&w, Some(&b), k, n, kernel).unwrap();
            for pool in &pools {
                let mut s = vec![0.0f32; m * n];
                run(&layer, &x, &mut s, pool, Epilogue::Store);
                assert_eq!(s, store, "{kernel} Store, threads {}", pool.threads());
                let mut g = vec![0.0f32; m * n];
                run(&layer, &x, &mut g, pool, Epilogue::Gelu);
                let want_g: Vec<f32> = store.iter().map(|&v| gelu_tanh(v)).collect();
                assert_eq!(g, want_g, "{kernel} Gelu");
                let mut r = resid.clone();
                run(&layer, &x, &mut r, pool, Epilogue::AddTo);
                let want_r: Vec<f32> = resid.iter().zip(&store).map(|(&h, &v)| h + v).collect();
                assert_eq!(r, want_r, "{kernel} AddTo");
            }
        }
    }
}

/// Against the f32 product: per-row and per-column symmetric int8 has a
/// rounding error of at most half a step on each operand, uniformly
/// spread, i.e. an rms of `step / sqrt(12)`. For Gaussian rows of a few
/// thousand values the largest magnitude is ~3.5-4.5 sd, so the step is
/// ~4.5 sd / 127 and each operand's relative rms error ~1%; the product's
/// relative rms error is then ~sqrt(2) x 1% = 1.4%. The test holds it to
/// 2.5%, and to 0.5% where the inputs lie on the int8 grids already
/// (the remaining error is the f32 finish only).
#[test]
fn layer_is_close_to_f32() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pool = Pool::new(2).unwrap();
    for &(m, k, n) in &[(16usize, 1280usize, 256usize), (8, 5120, 128)] {
        let w = gaussian(&mut rng, k * n, 0.02);
        let x = gaussian(&mut rng, m * k, 1.0);
        let layer = PackedLinear::new(&w, None, k, n, Precision::Int8);
        let mut got = vec![0.0f32; m * n];
        run(&layer, &x, &mut got, &pool, Epilogue::Store);
        let (mut num, mut den) = (0f64, 0f64);
        for i in 0..m {
            for j in 0..n {
                let want: f64 = (0..k)
                    .map(|p| f64::from(x[i * k + p]) * f64::from(w[p * n + j]))
                    .sum();
                num += (f64::from(got[i * n + j]) - want).powi(2);
                den += want * want;
            }
        }
        let rel = (num / den).sqrt();
        assert!(rel < 0.025, "k={k}: relative rms error {rel}");
        assert!(rel > 1e-4, "k={k}: error {rel} is too small to be int8");
    }
    // Inputs on the grids: x = qa / 127, w = qw / 127 with max |q| = 127
    // in every row and column, so quantization is the identity.
    let (m, k, n) = (6, 256, 32);
    let qa: Vec<i32> = (0..m * k)
        .map(|i| {
            if i % k == 0 {
                127
            } else {
                rng.random_range(-127..=127)
            }
        })
        .collect();
    let qw: Vec<i32> = (0..k * n)
        .map(|i| {
            if i / n == 0 {
                -127
            } else {
                rng.random_range(-127..=127)
            }
        })
        .collect();
    let x: Vec<f32> = qa.iter().map(|&v| v as f32 / 127.0).collect();
    let w: Vec<f32> = qw.iter().map(|&v| v as f32 / 127.0).collect();
    let layer = PackedLinear::new(&w, None, k, n, Precision::Int8);
    let mut got = vec![0.0f32; m * n];
    run(&layer, &x, &mut got, &pool, Epilogue::Store);
    for i in 0..m {
        for j in 0..n {
            let want: f64 = (0..k)
                .map(|p| f64::from(x[i * k + p]) * f64::from(w[p * n + j]))
                .sum();
            let scale: f64 = (0..k)
                .map(|p| f64::from(x[i * k + p] * w[p * n + j]).abs())
                .sum();
            assert!(
                (f64::from(got[i * n + j]) - want).abs() <= 1e-6 * scale,
                "on-grid ({i}, {j}): {} vs {want}",
                got[i * n + j]
            );
        }
    }
}

#[test]
fn zero_rows_and_columns_give_the_bias() {
    let pool = Pool::new(2).unwrap();
    let (m, k, n) = (5, 70, 20);
    let mut w = vec![0.5f32; k * n];
    for p in 0..k {
        w[p * n + 3] = 0.0; // column 3 all zero: scale 0
    }
    let b: Vec<f32> = (0..n).map(|j| j as f32 - 2.5).collect();
    let mut x = vec![1.0f32; m * k];
    x[2 * k..3 * k].fill(0.0); // row 2 all zero: scale 0
    for kernel in available() {
        let layer = PackedLinear::with_kernel(&w, Some(&b), k, n, kernel).unwrap();
        let mut out = vec![f32::NAN; m * n];
        run(&layer, &x, &mut out, &pool, Epilogue::Store);
        for i in 0..m {
            for j in 0..n {
                let want = if i == 2 || j == 3 {
                    b[j]
                } else {
                    0.5 * k as f32 + b[j]
                };
                assert!(
                    (out[i * n + j] - want).abs() <= 1e-4 * want.abs(),
                    "{kernel} ({i}, {j})"
                );
            }
        }
        // No rows: nothing written, no panic.
        run(&layer, &[], &mut [], &pool, Epilogue::Store);
    }
}

#[test]
fn quantize_row_follows_its_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for len in [1usize, 7, 31, 32, 33, 100, 1280] {
        let x = gaussian(&mut rng, len, 2.0);
        let mut q = vec![0i8; len];
        let s = quantize_row(&x, &mut q);
        let max = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert_eq!(s, max / 127.0);
        for (&v, &qv) in x.iter().zip(&q) {
            assert_eq!(qv, (v * (127.0 / max)).round_ties_even() as i8, "{v}");
            assert!((v - f32::from(qv) * s).abs() <= 0.5001 * s);
        }
        assert!(q.iter().any(|&v| v.abs() == 127));
    }
}

#[test]
fn unsupported_kernels_are_refused_with_a_reason() {
    for kernel in int8_kernels() {
        if let Err(reason) = cpu_features().supports(kernel) {
            let e = PackedLinear::with_kernel(&[1.0], None, 1, 1, kernel).unwrap_err();
            assert!(matches!(e, KernelError::Unsupported { kernel: k, .. } if k == kernel));
            let text = e.to_string();
            assert!(
                text.contains(kernel.name()) && text.contains(reason),
                "{text}"
            );
        }
    }
    assert_eq!(cpu_features().supports(Kernel::Int8Portable), Ok(()));
    let best = cpu_features().kernel_for(Precision::Int8);
    assert_eq!(best.precision(), Precision::Int8);
    assert!(cpu_features().supports(best).is_ok());
}

/// The staged routes (rows made by `Fill`, an up projection staged for
/// the down projection) give the bits of the plain rows-to-rows products,
/// as for the other precisions.
#[test]
fn staged_routes_equal_the_rows_route() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let pool = Pool::new(2).unwrap();
    let (m, k, n, n2) = (37, 200, 130, 70);
    let w1 = gaussian(&mut rng, k * n, 0.05);
    let w2 = gaussian(&mut rng, n * n2, 0.05);
    let b1 = gaussian(&mut rng, n, 0.1);
    let x = gaussian(&mut rng, m * k, 1.0);
    for kernel in available() {
        let up = PackedLinear::with_kernel(&w1, Some(&b1), k, n, kernel).unwrap();
        let down = PackedLinear::with_kernel(&w2, None, n, n2, kernel).unwrap();
        let mut hidden = vec![0.0f32; m * n];
        run(&up, &x, &mut hidden, &pool, Epilogue::Gelu);
        let mut want = vec![0.0f32; m * n2];
        run(&down, &hidden, &mut want, &pool, Epilogue::Store);
        let (mut xs, mut hs) = (Staged::default(), Staged::default());
        let fill = |i: usize, row: &mut [f32]| row.copy_from_slice(&x[i * k..(i + 1) * k]);
        let input = Input::Fill {
            rows: m,
            fill: &fill,
            staged: &mut xs,
        };
        let output = Output::Staged {
            next: &down,
            staged: &mut hs,
        };
        up.run(input, output, Epilogue::Gelu, &pool);
        let mut got = vec![0.0f32; m * n2];
        down.run(
            Input::Staged(&hs),
            Output::Rows(&mut got),
            Epilogue::Store,
            &pool,
        );
        assert_eq!(got, want, "{kernel}");
    }
}

#[test]
fn quantize_weights_follows_its_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let (k, n) = (300, 40);
    let w = gaussian(&mut rng, k * n, 0.02);
    let (q, t) = quantize_weights(&w, k, n);
    for j in 0..n {
        let max = (0..k).fold(0f32, |m, p| m.max(w[p * n + j].abs()));
        assert_eq!(t[j], max / 127.0);
        let mut top = 0i8;
        for p in 0..k {
            let (v, qv) = (w[p * n + j], q[p * n + j]);
            let want = (v * (127.0 / max)).round_ties_even() as i8;
            assert_eq!(qv, want, "({p}, {j})");
            assert!((v - f32::from(qv) * t[j]).abs() <= 0.5001 * t[j]);
            top = top.max(qv.abs());
        }
        assert_eq!(top, 127, "column {j} reaches the top level");
    }
}
