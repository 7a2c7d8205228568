//! The measurement behind `mgdt-bench` and `cargo bench --bench step`: one
//! full agent step ([`Engine::decide`]: both model passes, the target-return
//! draw, the action draw) timed over a batch of moving windows, with the
//! FLOPs that step really performs and the process's peak memory.
//!
//! Shared by the binary and the workspace bench (the bench includes this file
//! with `#[path]`), so both report the same numbers the same way.

use std::time::Instant;

use mgdt::Config;
use mtro_engine::mgdt_packed::PackedModel;
use mtro_engine::rollout::window::Window;
use mtro_engine::{
    AgentSpec, Engine, MatmulBackend, PolicyState, Precision, StrategyKind, StrategySpec,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// How the engine's weight matmuls run in one measured configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Packed f32 kernels: the reference's numbers (the engine's default).
    Exact,
    /// Packed bf16 weights and activations with f32 accumulation (AMX where present).
    Fast,
    /// Packed int8 (W8A8) transformer blocks: int8 weights per output
    /// channel, int8 activations per row, exact i32 sums.
    Int8,
    /// candle's own matmul on the weights as stored: the plain baseline.
    Candle,
}

impl Mode {
    /// Every mode, in the order tables list them.
    pub const ALL: [Mode; 4] = [Mode::Exact, Mode::Fast, Mode::Int8, Mode::Candle];

    /// The name used on the command line and in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Exact => "exact",
            Mode::Fast => "fast",
            Mode::Int8 => "int8",
            Mode::Candle => "candle",
        }
    }

    /// Parses a command-line name (`exact`, `fast`, `int8`, `candle`).
    pub fn parse(s: &str) -> Option<Mode> {
        Mode::ALL.into_iter().find(|m| m.name() == s)
    }

    /// The model backend of this mode with `threads` matmul workers (0: all
    /// cores). candle sizes its own pool (`RAYON_NUM_THREADS`), so `threads`
    /// does not reach it.
    pub fn backend(self, threads: usize) -> MatmulBackend {
        match self {
            Mode::Exact => MatmulBackend::Packed {
                precision: Precision::F32,
                threads,
            },
            Mode::Fast => MatmulBackend::Packed {
                precision: Precision::Bf16,
                threads,
            },
            Mode::Int8 => MatmulBackend::Packed {
                precision: Precision::Int8,
                threads,
            },
            Mode::Candle => MatmulBackend::Candle,
        }
    }
}

/// Floating-point operations of one agent step for ONE window (multiply the
/// totals by the batch size), counted from the rows each pass really computes.
///
/// Per pass with `n` query rows, `p` cached prefix rows (keys = `p + n`),
/// `e` patch rows to embed, `d` = d_model, `a` = heads x key_size, `m` = 4d,
/// `L` blocks, `h` heads, `k` = key_size:
///
/// - patch embedding: `2 e (patch_size^2 channels) d`;
/// - blocks `0..L-1`: `2n(3da) + 2n(ad) + 2n(2dm)` matmul,
///   `2 * 2 h n (p+n) k` attention (scores and weighted values; the engine
///   computes every query-key product and masks afterwards, so masked pairs
///   are counted too);
/// - last block: keys and values of all `n` rows (the other pass or the head
///   needs them) `2n(2da)`, but query, attention, output projection and MLP
///   for the one row the head reads: `2(da) + 2(ad) + 2(2dm)` and
///   `2 * 2 h (p+n) k`;
/// - the head on that row: `2 d outputs`.
///
/// Pass 1 runs the first timestep's `P` patch rows (`p = 0`, `e = P`); pass 2
/// runs `mgdt::TokenLayout::second_pass_slots` (`p = P`, `e = (T-1) P`). LayerNorm,
/// softmax, GELU, bias adds and embedding lookups are not counted (O(n d)).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StepFlops {
    /// FLOPs of the weight matmuls (patch embedding, projections, MLPs, heads).
    pub matmul: f64,
    /// FLOPs of the attention scores and weighted sums.
    pub attention: f64,
}

