//! One model, many agents, one model call per pass: eight agents step
//! together through `Engine::step_batch`, each with its own window, strategy
//! state and random draws.
//!
//! Run: `cargo run --example batched_agents [WEIGHTS.safetensors]`.

use mtro_engine::{Agent, AgentSpec, Engine, Frame, Observation, StrategyKind, StrategySpec};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let engine = match std::env::args().nth(1) {
        Some(path) => Engine::load(path)?,
        None => Engine::random(&mgdt::Config::tiny(), 0)?,
    };
    let games = ["Breakout", "Pong", "MsPacman", "Qbert"];
    let mut agents: Vec<Agent> = (0..8)
        .map(|i| {
            let spec = AgentSpec::new(
                games[i % games.len()],
                StrategySpec::builtin(StrategyKind::Mgdt),
            );
            engine.agent(spec.with_seed(i as u64))
        })
        .collect::<Result<_, _>>()?;
    // Each agent's own (here: synthetic) 84 x 84 frames.
    let frames: Vec<Vec<u8>> = (0..agents.len())
        .map(|i| (0..84 * 84).map(|p| ((p * (i + 1)) % 251) as u8).collect())
        .collect();
    for step in 1..=5 {
        let observations: Vec<Observation> = frames
            .iter()
            .map(|f| Observation {
                frame: Frame::Preprocessed(f),
                reward: 0.0,
            })
            .collect();
        let mut refs: Vec<&mut Agent> = agents.iter_mut().collect();
        let actions = engine.step_batch(&mut refs, &observations)?;
        let summary: Vec<String> = agents
            .iter()
            .zip(&actions)
            .map(|(a, act)| format!("{}:{}", a.game().name, act.ale))
            .collect();
        println!("step {step}: {}", summary.join(" "));
    }
    Ok(())
}
