//! `--plot`: charts in `DIR/plots/` drawn with [`crate::plot`], each as PNG
//! with an SVG and a CSV of its numbers beside it:
//!
//! - `scores.png`: raw score per episode, one panel per game, one line per
//!   strategy;
//! - `hns.png`: mean HNS per game, one panel per strategy (games without a
//!   human score have no bar);
//! - `interval-estimates.png`: rliable's interval estimates of the
//!   aggregates (median, IQM, mean, optimality gap of HNS), one row per
//!   strategy, and `probability-of-improvement.png`: P(X > mgdt) per
//!   strategy, with their intervals;
//! - `performance-profile.png`: the fraction of episodes with HNS above tau,
//!   one curve per strategy, with pointwise confidence bands;
//!
//! and, in runs only (their numbers are collected inside the run, no
//! `--trace` needed; `report` draws the charts above):
//!
//! - `figure2-model-vs-offline.png` (the MTRO paper's Figure 2): per game,
//!   the mean `p_model` over steps 1..l of every episode, per strategy,
//!   against the offline distribution N(R) / N_total: the two distributions
//!   whose KL sets BARP's alpha;
//! - `figure3-target-at-step1.png` (the paper's Figure 3): per game,
//!   `p_target` at step 1 (averaged over the episodes) of each strategy,
//!   overlaid on N(R) / N_total;
//! - `target-returns-<game>-<strategy>.png`: the target-return distributions
//!   of the first episode this invocation played for that game and
//!   strategy: `p_target` at step 1, at step l + 1 (where BARP's alpha
//!   starts), at the last step and averaged over the episode; and, per step,
//!   the sampled target return with the mean of `p_target`.
//!
//! The two paper figures need the game's offline statistics (N(R)); games
//! played without them are left out of those two.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use mtro::Target;

use super::episodes::EpisodeRecord;
use super::scores::{self, METRICS};
use super::summary::{self, Summary};
use crate::plot::{Figure, Interval, Panel, Series};

/// What one game x strategy's steps show the charts, collected in the run.
#[derive(Debug, Clone, Default)]
pub struct TargetTrace {
    /// Game.
    pub game: String,
    /// Strategy.
    pub strategy: String,
    /// The episode whose target returns are drawn step by step.
    pub episode: u64,
    /// Return of class 0.
    pub return_min: i32,
    /// BARP's l (the step after which alpha is set).
    pub barp_steps: usize,
    /// The game's offline counts N(R) per return class (`None`: no statistics).
    pub offline: Option<Vec<u64>>,
    /// `(step, sampled target return, mean of p_target)` per step of `episode`.
    pub per_step: Vec<(u64, i32, f64)>,
    /// `p_target` at step 1 of `episode`.
    pub first: Vec<f64>,
    /// `p_target` at step l + 1 of `episode` (empty if it was shorter).
    pub after_l: Vec<f64>,
    /// `p_target` at the latest step of `episode`.
    pub last: Vec<f64>,
    /// Sum of `p_target` over the steps of `episode`.
    pub sum: Vec<f64>,
    /// Sum of `p_model` over steps 1..=l of every episode.
    pub p_model_first_l: Vec<f64>,
    /// Steps summed in `p_model_first_l`.
    pub p_model_first_l_steps: u64,
    /// Sum of `p_target` at step 1 over every episode.
    pub p_target_step1: Vec<f64>,
    /// Episodes summed in `p_target_step1`.
    pub p_target_step1_episodes: u64,
}

fn add(sum: &mut Vec<f64>, p: &[f64]) {
    if sum.len() != p.len() {
        *sum = vec![0.0; p.len()];
    }
    for (s, v) in sum.iter_mut().zip(p) {
        *s += v;
    }
}

fn scaled(sum: &[f64], n: u64) -> Vec<f64> {
    sum.iter().map(|s| s / n.max(1) as f64).collect()
}

impl TargetTrace {
    /// Adds one step of `episode` (steps count from 1).
    pub fn push(&mut self, episode: u64, step: u64, target: &Target, target_return: i32) {
        if step as usize <= self.barp_steps {
            add(&mut self.p_model_first_l, &target.p_model);
            self.p_model_first_l_steps += 1;
        }
        if step == 1 {
            add(&mut self.p_target_step1, &target.p_target);
            self.p_target_step1_episodes += 1;
        }
        if episode != self.episode {
            return;
        }
        let p_target = &target.p_target;
        let mean: f64 = p_target
            .iter()
            .enumerate()
            .map(|(k, p)| p * (self.return_min as f64 + k as f64))
            .sum();
        self.per_step.push((step, target_return, mean));
        if step == 1 {
            self.first = p_target.to_vec();
        }
        if step == self.barp_steps as u64 + 1 {
            self.after_l = p_target.to_vec();
        }
        self.last = p_target.to_vec();
        add(&mut self.sum, p_target);
    }

