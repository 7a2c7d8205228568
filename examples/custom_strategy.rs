//! A user-defined target-return rule plugged into the engine and played on
//! the real ALE: "aim for the 90th percentile of what the model expects".
//!
//! Run: `cargo run --example custom_strategy [WEIGHTS.safetensors]` (needs the
//! ROMs: `tools/setup.sh`).

use std::sync::Arc;

use mtro_engine::mtro::{self, Target, TargetReturnStrategy};
use mtro_engine::rollout::{self, EnvConfig, RunConfig};
use mtro_engine::{Engine, EvalAgent, Sampling, StrategySpec};

/// Puts all mass on the smallest return whose model CDF reaches `quantile`.
struct Quantile {
    quantile: f64,
    return_min: i32,
}

impl TargetReturnStrategy for Quantile {
    fn name(&self) -> &str {
        "quantile-90"
    }

    fn reset(&mut self) {}

    fn target_distribution(&mut self, return_logits: &[f32]) -> Result<Target, mtro::Error> {
        // The model's tempered distribution, as the built-in strategies use it.
        let log_p = mtro::logspace::tempered_log_softmax(return_logits, 0.75);
        let p_model = mtro::logspace::exp_all(&log_p);
        let mut cdf = 0.0;
        let k = p_model
            .iter()
            .position(|p| {
                cdf += p;
                cdf >= self.quantile
            })
            .unwrap_or(p_model.len() - 1);
        let mut log_w = vec![f64::NEG_INFINITY; p_model.len()];
        log_w[k] = 0.0;
        Target::from_log_weights(self.return_min, p_model, log_w, None, None, false)
    }

    fn observe_reward(&mut self, _reward: f32) {}
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let engine = match std::env::args().nth(1) {
        Some(path) => Engine::load(path)?,
        None => Engine::random(&mgdt::Config::tiny(), 0)?,
    };
    let return_min = engine.config().return_min;
    let spec = StrategySpec::Custom(Arc::new(move || {
        Box::new(Quantile {
            quantile: 0.9,
            return_min,
        }) as Box<dyn TargetReturnStrategy>
    }));
    let mut agent = EvalAgent::new(engine.clone(), spec, Sampling::default(), 1);
    let env = EnvConfig {
        max_steps: 100,
        ..EnvConfig::default()
    };
    let mut cfg = RunConfig::new(engine.game("Pong")?, 2, env);
    cfg.batch = 2;
    let results = rollout::run_episodes(&cfg, &mut agent, |event, _| {
        if let rollout::RunEvent::Finished(r) = event {
            println!(
                "Pong episode {}: score {} in {} steps",
                r.episode_index, r.score, r.steps
            );
        }
        Ok(())
    })?;
    let last = &agent.last_decisions()[0];
    println!(
        "{} episodes; last target return {} (the model's 90th percentile)",
        results.len(),
        last.target_return
    );
    Ok(())
}
