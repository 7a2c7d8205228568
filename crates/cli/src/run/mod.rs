//! `mtro-run`, the evaluation a researcher runs end to end.
//!
//! It wires the whole data flow together: emulator -> preprocessing ->
//! window (crate `rollout`, [`rollout::run_episodes`]) -> model (crate
//! `mgdt` through [`mtro_engine::EvalAgent`]) -> target-return strategy
//! (crate `mtro`) -> action -> emulator, for every (game, strategy, episode)
//! work item, and turns the finished episodes into the numbers a paper
//! reports.
//!
//! - [`args`]: the command line;
//! - [`work`]: games, strategies, work items and `--shard`;
//! - [`exec`]: plan (checks, resume), play (the batched run loop,
//!   snapshots, interruption), finish (summary, plots), and `report`;
//! - [`progress`]: the progress bar and log lines;
//! - [`inflight`]: the in-flight checkpoint behind the exact mid-episode resume;
//! - [`episodes`]: `episodes.jsonl` (append, read, resume, merge);
//! - [`settings`]: `run.json`, what `--resume` and `report` compare;
//! - [`scores`], [`paper`], [`summary`]: the numbers of `summary.json` / `.md`;
//! - [`media`], [`charts`]: `--record`, `--dump-frames`, `--plot`.

pub mod args;
pub mod charts;
pub mod episodes;
pub mod exec;
pub mod inflight;
pub mod media;
pub mod paper;
pub mod progress;
pub mod scores;
pub mod settings;
pub mod summary;
pub mod work;
