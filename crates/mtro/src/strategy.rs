//! The target-return strategies: the [`TargetReturnStrategy`] trait, the
//! per-step [`Target`] it returns, the parameters, and the registry that
//! builds every strategy of the MTRO paper's Table 1 (plus `notebook` and
//! `fixed`) by name.

use std::fmt;
use std::str::FromStr;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::logspace::{add_weighted, exp_all, log_normalise, safe_ln, tempered_log_softmax};
use crate::stats::OfflineStats;
use crate::{Error, ReturnGrid};

/// The names the registry knows, in the order of the paper's table, then the extras.
pub const STRATEGY_NAMES: &[&str] = &[
    "mgdt",
    "naive",
    "mtro-no-barp",
    "mtro-no-derd",
    "mtro",
    "notebook",
    "fixed",
];

/// One step's output of a strategy: the model's (tempered) return
/// distribution and the target distribution to sample the target return
/// from, plus what the trace records about how it was made.
///
/// All vectors have one entry per return class (`p[k]` is return
/// `return_min + k`). Probabilities are `f64`; `p_target` sums to 1 up to
/// rounding and `log_p_target` is its log (`-inf` where it is 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// The return of class 0.
    pub return_min: i32,
    /// P_model: softmax of the return inverse temperature times the logits.
    pub p_model: Vec<f64>,
    /// The normalised log target distribution.
    pub log_p_target: Vec<f64>,
    /// `exp(log_p_target)`: the distribution that is sampled from.
    pub p_target: Vec<f64>,
    /// The BARP weight used at this step (`Some(1.0)` during the first `l`
    /// steps); `None` for strategies without BARP.
    pub alpha: Option<f64>,
    /// The KL divergence (nats) that `alpha` came from; `None` before step
    /// `l + 1` and for strategies without BARP.
    pub kl: Option<f64>,
    /// True where the strategy's distribution had no finite entry and the
    /// spec's fallback to `mgdt` was taken for this step.
    pub fallback: bool,
}

impl Target {
    /// Builds a target from unnormalised log-weights (normalised here with
    /// log-sum-exp). For user-written strategies: errors when the weights
    /// have no finite entry or a NaN/`+inf`, or when the lengths differ.
    pub fn from_log_weights(
        return_min: i32,
        p_model: Vec<f64>,
        mut log_weights: Vec<f64>,
        alpha: Option<f64>,
        kl: Option<f64>,
        fallback: bool,
    ) -> Result<Target, Error> {
        if p_model.len() != log_weights.len() {
            return Err(Error::LogitsLength {
                what: "target log-weights",
                expected: p_model.len(),
                found: log_weights.len(),
            });
        }
        if let Some((i, v)) = log_weights
            .iter()
            .enumerate()
            .find(|(_, v)| v.is_nan() || **v == f64::INFINITY)
        {
            return Err(Error::InvalidDistribution {
                reason: format!("log-weight {i} is {v}"),
            });
        }
        if !log_normalise(&mut log_weights) {
            return Err(Error::InvalidDistribution {
                reason: "every log-weight is -inf".into(),
            });
        }
        let p_target = exp_all(&log_weights);
        Ok(Target {
            return_min,
            p_model,
            log_p_target: log_weights,
            p_target,
            alpha,
            kl,
            fallback,
        })
    }

    /// Draws one return class from `p_target` (see [`crate::sampling::sample_index`]).
    pub fn sample_class<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<usize, Error> {
        crate::sampling::sample_index(&self.p_target, rng)
    }

    /// Draws one target RETURN: the sampled class plus `return_min`.
    pub fn sample_return<R: Rng + ?Sized>(&self, rng: &mut R) -> Result<i32, Error> {
        Ok(self.return_min + self.sample_class(rng)? as i32)
    }
}

/// A target-return strategy: turns the model's return logits of window
/// timestep 0 into the distribution the target return is sampled from.
///
/// The agent calls, per episode: [`reset`](Self::reset) at its start, then
/// per step [`target_distribution`](Self::target_distribution) (once, in step
/// order; steps count from 1) and, after the environment step,
/// [`observe_reward`](Self::observe_reward) with the raw reward. The trait is
/// object-safe and `Send`, so an agent can hold a `Box<dyn TargetReturnStrategy>`
/// and users can plug in their own.
pub trait TargetReturnStrategy: Send {
    /// The strategy's name as it appears in the trace.
    fn name(&self) -> &str;
    /// Starts a new episode: clears per-episode state (BARP's window of the
    /// first `l` steps, alpha, `fixed`'s current return).
    fn reset(&mut self);
    /// One step: the distribution to sample the target return from.
    fn target_distribution(&mut self, return_logits: &[f32]) -> Result<Target, Error>;
    /// The raw environment reward that followed the step.
    fn observe_reward(&mut self, reward: f32);

