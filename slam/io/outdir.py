"""Outputs that appear complete or not at all.

Every command writes into a temporary sibling folder and renames it into place at the end, so
an interrupted run never leaves an output folder that looks complete, and an existing output is
replaced only with ``force``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from slam.errors import InputError
from slam.io.files import read_text

TMP_PREFIX = ".tmp-"


def check_output_dir(out: Path, force: bool) -> None:
    """Raise :class:`InputError` if ``out`` exists and ``force`` is not set."""
    out = Path(out)
    if out.exists() and not force:
        raise InputError(f"output folder {out} exists; pass --force to overwrite it")
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")


@contextlib.contextmanager
def atomic_output_dir(out: Path | str, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; on success rename it to ``out``.

    On any exception (including KeyboardInterrupt / SystemExit) the temporary folder is removed
    and ``out`` is left as it was.
    """
    out = Path(out)
    check_output_dir(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f"{TMP_PREFIX}{out.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.parent / f"{TMP_PREFIX}{out.name}-old-{os.getpid()}"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: Path | str, data: Any) -> None:
    """Deterministic JSON (sorted keys, fixed indent, trailing newline)."""
    Path(path).write_text(json.dumps(data, indent=2, sort_keys=True, default=_jsonable, allow_nan=True) + "\n")


def read_json(path: Path | str) -> Any:
    """The content of a JSON file (InputError naming the file when it is missing or not JSON)."""
    p = Path(path)
    text = read_text(p, "a JSON file")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{p}: not valid JSON ({e})") from None
