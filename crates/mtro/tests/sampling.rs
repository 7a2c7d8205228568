//! Sampling frequencies against the distributions (Pearson chi-square with
//! a fixed seed), and the per-step behaviour of `fixed`, the registry and
//! the error cases.
//!
//! Chi-square threshold: the 0.999 quantile of chi-square with the test's
//! degrees of freedom (Wilson-Hilferty approximation, z = 3.090); classes
//! with an expected count below 5 are pooled into one bin. With a fixed
//! seed the outcome is deterministic; a wrong sampler (e.g. off by one
//! class, or ignoring the weights) exceeds it by orders of magnitude.

use mtro::stats::OfflineStats;
use mtro::{build_strategy, Error, ReturnGrid, StrategyParams, TargetReturnStrategy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn chi2_threshold_999(df: usize) -> f64 {
    let d = df as f64;
    let z = 3.090_232;
    d * (1.0 - 2.0 / (9.0 * d) + z * (2.0 / (9.0 * d)).sqrt()).powi(3)
}

/// Pearson statistic and degrees of freedom of `counts` against `p`.
fn chi2(counts: &[u64], p: &[f64]) -> (f64, usize) {
    let total: u64 = counts.iter().sum();
    let n = total as f64;
    let (mut stat, mut bins) = (0.0, 0);
    let (mut pool_obs, mut pool_exp) = (0.0, 0.0);
    for (&c, &pi) in counts.iter().zip(p) {
        let e = n * pi;
        if pi == 0.0 {
            assert_eq!(c, 0, "a class of probability 0 was drawn");
            continue;
        }
        if e < 5.0 {
            pool_obs += c as f64;
            pool_exp += e;
        } else {
            stat += (c as f64 - e).powi(2) / e;
            bins += 1;
        }
    }
    if pool_exp > 0.0 {
        stat += (pool_obs - pool_exp).powi(2) / pool_exp.max(1e-300);
        bins += 1;
    }
    (stat, bins - 1)
}

fn grid12() -> ReturnGrid {
    ReturnGrid {
        return_min: -2,
        num_returns: 12,
    }
}

fn stats12() -> OfflineStats {
    OfflineStats::from_counts(
        "test",
        grid12(),
        vec![0, 3, 5, 2, 0, 4, 1, 0, 2, 0, 0, 1],
        vec![0, 0, 1, 0, 0, 2, 1, 0, 2, 0, 0, 1],
    )
    .unwrap()
}

fn logits12() -> Vec<f32> {
    vec![
        0.3, -1.2, 2.0, 0.7, 0.0, 1.1, -0.4, 1.9, 0.2, -2.0, 0.8, 1.4,
    ]
}

#[test]
fn target_return_frequencies_match_distribution() {
    let params = StrategyParams {
        grid: grid12(),
        ..StrategyParams::default()
    };
    let stats = stats12();
    // notebook with 3 samples: with 128 nearly all mass sits on one class
    let nb3 = StrategyParams {
        notebook_samples: 3,
        ..params.clone()
    };
    for (name, params) in [
        ("mgdt", &params),
        ("mtro", &params),
        ("mtro-no-derd", &params),
        ("notebook", &nb3),
    ] {
        let mut s = build_strategy(name, params, Some(&stats)).unwrap();
        let t = s.target_distribution(&logits12()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let mut counts = vec![0u64; 12];
        for _ in 0..200_000 {
            let r = t.sample_return(&mut rng).unwrap();
            assert!((-2..=9).contains(&r), "{name}: return {r} off the grid");
            counts[(r + 2) as usize] += 1;
        }
        let (stat, df) = chi2(&counts, &t.p_target);
        assert!(
            df >= 2,
            "{name}: a test with {df} degrees of freedom is too weak"
        );
        let thr = chi2_threshold_999(df);
        assert!(
            stat < thr,
            "{name}: chi-square {stat:.2} >= {thr:.2} (df {df})"
        );
    }
}

#[test]
fn sampler_detects_a_wrong_distribution() {
    // the chi-square test above can fail: draws from one distribution
    // checked against a slightly different one exceed the threshold
    let p = [0.1, 0.2, 0.3, 0.4];
    let q = [0.12, 0.18, 0.3, 0.4];
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let mut counts = vec![0u64; 4];
    for _ in 0..200_000 {
        counts[mtro::sampling::sample_index(&p, &mut rng).unwrap()] += 1;
    }
    let (ok, df) = chi2(&counts, &p);
    assert!(ok < chi2_threshold_999(df));
    let (bad, df) = chi2(&counts, &q);
    assert!(bad > 10.0 * chi2_threshold_999(df), "{bad}");
}

#[test]
fn action_frequencies_match_distribution() {
    let logits: Vec<f32> = (0..18).map(|i| ((i * 7) % 18) as f32 * 0.3 - 2.0).collect();
    let p = mtro::action::action_distribution(&logits, 1.0, 50.0).unwrap();
    assert_eq!(
        p.iter().filter(|&&v| v > 0.0).count(),
        9,
        "9 of 18 distinct logits above the median"
    );
    let p64: Vec<f64> = p.iter().map(|&v| f64::from(v)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut counts = vec![0u64; 18];
    for _ in 0..200_000 {
        counts[mtro::action::sample_action(&p, &mut rng).unwrap()] += 1;
    }
    let (stat, df) = chi2(&counts, &p64);
    assert!(stat < chi2_threshold_999(df), "chi-square {stat} (df {df})");
}

#[test]
fn same_seed_same_draws() {
    let params = StrategyParams {
        grid: grid12(),
        ..StrategyParams::default()
    };
    let mut s = build_strategy("mgdt", &params, None).unwrap();
    let t = s.target_distribution(&logits12()).unwrap();
    let draw = |seed| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..50)
            .map(|_| t.sample_return(&mut rng).unwrap())
            .collect::<Vec<_>>()
    };
    assert_eq!(draw(3), draw(3));
    assert_ne!(draw(3), draw(4));
}

#[test]
fn fixed_return_update() {
    // hand-computed: R1 = 5; rewards 1, 3 (clipped to 1), -0.25, -7 (clipped to -1), 0.5
    // R: 5, 4, 3, 3.25, 4.25, 3.75; classes round half away from zero: 5, 4, 3, 3, 4, 4
    let params = StrategyParams {
        grid: grid12(),
        fixed_initial_return: Some(5),
        ..StrategyParams::default()
    };
    let mut s = build_strategy("fixed", &params, None).unwrap();
    let rewards = [1.0, 3.0, -0.25, -7.0, 0.5, 0.0];
    let want = [5, 4, 3, 3, 4, 4];
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for episode in 0..2 {
        s.reset();
        for (r, w) in rewards.iter().zip(want) {
            let t = s.target_distribution(&logits12()).unwrap();
            assert_eq!(t.sample_return(&mut rng).unwrap(), w, "episode {episode}");
            assert_eq!(t.p_target[(w + 2) as usize], 1.0);
            assert_eq!((t.alpha, t.kl, t.fallback), (None, None, false));
            s.observe_reward(*r);
        }
    }
    // clamped to the grid at both ends
    for (init, want) in [(40, 9), (-30, -2)] {
        let mut s = build_strategy(
            "fixed",
            &StrategyParams {
                fixed_initial_return: Some(init),
                ..params.clone()
            },
            None,
        )
        .unwrap();
        let t = s.target_distribution(&logits12()).unwrap();
        assert_eq!(t.sample_return(&mut rng).unwrap(), want);
    }
}

#[test]
fn proper_distribution_with_extreme_logits() {
    // P_model underflows to 0 in most classes; log space keeps the result a
    // proper distribution with the mass where the log weights say
    let mut logits = vec![-3000.0f32; 120];
    logits[50] = 0.0;
    logits[51] = -1.0;
    let mut n = vec![0u64; 120];
    let mut ne = vec![0u64; 120];
    n[10] = 5;
    ne[10] = 1;
    n[51] = 3;
    ne[51] = 3;
    let stats = OfflineStats::from_counts("x", ReturnGrid::default(), n, ne).unwrap();
    for name in [
        "mgdt",
        "naive",
        "mtro-no-barp",
        "mtro",
        "mtro-no-derd",
        "notebook",
    ] {
        let mut s = build_strategy(name, &StrategyParams::default(), Some(&stats)).unwrap();
        let t = s.target_distribution(&logits).unwrap();
        let sum: f64 = t.p_target.iter().sum();
        assert!((sum - 1.0).abs() < 1e-12, "{name}: sum {sum}");
        assert!(t.p_target.iter().all(|p| p.is_finite() && *p >= 0.0));
        assert!(!t.fallback, "{name}");
    }
    // DERD puts class 10 (p_model ~ e^-2250) against class 51: finite log weights
    let mut s = build_strategy("mtro-no-barp", &StrategyParams::default(), Some(&stats)).unwrap();
    let t = s.target_distribution(&logits).unwrap();
    assert_eq!(
        t.p_target[10], 0.0,
        "underflows after normalising, but was finite in log space"
    );
    assert!(t.log_p_target[10].is_finite());
    assert!((t.p_target[51] - 1.0).abs() < 1e-12);
}

#[test]
fn alpha_schedule_and_reset() {
    let params = StrategyParams {
        grid: grid12(),
        barp_steps: 3,
        ..StrategyParams::default()
    };
    let mut s = build_strategy("mtro", &params, Some(&stats12())).unwrap();
    let mut alphas = vec![];
    for _ in 0..5 {
        let t = s.target_distribution(&logits12()).unwrap();
        alphas.push((t.alpha.unwrap(), t.kl));
    }
    assert!(alphas[..3].iter().all(|&(a, kl)| a == 1.0 && kl.is_none()));
    let (a4, kl4) = alphas[3];
    assert_eq!(alphas[4], alphas[3], "alpha holds after step l + 1");
    // hand check: identical logits each step, so KL(P_model || Q_floored)
    let p = mtro::logspace::exp_all(&mtro::logspace::tempered_log_softmax(&logits12(), 0.75));
    let n = [0.0, 3.0, 5.0, 2.0, 0.0, 4.0, 1.0, 0.0, 2.0, 0.0, 0.0, 1.0];
    let q: Vec<f64> = n
        .iter()
        .map(|&v: &f64| if v == 0.0 { 1e-6 } else { v / 18.0 })
        .collect();
    let qs: f64 = q.iter().sum();
    let kl: f64 = p.iter().zip(&q).map(|(p, q)| p * (p / (q / qs)).ln()).sum();
    assert!((kl4.unwrap() - kl).abs() < 1e-12 && (a4 - 1.0 - kl).abs() < 1e-12);
    s.reset();
    let t = s.target_distribution(&logits12()).unwrap();
    assert_eq!((t.alpha, t.kl), (Some(1.0), None));
}

#[test]
fn registry_and_errors() {
    let p = StrategyParams::default();
    assert_eq!(mtro::STRATEGY_NAMES.len(), 7);
    for name in mtro::STRATEGY_NAMES {
        let k: mtro::StrategyKind = name.parse().unwrap();
        assert_eq!(k.name(), *name);
        let r = build_strategy(name, &p, None);
        match *name {
            "naive" | "mtro-no-barp" | "mtro-no-derd" | "mtro" => {
                assert!(matches!(r, Err(Error::MissingStats { .. })), "{name}")
            }
            "fixed" => assert!(matches!(r, Err(Error::MissingInitialReturn))),
            _ => assert_eq!(r.unwrap().name(), *name),
        }
    }
    let e = build_strategy("MTRO", &p, None).err().unwrap().to_string();
    assert!(
        e.contains("\"MTRO\"") && e.contains("mtro-no-barp, mtro-no-derd"),
        "{e}"
    );

    // stats on another grid
    let e = build_strategy("mtro", &p, Some(&stats12())).err().unwrap();
    assert!(
        matches!(
            e,
            Error::GridMismatch {
                found_num: 12,
                expected_num: 120,
                ..
            }
        ),
        "{e}"
    );

    // bad parameters
    for bad in [
        StrategyParams {
            barp_steps: 0,
            ..p.clone()
        },
        StrategyParams {
            return_inv_temp: 0.0,
            ..p.clone()
        },
        StrategyParams {
            kl_floor: 0.0,
            ..p.clone()
        },
        StrategyParams {
            notebook_samples: 0,
            ..p.clone()
        },
        StrategyParams {
            kappa: f64::NAN,
            ..p.clone()
        },
    ] {
        assert!(matches!(
            build_strategy("mgdt", &bad, None),
            Err(Error::InvalidParameter { .. })
        ));
    }

    // bad logits
    let mut s = build_strategy("mgdt", &p, None).unwrap();
    assert!(matches!(
        s.target_distribution(&[0.0; 119]),
        Err(Error::LogitsLength {
            expected: 120,
            found: 119,
            ..
        })
    ));
    let mut l = vec![0.0f32; 120];
    l[7] = f32::NAN;
    assert!(matches!(
        s.target_distribution(&l),
        Err(Error::BadLogit { index: 7, .. })
    ));
    assert!(matches!(
        s.target_distribution(&[f32::NEG_INFINITY; 120]),
        Err(Error::NoFiniteLogit { .. })
    ));
    assert!(mtro::action::action_distribution(&[0.0, f32::NAN], 1.0, 50.0).is_err());
    assert!(mtro::action::action_distribution(&[], 1.0, 50.0).is_err());
    assert!(mtro::action::action_distribution(&[0.0; 18], 1.0, 101.0).is_err());
    assert!(mtro::action::action_distribution(&[0.0; 18], -1.0, 50.0).is_err());
}

/// A user-written strategy plugs into the same trait object.
struct Greedy;

impl TargetReturnStrategy for Greedy {
    fn name(&self) -> &str {
        "greedy"
    }
    fn reset(&mut self) {}
    fn target_distribution(&mut self, logits: &[f32]) -> Result<mtro::Target, Error> {
        let lp = mtro::logspace::tempered_log_softmax(logits, 1.0);
        let mut w = vec![f64::NEG_INFINITY; logits.len()];
        w[logits.len() - 1] = 0.0;
        mtro::Target::from_log_weights(-20, mtro::logspace::exp_all(&lp), w, None, None, false)
    }
    fn observe_reward(&mut self, _: f32) {}
}

#[test]
fn user_strategy_through_the_trait() {
    let mut s: Box<dyn TargetReturnStrategy> = Box::new(Greedy);
    let t = s.target_distribution(&[0.0; 120]).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    assert_eq!(t.sample_return(&mut rng).unwrap(), 99);
    let rec = mtro::TraceRecord::from_target("Pong", s.name(), 0, 1, &t, 99);
    let line = rec.to_json_line();
    let v: serde_json::Value = serde_json::from_str(&line).unwrap();
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    let mut want = vec![
        "game",
        "strategy",
        "episode",
        "step",
        "p_model",
        "p_target",
        "target_return",
        "alpha",
        "kl",
        "fallback",
        "p_action",
        "action",
        "ale_action",
        "reward",
        "done",
    ];
    let mut got = keys.clone();
    got.sort();
    want.sort();
    assert_eq!(got, want);
    assert_eq!(v["alpha"], serde_json::Value::Null);
    assert_eq!(v["p_target"].as_array().unwrap().len(), 120);
}
