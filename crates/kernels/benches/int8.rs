//! The 40 weight matmuls of one 200M MGDT step in int8 (W8A8,
//! `Precision::Int8`) and in f32 (exact mode's kernel), both `PackedLinear`,
//! interleaved in the same run: each repetition times one f32 step, then
//! one int8 step, so both see the same machine load; medians are reported.
//!
//! A "step" is 10 layers x (QKV 1280->3840, attention out 1280->1280, MLP
//! 1280->5120 and 5120->1280), each with bias, on M rows, all 40 weight
//! matrices distinct (786 MB in f32, 197 MB in int8), as in
//! `benches/gemm.rs`.
//!
//! `cargo bench -p mgdt-kernels --bench int8 [-- --m 154,4928] [--reps N]
//!  [--threads T] [--kernel int8-avx2,...] [--accuracy]`
//! `--accuracy` instead reports the int8 layer's error against f32 on
//! Gaussian weights of the four shapes and LayerNorm-like activations
//! (unit variance per row; with a few outlier channels; GELU outputs for
//! the MLP's down projection).

use std::time::Instant;

use mgdt_kernels::{
    cpu_features, gelu_tanh, Epilogue, Input, Kernel, Output, PackedLinear, Pool, Precision,
};

/// The int8 kernels, in order of preference.
fn int8_kernels() -> impl Iterator<Item = Kernel> {
    Kernel::ALL
        .into_iter()
        .filter(|k| k.precision() == Precision::Int8)
}

const LAYERS: usize = 10;
const SHAPES: [(usize, usize); 4] = [(1280, 3840), (1280, 1280), (1280, 5120), (5120, 1280)];

/// A fast deterministic generator (uniform in [-0.025, 0.025) for
/// weights, as `benches/gemm.rs`; Gaussian for the accuracy runs).
struct XorShift(u64);

impl XorShift {
    fn next_u(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn next_f32(&mut self) -> f32 {
        (self.next_u() - 0.5) * 0.05
    }
    fn vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.next_f32()).collect()
    }
    fn gaussian(&mut self, len: usize, sd: f32) -> Vec<f32> {
        (0..len)
            .map(|_| {
                let u = self.next_u().max(1e-7);
                let v = self.next_u();
                sd * (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
            })
            .collect()
    }
}

