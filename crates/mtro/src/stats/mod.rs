//! Offline statistics of one game and one DQN run: the number of episodes
//! per return class `N[R]`, and how many of them are labelled expert
//! `n_expert[R]`. They feed DERD (`P_offline(expert | R) = n_expert / N`)
//! and BARP's offline prior (`N / N_total`).
//!
//! This module holds the statistics and their JSON file ([`OfflineStats`]);
//! the strategies read nothing else. Building them from the DQN Replay
//! Dataset's logs (gzip, `.npy`, checksums) is dataset I/O done once per game
//! and lives in the `mtro-replay` crate (`mtro-stats build`), so that the
//! per-step path does not depend on it.

mod error;

use std::path::Path;

use serde::{Deserialize, Serialize};

pub use error::StatsError;

use crate::ReturnGrid;

/// The `format` tag of statistics files this version writes and reads.
pub const STATS_FORMAT: &str = "mtro-offline-stats/1";

/// One file the statistics were built from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceFile {
    /// The file name inside the replay directory.
    pub file: String,
    /// Its size in bytes (compressed, as on disk).
    pub bytes: u64,
    /// SHA-256 of the file's bytes, lower-case hex.
    pub sha256: String,
}

/// How the run's replay logs were read.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplaySummary {
    /// Slots per checkpoint (the arrays' length).
    pub capacity: u64,
    /// Number of checkpoints read (`K + 1`).
    pub checkpoints: u32,
    /// Transitions read in chronological order (each counted once).
    pub transitions: u64,
    /// Transitions of the trailing episode without a terminal (dropped).
    pub trailing_incomplete_transitions: u64,
    /// The cursor of the final checkpoint, when checkpoint `K` is one.
    pub final_cursor: Option<u64>,
    /// Stretches of the run that no checkpoint holds (cycles whose save the
    /// logger skipped), in order; empty for a run logged without loss.
    #[serde(default)]
    pub gaps: Vec<ReplayGap>,
    /// Episodes dropped because a gap cut them (summed over `gaps`).
    #[serde(default)]
    pub dropped_episodes: u64,
}

/// Lost data between two checkpoints: the logger never saved these cycles.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplayGap {
    /// The checkpoint (file index) after the lost transitions.
    pub before_checkpoint: u32,
    /// The buffer cycles never saved (cycle `m` ends at add_count `m C + C - 1`).
    pub lost_cycles: Vec<u64>,
    /// Transitions lost (in no checkpoint).
    pub lost_transitions: u64,
    /// Episodes cut by the gap and dropped: the unfinished one before it and
    /// the one finishing after it, whose start is lost (each seen part counts
    /// once, so an episode longer than the gap would count twice).
    pub dropped_episodes: u64,
    /// The logged transitions of those episodes (not counted anywhere).
    pub dropped_transitions: u64,
}

/// Offline statistics of one game and run (the JSON file `mtro-stats build`
/// writes and the strategies read).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OfflineStats {
    /// Always [`STATS_FORMAT`].
    pub format: String,
    /// The game (e.g. `Breakout`).
    pub game: String,
    /// The DQN run (1..5 in the dataset).
    pub run: u32,
    /// The fraction of final episodes labelled expert.
    pub expert_fraction: f64,
    /// The return of class 0.
    pub return_min: i32,
    /// The number of return classes.
    pub num_returns: usize,
    /// Complete episodes.
    pub episodes: u64,
    /// Episodes labelled expert.
    pub expert_episodes: u64,
    /// Episodes per return class.
    pub n: Vec<u64>,
    /// Expert episodes per return class.
    pub n_expert: Vec<u64>,
    /// `sum(n)`.
    pub n_total: u64,
    /// How the replay logs were read (absent for hand-made statistics).
    pub replay: Option<ReplaySummary>,
    /// The files read, with checksums.
    pub sources: Vec<SourceFile>,
}

