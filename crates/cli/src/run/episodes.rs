//! `episodes.jsonl`: one JSON line per finished episode, the run's only
//! record of results (the summary is recomputed from it).
//!
//! Durability: a line is appended with one `write` of the whole line and
//! its newline to a file opened in append mode, then `fsync`ed, so a crash
//! or a kill leaves at worst one partial last line; [`read_log`] ignores
//! such a trailing partial line and `--resume` cuts it off before appending.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// File name of the episode log inside `--out`.
pub const EPISODES_FILE: &str = "episodes.jsonl";

/// One finished episode, as one line of `episodes.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Canonical game name.
    pub game: String,
    /// Strategy registry name.
    pub strategy: String,
    /// Episode index (selects the emulator seed and the agent's draws).
    pub episode: u64,
    /// Emulator seed.
    pub seed: u32,
    /// Raw (unclipped) score.
    pub score: f64,
    /// Agent steps.
    pub steps: u64,
    /// Emulator frames.
    pub frames: u64,
    /// Lives lost.
    pub lives_lost: u32,
    /// The step cap (`--max-steps`) ended the episode.
    pub capped: bool,
    /// Steps where the strategy fell back to `mgdt` (mtro.md's fallback).
    #[serde(default)]
    pub fallback_steps: u64,
    /// Wall time from reset to the last step, in seconds.
    pub wall_time_s: f64,
    /// BARP's alpha of the episode (set after step l; `null` without BARP
    /// or for an episode of at most l steps).
    #[serde(default)]
    pub alpha: Option<f64>,
    /// The KL that alpha came from (`null` where alpha is).
    #[serde(default)]
    pub kl: Option<f64>,
}

/// A work item's identity: (game, strategy, episode index).
pub type ItemKey = (String, String, u64);

impl EpisodeRecord {
    /// The work item this episode belongs to.
    pub fn key(&self) -> ItemKey {
        (self.game.clone(), self.strategy.clone(), self.episode)
    }

    /// Whether two records of the same item report the same outcome
    /// (everything but the wall time, which differs between reruns).
    pub fn same_outcome(&self, o: &EpisodeRecord) -> bool {
        let mut a = self.clone();
        a.wall_time_s = o.wall_time_s;
        a == *o
    }
}

/// The episode log opened for appending.
#[derive(Debug)]
pub struct EpisodeLog {
    path: PathBuf,
    file: File,
    len: u64,
}

impl EpisodeLog {
    /// Opens (creating) `path` for appending.
    pub fn open_append(path: &Path) -> Result<EpisodeLog> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("cannot open {} for appending", path.display()))?;
        let len = file
            .metadata()
            .with_context(|| format!("cannot read the size of {}", path.display()))?
            .len();
        Ok(EpisodeLog {
            path: path.to_path_buf(),
            file,
            len,
        })
    }

    /// The file's length in bytes (every line appended so far included).
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Whether the file is empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends one line (single write, then fsync).
    pub fn append(&mut self, r: &EpisodeRecord) -> Result<()> {
        let mut line = serde_json::to_vec(r).context("cannot serialise an episode record")?;
        line.push(b'\n');
        self.file
            .write_all(&line)
            .and_then(|_| self.file.sync_data())
            .with_context(|| format!("cannot append to {}", self.path.display()))?;
        self.len += line.len() as u64;
        Ok(())
    }
}

/// What [`read_log`] found.
#[derive(Debug, Clone, Default)]
pub struct LoadedLog {
    /// The complete lines' records, in file order.
    pub records: Vec<EpisodeRecord>,
    /// Bytes up to and including the last complete line.
    pub complete_len: u64,
    /// Bytes of a trailing partial line (0: none).
    pub partial_tail: u64,
}

/// Reads an episode log. A missing file is an empty log; a trailing line
/// without its newline (an interrupted write) is ignored; any complete line
/// that is not a valid record is an error naming the file and line.
pub fn read_log(path: &Path) -> Result<LoadedLog> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(LoadedLog::default()),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let complete_len = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let mut records = Vec::new();
    for (i, line) in bytes[..complete_len].split(|&b| b == b'\n').enumerate() {
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let r: EpisodeRecord = serde_json::from_slice(line).with_context(|| {
            format!(
                "{} line {}: expected an episode record (a JSON object with game, strategy, \
                 episode, seed, score, steps, frames, lives_lost, capped, wall_time_s), found {:?}",
                path.display(),
                i + 1,
                String::from_utf8_lossy(&line[..line.len().min(120)])
            )
        })?;
        records.push(r);
    }
    Ok(LoadedLog {
        records,
        complete_len: complete_len as u64,
        partial_tail: (bytes.len() - complete_len) as u64,
    })
}

