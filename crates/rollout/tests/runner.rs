//! The batched episode loop on the real emulator.

mod common;

use rollout::runner::{Agent, EpisodeStart, StepView};
use rollout::{
    games, run_episodes, EnvConfig, EpisodeJob, EpisodeSnapshot, RandomAgent, RecordConfig,
    RunConfig, RunError, RunEvent,
};

fn results_of(cfg: &RunConfig) -> Vec<rollout::EpisodeResult> {
    let mut seen = Vec::new();
    let mut res = run_episodes(cfg, &mut RandomAgent::new(11), |e, _| {
        if let RunEvent::Finished(r) = e {
            seen.push(r.episode_index);
        }
        Ok(())
    })
    .unwrap();
    assert_eq!(
        seen,
        res.iter().map(|r| r.episode_index).collect::<Vec<_>>()
    );
    res.sort_by_key(|r| r.episode_index);
    res
}

#[test]
fn batched_parallel_run_equals_sequential_run() {
    let game = games::lookup("Breakout").unwrap();
    let mut cfg = RunConfig::new(game, 5, common::short(150));
    cfg.run_seed = 3;
    let seq = results_of(&cfg);
    cfg.batch = 3;
    cfg.threads = 2;
    let par = results_of(&cfg);
    assert_eq!(seq.len(), 5);
    for (a, b) in seq.iter().zip(&par) {
        assert_eq!(
            (
                a.episode_index,
                a.seed,
                a.score,
                a.steps,
                a.frames,
                a.lives_lost,
                a.capped
            ),
            (
                b.episode_index,
                b.seed,
                b.score,
                b.steps,
                b.frames,
                b.lives_lost,
                b.capped
            )
        );
        assert_eq!(a.seed, rollout::episode_seed(3, a.episode_index));
        assert!(a.steps <= 150 && (a.capped == (a.steps == 150)));
        assert!(a.frames >= a.steps && a.frames <= 4 * a.steps);
    }
}

/// Bounds: the published random-policy scores are 1.7 (Breakout) and -20.7
/// (Pong), and a human scores 30.5 and 14.6. A uniformly random policy over
/// the minimal set must land at that order of magnitude: Breakout's mean in
/// [0, 8] (a few bricks per game; far below human), Pong's in [-21, -17]
/// (it loses almost every point; -21 is the floor). 4 full episodes each,
/// capped at 27,000 steps as the reference (they end by game over long before).
#[test]
fn random_agent_scores_the_known_random_range() {
    for (name, lo, hi) in [("Breakout", 0.0, 8.0), ("Pong", -21.0, -17.0)] {
        let game = games::lookup(name).unwrap();
        let mut cfg = RunConfig::new(game, 4, EnvConfig::default());
        cfg.batch = 4;
        cfg.threads = 2;
        let res = results_of(&cfg);
        let mean = res.iter().map(|r| r.score).sum::<f64>() / res.len() as f64;
        assert!(
            (lo..=hi).contains(&mean),
            "{name}: mean random score {mean}"
        );
        assert!(res.iter().all(|r| !r.capped));
        if name == "Breakout" {
            assert!(res.iter().all(|r| r.lives_lost == 5), "{res:?}");
        }
    }
}

#[test]
fn recording_writes_gif_and_numbered_pngs() {
    let dir = common::scratch("record");
    let game = games::lookup("Pong").unwrap();
    let mut cfg = RunConfig::new(game, 2, common::short(12));
    cfg.record = RecordConfig {
        dir: dir.clone(),
        gif_episodes: [1].into(),
        png_episodes: [0].into(),
        score_band: false,
    };
    struct Keep(Vec<Vec<u8>>);
    impl Agent for Keep {
        type Error = std::convert::Infallible;
        fn begin_episode(&mut self, _: usize, _: &EpisodeStart) -> Result<(), Self::Error> {
            Ok(())
        }
        fn act(&mut self, batch: &[StepView<'_>], out: &mut [u8]) -> Result<(), Self::Error> {
            if batch[0].episode_index == 0 {
                self.0.push(batch[0].window.current_frame().to_vec());
            }
            out.fill(1);
            Ok(())
        }
    }
    let mut agent = Keep(Vec::new());
    run_episodes(&cfg, &mut agent, |_, _| Ok(())).unwrap();
    let frames = cfg.record.png_dir(&EpisodeJob::new(game, 0));
    let mut names: Vec<String> = std::fs::read_dir(&frames)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names.len(), 13, "frame after reset + 12 steps");
    assert_eq!(
        (names[0].as_str(), names[12].as_str()),
        ("000000.png", "000012.png")
    );
    // The PNGs are exactly what the agent saw.
    for (i, seen) in agent.0.iter().enumerate() {
        let img = image::open(frames.join(format!("{i:06}.png")))
            .unwrap()
            .into_luma8();
        assert_eq!((img.width(), img.height()), (84, 84));
        assert_eq!(img.as_raw(), seen, "frame {i}");
    }
    assert!(!cfg.record.gif_path(&EpisodeJob::new(game, 0)).exists());
    let gif = std::fs::File::open(cfg.record.gif_path(&EpisodeJob::new(game, 1))).unwrap();
    let dec = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(gif)).unwrap();
    use image::AnimationDecoder;
    let gframes = dec.into_frames().collect_frames().unwrap();
    assert_eq!(gframes.len(), 13);
    assert_eq!(gframes[0].buffer().dimensions(), (160, 210));
}