    /// The per-episode state (between two steps) as plain numbers, for an
    /// exact mid-episode resume with [`restore_state`](Self::restore_state);
    /// `None` (the default): this strategy cannot save it.
    fn save_state(&self) -> Option<Vec<u64>> {
        None
    }

    /// Continues the episode whose state [`save_state`](Self::save_state)
    /// returned (on an instance built with the same parameters).
    fn restore_state(&mut self, _state: &[u64]) -> Result<(), Error> {
        Err(Error::InvalidParameter {
            name: "strategy state",
            expected: "a strategy that can save its per-episode state".into(),
            found: format!("strategy {} without save_state", self.name()),
        })
    }
}

/// The built-in strategies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StrategyKind {
    /// MGDT's expert prior: `log_kappa + logp_model`.
    Mgdt,
    /// DERD with BARP's temperature but no offline prior: `log_derd + logp_model / alpha`.
    Naive,
    /// DERD alone: `log_derd + logp_model`.
    MtroNoBarp,
    /// BARP with MGDT's prior: `log_kappa + logp_model / alpha + (1 - 1/alpha) log_prior_offline`.
    MtroNoDerd,
    /// MTRO: `log_derd + logp_model / alpha + (1 - 1/alpha) log_prior_offline`.
    Mtro,
    /// The public notebook: the largest of `notebook_samples` draws from P_model.
    Notebook,
    /// Classic DT: a fixed initial return, decreased by each clipped reward.
    Fixed,
}

impl StrategyKind {
    /// Every kind, in the order of [`STRATEGY_NAMES`].
    pub const ALL: [StrategyKind; 7] = [
        StrategyKind::Mgdt,
        StrategyKind::Naive,
        StrategyKind::MtroNoBarp,
        StrategyKind::MtroNoDerd,
        StrategyKind::Mtro,
        StrategyKind::Notebook,
        StrategyKind::Fixed,
    ];

    /// The registry name (`mgdt`, `naive`, `mtro-no-barp`, ...).
    pub fn name(self) -> &'static str {
        STRATEGY_NAMES[self as usize]
    }

    /// Whether the strategy needs the game's offline statistics.
    pub fn needs_stats(self) -> bool {
        matches!(
            self,
            StrategyKind::Naive
                | StrategyKind::MtroNoBarp
                | StrategyKind::MtroNoDerd
                | StrategyKind::Mtro
        )
    }

    /// Whether the strategy uses BARP's alpha.
    pub fn uses_barp(self) -> bool {
        matches!(
            self,
            StrategyKind::Naive | StrategyKind::MtroNoDerd | StrategyKind::Mtro
        )
    }
}

impl fmt::Display for StrategyKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for StrategyKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        StrategyKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| Error::UnknownStrategy { found: s.into() })
    }
}

/// Where MGDT's expert prior enters the `mgdt` strategy.
///
/// The two differ by more than the order of two terms: with kappa 10 and
/// inverse temperature 0.75 the notebook's prior is effectively 7.5, and it
/// keeps the largest of `notebook_samples` draws instead of one draw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KappaRule {
    /// The MGDT paper's rule (default): `log_kappa + logp_model`, the
    /// prior added after the return inverse temperature, one draw.
    #[default]
    Paper,
    /// The public notebook with its `opt_weight` set to kappa: the prior
    /// added to the raw logits, then the inverse temperature, then the
    /// largest of `notebook_samples` draws:
    /// `max of n draws from softmax(inv_temp * (logits + log_kappa))`.
    /// Only `mgdt` has it (`mtro-no-derd` refuses it; `notebook` is the
    /// notebook with `opt_weight` 0 and uses no kappa).
    Notebook,
}

impl KappaRule {
    /// The name used by `--kappa-rule` and in JSON (`paper`, `notebook`).
    pub fn name(self) -> &'static str {
        match self {
            KappaRule::Paper => "paper",
            KappaRule::Notebook => "notebook",
        }
    }
}

impl fmt::Display for KappaRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for KappaRule {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "paper" => Ok(KappaRule::Paper),
            "notebook" => Ok(KappaRule::Notebook),
            _ => Err(invalid("kappa_rule", "paper or notebook", format!("{s:?}"))),
        }
    }
}

