"""Sweeps: a grid or list of runs over any RunSpec key, local process pool or Dask cluster.

Sweep file (TOML)::

    name = "sync"
    [base]                 # keys shared by every cell
    time_scale = 0.1
    [grid]                 # the Cartesian product of these lists
    program = ["circle", "multiline", "x"]
    rsi_delay_ms = [0, 12, 36, 100]
    [[cells]]              # optional explicit cells, each merged over base (and crossed with grid)
    sync = "none"
    correct = false

Keys are RunSpec fields; ``slam.NAME`` and ``params.NAME`` set one SLAM or program parameter.
Every cell is one independent, seeded ``run`` in ``DIR/cells/<id>``; a finished cell (its
``cell.json`` with status ok and the same spec) is skipped, so an interrupted sweep resumes; a
failed cell is recorded with its error and does not stop the others. A worker that dies in the
middle of a cell loses nothing and duplicates nothing: the cell runs again (at most
``max_attempts`` starts, then it is recorded failed), see :func:`run_cell`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import logging
import os
import socket
import time
import tomllib
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from eval.runspec import RunSpec, parse_spec, spec_hash, valid_keys
from slam.errors import InputError
from slam.io.outdir import read_json, write_json

log = logging.getLogger(__name__)

#: metrics copied into results.csv, before (the uncorrected input) and after correction
#: (truth.point_error_*: over the points the simulator did not flag as mixed pixels)
RESULT_METRICS = (
    "cloud.c2c_mean_m",
    "cloud.c2c_p95_m",
    "cloud.c2c_max_m",
    "truth.point_error_mean_m",
    "truth.point_error_median_m",
    "truth.point_error_p95_m",
    "truth.surface_distance_mean_m",
    "trajectory.position_error_max_m",
    "trajectory.orientation_error_max_deg",
)
SWEEP_FILE_KEYS = {"name", "description", "base", "grid", "cells"}


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep: its name, the varied keys and one RunSpec per cell."""

    name: str
    varied: tuple[str, ...]
    cells: tuple[RunSpec, ...]
    source: str = ""


@dataclass(frozen=True)
class CellResult:
    cell_id: str
    status: str  # ok | failed | skipped
    spec: dict
    metrics_before: dict = field(default_factory=dict)
    metrics_after: dict = field(default_factory=dict)
    wall_s: float = 0.0
    error: str = ""
    attempts: int = 1
    """Runs of the cell it took (more than 1: the process running it died before)."""


#: runs of one cell whose process dies before the cell is given up as failed (see run_cell)
MAX_ATTEMPTS = 3


def builtin_sweep_path(name: str) -> Path | None:
    """The path of a built-in sweep (``sync``, ``calibration``, their ``-quick`` variants)."""
    p = resources.files("eval") / "sweeps" / f"{name}.toml"
    return Path(str(p)) if p.is_file() else None


def _nest(flat: dict, where: str) -> dict:
    """Fold ``slam.k`` / ``params.radius_m`` keys into their dicts; check the rest."""
    out: dict[str, Any] = {}
    for k, v in flat.items():
        if "." in k:
            head, sub = k.split(".", 1)
            if head not in ("slam", "params"):
                raise InputError(
                    f"{where}: unknown key {k!r}; dotted keys must start with slam. or params.; "
                    f"valid keys: {', '.join(valid_keys())}"
                )
            out.setdefault(head, {})[sub] = v
        else:
            if k in ("slam", "params") and isinstance(v, dict):
                out.setdefault(k, {}).update(v)
            else:
                out[k] = v
    return out


