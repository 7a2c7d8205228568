//! End-to-end tests of `mtro-run` on the real emulator with tiny models
//! (random and the converted tiny checkpoint), short episodes (`--max-steps`)
//! and statistics built by the `mtro-stats` binary from replay logs in the
//! dataset's real format.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use mtro_replay::testing::write_replay_run;
use serde_json::Value;

fn mtro_run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mtro-run"))
        .args(args)
        .output()
        .expect("mtro-run runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "status {:?}\nstderr:\n{}\nstdout:\n{}",
        o.status,
        text(&o.stderr),
        text(&o.stdout)
    );
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Statistics of `game` built by `mtro-stats build` from 20 replay episodes
/// with returns `i % 7` (expert: the final 20%, returns 2, 3, 4, 5).
fn build_stats(dir: &Path, game: &str) -> PathBuf {
    let logs = dir.join(format!("replay-{game}"));
    std::fs::create_dir_all(&logs).unwrap();
    let mut st = vec![];
    for i in 0..20 {
        let ret = i % 7;
        st.extend([(0.0f32, 0u8); 2]);
        for k in 0..8 {
            let r = if k < ret { 1.0 } else { 0.0 };
            st.push((r, u8::from(k == 7)));
        }
    }
    write_replay_run(&logs, &st, 64, true).unwrap();
    let out = dir.join("stats").join(format!("{game}.json"));
    let o = Command::new(env!("CARGO_BIN_EXE_mtro-stats"))
        .args([
            "build",
            "--replay-dir",
            s(&logs),
            "--game",
            game,
            "--out",
            s(&out),
            "--expert-fraction",
            "0.2",
        ])
        .output()
        .unwrap();
    ok(&o);
    out
}

fn lines(p: &Path) -> Vec<Value> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn row<'a>(summary: &'a Value, game: &str, strategy: &str) -> &'a Value {
    summary["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["game"] == game && r["strategy"] == strategy)
        .unwrap_or_else(|| panic!("no row {game}/{strategy}"))
}

const TINY: [&str; 4] = ["--weights", "random", "--random-size", "tiny"];

