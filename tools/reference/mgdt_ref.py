"""Independent reference of the Multi-Game Decision Transformer forward pass.

Written from the project's specification (``spec/mgdt.md``), not from any
public implementation. It is the ground truth the Rust engine is compared
against: the committed fixtures under ``tests/fixtures/`` hold its outputs,
computed in float64.

Where it sits in the data flow (emulator -> preprocessing -> window -> model
-> target-return strategy -> action -> emulator): this module is the "model"
step (``forward``) plus the reference's two sampling distributions
(``mgdt_return_distribution`` for the target return, ``action_distribution``
for the action).

Parameters use the OFFICIAL checkpoint layout: ``params[module][name]`` with
the module/parameter names of the released Haiku model (see
``param_shapes``). The functions take an array module ``xp`` (default NumPy)
so that the same code can run under ``jax.numpy`` for benchmarks; the fixture
path needs NumPy only. Input validation that has to look at values (action
range, NaN rewards) only runs for NumPy inputs, because traced JAX values
cannot be inspected.

The released model has ``predict_reward = True`` and
``single_return_token = True``; both switches are supported for other models.
A model without ``predict_reward`` has neither the reward embedding
(``embed_2``) nor the reward head (``rew_linear``), as in the public model.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

#: Top-level Haiku module of the model (position encodings, output heads).
ROOT = "decision_transformer"
#: Prefix of the transformer stack's modules (blocks ``hN_*`` and ``ln_f``).
SEQUENCE = "decision_transformer/~/sequence"
#: Prefix of the input-embedding modules (patch conv and token tables).
EMBED = "decision_transformer/~_embed_inputs"

#: Epsilon of every LayerNorm (Haiku's default).
LAYER_NORM_EPS = 1e-5
#: Value written into masked attention logits (a finite number, not -inf).
MASKED_LOGIT = -1e30
#: Key size of every attention head in the public model, which builds
#: ``d_model // HEAD_KEY_SIZE`` heads (and requires d_model to be a multiple of it).
HEAD_KEY_SIZE = 64
#: Reward classes produced from a raw reward's sign (class 2, "episode end",
#: only exists in training data).
REWARD_CLASS_POSITIVE = 1
REWARD_CLASS_NEGATIVE = 3
REWARD_CLASS_ZERO = 0

Params = Mapping[str, Mapping[str, Any]]


@dataclasses.dataclass(frozen=True)
class MgdtConfig:
    """Shape configuration of an MGDT model; every size is a value, none is fixed.

    The defaults of the optional fields are those of the released model
    (``RELEASED_CONFIG``).
    """

    d_model: int
    num_layers: int
    num_heads: int
    key_size: int = 64
    patch_size: int = 14
    image_height: int = 84
    image_width: int = 84
    image_channels: int = 1
    window: int = 4
    num_actions: int = 18
    num_rewards: int = 4
    num_returns: int = 120
    return_min: int = -20
    single_return_token: bool = True
    predict_reward: bool = True

    def __post_init__(self) -> None:
        positive = (
            "d_model", "num_layers", "num_heads", "key_size", "patch_size",
            "image_height", "image_width", "image_channels", "window",
            "num_actions", "num_returns",
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"MgdtConfig.{name} must be a positive integer, found {value!r}")
        if self.patch_size > min(self.image_height, self.image_width):
            raise ValueError(
                f"MgdtConfig.patch_size {self.patch_size} is larger than the "
                f"{self.image_height}x{self.image_width} image"
            )
        if self.num_rewards < 4:
            # The sign encoding produces class 3 for negative rewards.
            raise ValueError(f"MgdtConfig.num_rewards must be at least 4, found {self.num_rewards}")

    @property
    def follows_head_rule(self) -> bool:
        """Whether the heads are the public model's: ``d_model / 64`` heads of key size 64."""
        return self.key_size == HEAD_KEY_SIZE and self.num_heads * HEAD_KEY_SIZE == self.d_model

    @property
    def patches_per_column(self) -> int:
        """Patch rows of a frame (VALID convolution with stride = kernel)."""
        return self.image_height // self.patch_size

    @property
    def patches_per_row(self) -> int:
        """Patch columns of a frame."""
        return self.image_width // self.patch_size

    @property
    def num_patches(self) -> int:
        """Patch tokens per frame, P."""
        return self.patches_per_column * self.patches_per_row

    @property
    def tokens_per_step(self) -> int:
        """Tokens per timestep: P patches, return, action (and reward)."""
        return self.num_patches + (3 if self.predict_reward else 2)

    @property
    def seq_len(self) -> int:
        """Token slots of a full window."""
        return self.window * self.tokens_per_step

    @property
    def return_max(self) -> int:
        """Upper clip bound of returns (its own token is out of the table)."""
        return self.return_min + self.num_returns

    @property
    def mlp_hidden(self) -> int:
        """Width of the MLP hidden layer (4 x d_model)."""
        return 4 * self.d_model


