//! The 60 Atari games: MGDT names, ROM file stems, the MGDT split, the
//! random/human reference scores and each game's minimal action set.
//!
//! The table is embedded at compile time (copies of the project's
//! `atari-scores.tsv` and `minimal-action-sets.tsv` in `crates/rollout/data/`),
//! so an embedding user with their own emulator gets the same action mapping
//! without the ALE.
//!
//! ```
//! let g = rollout::games::lookup("breakout").unwrap();
//! assert_eq!(g.name, "Breakout");
//! assert_eq!(g.rom, "breakout");
//! // Breakout's minimal set is NOOP, FIRE, RIGHT, LEFT; UP (2) is not in it.
//! assert_eq!(g.minimal_actions, &[0, 1, 3, 4]);
//! assert_eq!(g.to_minimal(2), 0);
//! assert_eq!(g.to_minimal(4), 4);
//! assert_eq!(g.minimal_index(4), Some(3));
//! ```

use std::sync::OnceLock;

use crate::error::{Result, RolloutError};

/// Number of actions of the full Atari action set.
pub const NUM_FULL_ACTIONS: usize = 18;

/// Names of the full 18-action set, indexed by action id (ALE's numbering).
pub const FULL_ACTION_NAMES: [&str; NUM_FULL_ACTIONS] = [
    "NOOP",
    "FIRE",
    "UP",
    "RIGHT",
    "LEFT",
    "DOWN",
    "UPRIGHT",
    "UPLEFT",
    "DOWNRIGHT",
    "DOWNLEFT",
    "UPFIRE",
    "RIGHTFIRE",
    "LEFTFIRE",
    "DOWNFIRE",
    "UPRIGHTFIRE",
    "UPLEFTFIRE",
    "DOWNRIGHTFIRE",
    "DOWNLEFTFIRE",
];

/// The NOOP action id (always the first action of every minimal set).
pub const NOOP: u8 = 0;

const SCORES_TSV: &str = include_str!("../data/atari-scores.tsv");
const ACTIONS_TSV: &str = include_str!("../data/minimal-action-sets.tsv");

/// Which part of the MGDT evaluation a game belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    /// One of the 41 games MGDT was trained on.
    Train,
    /// One of the 5 held-out games (Alien, MsPacman, Pong, SpaceInvaders, StarGunner).
    Heldout,
    /// Any other game of the table.
    Other,
}

impl Split {
    /// The split's name as written in the table (`train`, `heldout`, `other`).
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Heldout => "heldout",
            Split::Other => "other",
        }
    }
}

/// One game of the table.
#[derive(Clone, Debug, PartialEq)]
pub struct Game {
    /// Canonical MGDT name (`Breakout`, `MsPacman`, `UpNDown`, ...).
    pub name: &'static str,
    /// ROM file stem (`<rom>.bin`); ALE 0.6 picks the game's settings from it.
    pub rom: &'static str,
    /// MGDT split.
    pub split: Split,
    /// Random-policy score of the standard Atari-57 table, if published.
    pub random_score: Option<f64>,
    /// Human score of the standard Atari-57 table, if published.
    pub human_score: Option<f64>,
    /// Minimal action set in the emulator's order, as full-set action ids.
    pub minimal_actions: &'static [u8],
}

impl Game {
    /// Maps a full-set action (0..18) to the action the emulator is given: the
    /// same id when the game's minimal set has it, NOOP otherwise (as the MGDT
    /// evaluation did). Ids of 18 and above also become NOOP.
    pub fn to_minimal(&self, full_action: u8) -> u8 {
        if self.minimal_actions.contains(&full_action) {
            full_action
        } else {
            NOOP
        }
    }

    /// Position of a full-set action in the game's minimal set (what a
    /// gym-style environment with a minimal action space takes), `None` when
    /// the game does not have it (use index 0, NOOP, then).
    pub fn minimal_index(&self, full_action: u8) -> Option<usize> {
        self.minimal_actions.iter().position(|&a| a == full_action)
    }
}

fn parse_opt_f64(s: &str) -> Option<f64> {
    let s = s.trim();
    if s.is_empty() {
        None
    } else {
        // The table is embedded and checked by the crate's tests.
        Some(s.parse().expect("embedded atari-scores.tsv: bad number"))
    }
}

fn data_lines(tsv: &'static str) -> impl Iterator<Item = Vec<&'static str>> {
    tsv.lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| l.split('\t').collect())
}

fn table() -> &'static [Game] {
    static TABLE: OnceLock<Vec<Game>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut actions: Vec<(&'static str, &'static str, &'static [u8])> = Vec::new();
        for cols in data_lines(ACTIONS_TSV) {
            let ids: Vec<u8> = cols[2]
                .split(',')
                .map(|n| {
                    FULL_ACTION_NAMES
                        .iter()
                        .position(|&f| f == n.trim())
                        .expect("embedded minimal-action-sets.tsv: bad action name")
                        as u8
                })
                .collect();
            // One small allocation per game for the life of the process: the
            // table is static data handed out as `&'static`.
            actions.push((cols[0], cols[1], Box::leak(ids.into_boxed_slice())));
        }
        data_lines(SCORES_TSV)
            .map(|cols| {
                let (_, rom, minimal) = actions
                    .iter()
                    .find(|(g, _, _)| *g == cols[0])
                    .copied()
                    .expect("embedded tables: game without a minimal action set");
                assert_eq!(
                    rom, cols[1],
                    "embedded tables disagree on the ROM of {}",
                    cols[0]
                );
                Game {
                    name: cols[0],
                    rom: cols[1],
                    split: match cols[2] {
                        "train" => Split::Train,
                        "heldout" => Split::Heldout,
                        _ => Split::Other,
                    },
                    random_score: cols.get(3).and_then(|s| parse_opt_f64(s)),
                    human_score: cols.get(4).and_then(|s| parse_opt_f64(s)),
                    minimal_actions: minimal,
                }
            })
            .collect()
    })
}

