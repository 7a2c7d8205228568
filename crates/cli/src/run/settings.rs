//! The settings that decide an episode's outcome, stored in `run.json` of
//! every output folder: `--resume` refuses to continue a folder under other
//! settings, and `mtro-run report` refuses to merge shards that disagree.
//!
//! Not part of them (free to differ between shards and resumes): the games,
//! strategies and episode count, `--shard`, `--batch`, `--threads`, the
//! recording and plotting flags. (`--batch` can change f32 rounding in the
//! model; the sharded-equals-single tests check it does not change scores.)

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

/// File name of the settings inside `--out`.
pub const RUN_FILE: &str = "run.json";

/// Format tag of `run.json`.
pub const RUN_FORMAT: &str = "mtro-run/1";

/// Which weights played.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightsId {
    /// `file` or `random`.
    pub kind: String,
    /// The weights file's name (not its folder: shards may mount it elsewhere).
    pub file: Option<String>,
    /// The weights file's size in bytes.
    pub bytes: Option<u64>,
    /// `--random-size` of a random model.
    pub random_size: Option<String>,
    /// `--random-seed` of a random model.
    pub random_seed: Option<u64>,
    /// SHA-256 (hex) of the file's safetensors header (its length prefix
    /// and JSON: every tensor's name, shape, type and offset); `None` for a
    /// random model.
    #[serde(default)]
    pub header_sha256: Option<String>,
    /// The model's configuration.
    pub config: mgdt::Config,
}

/// The offline statistics a game's strategies used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatsId {
    /// File name.
    pub file: String,
    /// DQN run number.
    pub run: u32,
    /// Expert fraction.
    pub expert_fraction: f64,
    /// Complete episodes.
    pub episodes: u64,
    /// Total count.
    pub n_total: u64,
    /// SHA-256 (hex) of the file's bytes.
    #[serde(default)]
    pub sha256: String,
}

/// Everything that decides an episode's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    /// `--seed`.
    pub seed: u64,
    /// `--max-steps`.
    pub max_steps: u64,
    /// `--sticky-actions`.
    pub sticky_actions: bool,
    /// JPEG round trip (off with `--no-jpeg`).
    pub jpeg: bool,
    /// Emulator frames per agent step.
    pub frame_skip: u32,
    /// `--precision`.
    pub precision: String,
    /// The weights.
    pub weights: WeightsId,
    /// `--kappa`, `--barp-steps`, `--return-inv-temp`, ... (the grid comes
    /// from the weights).
    pub strategy_params: mtro::StrategyParams,
    /// `--action-inv-temp`.
    pub action_inv_temp: f64,
    /// `--top-percentile`.
    pub top_percentile: f64,
    /// Statistics per game (games whose strategies used them).
    pub stats: BTreeMap<String, StatsId>,
}

impl RunSettings {
    /// Whether the scores mean nothing (random weights).
    pub fn random_weights(&self) -> bool {
        self.weights.kind == "random"
    }

    /// The fields on which `self` and `other` disagree, as `name: a vs b`
    /// lines (statistics only compared for games both have).
    pub fn differences(&self, other: &RunSettings) -> Vec<String> {
        let a = serde_json::to_value(self).unwrap_or_default();
        let b = serde_json::to_value(other).unwrap_or_default();
        let mut out = Vec::new();
        if self.weights.header_sha256 != other.weights.header_sha256 {
            out.push(format!(
                "the weights file's header differs (SHA-256 {} vs {}): another checkpoint or \
                 conversion",
                self.weights.header_sha256.as_deref().unwrap_or("none"),
                other.weights.header_sha256.as_deref().unwrap_or("none")
            ));
        }
        if let (Some(a), Some(b)) = (a.as_object(), b.as_object()) {
            for (k, va) in a {
                if k == "stats" {
                    continue;
                }
                let vb = b.get(k).cloned().unwrap_or_default();
                if *va != vb {
                    out.push(format!("{k}: {va} vs {vb}"));
                }
            }
        }
        for (g, s) in &self.stats {
            if let Some(o) = other.stats.get(g) {
                if s.sha256 != o.sha256 {
                    out.push(format!(
                        "the statistics file of {g} ({}) has other contents (SHA-256 {} vs {})",
                        s.file, s.sha256, o.sha256
                    ));
                } else if s != o {
                    out.push(format!(
                        "statistics of {g}: {} vs {}",
                        serde_json::to_string(s).unwrap_or_default(),
                        serde_json::to_string(o).unwrap_or_default()
                    ));
                }
            }
        }
        out
    }

    /// Adds `other`'s statistics of games `self` has none for.
    pub fn absorb_stats(&mut self, other: &RunSettings) {
        for (g, s) in &other.stats {
            self.stats.entry(g.clone()).or_insert_with(|| s.clone());
        }
    }
}

/// The work list of a run: the whole list every shard slices (what
/// `report` checks the merged episodes against) and this folder's slice.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorkList {
    /// Canonical game names, in order.
    pub games: Vec<String>,
    /// Strategy names, in order.
    pub strategies: Vec<String>,
    /// Episodes per game and strategy.
    pub episodes: u64,
    /// `--shard` (`I/N`; `0/1` unsharded).
    pub shard: String,
}

/// The contents of `run.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunFile {
    /// [`RUN_FORMAT`].
    pub format: String,
    /// The outcome-deciding settings.
    pub settings: RunSettings,
    /// The work list (runs only; `None` in a report's folder and in folders
    /// of older versions).
    #[serde(default)]
    pub work: Option<WorkList>,
    /// The last invocation (for the record; never compared).
    pub invocation: serde_json::Value,
}

/// Reads `DIR/run.json`; `None` when the folder has none.
pub fn read_run_file(dir: &Path) -> Result<Option<RunFile>> {
    let p = dir.join(RUN_FILE);
    let text = match std::fs::read_to_string(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", p.display())),
    };
    let f: RunFile = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: expected an mtro-run settings file ({RUN_FORMAT})",
            p.display()
        )
    })?;
    if f.format != RUN_FORMAT {
        anyhow::bail!(
            "{}: expected format {RUN_FORMAT}, found {:?}",
            p.display(),
            f.format
        );
    }
    Ok(Some(f))
}
