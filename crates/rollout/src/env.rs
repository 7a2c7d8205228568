//! One Atari environment as the MGDT reference evaluated it: dopamine's
//! preprocessing over the ALE (frame skip 4 with summed rewards, max-pool of
//! the last two grayscale frames, area resize to 84 x 84, JPEG round trip),
//! minimal action set, no terminal on life loss, a step cap.

use std::path::PathBuf;

use crate::ale::{Ale, AleOptions};
use crate::error::{Result, RolloutError};
use crate::games::Game;
use crate::preprocess::Preprocessor;

/// Sticky-action probability when [`EnvConfig::sticky_actions`] is on.
pub const STICKY_ACTION_PROBABILITY: f32 = 0.25;

/// Salt of the sticky-action draws' key, so they never share a stream with
/// anything else derived from the episode seed.
const STICKY_SALT: u64 = 0x5354_4943_4b59_0001;

/// Environment settings; the defaults are the reference evaluation's.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvConfig {
    /// Emulator frames per agent step (rewards summed). Default 4.
    pub frame_skip: u32,
    /// Sticky actions (Machado et al. 2018): on every emulator frame, with
    /// probability 0.25, the previous frame's action is repeated instead of
    /// the agent's. Default off (the reference evaluated without them). The
    /// draws are this crate's (a splitmix64 stream keyed by the episode
    /// seed), not ALE's, because ALE 0.6 does not save the repeated action:
    /// this way an episode with sticky actions can be saved and continued.
    pub sticky_actions: bool,
    /// Agent steps after which an episode is cut ("capped"). Default 27,000.
    pub max_steps: u64,
    /// JPEG round trip at quality 95 on every model frame. Default on.
    pub jpeg: bool,
    /// Folder of ROM files; `None` tries `MTRO_ROM_DIR`, then `ale_py`.
    pub rom_dir: Option<PathBuf>,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            frame_skip: 4,
            sticky_actions: false,
            max_steps: 27_000,
            jpeg: true,
            rom_dir: None,
        }
    }
}

impl EnvConfig {
    /// Checks the settings' ranges.
    pub fn validate(&self) -> Result<()> {
        if self.frame_skip == 0 {
            return Err(RolloutError::InvalidInput(
                "frame_skip: expected at least 1, found 0".into(),
            ));
        }
        if self.max_steps == 0 {
            return Err(RolloutError::InvalidInput(
                "max_steps: expected at least 1 agent step, found 0".into(),
            ));
        }
        Ok(())
    }
}

/// The emulator seed of one episode: a deterministic mix of the run seed and
/// the episode index, so any episode can be replayed alone.
///
/// `h = splitmix64(splitmix64(run_seed) ^ episode_index)`, then
/// `1 + h % (2^31 - 1)`: ALE takes a positive C `int`, and 0 would mean
/// "seed from the clock".
///
/// ```
/// let s = rollout::episode_seed(7, 3);
/// assert_eq!(s, rollout::episode_seed(7, 3));
/// assert_ne!(s, rollout::episode_seed(7, 4));
/// assert!(s >= 1 && s <= i32::MAX as u32);
/// ```
pub fn episode_seed(run_seed: u64, episode_index: u64) -> u32 {
    let h = splitmix64(splitmix64(run_seed) ^ episode_index);
    (1 + h % (i32::MAX as u64)) as u32
}

/// The splitmix64 finalizer (Steele, Lea, Flood 2014).
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// What one agent step returned.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutcome {
    /// Raw reward summed over the skipped frames.
    pub reward: f32,
    /// The game ended (ALE game over).
    pub game_over: bool,
    /// The step cap ended the episode (and the game did not).
    pub capped: bool,
    /// The model frame after the step (84 x 84).
    pub frame: Vec<u8>,
}

impl StepOutcome {
    /// The episode is over (game over or cap).
    pub fn done(&self) -> bool {
        self.game_over || self.capped
    }
}

/// Everything an [`AtariEnv`] needs to continue an episode exactly where
/// [`AtariEnv::save_state`] left it (between two agent steps).
#[derive(Clone, Debug, PartialEq)]
pub struct EnvState {
    /// The emulator ([`Ale::save_system_state`]).
    pub ale: Vec<u8>,
    /// The two grayscale screens of the max-pool buffers (a step cut short
    /// by game over pools the previous step's screens).
    pub screens: [Vec<u8>; 2],
    /// Agent steps taken in the episode.
    pub steps: u64,
    /// The life counter after the last step.
    pub lives: i32,
    /// Lives lost so far.
    pub lives_lost: u32,
    /// Sticky-action draws taken so far (0 without sticky actions).
    pub sticky_draws: u64,
    /// The action of the last emulator frame, the one a sticky frame repeats.
    pub last_action: u8,
}

