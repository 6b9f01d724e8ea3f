"""SLAM presets: TOML files of overrides of the default configuration, loaded in one place.

A preset file holds a ``description`` and up to two tables of overrides (nested tables or dotted
keys, as :meth:`SlamParams.with_overrides` takes them):

- ``[recommended]``: the values tuned for one shape of trajectory error (``NAME``);
- ``[paper]``: the paper's Table 1 values for the row group (k, l, iterations), over the paper's
  method, which ``presets/_paper.toml`` holds once for all of them: point-to-point pairs (its
  Eq. 2), no range offset, a fixed first-order prior, no early stop, none of the default's
  additions to the pair search (``NAME:paper``).

The built-in presets are ``presets/<name>.toml`` beside this module; a path to a ``.toml`` file
of the same form (or of bare overrides, without the two tables) works wherever a name does. The
default configuration needs none of them: ``SlamParams()`` is the one for any survey.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from pydantic import ValidationError

from slam.ctslam.params import SlamParams
from slam.errors import InputError, SlamError, validation_message

PRESET_DIR = Path(__file__).with_name("presets")
VARIANTS = ("recommended", "paper")
PAPER_METHOD = PRESET_DIR / "_paper.toml"
"""The paper's method, under every ``[paper]`` table (not a preset of its own)."""
TABLE1_ORDER = ("circle", "multiline", "multiline-sine", "multiline-sine40", "x-a", "x-b", "circle-sine")
"""The order presets are listed in messages (the Table 1 rows first)."""


def preset_names() -> list[str]:
    """The built-in presets, Table 1's rows first."""
    found = sorted(p.stem for p in PRESET_DIR.glob("*.toml") if not p.stem.startswith("_"))
    return [n for n in TABLE1_ORDER if n in found] + [n for n in found if n not in TABLE1_ORDER]


def _read(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: preset file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected a preset file (.toml)") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML ({e})") from None


def _resolve(name: str) -> tuple[Path, str]:
    """(file, variant) of ``NAME[:VARIANT]`` or ``FILE.toml[:VARIANT]``."""
    base, sep, variant = name.partition(":") if not name.endswith(".toml") else (name, "", "")
    if base.endswith(".toml") and ":" not in name.removesuffix(".toml"):
        return Path(base), ""
    if name.count(":") and name.rsplit(":", 1)[0].endswith(".toml"):
        base, variant = name.rsplit(":", 1)
    if sep and variant not in VARIANTS:
        raise SlamError(f"preset {name!r}: the variant after ':' must be {' or '.join(map(repr, VARIANTS))}")
    if base.endswith(".toml"):
        return Path(base), variant
    if base not in preset_names():
        raise SlamError(
            f"unknown preset {name!r}; choose one of {', '.join(preset_names())} (optionally NAME:paper) "
            f"or give a .toml file"
        )
    return PRESET_DIR / f"{base}.toml", variant


def load_preset(name: str) -> SlamParams:
    """The parameters of a preset: ``NAME`` (its recommended values), ``NAME:paper`` (Table 1's),
    or a ``.toml`` file of the same form. Errors name the file and the key."""
    path, variant = _resolve(name)
    data = _read(path)
    unknown = sorted(set(data) - {"description", *VARIANTS}) if any(v in data for v in VARIANTS) else []
    if unknown:
        raise InputError(
            f"{path}: unknown key(s) {', '.join(unknown)}; a preset holds description, [recommended] and [paper]"
        )
    if any(v in data for v in VARIANTS):
        section = variant or "recommended"
        if section not in data:
            raise InputError(f"{path}: has no [{section}] table")
        overrides = data[section]
        where = f"{path} [{section}]"
    else:
        if variant:
            raise InputError(f"{path}: has no [{variant}] table")
        overrides = {k: v for k, v in data.items() if k != "description"}
        where = str(path)
    if not isinstance(overrides, dict):
        raise InputError(f"{where}: must be a table of parameters")
    base = SlamParams()
    if variant == "paper":
        base = base.with_overrides(_read(PAPER_METHOD)["paper"])
    try:
        return base.with_overrides(overrides)
    except ValidationError as e:
        raise InputError(f"{where}: {validation_message(e)}") from None
