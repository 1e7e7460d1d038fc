"""Runtime LER definitions sampled outside the server process.

Sampling an LER's regions is the one part of a definition's resolution whose
cost grows with the geometry: up to :data:`precoder.config.MAX_SAMPLES` points
kept out of up to 20 million lattice points examined (a polygon's bounding box
counts whole, times its vertices for the point-in-polygon tests), about a second
of CPU and a few hundred MB at its peak. A server worker does none of it itself:

- a PUT's definition is first checked in the worker by
  :func:`precoder.config.check_runtime_ler`, which predicts the sample count, the
  polygon work and the build's memory from the geometry and refuses what is over
  a limit in milliseconds;
- then it is resolved (sampled) by :class:`Sampler`: one process per server
  worker (:class:`service.processes.ProcessSlot`, spawned on first use, at the
  server's CPU priority with one BLAS thread), which sends back the resolved
  :class:`~precoder.config.LerSite` (its points: at most 48 MB) and keeps nothing;
- the definitions the worker finds in the store at each poll are resolved there too.

Only the peak (the lattice, the masks) stays out of the worker; the points
themselves are what the worker serves the LER with. A sampling that does not end
within :data:`SAMPLE_TIMEOUT_S` (the work is bounded, so only an overloaded host
gets there) kills the process (a fresh one serves the next job) and the PUT gets
503 ``server_overloaded`` with Retry-After; so does one whose process died. A poll
whose sampling fails so keeps serving what it served for that LER and tries again
at the next poll.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

from precoder.config import AccessPointSpec, LerSite, resolve_runtime_ler
from service.errors import ServerOverloaded
from service.processes import ProcessDied, ProcessSlot

SAMPLER_NICENESS = 0
"""The sampler's CPU priority against the server's (``os.nice``): the same, because a PUT
waits for it; its work is bounded, and the build processes (niceness 10) yield to it."""
SAMPLE_TIMEOUT_S = 60.0
"""Longest wait for one definition's sampling, seconds (the work is bounded well below it)."""


@dataclass(frozen=True)
class SampleJob:
    """One runtime LER's definition, to resolve in the sampling process."""

    access_points: dict[str, AccessPointSpec]
    ler_id: str
    definition: Any

    def run(self) -> LerSite:
        """Return the definition resolved (:func:`precoder.config.resolve_runtime_ler`)."""
        return resolve_runtime_ler(self.access_points, self.ler_id, self.definition)


class Sampler:
    """Resolve runtime LER definitions in a process of their own, one at a time.

    Thread-safe: the PUT handlers' threads and the cache's poll thread share it.
    """

    def __init__(self, timeout_s: float = SAMPLE_TIMEOUT_S, retry_after_s: int = 1) -> None:
        self.timeout_s = timeout_s
        self.retry_after_s = retry_after_s
        self._slot = ProcessSlot(blas_threads=1, niceness=SAMPLER_NICENESS)
        self._lock = threading.Lock()  # one job at a time on the one process

    def resolve(
        self, access_points: dict[str, AccessPointSpec], ler_id: str, definition: Any
    ) -> LerSite:
        """Return ``definition`` resolved, sampled in the sampling process.

        Raises ConfigError as :func:`~precoder.config.resolve_runtime_ler` does, or
        ServerOverloaded (503, Retry-After) if the process died or did not answer
        within ``timeout_s``.
        """
        job = SampleJob(access_points, ler_id, definition)
        with self._lock:
            try:
                return self._slot.run(job, self.timeout_s)  # type: ignore[no-any-return]
            except (ProcessDied, TimeoutError) as exc:
                raise ServerOverloaded(
                    f"sampling LER {ler_id!r} failed ({exc}); retry later",
                    {"Retry-After": str(self.retry_after_s)},
                ) from None

    @property
    def pid(self) -> int | None:
        """The sampling process' id while it runs (it is not a build process)."""
        return self._slot.pid

    def close(self) -> None:
        """Kill the sampling process (a later job spawns a new one)."""
        self._slot.kill()
