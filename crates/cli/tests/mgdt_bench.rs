//! `mgdt-bench` smoke tests: it runs the tiny model for two steps per (mode,
//! batch) and writes JSON with the documented keys and self-consistent
//! numbers (no time is asserted), `--save-random` writes weights it can load,
//! and bad flags exit 2 naming the flag.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

fn bench(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mgdt-bench"))
        .args(args)
        .output()
        .unwrap()
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// FLOPs of one tiny-model step per window, worked out by hand from the
/// architecture (d 128, attention width 128, MLP 512, 2 blocks, 2 heads of
/// 64, 36 patches of 14 x 14, window 4 x 39 tokens):
/// pass 1 runs the 36 patches of timestep 0; pass 2 runs slots 36..=153
/// minus the two dropped return tokens (slots 75 and 114) = 116 rows with
/// 36 cached keys in front (152 keys), and embeds 3 x 36 patches.
fn tiny_flops_by_hand() -> (f64, f64) {
    let per_row = 2.0 * (3.0 * 128.0 * 128.0 + 128.0 * 128.0 + 2.0 * 128.0 * 512.0);
    let last_one_row = 2.0 * (128.0 * 128.0 + 128.0 * 128.0 + 2.0 * 128.0 * 512.0);
    let kv_row = 2.0 * 2.0 * 128.0 * 128.0;
    let pass1 = 2.0 * 36.0 * 196.0 * 128.0
        + 36.0 * per_row
        + 36.0 * kv_row
        + last_one_row
        + 2.0 * 128.0 * 120.0;
    let pass2 = 2.0 * 108.0 * 196.0 * 128.0
        + 116.0 * per_row
        + 116.0 * kv_row
        + last_one_row
        + 2.0 * 128.0 * 18.0;
    let attn1 = 4.0 * 2.0 * 36.0 * 36.0 * 64.0 + 4.0 * 2.0 * 36.0 * 64.0;
    let attn2 = 4.0 * 2.0 * 116.0 * 152.0 * 64.0 + 4.0 * 2.0 * 152.0 * 64.0;
    (pass1 + pass2, attn1 + attn2)
}

#[test]
fn tiny_run_writes_the_documented_json() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench.json");
    let o = bench(&[
        "--weights",
        "random",
        "--random-size",
        "tiny",
        "--batch",
        "1,2",
        "--mode",
        "exact,fast,candle",
        "--steps",
        "2",
        "--warmup",
        "1",
        "--json",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("p50 ms") && stdout.contains("env-steps/s"),
        "{stdout}"
    );

    let j = read_json(&out);
    for key in [
        "machine",
        "cpu_features",
        "model",
        "flops_per_window",
        "results",
    ] {
        assert!(j.get(key).is_some(), "missing key {key} in {j}");
    }
    assert_eq!(j["model"]["config"]["d_model"], 128);
    let (matmul, attention) = tiny_flops_by_hand();
    let f = &j["flops_per_window"];
    assert!(
        (f["matmul"].as_f64().unwrap() - matmul).abs() < 1.0,
        "{f} vs {matmul}"
    );
    assert!(
        (f["attention"].as_f64().unwrap() - attention).abs() < 1.0,
        "{f} vs {attention}"
    );

    let results = j["results"].as_array().unwrap();
    assert_eq!(results.len(), 6, "3 modes x 2 batches");
    for r in results {
        let mode = r["mode"].as_str().unwrap();
        let kernel = r["kernel"].as_str().unwrap();
        match mode {
            "exact" => assert!(kernel.starts_with("f32-"), "{r}"),
            "fast" => assert!(kernel.starts_with("bf16-"), "{r}"),
            "candle" => assert_eq!(kernel, "candle"),
            m => panic!("unexpected mode {m}"),
        }
        let steps: Vec<f64> = r["step_ms"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(steps.len(), 2);
        assert!(steps.iter().all(|&t| t.is_finite() && t > 0.0), "{r}");
        let get = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));
        let (p50, p90, p99) = (get("p50_ms"), get("p90_ms"), get("p99_ms"));
        let lo = steps.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = steps.iter().cloned().fold(0.0, f64::max);
        // Nearest rank over 2 samples: p50 is the faster one, p90/p99 the slower.
        assert_eq!((p50, p90, p99), (lo, hi, hi), "{r}");
        let batch = r["batch"].as_f64().unwrap();
        let mean = (steps[0] + steps[1]) / 2.0;
        assert!((get("mean_ms") - mean).abs() < 1e-9 * mean);
        let eps = batch * 1e3 / mean;
        assert!((get("env_steps_per_s") - eps).abs() < 1e-6 * eps, "{r}");
        let gflop = batch * (matmul + attention) / 1e9;
        assert!((get("gflop_per_step") - gflop).abs() < 1e-9, "{r}");
        let rate = gflop * 1e3 / mean;
        assert!((get("gflops_per_s") - rate).abs() < 1e-6 * rate, "{r}");
        if cfg!(target_os = "linux") {
            assert!(get("peak_rss_mib") > 1.0, "{r}");
        }
    }
}

