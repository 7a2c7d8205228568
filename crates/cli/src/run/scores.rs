//! The numbers of a summary: descriptive statistics of raw scores, the
//! human-normalized score, the interquartile mean, the relative change
//! against `mgdt`, and rliable's aggregate metrics with their stratified
//! bootstrap confidence intervals (Agarwal et al. 2021). Pure functions on
//! `f64`s, in the order the episodes are given (callers sort first, so that a
//! sum is always taken in the same order).
//!
//! A "task" is one game: a slice of per-episode scores (episodes in the role
//! of rliable's runs). rliable stores a strategy's scores as a matrix of runs
//! x tasks; here the games may hold different numbers of episodes, and with
//! equal numbers every metric is rliable's on that matrix.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Descriptive statistics of one game x strategy's episode scores.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Describe {
    /// Number of episodes.
    pub n: usize,
    /// Arithmetic mean.
    pub mean: f64,
    /// Population standard deviation (divides by `n`, NumPy's `np.std`
    /// default; the papers do not say which they report).
    pub std: f64,
    /// Median (the mean of the two middle values for an even `n`).
    pub median: f64,
    /// Smallest score.
    pub min: f64,
    /// Largest score.
    pub max: f64,
}

/// Mean, population std, median, min and max of `x`; `None` when `x` is
/// empty or holds a non-finite value.
///
/// ```
/// let d = mtro_cli::run::scores::describe(&[1.0, 2.0, 3.0, 10.0]).unwrap();
/// assert_eq!((d.n, d.mean, d.median, d.min, d.max), (4, 4.0, 2.5, 1.0, 10.0));
/// // population std: sqrt(((-3)^2 + (-2)^2 + (-1)^2 + 6^2) / 4) = sqrt(12.5)
/// assert!((d.std - 12.5f64.sqrt()).abs() < 1e-12);
/// ```
pub fn describe(x: &[f64]) -> Option<Describe> {
    if x.is_empty() || x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let n = x.len();
    let mean = x.iter().sum::<f64>() / n as f64;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
    let mut s = x.to_vec();
    s.sort_by(f64::total_cmp);
    let median = if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    };
    Some(Describe {
        n,
        mean,
        std: var.sqrt(),
        median,
        min: s[0],
        max: s[n - 1],
    })
}

/// The human-normalized score `(score - random) / (human - random)`;
/// `None` without a human score (or a degenerate `human == random`).
///
/// HNS is affine in the score, so the HNS of a mean score equals the mean
/// of the per-episode HNS (up to rounding): the summary reports it once.
///
/// ```
/// use mtro_cli::run::scores::hns;
/// // Breakout: random 1.7, human 30.5
/// assert!((hns(30.5, Some(1.7), Some(30.5)).unwrap() - 1.0).abs() < 1e-12);
/// assert_eq!(hns(10.0, Some(0.0), None), None);
/// ```
pub fn hns(score: f64, random: Option<f64>, human: Option<f64>) -> Option<f64> {
    let (r, h) = (random?, human?);
    (h != r).then(|| (score - r) / (h - r))
}

/// The interquartile mean: the 25% trimmed mean of SciPy's
/// `scipy.stats.trim_mean(x, 0.25)`, which rliable's `aggregate_iqm` uses.
///
/// Sort `x`, drop `c = floor(n / 4)` values from each end and average the
/// `n - 2c` values left. For `n` not divisible by 4 this keeps slightly more
/// than half of the values (n = 5: the middle 3; n = 39: the middle 21);
/// for `n < 4` nothing is dropped. `None` for an empty `x` or a non-finite
/// value.
///
/// ```
/// use mtro_cli::run::scores::iqm;
/// assert_eq!(iqm(&[4.0, 1.0, 3.0, 2.0]), Some(2.5)); // drops 1 and 4
/// assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 100.0]), Some(3.0)); // middle 3 of 5
/// ```
pub fn iqm(x: &[f64]) -> Option<f64> {
    if x.is_empty() || x.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut s = x.to_vec();
    s.sort_by(f64::total_cmp);
    let c = s.len() / 4;
    let kept = &s[c..s.len() - c];
    Some(kept.iter().sum::<f64>() / kept.len() as f64)
}

