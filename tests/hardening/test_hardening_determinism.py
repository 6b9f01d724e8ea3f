"""Determinism (issue 7): the same commands with the same seed give byte-identical files, across
processes (one chain in this process, the other in a fresh interpreter with its own hash seed), for
every stage: simulate -> cloud -> distort -> correct -> evaluate. Only wall-clock times may differ
(``wall_time_s`` in metrics.json; ``wall_s``, ``t_*_s``, ``factor_s``, ``solve_s`` in slam.json)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from _hardening_common import cli

CHAIN = (  # a short X program (one pass, 0.6 m: 149 profiles) with noise, clock errors and jitter
    (
        "simulate",
        "--program",
        "x",
        "--time-scale",
        "0.05",
        "--seed",
        "11",
        "--rsi-delay-ms",
        "8",
        "--laser-offset-ms",
        "-3",
        "--rsi-jitter-ms",
        "0.5",
        "--param",
        "n_passes=1",
        "--param",
        "length_m=0.6",
        "--out",
        "ds",
    ),
    ("cloud", "ds", "--out", "cloud", "--per-beam-poses"),
    ("distort", "cloud", "--out", "distorted", "--linear", "x:0.3", "--sine", "z:0.05:3"),
    ("correct", "distorted", "--out", "corrected", "--k", "20", "--l", "40", "--iterations", "2", "--td", "0.5"),
    ("evaluate", "--estimate", "corrected", "--input", "distorted", "--truth", "ds", "--out", "eval", "--no-figures"),
)
# the second chain: one fresh interpreter (its own hash seed) running the same five commands
SECOND = "import sys, json; from eval.cli import main; sys.exit(max(main(list(a)) for a in json.loads(sys.argv[1])))"
WALL_KEYS = ("wall_time_s", "wall_s", "factor_s", "solve_s")


def _is_wall(key: str) -> bool:
    """A wall-clock timing (not a parameter such as td_s)."""
    return key in WALL_KEYS or key.startswith("wall_time_s.") or (key.startswith("t_") and key.endswith("_s"))


def _strip_wall(o):
    if isinstance(o, dict):
        return {k: _strip_wall(v) for k, v in o.items() if not _is_wall(k)}
    if isinstance(o, list):
        return [_strip_wall(v) for v in o]
    return o


def _files(root: Path) -> dict[str, Path]:
    return {str(p.relative_to(root)): p for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def chains(tmp_path_factory):
    a = tmp_path_factory.mktemp("det_a")
    b = tmp_path_factory.mktemp("det_b")
    mp = pytest.MonkeyPatch()
    try:
        mp.chdir(a)  # relative paths, so that the recorded input paths agree
        for args in CHAIN:
            r = cli(*args)
            assert r.rc == 0, (args, r.err)
    finally:
        mp.undo()
    r = subprocess.run(
        [sys.executable, "-c", SECOND, json.dumps(CHAIN)], cwd=b, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr
    return a, b


def test_the_two_chains_wrote_the_same_files(chains):
    a, b = chains
    fa, fb = _files(a), _files(b)
    assert sorted(fa) == sorted(fb)
    for must in (
        "ds/recording.bag",
        "ds/truth/points.ply",
        "ds/truth/trajectory.tum",
        "cloud/cloud.ply",
        "cloud/trajectory.tum",
        "distorted/cloud.ply",
        "corrected/cloud.ply",
        "corrected/trajectory.tum",
        "eval/metrics.json",
    ):
        assert must in fa, must
    # the correction did work (semi-rigid iterations with pairs), so its output is worth comparing
    its = json.loads((a / "corrected" / "slam.json").read_text())["iterations"]
    assert len(its) >= 1 and all(it["pairs"] > 0 for it in its)


@pytest.mark.parametrize("stage", ["ds", "cloud", "distorted", "corrected", "eval"])
def test_same_seed_gives_byte_identical_files(chains, stage):
    a, b = chains
    fa, fb = _files(a / stage), _files(b / stage)
    assert sorted(fa) == sorted(fb)
    differ = []
    for rel, pa in fa.items():
        da, db = pa.read_bytes(), fb[rel].read_bytes()
        if da == db:
            continue
        if rel.endswith(".json"):
            ja, jb = json.loads(da), json.loads(db)
            if _strip_wall(ja) == _strip_wall(jb):
                continue  # only wall-clock times differ
        differ.append(rel)
    assert differ == [], f"{stage}: files differ between identical runs: {differ}"


def test_the_metrics_differ_only_in_wall_times(chains):
    a, b = chains
    ma = json.loads((a / "eval" / "metrics.json").read_text())
    mb = json.loads((b / "eval" / "metrics.json").read_text())
    assert ma.keys() == mb.keys()
    different = sorted(k for k in ma if ma[k] != mb[k])
    assert all(_is_wall(k) for k in different), different
    assert ma["trajectory.position_error_max_m"] == mb["trajectory.position_error_max_m"]
