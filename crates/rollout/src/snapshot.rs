//! An episode saved between two agent steps ([`EpisodeSnapshot`]), and its
//! byte layout: everything [`crate::run_episodes`] needs to continue it
//! exactly (the emulator, the window, the step, the score) plus the agent's
//! own bytes ([`crate::Agent::save_episode`]).
//!
//! Layout (little-endian): the magic `MTROEP02`, the fields in declaration
//! order (byte strings and the game name as a `u32` length and the bytes;
//! `gif_bytes` as `u64::MAX` when absent), then an FNV-1a 64 checksum of
//! everything before it, so a damaged file is refused before its emulator
//! bytes reach ALE (which aborts on a malformed state). Files of the first
//! layout, `MTROEP01` (no sticky-action state, no recording: neither could
//! be saved then), are read too.

use std::time::Duration;

use crate::env::EnvState;
use crate::error::{Result, RolloutError};
use crate::games::{self, Game};
use crate::window::Window;

const MAGIC: &[u8; 8] = b"MTROEP02";
const MAGIC_V1: &[u8; 8] = b"MTROEP01";

/// One in-flight episode, saved between two agent steps.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSnapshot {
    /// The game.
    pub game: &'static Game,
    /// The job's tag ([`crate::EpisodeJob::tag`]).
    pub tag: u32,
    /// Episode index within the run.
    pub episode_index: u64,
    /// Emulator seed of the episode.
    pub seed: u32,
    /// The agent step about to be taken, from 1.
    pub step: u64,
    /// Raw score so far.
    pub score: f64,
    /// Wall time the episode has run so far.
    pub elapsed: Duration,
    /// The model's window.
    pub window: Window,
    /// The emulator and the preprocessing buffers.
    pub env: EnvState,
    /// Length of the episode's GIF recording at the snapshot, if it is
    /// recorded ([`crate::record::GifRecorder::save`]).
    pub gif_bytes: Option<u64>,
    /// The agent's state of the episode ([`crate::Agent::save_episode`]).
    pub agent: Vec<u8>,
}

/// FNV-1a, 64 bits: enough to catch truncation and damage (not an adversary).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn put_bytes(out: &mut Vec<u8>, b: &[u8]) {
    out.extend_from_slice(&(b.len() as u32).to_le_bytes());
    out.extend_from_slice(b);
}

struct Reader<'a> {
    b: &'a [u8],
}

fn bad(what: &str) -> RolloutError {
    RolloutError::InvalidInput(format!("episode snapshot: {what}"))
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.b.len() < n {
            return Err(bad("truncated"));
        }
        let (a, rest) = self.b.split_at(n);
        self.b = rest;
        Ok(a)
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn bytes(&mut self) -> Result<Vec<u8>> {
        let n = self.u32()? as usize;
        Ok(self.take(n)?.to_vec())
    }
}

