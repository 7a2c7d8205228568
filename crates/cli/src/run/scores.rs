//! The numbers of a summary: descriptive statistics of raw scores, the
//! human-normalized score, the interquartile mean and the relative change
//! against `mgdt`. Pure functions on `f64`s, in the order the episodes are
//! given (callers sort first, so that a sum is always taken in the same order).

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
}