    fn series(&self, name: &str, p: &[f64]) -> Series {
        Series::new(
            name,
            p.iter()
                .enumerate()
                .map(|(k, &v)| (self.return_min as f64 + k as f64, v))
                .collect(),
        )
    }

    /// N(R) / N_total as bars, where the game has statistics with episodes.
    fn offline_bars(&self) -> Option<Series> {
        let n = self.offline.as_ref()?;
        let total: u64 = n.iter().sum();
        (total > 0).then(|| {
            let p: Vec<f64> = n.iter().map(|&c| c as f64 / total as f64).collect();
            self.series("N(R) / N_total (offline)", &p).as_bars(1.0)
        })
    }

    /// The episode's two panels.
    fn figure(&self) -> Figure {
        let n = self.per_step.len();
        let mut dists = vec![self.series("step 1", &self.first)];
        if !self.after_l.is_empty() {
            dists.push(self.series(&format!("step {}", self.barp_steps + 1), &self.after_l));
        }
        dists.push(self.series(&format!("step {n} (last)"), &self.last));
        dists.push(self.series("mean over the episode", &scaled(&self.sum, n as u64)));
        let sampled = Series::new(
            "sampled target return",
            self.per_step
                .iter()
                .map(|&(s, r, _)| (s as f64, r as f64))
                .collect(),
        );
        let expected = Series::new(
            "mean of p_target",
            self.per_step
                .iter()
                .map(|&(s, _, m)| (s as f64, m))
                .collect(),
        );
        Figure::new(&format!(
            "{} / {}: target returns of episode {}",
            self.game, self.strategy, self.episode
        ))
        .with_panel(Panel::lines(
            "p_target over returns",
            "return R",
            "probability",
            dists,
        ))
        .with_panel(Panel::lines(
            "target return per step",
            "step",
            "return",
            vec![sampled, expected],
        ))
    }
}

fn save(fig: &Figure, path: PathBuf, written: &mut Vec<PathBuf>) -> Result<()> {
    let mut fig = fig.clone();
    // one colour per strategy in every figure, in registry order
    fig.color_order = mtro::STRATEGY_NAMES.iter().map(|s| s.to_string()).collect();
    let files = fig
        .save(&path)
        .with_context(|| format!("--plot: cannot write {}", path.display()))?;
    written.extend(files);
    Ok(())
}

/// The paper's Figures 2 and 3 from the run's traces (games with offline
/// statistics only); `None` where no game has them.
fn paper_figures(targets: &[TargetTrace], l: usize) -> Vec<(String, Figure)> {
    let mut games: Vec<&str> = Vec::new();
    for t in targets.iter().filter(|t| t.offline_bars().is_some()) {
        if !games.contains(&t.game.as_str()) {
            games.push(&t.game);
        }
    }
    if games.is_empty() {
        return Vec::new();
    }
    let mut fig2 = Figure::new(&format!(
        "mean p_model over steps 1..{l} against the offline return distribution (MTRO Figure 2)"
    ));
    let mut fig3 = Figure::new("p_target at step 1 over N(R) (MTRO Figure 3)");
    fig2.columns = games.len().min(3);
    fig3.columns = games.len().min(3);
    for g in &games {
        let mine: Vec<&TargetTrace> = targets.iter().filter(|t| t.game == *g).collect();
        let Some(bars) = mine.iter().find_map(|t| t.offline_bars()) else {
            continue;
        };
        let mut s2 = vec![bars.clone()];
        let mut s3 = vec![bars];
        for t in &mine {
            if t.p_model_first_l_steps > 0 {
                s2.push(t.series(
                    &t.strategy,
                    &scaled(&t.p_model_first_l, t.p_model_first_l_steps),
                ));
            }
            if t.p_target_step1_episodes > 0 {
                s3.push(t.series(
                    &t.strategy,
                    &scaled(&t.p_target_step1, t.p_target_step1_episodes),
                ));
            }
        }
        fig2.panels.push(Panel::lines(
            g,
            "return R",
            "mean p_model, steps 1..l (lines)",
            s2,
        ));
        fig3.panels.push(Panel::lines(
            g,
            "return R",
            "p_target at step 1 (lines)",
            s3,
        ));
    }
    vec![
        ("figure2-model-vs-offline.png".into(), fig2),
        ("figure3-target-at-step1.png".into(), fig3),
    ]
}

