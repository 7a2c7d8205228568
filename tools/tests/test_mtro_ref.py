"""Checks of the NumPy reference for the `mtro` crate and of its committed fixture.

- the committed fixture is what the reference generates now (floats to
  1e-11 relative: NumPy's last bits depend on the CPU);
- the reference's exact notebook law agrees with the notebook's procedure
  (128 draws, keep the largest) by Monte Carlo, also with the notebook's
  own kappa rule (``opt_weight`` added before the return temperature);
- a few identities of the formulas (hand-checkable) hold.
"""

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools" / "reference"))

import mtro_ref  # noqa: E402

FIXTURE = ROOT / "crates" / "mtro" / "tests" / "fixtures" / "mtro_ref.json"


# NumPy's vectorised exp/log take different code paths on different CPUs
# (AVX-512 vs AVX2), so a regenerated float can differ in its last bits:
# seen 4e-13 relative on an AMD EPYC (AVX2) against a fixture written on a
# Sapphire Rapids (AVX-512). The Rust tests compare against the fixture at
# 1e-9 and looser, so 1e-11 relative still catches any real change.
FIXTURE_REL_TOL = 1e-11


def differences(committed, fresh, path=""):
    """Paths where `fresh` is not `committed` (floats: beyond FIXTURE_REL_TOL)."""
    if isinstance(committed, dict) and isinstance(fresh, dict):
        if committed.keys() != fresh.keys():
            return [f"{path}: keys {sorted(committed)} vs {sorted(fresh)}"]
        return [d for k in committed for d in differences(committed[k], fresh[k], f"{path}.{k}")]
    if isinstance(committed, list) and isinstance(fresh, list):
        if len(committed) != len(fresh):
            return [f"{path}: {len(committed)} vs {len(fresh)} entries"]
        return [d for i, (a, b) in enumerate(zip(committed, fresh))
                for d in differences(a, b, f"{path}[{i}]")]
    floats = isinstance(committed, float) or isinstance(fresh, float)
    if floats and not isinstance(committed, bool) and not isinstance(fresh, bool):
        if abs(committed - fresh) <= FIXTURE_REL_TOL * max(abs(committed), abs(fresh)):
            return []
    elif committed == fresh and type(committed) is type(fresh):
        return []
    return [f"{path}: committed {committed!r}, fresh {fresh!r}"]


def test_fixture_is_current():
    committed = json.loads(FIXTURE.read_text())
    fresh = json.loads(json.dumps(mtro_ref.generate(), separators=(",", ":")))
    diffs = differences(committed, fresh)
    assert not diffs, "regenerate: python3 tools/reference/mtro_ref.py --out " + str(
        FIXTURE.relative_to(ROOT)) + "\n" + "\n".join(diffs[:20])


def test_fixture_comparison_can_fail():
    assert differences({"a": [1.0, 2]}, {"a": [1.0 + 1e-14, 2]}) == []
    assert differences({"a": [1.0, 2]}, {"a": [1.0 + 1e-9, 2]}) != []
    assert differences({"a": [1.0, 2]}, {"a": [1.0, 3]}) != []
    assert differences({"a": 1}, {"b": 1}) != []
    assert differences([1.0], [1.0, 1.0]) != []


def test_notebook_law_matches_monte_carlo():
    rng = np.random.default_rng(3)
    logits = mtro_ref.f32(rng.normal(0.0, 2.0, 12))
    for n in (5, 128):
        s = mtro_ref.RefStrategy("notebook", 12, dict(mtro_ref.DEFAULT, notebook_samples=n), None)
        exact = s.target(logits)["p_target"]
        p = np.exp(mtro_ref.model_logp(logits, 0.75))
        trials = 40000
        draws = rng.choice(12, size=(trials, n), p=p / p.sum()).max(axis=1)
        freq = np.bincount(draws, minlength=12) / trials
        # binomial standard error <= 0.0025; 5 sigma
        assert np.max(np.abs(freq - exact)) < 0.0125, (n, freq, exact)


def notebook_ret_sample(rng, logits, opt_weight, temperature, num_samples):
    """The public notebook's return sampler, step by step, in NumPy: the
    optimality bias added to the raw logits, the logits repeated num_samples
    times, a categorical draw of temperature * logits each (Gumbel-max, as
    jax.random.categorical draws), the largest token kept."""
    logits = logits.astype(np.float64)
    if opt_weight > 0.0:
        logits = logits + opt_weight * np.linspace(0.0, 1.0, logits.shape[-1])
    scaled = temperature * np.repeat(logits[None, :], num_samples, axis=0)
    gumbel = -np.log(-np.log(rng.uniform(size=scaled.shape)))
    return np.argmax(scaled + gumbel, axis=-1).max()


