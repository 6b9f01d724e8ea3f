"""Continuous-time SLAM of a profile-scanner survey (Koch et al. 2017, section 3).

``correct(survey, params, progress=None) -> SlamResult(survey, report)``; the configuration in
:class:`SlamParams` (its defaults are the configuration for any survey), tuned presets as data
files (:func:`load_preset`, :func:`preset_names`).
"""

from slam.ctslam.correct import IterationStats, SlamReport, SlamResult, correct
from slam.ctslam.params import SlamParams
from slam.ctslam.presets import load_preset, preset_names

__all__ = ["correct", "SlamParams", "SlamResult", "SlamReport", "IterationStats", "load_preset", "preset_names"]
