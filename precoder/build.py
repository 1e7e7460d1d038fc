"""The build, as a library: decide which LERs need a basis, build them, write them to the store.

Used by ``python -m precompute`` (locally and in its build workers) and by the
service's runtime LERs alike.

One LER's work is :func:`build_one`: skip it if the store's current version
has the same fingerprint (and its record reads back intact) unless forced;
otherwise take the LER's write lock, build the basis
(:func:`nearfield.decompose.build_basis`), write it as a new version and report
an :class:`Outcome`. :func:`run` does that for every LER, in this process or
in ``jobs`` worker processes, and never raises for one LER's failure: each
outcome says what happened.
"""

from __future__ import annotations

import dataclasses
import enum
import os
import platform
import queue
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nearfield.basis import LerBasis, with_hardware
from nearfield.decompose import BuildMethod, build_basis
from nearfield.parallel import default_threads
from nearfield.radio import Radio
from nearfield.solvers.hardware.calibration import floor_report
from precoder.config import LerSite
from precoder.store import (
    BasisNotFound,
    BasisStore,
    CorruptRecord,
    StoredBasis,
    StoreError,
    StoreLocked,
    open_store,
)

STAGES = ("steering", "decompose", "residual", "write")
"""Stages of one LER's build, in order (the first three are build_basis')."""

ProgressSink = Callable[[str, str], None]
"""Called with ``(ler_id, stage)`` as each stage of an LER starts."""


class Status(enum.Enum):
    """What happened to one LER."""

    BUILT = "built"
    UNCHANGED = "unchanged"
    LOCKED = "locked"
    STORE_ERROR = "store error"
    FAILED = "failed"


@dataclass(frozen=True)
class BuildTask:
    """Everything a (possibly separate) process needs to build one LER's basis.

    Attributes
    ----------
    ler_id, access_point_id : str
        Identifiers from the config.
    radio : Radio
        The access point's model: element positions (N, 3) in wavelengths,
        pattern, propagation, band.
    points_wl : ndarray, shape (Q, 3)
        LER sample points, in wavelengths.
    fingerprint : str
        The basis fingerprint the config gives (compared with the stored one).
    metadata : dict
        Written with the basis (unit, sampling step, threshold, ...).
    warnings : tuple of str
        What is suspicious in the LER's configuration (printed by the precompute).
    """

    ler_id: str
    access_point_id: str
    radio: Radio
    points_wl: np.ndarray
    fingerprint: str
    metadata: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def n_elements(self) -> int:
        """Number of antennas N."""
        return self.radio.n_elements

    @property
    def n_samples(self) -> int:
        """Number of sample points Q."""
        return int(self.points_wl.shape[0])

    @property
    def threshold_db(self) -> float:
        """The LER's limit, dB in its power unit (from the metadata; 0 if absent)."""
        return float(self.metadata.get("threshold_db", 0.0))

    @classmethod
    def from_site(cls, site: LerSite) -> BuildTask:
        """Return the task of a resolved LER."""
        return cls(
            ler_id=site.ler_id,
            access_point_id=site.access_point_id,
            radio=site.radio,
            points_wl=np.asarray(site.points_wl),
            fingerprint=site.fingerprint,
            metadata={
                "access_point": site.access_point_id,
                "unit": site.unit,
                "wavelengths_per_unit": site.wavelengths_per_unit,
                "sampling_step_wl": site.sampling_step_wl,
                "threshold_db": site.threshold_db,
                "radio": site.describe_radio(),
            },
            warnings=site.warnings,
        )


