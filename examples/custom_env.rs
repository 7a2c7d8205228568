//! An MGDT agent driving an environment that is not the ALE: a tiny "catch"
//! game written here, rendered to RGB frames, showing the frame and reward
//! plumbing of the high-level API.
//!
//! Run: `cargo run --example custom_env [WEIGHTS.safetensors]` (random tiny
//! weights without an argument: the agent then plays at random, which is the point
//! of a plumbing example, not of a benchmark).

use mtro_engine::{AgentSpec, Engine, Frame, Observation, StrategyKind, StrategySpec};

const W: usize = 160;
const H: usize = 210;

/// A ball falls from the top; the paddle at the bottom must be under it.
struct Catch {
    ball_x: usize,
    ball_y: usize,
    paddle_x: usize,
    rng: u64,
}

impl Catch {
    fn new(seed: u64) -> Self {
        let mut c = Catch {
            ball_x: 0,
            ball_y: 0,
            paddle_x: W / 2,
            rng: seed | 1,
        };
        c.drop_ball();
        c
    }

    fn next_rand(&mut self) -> u64 {
        // xorshift: enough randomness for a toy game.
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        self.rng
    }

    fn drop_ball(&mut self) {
        self.ball_x = 8 + (self.next_rand() % (W as u64 - 16)) as usize;
        self.ball_y = 0;
    }

    /// Applies an ALE action id (Breakout's minimal set: NOOP, FIRE, RIGHT, LEFT).
    fn step(&mut self, ale_action: u8) -> f32 {
        match ale_action {
            3 => self.paddle_x = (self.paddle_x + 8).min(W - 12),
            4 => self.paddle_x = self.paddle_x.saturating_sub(8).max(12),
            _ => {}
        }
        self.ball_y += 10;
        if self.ball_y < H - 20 {
            return 0.0;
        }
        let caught = self.ball_x.abs_diff(self.paddle_x) <= 14;
        self.drop_ball();
        if caught {
            1.0
        } else {
            -1.0
        }
    }

    fn render(&self) -> Vec<u8> {
        let mut rgb = vec![0u8; W * H * 3];
        let mut rect = |x0: usize, y0: usize, w: usize, h: usize, color: [u8; 3]| {
            for y in y0..(y0 + h).min(H) {
                for x in x0.saturating_sub(w / 2)..(x0 + w / 2).min(W) {
                    rgb[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&color);
                }
            }
        };
        rect(self.ball_x, self.ball_y, 6, 6, [236, 236, 236]);
        rect(self.paddle_x, H - 14, 24, 4, [200, 72, 72]);
        rgb
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let engine = match std::env::args().nth(1) {
        Some(path) => Engine::load(path)?,
        None => Engine::random(&mgdt::Config::tiny(), 0)?,
    };
    // Breakout's action set (NOOP, FIRE, RIGHT, LEFT) is the one the toy game understands.
    let spec = AgentSpec::new("Breakout", StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(7);
    let mut agent = engine.agent(spec)?;
    for episode in 0..2 {
        let mut env = Catch::new(episode + 1);
        agent.reset();
        let (mut reward, mut score) = (0.0f32, 0.0f32);
        for _ in 0..60 {
            let frame = env.render();
            let action = agent.step(Observation {
                frame: Frame::Rgb {
                    data: &frame,
                    width: W,
                    height: H,
                },
                reward,
            })?;
            reward = env.step(action.ale);
            score += reward;
        }
        let d = agent.last_decision().expect("the agent has stepped");
        println!(
            "episode {episode}: score {score:+}, last target return {}, last action {} (ALE {}), P(action) max {:.3}",
            d.target_return,
            d.action.full,
            d.action.ale,
            d.p_action.iter().cloned().fold(0.0, f32::max)
        );
    }
    Ok(())
}
