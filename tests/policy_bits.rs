//! Bit-identity guard of the packed engine's policy outputs: the return
//! logits of the first pass, the action logits of the second pass and both
//! outputs of the fused second + next-first pass, on the committed fixtures
//! (`tiny`, `tiny-alt`), at the fixture's batch and at batch 1, for every
//! matmul kernel this CPU runs, compared bit for bit with
//! `tests/fixtures/policy-bits.txt`.
//!
//! A golden entry is keyed by the matmul kernel ([`mgdt_kernels::Kernel`]
//! name) and the instruction set the LayerNorm, softmax and attention run
//! on (`avx512`, `avx2` or `portable`: chosen from the CPU, not the
//! kernel), because both decide the bits. The committed file was recorded
//! on an AMD EPYC Zen 3 (AVX2 + FMA), so it holds `f32-avx2+avx2`,
//! `f32-portable+avx2`, `bf16-avx2+avx2`, `bf16-portable+avx2`,
//! `int8-avx2+avx2` and `int8-portable+avx2` (the two int8 entries are
//! equal: every int8 kernel gives the same bits); the AVX-512, VNNI and
//! AMX kernels, and every kernel on an AVX-512 or non-x86 CPU,
//! have no golden entry and are skipped with a message.
//!
//! Refactors of the engine must keep these bits; a change that means to
//! change a number (a new kernel, a new summation order) records the file
//! anew with `MGDT_BLESS_POLICY_BITS=1 cargo test --test policy_bits`
//! (which keeps the entries of other machines) and says so in its commit.

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;

use mgdt::{Inputs, Weights};
use mgdt_kernels::{cpu_features, Kernel};
use mtro_engine::mgdt_packed::PackedModel;

/// The instruction set of the element-wise and attention code on this CPU.
fn ops_isa() -> &'static str {
    let f = cpu_features();
    if f.avx512f && f.avx2_fma {
        "avx512"
    } else if f.avx2_fma {
        "avx2"
    } else {
        "portable"
    }
}

fn golden_path() -> PathBuf {
    common::fixture("policy-bits.txt")
}

/// `(key, fixture, batch, output)` -> bits.
type Golden = BTreeMap<(String, String, usize, String), Vec<u32>>;

fn read_golden() -> Golden {
    let Ok(text) = std::fs::read_to_string(golden_path()) else {
        return Golden::new();
    };
    let mut out = Golden::new();
    for (n, line) in text.lines().enumerate() {
        if line.starts_with('#') || line.trim().is_empty() {
            continue;
        }
        let mut f = line.split_whitespace();
        let mut next = || {
            f.next()
                .unwrap_or_else(|| panic!("{}:{}: short line", golden_path().display(), n + 1))
        };
        let key = next().to_string();
        let fixture = next().to_string();
        let batch: usize = next().trim_start_matches('b').parse().unwrap();
        let output = next().to_string();
        let bits = f
            .map(|h| u32::from_str_radix(h, 16).unwrap())
            .collect::<Vec<_>>();
        out.insert((key, fixture, batch, output), bits);
    }
    out
}

fn write_golden(g: &Golden) {
    let mut text = String::from(
        "# Policy outputs of the packed engine as f32 bit patterns (hex), written by\n\
         # tests/policy_bits.rs (MGDT_BLESS_POLICY_BITS=1). Line: <kernel>+<ops isa>\n\
         # <fixture> b<batch> <output> <bits...>.\n",
    );
    for ((key, fixture, batch, output), bits) in g {
        text.push_str(&format!("{key} {fixture} b{batch} {output}"));
        for b in bits {
            text.push_str(&format!(" {b:08x}"));
        }
        text.push('\n');
    }
    std::fs::write(golden_path(), text).unwrap();
}

