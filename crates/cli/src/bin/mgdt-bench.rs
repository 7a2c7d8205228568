//! `mgdt-bench`: per-step latency of the full agent step (both model passes,
//! the target-return draw, the action draw) for the batch sizes and matmul
//! modes asked for, as a table and as JSON.
//!
//! Where it sits: it drives the model -> target-return strategy -> action part
//! of the data flow (emulator -> preprocessing -> window -> model ->
//! target-return strategy -> action -> emulator) with pseudo-random frames
//! standing in for the emulator, so only the engine's own time is measured.
//!
//! ```text
//! mgdt-bench --weights weights/mgdt-200m.safetensors --batch 1,8,32 --mode exact,fast --steps 20
//! mgdt-bench --weights random --random-size 200m --batch 1 --mode exact,fast,candle --steps 10 --json out.json
//! mgdt-bench --save-random /tmp/w.safetensors --random-size 200m   # weights for tools/bench.sh
//! ```

#[path = "mgdt-bench/measure.rs"]
mod measure;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{ArgGroup, Parser, ValueEnum};
use measure::{Mode, StepFlops};
use mgdt::{Config, Weights};
use mtro_engine::mgdt_packed::{PackedModel, Precision};
use mtro_engine::Engine;
use serde_json::{json, Value};

/// Size of the random model `--weights random` and `--save-random` make.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum RandomSize {
    /// d_model 128, 2 layers (`mgdt::Config::tiny`).
    Tiny,
    /// The released architecture, about 200M parameters (`mgdt::Config::released`).
    #[value(name = "200m")]
    Full,
}

impl RandomSize {
    fn config(self) -> Config {
        match self {
            RandomSize::Tiny => Config::tiny(),
            RandomSize::Full => Config::released(),
        }
    }

    fn name(self) -> &'static str {
        match self {
            RandomSize::Tiny => "tiny",
            RandomSize::Full => "200m",
        }
    }
}

/// Times full MGDT agent steps (Engine::decide) per batch size and matmul mode.
#[derive(Parser, Debug)]
#[command(
    name = "mgdt-bench",
    version,
    about = "Per-step latency of the full MGDT agent step (Engine::decide) per batch size and matmul mode"
)]
#[command(group(ArgGroup::new("source").required(true).args(["weights", "save_random"])))]
struct Args {
    /// Weights to time: a safetensors file (tools/convert_checkpoint.py or
    /// --save-random output), or `random` for random weights of --random-size.
    #[arg(long, value_name = "PATH|random")]
    weights: Option<String>,
    /// Write random weights of --random-size (and --seed) to PATH and exit,
    /// so another program (tools/bench_reference.py) can time the same weights.
    #[arg(long, value_name = "PATH")]
    save_random: Option<PathBuf>,
    /// Size of the random model (only with `--weights random` or --save-random).
    #[arg(long, value_enum, value_name = "tiny|200m")]
    random_size: Option<RandomSize>,
    /// Seed of the random weights, frames and draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Batch sizes (episodes per engine call), comma-separated.
    #[arg(long, default_value = "1", value_parser = parse_batches)]
    batch: Batches,
    /// Matmul modes, comma-separated: exact (packed f32), fast (packed bf16,
    /// AMX where present), int8 (packed W8A8 blocks), candle (candle's own
    /// matmul, the plain baseline).
    #[arg(long, default_value = "exact,fast", value_parser = parse_modes)]
    mode: Modes,
    /// Timed steps per (mode, batch).
    #[arg(long, default_value_t = 20, value_parser = parse_steps)]
    steps: usize,
    /// Untimed steps before the timed ones (first-touch of buffers, caches, thread start-up).
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Matmul worker threads of the packed modes (0: one per core). For
    /// `candle` mode a non-zero value sets RAYON_NUM_THREADS, candle's own knob.
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Game whose action set and strategy the agents use.
    #[arg(long, default_value = "Breakout")]
    game: String,
    /// Also write the results as JSON to this file.
    #[arg(long, value_name = "OUT")]
    json: Option<PathBuf>,
    /// After the timings, compare the fast and the int8 modes against the
    /// exact mode on this many pseudo-random windows of the same weights
    /// (max abs logit error, KL of the return and action distributions); 0
    /// skips it.
    #[arg(long, default_value_t = 0, value_name = "WINDOWS")]
    accuracy: usize,
}

