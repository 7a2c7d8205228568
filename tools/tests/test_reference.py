"""Checks of the NumPy reference itself, against hand-computed values and a
second, loop-based implementation written separately in this file."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import DATA

import mgdt_ref
from mgdt_ref import MgdtConfig

# A model small enough for a per-token loop implementation: 84/42 = 2x2 patches.
SMALL = dict(d_model=16, num_layers=2, num_heads=2, key_size=8, patch_size=42, window=2)


def random_inputs(cfg: MgdtConfig, batch: int, seed: int):
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 256, size=(batch, cfg.window, 84, 84, 1), dtype=np.uint8)
    returns = rng.integers(cfg.return_min - 5, cfg.return_max + 5, size=(batch, cfg.window)).astype(np.int32)
    actions = rng.integers(0, cfg.num_actions, size=(batch, cfg.window)).astype(np.int32)
    rewards = rng.choice(np.array([-2.0, -0.5, 0.0, 0.5, 3.0], np.float32), size=(batch, cfg.window))
    return obs, returns, actions, rewards


# ---------------------------------------------------------------------------
# Hand-computed pieces
# ---------------------------------------------------------------------------


def test_reward_classes_by_sign():
    got = mgdt_ref.reward_tokens(np.array([2.0, 0.5, 1e-6, 0.0, -0.0, -3.0, -1e-3, 100.0]))
    assert got.tolist() == [1, 1, 1, 0, 0, 3, 3, 1]


def test_return_tokens_clip_and_clamp_released_range():
    cfg = mgdt_ref.RELEASED_CONFIG
    got = mgdt_ref.return_tokens(np.array([-1000, -35, -21, -20, -19, 0, 42, 98, 99, 100, 101, 250]), cfg)
    assert got.tolist() == [0, 0, 0, 0, 1, 20, 62, 118, 119, 119, 119, 119]


def test_return_tokens_follow_the_config_range():
    cfg = MgdtConfig(d_model=8, num_layers=1, num_heads=1, key_size=8, num_returns=60, return_min=-10)
    got = mgdt_ref.return_tokens(np.array([-30, -10, -9, 0, 49, 50, 51]), cfg)
    assert got.tolist() == [0, 0, 1, 10, 59, 59, 59]


# Window 2 of [4 patches, return, action, reward]: slot 11 is the dropped return token.
HAND_MASK = """
11110000000000
11110000000000
11110000000000
11110000000000
11111000000000
11111100000000
11111110000000
11111111111000
11111111111000
11111111111000
11111111111000
11111111111000
11111111111010
11111111111011
"""


def test_attention_mask_by_hand():
    cfg = MgdtConfig(**SMALL)
    want = np.array([[c == "1" for c in line] for line in HAND_MASK.split()], dtype=bool)
    assert mgdt_ref.attention_mask(cfg).shape == (14, 14)
    np.testing.assert_array_equal(mgdt_ref.attention_mask(cfg), want)


def test_attention_mask_without_single_return_token_keeps_every_return():
    cfg = MgdtConfig(**SMALL, single_return_token=False)
    want = np.array([[c == "1" for c in line] for line in HAND_MASK.split()], dtype=bool)
    want[11:, 11] = True  # the return token of timestep 1 is now a normal causal key
    np.testing.assert_array_equal(mgdt_ref.attention_mask(cfg), want)


def test_attention_mask_pattern_tiny_window_4(tiny_config):
    m = mgdt_ref.attention_mask(tiny_config)
    assert m.shape == (156, 156)
    # Patch 0 of frame 0 sees all 36 patches of its frame, nothing after them.
    assert m[0, :36].all() and not m[0, 36:].any()
    # Patch 0 of frame 2 (slot 78) sees every earlier slot but the dropped return of frame 1
    # (slot 75) and the whole patch block of its own frame.
    assert m[78, :114].sum() == 114 - 1 and not m[78, 75]
    assert not m[78, 114:].any()
    # Dropped return columns (timesteps 1..3) are off for every query, themselves included.
    for slot in (75, 114, 153):
        assert not m[:, slot].any()
    # The first timestep's return (slot 36) is a key for every later slot.
    assert m[36:, 36].all() and not m[:36, 36].any()
    # The last action slot (154) sees 154 + 1 slots minus the 3 dropped returns.
    assert m[154].sum() == 155 - 3


def test_layer_norm_by_hand():
    x = np.array([1.0, 2.0, 3.0, 6.0])
    mean, var = 3.0, (4 + 1 + 0 + 9) / 4
    want = [(v - mean) / math.sqrt(var + 1e-5) * 2.0 + 0.5 for v in x]
    np.testing.assert_allclose(mgdt_ref.layer_norm(x, 2.0, 0.5), want, rtol=0, atol=1e-14)


def test_gelu_tanh_by_hand():
    # 0.5 * 1 * (1 + tanh(sqrt(2/pi) * 1.044715))
    assert mgdt_ref.gelu_tanh(np.array(1.0)) == pytest.approx(0.8411919906082768, abs=1e-15)
    inner = math.sqrt(2 / math.pi) * (-3.0 + 0.044715 * -27.0)
    assert mgdt_ref.gelu_tanh(np.array(-3.0)) == pytest.approx(-1.5 * (1 + math.tanh(inner)), abs=1e-15)
    # The exact (erf) GELU would give -0.0040496; the tanh form must not be it.
    assert abs(mgdt_ref.gelu_tanh(np.array(-3.0)) - (-0.0040496)) > 1e-4


def test_patch_embedding_matches_a_direct_convolution(tiny_config):
    cfg = tiny_config
    rng = np.random.default_rng(3)
    frame = rng.random((84, 84, 1))
    w = rng.normal(size=(14, 14, 1, cfg.d_model))
    b = rng.normal(size=(cfg.d_model,))
    got = mgdt_ref.patch_embed(frame, w, b, cfg)
    assert got.shape == (36, cfg.d_model)
    for row, col in ((0, 0), (0, 5), (2, 3), (5, 0), (5, 5)):
        window = frame[row * 14 : row * 14 + 14, col * 14 : col * 14 + 14, 0]
        want = np.einsum("ij,ijd->d", window, w[:, :, 0, :]) + b
        np.testing.assert_allclose(got[row * 6 + col], want, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------
# A second implementation, one token and one head at a time
# ---------------------------------------------------------------------------


def loop_forward(params, cfg: MgdtConfig, obs, returns, actions, rewards):
    """Per-token, per-head re-implementation straight from the written spec."""
    P = (84 // cfg.patch_size) ** 2
    per_row = 84 // cfg.patch_size
    K = P + (3 if cfg.predict_reward else 2)
    S = cfg.window * K
    root, emb, seq = "decision_transformer", "decision_transformer/~_embed_inputs", "decision_transformer/~/sequence"

    def g(m, n):
        return np.asarray(params[m][n], dtype=np.float64)

    def ln(v, m):
        mu = sum(v) / len(v)
        var = sum((x - mu) ** 2 for x in v) / len(v)
        return np.array([(x - mu) / math.sqrt(var + 1e-5) for x in v]) * g(m, "scale") + g(m, "offset")

    def gelu(v):
        return np.array([0.5 * x * (1 + math.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3))) for x in v])

    def dropped(slot):
        return cfg.single_return_token and slot % K == P and slot // K > 0

    def visible(q, k):
        block = q // K == k // K and q % K < P and k % K < P
        return (k <= q or block) and not dropped(k)

    ps = cfg.patch_size
    out_r, out_a, out_w = [], [], []
    for b in range(obs.shape[0]):
        tokens = []
        for t in range(cfg.window):
            frame = obs[b, t, :, :, 0].astype(np.float64) / 255.0
            for i in range(P):
                r, c = divmod(i, per_row)
                patch = frame[r * ps : (r + 1) * ps, c * ps : (c + 1) * ps]
                vec = np.zeros(cfg.d_model)
                for kh in range(ps):
                    for kw in range(ps):
                        vec += patch[kh, kw] * g(f"{emb}/image_emb", "w")[kh, kw, 0]
                tokens.append(vec + g(f"{emb}/image_emb", "b") + g(root, "image_pos_enc")[0, 0, i])
            ret = min(max(int(returns[b, t]), cfg.return_min), cfg.return_min + cfg.num_returns) - cfg.return_min
            tokens.append(g(f"{emb}/embed", "embeddings")[min(ret, cfg.num_returns - 1)])
            tokens.append(g(f"{emb}/embed_1", "embeddings")[int(actions[b, t])])
            if cfg.predict_reward:
                rw = float(rewards[b, t])
                cls = 1 if rw > 0 else (3 if rw < 0 else 0)
                tokens.append(g(f"{emb}/embed_2", "embeddings")[cls])
        h = [tok + g(root, "positional_embeddings")[s] for s, tok in enumerate(tokens)]
        h = [np.zeros(cfg.d_model) if dropped(s) else v for s, v in enumerate(h)]
        for layer in range(cfg.num_layers):
            pre = f"{seq}/h{layer}"
            y = [ln(v, f"{pre}_ln_1") for v in h]
            proj = {n: [v @ g(f"{pre}_attn/{n}", "w") + g(f"{pre}_attn/{n}", "b") for v in y]
                    for n in ("query", "key", "value")}
            new_h = []
            for q in range(S):
                heads_out = []
                for hd in range(cfg.num_heads):
                    sl = slice(hd * cfg.key_size, (hd + 1) * cfg.key_size)
                    logits = [float(proj["query"][q][sl] @ proj["key"][k][sl]) / math.sqrt(cfg.key_size)
                              if visible(q, k) else -1e30 for k in range(S)]
                    mx = max(logits)
                    ws = [math.exp(x - mx) for x in logits]
                    tot = sum(ws)
                    heads_out.append(sum((w / tot) * proj["value"][k][sl] for k, w in enumerate(ws)))
                o = np.concatenate(heads_out) @ g(f"{pre}_attn/linear", "w") + g(f"{pre}_attn/linear", "b")
                new_h.append(h[q] + o)
            h = new_h
            h = [v + gelu(ln(v, f"{pre}_ln_2") @ g(f"{pre}_mlp/linear", "w") + g(f"{pre}_mlp/linear", "b"))
                 @ g(f"{pre}_mlp/linear_1", "w") + g(f"{pre}_mlp/linear_1", "b") for v in h]
        h = [ln(v, f"{seq}/ln_f") for v in h]
        out_r.append([h[t * K + P - 1] @ g(f"{root}/ret_linear", "w") + g(f"{root}/ret_linear", "b")
                      for t in range(cfg.window)])
        out_a.append([h[t * K + P] @ g(f"{root}/act_linear", "w") + g(f"{root}/act_linear", "b")
                      for t in range(cfg.window)])
        if cfg.predict_reward:
            out_w.append([h[t * K + P + 1] @ g(f"{root}/rew_linear", "w") + g(f"{root}/rew_linear", "b")
                          for t in range(cfg.window)])
    return np.array(out_r), np.array(out_a), (np.array(out_w) if cfg.predict_reward else None)


@pytest.mark.parametrize("single_return_token", [True, False])
@pytest.mark.parametrize("predict_reward", [True, False])
def test_forward_matches_loop_implementation(single_return_token, predict_reward):
    cfg = MgdtConfig(**SMALL, single_return_token=single_return_token, predict_reward=predict_reward)
    params = mgdt_ref.init_params(cfg, seed=11)
    obs, returns, actions, rewards = random_inputs(cfg, batch=2, seed=12)
    got = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    want = loop_forward(params, cfg, obs, returns, actions, rewards)
    assert got[0].shape == (2, 2, 120) and got[1].shape == (2, 2, 18)
    for g_, w_ in zip(got, want):
        if w_ is None:
            assert g_ is None
        else:
            np.testing.assert_allclose(g_, w_, rtol=0, atol=1e-10)


def test_loop_implementation_differs_from_a_wrong_mask():
    # Guard that the comparison above can fail: a forward with a plain causal mask
    # (no patch block) must not match.
    cfg = MgdtConfig(**SMALL)
    params = mgdt_ref.init_params(cfg, seed=11)
    obs, returns, actions, rewards = random_inputs(cfg, batch=1, seed=12)
    want = loop_forward(params, cfg, obs, returns, actions, rewards)
    original = mgdt_ref.attention_mask
    try:
        s = cfg.seq_len
        mgdt_ref.attention_mask = lambda c: np.tril(np.ones((s, s), dtype=bool)) & mgdt_ref.token_keep(c)[None, :]
        wrong = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    finally:
        mgdt_ref.attention_mask = original
    assert np.abs(wrong[0] - want[0]).max() > 1e-3


# ---------------------------------------------------------------------------
# Properties of the full model at the tiny fixture's size
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_model():
    import make_fixtures

    cfg = make_fixtures.FIXTURES[0].config
    return cfg, mgdt_ref.init_params(cfg, seed=5)


def test_masked_return_tokens_change_nothing(tiny_model):
    cfg, params = tiny_model
    obs, returns, actions, rewards = random_inputs(cfg, batch=1, seed=21)
    base = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    for t in (1, 2, 3):
        changed = returns.copy()
        changed[0, t] = returns[0, t] + 37 if returns[0, t] < 40 else returns[0, t] - 37
        out = mgdt_ref.forward(params, cfg, obs, changed, actions, rewards)
        for a, b in zip(base, out):
            np.testing.assert_array_equal(a, b)


def test_first_return_token_changes_the_logits_after_it(tiny_model):
    cfg, params = tiny_model
    obs, returns, actions, rewards = random_inputs(cfg, batch=1, seed=21)
    returns[0, 0] = 0
    base = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    returns[0, 0] = 60
    out = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    # Return logits of timestep 0 come from the last patch, before the return token.
    np.testing.assert_array_equal(base[0][:, 0], out[0][:, 0])
    assert np.abs(base[1] - out[1]).min(axis=-1).max() > 0  # every timestep's action logits move
    assert (np.abs(base[1] - out[1]).max(axis=-1) > 1e-4).all()
    assert np.abs(base[0][:, 1:] - out[0][:, 1:]).max() > 1e-4


def test_return_100_acts_as_99_and_minus_35_as_minus_20(tiny_model):
    cfg, params = tiny_model
    obs, returns, actions, rewards = random_inputs(cfg, batch=1, seed=22)
    outs = {}
    for r in (99, 100, 250, -20, -35, 98):
        returns[0, 0] = r
        outs[r] = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    for a, b in ((99, 100), (99, 250), (-20, -35)):
        for x, y in zip(outs[a], outs[b]):
            np.testing.assert_array_equal(x, y)
    assert np.abs(outs[98][1] - outs[99][1]).max() > 1e-4


def test_later_tokens_do_not_change_earlier_logits(tiny_model):
    cfg, params = tiny_model
    obs, returns, actions, rewards = random_inputs(cfg, batch=1, seed=23)
    base = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    # The last action token is seen by the last reward head only.
    act2 = actions.copy()
    act2[0, 3] = (actions[0, 3] + 5) % 18
    out = mgdt_ref.forward(params, cfg, obs, returns, act2, rewards)
    np.testing.assert_array_equal(base[0], out[0])
    np.testing.assert_array_equal(base[1], out[1])
    np.testing.assert_array_equal(base[2][:, :3], out[2][:, :3])
    assert np.abs(base[2][:, 3] - out[2][:, 3]).max() > 1e-4
    # A change in the last frame leaves timesteps 0..2 alone but moves timestep 3.
    obs2 = obs.copy()
    obs2[0, 3] = 255 - obs2[0, 3]
    out = mgdt_ref.forward(params, cfg, obs2, returns, actions, rewards)
    for a, b in zip(base, out):
        np.testing.assert_array_equal(a[:, :3], b[:, :3])
        assert np.abs(a[:, 3] - b[:, 3]).max() > 1e-4


def test_every_return_token_counts_without_single_return_token():
    cfg = MgdtConfig(**SMALL, single_return_token=False)
    params = mgdt_ref.init_params(cfg, seed=13)
    obs, returns, actions, rewards = random_inputs(cfg, batch=1, seed=14)
    returns[0, 1] = 0
    base = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    returns[0, 1] = 50
    out = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    np.testing.assert_array_equal(base[1][:, 0], out[1][:, 0])
    assert np.abs(base[1][:, 1] - out[1][:, 1]).max() > 1e-4


def test_forward_rejects_bad_inputs(tiny_model):
    cfg, params = tiny_model
    obs, returns, actions, rewards = random_inputs(cfg, batch=1, seed=24)
    bad = actions.copy()
    bad[0, 2] = 18
    with pytest.raises(ValueError, match="actions: expected values in 0..17, found range"):
        mgdt_ref.forward(params, cfg, obs, returns, bad, rewards)
    with pytest.raises(ValueError, match=r"observations: expected shape \(1, 4, 84, 84, 1\)"):
        mgdt_ref.forward(params, cfg, obs[:, :3], returns[:, :3], actions[:, :3], rewards[:, :3])
    with pytest.raises(ValueError, match="observations: expected dtype uint8"):
        mgdt_ref.forward(params, cfg, obs.astype(np.float32), returns, actions, rewards)
    nan = rewards.copy()
    nan[0, 0] = np.nan
    with pytest.raises(ValueError, match="rewards: found NaN"):
        mgdt_ref.forward(params, cfg, obs, returns, actions, nan)


# ---------------------------------------------------------------------------
# Sampling distributions
# ---------------------------------------------------------------------------


def test_action_distribution_keeps_strictly_above_the_median():
    logits = np.array([3.0, 17.0, 0.0, 9.0, 12.0, 1.0, 8.0, 16.0, 5.0,
                       10.0, 2.0, 15.0, 4.0, 13.0, 7.0, 14.0, 6.0, 11.0])
    # Sorted 0..17: the 50th percentile is (8 + 9) / 2 = 8.5; 9..17 are kept.
    probs = mgdt_ref.action_distribution(logits)
    kept = logits > 8.5
    want = np.where(kept, np.exp(logits - 17.0), 0.0)
    want /= want.sum()
    np.testing.assert_allclose(probs, want, rtol=0, atol=1e-15)
    assert (probs[~kept] == 0).all() and kept.sum() == 9
    hot = mgdt_ref.action_distribution(logits, inv_temp=2.0)
    want2 = np.where(kept, np.exp(2 * (logits - 17.0)), 0.0)
    np.testing.assert_allclose(hot, want2 / want2.sum(), rtol=0, atol=1e-15)


def test_action_distribution_ties_at_the_percentile_are_dropped():
    logits = np.array([0.0] * 9 + [1.0] * 9)  # percentile = 0.5
    probs = mgdt_ref.action_distribution(logits)
    np.testing.assert_allclose(probs, [0.0] * 9 + [1 / 9] * 9, rtol=0, atol=1e-15)
    logits = np.array([0.0] * 8 + [1.0] * 10)  # percentile = 1.0: only values > 1 survive -> none
    with pytest.raises(ValueError, match="no logit is strictly above"):
        mgdt_ref.action_distribution(logits)


def test_mgdt_return_distribution_by_hand():
    probs = mgdt_ref.mgdt_return_distribution(np.zeros(3), inv_temp=0.75, kappa=10)
    want = np.exp([0.0, 5.0, 10.0])
    np.testing.assert_allclose(probs, want / want.sum(), rtol=1e-14, atol=0)
    z = np.array([0.3, -1.2, 2.0, 0.0])
    probs = mgdt_ref.mgdt_return_distribution(z, inv_temp=0.75, kappa=0)
    want = np.exp(0.75 * z)
    np.testing.assert_allclose(probs, want / want.sum(), rtol=1e-14, atol=0)


# ---------------------------------------------------------------------------
# Layout and random initialisation
# ---------------------------------------------------------------------------


def released_table():
    rows = {}
    total = None
    for line in (DATA / "mgdt-200m-params.tsv").read_text().splitlines():
        if line.startswith("# total parameters:"):
            total = int(line.split(":")[1].split()[0])
            continue
        if not line or line.startswith("module\t"):
            continue
        module, name, shape, dtype = line.split("\t")
        assert dtype == "float32"
        rows[(module, name)] = tuple(int(x) for x in shape.split(","))
    return rows, total


def test_param_shapes_match_the_released_checkpoint_table():
    rows, total = released_table()
    shapes = mgdt_ref.param_shapes(mgdt_ref.RELEASED_CONFIG)
    got = {(m, n): s for m, names in shapes.items() for n, s in names.items()}
    assert got == rows
    assert len(got) == 175
    assert sum(int(np.prod(s)) for s in got.values()) == total == 197638542


def test_init_params_is_deterministic_and_not_trivial(tiny_config):
    a = mgdt_ref.init_params(tiny_config, seed=1)
    b = mgdt_ref.init_params(tiny_config, seed=1)
    c = mgdt_ref.init_params(tiny_config, seed=2)
    shapes = mgdt_ref.param_shapes(tiny_config)
    for module, names in shapes.items():
        for name, shape in names.items():
            arr = a[module][name]
            assert arr.dtype == np.float32 and arr.shape == shape
            np.testing.assert_array_equal(arr, b[module][name])
            assert not np.array_equal(arr, c[module][name])
            if name in ("b", "offset"):
                assert np.abs(arr).mean() > 0.05
            if name == "scale":
                assert np.abs(arr - 1).mean() > 0.05


def test_same_code_runs_under_jax_jit():
    # Optional: JAX is not a requirement of the tools; this runs where it is installed.
    jax = pytest.importorskip("jax")
    jnp = pytest.importorskip("jax.numpy")
    cfg = MgdtConfig(**SMALL)
    params = mgdt_ref.init_params(cfg, seed=31)
    obs, returns, actions, rewards = random_inputs(cfg, batch=2, seed=32)
    want = mgdt_ref.forward(params, cfg, obs, returns, actions, rewards)
    jparams = {m: {n: jnp.asarray(a) for n, a in names.items()} for m, names in params.items()}
    fn = jax.jit(lambda p, o, r, a, w: mgdt_ref.forward(p, cfg, o, r, a, w, xp=jnp, dtype=jnp.float32))
    got = fn(jparams, obs, returns, actions, rewards)
    for g_, w_ in zip(got, want):
        assert np.abs(np.asarray(g_) - w_).max() < 1e-4
