"""The checkpoint converter: round trip, safe unpickling, and user errors."""

from __future__ import annotations

import hashlib
import pickle
import sys
import types
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import load_file

from conftest import DATA, FIXTURES, run_converter

import convert_checkpoint
import make_fixtures
import mgdt_ref


def fixture_by_name(name):
    return next(f for f in make_fixtures.FIXTURES if f.name == name)


def write_pickle(path: Path, obj, protocol: int = 4) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def assert_user_error(done, *fragments):
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    assert "Traceback" not in done.stderr
    assert done.stderr.startswith("convert_checkpoint: error: ")
    for fragment in fragments:
        assert fragment in done.stderr, (fragment, done.stderr)


@pytest.fixture(scope="module")
def tiny_params():
    fx = fixture_by_name("tiny")
    return fx.config, mgdt_ref.init_params(fx.config, fx.param_seed)


# ---------------------------------------------------------------------------
# Round trip
# ---------------------------------------------------------------------------

EXPECTED_META = {
    "tiny": {
        "mgdt.format_version": "1", "mgdt.d_model": "128", "mgdt.num_layers": "2", "mgdt.num_heads": "2",
        "mgdt.key_size": "64", "mgdt.head_rule": "reference", "mgdt.patch_size": "14", "mgdt.image_height": "84", "mgdt.image_width": "84",
        "mgdt.image_channels": "1", "mgdt.window": "4", "mgdt.num_actions": "18", "mgdt.num_rewards": "4",
        "mgdt.num_returns": "120", "mgdt.return_min": "-20", "mgdt.single_return_token": "true",
        "mgdt.predict_reward": "true", "mgdt.source": "checkpoint.pkl",
    },
    "tiny-alt": {
        "mgdt.format_version": "1", "mgdt.d_model": "96", "mgdt.num_layers": "3", "mgdt.num_heads": "3",
        "mgdt.key_size": "32", "mgdt.head_rule": "override", "mgdt.patch_size": "12", "mgdt.image_height": "84", "mgdt.image_width": "84",
        "mgdt.image_channels": "1", "mgdt.window": "3", "mgdt.num_actions": "18", "mgdt.num_rewards": "4",
        "mgdt.num_returns": "60", "mgdt.return_min": "-10", "mgdt.single_return_token": "false",
        "mgdt.predict_reward": "true", "mgdt.source": "checkpoint.pkl",
    },
}


EXPECTED_META["tiny-noreward"] = dict(
    EXPECTED_META["tiny"], **{"mgdt.d_model": "64", "mgdt.num_heads": "1", "mgdt.predict_reward": "false"})


@pytest.mark.parametrize("name", ["tiny", "tiny-alt", "tiny-noreward"])
def test_round_trip_of_the_committed_checkpoint(name, tmp_path):
    fx = fixture_by_name(name)
    pkl = FIXTURES / name / "checkpoint.pkl"
    out = tmp_path / "model.safetensors"
    done = run_converter(pkl, out, *fx.converter_flags)
    assert done.returncode == 0, done.stderr
    n_params = sum(int(np.prod(s)) for names in mgdt_ref.param_shapes(fx.config).values() for s in names.values())
    assert f"{n_params} parameters" in done.stdout
    # The arrays were made by init_params with the fixture's seed: rebuild them independently.
    params = mgdt_ref.init_params(fx.config, fx.param_seed)
    want = {f"{m}/{n}": a for m, names in params.items() for n, a in names.items()}
    got = load_file(str(out))
    assert set(got) == set(want)
    for key, arr in want.items():
        assert got[key].dtype == np.float32 and got[key].shape == arr.shape, key
        assert got[key].tobytes() == arr.tobytes(), key
    with safe_open(str(out), "np") as f:
        meta = f.metadata()
    expected = dict(EXPECTED_META[name])
    expected["mgdt.source_sha256"] = hashlib.sha256(pkl.read_bytes()).hexdigest()
    assert meta == expected
    # The committed model.safetensors holds the same tensors and metadata.
    committed = load_file(str(FIXTURES / name / "model.safetensors"))
    assert set(committed) == set(want)
    for key in want:
        assert committed[key].tobytes() == got[key].tobytes(), key
    with safe_open(str(FIXTURES / name / "model.safetensors"), "np") as f:
        assert f.metadata() == expected


