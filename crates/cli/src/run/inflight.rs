//! `DIR/inflight/checkpoint.bin`: the episodes in flight at the last
//! snapshot, each saved whole ([`rollout::EpisodeSnapshot`]: the emulator,
//! the window, the score and steps, the agent's strategy state and random
//! generator), and where `episodes.jsonl` and the trace ended at that
//! moment.
//!
//! A checkpoint is a consistent cut of the run: `--resume` cuts
//! `episodes.jsonl` and the trace back to the lengths it records (episodes
//! that ended after it are played again from it, with the same outcome),
//! continues the saved episodes from their step, and starts the rest. The
//! file is replaced atomically (written beside it, then renamed), so a kill
//! at any moment leaves the previous checkpoint or the new one.
//!
//! Layout: the magic `MTROCK01`, a `u32` length and a JSON header (the
//! lengths and the list of episodes), then per episode a `u64` length and its snapshot bytes
//! (which carry their own checksum).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use mtro::StrategyKind;
use rollout::EpisodeSnapshot;
use serde::{Deserialize, Serialize};

use crate::write_atomic;

/// The folder inside `--out`.
pub const INFLIGHT_DIR: &str = "inflight";

/// The checkpoint's file name inside [`INFLIGHT_DIR`].
pub const CHECKPOINT_FILE: &str = "checkpoint.bin";

const MAGIC: &[u8; 8] = b"MTROCK01";
const FORMAT: &str = "mtro-run-inflight/1";

/// The checkpoint's JSON header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Header {
    format: String,
    /// Bytes of `episodes.jsonl` at the snapshot.
    episodes_len: u64,
    /// Bytes of the trace file at the snapshot (`None`: no trace).
    trace_len: Option<u64>,
    /// The saved episodes, in the order of the snapshots that follow.
    items: Vec<Item>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Item {
    game: String,
    strategy: StrategyKind,
    episode: u64,
    step: u64,
}

/// One snapshot of the run's in-flight episodes.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Bytes of `episodes.jsonl` when it was taken.
    pub episodes_len: u64,
    /// Bytes of the trace file when it was taken (`None`: no trace).
    pub trace_len: Option<u64>,
    /// The saved episodes with their strategies (a snapshot's tag is the
    /// strategy's index in the run that wrote it; [`Checkpoint::read`]
    /// leaves it for the reader to map).
    pub episodes: Vec<(StrategyKind, EpisodeSnapshot)>,
}

/// The checkpoint's path inside `out`.
pub fn path(out: &Path) -> PathBuf {
    out.join(INFLIGHT_DIR).join(CHECKPOINT_FILE)
}

impl Checkpoint {
    /// Writes the checkpoint of `out` atomically.
    pub fn write(&self, out: &Path) -> Result<()> {
        let p = path(out);
        let dir = p.parent().expect("a folder");
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let header = Header {
            format: FORMAT.into(),
            episodes_len: self.episodes_len,
            trace_len: self.trace_len,
            items: self
                .episodes
                .iter()
                .map(|(k, s)| Item {
                    game: s.game.name.into(),
                    strategy: *k,
                    episode: s.episode_index,
                    step: s.step,
                })
                .collect(),
        };
        let h = serde_json::to_vec(&header)?;
        let mut b = Vec::new();
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&(h.len() as u32).to_le_bytes());
        b.extend_from_slice(&h);
        for (_, s) in &self.episodes {
            let bytes = s.to_bytes();
            b.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
            b.extend_from_slice(&bytes);
        }
        write_atomic(&p, &b)
    }

    /// Reads the checkpoint of `out`; `None` when there is none.
    pub fn read(out: &Path) -> Result<Option<Checkpoint>> {
        let p = path(out);
        let b = match std::fs::read(&p) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", p.display())),
        };
        let damaged = |what: &str| {
            anyhow::anyhow!(
                "{}: {what}; expected a checkpoint of mtro-run (delete the folder {} to play \
                 its episodes again from their start)",
                p.display(),
                p.parent().map_or(p.clone(), Path::to_path_buf).display()
            )
        };
        if b.len() < 12 || &b[..8] != MAGIC {
            return Err(damaged("no MTROCK01 magic"));
        }
        let hl = u32::from_le_bytes(b[8..12].try_into().expect("4 bytes")) as usize;
        let h = b
            .get(12..12 + hl)
            .ok_or_else(|| damaged("truncated header"))?;
        let header: Header =
            serde_json::from_slice(h).map_err(|e| damaged(&format!("bad header ({e})")))?;
        if header.format != FORMAT {
            return Err(damaged(&format!(
                "format {:?}, expected {FORMAT:?}",
                header.format
            )));
        }
        let mut at = 12 + hl;
        let mut episodes = Vec::with_capacity(header.items.len());
        for it in &header.items {
            let n = b
                .get(at..at + 8)
                .map(|x| u64::from_le_bytes(x.try_into().expect("8 bytes")) as usize)
                .ok_or_else(|| damaged("truncated"))?;
            let bytes = b
                .get(at + 8..at + 8 + n)
                .ok_or_else(|| damaged("truncated"))?;
            let s = EpisodeSnapshot::from_bytes(bytes)
                .map_err(|e| damaged(&format!("episode {} of {}: {e}", it.episode, it.game)))?;
            if s.game.name != it.game || s.episode_index != it.episode || s.step != it.step {
                return Err(damaged("header and snapshot disagree"));
            }
            episodes.push((it.strategy, s));
            at += 8 + n;
        }
        if at != b.len() {
            return Err(damaged("trailing bytes"));
        }
        Ok(Some(Checkpoint {
            episodes_len: header.episodes_len,
            trace_len: header.trace_len,
            episodes,
        }))
    }

    /// Removes the checkpoint of `out` (after a run that completed).
    pub fn remove(out: &Path) -> Result<()> {
        let dir = out.join(INFLIGHT_DIR);
        match std::fs::remove_dir_all(&dir) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e).with_context(|| format!("cannot remove {}", dir.display())),
        }
    }
}