#[test]
fn two_games_two_strategies_writes_everything() {
    let d = tempfile::tempdir().unwrap();
    build_stats(d.path(), "Breakout");
    build_stats(d.path(), "Pong");
    let out = d.path().join("out");
    let trace = d.path().join("trace.jsonl");
    let mut args = vec![
        "--game",
        "Breakout,Pong",
        "--strategy",
        "mgdt,mtro",
        "--episodes",
        "2",
        "--max-steps",
        "40",
        "--batch",
        "2",
        "--stats",
    ];
    let stats_dir = d.path().join("stats");
    args.push(s(&stats_dir));
    args.extend(["--out", s(&out), "--trace", s(&trace)]);
    args.extend(["--record", "1", "--dump-frames", "1", "--plot"]);
    args.extend(TINY);
    let o = mtro_run(&args);
    ok(&o);
    let err = text(&o.stderr);
    let stdout = text(&o.stdout);
    assert!(
        err.contains("mean nothing") && stdout.contains("mean nothing"),
        "random weights say so: {err}\n{stdout}"
    );
    assert!(stdout.contains("| Breakout | mgdt | 2 |"), "{stdout}");

    // episodes.jsonl: 2 games x 2 strategies x 2 episodes
    let eps = lines(&out.join("episodes.jsonl"));
    assert_eq!(eps.len(), 8);
    for e in &eps {
        for f in [
            "game",
            "strategy",
            "episode",
            "seed",
            "score",
            "steps",
            "frames",
            "wall_time_s",
            "capped",
        ] {
            assert!(e.get(f).is_some(), "field {f} in {e}");
        }
        let steps = e["steps"].as_u64().unwrap();
        assert!((1..=40).contains(&steps), "{e}");
        assert_eq!(e["capped"].as_bool().unwrap(), steps == 40, "{e}");
        assert!(e["frames"].as_u64().unwrap() >= steps, "{e}");
        // the same episode index plays the same emulator seed under both strategies
        let ep = e["episode"].as_u64().unwrap();
        assert_eq!(
            e["seed"].as_u64().unwrap(),
            u64::from(rollout::episode_seed(0, ep))
        );
    }

    // summary.json: numbers recomputed by hand from the episode lines
    let sum = json(&out.join("summary.json"));
    assert!(sum["warning"].as_str().unwrap().contains("mean nothing"));
    assert_eq!(sum["rows"].as_array().unwrap().len(), 4);
    for (game, strategy) in [
        ("Breakout", "mgdt"),
        ("Breakout", "mtro"),
        ("Pong", "mgdt"),
        ("Pong", "mtro"),
    ] {
        let scores: Vec<f64> = eps
            .iter()
            .filter(|e| e["game"] == game && e["strategy"] == strategy)
            .map(|e| e["score"].as_f64().unwrap())
            .collect();
        assert_eq!(scores.len(), 2);
        let mean = (scores[0] + scores[1]) / 2.0;
        let r = row(&sum, game, strategy);
        assert_eq!(r["n"], 2);
        assert!((r["mean"].as_f64().unwrap() - mean).abs() < 1e-12);
        assert!((r["std"].as_f64().unwrap() - (scores[0] - scores[1]).abs() / 2.0).abs() < 1e-12);
        assert_eq!(r["min"].as_f64().unwrap(), scores[0].min(scores[1]));
        let g = rollout::games::lookup(game).unwrap();
        let (rs, hs) = (g.random_score.unwrap(), g.human_score.unwrap());
        assert!((r["hns"]["mean"].as_f64().unwrap() - (mean - rs) / (hs - rs)).abs() < 1e-12);
    }
    assert_eq!(row(&sum, "Breakout", "mgdt")["published"]["mean"], 246.32);
    assert_eq!(row(&sum, "Breakout", "mtro")["published"]["std"], 79.38);
    assert!(
        row(&sum, "Pong", "mgdt")["published"].is_null(),
        "Pong is held out of the paper's table"
    );
    assert_eq!(sum["aggregates"].as_array().unwrap().len(), 2);
    assert_eq!(sum["vs_mgdt"][0]["strategy"], "mtro");
    assert_eq!(sum["vs_mgdt"][0]["statistic"], "iqm");
    assert_eq!(sum["vs_mgdt"][0]["counts"]["games"], 2);
    assert_eq!(sum["vs_mgdt"][0]["published"]["improved"], 14);
    assert_eq!(sum["probability_of_improvement"][0]["over"], "mgdt");
    // BARP's alpha of every mtro episode longer than l steps is in the log
    // and, as mean and range, in the summary
    for e in eps.iter().filter(|e| e["strategy"] == "mtro") {
        let long = e["steps"].as_u64().unwrap() > 20;
        assert_eq!(e["alpha"].is_f64(), long, "{e}");
        if long {
            let (a, k) = (e["alpha"].as_f64().unwrap(), e["kl"].as_f64().unwrap());
            assert!((a - 1.0 - k).abs() < 1e-12, "{e}");
        }
    }
    assert!(eps
        .iter()
        .filter(|e| e["strategy"] == "mgdt")
        .all(|e| e["alpha"].is_null()));
    assert_eq!(
        sum["settings"]["stats"]["Breakout"]["file"],
        "Breakout.json"
    );
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("IQM") && md.contains("more than 10%"), "{md}");

    // the trace: one line per step of every episode, mtro.md's fields
    let tr = lines(&trace);
    let total_steps: u64 = eps.iter().map(|e| e["steps"].as_u64().unwrap()).sum();
    assert_eq!(tr.len() as u64, total_steps);
    let t0 = &tr[0];
    for f in [
        "game",
        "strategy",
        "episode",
        "step",
        "p_model",
        "p_target",
        "target_return",
        "alpha",
        "kl",
        "fallback",
        "p_action",
        "action",
        "ale_action",
        "reward",
        "done",
    ] {
        assert!(t0.get(f).is_some(), "trace field {f}");
    }
    assert_eq!(t0["p_model"].as_array().unwrap().len(), 120);
    assert_eq!(t0["p_action"].as_array().unwrap().len(), 18);
    // BARP: mtro's alpha is set after step l = 20
    let mtro21 = tr
        .iter()
        .find(|t| t["strategy"] == "mtro" && t["step"] == 21)
        .expect("an mtro episode of more than 20 steps");
    assert!(mtro21["alpha"].as_f64().unwrap() >= 1.0);
    assert!(mtro21["kl"].is_number());

    // --dump-frames 1: the exact model frames of episode 0, step 000000 = after reset
    for strategy in ["mgdt", "mtro"] {
        let dir = out.join(format!("frames/Breakout-{strategy}-0"));
        let steps = eps
            .iter()
            .find(|e| e["game"] == "Breakout" && e["strategy"] == strategy && e["episode"] == 0)
            .unwrap()["steps"]
            .as_u64()
            .unwrap();
        let n = std::fs::read_dir(&dir).unwrap().count() as u64;
        assert_eq!(n, steps + 1, "{}", dir.display());
        let last = image::open(dir.join(format!("{steps:06}.png"))).unwrap();
        assert_eq!((last.width(), last.height()), (84, 84));
        assert!(matches!(last, image::DynamicImage::ImageLuma8(_)));
    }
    assert!(
        !out.join("frames/Breakout-mgdt-1").exists(),
        "only episode 0"
    );
    let f0 = image::open(out.join("frames/Breakout-mgdt-0/000000.png"))
        .unwrap()
        .to_luma8();
    let mut env = rollout::AtariEnv::new(
        rollout::games::lookup("Breakout").unwrap(),
        &rollout::EnvConfig::default(),
    )
    .unwrap();
    let reset = env.reset(rollout::episode_seed(0, 0)).unwrap();
    assert_eq!(
        f0.as_raw(),
        &reset,
        "frame 000000 is the model's first frame"
    );

    // --record 1: a GIF per game x strategy for episode 0, one frame per step + reset
    use image::AnimationDecoder;
    let gif = out.join("videos/Pong-mtro-0.gif");
    let frames = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(
        std::fs::File::open(&gif).unwrap(),
    ))
    .unwrap()
    .into_frames()
    .collect_frames()
    .unwrap();
    let steps = eps
        .iter()
        .find(|e| e["game"] == "Pong" && e["strategy"] == "mtro" && e["episode"] == 0)
        .unwrap()["steps"]
        .as_u64()
        .unwrap();
    assert_eq!(frames.len() as u64, steps + 1);
    assert_eq!(
        frames[0].buffer().dimensions(),
        (160, 210 + mtro_cli::run::media::SCORE_BAND)
    );
    assert!(!out.join("videos/Pong-mtro-1.gif").exists());
    assert!(!out.join(".partial").exists(), "scratch folder cleaned up");

    // --plot
    for f in [
        "scores",
        "hns",
        "interval-estimates",
        "probability-of-improvement",
        "performance-profile",
        "figure2-model-vs-offline",
        "figure3-target-at-step1",
        "target-returns-Breakout-mtro",
        "target-returns-Pong-mgdt",
    ] {
        let img = image::open(out.join(format!("plots/{f}.png"))).unwrap();
        assert!(img.width() > 300, "{f}");
        let svg = std::fs::read_to_string(out.join(format!("plots/{f}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{f}");
        let csv = std::fs::read_to_string(out.join(format!("plots/{f}.csv"))).unwrap();
        assert!(
            csv.starts_with("panel,series,x,label,y,low,high\n") && csv.lines().count() > 1,
            "{f}"
        );
    }
    // Figure 2 draws N(R) / N_total of the statistics next to each strategy's p_model
    let fig2 = std::fs::read_to_string(out.join("plots/figure2-model-vs-offline.csv")).unwrap();
    for series in ["N(R) / N_total (offline)", "mgdt", "mtro"] {
        assert!(fig2.contains(&format!("Breakout,{series},")), "{series}");
    }
}

/// The converted tiny checkpoint runs end to end in exact and in int8 mode,
/// and the settings record the precision.
#[test]
fn converted_tiny_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let w = workspace_root().join("tests/fixtures/tiny/model.safetensors");
    for precision in ["f32", "int8"] {
        let out = d.path().join(precision);
        let o = mtro_run(&[
            "--game",
            "Pong",
            "--strategy",
            "mgdt",
            "--episodes",
            "2",
            "--max-steps",
            "30",
            "--precision",
            precision,
            "--weights",
            s(&w),
            "--out",
            s(&out),
        ]);
        ok(&o);
        assert!(!text(&o.stdout).contains("mean nothing"));
        let sum = json(&out.join("summary.json"));
        assert!(sum["warning"].is_null());
        assert_eq!(sum["settings"]["weights"]["file"], "model.safetensors");
        assert_eq!(sum["settings"]["precision"], precision);
        assert_eq!(row(&sum, "Pong", "mgdt")["n"], 2);
        assert_eq!(lines(&out.join("episodes.jsonl")).len(), 2);
    }
}

