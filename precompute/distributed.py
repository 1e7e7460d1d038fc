"""Builds on many machines: ``python -m precompute worker`` and ``--distributed``.

The job queue is :class:`precoder.jobs.JobQueue` (Dramatiq on the store's
Redis). A worker resolves each job's LER from its own configuration file (or,
for a runtime LER, the job's definition against its configuration's access
points), checks that it gives the fingerprint the submitter asked for, and
builds it with :func:`precoder.build.build_one`: the same code, the same
locks, the same atomic write as a local run. ``--distributed`` submits one job
per LER that needs one, waits, and turns each job's result back into the
:class:`precoder.build.Outcome` a local run would have printed.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from precoder.build import (
    BuildTask,
    Outcome,
    Status,
    build_when_free,
    defined_as,
    discard_if_deleted,
    outcome_from_json,
    outcome_to_json,
    stage_fraction,
    unchanged,
)
from precoder.config import (
    ConfigError,
    LerSite,
    PrecoderConfig,
    load_config,
    resolve_runtime_ler,
)
from precoder.config import resolve_ler as resolve_config_ler
from precoder.jobs import (
    HEARTBEAT_TIMEOUT_MS,
    BuildRequest,
    JobQueue,
    JobReport,
    JobResult,
    NoLiveWorkers,
)
from precoder.store import BasisStore
from precompute.progress import BarProgress, PlainProgress

LOCK_WAIT_S = 600.0
"""How long a worker waits for an LER's write lock held by another writer before reporting it."""
_NO_SIZE_LIMIT = sys.maxsize

log = logging.getLogger("precompute.worker")


# -- the worker -----------------------------------------------------------------------------------


class WorkerBuilder:
    """A worker's job handler: resolve the job's LER here, then build it as a local run does.

    Parameters
    ----------
    config_path : path
        This worker's configuration file, read again when it changes on disk.
    store : BasisStore
        The store the bases are written to (the queue's).
    lock_wait_s : float
        How long to wait for an LER's write lock held by another writer.
    """

    def __init__(
        self,
        config_path: str | os.PathLike[str],
        store: BasisStore,
        lock_wait_s: float = LOCK_WAIT_S,
    ) -> None:
        self.config_path = Path(config_path)
        self.store = store
        self.lock_wait_s = lock_wait_s
        self._stamp = self._file_stamp()
        # Every LER is checked at load, but without the size limit: an LER too large for this
        # worker (PRECODER_MAX_STEERING_BYTES) fails its own job, with the reason, not the worker.
        self._config = load_config(self.config_path, max_steering_bytes=_NO_SIZE_LIMIT)

    def _file_stamp(self) -> tuple[int, int]:
        stat = self.config_path.stat()
        return stat.st_mtime_ns, stat.st_size

    def _current_config(self) -> PrecoderConfig:
        """Return the configuration, read again if the file changed since it was last read."""
        try:
            stamp = self._file_stamp()
        except OSError as exc:
            raise ConfigError(
                f"cannot read configuration file {str(self.config_path)!r}: {exc}"
            ) from None
        if stamp != self._stamp:
            self._config = load_config(self.config_path, max_steering_bytes=_NO_SIZE_LIMIT)
            self._stamp = stamp
            log.info("configuration %s read again (it changed)", self.config_path)
        return self._config

    def resolve(self, request: BuildRequest) -> LerSite:
        """Return the job's LER resolved here, or raise ConfigError saying why it cannot be."""
        config = self._current_config()
        if request.definition is None:
            return resolve_config_ler(config, request.ler_id)
        # A runtime LER: its definition against this worker's access points, as the service does.
        return resolve_runtime_ler(config.access_points, request.ler_id, dict(request.definition))

    def _wanted(self, request: BuildRequest) -> bool:
        """Return whether the job is still to be built (a runtime LER: still so defined)."""
        if request.definition is None:
            return True
        return defined_as(self.store, request.ler_id, request.fingerprint)

    def __call__(
        self, request: BuildRequest, progress: Any = lambda _stage, _fraction: None
    ) -> JobResult:
        """Return the result of building ``request`` (never raises for the LER's own problems)."""
        try:
            site = self.resolve(request)
        except ConfigError as exc:
            return JobResult(False, f"the worker cannot resolve the LER: {exc}")
        if site.fingerprint != request.fingerprint:
            return JobResult(
                False,
                f"this worker's configuration {str(self.config_path)!r} gives LER "
                f"{request.ler_id!r} the fingerprint {site.fingerprint[:12]}..., the job asks "
                f"for {request.fingerprint[:12]}...: give the workers the submitter's "
                f"configuration",
            )
        outcome = build_when_free(
            self.store,
            BuildTask.from_site(site),
            lock_wait_s=self.lock_wait_s,
            force=request.force,
            method=request.method,  # type: ignore[arg-type]
            progress=lambda _ler, stage: progress(stage, stage_fraction(stage)),
            on_wait=lambda: progress("waiting for the LER's write lock", 0.0),
            wanted=lambda: self._wanted(request),
        )
        if outcome is None:
            return JobResult(
                False,
                f"abandoned: runtime LER {request.ler_id!r} was redefined or deleted before its "
                f"build started",
            )
        from precompute.kit import summary_line

        log.info("%s", summary_line(outcome))
        # A DELETE /lers/{id} that came while it built: leave nothing of it in the store.
        if (
            request.definition is not None
            and outcome.status is Status.BUILT
            and discard_if_deleted(self.store, request.ler_id)
        ):
            log.info("%s: deleted while it built; what it wrote was removed", request.ler_id)
            return JobResult(
                False,
                f"abandoned: runtime LER {request.ler_id!r} was deleted while it built; the "
                f"version it wrote was removed",
                result=outcome_to_json(outcome),
            )
        return JobResult(
            succeeded=outcome.status in (Status.BUILT, Status.UNCHANGED),
            message=outcome.message,
            result=outcome_to_json(outcome),
        )


