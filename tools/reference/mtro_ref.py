#!/usr/bin/env python3
"""Independent NumPy reference for the target-return strategies of the `mtro` crate.

Written from the formulas of the MTRO specification (DERD, BARP, the MGDT
expert prior, the notebook's max-of-n rule, the classic fixed return, and the
notebook's own kappa rule: its ``opt_weight`` added to the raw return logits
before the return temperature, then the largest of n draws) and the
MGDT notebook's action rule (top-percentile filter + softmax), on purpose in a
different style from the Rust code (vectorised NumPy; the notebook rule as
differences of powered CDFs instead of log-space expm1), so that the Rust
tests compare two implementations, not one with itself.

Run it to (re)write the fixture the Rust tests read:

    python3 tools/reference/mtro_ref.py --out crates/mtro/tests/fixtures/mtro_ref.json

`tools/tests/test_mtro_ref.py` regenerates the cases and compares them with
the committed fixture, and checks the reference itself against Monte Carlo.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

NEG_INF = float("-inf")


# ----------------------------------------------------------------------------
# building blocks (float64 throughout; logits arrive as float32 values)
# ----------------------------------------------------------------------------


def log_normalise(logp: np.ndarray) -> np.ndarray:
    """Log-probabilities normalised with log-sum-exp; -inf stays -inf."""
    finite = np.isfinite(logp)
    if not finite.any():
        raise ValueError("no finite entry")
    m = logp[finite].max()
    lse = m + math.log(np.exp(logp[finite] - m).sum())
    return np.where(finite, logp - lse, NEG_INF)


def model_logp(logits_f32: np.ndarray, inv_temp: float) -> np.ndarray:
    x = logits_f32.astype(np.float64) * inv_temp
    return log_normalise(x)


def log_kappa(k: int, kappa: float) -> np.ndarray:
    return kappa * np.arange(k, dtype=np.float64) / (k - 1)


def safe_log(x: np.ndarray) -> np.ndarray:
    out = np.full(x.shape, NEG_INF)
    pos = x > 0
    out[pos] = np.log(x[pos])
    return out


def floored_q(n: np.ndarray, floor: float) -> np.ndarray:
    total = n.sum()
    q = n / total if total > 0 else np.zeros(n.shape)
    q = np.where(q == 0, floor, q)
    return q / q.sum()


def kl(p: np.ndarray, q: np.ndarray) -> float:
    m = p > 0
    return float(np.sum(p[m] * (np.log(p[m]) - np.log(q[m]))))


def max_of_n_law(p: np.ndarray, n: int) -> np.ndarray:
    """Law of the largest of n iid draws from p: differences of powered CDFs."""
    cdf = np.minimum(np.cumsum(p), 1.0)
    pmax = cdf**n - np.concatenate([[0.0], cdf[:-1]]) ** n
    pmax = np.maximum(pmax, 0.0)
    return pmax / pmax.sum()


def weighted(weight: float, logv: np.ndarray) -> np.ndarray:
    """weight * log v with a zero weight meaning 'term absent' (0 * -inf = 0)."""
    if weight == 0.0:
        return np.zeros(logv.shape)
    return weight * logv


# ----------------------------------------------------------------------------
# strategies
# ----------------------------------------------------------------------------


class RefStrategy:
    def __init__(self, name, k, params, stats):
        self.name = name
        self.k = k
        self.p = params
        if stats is not None:
            n = np.asarray(stats["n"], dtype=np.float64)
            ne = np.asarray(stats["n_expert"], dtype=np.float64)
            total = n.sum()
            self.log_prior = safe_log(n / total) if total > 0 else np.full(k, NEG_INF)
            ratio = np.divide(ne, n, out=np.zeros(k), where=n > 0)
            self.log_derd = safe_log(ratio)
            self.q = floored_q(n, params["kl_floor"])
        self.reset()

    def reset(self):
        self.step = 0
        self.p_sum = np.zeros(self.k)
        self.alpha = 1.0
        self.kl = None
        self.ret = float(self.p.get("fixed_initial_return") or 0)

    def uses_barp(self):
        return self.name in ("naive", "mtro-no-derd", "mtro")

    def observe_reward(self, r):
        self.ret -= min(max(r, -1.0), 1.0)

    def target(self, logits_f32):
        self.step += 1
        lp = model_logp(logits_f32, self.p["inv_temp"])
        pm = np.exp(lp)
        alpha = kl_v = None
        if self.uses_barp():
            if self.step <= self.p["l"]:
                self.p_sum += pm
            if self.step == self.p["l"] + 1:
                self.kl = kl(self.p_sum / self.p["l"], self.q)
                self.alpha = 1.0 + self.kl
            alpha, kl_v = self.alpha, self.kl
        kap = log_kappa(self.k, self.p["kappa"])
        mgdt = kap + lp
        nm = self.name
        if nm == "mgdt" and self.p.get("kappa_rule", "paper") == "notebook":
            # the notebook: logits + opt_weight * linspace(0, 1, K), then
            # temperature * logits inside its sampler, then the max of n draws
            z = (logits_f32.astype(np.float64) + kap) * self.p["inv_temp"]
            pz = np.exp(log_normalise(z))
            raw = safe_log(max_of_n_law(pz, self.p["notebook_samples"]))
        elif nm == "mgdt":
            raw = mgdt
        elif nm == "naive":
            raw = self.log_derd + lp / self.alpha
        elif nm == "mtro-no-barp":
            raw = self.log_derd + lp
        elif nm == "mtro-no-derd":
            raw = kap + lp / self.alpha + weighted(1 - 1 / self.alpha, self.log_prior)
        elif nm == "mtro":
            raw = self.log_derd + lp / self.alpha + weighted(1 - 1 / self.alpha, self.log_prior)
        elif nm == "notebook":
            raw = safe_log(max_of_n_law(pm, self.p["notebook_samples"]))
        elif nm == "fixed":
            # round half away from zero (the crate's documented rule)
            r = math.copysign(math.floor(abs(self.ret) + 0.5), self.ret)
            cls = int(np.clip(r, self.p["return_min"],
                              self.p["return_min"] + self.k - 1)) - self.p["return_min"]
            raw = np.full(self.k, NEG_INF)
            raw[cls] = 0.0
        else:
            raise ValueError(nm)
        fallback = False
        if not np.isfinite(raw).any():
            raw = mgdt
            fallback = True
        pt = np.exp(log_normalise(raw))
        return dict(p_model=pm, p_target=pt, alpha=alpha, kl=kl_v, fallback=fallback)


# ----------------------------------------------------------------------------
# the notebook's action rule
# ----------------------------------------------------------------------------


def action_distribution(logits_f32: np.ndarray, inv_temp: float, top_percentile: float):
    logits_f32 = logits_f32.astype(np.float32)
    perc = np.percentile(logits_f32, top_percentile)  # numpy default: linear
    keep = logits_f32 > perc
    p = np.zeros(logits_f32.shape, dtype=np.float64)
    if not keep.any():
        # jax.random.categorical over all -inf logits: argmax of all -inf is 0
        p[0] = 1.0
        return float(perc), p
    x = logits_f32[keep].astype(np.float64) * inv_temp
    e = np.exp(x - x.max())
    p[keep] = e / e.sum()
    return float(perc), p


# ----------------------------------------------------------------------------
# cases
# ----------------------------------------------------------------------------


def enc(v, digits=13):
    """JSON-safe float rounded to `digits` significant digits (far below the
    tests' tolerances); -inf as the string '-inf'."""
    if isinstance(v, (list, np.ndarray)):
        return [enc(x, digits) for x in v]
    if v is None:
        return None
    v = float(v)
    if v == NEG_INF:
        return "-inf"
    if not math.isfinite(v):
        raise ValueError(v)
    return float(f"{v:.{digits}g}")


def enc_f32(v):
    """float32 values as their shortest decimal form, which parses back to the
    same float32 (Rust `str::parse::<f32>`, NumPy `np.float32(...)`)."""
    if isinstance(v, (list, np.ndarray)):
        return [enc_f32(x) for x in v]
    v = np.float32(v)
    if v == -np.inf:
        return "-inf"
    out = float(np.format_float_positional(v, unique=True, trim="0"))
    # a reader that parses the JSON number as float64 and casts gets v back
    assert np.float32(out) == v, (v, out)
    return out


def f32(a):
    return np.asarray(a, dtype=np.float32)


DEFAULT = dict(kappa=10.0, l=20, inv_temp=0.75, kl_floor=1e-6, notebook_samples=128,
               fixed_initial_return=None, return_min=-20, kappa_rule="paper")

STATS12 = {
    # 12 classes, returns -2..9; zeros in N (so Q needs its floor)
    "basic": dict(n=[0, 3, 5, 2, 0, 4, 1, 0, 2, 0, 0, 1],
                  n_expert=[0, 0, 1, 0, 0, 2, 1, 0, 2, 0, 0, 1]),
    "zero_expert": dict(n=[1, 3, 5, 2, 0, 4, 1, 0, 2, 0, 0, 1], n_expert=[0] * 12),
    # experts only where the masked logits below are -inf
    "disjoint": dict(n=[2, 2, 2, 2, 0, 0, 0, 0, 0, 0, 0, 0],
                     n_expert=[1, 1, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0]),
    "no_episodes": dict(n=[0] * 12, n_expert=[0] * 12),
}


def strategy_cases():
    """(logit sequences by name, cases); a case names its sequence instead of repeating it."""
    rng = np.random.default_rng(20240611)
    cases = []
    sequences = {}
    k12 = dict(DEFAULT, return_min=-2, l=3)
    seq12 = [f32(rng.normal(0.0, 2.0, 12)) for _ in range(6)]
    masked = [np.where(np.arange(12) < 4, np.float32(-np.inf), x).astype(np.float32)
              for x in seq12]
    wide = [f32(rng.normal(0.0, 1.0, 12) * 900.0) for _ in range(6)]  # exp underflows
    rewards = [0.0, 1.0, 0.0, 4.0, -2.0, 0.5]
    sequences["k12"] = seq12
    sequences["k12-masked"] = masked
    sequences["k12-wide"] = wide
    sequences["k12-x10"] = [seq12[i % 6] for i in range(10)]

    for stats_name in ["basic", "zero_expert", "disjoint", "no_episodes"]:
        for strat in ["mgdt", "naive", "mtro-no-barp", "mtro-no-derd", "mtro"]:
            if stats_name != "basic" and strat == "mgdt":
                continue
            seq = "k12-masked" if stats_name == "disjoint" else "k12"
            cases.append(run_case(f"{strat}/{stats_name}/k12", strat, 12, k12,
                                  STATS12[stats_name], sequences, seq, rewards))
    # kappa and temperature off their defaults
    odd = dict(k12, kappa=3.5, inv_temp=1.3, l=2, kl_floor=1e-3)
    for strat in ["mgdt", "naive", "mtro-no-derd", "mtro"]:
        cases.append(run_case(f"{strat}/basic/k12-odd-params", strat, 12, odd,
                              STATS12["basic"], sequences, "k12", rewards))
    for strat in ["mtro", "naive", "mgdt"]:
        cases.append(run_case(f"{strat}/basic/k12-wide-logits", strat, 12, k12,
                              STATS12["basic"], sequences, "k12-wide", rewards))
    for ns in [1, 5, 128]:
        cases.append(run_case(f"notebook/n{ns}/k12", "notebook", 12,
                              dict(k12, notebook_samples=ns), None, sequences, "k12", rewards))
    cases.append(run_case("notebook/n128/k12-wide", "notebook", 12, k12, None, sequences,
                          "k12-wide", rewards))
    # mgdt under the notebook's kappa rule (opt_weight = kappa before the temperature, max of n)
    for ns, kappa in [(1, 10.0), (5, 3.5), (128, 10.0)]:
        cases.append(run_case(f"mgdt/notebook-rule/n{ns}/kappa{kappa:g}/k12", "mgdt", 12,
                              dict(k12, kappa_rule="notebook", notebook_samples=ns, kappa=kappa),
                              None, sequences, "k12", rewards))
    cases.append(run_case("mgdt/notebook-rule/n128/k12-masked", "mgdt", 12,
                          dict(k12, kappa_rule="notebook"), None, sequences, "k12-masked", rewards))
    fixed_rewards = [0.0, 1.0, 3.0, -0.25, -7.0, 0.5, 1.0, 1.0, 1.0, 1.0]
    for init in [5, 9, 12, -1]:
        cases.append(run_case(f"fixed/init{init}/k12", "fixed", 12,
                              dict(k12, fixed_initial_return=init), None,
                              sequences, "k12-x10", fixed_rewards))

    # the released grid (-20..99, 120 classes) with l = 20: steps 1, 20, 21, 22 checked
    n120 = np.zeros(120, dtype=np.int64)
    n120[20:60] = rng.integers(0, 30, 40)
    n120[119] = 4  # returns of 99 and above
    ne120 = np.zeros(120, dtype=np.int64)
    ne120[40:60] = np.minimum(n120[40:60], rng.integers(0, 4, 20))
    ne120[119] = 2
    stats120 = dict(n=n120.tolist(), n_expert=ne120.tolist())
    sequences["k120"] = [f32(rng.normal(0.0, 3.0, 120)) for _ in range(22)]
    rew120 = [0.0] * 22
    check = {1, 20, 21, 22}  # before, at and after step l
    for strat in ["mgdt", "naive", "mtro-no-barp", "mtro-no-derd", "mtro", "notebook"]:
        cases.append(run_case(f"{strat}/k120", strat, 120, DEFAULT,
                              stats120 if strat not in ("mgdt", "notebook") else None,
                              sequences, "k120", rew120, check_steps=check))
    cases.append(run_case("mgdt/notebook-rule/k120", "mgdt", 120, dict(DEFAULT, kappa_rule="notebook"),
                          None, sequences, "k120", rew120, check_steps=check))
    return sequences, cases


def run_case(name, strat, k, params, stats, sequences, seq_name, rewards, check_steps=None):
    s = RefStrategy(strat, k, params, stats)
    steps = []
    for i, logits in enumerate(sequences[seq_name]):
        out = s.target(logits)
        s.observe_reward(rewards[i])
        check = check_steps is None or (i + 1) in check_steps
        # P_model is the same for every strategy on one sequence: check it in mgdt/notebook
        want_model = check and strat in ("mgdt", "notebook")
        steps.append(dict(
            reward=rewards[i],
            check=check,
            p_model=enc(out["p_model"]) if want_model else None,
            p_target=enc(out["p_target"]) if check else None,
            alpha=enc(out["alpha"]),
            kl=enc(out["kl"]),
            fallback=out["fallback"],
        ))
    p = dict(params)
    return dict(name=name, strategy=strat, num_returns=k, params=p, stats=stats,
                logits=seq_name, steps=steps)


def action_cases():
    rng = np.random.default_rng(7)
    cases = []
    logit_sets = [
        f32(rng.normal(0.0, 1.0, 18)),
        f32(rng.normal(0.0, 5.0, 18)),
        f32([1.0] * 18),                                   # all tie: nothing strictly above
        f32([0.0] * 8 + [2.0] * 10),                       # 10 tie at the max: nothing kept
        f32([0.0] * 9 + [2.0] * 9),                        # percentile 1.0: the nine 2.0 kept
        f32([3.0] * 2 + [1.0] * 7 + [1.0] * 2 + [0.5] * 7),  # ties at the percentile
        f32(np.arange(18)[::-1] * 0.25),
        # 9th and 10th sorted values one float32 ulp apart
        f32([float(np.float32(1.0)), float(np.nextafter(np.float32(1.0), np.float32(2.0)))] * 9),
        f32(rng.normal(0.0, 1.0, 18) * 60.0),
    ]
    for logits in logit_sets:
        for inv_temp, q in [(1.0, 50.0), (0.5, 50.0), (2.0, 37.3), (1.0, 0.0), (1.0, 100.0),
                            (1.0, 90.0)]:
            perc, p = action_distribution(logits, inv_temp, q)
            cases.append(dict(logits=enc_f32(logits), inv_temp=inv_temp,
                              top_percentile=q, percentile=enc_f32(perc), p=enc(p)))
    return cases


def generate() -> dict:
    sequences, cases = strategy_cases()
    return dict(
        generator="tools/reference/mtro_ref.py",
        note="-inf is written as the string '-inf'; logits are float32 values",
        logit_sequences={k: [enc_f32(x) for x in v] for k, v in sequences.items()},
        strategy_cases=cases,
        action_cases=action_cases(),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="fixture JSON to write")
    args = ap.parse_args()
    data = generate()
    args.out.write_text(json.dumps(data, separators=(",", ":")) + "\n")
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes, "
          f"{len(data['strategy_cases'])} strategy cases, {len(data['action_cases'])} action cases)")


if __name__ == "__main__":
    main()