impl StepFlops {
    /// Counts one window's step for `c` (see the type's docs for the formula).
    pub fn for_config(c: &Config) -> StepFlops {
        let layout = mgdt::TokenLayout::new(c);
        let p_rows = layout.first_pass_slots().len();
        let second = layout.second_pass_slots().len();
        let (a1, t1) = pass_flops(c, p_rows, 0, p_rows, c.num_returns);
        let (a2, t2) = pass_flops(
            c,
            second,
            p_rows,
            (c.window - 1) * c.num_patches(),
            c.num_actions,
        );
        StepFlops {
            matmul: a1 + a2,
            attention: t1 + t2,
        }
    }

    /// Matmul plus attention FLOPs.
    pub fn total(&self) -> f64 {
        self.matmul + self.attention
    }
}

/// (matmul, attention) FLOPs of one pass; see [`StepFlops`].
fn pass_flops(
    c: &Config,
    n: usize,
    prefix: usize,
    embed_rows: usize,
    head_out: usize,
) -> (f64, f64) {
    let (d, a, m) = (c.d_model as f64, c.attn_size() as f64, c.mlp_size() as f64);
    let (n, keys) = (n as f64, (prefix + n) as f64);
    let (h, k) = (c.num_heads as f64, c.key_size as f64);
    let patch_in = (c.patch_size * c.patch_size * c.image_channels) as f64;
    let full_blocks = c.num_layers.saturating_sub(1) as f64;
    let per_row = 2.0 * (3.0 * d * a + a * d + 2.0 * d * m);
    let mut matmul = 2.0 * embed_rows as f64 * patch_in * d + full_blocks * n * per_row;
    let mut attention = full_blocks * 4.0 * h * n * keys * k;
    if c.num_layers > 0 {
        matmul += n * 2.0 * (2.0 * d * a) + 2.0 * (d * a + a * d + 2.0 * d * m);
        attention += 4.0 * h * keys * k;
    }
    matmul += 2.0 * d * head_out as f64;
    (matmul, attention)
}

/// Percentile of sorted samples by the nearest-rank rule: the smallest sample
/// with at least `q`% of the samples at or below it (so with fewer than 100
/// samples p99 is the maximum).
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((q / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// A `VmHWM`/`VmRSS`-style field of `/proc/self/status` in MiB (Linux only).
fn proc_status_mib(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kib: f64 = line[field.len()..]
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib / 1024.0)
}

/// Peak resident memory of this process (`VmHWM`) in MiB, where Linux reports it.
pub fn peak_rss_mib() -> Option<f64> {
    proc_status_mib("VmHWM:")
}

/// Current resident memory (`VmRSS`) in MiB, where Linux reports it.
pub fn rss_mib() -> Option<f64> {
    proc_status_mib("VmRSS:")
}

/// Resets the peak-RSS mark to the current RSS (`echo 5 > /proc/self/clear_refs`),
/// so each mode's peak is its own; false where the kernel does not allow it
/// (then the peaks are cumulative over the run).
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// The timed steps of one (engine, batch) configuration.
#[derive(Debug, Clone)]
pub struct StepTimes {
    /// Batch size: windows per `Engine::decide` call.
    pub batch: usize,
    /// Wall-clock milliseconds of each timed step, in run order.
    pub ms: Vec<f64>,
}

/// Summary statistics of [`StepTimes`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Median step time (ms).
    pub p50_ms: f64,
    /// 90th percentile (ms, nearest rank).
    pub p90_ms: f64,
    /// 99th percentile (ms, nearest rank).
    pub p99_ms: f64,
    /// Mean step time (ms).
    pub mean_ms: f64,
    /// Fastest step (ms).
    pub min_ms: f64,
    /// Slowest step (ms).
    pub max_ms: f64,
    /// Environment steps per second: batch / mean step time.
    pub env_steps_per_s: f64,
    /// FLOPs one step performs for the whole batch (GFLOP).
    pub gflop_per_step: f64,
    /// Achieved rate: FLOPs per step / mean step time (GFLOP/s).
    pub gflops_per_s: f64,
}

