//! `mgdt-forward`: run the model once over windows from a safetensors file, so
//! a user who converted a checkpoint can compare against their own JAX run.
//!
//! IN holds `observations` (u8 `[B,T,H,W,C]`), `returns` (i32 `[B,T]`), `actions`
//! (i32 `[B,T]`), `rewards` (f32 `[B,T]`); OUT receives `return_logits`,
//! `action_logits` and (with a reward head) `reward_logits`, all f32.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use mgdt::{Inputs, MultiGameDecisionTransformer, Weights};
use mtro_cli::tensors::{read_tensors, write_tensors, NamedTensor};

/// Runs the MGDT forward pass over a batch of windows.
#[derive(Parser, Debug)]
#[command(name = "mgdt-forward", version, about)]
struct Args {
    /// Converted weights (safetensors written by tools/convert_checkpoint.py).
    #[arg(long)]
    weights: PathBuf,
    /// Inputs: observations u8 `[B,T,84,84,1]`, returns i32 `[B,T]`, actions i32 `[B,T]`, rewards f32 `[B,T]`.
    #[arg(long)]
    inputs: PathBuf,
    /// Where to write return_logits, action_logits, reward_logits (f32).
    #[arg(long)]
    output: PathBuf,
}

fn main() {
    mtro_cli::exit_on_error(run(Args::parse()));
}

fn run(args: Args) -> Result<()> {
    let weights = Weights::load(&args.weights)
        .with_context(|| format!("--weights {}", args.weights.display()))?;
    let c = weights.config().clone();
    let model = MultiGameDecisionTransformer::new(&weights)?;
    let inputs = read_tensors(&args.inputs)
        .with_context(|| format!("--inputs {}", args.inputs.display()))?;
    let ctx = |name: &str| format!("--inputs {}: tensor `{name}`", args.inputs.display());
    let obs = inputs
        .get("observations")
        .with_context(|| ctx("observations"))?;
    let frame = [c.image_height, c.image_width, c.image_channels];
    let batch = match obs.shape.as_slice() {
        [b, t, h, w, ch] if *t == c.window && [*h, *w, *ch] == frame => *b,
        s => bail!(
            "{}: expected shape [B, {}, {}, {}, {}] (T must equal the model's window), found {s:?}",
            ctx("observations"),
            c.window,
            frame[0],
            frame[1],
            frame[2]
        ),
    };
    let bt = [batch, c.window];
    let observations = obs
        .as_u8(&bt_frame(&bt, &frame))
        .with_context(|| ctx("observations"))?;
    let returns = inputs
        .get("returns")
        .and_then(|t| t.as_i32(&bt))
        .with_context(|| ctx("returns"))?;
    let actions = inputs
        .get("actions")
        .and_then(|t| t.as_i32(&bt))
        .with_context(|| ctx("actions"))?;
    let rewards = inputs
        .get("rewards")
        .and_then(|t| t.as_f32(&bt))
        .with_context(|| ctx("rewards"))?;
    let out = model
        .forward(&Inputs {
            batch,
            observations,
            returns,
            actions,
            rewards,
        })
        .with_context(|| format!("--inputs {}", args.inputs.display()))?;
    let mut tensors = vec![
        NamedTensor::from_tensor("return_logits", &out.return_logits)?,
        NamedTensor::from_tensor("action_logits", &out.action_logits)?,
    ];
    if let Some(r) = &out.reward_logits {
        tensors.push(NamedTensor::from_tensor("reward_logits", r)?);
    }
    write_tensors(&args.output, &tensors)
        .with_context(|| format!("--output {}", args.output.display()))?;
    eprintln!(
        "mgdt-forward: {batch} window(s) through {} -> {}",
        args.weights.display(),
        args.output.display()
    );
    Ok(())
}

fn bt_frame(bt: &[usize; 2], frame: &[usize; 3]) -> Vec<usize> {
    vec![bt[0], bt[1], frame[0], frame[1], frame[2]]
}
