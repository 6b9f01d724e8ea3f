"""Fuzzing the configuration parsers (issue 7): run specs, sweep files, the CLI's option parsers,
distortion specs, SLAM parameters. On random and mutated input they either return or raise the
project's own error (CtbenchError: InputError, ProgramError, ...), never anything else.

(The bag, TUM, PLY and calibration readers are fuzzed in tests/slam_io/test_io_fuzz.py.) The number of
examples comes from the hypothesis profile (tests/conftest.py): 60 each by default; ``make fuzz`` runs the
``fuzz`` profile."""

import json
import math
import re
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robots.errors import CtbenchError


def FUZZ(test):
    """A property test of a parser: the loaded profile's number of examples, marked ``fuzz``."""
    return pytest.mark.fuzz(
        settings(
            deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
        )(test)
    )


_TMP = Path(tempfile.mkdtemp(prefix="ctbench-hfuzz-"))

scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.sampled_from(
        [
            "circle",
            "x",
            "multiline",
            "linear:x:1",
            "sine:y:0.2:20",
            "standstill",
            "none",
            "truth",
            "default",
            "metrics",
            "1e-3",
        ]
    )
)
json_values = st.recursive(
    scalars, lambda ch: st.lists(ch, max_size=4) | st.dictionaries(st.text(max_size=8), ch, max_size=4), max_leaves=8
)


def _keys():
    from eval.runspec import valid_keys

    return valid_keys()


spec_keys = st.sampled_from(_keys()) | st.text(max_size=10)


def _only_ours(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except CtbenchError:
        return None


@FUZZ
@given(st.dictionaries(spec_keys, json_values, max_size=6))
def test_fuzz_run_spec(data):
    from eval.run import _distortion_specs, slam_params_for
    from eval.runspec import parse_spec, spec_hash

    spec = _only_ours(parse_spec, data, "fuzz")
    if spec is not None:  # a valid spec must also survive what `run` does with it before the first stage
        for stage in ("dataset", "cloud", "distorted", "corrected"):
            spec_hash(spec.section(stage))
        assert len(spec.calib_error) == 6
        _only_ours(_distortion_specs, spec.distortions)
        _only_ours(slam_params_for, spec)


# --------------------------------------------------------------------------------------------- sweeps

SWEEP_KEYS = _keys() + [
    "slam.metascans.k",
    "slam.solver.iterations",
    "params.radius_m",
    "foo.bar",
    "bogus",
    "slam",
    "params",
]
sweep_scalars = (
    st.booleans()
    | st.integers(-5, 5000)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
    | st.sampled_from(["x", "circle", "none", "linear:x:0.5", "sine:z:0.1:0"])
)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


def _toml_key(k: str) -> str:
    parts = k.split(".")
    if all(re.fullmatch(r"[A-Za-z0-9_-]+", p) for p in parts):
        return k
    return json.dumps(k)


def _table(d: dict) -> str:
    return "".join(f"{_toml_key(k)} = {_toml_value(v)}\n" for k, v in d.items())


@st.composite
def sweep_text(draw):
    keys = st.sampled_from(SWEEP_KEYS) | st.text(max_size=6)
    out = []
    if draw(st.booleans()):
        out.append(f"name = {_toml_value(draw(st.text(max_size=8) | st.integers()))}\n")
    if draw(st.booleans()):
        out.append(f"{_toml_key(draw(st.sampled_from(['description', 'gird', 'seed'])))} = 1\n")
    base = draw(st.dictionaries(keys, sweep_scalars, max_size=4))
    grid = draw(st.dictionaries(keys, st.lists(sweep_scalars, max_size=3) | sweep_scalars, max_size=3))
    cells = draw(st.lists(st.dictionaries(keys, sweep_scalars, max_size=3), max_size=3))
    text = "".join(out)
    for name, table in (("base", base), ("grid", grid)):
        if table or draw(st.booleans()):
            text += f"[{name}]\n" + _table(table)
    for c in cells:
        text += "[[cells]]\n" + _table(c)
    return text


VALID_SWEEP = """name = "fuzz"
[base]
program = "x"
time_scale = 0.05
slam.metascans.k = 50
[grid]
rsi_delay_ms = [0, 12, 36]
distortions = ["linear:x:1.0", "sine:x:0.2:20"]
[[cells]]
sync = "none"
[[cells]]
correct = false
"""


@st.composite
def mutated_sweep(draw):
    b = bytearray(VALID_SWEEP.encode())
    for _ in range(draw(st.integers(1, 5))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "delete"]))
        i = draw(st.integers(0, max(len(b) - 1, 0)))
        if op == "flip" and b:
            b[i] = draw(st.integers(0, 255))
        elif op == "cut":
            del b[i:]
        elif op == "insert":
            b[i:i] = draw(st.sampled_from([b"[", b"]", b"=", b'"', b"\n", b".", b"-", b"1e9", b"[grid]\n", b"\xff"]))
        else:
            del b[i : i + draw(st.integers(1, 12))]
    return bytes(b)


