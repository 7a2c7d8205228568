//! Every kernel against a naive f64 matmul on random data.
//!
//! Bounds (max over the output, "scale" = max |reference| of that case):
//! - f32 kernels vs the f64 matmul of the same f32 numbers: <= 1e-5 * scale;
//! - bf16 kernels vs the f64 matmul of the bf16-ROUNDED weights and
//!   activations: <= 1e-5 * scale (only f32 accumulation differs);
//! - bf16 kernels vs the unrounded f32 numbers: reported, and held to
//!   <= 3e-2 * scale so a wrong rounding or layout still fails.
//!
//! The portable kernels always run; an x86 kernel the CPU lacks is skipped
//! with a printed message, or fails where `MTRO_REQUIRE_ISA` requires its
//! instruction set (`mgdt_kernels::require_isa`).

use std::sync::OnceLock;

use mgdt_kernels::require_isa::{skip_kernel_or_fail, skip_or_fail, Isa};
use mgdt_kernels::{
    cpu_features, gelu_tanh, gelu_tanh_inplace, round_to_bf16, Epilogue, Input, Kernel,
    KernelError, Output, PackedLinear, Pool, Precision,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const F32_TOL: f64 = 1e-5;
const BF16_TOL: f64 = 1e-5;
const BF16_VS_F32_TOL: f64 = 3e-2;

/// (m, k, n, with bias): the model's widths (k 96/128/1280/5120, n 4 ... 3840),
/// its row counts (1, 3, 17, 36, 116, 300 > one row block of the f32 kernel,
/// 613 > one row block of the AMX kernel), and odd sizes that are multiples
/// of neither 12, 16 nor 32.
const SHAPES: &[(usize, usize, usize, bool)] = &[
    (1, 96, 4, true),
    (3, 128, 18, false),
    (17, 96, 120, true),
    (37, 300, 70, true),
    (116, 128, 96, true),
    (300, 96, 40, true),
    (36, 1280, 1280, true),
    (36, 1280, 3840, true),
    (116, 1280, 1280, false),
    (13, 5120, 96, true),
    // More than 512 rows: several AMX row blocks.
    (613, 160, 70, true),
    // Activations larger than L2 at small M: wider work units.
    (50, 5120, 600, true),
];

struct Case {
    m: usize,
    k: usize,
    n: usize,
    x: Vec<f32>,
    w: Vec<f32>,
    b: Option<Vec<f32>>,
    /// f64 reference of the f32 numbers.
    exact: Vec<f64>,
    /// f64 reference of the bf16-rounded weights and activations.
    rounded: Vec<f64>,
}

fn reference(x: &[f32], w: &[f32], b: Option<&[f32]>, m: usize, k: usize, n: usize) -> Vec<f64> {
    let mut out = vec![0.0f64; m * n];
    for i in 0..m {
        let row = &mut out[i * n..(i + 1) * n];
        if let Some(b) = b {
            for (o, &v) in row.iter_mut().zip(b) {
                *o = v as f64;
            }
        }
        for p in 0..k {
            let a = x[i * k + p] as f64;
            for (o, &v) in row.iter_mut().zip(&w[p * n..(p + 1) * n]) {
                *o += a * v as f64;
            }
        }
    }
    out
}

fn cases() -> &'static [Case] {
    static CASES: OnceLock<Vec<Case>> = OnceLock::new();
    CASES.get_or_init(|| {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        SHAPES
            .iter()
            .map(|&(m, k, n, bias)| {
                let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                // Weight scale as the model's init (~1/sqrt(k)) keeps outputs O(1).
                let s = 1.0 / (k as f32).sqrt();
                let w: Vec<f32> = (0..k * n).map(|_| rng.random_range(-s..s)).collect();
                let b: Option<Vec<f32>> =
                    bias.then(|| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect());
                let exact = reference(&x, &w, b.as_deref(), m, k, n);
                let xr: Vec<f32> = x.iter().map(|&v| round_to_bf16(v)).collect();
                let wr: Vec<f32> = w.iter().map(|&v| round_to_bf16(v)).collect();
                let rounded = reference(&xr, &wr, b.as_deref(), m, k, n);
                Case {
                    m,
                    k,
                    n,
                    x,
                    w,
                    b,
                    exact,
                    rounded,
                }
            })
            .collect()
    })
}

fn pool(threads: usize) -> Pool {
    Pool::new(threads).expect("start pool")
}

