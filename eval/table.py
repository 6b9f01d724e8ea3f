"""The paper's Table 1, rerun: every row simulated, distorted, corrected and scored.

Every row is corrected with the default configuration (which configures itself from the survey)
and, on the same data, with the tuned preset of its row group (``corrected-PRESET/``,
``eval-PRESET/``). Paper figures (Koch et al. 2017, section 4.2 and Table 1, as DESIGN.md quotes
them) are printed beside both. Entries the paper does not give are ``None``.
"""

from __future__ import annotations

import csv
import io
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from eval.runspec import RunSpec
from slam.errors import InputError
from slam.io.outdir import read_json


@dataclass(frozen=True)
class TableRow:
    """One row of Table 1 and the paper's results for it."""

    row_id: str
    program: str
    distortion: str | None  # e.g. "linear:x:1.0"
    preset: str  # the tuned preset of the row group
    paper_profiles: int
    paper_k: int
    paper_l: int
    paper_iterations: int
    paper_minutes: float
    paper_traj_max_m: float | None = None
    paper_orient_max_deg: float | None = None
    paper_cloud_max_m: float | None = None
    paper_cloud_most_m: float | None = None  # "most points below"
    paper_note: str = ""


TABLE1: tuple[TableRow, ...] = (
    TableRow(
        "circle-none",
        "circle",
        None,
        "circle",
        15194,
        100,
        200,
        200,
        2071,
        paper_note="reference: the corrected recording",
    ),
    TableRow("circle-linear", "circle", "linear:x:1.0", "circle", 15194, 100, 200, 200, 2125, 0.14, 4.5, 0.02),
    TableRow(
        "circle-sine", "circle", "sine:x:0.2:12.5", "circle-sine", 15194, 100, 200, 200, 2125, 0.25, 7.0, 0.25, 0.03
    ),
    TableRow(
        "multiline-none",
        "multiline",
        None,
        "multiline",
        12321,
        400,
        400,
        200,
        388,
        paper_note="reference: the corrected recording",
    ),
    TableRow(
        "multiline-linear", "multiline", "linear:x:1.0", "multiline", 12321, 400, 400, 200, 379, 0.045, 0.45, 0.04
    ),
    TableRow(
        "multiline-sine20",
        "multiline",
        "sine:x:0.2:20",
        "multiline-sine",
        12321,
        400,
        400,
        200,
        440,
        0.45,
        3.0,
        0.3,
        0.03,
    ),
    TableRow(
        "multiline-sine40",
        "multiline",
        "sine:x:0.2:40",
        "multiline-sine40",
        12321,
        400,
        400,
        200,
        437,
        0.2,
        2.0,
        0.135,
        0.04,
    ),
    TableRow("x-linear-a", "x", "linear:x:0.5", "x-a", 8400, 4200, 4200, 50, 1, paper_note="almost no improvement"),
    TableRow("x-linear-b", "x", "linear:x:0.5", "x-b", 8400, 250, 500, 100, 24, paper_note="the point cloud breaks"),
)

#: short programs for --quick (smoke test): time scales the arm can still execute
QUICK_TIME_SCALE = {"circle": 0.05, "multiline": 0.1, "x": 0.1}


@dataclass(frozen=True)
class TableResult:
    out_dir: Path
    rows: list[dict] = field(default_factory=list)
    markdown: Path | None = None
    csv: Path | None = None


def row_spec(row: TableRow, quick: bool = False, seed: int = 0, preset: str | None = None) -> RunSpec:
    """The RunSpec of one Table 1 row, corrected with ``preset`` (None: the default configuration).
    quick: short program, few SLAM iterations, and metascans shrunk with the program so that they
    keep their share of the trajectory."""
    from slam.ctslam import SlamParams, load_preset

    slam: dict = {}
    ts = QUICK_TIME_SCALE[row.program] if quick else 1.0
    if quick:
        p = load_preset(preset) if preset else SlamParams()
        slam = {
            "solver.iterations": 2,
            "metascans.k": max(2, round(p.metascans.k * ts)),
            "metascans.l": max(2, round(p.metascans.l * ts)),
        }
    return RunSpec(
        program=row.program,
        distortions=(row.distortion,) if row.distortion else (),
        preset=preset,
        seed=seed,
        time_scale=ts,
        slam=slam,
        rrd=False,
    )


def select_rows(names: str | None) -> list[TableRow]:
    if not names:
        return list(TABLE1)
    want = [n.strip() for n in names.split(",") if n.strip()]
    known = {r.row_id: r for r in TABLE1}
    bad = [n for n in want if n not in known]
    if bad:
        raise InputError(f"--rows: unknown row(s) {', '.join(bad)}; rows: {', '.join(known)}")
    return [known[n] for n in want]


