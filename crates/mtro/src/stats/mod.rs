//! Offline statistics of one game and one DQN run, from the DQN Replay
//! Dataset: the number of episodes per return class `N[R]`, and how many of
//! them are labelled expert `n_expert[R]`. They feed DERD
//! (`P_offline(expert | R) = n_expert / N`) and BARP's offline prior
//! (`N / N_total`).
//!
//! # Reading a run ([`build_from_replay_dir`])
//!
//! A run's folder (dopamine's `replay_logs`) holds, per checkpoint `i`,
//! `$store$_reward_ckpt.<i>.gz` (float32), `$store$_terminal_ckpt.<i>.gz`
//! (uint8) and `add_count_ckpt.<i>.gz` (a 0-d integer), each a gzip of one
//! `.npy` array. Only these three are opened: the observation files are
//! never read. Decisions:
//!
//! - **Which checkpoints**: `0..=K` with `K` the highest index found. Every
//!   index below `K` must have all three files; a gap (or a missing file of
//!   checkpoint `K`) is an error naming the missing file. A run without its
//!   final checkpoint (some lack checkpoint 50) simply ends at `K = 49`.
//! - **Order within a checkpoint** of capacity `C` (the arrays' length, the
//!   same for every checkpoint): normally `add_count = k C + C - 1` and the
//!   new transitions are slot `C - 1` first, then slots `0..C-1` (in
//!   checkpoint 0 slot `C - 1` was never written and is skipped).
//! - **The final checkpoint** (only checkpoint `K` may be one) stores the
//!   buffer cursor `c < C - 1` instead (accepted either as `c` itself or as
//!   the total count `k C + c`); then only slot `C - 1` (not in checkpoint 0)
//!   and slots `0..c` are new, the rest repeats checkpoint `K - 1` and is
//!   not counted again. Any other add_count is an error naming the file.
//! - **Episodes**: cut at `terminal = 1` (values other than 0 and 1 are an
//!   error); an episode's return is the sum of its rewards clipped to
//!   `[-1, 1]` (a no-op on the real data); dopamine's zero padding
//!   transitions add 0. A trailing episode without a terminal is dropped
//!   (its length is recorded). A NaN or infinite reward is an error.
//! - **Quantization**: the return is rounded to the nearest integer (halves
//!   away from zero; returns of clipped rewards are integers already) and
//!   clamped to the class grid, so returns of 99 and more land in the top
//!   class (119).
//! - **Expert**: the final `ceil(expert_fraction x episodes)` complete
//!   episodes in the order they were collected (a product within 1e-9 of an
//!   integer counts as that integer, so 10% of 30 episodes is 3, not 4).
//! - **Streaming**: each checkpoint is read, used and dropped, so memory is
//!   that of one checkpoint whatever the number of checkpoints. Labelling
//!   the final fraction needs the total count first, so the run is read
//!   twice: pass 1 counts episodes (and computes the SHA-256 of every file),
//!   pass 2 labels them and checks that no file changed in between.

mod npy;
pub mod testing;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use flate2::read::MultiGzDecoder;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub use npy::{Dtype, NpyArray};

use crate::ReturnGrid;

/// The `format` tag of statistics files this version writes and reads.
pub const STATS_FORMAT: &str = "mtro-offline-stats/1";

/// Errors of reading replay logs or statistics files; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum StatsError {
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
    /// A statistics JSON file that does not parse.
    #[error("{}: not a valid statistics file: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        source: serde_json::Error,
    },
    /// Statistics whose contents are inconsistent, or an invalid build setting.
    #[error("{origin}: invalid statistics: {reason}")]
    Invalid {
        /// The file or the source of the statistics.
        origin: String,
        /// What is wrong.
        reason: String,
    },
}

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

/// What to build.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildConfig {
    /// The game's name, recorded in the file.
    pub game: String,
    /// The run's number, recorded in the file.
    pub run: u32,
    /// Fraction of the final complete episodes labelled expert (the paper: 0.1).
    pub expert_fraction: f64,
    /// The class grid (default: -20..99).
    pub grid: ReturnGrid,
}

impl BuildConfig {
    /// The paper's settings for a game and run: expert fraction 0.1, the released grid.
    pub fn new(game: &str, run: u32) -> BuildConfig {
        BuildConfig {
            game: game.into(),
            run,
            expert_fraction: 0.1,
            grid: ReturnGrid::default(),
        }
    }
}

/// Progress of a build, reported once per checkpoint read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// 1 (counting) or 2 (labelling).
    pub pass: u8,
    /// The checkpoint just read.
    pub checkpoint: u32,
    /// The number of checkpoints.
    pub checkpoints: u32,
    /// Complete episodes so far in this pass.
    pub episodes: u64,
}

