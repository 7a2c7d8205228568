//! The token layout of a window: which token slots exist, which survive
//! `single_return_token`, which key each query may see, and where the
//! heads read (`spec/mgdt.md`, "Token sequence" and "Attention mask").
//! The candle reference and the packed engine both build their masks here.

use crate::config::Config;

/// The token slots of one window and the attention rule over them.
///
/// Per timestep the slots are the frame's patches, then the return token,
/// the action token and (with `predict_reward`) the reward token.
///
/// ```
/// use mgdt::{Config, TokenLayout};
/// let layout = TokenLayout::new(&Config::tiny());
/// assert_eq!(layout.num_tokens(), 156);
/// // Patches of one frame see each other; nothing sees a later timestep.
/// assert!(layout.allowed(0, 35) && !layout.allowed(0, 39));
/// ```
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenLayout {
    window: usize,
    patches: usize,
    per_step: usize,
    keep: Vec<bool>,
    predict_reward: bool,
}

/// What a token slot holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Token {
    /// Patch `index` of timestep `t`'s frame.
    Patch {
        /// The timestep.
        t: usize,
        /// The patch, row-major over the frame.
        index: usize,
    },
    /// Timestep `t`'s return-to-go.
    Return(usize),
    /// Timestep `t`'s action.
    Action(usize),
    /// Timestep `t`'s reward.
    Reward(usize),
}

impl TokenLayout {
    /// The layout of `c`'s window.
    pub fn new(c: &Config) -> Self {
        let (tps, p) = (c.tokens_per_step(), c.num_patches());
        let keep = (0..c.num_tokens())
            .map(|i| !(c.single_return_token && i >= tps && i % tps == p))
            .collect();
        TokenLayout {
            window: c.window,
            patches: p,
            per_step: tps,
            keep,
            predict_reward: c.predict_reward,
        }
    }

    /// Token slots per window.
    pub fn num_tokens(&self) -> usize {
        self.keep.len()
    }

    /// What slot `s` holds.
    pub fn token(&self, s: usize) -> Token {
        let (t, j) = (s / self.per_step, s % self.per_step);
        match j.checked_sub(self.patches) {
            None => Token::Patch { t, index: j },
            Some(0) => Token::Return(t),
            Some(1) => Token::Action(t),
            Some(_) => Token::Reward(t),
        }
    }

    /// Whether slot `s` survives `single_return_token`: a dropped return
    /// token is embedded as zeros and is never a key (not even for itself).
    pub fn kept(&self, s: usize) -> bool {
        self.keep[s]
    }

    /// Whether query slot `q` may attend to key slot `k`: causal, every
    /// patch of a frame sees every patch of the same frame, and dropped
    /// return tokens are never keys.
    pub fn allowed(&self, q: usize, k: usize) -> bool {
        let is_patch = |i: usize| i % self.per_step < self.patches;
        let same_frame = is_patch(q) && is_patch(k) && q / self.per_step == k / self.per_step;
        self.keep[k] && (k <= q || same_frame)
    }

    /// [`Self::allowed`] for every query of `queries` and key of `keys`,
    /// `[queries][keys]` row-major.
    pub fn mask(&self, queries: &[usize], keys: &[usize]) -> Vec<bool> {
        queries
            .iter()
            .flat_map(|&q| keys.iter().map(move |&k| self.allowed(q, k)))
            .collect()
    }

    /// Every slot, in order.
    pub fn all_slots(&self) -> Vec<usize> {
        (0..self.num_tokens()).collect()
    }

    /// The slot whose output the return head reads for timestep `t`: the
    /// frame's last patch.
    pub fn return_read_slot(&self, t: usize) -> usize {
        t * self.per_step + self.patches - 1
    }

    /// The slot whose output the action head reads for timestep `t`: the
    /// return token.
    pub fn action_read_slot(&self, t: usize) -> usize {
        t * self.per_step + self.patches
    }

    /// The slot whose output the reward head reads for timestep `t`: the
    /// action token (`None` without `predict_reward`).
    pub fn reward_read_slot(&self, t: usize) -> Option<usize> {
        self.predict_reward
            .then_some(t * self.per_step + self.patches + 1)
    }

    /// Slots of the agent step's first pass: the patches of timestep 0,
    /// which attend only to each other, so the return logits of timestep 0
    /// depend on them alone.
    pub fn first_pass_slots(&self) -> Vec<usize> {
        (0..self.patches).collect()
    }

    /// Slots of the second pass: every later slot up to the last
    /// timestep's action read slot, without the dropped return tokens
    /// (never keys, never read) except that read slot itself.
    pub fn second_pass_slots(&self) -> Vec<usize> {
        let last = self.action_read_slot(self.window - 1);
        (self.patches..=last)
            .filter(|&s| self.keep[s] || s == last)
            .collect()
    }
}
