//! Typed errors of the model crate.

use std::path::PathBuf;

/// Everything that can go wrong while loading weights or running the model.
///
/// Every variant names what was expected and what was found, so a binary can
/// print it as is (after adding its own context, such as a flag name).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The weights file could not be read at all.
    #[error("cannot read weights file {path}: {source}")]
    Io {
        /// The file that was being read.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid safetensors file (truncated, corrupted, not safetensors).
    #[error("{path} is not a valid safetensors file ({reason}); re-run the converter (tools/convert_checkpoint.py) or re-download it")]
    Format {
        /// The file that failed to parse.
        path: PathBuf,
        /// What the parser reported.
        reason: String,
    },
    /// A metadata key that the config needs is missing or unparsable.
    #[error("{path}: metadata key `{key}` {problem}; files written by tools/convert_checkpoint.py carry the full model config")]
    Metadata {
        /// The weights file.
        path: PathBuf,
        /// The metadata key, e.g. `mgdt.d_model`.
        key: String,
        /// What is wrong with it.
        problem: String,
    },
    /// The config itself is inconsistent (e.g. d_model not divisible by the number of heads).
    #[error("invalid model config: {0}")]
    Config(String),
    /// Running the model failed: worker threads that cannot start, a kernel
    /// this CPU lacks, a pass that panicked, or a first pass that does not
    /// belong to the second.
    #[error("model run failed: {0}")]
    Runtime(String),
    /// A tensor the config requires is absent.
    #[error("missing tensor `{name}` (expected shape {expected:?})")]
    MissingTensor {
        /// The tensor name, in the reference's `module/param` spelling.
        name: String,
        /// The shape the config implies.
        expected: Vec<usize>,
    },
    /// A tensor has a shape other than the config implies.
    #[error("tensor `{name}` has shape {found:?}, expected {expected:?}")]
    TensorShape {
        /// The tensor name.
        name: String,
        /// The shape the config implies.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// A tensor has a dtype other than f32.
    #[error("tensor `{name}` has dtype {found}, expected F32")]
    TensorDtype {
        /// The tensor name.
        name: String,
        /// The dtype in the file.
        found: String,
    },
    /// A tensor the model does not know is present (a file for another architecture).
    #[error("unexpected tensor `{name}` in {path}: not a parameter of this model config")]
    UnexpectedTensor {
        /// The weights file.
        path: PathBuf,
        /// The unknown tensor name.
        name: String,
    },
    /// Model inputs of the wrong shape, dtype or range.
    #[error("invalid model input `{name}`: {problem}")]
    Input {
        /// The input name (`observations`, `returns`, `actions`, `rewards`).
        name: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// An error of the tensor library.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, Error>;
