//! Reads one run of the DQN Replay Dataset (dopamine's `replay_logs`) into
//! MTRO's offline statistics ([`mtro::stats::OfflineStats`]): the episodes per
//! return class and how many of them are labelled expert.
//!
//! This is its own crate because it is dataset I/O done once per game
//! (`mtro-stats build`), not part of the per-step flow: the strategies read
//! only the statistics' JSON (`mtro::stats`), so an engine that embeds them
//! does not build gzip, `.npy` parsing or SHA-256.
//!
//! # Reading a run ([`build_from_replay_dir`])
//!
//! A run's folder holds, per checkpoint `i`, `$store$_reward_ckpt.<i>.gz`
//! (float32), `$store$_terminal_ckpt.<i>.gz` (uint8) and
//! `add_count_ckpt.<i>.gz` (a 0-d integer), each a gzip of one `.npy` array.
//! Only these three are opened: the observation files are never read.
//! Decisions:
//!
//! - **Which checkpoints**: `0..=K` with `K` the highest index found. Every
//!   index below `K` must have all three files; a missing one (or a missing
//!   file of checkpoint `K`) is an error naming it.
//! - **Where a checkpoint lies in the run**: its `add_count` says, not its
//!   index. The logger saved whenever the buffer of capacity `C` (the arrays'
//!   length) stood at slot `C - 1` after an `add()` call, so a regular
//!   checkpoint has `add_count = m C + C - 1` for its cycle `m`, and holds the
//!   run's transitions `add_count - C .. add_count` (slot `j mod C` for
//!   transition `j`). The cycles must grow strictly; normally `m` is the
//!   file index.
//! - **Skipped cycles**: dopamine's `add()` writes three zero padding
//!   transitions before an episode's first one inside the same call, so the
//!   check after the call can step over a cycle's `m C + C - 1`. That cycle
//!   is never saved: the next checkpoint's `add_count` is a cycle ahead of its
//!   index, and the transitions between the two checkpoints are lost. This
//!   is treated as lost data: the episode left unfinished before the gap and
//!   the one finishing after it (its start is lost) are dropped, every other
//!   complete episode counts, and each gap is recorded
//!   ([`mtro::stats::ReplayGap`]).
//! - **The final checkpoint** (only checkpoint `K` may be one) stores the
//!   buffer cursor `c < C - 1` instead (accepted either as `c` itself or as
//!   the total count). Its new transitions are those after checkpoint
//!   `K - 1`: slot `C - 1`, then slots `0..c`; slots `c..C-1` repeat
//!   checkpoint `K - 1`. If they do not (compared on rewards and terminals),
//!   a cycle was skipped after checkpoint `K - 1` too, and the final
//!   checkpoint is read as one cycle later (slots `c..C` then `0..c`, after a
//!   gap); two skips in a row cannot be told from one by a cursor (nor are
//!   they plausible: each needs an episode to start within three transitions
//!   of a save). A final checkpoint at index 0 is taken to have never
//!   wrapped. Any other add_count is an error naming the file.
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
//! - **Streaming**: each checkpoint is read, used and dropped (the previous
//!   one is kept for the final checkpoint's comparison), so memory is that
//!   of two checkpoints whatever their number. Labelling the final fraction
//!   needs the total count first, so the run is read twice: pass 1 counts
//!   episodes (and computes the SHA-256 of every file), pass 2 labels them
//!   and checks that no file changed in between.
//!
//! Tested on logs written by dopamine-rl's own `OutOfGraphReplayBuffer`
//! (`tests/dopamine_logs.rs`, logs made by `tests/data/make_dopamine_logs.py`).

mod error;
mod read;
pub mod testing;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mtro::stats::{OfflineStats, ReplayGap, ReplaySummary, SourceFile, STATS_FORMAT};
use mtro::ReturnGrid;

pub use error::ReplayError;
use read::{read_array, Array, Kind, SourceDigest};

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
/// assert_eq!(mtro_replay::expert_count(0.1, 30), 3);
/// assert_eq!(mtro_replay::expert_count(0.1, 31), 4);
/// assert_eq!(mtro_replay::expert_count(0.1, 0), 0);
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

