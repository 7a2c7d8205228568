//! Offline statistics from replay logs in the dataset's real file format
//! (gzip of .npy, dopamine's names), with counts checked exactly against
//! hand-computed values.

use std::path::Path;

use mtro::stats::OfflineStats;
use mtro_replay::testing::{write_gz, write_npy_gz, write_replay_checkpoint, write_replay_run};
use mtro_replay::{build_from_replay_dir, BuildConfig, ReplayError};
use sha2::{Digest, Sha256};

fn cfg(fraction: f64) -> BuildConfig {
    BuildConfig {
        expert_fraction: fraction,
        ..BuildConfig::new("Breakout", 1)
    }
}

fn build(dir: &Path, fraction: f64) -> Result<OfflineStats, ReplayError> {
    build_from_replay_dir(dir, &cfg(fraction), &mut |_| {})
}

/// Capacity 5, three checkpoints, the last one final with cursor 3.
///
/// Chronological stream (slot: reward/terminal), `|` = checkpoint boundary:
/// ckpt 0 (slots 0..=3; slot 4 never written, holds garbage 5.0/1):
///   0: 0/0 (padding), 1: 1/0, 2: 1/1 -> episode A, return 2; 3: 0/0 (padding)
/// ckpt 1 (slot 4, then 0..=3):
///   4: 1/0, 0: -1/0, 1: 2/1 -> episode B, return 0+1-1+clip(2)=1;
///   2: 1/0, 3: 0/1 -> episode C, return 1
/// ckpt 2 (final, cursor 3: slot 4, then 0..=2; slot 3 repeats ckpt 1's 0/1):
///   4: 0/0, 0: 3/0, 1: 1/1 -> episode D, return 0+clip(3)+1=2; 2: 1/0 (trailing, dropped)
fn write_hand_run(dir: &Path, final_add_count: i64) {
    write_replay_checkpoint(dir, 0, &[0.0, 1.0, 1.0, 0.0, 5.0], &[0, 0, 1, 0, 1], 4).unwrap();
    write_replay_checkpoint(dir, 1, &[-1.0, 2.0, 1.0, 0.0, 1.0], &[0, 1, 0, 1, 0], 9).unwrap();
    write_replay_checkpoint(
        dir,
        2,
        &[3.0, 1.0, 1.0, 0.0, 0.0],
        &[0, 1, 0, 1, 0],
        final_add_count,
    )
    .unwrap();
}

fn nonzero(v: &[u64]) -> Vec<(i32, u64)> {
    v.iter()
        .enumerate()
        .filter(|(_, &c)| c > 0)
        .map(|(k, &c)| (k as i32 - 20, c))
        .collect()
}

#[test]
fn hand_computed_run() {
    let d = tempfile::tempdir().unwrap();
    write_hand_run(d.path(), 3);
    // the observation files are never opened: garbage there changes nothing
    std::fs::write(d.path().join("$store$_observation_ckpt.0.gz"), b"not gzip").unwrap();
    std::fs::write(d.path().join("$store$_action_ckpt.0.gz"), b"not gzip").unwrap();

    let mut events = vec![];
    let s = build_from_replay_dir(d.path(), &cfg(0.5), &mut |p| events.push(*p)).unwrap();
    assert_eq!(s.episodes, 4);
    assert_eq!(nonzero(&s.n), vec![(1, 2), (2, 2)]); // B, C return 1; A, D return 2
                                                     // expert = the final ceil(0.5 x 4) = 2 episodes: C (1) and D (2)
    assert_eq!(s.expert_episodes, 2);
    assert_eq!(nonzero(&s.n_expert), vec![(1, 1), (2, 1)]);
    assert_eq!(s.n_total, 4);
    let r = s.replay.as_ref().unwrap();
    assert_eq!(
        (r.capacity, r.checkpoints, r.transitions),
        (5, 3, 4 + 5 + 4)
    );
    assert_eq!(r.trailing_incomplete_transitions, 1);
    assert_eq!(r.final_cursor, Some(3));
    // two passes, three checkpoints each
    assert_eq!(events.len(), 6);
    assert_eq!(
        (events[5].pass, events[5].checkpoint, events[5].episodes),
        (2, 2, 4)
    );

    // 10%: ceil(0.4) = 1 expert, episode D
    let s = build(d.path(), 0.1).unwrap();
    assert_eq!(nonzero(&s.n_expert), vec![(2, 1)]);

    // sources: the 9 files read, with their real SHA-256, observations absent
    assert_eq!(s.sources.len(), 9);
    assert!(s
        .sources
        .iter()
        .all(|f| !f.file.contains("observation") && !f.file.contains("action")));
    for f in &s.sources {
        let bytes = std::fs::read(d.path().join(&f.file)).unwrap();
        let want: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(f.sha256, want, "{}", f.file);
        assert_eq!(f.bytes, bytes.len() as u64);
    }
}