/// The sticky-action state: a counter-based stream (so saving it is two
/// numbers) and the action of the last emulator frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Sticky {
    key: u64,
    draws: u64,
    last: u8,
}

impl Sticky {
    fn new(seed: u32) -> Sticky {
        Sticky {
            key: splitmix64(u64::from(seed) ^ STICKY_SALT),
            draws: 0,
            last: 0,
        }
    }

    /// The action this frame runs: the previous frame's with probability
    /// [`STICKY_ACTION_PROBABILITY`], else `action`.
    fn frame_action(&mut self, action: u8) -> u8 {
        let h = splitmix64(self.key.wrapping_add(self.draws));
        self.draws += 1;
        // 24 uniform bits: exactly representable in an f32.
        let u = (h >> 40) as f32 / (1u32 << 24) as f32;
        if u >= STICKY_ACTION_PROBABILITY {
            self.last = action;
        }
        self.last
    }
}

/// An ALE game with dopamine's preprocessing.
#[derive(Debug)]
pub struct AtariEnv {
    ale: Ale,
    game: &'static Game,
    cfg: EnvConfig,
    pre: Preprocessor,
    screens: [Vec<u8>; 2],
    steps: u64,
    lives: i32,
    lives_lost: u32,
    sticky: Sticky,
}

impl AtariEnv {
    /// Finds `game`'s ROM (see [`crate::roms`]) and loads it.
    pub fn new(game: &'static Game, cfg: &EnvConfig) -> Result<AtariEnv> {
        cfg.validate()?;
        let rom = crate::roms::find_rom(game, cfg.rom_dir.as_deref())?;
        let ale = Ale::new(&rom, Self::ale_options(1))?;
        let n = ale.width() * ale.height();
        Ok(AtariEnv {
            ale,
            game,
            cfg: cfg.clone(),
            pre: Preprocessor::new(cfg.jpeg)?,
            screens: [vec![0; n], vec![0; n]],
            steps: 0,
            lives: 0,
            lives_lost: 0,
            sticky: Sticky::default(),
        })
    }

    /// ALE's own sticky actions stay off: this environment draws them (see
    /// [`EnvConfig::sticky_actions`]).
    fn ale_options(seed: u32) -> AleOptions {
        AleOptions {
            seed,
            repeat_action_probability: 0.0,
        }
    }

