"""Sweeps under interruption and across worker counts (issue 7).

A 3-cell sweep on 2 workers is interrupted (SIGINT) as soon as its first cell has finished: it
must stop at once (not run the queued cells first), keep every finished cell, leave no temporary
folders, and resume. A cell computed in the pool is then compared with the same cell run serially
in this process: metrics.json, cell.json, bag and cloud identical apart from wall times (and the
folder the sweep was written to).
(tests/eval_pipeline/test_pipeline_sweep.py already compares results.csv of 1 and 2 workers.)"""

import json
import signal
import time

import pytest

from eval.sweep import Sweep, cell_id, load_sweep, run_sweep

from _hardening_common import cli, leftovers, popen

SWEEP = """
name = "hardening"
[base]
program = "x"
time_scale = 0.05
correct = false
rrd = false
evaluation = "metrics"
sync = "none"
[grid]
rsi_delay_ms = [0, 12, 40]
"""


def _without_wall(o):
    if isinstance(o, dict):
        return {k: _without_wall(v) for k, v in o.items() if k not in ("wall_s", "wall_time_s")}
    if isinstance(o, list):
        return [_without_wall(v) for v in o]
    return o


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("hsw")
    f = d / "s.toml"
    f.write_text(SWEEP)
    out = d / "A"
    p = popen("sweep", f, "--out", out, "--workers", "2", "--no-plots", cwd=d)
    t0 = time.monotonic()
    while not list((out / "cells").glob("*/cell.json")) if (out / "cells").exists() else True:
        assert p.poll() is None, p.communicate()
        assert time.monotonic() - t0 < 240
        time.sleep(0.02)
    t_sig = time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    stopped_after_s = time.monotonic() - t_sig
    finished = {c.parent.name: c.stat().st_mtime_ns for c in (out / "cells").glob("*/cell.json")}
    state = {
        "rc": p.returncode,
        "err": err,
        "stopped_after_s": stopped_after_s,
        "finished": finished,
        "leftovers": leftovers(out),
        "cells": sorted(c.name for c in (out / "cells").iterdir()),
    }
    state["unmarked"] = [
        str(s.relative_to(out)) for s in out.glob("cells/*/run/*") if s.is_dir() and not (s / "stage.json").exists()
    ]
    resumed = cli("sweep", f, "--out", out, "--workers", "2", "--no-plots")
    # the first finished cell once more, serially (the same spec gives the same cell id)
    sw = load_sweep(f)
    first = sorted(finished)[0]
    spec = next(c for i, c in enumerate(sw.cells) if cell_id(i, c) == first)
    serial = d / "B"
    run_sweep(Sweep(name=sw.name, varied=sw.varied, cells=(spec,), source=sw.source), serial, workers=1)
    return state, resumed, out, serial


def test_an_interrupted_sweep_stops_at_once_and_keeps_its_finished_cells(interrupted):
    state, _, _, _ = interrupted
    assert state["rc"] == 130, state["err"]
    assert (
        state["err"].strip().splitlines()[-1]
        == "ctbench: interrupted (SIGINT); partial outputs were removed, finished ones kept"
    )
    # the queued third cell was not run first (it had just started when the first cell finished)
    assert 1 <= len(state["finished"]) < 3, state
    assert state["stopped_after_s"] < 15, state["stopped_after_s"]
    assert state["leftovers"] == [] and state["unmarked"] == [], state


def test_the_interrupted_sweep_resumes_without_redoing_finished_cells(interrupted):
    state, resumed, out, _ = interrupted
    assert resumed.rc == 0, resumed.err
    assert "sweep hardening: 3/3 cells ok" in resumed.out
    now = {c.parent.name: c.stat().st_mtime_ns for c in (out / "cells").glob("*/cell.json")}
    assert len(now) == 3
    for cid, mtime in state["finished"].items():
        assert now[cid] == mtime, f"finished cell {cid} was run again"


def test_one_and_two_workers_give_the_same_cell_byte_for_byte(interrupted):
    _, resumed, par, ser = interrupted
    ids = [c.name for c in (ser / "cells").iterdir()]
    assert len(ids) == 1
    a, b = par / "cells" / ids[0], ser / "cells" / ids[0]
    for rel in (
        "run/dataset/recording.bag",
        "run/dataset/truth/points.ply",
        "run/cloud/cloud.ply",
        "run/cloud/trajectory.tum",
        "run/cloud/sync.json",
    ):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel

    def load(x, rel):  # the JSON with the sweep folder's own path taken out
        return json.loads((x / rel).read_text().replace(str(par), "SWEEP").replace(str(ser), "SWEEP"))

    ma, mb = load(a, "run/eval/metrics.json"), load(b, "run/eval/metrics.json")
    assert _without_wall(ma) == _without_wall(mb)
    assert ma["cloud.c2c_mean_m"] == mb["cloud.c2c_mean_m"] and ma["cloud.c2c_mean_m"] > 0
    ca, cb = load(a, "cell.json"), load(b, "cell.json")
    assert ca["status"] == cb["status"] == "ok"
    assert _without_wall(ca) == _without_wall(cb)


def test_a_local_pool_worker_killed_in_a_cell_breaks_nothing(tmp_path):
    """SIGKILL of the pool worker running a cell (as the OOM killer would): the pool is started
    again for the cells left, the killed cell runs again, results.csv holds each cell once."""
    import csv
    import json
    import os
    import threading

    f = tmp_path / "s.toml"
    f.write_text(SWEEP.replace("rsi_delay_ms = [0, 12, 40]", "rsi_delay_ms = [0, 40]"))
    sw = load_sweep(f)
    victim = cell_id(0, sw.cells[0])
    out = tmp_path / "out"
    stop, killed = threading.Event(), []

    def kill_first_start():
        while not stop.is_set() and not killed:
            try:
                a = json.loads((out / "cells" / victim / "attempts.json").read_text())
                os.kill(int(a["pid"]), signal.SIGKILL)
                killed.append(a["pid"])
            except (OSError, ValueError):
                time.sleep(0.01)

    th = threading.Thread(target=kill_first_start, daemon=True)
    th.start()
    try:
        cells = run_sweep(sw, out, workers=2)
    finally:
        stop.set()
        th.join()
    assert killed
    assert [c.status for c in cells] == ["ok", "ok"]
    by = {c.cell_id: c for c in cells}
    assert by[victim].attempts == 2
    with open(out / "results.csv", newline="") as fh:
        assert [r["cell"] for r in csv.DictReader(fh)] == [cell_id(i, c) for i, c in enumerate(sw.cells)]
    assert leftovers(out) == []