@dataclass(frozen=True)
class Outcome:
    """What :func:`build_one` did for one LER.

    Attributes
    ----------
    ler_id : str
        The LER.
    status : Status
        Built, unchanged (skipped), locked by another writer, store error, or failed.
    n_elements, n_samples : int
        N and Q.
    rank : int or None
        r of the stored basis (None if there is none).
    version : str or None
        The version now current (None if there is none).
    seconds : float
        Wall time spent on this LER, in seconds.
    stage_seconds : dict
        Seconds per stage of :data:`STAGES` (built only).
    message : str
        Why, for every status but built.
    calibration_floor_db : float or None
        With a hardware calibration model: the lowest bound of the realised LER
        power any full-power weights reach (docs/hardware.md), in the LER's unit.
    warnings : tuple of str
        What the build found (a calibration floor above the LER's limit).
    """

    ler_id: str
    status: Status
    n_elements: int
    n_samples: int
    rank: int | None = None
    version: str | None = None
    seconds: float = 0.0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    message: str = ""
    calibration_floor_db: float | None = None
    power_unit: str = "dB"
    warnings: tuple[str, ...] = ()


def _stored_and_intact(store: BasisStore, task: BuildTask) -> StoredBasis | None:
    """Return the current version if it matches ``task`` and reads back intact, else None."""
    try:
        info = store.current(task.ler_id)
        if info is None or info.fingerprint != task.fingerprint:
            return None
        return store.get(task.ler_id, info.version)  # checks every byte: rebuild if damaged
    except (CorruptRecord, BasisNotFound):
        return None


def _calibration(task: BuildTask, basis: LerBasis) -> dict[str, Any]:
    """Return the :class:`Outcome` fields of ``basis``'s calibration floor (none without one)."""
    hardware = task.radio.hardware
    if hardware is None or not hardware.calibrated:
        return {}
    floor_db, warning = floor_report(with_hardware(basis, hardware), task.threshold_db)
    return {
        "calibration_floor_db": floor_db,
        "power_unit": task.radio.propagation.db_unit,
        "warnings": (warning,) if warning else (),
    }


def unchanged(store: BasisStore, task: BuildTask) -> Outcome | None:
    """Return the ``unchanged`` outcome if the store's current version fits ``task``, else None.

    Fits: the same fingerprint, and the record reads back intact (a damaged
    one is rebuilt). This is :func:`build_one`'s own skip test, for a caller
    that decides before handing the build elsewhere.
    """
    start = time.perf_counter()
    kept = _stored_and_intact(store, task)
    if kept is None:
        return None
    return Outcome(
        task.ler_id,
        Status.UNCHANGED,
        task.n_elements,
        task.n_samples,
        rank=kept.info.rank,
        version=kept.info.version,
        seconds=time.perf_counter() - start,
        message="fingerprint matches",
        **_calibration(task, kept.basis),
    )


def build_one(
    store: BasisStore,
    task: BuildTask,
    *,
    force: bool = False,
    method: BuildMethod = "randomized",
    progress: ProgressSink | None = None,
) -> Outcome:
    """Return the outcome of bringing ``task``'s LER up to date in ``store``.

    Never raises for the LER's own problems (lock held elsewhere, store
    error, failed build): they are the outcome's status and message.
    """
    notify = progress or (lambda _ler, _stage: None)
    start = time.perf_counter()
    sizes = {"n_elements": task.n_elements, "n_samples": task.n_samples}

    def finish(status: Status, message: str = "", **extra: Any) -> Outcome:
        return Outcome(
            task.ler_id,
            status,
            seconds=time.perf_counter() - start,
            message=message,
            **sizes,
            **extra,
        )

    def kept_as_it_is(message: str, kept: StoredBasis) -> Outcome:
        # The record was read whole to check it: its floor costs no second read.
        return finish(
            Status.UNCHANGED,
            message,
            rank=kept.info.rank,
            version=kept.info.version,
            **_calibration(task, kept.basis),
        )

    try:
        if not force and (kept := _stored_and_intact(store, task)) is not None:
            return kept_as_it_is("fingerprint matches", kept)
        with store.write_lock(task.ler_id):
            # Another run may have written it while we waited for the lock.
            if not force and (kept := _stored_and_intact(store, task)) is not None:
                return kept_as_it_is("written meanwhile", kept)
            stamps: list[tuple[str, float]] = []

            def stage(name: str) -> None:
                stamps.append((name, time.perf_counter()))
                notify(task.ler_id, name)

            try:
                basis = build_basis(task.radio, task.points_wl, method=method, progress=stage)
            except MemoryError:
                return finish(
                    Status.FAILED,
                    f"not enough memory to build the basis of N={sizes['n_elements']} x "
                    f"Q={sizes['n_samples']} (a larger sampling_step needs less)",
                )
            except Exception as exc:  # any failure of the maths is this LER's outcome
                return finish(Status.FAILED, f"the basis build failed: {_describe(exc)}")
            build_seconds = time.perf_counter() - stamps[0][1]
            stage("write")
            host, pid = socket.gethostname(), os.getpid()
            metadata = {
                **task.metadata,
                "build_seconds": round(build_seconds, 4),
                "stage_seconds": dict(_durations(stamps[:-1], stamps[-1][1])),
                # Who built it (GET /ler/{id}/basis shows it); the flat keys stay for old readers.
                "build": {"host": host, "pid": pid, "seconds": round(build_seconds, 4)},
                "host": host,
                "pid": pid,
                "numpy": np.__version__,
                "python": platform.python_version(),
            }
            info = store.put(task.ler_id, basis, metadata)
            stamps.append(("end", time.perf_counter()))
            return finish(
                Status.BUILT,
                rank=info.rank,
                version=info.version,
                stage_seconds=dict(_durations(stamps[:-1], stamps[-1][1])),
                **_calibration(task, basis),
            )
    except StoreLocked as exc:
        return finish(Status.LOCKED, str(exc))
    except StoreError as exc:
        return finish(Status.STORE_ERROR, str(exc))