#[derive(Debug, thiserror::Error)]
#[error("model exploded")]
struct Boom;

struct Failing {
    fail_at: u64,
    action: u8,
}
impl Agent for Failing {
    type Error = Boom;
    fn begin_episode(&mut self, _: usize, _: &EpisodeStart) -> Result<(), Boom> {
        Ok(())
    }
    fn act(&mut self, batch: &[StepView<'_>], out: &mut [u8]) -> Result<(), Boom> {
        if batch[0].step == self.fail_at {
            return Err(Boom);
        }
        out.fill(self.action);
        Ok(())
    }
}

#[test]
fn agent_errors_and_bad_actions_propagate() {
    let game = games::lookup("Pong").unwrap();
    let cfg = RunConfig::new(game, 1, common::short(50));
    let e = run_episodes(
        &cfg,
        &mut Failing {
            fail_at: 3,
            action: 0,
        },
        |_, _| Ok(()),
    )
    .unwrap_err();
    assert!(matches!(e, RunError::Agent(Boom)), "{e}");
    let e = run_episodes(
        &cfg,
        &mut Failing {
            fail_at: 99,
            action: 18,
        },
        |_, _| Ok(()),
    )
    .unwrap_err();
    assert!(e.to_string().contains("invalid action 18"), "{e}");
    let e = run_episodes(&cfg, &mut RandomAgent::new(0), |_, _| {
        Err("disk full".into())
    })
    .unwrap_err();
    assert!(
        matches!(e, RunError::Callback(_)) && e.to_string().contains("disk full"),
        "{e}"
    );
}

/// An episode's game, tag, index, seed, score, steps, frames, lives lost
/// and cap.
type Outcome = (String, u32, u64, u32, f64, u64, u64, u32, bool);

/// The outcome of a result, without its wall time and slot.
fn outcome(r: &rollout::EpisodeResult) -> Outcome {
    (
        r.game.to_string(),
        r.tag,
        r.episode_index,
        r.seed,
        r.score,
        r.steps,
        r.frames,
        r.lives_lost,
        r.capped,
    )
}

/// Stops `cfg`'s run at its first snapshot (after 25 batched steps) and
/// continues it from the snapshot's bytes with another batch size: every
/// episode must end as in the uninterrupted run (returned, sorted).
fn stop_and_resume(cfg: &RunConfig) -> Vec<Outcome> {
    let mut cfg = cfg.clone();
    cfg.snapshot_every = 25;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    cfg.stop = Some(stop.clone());
    let mut first = Vec::new();
    let mut snaps: Vec<EpisodeSnapshot> = Vec::new();
    let e = run_episodes(&cfg, &mut RandomAgent::new(11), |e, _| {
        match e {
            RunEvent::Finished(r) => first.push(outcome(r)),
            RunEvent::Snapshot(s) => {
                snaps = s
                    .iter()
                    .map(|x| EpisodeSnapshot::from_bytes(&x.to_bytes()).unwrap())
                    .collect();
                stop.store(true, std::sync::atomic::Ordering::SeqCst);
            }
        }
        Ok(())
    })
    .unwrap_err();
    assert!(matches!(e, RunError::Interrupted), "{e}");
    assert_eq!(snaps.len(), cfg.batch, "every slot was live");
    assert!(snaps.iter().all(|s| s.step > 1));
    let in_flight: Vec<(u32, u64)> = snaps.iter().map(|s| (s.tag, s.episode_index)).collect();
    let done: Vec<(u32, u64)> = first.iter().map(|o| (o.1, o.2)).collect();
    let mut resume = cfg.clone();
    resume.batch = 3;
    resume.stop = None;
    resume.resume = snaps;
    resume.jobs.retain(|j| {
        !in_flight.contains(&(j.tag, j.episode_index)) && !done.contains(&(j.tag, j.episode_index))
    });
    let mut all = first;
    all.extend(results_of(&resume).iter().map(outcome));
    all.sort_by(|a, b| a.partial_cmp(b).unwrap());
    all
}

/// Pong and Breakout episodes 0..3 (tags 0 and 1), run seed 5.
fn mixed_jobs(max_steps: u64) -> RunConfig {
    let (pong, breakout) = (
        games::lookup("Pong").unwrap(),
        games::lookup("Breakout").unwrap(),
    );
    let mut cfg = RunConfig::new(pong, 0, common::short(max_steps));
    cfg.run_seed = 5;
    cfg.jobs = (0..3)
        .flat_map(|i| {
            [
                EpisodeJob::new(pong, i),
                EpisodeJob {
                    tag: 1,
                    ..EpisodeJob::new(breakout, i)
                },
            ]
        })
        .collect();
    cfg
}

fn sorted(v: Vec<rollout::EpisodeResult>) -> Vec<Outcome> {
    let mut o: Vec<_> = v.iter().map(outcome).collect();
    o.sort_by(|a, b| a.partial_cmp(b).unwrap());
    o
}

/// Mixed games and tags in one batch play exactly as one episode at a time;
/// and a run stopped at any snapshot and continued from it (in a fresh
/// emulator, with another batch size) ends every episode exactly as the
/// uninterrupted run: the emulator state (RAM, CPU, RNG), the pooling
/// buffers, the window and the agent's draws all survive the round trip
/// through bytes.
#[test]
fn snapshots_continue_episodes_exactly() {
    let mut cfg = mixed_jobs(90);
    let one_at_a_time = sorted(results_of(&cfg));
    cfg.batch = 4;
    cfg.threads = 2;
    assert_eq!(sorted(results_of(&cfg)), one_at_a_time, "batch composition");
    assert_eq!(
        stop_and_resume(&cfg),
        one_at_a_time,
        "resumed from the snapshot"
    );
}

/// The same with sticky actions and recordings (GIF with the score band,
/// model-frame PNGs): the sticky draws continue, and every recorded file of
/// the resumed run is byte for byte the uninterrupted run's.
#[test]
fn snapshots_continue_sticky_and_recorded_episodes_exactly() {
    let mut cfg = mixed_jobs(60);
    cfg.env.sticky_actions = true;
    cfg.batch = 4;
    cfg.threads = 2;
    let record = |dir: &std::path::Path| RecordConfig {
        dir: dir.to_path_buf(),
        gif_episodes: [0, 1].into(),
        png_episodes: [0].into(),
        score_band: true,
    };
    let (a, b) = (common::scratch("whole"), common::scratch("resumed"));
    cfg.record = record(&a);
    let whole = sorted(results_of(&cfg));
    cfg.record = record(&b);
    assert_eq!(stop_and_resume(&cfg), whole, "resumed from the snapshot");
    // Every file of the uninterrupted recording, and no other.
    fn files(root: &std::path::Path) -> Vec<(std::path::PathBuf, Vec<u8>)> {
        let mut v = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    v.push((
                        p.strip_prefix(root).unwrap().to_path_buf(),
                        std::fs::read(&p).unwrap(),
                    ));
                }
            }
        }
        v.sort();
        v
    }
    let (fa, fb) = (files(&a), files(&b));
    assert_eq!(
        fa.iter()
            .filter(|(p, _)| p.extension().unwrap() == "gif")
            .count(),
        4
    );
    assert!(fa.len() > 50, "{} files", fa.len());
    assert_eq!(fa.len(), fb.len());
    for ((pa, da), (pb, db)) in fa.iter().zip(&fb) {
        assert_eq!(pa, pb);
        assert!(da == db, "{} differs after the resume", pa.display());
    }
}