/// Writes every chart the records, the summary and (in a run) the
/// collected traces allow into `dir`; returns the files written.
pub fn save_charts(
    dir: &Path,
    records: &[EpisodeRecord],
    summary: &Summary,
    targets: &[TargetTrace],
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut written = Vec::new();
    let mut games: Vec<&str> = summary.rows.iter().map(|r| r.game.as_str()).collect();
    games.dedup();
    let mut strategies: Vec<&str> = Vec::new();
    for r in &summary.rows {
        if !strategies.contains(&r.strategy.as_str()) {
            strategies.push(&r.strategy);
        }
    }
    let note = if summary.warning.is_some() {
        " (RANDOM WEIGHTS: scores mean nothing)"
    } else {
        ""
    };

    let mut fig = Figure::new(&format!("score per episode{note}"));
    fig.columns = games.len().min(3);
    for g in &games {
        let series: Vec<Series> = strategies
            .iter()
            .filter_map(|s| {
                let mut pts: Vec<(f64, f64)> = records
                    .iter()
                    .filter(|r| r.game == *g && r.strategy == *s)
                    .map(|r| (r.episode as f64, r.score))
                    .collect();
                pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                (!pts.is_empty()).then(|| Series::new(s, pts))
            })
            .collect();
        fig.panels
            .push(Panel::lines(g, "episode", "raw score", series));
    }
    save(&fig, dir.join("scores.png"), &mut written)?;

    let mut fig = Figure::new(&format!("mean human-normalized score per game{note}"));
    fig.columns = strategies.len().min(3);
    for s in &strategies {
        let rows: Vec<_> = summary.rows.iter().filter(|r| r.strategy == *s).collect();
        if rows.iter().all(|r| r.hns.is_none()) {
            continue;
        }
        fig.panels.push(
            Panel::bars(
                s,
                "mean HNS",
                "game",
                rows.iter().map(|r| r.game.clone()).collect(),
                rows.iter()
                    .map(|r| r.hns.map_or(f64::NAN, |h| h.mean))
                    .collect(),
            )
            .with_color_key(s),
        );
    }
    if !fig.panels.is_empty() {
        save(&fig, dir.join("hns.png"), &mut written)?;
    }

    if !summary.aggregates.is_empty() {
        let mut fig = Figure::new(&format!(
            "aggregate HNS with {:.0}% stratified bootstrap intervals{note}",
            100.0 * summary.options.bootstrap.confidence
        ));
        fig.panel_width = 360;
        fig.panel_height = 200;
        for m in METRICS {
            fig.panels.push(Panel::intervals(
                m.label(),
                "human-normalized score",
                summary
                    .aggregates
                    .iter()
                    .map(|a| {
                        let e = a.get(m);
                        Interval {
                            label: a.strategy.clone(),
                            point: e.point,
                            low: e.low,
                            high: e.high,
                        }
                    })
                    .collect(),
            ));
        }
        save(&fig, dir.join("interval-estimates.png"), &mut written)?;
    }

    if !summary.probability_of_improvement.is_empty() {
        let mut fig = Figure::new(&format!("probability of improvement{note}"));
        fig.panel_width = 520;
        fig.panel_height = 200;
        fig.panels.push(Panel::intervals(
            &format!("P(X > {})", summary::BASELINE),
            "probability of improvement",
            summary
                .probability_of_improvement
                .iter()
                .map(|p| Interval {
                    label: p.strategy.clone(),
                    point: p.estimate.point,
                    low: p.estimate.low,
                    high: p.estimate.high,
                })
                .collect(),
        ));
        save(
            &fig,
            dir.join("probability-of-improvement.png"),
            &mut written,
        )?;
    }

    let hns = summary::hns_by_strategy(records);
    if !hns.is_empty() {
        let all = hns
            .iter()
            .flat_map(|(_, g)| g.iter().flat_map(|t| t.hns.iter().copied()));
        let (lo, hi) = all.fold((0.0f64, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
        let hi = if hi > lo { hi } else { lo + 1.0 };
        let taus: Vec<f64> = (0..=100)
            .map(|i| lo + (hi - lo) * i as f64 / 100.0)
            .collect();
        let boot = &summary.options.bootstrap;
        let series: Vec<Series> = hns
            .iter()
            .map(|(s, g)| {
                let t: Vec<&[f64]> = g.iter().map(|t| t.hns.as_slice()).collect();
                let est =
                    boot.score_distribution(&t, &taus, scores::stream(&format!("profile/{s}")));
                Series::new(
                    s,
                    taus.iter().zip(&est).map(|(&x, e)| (x, e.point)).collect(),
                )
                .with_band(est.iter().map(|e| (e.low, e.high)).collect())
            })
            .collect();
        let mut fig = Figure::new(&format!("performance profile{note}"));
        fig.panel_width = 640;
        fig.panel_height = 420;
        fig.panels.push(
            Panel::lines(
                "score distribution over every episode",
                "human-normalized score tau",
                "fraction of episodes with HNS > tau",
                series,
            )
            .with_y_range(0.0, 1.02),
        );
        save(&fig, dir.join("performance-profile.png"), &mut written)?;
    }

    let l = summary.settings.strategy_params.barp_steps;
    for (name, fig) in paper_figures(targets, l) {
        save(&fig, dir.join(name), &mut written)?;
    }
    for t in targets.iter().filter(|t| !t.per_step.is_empty()) {
        save(
            &t.figure(),
            dir.join(format!("target-returns-{}-{}.png", t.game, t.strategy)),
            &mut written,
        )?;
    }
    Ok(written)
}
