"""Plots and a short summary of a sweep's results.csv (presentation; matplotlib only here)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from eval.runspec import CALIB_KEYS

MAP_ERROR = "cloud.c2c_mean_m"


def read_results(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _num(v: str | None) -> float | None:
    try:
        return float(v) if v not in (None, "") else None
    except ValueError:
        return None


def _calibrated(row: dict) -> bool:
    """Whether the cell ran the self-calibration (its "before" metrics are the calibrated cloud's)."""
    return row.get("calibrate", "") in ("True", "true", "1")


def _mode(row: dict) -> str:
    sync = row.get("sync") or "standstill"
    corrected = row.get("correct", "True") in ("True", "true", "1")
    label = {"none": "no sync", "standstill": "standstill sync", "truth": "true offset"}.get(sync, sync)
    label += " + calibration" if _calibrated(row) else ""
    return f"ct-SLAM after {label}" if corrected else label


def _value(row: dict) -> float | None:
    corrected = row.get("correct", "True") in ("True", "true", "1")
    return _num(row.get(f"{MAP_ERROR}_after" if corrected else f"{MAP_ERROR}_before"))


def doubling_delay_ms(delays: np.ndarray, errors: np.ndarray) -> float | None:
    """The RSI delay (ms) at which the map error first reaches twice its value at the smallest
    delay, linearly interpolated between the swept delays; None if it never does."""
    order = np.argsort(delays)
    d, e = np.asarray(delays, float)[order], np.asarray(errors, float)[order]
    if len(d) < 2 or not np.isfinite(e[0]):
        return None
    target = 2.0 * e[0]
    above = np.nonzero(e >= target)[0]
    if len(above) == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(d[0])
    return float(d[i - 1] + (target - e[i - 1]) * (d[i] - d[i - 1]) / (e[i] - e[i - 1]))


def summarise(rows: list[dict]) -> list[str]:
    """Lines of text: the doubling delay per program and mode; calibration absorbed per component."""
    lines = []
    ok = [r for r in rows if r.get("status") == "ok"]
    if ok and "rsi_delay_ms" in ok[0]:
        groups: dict[tuple[str, str], list[tuple[float, float]]] = {}
        for r in ok:
            v, d = _value(r), _num(r.get("rsi_delay_ms"))
            if v is not None and d is not None:
                groups.setdefault((r.get("program", "?"), _mode(r)), []).append((d, v))
        for (prog, mode), pts in sorted(groups.items()):
            d, e = np.array(pts).T
            dd = doubling_delay_ms(d, e)
            lines.append(
                f"{prog}, {mode}: map error {e[np.argmin(d)]:.4f} m at {d.min():g} ms, "
                f"{e[np.argmax(d)]:.4f} m at {d.max():g} ms; doubles at "
                + (f"{dd:.1f} ms" if dd is not None else f"> {d.max():g} ms (never within the sweep)")
            )
    calib = [k for k in CALIB_KEYS if ok and k in ok[0]]
    after_cal = {}  # (key, value) -> map error of the calibrated cloud ("before" of a calibrating cell)
    for r in ok:
        if _calibrated(r):
            nz = [k for k in calib if _num(r.get(k))]
            kv = (nz[0], _num(r.get(nz[0]))) if len(nz) == 1 else (None, 0.0) if not nz else None
            if kv is not None:
                after_cal[kv] = _num(r.get(f"{MAP_ERROR}_before"))
    if calib and (None, 0.0) in after_cal:
        lines.append(f"no mount error: map error {after_cal[(None, 0.0)]:.4f} m after calibration")
    for key in CALIB_KEYS:
        pts = [(r, _num(r.get(key))) for r in ok if _num(r.get(key)) and not _calibrated(r)]
        for r, v in pts:
            b, a = _num(r.get(f"{MAP_ERROR}_before")), _num(r.get(f"{MAP_ERROR}_after"))
            c = after_cal.pop((key, v), None)
            tail = "" if c is None else f", {c:.4f} m after calibration"
            if b is not None and a is not None:
                lines.append(
                    f"{key} = {v:g}: map error {b:.4f} m before, {a:.4f} m after correction "
                    f"({100 * (1 - a / b):.0f} % absorbed){tail}"
                    if b > 0
                    else f"{key} = {v:g}: {b} -> {a}"
                )
        for (_k, v), c in sorted((kv, c) for kv, c in after_cal.items() if kv[0] == key):
            if c is not None:
                lines.append(f"{key} = {v:g}: map error {c:.4f} m after calibration")
    return lines


def plot_sweep(out: Path | str) -> list[Path]:
    """Write the sweep's plots and summary.md next to results.csv; return the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    rows = [r for r in read_results(out / "results.csv") if r.get("status") == "ok"]
    written: list[Path] = []
    if rows and "rsi_delay_ms" in rows[0]:
        written.append(_plot_delay(plt, out / "error_vs_rsi_delay.png", rows))
    calib = [k for k in CALIB_KEYS if rows and k in rows[0]]
    if calib:
        written.append(_plot_calibration(plt, out / "error_vs_calibration.png", rows, calib))
    pairs = [
        (_num(r.get(f"{MAP_ERROR}_before")), _num(r.get(f"{MAP_ERROR}_after")), r.get("program", "?")) for r in rows
    ]
    pairs = [p for p in pairs if p[0] is not None and p[1] is not None]
    if pairs:
        written.append(_plot_before_after(plt, out / "before_vs_after.png", pairs))
    summary = out / "summary.md"
    summary.write_text(
        "# Sweep summary\n\n"
        + "\n".join(f"- {s}" for s in summarise(read_results(out / "results.csv")))
        + "\n\n"
        + "\n".join(f"![{p.stem}]({p.name})" for p in written)
        + "\n"
    )
    written.append(summary)
    return written


def _save(plt, fig, p: Path) -> Path:
    """Lay the figure out, write it to p (110 dpi) and close it; returns p."""
    fig.tight_layout()
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _plot_delay(plt, p: Path, rows: list[dict]) -> Path:
    """The map error against the RSI delay, one line per program and mode."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    groups: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for r in rows:
        v, d = _value(r), _num(r.get("rsi_delay_ms"))
        if v is not None and d is not None:
            groups.setdefault((r.get("program", "?"), _mode(r)), []).append((d, v))
    for (prog, mode), pts in sorted(groups.items()):
        d, e = np.array(sorted(pts)).T
        ax.plot(d, e * 1000, marker="o", label=f"{prog}: {mode}")
    ax.set_xlabel("RSI delay [ms]")
    ax.set_ylabel("map error: mean C2C distance to the truth [mm]")
    ax.set_title("Map error vs RSI delay")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(plt, fig, p)


def _plot_calibration(plt, p: Path, rows: list[dict], calib: list[str]) -> Path:
    """The map error against each mount error component alone: before and after ct-SLAM, and
    after the self-calibration where a cell ran it."""
    fig, axes = plt.subplots(1, len(calib), figsize=(3.2 * len(calib), 3.6), squeeze=False)
    for ax, key in zip(axes[0], calib):
        alone = [r for r in rows if all(_num(r.get(k)) in (None, 0.0) for k in calib if k != key)]
        pts = sorted(
            (
                (_num(r.get(key)) or 0.0, _num(r.get(f"{MAP_ERROR}_before")), _num(r.get(f"{MAP_ERROR}_after")))
                for r in alone
                if not _calibrated(r)
            ),
            key=lambda p: p[0],
        )
        x = np.array([p[0] for p in pts])
        for idx, label in ((1, "before"), (2, "after ct-SLAM")):
            y = np.array([np.nan if p[idx] is None else p[idx] for p in pts], float)
            if np.isfinite(y).any():
                ax.plot(x, y * 1000, marker="o", label=label)
        cal = sorted((_num(r.get(key)) or 0.0, _num(r.get(f"{MAP_ERROR}_before"))) for r in alone if _calibrated(r))
        cal = [p for p in cal if p[1] is not None]
        if cal:
            ax.plot([p[0] for p in cal], [p[1] * 1000 for p in cal], marker="s", label="after calibration")
        ax.set_xlabel(key)
        ax.set_ylabel("map error [mm]")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Map error vs mount calibration error, per component")
    return _save(plt, fig, p)


def _plot_before_after(plt, p: Path, pairs: list[tuple[float, float, str]]) -> Path:
    """The map error after correction against before, one colour per program."""
    fig, ax = plt.subplots(figsize=(4.8, 4.5))
    for prog in sorted({q[2] for q in pairs}):
        b = np.array([q[0] for q in pairs if q[2] == prog]) * 1000
        a = np.array([q[1] for q in pairs if q[2] == prog]) * 1000
        ax.scatter(b, a, label=prog, s=18)
    lim = max(max(q[0], q[1]) for q in pairs) * 1000 * 1.05
    ax.plot([0, lim], [0, lim], "k--", lw=0.8, label="no change")
    ax.set_xlabel("map error before correction [mm]")
    ax.set_ylabel("map error after correction [mm]")
    ax.set_title("Before vs after ct-SLAM")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(plt, fig, p)
