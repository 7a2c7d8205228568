//! `--plot`: PNG charts in `DIR/plots/` drawn with [`crate::plot`]:
//!
//! - `scores.png`: raw score per episode, one panel per game, one line per
//!   strategy;
//! - `hns.png`: the HNS of the mean score, one panel per strategy, one bar
//!   per game (games without a human score have no bar);
//! - `target-returns-<game>-<strategy>.png` (runs only, not `report`): the
//!   target-return distributions of the first episode this invocation
//!   played for that game and strategy, collected inside the run (no
//!   `--trace` needed): `p_target` at step 1, at step l + 1 (where BARP's
//!   alpha starts), at the last step and averaged over the episode; and,
//!   per step, the sampled target return with the mean of `p_target`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::episodes::EpisodeRecord;
use super::summary::Summary;
use crate::plot::{Figure, Panel, Series};

/// The target returns of one episode, as the strategy produced them.
#[derive(Debug, Clone, Default)]
pub struct TargetTrace {
    /// Game.
    pub game: String,
    /// Strategy.
    pub strategy: String,
    /// Episode index.
    pub episode: u64,
    /// Return of class 0.
    pub return_min: i32,
    /// BARP's l (the step after which alpha is set).
    pub barp_steps: usize,
    /// `(step, sampled target return, mean of p_target)` per step.
    pub per_step: Vec<(u64, i32, f64)>,
    /// `p_target` at step 1.
    pub first: Vec<f64>,
    /// `p_target` at step l + 1 (empty if the episode was shorter).
    pub after_l: Vec<f64>,
    /// `p_target` at the latest step.
    pub last: Vec<f64>,
    /// Sum of `p_target` over the steps (the mean once divided by the count).
    pub sum: Vec<f64>,
}

impl TargetTrace {
    /// Adds one step's target distribution and sampled return.
    pub fn push(&mut self, step: u64, p_target: &[f64], target_return: i32) {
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
        if self.sum.len() != p_target.len() {
            self.sum = vec![0.0; p_target.len()];
        }
        for (s, p) in self.sum.iter_mut().zip(p_target) {
            *s += p;
        }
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

    /// Draws the two panels into `path`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let n = self.per_step.len();
        let mut dists = vec![self.series("step 1", &self.first)];
        if !self.after_l.is_empty() {
            dists.push(self.series(&format!("step {}", self.barp_steps + 1), &self.after_l));
        }
        dists.push(self.series(&format!("step {n} (last)"), &self.last));
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n.max(1) as f64).collect();
        dists.push(self.series("mean over the episode", &mean));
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
        .save_png(path)
        .with_context(|| format!("--plot: cannot write {}", path.display()))
    }
}

/// Writes `scores.png` and `hns.png` into `dir`; returns the files written.
pub fn save_summary_charts(
    dir: &Path,
    records: &[EpisodeRecord],
    summary: &Summary,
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
    let title_note = if summary.warning.is_some() {
        " (RANDOM WEIGHTS: scores mean nothing)"
    } else {
        ""
    };

    let mut fig = Figure::new(&format!("score per episode{title_note}"));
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
    let p = dir.join("scores.png");
    fig.save_png(&p)
        .with_context(|| format!("--plot: cannot write {}", p.display()))?;
    written.push(p);

    let mut fig = Figure::new(&format!("human-normalized score of the mean{title_note}"));
    fig.columns = strategies.len().min(3);
    for s in &strategies {
        let rows: Vec<_> = summary.rows.iter().filter(|r| r.strategy == *s).collect();
        if rows.iter().all(|r| r.hns.is_none()) {
            continue;
        }
        let iqm = summary
            .aggregates
            .iter()
            .find(|a| a.strategy == *s)
            .and_then(|a| a.iqm_hns_episodes)
            .map(|v| format!(", IQM {v:.3}"))
            .unwrap_or_default();
        fig.panels.push(Panel::bars(
            &format!("{s}{iqm}"),
            "game",
            "HNS",
            rows.iter().map(|r| r.game.clone()).collect(),
            rows.iter().map(|r| r.hns.unwrap_or(f64::NAN)).collect(),
        ));
    }
    if !fig.panels.is_empty() {
        let p = dir.join("hns.png");
        fig.save_png(&p)
            .with_context(|| format!("--plot: cannot write {}", p.display()))?;
        written.push(p);
    }
    Ok(written)
}