/// Cuts a trailing partial line off `path` (so appending starts on a fresh line).
pub fn truncate_to(path: &Path, len: u64) -> Result<()> {
    let f = OpenOptions::new().write(true).open(path).with_context(|| {
        format!(
            "cannot open {} to cut its partial last line",
            path.display()
        )
    })?;
    f.set_len(len)
        .and_then(|_| f.sync_all())
        .with_context(|| format!("cannot cut the partial last line of {}", path.display()))
}

/// Merges the records of several logs: identical records of the same item
/// (same outcome, any wall time) count once, two different outcomes for
/// one item are an error naming both sources. The result is sorted by
/// (game, strategy, episode), so a summary never depends on file order.
pub fn merge(sources: &[(PathBuf, Vec<EpisodeRecord>)]) -> Result<Vec<EpisodeRecord>> {
    let mut by_key: BTreeMap<ItemKey, (EpisodeRecord, &Path)> = BTreeMap::new();
    for (path, records) in sources {
        for r in records {
            match by_key.get(&r.key()) {
                Some((old, old_path)) => {
                    if !old.same_outcome(r) {
                        bail!(
                            "conflicting results for {} / {} / episode {}: {} says score {} in {} \
                             steps (seed {}), {} says score {} in {} steps (seed {}); the shards \
                             were not run with the same settings, or one of them is damaged",
                            r.game,
                            r.strategy,
                            r.episode,
                            old_path.display(),
                            old.score,
                            old.steps,
                            old.seed,
                            path.display(),
                            r.score,
                            r.steps,
                            r.seed
                        );
                    }
                }
                None => {
                    by_key.insert(r.key(), (r.clone(), path.as_path()));
                }
            }
        }
    }
    Ok(by_key.into_values().map(|(r, _)| r).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(game: &str, ep: u64, score: f64) -> EpisodeRecord {
        EpisodeRecord {
            game: game.into(),
            strategy: "mgdt".into(),
            episode: ep,
            seed: 7,
            score,
            steps: 10,
            frames: 40,
            lives_lost: 1,
            capped: false,
            fallback_steps: 0,
            wall_time_s: 0.5,
            alpha: None,
            kl: None,
        }
    }

    #[test]
    fn append_read_partial_and_truncate() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join(EPISODES_FILE);
        let mut log = EpisodeLog::open_append(&p).unwrap();
        log.append(&rec("Pong", 0, -21.0)).unwrap();
        log.append(&rec("Pong", 1, -20.0)).unwrap();
        drop(log);
        let full = std::fs::read(&p).unwrap();
        assert_eq!(full.iter().filter(|&&b| b == b'\n').count(), 2);
        // simulate a write cut in the middle of a third line
        let mut f = OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(b"{\"game\":\"Pong\",\"strat").unwrap();
        let l = read_log(&p).unwrap();
        assert_eq!(l.records.len(), 2);
        assert_eq!(l.records[1], rec("Pong", 1, -20.0));
        assert_eq!(l.complete_len, full.len() as u64);
        assert_eq!(l.partial_tail, 21);
        truncate_to(&p, l.complete_len).unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), full);
        // a damaged complete line is an error with its line number
        std::fs::write(&p, b"{\"game\":1}\n").unwrap();
        let e = format!("{:#}", read_log(&p).unwrap_err());
        assert!(e.contains("line 1") && e.contains(EPISODES_FILE), "{e}");
        assert!(read_log(&d.path().join("none.jsonl"))
            .unwrap()
            .records
            .is_empty());
    }

    #[test]
    fn merge_dedupes_and_detects_conflicts() {
        let a = (
            PathBuf::from("a"),
            vec![rec("Pong", 1, 3.0), rec("Boxing", 0, 1.0)],
        );
        let mut dup = rec("Pong", 1, 3.0);
        dup.wall_time_s = 9.0; // a rerun: same outcome, other wall time
        let b = (PathBuf::from("b"), vec![dup, rec("Pong", 0, 2.0)]);
        let m = merge(&[a.clone(), b]).unwrap();
        let keys: Vec<_> = m.iter().map(|r| (r.game.as_str(), r.episode)).collect();
        assert_eq!(keys, [("Boxing", 0), ("Pong", 0), ("Pong", 1)]);
        let c = (PathBuf::from("c"), vec![rec("Pong", 1, 4.0)]);
        let e = merge(&[a, c]).unwrap_err().to_string();
        assert!(e.contains("conflicting") && e.contains("episode 1"), "{e}");
    }
}
