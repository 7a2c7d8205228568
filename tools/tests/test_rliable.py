"""`mtro-run report` against rliable (Agarwal et al. 2021, from PyPI).

The test writes a run folder whose `episodes.jsonl` holds constructed scores
(three strategies x five games x 12 episodes, with ties), lets the Rust side
summarise it with `mtro-run report`, and recomputes every statistic with
rliable 1.2.0 on the same arrays:

- point estimates (per-game mean, std, IQM of raw scores and HNS; the
  aggregate IQM, median, mean and optimality gap of HNS; the probability of
  improvement over mgdt; the performance profile) must agree to 1e-12;
- interval ends must agree within a Monte-Carlo tolerance: both sides run a
  stratified percentile bootstrap, but with different random generators
  (ChaCha8 in Rust, NumPy's global Mersenne Twister in rliable), so their
  ends differ by sampling noise only. The standard error of a bootstrap
  p-quantile from B replicates is sqrt(p (1 - p) / B) / f(q_p), with f the
  density of the bootstrap distribution at the quantile; 1 / f is estimated
  from a separate sample of rliable's replicates (the sparsity
  (q_{p+d} - q_{p-d}) / 2d).
  The tolerance is 4.5 standard errors of the difference of the two
  estimates, sqrt(se_rust^2 + se_rliable^2), plus the statistic's
  granularity where its bootstrap distribution is discrete (probability of
  improvement). Both sides are seeded, so the test is deterministic; 4.5
  sigma keeps the chance that a correct implementation fails under a new
  seed below 1e-4 for all endpoints together.

The binary: $MTRO_RUN, else target/debug/mtro-run (built by `cargo test`).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
from rliable import library as rly
from rliable import metrics

from conftest import REPO

GAMES = ["Breakout", "Pong", "Asterix", "Boxing", "Seaquest"]
STRATEGIES = ["mgdt", "naive", "mtro"]
EPISODES = 12
RUST_REPS = 4000
# rliable's bootstrap is slow in Python (the probability of improvement runs
# scipy's Mann-Whitney per game per replicate): fewer replicates there, which
# the tolerance accounts for
RLIABLE_REPS = 2000
RLIABLE_REPS_POI = 1000
RLIABLE_REPS_PROFILE = 2000
# replicates from which the density at the quantile (the sparsity) is estimated
SPARSITY_REPS = 1000
SPARSITY_REPS_POI = 500
SIGMAS = 4.5


def binary() -> Path:
    p = Path(os.environ.get("MTRO_RUN", REPO / "target" / "debug" / "mtro-run"))
    if not p.exists():
        pytest.fail(f"{p}: no mtro-run binary; build it with `cargo build -p mtro-cli --bin mtro-run`")
    return p


def run(*args: object) -> subprocess.CompletedProcess:
    o = subprocess.run([str(binary()), *map(str, args)], capture_output=True, text=True, timeout=600)
    assert o.returncode == 0, o.stderr
    return o


def scores() -> dict[str, np.ndarray]:
    """Raw scores per strategy as (episodes x games), one decimal (ties)."""
    rng = np.random.default_rng(17)
    base = {"Breakout": (20, 10), "Pong": (-10, 6), "Asterix": (3000, 1500), "Boxing": (40, 20), "Seaquest": (900, 700)}
    shift = {"mgdt": 0.0, "naive": 0.3, "mtro": 0.6}
    out = {}
    for s in STRATEGIES:
        cols = []
        for g in GAMES:
            m, sd = base[g]
            x = m + sd * (shift[s] + rng.standard_normal(EPISODES))
            x[: EPISODES // 4] = np.round(x[: EPISODES // 4] / sd) * sd  # a few ties
            cols.append(np.round(x, 1))
        out[s] = np.stack(cols, axis=1)
    return out


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("rliable")
    seed_run = d / "seed"
    # a real run gives a valid run.json (settings) for the constructed episodes
    run("--game", "Pong", "--strategy", "mgdt", "--episodes", "1", "--max-steps", "2",
        "--weights", "random", "--random-size", "tiny", "--out", seed_run)
    src = d / "in"
    src.mkdir()
    shutil.copy(seed_run / "run.json", src / "run.json")
    raw = scores()
    with open(src / "episodes.jsonl", "w") as f:
        for s in STRATEGIES:
            for j, g in enumerate(GAMES):
                for i in range(EPISODES):
                    f.write(json.dumps({
                        "game": g, "strategy": s, "episode": i, "seed": i, "score": float(raw[s][i, j]),
                        "steps": 100, "frames": 400, "lives_lost": 0, "capped": False,
                        "fallback_steps": 0, "wall_time_s": 0.0}) + "\n")
    out = d / "out"
    run("report", src, "--out", out, "--plot", "--bootstrap-reps", RUST_REPS, "--bootstrap-seed", 3)
    summary = json.loads((out / "summary.json").read_text())
    table = {}
    for r in summary["rows"]:
        table[(r["game"], r["strategy"])] = (r["random_score"], r["human_score"])
    hns = {}
    for s in STRATEGIES:
        rnd = np.array([table[(g, s)][0] for g in GAMES])
        hum = np.array([table[(g, s)][1] for g in GAMES])
        hns[s] = (raw[s] - rnd) / (hum - rnd)
    return summary, raw, hns, out


def test_the_table_is_the_published_one(report):
    summary, *_ = report
    rows = {(r["game"], r["strategy"]): r for r in summary["rows"]}
    # Breakout: random 1.7, human 30.5 (the standard Atari-57 table)
    assert rows[("Breakout", "mgdt")]["random_score"] == 1.7
    assert rows[("Breakout", "mgdt")]["human_score"] == 30.5


def test_per_game_points(report):
    summary, raw, hns, _ = report
    rows = {(r["game"], r["strategy"]): r for r in summary["rows"]}
    for s in STRATEGIES:
        for j, g in enumerate(GAMES):
            r = rows[(g, s)]
            x, h = raw[s][:, j], hns[s][:, j]
            np.testing.assert_allclose(r["mean"], np.mean(x), rtol=0, atol=1e-12 * max(1, abs(np.mean(x))))
            np.testing.assert_allclose(r["std"], np.std(x), rtol=1e-12)
            np.testing.assert_allclose(r["iqm"], scipy.stats.trim_mean(x, 0.25), rtol=1e-12)
            np.testing.assert_allclose(r["hns"]["mean"], np.mean(h), rtol=0, atol=1e-12)
            np.testing.assert_allclose(r["hns"]["std"], np.std(h), rtol=0, atol=1e-12)
            np.testing.assert_allclose(r["hns"]["iqm"], scipy.stats.trim_mean(h, 0.25), rtol=0, atol=1e-12)


AGGREGATES = {
    "iqm": metrics.aggregate_iqm,
    "median": metrics.aggregate_median,
    "mean": metrics.aggregate_mean,
    "optimality_gap": metrics.aggregate_optimality_gap,
}


def tolerance(replicates: np.ndarray, q: float, reps: int, granularity: float = 0.0) -> float:
    """4.5 standard errors of the difference of two bootstrap q-quantile
    estimates (Rust: RUST_REPS replicates, rliable: `reps`), the sparsity
    1 / f(q) estimated from a separate sample of rliable's replicates."""
    d = 0.02
    lo, hi = np.percentile(replicates, [100 * max(q - d, 0), 100 * min(q + d, 1)])
    sparsity = (hi - lo) / (min(q + d, 1) - max(q - d, 0))
    se = lambda b: np.sqrt(q * (1 - q) / b) * sparsity  # noqa: E731
    return SIGMAS * np.hypot(se(RUST_REPS), se(reps)) + granularity