/// Parameters of the strategies, with the spec's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategyParams {
    /// The return-class grid (the length of the return logits).
    pub grid: ReturnGrid,
    /// MGDT's expert weight kappa (default 10, the MGDT paper's value).
    pub kappa: f64,
    /// BARP's window `l`: steps `1..=l` keep P_model at alpha = 1 (default 20).
    pub barp_steps: usize,
    /// Inverse temperature multiplying the return logits (default 0.75).
    pub return_inv_temp: f64,
    /// Floor replacing zeros of the offline distribution Q in the KL (default 1e-6).
    pub kl_floor: f64,
    /// `notebook`'s number of return samples whose maximum is used (default 128).
    pub notebook_samples: u32,
    /// `fixed`'s initial return (required by `fixed`, ignored otherwise).
    pub fixed_initial_return: Option<i32>,
    /// Where `mgdt`'s expert prior enters (default: the paper's rule).
    #[serde(default)]
    pub kappa_rule: KappaRule,
}

impl Default for StrategyParams {
    fn default() -> Self {
        StrategyParams {
            grid: ReturnGrid::default(),
            kappa: 10.0,
            barp_steps: 20,
            return_inv_temp: 0.75,
            kl_floor: 1e-6,
            notebook_samples: 128,
            fixed_initial_return: None,
            kappa_rule: KappaRule::Paper,
        }
    }
}

fn invalid(name: &'static str, expected: &str, found: impl fmt::Display) -> Error {
    Error::InvalidParameter {
        name,
        expected: expected.into(),
        found: found.to_string(),
    }
}

impl StrategyParams {
    /// Checks every parameter's range (the registry calls this).
    pub fn validate(&self) -> Result<(), Error> {
        if self.grid.num_returns < 2 {
            return Err(invalid(
                "num_returns",
                "at least 2 return classes",
                self.grid.num_returns,
            ));
        }
        if !self.kappa.is_finite() {
            return Err(invalid("kappa", "a finite number", self.kappa));
        }
        if self.barp_steps == 0 {
            return Err(invalid("barp_steps (l)", "at least 1 step", 0));
        }
        if !(self.return_inv_temp.is_finite() && self.return_inv_temp > 0.0) {
            return Err(invalid(
                "return_inv_temp",
                "a finite number > 0",
                self.return_inv_temp,
            ));
        }
        if !(self.kl_floor > 0.0 && self.kl_floor < 1.0) {
            return Err(invalid("kl_floor", "a number in (0, 1)", self.kl_floor));
        }
        if self.notebook_samples == 0 {
            return Err(invalid("notebook_samples", "at least 1 sample", 0));
        }
        Ok(())
    }

    /// `log_kappa[k] = kappa * k / (num_returns - 1)`: MGDT's hand-set expert
    /// prior on the class grid (the notebook's `kappa * linspace(0, 1, K)`).
    pub fn log_kappa(&self) -> Vec<f64> {
        let k = self.grid.num_returns;
        (0..k)
            .map(|i| self.kappa * i as f64 / (k - 1) as f64)
            .collect()
    }
}

/// The offline terms a strategy derives once from the statistics.
#[derive(Debug, Clone)]
struct OfflineTerms {
    /// `log(N / N_total)`, `-inf` where N is 0.
    log_prior: Vec<f64>,
    /// `log(n_expert / N)`, `-inf` where either is 0.
    log_derd: Vec<f64>,
    /// Q for the KL: N / N_total with zeros floored, renormalised.
    q: Vec<f64>,
}

impl OfflineTerms {
    fn new(stats: &OfflineStats, floor: f64) -> OfflineTerms {
        let total = stats.n_total as f64;
        let log_prior = stats
            .n
            .iter()
            .map(|&n| {
                if total > 0.0 {
                    safe_ln(n as f64 / total)
                } else {
                    f64::NEG_INFINITY
                }
            })
            .collect();
        let log_derd = stats
            .n
            .iter()
            .zip(&stats.n_expert)
            .map(|(&n, &e)| {
                if n > 0 {
                    safe_ln(e as f64 / n as f64)
                } else {
                    f64::NEG_INFINITY
                }
            })
            .collect();
        // with no episodes at all every class gets the floor: Q is uniform
        let raw: Vec<f64> = stats
            .n
            .iter()
            .map(|&n| {
                let q = if total > 0.0 { n as f64 / total } else { 0.0 };
                if q == 0.0 {
                    floor
                } else {
                    q
                }
            })
            .collect();
        let s: f64 = raw.iter().sum();
        let q = raw.iter().map(|v| v / s).collect();
        OfflineTerms {
            log_prior,
            log_derd,
            q,
        }
    }
}