#: The configuration of the released 200M checkpoint ``checkpoint_38274228.pkl``.
RELEASED_CONFIG = MgdtConfig(d_model=1280, num_layers=10, num_heads=20)


def param_shapes(config: MgdtConfig) -> Dict[str, Dict[str, Tuple[int, ...]]]:
    """Every parameter of a model with ``config``: ``{module: {name: shape}}``.

    This is the official Haiku layout: linear weights ``[in, out]``, attention
    projections ``[d_model, heads * key_size]`` split head-major, conv kernel
    ``[kh, kw, in, out]``.
    """
    d = config.d_model
    hk = config.num_heads * config.key_size
    p = config.patch_size
    shapes: Dict[str, Dict[str, Tuple[int, ...]]] = {
        ROOT: {
            "image_pos_enc": (1, 1, config.num_patches, d),
            "positional_embeddings": (config.seq_len, d),
        },
        f"{ROOT}/act_linear": {"w": (d, config.num_actions), "b": (config.num_actions,)},
        f"{ROOT}/ret_linear": {"w": (d, config.num_returns), "b": (config.num_returns,)},
        f"{EMBED}/embed": {"embeddings": (config.num_returns, d)},
        f"{EMBED}/embed_1": {"embeddings": (config.num_actions, d)},
        f"{EMBED}/embed_2": {"embeddings": (config.num_rewards, d)},
        f"{EMBED}/image_emb": {"w": (p, p, config.image_channels, d), "b": (d,)},
        f"{SEQUENCE}/ln_f": {"scale": (d,), "offset": (d,)},
    }
    if not config.predict_reward:
        # The reward embedding and the reward head exist together or not at all
        # (the public model builds both only under its predict_reward switch).
        # Deleted rather than added late: init_params draws in this dict's order.
        del shapes[f"{EMBED}/embed_2"]
    else:
        shapes[f"{ROOT}/rew_linear"] = {"w": (d, config.num_rewards), "b": (config.num_rewards,)}
    for layer in range(config.num_layers):
        h = f"{SEQUENCE}/h{layer}"
        for proj in ("query", "key", "value"):
            shapes[f"{h}_attn/{proj}"] = {"w": (d, hk), "b": (hk,)}
        shapes[f"{h}_attn/linear"] = {"w": (hk, d), "b": (d,)}
        shapes[f"{h}_ln_1"] = {"scale": (d,), "offset": (d,)}
        shapes[f"{h}_ln_2"] = {"scale": (d,), "offset": (d,)}
        shapes[f"{h}_mlp/linear"] = {"w": (d, config.mlp_hidden), "b": (config.mlp_hidden,)}
        shapes[f"{h}_mlp/linear_1"] = {"w": (config.mlp_hidden, d), "b": (d,)}
    return shapes


def init_params(config: MgdtConfig, seed: int) -> Dict[str, Dict[str, np.ndarray]]:
    """A random model in the official layout (float32), deterministic in ``seed``.

    Chosen so that a test can see mistakes: weights ~ N(0, 1/fan_in), biases and
    position encodings clearly non-zero, LayerNorm scales away from 1 and
    offsets away from 0. Logits come out O(1) and differ between inputs.
    """
    rng = np.random.default_rng(seed)
    params: Dict[str, Dict[str, np.ndarray]] = {}
    for module, names in param_shapes(config).items():
        params[module] = {}
        # Sorted for a generation order that does not depend on dict layout.
        for name in sorted(names):
            shape = names[name]
            if name == "w":
                fan_in = int(np.prod(shape[:-1]))
                arr = rng.normal(0.0, 1.0 / math.sqrt(fan_in), size=shape)
            elif name == "b":
                arr = rng.normal(0.0, 0.2, size=shape)
            elif name == "scale":
                arr = 1.0 + rng.normal(0.0, 0.2, size=shape)
            elif name == "offset":
                arr = rng.normal(0.0, 0.2, size=shape)
            elif name == "embeddings":
                arr = rng.normal(0.0, 0.5, size=shape)
            elif name in ("image_pos_enc", "positional_embeddings"):
                arr = rng.normal(0.0, 0.3, size=shape)
            else:  # pragma: no cover - param_shapes only yields the names above
                raise AssertionError(f"no initialiser for {module}/{name}")
            params[module][name] = arr.astype(np.float32)
    return params