def _flatten(d: dict, prefix: str = "") -> dict:
    """TOML dotted keys arrive as nested tables; flatten them back to ``a.b`` keys."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def load_sweep(path: Path | str, quick: bool = False) -> Sweep:
    """Parse a sweep file (or a built-in name); unknown keys are rejected with the valid list."""
    p = Path(path)
    if not p.exists():
        b = builtin_sweep_path(str(path) + ("-quick" if quick else ""))
        if b is None:
            raise InputError(f"sweep file {path} not found (built-in sweeps: sync, calibration)")
        p = b
    elif quick:
        q = p.with_name(p.stem + "-quick.toml")
        if q.exists():
            p = q
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: not valid TOML ({e})") from None
    bad = sorted(set(data) - SWEEP_FILE_KEYS)
    if bad:
        raise InputError(
            f"{p}: unknown top-level key(s) {', '.join(bad)}; allowed: {', '.join(sorted(SWEEP_FILE_KEYS))}"
        )
    base = data.get("base", {})
    grid = data.get("grid", {})
    cells = data.get("cells", [{}])
    if (
        not isinstance(base, dict)
        or not isinstance(grid, dict)
        or not isinstance(cells, list)
        or not all(isinstance(c, dict) for c in cells)
    ):
        raise InputError(f"{p}: [base] and [grid] must be tables and [[cells]] an array of tables")
    base, grid, cells = _flatten(base), _flatten(grid), [_flatten(c) for c in cells]
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise InputError(f"{p}: grid key {k!r} must be a non-empty list")
    keys = list(grid)
    varied = set(keys)
    for c in cells:
        varied |= set(c)
    specs = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        for c in cells:
            flat = {**base, **dict(zip(keys, combo)), **c}
            specs.append(parse_spec(_nest(flat, str(p)), str(p)))
    if not specs:
        raise InputError(f"{p}: the sweep has no cells")
    return Sweep(name=str(data.get("name", p.stem)), varied=tuple(sorted(varied)), cells=tuple(specs), source=str(p))


def cell_id(index: int, spec: RunSpec) -> str:
    """A cell's folder name: the hash of its spec, so that adding or reordering cells in a sweep
    file keeps every finished cell (identical specs give identical results and share a folder)."""
    return f"cell-{spec_hash(spec.model_dump(mode='json'))[:12]}"


def run_cell(spec_json: dict, cell_dir: str, max_attempts: int = MAX_ATTEMPTS, in_worker: bool = False) -> dict:
    """Run one cell (in a worker process) and return its CellResult as a dict. Never raises.

    Safe to run again after the process running it died (a killed Dask or pool worker; the
    scheduler then runs it again): the cell folder is locked while a run is in it; a cell
    finished in the meantime is returned as it is, not run twice; leftovers of the dead run are
    removed; and every start is counted in ``attempts.json``, so that after ``max_attempts``
    starts that never finished the cell is recorded failed instead of being run forever.
    ``in_worker``: this process is one of several running cells (the arm's pybullet loop then
    stays in it: the other cores run other cells).
    """
    from eval.run import run_pipeline

    if in_worker:
        from sim.execute import ARM_PROCESS_ENV

        os.environ[ARM_PROCESS_ENV] = "0"
    spec = RunSpec(**spec_json)
    t0 = time.perf_counter()
    d = Path(cell_dir)
    if _WORKER["stopping"]:  # a pool worker told to stop takes no further cell
        os._exit(130)
    d.mkdir(parents=True, exist_ok=True)
    with _cell_lock(d):
        done = _finished(d, spec_json)
        if done is not None:
            return done
        attempts = _attempts(d)
        if attempts >= max_attempts:
            out = CellResult(
                cell_id=d.name,
                status="failed",
                spec=spec_json,
                attempts=attempts,
                error=f"the process running this cell died {attempts} times before it finished "
                f"(last pids {_attempt_pids(d)}); given up after {max_attempts} attempts",
            )
            _write_cell(d, out)
            return out.__dict__
        _start_attempt(d, attempts + 1)
        _remove_leftovers(d)
        _WORKER["busy"] = True
        try:
            try:
                res = run_pipeline(spec, d / "run")
                out = CellResult(
                    cell_id=d.name,
                    status="ok",
                    spec=spec_json,
                    metrics_before=res.metrics_input,
                    metrics_after=res.metrics_corrected,
                    wall_s=round(time.perf_counter() - t0, 3),
                    attempts=attempts + 1,
                )
            except BaseException as e:  # a failed cell is recorded, the sweep goes on
                if not isinstance(e, Exception):  # KeyboardInterrupt, the CLI's Interrupted, SystemExit: stop
                    _start_attempt(d, attempts)  # stopped on purpose: not a death of the process
                    if _WORKER["pool"] and _WORKER["stopping"]:
                        os._exit(130)  # a stopped pool worker: its stage outputs are cleaned up by now
                    raise
                log.debug("cell %s failed:\n%s", d.name, traceback.format_exc())
                out = CellResult(
                    cell_id=d.name,
                    status="failed",
                    spec=spec_json,
                    wall_s=round(time.perf_counter() - t0, 3),
                    error=f"{type(e).__name__}: {e}",
                    attempts=attempts + 1,
                )
            _write_cell(d, out)
        finally:
            _WORKER["busy"] = False
    return out.__dict__


@contextlib.contextmanager
def _cell_lock(d: Path):
    """An exclusive lock on the cell folder (released by the kernel if the process dies), so
    that two runs of one cell never write into it at the same time."""
    import fcntl

    with open(d / ".lock", "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _attempts(d: Path) -> int:
    try:
        return int(read_json(d / "attempts.json").get("attempts", 0))
    except (InputError, AttributeError, TypeError, ValueError):
        return 0


def _attempt_pids(d: Path) -> list:
    try:
        return list(read_json(d / "attempts.json").get("pids", []))
    except (InputError, AttributeError):
        return []


def _start_attempt(d: Path, n: int) -> None:
    """Record that run n of the cell starts here (n = 0: forget the runs)."""
    if n <= 0:
        (d / "attempts.json").unlink(missing_ok=True)
        return
    pids = (_attempt_pids(d) + [f"{socket.gethostname()}:{os.getpid()}"])[-n:]
    tmp = d / ".attempts.json.tmp"
    write_json(tmp, {"attempts": n, "pids": pids, "pid": os.getpid(), "host": socket.gethostname()})
    os.replace(tmp, d / "attempts.json")


def _remove_leftovers(d: Path) -> None:
    """Temporary folders and files a run killed in the middle left behind (a live run never
    leaves them: the stages remove their own on any exception)."""
    import shutil

    for p in [*d.glob(".*.tmp"), *(d / "run").glob(".tmp-*"), *(d / "run").glob("*/.stage.json.tmp")]:
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def _write_cell(d: Path, out: CellResult) -> None:
    tmp = d / ".cell.json.tmp"
    write_json(tmp, out.__dict__)
    os.replace(tmp, d / "cell.json")
    (d / "attempts.json").unlink(missing_ok=True)  # a resumed sweep starts the count again


_WORKER = {"pool": False, "busy": False, "stopping": False}


def _worker_init() -> None:
    """In a pool worker: SIGINT / SIGTERM stop the worker after its cell has removed its
    temporary outputs (KeyboardInterrupt through the cell, then exit); an idle worker exits at once."""
    import signal

    def _stop(signum, frame):
        _WORKER["stopping"] = True
        if not _WORKER["busy"]:
            os._exit(128 + signum)
        raise KeyboardInterrupt(f"signal {signum}")

    _WORKER["pool"] = True
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)


def _finished(cell_dir: Path, spec_json: dict) -> dict | None:
    f = cell_dir / "cell.json"
    if not f.exists():
        return None
    try:
        data = read_json(f)
    except InputError:
        return None
    if data.get("status") == "ok" and data.get("spec") == spec_json:
        return data
    return None


def run_sweep(
    sweep: Sweep,
    out: Path | str,
    workers: int | None = None,
    dask_address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    max_attempts: int = MAX_ATTEMPTS,
) -> list[CellResult]:
    """Run every cell not yet finished in ``out``; write results.csv; return all cell results.

    Parameters
    ----------
    workers : local process-pool size (default: all cores); 1 runs in this process.
    dask_address : address of an existing Dask distributed scheduler; cells go there instead.
    progress : callback (cells done, cells total).
    max_attempts : starts of a cell whose process keeps dying before it is recorded failed.

    A worker that dies in the middle of a cell (killed, out of memory) loses nothing: Dask runs
    the task again elsewhere, a broken local pool is started again for the cells left, and
    :func:`run_cell` makes the repeated run safe and bounded. Identical cells (the same spec)
    share one folder and one row of results.csv.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    if max_attempts < 1:
        raise InputError(f"--max-attempts must be at least 1, got {max_attempts}")
    (out / "cells").mkdir(parents=True, exist_ok=True)
    write_json(
        out / "sweep.json",
        {
            "name": sweep.name,
            "source": sweep.source,
            "varied": list(sweep.varied),
            "cells": [s.model_dump(mode="json") for s in sweep.cells],
        },
    )
    jobs: dict[str, dict] = {}
    results: dict[str, dict] = {}
    for i, spec in enumerate(sweep.cells):
        sj = spec.model_dump(mode="json")
        cid = cell_id(i, spec)
        done = _finished(out / "cells" / cid, sj)
        if done is not None:
            results[cid] = {**done, "status": "ok"}
        else:
            jobs.setdefault(cid, sj)
    total = len({cell_id(i, s) for i, s in enumerate(sweep.cells)})
    if progress:
        progress(len(results), total)

    def record(cid: str, r: dict) -> None:
        results[cid] = r
        if progress:
            progress(len(results), total)

    if dask_address:
        _run_dask(jobs, out, dask_address, sweep.name, max_attempts, record)
    elif (workers or os.cpu_count() or 1) <= 1 or len(jobs) <= 1:
        for cid, sj in jobs.items():
            record(cid, run_cell(sj, str(out / "cells" / cid), max_attempts))
    else:
        _run_pool(jobs, out, min(workers or os.cpu_count() or 1, len(jobs)), max_attempts, record)
    ordered = [CellResult(**results[c]) for c in dict.fromkeys(cell_id(i, s) for i, s in enumerate(sweep.cells))]
    write_results_csv(out / "results.csv", sweep, ordered)
    return ordered