def takeover_seconds(text: str) -> float:
    """Return ``text`` as a number of seconds >= 1 (an argparse type).

    Dramatiq's consumers heartbeat every 50 ms or so (:data:`precoder.jobs.POLL_MS`); a
    second leaves room for a loaded machine without taking builds from live workers.
    """
    try:
        value = float(text)
    except ValueError:
        value = 0.0
    if not 1.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 1, got {text!r}")
    return value


def _worker_parser() -> argparse.ArgumentParser:
    from precompute.kit import add_config_and_store, positive_int, seconds

    parser = argparse.ArgumentParser(
        prog="python -m precompute worker",
        description=(
            "Run a build worker: take LER build jobs from the Redis store's queue (handed out by "
            "python -m precompute --distributed, or by the service), one at a time, until "
            "stopped. SIGTERM or SIGINT lets the current build finish (a second one stops at "
            "once: the build goes back to the queue); a worker killed mid-build loses no job."
        ),
        epilog="exit status: 0 stopped, 2 bad usage or configuration, 3 store not Redis or "
        "unreachable",
    )
    add_config_and_store(parser, "this worker's YAML configuration", "redis://host:port/db")
    parser.add_argument(
        "--threads",
        metavar="N",
        type=positive_int,
        default=None,
        help="BLAS threads of this worker (default: the BLAS library's; with several workers on "
        "one machine, its cores divided by their number)",
    )
    parser.add_argument(
        "--shutdown-timeout",
        metavar="SECONDS",
        type=seconds,
        default=600.0,
        help="on SIGTERM, how long to wait for the current build before handing it back "
        "(default 600)",
    )
    parser.add_argument(
        "--takeover-after",
        metavar="SECONDS",
        type=takeover_seconds,
        default=HEARTBEAT_TIMEOUT_MS / 1000,
        help="a worker silent this long is taken for dead and its build handed to this one "
        f"(default {HEARTBEAT_TIMEOUT_MS // 1000}; at least 1: shorter takes builds from "
        "workers that are only stalled)",
    )
    return parser