#[test]
fn final_checkpoint_add_count_as_total_count() {
    // 2 x 5 + 3 = 13: the same cursor written as the running count
    let d = tempfile::tempdir().unwrap();
    write_hand_run(d.path(), 13);
    let s = build(d.path(), 0.5).unwrap();
    assert_eq!(s.episodes, 4);
    assert_eq!(s.replay.unwrap().final_cursor, Some(3));
}

#[test]
fn missing_final_checkpoint_is_tolerated() {
    // without checkpoint 2 the run ends after checkpoint 1: A, B, C complete
    let d = tempfile::tempdir().unwrap();
    write_hand_run(d.path(), 3);
    for f in mtro_replay::checkpoint_file_names(2) {
        std::fs::remove_file(d.path().join(f)).unwrap();
    }
    let s = build(d.path(), 0.1).unwrap();
    assert_eq!(s.episodes, 3);
    assert_eq!(nonzero(&s.n), vec![(1, 2), (2, 1)]);
    assert_eq!(nonzero(&s.n_expert), vec![(1, 1)]);
    assert_eq!(s.replay.unwrap().trailing_incomplete_transitions, 0);
}

fn err_text(r: Result<OfflineStats, ReplayError>) -> String {
    r.expect_err("an error").to_string()
}

#[test]
fn missing_checkpoint_in_the_middle_names_the_file() {
    let d = tempfile::tempdir().unwrap();
    write_hand_run(d.path(), 3);
    std::fs::remove_file(d.path().join("$store$_reward_ckpt.1.gz")).unwrap();
    let e = err_text(build(d.path(), 0.1));
    assert!(
        e.contains("$store$_reward_ckpt.1.gz") && e.contains("missing"),
        "{e}"
    );

    let d = tempfile::tempdir().unwrap();
    write_hand_run(d.path(), 3);
    std::fs::remove_file(d.path().join("add_count_ckpt.2.gz")).unwrap();
    let e = err_text(build(d.path(), 0.1));
    assert!(e.contains("add_count_ckpt.2.gz"), "{e}");

    let d = tempfile::tempdir().unwrap();
    let e = err_text(build(d.path(), 0.1));
    assert!(e.contains("no replay checkpoint"), "{e}");
    std::fs::create_dir(d.path().join("replay_logs")).unwrap();
    let e = err_text(build(d.path(), 0.1));
    assert!(e.contains("replay_logs"), "{e}");
}

/// The stream's episodes computed directly (independently of the reader).
fn direct_counts(stream: &[(f32, u8)], fraction: f64) -> (Vec<u64>, Vec<u64>, u64) {
    let mut returns = vec![];
    let mut acc = 0.0f64;
    let mut open = 0u64;
    for &(r, t) in stream {
        acc += f64::from(r).clamp(-1.0, 1.0);
        open += 1;
        if t == 1 {
            returns.push(acc);
            acc = 0.0;
            open = 0;
        }
    }
    let e = (fraction * returns.len() as f64 - 1e-9).ceil() as usize;
    let mut n = vec![0u64; 120];
    let mut ne = vec![0u64; 120];
    for (i, r) in returns.iter().enumerate() {
        let k = (r.round().clamp(-20.0, 99.0) + 20.0) as usize;
        n[k] += 1;
        if i >= returns.len() - e {
            ne[k] += 1;
        }
    }
    (n, ne, open)
}

