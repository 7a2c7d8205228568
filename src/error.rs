//! The engine's typed errors.

/// Everything the high-level API can fail with. No variant carries a candle
/// type: the model's errors arrive already formatted.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Loading or running the model failed.
    #[error(transparent)]
    Model(#[from] mgdt::Error),
    /// A target-return strategy failed (bad parameters, missing statistics, ...).
    #[error(transparent)]
    Strategy(#[from] mtro::Error),
    /// The environment side failed (unknown game, bad frame, ...).
    #[error(transparent)]
    Rollout(#[from] rollout::RolloutError),
    /// The statistics do not belong to the agent's game.
    #[error("offline statistics are for {found}, but the agent plays {expected}; build them with `mtro-stats build --game {expected}`")]
    StatsGame {
        /// The agent's game.
        expected: String,
        /// The statistics' game.
        found: String,
    },
    /// The weights' return grid differs from the strategy's.
    #[error("the model has {model} return classes from {model_min}, but the strategy parameters describe {params} from {params_min}")]
    GridMismatch {
        /// The model's number of return classes.
        model: usize,
        /// The model's lowest return.
        model_min: i32,
        /// The parameters' number of classes.
        params: usize,
        /// The parameters' lowest return.
        params_min: i32,
    },
    /// An API call out of order or with mismatched lengths.
    #[error("{0}")]
    Usage(String),
    /// Running a step failed inside the engine (a broken invariant, not
    /// the caller's input).
    #[error("engine failure: {0}")]
    Runtime(String),
}

/// Result alias of the engine.
pub type Result<T> = std::result::Result<T, Error>;