/// The three per-checkpoint file names of the dataset.
pub fn checkpoint_file_names(i: u32) -> [String; 3] {
    [
        format!("$store$_reward_ckpt.{i}.gz"),
        format!("$store$_terminal_ckpt.{i}.gz"),
        format!("add_count_ckpt.{i}.gz"),
    ]
}

/// The number of expert episodes among `episodes`: `ceil(fraction x episodes)`,
/// a product within 1e-9 (relative) of an integer taken as that integer.
///
/// ```
/// assert_eq!(mtro::stats::expert_count(0.1, 30), 3);
/// assert_eq!(mtro::stats::expert_count(0.1, 31), 4);
/// assert_eq!(mtro::stats::expert_count(0.1, 0), 0);
/// ```
pub fn expert_count(fraction: f64, episodes: u64) -> u64 {
    let x = fraction * episodes as f64;
    let r = x.round();
    let e = if (x - r).abs() <= 1e-9 * x.max(1.0) {
        r
    } else {
        x.ceil()
    };
    (e as u64).min(episodes)
}

/// Reads a whole file through gzip, returning the decompressed bytes and
/// the file's own SHA-256 and size.
fn read_gz(path: &Path) -> Result<(Vec<u8>, SourceDigest), StatsError> {
    let f = File::open(path).map_err(|source| StatsError::Io {
        path: path.into(),
        source,
    })?;
    let mut hashing = HashingReader {
        inner: BufReader::new(f),
        hasher: Sha256::new(),
        bytes: 0,
    };
    let mut out = Vec::new();
    {
        let mut gz = MultiGzDecoder::new(&mut hashing);
        gz.read_to_end(&mut out).map_err(|source| {
            if source.kind() == std::io::ErrorKind::InvalidInput
                || source.kind() == std::io::ErrorKind::InvalidData
                || source.kind() == std::io::ErrorKind::UnexpectedEof
            {
                StatsError::Gzip {
                    path: path.into(),
                    source,
                }
            } else {
                StatsError::Io {
                    path: path.into(),
                    source,
                }
            }
        })?;
    }
    // the decoder stops at the end of the last gzip member: hash any rest too
    std::io::copy(&mut hashing, &mut std::io::sink()).map_err(|source| StatsError::Io {
        path: path.into(),
        source,
    })?;
    let digest = hashing.hasher.finalize();
    let hex = digest.iter().map(|b| format!("{b:02x}")).collect();
    Ok((
        out,
        SourceDigest {
            sha256: hex,
            bytes: hashing.bytes,
        },
    ))
}

#[derive(Debug, Clone, PartialEq, Eq)]
struct SourceDigest {
    sha256: String,
    bytes: u64,
}

struct HashingReader<R> {
    inner: R,
    hasher: Sha256,
    bytes: u64,
}

impl<R: Read> Read for HashingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
}

/// Reads one `.npy.gz` file.
pub fn read_npy_gz(path: &Path) -> Result<NpyArray, StatsError> {
    let (bytes, _) = read_gz(path)?;
    NpyArray::parse(bytes, path)
}

/// One checkpoint's arrays, with the chronological slot order resolved.
struct Checkpoint {
    rewards: Vec<f32>,
    terminals: Vec<u8>,
    /// Slots in chronological order of the transitions new in this checkpoint.
    order: SlotOrder,
    digests: [SourceDigest; 3],
    final_cursor: Option<u64>,
}

/// `[C-1 (unless checkpoint 0)] ++ 0..upto`.
#[derive(Debug, Clone, Copy)]
struct SlotOrder {
    last_slot_first: bool,
    upto: usize,
}

impl SlotOrder {
    fn slots(self, capacity: usize) -> impl Iterator<Item = usize> {
        let first = self.last_slot_first.then_some(capacity - 1);
        first.into_iter().chain(0..self.upto)
    }
    fn len(self) -> usize {
        usize::from(self.last_slot_first) + self.upto
    }
}

/// The checkpoints of a replay directory, validated for completeness.
struct ReplayRun {
    dir: PathBuf,
    checkpoints: u32,
}