/// Relative change of a raw mean score against `mgdt`'s:
/// `(s - s_mgdt) / |s_mgdt|`; `None` when `s_mgdt` is 0 (undefined).
///
/// ```
/// use mtro_cli::run::scores::relative_change;
/// assert_eq!(relative_change(110.0, 100.0), Some(0.1));
/// assert_eq!(relative_change(-5.0, -10.0), Some(0.5)); // less negative = better
/// assert_eq!(relative_change(1.0, 0.0), None);
/// ```
pub fn relative_change(s: f64, s_mgdt: f64) -> Option<f64> {
    (s_mgdt != 0.0 && s.is_finite() && s_mgdt.is_finite()).then(|| (s - s_mgdt) / s_mgdt.abs())
}

/// How a strategy's game compares with `mgdt` under the paper's 10% rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Change {
    /// Relative change above +10%.
    Improved,
    /// Relative change below -10%.
    Declined,
    /// Within +-10% (inclusive).
    Unchanged,
    /// `mgdt`'s mean is 0: no relative change.
    Undefined,
}

impl Change {
    /// The class's name in `summary.json`.
    pub fn name(self) -> &'static str {
        match self {
            Change::Improved => "improved",
            Change::Declined => "declined",
            Change::Unchanged => "unchanged",
            Change::Undefined => "undefined",
        }
    }
}

/// Threshold of the paper's "improved / declined by more than 10%" table.
pub const CHANGE_THRESHOLD: f64 = 0.10;

/// Classifies a relative change (see [`relative_change`]) with the 10% rule;
/// exactly +-10% counts as unchanged ("more than 10%").
pub fn classify(change: Option<f64>) -> Change {
    match change {
        None => Change::Undefined,
        Some(c) if c > CHANGE_THRESHOLD => Change::Improved,
        Some(c) if c < -CHANGE_THRESHOLD => Change::Declined,
        Some(_) => Change::Unchanged,
    }
}

/// The statistic the improved / declined rule compares per game.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum ChangeStatistic {
    /// The per-game IQM of the raw scores (the paper's Table 3 rule).
    Iqm,
    /// The per-game mean of the raw scores.
    Mean,
}

impl ChangeStatistic {
    /// The flag's spelling.
    pub fn name(self) -> &'static str {
        match self {
            ChangeStatistic::Iqm => "iqm",
            ChangeStatistic::Mean => "mean",
        }
    }

    /// The statistic of one game's episode scores; `None` as [`iqm`] /
    /// [`describe`] give it.
    pub fn of(self, x: &[f64]) -> Option<f64> {
        match self {
            ChangeStatistic::Iqm => iqm(x),
            ChangeStatistic::Mean => describe(x).map(|d| d.mean),
        }
    }
}

/// One of rliable's aggregate metrics over a strategy's games.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// `aggregate_iqm`: the 25% trimmed mean of all episodes of all games.
    Iqm,
    /// `aggregate_median`: the median of the games' mean scores.
    Median,
    /// `aggregate_mean`: the mean of the games' mean scores.
    Mean,
    /// `aggregate_optimality_gap` with threshold 1: `1 - mean(min(x, 1))`
    /// over all episodes of all games (lower is better).
    OptimalityGap,
}

/// The four metrics in rliable's order of its interval-estimate figure.
pub const METRICS: [Metric; 4] = [
    Metric::Median,
    Metric::Iqm,
    Metric::Mean,
    Metric::OptimalityGap,
];

