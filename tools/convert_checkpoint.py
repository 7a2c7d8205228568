#!/usr/bin/env python3
"""Convert an official MGDT Haiku checkpoint (pickle) into safetensors for mtro.

Usage:
    python3 tools/convert_checkpoint.py INPUT.pkl OUTPUT.safetensors
        [--return-min -20] [--no-single-return-token]
        [--key-size K --override-head-rule]

The official ``checkpoint_38274228.pkl`` is a pickle of ``(params, state)``:
``params[module][name]`` arrays, ``state`` empty. The pickle is read with an
allow-list unpickler (no code from the file ever runs); the model shape is
inferred from the array shapes, every parameter is checked against it, and the
arrays are written unchanged (float32, same shapes, no transposes) under the
names ``"<module>/<param>"`` with the configuration in the file's metadata
(keys ``mgdt.*``, all string values), which is what the Rust loader reads.

Heads: the shapes give only ``num_heads * key_size``. The public model always
builds ``d_model / 64`` heads of key size 64, so that is what the converter
writes; a checkpoint that cannot be split that way is refused unless the
caller names the key size and overrides the rule (``--key-size K
--override-head-rule``). The metadata records the head count and key size
(``mgdt.num_heads``, ``mgdt.key_size``) and whether they follow the rule
(``mgdt.head_rule``: ``reference`` or ``override``); the loader checks them.

Reward head: a model trained without ``predict_reward`` has neither the
reward embedding (``embed_2``) nor the reward head (``rew_linear``); both or
neither must be present. Such a file records ``mgdt.num_rewards`` as 4 (the
public model's reward classes), a value no tensor uses.

User errors (missing file, not a pickle, forbidden global, wrong structure,
missing / unknown / misshaped parameters) print one message and exit with
status 2.

JAX arrays: a pickled ``jax.Array`` is rebuilt through
``jax._src.array._reconstruct_array`` (older JAX:
``jax._src.device_array.reconstruct_device_array``), which wraps NumPy's own
array reconstruction. Both are recognised and replaced by a NumPy-only
equivalent, so JAX need not be installed. Any other JAX global is refused; in
that case load the checkpoint once with JAX and re-pickle it with
``jax.tree_util.tree_map(numpy.asarray, params)``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
import pickle
import re
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent / "reference"))
from mgdt_ref import (  # noqa: E402  (the path above makes the reference importable)
    EMBED,
    HEAD_KEY_SIZE,
    ROOT,
    SEQUENCE,
    MgdtConfig,
    param_shapes,
)

#: Version of the safetensors layout written here (metadata ``mgdt.format_version``).
FORMAT_VERSION = "1"
EXIT_USER_ERROR = 2
#: Reward classes recorded for a model without a reward head (the public model's
#: ATARI_NUM_REWARDS; no tensor of such a model uses it).
NO_REWARD_HEAD_NUM_REWARDS = 4


class ConversionError(Exception):
    """A problem with the user's input; its message is shown without a traceback."""


# ---------------------------------------------------------------------------
# Safe unpickling
# ---------------------------------------------------------------------------


def _numpy_global(module: str, name: str) -> Any:
    import importlib

    return getattr(importlib.import_module(module), name)


def _numpy_reconstruct_names() -> List[Tuple[str, str]]:
    return [
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
    ]


def _resolve_reconstruct() -> Any:
    # numpy >= 2 keeps it in numpy._core; numpy 1.x in numpy.core.
    for module, name in (("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct")):
        try:
            return _numpy_global(module, name)
        except (ImportError, AttributeError):
            continue
    raise ConversionError("this NumPy has no multiarray._reconstruct; cannot rebuild arrays")


def _resolve_frombuffer() -> Any:
    for module in ("numpy._core.numeric", "numpy.core.numeric"):
        try:
            return _numpy_global(module, "_frombuffer")
        except (ImportError, AttributeError):
            continue
    raise ConversionError("this NumPy has no numeric._frombuffer; cannot rebuild arrays")


def _jax_reconstruct_array(fun: Any, args: Any, arr_state: Any, aval_state: Any = None) -> np.ndarray:
    """NumPy-only stand-in for JAX's array reconstruction: build the host array.

    JAX's version does the same and then moves the array to a device; the
    ``aval_state`` (weak-type flag) has no meaning for stored weights.
    """
    if fun is not _resolve_reconstruct():
        raise ConversionError(
            "a pickled JAX array rebuilds itself with an unexpected function "
            f"{getattr(fun, '__module__', '?')}.{getattr(fun, '__name__', '?')}"
        )
    arr = fun(*args)
    arr.__setstate__(arr_state)
    return arr