def build_when_free(
    store: BasisStore,
    task: BuildTask,
    *,
    lock_wait_s: float,
    force: bool = False,
    method: BuildMethod = "randomized",
    progress: ProgressSink | None = None,
    on_wait: Callable[[], None] | None = None,
    wanted: Callable[[], bool] = lambda: True,
    poll_s: float = 1.0,
) -> Outcome | None:
    """Return :func:`build_one`'s outcome, waiting up to ``lock_wait_s`` s for a held lock.

    While another writer (a local run, another worker, a repeated delivery)
    holds the LER's write lock, ``on_wait`` is called and the build is tried
    again every ``poll_s`` seconds; then ``build_one`` sees what that writer
    wrote (``written meanwhile``) or builds. Returns None, without building,
    as soon as ``wanted()`` turns False (a runtime LER redefined or deleted
    meanwhile). After ``lock_wait_s`` the ``locked`` outcome is returned.
    """
    deadline = time.monotonic() + lock_wait_s
    while True:
        if not wanted():
            return None
        outcome = build_one(store, task, force=force, method=method, progress=progress)
        if outcome.status is not Status.LOCKED or time.monotonic() > deadline:
            return outcome
        if on_wait is not None:
            on_wait()
        time.sleep(poll_s)


def defined_as(store: BasisStore, ler_id: str, fingerprint: str) -> bool:
    """Return whether runtime LER ``ler_id`` is defined in ``store`` with ``fingerprint``."""
    record = store.definitions().get(ler_id)
    return record is not None and record.fingerprint == fingerprint


def discard_if_deleted(store: BasisStore, ler_id: str) -> bool:
    """Return whether runtime LER ``ler_id`` was deleted meanwhile; if so, remove what it left.

    Called by a runtime build once it has written: a ``DELETE /lers/{id}``
    that came while it built must not leave versions behind it. Only a
    deleted definition is acted on: a redefined one (another fingerprint)
    keeps what was written until its own build replaces it, since removing
    the LER would remove the new definition too.
    """
    if ler_id in store.definitions():
        return False
    store.delete_ler(ler_id)
    return True


def _describe(exc: BaseException) -> str:
    """Return an exception as a message: its own for ValueError, else prefixed by its type."""
    if isinstance(exc, ValueError) and str(exc):
        return str(exc)
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _durations(stamps: Sequence[tuple[str, float]], end: float) -> list[tuple[str, float]]:
    """Return ``(stage, seconds)`` from stage start times and the end time."""
    ends = [t for _, t in stamps[1:]] + [end]
    return [(name, round(stop - t, 4)) for (name, t), stop in zip(stamps, ends, strict=True)]