fn bits(t: &candle_core::Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

/// Every policy output of `fixture` on `kernel`, by (batch, output).
fn outputs(fixture: &str, kernel: Kernel) -> Vec<((usize, String), Vec<u32>)> {
    let dir = common::fixture(fixture);
    let weights = Weights::load(dir.join("model.safetensors")).unwrap();
    let model = PackedModel::with_kernel(&weights, kernel, 2).unwrap();
    let c = model.config().clone();
    let cases = common::read(&dir.join("cases.safetensors"));
    let (obs, ret, act, rew) = (
        cases["observations"].u8(),
        cases["returns"].i32(),
        cases["actions"].i32(),
        cases["rewards"].f32(),
    );
    let (t, fl) = (c.window, c.frame_len());
    let n = cases["observations"].shape[0];
    let mut out = Vec::new();
    // The fixture's batch, and window 2 alone.
    for (lo, hi) in [(0, n), (2, 3)] {
        let b = hi - lo;
        let obs = &obs[lo * t * fl..hi * t * fl];
        let x = Inputs {
            batch: b,
            observations: obs,
            returns: &ret[lo * t..hi * t],
            actions: &act[lo * t..hi * t],
            rewards: &rew[lo * t..hi * t],
        };
        let frames_at = |ts: usize| -> Vec<u8> {
            obs.chunks_exact(t * fl)
                .flat_map(|w| w[ts * fl..(ts + 1) * fl].to_vec())
                .collect()
        };
        let first = model.first_pass(b, &frames_at(0)).unwrap();
        out.push((
            (b, "first.return_logits".into()),
            bits(&first.return_logits),
        ));
        let second = model.second_pass(&x, &first).unwrap();
        out.push(((b, "second.action_logits".into()), bits(&second)));
        let (fused, next) = model
            .second_pass_and_next_first(&x, &first, &frames_at(1))
            .unwrap();
        out.push(((b, "fused.action_logits".into()), bits(&fused)));
        out.push((
            (b, "fused.next_return_logits".into()),
            bits(&next.return_logits),
        ));
        model.recycle(first);
    }
    out
}

#[test]
fn policy_outputs_keep_their_bits() {
    let bless = std::env::var_os("MGDT_BLESS_POLICY_BITS").is_some();
    let mut golden = read_golden();
    let isa = ops_isa();
    let (mut compared, mut skipped) = (0usize, Vec::new());
    for kernel in Kernel::ALL {
        let key = format!("{}+{isa}", kernel.name());
        if let Err(why) = cpu_features().supports(kernel) {
            skipped.push(format!("{key} ({why})"));
            continue;
        }
        if !bless && !golden.keys().any(|k| k.0 == key) {
            skipped.push(format!("{key} (no golden entry recorded for it)"));
            continue;
        }
        for fixture in ["tiny", "tiny-alt"] {
            for ((batch, output), got) in outputs(fixture, kernel) {
                let id = (key.clone(), fixture.to_string(), batch, output);
                if bless {
                    golden.insert(id, got);
                    continue;
                }
                let want = golden
                    .get(&id)
                    .unwrap_or_else(|| panic!("no golden entry for {id:?}"));
                assert_eq!(want.len(), got.len(), "{id:?}: length");
                if let Some(i) = (0..got.len()).find(|&i| want[i] != got[i]) {
                    panic!(
                        "{id:?}: value {i} is {} ({:08x}), the golden file has {} ({:08x})",
                        f32::from_bits(got[i]),
                        got[i],
                        f32::from_bits(want[i]),
                        want[i]
                    );
                }
                compared += 1;
            }
        }
    }
    for s in &skipped {
        eprintln!("policy bits: skipped {s}");
    }
    if bless {
        write_golden(&golden);
        eprintln!("policy bits: wrote {}", golden_path().display());
        return;
    }
    eprintln!("policy bits: {compared} outputs compared bit for bit");
    if compared == 0 {
        eprintln!(
            "policy bits: no kernel of this CPU has a golden entry (recorded on AVX2 + FMA); nothing checked"
        );
    }
}
