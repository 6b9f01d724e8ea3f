"""Hypothesis profiles of the property tests of the readers (tests/slam_io/test_io_fuzz.py) and of the
configuration and option parsers (tests/hardening/test_hardening_fuzz.py), which take their number of
examples from the profile loaded.

- ``ctbench`` (loaded here, the suite's default): 60 examples per property test, so ``make test``
  stays quick.
- ``fuzz`` (``make fuzz``, ``--hypothesis-profile=fuzz``): FUZZ_EXAMPLES per property test, 10,000
  examples over the 13 property tests (the ROS2 one takes half: it reads two files per example).
"""

from hypothesis import settings

FUZZ_EXAMPLES = 800
settings.register_profile("ctbench", max_examples=60)
settings.register_profile("fuzz", max_examples=FUZZ_EXAMPLES)
settings.load_profile("ctbench")  # `--hypothesis-profile NAME` loads NAME after this
