"""LERs managed at runtime (``PUT/GET/DELETE /lers/{ler_id}``): definitions, status, builds.

A runtime LER lives in the store (:meth:`~precoder.store.base.BasisStore.put_definition`),
so every replica and every restart of the service serves it. Each worker resolves
the stored definitions against its configured access points with
:func:`precoder.config.resolve_runtime_ler` (the build workers' function too) at
every cache poll, once per definition, in its sampler's process
(:mod:`service.sampler`: the sampling never runs in the server process);
:class:`service.cache.BasisCache` serves a runtime LER once the store's current
version has its definition's fingerprint.

Builds. The worker that gets the PUT writes the build status first (``building``,
so the other workers do not start one), then the definition, then starts the
build:

- with a Redis store that has live build workers
  (``JobQueue.for_store(store).live_workers()``), as a job of their queue
  (:class:`precoder.jobs.BuildRequest` with the definition); a thread of this
  worker copies the job's progress and end into the build status;
- otherwise in a process of its own (multiprocessing ``spawn``) at a lower CPU
  priority (``os.nice(BUILD_NICENESS)``) with one BLAS thread, as the heavy-solver
  pool's are, so that the real-time path keeps its cores; it runs
  :func:`precoder.build.build_when_free` and writes its progress to the build
  status itself, rewriting it every :data:`HEARTBEAT_S` seconds. These builds
  queue in the worker (FIFO, status ``queued: position i of n``) and start one at
  a time; each process takes one of the host's build slots
  (:class:`service.slots.HostSlots`) before it builds, so a host runs at most
  that many builds at once.

Either way the build goes through the store's write lock (``build_one``): two
workers that both start a build of the same definition build it once (the second
waits for the lock, then finds it ``written meanwhile``). A build whose
definition changed or was deleted while it waited is abandoned; one that ends
after its LER was deleted removes what it wrote (on the build workers too,
:func:`precoder.build.discard_if_deleted`). The builds' status writes are
conditional on their definition, atomically with a DELETE
(``put_build_status(..., if_defined_as=fingerprint)``): none is left behind it.

A local build process that dies without a result (SIGKILL, the OOM killer) is
started again by the worker that follows it (status still ``building``, the
owner's ``attempt`` one more), up to :data:`MAX_BUILD_ATTEMPTS` processes per
definition, then marked ``failed``.

At startup and at every poll each worker looks for definitions whose basis is
not current and whose build status is not a live build (no status, a
``building`` status whose local process is gone, whose host has not rewritten it
for :data:`STALE_AFTER_S`, or whose job has ended): it starts their build. A
``failed`` build is retried at startup only (not at every poll: it would fail
again), or by a new PUT.

Status (``GET /lers/{ler_id}``): ``ready`` when the store's current version has
the definition's fingerprint; else the build status of that fingerprint
(``building`` with ``progress``, or ``failed`` with the ``reason``). For an LER of
the configuration file: ``ready`` while this worker serves its basis, else
``failed`` with why (``python -m precompute`` builds those).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import multiprocessing
import os
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import Any, Literal

from precoder.config import (
    ConfigError,
    LerSite,
    PrecoderConfig,
    check_runtime_ler,
    resolve_runtime_ler,
)
from precoder.jobs import BuildRequest, JobQueue, JobReport, NotAQueueStore
from precoder.store import BasisStore, BuildStatus, RuntimeDefinition, StoreError, open_store
from precoder.store.common import check_ler_id, process_alive
from service import metrics
from service.errors import (
    InvalidRequest,
    LerFromConfig,
    QuotaExceeded,
    ServerOverloaded,
    UnknownLer,
)
from service.sampler import Sampler
from service.slots import HostSlots

BUILD_NICENESS = 10
"""How much lower than the server's a local build process' CPU priority is (``os.nice``)."""
HEARTBEAT_S = 5.0
"""How often a local build process rewrites its build status, seconds."""
STALE_AFTER_S = 30.0
"""A ``building`` status of another host not rewritten for this long is a dead build's."""
LOCK_WAIT_S = 600.0
"""How long a build waits for the LER's write lock held by another writer, seconds."""
MAX_BUILD_ATTEMPTS = 3
"""How many local build processes one definition gets when each dies without a result."""
SLOT_POLL_S = 0.2
"""How often a build process waiting for a build slot tries again, seconds."""