/// BARP's per-episode state.
#[derive(Debug, Clone)]
struct Barp {
    l: usize,
    /// Steps seen in this episode.
    step: usize,
    /// Sum of P_model over steps 1..=l.
    p_sum: Vec<f64>,
    alpha: f64,
    kl: Option<f64>,
}

impl Barp {
    fn new(l: usize, k: usize) -> Barp {
        Barp {
            l,
            step: 0,
            p_sum: vec![0.0; k],
            alpha: 1.0,
            kl: None,
        }
    }

    fn reset(&mut self) {
        self.step = 0;
        self.p_sum.iter_mut().for_each(|v| *v = 0.0);
        self.alpha = 1.0;
        self.kl = None;
    }

    /// Advances one step with this step's P_model; returns (alpha, kl) to use now.
    fn step(&mut self, p_model: &[f64], q: &[f64]) -> (f64, Option<f64>) {
        self.step += 1;
        if self.step <= self.l {
            for (s, p) in self.p_sum.iter_mut().zip(p_model) {
                *s += p;
            }
        } else if self.step == self.l + 1 {
            let kl = kl_divergence_mean(&self.p_sum, self.l as f64, q);
            self.kl = Some(kl);
            self.alpha = 1.0 + kl;
        }
        (self.alpha, self.kl)
    }
}

/// KL(P || Q) in nats with P = `p_sum / count`; terms with P = 0 are 0.
fn kl_divergence_mean(p_sum: &[f64], count: f64, q: &[f64]) -> f64 {
    p_sum
        .iter()
        .zip(q)
        .filter(|(s, _)| **s > 0.0)
        .map(|(s, q)| {
            let p = s / count;
            p * (p.ln() - q.ln())
        })
        .sum()
}

/// KL(P || Q) in nats of two probability vectors (terms with P = 0 count 0).
/// Q must be positive where P is.
pub fn kl_divergence(p: &[f64], q: &[f64]) -> f64 {
    kl_divergence_mean(p, 1.0, q)
}

/// A built-in strategy (what [`build_strategy`] returns, boxed).
#[derive(Debug, Clone)]
pub struct BuiltinStrategy {
    kind: StrategyKind,
    params: StrategyParams,
    log_kappa: Vec<f64>,
    offline: Option<OfflineTerms>,
    barp: Option<Barp>,
    /// `fixed`'s current return R_t.
    fixed_return: f64,
}

impl BuiltinStrategy {
    /// Builds one built-in strategy; see [`build_strategy`].
    pub fn new(
        kind: StrategyKind,
        params: &StrategyParams,
        stats: Option<&OfflineStats>,
    ) -> Result<BuiltinStrategy, Error> {
        params.validate()?;
        if params.kappa_rule == KappaRule::Notebook && kind == StrategyKind::MtroNoDerd {
            return Err(invalid(
                "kappa_rule",
                "paper for mtro-no-derd (the notebook's rule is defined for mgdt only)",
                "notebook",
            ));
        }
        let offline = if kind.needs_stats() {
            let stats = stats.ok_or_else(|| Error::MissingStats {
                strategy: kind.name().into(),
            })?;
            stats.validate().map_err(Error::Stats)?;
            let g = stats.grid();
            if g != params.grid {
                return Err(Error::GridMismatch {
                    game: stats.game.clone(),
                    expected_num: params.grid.num_returns,
                    expected_min: params.grid.return_min,
                    found_num: g.num_returns,
                    found_min: g.return_min,
                });
            }
            Some(OfflineTerms::new(stats, params.kl_floor))
        } else {
            None
        };
        let fixed_return = if kind == StrategyKind::Fixed {
            f64::from(
                params
                    .fixed_initial_return
                    .ok_or(Error::MissingInitialReturn)?,
            )
        } else {
            0.0
        };
        Ok(BuiltinStrategy {
            kind,
            log_kappa: params.log_kappa(),
            barp: kind
                .uses_barp()
                .then(|| Barp::new(params.barp_steps, params.grid.num_returns)),
            params: params.clone(),
            offline,
            fixed_return,
        })
    }

    /// Which built-in this is.
    pub fn kind(&self) -> StrategyKind {
        self.kind
    }

    /// `fixed`'s current return (meaningless for the other kinds).
    pub fn current_fixed_return(&self) -> f64 {
        self.fixed_return
    }

