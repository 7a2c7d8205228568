//! Replay logs written by dopamine-rl's own `OutOfGraphReplayBuffer`
//! (dopamine-rl 4.1.2 with TensorFlow 2.21), logged the way the DQN Replay
//! Dataset's logger did: a save after each `add()` call that leaves the
//! cursor at slot capacity - 1, and a final save storing the cursor. The
//! files and the expected counts are made by `tests/data/make_dopamine_logs.py`
//! (run by hand in a TensorFlow venv); the counts come from the transitions
//! as they were added, not from the logs. Exact: every count must match.

use std::path::PathBuf;

use mtro_replay::{build_from_replay_dir, BuildConfig};

fn data() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/dopamine")
}

fn expected() -> serde_json::Value {
    let text = std::fs::read_to_string(data().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn u(v: &serde_json::Value) -> u64 {
    v.as_u64().unwrap()
}

fn counts(v: &serde_json::Value) -> Vec<u64> {
    v.as_array().unwrap().iter().map(u).collect()
}

fn check(run: &str) {
    let want = &expected()[run];
    let s = build_from_replay_dir(
        &data().join(run),
        &BuildConfig::new("Synthetic", 1),
        &mut |_| {},
    )
    .unwrap_or_else(|e| panic!("{run}: {e}"));
    let r = s.replay.as_ref().unwrap();
    assert_eq!(s.episodes, u(&want["episodes"]), "{run}: episodes");
    assert_eq!(s.expert_episodes, u(&want["expert_episodes"]), "{run}");
    assert_eq!(s.n, counts(&want["n"]), "{run}: n");
    assert_eq!(s.n_expert, counts(&want["n_expert"]), "{run}: n_expert");
    assert_eq!(u64::from(r.checkpoints), u(&want["checkpoints"]), "{run}");
    assert_eq!(r.transitions, u(&want["transitions"]), "{run}: transitions");
    assert_eq!(
        r.trailing_incomplete_transitions,
        u(&want["trailing_incomplete_transitions"]),
        "{run}: trailing"
    );
    assert_eq!(
        r.final_cursor.is_some(),
        want["final_checkpoint"].as_bool().unwrap(),
        "{run}"
    );
    let cycles: Vec<u64> = r.gaps.iter().flat_map(|g| g.lost_cycles.clone()).collect();
    assert_eq!(
        cycles,
        counts(&want["skipped_cycles"]),
        "{run}: skipped cycles"
    );
    let lost: u64 = r.gaps.iter().map(|g| g.lost_transitions).sum();
    assert_eq!(lost, u(&want["lost_transitions"]), "{run}: lost");
    let dropped: u64 = r.gaps.iter().map(|g| g.dropped_transitions).sum();
    assert_eq!(
        dropped,
        u(&want["dropped_fragment_transitions"]),
        "{run}: dropped transitions"
    );
    assert_eq!(r.dropped_episodes, u(&want["dropped_fragments"]), "{run}");
}

#[test]
fn regular_run() {
    check("regular");
}

#[test]
fn run_with_a_skipped_save() {
    // the save of cycle 4 was stepped over: checkpoint 4 holds cycle 5
    check("skipped");
    let s = build_from_replay_dir(
        &data().join("skipped"),
        &BuildConfig::new("Synthetic", 1),
        &mut |_| {},
    )
    .unwrap();
    let g = &s.replay.unwrap().gaps;
    assert_eq!((g.len(), g[0].before_checkpoint), (1, 4));
}

#[test]
fn run_with_a_skipped_save_before_the_final_checkpoint() {
    check("skipped_last");
}

#[test]
fn run_without_the_final_checkpoint() {
    check("no_final");
}
