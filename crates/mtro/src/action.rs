//! The reference's action rule (the MGDT notebook's per-step policy): the
//! action logits of the window's last timestep, filtered to those strictly
//! above their `top_percentile` percentile, tempered, softmaxed.

use rand::Rng;

use crate::strategy::check_logits;
use crate::Error;

/// Default action inverse temperature of the public evaluation (1.0).
pub const DEFAULT_ACTION_INV_TEMP: f64 = 1.0;
/// Default top percentile of the public evaluation (50).
pub const DEFAULT_TOP_PERCENTILE: f64 = 50.0;

/// The `q`-th percentile (0..=100) of `x` with NumPy's default `linear`
/// method, reproduced bit for bit for float32 input: sorted values `v`,
/// virtual index `h = (n - 1) q / 100`, `t = h - floor(h)`, then
/// `a + (b - a) t` for `t < 0.5` and `b - (b - a)(1 - t)` otherwise (NumPy's
/// `_lerp`), in f32 arithmetic with `t` and `1 - t` computed in f64 and
/// rounded to f32 (NumPy's weak promotion of a Python-float `q`).
///
/// `x` must be non-empty and free of NaN (checked by the callers).
///
/// ```
/// // 18 logits: the mean of the 9th and 10th sorted values
/// let x: Vec<f32> = (0..18).map(|i| i as f32).collect();
/// assert_eq!(mtro::action::percentile_linear(&x, 50.0), 8.5);
/// ```
pub fn percentile_linear(x: &[f32], q: f64) -> f32 {
    let mut v = x.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    let h = (n - 1) as f64 * (q / 100.0);
    let lo = (h.floor() as usize).min(n - 1);
    let hi = (lo + 1).min(n - 1);
    let t = h - lo as f64;
    let (a, b) = (v[lo], v[hi]);
    let d = b - a;
    if t >= 0.5 {
        b - d * ((1.0 - t) as f32)
    } else {
        a + d * (t as f32)
    }
}

/// The action distribution the reference samples from: logits strictly
/// greater than their `top_percentile` percentile (see
/// [`percentile_linear`]) are kept, multiplied by `inv_temp` and softmaxed
/// (computed in f64); the others get probability 0.
///
/// If no logit lies strictly above the percentile (ten or more of 18 logits
/// tie at the maximum, or `top_percentile` is 100), the reference's
/// categorical draw sees only `-inf` logits and its argmax-of-Gumbel picks
/// index 0; that law, a point mass on index 0, is returned.
///
/// Errors: empty logits, a NaN or infinite logit, `inv_temp` not finite and
/// > 0, `top_percentile` outside `[0, 100]`.
///
/// ```
/// let mut logits = vec![0.0f32; 18];
/// logits[3] = 2.0;
/// logits[4] = 1.0;
/// let p = mtro::action::action_distribution(&logits, 1.0, 50.0).unwrap();
/// // 16 logits tie at 0 = the median: only actions 3 and 4 remain
/// assert!((p[3] - 1.0 / (1.0 + (-1.0f32).exp())).abs() < 1e-6);
/// assert_eq!(p[0], 0.0);
/// ```
pub fn action_distribution(
    action_logits: &[f32],
    inv_temp: f64,
    top_percentile: f64,
) -> Result<Vec<f32>, Error> {
    if action_logits.is_empty() {
        return Err(Error::LogitsLength {
            what: "action logits",
            expected: 18,
            found: 0,
        });
    }
    check_logits("action logits", action_logits, action_logits.len())?;
    if let Some((index, &value)) = action_logits
        .iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite())
    {
        return Err(Error::BadLogit {
            what: "action logits",
            index,
            value,
        });
    }
    if !(inv_temp.is_finite() && inv_temp > 0.0) {
        return Err(Error::InvalidParameter {
            name: "action inverse temperature",
            expected: "a finite number > 0".into(),
            found: inv_temp.to_string(),
        });
    }
    if !(0.0..=100.0).contains(&top_percentile) {
        return Err(Error::InvalidParameter {
            name: "action top percentile",
            expected: "a number in [0, 100]".into(),
            found: top_percentile.to_string(),
        });
    }
    let perc = percentile_linear(action_logits, top_percentile);
    let keep: Vec<bool> = action_logits.iter().map(|&v| v > perc).collect();
    let mut p = vec![0.0f32; action_logits.len()];
    if !keep.iter().any(|&k| k) {
        p[0] = 1.0;
        return Ok(p);
    }
    let t = inv_temp;
    let m = action_logits
        .iter()
        .zip(&keep)
        .filter(|(_, &k)| k)
        .map(|(&v, _)| f64::from(v) * t)
        .fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = action_logits
        .iter()
        .zip(&keep)
        .map(|(&v, &k)| if k { (f64::from(v) * t - m).exp() } else { 0.0 })
        .collect();
    let s: f64 = e.iter().sum();
    for (pi, ei) in p.iter_mut().zip(&e) {
        *pi = (ei / s) as f32;
    }
    Ok(p)
}

/// Draws one action index from an action distribution (such as
/// [`action_distribution`]'s output) with the caller's RNG.
pub fn sample_action<R: Rng + ?Sized>(p_action: &[f32], rng: &mut R) -> Result<usize, Error> {
    let p: Vec<f64> = p_action.iter().map(|&v| f64::from(v)).collect();
    crate::sampling::sample_index(&p, rng)
}