    fn check_logits(&self, logits: &[f32]) -> Result<(), Error> {
        check_logits("return logits", logits, self.params.grid.num_returns)
    }
}

/// Checks a logit vector: its length, no NaN or `+inf`, at least one finite.
pub fn check_logits(what: &'static str, logits: &[f32], expected: usize) -> Result<(), Error> {
    if logits.len() != expected {
        return Err(Error::LogitsLength {
            what,
            expected,
            found: logits.len(),
        });
    }
    if let Some((index, &value)) = logits
        .iter()
        .enumerate()
        .find(|(_, v)| v.is_nan() || **v == f32::INFINITY)
    {
        return Err(Error::BadLogit { what, index, value });
    }
    if !logits.iter().any(|v| v.is_finite()) {
        return Err(Error::NoFiniteLogit {
            what,
            len: logits.len(),
        });
    }
    Ok(())
}

/// The exact law of the largest of `n` iid draws from `exp(logp)`, as
/// log-probabilities: `P(max <= k) = C(k)^n`, so
/// `P(max = k) = C(k)^n (1 - (C(k-1)/C(k))^n)`, evaluated as
/// `n log C(k) + log(-expm1(n (log C(k-1) - log C(k))))` to keep precision
/// where `C(k)` is close to 1.
pub fn log_max_of_n(logp: &[f64], n: u32) -> Vec<f64> {
    let n = f64::from(n);
    let mut out = Vec::with_capacity(logp.len());
    let mut log_cdf_prev = f64::NEG_INFINITY;
    for &lp in logp {
        let log_cdf = log_add_exp(log_cdf_prev, lp).min(0.0);
        let v = if log_cdf == f64::NEG_INFINITY {
            f64::NEG_INFINITY
        } else if log_cdf_prev == f64::NEG_INFINITY {
            n * log_cdf
        } else {
            n * log_cdf + safe_ln(-(n * (log_cdf_prev - log_cdf)).exp_m1())
        };
        out.push(v);
        log_cdf_prev = log_cdf;
    }
    out
}

fn log_add_exp(a: f64, b: f64) -> f64 {
    if a == f64::NEG_INFINITY {
        return b;
    }
    if b == f64::NEG_INFINITY {
        return a;
    }
    let m = a.max(b);
    m + ((a - m).exp() + (b - m).exp()).ln()
}

impl TargetReturnStrategy for BuiltinStrategy {
    fn name(&self) -> &str {
        self.kind.name()
    }

    fn reset(&mut self) {
        if let Some(b) = self.barp.as_mut() {
            b.reset();
        }
        if let Some(r) = self.params.fixed_initial_return {
            self.fixed_return = f64::from(r);
        }
    }

    fn target_distribution(&mut self, return_logits: &[f32]) -> Result<Target, Error> {
        self.check_logits(return_logits)?;
        let logp = tempered_log_softmax(return_logits, self.params.return_inv_temp);
        let p_model = exp_all(&logp);
        let (alpha, kl) = match (self.barp.as_mut(), self.offline.as_ref()) {
            (Some(b), Some(off)) => {
                let (a, kl) = b.step(&p_model, &off.q);
                (Some(a), kl)
            }
            _ => (None, None),
        };
        let a = alpha.unwrap_or(1.0);
        let k = logp.len();
        let mgdt = || {
            let mut w = self.log_kappa.clone();
            add_weighted(&mut w, 1.0, &logp);
            w
        };
        let mut w = match self.kind {
            StrategyKind::Mgdt if self.params.kappa_rule == KappaRule::Notebook => {
                let mut z: Vec<f64> = return_logits
                    .iter()
                    .zip(&self.log_kappa)
                    .map(|(&l, &prior)| self.params.return_inv_temp * (f64::from(l) + prior))
                    .collect();
                let ok = log_normalise(&mut z);
                debug_assert!(ok, "checked: a finite logit exists");
                log_max_of_n(&z, self.params.notebook_samples)
            }
            StrategyKind::Mgdt => mgdt(),
            StrategyKind::Naive | StrategyKind::MtroNoBarp | StrategyKind::Mtro => {
                let off = self.offline.as_ref().expect("checked at build");
                let mut w = off.log_derd.clone();
                add_weighted(&mut w, 1.0 / a, &logp);
                if self.kind == StrategyKind::Mtro {
                    add_weighted(&mut w, 1.0 - 1.0 / a, &off.log_prior);
                }
                w
            }
            StrategyKind::MtroNoDerd => {
                let off = self.offline.as_ref().expect("checked at build");
                let mut w = self.log_kappa.clone();
                add_weighted(&mut w, 1.0 / a, &logp);
                add_weighted(&mut w, 1.0 - 1.0 / a, &off.log_prior);
                w
            }
            StrategyKind::Notebook => log_max_of_n(&logp, self.params.notebook_samples),
            StrategyKind::Fixed => {
                let cls = self.params.grid.class_of_return(self.fixed_return);
                let mut w = vec![f64::NEG_INFINITY; k];
                w[cls] = 0.0;
                w
            }
        };
        // -inf + inf cannot occur (no +inf anywhere), so NaN-free by construction
        let mut fallback = false;
        if !log_normalise(&mut w) {
            w = mgdt();
            fallback = true;
            let ok = log_normalise(&mut w);
            debug_assert!(ok, "logp has a finite entry");
        }
        let p_target = exp_all(&w);
        Ok(Target {
            return_min: self.params.grid.return_min,
            p_model,
            log_p_target: w,
            p_target,
            alpha,
            kl,
            fallback,
        })
    }

