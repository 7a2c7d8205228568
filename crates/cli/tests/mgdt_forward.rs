//! `mgdt-forward` on the committed fixture reproduces the NumPy reference's
//! logits (max abs error <= 1e-4), and bad inputs exit 2 with a message.

use std::path::{Path, PathBuf};
use std::process::Command;

use mtro_cli::tensors::{read_tensors, write_tensors, NamedTensor, TensorData};

const TOLERANCE: f32 = 1e-4;

fn fixture(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(p)
}

fn run(weights: &Path, inputs: &Path, output: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_mgdt-forward"))
        .arg("--weights")
        .arg(weights)
        .arg("--inputs")
        .arg(inputs)
        .arg("--output")
        .arg(output)
        .output()
        .unwrap()
}

fn f32s(t: &NamedTensor) -> &[f32] {
    match &t.data {
        TensorData::F32(v) => v,
        _ => panic!("{} is not f32", t.name),
    }
}

#[test]
fn reproduces_the_reference_logits() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["tiny", "tiny-alt"] {
        let out = dir.path().join(format!("{name}.safetensors"));
        let cases = fixture(&format!("{name}/cases.safetensors"));
        let o = run(&fixture(&format!("{name}/model.safetensors")), &cases, &out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let got = read_tensors(&out).unwrap();
        let want = read_tensors(&cases).unwrap();
        for head in ["return_logits", "action_logits", "reward_logits"] {
            let (g, w) = (got.get(head).unwrap(), want.get(head).unwrap());
            assert_eq!(g.shape, w.shape, "{name} {head}");
            let err = f32s(g)
                .iter()
                .zip(f32s(w))
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err <= TOLERANCE, "{name} {head}: max abs error {err}");
        }
    }
}

/// Writes the fixture's inputs with `edit` applied.
fn edited_inputs(dir: &Path, edit: impl FnOnce(&mut Vec<NamedTensor>)) -> PathBuf {
    let cases = read_tensors(&fixture("tiny/cases.safetensors")).unwrap();
    let mut t: Vec<NamedTensor> = ["observations", "returns", "actions", "rewards"]
        .iter()
        .map(|n| cases.get(n).unwrap().clone())
        .collect();
    edit(&mut t);
    let path = dir.join("in.safetensors");
    write_tensors(&path, &t).unwrap();
    path
}

fn expect_user_error(o: std::process::Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "stderr: {err}");
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "expected {n:?} in: {err}");
    }
}

#[test]
fn bad_inputs_exit_2_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let weights = fixture("tiny/model.safetensors");
    let out = d.join("out.safetensors");

    let p = edited_inputs(d, |t| t.retain(|x| x.name != "actions"));
    expect_user_error(run(&weights, &p, &out), &["actions", "missing"]);

    let p = edited_inputs(d, |t| {
        let r = t.iter_mut().find(|x| x.name == "returns").unwrap();
        let TensorData::I32(v) = &r.data else {
            unreachable!()
        };
        r.data = TensorData::F32(v.iter().map(|&x| x as f32).collect());
    });
    expect_user_error(run(&weights, &p, &out), &["returns", "I32", "F32"]);

    // T = 3 for a window-4 model.
    let p = edited_inputs(d, |t| {
        for x in t.iter_mut() {
            let b = x.shape[0];
            x.shape[1] = 3;
            let per = x.shape.iter().product::<usize>() / b;
            let keep = |n: usize| (0..b).flat_map(move |i| i * n * 4 / 3..i * n * 4 / 3 + n);
            x.data = match &x.data {
                TensorData::U8(v) => TensorData::U8(keep(per).map(|i| v[i]).collect()),
                TensorData::I32(v) => TensorData::I32(keep(per).map(|i| v[i]).collect()),
                TensorData::F32(v) => TensorData::F32(keep(per).map(|i| v[i]).collect()),
            };
        }
    });
    expect_user_error(
        run(&weights, &p, &out),
        &["observations", "window", "[11, 3, 84, 84, 1]"],
    );

    let p = edited_inputs(d, |t| {
        let a = t.iter_mut().find(|x| x.name == "actions").unwrap();
        if let TensorData::I32(v) = &mut a.data {
            v[5] = 18;
        }
    });
    expect_user_error(run(&weights, &p, &out), &["actions", "18"]);

    let good = fixture("tiny/cases.safetensors");
    expect_user_error(
        run(&d.join("none.safetensors"), &good, &out),
        &["--weights", "none.safetensors"],
    );
    std::fs::write(d.join("junk.safetensors"), b"junk").unwrap();
    expect_user_error(
        run(&weights, &d.join("junk.safetensors"), &out),
        &["--inputs", "junk.safetensors"],
    );
    expect_user_error(
        run(&weights, &good, &d.join("no/such/dir/out.safetensors")),
        &["--output", "out.safetensors"],
    );
}