# -- parallel runs ------------------------------------------------------------------------------

_worker_state: dict[str, Any] = {}


def _init_worker(events: Any, store_url: str | None, blas_threads: int) -> None:
    """Set up a worker process: its store, its progress channel, its BLAS threads."""
    from threadpoolctl import threadpool_limits

    _worker_state["limits"] = threadpool_limits(blas_threads)  # kept for the process' life
    _worker_state["events"] = events
    _worker_state["store"] = open_store(store_url)


def _build_in_worker(task: BuildTask, force: bool, method: BuildMethod) -> Outcome:
    events = _worker_state["events"]
    return build_one(
        _worker_state["store"],
        task,
        force=force,
        method=method,
        progress=lambda ler, stage: events.put((ler, stage)),
    )


def run(
    store: BasisStore,
    store_url: str | None,
    tasks: Sequence[BuildTask],
    *,
    force: bool = False,
    jobs: int = 1,
    method: BuildMethod = "randomized",
    progress: ProgressSink | None = None,
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Return the outcome of every task, in order; ``jobs`` > 1 builds in worker processes.

    Parameters
    ----------
    store : BasisStore
        Used when ``jobs`` is 1.
    store_url : str or None
        The same store's URL, which each worker process opens for itself.
    jobs : int
        Processes building at once (capped at the number of tasks); each gets
        ``cpu_count // jobs`` BLAS threads (at least 1).
    on_outcome : callable, optional
        Called with each outcome as soon as it is known.
    """
    report = on_outcome or (lambda _outcome: None)
    jobs = max(1, min(jobs, len(tasks)))
    if jobs == 1:
        outcomes = []
        for task in tasks:
            outcomes.append(build_one(store, task, force=force, method=method, progress=progress))
            report(outcomes[-1])
        return outcomes

    import multiprocessing

    # spawn, not fork: forking a process whose BLAS has started threads can deadlock.
    context = multiprocessing.get_context("spawn")
    events = context.Queue()
    blas_threads = max(1, default_threads() // jobs)
    done = threading.Event()

    def relay() -> None:
        while not done.is_set():
            try:
                ler_id, stage = events.get(timeout=0.1)
            except queue.Empty:
                continue
            if progress is not None:
                progress(ler_id, stage)

    relay_thread = threading.Thread(target=relay, daemon=True)
    relay_thread.start()
    try:
        with ProcessPoolExecutor(
            max_workers=jobs,
            mp_context=context,
            initializer=_init_worker,
            initargs=(events, store_url, blas_threads),
        ) as pool:
            futures = [pool.submit(_build_in_worker, task, force, method) for task in tasks]
            outcomes = []
            for task, future in zip(tasks, futures, strict=True):
                try:
                    outcome = future.result()
                except Exception as exc:  # a worker died (killed, out of memory): say so
                    outcome = Outcome(
                        task.ler_id,
                        Status.FAILED,
                        task.n_elements,
                        task.n_samples,
                        message=f"the worker process building it failed: {_describe(exc)}",
                    )
                report(outcome)
                outcomes.append(outcome)
    finally:
        done.set()
        relay_thread.join()
        events.close()
    return outcomes


def outcome_to_json(outcome: Outcome) -> dict[str, Any]:
    """Return an outcome as JSON-ready data (its status by value)."""
    return {**dataclasses.asdict(outcome), "status": outcome.status.value}


def outcome_from_json(data: Mapping[str, Any]) -> Outcome:
    """Return the outcome :func:`outcome_to_json` gave (keys this version lacks are ignored)."""
    known = {f.name for f in dataclasses.fields(Outcome)}
    values = {k: v for k, v in data.items() if k in known}
    values["status"] = Status(values["status"])
    values["warnings"] = tuple(values.get("warnings", ()))
    return Outcome(**values)


def stage_fraction(stage: str) -> float:
    """Return how much of a build is done when ``stage`` (one of STAGES) starts, from 0 to 1."""
    return STAGES.index(stage) / len(STAGES) if stage in STAGES else 0.0
