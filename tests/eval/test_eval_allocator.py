"""eval.allocator: with it a freed array's pages are used again (no fresh page faults)."""

import subprocess
import sys

import pytest

_PROBE = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from eval.allocator import keep_freed_memory
    assert keep_freed_memory()
a = np.ones(8 << 20)  # 64 MB, every page touched
del a
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
b = np.ones(8 << 20)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_freed_array_keeps_its_pages():
    pages = (64 << 20) // 4096
    # by default the second array is mapped afresh: a fault per page (or per huge page)
    assert _faults("default") > pages // 600
    # with the setting it reuses the first one's pages
    assert _faults("keep") < 50