fn ops_per_step(m: usize) -> f64 {
    let per_layer: usize = SHAPES.iter().map(|&(k, n)| k * n).sum();
    2.0 * m as f64 * (LAYERS * per_layer) as f64
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn bench(kernel: Kernel, ms: &[usize], reps: &dyn Fn(usize) -> usize, pool: &Pool) {
    let f32_kernel = cpu_features().kernel_for(Precision::F32);
    let mut f32_layers = Vec::with_capacity(LAYERS * 4);
    let mut int8_layers = Vec::with_capacity(LAYERS * 4);
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    for _ in 0..LAYERS {
        for &(k, n) in &SHAPES {
            let (w, b) = (rng.vec(k * n), rng.vec(n));
            f32_layers.push(PackedLinear::new(&w, Some(&b), k, n, Precision::F32));
            match PackedLinear::with_kernel(&w, Some(&b), k, n, kernel) {
                Ok(l) => int8_layers.push(l),
                Err(e) => {
                    println!("{kernel}: skipped: {e}");
                    return;
                }
            }
        }
    }
    let mb = |b: usize| b as f64 / 1e6;
    println!(
        "weights: {f32_kernel} {:.0} MB, {kernel} {:.0} MB",
        mb(f32_layers.iter().map(|l| l.weight_bytes()).sum()),
        mb(int8_layers.iter().map(|l| l.weight_bytes()).sum())
    );
    for &m in ms {
        let mut xrng = XorShift(42 + m as u64);
        let xs = [xrng.vec(m * 1280), xrng.vec(m * 5120)];
        let mut out = vec![0.0f32; m * 5120];
        let mut f32_step = || {
            for l in &f32_layers {
                let x = if l.k() == 1280 { &xs[0] } else { &xs[1] };
                let o = &mut out[..m * l.n()];
                l.run(
                    Input::Rows(&x[..m * l.k()]),
                    Output::Rows(o),
                    Epilogue::Store,
                    pool,
                );
                std::hint::black_box(&o);
            }
        };
        let mut out8 = vec![0.0f32; m * 5120];
        let mut int8_step = || {
            for l in &int8_layers {
                let x = if l.k() == 1280 { &xs[0] } else { &xs[1] };
                let o = &mut out8[..m * l.n()];
                l.run(
                    Input::Rows(&x[..m * l.k()]),
                    Output::Rows(o),
                    Epilogue::Store,
                    pool,
                );
                std::hint::black_box(&o);
            }
        };
        // Warm-up: first touch of scratch, page faults, thread wake-up.
        f32_step();
        int8_step();
        let (mut tf, mut ti, mut ratio) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..reps(m) {
            let t0 = Instant::now();
            f32_step();
            let a = t0.elapsed().as_secs_f64() * 1e3;
            let t0 = Instant::now();
            int8_step();
            let b = t0.elapsed().as_secs_f64() * 1e3;
            tf.push(a);
            ti.push(b);
            ratio.push(b / a);
        }
        let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        let (bf, bi) = (best(&tf), best(&ti));
        let (mf, mi, mr) = (median(&mut tf), median(&mut ti), median(&mut ratio));
        let gops = |ms: f64| ops_per_step(m) / (ms * 1e-3) / 1e9;
        println!(
            "M={m:<5} {f32_kernel:<13} median {mf:>9.1} ms (best {bf:>9.1})  {:>6.1} GOP/s | \
             {kernel:<15} median {mi:>9.1} ms (best {bi:>9.1})  {:>6.1} GOP/s | \
             int8/f32 median of paired ratios {mr:.3} ({} reps)",
            gops(mf),
            gops(mi),
            ratio.len()
        );
    }
}

/// Relative rms error `||y8 - y||/||y||` and max `|y8 - y| / rms(y)` of
/// the int8 layer against the f32 layer on the same inputs.
fn errors(w: &[f32], k: usize, n: usize, x: &[f32], m: usize, pool: &Pool) -> (f64, f64) {
    let exact = PackedLinear::new(w, None, k, n, Precision::F32);
    let int8 = PackedLinear::new(w, None, k, n, Precision::Int8);
    let (mut y, mut y8) = (vec![0.0f32; m * n], vec![0.0f32; m * n]);
    exact.run(
        Input::Rows(&x[..m * k]),
        Output::Rows(&mut y),
        Epilogue::Store,
        pool,
    );
    int8.run(
        Input::Rows(&x[..m * k]),
        Output::Rows(&mut y8),
        Epilogue::Store,
        pool,
    );
    let (mut num, mut den, mut worst) = (0f64, 0f64, 0f64);
    for (&a, &b) in y.iter().zip(&y8) {
        let d = f64::from(b) - f64::from(a);
        num += d * d;
        den += f64::from(a) * f64::from(a);
        worst = worst.max(d.abs());
    }
    let rms = (den / y.len() as f64).sqrt();
    ((num / den).sqrt(), worst / rms)
}

/// Rows with mean 0 and variance 1 (a LayerNorm output with unit gain),
/// optionally with `outliers` channels scaled by 20 (a large LayerNorm
/// gain on a few channels, the pattern that hurts per-row scales).
fn layernorm_rows(rng: &mut XorShift, m: usize, k: usize, outliers: usize) -> Vec<f32> {
    let mut x = rng.gaussian(m * k, 1.0);
    for row in x.chunks_exact_mut(k) {
        let mean = row.iter().sum::<f32>() / k as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / k as f32;
        let inv = 1.0 / (var + 1e-5).sqrt();
        for (c, v) in row.iter_mut().enumerate() {
            *v = (*v - mean) * inv;
            if c * 997 % k < outliers {
                *v *= 20.0;
            }
        }
    }
    x
}

fn accuracy(pool: &Pool) {
    let m = 154;
    let mut rng = XorShift(0x5eed);
    println!(
        "int8 ({}) vs f32, M = {m}, Gaussian weights (sd 0.02): relative rms error, max abs error / rms(y)",
        cpu_features().kernel_for(Precision::Int8)
    );
    for &(k, n) in &SHAPES {
        let w = rng.gaussian(k * n, 0.02);
        let mut cases: Vec<(&str, Vec<f32>)> = vec![
            ("LayerNorm rows", layernorm_rows(&mut rng, m, k, 0)),
            (
                "LayerNorm rows, 4 outlier channels x20",
                layernorm_rows(&mut rng, m, k, 4),
            ),
        ];
        if k == 5120 {
            let mut g = layernorm_rows(&mut rng, m, k, 0);
            g.iter_mut().for_each(|v| *v = gelu_tanh(*v));
            cases.push(("GELU of LayerNorm rows", g));
        }
        for (name, x) in &cases {
            let (rel, worst) = errors(&w, k, n, x, m, pool);
            println!("{k:>5} -> {n:<5} {name:<40} rel rms {rel:.3e}  max {worst:.3e}");
        }
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    // `cargo test --all-targets` runs bench binaries without `--bench`.
    if !args.iter().any(|a| a == "--bench") {
        println!("int8: skipped outside `cargo bench -p mgdt-kernels --bench int8`");
        return;
    }
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let pool = match arg("--threads") {
        Some(t) => Pool::new(t.parse().expect("--threads takes a number")),
        None => Pool::with_default_threads(),
    }
    .expect("start kernel pool");
    println!(
        "threads {}; {}; int8 kernels here: {:?}",
        pool.threads(),
        cpu_features(),
        int8_kernels()
            .filter(|&k| cpu_features().supports(k).is_ok())
            .map(|k| k.name())
            .collect::<Vec<_>>()
    );
    if args.iter().any(|a| a == "--accuracy") {
        accuracy(&pool);
        return;
    }
    let ms: Vec<usize> = arg("--m")
        .unwrap_or_else(|| "154,4928".into())
        .split(',')
        .map(|s| {
            s.trim()
                .parse()
                .expect("--m takes comma-separated row counts")
        })
        .collect();
    let fixed: Option<usize> = arg("--reps").map(|s| s.parse().expect("--reps takes a number"));
    let reps = move |m: usize| fixed.unwrap_or(if m > 1000 { 3 } else { 7 });
    let kernels: Vec<Kernel> = match arg("--kernel") {
        None => vec![cpu_features().kernel_for(Precision::Int8)],
        Some(list) => list
            .split(',')
            .map(|s| {
                int8_kernels()
                    .find(|k| k.name() == s.trim())
                    .unwrap_or_else(|| {
                        eprintln!("--kernel: unknown int8 kernel {s:?}");
                        std::process::exit(2)
                    })
            })
            .collect(),
    };
    for kernel in kernels {
        bench(kernel, &ms, &reps, &pool);
    }
}