def check_interval(name: str, got: dict, point: float, lo: float, hi: float, sample: np.ndarray, reps: int,
                   gran: float = 0.0):
    assert abs(got["point"] - point) <= 1e-12, (name, got["point"], point)
    for key, want, q in (("low", lo, 0.025), ("high", hi, 0.975)):
        tol = tolerance(sample, q, reps, gran)
        assert abs(got[key] - want) <= tol, f"{name} {key}: rust {got[key]}, rliable {want}, tolerance {tol}"


def test_aggregates_match_rliable(report):
    summary, _, hns, _ = report
    agg = {a["strategy"]: a for a in summary["aggregates"]}
    assert summary["options"]["bootstrap"]["replicates"] == RUST_REPS
    for s in STRATEGIES:
        assert agg[s]["games"] == len(GAMES) and agg[s]["episodes"] == len(GAMES) * EPISODES
        for key, f in AGGREGATES.items():
            func = lambda x, f=f: np.array([f(x)])  # noqa: E731
            np.random.seed(11)
            points, cis = rly.get_interval_estimates({s: hns[s]}, func, reps=RLIABLE_REPS)
            np.random.seed(12)
            sample = rly.StratifiedBootstrap(hns[s]).apply(func, SPARSITY_REPS)[:, 0]
            check_interval(f"{s} {key}", agg[s][key], points[s][0], cis[s][0][0], cis[s][1][0], sample,
                           RLIABLE_REPS)