#[test]
fn save_random_writes_weights_it_can_time() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("w.safetensors");
    let o = bench(&[
        "--save-random",
        w.to_str().unwrap(),
        "--random-size",
        "tiny",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let loaded = mgdt::Weights::load(&w).unwrap();
    assert_eq!(loaded.config(), &mgdt::Config::tiny());
    let out = dir.path().join("b.json");
    let o = bench(&[
        "--weights",
        w.to_str().unwrap(),
        "--mode",
        "exact",
        "--steps",
        "1",
        "--json",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j = read_json(&out);
    assert_eq!(j["results"].as_array().unwrap().len(), 1);
    assert_eq!(j["model"]["source"].as_str().unwrap(), w.to_str().unwrap());
}

/// `--accuracy` compares the fast mode against the exact mode: the fast
/// numbers must differ (else the comparison says nothing) and stay within the
/// issue's KL bound on the action distribution.
#[test]
fn accuracy_reports_fast_against_exact() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a.json");
    let o = bench(&[
        "--weights",
        "random",
        "--random-size",
        "tiny",
        "--mode",
        "fast",
        "--steps",
        "1",
        "--accuracy",
        "12",
        "--json",
        out.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("fast vs exact on 12 windows"), "{stdout}");
    let a = &read_json(&out)["fast_vs_exact"];
    assert_eq!(a["windows"], 12);
    for key in ["max_abs_return_logit", "max_abs_action_logit"] {
        let v = a[key].as_f64().unwrap();
        assert!(v > 0.0 && v < 0.5, "{key} = {v}");
    }
    for key in ["max_kl_return", "max_kl_action", "max_kl_action_top50"] {
        let v = a[key].as_f64().unwrap();
        assert!((0.0..=1e-3).contains(&v), "{key} = {v}");
    }
}

#[test]
fn bad_flags_exit_2_naming_the_flag() {
    let cases: &[(&[&str], &str)] = &[
        (&["--weights", "random", "--batch", "0"], "--batch"),
        (&["--weights", "random", "--batch", "1,x"], "\"x\""),
        (&["--weights", "random", "--mode", "turbo"], "turbo"),
        (&["--weights", "random", "--mode", "exact,exact"], "twice"),
        (&["--weights", "random", "--steps", "0"], "--steps"),
        (&["--weights", "random", "--random-size", "huge"], "huge"),
        (
            &["--weights", "/no/such/file.safetensors"],
            "/no/such/file.safetensors",
        ),
        (&["--batch", "1"], "--weights"),
        (
            &["--weights", "Cargo.toml", "--random-size", "tiny"],
            "--random-size",
        ),
        (
            &[
                "--weights",
                "random",
                "--random-size",
                "tiny",
                "--json",
                "/no/such/dir/out.json",
            ],
            "--json",
        ),
    ];
    for (args, needle) in cases {
        let o = bench(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: expected {needle:?} in {err}"
        );
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

#[test]
fn a_file_that_is_not_weights_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path().join("junk.safetensors");
    std::fs::write(&w, b"not a safetensors file").unwrap();
    let o = bench(&["--weights", w.to_str().unwrap(), "--steps", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--weights") && err.contains("junk.safetensors"),
        "{err}"
    );
}
