"""Sweeps: grids, resumption, failures recorded, local pool and Dask give the same results."""

import csv
import json
from pathlib import Path

import pytest

from eval.sweep import load_sweep, run_sweep
from slam.errors import InputError

TINY = """
name = "tiny"
[base]
program = "x"
time_scale = 0.05
noise = "none"
correct = false
rrd = false
evaluation = "metrics"
sync = "none"
[grid]
rsi_delay_ms = [0, 40]
"""


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def tiny_serial(tmp_path_factory):
    d = tmp_path_factory.mktemp("sw")
    f = d / "tiny.toml"
    f.write_text(TINY)
    out = d / "serial"
    cells = run_sweep(load_sweep(f), out, workers=1)
    return f, out, cells


def test_a_grid_runs_every_cell_and_the_delay_shows_in_the_map_error(tiny_serial):
    _, out, cells = tiny_serial
    assert [c.status for c in cells] == ["ok", "ok"]
    rows = _rows(out / "results.csv")
    assert [float(r["rsi_delay_ms"]) for r in rows] == [0.0, 40.0]
    e0, e40 = (float(r["cloud.c2c_mean_m_before"]) for r in rows)
    assert e40 > 2 * e0  # 40 ms unsynchronised delay smears the map
    assert rows[0]["program"] == "x"


def test_finished_cells_are_skipped_on_resume(tiny_serial):
    f, out, cells = tiny_serial
    before = {c.cell_id: (out / "cells" / c.cell_id / "cell.json").stat().st_mtime_ns for c in cells}
    again = run_sweep(load_sweep(f), out, workers=1)
    assert [c.status for c in again] == ["ok", "ok"]
    after = {c.cell_id: (out / "cells" / c.cell_id / "cell.json").stat().st_mtime_ns for c in again}
    assert before == after


@pytest.mark.slow
def test_two_local_workers_and_a_dask_cluster_give_the_same_results(tiny_serial, tmp_path):
    from dask.distributed import LocalCluster

    f, out, _ = tiny_serial
    par = tmp_path / "par"
    run_sweep(load_sweep(f), par, workers=2)
    assert _rows(par / "results.csv") == _rows(out / "results.csv")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dk = tmp_path / "dask"
        run_sweep(load_sweep(f), dk, dask_address=cluster.scheduler_address)
    assert _rows(dk / "results.csv") == _rows(out / "results.csv")
    # the cells' metrics files are identical too, apart from wall times
    for c in (out / "cells").iterdir():
        a = json.loads((c / "run" / "eval" / "metrics.json").read_text())
        b = json.loads((dk / "cells" / c.name / "run" / "eval" / "metrics.json").read_text())
        a.pop("wall_time_s"), b.pop("wall_time_s")
        a.pop("evaluation.inputs"), b.pop("evaluation.inputs")
        assert a == b


def test_a_failed_cell_is_recorded_and_does_not_stop_the_others(tmp_path):
    f = tmp_path / "fail.toml"
    f.write_text(
        TINY.replace(
            "[grid]\nrsi_delay_ms = [0, 40]", "[[cells]]\nrsi_delay_ms = 0\n[[cells]]\nparams.length_m = 9.0\n"
        )
    )
    cells = run_sweep(load_sweep(f), tmp_path / "out", workers=1)
    assert [c.status for c in cells] == ["ok", "failed"]
    assert "not reachable" in cells[1].error or "unreachable" in cells[1].error
    rows = _rows(tmp_path / "out" / "results.csv")
    assert rows[1]["status"] == "failed" and rows[1]["error"]


