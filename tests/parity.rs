//! Parity of the Rust engine with the independent NumPy reference
//! (`tools/reference/mgdt_ref.py`): the committed fixtures hold a tiny model
//! converted by `tools/convert_checkpoint.py` and the reference's logits for
//! a batch of windows (see `tests/fixtures/*/README.md` for the cases):
//! `tiny` (the released layout, small), `tiny-alt` (other shapes) and
//! `tiny-noreward` (a model without a reward head).
//!
//! Tolerance: max abs difference <= 1e-4 on every logit (the spec's bound
//! for f32 against the reference; the reference computes in f64).

mod common;

use common::{fixture, max_abs_diff, read};
use mgdt::{Inputs, MultiGameDecisionTransformer, Outputs, Weights};
use mtro_engine::mgdt_packed::{FirstPass, PackedModel};
use mtro_engine::{MatmulBackend, Precision};

const TOLERANCE: f32 = 1e-4;

/// The candle reference or the packed engine.
enum Model {
    Reference(Box<MultiGameDecisionTransformer>),
    Packed(Box<PackedModel>),
}

impl Model {
    fn config(&self) -> &mgdt::Config {
        match self {
            Model::Reference(m) => m.config(),
            Model::Packed(m) => m.config(),
        }
    }

    fn forward(&self, x: &Inputs<'_>) -> mgdt::Result<Outputs> {
        match self {
            Model::Reference(m) => m.forward(x),
            Model::Packed(m) => m.forward(x),
        }
    }

    /// The packed engine (the policy passes exist only there).
    fn packed(&self) -> &PackedModel {
        match self {
            Model::Packed(m) => m,
            Model::Reference(_) => panic!("the policy passes run on the packed engine"),
        }
    }
}

struct Case {
    model: Model,
    batch: usize,
    observations: Vec<u8>,
    returns: Vec<i32>,
    actions: Vec<i32>,
    rewards: Vec<f32>,
    expected: std::collections::HashMap<String, common::Array>,
}

/// The exact packed engine.
const PACKED: MatmulBackend = MatmulBackend::Packed {
    precision: Precision::F32,
    threads: 0,
};

/// Both exact backends: the candle reference and the packed f32 kernels.
const EXACT: [MatmulBackend; 2] = [MatmulBackend::Candle, PACKED];

fn load(name: &str, backend: MatmulBackend) -> Case {
    let dir = fixture(name);
    let weights = Weights::load(dir.join("model.safetensors")).expect("fixture weights load");
    let model = match backend {
        MatmulBackend::Candle => Model::Reference(Box::new(
            MultiGameDecisionTransformer::new(&weights).unwrap(),
        )),
        MatmulBackend::Packed { precision, threads } => Model::Packed(Box::new(
            PackedModel::new(&weights, precision, threads).unwrap(),
        )),
    };
    let cases = read(&dir.join("cases.safetensors"));
    let obs = &cases["observations"];
    Case {
        model,
        batch: obs.shape[0],
        observations: obs.u8(),
        returns: cases["returns"].i32(),
        actions: cases["actions"].i32(),
        rewards: cases["rewards"].f32(),
        expected: cases,
    }
}

impl Case {
    /// Timestep `ts`'s frame of every window, `[B, H, W, C]`.
    fn frames_at(&self, ts: usize) -> Vec<u8> {
        let c = self.model.config();
        let (t, fl) = (c.window, c.frame_len());
        self.observations
            .chunks_exact(t * fl)
            .flat_map(|w| w[ts * fl..(ts + 1) * fl].to_vec())
            .collect()
    }

    /// The reference's action logits of every window's last timestep, `[B, A]`.
    fn expected_last_actions(&self) -> Vec<f32> {
        let c = self.model.config();
        let (t, a) = (c.window, c.num_actions);
        let want = self.expected["action_logits"].f32();
        (0..self.batch)
            .flat_map(|i| want[(i * t + t - 1) * a..(i * t + t) * a].to_vec())
            .collect()
    }

    fn inputs(&self) -> Inputs<'_> {
        Inputs {
            batch: self.batch,
            observations: &self.observations,
            returns: &self.returns,
            actions: &self.actions,
            rewards: &self.rewards,
        }
    }
}

