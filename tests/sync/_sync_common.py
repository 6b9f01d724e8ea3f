"""Shared helpers of the sync tests."""

from dataclasses import replace

from slam.types import JointStream


def delayed(rec, delay_s: float):
    """The recording with its arm stream delayed by ``delay_s``: what the simulator's
    ``--rsi-delay-ms`` does (RSI stamp = true sample time + rsi_delay, sim/clocks.py)."""
    js = rec.joints
    return replace(rec, joints=JointStream(js.stamps_s + delay_s, js.q_rad, js.names))


def simulate_short(base, programs, seed: int, noise: str) -> dict:
    """{program: dataset folder} of a tenth-length simulation of each program under ``base``."""
    from eval.stages.simulate import build_sim_config
    from sim.simulate import simulate

    out = {}
    for prog in programs:
        simulate(build_sim_config(prog, seed=seed, time_scale=0.1, noise=noise), base / prog)
        out[prog] = base / prog
    return out