def worker_main(argv: Sequence[str], stderr: TextIO) -> int:
    """Run ``python -m precompute worker``; return its exit status."""
    from precoder.store import InvalidStoreUrl, StoreUnavailable, open_store
    from precompute.kit import CONFIG_ENV, EXIT_OK, EXIT_STORE, EXIT_USAGE, fail

    args = _worker_parser().parse_args(argv)
    if not args.config:
        return fail(stderr, EXIT_USAGE, f"no configuration: pass --config FILE or set {CONFIG_ENV}")
    try:
        store = open_store(args.store)
    except InvalidStoreUrl as exc:
        return fail(stderr, EXIT_USAGE, str(exc))
    try:
        builder = WorkerBuilder(args.config, store)
    except ConfigError as exc:
        return fail(stderr, EXIT_USAGE, str(exc))
    try:
        queue = JobQueue.for_store(store, round(args.takeover_after * 1000))
        store.ping()
    except StoreUnavailable as exc:
        return fail(stderr, EXIT_STORE, str(exc))
    if args.threads is not None:
        from threadpoolctl import threadpool_limits

        limits = threadpool_limits(args.threads)  # noqa: F841 - held for the process' life

    handler = logging.StreamHandler(stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s precompute worker: %(message)s"))
    for name in ("precompute.worker", "precoder.jobs", "precoder.store"):
        logging.getLogger(name).addHandler(handler)
        logging.getLogger(name).setLevel(logging.INFO)
    logging.getLogger("dramatiq").addHandler(handler)
    logging.getLogger("dramatiq").setLevel(logging.WARNING)

    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        if stop.is_set():
            log.warning("second %s: stopping now; the current build goes back to the queue",
                        signal.Signals(signum).name)  # fmt: skip
            os._exit(130)
        log.info("%s: finishing the current build, then stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def ready(info: Any) -> None:
        threads = args.threads if args.threads is not None else "library default"
        log.info(
            "ready: %s pid %d on %s (queue %s), BLAS threads %s",
            info.host, info.pid, queue.url, queue.namespace, threads,
        )  # fmt: skip

    try:
        queue.run_worker(builder, stop, shutdown_timeout_s=args.shutdown_timeout, on_ready=ready)
    except StoreUnavailable as exc:
        return fail(stderr, EXIT_STORE, str(exc))
    finally:
        store.close()
    log.info("stopped")
    return EXIT_OK


# -- the submitter --------------------------------------------------------------------------------


def open_queue(store: BasisStore, wait_for_workers_s: float = 0.0) -> JobQueue:
    """Return the store's job queue once a build worker is alive on it.

    Raises
    ------
    NotAQueueStore
        If the store is not Redis.
    NoLiveWorkers
        If no worker is alive within ``wait_for_workers_s`` seconds.
    """
    queue = JobQueue.for_store(store)
    deadline = time.monotonic() + wait_for_workers_s
    while not queue.live_workers():
        if time.monotonic() >= deadline:
            waited = f" within {wait_for_workers_s:g} s" if wait_for_workers_s > 0 else ""
            raise NoLiveWorkers(
                f"no build worker is alive on {queue.url}{waited}: start one (or more, on any "
                f"machine reaching this Redis) with python -m precompute worker --config FILE "
                f"--store {queue.url}"
            )
        time.sleep(0.5)
    return queue


def run_distributed(
    queue: JobQueue,
    store: BasisStore,
    tasks: Sequence[BuildTask],
    *,
    force: bool,
    method: str,
    progress: PlainProgress | BarProgress,
) -> list[Outcome]:
    """Return the outcome of every task, in order, each built by a worker (or skipped here).

    An LER whose stored basis is up to date is not submitted (unless
    ``force``); the others are submitted, joining a job already queued or
    running for the same LER and fingerprint, and waited for.

    Raises
    ------
    StoreUnavailable
        If Redis fails, or every worker stopped while jobs were waiting (they stay queued).
    """
    outcomes: dict[str, Outcome] = {}
    jobs: dict[str, BuildTask] = {}
    for task in tasks:
        kept = None if force else unchanged(store, task)
        if kept is not None:
            outcomes[task.ler_id] = kept
            progress.done(kept)
            continue
        job_id, joined = queue.submit(
            BuildRequest(task.ler_id, task.fingerprint, force=force, method=method)
        )
        jobs[job_id] = task
        progress.stage(task.ler_id, f"{'joined' if joined else 'queued'} job {job_id[:8]}")

    # Which (worker, attempt) each job was last announced on. The records are polled, so a
    # fast build can be seen first at a stage, or finished: the worker is announced whenever
    # it is new, whatever state the poll caught.
    announced: dict[str, tuple[str, int]] = {}

    def on_change(report: JobReport) -> None:
        task = jobs[report.job_id]
        ran_on = (report.worker, report.attempts)
        if report.worker and announced.get(report.job_id) != ran_on:
            announced[report.job_id] = ran_on
            again = f", attempt {report.attempts}" if report.attempts > 1 else ""
            progress.stage(task.ler_id, f"started on {report.worker}{again}")
        if report.finished:
            outcomes[task.ler_id] = _outcome(task, report)
            progress.done(outcomes[task.ler_id])
        elif report.state == "running" and report.stage:
            progress.stage(task.ler_id, report.stage)

    queue.wait(jobs, on_change)
    return [outcomes[task.ler_id] for task in tasks]


def _outcome(task: BuildTask, report: JobReport) -> Outcome:
    """Return the outcome a finished job reports (a failure without one gets its message)."""
    if report.result:
        return outcome_from_json(report.result)
    return Outcome(
        task.ler_id,
        Status.FAILED,
        task.n_elements,
        task.n_samples,
        message=report.message or "the job failed without a reason",
    )
