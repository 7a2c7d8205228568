//! The work of a run: games and strategies from the command line, the
//! (game, strategy, episode) work items, and the deterministic shard slice.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, Context, Result};
use mtro::{StrategyKind, STRATEGY_NAMES};
use rollout::games::{self, Game};

/// The named game sets `--game` accepts besides game names.
pub const GAME_SETS: [&str; 4] = ["train41", "heldout5", "paper39", "all"];

/// Parses `--game`: a comma list of game names (any case, ROM stems too) and
/// the sets `train41`, `heldout5`, `paper39` (the paper table's 39 games)
/// and `all`. Duplicates are dropped, the first occurrence's order kept.
///
/// ```
/// let g = mtro_cli::run::work::parse_games("breakout,heldout5,Pong").unwrap();
/// assert_eq!(g.len(), 6); // Pong is in heldout5 already
/// assert_eq!(g[0].name, "Breakout");
/// assert!(mtro_cli::run::work::parse_games("Breakot").is_err());
/// ```
pub fn parse_games(spec: &str) -> Result<Vec<&'static Game>> {
    let mut out: Vec<&'static Game> = Vec::new();
    let parts: Vec<&str> = spec
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect();
    if parts.is_empty() {
        bail!(
            "--game: expected a game name, a comma list or a set ({}), found {spec:?}",
            GAME_SETS.join(", ")
        );
    }
    for p in parts {
        let set: Vec<&'static Game> = match p.to_ascii_lowercase().as_str() {
            "paper39" => super::paper::paper39(),
            "train41" | "heldout5" | "all" => games::set(p)?,
            _ => vec![games::lookup(p).with_context(|| {
                format!(
                    "--game {p}: not a game name (sets: {})",
                    GAME_SETS.join(", ")
                )
            })?],
        };
        for g in set {
            if !out.iter().any(|o| o.name == g.name) {
                out.push(g);
            }
        }
    }
    Ok(out)
}

/// Parses `--strategy`: one registry name or a comma list (duplicates dropped).
///
/// ```
/// use mtro::StrategyKind;
/// let s = mtro_cli::run::work::parse_strategies("mgdt,mtro").unwrap();
/// assert_eq!(s, [StrategyKind::Mgdt, StrategyKind::Mtro]);
/// assert!(mtro_cli::run::work::parse_strategies("mtr0").is_err());
/// ```
pub fn parse_strategies(spec: &str) -> Result<Vec<StrategyKind>> {
    let mut out = Vec::new();
    for p in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let k: StrategyKind = p.parse().map_err(|_| {
            anyhow::anyhow!(
                "--strategy {p}: unknown target-return strategy; expected one of {} (or a comma list of them)",
                STRATEGY_NAMES.join(", ")
            )
        })?;
        if !out.contains(&k) {
            out.push(k);
        }
    }
    if out.is_empty() {
        bail!(
            "--strategy: expected one of {} (or a comma list), found {spec:?}",
            STRATEGY_NAMES.join(", ")
        );
    }
    Ok(out)
}

/// One episode to play: the unit a shard slices and `--resume` skips.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkItem {
    /// The game.
    pub game: &'static Game,
    /// The strategy.
    pub strategy: StrategyKind,
    /// Episode index (`0..--episodes`).
    pub episode: u64,
}

/// All work items, games outermost, then strategies, then episodes: every
/// strategy of a game plays the same episode indices, hence the same
/// emulator seeds.
pub fn work_items(
    games: &[&'static Game],
    strategies: &[StrategyKind],
    episodes: u64,
) -> Vec<WorkItem> {
    let mut v = Vec::new();
    for &game in games {
        for &strategy in strategies {
            for episode in 0..episodes {
                v.push(WorkItem {
                    game,
                    strategy,
                    episode,
                });
            }
        }
    }
    v
}

/// `--shard I/N`: this process runs work item `k` (in [`work_items`] order)
/// when `k mod N == I`; `I` counts from 0 (Slurm's `SLURM_ARRAY_TASK_ID`
/// with `--array=0-(N-1)`, Kubernetes' `JOB_COMPLETION_INDEX`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This shard, `0..count`.
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Shard { index: 0, count: 1 }
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("expected I/N with 0 <= I < N (e.g. 0/8), found {s:?}");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// The items of this shard, in order.
    ///
    /// ```
    /// use mtro_cli::run::work::{work_items, Shard};
    /// let g = rollout::games::lookup("Pong").unwrap();
    /// let all = work_items(&[g], &[mtro::StrategyKind::Mgdt], 5);
    /// let s: Shard = "1/2".parse().unwrap();
    /// let eps: Vec<u64> = s.slice(&all).iter().map(|w| w.episode).collect();
    /// assert_eq!(eps, [1, 3]);
    /// ```
    pub fn slice(&self, items: &[WorkItem]) -> Vec<WorkItem> {
        items
            .iter()
            .enumerate()
            .filter(|(k, _)| k % self.count == self.index)
            .map(|(_, w)| *w)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_items() {
        let games = parse_games("Pong,Breakout").unwrap();
        let strategies = parse_strategies("mgdt,mtro,naive").unwrap();
        let all = work_items(&games, &strategies, 7);
        assert_eq!(all.len(), 2 * 3 * 7);
        let mut seen = Vec::new();
        for i in 0..4 {
            let s = Shard { index: i, count: 4 };
            let part = s.slice(&all);
            // 42 items over 4 shards: 11, 11, 10, 10
            assert_eq!(part.len(), if i < 2 { 11 } else { 10 });
            seen.extend(part);
        }
        assert_eq!(seen.len(), all.len());
        for w in &all {
            assert_eq!(seen.iter().filter(|x| *x == w).count(), 1);
        }
    }

    #[test]
    fn shard_syntax() {
        assert_eq!(
            "3/8".parse::<Shard>().unwrap(),
            Shard { index: 3, count: 8 }
        );
        for bad in ["8/8", "1/0", "x/2", "2", "-1/3"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn game_sets() {
        assert_eq!(parse_games("paper39").unwrap().len(), 39);
        assert_eq!(parse_games("train41").unwrap().len(), 41);
        let h = parse_games("HeldOut5").unwrap();
        let names: Vec<_> = h.iter().map(|g| g.name).collect();
        assert_eq!(
            names,
            ["Alien", "MsPacman", "Pong", "SpaceInvaders", "StarGunner"]
        );
        let e = format!("{:#}", parse_games("Breakot").unwrap_err());
        assert!(e.contains("Breakout"), "close match listed: {e}");
        assert!(parse_games(" , ").is_err());
        let e = format!("{:#}", parse_strategies("mgdt,bogus").unwrap_err());
        assert!(e.contains("bogus") && e.contains("mtro-no-barp"), "{e}");
    }
}