/// Episodes of mixed lengths and returns, each after 3 zero padding
/// transitions, spanning many checkpoints of capacity 50; some returns
/// reach 99+ (top class) or below -20 (bottom class).
fn stream(episodes: usize, unfinished_tail: usize) -> Vec<(f32, u8)> {
    let mut s = vec![];
    let mut x: u64 = 12345;
    let mut next = || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (x >> 33) as u32
    };
    for e in 0..episodes {
        s.extend([(0.0, 0); 3]);
        let len = 1 + (next() % 40) as usize + if e % 7 == 3 { 130 } else { 0 };
        for i in 0..len {
            let r = match e % 7 {
                3 => 1.0,  // long winning episode: return >= 99
                5 => -1.0, // long-ish losing one
                _ => [0.0, 1.0, 0.0, 4.0, -1.0][next() as usize % 5],
            };
            s.push((r, u8::from(i + 1 == len)));
        }
    }
    for _ in 0..unfinished_tail {
        s.push((1.0, 0));
    }
    s
}

#[test]
fn simulated_dopamine_buffer_matches_direct_counts() {
    for (episodes, tail, write_final) in
        [(40, 0, true), (40, 7, true), (41, 5, false), (3, 2, true)]
    {
        let st = stream(episodes, tail);
        let d = tempfile::tempdir().unwrap();
        let ckpts = write_replay_run(d.path(), &st, 50, write_final).unwrap();
        let s = build(d.path(), 0.1).unwrap();
        // what the written checkpoints hold: the prefix up to the last save
        let covered = if write_final {
            st.len()
        } else {
            ckpts as usize * 50 - 1
        };
        let (n, ne, open) = direct_counts(&st[..covered], 0.1);
        assert_eq!(
            s.n, n,
            "episodes {episodes} tail {tail} final {write_final}"
        );
        assert_eq!(s.n_expert, ne);
        assert_eq!(s.replay.as_ref().unwrap().transitions, covered as u64);
        assert_eq!(
            s.replay.as_ref().unwrap().trailing_incomplete_transitions,
            open
        );
        assert_eq!(s.replay.as_ref().unwrap().checkpoints, ckpts);
        if episodes >= 40 {
            assert!(ckpts > 10, "spans many checkpoints");
            assert!(s.n[119] > 0, "returns of 99 and more land in class 119");
        }
    }
}

