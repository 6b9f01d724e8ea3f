"""Opening an input file: every reader's errors for a missing, unreadable or non-text file."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import BinaryIO

from slam.errors import InputError


def open_input(path: Path, expected: str, missing: str = "file not found") -> BinaryIO:
    """``path`` opened for reading bytes.

    Raises
    ------
    InputError naming the file: ``missing`` when it does not exist, "is a folder, expected
    {expected}", or "cannot read (reason)".
    """
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise InputError(f"{path}: {missing}") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected {expected}") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def read_text(path: Path, expected: str, missing: str = "file not found") -> str:
    """The content of a UTF-8 text file (errors as :func:`open_input`, and "not a text file" naming
    the first byte that is not UTF-8)."""
    with open_input(path, expected, missing) as f:
        raw = f.read()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file (byte {e.start} is not UTF-8); expected {expected}") from None


def first_non_number(tokens: Iterable[str]) -> str:
    """The first of ``tokens`` that is not a number (for the message of a parse that failed)."""
    for t in tokens:
        try:
            float(t)
        except ValueError:
            return t
    return ""