Source = Literal["config", "runtime"]

log = logging.getLogger("service.runtime")


@dataclasses.dataclass(frozen=True)
class LerView:
    """What ``GET /lers/{ler_id}`` says of one LER (see :class:`service.schemas.LerDetail`)."""

    ler_id: str
    source: Source
    definition: Mapping[str, Any]
    fingerprint: str
    status: Literal["building", "ready", "failed"]
    progress: float
    reason: str
    basis_version: str | None
    updated_at: str | None


def canonical(site: LerSite) -> dict[str, Any]:
    """Return an LER's definition as stored and shown: the validated model, unset keys omitted."""
    return site.spec.model_dump(mode="json", exclude_none=True)


def _age_s(stamp: str) -> float:
    try:
        then = datetime.fromisoformat(stamp.replace("Z", "+00:00"))
    except ValueError:
        return float("inf")
    return (datetime.now(UTC) - then).total_seconds()


# -- the build process ------------------------------------------------------------------------


def _build_process(
    config_path: str,
    store_url: str,
    ler_id: str,
    fingerprint: str,
    blas_threads: int,
    attempt: int,
    slots: HostSlots,
    taken: Any,
) -> None:
    """Build runtime LER ``ler_id`` for ``fingerprint`` (a spawned process' entry point).

    ``attempt`` counts the build processes of this definition whose
    predecessors died without a result; it is kept in the status' owner.
    The process first takes one of the host's build ``slots`` (waiting, its
    status saying so, while its definition stays this one), sets the event
    ``taken`` and holds the slot until it exits.

    Exit status: 0 built (or already current), 1 failed, 2 abandoned
    (redefined or deleted meanwhile).
    """
    from threadpoolctl import threadpool_limits

    from precoder.build import (
        BuildTask,
        Status,
        build_when_free,
        defined_as,
        discard_if_deleted,
        stage_fraction,
    )

    os.nice(BUILD_NICENESS)
    threadpool_limits(blas_threads)
    store = open_store(store_url)
    owner = {"host": socket.gethostname(), "pid": os.getpid(), "attempt": attempt}
    record = store.definitions().get(ler_id)
    if record is None or record.fingerprint != fingerprint:
        os._exit(2)
    from precoder.config import load_config

    access_points = load_config(config_path).access_points
    try:
        site = resolve_runtime_ler(access_points, ler_id, dict(record.definition))
    except ConfigError as exc:
        failed = BuildStatus(ler_id, "failed", fingerprint, 1.0, str(exc), owner)
        store.put_build_status(failed, if_defined_as=fingerprint)
        os._exit(1)
    last = BuildStatus(ler_id, "building", fingerprint, 0.0, slots.waiting_reason, owner)
    lock = threading.Lock()

    def wanted() -> bool:
        return defined_as(store, ler_id, fingerprint)

    def write(status: BuildStatus) -> None:
        nonlocal last
        with lock:
            last = status
            # Only while the definition is this one, atomically: checked apart from the
            # write, a DELETE landing between the two left this status behind it.
            store.put_build_status(status, if_defined_as=fingerprint)

    stop = threading.Event()

    def heartbeat() -> None:
        while not stop.wait(HEARTBEAT_S):
            try:
                write(last)
            except StoreError as exc:
                log.warning("build of %s: heartbeat failed: %s", ler_id, exc)

    write(last)
    threading.Thread(target=heartbeat, daemon=True).start()
    checked = time.monotonic()
    while slots.try_acquire() is None:  # the descriptor stays open: held until exit
        time.sleep(SLOT_POLL_S)
        if time.monotonic() - checked > 1.0:
            checked = time.monotonic()
            if not wanted():
                os._exit(2)
    taken.set()
    write(dataclasses.replace(last, reason="starting"))
    outcome = build_when_free(
        store,
        BuildTask.from_site(site),
        lock_wait_s=LOCK_WAIT_S,
        progress=lambda _ler, stage: write(
            dataclasses.replace(last, progress=stage_fraction(stage), reason=stage)
        ),
        on_wait=lambda: write(dataclasses.replace(last, reason="waiting for the write lock")),
        wanted=wanted,
    )
    stop.set()
    if outcome is None:
        os._exit(2)
    if outcome.status in (Status.BUILT, Status.UNCHANGED):
        if outcome.status is Status.BUILT and discard_if_deleted(store, ler_id):
            os._exit(2)  # deleted while it built: what it wrote is removed
        write(BuildStatus(ler_id, "ready", fingerprint, 1.0, outcome.status.value, owner))
        os._exit(0)
    write(BuildStatus(ler_id, "failed", fingerprint, 1.0, outcome.message, owner))
    os._exit(1)


