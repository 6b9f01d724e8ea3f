"""Shared helpers of the calibration tests: short simulated datasets and their truth."""

import json
from pathlib import Path

import numpy as np

from eval.stages.simulate import build_sim_config
from sim.simulate import simulate
from slam.calibrate import COMPONENTS, mount_components

#: the mount error of the shared short Circle (m, deg; conftest.py), simulated with a 23 ms RSI delay
INJECTED = (0.012, -0.018, 0.009, 1.2, -1.6, 2.1)


def make_dataset(
    folder: Path,
    program: str,
    *,
    calib_error=(0, 0, 0, 0, 0, 0),
    rsi_delay_ms: float = 0.0,
    seed: int = 0,
    time_scale: float = 0.1,
    noise: str = "default",
    standstill_s: float = 0.3,
) -> Path:
    """Simulate a short dataset (the standstills shortened, as the issue's acceptance runs)."""
    cfg = build_sim_config(
        program,
        seed=seed,
        time_scale=time_scale,
        rsi_delay_ms=rsi_delay_ms,
        calib_error=tuple(float(v) for v in calib_error),
        noise=noise,
        params={"standstill_s": standstill_s},
    )
    simulate(cfg, folder)
    return folder


def truth(folder: Path) -> dict:
    """The dataset's truth: nominal and true mount, the eight components (m, rad, s, m)."""
    d = json.loads((Path(folder) / "dataset.json").read_text())
    T_nom, T_true = np.array(d["T_flange_sensor"]), np.array(d["truth"]["T_flange_sensor"])
    comp = np.concatenate(
        [mount_components(T_nom, T_true), [d["truth"]["arm_behind_laser_s"], d["truth"]["range_bias_m"]]]
    )
    return {"T_nominal": T_nom, "T_true": T_true, "components": comp, "time_s": comp[6], "range_m": comp[7]}


def errors(res, t: dict) -> dict:
    """Estimate minus truth per component (m, rad, s, m)."""
    est = np.concatenate([res.mount_error, [res.time_offset_s, res.range_offset_m]])
    return {c: float(est[i] - t["components"][i]) for i, c in enumerate(COMPONENTS)}