def test_notebook_kappa_rule_matches_the_notebooks_procedure():
    rng = np.random.default_rng(11)
    logits = mtro_ref.f32(rng.normal(0.0, 2.0, 12))
    for n, kappa in ((1, 10.0), (128, 10.0), (5, 3.5)):
        params = dict(mtro_ref.DEFAULT, notebook_samples=n, kappa=kappa, kappa_rule="notebook")
        exact = mtro_ref.RefStrategy("mgdt", 12, params, None).target(logits)["p_target"]
        trials = 20000
        draws = [notebook_ret_sample(rng, logits, kappa, 0.75, n) for _ in range(trials)]
        freq = np.bincount(draws, minlength=12) / trials
        # binomial standard error <= 0.0036; 5 sigma
        assert np.max(np.abs(freq - exact)) < 0.018, (n, kappa, freq, exact)


def test_notebook_kappa_rule_is_an_effective_kappa_times_the_temperature():
    # one draw: softmax(0.75 (z + 10 lin)) = the paper's rule with kappa 7.5
    rng = np.random.default_rng(12)
    logits = mtro_ref.f32(rng.normal(0.0, 2.0, 12))
    nb = mtro_ref.RefStrategy("mgdt", 12, dict(mtro_ref.DEFAULT, notebook_samples=1, kappa_rule="notebook"),
                              None).target(logits)["p_target"]
    paper75 = mtro_ref.RefStrategy("mgdt", 12, dict(mtro_ref.DEFAULT, kappa=7.5), None).target(logits)["p_target"]
    paper10 = mtro_ref.RefStrategy("mgdt", 12, mtro_ref.DEFAULT, None).target(logits)["p_target"]
    np.testing.assert_allclose(nb, paper75, rtol=0, atol=1e-14)
    assert np.max(np.abs(nb - paper10)) > 1e-3
    # 128 draws move the mass further up than one draw
    nb128 = mtro_ref.RefStrategy("mgdt", 12, dict(mtro_ref.DEFAULT, kappa_rule="notebook"), None).target(
        logits)["p_target"]
    r = np.arange(12)
    assert nb128 @ r > nb @ r


def test_percentile_is_mean_of_9th_and_10th_for_18_logits():
    rng = np.random.default_rng(5)
    for _ in range(20):
        x = mtro_ref.f32(rng.normal(0.0, 3.0, 18))
        v = np.sort(x)
        perc, p = mtro_ref.action_distribution(x, 1.0, 50.0)
        assert abs(perc - (float(v[8]) + float(v[9])) / 2) <= 1e-6 * max(1.0, abs(perc))
        assert (p > 0).sum() == 9 and abs(p.sum() - 1.0) < 1e-12


def test_identities():
    rng = np.random.default_rng(9)
    stats = mtro_ref.STATS12["basic"]
    params = dict(mtro_ref.DEFAULT, return_min=-2, l=2)
    seq = [mtro_ref.f32(rng.normal(0.0, 2.0, 12)) for _ in range(4)]
    m = mtro_ref.RefStrategy("mtro", 12, params, stats)
    nb = mtro_ref.RefStrategy("mtro-no-barp", 12, params, stats)
    nv = mtro_ref.RefStrategy("naive", 12, params, stats)
    outs = [(m.target(x), nb.target(x), nv.target(x)) for x in seq]
    # steps 1..l: alpha = 1, so mtro = naive = mtro-no-barp
    for a, b, c in outs[:2]:
        assert a["alpha"] == 1.0 and a["kl"] is None
        np.testing.assert_allclose(a["p_target"], b["p_target"], atol=1e-15)
        np.testing.assert_allclose(c["p_target"], b["p_target"], atol=1e-15)
    # step l+1: alpha = 1 + KL(mean P_model over steps 1..l || floored Q)
    pbar = (outs[0][0]["p_model"] + outs[1][0]["p_model"]) / 2
    n = np.array(stats["n"], float)
    q = np.where(n == 0, 1e-6, n / n.sum())
    q = q / q.sum()
    kl = float(np.sum(pbar * np.log(pbar / q)))
    assert abs(outs[2][0]["alpha"] - (1 + kl)) < 1e-12
    assert outs[3][0]["alpha"] == outs[2][0]["alpha"]
    # mtro's support is DERD's support
    derd = np.array(stats["n_expert"]) > 0
    assert np.all((outs[3][0]["p_target"] > 0) == derd)