def run_table(
    out: Path | str,
    quick: bool = False,
    rows: list[TableRow] | None = None,
    seed: int = 0,
    force: bool = False,
    progress: Callable[[str, float], None] | None = None,
    presets: bool = True,
) -> TableResult:
    """Run every row into ``out/rows/<row_id>`` (the default, and with ``presets`` the row's tuned
    preset on the same data) and write table.md and table.csv."""
    from eval.run import run_pipeline, slam_params_for

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for i, row in enumerate(rows or TABLE1):
        entry = {
            "row": row.row_id,
            "program": row.program,
            "distortion": row.distortion or "none",
            "preset": row.preset if presets else None,
        }
        for tag, preset in (("default", None), ("preset", row.preset if presets else None)):
            if tag == "preset" and preset is None:
                continue
            spec = row_spec(row, quick, seed, preset)
            t0 = time.perf_counter()
            res = run_pipeline(
                spec,
                out / "rows" / row.row_id,
                force=force,
                variant=preset,
                progress=(lambda s, f, i=i, tag=tag: progress(f"row {i + 1} {tag}:{s}", f)) if progress else None,
            )
            wall = time.perf_counter() - t0
            params = slam_params_for(spec)
            m, inp = res.metrics_corrected, res.metrics_input
            entry.setdefault("profiles", m.get("evaluation.profiles"))
            entry.setdefault("traj_max_in_m", inp.get("trajectory.position_error_max_m"))
            entry.update(
                {
                    f"{tag}_k": params.metascans.k,
                    f"{tag}_l": params.metascans.l,
                    f"{tag}_iterations": len(
                        read_json(res.out_dir / f"corrected{'-' + preset if preset else ''}" / "slam.json").get(
                            "iterations", []
                        )
                    ),
                    f"{tag}_correct_s": res.wall_s.get(f"corrected{'-' + preset if preset else ''}"),
                    f"{tag}_wall_s": round(sum(res.wall_s.values()) if res.wall_s else wall, 1),
                    f"{tag}_traj_max_m": m.get("trajectory.position_error_max_m"),
                    f"{tag}_orient_max_deg": m.get("trajectory.orientation_error_max_deg"),
                    f"{tag}_cloud_max_m": m.get("cloud.c2c_max_m"),
                    f"{tag}_cloud_p95_m": m.get("cloud.c2c_p95_m"),
                }
            )
        entry.update(
            {
                "paper_profiles": row.paper_profiles,
                "paper_k": row.paper_k,
                "paper_l": row.paper_l,
                "paper_iterations": row.paper_iterations,
                "paper_minutes": row.paper_minutes,
                "paper_traj_max_m": row.paper_traj_max_m,
                "paper_orient_max_deg": row.paper_orient_max_deg,
                "paper_cloud_max_m": row.paper_cloud_max_m,
                "paper_cloud_most_m": row.paper_cloud_most_m,
                "paper_note": row.paper_note,
            }
        )
        results.append(entry)
    md = out / "table.md"
    cs = out / "table.csv"
    _atomic_text(md, format_markdown(results, quick))
    _atomic_text(cs, format_csv(results))
    return TableResult(out_dir=out, rows=results, markdown=md, csv=cs)


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".tmp-{path.name}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _f(v, digits=3) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def format_markdown(rows: list[dict], quick: bool = False) -> str:
    with_presets = any(r.get("preset") for r in rows)
    head = (
        "| row | profiles | distortion | paper: k / l / it., min | paper: traj. max [m], orient. [°], cloud max "
        "[m] (most below) | traj. max in [m] | default: traj. max [m], orient. [°], cloud p95 / max [m], it., "
        "correct [s] |"
    )
    cols = 7
    if with_presets:
        head += " tuned preset: name, traj. max [m], orient. [°], cloud p95 / max [m], it., correct [s] |"
        cols += 1
    lines = ["# Table 1 of Koch et al. (2017), rerun with ctbench", ""]
    if quick:
        lines += [
            "*Quick smoke version: short programs and 2 SLAM iterations; the numbers are not comparable "
            "with the paper's.*",
            "",
        ]
    lines += [head, "|" + "---|" * cols]

    def ours(r: dict, tag: str) -> str:
        return (
            f"{_f(r.get(f'{tag}_traj_max_m'))}, {_f(r.get(f'{tag}_orient_max_deg'), 2)}, "
            f"{_f(r.get(f'{tag}_cloud_p95_m'))} / {_f(r.get(f'{tag}_cloud_max_m'))}, {_f(r.get(f'{tag}_iterations'))}, "
            f"{_f(r.get(f'{tag}_correct_s'), 1)}"
        )

    for r in rows:
        paper_res = ", ".join([_f(r["paper_traj_max_m"]), _f(r["paper_orient_max_deg"], 2), _f(r["paper_cloud_max_m"])])
        if r["paper_cloud_most_m"] is not None:
            paper_res += f" (< {r['paper_cloud_most_m']})"
        if r["paper_note"]:
            paper_res += f"; {r['paper_note']}"
        line = (
            f"| {r['row']} | {_f(r['profiles'])} | {r['distortion']} | {r['paper_k']} / {r['paper_l']} / "
            f"{r['paper_iterations']}, {r['paper_minutes']:g} | {paper_res} | {_f(r['traj_max_in_m'])} | "
            f"{ours(r, 'default')} |"
        )
        if with_presets:
            line += f" {r['preset']}: {ours(r, 'preset')} |" if r.get("preset") else " — |"
        lines.append(line)
    lines += [
        "",
        "Ours: errors against the simulated truth (trajectory per profile, cloud C2C to the truth points); "
        "the default configuration configures itself from the survey, the tuned presets were tuned on these "
        "rows. Paper: against its reference cloud (the corrected undistorted recording), on real data; its run "
        "times are for 3DTK on the authors' machine.",
        "",
    ]
    return "\n".join(lines)


def format_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})
    return buf.getvalue()
