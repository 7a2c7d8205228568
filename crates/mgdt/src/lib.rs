//! # mgdt: the Multi-Game Decision Transformer in Rust
//!
//! Step four of the engine's data flow (emulator -> preprocessing -> window ->
//! **model** -> target-return strategy -> action): this crate turns a batch of
//! 4-step windows (frames, returns, actions, rewards) into the three heads'
//! logits, exactly as the reference JAX/Haiku model of Lee et al. (2022) does.
//!
//! - [`Config`]: the hyper-parameters, read from the weights file's metadata.
//! - [`Weights`]: a checked safetensors file (names as in the official
//!   checkpoint; written by `tools/convert_checkpoint.py`), or random weights.
//! - [`TokenLayout`]: the token slots of a window, the attention mask and
//!   where the heads read.
//! - [`MultiGameDecisionTransformer`]: the reference forward pass on candle,
//!   one struct per Haiku module ([`Embeddings`], [`Block`] = [`LayerNorm`] +
//!   [`Attention`] + [`Mlp`], [`Linear`]).
//!
//! The engine's fast path, on packed kernels, is the crate `mgdt-packed`
//! (crate `mtro-engine`'s `MatmulBackend` names the choice). This crate
//! depends on candle alone. The parity tests hold both paths to the NumPy
//! reference in `tools/reference/` within 1e-4.
//!
//! ```
//! use mgdt::{Config, Weights, MultiGameDecisionTransformer};
//! let weights = Weights::random(&Config::tiny(), 0)?;
//! let model = MultiGameDecisionTransformer::new(&weights)?;
//! assert_eq!(model.config().num_tokens(), 156);
//! # Ok::<(), mgdt::Error>(())
//! ```

#![forbid(unsafe_code)]

pub mod config;
pub mod error;
pub mod layout;
pub mod model;
pub mod weights;

pub use config::Config;
pub use error::{Error, Result};
pub use layout::{Token, TokenLayout};
pub use model::{
    Attention, Block, Embeddings, Inputs, LayerNorm, Linear, Mlp, MultiGameDecisionTransformer,
    Outputs,
};
pub use weights::Weights;