impl Metric {
    /// The label of charts and tables.
    pub fn label(self) -> &'static str {
        match self {
            Metric::Iqm => "IQM",
            Metric::Median => "Median",
            Metric::Mean => "Mean",
            Metric::OptimalityGap => "Optimality Gap",
        }
    }

    /// Whether a higher value is better (all but the optimality gap).
    pub fn higher_is_better(self) -> bool {
        self != Metric::OptimalityGap
    }

    /// The metric of `tasks` (one slice of episode scores per game; every
    /// slice non-empty and finite). `NaN` for no task.
    ///
    /// ```
    /// use mtro_cli::run::scores::Metric;
    /// let tasks = [vec![0.0, 1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0, 7.0]];
    /// let t: Vec<&[f64]> = tasks.iter().map(|v| v.as_slice()).collect();
    /// assert_eq!(Metric::Iqm.of(&t), 3.5); // middle 4 of 8: 2, 3, 4, 5
    /// assert_eq!(Metric::Mean.of(&t), 3.5);
    /// assert_eq!(Metric::Median.of(&t), 3.5); // of the game means 1.5 and 5.5
    /// assert_eq!(Metric::OptimalityGap.of(&t), 1.0 - 7.0 / 8.0); // min(x, 1): 0 and seven 1s
    /// ```
    pub fn of(self, tasks: &[&[f64]]) -> f64 {
        if tasks.is_empty() {
            return f64::NAN;
        }
        match self {
            Metric::Iqm => {
                let all: Vec<f64> = tasks.iter().flat_map(|t| t.iter().copied()).collect();
                iqm(&all).unwrap_or(f64::NAN)
            }
            Metric::Median | Metric::Mean => {
                let mut means: Vec<f64> = tasks.iter().map(|t| mean(t)).collect();
                if self == Metric::Mean {
                    return mean(&means);
                }
                means.sort_by(f64::total_cmp);
                let n = means.len();
                if n % 2 == 1 {
                    means[n / 2]
                } else {
                    (means[n / 2 - 1] + means[n / 2]) / 2.0
                }
            }
            Metric::OptimalityGap => {
                let n: usize = tasks.iter().map(|t| t.len()).sum();
                let s: f64 = tasks
                    .iter()
                    .flat_map(|t| t.iter())
                    .map(|&x| x.min(OPTIMALITY_THRESHOLD))
                    .sum();
                OPTIMALITY_THRESHOLD - s / n as f64
            }
        }
    }
}

/// rliable's default threshold `gamma` of the optimality gap (HNS 1: human).
pub const OPTIMALITY_THRESHOLD: f64 = 1.0;

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// The fraction of all episodes of all games scoring strictly above each
/// `tau` (rliable's score distribution, the curve of a performance profile).
///
/// ```
/// use mtro_cli::run::scores::score_distribution;
/// let t: [&[f64]; 2] = [&[0.0, 1.0], &[2.0, 3.0]];
/// assert_eq!(score_distribution(&t, &[-1.0, 1.0, 3.0]), vec![1.0, 0.5, 0.0]);
/// ```
pub fn score_distribution(tasks: &[&[f64]], taus: &[f64]) -> Vec<f64> {
    let mut all: Vec<f64> = tasks.iter().flat_map(|t| t.iter().copied()).collect();
    all.sort_by(f64::total_cmp);
    let n = all.len() as f64;
    taus.iter()
        .map(|&tau| (all.len() - all.partition_point(|&x| x <= tau)) as f64 / n)
        .collect()
}

/// The probability of improvement of X over Y: per game, the Mann-Whitney U
/// statistic of X against Y divided by `n_x n_y` (the probability that an
/// episode of X beats one of Y, ties counting one half), averaged over the
/// games. `xs[i]` and `ys[i]` are the same game. `NaN` for no game.
///
/// ```
/// use mtro_cli::run::scores::probability_of_improvement;
/// let x: [&[f64]; 1] = [&[2.0, 3.0]];
/// let y: [&[f64]; 1] = [&[1.0, 3.0]];
/// // pairs (2,1) (2,3) (3,1) (3,3): wins 1 + 0 + 1 + 0.5 = 2.5 of 4
/// assert_eq!(probability_of_improvement(&x, &y), 0.625);
/// ```
pub fn probability_of_improvement(xs: &[&[f64]], ys: &[&[f64]]) -> f64 {
    if xs.is_empty() || xs.len() != ys.len() {
        return f64::NAN;
    }
    let mut total = 0.0;
    for (x, y) in xs.iter().zip(ys) {
        let mut ys: Vec<f64> = y.to_vec();
        ys.sort_by(f64::total_cmp);
        let mut u = 0.0;
        for &v in x.iter() {
            let below = ys.partition_point(|&w| w < v);
            let not_above = ys.partition_point(|&w| w <= v);
            u += below as f64 + 0.5 * (not_above - below) as f64;
        }
        total += u / (x.len() * ys.len()) as f64;
    }
    total / xs.len() as f64
}