def test_probability_of_improvement_matches_rliable(report):
    summary, _, hns, _ = report
    poi = {p["strategy"]: p for p in summary["probability_of_improvement"]}
    assert set(poi) == {"naive", "mtro"}
    func = lambda x, y: np.array([metrics.probability_of_improvement(x, y)])  # noqa: E731
    for s in ("naive", "mtro"):
        assert poi[s]["over"] == "mgdt" and poi[s]["games"] == len(GAMES)
        want = metrics.probability_of_improvement(hns[s], hns["mgdt"])
        assert abs(poi[s]["point"] - want) <= 1e-12, (s, poi[s]["point"], want)
    # the interval for one strategy: rliable runs scipy's Mann-Whitney per game per replicate
    for s in ("mtro",):
        np.random.seed(21)
        points, cis = rly.get_interval_estimates({s: [hns[s], hns["mgdt"]]}, func, reps=RLIABLE_REPS_POI)
        np.random.seed(22)
        sample = rly.StratifiedIndependentBootstrap(hns[s], hns["mgdt"]).apply(func, SPARSITY_REPS_POI)[:, 0]
        # U / (n m) per game in steps of 1 / (2 n m) (ties count 1/2), averaged over the games
        gran = 1.0 / (2 * EPISODES * EPISODES * len(GAMES))
        check_interval(f"P({s} > mgdt)", poi[s], points[s][0], cis[s][0][0], cis[s][1][0], sample,
                       RLIABLE_REPS_POI, gran)


def test_performance_profile_matches_rliable(report):
    _, _, hns, out = report
    with open(out / "plots" / "performance-profile.csv") as f:
        rows = list(csv.DictReader(f))
    for s in STRATEGIES:
        mine = [r for r in rows if r["series"] == s]
        taus = np.array([float(r["x"]) for r in mine])
        assert len(taus) == 101
        want = rly.score_distributions(hns[s], taus)
        got = np.array([float(r["y"]) for r in mine])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        # intervals at every 10th tau (rliable's profile is slow per replicate)
        some = taus[::10]
        np.random.seed(31)
        _, cis = rly.create_performance_profile({s: hns[s]}, some, reps=RLIABLE_REPS_PROFILE)
        np.random.seed(32)
        sample = rly.StratifiedBootstrap(hns[s]).apply(lambda x: rly.score_distributions(x, some), SPARSITY_REPS)
        gran = 1.0 / (EPISODES * len(GAMES))  # a fraction of 60 episodes
        for k, i in enumerate(range(0, len(taus), 10)):
            for key, want_end, q in (("low", cis[s][0][k], 0.025), ("high", cis[s][1][k], 0.975)):
                tol = tolerance(sample[:, k], q, RLIABLE_REPS_PROFILE, gran)
                got_end = float(mine[i][key]) if mine[i][key] else 0.0
                assert abs(got_end - want_end) <= tol, f"{s} tau {taus[i]} {key}: {got_end} vs {want_end} (tol {tol})"


def test_table3_rule_is_per_game_iqm(report):
    summary, raw, _, _ = report
    j = {g: i for i, g in enumerate(GAMES)}
    for v in summary["vs_mgdt"]:
        assert v["statistic"] == "iqm"
        s = v["strategy"]
        for cls, games in v["games"].items():
            for g in games:
                a = scipy.stats.trim_mean(raw[s][:, j[g]], 0.25)
                b = scipy.stats.trim_mean(raw["mgdt"][:, j[g]], 0.25)
                c = (a - b) / abs(b)
                want = "improved" if c > 0.1 else "declined" if c < -0.1 else "unchanged"
                assert cls == want, (s, g, c)
        published = {"naive": (12, 7), "mtro": (14, 4)}[s]
        assert (v["published"]["improved"], v["published"]["declined"]) == published
