"""Basis builds as jobs on many machines: a small adapter over Dramatiq, on the store's Redis.

The precompute (``python -m precompute --distributed``) and the service submit
:class:`BuildRequest` values; build workers (``python -m precompute worker``,
any number, on any machine that reaches the Redis) run them with a handler
(:mod:`precompute.distributed`, which resolves the LER and calls
:func:`precoder.build.build_one`, exactly what a local run does). A job
carries names and small JSON (LER id, fingerprint, flags, and for a runtime LER
its config-file mapping), never arrays.

Why Dramatiq (https://dramatiq.io, ``dramatiq[redis]``)
--------------------------------------------------------
The engine had to run on the Redis we already have and to meet four
requirements, each checked against the real engine (``tests/test_distributed.py``):

- *A worker SIGKILLed mid-build loses no job.* Dramatiq's Redis broker keeps
  every fetched message in its worker's ack set until the actor returns, and
  every worker heartbeats (its consumer threads keep polling while a build
  runs, so a build longer than the timeout is not taken twice). The broker's
  maintenance moves a dead worker's messages back to the queue; with
  :data:`HEARTBEAT_TIMEOUT_MS` 15 s and maintenance on a quarter of the broker's
  commands, another worker starts the job 15-25 s after the kill. RQ gives an
  abandoned job back only after its heartbeat TTL (the monitoring interval
  plus a fixed 60 s, or the whole job timeout plus 60 s for its fork-less
  worker), and a SIGKILLed RQ worker leaves its forked work horse building; arq
  retries only after the longest job timeout plus 10 s (no heartbeat) and is in
  maintenance-only mode; Celery's Redis transport redelivers after a fixed
  visibility timeout (a build longer than it runs twice); huey drops a message
  its consumer dies with; dask.distributed needs its own scheduler, not Redis.
- *SIGTERM lets the current build finish or hands it back.* ``Worker.stop``
  stops taking messages, waits for the running actor and puts prefetched
  messages back; a build still running when the shutdown timeout ends goes
  back to the queue through the heartbeat, as after a kill. Each worker runs one
  build at a time and prefetches nothing more (``queue_prefetch`` 1), so a
  queued job waits for whichever worker frees first.
- *A duplicate job for the same LER and fingerprint is not built twice* and
  *a failed build is reported with its reason*: neither is the broker's job;
  this module claims ``(LER, fingerprint, force, method)`` atomically at
  submission (a second submission joins the first job while it is queued or
  running) and keeps a small status record per job (state, stage, progress,
  result, reason), which every replica of the service can read.
- Plain JSON messages (no pickle), threads rather than forks (the build is
  numpy, which releases the GIL), actively maintained (2.x, 2026).

Keys, under ``N = <store prefix>:jobs`` (so a test's prefix holds them all)
---------------------------------------------------------------------------
::

    N:builds, N:builds.msgs, N:__acks__.*, N:__heartbeats__   Dramatiq's queue (its broker's keys)
    N:job:<job id>          hash: the job's request, state, stage, progress, result, reason, worker
    N:claim:<sha256>        string: the job id that holds (LER, fingerprint, force, method)
    N:ler:<ler id>          string: the last job id submitted for that LER
    N:workers               sorted set: worker id -> its last heartbeat (Redis server time)
    N:worker:<worker id>    hash: host, pid, started_at, the job it runs
    N:events                pub/sub channel: a job id whenever its record changes

A job record lives :data:`RECORD_TTL_S` once finished. Times are Unix seconds.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import redis

from precoder.store.base import BasisStore, StoreUnavailable
from precoder.store.common import check_ler_id

QUEUE_NAME = "builds"
ACTOR_NAME = "precoder.build_basis"
HEARTBEAT_TIMEOUT_MS = 15_000
"""Dramatiq: a worker silent this long is dead and its messages go back to the queue."""
MAINTENANCE_CHANCE = 250_000
"""Dramatiq: broker commands out of a million that also run its maintenance (requeueing)."""
POLL_MS = 50
"""Dramatiq: the longest a worker's consumers sleep between fetches (idle, or after a build).

