//! `summary.json` and `summary.md`: per game and strategy the raw score
//! statistics, the human-normalized score and the paper's published number;
//! over several games the IQM of HNS; and the paper's "games improved /
//! declined by more than 10% against mgdt" table.
//!
//! The summary is a pure function of the episode records (sorted by game,
//! strategy, episode first) and the run settings, so a sharded run merged by
//! `mtro-run report` gives exactly the summary of the same run on one machine.
//!
//! Conventions (also written into every summary):
//! - `std` is the population standard deviation (ddof = 0, NumPy's default).
//! - `hns` is `(mean - random) / (human - random)` with the embedded Atari
//!   table; HNS is affine, so this equals the mean of per-episode HNS.
//!   Games without a human score have `hns: null` ("n/a").
//! - IQM is SciPy's `trim_mean(x, 0.25)` (drop `floor(n/4)` values at each
//!   end), the estimator rliable uses. Two are reported: over the HNS of all
//!   episodes of all games (episodes as rliable's runs; the reading under
//!   which a paper's IQM over 50 trials is computed) and over the games'
//!   mean HNS. Games without a human score are left out of both.
//! - Relative change against mgdt is `(s - s_mgdt) / |s_mgdt|` on raw mean
//!   scores; more than +10% is improved, less than -10% declined; `s_mgdt = 0`
//!   is undefined.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use mtro::STRATEGY_NAMES;
use rollout::games;
use serde::{Deserialize, Serialize};

use super::episodes::EpisodeRecord;
use super::paper::{self, PaperScore};
use super::scores::{self, Change};
use super::settings::RunSettings;

/// Format tag of `summary.json`.
pub const SUMMARY_FORMAT: &str = "mtro-run-summary/1";

/// What a random-weights run says wherever it reports scores.
pub const RANDOM_WEIGHTS_WARNING: &str = "these scores come from a RANDOMLY INITIALISED model \
     (--weights random) and mean nothing: use them only as a smoke test or a benchmark";

/// One game x strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Game.
    pub game: String,
    /// Strategy.
    pub strategy: String,
    /// Raw score statistics over the episodes.
    #[serde(flatten)]
    pub scores: scores::Describe,
    /// Episodes ended by the step cap.
    pub capped: usize,
    /// Steps where the strategy fell back to mgdt, summed over the episodes.
    pub fallback_steps: u64,
    /// The random-policy score of the Atari table.
    pub random_score: Option<f64>,
    /// The human score of the Atari table (`null`: none published).
    pub human_score: Option<f64>,
    /// HNS of the mean score (`null`: n/a, no human score).
    pub hns: Option<f64>,
    /// The paper's published mean and std.
    pub paper: Option<PaperScore>,
    /// HNS of the paper's mean.
    pub paper_hns: Option<f64>,
}

/// One strategy over several games.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    /// Strategy.
    pub strategy: String,
    /// Games with an HNS.
    pub games: usize,
    /// Games left out (no human score).
    pub games_without_hns: Vec<String>,
    /// IQM over the HNS of every episode of those games.
    pub iqm_hns_episodes: Option<f64>,
    /// IQM over the games' mean HNS.
    pub iqm_hns_game_means: Option<f64>,
    /// The paper's published IQM (only when the games are exactly its 39).
    pub paper_iqm: Option<f64>,
    /// IQM over the HNS of the paper's published means of the same games.
    pub paper_iqm_of_means: Option<f64>,
}

/// Counts of the 10% rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChangeCounts {
    /// Games compared.
    pub games: usize,
    /// Improved by more than 10%.
    pub improved: usize,
    /// Declined by more than 10%.
    pub declined: usize,
    /// Within 10%.
    pub unchanged: usize,
    /// mgdt's mean is 0.
    pub undefined: usize,
}

/// One strategy against mgdt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VsMgdt {
    /// Strategy.
    pub strategy: String,
    /// The measured counts.
    pub counts: ChangeCounts,
    /// Games per class (`improved`, `declined`, `unchanged`, `undefined`).
    pub games: BTreeMap<String, Vec<String>>,
    /// The same rule on the paper's published means of the same games.
    pub paper: Option<ChangeCounts>,
}

