//! `cargo bench --bench step`: per-step latency of the full agent step
//! ([`Engine::decide`]: both model passes, the target-return draw, the action
//! draw) for the tiny model and for full-size (200M) random weights, at batch
//! 1 and batched, in exact and fast mode, with the plain candle baseline in
//! the same run. Plain `std::time`, no harness; the measurement is the one
//! `mgdt-bench` uses (the same source file).
//!
//! Knobs (environment variables, all optional):
//!
//! - `MGDT_BENCH_SIZES`   sizes to run, default `tiny,200m`;
//! - `MGDT_BENCH_BATCHES` batch sizes, default `1,8,32`;
//! - `MGDT_BENCH_MODES`   modes, default `exact,fast,candle`;
//! - `MGDT_BENCH_STEPS_TINY` timed steps per tiny configuration, default 20;
//! - `MGDT_BENCH_STEPS_200M` timed steps per 200M configuration: one number
//!   for every batch, or `b:n` pairs (default `1:5,8:3,32:2`, so the whole run
//!   stays within a few minutes on 2 cores);
//! - `MGDT_BENCH_WARMUP`  untimed steps first, default 1.
//!
//! A trailing argument filters configurations by label (`cargo bench --bench
//! step -- 200m/fast`). Run without `--bench` (as `cargo test --all-targets`
//! does) it only smoke-runs the tiny model for one step per mode.

#[allow(dead_code)]
#[path = "../crates/cli/src/bin/mgdt-bench/measure.rs"]
mod measure;

use std::time::Instant;

use measure::Mode;
use mgdt::{Config, Weights};
use mtro_engine::Engine;

type BoxError = Box<dyn std::error::Error>;

fn env_or(name: &str, default: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| default.to_string())
}

fn parse_list<T>(
    name: &str,
    value: &str,
    parse: impl Fn(&str) -> Option<T>,
) -> Result<Vec<T>, BoxError> {
    value
        .split(',')
        .map(|p| {
            parse(p.trim()).ok_or_else(|| format!("{name}: cannot read {p:?} in {value:?}").into())
        })
        .collect()
}

/// Timed steps for a 200M configuration of batch `batch`.
fn steps_200m(spec: &str, batch: usize) -> Result<usize, BoxError> {
    if let Ok(n) = spec.trim().parse::<usize>() {
        return Ok(n.max(1));
    }
    let mut fallback = None;
    for pair in spec.split(',') {
        let (b, n) = pair.split_once(':').ok_or_else(|| {
            format!("MGDT_BENCH_STEPS_200M: expected N or b:n pairs, found {pair:?}")
        })?;
        let (b, n): (usize, usize) = (
            b.trim()
                .parse()
                .map_err(|_| format!("MGDT_BENCH_STEPS_200M: bad batch in {pair:?}"))?,
            n.trim()
                .parse()
                .map_err(|_| format!("MGDT_BENCH_STEPS_200M: bad count in {pair:?}"))?,
        );
        if b == batch {
            return Ok(n.max(1));
        }
        // Batches not listed use the count of the nearest smaller listed batch.
        if b < batch {
            fallback = Some(n.max(1));
        }
    }
    Ok(fallback.unwrap_or(1))
}

fn main() -> Result<(), BoxError> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let bench = args.iter().any(|a| a == "--bench");
    let filter = args.iter().find(|a| !a.starts_with('-')).cloned();

    let (sizes, batches, modes, warmup) = if bench {
        (
            parse_list(
                "MGDT_BENCH_SIZES",
                &env_or("MGDT_BENCH_SIZES", "tiny,200m"),
                |s| match s {
                    "tiny" | "200m" => Some(s.to_string()),
                    _ => None,
                },
            )?,
            parse_list(
                "MGDT_BENCH_BATCHES",
                &env_or("MGDT_BENCH_BATCHES", "1,8,32"),
                |s| s.parse::<usize>().ok().filter(|&b| b > 0),
            )?,
            parse_list(
                "MGDT_BENCH_MODES",
                &env_or("MGDT_BENCH_MODES", "exact,fast,candle"),
                Mode::parse,
            )?,
            env_or("MGDT_BENCH_WARMUP", "1").parse::<usize>()?,
        )
    } else {
        // `cargo test --all-targets` runs this binary without `--bench`: prove
        // it works, quickly.
        (vec!["tiny".to_string()], vec![1, 2], Mode::ALL.to_vec(), 0)
    };
    let steps_tiny: usize = if bench {
        env_or("MGDT_BENCH_STEPS_TINY", "20").parse()?
    } else {
        1
    };
    let steps_big = env_or("MGDT_BENCH_STEPS_200M", "1:5,8:3,32:2");

    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "step bench: {} logical CPUs, load average {}",
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "{:<24} {:<13} {:>6} {:>9} {:>9} {:>9} {:>12} {:>9}",
        "config", "kernel", "steps", "p50 ms", "p90 ms", "p99 ms", "env-steps/s", "GFLOP/s"
    );
    let total = Instant::now();
    for size in &sizes {
        let config = if size == "tiny" {
            Config::tiny()
        } else {
            Config::released()
        };
        let weights = Weights::random(&config, 0)?;
        for &mode in &modes {
            let wanted = |b: usize| {
                let label = format!("{size}/{}/b{b}", mode.name());
                filter.as_ref().is_none_or(|f| label.contains(f.as_str()))
            };
            if !batches.iter().any(|&b| wanted(b)) {
                continue;
            }
            let engine = Engine::with_backend(&weights, mode.backend(0))?;
            let kernel = measure::kernel_name(&engine);
            for &batch in &batches {
                if !wanted(batch) {
                    continue;
                }
                let steps = if size == "tiny" {
                    steps_tiny.max(1)
                } else {
                    steps_200m(&steps_big, batch)?
                };
                let times = measure::time_steps(&engine, "Breakout", batch, warmup, steps, 0)?;
                let s = times.summary(&config);
                println!(
                    "{:<24} {:<13} {:>6} {:>9.2} {:>9.2} {:>9.2} {:>12.2} {:>9.1}",
                    format!("{size}/{}/b{batch}", mode.name()),
                    kernel,
                    steps,
                    s.p50_ms,
                    s.p90_ms,
                    s.p99_ms,
                    s.env_steps_per_s,
                    s.gflops_per_s
                );
            }
        }
    }
    println!(
        "step bench: done in {:.1} s, peak RSS {} MiB",
        total.elapsed().as_secs_f64(),
        measure::peak_rss_mib().map_or_else(|| "n/a".into(), |p| format!("{p:.0}"))
    );
    Ok(())
}
