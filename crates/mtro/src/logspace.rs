//! Log-space helpers: every strategy combines log-probabilities and
//! normalises with log-sum-exp, so that terms far below `exp`'s range and
//! entries of `-inf` (zero counts) never turn into NaN.
//!
//! These are public so that a user-written strategy can build its
//! distribution the same way.

/// `log(sum(exp(x)))` over the finite entries, or `None` when no entry is
/// finite (`-inf` entries count as zero probability).
///
/// ```
/// let l = mtro::logspace::log_sum_exp(&[0.0, f64::NEG_INFINITY, 0.0]).unwrap();
/// assert!((l - 2f64.ln()).abs() < 1e-15);
/// assert!(mtro::logspace::log_sum_exp(&[f64::NEG_INFINITY]).is_none());
/// ```
pub fn log_sum_exp(x: &[f64]) -> Option<f64> {
    let m = x
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return None;
    }
    let s: f64 = x
        .iter()
        .filter(|v| v.is_finite())
        .map(|&v| (v - m).exp())
        .sum();
    Some(m + s.ln())
}

/// Normalises log-weights in place into log-probabilities. Returns `false`
/// (and leaves `x` unchanged) when no entry is finite, i.e. the weights have
/// no support: the caller decides the fallback.
pub fn log_normalise(x: &mut [f64]) -> bool {
    match log_sum_exp(x) {
        Some(lse) => {
            for v in x.iter_mut() {
                // -inf stays -inf; +inf and NaN never reach here (inputs are checked)
                *v = if v.is_finite() {
                    *v - lse
                } else {
                    f64::NEG_INFINITY
                };
            }
            true
        }
        None => false,
    }
}

/// `exp` of each log-probability (`-inf` gives exactly 0).
pub fn exp_all(x: &[f64]) -> Vec<f64> {
    x.iter().map(|v| v.exp()).collect()
}

/// Adds `weight * term` to `acc`, leaving the term out entirely when the
/// weight is 0 (so that `0 * -inf` counts as 0, never NaN: the spec's rule
/// for the offline-prior term of BARP at alpha = 1).
pub fn add_weighted(acc: &mut [f64], weight: f64, term: &[f64]) {
    if weight == 0.0 {
        return;
    }
    for (a, t) in acc.iter_mut().zip(term) {
        *a += weight * t;
    }
}

/// Log-softmax of `scale * logits`, computed in f64. `-inf` logits give
/// `-inf`; the caller has checked that no logit is NaN or `+inf` and that at
/// least one is finite.
pub fn tempered_log_softmax(logits: &[f32], scale: f64) -> Vec<f64> {
    let mut x: Vec<f64> = logits.iter().map(|&v| f64::from(v) * scale).collect();
    let ok = log_normalise(&mut x);
    debug_assert!(ok, "caller checks that a finite logit exists");
    x
}

/// `log(max(x, 0))` with `log 0 = -inf`.
pub fn safe_ln(x: f64) -> f64 {
    if x > 0.0 {
        x.ln()
    } else {
        f64::NEG_INFINITY
    }
}
