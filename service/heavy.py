"""The heavy-solver pool: long solves (``optimal``, 1-20 s) in separate processes.

The real-time path must keep its latency while an exact optimum is computed,
so heavy methods (``PRECODER_HEAVY_METHODS``, default ``optimal``) never run
in the server process. Each of ``PRECODER_HEAVY_CONCURRENCY`` *slots* is one
process (spawned on first use, at niceness ``HEAVY_NICENESS`` so that it yields
the cores to the real-time path) and a pipe to it. A job carries
only names: the LER id, the basis version and its fingerprint, the method,
the users (wavelengths) and ``t``; the worker process reads that version
from the store itself (``open_store(PRECODER_STORE)``) and keeps the last
two bases it used in memory, so repeated solves do not reload 50 MB. If it
cannot read it (store down, Redis restarted empty, version deleted by
retention while still served), the job is sent again with the server's
loaded basis in it (pickled, about 25 MB for the paper's LER): what the
server serves, the heavy methods serve too.

A slot's process that dies (killed by the OOM killer or a signal, a crash in
native code) is noticed at once (the request waits on the pipe and on the
process' sentinel together): a request it was solving gets 503
``solver_failed``, and the next one starts a fresh process. (A
``multiprocessing.Pool`` was used before: it loses the job of a process
killed mid-solve, so the request waited for its deadline, and a process
killed while idle can die holding the pool's queue lock, which hung every
later request and the pool's own terminate.)

Limits: a request waits for a free slot and its solve within one deadline,
``PRECODER_HEAVY_TIMEOUT_S`` (504 past it, and the slot's process is killed
so that it stops burning CPU; a fresh one replaces it on next use); at most
``PRECODER_HEAVY_QUEUE`` requests wait for a slot (429 beyond).
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis, with_hardware
from nearfield.hardware import Hardware
from nearfield.solvers import Precoder, solve_many
from precoder.store.base import BasisStore, StoreError
from service import metrics
from service.errors import SolverBusy, SolverFailed, SolverTimeout
from service.processes import ProcessDied, ProcessSlot

_BASES_KEPT = 2
HEAVY_NICENESS = 10
"""How much lower than the server's the solver processes' CPU priority is (``os.nice``)."""


@dataclass(frozen=True)
class HeavyJob:
    """What a worker process needs to run one heavy solve (small: no arrays but the users).

    ``basis`` is None unless the worker could not read ``version`` from the
    store: then the job is sent again carrying the server's copy.
    """

    store_url: str
    ler_id: str
    version: str
    fingerprint: str
    method: str
    users_wl: NDArray[np.float64]
    t_linear: float
    basis: LerBasis | None = None
    hardware: Hardware | None = None

    def run(self) -> HeavyResult:
        """Return the job's certified precoders (in a worker process: :func:`run_job`)."""
        return run_job(self)


@dataclass(frozen=True, eq=False)
class HeavyResult:
    """The certified precoders of a job, in user order, and their compute time (ms)."""

    precoders: list[Precoder]
    compute_ms: float


# --- in the worker process ----------------------------------------------------------------

_worker_store: BasisStore | None = None
_worker_bases: OrderedDict[tuple[str, str, str], LerBasis] = OrderedDict()


def _worker_basis(job: HeavyJob) -> LerBasis:
    """Return the job's basis version: this process' small cache, the job's copy or the store.

    Raises StoreError if it has to be read and the store cannot give it.
    """
    global _worker_store
    hardware = "" if job.hardware is None else job.hardware.fingerprint_token()
    key = (job.ler_id, job.version, hardware)
    basis = _worker_bases.get(key)
    if basis is not None:
        _worker_bases.move_to_end(key)
        return basis
    if job.basis is not None:
        basis = job.basis
    else:
        if _worker_store is None or _worker_store.url != job.store_url:
            from precoder.store import open_store

            _worker_store = open_store(job.store_url)
        basis = _worker_store.get(job.ler_id, job.version).basis
    if basis.fingerprint != job.fingerprint:
        raise ValueError(
            f"basis {job.ler_id}/{job.version} has fingerprint {basis.fingerprint[:12]}, "
            f"expected {job.fingerprint[:12]}"
        )
    # Kept with its hardware attached: the quantiser's per-basis tables are built once.
    basis = with_hardware(basis, job.hardware)
    _worker_bases[key] = basis
    while len(_worker_bases) > _BASES_KEPT:
        _worker_bases.popitem(last=False)
    return basis


