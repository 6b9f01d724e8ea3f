"""Fuzzing: the readers on random and mutated bytes raise InputError and nothing else."""

import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slam.errors import InputError
from slam.io.bag import read_recording, write_ros1_bag, write_ros2_bag
from slam.io.calib import read_calibration, write_calibration
from slam.io.ply import read_cloud, read_ply, write_cloud
from slam.io.tum import format_tum, read_tum
from slam.types import Trajectory

from _slam_io_data import joints, poses, profiles, random_T

_SETTINGS = dict(
    deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
)


def FUZZ(test):
    """A property test of a reader: the loaded profile's number of examples (tests/conftest.py), marked
    ``fuzz`` (``make fuzz`` runs these)."""
    return pytest.mark.fuzz(settings(**_SETTINGS)(test))


_TMP = Path(tempfile.mkdtemp(prefix="ctbench-fuzz-"))


def _seeds():
    d = {}
    T = random_T(6, seed=3)
    d["tum"] = format_tum(Trajectory(1e9 + np.arange(6) * 0.1, T)).encode()
    write_cloud(
        _TMP / "seed.ply",
        __import__("slam.types", fromlist=["PointCloud"]).PointCloud(
            xyz_m=np.arange(18.0).reshape(6, 3),
            intensity=np.ones(6, np.float32),
            profile=np.arange(6),
            beam=np.arange(6),
            stamp_s=np.arange(6.0),
        ),
    )
    d["ply"] = (_TMP / "seed.ply").read_bytes()
    write_calibration(_TMP / "seed.yaml", "kr16", T[0])
    d["yaml"] = (_TMP / "seed.yaml").read_bytes()
    write_calibration(_TMP / "seed.json", "kr16", T[0])
    d["json"] = (_TMP / "seed.json").read_bytes()
    write_ros1_bag(_TMP / "seed.bag", profiles(4, B=8), joints(6), poses(6))
    d["bag"] = (_TMP / "seed.bag").read_bytes()
    for storage, ext in (("mcap", ".mcap"), ("sqlite3", ".db3")):
        write_ros2_bag(_TMP / f"r2{storage}", profiles(4, B=8), joints(6), None, storage=storage)
        d[ext] = (_TMP / f"r2{storage}" / f"r2{storage}{ext}").read_bytes()
    return d


SEEDS = _seeds()


@st.composite
def mutated(draw, kind):
    base = bytearray(SEEDS[kind])
    if draw(st.booleans()) and draw(st.booleans()):
        return draw(st.binary(max_size=600))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "delete", "dup"]))
        if not base:
            break
        i = draw(st.integers(0, len(base) - 1))
        if op == "flip":
            base[i] = draw(st.integers(0, 255))
        elif op == "cut":
            del base[i:]
        elif op == "insert":
            base[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del base[i : i + draw(st.integers(1, 16))]
        else:
            j = draw(st.integers(i, min(len(base), i + 64)))
            base[i:i] = base[i:j]
    return bytes(base)


def _run(fn, name, data):
    p = _TMP / name
    p.write_bytes(data)
    try:
        fn(p)
    except InputError:
        pass


@FUZZ
@given(mutated("tum"))
def test_fuzz_tum(data):
    _run(read_tum, "f.tum", data)


@FUZZ
@given(mutated("ply"))
def test_fuzz_ply(data):
    _run(read_ply, "f.ply", data)
    _run(read_cloud, "f.ply", data)


@FUZZ
@given(mutated("yaml"), mutated("json"))
def test_fuzz_calibration(y, j):
    _run(read_calibration, "f.yaml", y)
    _run(read_calibration, "f.json", j)
    _run(read_calibration, "f.cal", j)


@FUZZ
@given(mutated("bag"))
def test_fuzz_bag(data):
    _run(lambda p: read_recording(p, robot="kr16", T_flange_sensor=np.eye(4)), "f.bag", data)


@pytest.mark.fuzz
@settings(max_examples=max(1, settings.default.max_examples // 2), **_SETTINGS)  # two files per example
@given(mutated(".mcap"), mutated(".db3"))
def test_fuzz_ros2_files(m, q):
    for name, data in (("f.mcap", m), ("f.db3", q)):
        _run(lambda p: read_recording(p, robot="kr16", T_flange_sensor=np.eye(4)), name, data)


@pytest.mark.parametrize("kind", ["tum", "ply", "yaml", "bag", ".mcap", ".db3"])
def test_seeds_are_valid(kind):
    # the fuzzers start from files that read fine
    rr = lambda p: read_recording(p, robot="kr16", T_flange_sensor=np.eye(4))
    fn = {"tum": read_tum, "ply": read_cloud, "yaml": read_calibration, "bag": rr, ".mcap": rr, ".db3": rr}[kind]
    p = _TMP / f"ok.{kind.lstrip('.')}"
    p.write_bytes(SEEDS[kind])
    fn(p)