impl EpisodeSnapshot {
    /// The snapshot as bytes (see the module's layout).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut o = Vec::with_capacity(self.window.frames().len() + self.env.ale.len() + 70_000);
        o.extend_from_slice(MAGIC);
        put_bytes(&mut o, self.game.name.as_bytes());
        o.extend_from_slice(&self.tag.to_le_bytes());
        o.extend_from_slice(&self.episode_index.to_le_bytes());
        o.extend_from_slice(&self.seed.to_le_bytes());
        o.extend_from_slice(&self.step.to_le_bytes());
        o.extend_from_slice(&self.score.to_bits().to_le_bytes());
        o.extend_from_slice(&(self.elapsed.as_nanos() as u64).to_le_bytes());
        put_bytes(&mut o, self.window.frames());
        put_bytes(&mut o, self.window.actions());
        let rewards: Vec<u8> = self
            .window
            .rewards()
            .iter()
            .flat_map(|r| r.to_bits().to_le_bytes())
            .collect();
        put_bytes(&mut o, &rewards);
        put_bytes(&mut o, &self.env.ale);
        put_bytes(&mut o, &self.env.screens[0]);
        put_bytes(&mut o, &self.env.screens[1]);
        o.extend_from_slice(&self.env.steps.to_le_bytes());
        o.extend_from_slice(&self.env.lives.to_le_bytes());
        o.extend_from_slice(&self.env.lives_lost.to_le_bytes());
        o.extend_from_slice(&self.env.sticky_draws.to_le_bytes());
        o.push(self.env.last_action);
        o.extend_from_slice(&self.gif_bytes.unwrap_or(u64::MAX).to_le_bytes());
        put_bytes(&mut o, &self.agent);
        let sum = fnv1a(&o);
        o.extend_from_slice(&sum.to_le_bytes());
        o
    }

    /// Reads bytes written by [`EpisodeSnapshot::to_bytes`]; damaged or
    /// foreign bytes are an error, never a guess.
    pub fn from_bytes(bytes: &[u8]) -> Result<EpisodeSnapshot> {
        let v1 = bytes.len() >= MAGIC.len() && &bytes[..MAGIC.len()] == MAGIC_V1;
        if bytes.len() < MAGIC.len() + 8 || (&bytes[..MAGIC.len()] != MAGIC && !v1) {
            return Err(bad("expected the magic MTROEP02 (not an episode snapshot)"));
        }
        let (body, sum) = bytes.split_at(bytes.len() - 8);
        if fnv1a(body) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
            return Err(bad("checksum mismatch (the file is damaged)"));
        }
        let mut r = Reader {
            b: &body[MAGIC.len()..],
        };
        let name = String::from_utf8(r.bytes()?).map_err(|_| bad("game name not UTF-8"))?;
        let game = games::lookup(&name)?;
        let tag = r.u32()?;
        let episode_index = r.u64()?;
        let seed = r.u32()?;
        let step = r.u64()?;
        let score = f64::from_bits(r.u64()?);
        let elapsed = Duration::from_nanos(r.u64()?);
        let frames = r.bytes()?;
        let actions = r.bytes()?;
        let rewards: Vec<f32> = r
            .bytes()?
            .chunks(4)
            .map(|c| {
                c.try_into()
                    .map(|a| f32::from_bits(u32::from_le_bytes(a)))
                    .map_err(|_| bad("window rewards"))
            })
            .collect::<Result<_>>()?;
        let window = Window::from_parts(frames, actions, rewards)?;
        let ale = r.bytes()?;
        let screens = [r.bytes()?, r.bytes()?];
        let steps = r.u64()?;
        let lives = r.u32()? as i32;
        let lives_lost = r.u32()?;
        let (sticky_draws, last_action, gif_bytes) = if v1 {
            (0, 0, None)
        } else {
            let draws = r.u64()?;
            let last = r.take(1)?[0];
            let gif = Some(r.u64()?).filter(|&n| n != u64::MAX);
            (draws, last, gif)
        };
        let agent = r.bytes()?;
        if !r.b.is_empty() {
            return Err(bad("trailing bytes"));
        }
        Ok(EpisodeSnapshot {
            game,
            tag,
            episode_index,
            seed,
            step,
            score,
            elapsed,
            window,
            env: EnvState {
                ale,
                screens,
                steps,
                lives,
                lives_lost,
                sticky_draws,
                last_action,
            },
            gif_bytes,
            agent,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::MODEL_FRAME_LEN;

    #[test]
    fn bytes_round_trip_and_damage_is_refused() {
        let mut window = Window::new(4).unwrap();
        window.reset(&vec![3u8; MODEL_FRAME_LEN]).unwrap();
        window.push(5, -1.5, &vec![9u8; MODEL_FRAME_LEN]).unwrap();
        let s = EpisodeSnapshot {
            game: games::lookup("Pong").unwrap(),
            tag: 2,
            episode_index: 7,
            seed: 12345,
            step: 42,
            score: -3.0,
            elapsed: Duration::from_millis(1500),
            window,
            env: EnvState {
                ale: vec![1, 2, 3],
                screens: [vec![4; 10], vec![5; 10]],
                steps: 41,
                lives: -1,
                lives_lost: 2,
                sticky_draws: 123,
                last_action: 4,
            },
            gif_bytes: Some(4567),
            agent: vec![9; 17],
        };
        let b = s.to_bytes();
        assert_eq!(EpisodeSnapshot::from_bytes(&b).unwrap(), s);
        let mut damaged = b.clone();
        damaged[100] ^= 1;
        assert!(EpisodeSnapshot::from_bytes(&damaged)
            .unwrap_err()
            .to_string()
            .contains("checksum"));
        assert!(EpisodeSnapshot::from_bytes(&b[..b.len() - 1]).is_err());
        assert!(EpisodeSnapshot::from_bytes(b"nonsense").is_err());
        let none = EpisodeSnapshot {
            gif_bytes: None,
            ..s.clone()
        };
        assert_eq!(EpisodeSnapshot::from_bytes(&none.to_bytes()).unwrap(), none);
        // The first layout: no sticky state, no recording.
        let mut v1 = b"MTROEP01".to_vec();
        let body = &b[8..b.len() - 8];
        let agent_at = body.len() - (4 + 17);
        v1.extend_from_slice(&body[..agent_at - (8 + 1 + 8)]);
        v1.extend_from_slice(&body[agent_at..]);
        let sum = fnv1a(&v1);
        v1.extend_from_slice(&sum.to_le_bytes());
        let old = EpisodeSnapshot::from_bytes(&v1).unwrap();
        assert_eq!(
            (old.env.sticky_draws, old.env.last_action, old.gif_bytes),
            (0, 0, None)
        );
        assert_eq!(old.agent, s.agent);
    }
}
