//! The error of reading a run's replay logs.

use std::path::PathBuf;

/// Errors of reading replay logs; each names the file (or folder).
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A file could not be opened or read.
    #[error("{}: cannot read: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file is not valid gzip.
    #[error("{}: not a valid gzip file: {source}", path.display())]
    Gzip {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: std::io::Error,
    },
    /// A malformed `.npy` array.
    #[error("{}: {reason}", path.display())]
    Npy {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// An array of the wrong dtype.
    #[error("{}: wrong dtype: expected {expected}, found {found}", path.display())]
    Dtype {
        /// The file.
        path: PathBuf,
        /// The dtype(s) accepted.
        expected: String,
        /// The dtype found.
        found: String,
    },
    /// An array of the wrong shape.
    #[error("{}: wrong shape: expected {expected}, found {found}", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// What was expected.
        expected: String,
        /// The shape found.
        found: String,
    },
    /// A value that the format does not allow.
    #[error("{}: element {index} is {value}; expected {expected}", path.display())]
    BadValue {
        /// The file.
        path: PathBuf,
        /// The element's index (slot).
        index: usize,
        /// The value, as text.
        value: String,
        /// What was expected.
        expected: String,
    },
    /// An add_count that fits neither a regular nor a final checkpoint.
    #[error("{}: add_count is {found}; expected {expected}", path.display())]
    BadAddCount {
        /// The add_count file.
        path: PathBuf,
        /// The value found.
        found: i128,
        /// What was expected.
        expected: String,
    },
    /// A file the run needs is missing.
    #[error("{}: missing: {reason}", path.display())]
    MissingFile {
        /// The file that should exist.
        path: PathBuf,
        /// Why it is needed.
        reason: String,
    },
    /// No checkpoint in the replay directory.
    #[error("{}: no replay checkpoint found: expected files named `$store$_reward_ckpt.<i>.gz`, `$store$_terminal_ckpt.<i>.gz` and `add_count_ckpt.<i>.gz`{hint}", dir.display())]
    NoCheckpoints {
        /// The directory.
        dir: PathBuf,
        /// A hint (e.g. a `replay_logs` subfolder), or empty.
        hint: String,
    },
    /// A file changed between the two passes over the run.
    #[error("{}: the file changed while the statistics were being built (its SHA-256 differs between the two passes)", path.display())]
    Changed {
        /// The file.
        path: PathBuf,
    },
    /// An invalid build setting.
    #[error("{origin}: {reason}")]
    Invalid {
        /// The replay directory.
        origin: String,
        /// What is wrong.
        reason: String,
    },
    /// The statistics built are inconsistent (a bug, reported rather than written).
    #[error(transparent)]
    Stats(#[from] mtro::stats::StatsError),
}
