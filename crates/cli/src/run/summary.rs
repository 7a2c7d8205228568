//! `summary.json` and `summary.md`: the MTRO paper's tables by its own
//! rules, with rliable's statistics.
//!
//! - per game and strategy: raw and human-normalized score (HNS) mean ± std
//!   and IQM over the episodes, next to the paper's published Table 1 value;
//! - per strategy over its games: rliable's IQM, median, mean and optimality
//!   gap of HNS with stratified bootstrap confidence intervals, and the
//!   probability of improvement over `mgdt`;
//! - the paper's Table 3: games whose per-game IQM (a flag picks the
//!   statistic) is more than 10% above / below `mgdt`'s, next to the
//!   published counts;
//! - BARP's alpha and KL per game (mean and range over the episodes).
//!
//! The summary is a pure function of the episode records (sorted by game,
//! strategy, episode first), the run settings and the [`ReportOptions`], so a
//! sharded run merged by `mtro-run report` gives exactly the summary of the
//! same run on one machine. The conventions are written into every summary
//! (see [`conventions`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;

use mtro::STRATEGY_NAMES;
use rollout::games;
use serde::{Deserialize, Serialize};

use super::episodes::EpisodeRecord;
use super::paper::{self, PaperScore};
use super::scores::{self, Bootstrap, Change, ChangeStatistic, Estimate, Metric};
use super::settings::RunSettings;

/// Format tag of `summary.json`.
pub const SUMMARY_FORMAT: &str = "mtro-run-summary/2";

/// What a random-weights run says wherever it reports scores.
pub const RANDOM_WEIGHTS_WARNING: &str = "these scores come from a RANDOMLY INITIALISED model \
     (--weights random) and mean nothing: use them only as a smoke test or a benchmark";

/// The strategy every comparison is against.
pub const BASELINE: &str = "mgdt";

/// The summary's flags (`mtro-run` and `mtro-run report`).
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct ReportFlags {
    /// Per-game statistic of the improved / declined table: iqm (the paper's Table 3 rule) or mean.
    #[arg(long, value_enum, default_value_t = ChangeStatistic::Iqm)]
    pub change_statistic: ChangeStatistic,
    /// Bootstrap replicates of every confidence interval (rliable's stratified bootstrap).
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u32).range(1..))]
    pub bootstrap_reps: u32,
    /// Seed of the bootstrap resampling.
    #[arg(long, default_value_t = 0)]
    pub bootstrap_seed: u64,
}

impl ReportFlags {
    /// The options of these flags.
    pub fn options(&self) -> ReportOptions {
        ReportOptions {
            change_statistic: self.change_statistic,
            bootstrap: Bootstrap {
                replicates: self.bootstrap_reps as usize,
                seed: self.bootstrap_seed,
                ..Bootstrap::default()
            },
        }
    }
}

/// How the summary's statistics are computed (written into the summary).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReportOptions {
    /// The statistic of the improved / declined table.
    pub change_statistic: ChangeStatistic,
    /// The bootstrap of every interval.
    pub bootstrap: Bootstrap,
}

impl Default for ReportOptions {
    fn default() -> ReportOptions {
        ReportOptions {
            change_statistic: ChangeStatistic::Iqm,
            bootstrap: Bootstrap::default(),
        }
    }
}

/// Mean, population std and IQM of the per-episode HNS of one game.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HnsStats {
    /// Mean HNS (= the HNS of the mean score).
    pub mean: f64,
    /// Population std of the per-episode HNS.
    pub std: f64,
    /// IQM of the per-episode HNS.
    pub iqm: f64,
}

/// The paper's published Table 1 value of a game and strategy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Published {
    /// Published mean and std of the raw score over 50 trials.
    #[serde(flatten)]
    pub raw: PaperScore,
    /// HNS of the published mean.
    pub hns_mean: Option<f64>,
    /// The published std in HNS units: `std / (human - random)`.
    pub hns_std: Option<f64>,
}

/// Mean, smallest and largest of a value over episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    /// Mean over the episodes.
    pub mean: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
}

impl Spread {
    fn of(x: &[f64]) -> Option<Spread> {
        scores::describe(x).map(|d| Spread {
            mean: d.mean,
            min: d.min,
            max: d.max,
        })
    }
}

/// BARP's weight of one game and strategy over its episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BarpStats {
    /// Episodes in which alpha was set (longer than l steps).
    pub episodes: usize,
    /// alpha = 1 + KL.
    pub alpha: Spread,
    /// KL(mean P_model over steps 1..l || N / N_total), nats.
    pub kl: Spread,
}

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
    /// IQM of the raw scores.
    pub iqm: f64,
    /// Episodes ended by the step cap.
    pub capped: usize,
    /// Steps where the strategy fell back to mgdt, summed over the episodes.
    pub fallback_steps: u64,
    /// The random-policy score of the Atari table.
    pub random_score: Option<f64>,
    /// The human score of the Atari table (`null`: none published).
    pub human_score: Option<f64>,
    /// HNS statistics (`null`: n/a, no human score).
    pub hns: Option<HnsStats>,
    /// The paper's published value (`null`: the paper has none).
    pub published: Option<Published>,
    /// BARP's alpha and KL (`null`: no episode set alpha).
    pub barp: Option<BarpStats>,
}