#[derive(Debug, Clone)]
struct Batches(Vec<usize>);

#[derive(Debug, Clone)]
struct Modes(Vec<Mode>);

fn parse_batches(s: &str) -> std::result::Result<Batches, String> {
    let mut out = Vec::new();
    for part in s.split(',') {
        match part.trim().parse::<usize>() {
            Ok(b) if b >= 1 => out.push(b),
            _ => {
                let want = "expected comma-separated batch sizes >= 1 (e.g. 1,8,32)";
                return Err(format!("{want}, found {part:?} in {s:?}"));
            }
        }
    }
    Ok(Batches(out))
}

fn parse_modes(s: &str) -> std::result::Result<Modes, String> {
    let mut out = Vec::new();
    for part in s.split(',') {
        match Mode::parse(part.trim()) {
            Some(m) if !out.contains(&m) => out.push(m),
            Some(_) => return Err(format!("mode {part:?} is listed twice in {s:?}")),
            None => {
                let want = "expected comma-separated modes from exact, fast, int8, candle";
                return Err(format!("{want}; found {part:?} in {s:?}"));
            }
        }
    }
    Ok(Modes(out))
}

fn parse_steps(s: &str) -> std::result::Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!(
            "expected a number of timed steps >= 1, found {s:?}"
        )),
    }
}

fn main() {
    mtro_cli::exit_on_error(run(Args::parse()));
}

/// Where the weights of every mode come from.
enum Source {
    File(PathBuf),
    Random(RandomSize),
}

impl Source {
    fn load(&self, seed: u64) -> Result<Weights> {
        match self {
            Source::File(p) => {
                Weights::load(p).with_context(|| format!("--weights {}", p.display()))
            }
            Source::Random(size) => Ok(Weights::random(&size.config(), seed)?),
        }
    }

    fn describe(&self, seed: u64) -> String {
        match self {
            Source::File(p) => p.display().to_string(),
            Source::Random(size) => format!("random {} weights, seed {seed}", size.name()),
        }
    }
}