While a build runs the consumer finds its one prefetch slot taken and backs off up to this
long, so a worker starts its next job on average half of it after the last one ends: at 250
ms, about 0.5 s of 4 consecutive paper-sized builds (2.6 s each). An idle worker costs Redis
one fetch per interval.
"""
WORKER_BEAT_S = 2.0
"""How often a worker renews its entry in ``N:workers``."""
WORKER_TIMEOUT_S = 10.0
"""A worker whose entry is older than this is not live."""
PENDING_TTL_S = 7 * 24 * 3600
"""Expiry of an unfinished job's record and claim (a safety net: a finished job frees its claim)."""
SUBMIT_TTL_S = 60
"""Expiry of a claim until its message is queued (a submitter dying in between frees it)."""
RECORD_TTL_S = 24 * 3600
"""How long a finished job's record stays readable."""
SHUTDOWN_TIMEOUT_S = 600.0
"""How long a stopping worker waits for its current build before handing it back."""

JobState = Literal["queued", "running", "succeeded", "failed"]
STATES: tuple[JobState, ...] = ("queued", "running", "succeeded", "failed")
FINISHED: frozenset[str] = frozenset({"succeeded", "failed"})

log = logging.getLogger(__name__)


class NoLiveWorkers(StoreUnavailable):
    """No build worker is alive on the queue (none started, or all stopped)."""


class NotAQueueStore(StoreUnavailable):
    """The store is not a Redis store, so it has no job queue."""


