//! The reduced-precision modes against the exact mode: fast mode (bf16
//! weights and activations, f32 accumulation) and int8 mode (W8A8
//! transformer blocks: int8 weights per output channel, int8 activations
//! per row, exact i32 sums, f32 finish), each measured and bounded by the
//! same checks.
//!
//! Bound (issues: "keep the KL of the action distribution <= 1e-3", and
//! for int8 "bound KL <= 1e-3 for action and return"): on the committed
//! fixtures, for every window and timestep, KL(exact || mode) is at most
//! 1e-3 for the action softmax (inverse temperature 1), for the sampled
//! action distribution (top-percentile 50) wherever both modes keep the
//! same actions, and for the tempered return distribution (softmax of 0.75
//! x logits); and the same for the logits the agent step's two policy
//! passes compute (the packed path, where fast mode's attention also runs
//! in bf16 on AMX).
//!
//! The top-percentile filter is discontinuous: where two logits straddle the
//! median within the mode's error, the two modes keep different action sets
//! and the KL of the filtered distributions is infinite whatever the
//! precision. Those rows are counted and printed (run with `--nocapture`),
//! with the max abs logit error, for the README; they are not hidden.

mod common;

use mgdt::{Inputs, Weights};
use mtro_engine::mgdt_packed::{PackedModel, Precision};

const KL_BOUND: f64 = 1e-3;

fn kl(p: &[f64], q: &[f64]) -> f64 {
    p.iter()
        .zip(q)
        .filter(|(&a, _)| a > 0.0)
        .map(|(&a, &b)| {
            if b > 0.0 {
                a * (a / b).ln()
            } else {
                f64::INFINITY
            }
        })
        .sum()
}