    /// The game.
    pub fn game(&self) -> &'static Game {
        self.game
    }

    /// The settings.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The underlying emulator (for screens, lives, the runtime action set).
    pub fn ale(&mut self) -> &mut Ale {
        &mut self.ale
    }

    /// Agent steps taken in this episode.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Lives lost so far in this episode (decreases of ALE's life counter).
    pub fn lives_lost(&self) -> u32 {
        self.lives_lost
    }

    /// Emulator frames of this episode.
    pub fn frames(&mut self) -> u64 {
        self.ale.episode_frame_number()
    }

    /// Starts an episode with emulator seed `seed` (see [`episode_seed`]) and
    /// returns the first model frame: the reset screen pooled with a zero
    /// frame, i.e. the reset screen itself, as dopamine does.
    pub fn reset(&mut self, seed: u32) -> Result<Vec<u8>> {
        self.ale.reload(Self::ale_options(seed))?;
        self.sticky = Sticky::new(seed);
        self.steps = 0;
        self.lives_lost = 0;
        self.lives = self.ale.lives();
        self.ale.screen_grayscale(&mut self.screens[0])?;
        self.screens[1].fill(0);
        let (w, h) = (self.ale.width(), self.ale.height());
        self.pre.pooled(&self.screens[0], &self.screens[1], w, h)
    }

    /// One agent step with full-set action `full_action` (mapped to the
    /// game's minimal set, NOOP when absent): `frame_skip` emulator frames,
    /// rewards summed, stopping early at game over; the screens of the last
    /// two frames are max-pooled. In dopamine's order (`AtariPreprocessing.step`
    /// since dopamine-rl 4.0.5, what the MGDT notebook installs): each frame
    /// of the last two is read into its pool buffer, then the step stops if
    /// the game is over. So a game that ends on the step's frame 3 or 4 has
    /// its final screen in the pooled frame; a buffer the step did not reach
    /// keeps the previous step's screen. (Dopamine up to 4.0.2, which wrote
    /// the DQN Replay Dataset, stopped before reading; no model frame of the
    /// dataset comes from a terminal step.)
    pub fn step(&mut self, full_action: u8) -> Result<StepOutcome> {
        if full_action as usize >= crate::games::NUM_FULL_ACTIONS {
            return Err(RolloutError::InvalidAction {
                action: full_action,
            });
        }
        let action = self.game.to_minimal(full_action);
        let skip = self.cfg.frame_skip as usize;
        let mut reward = 0i64;
        let mut game_over = false;
        for t in 0..skip {
            let a = if self.cfg.sticky_actions {
                self.sticky.frame_action(action)
            } else {
                action
            };
            reward += self.ale.act(a)? as i64;
            let lives = self.ale.lives();
            if lives < self.lives {
                self.lives_lost += (self.lives - lives) as u32;
            }
            self.lives = lives;
            if t + 2 >= skip {
                // With no frame skip there is nothing to pool: keep the one screen.
                let slot = if skip == 1 { 0 } else { t + 2 - skip };
                self.ale.screen_grayscale(&mut self.screens[slot])?;
            }
            if self.ale.game_over() {
                game_over = true;
                break;
            }
        }
        self.steps += 1;
        let (w, h) = (self.ale.width(), self.ale.height());
        let frame = if skip == 1 {
            self.pre.gray(&self.screens[0], w, h)?
        } else {
            self.pre.pooled(&self.screens[0], &self.screens[1], w, h)?
        };
        Ok(StepOutcome {
            reward: reward as f32,
            game_over,
            capped: !game_over && self.steps >= self.cfg.max_steps,
            frame,
        })
    }

    /// The episode's state between two steps.
    pub fn save_state(&mut self) -> Result<EnvState> {
        Ok(EnvState {
            ale: self.ale.save_system_state()?,
            screens: self.screens.clone(),
            steps: self.steps,
            lives: self.lives,
            lives_lost: self.lives_lost,
            sticky_draws: self.sticky.draws,
            last_action: self.sticky.last,
        })
    }

    /// Continues an episode saved by [`AtariEnv::save_state`] with emulator
    /// seed `seed` (the episode's, so the settings match its start).
    pub fn restore_state(&mut self, seed: u32, state: &EnvState) -> Result<()> {
        let n = self.ale.width() * self.ale.height();
        if state.screens.iter().any(|s| s.len() != n) {
            return Err(RolloutError::InvalidInput(format!(
                "saved screens: expected {n} bytes each, found {} and {}",
                state.screens[0].len(),
                state.screens[1].len()
            )));
        }
        self.ale.reload(Self::ale_options(seed))?;
        self.ale.restore_system_state(&state.ale)?;
        self.sticky = Sticky {
            draws: state.sticky_draws,
            last: state.last_action,
            ..Sticky::new(seed)
        };
        self.screens = state.screens.clone();
        self.steps = state.steps;
        self.lives = state.lives;
        self.lives_lost = state.lives_lost;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sticky_frames_repeat_the_previous_action_a_quarter_of_the_time() {
        let mut s = Sticky::new(7);
        assert_eq!(s.last, 0, "ALE starts from NOOP");
        let n = 200_000u64;
        let mut repeats = 0u64;
        for i in 0..n {
            // A new action every frame (repeats chain for far fewer than 200
            // frames), so a repeat is visible as an older one.
            let a = 1 + (i % 200) as u8;
            let before = s.last;
            let got = s.frame_action(a);
            assert!(got == a || got == before);
            if got != a {
                repeats += 1;
            }
        }
        assert_eq!(s.draws, n);
        // Binomial(n, 0.25): standard deviation ~0.001 of n; 5 sigma.
        let f = repeats as f64 / n as f64;
        assert!((f - 0.25).abs() < 0.005, "repeat fraction {f}");
        // A stream is fixed by its seed and its position, nothing else.
        let (mut a, mut b) = (Sticky::new(7), Sticky::new(8));
        let (xa, xb): (Vec<u8>, Vec<u8>) = (0..64)
            .map(|i| (a.frame_action(i % 5), b.frame_action(i % 5)))
            .unzip();
        assert_ne!(xa, xb, "another seed, other repeats");
        let mut c = Sticky {
            draws: 32,
            last: a.last,
            ..Sticky::new(7)
        };
        let mut a2 = Sticky::new(7);
        for i in 0..32 {
            a2.frame_action(i % 5);
        }
        c.last = a2.last;
        let rest: Vec<u8> = (32..64).map(|i| c.frame_action(i % 5)).collect();
        assert_eq!(rest, xa[32..], "continued from (draws, last)");
    }
}