fn flat(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn check_full_forward(name: &str) {
    for backend in EXACT {
        check_full_forward_on(name, backend);
    }
}

fn check_full_forward_on(name: &str, backend: MatmulBackend) {
    let case = load(name, backend);
    assert!(case.batch > 1);
    let out = case.model.forward(&case.inputs()).unwrap();
    let predict_reward = case.model.config().predict_reward;
    assert_eq!(out.reward_logits.is_some(), predict_reward, "{name}");
    assert_eq!(
        case.expected.contains_key("reward_logits"),
        predict_reward,
        "{name}"
    );
    let mut heads = vec![
        ("return_logits", &out.return_logits),
        ("action_logits", &out.action_logits),
    ];
    if let Some(reward) = out.reward_logits.as_ref() {
        heads.push(("reward_logits", reward));
    }
    for (head, got) in heads {
        let want = &case.expected[head];
        assert_eq!(got.dims(), want.shape.as_slice(), "{name}: {head} shape");
        let err = max_abs_diff(&flat(got), &want.f32());
        assert!(
            err <= TOLERANCE,
            "{name}: {head} max abs error {err} > {TOLERANCE}"
        );
    }
}

#[test]
fn full_forward_matches_reference_tiny() {
    check_full_forward("tiny");
}

#[test]
fn full_forward_matches_reference_other_shapes() {
    // d_model 96, 3 layers, 3 heads of 32, 12x12 patches, window 3, 60 returns
    // from -10, all return tokens kept: nothing may be tied to the released sizes.
    check_full_forward("tiny-alt");
}

#[test]
fn full_forward_matches_reference_without_reward_head() {
    // predict_reward false: no reward embedding, no reward head, 38 tokens
    // per timestep (the head slots and the position table shift with it).
    check_full_forward("tiny-noreward");
}

/// The two passes of an agent step read the same numbers as the reference's
/// full forward: timestep 0's return logits and the last timestep's action
/// logits. (They exist on the packed engine only: on candle the engine runs
/// the full forward, checked above.)
fn check_policy_passes(name: &str) {
    let backend = PACKED;
    let case = load(name, backend);
    let model = case.model.packed();
    let c = case.model.config().clone();
    let (b, t) = (case.batch, c.window);
    let first = model.first_pass(b, &case.frames_at(0)).unwrap();
    let want_ret = case.expected["return_logits"].f32();
    let r = c.num_returns;
    let want_ret0: Vec<f32> = (0..b)
        .flat_map(|i| want_ret[i * t * r..i * t * r + r].to_vec())
        .collect();
    let err = max_abs_diff(&flat(&first.return_logits), &want_ret0);
    assert!(
        err <= TOLERANCE,
        "{name} {backend:?}: first pass return logits error {err}"
    );

    let act = model.second_pass(&case.inputs(), &first).unwrap();
    let err = max_abs_diff(&flat(&act), &case.expected_last_actions());
    assert!(
        err <= TOLERANCE,
        "{name} {backend:?}: second pass action logits error {err}"
    );
}

#[test]
fn policy_passes_match_reference_tiny() {
    check_policy_passes("tiny");
}

#[test]
fn policy_passes_match_reference_other_shapes() {
    check_policy_passes("tiny-alt");
}

#[test]
fn policy_passes_match_reference_without_reward_head() {
    check_policy_passes("tiny-noreward");
}

/// The fused pass (this step's pass 2 + the next step's pass 1) gives the
/// reference's action logits and, for the next window's timestep-0 frame,
/// the reference's return logits; split + concat of cached passes changes nothing.
fn check_fused_pass(name: &str) {
    {
        let backend = PACKED;
        let case = load(name, backend);
        let model = case.model.packed();
        let c = model.config().clone();
        let b = case.batch;
        let first = model.first_pass(b, &case.frames_at(0)).unwrap();
        // Through the per-window cache path: split, then join in reverse and back.
        let parts = first.split().unwrap();
        let rev: Vec<&FirstPass> = parts.iter().rev().collect();
        let again = FirstPass::concat(&rev).unwrap().split().unwrap();
        let joined: Vec<&FirstPass> = again.iter().rev().collect();
        let first = FirstPass::concat(&joined).unwrap();
        let (act, next) = model
            .second_pass_and_next_first(&case.inputs(), &first, &case.frames_at(1))
            .unwrap();
        let r = c.num_returns;
        let err = max_abs_diff(&flat(&act), &case.expected_last_actions());
        assert!(
            err <= TOLERANCE,
            "{name} {backend:?}: fused action logits error {err}"
        );
        // The return logits of timestep 1's frame as if it were a window's first frame:
        // the reference's return logits at timestep 0 depend on that frame alone, so
        // compare against a separate first pass (itself checked against the reference above).
        let separate = model.first_pass(b, &case.frames_at(1)).unwrap();
        let err = max_abs_diff(&flat(&next.return_logits), &flat(&separate.return_logits));
        assert!(
            err <= 1e-5,
            "{name} {backend:?}: fused next first pass differs by {err}"
        );
        assert_eq!(next.return_logits.dims(), &[b, r]);
    }
}

#[test]
fn fused_pass_matches_reference_tiny() {
    check_fused_pass("tiny");
}

#[test]
fn fused_pass_matches_reference_other_shapes() {
    check_fused_pass("tiny-alt");
}

#[test]
fn fused_pass_matches_reference_without_reward_head() {
    check_fused_pass("tiny-noreward");
}

/// A first pass over other windows than the second pass's is a clear error,
/// not a panic or a silent mix of windows.
#[test]
fn second_pass_rejects_a_first_pass_of_another_batch() {
    {
        let backend = PACKED;
        let case = load("tiny", backend);
        let model = case.model.packed();
        let b = case.batch;
        let first = model.first_pass(b, &case.frames_at(0)).unwrap();
        let one = first.split().unwrap().remove(0);
        let err = model
            .second_pass(&case.inputs(), &one)
            .expect_err("a 1-window first pass for a multi-window second pass");
        let msg = err.to_string();
        assert!(
            msg.contains("covers 1 window(s)") && msg.contains(&format!("has {b} window(s)")),
            "{backend:?}: {msg}"
        );
    }
}