/// Builds `kernel` or reports why this machine cannot run it.
fn layer(case: &Case, kernel: Kernel) -> Result<PackedLinear, KernelError> {
    PackedLinear::with_kernel(&case.w, case.b.as_deref(), case.k, case.n, kernel)
}

fn max_rel_err(out: &[f32], reference: &[f64]) -> f64 {
    let scale = reference
        .iter()
        .fold(0.0f64, |a, &v| a.max(v.abs()))
        .max(1e-30);
    let err = out
        .iter()
        .zip(reference)
        .fold(0.0f64, |a, (&o, &r)| a.max((o as f64 - r).abs()));
    err / scale
}

/// Runs `kernel` on every case; `false` when the machine lacks it.
fn check_kernel(kernel: Kernel) -> bool {
    let pool = pool(2);
    for case in cases() {
        let l = match layer(case, kernel) {
            Ok(l) => l,
            Err(e) => {
                skip_kernel_or_fail(kernel, &kernel.to_string(), e);
                return false;
            }
        };
        assert_eq!(l.kernel(), kernel);
        // Garbage in the output must be overwritten, not accumulated into.
        let mut out = vec![f32::NAN; case.m * case.n];
        l.run(
            Input::Rows(&case.x),
            Output::Rows(&mut out),
            Epilogue::Store,
            &pool,
        );
        let shape = format!(
            "m={} k={} n={} bias={}",
            case.m,
            case.k,
            case.n,
            case.b.is_some()
        );
        match kernel.precision() {
            mgdt_kernels::Precision::F32 => {
                let e = max_rel_err(&out, &case.exact);
                println!("{kernel} {shape}: max err / scale = {e:.2e}");
                assert!(
                    e <= F32_TOL,
                    "{kernel} {shape}: error {e:.3e} > {F32_TOL:e} x scale"
                );
            }
            mgdt_kernels::Precision::Bf16 => {
                let e = max_rel_err(&out, &case.rounded);
                let e_f32 = max_rel_err(&out, &case.exact);
                println!(
                    "{kernel} {shape}: vs rounded f64 {e:.2e}, vs unrounded f32 data {e_f32:.2e} (x scale)"
                );
                assert!(
                    e <= BF16_TOL,
                    "{kernel} {shape}: error {e:.3e} > {BF16_TOL:e} x scale"
                );
                assert!(
                    e_f32 <= BF16_VS_F32_TOL,
                    "{kernel} {shape}: error vs f32 {e_f32:.3e} > {BF16_VS_F32_TOL:e} x scale"
                );
            }
            mgdt_kernels::Precision::Int8 => {
                unreachable!("the int8 kernels' accuracy is tested in tests/int8.rs")
            }
        }
    }
    true
}

#[test]
fn f32_portable_matches_f64_reference() {
    assert!(
        check_kernel(Kernel::F32Portable),
        "the portable kernel must run everywhere"
    );
}

#[test]
fn bf16_portable_matches_f64_reference_of_rounded_data() {
    assert!(
        check_kernel(Kernel::Bf16Portable),
        "the portable kernel must run everywhere"
    );
}

#[test]
fn f32_avx512_matches_f64_reference() {
    check_kernel(Kernel::F32Avx512);
}

#[test]
fn bf16_avx512_matches_f64_reference_of_rounded_data() {
    check_kernel(Kernel::Bf16Avx512);
}

#[test]
fn f32_avx2_matches_f64_reference() {
    if !check_kernel(Kernel::F32Avx2) {
        skip_or_fail(Isa::Avx2, "f32 AVX2 test", cpu_features());
    }
}

#[test]
fn bf16_avx2_matches_f64_reference_of_rounded_data() {
    if !check_kernel(Kernel::Bf16Avx2) {
        skip_or_fail(Isa::Avx2, "bf16 AVX2 test", cpu_features());
    }
}

#[test]
fn f32_amx_split_matches_f64_reference() {
    if !check_kernel(Kernel::F32AmxSplit) {
        skip_or_fail(Isa::Amx, "f32 AMX split test", cpu_features());
    }
}