def run_job(job: HeavyJob) -> HeavyResult:
    """Return the certified precoders of ``job`` (runs in a worker process)."""
    basis = _worker_basis(job)
    start = time.perf_counter()
    a_users = basis.steering_matrix(job.users_wl)
    precoders = solve_many(job.method, basis, a_users, job.t_linear)
    return HeavyResult(precoders, (time.perf_counter() - start) * 1e3)


# --- in the server process ----------------------------------------------------------------


class HeavyPool:
    """Run heavy jobs in worker processes, with a deadline and bounded concurrency and queue."""

    def __init__(
        self, concurrency: int, timeout_s: float, queue_limit: int, blas_threads: int = 1
    ) -> None:
        self.timeout_s = timeout_s
        self.queue_limit = queue_limit
        self._all = [ProcessSlot(blas_threads, HEAVY_NICENESS) for _ in range(concurrency)]
        self._free = list(self._all)
        self._slots: asyncio.Semaphore | None = None
        self._waiting = 0
        self._inflight = 0

    def _semaphore(self) -> asyncio.Semaphore:
        # Created lazily, inside the running event loop.
        if self._slots is None:
            self._slots = asyncio.Semaphore(len(self._all))
        return self._slots

    @property
    def saturated(self) -> bool:
        """True while every heavy-solver process is taken."""
        return self._semaphore().locked()

    def _release(self, slot: ProcessSlot) -> None:
        self._free.append(slot)
        self._semaphore().release()

    def _kill_and_release(self, slot: ProcessSlot) -> None:
        slot.kill()
        self._release(slot)

    async def run(self, job: HeavyJob, basis: LerBasis | None = None) -> HeavyResult:
        """Return the result of ``job``, or raise SolverBusy, SolverTimeout or SolverFailed.

        ``basis`` is the server's loaded copy of the job's version, sent to the
        worker process only if that process cannot read the version from the store.
        """
        slots = self._semaphore()
        if self.saturated and self._waiting >= self.queue_limit:
            raise SolverBusy(
                f"{self._waiting} heavy solves are already waiting for the "
                f"{len(self._all)} heavy-solver process(es) (PRECODER_HEAVY_QUEUE); retry later",
                headers={"Retry-After": str(max(1, round(self.timeout_s / 4)))},
            )
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        self._inflight += 1
        metrics.HEAVY_INFLIGHT.set(self._inflight)
        try:
            self._waiting += 1
            try:
                async with asyncio.timeout_at(deadline):
                    await slots.acquire()
            except TimeoutError:
                raise self._timeout(job, "waiting for a free heavy-solver process") from None
            finally:
                self._waiting -= 1
            return await self._run_in(self._free.pop(), job, deadline, basis)
        finally:
            self._inflight -= 1
            metrics.HEAVY_INFLIGHT.set(self._inflight)

    async def _run_in(
        self, slot: ProcessSlot, job: HeavyJob, deadline: float, basis: LerBasis | None
    ) -> HeavyResult:
        """Run ``job`` in ``slot``'s process; the slot is released whatever happens."""
        try:
            async with asyncio.timeout_at(deadline):
                try:
                    result = await asyncio.to_thread(slot.run, job)
                except StoreError:
                    if basis is None:
                        raise
                    # The store cannot give the version the server serves: send ours.
                    job = dataclasses.replace(job, basis=basis)
                    result = await asyncio.to_thread(slot.run, job)
        except ProcessDied as exc:
            await asyncio.to_thread(self._kill_and_release, slot)
            raise SolverFailed(
                f"the {job.method} solver process died while solving for LER {job.ler_id!r} "
                f"({exc}); a new process takes the next request, retry"
            ) from None
        except TimeoutError:
            # The process would go on burning a core for nobody: kill it (a new one
            # replaces it on next use; the waiting thread returns at once).
            await asyncio.to_thread(self._kill_and_release, slot)
            raise self._timeout(job, "solving") from None
        except asyncio.CancelledError:
            # The request went away (server shutdown): free the process for the next one.
            asyncio.get_running_loop().run_in_executor(None, self._kill_and_release, slot)
            raise
        except Exception as exc:
            self._release(slot)
            raise SolverFailed(
                f"the {job.method} solver process failed for LER {job.ler_id!r}: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        self._release(slot)
        return result

    def _timeout(self, job: HeavyJob, stage: str) -> SolverTimeout:
        return SolverTimeout(
            f"the {job.method} solve for LER {job.ler_id!r} did not finish within "
            f"{self.timeout_s:g} s ({stage}; PRECODER_HEAVY_TIMEOUT_S); use POST /precoder "
            f"(DoSP) for real-time answers"
        )

    def close(self) -> None:
        """Terminate every worker process."""
        for slot in self._all:
            slot.kill()