def _load(data: bytes):
    from eval.sweep import load_sweep

    p = _TMP / "f.toml"
    p.write_bytes(data)
    sw = _only_ours(load_sweep, p)
    if sw is not None:
        assert len(sw.cells) >= 1 and all(c.model_dump(mode="json") for c in sw.cells)


@FUZZ
@given(sweep_text())
def test_fuzz_sweep_files_from_structure(text):
    _load(text.encode())


@FUZZ
@given(mutated_sweep())
def test_fuzz_sweep_files_mutated(data):
    _load(data)


def test_the_fuzz_seeds_are_valid():
    from eval.sweep import load_sweep

    p = _TMP / "seed.toml"
    p.write_text(VALID_SWEEP)
    assert len(load_sweep(p).cells) == 3 * 2 * 2


# --------------------------------------------------------------------------------------------- CLI option parsers

option_text = st.text(max_size=30) | st.sampled_from(
    [
        "0,0,0,0,0,0",
        "1,2,3",
        "nan,0,0,0,0,0",
        "1e400,0,0,0,0,0",
        "a=b",
        "k=1",
        "x=1e3",
        "flag=true",
        "=",
        "base:flange",
        ":",
    ]
)


@FUZZ
@given(option_text, st.integers(1, 6), st.lists(option_text, max_size=4))
def test_fuzz_float_and_key_value_options(text, n, items):
    from eval.stages.options import parse_floats, parse_key_values

    vals = _only_ours(parse_floats, text, n, "--opt")
    if vals is not None:
        assert len(vals) == n and all(math.isfinite(v) for v in vals)
    kv = _only_ours(parse_key_values, items, "--param")
    if kv is not None:
        assert all(isinstance(k, str) for k in kv)


@FUZZ
@given(
    st.sampled_from(["circle", "multiline", "x", "X", "spiral", ""]),
    st.integers(-3, 2**40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e4, 1e4) | st.just(float("nan")),
    st.floats(allow_nan=True, allow_infinity=True),
    option_text,
    st.sampled_from(["default", "none", "loud"]),
    st.lists(option_text, max_size=3),
)
def test_fuzz_simulation_options(program, seed, time_scale, delay, offset, calib, noise, params):
    from eval.stages.simulate import build_sim_config

    _only_ours(
        build_sim_config, program, seed, time_scale, "lab", "kr16", delay, offset, 0.0, 0.0, calib, noise, params
    )


@FUZZ
@given(
    st.none() | st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.none() | option_text,
    st.none() | st.sampled_from(["kr16", "ur10"]) | st.text(max_size=6),
)
def test_fuzz_cloud_options(offset_ms, no_sync, per_beam, keep_all, tf_frames, robot):
    from eval.stages.cloud import build_options, parse_tf_frames

    _only_ours(
        build_options, robot=robot, offset_ms=offset_ms, no_sync=no_sync, per_beam_poses=per_beam, keep_all=keep_all
    )
    frames = _only_ours(parse_tf_frames, tf_frames)
    if frames is not None:
        assert len(frames) == 2 and all(frames)


@FUZZ
@given(
    st.sampled_from(["linear", "sine"]),
    option_text
    | st.sampled_from(["x:1", "roll:5", "z:0.2:12.5", "yaw:1:-1", "q:1", "x:1:2:3", "x:nan", "y:1e308:1e-308"]),
    option_text,
)
def test_fuzz_distortions_and_table_rows(kind, text, rows):
    from eval.distort import parse_spec
    from eval.table import select_rows

    spec = _only_ours(parse_spec, kind, text)
    if spec is not None:
        assert spec.axis in ("x", "y", "z", "roll", "pitch", "yaw") and math.isfinite(spec.amplitude)
    _only_ours(select_rows, rows)


def test_a_distortion_of_unknown_kind_is_an_input_error():
    from eval.distort import parse_spec
    from slam.errors import InputError

    with pytest.raises(InputError, match="distortion kind 'shear': choose one of linear, sine, random-walk"):
        parse_spec("shear", "x:1:2")


@FUZZ
@given(
    st.none()
    | st.sampled_from(
        [
            "circle",
            "multiline",
            "multiline-sine",
            "multiline-sine40",
            "x-a",
            "x-b",
            "circle:paper",
            "x:paper",
            "nope",
            ":paper",
        ]
    )
    | st.text(max_size=8),
    st.none() | st.integers(-5, 10**6),
    st.none() | st.integers(-5, 10**6),
    st.none() | st.floats(allow_nan=True, allow_infinity=True),
    st.none() | st.floats(allow_nan=True),
    st.none() | st.integers(-3, 10**4),
    st.none() | st.floats(allow_nan=True, allow_infinity=True),
    st.lists(
        option_text | st.sampled_from(["pairs.metric=point", "pairs.metric=plane", "metascans.k=3.5", "pairs.td_s=-1"]),
        max_size=3,
    ),
)
def test_fuzz_slam_options(preset, k, l, td, d_max, iterations, voxel, params):
    from eval.stages.correct import build_params

    _only_ours(build_params, preset, k, l, td, d_max, iterations, voxel, params)