impl OfflineStats {
    /// Statistics from counts (for tests and hand-made statistics): no
    /// replay summary, no sources, run 0, `expert_fraction` the share of
    /// expert episodes (0 without episodes). Errors on inconsistent counts.
    pub fn from_counts(
        game: &str,
        grid: ReturnGrid,
        n: Vec<u64>,
        n_expert: Vec<u64>,
    ) -> Result<OfflineStats, StatsError> {
        let total = n.iter().sum();
        let experts = n_expert.iter().sum();
        let s = OfflineStats {
            format: STATS_FORMAT.into(),
            game: game.into(),
            run: 0,
            expert_fraction: if total > 0 {
                experts as f64 / total as f64
            } else {
                0.0
            },
            return_min: grid.return_min,
            num_returns: grid.num_returns,
            episodes: total,
            expert_episodes: experts,
            n,
            n_expert,
            n_total: total,
            replay: None,
            sources: Vec::new(),
        };
        s.validate()?;
        Ok(s)
    }

    /// The return-class grid the counts are on.
    pub fn grid(&self) -> ReturnGrid {
        ReturnGrid {
            return_min: self.return_min,
            num_returns: self.num_returns,
        }
    }

    /// Checks internal consistency (lengths, sums, `n_expert <= n`).
    pub fn validate(&self) -> Result<(), StatsError> {
        self.check().map_err(|reason| StatsError::Invalid {
            origin: format!("statistics of game {:?}", self.game),
            reason,
        })
    }

    fn check(&self) -> Result<(), String> {
        if self.format != STATS_FORMAT {
            return Err(format!(
                "format is {:?}; expected {STATS_FORMAT:?}",
                self.format
            ));
        }
        if self.num_returns < 2 {
            return Err(format!(
                "num_returns is {}; expected at least 2",
                self.num_returns
            ));
        }
        if self.n.len() != self.num_returns || self.n_expert.len() != self.num_returns {
            return Err(format!(
                "n has {} and n_expert {} entries; expected num_returns = {} each",
                self.n.len(),
                self.n_expert.len(),
                self.num_returns
            ));
        }
        if let Some(k) = (0..self.num_returns).find(|&k| self.n_expert[k] > self.n[k]) {
            return Err(format!(
                "class {k}: n_expert {} exceeds n {}",
                self.n_expert[k], self.n[k]
            ));
        }
        let total: u64 = self.n.iter().sum();
        if total != self.n_total || total != self.episodes {
            return Err(format!(
                "sum of n is {total}, but n_total is {} and episodes {}",
                self.n_total, self.episodes
            ));
        }
        let experts: u64 = self.n_expert.iter().sum();
        if experts != self.expert_episodes {
            return Err(format!(
                "sum of n_expert is {experts}, but expert_episodes is {}",
                self.expert_episodes
            ));
        }
        if !(0.0..=1.0).contains(&self.expert_fraction) {
            return Err(format!(
                "expert_fraction is {}; expected a number in [0, 1]",
                self.expert_fraction
            ));
        }
        Ok(())
    }

    /// `P_offline(expert | R) = n_expert / N` per class (`None` where N is 0).
    pub fn p_expert_given_return(&self) -> Vec<Option<f64>> {
        self.n
            .iter()
            .zip(&self.n_expert)
            .map(|(&n, &e)| (n > 0).then(|| e as f64 / n as f64))
            .collect()
    }

    /// Reads and validates a statistics JSON file.
    pub fn load(path: &Path) -> Result<OfflineStats, StatsError> {
        let text = std::fs::read_to_string(path).map_err(|source| StatsError::Io {
            path: path.into(),
            source,
        })?;
        let s: OfflineStats = serde_json::from_str(&text).map_err(|source| StatsError::Json {
            path: path.into(),
            source,
        })?;
        s.check().map_err(|reason| StatsError::Invalid {
            origin: path.display().to_string(),
            reason,
        })?;
        Ok(s)
    }

    /// Writes the statistics as pretty JSON (creating parent folders).
    pub fn save(&self, path: &Path) -> Result<(), StatsError> {
        let io = |source| StatsError::Io {
            path: path.into(),
            source,
        };
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io)?;
        }
        let text = serde_json::to_string_pretty(self).expect("statistics always serialise");
        std::fs::write(path, text + "\n").map_err(io)
    }
}
