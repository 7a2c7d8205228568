//! Saving a strategy's per-episode state mid-episode and restoring it into
//! a fresh instance continues the episode bit for bit (what `mtro-run`'s
//! mid-episode resume relies on).

use mtro::stats::OfflineStats;
use mtro::{build_strategy, StrategyParams, Target, STRATEGY_NAMES};

fn logits(step: usize) -> Vec<f32> {
    (0..120)
        .map(|k| ((k * 7 + step * 13) % 29) as f32 * 0.11 - 1.0)
        .collect()
}

fn same(a: &Target, b: &Target) -> bool {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    bits(&a.p_target) == bits(&b.p_target)
        && bits(&a.p_model) == bits(&b.p_model)
        && a.alpha.map(f64::to_bits) == b.alpha.map(f64::to_bits)
        && a.kl.map(f64::to_bits) == b.kl.map(f64::to_bits)
        && a.fallback == b.fallback
}

#[test]
fn every_builtin_continues_exactly_after_a_restore() {
    let params = StrategyParams {
        barp_steps: 5,
        fixed_initial_return: Some(12),
        ..StrategyParams::default()
    };
    let n: Vec<u64> = (0..120).map(|k| (k % 9) as u64).collect();
    let e: Vec<u64> = n.iter().map(|&x| x / 3).collect();
    let stats = OfflineStats::from_counts("Pong", params.grid, n, e).unwrap();
    for name in STRATEGY_NAMES {
        // Cut before, at and after BARP's step l + 1 = 6.
        for cut in [3usize, 6, 9] {
            let mut whole = build_strategy(name, &params, Some(&stats)).unwrap();
            let mut first = build_strategy(name, &params, Some(&stats)).unwrap();
            whole.reset();
            first.reset();
            let mut second = None;
            for step in 0..14 {
                if step == cut {
                    let mut s = build_strategy(name, &params, Some(&stats)).unwrap();
                    s.reset();
                    s.restore_state(&first.save_state().expect("builtins save"))
                        .unwrap();
                    second = Some(s);
                }
                let cur = second.as_mut().unwrap_or(&mut first);
                let (a, b) = (
                    whole.target_distribution(&logits(step)).unwrap(),
                    cur.target_distribution(&logits(step)).unwrap(),
                );
                assert!(same(&a, &b), "{name}, cut at {cut}, step {step}");
                whole.observe_reward(step as f32 - 4.0);
                cur.observe_reward(step as f32 - 4.0);
            }
        }
    }
    // A state of another strategy is refused, naming both.
    let mgdt = build_strategy("mgdt", &params, None).unwrap();
    let mut mtro = build_strategy("mtro", &params, Some(&stats)).unwrap();
    let err = mtro
        .restore_state(&mgdt.save_state().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("mtro") && err.contains("mgdt"), "{err}");
}
