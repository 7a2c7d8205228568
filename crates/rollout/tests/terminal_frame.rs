//! The frame of the step that ends the game, against dopamine's own
//! `AtariPreprocessing` driven by ale-py (`tests/data/terminal-frames.tsv`,
//! written by `tests/data/make_terminal_frames.py`, whose docstring defines
//! the episodes and digests). One episode per case, ending on frame 1, 2, 3
//! and 4 of its last frame-skip step; JPEG off (dopamine has none). Every
//! model frame of the episode must match (the digest), and the last one must
//! be dopamine-rl 4.0.5+'s (screen read, then stop), which for an ending on
//! frame 3 or 4 is not what 4.0.2 (stop first) gives. Exact comparison: the
//! resize equals OpenCV's INTER_AREA bit for bit (`tests/preprocess.rs`).

mod common;

use rollout::{games, AtariEnv, EnvConfig};

struct Case {
    rom: String,
    action_seed: u64,
    steps: u64,
    last_frame: u32,
    reward: i64,
    digest: u64,
    final_new: u64,
    final_old: u64,
}

fn cases() -> Vec<Case> {
    let text = include_str!("data/terminal-frames.tsv");
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(|l| {
            let c: Vec<&str> = l.split('\t').collect();
            let hex = |s: &str| u64::from_str_radix(s, 16).unwrap();
            Case {
                rom: c[0].into(),
                action_seed: c[1].parse().unwrap(),
                steps: c[2].parse().unwrap(),
                last_frame: c[3].parse().unwrap(),
                reward: c[4].parse().unwrap(),
                digest: hex(c[5]),
                final_new: hex(c[6]),
                final_old: hex(c[7]),
            }
        })
        .collect()
}

fn frame_hash(frame: &[u8]) -> u64 {
    frame.iter().enumerate().fold(0u64, |h, (i, &p)| {
        h.wrapping_add(u64::from(p).wrapping_mul((i as u64).wrapping_mul(2_654_435_761) + 1))
    })
}

/// Plays one case: (steps, summed reward, digest, final frame hash, frames
/// of the last step).
fn play(case: &Case) -> (u64, i64, u64, u64, u32) {
    let game = games::by_rom(&case.rom).unwrap();
    let cfg = EnvConfig {
        jpeg: false,
        max_steps: 100_000,
        ..EnvConfig::default()
    };
    let mut env = AtariEnv::new(game, &cfg).unwrap();
    let first = env.reset(1).unwrap();
    let mut digest = frame_hash(&first);
    let (mut x, mut total, mut steps) = (case.action_seed, 0i64, 0u64);
    let minimal = env.ale().minimal_action_set().to_vec();
    loop {
        x = common::lcg(x);
        let action = minimal[((x >> 33) % minimal.len() as u64) as usize];
        let before = env.frames();
        let out = env.step(action).unwrap();
        steps += 1;
        total += out.reward as i64;
        digest = digest
            .wrapping_mul(31)
            .wrapping_add(frame_hash(&out.frame))
            .wrapping_mul(31)
            .wrapping_add(out.reward as i64 as u64);
        if out.game_over {
            let last = (env.frames() - before) as u32;
            return (steps, total, digest, frame_hash(&out.frame), last);
        }
        assert!(steps < 5000, "{}: no game over", case.rom);
    }
}

#[test]
fn the_last_frame_is_dopamines_wherever_in_the_step_the_game_ends() {
    let cases = cases();
    let ends: Vec<u32> = cases.iter().map(|c| c.last_frame).collect();
    for k in 1..=4 {
        assert!(ends.contains(&k), "a case ends on frame {k}: {ends:?}");
    }
    for case in &cases {
        let (steps, reward, digest, last_hash, last_frame) = play(case);
        let what = format!("{} (action seed {})", case.rom, case.action_seed);
        assert_eq!(
            (steps, reward, last_frame),
            (case.steps, case.reward, case.last_frame),
            "{what}: steps, reward, frame of the game over"
        );
        assert_eq!(
            last_hash, case.final_new,
            "{what}: the final frame is not dopamine's"
        );
        assert_eq!(digest, case.digest, "{what}: the episode's frames differ");
        // Where the order matters, the old order gives another frame, so the
        // comparison above can tell them apart.
        assert_eq!(
            case.final_new == case.final_old,
            case.last_frame <= 2,
            "{what}: fixture"
        );
    }
}