def _failed(cid: str, sj: dict, cells: Path, error: str) -> dict:
    """A cell that could not be run at all (its task failed outside run_cell), recorded as such."""
    d = cells / cid
    d.mkdir(parents=True, exist_ok=True)
    res = CellResult(cell_id=cid, status="failed", spec=sj, error=error, attempts=max(1, _attempts(d)))
    _write_cell(d, res)
    return res.__dict__


def _run_dask(jobs: dict, out: Path, address: str, name: str, max_attempts: int, record) -> None:
    from dask.distributed import Client
    from dask.distributed import as_completed as dask_completed

    with Client(address, timeout="30s") as client:
        futs = {
            client.submit(
                run_cell, sj, str(out / "cells" / cid), max_attempts, True, key=f"ctbench-{name}-{cid}", pure=False
            ): cid
            for cid, sj in jobs.items()
        }
        for f in dask_completed(list(futs)):
            cid = futs[f]
            try:
                r = f.result()
            except Exception as e:  # e.g. KilledWorker: the scheduler gave up on the cell's workers
                r = _failed(cid, jobs[cid], out / "cells", f"{type(e).__name__}: {e}")
            record(cid, r)


def _run_pool(jobs: dict, out: Path, n: int, max_attempts: int, record) -> None:
    """Cells on a local process pool; when a worker dies the pool breaks, and a new one takes the
    cells left (run_cell counts each cell's starts, so this ends)."""
    import multiprocessing as mp
    from concurrent.futures.process import BrokenProcessPool

    left = dict(jobs)
    fruitless = 0  # pools in a row that broke before any cell ended (not the cells' fault)
    while left:
        if fruitless > max_attempts:
            for cid in list(left):
                record(
                    cid,
                    _failed(
                        cid,
                        left.pop(cid),
                        out / "cells",
                        f"the local worker pool broke {fruitless} times in a row before any cell ended",
                    ),
                )
            break
        pool = ProcessPoolExecutor(
            max_workers=min(n, len(left)), mp_context=mp.get_context("spawn"), initializer=_worker_init
        )
        futs = {}
        broken = False
        n_left = len(left)
        try:
            futs = {
                pool.submit(run_cell, sj, str(out / "cells" / cid), max_attempts, True): cid for cid, sj in left.items()
            }
            for f in as_completed(futs):
                try:
                    r = f.result()
                except BrokenProcessPool:
                    broken = True  # a worker died: the others were stopped; start again below
                    continue
                cid = futs[f]
                left.pop(cid, None)
                record(cid, r)
        except BaseException:
            # interrupted: leaving the pool normally would first run every queued cell. Cancel
            # the queue and stop the running cells (SIGTERM, which a worker turns into
            # KeyboardInterrupt so that its temporary outputs are removed); the finished cells
            # keep their cell.json and a rerun resumes from them.
            for f in futs:
                f.cancel()
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                if proc.is_alive():
                    proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        if broken:
            fruitless = fruitless + 1 if len(left) == n_left else 0
            log.warning("a sweep worker died; %d cell(s) left, starting the pool again", len(left))


def write_results_csv(path: Path, sweep: Sweep, cells: list[CellResult]) -> None:
    """One row per cell: its varied parameters, key metrics before/after correction, wall time."""
    cols = ["cell", "status", *(["program"] if "program" not in sweep.varied else []), *sweep.varied]
    mcols = [f"{m}_before" for m in RESULT_METRICS] + [f"{m}_after" for m in RESULT_METRICS]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols + mcols + ["wall_s", "attempts", "error"])
    for c in cells:
        flat = {
            **c.spec,
            **{f"slam.{k}": v for k, v in c.spec.get("slam", {}).items()},
            **{f"params.{k}": v for k, v in c.spec.get("params", {}).items()},
        }
        row = [c.cell_id, c.status] + [_cell(flat.get(k)) for k in cols[2:]]
        row += [_cell(c.metrics_before.get(m)) for m in RESULT_METRICS]
        row += [_cell(c.metrics_after.get(m)) for m in RESULT_METRICS]
        row += [f"{c.wall_s:.3f}", str(c.attempts), c.error]
        w.writerow(row)
    tmp = path.with_suffix(".csv.tmp")
    tmp.write_text(buf.getvalue())
    os.replace(tmp, path)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ";".join(map(str, v))
    return str(v)
