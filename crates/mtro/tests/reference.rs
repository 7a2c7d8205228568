//! Every strategy's per-step distribution, alpha, KL and fallback flag, and
//! the action rule, against the independent NumPy reference
//! (`tools/reference/mtro_ref.py`, fixture `tests/fixtures/mtro_ref.json`).
//!
//! Tolerances: probabilities 1e-9 absolute (both sides compute in f64; the
//! fixture stores 13 significant digits), alpha and KL 1e-9 relative;
//! action probabilities 1e-7 absolute (the crate returns f32); the action
//! percentile bit for bit (NumPy's float32 arithmetic).

use mtro::stats::OfflineStats;
use mtro::{build_strategy, KappaRule, ReturnGrid, StrategyParams};
use serde_json::Value;

fn fixture() -> Value {
    let text = include_str!("fixtures/mtro_ref.json");
    serde_json::from_str(text).expect("fixture parses")
}

fn num(v: &Value) -> f64 {
    match v {
        Value::String(s) if s == "-inf" => f64::NEG_INFINITY,
        Value::Number(n) => n.as_f64().unwrap(),
        other => panic!("not a number: {other}"),
    }
}

fn nums(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(num).collect()
}

fn f32s(v: &Value) -> Vec<f32> {
    nums(v).into_iter().map(|x| x as f32).collect()
}

fn counts(v: &Value) -> Vec<u64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

fn close_vec(what: &str, got: &[f64], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol,
            "{what}[{i}]: got {g}, want {w} (tolerance {tol})"
        );
    }
}

fn close_opt(what: &str, got: Option<f64>, want: &Value) {
    match (got, want) {
        (None, Value::Null) => {}
        (Some(g), w @ Value::Number(_)) => {
            let w = num(w);
            assert!(
                (g - w).abs() <= 1e-9 * w.abs().max(1.0),
                "{what}: got {g}, want {w}"
            );
        }
        (g, w) => panic!("{what}: got {g:?}, want {w}"),
    }
}

fn params_of(case: &Value) -> StrategyParams {
    let p = &case["params"];
    StrategyParams {
        grid: ReturnGrid {
            return_min: p["return_min"].as_i64().unwrap() as i32,
            num_returns: case["num_returns"].as_u64().unwrap() as usize,
        },
        kappa: num(&p["kappa"]),
        barp_steps: p["l"].as_u64().unwrap() as usize,
        return_inv_temp: num(&p["inv_temp"]),
        kl_floor: num(&p["kl_floor"]),
        notebook_samples: p["notebook_samples"].as_u64().unwrap() as u32,
        fixed_initial_return: p["fixed_initial_return"].as_i64().map(|v| v as i32),
        kappa_rule: p["kappa_rule"].as_str().unwrap().parse().unwrap(),
    }
}

#[test]
fn strategies_match_numpy_reference() {
    let fx = fixture();
    let seqs = &fx["logit_sequences"];
    let cases = fx["strategy_cases"].as_array().unwrap();
    assert!(cases.len() >= 30, "the fixture has all its cases");
    let mut checked = 0;
    for case in cases {
        let name = case["name"].as_str().unwrap();
        let params = params_of(case);
        let stats = case["stats"].as_object().map(|s| {
            OfflineStats::from_counts(
                "fixture",
                params.grid,
                counts(&s["n"]),
                counts(&s["n_expert"]),
            )
            .unwrap()
        });
        let mut strat =
            build_strategy(case["strategy"].as_str().unwrap(), &params, stats.as_ref()).unwrap();
        let seq = seqs[case["logits"].as_str().unwrap()].as_array().unwrap();
        // run the episode twice: reset must restore every per-episode state
        for episode in 0..2 {
            strat.reset();
            for (i, step) in case["steps"].as_array().unwrap().iter().enumerate() {
                let what = format!("{name} episode {episode} step {}", i + 1);
                let logits = f32s(&seq[i]);
                let t = strat.target_distribution(&logits).unwrap();
                assert_eq!(
                    t.fallback,
                    step["fallback"].as_bool().unwrap(),
                    "{what}: fallback"
                );
                close_opt(&format!("{what}: alpha"), t.alpha, &step["alpha"]);
                close_opt(&format!("{what}: kl"), t.kl, &step["kl"]);
                let sum: f64 = t.p_target.iter().sum();
                assert!((sum - 1.0).abs() < 1e-12, "{what}: p_target sums to {sum}");
                if step["check"].as_bool().unwrap() {
                    close_vec(
                        &format!("{what}: p_target"),
                        &t.p_target,
                        &nums(&step["p_target"]),
                        1e-9,
                    );
                    checked += 1;
                }
                if !step["p_model"].is_null() {
                    close_vec(
                        &format!("{what}: p_model"),
                        &t.p_model,
                        &nums(&step["p_model"]),
                        1e-9,
                    );
                }
                strat.observe_reward(num(&step["reward"]) as f32);
            }
        }
    }
    assert!(checked > 300, "compared {checked} distributions");
}