/// One strategy over its games with a human score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    /// Strategy.
    pub strategy: String,
    /// Games with an HNS.
    pub games: usize,
    /// Episodes of those games.
    pub episodes: usize,
    /// Games left out (no human score).
    pub games_without_hns: Vec<String>,
    /// rliable's IQM: over the HNS of every episode of those games.
    pub iqm: Estimate,
    /// Median of the games' mean HNS.
    pub median: Estimate,
    /// Mean of the games' mean HNS.
    pub mean: Estimate,
    /// Optimality gap (threshold 1) over every episode; lower is better.
    pub optimality_gap: Estimate,
    /// IQM over the games' mean HNS (no interval; not rliable's IQM).
    pub iqm_hns_game_means: Option<f64>,
    /// The paper's published IQM (only when the games are exactly its 39).
    pub published_iqm: Option<f64>,
}

impl Aggregate {
    /// The estimate of `metric`.
    pub fn get(&self, metric: Metric) -> Estimate {
        match metric {
            Metric::Iqm => self.iqm,
            Metric::Median => self.median,
            Metric::Mean => self.mean,
            Metric::OptimalityGap => self.optimality_gap,
        }
    }
}

/// Probability of improvement of a strategy over `mgdt`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Improvement {
    /// Strategy X.
    pub strategy: String,
    /// Strategy Y ([`BASELINE`]).
    pub over: String,
    /// Games both played, with a human score.
    pub games: usize,
    /// P(X > Y) with its interval.
    #[serde(flatten)]
    pub estimate: Estimate,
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
    /// mgdt's statistic is 0.
    pub undefined: usize,
}

/// One strategy against mgdt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VsMgdt {
    /// Strategy.
    pub strategy: String,
    /// The per-game statistic compared.
    pub statistic: ChangeStatistic,
    /// The measured counts.
    pub counts: ChangeCounts,
    /// Games per class (`improved`, `declined`, `unchanged`, `undefined`).
    pub games: BTreeMap<String, Vec<String>>,
    /// The paper's published Table 3 counts (over its 39 games).
    pub published: Option<paper::Table3>,
}

/// The whole summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// [`SUMMARY_FORMAT`].
    pub format: String,
    /// [`RANDOM_WEIGHTS_WARNING`] for random weights.
    pub warning: Option<String>,
    /// How every number is defined.
    pub conventions: BTreeMap<String, String>,
    /// The statistics' options (bootstrap, Table 3 statistic).
    pub options: ReportOptions,
    /// The run's settings.
    pub settings: RunSettings,
    /// Episodes summarised.
    pub episodes: usize,
    /// Per game x strategy, games in table order, strategies in registry order.
    pub rows: Vec<Row>,
    /// Per strategy over its games with a human score.
    pub aggregates: Vec<Aggregate>,
    /// Probability of improvement over mgdt (when mgdt and another strategy share games).
    pub probability_of_improvement: Vec<Improvement>,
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

