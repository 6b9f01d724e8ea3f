"""Speed of the robots package: vectorised FK and path IK on a Circle-like program.

Targets (issue 2 / robots brief): fk over ~300k samples well under a second; solve_path on
75k samples (300 s of motion at 250 Hz) under 10 s on one core. Prints the figures.

    .venv/bin/python benchmarks/bench_robots_ik.py
"""

import time

import numpy as np

from robots import load_arm
from robots.ik import pose_error, solve_path


def circle_like(M: int) -> np.ndarray:
    """Flange arc of radius 1.25 m at 1.0 m height over 140 deg, pitched 30 deg down, the
    wrist rolling 480 deg four times back and forth (the paper's Circle)."""
    u = np.linspace(0.0, 1.0, M)
    ph = np.radians(-70 + 140 * u)
    rho = np.radians(-240 + 480 * (1 - np.abs(((4 * u) % 2) - 1)))
    c, s = np.cos(ph), np.sin(ph)
    cr, sr = np.cos(rho), np.sin(rho)
    cp, sp = np.cos(np.radians(30)), np.sin(np.radians(30))
    Rz = np.zeros((M, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.zeros((M, 3, 3))
    Rx[:, 0, 0], Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = 1, cr, -sr, sr, cr
    T = np.zeros((M, 4, 4))
    T[:, :3, :3] = Rz @ Ry @ Rx
    T[:, :3, 3] = np.stack([1.25 * c, 1.25 * s, np.ones(M)], axis=1)
    T[:, 3, 3] = 1
    return T


def main() -> None:
    arm = load_arm("kr16")
    rng = np.random.default_rng(0)
    for M in (300_000, 1_000_000):
        q = rng.uniform(arm.lower_rad, arm.upper_rad, size=(M, 6))
        t = time.perf_counter()
        arm.fk(q)
        dt = time.perf_counter() - t
        print(f"fk: {M} samples in {dt:.3f} s ({M / dt / 1e6:.2f} M samples/s)")
    for M in (30_000, 75_000):
        T = circle_like(M)
        stamps = np.arange(M) * (300.0 / M)
        t = time.perf_counter()
        q = solve_path(arm, T, arm.home_q_rad, stamps)
        dt = time.perf_counter() - t
        e = pose_error(T, arm.fk(q))
        print(
            f"solve_path: {M} samples in {dt:.3f} s ({M / dt:.0f} samples/s); "
            f"max residual {np.linalg.norm(e[:, :3], axis=1).max():.2e} m / "
            f"{np.linalg.norm(e[:, 3:], axis=1).max():.2e} rad; a6 "
            f"{np.degrees(q[:, 5].min()):.1f}..{np.degrees(q[:, 5].max()):.1f} deg"
        )


if __name__ == "__main__":
    main()
