//! The MTRO paper's published numbers: its Table 1 raw scores (mean and std
//! over 50 trials, 39 games, five strategies) and IQM of human-normalized
//! scores, embedded from `crates/cli/data/paper-scores.tsv` (a copy of the
//! project's table), and its Table 3 counts of games improved / declined by
//! more than 10% against Multi-Game DT, embedded from
//! `crates/cli/data/paper-table3.tsv`; so the summary can print the
//! published number next to each measured one. They are never recomputed.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use rollout::games::{self, Game};

const PAPER_TSV: &str = include_str!("../../data/paper-scores.tsv");
const TABLE3_TSV: &str = include_str!("../../data/paper-table3.tsv");

/// One row of the paper's Table 3, as published: of its 39 games, those on
/// which the strategy's per-game IQM is more than 10% above / below
/// Multi-Game DT's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Table3 {
    /// Games improved by more than 10%.
    pub improved: usize,
    /// Games declined by more than 10%.
    pub declined: usize,
}

fn parse_table3() -> Result<BTreeMap<&'static str, Table3>, String> {
    let mut out = BTreeMap::new();
    let mut header = false;
    for (i, line) in TABLE3_TSV.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split('\t').collect();
        if !header {
            if cols != ["strategy", "improved", "declined"] {
                return Err(format!("line {}: header {cols:?}", i + 1));
            }
            header = true;
            continue;
        }
        let [name, imp, dec] = cols[..] else {
            return Err(format!(
                "line {}: {} columns, expected 3",
                i + 1,
                cols.len()
            ));
        };
        let (strategy, _) = STRATEGY_COLUMNS
            .iter()
            .find(|(s, _)| *s == name)
            .ok_or_else(|| format!("line {}: unknown strategy {name:?}", i + 1))?;
        let n = |v: &str| {
            v.parse::<usize>()
                .map_err(|_| format!("line {}: {v:?} is not a count", i + 1))
        };
        out.insert(
            *strategy,
            Table3 {
                improved: n(imp)?,
                declined: n(dec)?,
            },
        );
    }
    Ok(out)
}

/// The paper's published Table 3 row of `strategy` (`None` for `mgdt` and
/// the strategies the paper does not have).
///
/// ```
/// let t = mtro_cli::run::paper::table3("mtro").unwrap();
/// assert_eq!((t.improved, t.declined), (14, 4));
/// assert!(mtro_cli::run::paper::table3("mgdt").is_none());
/// ```
pub fn table3(strategy: &str) -> Option<Table3> {
    static T: OnceLock<BTreeMap<&'static str, Table3>> = OnceLock::new();
    T.get_or_init(|| parse_table3().unwrap_or_else(|e| panic!("embedded paper-table3.tsv: {e}")))
        .get(strategy)
        .copied()
}

/// The paper's strategies and their column prefixes in the table, in the
/// table's order (Multi-Game DT, naive, MTRO without BARP, without DERD, MTRO).
pub const STRATEGY_COLUMNS: [(&str, &str); 5] = [
    ("mgdt", "mgdt"),
    ("naive", "naive"),
    ("mtro-no-barp", "mtro_no_barp"),
    ("mtro-no-derd", "mtro_no_derd"),
    ("mtro", "mtro"),
];

/// One published mean and standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PaperScore {
    /// Mean raw score over the paper's 50 trials.
    pub mean: f64,
    /// Standard deviation over those trials.
    pub std: f64,
}

/// The parsed table.
#[derive(Debug)]
pub struct PaperTable {
    /// `(game, strategy) -> score`; game names are the canonical MGDT names.
    pub scores: BTreeMap<(&'static str, &'static str), PaperScore>,
    /// The games of the table, in its order.
    pub games: Vec<&'static Game>,
    /// The paper's IQM of human-normalized scores over its games, per strategy.
    pub iqm: BTreeMap<&'static str, f64>,
}