#[test]
fn fixture_covers_the_required_situations() {
    // guards against a regenerated fixture silently losing a case
    let fx = fixture();
    let cases = fx["strategy_cases"].as_array().unwrap();
    let steps = |pred: &dyn Fn(&Value, &Value) -> bool| {
        cases
            .iter()
            .flat_map(|c| c["steps"].as_array().unwrap().iter().map(move |s| (c, s)))
            .filter(|(c, s)| pred(c, s))
            .count()
    };
    // fallback taken (zero expert counts, disjoint supports)
    assert!(
        steps(&|c, s| c["name"].as_str().unwrap().contains("zero_expert") && s["fallback"] == true)
            > 0
    );
    assert!(
        steps(&|c, s| c["name"].as_str().unwrap().contains("disjoint") && s["fallback"] == true)
            > 0
    );
    // alpha = 1 before step l + 1 and > 1 after
    assert!(steps(&|_, s| s["alpha"].as_f64() == Some(1.0) && s["kl"].is_null()) > 0);
    assert!(steps(&|_, s| s["alpha"].as_f64().is_some_and(|a| a > 1.0)) > 0);
    // mgdt under the notebook's kappa rule, one draw and the max of several
    for n in [1, 5, 128] {
        assert!(cases.iter().any(|c| c["strategy"] == "mgdt"
            && c["params"]["kappa_rule"] == "notebook"
            && c["params"]["notebook_samples"] == n));
    }
    // zeros in Q: stats with N = 0 classes are used by BARP strategies
    assert!(cases
        .iter()
        .any(|c| c["strategy"] == "mtro" && counts(&c["stats"]["n"]).contains(&0)));
}

#[test]
fn action_rule_matches_numpy_reference() {
    let fx = fixture();
    let cases = fx["action_cases"].as_array().unwrap();
    assert!(cases.len() >= 40);
    for (i, c) in cases.iter().enumerate() {
        let logits = f32s(&c["logits"]);
        let t = num(&c["inv_temp"]);
        let q = num(&c["top_percentile"]);
        let perc = mtro::action::percentile_linear(&logits, q);
        let want_perc = num(&c["percentile"]) as f32;
        assert_eq!(
            perc.to_bits(),
            want_perc.to_bits(),
            "case {i}: percentile {perc} vs {want_perc}"
        );
        let p = mtro::action::action_distribution(&logits, t, q).unwrap();
        let p: Vec<f64> = p.iter().map(|&v| f64::from(v)).collect();
        close_vec(&format!("action case {i}"), &p, &nums(&c["p"]), 1e-7);
    }
}

/// The notebook's kappa rule: effective kappa `inv_temp * kappa` for one
/// draw, defined for `mgdt` only, named `paper` / `notebook`.
#[test]
fn notebook_kappa_rule_is_the_tempered_prior_and_only_for_mgdt() {
    let logits: Vec<f32> = (0..120)
        .map(|i| ((i * 37 % 17) as f32) * 0.3 - 2.0)
        .collect();
    let nb1 = StrategyParams {
        kappa_rule: KappaRule::Notebook,
        notebook_samples: 1,
        ..StrategyParams::default()
    };
    let paper75 = StrategyParams {
        kappa: 7.5,
        ..StrategyParams::default()
    };
    let a = build_strategy("mgdt", &nb1, None)
        .unwrap()
        .target_distribution(&logits)
        .unwrap();
    let b = build_strategy("mgdt", &paper75, None)
        .unwrap()
        .target_distribution(&logits)
        .unwrap();
    close_vec(
        "notebook rule, 1 draw vs kappa 7.5",
        &a.p_target,
        &b.p_target,
        1e-12,
    );
    assert_eq!(a.p_model, b.p_model, "P_model is the model's either way");
    let paper = build_strategy("mgdt", &StrategyParams::default(), None)
        .unwrap()
        .target_distribution(&logits)
        .unwrap();
    let diff = a
        .p_target
        .iter()
        .zip(&paper.p_target)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(diff > 1e-3, "the rules differ: {diff}");
    let nb = StrategyParams {
        kappa_rule: KappaRule::Notebook,
        ..StrategyParams::default()
    };
    let msg = build_strategy("mtro-no-derd", &nb, None)
        .err()
        .expect("mtro-no-derd refuses the notebook rule")
        .to_string();
    assert!(msg.contains("kappa_rule") && msg.contains("mgdt"), "{msg}");
    assert!(build_strategy("notebook", &nb, None).is_ok());
    assert_eq!(
        "notebook".parse::<KappaRule>().unwrap(),
        KappaRule::Notebook
    );
    assert_eq!("paper".parse::<KappaRule>().unwrap(), KappaRule::default());
    let msg = "Paper".parse::<KappaRule>().unwrap_err().to_string();
    assert!(
        msg.contains("paper or notebook") && msg.contains("\"Paper\""),
        "{msg}"
    );
    // settings files written before the field existed read as the paper's rule
    let mut v = serde_json::to_value(StrategyParams::default()).unwrap();
    v.as_object_mut().unwrap().remove("kappa_rule");
    let back: StrategyParams = serde_json::from_value(v).unwrap();
    assert_eq!(back.kappa_rule, KappaRule::Paper);
}