# ---------------------------------------------------------------------------
# Pieces of the forward pass (public so that tests can check them by hand)
# ---------------------------------------------------------------------------


def return_tokens(returns: Any, config: MgdtConfig, xp: Any = np) -> Any:
    """Return-to-go -> row of the return table.

    ``clip(R, return_min, return_max) - return_min``, then clamped to the
    table, so ``R = return_max`` (100 for the released model) acts as
    ``return_max - 1``.
    """
    r = xp.clip(xp.asarray(returns), config.return_min, config.return_max) - config.return_min
    return xp.clip(r, 0, config.num_returns - 1)


def reward_tokens(rewards: Any, xp: Any = np) -> Any:
    """Raw reward -> reward class by sign: r > 0 -> 1, r < 0 -> 3, otherwise 0."""
    r = xp.asarray(rewards)
    return xp.where(
        r > 0,
        REWARD_CLASS_POSITIVE,
        xp.where(r < 0, REWARD_CLASS_NEGATIVE, REWARD_CLASS_ZERO),
    )


def token_keep(config: MgdtConfig) -> np.ndarray:
    """Bool [seq_len]: False at the return slots that single_return_token drops.

    Only the first timestep's return token survives; the others are zeroed
    (position embedding included) and are never attended to.
    """
    keep = np.ones(config.seq_len, dtype=bool)
    if config.single_return_token:
        k = config.tokens_per_step
        for t in range(1, config.window):
            keep[t * k + config.num_patches] = False
    return keep


def attention_mask(config: MgdtConfig) -> np.ndarray:
    """Bool [seq_len, seq_len], ``mask[query, key]``: may the query see the key.

    Causal, plus the patch tokens of one frame seeing each other, minus the
    key columns that single_return_token drops (for every query, itself too).
    """
    s = config.seq_len
    k = config.tokens_per_step
    slot = np.arange(s)
    causal = slot[:, None] >= slot[None, :]
    is_patch = (slot % k) < config.num_patches
    same_frame = (slot[:, None] // k) == (slot[None, :] // k)
    patch_block = same_frame & is_patch[:, None] & is_patch[None, :]
    return (causal | patch_block) & token_keep(config)[None, :]


def layer_norm(x: Any, scale: Any, offset: Any, xp: Any = np) -> Any:
    """LayerNorm over the last axis, biased variance, epsilon 1e-5."""
    mean = xp.mean(x, axis=-1, keepdims=True)
    var = xp.mean(xp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) / xp.sqrt(var + LAYER_NORM_EPS) * scale + offset


def gelu_tanh(x: Any, xp: Any = np) -> Any:
    """GELU, tanh approximation."""
    return 0.5 * x * (1.0 + xp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x * x * x)))


def patch_embed(frames: Any, w: Any, b: Any, config: MgdtConfig, xp: Any = np) -> Any:
    """Patch convolution (stride = kernel, VALID) of float frames [..., H, W, C].

    Returns [..., P, d_model] with patches row-major (row * per_row + col).
    """
    p = config.patch_size
    ph, pw = config.patches_per_column, config.patches_per_row
    c = config.image_channels
    lead = frames.shape[:-3]
    # VALID drops the border rows/columns that do not fill a whole patch.
    x = frames[..., : ph * p, : pw * p, :]
    x = x.reshape(lead + (ph, p, pw, p, c))
    n = len(lead)
    x = xp.transpose(x, tuple(range(n)) + (n, n + 2, n + 1, n + 3, n + 4))
    x = x.reshape(lead + (ph * pw, p * p * c))
    # The [kh, kw, in, out] kernel flattens in the same (kh, kw, in) order.
    return x @ w.reshape(p * p * c, config.d_model) + b


def _softmax_last(x: Any, xp: Any) -> Any:
    x = x - xp.max(x, axis=-1, keepdims=True)
    e = xp.exp(x)
    return e / xp.sum(e, axis=-1, keepdims=True)