/// The settings of the stratified bootstrap.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Bootstrap {
    /// Bootstrap replicates.
    pub replicates: usize,
    /// Seed of the resampling (ChaCha8; each interval has its own stream).
    pub seed: u64,
    /// Coverage of the interval (0.95).
    pub confidence: f64,
}

impl Default for Bootstrap {
    fn default() -> Bootstrap {
        Bootstrap {
            replicates: 2000,
            seed: 0,
            confidence: 0.95,
        }
    }
}

/// A point estimate and its percentile bootstrap interval.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Estimate {
    /// The statistic on the episodes as played.
    pub point: f64,
    /// Lower end of the interval.
    pub low: f64,
    /// Upper end of the interval.
    pub high: f64,
}

/// NumPy's default (`linear`) percentile of sorted values, `q` in 0..=100.
///
/// ```
/// use mtro_cli::run::scores::percentile;
/// assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0], 50.0), 2.5);
/// assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0], 2.5), 1.075);
/// ```
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    let pos = q / 100.0 * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let t = pos - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * t
}

/// A stream number for [`Bootstrap::intervals`] from a label (FNV-1a), so
/// that each strategy and statistic draws its own reproducible replicates.
pub fn stream(label: &str) -> u64 {
    label.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

impl Bootstrap {
    /// Percentile intervals of a vector-valued statistic by stratified
    /// bootstrap, as rliable's `get_interval_estimates` computes them
    /// (`StratifiedBootstrap`, `method='percentile'`): each replicate draws,
    /// within every game of every sample, as many episodes as it has,
    /// uniformly with replacement (independently per sample: rliable's
    /// `StratifiedIndependentBootstrap` for two strategies), and applies
    /// `stat`; the interval ends are the NumPy percentiles
    /// `50 (1 - confidence)` and `100 - 50 (1 - confidence)` of the
    /// replicates. `samples[s][g]` is game `g` of sample `s`. Returns one
    /// `(low, high)` per output of `stat`.
    pub fn intervals<F>(&self, samples: &[&[&[f64]]], stream: u64, stat: F) -> Vec<(f64, f64)>
    where
        F: Fn(&[Vec<&[f64]>]) -> Vec<f64>,
    {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(stream);
        let mut bufs: Vec<Vec<Vec<f64>>> = samples
            .iter()
            .map(|s| s.iter().map(|t| vec![0.0; t.len()]).collect())
            .collect();
        let mut reps: Vec<Vec<f64>> = Vec::new();
        for _ in 0..self.replicates {
            for (s, b) in samples.iter().zip(bufs.iter_mut()) {
                for (t, bt) in s.iter().zip(b.iter_mut()) {
                    for v in bt.iter_mut() {
                        *v = t[rng.random_range(0..t.len())];
                    }
                }
            }
            let views: Vec<Vec<&[f64]>> = bufs
                .iter()
                .map(|b| b.iter().map(|t| t.as_slice()).collect())
                .collect();
            let out = stat(&views);
            if reps.is_empty() {
                reps = vec![Vec::with_capacity(self.replicates); out.len()];
            }
            for (r, v) in reps.iter_mut().zip(out) {
                r.push(v);
            }
        }
        let tail = 50.0 * (1.0 - self.confidence);
        reps.into_iter()
            .map(|mut r| {
                r.sort_by(f64::total_cmp);
                (percentile(&r, tail), percentile(&r, 100.0 - tail))
            })
            .collect()
    }

    /// Every metric of [`METRICS`] on one strategy's games, with intervals
    /// from one set of replicates.
    pub fn metrics(&self, tasks: &[&[f64]], stream: u64) -> Vec<(Metric, Estimate)> {
        let ci = self.intervals(&[tasks], stream, |s| {
            METRICS.iter().map(|m| m.of(&s[0])).collect()
        });
        METRICS
            .iter()
            .zip(ci)
            .map(|(&m, (low, high))| {
                (
                    m,
                    Estimate {
                        point: m.of(tasks),
                        low,
                        high,
                    },
                )
            })
            .collect()
    }

    /// [`probability_of_improvement`] of X over Y with its interval (X and Y
    /// resampled independently within each game).
    pub fn probability_of_improvement(
        &self,
        xs: &[&[f64]],
        ys: &[&[f64]],
        stream: u64,
    ) -> Estimate {
        let ci = self.intervals(&[xs, ys], stream, |s| {
            vec![probability_of_improvement(&s[0], &s[1])]
        });
        Estimate {
            point: probability_of_improvement(xs, ys),
            low: ci[0].0,
            high: ci[0].1,
        }
    }

    /// The score distribution at `taus` with pointwise intervals.
    pub fn score_distribution(&self, tasks: &[&[f64]], taus: &[f64], stream: u64) -> Vec<Estimate> {
        let ci = self.intervals(&[tasks], stream, |s| score_distribution(&s[0], taus));
        score_distribution(tasks, taus)
            .into_iter()
            .zip(ci)
            .map(|(point, (low, high))| Estimate { point, low, high })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn describe_hand_computed() {
        // scores 0, 5, 5, 9, 31: mean 10, deviations -10 -5 -5 -1 21,
        // squares 100 25 25 1 441 = 592, / 5 = 118.4
        let d = describe(&[31.0, 5.0, 0.0, 9.0, 5.0]).unwrap();
        assert_eq!(d.n, 5);
        assert_eq!(d.mean, 10.0);
        assert!((d.std - 118.4f64.sqrt()).abs() < 1e-12, "{}", d.std);
        assert_eq!((d.median, d.min, d.max), (5.0, 0.0, 31.0));
        let one = describe(&[-21.0]).unwrap();
        assert_eq!((one.mean, one.std, one.median), (-21.0, 0.0, -21.0));
        assert!(describe(&[]).is_none());
        assert!(describe(&[1.0, f64::NAN]).is_none());
    }

    #[test]
    fn hns_hand_computed() {
        // Pong: random -20.7, human 14.6: a score of 0 is 20.7 / 35.3
        let h = hns(0.0, Some(-20.7), Some(14.6)).unwrap();
        assert!((h - 20.7 / 35.3).abs() < 1e-12);
        assert!((h - 0.586_402_266_288_951_8).abs() < 1e-12, "{h}");
        // a random score is 0
        assert_eq!(hns(-20.7, Some(-20.7), Some(14.6)), Some(0.0));
        assert_eq!(hns(1.0, None, Some(3.0)), None);
        assert_eq!(hns(1.0, Some(3.0), Some(3.0)), None);
    }

    #[test]
    fn iqm_trim_convention() {
        // n = 8: drop 2 each end -> mean(3, 4, 5, 6) = 4.5
        let x = [8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 4.0];
        assert_eq!(iqm(&x), Some(4.5));
        // n = 6: floor(6 / 4) = 1 -> mean(2, 3, 4, 5) = 3.5
        assert_eq!(iqm(&[6.0, 5.0, 4.0, 3.0, 2.0, 1.0]), Some(3.5));
        // n = 7: drop 1 -> mean(2..=6) = 4
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 1000.0]), Some(4.0));
        // n = 3: nothing dropped
        assert_eq!(iqm(&[1.0, 2.0, 9.0]), Some(4.0));
        // n = 39 (the paper's games): drop 9 each end, average 21 values:
        // values 1..=39 -> mean(10..=30) = 20
        let v: Vec<f64> = (1..=39).rev().map(f64::from).collect();
        assert_eq!(iqm(&v), Some(20.0));
        // and the outliers really are ignored
        let mut w = v.clone();
        w[0] = 1e9;
        w[38] = -1e9;
        assert_eq!(iqm(&w), Some(20.0));
        assert_eq!(iqm(&[]), None);
    }

    #[test]
    fn ten_percent_rule() {
        assert_eq!(classify(relative_change(111.0, 100.0)), Change::Improved);
        assert_eq!(classify(relative_change(110.0, 100.0)), Change::Unchanged);
        assert_eq!(classify(relative_change(89.0, 100.0)), Change::Declined);
        // negative baselines: DoubleDunk -13.8 (mgdt) vs -15.64 (mtro): -13.3%
        let c = relative_change(-15.64, -13.8).unwrap();
        assert!((c - (-1.84 / 13.8)).abs() < 1e-12);
        assert_eq!(classify(Some(c)), Change::Declined);
        assert_eq!(classify(relative_change(5.0, 0.0)), Change::Undefined);
    }

    #[test]
    fn metrics_by_hand() {
        // game a: 0, 1, 2, 3 (mean 1.5); game b: 10, 0.5, 0.5, 0.5 (mean 2.875)
        let a = [0.0, 1.0, 2.0, 3.0];
        let b = [10.0, 0.5, 0.5, 0.5];
        let t: [&[f64]; 2] = [&a, &b];
        // all 8 sorted: 0 .5 .5 .5 1 2 3 10 -> drop 2 each end -> (.5 + .5 + 1 + 2) / 4
        assert_eq!(Metric::Iqm.of(&t), 1.0);
        assert_eq!(Metric::Mean.of(&t), (1.5 + 2.875) / 2.0);
        assert_eq!(Metric::Median.of(&t), (1.5 + 2.875) / 2.0);
        // min(x, 1): 0 1 1 1 1 .5 .5 .5 -> mean 5.5 / 8
        assert_eq!(Metric::OptimalityGap.of(&t), 1.0 - 5.5 / 8.0);
        let three: [&[f64]; 3] = [&[1.0], &[5.0], &[2.0]];
        assert_eq!(Metric::Median.of(&three), 2.0);
        assert!(Metric::Iqm.of(&[]).is_nan());
    }

    #[test]
    fn probability_of_improvement_by_hand() {
        // identical samples: 1/2
        let x: [&[f64]; 1] = [&[1.0, 2.0, 3.0]];
        assert_eq!(probability_of_improvement(&x, &x), 0.5);
        // game 1: X always wins (1); game 2: X never wins (0) -> 1/2
        let xs: [&[f64]; 2] = [&[5.0, 6.0], &[0.0]];
        let ys: [&[f64]; 2] = [&[1.0], &[3.0, 4.0]];
        assert_eq!(probability_of_improvement(&xs, &ys), 0.5);
        assert!(probability_of_improvement(&xs, &ys[..1]).is_nan());
    }

    #[test]
    fn numpy_percentiles() {
        // np.percentile([3, 1, 4, 1, 5], [2.5, 97.5]) = [1.0, 4.9]
        let s = [1.0, 1.0, 3.0, 4.0, 5.0];
        assert!((percentile(&s, 2.5) - 1.0).abs() < 1e-12);
        assert!((percentile(&s, 97.5) - 4.9).abs() < 1e-12);
        assert_eq!(percentile(&s, 0.0), 1.0);
        assert_eq!(percentile(&s, 100.0), 5.0);
        assert_eq!(percentile(&[7.0], 50.0), 7.0);
    }

    #[test]
    fn bootstrap_intervals() {
        let a: Vec<f64> = (0..40).map(f64::from).collect();
        let b: Vec<f64> = (0..40).map(|i| f64::from(i) * 0.1).collect();
        let t: [&[f64]; 2] = [&a, &b];
        let boot = Bootstrap {
            replicates: 2000,
            seed: 5,
            confidence: 0.95,
        };
        let m = boot.metrics(&t, stream("x"));
        assert_eq!(m.len(), 4);
        for (k, e) in &m {
            assert!(e.low < e.point && e.point < e.high, "{k:?} {e:?}");
        }
        // the mean of game means: (19.5 + 1.95) / 2 with a standard error of
        // sqrt(var_a / 40 + var_b / 40) / 2 ~ 1.835; the 95% interval is about
        // +-1.96 of that (within Monte-Carlo noise)
        let mean = m.iter().find(|(k, _)| *k == Metric::Mean).unwrap().1;
        let var = |x: &[f64]| describe(x).unwrap().std.powi(2);
        let se = (var(&a) / 40.0 + var(&b) / 40.0).sqrt() / 2.0;
        let half = (mean.high - mean.low) / 2.0;
        assert!(
            (half / (1.96 * se) - 1.0).abs() < 0.1,
            "{half} vs {}",
            1.96 * se
        );
        // same seed and stream: same interval; another stream: another one
        assert_eq!(boot.metrics(&t, stream("x")), m);
        assert_ne!(boot.metrics(&t, stream("y")), m);
        // a constant sample has a zero-width interval
        let c = [2.0; 5];
        let e = boot.score_distribution(&[&c], &[1.0, 2.0], 1);
        assert_eq!((e[0].point, e[0].low, e[0].high), (1.0, 1.0, 1.0));
        assert_eq!((e[1].point, e[1].low, e[1].high), (0.0, 0.0, 0.0));
    }
}
