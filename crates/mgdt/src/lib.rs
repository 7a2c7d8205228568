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
//! - [`MultiGameDecisionTransformer`]: the forward pass, one struct per block
//!   ([`Embeddings`], [`Block`] = [`LayerNorm`] + [`Attention`] + [`Mlp`]).
//!
//! f32 is the exact mode: the parity tests hold it to the NumPy reference
//! in `tools/reference/` within 1e-4.
//!
//! ```
//! use mgdt::{Config, Weights, MultiGameDecisionTransformer};
//! let weights = Weights::random(&Config::tiny(), 0)?;
//! let model = MultiGameDecisionTransformer::new(&weights)?;
//! assert_eq!(model.config().num_tokens(), 156);
//! # Ok::<(), mgdt::Error>(())
//! ```

pub mod config;
pub mod error;
pub mod model;
mod ops;
pub mod policy;
mod sliced;
pub mod weights;

pub use config::Config;
pub use error::{Error, Result};
pub use model::{
    Attention, Block, Embeddings, Inputs, LayerNorm, Linear, MatmulBackend, Mlp,
    MultiGameDecisionTransformer, Outputs, Precision,
};
pub use policy::{FirstPass, PrefixCache};
pub use weights::Weights;
