//! The model's context window: the last T timesteps of (frame, action,
//! reward), laid out contiguously so the agent builds model inputs with plain
//! slice copies. In the data flow it sits between preprocessing and the model.
//!
//! After [`Window::reset`]: T-1 padding steps (zero frame, action 0, reward 0)
//! then the first frame with action 0, reward 0. [`Window::push`] writes the
//! chosen action and the received raw reward into the current (last) step and
//! appends a new step with the next frame, dropping the oldest.
//!
//! ```
//! use rollout::window::Window;
//! use rollout::preprocess::MODEL_FRAME_LEN;
//! let mut w = Window::new(4).unwrap();
//! w.reset(&vec![7u8; MODEL_FRAME_LEN]).unwrap();
//! assert_eq!(w.actions(), &[0, 0, 0, 0]);
//! assert_eq!(w.frame(2).iter().max(), Some(&0)); // padding
//! assert_eq!(w.frame(3)[0], 7);
//! w.push(3, 1.0, &vec![9u8; MODEL_FRAME_LEN]).unwrap();
//! assert_eq!(w.actions(), &[0, 0, 3, 0]);
//! assert_eq!(w.rewards(), &[0.0, 0.0, 1.0, 0.0]);
//! assert_eq!((w.frame(2)[0], w.frame(3)[0]), (7, 9));
//! ```

use crate::error::{Result, RolloutError};
use crate::games::NUM_FULL_ACTIONS;
use crate::preprocess::MODEL_FRAME_LEN;

/// T timesteps of 84 x 84 x 1 frames, full-set actions and raw rewards.
#[derive(Clone, Debug, PartialEq)]
pub struct Window {
    t: usize,
    frames: Vec<u8>,
    actions: Vec<u8>,
    rewards: Vec<f32>,
}

impl Window {
    /// An all-padding window of `t` timesteps (4 for the released model).
    pub fn new(t: usize) -> Result<Window> {
        if t == 0 {
            return Err(RolloutError::InvalidInput(
                "window length: expected at least 1 timestep, found 0".into(),
            ));
        }
        Ok(Window {
            t,
            frames: vec![0; t * MODEL_FRAME_LEN],
            actions: vec![0; t],
            rewards: vec![0.0; t],
        })
    }

    /// Number of timesteps T.
    pub fn len(&self) -> usize {
        self.t
    }

    /// Always false (a window has at least one timestep); for clippy's sake.
    pub fn is_empty(&self) -> bool {
        false
    }

    fn check_frame(frame: &[u8]) -> Result<()> {
        if frame.len() != MODEL_FRAME_LEN {
            return Err(RolloutError::InvalidInput(format!(
                "window frame: expected 84x84 = {MODEL_FRAME_LEN} bytes, found {}",
                frame.len()
            )));
        }
        Ok(())
    }

    /// Starts an episode: T-1 padding steps, then `first_frame`.
    pub fn reset(&mut self, first_frame: &[u8]) -> Result<()> {
        Self::check_frame(first_frame)?;
        self.frames.fill(0);
        self.actions.fill(0);
        self.rewards.fill(0.0);
        self.frames[(self.t - 1) * MODEL_FRAME_LEN..].copy_from_slice(first_frame);
        Ok(())
    }

    /// Records `action` (full-set id) and raw `reward` for the current step and
    /// appends `next_frame` as the new current step (action 0, reward 0).
    pub fn push(&mut self, action: u8, reward: f32, next_frame: &[u8]) -> Result<()> {
        Self::check_frame(next_frame)?;
        if action as usize >= NUM_FULL_ACTIONS {
            return Err(RolloutError::InvalidAction { action });
        }
        let last = self.t - 1;
        self.actions[last] = action;
        self.rewards[last] = reward;
        self.frames.copy_within(MODEL_FRAME_LEN.., 0);
        self.actions.copy_within(1.., 0);
        self.rewards.copy_within(1.., 0);
        self.frames[last * MODEL_FRAME_LEN..].copy_from_slice(next_frame);
        self.actions[last] = 0;
        self.rewards[last] = 0.0;
        Ok(())
    }

    /// All frames, oldest first: contiguous `[T, 84, 84]` (H, W; 1 channel).
    pub fn frames(&self) -> &[u8] {
        &self.frames
    }

    /// Frame of timestep `i` (0 = oldest). Panics if `i >= len()`.
    pub fn frame(&self, i: usize) -> &[u8] {
        &self.frames[i * MODEL_FRAME_LEN..(i + 1) * MODEL_FRAME_LEN]
    }

    /// The newest frame (the one the next action responds to).
    pub fn current_frame(&self) -> &[u8] {
        self.frame(self.t - 1)
    }

    /// Actions, oldest first (full-set ids; the current step's is 0).
    pub fn actions(&self) -> &[u8] {
        &self.actions
    }

    /// Raw rewards, oldest first (the current step's is 0).
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// A window from saved contents (what [`Window::frames`],
    /// [`Window::actions`] and [`Window::rewards`] returned), checked for
    /// consistent lengths and valid actions.
    pub fn from_parts(frames: Vec<u8>, actions: Vec<u8>, rewards: Vec<f32>) -> Result<Window> {
        let t = actions.len();
        if t == 0 || rewards.len() != t || frames.len() != t * MODEL_FRAME_LEN {
            return Err(RolloutError::InvalidInput(format!(
                "saved window: expected T actions, T rewards and T x {MODEL_FRAME_LEN} frame \
                 bytes with T >= 1, found {} actions, {} rewards, {} frame bytes",
                t,
                rewards.len(),
                frames.len()
            )));
        }
        if let Some(&action) = actions.iter().find(|&&a| a as usize >= NUM_FULL_ACTIONS) {
            return Err(RolloutError::InvalidAction { action });
        }
        Ok(Window {
            t,
            frames,
            actions,
            rewards,
        })
    }
}
