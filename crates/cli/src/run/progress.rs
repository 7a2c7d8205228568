//! The progress display of a run: one bar on a terminal (episodes done,
//! steps/s, running mean score, ETA), otherwise one log line per finished
//! episode and a heartbeat line every minute.

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::episodes::EpisodeRecord;

/// Logs to stderr, through the progress bar when one is drawn.
pub fn log(bar: Option<&ProgressBar>, msg: &str) {
    match bar {
        Some(b) => b.println(format!("mtro-run: {msg}")),
        None => eprintln!("mtro-run: {msg}"),
    }
}

/// Progress of a run: one bar (on a terminal) or log lines.
pub struct Progress {
    /// The bar, when one is drawn.
    pub bar: Option<ProgressBar>,
    label: String,
    total: u64,
    done: u64,
    steps: u64,
    score_sum: f64,
    started: Instant,
    last_draw: Instant,
    last_heartbeat: Instant,
}

fn fmt_duration(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s % 3600 / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

impl Progress {
    /// Progress over `total` episodes, drawn as a bar when `tty`.
    pub fn new(label: String, total: u64, tty: bool) -> Progress {
        let bar = tty.then(|| {
            let b = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            let style = ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} episodes, {msg}, ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
            b.set_style(style);
            b.set_prefix(label.clone());
            b.set_message("starting");
            b
        });
        let now = Instant::now();
        Progress {
            bar,
            label,
            total,
            done: 0,
            steps: 0,
            score_sum: 0.0,
            started: now,
            last_draw: now,
            last_heartbeat: now,
        }
    }

    fn rate(&self) -> f64 {
        self.steps as f64 / self.started.elapsed().as_secs_f64().max(1e-9)
    }

    fn message(&self) -> String {
        let mean = if self.done > 0 {
            format!("mean score {:.2}", self.score_sum / self.done as f64)
        } else {
            "mean score -".to_string()
        };
        format!("{:.0} steps/s, {mean}", self.rate())
    }

    /// Counts `n` agent steps.
    pub fn add_steps(&mut self, n: u64) {
        self.steps += n;
        if let Some(b) = &self.bar {
            if self.last_draw.elapsed() >= Duration::from_millis(250) {
                b.set_message(self.message());
                self.last_draw = Instant::now();
            }
        } else if self.last_heartbeat.elapsed() >= Duration::from_secs(60) {
            eprintln!(
                "mtro-run: [{}] {} of {} episodes done, {} steps, {}",
                self.label,
                self.done,
                self.total,
                self.steps,
                self.message()
            );
            self.last_heartbeat = Instant::now();
        }
    }

    /// Counts a finished episode.
    pub fn episode_done(&mut self, r: &EpisodeRecord) {
        self.done += 1;
        self.score_sum += r.score;
        match &self.bar {
            Some(b) => {
                b.set_message(self.message());
                b.inc(1);
            }
            None => {
                let el = self.started.elapsed();
                let eta = el.mul_f64((self.total - self.done) as f64 / self.done as f64);
                eprintln!(
                    "mtro-run: [{} / {}] episode {} done ({}/{}): score {}, {} steps{}; {}, ETA {}",
                    r.game,
                    r.strategy,
                    r.episode,
                    self.done,
                    self.total,
                    r.score,
                    r.steps,
                    if r.capped { " (step cap)" } else { "" },
                    self.message(),
                    fmt_duration(eta)
                );
                self.last_heartbeat = Instant::now();
            }
        }
    }

    /// Clears the bar and prints the totals.
    pub fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
        eprintln!(
            "mtro-run: [{}] {} episodes in {}, {} steps, {}",
            self.label,
            self.done,
            fmt_duration(self.started.elapsed()),
            self.steps,
            self.message()
        );
    }
}