def _check_inputs(config: MgdtConfig, observations, returns, actions, rewards) -> None:
    obs_shape = tuple(observations.shape)
    if len(obs_shape) != 5:
        raise ValueError(f"observations must be [B, T, H, W, C], found shape {obs_shape}")
    b, t = obs_shape[:2]
    want = (b, config.window, config.image_height, config.image_width, config.image_channels)
    if obs_shape != want:
        raise ValueError(f"observations: expected shape {want}, found {obs_shape}")
    for name, arr in (("returns", returns), ("actions", actions), ("rewards", rewards)):
        if tuple(arr.shape) != (b, t):
            raise ValueError(f"{name}: expected shape {(b, t)}, found {tuple(arr.shape)}")
    if isinstance(observations, np.ndarray) and observations.dtype != np.uint8:
        raise ValueError(f"observations: expected dtype uint8, found {observations.dtype}")
    for name, arr in (("returns", returns), ("actions", actions)):
        if isinstance(arr, np.ndarray) and not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{name}: expected an integer dtype, found {arr.dtype}")
    if isinstance(actions, np.ndarray) and actions.size:
        lo, hi = int(actions.min()), int(actions.max())
        if lo < 0 or hi >= config.num_actions:
            raise ValueError(
                f"actions: expected values in 0..{config.num_actions - 1}, found range {lo}..{hi}"
            )
    if isinstance(rewards, np.ndarray) and np.isnan(rewards).any():
        raise ValueError("rewards: found NaN, expected real numbers")


def forward(
    params: Params,
    config: MgdtConfig,
    observations: Any,
    returns: Any,
    actions: Any,
    rewards: Any,
    *,
    xp: Any = np,
    dtype: Any = np.float64,
) -> Tuple[Any, Any, Optional[Any]]:
    """One MGDT forward pass over a full window.

    Inputs: ``observations`` uint8 [B, T, H, W, C], ``returns`` int [B, T],
    ``actions`` int [B, T], ``rewards`` float [B, T], with T = config.window.

    Returns ``(return_logits [B, T, num_returns], action_logits
    [B, T, num_actions], reward_logits [B, T, num_rewards])``; reward_logits is
    None when ``config.predict_reward`` is false. Computed in ``dtype``
    (float64 for the fixtures).
    """
    if xp is np:
        observations = np.asarray(observations)
        returns = np.asarray(returns)
        actions = np.asarray(actions)
        rewards = np.asarray(rewards)
    _check_inputs(config, observations, returns, actions, rewards)

    def p(module: str, name: str) -> Any:
        return xp.asarray(params[module][name], dtype=dtype)

    bsz, t = observations.shape[:2]
    d = config.d_model
    k = config.tokens_per_step
    s = config.seq_len
    n_patch = config.num_patches

    frames = xp.asarray(observations).astype(dtype) / 255.0
    patches = patch_embed(frames, p(f"{EMBED}/image_emb", "w"), p(f"{EMBED}/image_emb", "b"), config, xp)
    patches = patches + p(ROOT, "image_pos_enc")[0, 0]

    ret_emb = xp.take(p(f"{EMBED}/embed", "embeddings"), return_tokens(returns, config, xp), axis=0)
    act_emb = xp.take(p(f"{EMBED}/embed_1", "embeddings"), xp.asarray(actions), axis=0)
    parts = [patches, ret_emb[:, :, None, :], act_emb[:, :, None, :]]
    if config.predict_reward:
        rew_emb = xp.take(p(f"{EMBED}/embed_2", "embeddings"), reward_tokens(rewards, xp), axis=0)
        parts.append(rew_emb[:, :, None, :])
    h = xp.concatenate(parts, axis=2).reshape(bsz, s, d)
    h = h + p(ROOT, "positional_embeddings")
    h = h * xp.asarray(token_keep(config).astype(np.float64), dtype=dtype)[:, None]

    mask = xp.asarray(attention_mask(config))
    heads, ks = config.num_heads, config.key_size
    for layer in range(config.num_layers):
        pre = f"{SEQUENCE}/h{layer}"
        y = layer_norm(h, p(f"{pre}_ln_1", "scale"), p(f"{pre}_ln_1", "offset"), xp)
        q = (y @ p(f"{pre}_attn/query", "w") + p(f"{pre}_attn/query", "b")).reshape(bsz, s, heads, ks)
        kk = (y @ p(f"{pre}_attn/key", "w") + p(f"{pre}_attn/key", "b")).reshape(bsz, s, heads, ks)
        v = (y @ p(f"{pre}_attn/value", "w") + p(f"{pre}_attn/value", "b")).reshape(bsz, s, heads, ks)
        logits = xp.einsum("bqhk,bshk->bhqs", q, kk) / math.sqrt(ks)
        logits = xp.where(mask, logits, MASKED_LOGIT)
        weights = _softmax_last(logits, xp)
        o = xp.einsum("bhqs,bshk->bqhk", weights, v).reshape(bsz, s, heads * ks)
        h = h + (o @ p(f"{pre}_attn/linear", "w") + p(f"{pre}_attn/linear", "b"))
        y = layer_norm(h, p(f"{pre}_ln_2", "scale"), p(f"{pre}_ln_2", "offset"), xp)
        m = gelu_tanh(y @ p(f"{pre}_mlp/linear", "w") + p(f"{pre}_mlp/linear", "b"), xp)
        h = h + (m @ p(f"{pre}_mlp/linear_1", "w") + p(f"{pre}_mlp/linear_1", "b"))
    h = layer_norm(h, p(f"{SEQUENCE}/ln_f", "scale"), p(f"{SEQUENCE}/ln_f", "offset"), xp)

    h = h.reshape(bsz, t, k, d)
    # Each head reads the slot just before the token it predicts.
    ret_logits = h[:, :, n_patch - 1] @ p(f"{ROOT}/ret_linear", "w") + p(f"{ROOT}/ret_linear", "b")
    act_logits = h[:, :, n_patch] @ p(f"{ROOT}/act_linear", "w") + p(f"{ROOT}/act_linear", "b")
    rew_logits = None
    if config.predict_reward:
        rew_logits = h[:, :, n_patch + 1] @ p(f"{ROOT}/rew_linear", "w") + p(f"{ROOT}/rew_linear", "b")
    return ret_logits, act_logits, rew_logits