impl ReplayRun {
    fn open(dir: &Path) -> Result<ReplayRun, StatsError> {
        let entries = std::fs::read_dir(dir).map_err(|source| StatsError::Io {
            path: dir.into(),
            source,
        })?;
        // index -> which of (reward, terminal, add_count) exist
        let mut found: BTreeMap<u32, [bool; 3]> = BTreeMap::new();
        for e in entries {
            let e = e.map_err(|source| StatsError::Io {
                path: dir.into(),
                source,
            })?;
            let name = e.file_name();
            let Some(name) = name.to_str() else { continue };
            for (slot, prefix) in [
                "$store$_reward_ckpt.",
                "$store$_terminal_ckpt.",
                "add_count_ckpt.",
            ]
            .iter()
            .enumerate()
            {
                if let Some(i) = name
                    .strip_prefix(prefix)
                    .and_then(|r| r.strip_suffix(".gz"))
                    .and_then(|r| r.parse::<u32>().ok())
                {
                    found.entry(i).or_default()[slot] = true;
                }
            }
        }
        let Some(&last) = found.keys().next_back() else {
            let hint = if dir.join("replay_logs").is_dir() {
                format!(
                    " (this folder has a `replay_logs` subfolder: pass {} instead)",
                    dir.join("replay_logs").display()
                )
            } else {
                String::new()
            };
            return Err(StatsError::NoCheckpoints {
                dir: dir.into(),
                hint,
            });
        };
        for i in 0..=last {
            let have = found.get(&i).copied().unwrap_or_default();
            for (slot, name) in checkpoint_file_names(i).iter().enumerate() {
                if !have[slot] {
                    return Err(StatsError::MissingFile {
                        path: dir.join(name),
                        reason: format!(
                            "checkpoint {i} is incomplete, but the run has checkpoints up to {last}; \
                             every checkpoint 0..={last} needs its reward, terminal and add_count file"
                        ),
                    });
                }
            }
        }
        Ok(ReplayRun {
            dir: dir.into(),
            checkpoints: last + 1,
        })
    }

    fn read(&self, k: u32, capacity: Option<usize>) -> Result<Checkpoint, StatsError> {
        let [rn, tn, an] = checkpoint_file_names(k);
        let (rp, tp, ap) = (self.dir.join(rn), self.dir.join(tn), self.dir.join(an));
        let (rb, rd) = read_gz(&rp)?;
        let rewards = NpyArray::parse(rb, &rp)?.into_f32_1d(&rp)?;
        let (tb, td) = read_gz(&tp)?;
        let terminals = NpyArray::parse(tb, &tp)?.into_u8_1d(&tp)?;
        let (ab, ad) = read_gz(&ap)?;
        let add_count = NpyArray::parse(ab, &ap)?.into_int_scalar(&ap)?;
        if let Some(c) = capacity {
            if rewards.len() != c {
                return Err(StatsError::Shape {
                    path: rp,
                    expected: format!("{c} rewards (the capacity of checkpoint 0)"),
                    found: rewards.len().to_string(),
                });
            }
        }
        if terminals.len() != rewards.len() {
            return Err(StatsError::Shape {
                path: tp,
                expected: format!(
                    "{} terminals (as many as rewards in {})",
                    rewards.len(),
                    rp.display()
                ),
                found: terminals.len().to_string(),
            });
        }
        let c = rewards.len();
        if c < 2 {
            return Err(StatsError::Shape {
                path: rp,
                expected: "a capacity of at least 2 slots".into(),
                found: c.to_string(),
            });
        }
        let regular = i128::from(k) * c as i128 + c as i128 - 1;
        let is_last = k + 1 == self.checkpoints;
        let cursor = if add_count == regular {
            None
        } else if is_last {
            let base = i128::from(k) * c as i128;
            let cur = if (0..c as i128 - 1).contains(&add_count) {
                Some(add_count)
            } else if k > 0 && (base..base + c as i128 - 1).contains(&add_count) {
                Some(add_count - base)
            } else {
                None
            };
            match cur {
                Some(cur) => Some(cur as usize),
                None => {
                    return Err(StatsError::BadAddCount {
                        path: ap,
                        found: add_count,
                        expected: format!(
                            "{regular} (= {k} x {c} + {c} - 1, a regular checkpoint) or, for the final \
                             checkpoint, a cursor below {}",
                            c - 1
                        ),
                    })
                }
            }
        } else {
            return Err(StatsError::BadAddCount {
                path: ap,
                found: add_count,
                expected: format!(
                    "{regular} (= {k} x {c} + {c} - 1): only the last checkpoint ({}) may store a cursor",
                    self.checkpoints - 1
                ),
            });
        };
        let order = SlotOrder {
            last_slot_first: k > 0,
            upto: cursor.unwrap_or(c - 1),
        };
        // validate only the slots that are used
        for s in order.slots(c) {
            let r = rewards[s];
            if !r.is_finite() {
                return Err(StatsError::BadValue {
                    path: rp,
                    index: s,
                    value: r.to_string(),
                    expected: "a finite reward".into(),
                });
            }
            if terminals[s] > 1 {
                return Err(StatsError::BadValue {
                    path: tp,
                    index: s,
                    value: terminals[s].to_string(),
                    expected: "a terminal flag of 0 or 1".into(),
                });
            }
        }
        Ok(Checkpoint {
            rewards,
            terminals,
            order,
            digests: [rd, td, ad],
            final_cursor: cursor.map(|c| c as u64),
        })
    }
}