impl StepTimes {
    /// Percentiles, throughput and achieved FLOP rate for a model of `c`.
    pub fn summary(&self, c: &Config) -> Summary {
        let mut s = self.ms.clone();
        s.sort_by(f64::total_cmp);
        let mean = s.iter().sum::<f64>() / s.len().max(1) as f64;
        let gflop = StepFlops::for_config(c).total() * self.batch as f64 / 1e9;
        Summary {
            p50_ms: percentile(&s, 50.0),
            p90_ms: percentile(&s, 90.0),
            p99_ms: percentile(&s, 99.0),
            mean_ms: mean,
            min_ms: s.first().copied().unwrap_or(f64::NAN),
            max_ms: s.last().copied().unwrap_or(f64::NAN),
            env_steps_per_s: self.batch as f64 / (mean / 1e3),
            gflop_per_step: gflop,
            gflops_per_s: gflop / (mean / 1e3),
        }
    }
}

/// Bytes of one model frame (84 x 84 grayscale).
const FRAME_LEN: usize = mtro_engine::rollout::preprocess::MODEL_FRAME_LEN;
/// Distinct pseudo-random frames cycled through; enough that consecutive
/// steps and neighbouring windows never see the same frame.
const FRAME_POOL: usize = 67;

/// Runs `warmup` untimed then `steps` timed full agent steps of `engine` on
/// `batch` windows (game `game`, strategy `mgdt`).
///
/// Each window starts from its own frame and, after every step, receives the
/// action the engine chose, a pseudo-random reward (a reward of one about
/// every 16 steps) and the next frame of a fixed pseudo-random sequence
/// (seeded by `seed`), so the window moves as in an episode: after the first
/// step the engine's next-step first-pass cache hits, as it does mid-episode.
/// Only `Engine::decide` is timed; the window updates happen between the
/// timed calls.
pub fn time_steps(
    engine: &Engine,
    game: &str,
    batch: usize,
    warmup: usize,
    steps: usize,
    seed: u64,
) -> mtro_engine::Result<StepTimes> {
    let t = engine.config().window;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pool: Vec<Vec<u8>> = (0..FRAME_POOL)
        .map(|_| (0..FRAME_LEN).map(|_| rng.random::<u8>()).collect())
        .collect();
    let mut windows = Vec::with_capacity(batch);
    let mut states: Vec<PolicyState> = Vec::with_capacity(batch);
    for i in 0..batch {
        let mut w = Window::new(t)?;
        w.reset(&pool[i % FRAME_POOL])?;
        windows.push(w);
        let spec = AgentSpec::new(game, StrategySpec::builtin(StrategyKind::Mgdt))
            .with_seed(seed + i as u64);
        states.push(engine.policy_state(&spec)?);
    }
    let mut ms = Vec::with_capacity(steps);
    for step in 0..warmup + steps {
        let decisions = {
            let wr: Vec<&Window> = windows.iter().collect();
            let mut sr: Vec<&mut PolicyState> = states.iter_mut().collect();
            let start = Instant::now();
            let d = engine.decide(&wr, &mut sr)?;
            let elapsed = start.elapsed().as_secs_f64() * 1e3;
            if step >= warmup {
                ms.push(elapsed);
            }
            d
        };
        for (i, (w, d)) in windows.iter_mut().zip(&decisions).enumerate() {
            let reward = if rng.random_range(0..16) == 0 {
                1.0
            } else {
                0.0
            };
            states[i].observe_reward(reward);
            let next = &pool[(step * batch + i + batch + 1) % FRAME_POOL];
            w.push(d.action.full, reward, next)?;
        }
    }
    Ok(StepTimes { batch, ms })
}

/// The kernel the engine's transformer matmuls run on (`candle` when unpacked).
pub fn kernel_name(engine: &Engine) -> String {
    engine
        .kernel()
        .map_or_else(|| "candle".to_string(), |k| k.to_string())
}