# ---------------------------------------------------------------------------
# The reference's sampling distributions (pure NumPy, one logit row each)
# ---------------------------------------------------------------------------


def _log_softmax(x: np.ndarray) -> np.ndarray:
    x = x - np.max(x)
    return x - np.log(np.sum(np.exp(x)))


def action_distribution(
    action_logits_row: Any, inv_temp: float = 1.0, top_percentile: float = 50
) -> np.ndarray:
    """Probabilities the reference samples the action from (float64 [A]).

    Keeps the logits strictly greater than their ``top_percentile``-th
    percentile (linear interpolation; for 18 logits and 50, the mean of the 9th
    and 10th sorted values), softmax of ``inv_temp * logit`` over the kept ones,
    zero elsewhere. The percentile is taken on the raw logits. Raises
    ValueError when no logit is strictly above the percentile (all tied).
    """
    z = np.asarray(action_logits_row, dtype=np.float64)
    if z.ndim != 1 or z.size == 0:
        raise ValueError(f"action_logits_row: expected a non-empty 1-D row, found shape {z.shape}")
    if not np.isfinite(z).all():
        raise ValueError("action_logits_row: found a non-finite logit")
    threshold = np.percentile(z, top_percentile)
    keep = z > threshold
    if not keep.any():
        raise ValueError(
            f"action_logits_row: no logit is strictly above the {top_percentile}th percentile "
            f"({threshold}); the row is degenerate"
        )
    probs = np.zeros_like(z)
    probs[keep] = np.exp(_log_softmax(inv_temp * z[keep]))
    return probs


def mgdt_return_distribution(
    return_logits_row: Any, inv_temp: float = 0.75, kappa: float = 10.0
) -> np.ndarray:
    """MGDT's expert target-return distribution (float64 [R]).

    ``softmax(log_softmax(inv_temp * logits) + kappa * linspace(0, 1, R))``:
    the model's return distribution times the expert prior
    P(expert | R) ~ exp(kappa * (R - R_low) / (R_high - R_low)).
    """
    z = np.asarray(return_logits_row, dtype=np.float64)
    if z.ndim != 1 or z.size < 2:
        raise ValueError(f"return_logits_row: expected a 1-D row of >= 2 logits, found shape {z.shape}")
    if not np.isfinite(z).all():
        raise ValueError("return_logits_row: found a non-finite logit")
    logp = _log_softmax(inv_temp * z) + kappa * np.linspace(0.0, 1.0, z.size)
    return np.exp(_log_softmax(logp))
