//! Typed errors of the strategies and of the per-step numerics.

use crate::strategy::STRATEGY_NAMES;

/// Errors of building a strategy or of computing one step's distributions.
///
/// Errors of reading replay logs and statistics files are
/// [`crate::stats::StatsError`]; they convert into this type via `From`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A strategy name that the registry does not know.
    #[error("unknown target-return strategy {found:?}: expected one of {}", STRATEGY_NAMES.join(", "))]
    UnknownStrategy {
        /// The name that was asked for.
        found: String,
    },
    /// A strategy that needs offline statistics was built without them.
    #[error(
        "strategy `{strategy}` needs the offline statistics of the game (a JSON file written by \
         `mtro-stats build`), but none were given"
    )]
    MissingStats {
        /// The strategy's name.
        strategy: String,
    },
    /// `fixed` was built without its initial return.
    #[error(
        "strategy `fixed` needs an initial return (`fixed_initial_return`), but none was given"
    )]
    MissingInitialReturn,
    /// A strategy or action parameter outside its valid range.
    #[error("invalid parameter `{name}`: expected {expected}, found {found}")]
    InvalidParameter {
        /// The parameter's name.
        name: &'static str,
        /// What a valid value looks like.
        expected: String,
        /// The value given.
        found: String,
    },
    /// The statistics were built for another return-class grid than the strategy's.
    #[error(
        "offline statistics of game {game:?} use {found_num} return classes from {found_min}, \
         but the strategy uses {expected_num} classes from {expected_min}"
    )]
    GridMismatch {
        /// The statistics' game.
        game: String,
        /// The strategy's number of classes.
        expected_num: usize,
        /// The strategy's lowest return.
        expected_min: i32,
        /// The statistics' number of classes.
        found_num: usize,
        /// The statistics' lowest return.
        found_min: i32,
    },
    /// A logit vector of the wrong length.
    #[error("{what}: expected {expected} values, found {found}")]
    LogitsLength {
        /// Which vector ("return logits", "action logits", ...).
        what: &'static str,
        /// The expected length.
        expected: usize,
        /// The length given.
        found: usize,
    },
    /// A NaN or +inf in a logit vector.
    #[error(
        "{what}: value {index} is {value}; expected a finite number (or -inf for a masked entry)"
    )]
    BadLogit {
        /// Which vector.
        what: &'static str,
        /// Index of the offending value.
        index: usize,
        /// The value.
        value: f32,
    },
    /// A logit vector whose entries are all -inf.
    #[error("{what}: all {len} values are -inf; expected at least one finite value")]
    NoFiniteLogit {
        /// Which vector.
        what: &'static str,
        /// Its length.
        len: usize,
    },
    /// A probability vector that cannot be sampled from.
    #[error("invalid probability vector: {reason}")]
    InvalidDistribution {
        /// What is wrong with it.
        reason: String,
    },
    /// Reading or validating offline statistics failed.
    #[error(transparent)]
    Stats(#[from] crate::stats::StatsError),
}