/// The AMX split kernel is held to f32's own accuracy, not just to the
/// f32 bound: per case its error against f64 is at most twice that of the
/// f32 `gemm` crate's (FMA, one rounding per product) plus 2^-24 of the
/// scale. One bf16 part per operand instead of three gives ~1e-3.
#[test]
fn f32_amx_split_is_as_accurate_as_f32_fma() {
    let pool = pool(2);
    for case in cases() {
        let Ok(split) = layer(case, Kernel::F32AmxSplit) else {
            skip_or_fail(Isa::Amx, "f32 AMX split accuracy", cpu_features());
            return;
        };
        let fma = layer(case, Kernel::F32Portable).expect("portable runs everywhere");
        let run = |l: &PackedLinear| {
            let mut out = vec![0.0f32; case.m * case.n];
            l.run(
                Input::Rows(&case.x),
                Output::Rows(&mut out),
                Epilogue::Store,
                &pool,
            );
            max_rel_err(&out, &case.exact)
        };
        let (e_split, e_fma) = (run(&split), run(&fma));
        println!(
            "m={} k={} n={}: split {e_split:.2e}, f32 fma {e_fma:.2e} (x scale)",
            case.m, case.k, case.n
        );
        let bound = 2.0 * e_fma + 2f64.powi(-24);
        assert!(
            e_split <= bound,
            "m={} k={} n={}: split error {e_split:.3e} > {bound:.3e} (f32 FMA: {e_fma:.3e})",
            case.m,
            case.k,
            case.n
        );
    }
}

#[test]
fn bf16_amx_matches_f64_reference_of_rounded_data() {
    if !check_kernel(Kernel::Bf16Amx) {
        skip_or_fail(Isa::Amx, "bf16 AMX test", cpu_features());
    }
}

#[test]
fn default_kernels_are_the_best_available() {
    let f = cpu_features();
    println!("{f}");
    let expect_f32 = if f.amx_bf16 && f.amx_permitted && f.avx512f {
        Kernel::F32AmxSplit
    } else if f.avx512f {
        Kernel::F32Avx512
    } else if f.avx2_fma {
        Kernel::F32Avx2
    } else {
        Kernel::F32Portable
    };
    assert_eq!(f.f32_kernel, expect_f32);
    let expect_bf16 = if f.amx_bf16 && f.amx_permitted && f.avx512f {
        Kernel::Bf16Amx
    } else if f.avx512f {
        Kernel::Bf16Avx512
    } else if f.avx2_fma {
        Kernel::Bf16Avx2
    } else {
        Kernel::Bf16Portable
    };
    assert_eq!(f.bf16_kernel, expect_bf16);
    let c = &cases()[0];
    for p in [mgdt_kernels::Precision::F32, mgdt_kernels::Precision::Bf16] {
        let l = PackedLinear::new(&c.w, c.b.as_deref(), c.k, c.n, p);
        assert_eq!(l.kernel(), f.kernel_for(p));
        assert_eq!(l.precision(), p);
    }
}

/// Every output element is one thread's fixed summation, so 1 and 2 threads
/// (and 3, more than the cores) must agree bit for bit, for every kernel.
#[test]
fn thread_count_does_not_change_results() {
    let pools = [pool(1), pool(2), pool(3)];
    for kernel in Kernel::ALL {
        for case in cases().iter().filter(|c| c.m * c.k * c.n <= 60_000_000) {
            let Ok(l) = layer(case, kernel) else {
                skip_kernel_or_fail(kernel, &format!("{kernel} thread counts"), cpu_features());
                break;
            };
            let outs: Vec<Vec<f32>> = pools
                .iter()
                .map(|p| {
                    let mut out = vec![0.0f32; case.m * case.n];
                    l.run(
                        Input::Rows(&case.x),
                        Output::Rows(&mut out),
                        Epilogue::Store,
                        p,
                    );
                    out
                })
                .collect();
            for (t, o) in outs.iter().enumerate().skip(1) {
                let same = o
                    .iter()
                    .zip(&outs[0])
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(
                    same,
                    "{kernel} m={} k={} n={}: {} threads differ from 1 thread",
                    case.m,
                    case.k,
                    case.n,
                    t + 1
                );
            }
        }
    }
}