    /// `[kind, fixed_return bits]`, then for BARP `[step, alpha bits, kl
    /// present, kl bits, p_sum bits...]` (f64 as their bits: exact).
    fn save_state(&self) -> Option<Vec<u64>> {
        let mut v = vec![self.kind as u64, self.fixed_return.to_bits()];
        if let Some(b) = &self.barp {
            v.extend([
                b.step as u64,
                b.alpha.to_bits(),
                u64::from(b.kl.is_some()),
                b.kl.unwrap_or(0.0).to_bits(),
            ]);
            v.extend(b.p_sum.iter().map(|p| p.to_bits()));
        }
        Some(v)
    }

    fn restore_state(&mut self, state: &[u64]) -> Result<(), Error> {
        let k = self.params.grid.num_returns;
        let want = 2 + if self.barp.is_some() { 4 + k } else { 0 };
        if state.len() != want || state[0] != self.kind as u64 {
            return Err(Error::InvalidParameter {
                name: "strategy state",
                expected: format!("{want} numbers saved by strategy {}", self.kind),
                found: format!(
                    "{} numbers of strategy {}",
                    state.len(),
                    state
                        .first()
                        .and_then(|&i| StrategyKind::ALL.get(i as usize))
                        .map_or("?", |s| s.name())
                ),
            });
        }
        self.fixed_return = f64::from_bits(state[1]);
        if let Some(b) = self.barp.as_mut() {
            b.step = state[2] as usize;
            b.alpha = f64::from_bits(state[3]);
            b.kl = (state[4] != 0).then_some(f64::from_bits(state[5]));
            for (p, &bits) in b.p_sum.iter_mut().zip(&state[6..]) {
                *p = f64::from_bits(bits);
            }
        }
        Ok(())
    }

    fn observe_reward(&mut self, reward: f32) {
        if self.kind == StrategyKind::Fixed {
            // DQN clipping to [-1, 1], as the offline returns were built; a
            // NaN reward leaves the return unchanged rather than poisoning it
            let r = f64::from(reward);
            if !r.is_nan() {
                self.fixed_return -= r.clamp(-1.0, 1.0);
            }
        }
    }
}

/// Builds a strategy by registry name (see [`STRATEGY_NAMES`]).
///
/// Strategies that need offline statistics (`naive`, `mtro-no-barp`,
/// `mtro-no-derd`, `mtro`) fail here with [`Error::MissingStats`] when
/// `stats` is `None`, before any step; `fixed` fails with
/// [`Error::MissingInitialReturn`] without `params.fixed_initial_return`.
///
/// ```
/// use mtro::{build_strategy, StrategyParams};
/// let mut s = build_strategy("mgdt", &StrategyParams::default(), None).unwrap();
/// let t = s.target_distribution(&[0.0; 120]).unwrap();
/// assert!((t.p_target.iter().sum::<f64>() - 1.0).abs() < 1e-12);
/// assert!(build_strategy("mtro", &StrategyParams::default(), None).is_err());
/// assert!(build_strategy("nope", &StrategyParams::default(), None).is_err());
/// ```
pub fn build_strategy(
    name: &str,
    params: &StrategyParams,
    stats: Option<&OfflineStats>,
) -> Result<Box<dyn TargetReturnStrategy>, Error> {
    let kind: StrategyKind = name.parse()?;
    Ok(Box::new(BuiltinStrategy::new(kind, params, stats)?))
}