/// How far a faster mode's (fast or int8) numbers are from the exact mode's
/// on the same weights and windows (the two policy passes the engine runs).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Accuracy {
    /// Windows compared.
    pub windows: usize,
    /// Max abs difference of the first pass's return logits.
    pub max_abs_return_logit: f64,
    /// Max abs difference of the second pass's action logits.
    pub max_abs_action_logit: f64,
    /// Max KL(exact || other mode) of the return softmax (nats).
    pub max_kl_return: f64,
    /// Max KL(exact || other mode) of the action softmax (nats).
    pub max_kl_action: f64,
    /// Max KL of the sampled action distribution (top 50% of the logits,
    /// as the reference samples) over the windows where both modes keep the
    /// same actions.
    pub max_kl_action_top50: f64,
    /// Windows where the top-50% filter keeps different actions (two logits
    /// straddle the median within the mode's error; their KL is infinite).
    pub top50_set_differs: usize,
}

fn softmax(x: &[f32]) -> Vec<f64> {
    let m = x
        .iter()
        .map(|&v| f64::from(v))
        .fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = x.iter().map(|&v| (f64::from(v) - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from((x - y).abs()))
        .fold(0.0, f64::max)
}

/// Runs both policy passes of `exact` and `fast` (the same weights) on
/// `windows` pseudo-random windows (frames, actions, rewards and the
/// timestep-0 target return drawn from `seed`) and compares what they give.
pub fn accuracy(
    exact: &PackedModel,
    fast: &PackedModel,
    windows: usize,
    seed: u64,
) -> anyhow::Result<Accuracy> {
    let c = exact.config();
    let t = c.window;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_acc0);
    let mut acc = Accuracy {
        windows,
        max_abs_return_logit: 0.0,
        max_abs_action_logit: 0.0,
        max_kl_return: 0.0,
        max_kl_action: 0.0,
        max_kl_action_top50: 0.0,
        top50_set_differs: 0,
    };
    let rows = |t: &candle_core::Tensor| -> anyhow::Result<Vec<f32>> {
        Ok(t.flatten_all()?.to_vec1::<f32>()?)
    };
    for _ in 0..windows {
        let obs: Vec<u8> = (0..t * c.frame_len()).map(|_| rng.random::<u8>()).collect();
        let actions: Vec<i32> = (0..t)
            .map(|_| rng.random_range(0..c.num_actions as i32))
            .collect();
        let rewards: Vec<f32> = (0..t)
            .map(|_| {
                if rng.random_range(0..4) == 0 {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        let target = rng.random_range(c.return_min..c.return_max());
        let returns = vec![target; t];
        let x = mgdt::Inputs {
            batch: 1,
            observations: &obs,
            returns: &returns,
            actions: &actions,
            rewards: &rewards,
        };
        let frame0 = &obs[..c.frame_len()];
        let (fe, ff) = (exact.first_pass(1, frame0)?, fast.first_pass(1, frame0)?);
        let (re, rf) = (rows(&fe.return_logits)?, rows(&ff.return_logits)?);
        acc.max_abs_return_logit = acc.max_abs_return_logit.max(max_abs(&re, &rf));
        let kl_ret = mtro::strategy::kl_divergence(&softmax(&re), &softmax(&rf));
        acc.max_kl_return = acc.max_kl_return.max(kl_ret);
        let ae = rows(&exact.second_pass(&x, &fe)?)?;
        let af = rows(&fast.second_pass(&x, &ff)?)?;
        acc.max_abs_action_logit = acc.max_abs_action_logit.max(max_abs(&ae, &af));
        let kl_act = mtro::strategy::kl_divergence(&softmax(&ae), &softmax(&af));
        acc.max_kl_action = acc.max_kl_action.max(kl_act);
        let to64 = |p: Vec<f32>| p.into_iter().map(f64::from).collect::<Vec<f64>>();
        let pe = to64(mtro::action::action_distribution(&ae, 1.0, 50.0)?);
        let pf = to64(mtro::action::action_distribution(&af, 1.0, 50.0)?);
        if pe.iter().zip(&pf).any(|(a, b)| (*a > 0.0) != (*b > 0.0)) {
            acc.top50_set_differs += 1;
        } else {
            let kl = mtro::strategy::kl_divergence(&pe, &pf);
            acc.max_kl_action_top50 = acc.max_kl_action_top50.max(kl);
        }
    }
    Ok(acc)
}