/// The steady state reuses the pool's scratch: a second, smaller call after
/// a bigger one (stale data in the buffers) must still be right.
#[test]
fn repeated_calls_with_shrinking_m_stay_correct() {
    let case = cases()
        .iter()
        .find(|c| c.m == 300)
        .expect("case with m=300");
    let pool = pool(2);
    for kernel in Kernel::ALL {
        let Ok(l) = layer(case, kernel) else {
            skip_kernel_or_fail(kernel, &format!("{kernel} shrinking m"), cpu_features());
            continue;
        };
        let mut big = vec![0.0f32; case.m * case.n];
        l.run(
            Input::Rows(&case.x),
            Output::Rows(&mut big),
            Epilogue::Store,
            &pool,
        );
        let m = 5;
        let mut small = vec![0.0f32; m * case.n];
        l.run(
            Input::Rows(&case.x[..m * case.k]),
            Output::Rows(&mut small),
            Epilogue::Store,
            &pool,
        );
        // int8's own error is quantization's (tests/int8.rs bounds it);
        // stale scratch would give errors of the order of the values.
        let (reference, tol) = match kernel.precision() {
            mgdt_kernels::Precision::F32 => (&case.exact, 1e-5),
            mgdt_kernels::Precision::Bf16 => (&case.rounded, 1e-5),
            mgdt_kernels::Precision::Int8 => (&case.exact, 2e-2),
        };
        let e = max_rel_err(&small, &reference[..m * case.n]);
        assert!(e <= tol, "{kernel}: m=5 after m=300 error {e:.3e}");
        assert_eq!(&small[..], &big[..m * case.n], "{kernel}: rows depend on m");
    }
}

#[test]
fn zero_rows_is_a_no_op() {
    let c = &cases()[0];
    let pool = pool(2);
    for kernel in Kernel::ALL {
        let Ok(l) = layer(c, kernel) else {
            skip_kernel_or_fail(kernel, &format!("{kernel} zero rows"), cpu_features());
            continue;
        };
        let mut out: [f32; 0] = [];
        l.run(
            Input::Rows(&[]),
            Output::Rows(&mut out),
            Epilogue::Store,
            &pool,
        );
    }
}

#[test]
#[should_panic(expected = "PackedLinear::run input: 95 values are not rows of k = 96")]
fn wrong_input_length_panics_with_shapes() {
    let c = &cases()[0];
    let l = PackedLinear::new(&c.w, None, c.k, c.n, mgdt_kernels::Precision::F32);
    let mut out = vec![0.0; 2 * c.n];
    l.run(
        Input::Rows(&c.x[..95]),
        Output::Rows(&mut out),
        Epilogue::Store,
        &pool(1),
    );
}

#[test]
#[should_panic(expected = "PackedLinear weights: expected k*n = 3*4 = 12 values, got 11")]
fn wrong_weight_length_panics_with_shapes() {
    PackedLinear::new(&[0.0; 11], None, 3, 4, mgdt_kernels::Precision::Bf16);
}

#[test]
fn unsupported_kernel_is_a_typed_error() {
    let f = cpu_features();
    let c = &cases()[0];
    for kernel in Kernel::ALL {
        match (f.supports(kernel), layer(c, kernel)) {
            (Ok(()), Ok(_)) => {}
            (Err(_), Err(KernelError::Unsupported { kernel: k, reason })) => {
                assert_eq!(k, kernel);
                assert!(!reason.is_empty());
            }
            (s, l) => panic!(
                "{kernel}: supports={s:?} but with_kernel gave {:?}",
                l.map(|_| ())
            ),
        }
    }
}

fn gelu_f64(x: f64) -> f64 {
    let u = (2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
    0.5 * x * (1.0 + u.tanh())
}

/// A residual stream for AddTo: large values (as the model's `h`), so a
/// missing, doubled or early-rounded add shows.
fn residual(len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| 8.0 * ((i * 7919 % 1000) as f32 / 1000.0 - 0.5))
        .collect()
}