/// Removes the fields of a summary that legitimately differ between runs
/// (none today: the summary holds no timing), then compares.
fn same_summary(a: &Path, b: &Path) {
    let (a, b) = (json(a), json(b));
    assert_eq!(a, b);
}

#[test]
fn shards_merge_and_resume_equal_one_run() {
    let d = tempfile::tempdir().unwrap();
    let stats = build_stats(d.path(), "Boxing");
    let base: Vec<String> = [
        "--game",
        "Boxing",
        "--strategy",
        "mgdt,mtro",
        "--episodes",
        "3",
        "--max-steps",
        "50",
        "--batch",
        "2",
        "--stats",
        s(&stats),
    ]
    .iter()
    .map(|x| x.to_string())
    .chain(TINY.iter().map(|x| x.to_string()))
    .collect();
    let with = |extra: &[&str]| -> Output {
        let mut a: Vec<&str> = base.iter().map(String::as_str).collect();
        a.extend(extra);
        mtro_run(&a)
    };
    let single = d.path().join("single");
    ok(&with(&["--out", s(&single)]));
    let shard0 = d.path().join("s0");
    let shard1 = d.path().join("s1");
    ok(&with(&["--out", s(&shard0), "--shard", "0/2"]));
    ok(&with(&["--out", s(&shard1), "--shard", "1/2"]));
    // item k = (strategy, episode) in order: shard 0 gets items 0, 2, 4
    let s0: Vec<(String, u64)> = lines(&shard0.join("episodes.jsonl"))
        .iter()
        .map(|e| {
            (
                e["strategy"].as_str().unwrap().to_string(),
                e["episode"].as_u64().unwrap(),
            )
        })
        .collect();
    let mut s0s = s0.clone();
    s0s.sort();
    assert_eq!(
        s0s,
        [
            ("mgdt".to_string(), 0),
            ("mgdt".to_string(), 2),
            ("mtro".to_string(), 1)
        ]
    );

    // report checks completeness against the work list of run.json
    let part = d.path().join("part");
    let o = mtro_run(&["report", s(&shard0), "--out", s(&part)]);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("3 of the 6 work items") && err.contains("shard 1/2: 3"),
        "{err}"
    );
    assert!(err.contains("Boxing / mgdt / episode 1"), "{err}");
    assert!(!part.join("summary.json").exists(), "nothing written");
    let o = mtro_run(&["report", s(&shard0), "--out", s(&part), "--allow-partial"]);
    ok(&o);
    assert_eq!(lines(&part.join("episodes.jsonl")).len(), 3);

    // report: shard0 twice (identical duplicates count once) + shard1
    let merged = d.path().join("merged");
    let o = mtro_run(&[
        "report",
        s(&shard0),
        s(&shard1),
        s(&shard0),
        "--out",
        s(&merged),
        "--plot",
    ]);
    ok(&o);
    same_summary(&single.join("summary.json"), &merged.join("summary.json"));
    assert_eq!(lines(&merged.join("episodes.jsonl")).len(), 6);
    assert!(merged.join("plots/hns.png").exists());

    // a conflicting duplicate is an error
    let bad = d.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::copy(shard0.join("run.json"), bad.join("run.json")).unwrap();
    let mut first = lines(&shard0.join("episodes.jsonl"))[0].clone();
    first["score"] = Value::from(first["score"].as_f64().unwrap() + 1.0);
    std::fs::write(bad.join("episodes.jsonl"), format!("{first}\n")).unwrap();
    let o = mtro_run(&[
        "report",
        s(&shard0),
        s(&bad),
        "--out",
        s(&d.path().join("m2")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o.stderr).contains("conflicting"),
        "{}",
        text(&o.stderr)
    );
    // shards run with other settings are refused
    let other = d.path().join("other");
    ok(&with(&[
        "--out",
        s(&other),
        "--shard",
        "1/2",
        "--seed",
        "5",
    ]));
    let o = mtro_run(&[
        "report",
        s(&shard0),
        s(&other),
        "--out",
        s(&d.path().join("m3")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o.stderr).contains("seed"), "{}", text(&o.stderr));

    // resume: an interrupted copy of the single run (2.5 lines), continued
    let resumed = d.path().join("resumed");
    std::fs::create_dir_all(&resumed).unwrap();
    std::fs::copy(single.join("run.json"), resumed.join("run.json")).unwrap();
    let full = std::fs::read(single.join("episodes.jsonl")).unwrap();
    let nl: Vec<usize> = full
        .iter()
        .enumerate()
        .filter(|(_, &b)| b == b'\n')
        .map(|(i, _)| i)
        .collect();
    let cut = nl[1] + 1 + (nl[2] - nl[1]) / 2;
    std::fs::write(resumed.join("episodes.jsonl"), &full[..cut]).unwrap();
    let o = with(&["--out", s(&resumed)]);
    assert_eq!(o.status.code(), Some(2), "no --resume: refused");
    assert!(text(&o.stderr).contains("--resume"));
    let o = with(&["--out", s(&resumed), "--resume"]);
    ok(&o);
    let err = text(&o.stderr);
    assert!(
        err.contains("2 of this invocation's 6 episodes already done"),
        "{err}"
    );
    assert!(err.contains("partial last line"), "{err}");
    assert_eq!(lines(&resumed.join("episodes.jsonl")).len(), 6);
    same_summary(&single.join("summary.json"), &resumed.join("summary.json"));
    // resuming with other settings is refused
    let o = with(&["--out", s(&resumed), "--resume", "--kappa", "3"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o.stderr).contains("kappa"), "{}", text(&o.stderr));
    // ... and so are statistics with other contents under the same name
    // (the same numbers, even: the file's SHA-256 is what run.json keeps)
    let mut bytes = std::fs::read(&stats).unwrap();
    bytes.extend_from_slice(b"\n\n");
    std::fs::write(&stats, bytes).unwrap();
    let o = with(&["--out", s(&resumed), "--resume"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o.stderr).contains("other contents (SHA-256"),
        "{}",
        text(&o.stderr)
    );
    let o = mtro_run(&[
        "report",
        s(&shard0),
        s(&resumed),
        "--out",
        s(&d.path().join("m4")),
    ]);
    assert_eq!(o.status.code(), Some(0), "same stats file at run time");
}

/// SIGINT and SIGTERM stop the run at the next step with 128 + the
/// signal's number; the folder resumes to all episodes (the snapshot taken
/// at the stop continues the episode in flight).
fn interrupt_leaves_a_resumable_folder(signal: &str, code: i32) {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out");
    let args = [
        "--game",
        "Pong",
        "--strategy",
        "mgdt",
        "--episodes",
        "12",
        "--max-steps",
        "80",
        "--batch",
        "1",
        "--weights",
        "random",
        "--out",
        s(&out),
    ];
    let child = Command::new(env!("CARGO_BIN_EXE_mtro-run"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = out.join("episodes.jsonl");
    let t0 = Instant::now();
    while std::fs::read(&log).map_or(0, |b| b.len()) == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no episode finished"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let st = Command::new("kill")
        .args([signal, &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let o = child.wait_with_output().unwrap();
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(code), "{err}");
    assert!(err.contains("--resume"), "{err}");
    let bytes = std::fs::read(&log).unwrap();
    assert_eq!(bytes.last(), Some(&b'\n'), "only complete lines");
    let before = lines(&log);
    assert!(!before.is_empty() && before.len() < 12, "{}", before.len());
    assert!(out.join("summary.json").exists(), "partial summary written");
    assert!(
        out.join("inflight/checkpoint.bin").exists(),
        "the episode in flight was saved"
    );

    let mut a: Vec<&str> = args.to_vec();
    a.push("--resume");
    let o = mtro_run(&a);
    ok(&o);
    assert!(
        text(&o.stderr).contains("1 continued from their saved step"),
        "{}",
        text(&o.stderr)
    );
    let after = lines(&log);
    assert_eq!(after.len(), 12);
    assert_eq!(&after[..before.len()], &before[..], "earlier lines kept");
    let mut eps: Vec<u64> = after
        .iter()
        .map(|e| e["episode"].as_u64().unwrap())
        .collect();
    eps.sort_unstable();
    assert_eq!(eps, (0..12).collect::<Vec<_>>());
    assert!(
        !out.join("inflight").exists(),
        "checkpoint removed when done"
    );
}

#[test]
fn sigint_exits_130_and_resumes() {
    interrupt_leaves_a_resumable_folder("-INT", 130);
}

#[test]
fn sigterm_exits_143_and_resumes() {
    interrupt_leaves_a_resumable_folder("-TERM", 143);
}

/// A failure after the input was accepted (here: the trace's disk is full)
/// is a runtime failure: exit status 1, not 2.
#[test]
fn runtime_failures_exit_1() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out");
    let mut a = vec![
        "--game",
        "Pong",
        "--strategy",
        "mgdt",
        "--episodes",
        "1",
        "--max-steps",
        "30",
        "--trace",
        "/dev/full",
        "--out",
        s(&out),
    ];
    a.extend(TINY);
    let o = mtro_run(&a);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("trace") && !err.contains("panicked"), "{err}");
}

/// A folder another process is writing (it holds the flock) is refused
/// with exit 2 before anything is written.
#[test]
fn a_locked_output_folder_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let lock = mtro_cli::FolderLock::acquire(&out, "test").unwrap();
    let mut a = vec!["--game", "Pong", "--strategy", "mgdt", "--out", s(&out)];
    a.extend(TINY);
    user_error(&a, &["another process", ".mtro.lock"], Some(&out));
    assert!(!out.join("run.json").exists());
    drop(lock);
    a.extend(["--episodes", "1", "--max-steps", "5"]);
    ok(&mtro_run(&a));
}

/// The episodes.jsonl records without their wall time, sorted.
fn outcomes(p: &Path) -> Vec<Value> {
    let mut v: Vec<Value> = lines(p)
        .into_iter()
        .map(|mut e| {
            e.as_object_mut().unwrap().remove("wall_time_s");
            e
        })
        .collect();
    v.sort_by_key(|e| e.to_string());
    v
}

/// The trace's lines, sorted (their order depends on the batch).
fn sorted_lines(p: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    v.sort();
    v
}

/// One batch serves every game and strategy of the run, and the outcome
/// does not depend on what else is in the batch: batch 1 and batch 5 give
/// the same episodes and the same trace, to the bit.
#[test]
fn mixed_batches_do_not_change_episodes() {
    let d = tempfile::tempdir().unwrap();
    build_stats(d.path(), "Breakout");
    build_stats(d.path(), "Pong");
    let stats = d.path().join("stats");
    let run = |batch: &str| {
        let out = d.path().join(format!("b{batch}"));
        let trace = d.path().join(format!("b{batch}.jsonl"));
        let mut a = vec![
            "--game",
            "Breakout,Pong",
            "--strategy",
            "mgdt,mtro",
            "--episodes",
            "2",
            "--max-steps",
            "40",
            "--batch",
            batch,
            "--stats",
            s(&stats),
            "--out",
            s(&out),
            "--trace",
            s(&trace),
        ];
        a.extend(TINY);
        ok(&mtro_run(&a));
        (outcomes(&out.join("episodes.jsonl")), sorted_lines(&trace))
    };
    let (e1, t1) = run("1");
    let (e5, t5) = run("5");
    assert_eq!(e1.len(), 8);
    assert_eq!(e1, e5);
    assert!(t1 == t5, "traces differ between batch 1 and batch 5");
}

/// A run killed with SIGKILL at random moments and resumed several times
/// writes the same episodes (scores, steps, frames, lives, fallbacks), the
/// same trace lines and the same recordings (GIFs, model-frame PNGs) as one
/// uninterrupted run: every in-flight episode continues from its last
/// snapshot, emulator, sticky-action draws, window, strategy state, random
/// draws and recordings included.
#[test]
fn sigkill_and_resume_equal_an_uninterrupted_run() {
    let d = tempfile::tempdir().unwrap();
    build_stats(d.path(), "Boxing");
    let stats = d.path().join("stats");
    let args = |out: &Path, trace: &Path| -> Vec<String> {
        let mut a: Vec<String> = [
            "--game",
            "Boxing,Pong",
            "--strategy",
            "mgdt,mtro-no-derd",
            "--episodes",
            "2",
            "--max-steps",
            "150",
            "--batch",
            "3",
            "--snapshot-every",
            "7",
            "--seed",
            "4",
            "--sticky-actions",
            "--record",
            "1",
            "--dump-frames",
            "1",
            "--stats",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        a.push(s(&stats).into());
        a.extend([
            "--out".into(),
            s(out).into(),
            "--trace".into(),
            s(trace).into(),
        ]);
        a.extend(TINY.iter().map(|x| x.to_string()));
        a
    };
    build_stats(d.path(), "Pong");
    let (whole, whole_trace) = (d.path().join("whole"), d.path().join("whole.jsonl"));
    let a = args(&whole, &whole_trace);
    ok(&mtro_run(&a.iter().map(String::as_str).collect::<Vec<_>>()));

    let (cut, cut_trace) = (d.path().join("cut"), d.path().join("cut.jsonl"));
    let mut a = args(&cut, &cut_trace);
    a.push("--resume".into());
    // Each process is killed a pseudo-random 0-400 ms after its first
    // snapshot (a fixed LCG: reproducible; waiting for the snapshot keeps
    // the test meaningful on a loaded machine, where start-up alone can
    // take seconds).
    let ck = cut.join("inflight/checkpoint.bin");
    let mtime = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let mut x = 0x5eed_u64;
    let mut kills = 0;
    for _ in 0..3 {
        x = x
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        let extra = Duration::from_millis((x >> 33) % 400);
        let before = mtime(&ck);
        let mut child = Command::new(env!("CARGO_BIN_EXE_mtro-run"))
            .args(&a)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        while mtime(&ck) == before && child.try_wait().unwrap().is_none() {
            assert!(t0.elapsed() < Duration::from_secs(180), "no snapshot");
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(extra);
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap(); // SIGKILL
            kills += 1;
        }
        child.wait().unwrap();
    }
    assert!(kills >= 2, "the run ended before it could be killed");
    ok(&mtro_run(&a.iter().map(String::as_str).collect::<Vec<_>>()));
    assert_eq!(
        outcomes(&cut.join("episodes.jsonl")),
        outcomes(&whole.join("episodes.jsonl"))
    );
    assert!(
        sorted_lines(&cut_trace) == sorted_lines(&whole_trace),
        "the trace of the killed and resumed run differs"
    );
    same_summary(&whole.join("summary.json"), &cut.join("summary.json"));
    let (a, b) = (media_files(&whole), media_files(&cut));
    assert_eq!(a.iter().filter(|(p, _)| p.ends_with(".gif")).count(), 4);
    assert_eq!(
        a.iter().map(|(p, _)| p).collect::<Vec<_>>(),
        b.iter().map(|(p, _)| p).collect::<Vec<_>>()
    );
    for ((p, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{p} differs in the killed and resumed run");
    }
    assert!(!cut.join(".partial").exists(), "scratch folder cleaned up");
}

/// Every file under `DIR/videos` and `DIR/frames`, by relative path.
fn media_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v = Vec::new();
    let mut stack = vec![dir.join("videos"), dir.join("frames")];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                v.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    v.sort();
    v
}

/// Asserts a user error: exit 2, one paragraph naming `needles`, and no
/// episode written.
fn user_error(args: &[&str], needles: &[&str], out: Option<&Path>) {
    let o = mtro_run(args);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one paragraph: {err}");
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: {n:?} not in {err}");
    }
    if let Some(out) = out {
        assert!(
            !out.join("episodes.jsonl").exists(),
            "no episode before the error"
        );
    }
}

#[test]
fn errors_before_any_episode() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out");
    let o = s(&out);
    let mut base = vec!["--episodes", "1", "--max-steps", "5", "--out", o];
    base.extend(TINY);
    let with = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = base.iter().map(|x| x.to_string()).collect();
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let run = |extra: &[&str], needles: &[&str]| {
        let v = with(extra);
        let a: Vec<&str> = v.iter().map(String::as_str).collect();
        user_error(&a, needles, Some(&out));
    };

    run(
        &["--game", "Breakot", "--strategy", "mgdt"],
        &["Breakot", "Breakout"],
    );
    run(
        &["--game", "Pong", "--strategy", "mtr0"],
        &["mtr0", "mgdt", "mtro-no-barp", "notebook"],
    );
    // no statistics: the mtro-stats command and the mgdt hint
    let nostats = d.path().join("nostats");
    run(
        &[
            "--game",
            "Pong",
            "--strategy",
            "mtro",
            "--stats",
            s(&nostats),
        ],
        &[
            "mtro-stats build",
            "--game Pong",
            "Pong.json",
            "--strategy mgdt",
        ],
    );
    // statistics of another game
    let pong = build_stats(d.path(), "Pong");
    run(
        &[
            "--game",
            "Breakout",
            "--strategy",
            "mtro",
            "--stats",
            s(&pong),
        ],
        &["Pong", "Breakout", "Pong.json"],
    );
    // a statistics file for several games
    run(
        &[
            "--game",
            "Pong,Breakout",
            "--strategy",
            "naive",
            "--stats",
            s(&pong),
        ],
        &["one game", "folder"],
    );
    // unwritable --out (a path below a regular file: refused even for root)
    let file = d.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let below = file.join("out");
    user_error(
        &[
            "--game",
            "Pong",
            "--strategy",
            "mgdt",
            "--out",
            s(&below),
            "--weights",
            "random",
        ],
        &["--out", "a-file"],
        None,
    );
    // weights: missing default (in a folder without weights/)
    let o2 = Command::new(env!("CARGO_BIN_EXE_mtro-run"))
        .current_dir(d.path())
        .args(["--game", "Pong", "--strategy", "mgdt", "--out", "o2"])
        .output()
        .unwrap();
    let err = text(&o2.stderr);
    assert_eq!(o2.status.code(), Some(2), "{err}");
    for n in [
        "weights/mgdt-200m.safetensors",
        "curl -L -o weights/checkpoint_38274228.pkl",
        "python3 tools/convert_checkpoint.py",
        "--weights random",
    ] {
        assert!(err.contains(n), "{n}: {err}");
    }
    assert!(!d.path().join("o2/episodes.jsonl").exists());
    // corrupted and truncated safetensors
    let garbage = d.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"not a safetensors file at all").unwrap();
    let tiny =
        std::fs::read(workspace_root().join("tests/fixtures/tiny/model.safetensors")).unwrap();
    let truncated = d.path().join("truncated.safetensors");
    std::fs::write(&truncated, &tiny[..tiny.len() / 2]).unwrap();
    for w in [&garbage, &truncated] {
        let a = [
            "--game",
            "Pong",
            "--strategy",
            "mgdt",
            "--out",
            o,
            "--weights",
            s(w),
        ];
        user_error(&a, &[s(w), "--weights"], Some(&out));
    }
    // weights whose config does not fit: 3-channel frames; 100 return classes vs 120 in the stats
    let mut rgb = mgdt::Config::tiny();
    rgb.image_channels = 3;
    let rgb_path = d.path().join("rgb.safetensors");
    mgdt::Weights::random(&rgb, 0)
        .unwrap()
        .save(&rgb_path)
        .unwrap();
    let a = [
        "--game",
        "Pong",
        "--strategy",
        "mgdt",
        "--out",
        o,
        "--weights",
        s(&rgb_path),
    ];
    user_error(&a, &["rgb.safetensors", "84 x 84"], Some(&out));
    let mut grid = mgdt::Config::tiny();
    grid.num_returns = 100;
    let grid_path = d.path().join("grid100.safetensors");
    mgdt::Weights::random(&grid, 0)
        .unwrap()
        .save(&grid_path)
        .unwrap();
    let a = [
        "--game",
        "Pong",
        "--strategy",
        "mtro",
        "--out",
        o,
        "--weights",
        s(&grid_path),
        "--stats",
        s(&pong),
    ];
    user_error(
        &a,
        &["grid100.safetensors", "Pong.json", "100", "120"],
        Some(&out),
    );
    // bad numbers
    run(
        &["--game", "Pong", "--strategy", "mgdt", "--batch", "0"],
        &["--batch"],
    );
    run(
        &["--game", "Pong", "--strategy", "mtro", "--barp-steps", "0"],
        &["barp_steps"],
    );
    run(
        &["--game", "Pong", "--strategy", "fixed"],
        &["--fixed-initial-return"],
    );
}

