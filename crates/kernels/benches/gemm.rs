//! The 40 weight matmuls of one 200M MGDT step, per kernel, with candle's
//! f32 matmul as the baseline in the same run.
//!
//! A "step" is 10 layers x (QKV 1280->3840, attention out 1280->1280, MLP
//! 1280->5120 and 5120->1280), each with bias, on M rows, all 40 weight
//! matrices distinct (786 MB in f32), so weights stream from DRAM as in the
//! real model. Only one representation is alive at a time.
//!
//! `cargo bench -p mgdt-kernels --bench gemm [-- --m 36,116,154,1232]
//!  [--reps N] [--threads T] [--distinct L] [--only candle,f32-avx512,bf16-amx,...]`
//! (`--threads` sets this crate's pool; candle uses its own rayon pool.)
//! Default: every M above, candle plus the default f32 and bf16 kernels.

use std::time::Instant;

use candle_core::{Device, Tensor};
use mgdt_kernels::{cpu_features, Epilogue, Input, Kernel, Output, PackedLinear, Pool};

const LAYERS: usize = 10;

/// Distinct weight sets (`--distinct`, default all 10): fewer makes the
/// weights cache-resident, which separates kernel speed from DRAM speed.
static DISTINCT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(LAYERS);

fn distinct() -> usize {
    DISTINCT.load(std::sync::atomic::Ordering::Relaxed)
}
const SHAPES: [(usize, usize); 4] = [(1280, 3840), (1280, 1280), (1280, 5120), (5120, 1280)];

/// A fast deterministic generator for weights (quality is irrelevant here).
struct XorShift(u64);

impl XorShift {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.05
    }
    fn vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.next_f32()).collect()
    }
}

/// Calls `f(layer, shape index, w, b)` for all 40 matrices, same numbers
/// for every representation.
fn for_each_matrix(mut f: impl FnMut(usize, usize, Vec<f32>, Vec<f32>)) {
    let mut rng = XorShift(0x9e37_79b9_7f4a_7c15);
    for layer in 0..distinct() {
        for (s, &(k, n)) in SHAPES.iter().enumerate() {
            let w = rng.vec(k * n);
            let b = rng.vec(n);
            f(layer, s, w, b);
        }
    }
}

fn flops_per_step(m: usize) -> f64 {
    let per_layer: usize = SHAPES.iter().map(|&(k, n)| k * n).sum();
    2.0 * m as f64 * (LAYERS * per_layer) as f64
}

struct Stats {
    best: f64,
    median: f64,
    /// Median process CPU time (all threads, ms) per step: on a VM shared
    /// with other builds, wall time / CPU time shows how much of the cores
    /// the run actually got.
    cpu: f64,
}

/// User + system CPU time of the whole process, ms.
fn process_cpu_ms() -> f64 {
    // SAFETY: getrusage fills the plain struct we pass.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let tv = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 * 1e-3;
    tv(u.ru_utime) + tv(u.ru_stime)
}

fn time_steps(reps: usize, mut step: impl FnMut()) -> Stats {
    step(); // warm-up: first-touch of scratch, thread wake-up, page faults
    let mut cpu = Vec::with_capacity(reps);
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let c0 = process_cpu_ms();
            let t0 = Instant::now();
            step();
            let wall = t0.elapsed().as_secs_f64() * 1e3;
            cpu.push(process_cpu_ms() - c0);
            wall
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    cpu.sort_by(|a, b| a.total_cmp(b));
    Stats {
        best: t[0],
        median: t[t.len() / 2],
        cpu: cpu[cpu.len() / 2],
    }
}

fn report(name: &str, m: usize, s: &Stats) {
    let gflops = flops_per_step(m) / (s.best * 1e-3) / 1e9;
    println!(
        "{name:<14} M={m:<5} best {:>9.2} ms/step  median {:>9.2} ms/step  {:>7.1} GFLOP/s (best)  cpu {:>9.2} ms/step (median)",
        s.best, s.median, gflops, s.cpu
    );
}

fn inputs(m: usize) -> Vec<Vec<f32>> {
    let mut rng = XorShift(42 + m as u64);
    [1280usize, 5120].iter().map(|&k| rng.vec(m * k)).collect()
}

