"""The pattern maps' PNGs, drawn in a process of their own: the real-time path keeps its latency.

``GET /ler/{ler_id}/pattern`` evaluates its map in the server worker (numpy, which
releases the GIL) and has it drawn (matplotlib) by :class:`Painter`: one process per
worker (a :class:`~service.processes.ProcessSlot`, at niceness
:data:`PAINTER_NICENESS`), which draws one map at a time and sends back the PNG.

Why not a thread of the worker: drawing a map is a tenth of a second of Python and
Agg code holding the GIL, and it leaves tens of thousands of matplotlib objects to the
garbage collector, whose full collections of the worker's heap (hundreds of thousands
of objects once the app has started) then paused the worker, its real-time requests
with it, for a quarter of a second every few maps (``python -m bench.pattern`` measures
``POST /precoder`` beside maps drawn back to back; docs/performance.md).

The process is spawned on the first map, or when the operator's page is loaded
(:meth:`Painter.warm_up`: a small map is drawn at once, so that matplotlib's imports
and font caches are ready when the page asks for its first map): a server whose
maps nobody looks at never starts it. A process that dies is replaced and the map
drawn again once; if that fails too, or no answer comes within
:data:`PAINT_TIMEOUT_S`, the request gets 503 with Retry-After.
"""

from __future__ import annotations

import logging
import threading

from service.errors import ServerOverloaded
from service.processes import ProcessDied, ProcessSlot
from service.render import WARM_UP, PaintJob, RenderedMap

log = logging.getLogger(__name__)

PAINTER_NICENESS = 5
"""How much lower than the server's the painter's CPU priority is (``os.nice``): the
real-time path first; above the builds and the heavy solvers (10), as an operator waits."""
PAINT_TIMEOUT_S = 30.0
"""Longest wait for one map's drawing, seconds (a map of the largest size takes about 1 s)."""


class Painter:
    """Draw pattern maps in a process of this worker's own, one at a time (thread-safe)."""

    def __init__(self, timeout_s: float = PAINT_TIMEOUT_S, retry_after_s: int = 1) -> None:
        self.timeout_s = timeout_s
        self.retry_after_s = retry_after_s
        self._slot = ProcessSlot(blas_threads=1, niceness=PAINTER_NICENESS)
        self._lock = threading.Lock()  # one map at a time on the one process
        self._warming = False

    def paint(self, job: PaintJob) -> RenderedMap:
        """Return ``job``'s map, drawn in the painter's process (blocking: call it in a thread).

        Raises the drawing's own error, or ServerOverloaded (503, Retry-After) if the
        process died twice or did not answer within ``timeout_s``.
        """
        with self._lock:
            try:
                return self._run(job)
            except ProcessDied:  # killed between two maps, say: a fresh process, once
                try:
                    return self._run(job)
                except ProcessDied as exc:
                    raise self._overloaded(f"its process died ({exc})") from None
            except TimeoutError as exc:
                raise self._overloaded(str(exc)) from None

    def _run(self, job: PaintJob) -> RenderedMap:
        return self._slot.run(job, self.timeout_s)  # type: ignore[no-any-return]

    def _overloaded(self, why: str) -> ServerOverloaded:
        return ServerOverloaded(
            f"drawing the map failed: {why}; retry later",
            {"Retry-After": str(self.retry_after_s)},
        )

    def warm_up(self) -> None:
        """Start the process and draw a small map, in a thread of its own (returns at once).

        Nothing is done if the process runs or is being started.
        """
        if self._slot.pid is not None or self._warming:
            return
        self._warming = True
        threading.Thread(target=self._warm, name="painter-warm-up", daemon=True).start()

    def _warm(self) -> None:
        try:
            with self._lock:
                if self._slot.pid is None:
                    self._slot.run(WARM_UP, self.timeout_s)
        except Exception as exc:  # the next map starts a process of its own and reports
            log.warning("the painter's warm-up failed: %s: %s", type(exc).__name__, exc)
        finally:
            self._warming = False

    @property
    def pid(self) -> int | None:
        """The painter's process id while it runs."""
        return self._slot.pid

    def close(self) -> None:
        """Kill the painter's process (a later map spawns a new one)."""
        self._slot.kill()