fn run(args: Args) -> Result<()> {
    if let Some(path) = &args.save_random {
        let size = args.random_size.unwrap_or(RandomSize::Full);
        Weights::random(&size.config(), args.seed)?
            .save(path)
            .with_context(|| format!("--save-random {}", path.display()))?;
        eprintln!(
            "mgdt-bench: wrote random {} weights (seed {}) to {}",
            size.name(),
            args.seed,
            path.display()
        );
        return Ok(());
    }
    let weights_arg = args.weights.as_deref().unwrap_or_default();
    let source = if weights_arg == "random" {
        Source::Random(args.random_size.unwrap_or(RandomSize::Full))
    } else {
        if args.random_size.is_some() {
            bail!("--random-size only applies to `--weights random` or --save-random, but --weights is the file {weights_arg:?}");
        }
        let p = PathBuf::from(weights_arg);
        if !p.is_file() {
            bail!("--weights {weights_arg}: expected a safetensors file or `random`, found no such file");
        }
        Source::File(p)
    };
    if let Some(out) = &args.json {
        // Fail before the (long) measurement, not after it.
        check_writable(out).with_context(|| format!("--json {}", out.display()))?;
    }
    if args.threads > 0 && args.mode.0.contains(&Mode::Candle) {
        // Read by candle at every matmul; set before any worker exists.
        std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string());
    }

    let cpu = mgdt_kernels::cpu_features();
    let machine = machine_info();
    let mut config: Option<Config> = None;
    let mut results = Vec::new();
    let mut rows = Vec::new();
    for &mode in &args.mode.0 {
        // Each mode's peak RSS is its own: load, pack and run from a clean mark.
        let per_mode_peak = measure::reset_peak_rss();
        let setup = Instant::now();
        let weights = source.load(args.seed)?;
        let engine = Engine::with_backend(&weights, mode.backend(args.threads))
            .with_context(|| format!("building the {} engine", mode.name()))?;
        drop(weights);
        let setup_s = setup.elapsed().as_secs_f64();
        let c = engine.config().clone();
        let kernel = measure::kernel_name(&engine);
        let threads = effective_threads(mode, args.threads);
        for &batch in &args.batch.0 {
            let times = measure::time_steps(
                &engine,
                &args.game,
                batch,
                args.warmup,
                args.steps,
                args.seed,
            )
            .with_context(|| format!("mode {}, batch {batch}", mode.name()))?;
            let s = times.summary(&c);
            let peak = measure::peak_rss_mib();
            rows.push(format_row(mode, &kernel, batch, &s, peak));
            eprintln!("{}", rows.last().expect("just pushed"));
            results.push(json!({
                "mode": mode.name(),
                "kernel": kernel,
                "threads": threads,
                "batch": batch,
                "steps": args.steps,
                "warmup": args.warmup,
                "p50_ms": s.p50_ms,
                "p90_ms": s.p90_ms,
                "p99_ms": s.p99_ms,
                "mean_ms": s.mean_ms,
                "min_ms": s.min_ms,
                "max_ms": s.max_ms,
                "env_steps_per_s": s.env_steps_per_s,
                "gflop_per_step": s.gflop_per_step,
                "gflops_per_s": s.gflops_per_s,
                "peak_rss_mib": peak,
                "peak_rss_scope": if per_mode_peak { "this mode" } else { "whole process so far" },
                "rss_mib": measure::rss_mib(),
                "setup_s": setup_s,
                "load_average": load_average(),
                "step_ms": times.ms,
            }));
        }
        config = Some(c);
    }
    let c = config.context("no mode was run")?;
    let flops = StepFlops::for_config(&c);
    let accuracy = if args.accuracy > 0 {
        let weights = source.load(args.seed)?;
        let model = |precision: Precision| {
            PackedModel::new(&weights, precision, args.threads)
                .with_context(|| format!("building the {precision} model for --accuracy"))
        };
        let exact = model(Precision::F32)?;
        let mut out = Vec::new();
        for (name, precision) in [("fast", Precision::Bf16), ("int8", Precision::Int8)] {
            let other = model(precision)?;
            let a = measure::accuracy(&exact, &other, args.accuracy, args.seed)
                .with_context(|| format!("--accuracy ({name})"))?;
            out.push((name, a));
        }
        drop(weights);
        Some(out)
    } else {
        None
    };

    println!(
        "mgdt-bench: {} (d_model {}, {} layers, {:.1}M parameters), game {}, {} timed steps after {} warm-up",
        source.describe(args.seed),
        c.d_model,
        c.num_layers,
        c.num_parameters() as f64 / 1e6,
        args.game,
        args.steps,
        args.warmup
    );
    println!(
        "machine: {} ({} logical CPUs), load average at start {}",
        machine["cpu_model"].as_str().unwrap_or("?"),
        machine["logical_cpus"],
        machine["load_average"]
    );
    println!("cpu: {cpu}");
    println!(
        "work per window and step: {:.2} GFLOP matmul + {:.3} GFLOP attention",
        flops.matmul / 1e9,
        flops.attention / 1e9
    );
    println!("{}", header());
    for r in &rows {
        println!("{r}");
    }
    for (name, a) in accuracy.iter().flatten() {
        println!(
            "{name} vs exact on {} windows: max abs logit error return {:.2e}, action {:.2e}; \
             max KL(exact || {name}): return softmax {:.2e}, action softmax {:.2e}, \
             top-50% action distribution {:.2e} (kept sets differ in {} of {} windows)",
            a.windows,
            a.max_abs_return_logit,
            a.max_abs_action_logit,
            a.max_kl_return,
            a.max_kl_action,
            a.max_kl_action_top50,
            a.top50_set_differs,
            a.windows
        );
    }

    if let Some(out) = &args.json {
        let doc = json!({
            "tool": "mgdt-bench",
            "version": env!("CARGO_PKG_VERSION"),
            "unix_time": std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0),
            "machine": machine,
            "cpu_features": {
                "avx512f": cpu.avx512f,
                "avx512_bf16": cpu.avx512_bf16,
                "amx_bf16": cpu.amx_bf16,
                "amx_permitted": cpu.amx_permitted,
                "f32_kernel": cpu.f32_kernel.name(),
                "bf16_kernel": cpu.bf16_kernel.name(),
                "int8_kernel": cpu.int8_kernel.name(),
                "summary": cpu.to_string(),
            },
            "model": {
                "source": source.describe(args.seed),
                "parameters": c.num_parameters(),
                "config": c,
            },
            "flops_per_window": {
                "matmul": flops.matmul,
                "attention": flops.attention,
                "total": flops.total(),
            },
            "game": args.game,
            "seed": args.seed,
            "results": results,
            "fast_vs_exact": accuracy.as_ref().map(|a| &a[0].1),
            "int8_vs_exact": accuracy.as_ref().map(|a| &a[1].1),
        });
        let text = serde_json::to_string_pretty(&doc)?;
        mtro_cli::write_atomic(out, text.as_bytes())
            .with_context(|| format!("--json {}", out.display()))?;
        eprintln!("mgdt-bench: wrote {}", out.display());
    }
    Ok(())
}

