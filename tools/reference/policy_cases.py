"""Expected outputs of the reference's sampling distributions, for strategy tests.

Part of ``make_fixtures.py``: from a fixture's expected logits it builds
``policy.safetensors`` with the distributions the reference samples from:

- ``action_logits`` f32 [N, A]: the last window timestep's action logits of each
  case row (what the action pick reads), then hand-made rows (sorted, reversed,
  ties at the percentile, large and negative values);
- ``action_probs`` f64 [N, A]: ``mgdt_ref.action_distribution`` with inverse
  temperature 1.0 and top percentile 50;
- ``return_logits`` f32 [M, R]: timestep 0's return logits of each case row;
- ``return_probs_kappa10`` f64 [M, R]: ``mgdt_ref.mgdt_return_distribution``
  with inverse temperature 0.75 and kappa 10 (the paper);
- ``return_probs_kappa0`` f64 [M, R]: the same with kappa 0 (the notebook).

Probabilities are computed in float64 from the stored float32 logits.
"""

from __future__ import annotations

from typing import Dict

import numpy as np

import mgdt_ref

ACTION_INV_TEMP = 1.0
ACTION_TOP_PERCENTILE = 50
RETURN_INV_TEMP = 0.75


def handmade_action_rows(num_actions: int) -> np.ndarray:
    """Rows whose percentile and kept set are easy to check by hand."""
    ramp = np.arange(num_actions, dtype=np.float32)
    half = num_actions // 2
    ties = np.array([0.0] * half + [1.0] * (num_actions - half), dtype=np.float32)
    spread = np.linspace(-30.0, 25.0, num_actions, dtype=np.float32)[::-1].copy()
    mixed = np.where(np.arange(num_actions) % 3 == 0, 4.0, -2.5).astype(np.float32)
    mixed[1] = 6.0
    return np.stack([ramp, ramp[::-1].copy(), ties, spread, mixed])


def policy_tensors(return_logits: np.ndarray, action_logits: np.ndarray) -> Dict[str, np.ndarray]:
    """Distribution inputs and expected outputs from a fixture's [B, T, *] logits."""
    act_in = np.concatenate([action_logits[:, -1, :], handmade_action_rows(action_logits.shape[-1])])
    act_in = act_in.astype(np.float32)
    ret_in = return_logits[:, 0, :].astype(np.float32)
    return {
        "action_logits": act_in,
        "action_probs": np.stack([
            mgdt_ref.action_distribution(row, ACTION_INV_TEMP, ACTION_TOP_PERCENTILE) for row in act_in
        ]),
        "return_logits": ret_in,
        "return_probs_kappa10": np.stack([
            mgdt_ref.mgdt_return_distribution(row, RETURN_INV_TEMP, 10.0) for row in ret_in
        ]),
        "return_probs_kappa0": np.stack([
            mgdt_ref.mgdt_return_distribution(row, RETURN_INV_TEMP, 0.0) for row in ret_in
        ]),
    }
