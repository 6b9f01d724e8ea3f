"""Time synchronisation of the laser and arm streams (paper section 2.2.4, and better).

The paper (Koch et al. 2017, 2.2.4) records a standstill before and after the motion, finds it in
the joint data (derivative zero) and in the laser data (consecutive profiles unchanged), and takes
the offset between the two clocks from the start and end of the motion in each stream. That is
limited to the sample spacing (12 ms RSI, 20 ms laser) and biased by how late each detector sees
a slowly starting motion. :func:`synchronise` runs, one module each:

1. **Standstills** (:mod:`slam.sync.standstills`): the start and end standstill of each stream
   and a coarse offset from the motion's start and end.
2. **End fits** (:mod:`slam.sync.ends`, ``method="fit"``): around the start and the end of the
   motion, the range change of every beam follows the sensor's displacement from its standstill
   pose (the per-beam response model of :mod:`slam.sync.response`); the offset that fits best.
3. **Events** (:mod:`slam.sync.events`, with range noise): the same fit at every instant inside
   the motion where the sensor (nearly) stops (segment changes, roll reversals).
4. **Combination** (:mod:`slam.sync.combine`): the end and stop estimates with outlier rejection
   and a random-effects mean, whose standard error is the reported uncertainty.
5. **Whole motion** (:mod:`slam.sync.whole`): the offset refined by the consistency
   (point-to-plane) of the points measured at different times over the whole motion.

Each stage has its options model, nested in :class:`SyncOptions` (:mod:`slam.sync.options`).

Accuracy (benchmarks/bench_cloud.py, delays 0 .. 100 ms): stages 1-4 alone give about 0.1 ms
without range noise and, with the LMS141's default noise, 0.1 .. 0.7 ms on Circle and Multiline
but 5.8 ms on the full X program (its start and end are slow translations; on other seeds they are
off by 100 ms and more). With stage 5: noise-free < 0.001 ms everywhere; with noise (seed 0, full
length) 0.16 / 0.30 / 0.16 ms on Circle / Multiline / X (reported uncertainty 0.36 / 0.28 / 0.36
ms), full X seeds 1 and 2: 0.05 / 0.83 ms (0.36 / 0.59), <= 0.34 ms at --time-scale 0.1.

Convention: ``rsi_delay_s`` is the delay of the arm stream behind the laser stream, i.e. arm stamp
minus laser stamp for the same physical instant; a laser-clock time is ``arm stamp - rsi_delay_s``.
On a simulated dataset it equals ``truth.arm_behind_laser_s`` (= ``--rsi-delay-ms`` / 1000 when
the laser clock offset is zero).
"""

from slam.sync.core import synchronise
from slam.sync.events import arm_events
from slam.sync.options import (
    CombineOptions,
    EndFitOptions,
    EventOptions,
    StandstillOptions,
    SyncOptions,
    WholeMotionOptions,
)
from slam.sync.result import StreamActivity, SyncResult
from slam.sync.standstills import detect_arm_activity, detect_laser_activity, laser_change
from slam.sync.whole import WholeFit, fit_whole_motion

__all__ = [
    "CombineOptions",
    "EndFitOptions",
    "EventOptions",
    "StandstillOptions",
    "StreamActivity",
    "SyncOptions",
    "SyncResult",
    "WholeFit",
    "WholeMotionOptions",
    "arm_events",
    "detect_arm_activity",
    "detect_laser_activity",
    "fit_whole_motion",
    "laser_change",
    "synchronise",
]