/// Builds the statistics of one run from its replay directory (the folder
/// holding the `$store$_*_ckpt.<i>.gz` files), reporting progress per
/// checkpoint. See the module docs for every rule.
pub fn build_from_replay_dir(
    dir: &Path,
    config: &BuildConfig,
    progress: &mut dyn FnMut(&Progress),
) -> Result<OfflineStats, StatsError> {
    let origin = || dir.display().to_string();
    if !(0.0..=1.0).contains(&config.expert_fraction) {
        return Err(StatsError::Invalid {
            origin: origin(),
            reason: format!(
                "expert fraction is {}; expected a number in [0, 1]",
                config.expert_fraction
            ),
        });
    }
    if config.grid.num_returns < 2 {
        return Err(StatsError::Invalid {
            origin: origin(),
            reason: format!(
                "the grid has {} classes; expected at least 2",
                config.grid.num_returns
            ),
        });
    }
    let run = ReplayRun::open(dir)?;
    let k_classes = config.grid.num_returns;

    // pass 1: count complete episodes, checksum every file
    let mut capacity = None;
    let mut digests: Vec<[SourceDigest; 3]> = Vec::with_capacity(run.checkpoints as usize);
    let mut episodes = 0u64;
    let mut transitions = 0u64;
    let mut open_len = 0u64;
    let mut final_cursor = None;
    for k in 0..run.checkpoints {
        let ck = run.read(k, capacity)?;
        let c = ck.rewards.len();
        capacity = Some(c);
        for s in ck.order.slots(c) {
            open_len += 1;
            if ck.terminals[s] == 1 {
                episodes += 1;
                open_len = 0;
            }
        }
        transitions += ck.order.len() as u64;
        final_cursor = ck.final_cursor;
        digests.push(ck.digests);
        progress(&Progress {
            pass: 1,
            checkpoint: k,
            checkpoints: run.checkpoints,
            episodes,
        });
    }
    let capacity = capacity.expect("at least one checkpoint");
    let experts = expert_count(config.expert_fraction, episodes);
    let first_expert = episodes - experts;

    // pass 2: returns and labels
    let mut n = vec![0u64; k_classes];
    let mut n_expert = vec![0u64; k_classes];
    let mut index = 0u64;
    let mut ret = 0.0f64;
    for k in 0..run.checkpoints {
        let ck = run.read(k, Some(capacity))?;
        for (j, d) in ck.digests.iter().enumerate() {
            if *d != digests[k as usize][j] {
                return Err(StatsError::Changed {
                    path: run.dir.join(&checkpoint_file_names(k)[j]),
                });
            }
        }
        for s in ck.order.slots(capacity) {
            ret += f64::from(ck.rewards[s]).clamp(-1.0, 1.0);
            if ck.terminals[s] == 1 {
                let cls = config.grid.class_of_return(ret);
                n[cls] += 1;
                if index >= first_expert {
                    n_expert[cls] += 1;
                }
                index += 1;
                ret = 0.0;
            }
        }
        progress(&Progress {
            pass: 2,
            checkpoint: k,
            checkpoints: run.checkpoints,
            episodes: index,
        });
    }
    debug_assert_eq!(index, episodes);

    let mut sources = Vec::with_capacity(digests.len() * 3);
    for (k, ds) in digests.into_iter().enumerate() {
        for (name, d) in checkpoint_file_names(k as u32).into_iter().zip(ds) {
            sources.push(SourceFile {
                file: name,
                bytes: d.bytes,
                sha256: d.sha256,
            });
        }
    }
    let stats = OfflineStats {
        format: STATS_FORMAT.into(),
        game: config.game.clone(),
        run: config.run,
        expert_fraction: config.expert_fraction,
        return_min: config.grid.return_min,
        num_returns: k_classes,
        episodes,
        expert_episodes: experts,
        n,
        n_expert,
        n_total: episodes,
        replay: Some(ReplaySummary {
            capacity: capacity as u64,
            checkpoints: run.checkpoints,
            transitions,
            trailing_incomplete_transitions: open_len,
            final_cursor,
        }),
        sources,
    };
    stats.validate()?;
    Ok(stats)
}
