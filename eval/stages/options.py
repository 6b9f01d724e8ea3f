"""Parsing of option values given as text (``--calib-error 1,2,3,...``, ``--param KEY=VALUE``)."""

from __future__ import annotations

from slam.errors import InputError


def parse_floats(text: str, n: int, option: str) -> tuple[float, ...]:
    """Parse ``n`` comma-separated numbers given to ``option``; InputError naming the option."""
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise InputError(f"{option} {text!r}: expected {n} comma-separated numbers") from None
    if len(vals) != n:
        raise InputError(f"{option} {text!r}: expected {n} comma-separated numbers, got {len(vals)}")
    if not all(v == v and abs(v) != float("inf") for v in vals):
        raise InputError(f"{option} {text!r}: numbers must be finite")
    return vals


def parse_key_values(items: list[str], option: str) -> dict[str, object]:
    """``KEY=VALUE`` pairs; values parsed as int, float, bool or left as strings."""
    out: dict[str, object] = {}
    for it in items:
        if "=" not in it:
            raise InputError(f"{option} {it!r}: expected KEY=VALUE")
        k, v = it.split("=", 1)
        k = k.strip()
        val: object = v.strip()
        for conv in (int, float):
            try:
                val = conv(v)
                break
            except ValueError:
                pass
        if isinstance(val, str) and val.lower() in ("true", "false"):
            val = val.lower() == "true"
        out[k] = val
    return out