#[test]
fn malformed_files_are_rejected_naming_the_file() {
    type Damage = Box<dyn Fn(&Path)>;
    let cases: Vec<(&str, Damage, &str)> = vec![
        (
            "$store$_reward_ckpt.1.gz",
            Box::new(|d: &Path| {
                std::fs::write(d.join("$store$_reward_ckpt.1.gz"), b"plain bytes").unwrap()
            }),
            "gzip",
        ),
        (
            "$store$_terminal_ckpt.0.gz",
            Box::new(|d: &Path| {
                write_gz(&d.join("$store$_terminal_ckpt.0.gz"), b"hello, not npy").unwrap()
            }),
            "magic",
        ),
        (
            "$store$_reward_ckpt.0.gz",
            Box::new(|d: &Path| {
                let data: Vec<u8> = [0.0f64; 5].iter().flat_map(|v| v.to_le_bytes()).collect();
                write_npy_gz(&d.join("$store$_reward_ckpt.0.gz"), "<f8", &[5], &data).unwrap()
            }),
            "expected float32",
        ),
        (
            "$store$_terminal_ckpt.1.gz",
            Box::new(|d: &Path| {
                write_npy_gz(
                    &d.join("$store$_terminal_ckpt.1.gz"),
                    "|u1",
                    &[4],
                    &[0, 1, 0, 1],
                )
                .unwrap()
            }),
            "5 terminals",
        ),
        (
            "$store$_reward_ckpt.2.gz",
            Box::new(|d: &Path| {
                // header says 5 floats, data holds 4
                let data: Vec<u8> = [0.0f32; 4].iter().flat_map(|v| v.to_le_bytes()).collect();
                write_npy_gz(&d.join("$store$_reward_ckpt.2.gz"), "<f4", &[5], &data).unwrap()
            }),
            "data length mismatch",
        ),
        (
            "$store$_reward_ckpt.0.gz",
            Box::new(|d: &Path| {
                let mut b = mtro_replay::testing::npy_bytes("<f4", &[5], &[0; 20]);
                b[20] = b'?'; // corrupt the header text
                write_gz(&d.join("$store$_reward_ckpt.0.gz"), &b).unwrap()
            }),
            "not a valid .npy array: could not parse",
        ),
        (
            "add_count_ckpt.1.gz",
            Box::new(|d: &Path| {
                write_npy_gz(
                    &d.join("add_count_ckpt.1.gz"),
                    "<i8",
                    &[],
                    &2i64.to_le_bytes(),
                )
                .unwrap()
            }),
            "only the last checkpoint",
        ),
        (
            "add_count_ckpt.2.gz",
            Box::new(|d: &Path| {
                write_npy_gz(
                    &d.join("add_count_ckpt.2.gz"),
                    "<i8",
                    &[],
                    &4i64.to_le_bytes(),
                )
                .unwrap()
            }),
            "add_count is 4",
        ),
        (
            "add_count_ckpt.0.gz",
            Box::new(|d: &Path| {
                write_npy_gz(
                    &d.join("add_count_ckpt.0.gz"),
                    "<i8",
                    &[1],
                    &4i64.to_le_bytes(),
                )
                .unwrap()
            }),
            "0-d",
        ),
        (
            "$store$_terminal_ckpt.1.gz",
            Box::new(|d: &Path| {
                write_npy_gz(
                    &d.join("$store$_terminal_ckpt.1.gz"),
                    "|u1",
                    &[5],
                    &[0, 2, 0, 1, 0],
                )
                .unwrap()
            }),
            "element 1 is 2",
        ),
        (
            "$store$_reward_ckpt.1.gz",
            Box::new(|d: &Path| {
                let data: Vec<u8> = [0.0, f32::NAN, 0.0, 0.0, 0.0]
                    .iter()
                    .flat_map(|v: &f32| v.to_le_bytes())
                    .collect();
                write_npy_gz(&d.join("$store$_reward_ckpt.1.gz"), "<f4", &[5], &data).unwrap()
            }),
            "finite reward",
        ),
        (
            "$store$_reward_ckpt.1.gz",
            Box::new(|d: &Path| {
                write_replay_checkpoint(d, 1, &[0.0; 6], &[0; 6], 9).unwrap();
            }),
            "capacity of checkpoint 0",
        ),
    ];
    for (file, damage, needle) in cases {
        let d = tempfile::tempdir().unwrap();
        write_hand_run(d.path(), 3);
        damage(d.path());
        let e = err_text(build(d.path(), 0.1));
        assert!(e.contains(file), "{file}: {e}");
        assert!(e.contains(needle), "{file}: expected {needle:?} in: {e}");
    }
}

#[test]
fn json_round_trip_and_load_errors() {
    let d = tempfile::tempdir().unwrap();
    write_hand_run(d.path(), 3);
    let s = build(d.path(), 0.5).unwrap();
    let out = d.path().join("stats/Breakout.json");
    s.save(&out).unwrap();
    let back = OfflineStats::load(&out).unwrap();
    assert_eq!(back, s);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for key in [
        "game",
        "run",
        "expert_fraction",
        "episodes",
        "n",
        "n_expert",
        "n_total",
        "sources",
    ] {
        assert!(v.get(key).is_some(), "{key}");
    }
    assert_eq!(v["n"].as_array().unwrap().len(), 120);

    let bad = d.path().join("bad.json");
    std::fs::write(&bad, "{\"game\": 1}").unwrap();
    let e = OfflineStats::load(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.json"), "{e}");
    let mut t = s.clone();
    t.n_expert[21] = 5;
    std::fs::write(&bad, serde_json::to_string(&t).unwrap()).unwrap();
    let e = OfflineStats::load(&bad).unwrap_err().to_string();
    assert!(e.contains("bad.json") && e.contains("exceeds"), "{e}");
    let e = OfflineStats::load(&d.path().join("none.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.json"), "{e}");
}

#[test]
fn expert_count_rounding() {
    use mtro_replay::expert_count;
    assert_eq!(expert_count(0.1, 30), 3);
    assert_eq!(expert_count(0.1, 31), 4);
    assert_eq!(expert_count(0.1, 1), 1);
    assert_eq!(expert_count(0.0, 100), 0);
    assert_eq!(expert_count(1.0, 7), 7);
    assert_eq!(expert_count(0.3, 10), 3);
    assert!(build(Path::new("/nonexistent"), 1.5).is_err());
}