@dataclass(frozen=True)
class BuildRequest:
    """What a build job asks: bring one LER's basis to a fingerprint.

    Attributes
    ----------
    ler_id : str
        The LER.
    fingerprint : str
        The basis fingerprint the submitter's configuration gives; a worker
        whose own resolution of the LER gives another one refuses the job.
    force : bool
        Write a new version even if the stored one has this fingerprint.
    method : str
        The basis builder (``randomized`` or ``svd``).
    definition : mapping or None
        For a runtime LER, the LER as in the config file (``access_point``,
        ``regions``, ``sampling_step``, ``threshold_db``), resolved by the worker
        against its own configuration's access points; None for an LER of the
        configuration file, which the worker resolves by name.
    """

    ler_id: str
    fingerprint: str
    force: bool = False
    method: str = "randomized"
    definition: Mapping[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        """Return the request as a JSON-ready dict."""
        return {
            "ler_id": self.ler_id,
            "fingerprint": self.fingerprint,
            "force": self.force,
            "method": self.method,
            "definition": None if self.definition is None else dict(self.definition),
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> BuildRequest:
        """Return the request :meth:`to_json` gave."""
        return cls(
            ler_id=str(data["ler_id"]),
            fingerprint=str(data["fingerprint"]),
            force=bool(data.get("force", False)),
            method=str(data.get("method", "randomized")),
            definition=data.get("definition"),
        )

    def claim_digest(self) -> str:
        """Return the identity two requests share when one would repeat the other's build."""
        key = json.dumps([self.ler_id, self.fingerprint, self.force, self.method])
        return hashlib.sha256(key.encode()).hexdigest()


@dataclass(frozen=True)
class JobResult:
    """What a handler returns for one job.

    Attributes
    ----------
    succeeded : bool
        False if the build failed (the job's state becomes ``failed``).
    message : str
        Why it failed (or a note).
    result : mapping
        JSON-ready details for the submitter (the precompute's Outcome).
    """

    succeeded: bool
    message: str = ""
    result: Mapping[str, Any] = field(default_factory=dict)


ProgressCallback = Callable[[str, float], None]
"""Called by a handler with ``(stage, fraction done from 0 to 1)``."""
Handler = Callable[[BuildRequest, ProgressCallback], JobResult]
"""What a worker runs for each job."""


@dataclass(frozen=True)
class JobReport:
    """What a job's record says now.

    Attributes
    ----------
    job_id : str
        The job.
    request : BuildRequest
        What it asks.
    state : str
        ``queued``, ``running``, ``succeeded`` or ``failed``.
    stage : str
        What the worker is doing (a build stage, or waiting for a lock); empty until it runs.
    progress : float
        From 0 (queued) to 1 (finished).
    message : str
        Why it failed (or a note).
    result : mapping
        The handler's JSON result, once finished.
    worker : str
        ``host pid N`` of the worker that ran it last ('' if none yet).
    attempts : int
        How many times a worker started it (more than 1 after a worker died mid-build).
    enqueued_at, started_at, ended_at : float or None
        Unix seconds.
    """

    job_id: str
    request: BuildRequest
    state: JobState
    stage: str = ""
    progress: float = 0.0
    message: str = ""
    result: Mapping[str, Any] = field(default_factory=dict)
    worker: str = ""
    attempts: int = 0
    enqueued_at: float | None = None
    started_at: float | None = None
    ended_at: float | None = None

    @property
    def finished(self) -> bool:
        """Return whether the job succeeded or failed (it will not change any more)."""
        return self.state in FINISHED


@dataclass(frozen=True)
class WorkerInfo:
    """A live build worker.

    Attributes
    ----------
    worker_id : str
        Unique per worker process.
    host : str
        Its host name.
    pid : int
        Its process id on that host.
    started_at : float
        Unix seconds.
    job_id : str
        The job it is running ('' when idle).
    """

    worker_id: str
    host: str
    pid: int
    started_at: float
    job_id: str = ""


# KEYS: claim, new record, LER's last job. ARGV: new job id, its record JSON fields (flat),
# submit TTL, namespace. Returns {1, new id} if claimed, {0, existing id} to join.
_SUBMIT = """
for _ = 1, 2 do
  if redis.call('SET', KEYS[1], ARGV[1], 'NX', 'EX', ARGV[3]) then
    redis.call('HSET', KEYS[2], unpack(cjson.decode(ARGV[2])))
    redis.call('EXPIRE', KEYS[2], ARGV[3])
    redis.call('SET', KEYS[3], ARGV[1], 'EX', ARGV[3])
    return {1, ARGV[1]}
  end
  local holder = redis.call('GET', KEYS[1])
  if holder then
    local state = redis.call('HGET', ARGV[4] .. ':job:' .. holder, 'state')
    if state == 'queued' or state == 'running' then
      return {0, holder}
    end
    redis.call('DEL', KEYS[1])  -- a finished or vanished job still named: free its claim
  end
end
return redis.error_reply('could not claim the job')
"""

# KEYS: claim, record, LER's last job. ARGV: job id, TTL. Make a queued job's keys last.
_QUEUED = """
if redis.call('GET', KEYS[1]) == ARGV[1] then redis.call('EXPIRE', KEYS[1], ARGV[2]) end
redis.call('EXPIRE', KEYS[2], ARGV[2])
if redis.call('GET', KEYS[3]) == ARGV[1] then redis.call('EXPIRE', KEYS[3], ARGV[2]) end
return 1
"""

# KEYS: record, claim, LER's last job. ARGV: job id, fields JSON (flat), record TTL, channel.
_FINISH = """
redis.call('HSET', KEYS[1], unpack(cjson.decode(ARGV[2])))
redis.call('EXPIRE', KEYS[1], ARGV[3])
if redis.call('GET', KEYS[2]) == ARGV[1] then redis.call('DEL', KEYS[2]) end
if redis.call('GET', KEYS[3]) == ARGV[1] then redis.call('EXPIRE', KEYS[3], ARGV[3]) end
redis.call('PUBLISH', ARGV[4], ARGV[1])
return 1
"""

# KEYS: workers set, worker hash. ARGV: worker id, hash fields JSON (flat), hash TTL.
# Scores are the Redis server's clock, so machines' clocks need not agree.
_BEAT = """
local now = redis.call('TIME')
redis.call('ZADD', KEYS[1], now[1] + now[2] / 1e6, ARGV[1])
redis.call('HSET', KEYS[2], unpack(cjson.decode(ARGV[2])))
redis.call('EXPIRE', KEYS[2], ARGV[3])
return 1
"""

# KEYS: workers set. ARGV: timeout (s). Drop the silent workers; return the live ones' ids.
_LIVE = """
local now = redis.call('TIME')
local cutoff = now[1] + now[2] / 1e6 - tonumber(ARGV[1])
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', cutoff)
return redis.call('ZRANGE', KEYS[1], 0, -1)
"""


def _flat(fields: Mapping[str, Any]) -> str:
    """Return ``fields`` as the flat JSON list ``[k1, v1, k2, v2, ...]`` HSET takes (strings)."""
    flat: list[str] = []
    for key, value in fields.items():
        flat += [key, value if isinstance(value, str) else json.dumps(value)]
    return json.dumps(flat)


def _text(raw: Mapping[bytes, bytes], key: str, default: str = "") -> str:
    value = raw.get(key.encode())
    return value.decode() if value is not None else default


def _number(raw: Mapping[bytes, bytes], key: str) -> float | None:
    value = raw.get(key.encode())
    return None if value in (None, b"", b"null") else float(value)  # type: ignore[arg-type]


def _report(job_id: str, raw: Mapping[bytes, bytes]) -> JobReport:
    """Return the report of a job record's raw hash."""
    text = _text(raw, "state", "queued")
    state = next((s for s in STATES if s == text), "failed")
    return JobReport(
        job_id=job_id,
        request=BuildRequest.from_json(json.loads(_text(raw, "request", "{}"))),
        state=state,
        stage=_text(raw, "stage"),
        progress=_number(raw, "progress") or 0.0,
        message=_text(raw, "message"),
        result=json.loads(_text(raw, "result", "{}")),
        worker=_text(raw, "worker"),
        attempts=int(_number(raw, "attempts") or 0),
        enqueued_at=_number(raw, "enqueued_at"),
        started_at=_number(raw, "started_at"),
        ended_at=_number(raw, "ended_at"),
    )


class JobQueue:
    """The build jobs of one Redis store: submit, watch, and run them (a worker).

    Parameters
    ----------
    client : redis.Redis
        A redis-py client with binary replies (the store's).
    prefix : str
        The store's key prefix; the queue's keys are under ``<prefix>:jobs``.
    url : str
        The store's URL (password redacted), for messages.
    """

    def __init__(
        self,
        client: redis.Redis,
        prefix: str,
        url: str,
        heartbeat_timeout_ms: int = HEARTBEAT_TIMEOUT_MS,
    ) -> None:
        import dramatiq
        from dramatiq.brokers.redis import RedisBroker

        self.url = url
        self.namespace = f"{prefix}:jobs"
        self._client = client
        self.heartbeat_timeout_ms = int(heartbeat_timeout_ms)
        # No default middleware: no retries (a build's failure is its result, reported, not
        # retried blindly), no time limit (a wideband build may take many minutes).
        self._broker = RedisBroker(
            client=client,
            namespace=self.namespace,
            middleware=[],
            heartbeat_timeout=self.heartbeat_timeout_ms,
            maintenance_chance=MAINTENANCE_CHANCE,
        )
        self._actor = dramatiq.Actor(
            self._perform,
            broker=self._broker,
            actor_name=ACTOR_NAME,
            queue_name=QUEUE_NAME,
            priority=0,
            options={},
        )
        self._submit = client.register_script(_SUBMIT)
        self._queued = client.register_script(_QUEUED)
        self._finish = client.register_script(_FINISH)
        self._beat = client.register_script(_BEAT)
        self._live = client.register_script(_LIVE)
        self._handler: Handler | None = None
        self._worker_id = ""
        self._worker_label = f"{socket.gethostname()} pid {os.getpid()}"
        self._current_job = ""

    @classmethod
    def for_store(
        cls, store: BasisStore, heartbeat_timeout_ms: int = HEARTBEAT_TIMEOUT_MS
    ) -> JobQueue:
        """Return the job queue of ``store``.

        ``heartbeat_timeout_ms``: a worker silent this long is taken for dead by this
        queue's maintenance, which hands its build to another worker (what the
        surviving workers are given decides; :data:`HEARTBEAT_TIMEOUT_MS` by default).

        Raises
        ------
        NotAQueueStore
            If ``store`` is not a Redis store.
        """
        from precoder.store.redis import DEFAULT_PREFIX, RedisStore

        if not isinstance(store, RedisStore):
            raise NotAQueueStore(
                f"builds on many machines go through Redis: use a store URL redis://host:port/db "
                f"(the store {store.url} has no job queue)"
            )
        # Messages name the URL a worker must be given: with its prefix, which selects the queue.
        url = store.url if store.prefix == DEFAULT_PREFIX else f"{store.url}?prefix={store.prefix}"
        return cls(store.client, store.prefix, url, heartbeat_timeout_ms)

    def __repr__(self) -> str:
        return f"JobQueue({self.url!r}, namespace={self.namespace!r})"

    # -- keys -----------------------------------------------------------------------------------

    def _job_key(self, job_id: str) -> str:
        return f"{self.namespace}:job:{job_id}"

    def _claim_key(self, request: BuildRequest) -> str:
        return f"{self.namespace}:claim:{request.claim_digest()}"

    def _ler_key(self, ler_id: str) -> str:
        return f"{self.namespace}:ler:{ler_id}"

    @property
    def _workers_key(self) -> str:
        return f"{self.namespace}:workers"

    def _worker_key(self, worker_id: str) -> str:
        return f"{self.namespace}:worker:{worker_id}"

    @property
    def events_channel(self) -> str:
        """Return the pub/sub channel on which a job id is published when its record changes."""
        return f"{self.namespace}:events"

    @contextlib.contextmanager
    def _errors(self, action: str) -> Iterator[None]:
        from precoder.store.redis import redis_errors

        with redis_errors(self.url, action):
            yield

    # -- submitting and watching ------------------------------------------------------------------

    def submit(self, request: BuildRequest) -> tuple[str, bool]:
        """Queue a build; return ``(job id, joined)``.

        ``joined`` is True when a job for the same LER, fingerprint, ``force``
        and method was already queued or running: its id is returned and
        nothing new is queued, so the build runs once.

        Raises
        ------
        ValueError
            If the LER id is not a valid one.
        StoreUnavailable
            If Redis cannot be reached (nothing was queued).
        """
        check_ler_id(request.ler_id)
        job_id = uuid.uuid4().hex
        claim = self._claim_key(request)
        keys = [claim, self._job_key(job_id), self._ler_key(request.ler_id)]
        fields = {
            "request": json.dumps(request.to_json()),
            "state": "queued",
            "progress": 0.0,
            "attempts": 0,
            "enqueued_at": time.time(),
        }
        with self._errors(f"submit a build of LER {request.ler_id!r}"):
            won, holder = self._submit(
                keys=keys, args=[job_id, _flat(fields), SUBMIT_TTL_S, self.namespace]
            )
            if not won:
                return holder.decode(), True
            try:
                self._actor.send(job_id=job_id, request=request.to_json())
            except BaseException:
                with contextlib.suppress(redis.RedisError):
                    self._client.delete(self._job_key(job_id))
                    self._finish_failed_claim(claim, job_id)
                raise
            self._queued(keys=keys, args=[job_id, PENDING_TTL_S])
            self._client.publish(self.events_channel, job_id)
        return job_id, False

    def _finish_failed_claim(self, claim: str, job_id: str) -> None:
        if self._client.get(claim) == job_id.encode():
            self._client.delete(claim)

    def report(self, job_id: str) -> JobReport | None:
        """Return what the record of ``job_id`` says, or None if there is none (expired)."""
        with self._errors(f"read job {job_id}"):
            raw = self._client.hgetall(self._job_key(job_id))
        return _report(job_id, raw) if raw else None

    def latest(self, ler_id: str) -> JobReport | None:
        """Return the report of the last job submitted for ``ler_id``, or None."""
        with self._errors(f"read the last job of LER {ler_id!r}"):
            job_id = self._client.get(self._ler_key(ler_id))
        return self.report(job_id.decode()) if job_id else None

    def live_workers(self) -> list[WorkerInfo]:
        """Return the build workers alive now (heartbeat within :data:`WORKER_TIMEOUT_S`)."""
        with self._errors("list the build workers"):
            live = self._live(keys=[self._workers_key], args=[WORKER_TIMEOUT_S])
            ids = [worker_id.decode() for worker_id in live]
            pipe = self._client.pipeline(transaction=False)
            for worker_id in ids:
                pipe.hgetall(self._worker_key(worker_id))
            hashes = pipe.execute()
        workers = []
        for worker_id, raw in zip(ids, hashes, strict=True):
            if raw:
                workers.append(
                    WorkerInfo(
                        worker_id=worker_id,
                        host=_text(raw, "host"),
                        pid=int(_number(raw, "pid") or 0),
                        started_at=_number(raw, "started_at") or 0.0,
                        job_id=_text(raw, "job"),
                    )
                )
        return workers

    def wait(
        self,
        job_ids: Iterable[str],
        on_change: Callable[[JobReport], None] | None = None,
        *,
        poll_s: float = 0.5,
        no_worker_timeout_s: float = 60.0,
    ) -> dict[str, JobReport]:
        """Return the final report of every job, waiting until each has finished.

        ``on_change`` is called with a job's report whenever its state, stage,
        worker or attempt changes (so, with its progress), and once finished.
        A job whose record has vanished is reported failed.

        Raises
        ------
        NoLiveWorkers
            If no build worker has been alive for ``no_worker_timeout_s`` while
            jobs are unfinished (they stay queued: a worker started later runs them).
        StoreUnavailable
            If Redis cannot be reached.
        """
        pending = list(dict.fromkeys(job_ids))
        seen: dict[str, tuple[str, str, str, int]] = {}
        final: dict[str, JobReport] = {}
        last_worker_seen = time.monotonic()
        pubsub = self._client.pubsub(ignore_subscribe_messages=True)
        try:
            with self._errors(f"subscribe to {self.events_channel}"):
                pubsub.subscribe(self.events_channel)
            while pending:
                with self._errors("read the jobs' records"):
                    pipe = self._client.pipeline(transaction=False)
                    for job_id in pending:
                        pipe.hgetall(self._job_key(job_id))
                    records = pipe.execute()
                for job_id, raw in zip(list(pending), records, strict=True):
                    report = _report(job_id, raw) if raw else None
                    if report is None:
                        report = JobReport(
                            job_id,
                            BuildRequest("?", "?"),
                            "failed",
                            message=f"job {job_id} has no record in {self.url} any more "
                            f"(expired or deleted); submit the build again",
                        )
                    key = (report.state, report.stage, report.worker, report.attempts)
                    if seen.get(job_id) != key:
                        seen[job_id] = key
                        if on_change is not None:
                            on_change(report)
                    if report.finished:
                        final[job_id] = report
                        pending.remove(job_id)
                if not pending:
                    break
                if self.live_workers():
                    last_worker_seen = time.monotonic()
                elif time.monotonic() - last_worker_seen > no_worker_timeout_s:
                    raise NoLiveWorkers(
                        f"no build worker has been alive on {self.url} for "
                        f"{no_worker_timeout_s:g} s; {len(pending)} job(s) stay queued for the "
                        f"next worker (python -m precompute worker --store {self.url} ...)"
                    )
                with self._errors(f"listen on {self.events_channel}"):
                    pubsub.get_message(timeout=poll_s)
        finally:
            pubsub.close()
        return final

    # -- the worker side ------------------------------------------------------------------------

    def run_worker(
        self,
        handler: Handler,
        stop: threading.Event,
        *,
        shutdown_timeout_s: float = SHUTDOWN_TIMEOUT_S,
        on_ready: Callable[[WorkerInfo], None] | None = None,
    ) -> None:
        """Run build jobs with ``handler``, one at a time, until ``stop`` is set.

        Then waits up to ``shutdown_timeout_s`` for the current build to finish;
        a build still running after that goes back to the queue (another worker
        takes it once this one's heartbeat stops).

        Raises
        ------
        StoreUnavailable
            If Redis cannot be reached at start.
        """
        import dramatiq

        self._handler = handler
        started = time.time()
        self._worker_id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._heartbeat(started)  # raises if Redis is unreachable: nothing started yet
        beating = threading.Event()
        beat_thread = threading.Thread(
            target=self._keep_beating, args=(started, beating), name="jobs-heartbeat", daemon=True
        )
        beat_thread.start()
        worker = dramatiq.Worker(
            self._broker, queues={QUEUE_NAME}, worker_threads=1, worker_timeout=POLL_MS
        )
        worker.queue_prefetch = 1  # take the next job only when free: no job waits behind a build
        worker.start()
        if on_ready is not None:
            on_ready(WorkerInfo(self._worker_id, socket.gethostname(), os.getpid(), started))
        try:
            stop.wait()
        finally:
            worker.stop(timeout=int(shutdown_timeout_s * 1000))
            if self._current_job:
                log.warning(
                    "job %s did not finish within the shutdown timeout (%g s): it goes back to "
                    "the queue, another worker takes it about %g s after this one stops",
                    self._current_job,
                    shutdown_timeout_s,
                    self.heartbeat_timeout_ms / 1000,
                )
            beating.set()
            beat_thread.join()
            with contextlib.suppress(redis.RedisError):
                self._client.zrem(self._workers_key, self._worker_id)
                self._client.delete(self._worker_key(self._worker_id))

    def _heartbeat(self, started: float) -> None:
        fields = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started_at": started,
            "job": self._current_job,
        }
        with self._errors("register the build worker"):
            self._beat(
                keys=[self._workers_key, self._worker_key(self._worker_id)],
                args=[self._worker_id, _flat(fields), int(3 * WORKER_TIMEOUT_S)],
            )

    def _keep_beating(self, started: float, stop: threading.Event) -> None:
        while not stop.wait(WORKER_BEAT_S):
            try:
                self._heartbeat(started)
            except StoreUnavailable as exc:
                log.warning("build worker heartbeat failed (retrying): %s", exc)

    def _perform(self, job_id: str, request: Mapping[str, Any]) -> None:
        """Run one job (the Dramatiq actor): mark it running, run the handler, record the result."""
        key = self._job_key(job_id)
        raw = self._client.hgetall(key)
        if raw and _text(raw, "state") in FINISHED:
            log.info("job %s already finished (a repeated delivery); skipped", job_id)
            return
        build = BuildRequest.from_json(request)
        newer = self._newer_definition(job_id, build)
        if newer:
            log.info("job %s: LER %s was redefined by job %s; skipped", job_id, build.ler_id, newer)
            self._record_end(
                job_id,
                build,
                JobResult(False, f"superseded: LER {build.ler_id!r} was redefined (job {newer})"),
            )
            return
        attempt = self._client.hincrby(key, "attempts", 1)
        self._client.hset(
            key,
            mapping={
                "request": json.dumps(build.to_json()),
                "state": "running",
                "stage": "",
                "progress": 0.0,
                "worker": self._worker_label,
                "started_at": time.time(),
            },
        )
        self._client.expire(key, PENDING_TTL_S)
        self._client.publish(self.events_channel, job_id)
        self._current_job = job_id
        log.info("job %s: LER %s (attempt %d)", job_id, build.ler_id, attempt)

        def progress(stage: str, fraction: float) -> None:
            try:
                self._client.hset(key, mapping={"stage": stage, "progress": float(fraction)})
                self._client.publish(self.events_channel, job_id)
            except redis.RedisError as exc:  # progress is informational: the build goes on
                log.warning("job %s: could not record its progress (%s): %s", job_id, stage, exc)

        assert self._handler is not None
        try:
            outcome = self._handler(build, progress)
        except Exception as exc:  # a bug in the handler is still this job's reported failure
            log.exception("job %s: the build handler raised", job_id)
            outcome = JobResult(False, f"the build worker failed: {type(exc).__name__}: {exc}")
        finally:
            self._current_job = ""
        self._record_end(job_id, build, outcome)

    def _newer_definition(self, job_id: str, build: BuildRequest) -> str:
        """Return the id of a later job that redefines this runtime LER ('' if none).

        A runtime LER's last definition wins: a job queued behind a newer job
        of the same LER with another fingerprint is skipped, so builds that run
        out of order cannot leave the older basis current. (A configuration
        file's LER has no such order: its fingerprint is the file's.)
        """
        if build.definition is None:
            return ""
        latest = self._client.get(self._ler_key(build.ler_id))
        if latest is None or latest.decode() == job_id:
            return ""
        raw = self._client.hget(self._job_key(latest.decode()), "request")
        if raw is None:
            return ""
        other = BuildRequest.from_json(json.loads(raw))
        newer = other.definition is not None and other.fingerprint != build.fingerprint
        return latest.decode() if newer else ""

    def _record_end(self, job_id: str, build: BuildRequest, outcome: JobResult) -> None:
        """Write a job's end (state, result, reason), free its claim and announce it."""
        fields = {
            "state": "succeeded" if outcome.succeeded else "failed",
            "stage": "",
            "progress": 1.0,
            "message": outcome.message,
            "result": json.dumps(dict(outcome.result)),
            "ended_at": time.time(),
        }
        self._finish(
            keys=[self._job_key(job_id), self._claim_key(build), self._ler_key(build.ler_id)],
            args=[job_id, _flat(fields), RECORD_TTL_S, self.events_channel],
        )