def test_official_names_are_written_verbatim(tiny_params, tmp_path):
    cfg, params = tiny_params
    pkl = write_pickle(tmp_path / "ck.pkl", (params, {}))
    out = tmp_path / "m.safetensors"
    assert run_converter(pkl, out).returncode == 0
    names = set(load_file(str(out)))
    assert "decision_transformer/~/sequence/h0_attn/query/w" in names
    assert "decision_transformer/~_embed_inputs/image_emb/w" in names
    assert "decision_transformer/positional_embeddings" in names
    assert load_file(str(out))["decision_transformer/~_embed_inputs/image_emb/w"].shape == (14, 14, 1, 128)


def released_stand_ins():
    """The released checkpoint's layout with zero-stride arrays (no memory)."""
    params = {}
    for line in (DATA / "mgdt-200m-params.tsv").read_text().splitlines():
        if not line or line.startswith(("#", "module\t")):
            continue
        module, name, shape, _ = line.split("\t")
        dims = tuple(int(x) for x in shape.split(","))
        params.setdefault(module, {})[name] = np.lib.stride_tricks.as_strided(
            np.zeros(1, np.float32), shape=dims, strides=(0,) * len(dims))
    return params


def test_released_layout_gives_the_released_config():
    params = released_stand_ins()
    cfg = convert_checkpoint.infer_config(params)
    assert cfg == mgdt_ref.RELEASED_CONFIG
    convert_checkpoint.validate(params, cfg)
    meta = convert_checkpoint.metadata(cfg, "checkpoint_38274228.pkl", "ab" * 32)
    assert meta["mgdt.num_heads"] == "20" and meta["mgdt.window"] == "4" and meta["mgdt.d_model"] == "1280"
    assert meta["mgdt.num_layers"] == "10" and meta["mgdt.num_returns"] == "120"


def test_heads_follow_the_reference_rule_unless_overridden(tiny_params, tmp_path):
    _, params = tiny_params  # d_model 128: the rule gives 2 heads of 64
    pkl = write_pickle(tmp_path / "ck.pkl", (params, {}))
    out = tmp_path / "m.safetensors"
    for flags in ((), ("--key-size", "64")):
        assert run_converter(pkl, out, *flags).returncode == 0
        with safe_open(str(out), "np") as f:
            meta = f.metadata()
        assert (meta["mgdt.num_heads"], meta["mgdt.key_size"], meta["mgdt.head_rule"]) == ("2", "64", "reference")
    # A key size that divides d_model passes every shape check: refused without the override.
    out.unlink()
    assert_user_error(run_converter(pkl, out, "--key-size", "32"), "--key-size 32 departs from",
                      "d_model / 64 heads", "--override-head-rule")
    assert not out.exists()
    assert run_converter(pkl, out, "--key-size", "32", "--override-head-rule").returncode == 0
    with safe_open(str(out), "np") as f:
        meta = f.metadata()
    assert (meta["mgdt.num_heads"], meta["mgdt.key_size"], meta["mgdt.head_rule"]) == ("4", "32", "override")
    # The override with the rule's own numbers is recorded as following the rule.
    assert run_converter(pkl, out, "--key-size", "64", "--override-head-rule").returncode == 0
    with safe_open(str(out), "np") as f:
        assert f.metadata()["mgdt.head_rule"] == "reference"
    assert_user_error(run_converter(pkl, out, "--key-size", "48", "--override-head-rule"),
                      "not a multiple of --key-size 48")
    assert_user_error(run_converter(pkl, out, "--override-head-rule"), "--override-head-rule needs --key-size")


def test_a_model_the_rule_cannot_split_needs_the_override(tmp_path):
    # d_model 96 is no multiple of 64 (tiny-alt: 3 heads of 32).
    fx = fixture_by_name("tiny-alt")
    pkl = FIXTURES / "tiny-alt" / "checkpoint.pkl"
    out = tmp_path / "m.safetensors"
    assert_user_error(run_converter(pkl, out, "--return-min", "-10", "--no-single-return-token"),
                      "d_model 96", "96 output columns", "--key-size K --override-head-rule")
    assert run_converter(pkl, out, *fx.converter_flags).returncode == 0