fn check_writable(out: &Path) -> Result<()> {
    let dir = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        bail!(
            "expected an existing directory to write into, found no directory {}",
            dir.display()
        );
    }
    Ok(())
}

fn effective_threads(mode: Mode, threads: usize) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    match (mode, threads) {
        (Mode::Candle, 0) => std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|&n| n > 0)
            .unwrap_or(cores),
        (_, 0) => cores,
        (_, t) => t,
    }
}

fn header() -> String {
    format!(
        "{:<7} {:<13} {:>5} {:>9} {:>9} {:>9} {:>12} {:>8} {:>9} {:>10}",
        "mode",
        "kernel",
        "batch",
        "p50 ms",
        "p90 ms",
        "p99 ms",
        "env-steps/s",
        "GFLOP",
        "GFLOP/s",
        "peak MiB"
    )
}

fn format_row(
    mode: Mode,
    kernel: &str,
    batch: usize,
    s: &measure::Summary,
    peak: Option<f64>,
) -> String {
    format!(
        "{:<7} {:<13} {:>5} {:>9.2} {:>9.2} {:>9.2} {:>12.2} {:>8.2} {:>9.1} {:>10}",
        mode.name(),
        kernel,
        batch,
        s.p50_ms,
        s.p90_ms,
        s.p99_ms,
        s.env_steps_per_s,
        s.gflop_per_step,
        s.gflops_per_s,
        peak.map_or_else(|| "n/a".to_string(), |p| format!("{p:.0}"))
    )
}

/// The CPU model name, logical CPUs and load average, as far as Linux tells.
fn machine_info() -> Value {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    json!({
        "cpu_model": model,
        "logical_cpus": std::thread::available_parallelism().map_or(1, |n| n.get()),
        "load_average": load_average(),
    })
}

/// The 1, 5 and 15 minute load averages (`/proc/loadavg`), where Linux has them.
fn load_average() -> Option<[f64; 3]> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    let v: Vec<f64> = s
        .split_whitespace()
        .take(3)
        .filter_map(|x| x.parse().ok())
        .collect();
    Some([*v.first()?, *v.get(1)?, *v.get(2)?])
}
