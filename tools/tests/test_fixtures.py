"""The committed fixtures: reproducible from make_fixtures.py, and covering the cases."""

from __future__ import annotations

import hashlib
import io
import subprocess
import sys

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file

from conftest import FIXTURES, MAKE_FIXTURES

import convert_checkpoint
import make_fixtures
import mgdt_ref

NAMES = [f.name for f in make_fixtures.FIXTURES]
INPUTS = ("observations", "returns", "actions", "rewards")
OUTPUTS = ("return_logits", "action_logits", "reward_logits")


def outputs(cfg):
    """The logits a fixture holds: no reward logits without a reward head."""
    return OUTPUTS if cfg.predict_reward else OUTPUTS[:2]


def fixture_config(name):
    return next(f for f in make_fixtures.FIXTURES if f.name == name).config
# Expected logits are float64 results cast to float32; a different BLAS summation
# order (another CPU) may move a value by ~1e-15 and, rarely, flip its last f32 bit.
LOGIT_TOL = 1e-6


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("fixtures")
    done = subprocess.run([sys.executable, str(MAKE_FIXTURES), "--out-dir", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out


def load_checkpoint_safely(path):
    return convert_checkpoint.SafeUnpickler(io.BytesIO(path.read_bytes())).load()


@pytest.mark.parametrize("name", NAMES)
def test_regenerating_reproduces_the_committed_files(name, regenerated):
    new, old = regenerated / name, FIXTURES / name
    assert sorted(p.name for p in new.iterdir()) == sorted(p.name for p in old.iterdir()) == [
        "README.md", "cases.safetensors", "checkpoint.pkl", "model.safetensors", "policy.safetensors"]
    # checkpoint.pkl: same structure and bit-identical arrays.
    (p_new, s_new), (p_old, s_old) = load_checkpoint_safely(new / "checkpoint.pkl"), load_checkpoint_safely(
        old / "checkpoint.pkl")
    assert s_new == s_old == {}
    assert list(p_new) == list(p_old)
    for module in p_old:
        assert list(p_new[module]) == list(p_old[module])
        for pname, arr in p_old[module].items():
            assert p_new[module][pname].dtype == arr.dtype == np.float32
            assert p_new[module][pname].tobytes() == arr.tobytes(), (module, pname)
    # model.safetensors: same tensors; same metadata, the hash being that of each folder's own pickle.
    m_new, m_old = load_file(str(new / "model.safetensors")), load_file(str(old / "model.safetensors"))
    assert set(m_new) == set(m_old)
    for key in m_old:
        assert m_new[key].tobytes() == m_old[key].tobytes(), key
    with safe_open(str(new / "model.safetensors"), "np") as f:
        meta_new = f.metadata()
    with safe_open(str(old / "model.safetensors"), "np") as f:
        meta_old = f.metadata()
    assert meta_old["mgdt.source_sha256"] == hashlib.sha256((old / "checkpoint.pkl").read_bytes()).hexdigest()
    assert meta_new["mgdt.source_sha256"] == hashlib.sha256((new / "checkpoint.pkl").read_bytes()).hexdigest()
    meta_new.pop("mgdt.source_sha256")
    meta_old.pop("mgdt.source_sha256")
    assert meta_new == meta_old
    # cases.safetensors: identical inputs, expected logits within LOGIT_TOL.
    c_new, c_old = load_file(str(new / "cases.safetensors")), load_file(str(old / "cases.safetensors"))
    assert set(c_new) == set(c_old) == set(INPUTS + outputs(fixture_config(name)))
    for key in INPUTS:
        assert c_new[key].dtype == c_old[key].dtype and c_new[key].tobytes() == c_old[key].tobytes(), key
    for key in outputs(fixture_config(name)):
        assert c_new[key].dtype == np.float32 and c_new[key].shape == c_old[key].shape
        assert np.abs(c_new[key] - c_old[key]).max() <= LOGIT_TOL, key
    # policy.safetensors: identical logit rows, probabilities within LOGIT_TOL.
    q_new, q_old = load_file(str(new / "policy.safetensors")), load_file(str(old / "policy.safetensors"))
    assert set(q_new) == set(q_old)
    for key in q_old:
        assert q_new[key].dtype == q_old[key].dtype and q_new[key].shape == q_old[key].shape, key
        assert np.abs(q_new[key] - q_old[key]).max() <= LOGIT_TOL, key
    assert (new / "README.md").read_text() == (old / "README.md").read_text()


@pytest.mark.parametrize("name", NAMES)
def test_committed_cases_cover_what_they_claim(name):
    fx = next(f for f in make_fixtures.FIXTURES if f.name == name)
    cfg = fx.config
    c = load_file(str(FIXTURES / name / "cases.safetensors"))
    b, t = c["returns"].shape
    assert 8 <= b <= 12 and t == cfg.window
    assert c["observations"].shape == (b, t, 84, 84, 1) and c["observations"].dtype == np.uint8
    assert c["returns"].dtype == np.int32 and c["actions"].dtype == np.int32 and c["rewards"].dtype == np.float32
    assert c["return_logits"].shape == (b, t, cfg.num_returns)
    assert c["action_logits"].shape == (b, t, 18)
    if cfg.predict_reward:
        assert c["reward_logits"].shape == (b, t, 4)
    else:
        assert "reward_logits" not in c
    assert set(c["actions"].ravel().tolist()) == set(range(18))
    r0 = c["returns"][:, 0].tolist()
    lo, hi = cfg.return_min, cfg.return_max
    assert {hi - 1, hi, lo} <= set(r0) and min(r0) < lo and max(r0) > hi
    rew = c["rewards"].ravel()
    assert (rew > 0).any() and (rew < 0).any() and (rew == 0).any()
    assert 0.5 in rew and -3.0 in rew
    # Row 0: the episode start window, window-1 all-zero padding steps then a frame.
    assert not c["observations"][0, : t - 1].any() and c["observations"][0, t - 1].any()
    assert not c["actions"][0].any() and not c["rewards"][0].any()
    # Both frame kinds: noise (many distinct values) and mostly black Atari-like.
    fractions_black = (c["observations"].reshape(b * t, -1) == 0).mean(axis=1)
    assert (fractions_black > 0.7).sum() >= 5 and (fractions_black < 0.05).sum() >= 5
    # Rows that differ only by a return that clamps to the same token give identical logits,
    # and inputs that differ elsewhere do not.
    for a, z in ((2, 3), (2, 4), (5, 6)):
        for key in outputs(cfg):
            np.testing.assert_array_equal(c[key][a], c[key][z])
    assert np.abs(c["action_logits"][0] - c["action_logits"][1]).max() > 1e-3
    for key in outputs(cfg):
        flat = c[key].reshape(b, -1)
        distinct = {flat[i].tobytes() for i in range(b)}
        assert len(distinct) == b - 3, key
        assert np.abs(c[key]).max() < 20 and c[key].std() > 0.3


@pytest.mark.parametrize("name", NAMES)
def test_committed_cases_are_the_reference_outputs_of_the_committed_model(name):
    fx = next(f for f in make_fixtures.FIXTURES if f.name == name)
    c = load_file(str(FIXTURES / name / "cases.safetensors"))
    tensors = load_file(str(FIXTURES / name / "model.safetensors"))
    params = {}
    for key, arr in tensors.items():
        module, pname = key.rsplit("/", 1)
        params.setdefault(module, {})[pname] = arr
    assert ("decision_transformer/~_embed_inputs/embed_2" in params) == fx.config.predict_reward
    assert ("decision_transformer/rew_linear" in params) == fx.config.predict_reward
    got = mgdt_ref.forward(params, fx.config, *(c[k] for k in INPUTS))
    assert (got[2] is None) == (not fx.config.predict_reward)
    for key, arr in zip(outputs(fx.config), got):
        assert np.abs(arr - c[key]).max() <= LOGIT_TOL, key


@pytest.mark.parametrize("name", NAMES)
def test_fixture_files_stay_small(name):
    for path in (FIXTURES / name).iterdir():
        assert path.stat().st_size < 2_000_000, path


@pytest.mark.parametrize("name", NAMES)
def test_committed_policy_cases(name):
    c = load_file(str(FIXTURES / name / "cases.safetensors"))
    q = load_file(str(FIXTURES / name / "policy.safetensors"))
    b = c["returns"].shape[0]
    np.testing.assert_array_equal(q["action_logits"][:b], c["action_logits"][:, -1])
    np.testing.assert_array_equal(q["return_logits"], c["return_logits"][:, 0])
    assert q["action_probs"].dtype == np.float64 and q["return_probs_kappa10"].dtype == np.float64
    # 9 of 18 actions survive the median cut, except the last hand-made row: 11 x -2.5,
    # 6 x 4.0, 1 x 6.0 has median -2.5 and keeps 7. Rows sum to 1.
    kept = (q["action_probs"] > 0).sum(axis=1)
    assert (kept[:-1] == 9).all() and kept[-1] == 7
    for key in ("action_probs", "return_probs_kappa10", "return_probs_kappa0"):
        np.testing.assert_allclose(q[key].sum(axis=1), 1.0, rtol=0, atol=1e-12)
    # Hand-made row 0 is the ramp 0..17: keeps 9..17 with softmax weights.
    ramp = q["action_probs"][b]
    want = np.where(np.arange(18) >= 9, np.exp(np.arange(18) - 17.0), 0.0)
    np.testing.assert_allclose(ramp, want / want.sum(), rtol=0, atol=1e-15)
    # kappa 10 shifts mass to high returns compared with kappa 0.
    r = np.arange(q["return_logits"].shape[1])
    assert ((q["return_probs_kappa10"] @ r) > (q["return_probs_kappa0"] @ r)).all()
    z = q["return_logits"][0].astype(np.float64)
    e = np.exp(0.75 * (z - z.max()))
    np.testing.assert_allclose(q["return_probs_kappa0"][0], e / e.sum(), rtol=1e-12, atol=0)
    e10 = e * np.exp(10.0 * np.linspace(0.0, 1.0, z.size))
    np.testing.assert_allclose(q["return_probs_kappa10"][0], e10 / e10.sum(), rtol=1e-12, atol=0)
