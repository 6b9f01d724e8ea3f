""":func:`synchronise`: the stages of the sync one after the other."""

from __future__ import annotations

import logging

import numpy as np
from threadpoolctl import threadpool_limits

from slam.sync.combine import combine_fits
from slam.sync.ends import displacement_m, fit_ends
from slam.sync.events import events_enabled, fit_events
from slam.sync.options import SyncOptions
from slam.sync.result import Estimate, Record, SyncResult
from slam.sync.standstills import find_standstills
from slam.sync.streams import Streams
from slam.sync.whole import refine_whole_motion
from slam.timing import Stopwatch
from slam.types import Profiles

log = logging.getLogger(__name__)


def synchronise(
    profiles: Profiles,
    arm_stamps_s: np.ndarray,
    T_base_sensor: np.ndarray,
    *,
    q_rad: np.ndarray | None = None,
    options: SyncOptions | None = None,
    arm_label: str = "arm stream",
    laser_label: str = "laser stream",
) -> SyncResult:
    """Estimate the delay of the arm stream behind the laser stream.

    Parameters
    ----------
    profiles : the laser stream (stamps on the laser clock).
    arm_stamps_s : (M,) arm stamps (arm clock), seconds, increasing.
    T_base_sensor : (M, 4, 4) sensor pose at every arm sample (FK of the joints with the mount, or
        the pose stream with the mount); the fit predicts the laser change from it.
    q_rad : (M, J) joints, if the stream has them (standstills are found on the joints then, as the
        paper does; otherwise on the poses).
    options : :class:`SyncOptions`.

    Returns
    -------
    SyncResult with ``rsi_delay_s`` = arm stamp - laser stamp of the same instant.

    Raises
    ------
    SyncError if either stream has no start and end standstill, or they do not correspond.
    """
    # the fits are thousands of small stacked matrix products: BLAS threads on them cost more than
    # they give (6.6 vs 15.6 ms per evaluation of an event fit), and the stages run their own tasks
    # in parallel (slam.parallel)
    with threadpool_limits(1, "blas"):
        return _synchronise(
            profiles, arm_stamps_s, T_base_sensor, q_rad, options or SyncOptions(), arm_label, laser_label
        )


def _synchronise(
    profiles: Profiles,
    arm_stamps_s: np.ndarray,
    T_base_sensor: np.ndarray,
    q_rad: np.ndarray | None,
    o: SyncOptions,
    arm_label: str,
    laser_label: str,
) -> SyncResult:
    streams = Streams(profiles, np.asarray(arm_stamps_s, dtype=float), np.asarray(T_base_sensor, dtype=float))
    record, clock = Record(), Stopwatch(digits=4)
    ss = find_standstills(profiles, streams.arm_t, streams.T_bs, q_rad, o.standstills, record, arm_label, laser_label)
    clock.lap("standstills")
    est = Estimate(ss.coarse_s, ss.coarse_sigma_s, o.method)
    if o.method == "fit":
        ends = fit_ends(streams, ss, o.ends, record)
        clock.lap("ends")
        if ends:
            stops = []
            if events_enabled(o.events, ss):
                stops = fit_events(
                    streams, ss, combine_fits(ends, o.combine), displacement_m(o.ends, ss), o.ends, o.events, record
                )
                clock.lap("events")
            est = combine_fits(ends + stops, o.combine)
        else:
            log.warning("sync: the fit found no usable window; using the motion onset/end estimate")
            est = Estimate(est.delay_s, est.uncertainty_s, "onset")
        if o.whole.enabled:
            est = refine_whole_motion(streams, ss, est, o.whole, record)
            clock.lap("whole")
    moving = (ss.arm.moving_s[0] - est.delay_s, ss.arm.moving_s[1] - est.delay_s)
    log.info("sync: rsi_delay %.3f ms +- %.3f ms (%s)", est.delay_s * 1e3, est.uncertainty_s * 1e3, est.method)
    return SyncResult(
        rsi_delay_s=float(est.delay_s),
        uncertainty_s=float(est.uncertainty_s),
        method=est.method,
        arm=ss.arm,
        laser=ss.laser,
        moving_interval_s=(float(moving[0]), float(moving[1])),
        estimates=record.estimates,
        counts=record.counts,
        timings_s=clock.timings_s,
        cpu_s=clock.cpu_s,
    )
