"""Threads for the numerics: one shared pool per size, and the usable cores.

numpy releases the GIL in its ufunc loops and BLAS calls, so splitting
independent work (chunks of steering vectors, parts of a batch of users)
across threads uses the cores of one process without the cost of processes.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import cache


@cache
def executor(threads: int) -> ThreadPoolExecutor:
    """Return the process-wide pool of ``threads`` worker threads (created on first use)."""
    return ThreadPoolExecutor(max_workers=threads, thread_name_prefix=f"nearfield-{threads}")


def default_threads() -> int:
    """Return the number of cores this process may run on."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # pragma: no cover - not Linux
        return max(os.cpu_count() or 1, 1)