/// All 60 games, in the table's (alphabetical) order.
pub fn all() -> &'static [Game] {
    table()
}

/// The 41 MGDT training games.
pub fn train41() -> Vec<&'static Game> {
    all().iter().filter(|g| g.split == Split::Train).collect()
}

/// The 5 MGDT held-out games.
pub fn heldout5() -> Vec<&'static Game> {
    all().iter().filter(|g| g.split == Split::Heldout).collect()
}

/// A named set of games: `train41`, `heldout5` or `all` (case-insensitive).
pub fn set(name: &str) -> Result<Vec<&'static Game>> {
    match name.to_ascii_lowercase().as_str() {
        "train41" => Ok(train41()),
        "heldout5" => Ok(heldout5()),
        "all" => Ok(all().iter().collect()),
        _ => Err(RolloutError::UnknownGameSet {
            name: name.to_string(),
        }),
    }
}

fn normalize(s: &str) -> String {
    s.chars()
        .filter(|c| c.is_ascii_alphanumeric())
        .map(|c| c.to_ascii_lowercase())
        .collect()
}

/// Looks a game up by its MGDT name. Case is ignored, and the ROM stem
/// (`ms_pacman`) is accepted too; the canonical entry is returned. An unknown
/// name is an error that lists close matches.
pub fn lookup(name: &str) -> Result<&'static Game> {
    let key = normalize(name);
    if let Some(g) = all()
        .iter()
        .find(|g| !key.is_empty() && (normalize(g.name) == key || normalize(g.rom) == key))
    {
        return Ok(g);
    }
    let mut scored: Vec<(usize, &'static str)> = all()
        .iter()
        .filter_map(|g| {
            let n = normalize(g.name);
            let d = edit_distance(&key, &n);
            let close = d <= 1 + n.len() / 4 || (key.len() >= 3 && n.contains(&key));
            close.then_some((d, g.name))
        })
        .collect();
    scored.sort();
    Err(RolloutError::UnknownGame {
        name: name.to_string(),
        suggestions: scored.into_iter().take(5).map(|(_, n)| n).collect(),
    })
}

/// Looks a game up by its ROM file stem (exact, as ALE names it).
pub fn by_rom(rom: &str) -> Option<&'static Game> {
    all().iter().find(|g| g.rom == rom)
}

fn edit_distance(a: &str, b: &str) -> usize {
    let a: Vec<char> = a.chars().collect();
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for i in 1..=a.len() {
        let mut cur = vec![i; b.len() + 1];
        for j in 1..=b.len() {
            let sub = prev[j - 1] + usize::from(a[i - 1] != b[j - 1]);
            cur[j] = sub.min(prev[j] + 1).min(cur[j - 1] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_has_sixty_games_and_the_splits() {
        assert_eq!(all().len(), 60);
        assert_eq!(train41().len(), 41);
        let held: Vec<_> = heldout5().iter().map(|g| g.name).collect();
        assert_eq!(
            held,
            ["Alien", "MsPacman", "Pong", "SpaceInvaders", "StarGunner"]
        );
        for g in all() {
            assert_eq!(g.minimal_actions[0], NOOP, "{}", g.name);
            assert!(g
                .minimal_actions
                .iter()
                .all(|&a| (a as usize) < NUM_FULL_ACTIONS));
        }
    }

    #[test]
    fn scores_parse() {
        let b = lookup("Breakout").unwrap();
        assert_eq!(b.random_score, Some(1.7));
        assert_eq!(b.human_score, Some(30.5));
        let c = lookup("Carnival").unwrap();
        assert_eq!((c.random_score, c.human_score), (None, None));
        assert_eq!(lookup("DoubleDunk").unwrap().random_score, Some(-18.6));
    }

    #[test]
    fn lookup_accepts_case_and_rom_stem() {
        assert_eq!(lookup("mspacman").unwrap().name, "MsPacman");
        assert_eq!(lookup("ms_pacman").unwrap().name, "MsPacman");
        assert_eq!(lookup("UPNDOWN").unwrap().rom, "up_n_down");
    }

    #[test]
    fn unknown_names_list_close_matches() {
        match lookup("Breakot") {
            Err(RolloutError::UnknownGame { suggestions, .. }) => {
                assert_eq!(suggestions.first(), Some(&"Breakout"))
            }
            other => panic!("expected UnknownGame, got {other:?}"),
        }
        let msg = lookup("Pacman").unwrap_err().to_string();
        assert!(msg.contains("MsPacman"), "{msg}");
        assert!(lookup("").is_err());
        assert!(set("train40").is_err());
        assert_eq!(set("ALL").unwrap().len(), 60);
    }
}