# -- the manager ------------------------------------------------------------------------------


class RuntimeLers:
    """The runtime LERs as one service worker sees them: resolution, status, builds.

    Parameters
    ----------
    config : PrecoderConfig
        The service's configuration: its access points resolve runtime LERs,
        its LERs cannot be replaced or deleted.
    config_sites : mapping
        The configuration's LERs, resolved.
    config_path : str
        The configuration file, for build processes.
    store : BasisStore
        The service's store.
    store_url : str
        Its URL, for build processes.
    max_lers, max_columns : int
        The quotas of runtime LERs per store: how many, and how many constraint
        columns (samples times frequencies) all together (:meth:`put` refuses a
        definition past either with 409 ``quota_exceeded``).
    slots : HostSlots
        The host's build slots: local builds queue in this worker (FIFO, a
        redefinition replacing its LER's place) and start one at a time, each
        process waiting for a slot before it builds.
    sampler : Sampler
        Where definitions are resolved (sampled): outside this process.
    """

    def __init__(
        self,
        config: PrecoderConfig,
        config_sites: Mapping[str, LerSite],
        config_path: str,
        store: BasisStore,
        store_url: str,
        slots: HostSlots,
        sampler: Sampler,
        max_lers: int = 64,
        max_columns: int = 2_000_000,
    ) -> None:
        self.slots = slots
        self.sampler = sampler
        self._queue: OrderedDict[str, tuple[LerSite, int]] = OrderedDict()
        self._queue_changed = threading.Condition()
        self._dispatcher: threading.Thread | None = None
        self._slot_wait: tuple[multiprocessing.process.BaseProcess, Any] | None = None
        self._starting: set[str] = set()  # popped from the queue, process not registered yet
        self.max_lers = max_lers
        self.max_columns = max_columns
        self.config_path = config_path
        self.access_points = config.access_points
        self.config_sites = dict(config_sites)
        self.store = store
        self.store_url = store_url
        self._resolved: dict[str, tuple[Mapping[str, Any], LerSite]] = {}
        self._problems: dict[str, str] = {}  # ler_id -> why its stored definition does not resolve
        self._processes: dict[str, multiprocessing.process.BaseProcess] = {}
        self._lock = threading.Lock()
        self._started = False
        self._host = socket.gethostname()

    # -- resolution ------------------------------------------------------------------------

    def check(self, ler_id: str, body: Any) -> LerSite:
        """Return a PUT body resolved, or raise 422 (naming each bad key) / 409 (a config LER)."""
        try:
            check_ler_id(ler_id)
        except ValueError as exc:
            raise InvalidRequest(str(exc)) from None
        if ler_id in self.config_sites:
            raise LerFromConfig(
                f"LER {ler_id!r} is defined by the configuration file: it cannot be replaced or "
                f"deleted at runtime (edit the file and run python -m precompute)"
            )
        try:
            # Refused here, from the geometry alone, before anything is sampled; the
            # sampling itself runs in the sampler's process (service/sampler.py).
            check_runtime_ler(self.access_points, ler_id, body)
            return self.sampler.resolve(self.access_points, ler_id, body)
        except ConfigError as exc:
            lines = str(exc).splitlines()
            raise InvalidRequest(
                "; ".join(line.strip().removeprefix("- ") for line in lines[1:]) or lines[0]
            ) from None

    def _site(self, record: RuntimeDefinition) -> LerSite | None:
        """Return a stored definition resolved here (cached), or None (the problem noted)."""
        cached = self._resolved.get(record.ler_id)
        if cached is not None and cached[0] == record.definition:
            return cached[1]
        try:
            site = self.sampler.resolve(self.access_points, record.ler_id, dict(record.definition))
        except ConfigError as exc:
            if self._problems.get(record.ler_id) != str(exc):
                log.error("runtime LER %s cannot be served here: %s", record.ler_id, exc)
            self._problems[record.ler_id] = str(exc)
            return None
        self._problems.pop(record.ler_id, None)
        self._resolved[record.ler_id] = (record.definition, site)
        return site

    def poll(self) -> dict[str, LerSite]:
        """Return every runtime LER resolved here; start the builds that are needed.

        Called by the cache at each poll (the first one: at startup, when a
        failed build is retried too). StoreUnavailable propagates.
        """
        records = self.store.definitions()
        sites: dict[str, LerSite] = {}
        kept: dict[str, LerSite] = {}  # not resolved this poll: served as they were
        for ler_id, record in records.items():
            if ler_id in self.config_sites:
                continue  # the configuration file's LER wins
            try:
                site = self._site(record)
            except ServerOverloaded as exc:  # not the definition's fault: tried next poll
                log.warning("runtime LER %s not resolved this poll: %s", ler_id, exc)
                previous = self._resolved.get(ler_id)
                if previous is not None:
                    kept[ler_id] = previous[1]
                continue
            if site is not None:
                sites[ler_id] = site
        for gone in set(self._resolved) - set(records):
            self._resolved.pop(gone, None)
            self._problems.pop(gone, None)
        retry_failed = not self._started
        self._started = True
        for ler_id, site in sites.items():
            try:
                self._ensure_build(site, retry_failed=retry_failed)
            except StoreError as exc:
                log.warning("runtime LER %s: could not check its build: %s", ler_id, exc)
        return sites | kept

    # -- status ------------------------------------------------------------------------------

    def _live(self, status: BuildStatus) -> bool:
        """Return whether a ``building`` status names a build still in progress."""
        owner = status.owner
        if "job" in owner:
            report = self._queue_report(str(owner["job"]))
            return report is not None and not report.finished
        if owner.get("host") == self._host:
            pid = owner.get("pid")
            if owner.get("queued") and pid == os.getpid():
                # Queued by this worker: live while its queue or a process of it has the LER
                # (two PUTs at once can leave the queue with the older definition, skipped).
                with self._queue_changed:
                    if status.ler_id in self._queue or status.ler_id in self._starting:
                        return True
                followed = self._processes.get(status.ler_id)
                return followed is not None and followed.is_alive()
            followed = self._processes.get(status.ler_id)
            if followed is not None and followed.pid == pid:
                return True  # this worker's own build: _follow_process sees its end
            return isinstance(pid, int) and process_alive(pid)
        return _age_s(status.updated_at) < STALE_AFTER_S

    def _queue_report(self, job_id: str) -> JobReport | None:
        try:
            return JobQueue.for_store(self.store).report(job_id)
        except NotAQueueStore:
            return None

    def _ensure_build(self, site: LerSite, retry_failed: bool) -> None:
        current = self.store.current(site.ler_id)
        if current is not None and current.fingerprint == site.fingerprint:
            return
        status = self.store.build_status(site.ler_id)
        if status is not None and status.fingerprint == site.fingerprint:
            if status.state == "building" and self._live(status):
                return
            if status.state == "failed" and not retry_failed:
                return
            if status.state == "building" and status.owner.get("queued"):
                attempt = status.owner.get("attempt", 1)  # queued by a worker now gone
                self.start_build(site, attempt=attempt if isinstance(attempt, int) else 1)
                return
            if status.state == "building" and "pid" in status.owner:
                self._rebuild_dead(site, status)  # a local build process that died
                return
        self.start_build(site)

    def build_failure(self, ler_id: str) -> str | None:
        """Return why the build of runtime LER ``ler_id``'s current definition failed, or None.

        None too when it is not a runtime LER, its build has not failed (yet), or the
        store cannot say (StoreError): the caller then answers as for a build under way.
        """
        if ler_id in self.config_sites or not self._valid(ler_id):
            return None
        if ler_id in self._problems:
            return self._problems[ler_id]
        try:
            record = self.store.definitions().get(ler_id)
            status = self.store.build_status(ler_id)
        except StoreError:
            return None
        if record is None or status is None or status.fingerprint != record.fingerprint:
            return None
        if status.state != "failed":
            return None
        return status.reason or "the build failed"

    def view(self, ler_id: str, served_version: str | None, served_message: str) -> LerView:
        """Return what GET /lers/{ler_id} says (404 if no such LER)."""
        config_site = self.config_sites.get(ler_id)
        if config_site is not None:
            ready = served_version is not None
            return LerView(
                ler_id,
                "config",
                canonical(config_site),
                config_site.fingerprint,
                "ready" if ready else "failed",
                1.0 if ready else 0.0,
                "" if ready else served_message,
                served_version,
                None,
            )
        record = self.store.definitions().get(ler_id) if self._valid(ler_id) else None
        if record is None:
            raise UnknownLer(
                f"unknown LER {ler_id[:64]!r}: neither configured nor defined at runtime"
            )
        view = LerView(
            ler_id,
            "runtime",
            dict(record.definition),
            record.fingerprint,
            "building",
            0.0,
            "waiting for a build to start",
            served_version,
            record.updated_at,
        )
        if ler_id in self._problems:
            return dataclasses.replace(
                view, status="failed", progress=1.0, reason=self._problems[ler_id]
            )
        current = self.store.current(ler_id)
        if current is not None and current.fingerprint == record.fingerprint:
            return dataclasses.replace(view, status="ready", progress=1.0, reason="")
        status = self.store.build_status(ler_id)
        if status is None or status.fingerprint != record.fingerprint:
            return view
        progress, reason = status.progress, status.reason
        if status.state == "building" and "job" in status.owner:
            report = self._queue_report(str(status.owner["job"]))
            if report is not None and not report.finished:
                progress = report.progress
                reason = report.stage or f"{report.state} on the build workers"
        return dataclasses.replace(
            view,
            status=status.state,
            progress=progress,
            reason=reason,
            updated_at=status.updated_at,
        )

    @staticmethod
    def _valid(ler_id: str) -> bool:
        try:
            check_ler_id(ler_id)
        except ValueError:
            return False
        return True

    # -- writes ------------------------------------------------------------------------------

    def put(self, site: LerSite) -> None:
        """Store ``site``'s definition (checked by :meth:`check`) and start its build if needed.

        The same definition again changes nothing: its build is not repeated
        (a failed one is retried).
        """
        definition = canonical(site)
        records = self.store.definitions()
        self._check_quota(site, records)
        # Resolved already (sampled once by the sampler): the next poll does not sample it again.
        self._resolved[site.ler_id] = (definition, site)
        record = records.get(site.ler_id)
        same = record is not None and record.definition == definition
        current = self.store.current(site.ler_id)
        if current is not None and current.fingerprint == site.fingerprint:
            if not same:
                self.store.put_definition(site.ler_id, definition, site.fingerprint)
            return
        status = self.store.build_status(site.ler_id)
        building = (
            status is not None
            and status.fingerprint == site.fingerprint
            and status.state == "building"
            and self._live(status)
        )
        if same and building:
            return
        if not building:  # written before the definition: no other worker starts a build too
            self.store.put_build_status(
                BuildStatus(site.ler_id, "building", site.fingerprint, 0.0, "starting",
                            {"host": self._host, "pid": os.getpid()})
            )  # fmt: skip
        if not same:
            self.store.put_definition(site.ler_id, definition, site.fingerprint)
        if not building:
            self.start_build(site)

    def _check_quota(self, site: LerSite, records: Mapping[str, RuntimeDefinition]) -> None:
        """Raise 409 ``quota_exceeded`` when ``site`` would take the runtime LERs past a quota.

        Counted against the store's definitions at this PUT (a redefinition counts its new
        columns instead of its old ones). Two PUTs of new LERs at the same instant on two
        workers can both pass: the count can exceed the quota by the workers less one.
        """
        others = {i: r for i, r in records.items() if i != site.ler_id}
        if site.ler_id not in records and len(others) + 1 > self.max_lers:
            raise QuotaExceeded(
                f"the store holds {len(others)} runtime LERs, its quota "
                f"(PRECODER_MAX_RUNTIME_LERS) is {self.max_lers}: delete one, or raise the quota"
            )
        columns = site.n_columns
        for record in others.values():
            other = self._site(record)
            columns += other.n_columns if other is not None else 0
        if columns > self.max_columns:
            raise QuotaExceeded(
                f"LER {site.ler_id!r} has {site.n_columns} constraint columns (samples times "
                f"frequencies); with the other runtime LERs' that makes {columns}, more than the "
                f"quota (PRECODER_MAX_RUNTIME_COLUMNS) {self.max_columns}: use a larger "
                f"sampling_step, delete an LER, or raise the quota"
            )

    def delete(self, ler_id: str) -> None:
        """Delete runtime LER ``ler_id`` (404 if unknown, 409 for a configuration LER)."""
        if ler_id in self.config_sites:
            raise LerFromConfig(
                f"LER {ler_id!r} is defined by the configuration file: it cannot be deleted at "
                f"runtime (remove it from the file)"
            )
        if not self._valid(ler_id) or ler_id not in self.store.definitions():
            raise UnknownLer(f"unknown runtime LER {ler_id[:64]!r}")
        self.store.delete_ler(ler_id)
        with self._queue_changed:
            self._queue.pop(ler_id, None)
        self._resolved.pop(ler_id, None)
        self._problems.pop(ler_id, None)

    # -- builds ------------------------------------------------------------------------------

    def start_build(self, site: LerSite, attempt: int = 1) -> None:
        """Start building ``site``: on the build workers if any are alive, else locally.

        ``attempt`` numbers the local build processes of this definition (see
        :meth:`_rebuild_dead`); the build workers count their own attempts.
        """
        queue = self._live_queue()
        if queue is not None:
            request = BuildRequest(site.ler_id, site.fingerprint, definition=canonical(site))
            job_id, joined = queue.submit(request)
            self.store.put_build_status(
                BuildStatus(site.ler_id, "building", site.fingerprint, 0.0, "queued",
                            {"job": job_id})
            )  # fmt: skip
            log.info("runtime LER %s: build job %s %s", site.ler_id, job_id[:8],
                     "joined" if joined else "queued")  # fmt: skip
            if not joined:
                threading.Thread(
                    target=self._follow_job, args=(queue, job_id, site), daemon=True
                ).start()
            return
        with self._queue_changed:
            self._queue[site.ler_id] = (site, attempt)  # a redefinition keeps its place
            if self._dispatcher is None:
                self._dispatcher = threading.Thread(
                    target=self._dispatch, name="runtime-builds", daemon=True
                )
                self._dispatcher.start()
            self._queue_changed.notify()
        self._write_positions()

    # -- the build queue ---------------------------------------------------------------------

    def _waiting_for_slot(self) -> bool:
        """Return whether this worker's last build process still waits for a slot."""
        if self._slot_wait is None:
            return False
        process, taken = self._slot_wait
        return process.is_alive() and not taken.is_set()

    def _dispatch(self) -> None:
        """Start the queued builds in turn: the next once the last one holds a slot."""
        written = time.monotonic()
        while True:
            with self._queue_changed:
                if not self._queue or self._waiting_for_slot():
                    self._queue_changed.wait(SLOT_POLL_S if self._queue else HEARTBEAT_S)
                item = None
                if self._queue and not self._waiting_for_slot():
                    item = self._queue.popitem(last=False)[1]
                    self._starting.add(item[0].ler_id)  # until _spawn registers its process
            try:
                if item is not None:
                    try:
                        site, attempt = item
                        record = self.store.definitions().get(site.ler_id)
                        if record is not None and record.fingerprint == site.fingerprint:
                            self._spawn(site, attempt)
                        # else: redefined or deleted meanwhile; a later definition queued
                        # by two PUTs at once in the other order is started by the next poll
                    finally:
                        with self._queue_changed:
                            self._starting.discard(item[0].ler_id)
                if item is not None or time.monotonic() - written > HEARTBEAT_S:
                    self._write_positions()
                    written = time.monotonic()
            except StoreError as exc:
                log.warning("runtime builds: the store failed: %s", exc)
            except Exception as exc:  # the dispatcher must outlive any one build's trouble
                log.exception("runtime builds: could not start a queued build")
                if item is not None:
                    with contextlib.suppress(StoreError):
                        self.store.put_build_status(
                            BuildStatus(item[0].ler_id, "failed", item[0].fingerprint, 1.0,
                                        f"could not start the build process: {exc}",
                                        {"host": self._host, "pid": os.getpid()}),
                            if_defined_as=item[0].fingerprint,
                        )  # fmt: skip

    def _write_positions(self) -> None:
        """Rewrite the status of every build queued here with its place (and keep them live)."""
        # Under the queue's lock: an entry the dispatcher pops gets no "queued" status after
        # its process' own (the store's writes are small: milliseconds).
        with self._queue_changed:
            queued = list(self._queue.values())
            for position, (site, attempt) in enumerate(queued, start=1):
                reason = (
                    f"queued: position {position} of {len(queued)} on {self._host} "
                    f"({self.slots.count} builds at once on this host)"
                )
                owner = {"host": self._host, "pid": os.getpid(), "queued": True,
                         "attempt": attempt}  # fmt: skip
                self.store.put_build_status(
                    BuildStatus(site.ler_id, "building", site.fingerprint, 0.0, reason, owner),
                    if_defined_as=site.fingerprint,
                )

    def _spawn(self, site: LerSite, attempt: int) -> None:
        """Start ``site``'s local build process now (it waits for a build slot first)."""
        # An older definition's build still running abandons itself at its next check (or
        # finishes first): this one waits for the write lock meanwhile.
        with self._lock:
            context = multiprocessing.get_context("spawn")
            taken = context.Event()
            process = context.Process(
                target=_build_process,
                args=(self.config_path, self.store_url, site.ler_id, site.fingerprint, 1, attempt,
                      self.slots, taken),
                name=f"build-{site.ler_id}",
                daemon=True,
            )  # fmt: skip
            process.start()
            self._processes[site.ler_id] = process
            self._slot_wait = (process, taken)
        self.store.put_build_status(
            BuildStatus(site.ler_id, "building", site.fingerprint, 0.0, self.slots.waiting_reason,
                        {"host": self._host, "pid": process.pid, "attempt": attempt})
        )  # fmt: skip
        log.info("runtime LER %s: building in process %d (attempt %d)", site.ler_id, process.pid,
                 attempt)  # fmt: skip
        threading.Thread(target=self._follow_process, args=(process, site), daemon=True).start()

    def _live_queue(self) -> JobQueue | None:
        try:
            queue = JobQueue.for_store(self.store)
        except NotAQueueStore:
            return None
        return queue if queue.live_workers() else None

    def _follow_process(self, process: multiprocessing.process.BaseProcess, site: LerSite) -> None:
        """Wait for a local build process; rebuild if it died, record a failure without a result.

        Died: ended by a signal (SIGKILL, the OOM killer) or a crash, without
        writing its end. Its store write was atomic, so no half-built version
        is current; the build is started again (:meth:`_rebuild_dead`).
        """
        process.join()
        outcome = {0: "built", 1: "failed", 2: "abandoned"}.get(process.exitcode, "died")
        try:
            status = self.store.build_status(site.ler_id)
            unfinished = (  # the status still names this process building: it wrote no end
                status is not None
                and status.state == "building"
                and status.fingerprint == site.fingerprint
                and status.owner.get("pid") == process.pid
                and status.owner.get("host") == self._host
            )
            if unfinished and outcome == "died":
                assert status is not None
                self._rebuild_dead(site, status)
            elif unfinished:
                assert status is not None
                outcome = "died" if outcome == "built" else outcome
                reason = (
                    f"the build process {process.pid} ended (exit status {process.exitcode}) "
                    f"without a result; see the service's log"
                )
                self.store.put_build_status(
                    dataclasses.replace(status, state="failed", progress=1.0, reason=reason),
                    if_defined_as=site.fingerprint,
                )
        except StoreError as exc:
            log.warning("runtime LER %s: could not check its build's end: %s", site.ler_id, exc)
        with self._lock:
            if self._processes.get(site.ler_id) is process:
                del self._processes[site.ler_id]
        metrics.RUNTIME_BUILDS.labels("local", outcome).inc()
        log.info("runtime LER %s: local build %s", site.ler_id, outcome)

    def _rebuild_dead(self, site: LerSite, status: BuildStatus) -> None:
        """Start ``site``'s build again after its local build process died without a result.

        After :data:`MAX_BUILD_ATTEMPTS` processes of this definition died (a
        build the OOM killer ends every time), mark it ``failed`` instead: a
        new PUT, or a restart, tries again.
        """
        attempt = status.owner.get("attempt", 1)
        attempt = attempt if isinstance(attempt, int) else 1
        if attempt >= MAX_BUILD_ATTEMPTS:
            reason = (
                f"the build process died without a result {attempt} times (the last one "
                f"{status.owner.get('pid')} on {status.owner.get('host')}: killed, or out of "
                f"memory?); see the service's log"
            )
            self.store.put_build_status(
                dataclasses.replace(status, state="failed", progress=1.0, reason=reason),
                if_defined_as=site.fingerprint,
            )
            return
        log.warning("runtime LER %s: build process %s died without a result; building again "
                    "(attempt %d)", site.ler_id, status.owner.get("pid"), attempt + 1)  # fmt: skip
        self.start_build(site, attempt=attempt + 1)

    def _follow_job(self, queue: JobQueue, job_id: str, site: LerSite) -> None:
        try:
            report = queue.wait([job_id])[job_id]
        except StoreError as exc:
            log.warning("runtime LER %s: lost track of job %s: %s", site.ler_id, job_id, exc)
            return
        record = self.store.definitions().get(site.ler_id)
        if record is None or record.fingerprint != site.fingerprint:
            metrics.RUNTIME_BUILDS.labels("workers", "abandoned").inc()
            return
        state = "ready" if report.state == "succeeded" else "failed"
        reason = "" if state == "ready" else report.message or "the build job failed"
        self.store.put_build_status(
            BuildStatus(site.ler_id, state, site.fingerprint, 1.0, reason, {"job": job_id}),
            if_defined_as=site.fingerprint,
        )
        metrics.RUNTIME_BUILDS.labels("workers", "built" if state == "ready" else "failed").inc()
