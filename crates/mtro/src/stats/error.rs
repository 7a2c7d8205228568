//! The error of loading, saving and checking statistics files.

use std::path::PathBuf;

/// Errors of reading, writing or validating offline statistics; each names
/// the file (or the statistics' game).
#[derive(Debug, thiserror::Error)]
pub enum StatsError {
    /// A file could not be read or written.
    #[error("{}: cannot read or write: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A statistics JSON file that does not parse.
    #[error("{}: not a valid statistics file: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// Statistics whose contents are inconsistent.
    #[error("{origin}: invalid statistics: {reason}")]
    Invalid {
        /// The file or the source of the statistics.
        origin: String,
        /// What is wrong.
        reason: String,
    },
}