fn softmax(x: &[f32], t: f64) -> Vec<f64> {
    let m = x
        .iter()
        .map(|&v| f64::from(v) * t)
        .fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = x.iter().map(|&v| (f64::from(v) * t - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

fn action_dist(x: &[f32]) -> Vec<f64> {
    mtro::action::action_distribution(x, 1.0, 50.0)
        .unwrap()
        .into_iter()
        .map(f64::from)
        .collect()
}

/// A fixture's model in exact mode and in a reduced precision, and its
/// cases' inputs (observations, returns, actions, rewards) with the batch
/// size.
struct Fixture {
    exact: PackedModel,
    reduced: PackedModel,
    batch: usize,
    obs: Vec<u8>,
    ret: Vec<i32>,
    act: Vec<i32>,
    rew: Vec<f32>,
}

impl Fixture {
    fn load(name: &str, precision: Precision) -> Fixture {
        let dir = common::fixture(name);
        let w = Weights::load(dir.join("model.safetensors")).unwrap();
        let exact = PackedModel::new(&w, Precision::F32, 0).unwrap();
        let reduced = PackedModel::new(&w, precision, 0).unwrap();
        assert_eq!(reduced.precision(), precision);
        let cases = common::read(&dir.join("cases.safetensors"));
        Fixture {
            exact,
            reduced,
            batch: cases["observations"].shape[0],
            obs: cases["observations"].u8(),
            ret: cases["returns"].i32(),
            act: cases["actions"].i32(),
            rew: cases["rewards"].f32(),
        }
    }

    fn inputs(&self) -> Inputs<'_> {
        Inputs {
            batch: self.batch,
            observations: &self.obs,
            returns: &self.ret,
            actions: &self.act,
            rewards: &self.rew,
        }
    }
}

/// The full forward pass of every fixture, `precision` against exact.
fn full_forward_stays_within_the_kl_bound(precision: Precision) {
    for name in ["tiny", "tiny-alt"] {
        let f = Fixture::load(name, precision);
        let x = f.inputs();
        let (a, b) = (f.exact.forward(&x).unwrap(), f.reduced.forward(&x).unwrap());
        let flat = |t: &candle_core::Tensor| -> Vec<Vec<f32>> {
            let d = t.dims().to_vec();
            t.reshape((d[0] * d[1], d[2])).unwrap().to_vec2().unwrap()
        };
        let mut worst_logit = 0f32;
        let mut worst_kl = [0f64; 3];
        let (mut rows, mut flips) = (0usize, 0usize);
        for (which, (ta, tb)) in [
            (&a.action_logits, &b.action_logits),
            (&a.return_logits, &b.return_logits),
        ]
        .into_iter()
        .enumerate()
        {
            for (ra, rb) in flat(ta).iter().zip(flat(tb).iter()) {
                worst_logit = worst_logit.max(common::max_abs_diff(ra, rb));
                if which == 0 {
                    worst_kl[0] = worst_kl[0].max(kl(&softmax(ra, 1.0), &softmax(rb, 1.0)));
                    let (pa, pb) = (action_dist(ra), action_dist(rb));
                    rows += 1;
                    if pa.iter().zip(&pb).any(|(x, y)| (*x > 0.0) != (*y > 0.0)) {
                        flips += 1;
                    } else {
                        worst_kl[1] = worst_kl[1].max(kl(&pa, &pb));
                    }
                } else {
                    worst_kl[2] = worst_kl[2].max(kl(&softmax(ra, 0.75), &softmax(rb, 0.75)));
                }
            }
        }
        println!(
            "{name}: {precision} vs f32: max abs logit error {worst_logit:.2e}; max KL: action softmax {:.2e}, \
             top-50% action distribution {:.2e} (kept sets differ in {flips} of {rows} rows), return {:.2e}",
            worst_kl[0], worst_kl[1], worst_kl[2]
        );
        for (what, v) in ["action softmax", "top-50% action distribution", "return"]
            .iter()
            .zip(worst_kl)
        {
            assert!(v <= KL_BOUND, "{name}: {what} KL {v} > {KL_BOUND}");
        }
        // The mode must really be another computation, or the bound says nothing.
        assert!(
            worst_logit > 0.0,
            "{precision} gave bit-identical logits: is the {precision} path in use?"
        );
    }
}

/// The agent step's two policy passes (the packed path that runs fast mode's
/// attention on AMX tiles where the CPU has them) held to the same bound:
/// the first pass's return logits and the second pass's action logits of
/// every fixture window, `precision` against exact.
fn policy_passes_stay_within_the_kl_bound(precision: Precision) {
    for name in ["tiny", "tiny-alt"] {
        let f = Fixture::load(name, precision);
        let (x, exact, reduced, batch) = (f.inputs(), &f.exact, &f.reduced, f.batch);
        let frame = exact.config().window * exact.config().frame_len();
        let first_frames: Vec<u8> = f
            .obs
            .chunks_exact(frame)
            .flat_map(|win| win[..exact.config().frame_len()].to_vec())
            .collect();
        let rows = |t: &candle_core::Tensor| -> Vec<Vec<f32>> { t.to_vec2().unwrap() };
        let (mut worst_logit, mut worst_kl) = (0f32, [0f64; 2]);
        let (fe, ff) = (
            exact.first_pass(batch, &first_frames).unwrap(),
            reduced.first_pass(batch, &first_frames).unwrap(),
        );
        for (ra, rb) in rows(&fe.return_logits).iter().zip(&rows(&ff.return_logits)) {
            worst_logit = worst_logit.max(common::max_abs_diff(ra, rb));
            worst_kl[0] = worst_kl[0].max(kl(&softmax(ra, 0.75), &softmax(rb, 0.75)));
        }
        let (ae, af) = (
            exact.second_pass(&x, &fe).unwrap(),
            reduced.second_pass(&x, &ff).unwrap(),
        );
        for (ra, rb) in rows(&ae).iter().zip(&rows(&af)) {
            worst_logit = worst_logit.max(common::max_abs_diff(ra, rb));
            worst_kl[1] = worst_kl[1].max(kl(&softmax(ra, 1.0), &softmax(rb, 1.0)));
        }
        println!(
            "{name}: policy passes, {precision} vs f32: max abs logit error {worst_logit:.2e}; max KL: return {:.2e}, action softmax {:.2e}",
            worst_kl[0], worst_kl[1]
        );
        for (what, v) in ["return", "action softmax"].iter().zip(worst_kl) {
            assert!(
                v <= KL_BOUND,
                "{name}: policy passes: {what} KL {v} > {KL_BOUND}"
            );
        }
        assert!(
            worst_logit > 0.0,
            "{precision} policy passes gave bit-identical logits: is the {precision} path in use?"
        );
    }
}

#[test]
fn bf16_stays_within_the_kl_bound_of_exact() {
    full_forward_stays_within_the_kl_bound(Precision::Bf16);
}

#[test]
fn bf16_policy_passes_stay_within_the_kl_bound_of_exact() {
    policy_passes_stay_within_the_kl_bound(Precision::Bf16);
}

#[test]
fn int8_stays_within_the_kl_bound_of_exact() {
    full_forward_stays_within_the_kl_bound(Precision::Int8);
}

#[test]
fn int8_policy_passes_stay_within_the_kl_bound_of_exact() {
    policy_passes_stay_within_the_kl_bound(Precision::Int8);
}