def test_model_without_reward_prediction(tmp_path):
    cfg = mgdt_ref.MgdtConfig(d_model=32, num_layers=1, num_heads=2, key_size=16, window=2, predict_reward=False)
    params = mgdt_ref.init_params(cfg, seed=3)
    # As the public model: no reward head and no reward embedding without predict_reward.
    assert "decision_transformer/rew_linear" not in params
    assert "decision_transformer/~_embed_inputs/embed_2" not in params
    pkl = write_pickle(tmp_path / "ck.pkl", (params, {}))
    out = tmp_path / "m.safetensors"
    done = run_converter(pkl, out, "--key-size", "16", "--override-head-rule")
    assert done.returncode == 0, done.stderr
    assert "embed_2" not in " ".join(load_file(str(out)))
    with safe_open(str(out), "np") as f:
        meta = f.metadata()
    assert meta["mgdt.predict_reward"] == "false" and meta["mgdt.window"] == "2"
    assert meta["mgdt.num_heads"] == "2" and meta["mgdt.d_model"] == "32" and meta["mgdt.num_rewards"] == "4"


@pytest.mark.parametrize("drop", ["decision_transformer/rew_linear", "decision_transformer/~_embed_inputs/embed_2"])
def test_reward_head_and_reward_embedding_come_together(tiny_params, tmp_path, drop):
    _, params = tiny_params
    partial = {m: dict(v) for m, v in params.items() if m != drop}
    pkl = write_pickle(tmp_path / "ck.pkl", (partial, {}))
    other = ({"decision_transformer/rew_linear", "decision_transformer/~_embed_inputs/embed_2"} - {drop}).pop()
    assert_user_error(run_converter(pkl, tmp_path / "m.safetensors"), f"has '{other}' but no '{drop}'")


def test_ordered_dicts_and_pickle_protocol_5(tiny_params, tmp_path):
    _, params = tiny_params
    ordered = OrderedDict((m, OrderedDict(names)) for m, names in params.items())
    for protocol in (2, 5):
        pkl = write_pickle(tmp_path / f"ck{protocol}.pkl", (ordered, {}), protocol=protocol)
        out = tmp_path / f"m{protocol}.safetensors"
        done = run_converter(pkl, out)
        assert done.returncode == 0, done.stderr
        got = load_file(str(out))
        for m, names in params.items():
            for n, a in names.items():
                assert got[f"{m}/{n}"].tobytes() == a.tobytes()