fn bench_candle(ms: &[usize], reps: &dyn Fn(usize) -> usize) {
    let dev = Device::Cpu;
    let mut mats: Vec<(Tensor, Tensor)> = Vec::with_capacity(LAYERS * 4);
    for_each_matrix(|_, s, w, b| {
        let (k, n) = SHAPES[s];
        let w = Tensor::from_vec(w, (k, n), &dev).expect("weight tensor");
        let b = Tensor::from_vec(b, n, &dev).expect("bias tensor");
        mats.push((w, b));
    });
    for &m in ms {
        let xs = inputs(m);
        let x1280 = Tensor::from_slice(&xs[0], (m, 1280), &dev).expect("x");
        let x5120 = Tensor::from_slice(&xs[1], (m, 5120), &dev).expect("x");
        let s = time_steps(reps(m), || {
            for i in 0..LAYERS * 4 {
                let (w, b) = &mats[i % mats.len()];
                let x = if SHAPES[i % 4].0 == 1280 {
                    &x1280
                } else {
                    &x5120
                };
                let y = x
                    .matmul(w)
                    .and_then(|y| y.broadcast_add(b))
                    .expect("matmul");
                std::hint::black_box(y);
            }
        });
        report("candle-f32", m, &s);
    }
}

fn bench_kernel(kernel: Kernel, ms: &[usize], reps: &dyn Fn(usize) -> usize, pool: &Pool) {
    let mut layers: Vec<PackedLinear> = Vec::with_capacity(LAYERS * 4);
    let mut failed = None;
    for_each_matrix(|_, s, w, b| {
        if failed.is_some() {
            return;
        }
        let (k, n) = SHAPES[s];
        match PackedLinear::with_kernel(&w, Some(&b), k, n, kernel) {
            Ok(l) => layers.push(l),
            Err(e) => failed = Some(e),
        }
    });
    if let Some(e) = failed {
        println!("{kernel:<14} skipped: {e}");
        return;
    }
    let bytes: usize = layers.iter().map(|l| l.weight_bytes()).sum();
    println!("{kernel:<14} packed weights: {:.0} MB", bytes as f64 / 1e6);
    for &m in ms {
        let xs = inputs(m);
        let mut out = vec![0.0f32; m * 5120];
        let s = time_steps(reps(m), || {
            for i in 0..LAYERS * 4 {
                let l = &layers[i % layers.len()];
                let x = if l.k() == 1280 { &xs[0] } else { &xs[1] };
                let o = &mut out[..m * l.n()];
                l.run(Input::Rows(x), Output::Rows(o), Epilogue::Store, pool);
                std::hint::black_box(&o);
            }
        });
        report(kernel.name(), m, &s);
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    // `cargo test --all-targets` runs bench binaries without `--bench`; the
    // measurement (minutes of streaming 786 MB of weights) is for `cargo bench`.
    if !args.iter().any(|a| a == "--bench") {
        println!("gemm: skipped outside `cargo bench -p mgdt-kernels --bench gemm`");
        return;
    }
    let arg = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let ms: Vec<usize> = arg("--m")
        .unwrap_or_else(|| "36,116,154,1232".into())
        .split(',')
        .map(|s| {
            s.trim()
                .parse()
                .expect("--m takes comma-separated row counts")
        })
        .collect();
    let fixed_reps: Option<usize> =
        arg("--reps").map(|s| s.parse().expect("--reps takes a number"));
    let reps = move |m: usize| fixed_reps.unwrap_or(if m > 400 { 2 } else { 5 });
    if let Some(d) = arg("--distinct") {
        let d: usize = d.parse().expect("--distinct takes a number");
        assert!((1..=LAYERS).contains(&d), "--distinct takes 1..={LAYERS}");
        DISTINCT.store(d, std::sync::atomic::Ordering::Relaxed);
    }
    let f = cpu_features();
    let only: Vec<String> = arg("--only")
        .unwrap_or_else(|| format!("candle,{},{}", f.f32_kernel, f.bf16_kernel))
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    let pool = match arg("--threads") {
        Some(t) => Pool::new(t.parse().expect("--threads takes a number")),
        None => Pool::with_default_threads(),
    }
    .expect("start kernel pool");
    println!(
        "200M MGDT step = 40 matmuls ({} layers x {:?}, {} distinct); threads {}; {f}",
        LAYERS,
        SHAPES,
        distinct(),
        pool.threads()
    );
    for name in &only {
        if name == "candle" {
            bench_candle(&ms, &reps);
        } else if let Some(k) = Kernel::ALL.iter().find(|k| k.name() == name) {
            bench_kernel(*k, &ms, &reps, &pool);
        } else {
            eprintln!("--only: unknown name {name:?} (candle or a kernel name)");
            std::process::exit(2);
        }
    }
}