/// Every kernel, every epilogue: GELU and AddTo must equal Store followed by
/// the element-wise operation bit for bit (the sum is formed first, then
/// finished), and stay within the kernel's bound of the f64 reference.
fn check_epilogues(kernel: Kernel) -> bool {
    let pool = pool(2);
    for case in cases() {
        let Ok(l) = layer(case, kernel) else {
            skip_kernel_or_fail(kernel, &format!("{kernel} epilogues"), cpu_features());
            return false;
        };
        let len = case.m * case.n;
        let shape = format!("{kernel} m={} k={} n={}", case.m, case.k, case.n);
        let mut stored = vec![f32::NAN; len];
        l.run(
            Input::Rows(&case.x),
            Output::Rows(&mut stored),
            Epilogue::Store,
            &pool,
        );
        let mut plain = vec![f32::NAN; len];
        l.run(
            Input::Rows(&case.x),
            Output::Rows(&mut plain),
            Epilogue::Store,
            &pool,
        );
        assert!(
            stored
                .iter()
                .zip(&plain)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{shape}: run(Store) differs from the plain product"
        );
        let reference = if kernel.precision() == Precision::F32 {
            &case.exact
        } else {
            &case.rounded
        };
        let scale = reference.iter().fold(1e-30f64, |a, &v| a.max(v.abs()));

        let mut gelu = vec![f32::NAN; len];
        l.run(
            Input::Rows(&case.x),
            Output::Rows(&mut gelu),
            Epilogue::Gelu,
            &pool,
        );
        for (i, (&g, &s)) in gelu.iter().zip(&stored).enumerate() {
            assert_eq!(
                g.to_bits(),
                gelu_tanh(s).to_bits(),
                "{shape}: Gelu[{i}] = {g} but gelu_tanh(Store) = {}",
                gelu_tanh(s)
            );
            let want = gelu_f64(reference[i]);
            // |gelu'| <= 1.13, plus the GELU's own 1e-6.
            assert!(
                (g as f64 - want).abs() <= 1.2 * 1e-5 * scale + 1e-6,
                "{shape}: Gelu[{i}] = {g} vs f64 {want}"
            );
        }

        let resid = residual(len);
        let mut add = resid.clone();
        l.run(
            Input::Rows(&case.x),
            Output::Rows(&mut add),
            Epilogue::AddTo,
            &pool,
        );
        for (i, (&a, (&r, &s))) in add.iter().zip(resid.iter().zip(&stored)).enumerate() {
            assert_eq!(
                a.to_bits(),
                (r + s).to_bits(),
                "{shape}: AddTo[{i}] = {a} but residual + Store = {}",
                r + s
            );
            let want = r as f64 + reference[i];
            assert!(
                (a as f64 - want).abs() <= 1e-5 * scale + 8.0 * f32::EPSILON as f64,
                "{shape}: AddTo[{i}] = {a} vs f64 {want}"
            );
        }
    }
    true
}

#[test]
fn epilogues_portable() {
    assert!(check_epilogues(Kernel::F32Portable));
    assert!(check_epilogues(Kernel::Bf16Portable));
}

#[test]
fn epilogues_avx512() {
    check_epilogues(Kernel::F32Avx512);
    check_epilogues(Kernel::Bf16Avx512);
}

#[test]
fn epilogues_amx() {
    if !check_epilogues(Kernel::Bf16Amx) {
        skip_or_fail(Isa::Amx, "bf16 AMX epilogue test", cpu_features());
    }
}

/// GELU and AddTo keep the thread-count independence of Store.
#[test]
fn epilogues_do_not_depend_on_thread_count() {
    let pools = [pool(1), pool(2), pool(3)];
    let case = cases()
        .iter()
        .find(|c| c.k == 1280 && c.n == 3840)
        .expect("case k=1280 n=3840");
    for kernel in Kernel::ALL {
        let Ok(l) = layer(case, kernel) else {
            skip_kernel_or_fail(
                kernel,
                &format!("{kernel} epilogue thread counts"),
                cpu_features(),
            );
            continue;
        };
        for epi in [Epilogue::Gelu, Epilogue::AddTo] {
            let outs: Vec<Vec<f32>> = pools
                .iter()
                .map(|p| {
                    let mut out = residual(case.m * case.n);
                    l.run(Input::Rows(&case.x), Output::Rows(&mut out), epi, p);
                    out
                })
                .collect();
            for o in &outs[1..] {
                assert!(
                    o.iter()
                        .zip(&outs[0])
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{kernel} {epi:?}: thread counts differ"
                );
            }
        }
    }
}

#[test]
fn gelu_inplace_matches_f64_formula() {
    let pool = pool(2);
    let mut v: Vec<f32> = (0..300_001)
        .map(|i| (i as f32 - 150_000.0) * 1e-4)
        .collect();
    let x = v.clone();
    gelu_tanh_inplace(&mut v, &pool);
    for (&g, &x) in v.iter().zip(&x) {
        let want = gelu_f64(x as f64);
        assert!(
            (g as f64 - want).abs() < 1e-6,
            "gelu_tanh_inplace({x}) = {g}, f64 formula {want}"
        );
        assert_eq!(
            g.to_bits(),
            gelu_tanh(x).to_bits(),
            "inplace vs scalar at {x}"
        );
    }
}

fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// A layer's output staged as the next layer's input
/// (`Output::Staged` -> `Input::Staged`, rows staged by `Input::Fill`, and
/// `Input::Fill` -> `Output::Staged`) gives the next
/// layer bit for bit the numbers of the plain f32 path, for every kernel:
/// odd row counts (padding rows of a tile), widths that are not multiples
/// of 32 (padding columns of a k-block), several row blocks.
#[test]
fn staged_inputs_equal_the_f32_path() {
    let pool = pool(2);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut staged = mgdt_kernels::Staged::default();
    for kernel in Kernel::ALL {
        for &(m, k, n, n2) in &[
            (1, 64, 70, 40),
            (37, 96, 128, 33),
            (613, 64, 100, 64),
            (152, 128, 512, 96),
        ] {
            let w1: Vec<f32> = (0..k * n).map(|_| rng.random_range(-0.3f32..0.3)).collect();
            let b1: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let w2: Vec<f32> = (0..n * n2)
                .map(|_| rng.random_range(-0.3f32..0.3))
                .collect();
            let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let (Ok(up), Ok(down)) = (
                PackedLinear::with_kernel(&w1, Some(&b1), k, n, kernel),
                PackedLinear::with_kernel(&w2, None, n, n2, kernel),
            ) else {
                skip_kernel_or_fail(kernel, &format!("{kernel} staged inputs"), cpu_features());
                break;
            };
            for epi in [Epilogue::Store, Epilogue::Gelu] {
                let mut hidden = vec![0.0f32; m * n];
                up.run(Input::Rows(&x), Output::Rows(&mut hidden), epi, &pool);
                let mut want = vec![0.0f32; m * n2];
                down.run(
                    Input::Rows(&hidden),
                    Output::Rows(&mut want),
                    Epilogue::Store,
                    &pool,
                );

                // What the down projection computes from a staged input.
                let down_of = |staged: &mgdt_kernels::Staged| {
                    let mut out = vec![f32::NAN; m * n2];
                    let rows = Output::Rows(&mut out);
                    down.run(Input::Staged(staged), rows, Epilogue::Store, &pool);
                    out
                };
                let case = format!("{kernel} m={m} k={k} n={n} {epi:?}");

                let hidden_out = Output::Staged {
                    next: &down,
                    staged: &mut staged,
                };
                up.run(Input::Rows(&x), hidden_out, epi, &pool);
                assert_eq!((staged.rows(), staged.width()), (m, n));
                let ok = same_bits(&want, &down_of(&staged));
                assert!(ok, "{case}: staged output differs");

                let mut got = vec![f32::NAN; m * n2];
                let fill =
                    |i: usize, row: &mut [f32]| row.copy_from_slice(&hidden[i * n..(i + 1) * n]);
                let input = Input::Fill {
                    rows: m,
                    fill: &fill,
                    staged: &mut staged,
                };
                down.run(input, Output::Rows(&mut got), Epilogue::Store, &pool);
                assert!(same_bits(&want, &got), "{case}: Fill input differs");
                let ok = same_bits(&want, &down_of(&staged));
                assert!(ok, "{case}: the input Fill staged differs");

                // The input staged row by row (Fill), then the whole MLP
                // from staged input to staged hidden layer.
                let mut x_staged = mgdt_kernels::Staged::default();
                let fill = |i: usize, row: &mut [f32]| row.copy_from_slice(&x[i * k..(i + 1) * k]);
                let input = Input::Fill {
                    rows: m,
                    fill: &fill,
                    staged: &mut x_staged,
                };
                let hidden_out = Output::Staged {
                    next: &down,
                    staged: &mut staged,
                };
                up.run(input, hidden_out, epi, &pool);
                assert_eq!((x_staged.rows(), x_staged.width()), (m, k));
                let ok = same_bits(&want, &down_of(&staged));
                assert!(ok, "{case}: Fill -> Staged output differs");
            }
        }
    }
}

#[test]
#[should_panic(expected = "the next layer reads 8 values per row, this one writes 4")]
fn staging_for_a_layer_of_another_width_panics() {
    let pool = pool(1);
    let up = PackedLinear::new(&[0.0; 8], None, 2, 4, Precision::Bf16);
    let down = PackedLinear::new(&[0.0; 16], None, 8, 2, Precision::Bf16);
    let mut staged = mgdt_kernels::Staged::default();
    let out = Output::Staged {
        next: &down,
        staged: &mut staged,
    };
    up.run(Input::Rows(&[1.0, 2.0]), out, Epilogue::Store, &pool);
}