/// The whole summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// [`SUMMARY_FORMAT`].
    pub format: String,
    /// [`RANDOM_WEIGHTS_WARNING`] for random weights.
    pub warning: Option<String>,
    /// How std, HNS, IQM and the relative change are defined.
    pub conventions: BTreeMap<String, String>,
    /// The run's settings.
    pub settings: RunSettings,
    /// Episodes summarised.
    pub episodes: usize,
    /// Per game x strategy, games in table order, strategies in registry order.
    pub rows: Vec<Row>,
    /// Per strategy over its games (strategies with at least 2 games).
    pub aggregates: Vec<Aggregate>,
    /// Against mgdt (when mgdt and another strategy share games).
    pub vs_mgdt: Vec<VsMgdt>,
}

fn strategy_rank(s: &str) -> usize {
    STRATEGY_NAMES
        .iter()
        .position(|n| *n == s)
        .unwrap_or(STRATEGY_NAMES.len())
}

fn game_rank(g: &str) -> usize {
    games::all()
        .iter()
        .position(|x| x.name == g)
        .unwrap_or(usize::MAX)
}

fn conventions() -> BTreeMap<String, String> {
    [
        ("std", "population standard deviation (ddof = 0)"),
        (
            "hns",
            "(mean - random) / (human - random), random and human from the Atari table; \
             equals the mean of per-episode HNS; null = n/a (no human score)",
        ),
        (
            "iqm",
            "scipy.stats.trim_mean(x, 0.25): sort, drop floor(n/4) values at each end, average \
             the rest; iqm_hns_episodes over every episode's HNS, iqm_hns_game_means over the \
             games' mean HNS; games without a human score left out",
        ),
        (
            "relative_change",
            "(s - s_mgdt) / |s_mgdt| on raw mean scores; > +10% improved, < -10% declined, \
             s_mgdt = 0 undefined",
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

fn counts(changes: &[Change]) -> ChangeCounts {
    let c = |k: Change| changes.iter().filter(|x| **x == k).count();
    ChangeCounts {
        games: changes.len(),
        improved: c(Change::Improved),
        declined: c(Change::Declined),
        unchanged: c(Change::Unchanged),
        undefined: c(Change::Undefined),
    }
}

/// Builds the summary of `records` (any order: they are sorted here).
pub fn build(records: &[EpisodeRecord], settings: &RunSettings) -> Summary {
    let mut sorted: Vec<&EpisodeRecord> = records.iter().collect();
    sorted.sort_by(|a, b| {
        (
            game_rank(&a.game),
            &a.game,
            strategy_rank(&a.strategy),
            &a.strategy,
            a.episode,
        )
            .cmp(&(
                game_rank(&b.game),
                &b.game,
                strategy_rank(&b.strategy),
                &b.strategy,
                b.episode,
            ))
    });
    // (game, strategy) groups in sorted order
    let mut groups: Vec<((String, String), Vec<&EpisodeRecord>)> = Vec::new();
    for r in sorted {
        match groups.last_mut() {
            Some((k, v)) if k.0 == r.game && k.1 == r.strategy => v.push(r),
            _ => groups.push(((r.game.clone(), r.strategy.clone()), vec![r])),
        }
    }
    let mut rows = Vec::new();
    let mut episode_hns: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for ((game, strategy), recs) in &groups {
        let xs: Vec<f64> = recs.iter().map(|r| r.score).collect();
        let Some(d) = scores::describe(&xs) else {
            continue;
        };
        let g = games::lookup(game).ok();
        let (random, human) = (
            g.and_then(|g| g.random_score),
            g.and_then(|g| g.human_score),
        );
        let p = paper::score(game, strategy);
        if scores::hns(0.0, random, human).is_some() {
            episode_hns
                .entry(strategy.clone())
                .or_default()
                .extend(xs.iter().filter_map(|&x| scores::hns(x, random, human)));
        }
        rows.push(Row {
            game: game.clone(),
            strategy: strategy.clone(),
            scores: d,
            capped: recs.iter().filter(|r| r.capped).count(),
            fallback_steps: recs.iter().map(|r| r.fallback_steps).sum(),
            random_score: random,
            human_score: human,
            hns: scores::hns(d.mean, random, human),
            paper: p,
            paper_hns: p.and_then(|p| scores::hns(p.mean, random, human)),
        });
    }

    let mut strategies: Vec<String> = rows.iter().map(|r| r.strategy.clone()).collect();
    strategies.sort_by_key(|s| (strategy_rank(s), s.clone()));
    strategies.dedup();
    let paper39: Vec<&str> = paper::paper39().iter().map(|g| g.name).collect();

    let mut aggregates = Vec::new();
    for s in &strategies {
        let mine: Vec<&Row> = rows.iter().filter(|r| &r.strategy == s).collect();
        if mine.len() < 2 {
            continue;
        }
        let means: Vec<f64> = mine.iter().filter_map(|r| r.hns).collect();
        let paper_means: Vec<f64> = mine.iter().filter_map(|r| r.paper_hns).collect();
        let mut names: Vec<&str> = mine.iter().map(|r| r.game.as_str()).collect();
        names.sort_unstable();
        let mut p39 = paper39.clone();
        p39.sort_unstable();
        aggregates.push(Aggregate {
            strategy: s.clone(),
            games: means.len(),
            games_without_hns: mine
                .iter()
                .filter(|r| r.hns.is_none())
                .map(|r| r.game.clone())
                .collect(),
            iqm_hns_episodes: episode_hns.get(s).and_then(|v| scores::iqm(v)),
            iqm_hns_game_means: scores::iqm(&means),
            paper_iqm: (names == p39).then(|| paper::published_iqm(s)).flatten(),
            paper_iqm_of_means: (paper_means.len() >= 2)
                .then(|| scores::iqm(&paper_means))
                .flatten(),
        });
    }

    let mut vs_mgdt = Vec::new();
    let base: BTreeMap<&str, &Row> = rows
        .iter()
        .filter(|r| r.strategy == "mgdt")
        .map(|r| (r.game.as_str(), r))
        .collect();
    if !base.is_empty() {
        for s in strategies.iter().filter(|s| *s != "mgdt") {
            let mut classes: BTreeMap<String, Vec<String>> = BTreeMap::new();
            let mut changes = Vec::new();
            let mut paper_changes = Vec::new();
            for r in rows.iter().filter(|r| &r.strategy == s) {
                let Some(b) = base.get(r.game.as_str()) else {
                    continue;
                };
                let c = scores::classify(scores::relative_change(r.scores.mean, b.scores.mean));
                changes.push(c);
                let key = serde_json::to_value(c)
                    .ok()
                    .and_then(|v| v.as_str().map(String::from))
                    .unwrap_or_default();
                classes.entry(key).or_default().push(r.game.clone());
                if let (Some(p), Some(pb)) = (r.paper, b.paper) {
                    paper_changes.push(scores::classify(scores::relative_change(p.mean, pb.mean)));
                }
            }
            if changes.is_empty() {
                continue;
            }
            vs_mgdt.push(VsMgdt {
                strategy: s.clone(),
                counts: counts(&changes),
                games: classes,
                paper: (!paper_changes.is_empty()).then(|| counts(&paper_changes)),
            });
        }
    }

    Summary {
        format: SUMMARY_FORMAT.to_string(),
        warning: settings
            .random_weights()
            .then(|| RANDOM_WEIGHTS_WARNING.to_string()),
        conventions: conventions(),
        settings: settings.clone(),
        episodes: records.len(),
        rows,
        aggregates,
        vs_mgdt,
    }
}

fn num(x: f64) -> String {
    if x.fract() == 0.0 && x.abs() < 1e15 {
        format!("{x:.0}")
    } else {
        format!("{x:.2}")
    }
}

fn opt3(x: Option<f64>) -> String {
    x.map_or_else(|| "n/a".to_string(), |v| format!("{v:.3}"))
}

impl Summary {
    /// The summary as Markdown (`summary.md`, and what `mtro-run` prints).
    pub fn to_markdown(&self) -> String {
        let mut m = String::new();
        let s = &self.settings;
        let _ = writeln!(m, "# mtro-run summary\n");
        if let Some(w) = &self.warning {
            let _ = writeln!(m, "> **WARNING: {w}.**\n");
        }
        let weights = match s.weights.kind.as_str() {
            "random" => format!(
                "random {} model (seed {})",
                s.weights.random_size.as_deref().unwrap_or("?"),
                s.weights.random_seed.unwrap_or(0)
            ),
            _ => s.weights.file.clone().unwrap_or_default(),
        };
        let p = &s.strategy_params;
        let _ = writeln!(
            m,
            "{} episodes. Weights: {weights} ({}, d_model {}, {} layers). Seed {}, max steps {}, \
             sticky actions {}, JPEG {}, frame skip {}. kappa {}, l {}, return inverse \
             temperature {}, KL floor {}; action inverse temperature {}, top percentile {}.\n",
            self.episodes,
            s.precision,
            s.weights.config.d_model,
            s.weights.config.num_layers,
            s.seed,
            s.max_steps,
            if s.sticky_actions { "on" } else { "off" },
            if s.jpeg { "on" } else { "off" },
            s.frame_skip,
            p.kappa,
            p.barp_steps,
            p.return_inv_temp,
            p.kl_floor,
            s.action_inv_temp,
            s.top_percentile,
        );
        let _ = writeln!(m, "## Raw scores per game and strategy\n");
        let _ = writeln!(
            m,
            "| game | strategy | n | mean | std | median | min | max | capped | HNS | paper mean ± std | paper HNS |"
        );
        let _ = writeln!(m, "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|");
        for r in &self.rows {
            let d = &r.scores;
            let _ = writeln!(
                m,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                r.game,
                r.strategy,
                d.n,
                num(d.mean),
                format_args!("{:.2}", d.std),
                num(d.median),
                num(d.min),
                num(d.max),
                r.capped,
                opt3(r.hns),
                r.paper.map_or_else(
                    || "-".to_string(),
                    |p| format!("{} ± {}", num(p.mean), num(p.std))
                ),
                r.paper
                    .map_or_else(|| "-".to_string(), |_| opt3(r.paper_hns)),
            );
        }
        let _ = writeln!(
            m,
            "\nstd: population (ddof 0). HNS = (mean - random) / (human - random); n/a: no \
             published human score. Paper: the MTRO paper's mean ± std over 50 trials (- where \
             it has no number)."
        );
        let fallbacks: Vec<String> = self
            .rows
            .iter()
            .filter(|r| r.fallback_steps > 0)
            .map(|r| format!("{} / {}: {} steps", r.game, r.strategy, r.fallback_steps))
            .collect();
        if !fallbacks.is_empty() {
            let _ = writeln!(
                m,
                "\nFallback to mgdt (no finite target distribution): {}.",
                fallbacks.join("; ")
            );
        }
        if !self.aggregates.is_empty() {
            let _ = writeln!(m, "\n## IQM of human-normalized scores\n");
            let _ = writeln!(
                m,
                "| strategy | games | IQM HNS (episodes) | IQM HNS (game means) | paper IQM | IQM of paper means |"
            );
            let _ = writeln!(m, "|---|--:|--:|--:|--:|--:|");
            for a in &self.aggregates {
                let _ = writeln!(
                    m,
                    "| {} | {} | {} | {} | {} | {} |",
                    a.strategy,
                    a.games,
                    opt3(a.iqm_hns_episodes),
                    opt3(a.iqm_hns_game_means),
                    a.paper_iqm
                        .map_or_else(|| "-".into(), |v| format!("{v:.2}")),
                    a.paper_iqm_of_means
                        .map_or_else(|| "-".into(), |v| format!("{v:.3}")),
                );
            }
            let without: Vec<String> = self
                .aggregates
                .iter()
                .filter(|a| !a.games_without_hns.is_empty())
                .map(|a| format!("{}: {}", a.strategy, a.games_without_hns.join(", ")))
                .collect();
            let _ = writeln!(
                m,
                "\nIQM: 25% trimmed mean (scipy trim_mean, floor(n/4) dropped at each end). \
                 Paper IQM: published, shown only for exactly the paper's 39 games.{}",
                if without.is_empty() {
                    String::new()
                } else {
                    format!(" Left out (no human score): {}.", without.join("; "))
                }
            );
        }
        if !self.vs_mgdt.is_empty() {
            let _ = writeln!(
                m,
                "\n## Against mgdt: games improved / declined by more than 10%\n"
            );
            let _ = writeln!(
                m,
                "| strategy | games | improved | declined | within 10% | undefined | paper improved / declined |"
            );
            let _ = writeln!(m, "|---|--:|--:|--:|--:|--:|--:|");
            for v in &self.vs_mgdt {
                let c = &v.counts;
                let _ = writeln!(
                    m,
                    "| {} | {} | {} | {} | {} | {} | {} |",
                    v.strategy,
                    c.games,
                    c.improved,
                    c.declined,
                    c.unchanged,
                    c.undefined,
                    v.paper.as_ref().map_or_else(
                        || "-".into(),
                        |p| format!("{} / {} (of {})", p.improved, p.declined, p.games)
                    ),
                );
            }
            let _ = writeln!(
                m,
                "\nRelative change (s - s_mgdt) / |s_mgdt| of raw mean scores; undefined where \
                 mgdt's mean is 0."
            );
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::settings::WeightsId;

    fn settings() -> RunSettings {
        RunSettings {
            seed: 0,
            max_steps: 100,
            sticky_actions: false,
            jpeg: true,
            frame_skip: 4,
            precision: "f32".into(),
            weights: WeightsId {
                kind: "random".into(),
                file: None,
                bytes: None,
                random_size: Some("tiny".into()),
                random_seed: Some(0),
                config: mgdt::Config::tiny(),
            },
            strategy_params: mtro::StrategyParams::default(),
            action_inv_temp: 1.0,
            top_percentile: 50.0,
            stats: BTreeMap::new(),
        }
    }

    fn rec(game: &str, strategy: &str, episode: u64, score: f64) -> EpisodeRecord {
        EpisodeRecord {
            game: game.into(),
            strategy: strategy.into(),
            episode,
            seed: 1,
            score,
            steps: 10,
            frames: 40,
            lives_lost: 0,
            capped: episode == 0,
            fallback_steps: 0,
            wall_time_s: 0.1,
        }
    }

    #[test]
    fn hand_computed_summary() {
        // Breakout (random 1.7, human 30.5): mgdt 1.7, 30.5 -> mean 16.1, HNS 0.5;
        // mtro 30.5, 30.5 -> HNS 1.0.  Pong (-20.7, 14.6): mgdt -20.7 -> HNS 0;
        // mtro 14.6 -> HNS 1.  AirRaid has no human score.
        let recs = vec![
            rec("Pong", "mtro", 0, 14.6),
            rec("Breakout", "mgdt", 1, 30.5),
            rec("Breakout", "mgdt", 0, 1.7),
            rec("Breakout", "mtro", 0, 30.5),
            rec("Breakout", "mtro", 1, 30.5),
            rec("Pong", "mgdt", 0, -20.7),
            rec("AirRaid", "mgdt", 0, 100.0),
            rec("AirRaid", "mtro", 0, 0.0),
        ];
        let s = build(&recs, &settings());
        let order: Vec<(&str, &str)> = s
            .rows
            .iter()
            .map(|r| (r.game.as_str(), r.strategy.as_str()))
            .collect();
        assert_eq!(
            order,
            [
                ("AirRaid", "mgdt"),
                ("AirRaid", "mtro"),
                ("Breakout", "mgdt"),
                ("Breakout", "mtro"),
                ("Pong", "mgdt"),
                ("Pong", "mtro")
            ]
        );
        let bm = &s.rows[2];
        assert!((bm.scores.mean - 16.1).abs() < 1e-12);
        assert!((bm.scores.std - 14.4).abs() < 1e-12);
        assert!((bm.hns.unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(bm.capped, 1);
        assert_eq!(bm.paper.unwrap().mean, 246.32);
        assert!((bm.paper_hns.unwrap() - (246.32 - 1.7) / 28.8).abs() < 1e-12);
        assert_eq!(s.rows[0].hns, None);
        assert_eq!(s.rows[0].paper, None);
        assert!(s.rows[4].hns.unwrap().abs() < 1e-12);

        // IQM with n < 4 keeps everything: mgdt game means (0.5, 0) -> 0.25,
        // episodes (0, 1, 0) -> 1/3; mtro (1, 1) -> 1, episodes (1, 1, 1) -> 1
        let a: BTreeMap<&str, &Aggregate> = s
            .aggregates
            .iter()
            .map(|a| (a.strategy.as_str(), a))
            .collect();
        assert_eq!(a["mgdt"].games, 2);
        assert_eq!(a["mgdt"].games_without_hns, ["AirRaid"]);
        assert!((a["mgdt"].iqm_hns_game_means.unwrap() - 0.25).abs() < 1e-12);
        assert!((a["mgdt"].iqm_hns_episodes.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert!((a["mtro"].iqm_hns_episodes.unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(a["mgdt"].paper_iqm, None, "not the paper's 39 games");
        assert_eq!(
            a["mgdt"].paper_iqm_of_means, None,
            "only Breakout is in the paper"
        );

        // vs mgdt: AirRaid 100 -> 0 declined, Breakout 16.1 -> 30.5 improved,
        // Pong -20.7 -> 14.6 improved
        assert_eq!(s.vs_mgdt.len(), 1);
        let v = &s.vs_mgdt[0];
        assert_eq!(
            (v.counts.games, v.counts.improved, v.counts.declined),
            (3, 2, 1)
        );
        assert_eq!(v.games["improved"], ["Breakout", "Pong"]);
        assert_eq!(v.games["declined"], ["AirRaid"]);
        // the paper: Breakout 246.32 -> 327.30 (+32.9%)
        let p = v.paper.as_ref().unwrap();
        assert_eq!((p.games, p.improved), (1, 1));

        let md = s.to_markdown();
        assert!(md.contains("RANDOMLY INITIALISED"), "{md}");
        assert!(md.contains("| AirRaid | mgdt | 1 | 100 | 0.00 |"), "{md}");
        assert!(md.contains("n/a"));
        assert!(md.contains("246.32 ± 82.49"), "{md}");
        // the summary does not depend on record order
        let mut rev = recs.clone();
        rev.reverse();
        assert_eq!(build(&rev, &settings()), s);
    }

    #[test]
    fn paper_iqm_only_for_the_paper_games() {
        let mut recs = Vec::new();
        for g in paper::paper39() {
            let p = paper::score(g.name, "mgdt").unwrap();
            recs.push(rec(g.name, "mgdt", 0, p.mean));
        }
        let s = build(&recs, &settings());
        let a = &s.aggregates[0];
        assert_eq!(a.games, 39);
        assert_eq!(a.paper_iqm, Some(1.35));
        // scores equal to the published means reproduce the IQM of those means
        assert_eq!(a.iqm_hns_game_means, a.paper_iqm_of_means);
        // hand check of the trimmed mean on these 39 values: middle 21
        let mut h: Vec<f64> = s.rows.iter().map(|r| r.hns.unwrap()).collect();
        h.sort_by(f64::total_cmp);
        let want = h[9..30].iter().sum::<f64>() / 21.0;
        assert!((a.iqm_hns_game_means.unwrap() - want).abs() < 1e-12);
        assert!(s.vs_mgdt.is_empty());
    }
}