fn parse() -> Result<PaperTable, String> {
    let mut scores = BTreeMap::new();
    let mut table_games = Vec::new();
    let mut iqm = BTreeMap::new();
    let mut header: Option<Vec<&str>> = None;
    for (i, line) in PAPER_TSV.lines().enumerate() {
        let line_no = i + 1;
        if let Some(c) = line.strip_prefix('#') {
            // The comment line "mgdt 1.35, naive 1.59, ..." carries the IQMs.
            let pairs: Vec<(&str, f64)> = c
                .trim()
                .trim_end_matches('.')
                .split(", ")
                .filter_map(|p| {
                    let mut it = p.split_whitespace();
                    let (k, v) = (it.next()?, it.next()?.parse().ok()?);
                    it.next().is_none().then_some((k, v))
                })
                .collect();
            if pairs.len() == STRATEGY_COLUMNS.len() {
                for (col, v) in pairs {
                    let (name, _) = STRATEGY_COLUMNS
                        .iter()
                        .find(|(_, c)| *c == col)
                        .ok_or_else(|| format!("line {line_no}: unknown IQM column {col}"))?;
                    iqm.insert(*name, v);
                }
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let cols: Vec<&str> = line.split('\t').collect();
        let Some(h) = &header else {
            header = Some(cols);
            continue;
        };
        if cols.len() != h.len() {
            return Err(format!(
                "line {line_no}: {} columns, header has {}",
                cols.len(),
                h.len()
            ));
        }
        let game = games::lookup(cols[0]).map_err(|e| format!("line {line_no}: {e}"))?;
        table_games.push(game);
        for (name, col) in STRATEGY_COLUMNS {
            let at = |suffix: &str| -> Result<f64, String> {
                let key = format!("{col}_{suffix}");
                let j = h
                    .iter()
                    .position(|c| *c == key)
                    .ok_or_else(|| format!("no column {key}"))?;
                cols[j]
                    .parse()
                    .map_err(|_| format!("line {line_no}: {key} is {:?}", cols[j]))
            };
            scores.insert(
                (game.name, name),
                PaperScore {
                    mean: at("mean")?,
                    std: at("std")?,
                },
            );
        }
    }
    Ok(PaperTable {
        scores,
        games: table_games,
        iqm,
    })
}

/// The embedded table (parsed once; the unit tests check it parses).
pub fn table() -> &'static PaperTable {
    static T: OnceLock<PaperTable> = OnceLock::new();
    T.get_or_init(|| parse().unwrap_or_else(|e| panic!("embedded paper-scores.tsv: {e}")))
}

/// The published score of `game` under `strategy`, where the paper has one.
///
/// ```
/// let s = mtro_cli::run::paper::score("Breakout", "mtro").unwrap();
/// assert_eq!((s.mean, s.std), (327.30, 79.38));
/// assert!(mtro_cli::run::paper::score("Pong", "mgdt").is_none()); // held out
/// assert!(mtro_cli::run::paper::score("Breakout", "notebook").is_none());
/// ```
pub fn score(game: &str, strategy: &str) -> Option<PaperScore> {
    let t = table();
    t.scores
        .iter()
        .find(|((g, s), _)| *g == game && *s == strategy)
        .map(|(_, v)| *v)
}

/// The 39 games of the paper's table (the named set `paper39`).
pub fn paper39() -> Vec<&'static Game> {
    table().games.clone()
}

/// The paper's IQM of human-normalized scores over its 39 games.
pub fn published_iqm(strategy: &str) -> Option<f64> {
    table().iqm.get(strategy).copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_parses_completely() {
        let t = table();
        assert_eq!(t.games.len(), 39);
        assert_eq!(t.scores.len(), 39 * 5);
        assert_eq!(t.games[0].name, "Amidar");
        assert_eq!(t.games[38].name, "Zaxxon");
        let dd = score("DoubleDunk", "mtro-no-derd").unwrap();
        assert_eq!((dd.mean, dd.std), (-16.34, 4.31));
        assert_eq!(score("Zaxxon", "mgdt").unwrap().mean, 232.0);
        assert_eq!(published_iqm("mgdt"), Some(1.35));
        assert_eq!(published_iqm("mtro"), Some(1.73));
        assert_eq!(published_iqm("mtro-no-barp"), Some(1.61));
        assert_eq!(t.iqm.len(), 5);
        // every game has a human score (so HNS exists for the whole table)
        assert!(t.games.iter().all(|g| g.human_score.is_some()));
    }

    #[test]
    fn table3_as_published() {
        let got: Vec<(&str, usize, usize)> = ["naive", "mtro-no-derd", "mtro-no-barp", "mtro"]
            .iter()
            .map(|s| {
                let t = table3(s).unwrap();
                (*s, t.improved, t.declined)
            })
            .collect();
        assert_eq!(
            got,
            [
                ("naive", 12, 7),
                ("mtro-no-derd", 8, 12),
                ("mtro-no-barp", 12, 9),
                ("mtro", 14, 4)
            ]
        );
        assert_eq!(table3("mgdt"), None);
        assert_eq!(table3("notebook"), None);
    }
}