/// The conventions written into every summary.
pub fn conventions() -> BTreeMap<String, String> {
    [
        (
            "std",
            "population standard deviation (ddof = 0), over episodes",
        ),
        (
            "hns",
            "(score - random) / (human - random) per episode, random and human from the Atari \
             table; mean, std and IQM over the episodes; null = n/a (no human score)",
        ),
        (
            "iqm",
            "scipy.stats.trim_mean(x, 0.25): sort, drop floor(n/4) values at each end, average \
             the rest",
        ),
        (
            "aggregates",
            "rliable's metrics on the HNS of a strategy's games with a human score, episodes as \
             runs: iqm = trim_mean over every episode of every game; median and mean = of the \
             games' mean HNS; optimality_gap = 1 - mean(min(HNS, 1)) over every episode",
        ),
        (
            "intervals",
            "stratified percentile bootstrap (rliable get_interval_estimates, method \
             'percentile'): each replicate resamples, within each game, as many episodes as it \
             has, with replacement; interval = NumPy percentiles 2.5 and 97.5 of the replicates; \
             seeded ChaCha8, one stream per strategy and statistic",
        ),
        (
            "probability_of_improvement",
            "per game, Mann-Whitney U of X against mgdt / (n_x n_y) (ties count 1/2), averaged \
             over the games both played with a human score; interval: X and mgdt resampled \
             independently within each game",
        ),
        (
            "relative_change",
            "(s - s_mgdt) / |s_mgdt| with s the per-game statistic (options.change_statistic: \
             iqm = the paper's Table 3 rule, or mean) of raw scores; > +10% improved, < -10% \
             declined, s_mgdt = 0 undefined",
        ),
        (
            "published",
            "the MTRO paper's numbers as published: Table 1 mean ± std over 50 trials (hns_std \
             = std / (human - random)), its IQM over its 39 games, its Table 3 counts; never \
             recomputed",
        ),
        (
            "barp",
            "alpha and kl as the strategy set them after step l of each episode (mean, min, max \
             over the episodes that reached step l + 1)",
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

/// Per-episode HNS of one game.
#[derive(Debug, Clone, PartialEq)]
pub struct GameHns {
    /// Game.
    pub game: String,
    /// HNS per episode, in episode order.
    pub hns: Vec<f64>,
}

/// Per strategy (registry order), the per-episode HNS of each of its games
/// with a human score (games in table order): the score arrays of the
/// aggregates, the probability of improvement and the performance profiles.
pub fn hns_by_strategy(records: &[EpisodeRecord]) -> Vec<(String, Vec<GameHns>)> {
    let mut out: Vec<(String, Vec<GameHns>)> = Vec::new();
    for ((game, strategy), recs) in groups(records) {
        let g = games::lookup(&game).ok();
        let (random, human) = (
            g.and_then(|g| g.random_score),
            g.and_then(|g| g.human_score),
        );
        let hns: Option<Vec<f64>> = recs
            .iter()
            .map(|r| scores::hns(r.score, random, human))
            .collect();
        let Some(hns) = hns.filter(|h| h.iter().all(|v| v.is_finite())) else {
            continue;
        };
        match out.iter_mut().find(|(s, _)| *s == strategy) {
            Some((_, v)) => v.push(GameHns { game, hns }),
            None => out.push((strategy, vec![GameHns { game, hns }])),
        }
    }
    out.sort_by_key(|(s, _)| (strategy_rank(s), s.clone()));
    out
}

/// The records grouped by (game, strategy), sorted by game (table order),
/// strategy (registry order) and episode.
fn groups(records: &[EpisodeRecord]) -> Vec<((String, String), Vec<&EpisodeRecord>)> {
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
    let mut groups: Vec<((String, String), Vec<&EpisodeRecord>)> = Vec::new();
    for r in sorted {
        match groups.last_mut() {
            Some((k, v)) if k.0 == r.game && k.1 == r.strategy => v.push(r),
            _ => groups.push(((r.game.clone(), r.strategy.clone()), vec![r])),
        }
    }
    groups
}

fn slices(g: &[GameHns]) -> Vec<&[f64]> {
    g.iter().map(|t| t.hns.as_slice()).collect()
}

/// Builds the summary of `records` (any order: they are sorted here).
pub fn build(
    records: &[EpisodeRecord],
    settings: &RunSettings,
    options: &ReportOptions,
) -> Summary {
    let mut rows = Vec::new();
    for ((game, strategy), recs) in groups(records) {
        let xs: Vec<f64> = recs.iter().map(|r| r.score).collect();
        let (Some(d), Some(iqm)) = (scores::describe(&xs), scores::iqm(&xs)) else {
            continue;
        };
        let g = games::lookup(&game).ok();
        let (random, human) = (
            g.and_then(|g| g.random_score),
            g.and_then(|g| g.human_score),
        );
        let h: Option<Vec<f64>> = xs.iter().map(|&x| scores::hns(x, random, human)).collect();
        let hns = h.and_then(|h| {
            Some(HnsStats {
                mean: scores::describe(&h)?.mean,
                std: scores::describe(&h)?.std,
                iqm: scores::iqm(&h)?,
            })
        });
        let scale = match (random, human) {
            (Some(r), Some(h)) if h != r => Some((h - r).abs()),
            _ => None,
        };
        let published = paper::score(&game, &strategy).map(|p| Published {
            raw: p,
            hns_mean: scores::hns(p.mean, random, human),
            hns_std: scale.map(|s| p.std / s),
        });
        let alphas: Vec<f64> = recs.iter().filter_map(|r| r.alpha).collect();
        let kls: Vec<f64> = recs.iter().filter_map(|r| r.kl).collect();
        let barp = match (Spread::of(&alphas), Spread::of(&kls)) {
            (Some(alpha), Some(kl)) => Some(BarpStats {
                episodes: alphas.len(),
                alpha,
                kl,
            }),
            _ => None,
        };
        rows.push(Row {
            game,
            strategy,
            scores: d,
            iqm,
            capped: recs.iter().filter(|r| r.capped).count(),
            fallback_steps: recs.iter().map(|r| r.fallback_steps).sum(),
            random_score: random,
            human_score: human,
            hns,
            published,
            barp,
        });
    }

    let mut strategies: Vec<String> = rows.iter().map(|r| r.strategy.clone()).collect();
    strategies.sort_by_key(|s| (strategy_rank(s), s.clone()));
    strategies.dedup();
    let mut paper39: Vec<&str> = paper::paper39().iter().map(|g| g.name).collect();
    paper39.sort_unstable();
    let boot = &options.bootstrap;

    let hns = hns_by_strategy(records);
    let mut aggregates = Vec::new();
    for (s, tasks) in &hns {
        let t = slices(tasks);
        let est = boot.metrics(&t, scores::stream(&format!("aggregates/{s}")));
        let get = |m: Metric| {
            est.iter()
                .find(|(k, _)| *k == m)
                .map(|(_, e)| *e)
                .unwrap_or(Estimate {
                    point: f64::NAN,
                    low: f64::NAN,
                    high: f64::NAN,
                })
        };
        let means: Vec<f64> = rows
            .iter()
            .filter(|r| &r.strategy == s)
            .filter_map(|r| r.hns.map(|h| h.mean))
            .collect();
        let mut names: Vec<&str> = tasks.iter().map(|t| t.game.as_str()).collect();
        names.sort_unstable();
        aggregates.push(Aggregate {
            strategy: s.clone(),
            games: tasks.len(),
            episodes: t.iter().map(|x| x.len()).sum(),
            games_without_hns: rows
                .iter()
                .filter(|r| &r.strategy == s && r.hns.is_none())
                .map(|r| r.game.clone())
                .collect(),
            iqm: get(Metric::Iqm),
            median: get(Metric::Median),
            mean: get(Metric::Mean),
            optimality_gap: get(Metric::OptimalityGap),
            iqm_hns_game_means: scores::iqm(&means),
            published_iqm: (names == paper39)
                .then(|| paper::published_iqm(s))
                .flatten(),
        });
    }

    let mut probability_of_improvement = Vec::new();
    if let Some((_, base)) = hns.iter().find(|(s, _)| s == BASELINE) {
        for (s, tasks) in hns.iter().filter(|(s, _)| s != BASELINE) {
            let (mut xs, mut ys) = (Vec::new(), Vec::new());
            for t in tasks {
                if let Some(b) = base.iter().find(|b| b.game == t.game) {
                    xs.push(t.hns.as_slice());
                    ys.push(b.hns.as_slice());
                }
            }
            if xs.is_empty() {
                continue;
            }
            probability_of_improvement.push(Improvement {
                strategy: s.clone(),
                over: BASELINE.into(),
                games: xs.len(),
                estimate: boot.probability_of_improvement(
                    &xs,
                    &ys,
                    scores::stream(&format!("poi/{s}")),
                ),
            });
        }
    }

    let stat_of = |r: &Row| match options.change_statistic {
        ChangeStatistic::Iqm => r.iqm,
        ChangeStatistic::Mean => r.scores.mean,
    };
    let mut vs_mgdt = Vec::new();
    let base: BTreeMap<&str, &Row> = rows
        .iter()
        .filter(|r| r.strategy == BASELINE)
        .map(|r| (r.game.as_str(), r))
        .collect();
    for s in strategies.iter().filter(|s| *s != BASELINE) {
        let mut classes: BTreeMap<String, Vec<String>> = BTreeMap::new();
        let mut changes = Vec::new();
        for r in rows.iter().filter(|r| &r.strategy == s) {
            let Some(b) = base.get(r.game.as_str()) else {
                continue;
            };
            let c = scores::classify(scores::relative_change(stat_of(r), stat_of(b)));
            changes.push(c);
            classes
                .entry(c.name().into())
                .or_default()
                .push(r.game.clone());
        }
        if changes.is_empty() {
            continue;
        }
        vs_mgdt.push(VsMgdt {
            strategy: s.clone(),
            statistic: options.change_statistic,
            counts: counts(&changes),
            games: classes,
            published: paper::table3(s),
        });
    }

    Summary {
        format: SUMMARY_FORMAT.to_string(),
        warning: settings
            .random_weights()
            .then(|| RANDOM_WEIGHTS_WARNING.to_string()),
        conventions: conventions(),
        options: *options,
        settings: settings.clone(),
        episodes: records.len(),
        rows,
        aggregates,
        probability_of_improvement,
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

fn est3(e: &Estimate) -> String {
    format!("{:.3} [{:.3}, {:.3}]", e.point, e.low, e.high)
}

/// Marks the best cells of a row in bold; `values[i]` is cell `i`'s value
/// (`None`: no cell), ties all marked, nothing marked with fewer than two
/// values or all equal.
fn mark_best(cells: &[String], values: &[Option<f64>], higher_is_better: bool) -> Vec<String> {
    let finite: Vec<f64> = values
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    let best = if higher_is_better {
        finite.iter().copied().fold(f64::NEG_INFINITY, f64::max)
    } else {
        finite.iter().copied().fold(f64::INFINITY, f64::min)
    };
    // nothing to rank with fewer than two values or all of them equal
    let spread = finite.len() >= 2 && finite.iter().any(|v| *v != best);
    cells
        .iter()
        .zip(values)
        .map(|(c, v)| match v {
            Some(v) if spread && *v == best => format!("**{c}**"),
            _ => c.clone(),
        })
        .collect()
}

impl Summary {
    fn games(&self) -> Vec<&str> {
        let mut g: Vec<&str> = self.rows.iter().map(|r| r.game.as_str()).collect();
        g.dedup();
        g
    }

    fn strategies(&self) -> Vec<&str> {
        let mut s: Vec<&str> = self.rows.iter().map(|r| r.strategy.as_str()).collect();
        s.sort_by_key(|s| (strategy_rank(s), s.to_string()));
        s.dedup();
        s
    }

    fn row(&self, game: &str, strategy: &str) -> Option<&Row> {
        self.rows
            .iter()
            .find(|r| r.game == game && r.strategy == strategy)
    }

    /// A games x strategies table; `cell` gives a row's text and the value
    /// that ranks it (the best per game in bold).
    fn grid<F>(&self, m: &mut String, title: &str, note: &str, cell: F)
    where
        F: Fn(&Row) -> Option<(String, f64)>,
    {
        let strategies = self.strategies();
        let _ = writeln!(m, "\n## {title}\n");
        let _ = writeln!(m, "| game | {} |", strategies.join(" | "));
        let _ = writeln!(m, "|---|{}", "--:|".repeat(strategies.len()));
        let mut any = false;
        for g in self.games() {
            let cells: Vec<Option<(String, f64)>> = strategies
                .iter()
                .map(|s| self.row(g, s).and_then(&cell))
                .collect();
            if cells.iter().all(Option::is_none) {
                continue;
            }
            any = true;
            let text: Vec<String> = cells
                .iter()
                .map(|c| c.as_ref().map_or_else(|| "-".into(), |c| c.0.clone()))
                .collect();
            let values: Vec<Option<f64>> = cells.iter().map(|c| c.as_ref().map(|c| c.1)).collect();
            let _ = writeln!(
                m,
                "| {g} | {} |",
                mark_best(&text, &values, true).join(" | ")
            );
        }
        if !any {
            let _ = writeln!(m, "| (none) |{}", " - |".repeat(strategies.len()));
        }
        if !note.is_empty() {
            let _ = writeln!(m, "\n{note}");
        }
    }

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
        let b = &self.options.bootstrap;
        let _ = writeln!(
            m,
            "{} episodes. Weights: {weights} ({}, d_model {}, {} layers). Seed {}, max steps {}, \
             sticky actions {}, JPEG {}, frame skip {}. kappa {}, l {}, return inverse \
             temperature {}, KL floor {}; action inverse temperature {}, top percentile {}. \
             Intervals: {:.0}% stratified percentile bootstrap, {} replicates, seed {}.",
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
            100.0 * b.confidence,
            b.replicates,
            b.seed,
        );
        let bold = "The best per game in bold.";
        self.grid(
            &mut m,
            "Raw score, mean ± std over episodes",
            &format!("{bold} std: population (ddof 0)."),
            |r| {
                Some((
                    format!("{} ± {}", num(r.scores.mean), num(r.scores.std)),
                    r.scores.mean,
                ))
            },
        );
        self.grid(
            &mut m,
            "Published raw score (MTRO paper, Table 1), mean ± std over 50 trials",
            "As published; - where the paper has no number (its 39 games, five strategies).",
            |r| {
                r.published.map(|p| {
                    (
                        format!("{} ± {}", num(p.raw.mean), num(p.raw.std)),
                        p.raw.mean,
                    )
                })
            },
        );
        self.grid(&mut m, "Raw score, IQM over episodes", bold, |r| {
            Some((num(r.iqm), r.iqm))
        });
        self.grid(
            &mut m,
            "Human-normalized score, mean ± std over episodes",
            &format!(
                "{bold} HNS = (score - random) / (human - random); - : no published human score."
            ),
            |r| {
                r.hns
                    .map(|h| (format!("{:.3} ± {:.3}", h.mean, h.std), h.mean))
            },
        );
        self.grid(
            &mut m,
            "Published human-normalized score (from Table 1)",
            "HNS of the published mean ± the published std / (human - random).",
            |r| {
                let p = r.published?;
                Some((
                    format!("{:.3} ± {:.3}", p.hns_mean?, p.hns_std?),
                    p.hns_mean?,
                ))
            },
        );
        self.grid(
            &mut m,
            "Human-normalized score, IQM over episodes",
            bold,
            |r| r.hns.map(|h| (format!("{:.3}", h.iqm), h.iqm)),
        );

        if !self.aggregates.is_empty() {
            let _ = writeln!(m, "\n## Aggregate human-normalized scores (rliable)\n");
            let _ = writeln!(
                m,
                "| strategy | games | episodes | IQM | median | mean | optimality gap | P(improvement over mgdt) | published IQM |"
            );
            let _ = writeln!(m, "|---|--:|--:|--:|--:|--:|--:|--:|--:|");
            let metrics = [
                Metric::Iqm,
                Metric::Median,
                Metric::Mean,
                Metric::OptimalityGap,
            ];
            let cols: Vec<Vec<String>> = metrics
                .iter()
                .map(|&k| {
                    let text: Vec<String> =
                        self.aggregates.iter().map(|a| est3(&a.get(k))).collect();
                    let v: Vec<Option<f64>> = self
                        .aggregates
                        .iter()
                        .map(|a| Some(a.get(k).point))
                        .collect();
                    mark_best(&text, &v, k.higher_is_better())
                })
                .collect();
            for (i, a) in self.aggregates.iter().enumerate() {
                let poi = self
                    .probability_of_improvement
                    .iter()
                    .find(|p| p.strategy == a.strategy)
                    .map_or_else(|| "-".into(), |p| est3(&p.estimate));
                let _ = writeln!(
                    m,
                    "| {} | {} | {} | {} | {} | {} | {} | {poi} | {} |",
                    a.strategy,
                    a.games,
                    a.episodes,
                    cols[0][i],
                    cols[1][i],
                    cols[2][i],
                    cols[3][i],
                    a.published_iqm
                        .map_or_else(|| "-".into(), |v| format!("{v:.2}")),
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
                "\nPoint estimate [95% interval]; the best per column in bold (optimality gap: \
                 lowest). IQM: 25% trimmed mean of every episode's HNS; median and mean: of the \
                 games' mean HNS; optimality gap: 1 - mean(min(HNS, 1)). Published IQM: the \
                 paper's, shown only for exactly its 39 games.{}",
                if without.is_empty() {
                    String::new()
                } else {
                    format!(" Left out (no human score): {}.", without.join("; "))
                }
            );
        }

        if !self.vs_mgdt.is_empty() {
            let stat = self.options.change_statistic;
            let _ = writeln!(
                m,
                "\n## Against mgdt: games whose per-game {} is more than 10% higher / lower (Table 3)\n",
                match stat {
                    ChangeStatistic::Iqm => "IQM",
                    ChangeStatistic::Mean => "mean",
                }
            );
            let _ = writeln!(
                m,
                "| strategy | games | improved | declined | within 10% | undefined | published improved | published declined |"
            );
            let _ = writeln!(m, "|---|--:|--:|--:|--:|--:|--:|--:|");
            for v in &self.vs_mgdt {
                let c = &v.counts;
                let (pi, pd) = v.published.as_ref().map_or_else(
                    || ("-".to_string(), "-".to_string()),
                    |p| (p.improved.to_string(), p.declined.to_string()),
                );
                let _ = writeln!(
                    m,
                    "| {} | {} | {} | {} | {} | {} | {pi} | {pd} |",
                    v.strategy, c.games, c.improved, c.declined, c.unchanged, c.undefined,
                );
            }
            let _ = writeln!(
                m,
                "\nRelative change (s - s_mgdt) / |s_mgdt| of the per-game {} of raw scores \
                 (--change-statistic); undefined where mgdt's is 0. Published: the paper's \
                 Table 3 counts over its 39 games, as published.",
                stat.name()
            );
        }

        if self.rows.iter().any(|r| r.barp.is_some()) {
            let spread = |x: &Spread| format!("{:.3} [{:.3}, {:.3}]", x.mean, x.min, x.max);
            self.grid(
                &mut m,
                "BARP's alpha per game, mean [min, max] over episodes",
                "alpha = 1 + KL, set after step l; - : no episode reached step l + 1 (or no BARP).",
                |r| r.barp.map(|b| (spread(&b.alpha), f64::NAN)),
            );
            self.grid(
                &mut m,
                "BARP's KL(mean P_model over steps 1..l || N / N_total) per game, nats",
                "",
                |r| r.barp.map(|b| (spread(&b.kl), f64::NAN)),
            );
        }

        let _ = writeln!(m, "\n## Details per game and strategy\n");
        let _ = writeln!(
            m,
            "| game | strategy | n | median | min | max | capped | fallback steps |"
        );
        let _ = writeln!(m, "|---|---|--:|--:|--:|--:|--:|--:|");
        for r in &self.rows {
            let d = &r.scores;
            let _ = writeln!(
                m,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                r.game,
                r.strategy,
                d.n,
                num(d.median),
                num(d.min),
                num(d.max),
                r.capped,
                r.fallback_steps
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
                header_sha256: None,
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
            alpha: None,
            kl: None,
        }
    }

    fn opts() -> ReportOptions {
        ReportOptions {
            bootstrap: Bootstrap {
                replicates: 200,
                ..Bootstrap::default()
            },
            ..ReportOptions::default()
        }
    }

    #[test]
    fn hand_computed_summary() {
        // Breakout (random 1.7, human 30.5): mgdt 1.7, 30.5 -> mean 16.1, HNS 0, 1;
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
        let s = build(&recs, &settings(), &opts());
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
        let h = bm.hns.unwrap();
        assert!((h.mean - 0.5).abs() < 1e-12 && (h.std - 0.5).abs() < 1e-12);
        assert!((h.iqm - 0.5).abs() < 1e-12);
        assert_eq!(bm.capped, 1);
        let p = bm.published.unwrap();
        assert_eq!(p.raw.mean, 246.32);
        assert!((p.hns_mean.unwrap() - (246.32 - 1.7) / 28.8).abs() < 1e-12);
        assert!((p.hns_std.unwrap() - p.raw.std / 28.8).abs() < 1e-12);
        assert_eq!(s.rows[0].hns, None);
        assert_eq!(s.rows[0].published, None);
        assert!(s.rows[4].hns.unwrap().mean.abs() < 1e-12);

        // aggregates over Breakout and Pong (AirRaid left out):
        // mgdt episodes HNS (0, 1 | 0): IQM (n = 3, nothing trimmed) 1/3,
        // game means (0.5, 0): median 0.25, mean 0.25; optimality gap 1 - 1/3
        let a: BTreeMap<&str, &Aggregate> = s
            .aggregates
            .iter()
            .map(|a| (a.strategy.as_str(), a))
            .collect();
        let m = a["mgdt"];
        assert_eq!((m.games, m.episodes), (2, 3));
        assert_eq!(m.games_without_hns, ["AirRaid"]);
        assert!((m.iqm.point - 1.0 / 3.0).abs() < 1e-12);
        assert!((m.median.point - 0.25).abs() < 1e-12);
        assert!((m.mean.point - 0.25).abs() < 1e-12);
        assert!((m.optimality_gap.point - 2.0 / 3.0).abs() < 1e-12);
        for e in [m.iqm, m.median, m.mean, m.optimality_gap] {
            assert!(e.low <= e.point && e.point <= e.high, "{e:?}");
        }
        // mtro: every HNS 1 -> no spread at all
        let t = a["mtro"];
        assert!((t.iqm.point - 1.0).abs() < 1e-12 && t.optimality_gap.point.abs() < 1e-12);
        assert!((t.iqm.high - t.iqm.low).abs() < 1e-12);
        assert_eq!(a["mgdt"].published_iqm, None);

        // P(mtro > mgdt): Breakout 1 vs (0, 1): pairs (1 > 0) + (1 = 1) / 2 -> 3/4;
        // Pong 1 > 0 -> 1; mean 7/8
        let poi = &s.probability_of_improvement[0];
        assert_eq!(
            (poi.strategy.as_str(), poi.over.as_str(), poi.games),
            ("mtro", "mgdt", 2)
        );
        assert!((poi.estimate.point - 0.875).abs() < 1e-12);

        let v = &s.vs_mgdt[0];
        assert_eq!(v.published.unwrap(), paper::table3("mtro").unwrap());
        let md = s.to_markdown();
        assert!(md.contains("| game | mgdt | mtro |"), "{md}");
        // Breakout's best mean is mtro's 30.5, in bold
        assert!(
            md.contains("| Breakout | 16.10 ± 14.40 | **30.50 ± 0** |"),
            "{md}"
        );
        assert!(md.contains("published improved"), "{md}");

        // the summary does not depend on record order
        let mut rev = recs.clone();
        rev.reverse();
        assert_eq!(build(&rev, &settings(), &opts()), s);
    }

    /// The paper's Table 3 rule compares per-game IQMs: on these games the
    /// mean rule and the IQM rule disagree in both directions.
    #[test]
    fn table3_rule_iqm_not_mean() {
        let mut recs = Vec::new();
        for (i, x) in [10.0, 10.0, 10.0, 10.0].into_iter().enumerate() {
            recs.push(rec("Breakout", "mgdt", i as u64, x));
            recs.push(rec("Pong", "mgdt", i as u64, x));
        }
        // Breakout: one outlier lifts the mean by 202.5% but the IQM
        // (middle two of four: 10, 11) only by 5%
        for (i, x) in [0.0, 10.0, 11.0, 100.0].into_iter().enumerate() {
            recs.push(rec("Breakout", "mtro", i as u64, x));
        }
        // Pong: one disaster drops the mean to -3.5 (-135%) but the IQM is 12 (+20%)
        for (i, x) in [-50.0, 12.0, 12.0, 12.0].into_iter().enumerate() {
            recs.push(rec("Pong", "mtro", i as u64, x));
        }
        let by = |stat| {
            let o = ReportOptions {
                change_statistic: stat,
                ..opts()
            };
            build(&recs, &settings(), &o).vs_mgdt[0].clone()
        };
        let iqm = by(ChangeStatistic::Iqm);
        assert_eq!(iqm.statistic, ChangeStatistic::Iqm);
        assert_eq!(
            (
                iqm.counts.improved,
                iqm.counts.declined,
                iqm.counts.unchanged
            ),
            (1, 0, 1)
        );
        assert_eq!(iqm.games["improved"], ["Pong"]);
        assert_eq!(iqm.games["unchanged"], ["Breakout"]);
        let mean = by(ChangeStatistic::Mean);
        assert_eq!(
            (
                mean.counts.improved,
                mean.counts.declined,
                mean.counts.unchanged
            ),
            (1, 1, 0)
        );
        assert_eq!(mean.games["improved"], ["Breakout"]);
        assert_eq!(mean.games["declined"], ["Pong"]);
        // the published counts sit beside either, unchanged
        assert_eq!(iqm.published, mean.published);
        assert_eq!(
            iqm.published.map(|p| (p.improved, p.declined)),
            Some((14, 4))
        );
        let md = build(&recs, &settings(), &opts()).to_markdown();
        assert!(md.contains("per-game IQM is more than 10%"), "{md}");
        assert!(md.contains("| mtro | 2 | 1 | 0 | 1 | 0 | 14 | 4 |"), "{md}");
    }

    #[test]
    fn barp_alpha_and_kl_per_game() {
        let mut recs = Vec::new();
        for (i, (a, k)) in [(Some(1.5), Some(0.5)), (Some(2.0), Some(1.0)), (None, None)]
            .into_iter()
            .enumerate()
        {
            let mut r = rec("Breakout", "mtro", i as u64, 1.0);
            r.alpha = a;
            r.kl = k;
            recs.push(r);
        }
        recs.push(rec("Breakout", "mgdt", 0, 1.0));
        let s = build(&recs, &settings(), &opts());
        let b = s
            .rows
            .iter()
            .find(|r| r.strategy == "mtro")
            .unwrap()
            .barp
            .unwrap();
        assert_eq!(b.episodes, 2);
        assert_eq!((b.alpha.mean, b.alpha.min, b.alpha.max), (1.75, 1.5, 2.0));
        assert_eq!((b.kl.mean, b.kl.min, b.kl.max), (0.75, 0.5, 1.0));
        assert!(s
            .rows
            .iter()
            .find(|r| r.strategy == "mgdt")
            .unwrap()
            .barp
            .is_none());
        let md = s.to_markdown();
        assert!(
            md.contains("| Breakout | - | 1.750 [1.500, 2.000] |"),
            "{md}"
        );
    }

    #[test]
    fn bootstrap_is_seeded() {
        let recs: Vec<EpisodeRecord> = (0..12)
            .map(|i| {
                rec(
                    if i % 2 == 0 { "Pong" } else { "Breakout" },
                    "mgdt",
                    i,
                    i as f64,
                )
            })
            .collect();
        let a = build(&recs, &settings(), &opts());
        assert_eq!(a, build(&recs, &settings(), &opts()));
        let mut o = opts();
        o.bootstrap.seed = 1;
        let b = build(&recs, &settings(), &o);
        assert_eq!(a.aggregates[0].iqm.point, b.aggregates[0].iqm.point);
        assert_ne!(a.aggregates[0].iqm.low, b.aggregates[0].iqm.low);
    }

    #[test]
    fn published_iqm_only_for_the_paper_games() {
        let mut recs = Vec::new();
        for g in paper::paper39() {
            let p = paper::score(g.name, "mgdt").unwrap();
            recs.push(rec(g.name, "mgdt", 0, p.mean));
        }
        let s = build(&recs, &settings(), &opts());
        let a = &s.aggregates[0];
        assert_eq!(a.games, 39);
        assert_eq!(a.published_iqm, Some(1.35));
        // one episode per game: rliable's IQM equals the IQM of the game means
        assert_eq!(Some(a.iqm.point), a.iqm_hns_game_means);
        // hand check of the trimmed mean on these 39 values: middle 21
        let mut h: Vec<f64> = s.rows.iter().map(|r| r.hns.unwrap().mean).collect();
        h.sort_by(f64::total_cmp);
        let want = h[9..30].iter().sum::<f64>() / 21.0;
        assert!((a.iqm.point - want).abs() < 1e-12);
        assert!(s.vs_mgdt.is_empty() && s.probability_of_improvement.is_empty());
        let mut fewer = recs.clone();
        fewer.pop();
        assert_eq!(
            build(&fewer, &settings(), &opts()).aggregates[0].published_iqm,
            None
        );
    }
}