/// The "Done when" commands: 50 full Breakout episodes (up to
/// 27,000 steps each) with a random tiny model, with `mgdt` and with `mtro`
/// on statistics built by `mtro-stats`. About 1.5 minutes each on 2 cores:
/// run with `cargo test -p mtro-cli --test mtro_run -- --ignored`.
#[test]
#[ignore]
fn done_when_breakout_50_episodes() {
    let d = tempfile::tempdir().unwrap();
    let stats = build_stats(d.path(), "Breakout");
    for strategy in ["mgdt", "mtro"] {
        let out = d.path().join(strategy);
        let t = Instant::now();
        let mut a = vec![
            "--game",
            "Breakout",
            "--episodes",
            "50",
            "--weights",
            "random",
            "--random-size",
            "tiny",
            "--strategy",
            strategy,
            "--out",
            s(&out),
        ];
        if strategy == "mtro" {
            a.extend(["--stats", s(&stats)]);
        }
        ok(&mtro_run(&a));
        eprintln!(
            "50 Breakout episodes with {strategy}: {:.1} s",
            t.elapsed().as_secs_f64()
        );
        let sum = json(&out.join("summary.json"));
        assert_eq!(row(&sum, "Breakout", strategy)["n"], 50);
        assert!(out.join("summary.md").exists());
    }
}

/// A misspelt precision is refused (exit 2) naming the flag and the values.
#[test]
fn an_unknown_precision_is_refused() {
    let bad = mtro_run(&["--game", "Pong", "--precision", "int4"]);
    assert_eq!(bad.status.code(), Some(2));
    let err = text(&bad.stderr);
    assert!(err.contains("--precision") && err.contains("int8"), "{err}");
}
