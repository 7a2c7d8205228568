//! Drawing one index from a probability vector with the caller's RNG.

use rand::Rng;

use crate::Error;

/// Draws an index with probability `p[i] / sum(p)` by inverting the
/// cumulative distribution at one uniform `u` in `[0, 1)` (one `f64` draw
/// from `rng`, so a seeded RNG gives a reproducible stream). Entries of
/// exactly 0 are never drawn.
///
/// Errors when `p` is empty, has a negative or non-finite entry, or sums to 0.
///
/// ```
/// use rand::SeedableRng;
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
/// let i = mtro::sampling::sample_index(&[0.0, 1.0, 0.0], &mut rng).unwrap();
/// assert_eq!(i, 1);
/// ```
pub fn sample_index<R: Rng + ?Sized>(p: &[f64], rng: &mut R) -> Result<usize, Error> {
    if p.is_empty() {
        return Err(Error::InvalidDistribution {
            reason: "it is empty".into(),
        });
    }
    let mut total = 0.0;
    for (i, &v) in p.iter().enumerate() {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::InvalidDistribution {
                reason: format!("entry {i} is {v}; expected a finite number >= 0"),
            });
        }
        total += v;
    }
    if total <= 0.0 {
        return Err(Error::InvalidDistribution {
            reason: "all entries are 0".into(),
        });
    }
    let u: f64 = rng.random::<f64>() * total;
    let mut cum = 0.0;
    let mut last_positive = 0;
    for (i, &v) in p.iter().enumerate() {
        if v > 0.0 {
            cum += v;
            last_positive = i;
            if cum > u {
                return Ok(i);
            }
        }
    }
    // only reachable through rounding of the cumulative sum just below u
    Ok(last_positive)
}