def _latin1_bytes(text: Any, encoding: str = "latin1", errors: str = "strict") -> bytes:
    """Stand-in for ``_codecs.encode`` as protocol 0-2 pickles use it for bytes.

    Only the latin-1 form pickle itself writes is accepted, so no other codec
    can be reached through it.
    """
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1") or errors != "strict":
        raise ConversionError(
            f"the pickle calls _codecs.encode with encoding {encoding!r}; only pickle's own latin1 form is accepted"
        )
    return text.encode("latin1")


class SafeUnpickler(pickle.Unpickler):
    """Unpickler that only resolves the globals needed to rebuild NumPy arrays.

    Allowed: NumPy's ``multiarray._reconstruct`` (1.x ``numpy.core`` and 2.x
    ``numpy._core`` spellings), ``numeric._frombuffer`` (protocol 5),
    ``numpy.ndarray``, ``numpy.dtype``, ``collections.OrderedDict``,
    ``_codecs.encode`` (latin-1 only; protocols 0-2 store bytes with it) and
    the two JAX array-reconstruction functions (replaced by NumPy-only code).
    Everything else (``os.system``, ``builtins.eval``, any class) raises
    ConversionError naming ``module.global`` before it can be called.
    """

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key in _numpy_reconstruct_names():
            return _resolve_reconstruct()
        if key in (("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer")):
            return _resolve_frombuffer()
        if key == ("numpy", "ndarray"):
            return np.ndarray
        if key == ("numpy", "dtype"):
            return np.dtype
        if key == ("collections", "OrderedDict"):
            return OrderedDict
        if key == ("_codecs", "encode"):
            return _latin1_bytes
        if key in (
            ("jax._src.array", "_reconstruct_array"),
            ("jax._src.device_array", "reconstruct_device_array"),
        ):
            return _jax_reconstruct_array
        raise ConversionError(
            f"the pickle asks for the global '{module}.{name}', which is not on the allow-list "
            "(only NumPy array reconstruction, collections.OrderedDict, pickle's latin1 "
            "bytes encoding and JAX array reconstruction are accepted); refusing to load it"
        )


def load_checkpoint(path: Path) -> Tuple[Dict[str, Dict[str, np.ndarray]], bytes]:
    """Read ``path`` safely; returns ``(params, raw file bytes)``.

    Accepts the official ``(params, state)`` tuple with an empty state, or a
    bare params mapping.
    """
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConversionError(f"input file '{path}' does not exist") from None
    except IsADirectoryError:
        raise ConversionError(f"input '{path}' is a directory, expected a checkpoint .pkl file") from None
    except OSError as exc:
        raise ConversionError(f"cannot read input file '{path}': {exc.strerror or exc}") from None
    try:
        obj = SafeUnpickler(io.BytesIO(raw)).load()
    except ConversionError as exc:
        raise ConversionError(f"'{path}': {exc}") from None
    except MemoryError:
        raise ConversionError(f"'{path}': the pickle asks for more memory than is available") from None
    except Exception as exc:  # any malformed byte stream
        raise ConversionError(
            f"'{path}' is not a readable pickle ({type(exc).__name__}: {exc}); "
            "expected the official MGDT checkpoint, a pickle of (params, state)"
        ) from None
    return _params_from_object(obj, path), raw


def _describe(obj: Any) -> str:
    return type(obj).__name__


def _params_from_object(obj: Any, path: Path) -> Dict[str, Dict[str, np.ndarray]]:
    if isinstance(obj, (tuple, list)):
        if len(obj) != 2:
            raise ConversionError(
                f"'{path}': expected a pickle of (params, state), found a {_describe(obj)} of "
                f"{len(obj)} items"
            )
        params, state = obj
        if not isinstance(state, Mapping):
            raise ConversionError(f"'{path}': expected state to be a mapping, found a {_describe(state)}")
        if len(state) != 0:
            raise ConversionError(
                f"'{path}': expected an empty state (MGDT has none), found modules "
                + ", ".join(repr(k) for k in state)
            )
    else:
        params = obj
    if not isinstance(params, Mapping):
        raise ConversionError(
            f"'{path}': expected params to be a mapping module -> name -> array, found a {_describe(params)}"
        )
    out: Dict[str, Dict[str, np.ndarray]] = {}
    for module, names in params.items():
        if not isinstance(module, str):
            raise ConversionError(f"'{path}': expected module names to be strings, found {module!r}")
        if not isinstance(names, Mapping):
            raise ConversionError(
                f"'{path}': module '{module}' should map parameter names to arrays, found a {_describe(names)}"
            )
        out[module] = {}
        for name, arr in names.items():
            if not isinstance(name, str):
                raise ConversionError(f"'{path}': module '{module}' has a non-string parameter name {name!r}")
            if not isinstance(arr, np.ndarray):
                raise ConversionError(
                    f"'{path}': parameter '{module}/{name}' is a {_describe(arr)}, expected an array"
                )
            out[module][name] = arr
    return out