@pytest.mark.parametrize(
    "text, message",
    [
        ("[grid]\nrsi_delay = [0, 1]\n", "unknown key(s) rsi_delay; valid keys:"),
        ("[base]\nprogram = 'spiral'\n", "program"),
        ("[grid]\nrsi_delay_ms = 5\n", "must be a non-empty list"),
        ("[grid]\nrsi_delay_ms = ['fast']\n", "rsi_delay_ms"),
        ("[gird]\nseed = [1]\n", "unknown top-level key(s) gird"),
        ("[grid\n", "not valid TOML"),
        ("[grid]\nfoo.bar = [1]\n", "dotted keys must start with slam. or params."),
    ],
)
def test_bad_sweep_files_are_rejected_with_the_valid_keys(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError, match=None) as e:
        load_sweep(f)
    assert message in str(e.value) and str(f) in str(e.value)


def test_the_built_in_sweeps_parse():
    for name, n in (("sync", 63), ("calibration", 38)):
        s = load_sweep(name)
        assert len(s.cells) == n
        q = load_sweep(name, quick=True)
        assert 0 < len(q.cells) < n
    # the README's figures: 3 programs x 5 delays x (no sync, standstill, ct-SLAM without sync); 7 mount errors,
    # each without and with the self-calibration
    short = load_sweep("sync-short")
    assert len(short.cells) == 45
    assert {(c.sync, c.correct) for c in short.cells} == {("none", False), ("standstill", False), ("none", True)}
    cal = load_sweep("calibration-short").cells
    assert len(cal) == 14 and sum(c.calibrate for c in cal) == 7


def _kill_attempts(cells: Path, plan: dict, stop, killed: dict) -> None:
    """Watch the cells' attempts.json and SIGKILL the process of every start listed in ``plan``
    (cell id -> how many of its starts to kill), as a crash or the OOM killer would."""
    import os
    import signal
    import time

    while not stop.is_set():
        for cid, n in plan.items():
            try:
                a = json.loads((cells / cid / "attempts.json").read_text())
            except (OSError, ValueError):
                continue
            start = (a["pid"], a["attempts"])
            if len(killed[cid]) < n and start not in killed[cid]:
                try:
                    os.kill(int(a["pid"]), signal.SIGKILL)
                    killed[cid].append(start)
                except ProcessLookupError:
                    pass
        time.sleep(0.01)


def test_a_killed_dask_worker_loses_no_cell_duplicates_none_and_a_cell_that_always_dies_is_failed(
    tiny_serial, tmp_path
):
    import threading

    import dask
    from dask.distributed import LocalCluster

    from eval.sweep import cell_id

    f, serial_out, _ = tiny_serial
    sweep = load_sweep(f)
    once, always = (cell_id(i, c) for i, c in enumerate(sweep.cells))
    out = tmp_path / "out"
    killed = {once: [], always: []}
    stop = threading.Event()
    # the scheduler's own retry limit set high: the cells' attempt count is what must stop it
    with (
        dask.config.set({"distributed.scheduler.allowed-failures": 20}),
        LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
    ):
        watcher = threading.Thread(
            target=_kill_attempts, args=(out / "cells", {once: 1, always: 9}, stop, killed), daemon=True
        )
        watcher.start()
        try:
            cells = run_sweep(sweep, out, dask_address=cluster.scheduler_address, max_attempts=2)
        finally:
            stop.set()
            watcher.join()
    assert len(killed[once]) == 1 and len(killed[always]) == 2
    rows = _rows(out / "results.csv")
    assert [r["cell"] for r in rows] == [once, always]  # every cell once
    by = {c.cell_id: c for c in cells}
    assert by[once].status == "ok" and by[once].attempts == 2 and rows[0]["attempts"] == "2"
    assert by[always].status == "failed" and "died 2 times" in by[always].error and rows[1]["status"] == "failed"
    # the cell run again gives what an undisturbed run gave, and the dead runs left nothing behind
    assert rows[0] == {**_rows(serial_out / "results.csv")[0], "attempts": "2"}
    for cid in (once, always):
        d = out / "cells" / cid
        assert not (d / "attempts.json").exists() and not list(d.glob(".*.tmp"))
        assert not list(d.glob("run/.tmp-*"))
