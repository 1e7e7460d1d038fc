"""A worker gives back the memory of the bases it replaced (glibc keeps it otherwise)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

# In a fresh interpreter, so that glibc's heap starts as a worker's does. A freed large
# array raises glibc's mmap threshold (up to 32 MiB), so arrays the size of a basis' S
# and its solvers' copies (12-25 MB on the paper's LER) then come from the heap; with
# smaller arrays allocated between them, as a serving worker's are, the heap cannot
# shrink from its top when they are freed.
SCRIPT = """
import json, sys
import numpy as np
from service.cache import release_freed_memory

def rss_mb():
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * 4096 / 2**20

np.ones(30 * 2**20 // 8).sum()
start = rss_mb()
arrays, kept = [], []
for _ in range(12):
    arrays.append(np.ones(12 * 2**20 // 8))
    kept.append(np.ones(25_000))  # 200 kB: from the heap's top, after each big one
del arrays
freed = rss_mb()
if sys.argv[1] == "trim":
    release_freed_memory()
print(json.dumps({"start": start, "freed": freed, "end": rss_mb()}))
"""


def _run(mode: str) -> dict[str, float]:
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_freed_basis_sized_arrays_go_back_to_the_system_after_the_trim():
    kept = _run("none")
    assert kept["end"] - kept["start"] > 100, kept  # what the trim is for: 144 MB retained
    trimmed = _run("trim")
    assert trimmed["freed"] - trimmed["start"] > 100, trimmed
    assert trimmed["end"] - trimmed["start"] < 20, trimmed