/// One checkpoint's arrays.
struct Checkpoint {
    rewards: Vec<f32>,
    terminals: Vec<u8>,
    add_count: i128,
    digests: [SourceDigest; 3],
}

/// Where a checkpoint's new transitions lie in the run: transitions
/// `start..end` (transition `j` in slot `j mod C`), after `lost` transitions
/// that no checkpoint holds.
#[derive(Debug, Clone)]
struct Span {
    start: u64,
    end: u64,
    lost: u64,
    lost_cycles: Vec<u64>,
    cursor: Option<u64>,
}

impl Span {
    fn slots(&self, capacity: usize) -> impl Iterator<Item = usize> {
        let c = capacity as u64;
        (self.start..self.end).map(move |j| (j % c) as usize)
    }
}

/// The checkpoints of a replay directory, validated for completeness.
struct ReplayRun {
    dir: PathBuf,
    checkpoints: u32,
}

impl ReplayRun {
    fn open(dir: &Path) -> Result<ReplayRun, ReplayError> {
        let entries = std::fs::read_dir(dir).map_err(|source| ReplayError::Io {
            path: dir.into(),
            source,
        })?;
        // index -> which of (reward, terminal, add_count) exist
        let mut found: BTreeMap<u32, [bool; 3]> = BTreeMap::new();
        for e in entries {
            let e = e.map_err(|source| ReplayError::Io {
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
            return Err(ReplayError::NoCheckpoints {
                dir: dir.into(),
                hint,
            });
        };
        for i in 0..=last {
            let have = found.get(&i).copied().unwrap_or_default();
            for (slot, name) in checkpoint_file_names(i).iter().enumerate() {
                if !have[slot] {
                    return Err(ReplayError::MissingFile {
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

    fn paths(&self, k: u32) -> [PathBuf; 3] {
        checkpoint_file_names(k).map(|n| self.dir.join(n))
    }

    fn read(&self, k: u32, capacity: Option<usize>) -> Result<Checkpoint, ReplayError> {
        let [rp, tp, ap] = self.paths(k);
        let (Array::F32(rewards), rd) = read_array(&rp, Kind::F32)? else {
            unreachable!("Kind::F32 gives F32")
        };
        let (Array::U8(terminals), td) = read_array(&tp, Kind::U8)? else {
            unreachable!("Kind::U8 gives U8")
        };
        let (Array::Int(add_count), ad) = read_array(&ap, Kind::IntScalar)? else {
            unreachable!("Kind::IntScalar gives Int")
        };
        if let Some(c) = capacity {
            if rewards.len() != c {
                return Err(ReplayError::Shape {
                    path: rp,
                    expected: format!("{c} rewards (the capacity of checkpoint 0)"),
                    found: rewards.len().to_string(),
                });
            }
        }
        if terminals.len() != rewards.len() {
            return Err(ReplayError::Shape {
                path: tp,
                expected: format!(
                    "{} terminals (as many as rewards in {})",
                    rewards.len(),
                    rp.display()
                ),
                found: terminals.len().to_string(),
            });
        }
        if rewards.len() < 2 {
            return Err(ReplayError::Shape {
                path: rp,
                expected: "a capacity of at least 2 slots".into(),
                found: rewards.len().to_string(),
            });
        }
        Ok(Checkpoint {
            rewards,
            terminals,
            add_count,
            digests: [rd, td, ad],
        })
    }

    /// Places checkpoint `k` in the run, after `prev` (the previous
    /// checkpoint and where it ended).
    fn place(
        &self,
        k: u32,
        ck: &Checkpoint,
        prev: Option<(&Checkpoint, u64)>,
    ) -> Result<Span, ReplayError> {
        let c = ck.rewards.len() as i128;
        let v = ck.add_count;
        let is_last = k + 1 == self.checkpoints;
        let prev_end = prev.map(|(_, e)| i128::from(e));
        let bad = |expected: String| ReplayError::BadAddCount {
            path: self.paths(k)[2].clone(),
            found: v,
            expected,
        };
        let regular = v >= 0 && v % c == c - 1;
        let grows = |end: i128| match prev_end {
            Some(p) if end <= p => Err(bad(format!(
                "more than checkpoint {}'s {p}: add_count grows from one checkpoint to the next",
                k - 1
            ))),
            _ => Ok(()),
        };
        let (end, cursor) = if regular {
            grows(v)?;
            (v, None)
        } else if !is_last {
            let next = prev_end.map_or(0, |p| p / c + 1);
            return Err(bad(format!(
                "a regular checkpoint's m x {c} + {c} - 1 with m >= {next} (= {}): \
                 only the last checkpoint ({}) may store a cursor",
                next * c + c - 1,
                self.checkpoints - 1
            )));
        } else if (0..c - 1).contains(&v) {
            let end = match prev {
                None => v,
                Some((p, p_end)) => {
                    // the cycle after checkpoint K-1, unless its stale slots changed
                    let after = i128::from(p_end) + 1 + v;
                    let stale = v as usize..(c - 1) as usize;
                    let same = ck.rewards[stale.clone()]
                        .iter()
                        .zip(&p.rewards[stale.clone()])
                        .all(|(a, b)| a.to_bits() == b.to_bits())
                        && ck.terminals[stale.clone()] == p.terminals[stale];
                    if same {
                        after
                    } else {
                        after + c
                    }
                }
            };
            (end, Some(v as u64))
        } else if v >= c {
            grows(v)?;
            (v, Some((v % c) as u64))
        } else {
            return Err(bad(format!(
                "a regular checkpoint's m x {c} + {c} - 1 or, for the final checkpoint, a cursor below {}",
                c - 1
            )));
        };
        let done = prev_end.unwrap_or(0);
        let start = done.max(end - c).max(0);
        let lost_cycles = (prev_end.map_or(0, |p| p / c + 1)..)
            .take_while(|m| m * c + c - 1 < end)
            .map(|m| m as u64)
            .collect();
        Ok(Span {
            start: start as u64,
            end: end as u64,
            lost: (start - done) as u64,
            lost_cycles,
            cursor,
        })
    }
}

/// Cuts the chronological stream into episodes, dropping those that a gap cuts.
#[derive(Default)]
struct Cutter {
    open: u64,
    ret: f64,
    after_gap: bool,
    gaps: Vec<ReplayGap>,
}

impl Cutter {
    fn gap(&mut self, before_checkpoint: u32, span: &Span) {
        let mut g = ReplayGap {
            before_checkpoint,
            lost_cycles: span.lost_cycles.clone(),
            lost_transitions: span.lost,
            dropped_episodes: 0,
            dropped_transitions: 0,
        };
        if self.after_gap {
            // no terminal since the last gap: the same dropped episode
            if let Some(last) = self.gaps.last_mut() {
                last.dropped_transitions += self.open;
            }
        } else if self.open > 0 {
            g.dropped_episodes = 1;
            g.dropped_transitions = self.open;
        }
        self.gaps.push(g);
        self.open = 0;
        self.ret = 0.0;
        self.after_gap = true;
    }

    /// One transition; the return of a complete, counted episode ending here.
    fn step(&mut self, reward: f32, terminal: u8) -> Option<f64> {
        self.open += 1;
        self.ret += f64::from(reward).clamp(-1.0, 1.0);
        if terminal != 1 {
            return None;
        }
        let out = if self.after_gap {
            let g = self.gaps.last_mut().expect("a gap came first");
            g.dropped_episodes += 1;
            g.dropped_transitions += self.open;
            None
        } else {
            Some(self.ret)
        };
        self.open = 0;
        self.ret = 0.0;
        self.after_gap = false;
        out
    }
}

/// Checks the values of the slots a checkpoint contributes.
fn check_values(run: &ReplayRun, k: u32, ck: &Checkpoint, span: &Span) -> Result<(), ReplayError> {
    let [rp, tp, _] = run.paths(k);
    for s in span.slots(ck.rewards.len()) {
        let r = ck.rewards[s];
        if !r.is_finite() {
            return Err(ReplayError::BadValue {
                path: rp,
                index: s,
                value: r.to_string(),
                expected: "a finite reward".into(),
            });
        }
        if ck.terminals[s] > 1 {
            return Err(ReplayError::BadValue {
                path: tp,
                index: s,
                value: ck.terminals[s].to_string(),
                expected: "a terminal flag of 0 or 1".into(),
            });
        }
    }
    Ok(())
}

/// Builds the statistics of one run from its replay directory (the folder
/// holding the `$store$_*_ckpt.<i>.gz` files), reporting progress per
/// checkpoint. See the crate docs for every rule; gaps are in
/// `replay.gaps` of the result.
pub fn build_from_replay_dir(
    dir: &Path,
    config: &BuildConfig,
    progress: &mut dyn FnMut(&Progress),
) -> Result<OfflineStats, ReplayError> {
    let origin = || dir.display().to_string();
    if !(0.0..=1.0).contains(&config.expert_fraction) {
        return Err(ReplayError::Invalid {
            origin: origin(),
            reason: format!(
                "expert fraction is {}; expected a number in [0, 1]",
                config.expert_fraction
            ),
        });
    }
    if config.grid.num_returns < 2 {
        return Err(ReplayError::Invalid {
            origin: origin(),
            reason: format!(
                "the grid has {} classes; expected at least 2",
                config.grid.num_returns
            ),
        });
    }
    let run = ReplayRun::open(dir)?;
    let k_classes = config.grid.num_returns;

    // pass 1: place the checkpoints, count complete episodes, checksum every file
    let mut capacity = None;
    let mut digests: Vec<[SourceDigest; 3]> = Vec::with_capacity(run.checkpoints as usize);
    let mut spans: Vec<Span> = Vec::with_capacity(run.checkpoints as usize);
    let mut cutter = Cutter::default();
    let mut episodes = 0u64;
    let mut prev: Option<(Checkpoint, u64)> = None;
    for k in 0..run.checkpoints {
        let ck = run.read(k, capacity)?;
        let c = ck.rewards.len();
        capacity = Some(c);
        let span = run.place(k, &ck, prev.as_ref().map(|(p, e)| (p, *e)))?;
        check_values(&run, k, &ck, &span)?;
        if span.lost > 0 {
            cutter.gap(k, &span);
        }
        for s in span.slots(c) {
            if cutter.step(ck.rewards[s], ck.terminals[s]).is_some() {
                episodes += 1;
            }
        }
        progress(&Progress {
            pass: 1,
            checkpoint: k,
            checkpoints: run.checkpoints,
            episodes,
        });
        digests.push(ck.digests.clone());
        prev = Some((ck, span.end));
        spans.push(span);
    }
    drop(prev);
    let capacity = capacity.expect("at least one checkpoint");
    let experts = expert_count(config.expert_fraction, episodes);
    let first_expert = episodes - experts;
    let trailing = cutter.open;
    let gaps = cutter.gaps;

    // pass 2: returns and labels, over the same spans
    let mut n = vec![0u64; k_classes];
    let mut n_expert = vec![0u64; k_classes];
    let mut index = 0u64;
    let mut cutter = Cutter::default();
    for k in 0..run.checkpoints {
        let ck = run.read(k, Some(capacity))?;
        for (j, d) in ck.digests.iter().enumerate() {
            if *d != digests[k as usize][j] {
                return Err(ReplayError::Changed {
                    path: run.paths(k)[j].clone(),
                });
            }
        }
        let span = &spans[k as usize];
        if span.lost > 0 {
            cutter.gap(k, span);
        }
        for s in span.slots(capacity) {
            if let Some(ret) = cutter.step(ck.rewards[s], ck.terminals[s]) {
                let cls = config.grid.class_of_return(ret);
                n[cls] += 1;
                if index >= first_expert {
                    n_expert[cls] += 1;
                }
                index += 1;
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
            transitions: spans.iter().map(|s| s.end - s.start).sum(),
            trailing_incomplete_transitions: trailing,
            final_cursor: spans.last().and_then(|s| s.cursor),
            dropped_episodes: gaps.iter().map(|g| g.dropped_episodes).sum(),
            gaps,
        }),
        sources,
    };
    stats.validate()?;
    Ok(stats)
}