def _fake_jax_modules(monkeypatch, module_name, func_name):
    """Make pickle record a JAX reconstruction global, as real JAX arrays do."""
    parts = module_name.split(".")
    for i in range(1, len(parts) + 1):
        monkeypatch.setitem(sys.modules, ".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
    mod = sys.modules[module_name]

    def rebuild(fun, args, arr_state, aval_state):  # never called: only its name is pickled
        raise AssertionError

    rebuild.__module__ = module_name
    rebuild.__qualname__ = rebuild.__name__ = func_name
    setattr(mod, func_name, rebuild)

    class FakeJaxArray:
        def __init__(self, value):
            self.value = value

        def __reduce__(self):
            fun, args, state = self.value.__reduce__()
            return rebuild, (fun, args, state, {"weak_type": False})

    return FakeJaxArray


@pytest.mark.parametrize("module_name,func_name", [
    ("jax._src.array", "_reconstruct_array"),
    ("jax._src.device_array", "reconstruct_device_array"),
])
def test_pickled_jax_arrays_convert_without_jax(tiny_params, tmp_path, monkeypatch, module_name, func_name):
    _, params = tiny_params
    fake = _fake_jax_modules(monkeypatch, module_name, func_name)
    wrapped = {m: {n: fake(a) for n, a in names.items()} for m, names in params.items()}
    pkl = tmp_path / "jax.pkl"
    pkl.write_bytes(pickle.dumps((wrapped, {}), protocol=4))
    assert f"{module_name}\n{func_name}".encode() in pkl.read_bytes() or func_name.encode() in pkl.read_bytes()
    out = tmp_path / "m.safetensors"
    done = run_converter(pkl, out)
    assert done.returncode == 0, done.stderr
    got = load_file(str(out))
    for m, names in params.items():
        for n, a in names.items():
            assert got[f"{m}/{n}"].tobytes() == a.tobytes()


# ---------------------------------------------------------------------------
# Malicious pickles: refused by name, payload never runs
# ---------------------------------------------------------------------------


class _SystemCall:
    def __init__(self, command):
        self.command = command

    def __reduce__(self):
        import os

        return os.system, (self.command,)


class _Eval:
    def __init__(self, code):
        self.code = code

    def __reduce__(self):
        import builtins

        return builtins.eval, (self.code,)


def test_os_system_payload_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"
    pkl = write_pickle(tmp_path / "evil.pkl", _SystemCall(f"touch {marker}"))
    done = run_converter(pkl, tmp_path / "out.safetensors")
    # os.system pickles as posix.system on Linux.
    assert_user_error(done, f"'{__import__('os').system.__module__}.system'", "not on the allow-list", str(pkl))
    assert not marker.exists()
    assert not (tmp_path / "out.safetensors").exists()


def test_hand_written_os_system_opcode_is_refused(tmp_path):
    marker = tmp_path / "pwned2"
    pkl = tmp_path / "evil2.pkl"
    pkl.write_bytes(b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.")
    assert_user_error(run_converter(pkl, tmp_path / "o.safetensors"), "'os.system'")
    assert not marker.exists()


def test_eval_payload_hidden_inside_a_valid_checkpoint_is_refused(tiny_params, tmp_path):
    _, params = tiny_params
    marker = tmp_path / "pwned3"
    evil = dict(params)
    evil["decision_transformer"] = dict(params["decision_transformer"])
    evil["decision_transformer"]["zz"] = _Eval(f"open({str(marker)!r}, 'w').write('x')")
    pkl = write_pickle(tmp_path / "evil3.pkl", (evil, {}))
    assert_user_error(run_converter(pkl, tmp_path / "o.safetensors"), "'builtins.eval'")
    assert not marker.exists()


def test_numpy_gadget_outside_the_allow_list_is_refused(tmp_path):
    pkl = tmp_path / "evil4.pkl"
    pkl.write_bytes(b"cnumpy.testing._private.utils\nrunstring\n(S'print(1)'\n(dtR.")
    assert_user_error(run_converter(pkl, tmp_path / "o.safetensors"), "'numpy.testing._private.utils.runstring'")


def test_safe_unpickler_class_refuses_directly():
    import io

    data = pickle.dumps(_SystemCall("true"))
    with pytest.raises(convert_checkpoint.ConversionError, match="system"):
        convert_checkpoint.SafeUnpickler(io.BytesIO(data)).load()


# ---------------------------------------------------------------------------
# User errors: exit 2, one message naming the problem
# ---------------------------------------------------------------------------


def test_missing_parameter(tiny_params, tmp_path):
    _, params = tiny_params
    broken = {m: dict(n) for m, n in params.items()}
    del broken["decision_transformer/~/sequence/h1_mlp/linear_1"]["b"]
    pkl = write_pickle(tmp_path / "ck.pkl", (broken, {}))
    assert_user_error(
        run_converter(pkl, tmp_path / "o.safetensors"),
        "missing parameter 'decision_transformer/~/sequence/h1_mlp/linear_1/b' (expected shape (128,))",
    )


def test_unknown_parameter(tiny_params, tmp_path):
    _, params = tiny_params
    broken = {m: dict(n) for m, n in params.items()}
    broken["decision_transformer/extra"] = {"w": np.zeros((3, 2), np.float32)}
    broken["decision_transformer/act_linear"]["v"] = np.zeros((5,), np.float32)
    pkl = write_pickle(tmp_path / "ck.pkl", (broken, {}))
    assert_user_error(
        run_converter(pkl, tmp_path / "o.safetensors"),
        "unknown parameter 'decision_transformer/extra/w' (shape (3, 2))",
        "unknown parameter 'decision_transformer/act_linear/v' (shape (5,))",
    )


def test_misshaped_and_wrongly_typed_parameters(tiny_params, tmp_path):
    _, params = tiny_params
    broken = {m: dict(n) for m, n in params.items()}
    broken["decision_transformer/act_linear"]["w"] = np.zeros((128, 17), np.float32)
    broken["decision_transformer/~/sequence/h0_ln_2"]["scale"] = np.zeros((128,), np.float64)
    pkl = write_pickle(tmp_path / "ck.pkl", (broken, {}))
    done = run_converter(pkl, tmp_path / "o.safetensors")
    assert_user_error(
        done,
        "parameter 'decision_transformer/act_linear/w': expected shape (128, 18), found (128, 17)",
        "parameter 'decision_transformer/~/sequence/h0_ln_2/scale': expected dtype float32, found float64",
    )
    assert not (tmp_path / "o.safetensors").exists()


def test_inconsistent_window_rows(tiny_params, tmp_path):
    _, params = tiny_params
    broken = {m: dict(n) for m, n in params.items()}
    broken["decision_transformer"]["positional_embeddings"] = np.zeros((150, 128), np.float32)
    pkl = write_pickle(tmp_path / "ck.pkl", (broken, {}))
    assert_user_error(run_converter(pkl, tmp_path / "o.safetensors"),
                      "'decision_transformer/positional_embeddings' has 150 rows, not a multiple of the 39")


def test_not_a_pickle(tmp_path):
    bad = tmp_path / "notes.pkl"
    bad.write_text("these are not the weights you are looking for\n")
    assert_user_error(run_converter(bad, tmp_path / "o.safetensors"), str(bad), "is not a readable pickle")


def test_missing_file(tmp_path):
    missing = tmp_path / "nowhere" / "checkpoint.pkl"
    assert_user_error(run_converter(missing, tmp_path / "o.safetensors"), f"input file '{missing}' does not exist")


def test_missing_output_directory(tiny_params, tmp_path):
    _, params = tiny_params
    pkl = write_pickle(tmp_path / "ck.pkl", (params, {}))
    assert_user_error(run_converter(pkl, tmp_path / "no" / "o.safetensors"), "output directory")


@pytest.mark.parametrize("obj,fragment", [
    ([1, 2, 3], "expected a pickle of (params, state), found a list of 3 items"),
    (({"m": {"w": np.zeros(2, np.float32)}}, {"s": {}}), "expected an empty state"),
    (({"decision_transformer": [1, 2]}, {}), "module 'decision_transformer' should map parameter names to arrays"),
    (({"decision_transformer": {"w": "text"}}, {}), "parameter 'decision_transformer/w' is a str, expected an array"),
    ("just a string", "expected params to be a mapping"),
    (({}, {}), "parameter 'decision_transformer/positional_embeddings' is missing"),
])
def test_wrong_structure(obj, fragment, tmp_path):
    pkl = write_pickle(tmp_path / "ck.pkl", obj)
    assert_user_error(run_converter(pkl, tmp_path / "o.safetensors"), fragment)


def test_codecs_encode_only_in_pickles_own_latin1_form(tmp_path):
    pkl = tmp_path / "evil5.pkl"
    pkl.write_bytes(b"c_codecs\nencode\n(Vabc\nVrot13\ntR.")
    assert_user_error(run_converter(pkl, tmp_path / "o.safetensors"), "encoding 'rot13'")


def test_jax_reconstruction_with_a_foreign_function_is_refused(tmp_path):
    # jax._src.array._reconstruct_array(fun, ...) must only ever call NumPy's _reconstruct.
    pkl = tmp_path / "evil6.pkl"
    pkl.write_bytes(b"cjax._src.array\n_reconstruct_array\n(cnumpy\ndtype\n(Vf4\nt(dNtR.")
    assert_user_error(run_converter(pkl, tmp_path / "o.safetensors"), "unexpected function")
