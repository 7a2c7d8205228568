//! End-to-end tests of the `mtro-stats` binary on replay logs written in the
//! dataset's real format (`mtro_replay::testing`).

use std::path::Path;
use std::process::{Command, Output};

use mtro_replay::testing::write_replay_run;

fn mtro_stats(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mtro-stats"))
        .args(args)
        .output()
        .expect("mtro-stats runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Ten episodes with returns 0, 1, ..., 9 (each after 2 padding
/// transitions, 12 steps long), then 4 transitions of an unfinished one,
/// through a buffer of capacity 50 with a final checkpoint.
fn write_run(dir: &Path) -> u32 {
    let mut st = vec![];
    for ret in 0..10 {
        st.extend([(0.0f32, 0u8); 2]);
        for i in 0..12 {
            let r = if i < ret { 1.0 } else { 0.0 };
            st.push((r, u8::from(i == 11)));
        }
    }
    st.extend([(1.0, 0); 4]);
    write_replay_run(dir, &st, 50, true).unwrap()
}

#[test]
fn build_show_plot() {
    let d = tempfile::tempdir().unwrap();
    let logs = d.path().join("Pong/1/replay_logs");
    std::fs::create_dir_all(&logs).unwrap();
    let ckpts = write_run(&logs);
    assert_eq!(
        ckpts, 3,
        "10 x 14 + 4 = 144 transitions: checkpoints at 49, 99, then a final one"
    );
    let out = d.path().join("stats/Pong.json");
    let o = mtro_stats(&[
        "build",
        "--replay-dir",
        logs.to_str().unwrap(),
        "--game",
        "Pong",
        "--run",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--expert-fraction",
        "0.2",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let err = text(&o.stderr);
    assert!(
        err.contains("pass 1/2") && err.contains("checkpoint 3 of 3"),
        "{err}"
    );

    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["game"], "Pong");
    assert_eq!(v["episodes"], 10);
    let n: Vec<u64> = v["n"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    let ne: Vec<u64> = v["n_expert"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    // returns 0..9 are classes 20..29, one episode each; experts: the final 2 (8 and 9)
    let mut want = vec![0u64; 120];
    want[20..30].iter_mut().for_each(|c| *c = 1);
    assert_eq!(n, want);
    let mut want_e = vec![0u64; 120];
    want_e[28] = 1;
    want_e[29] = 1;
    assert_eq!(ne, want_e);
    assert_eq!(v["replay"]["trailing_incomplete_transitions"], 4);
    assert_eq!(v["sources"].as_array().unwrap().len(), 9);

    let o = mtro_stats(&["show", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let s = text(&o.stdout);
    assert!(s.contains("10 complete episodes"), "{s}");
    let row9 = s
        .lines()
        .find(|l| l.trim_start().starts_with("9 "))
        .expect("a row for return 9");
    assert!(row9.contains("1.0000"), "{row9}");
    let row3 = s
        .lines()
        .find(|l| l.trim_start().starts_with("3 "))
        .expect("a row for return 3");
    assert!(row3.contains("0.0000"), "{row3}");

    let png = d.path().join("fig/Pong.png");
    std::fs::create_dir_all(png.parent().unwrap()).unwrap();
    let o = mtro_stats(&[
        "plot",
        out.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), (3 * 480, 30 + 360));
    // each panel draws data in colour
    for p in 0..3 {
        let coloured = (p * 480..(p + 1) * 480)
            .flat_map(|x| (30..390).map(move |y| (x, y)))
            .filter(|&(x, y)| {
                let c = img.get_pixel(x, y).0;
                c[0] != c[1] || c[1] != c[2]
            })
            .count();
        assert!(coloured > 50, "panel {p} has {coloured} coloured pixels");
    }
}

fn expect_user_error(args: &[&str], needles: &[&str]) {
    let o = mtro_stats(args);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: expected {n:?} in: {err}");
    }
}

#[test]
fn errors_name_the_file_or_flag() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().to_str().unwrap();
    let out = d.path().join("s.json");
    let out = out.to_str().unwrap();
    expect_user_error(
        &[
            "build",
            "--replay-dir",
            &format!("{dir}/nope"),
            "--game",
            "Pong",
            "--out",
            out,
        ],
        &["--replay-dir", "nope"],
    );
    expect_user_error(
        &["build", "--replay-dir", dir, "--game", "Pong", "--out", out],
        &["no replay checkpoint", "$store$_reward_ckpt"],
    );
    write_run(d.path());
    std::fs::remove_file(d.path().join("$store$_terminal_ckpt.1.gz")).unwrap();
    expect_user_error(
        &["build", "--replay-dir", dir, "--game", "Pong", "--out", out],
        &["$store$_terminal_ckpt.1.gz", "missing"],
    );
    expect_user_error(
        &[
            "build",
            "--replay-dir",
            dir,
            "--game",
            "Pong",
            "--out",
            out,
            "--expert-fraction",
            "2",
        ],
        &["--expert-fraction", "[0, 1]"],
    );
    expect_user_error(&["show", &format!("{dir}/none.json")], &["none.json"]);
    let bad = d.path().join("bad.json");
    std::fs::write(&bad, "{ not json").unwrap();
    expect_user_error(&["show", bad.to_str().unwrap()], &["bad.json"]);
    expect_user_error(
        &["plot", bad.to_str().unwrap(), "--out", out],
        &["bad.json"],
    );
    expect_user_error(&["frobnicate"], &["frobnicate"]);
    assert!(!Path::new(out).exists(), "no output after a failed build");
}

#[test]
fn build_on_dopamine_logs_with_a_skipped_save_reports_the_gap() {
    // Logs written by dopamine-rl's own buffer where the save of cycle 4 was
    // stepped over (crates/replay/tests/data/make_dopamine_logs.py): the
    // build succeeds, counts what the generator counted, and says what it dropped.
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../replay/tests/data/dopamine");
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("expected.json")).unwrap())
            .unwrap();
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("s.json");
    let o = mtro_stats(&[
        "build",
        "--replay-dir",
        data.join("skipped").to_str().unwrap(),
        "--game",
        "Synthetic",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = text(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("warning: 64 transitions before checkpoint 4 are in no checkpoint")
            && err.contains("cycle [4]")
            && err.contains("dropped 2 episodes"),
        "{err}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["episodes"], want["skipped"]["episodes"]);
    assert_eq!(v["n"], want["skipped"]["n"]);
    let gaps = v["replay"]["gaps"].as_array().unwrap();
    assert_eq!(gaps.len(), 1);
    assert_eq!(gaps[0]["lost_cycles"], serde_json::json!([4]));
    assert_eq!(v["replay"]["dropped_episodes"], 2);
}