# ---------------------------------------------------------------------------
# Config inference and validation
# ---------------------------------------------------------------------------


def _require(params: Mapping[str, Mapping[str, np.ndarray]], module: str, name: str, ndim: int) -> Tuple[int, ...]:
    arr = params.get(module, {}).get(name)
    if arr is None:
        raise ConversionError(
            f"parameter '{module}/{name}' is missing; it is needed to read the model configuration"
        )
    if arr.ndim != ndim:
        raise ConversionError(
            f"parameter '{module}/{name}' should have {ndim} dimensions, found shape {tuple(arr.shape)}"
        )
    return tuple(int(x) for x in arr.shape)


def infer_config(
    params: Mapping[str, Mapping[str, np.ndarray]],
    key_size: Optional[int] = None,
    return_min: int = -20,
    single_return_token: bool = True,
    image_height: int = 84,
    image_width: int = 84,
    override_head_rule: bool = False,
) -> MgdtConfig:
    """The model configuration implied by the parameter shapes.

    The number of heads is not visible in the shapes (only
    ``num_heads * key_size`` is). Without ``override_head_rule`` it follows
    the public model's rule, ``d_model / 64`` heads of key size 64, and a
    checkpoint that does not fit it is refused; ``key_size`` may then only be
    64. With ``override_head_rule`` the heads are ``query width / key_size``
    for the given ``key_size``.
    """
    rows, d_model = _require(params, ROOT, "positional_embeddings", 2)
    _, _, num_patches, d_img = _require(params, ROOT, "image_pos_enc", 4)
    kh, kw, channels, d_conv = _require(params, f"{EMBED}/image_emb", "w", 4)
    (num_returns, _) = _require(params, f"{EMBED}/embed", "embeddings", 2)
    (num_actions, _) = _require(params, f"{EMBED}/embed_1", "embeddings", 2)
    predict_reward = f"{ROOT}/rew_linear" in params
    has_reward_embedding = f"{EMBED}/embed_2" in params
    if predict_reward != has_reward_embedding:
        found, lacking = (
            (f"{ROOT}/rew_linear", f"{EMBED}/embed_2") if predict_reward else (f"{EMBED}/embed_2", f"{ROOT}/rew_linear")
        )
        raise ConversionError(
            f"the checkpoint has '{found}' but no '{lacking}': a model with predict_reward has both the reward "
            "embedding (embed_2) and the reward head (rew_linear), one without it has neither"
        )
    if predict_reward:
        (num_rewards, _) = _require(params, f"{EMBED}/embed_2", "embeddings", 2)
    else:
        num_rewards = NO_REWARD_HEAD_NUM_REWARDS
    if kh != kw:
        raise ConversionError(
            f"parameter '{EMBED}/image_emb/w' has a non-square {kh}x{kw} kernel; expected square patches"
        )
    if kh > min(image_height, image_width):
        raise ConversionError(
            f"parameter '{EMBED}/image_emb/w' has a {kh}x{kw} kernel, larger than the "
            f"{image_height}x{image_width} frame"
        )
    want_patches = (image_height // kh) * (image_width // kw)
    if num_patches != want_patches:
        raise ConversionError(
            f"parameter '{ROOT}/image_pos_enc' has {num_patches} patch rows, but a {kh}x{kw} patch over an "
            f"{image_height}x{image_width} frame gives {want_patches}"
        )
    if num_rewards < 4:
        raise ConversionError(
            f"parameter '{EMBED}/embed_2/embeddings' has {num_rewards} reward classes, expected at least 4"
        )
    tokens_per_step = num_patches + (3 if predict_reward else 2)
    if rows % tokens_per_step != 0:
        raise ConversionError(
            f"parameter '{ROOT}/positional_embeddings' has {rows} rows, not a multiple of the "
            f"{tokens_per_step} tokens per timestep ({num_patches} patches + return + action"
            f"{' + reward' if predict_reward else ''})"
        )
    window = rows // tokens_per_step

    layer_re = re.compile(r"^" + re.escape(SEQUENCE) + r"/h(\d+)_")
    layer_ids = {int(m.group(1)) for module in params if (m := layer_re.match(module))}
    if not layer_ids:
        raise ConversionError(f"no transformer blocks found (modules '{SEQUENCE}/h<N>_*')")
    num_layers = max(layer_ids) + 1  # gaps surface as missing parameters below

    (_, qkv_width) = _require(params, f"{SEQUENCE}/h0_attn/query", "w", 2)
    if override_head_rule:
        if key_size is None:
            raise ConversionError("--override-head-rule needs --key-size: the heads cannot be read from the shapes")
        if key_size < 1 or qkv_width % key_size != 0:
            raise ConversionError(
                f"parameter '{SEQUENCE}/h0_attn/query/w' has {qkv_width} output columns, not a multiple of "
                f"--key-size {key_size}"
            )
    else:
        if key_size is not None and key_size != HEAD_KEY_SIZE:
            raise ConversionError(
                f"--key-size {key_size} departs from the public model's rule (d_model / {HEAD_KEY_SIZE} heads "
                f"of key size {HEAD_KEY_SIZE}), and a wrong key size passes every shape check while splitting "
                "the heads differently; add --override-head-rule if this model really was built with it"
            )
        if d_model % HEAD_KEY_SIZE != 0 or qkv_width != d_model:
            raise ConversionError(
                f"the public model builds d_model / {HEAD_KEY_SIZE} heads of key size {HEAD_KEY_SIZE}, but this "
                f"checkpoint has d_model {d_model} and '{SEQUENCE}/h0_attn/query/w' has {qkv_width} output "
                f"columns; if it was built with other heads, pass --key-size K --override-head-rule"
            )
        key_size = HEAD_KEY_SIZE
    try:
        return MgdtConfig(
            d_model=d_model,
            num_layers=num_layers,
            num_heads=qkv_width // key_size,
            key_size=key_size,
            patch_size=kh,
            image_height=image_height,
            image_width=image_width,
            image_channels=channels,
            window=window,
            num_actions=num_actions,
            num_rewards=num_rewards,
            num_returns=num_returns,
            return_min=return_min,
            single_return_token=single_return_token,
            predict_reward=predict_reward,
        )
    except ValueError as exc:
        raise ConversionError(f"the inferred configuration is invalid: {exc}") from None


def validate(params: Mapping[str, Mapping[str, np.ndarray]], config: MgdtConfig) -> None:
    """Every expected parameter present, float32, with its exact shape; nothing else."""
    expected = param_shapes(config)
    problems: List[str] = []
    for module, names in expected.items():
        for name, shape in names.items():
            arr = params.get(module, {}).get(name)
            if arr is None:
                problems.append(f"missing parameter '{module}/{name}' (expected shape {shape})")
                continue
            found = tuple(int(x) for x in arr.shape)
            if found != shape:
                problems.append(f"parameter '{module}/{name}': expected shape {shape}, found {found}")
            if arr.dtype != np.float32:
                problems.append(f"parameter '{module}/{name}': expected dtype float32, found {arr.dtype}")
    for module, names in params.items():
        for name, arr in names.items():
            if name not in expected.get(module, {}):
                problems.append(
                    f"unknown parameter '{module}/{name}' (shape {tuple(arr.shape)}) is not part of an MGDT "
                    "model with this configuration"
                )
    if problems:
        raise ConversionError(
            f"the checkpoint does not match the inferred configuration ({summarise_config(config)}):\n  "
            + "\n  ".join(problems)
        )


def summarise_config(config: MgdtConfig) -> str:
    """One-line human summary of a configuration."""
    return (
        f"d_model={config.d_model} layers={config.num_layers} heads={config.num_heads} "
        f"key_size={config.key_size} patch={config.patch_size} ({config.num_patches} patches) "
        f"window={config.window} actions={config.num_actions} rewards={config.num_rewards} "
        f"returns={config.num_returns} return_min={config.return_min} "
        f"single_return_token={str(config.single_return_token).lower()} "
        f"predict_reward={str(config.predict_reward).lower()}"
    )


def metadata(config: MgdtConfig, source_name: str, source_sha256: str) -> Dict[str, str]:
    """The safetensors metadata the Rust loader reads (every value a string)."""
    return {
        "mgdt.format_version": FORMAT_VERSION,
        "mgdt.d_model": str(config.d_model),
        "mgdt.num_layers": str(config.num_layers),
        "mgdt.num_heads": str(config.num_heads),
        "mgdt.key_size": str(config.key_size),
        "mgdt.head_rule": "reference" if config.follows_head_rule else "override",
        "mgdt.patch_size": str(config.patch_size),
        "mgdt.image_height": str(config.image_height),
        "mgdt.image_width": str(config.image_width),
        "mgdt.image_channels": str(config.image_channels),
        "mgdt.window": str(config.window),
        "mgdt.num_actions": str(config.num_actions),
        "mgdt.num_rewards": str(config.num_rewards),
        "mgdt.num_returns": str(config.num_returns),
        "mgdt.return_min": str(config.return_min),
        "mgdt.single_return_token": "true" if config.single_return_token else "false",
        "mgdt.predict_reward": "true" if config.predict_reward else "false",
        "mgdt.source": source_name,
        "mgdt.source_sha256": source_sha256,
    }


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def convert(
    input_path: Path,
    output_path: Path,
    key_size: Optional[int] = None,
    return_min: int = -20,
    single_return_token: bool = True,
    override_head_rule: bool = False,
) -> Tuple[MgdtConfig, int, int]:
    """Convert one checkpoint; returns ``(config, parameter count, tensor count)``."""
    from safetensors.numpy import save_file

    params, raw = load_checkpoint(input_path)
    config = infer_config(
        params,
        key_size=key_size,
        return_min=return_min,
        single_return_token=single_return_token,
        override_head_rule=override_head_rule,
    )
    validate(params, config)
    tensors = {
        f"{module}/{name}": np.ascontiguousarray(arr)
        for module in sorted(params)
        for name, arr in sorted(params[module].items())
    }
    meta = metadata(config, input_path.name, hashlib.sha256(raw).hexdigest())
    out_dir = output_path.parent
    if str(out_dir) and not out_dir.is_dir():
        raise ConversionError(f"output directory '{out_dir}' does not exist")
    # Write next to the target and rename, so a failed run leaves no half file.
    tmp = output_path.with_name(output_path.name + ".partial")
    try:
        save_file(tensors, str(tmp), metadata=meta)
        os.replace(tmp, output_path)
        # safetensors creates owner-only files; give the usual umask-based mode.
        os.chmod(output_path, 0o666 & ~_current_umask())
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConversionError(f"cannot write output '{output_path}': {exc.strerror or exc}") from None
    n_params = sum(int(a.size) for a in tensors.values())
    return config, n_params, len(tensors)


def main(argv: Optional[List[str]] = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="convert_checkpoint.py",
        description="Convert an official MGDT Haiku checkpoint (.pkl) into safetensors for mtro.",
    )
    parser.add_argument("input", type=Path, help="checkpoint pickle, e.g. weights/checkpoint_38274228.pkl")
    parser.add_argument("output", type=Path, help="output .safetensors file")
    parser.add_argument(
        "--key-size", type=int, default=None,
        help="attention key size, only with --override-head-rule (otherwise 64: d_model / 64 heads, "
        "the public model's rule)",
    )
    parser.add_argument(
        "--override-head-rule", action="store_true",
        help="the model was built with heads other than d_model / 64 of key size 64: num_heads = "
        "query width / --key-size (recorded as mgdt.head_rule = override)",
    )
    parser.add_argument("--return-min", type=int, default=-20, help="lowest return of the table (default -20)")
    parser.add_argument(
        "--no-single-return-token", dest="single_return_token", action="store_false",
        help="the model attends to the return token of every timestep (released model: only the first)",
    )
    args = parser.parse_args(argv)
    if args.key_size is not None and args.key_size < 1:
        parser.error(f"--key-size must be a positive integer, found {args.key_size}")
    try:
        config, n_params, n_tensors = convert(
            args.input, args.output, args.key_size, args.return_min, args.single_return_token,
            args.override_head_rule,
        )
    except ConversionError as exc:
        print(f"convert_checkpoint: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    print(
        f"convert_checkpoint: wrote {args.output}: {n_params} parameters in {n_tensors} tensors; "
        f"{summarise_config(config)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
