"""What the fault-injection tests share: a Redis server of their own, client load, waiting.

- :class:`RedisServer`: a ``redis-server`` process on a free port that a test
  may SIGKILL and restart, or freeze (never the shared server on 6379);
- :class:`Load`: client threads posting one body back to back, each on its
  own keep-alive connection (an AP controller), recording every request, so
  a test can count what was answered and what failed in any time window;
- :func:`shared_redis_prefix`: a key prefix of a test's own on the shared Redis
  (db 13, ``PRECODER_TEST_FAULTS_REDIS_URL``), its keys deleted afterwards;
- :func:`wait_for`: poll a condition with a generous deadline (loaded 2-core machine).
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import redis

from precoder.store.common import WRITE_PAUSE_PARAM
from tests.launch import free_port

T = TypeVar("T")

SHARED_REDIS_URL = os.environ.get("PRECODER_TEST_FAULTS_REDIS_URL", "redis://127.0.0.1:6379/13")
"""The shared Redis db of the fault tests (only ever under a prefix of their own)."""


@contextlib.contextmanager
def shared_redis_prefix(name: str) -> Iterator[tuple[str, redis.Redis]]:
    """Yield (store URL under a new key prefix ``name-...``, a client); delete its keys after.

    Fails the test clearly if the shared Redis does not answer.
    """
    client = redis.Redis.from_url(SHARED_REDIS_URL)
    try:
        client.ping()
    except redis.ConnectionError as exc:
        pytest.fail(f"this test needs Redis at {SHARED_REDIS_URL} ({exc}); see .ci/run")
    prefix = f"{name}-{os.getpid()}-{time.monotonic_ns()}"
    try:
        yield f"{SHARED_REDIS_URL}?prefix={prefix}", client
    finally:
        keys = list(client.scan_iter(match=f"{prefix}*", count=1000))
        if keys:
            client.delete(*keys)
        client.close()


def paused(url: str, seconds: float) -> str:
    """Return the store URL ``url`` whose writes pause ``seconds`` midway (fault injection).

    A plain directory becomes ``file://DIR`` (only URLs take parameters).
    """
    if "://" not in url:
        url = f"file://{url}"
    joiner = "&" if "?" in url else "?"
    return f"{url}{joiner}{WRITE_PAUSE_PARAM}={seconds:g}"


def wait_for(
    condition: Callable[[], T], timeout_s: float = 60.0, what: str = "condition", poll_s=0.05
) -> T:
    """Return ``condition()``'s first truthy value, polling it; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


class RedisServer:
    """A ``redis-server`` on 127.0.0.1:port, owned by the test (started, killed, restarted).

    Parameters
    ----------
    directory : path
        Its working directory (the append-only file, when ``persistent``).
    persistent : bool
        Keep data across restarts (append-only file); otherwise it restarts empty.
    """

    def __init__(self, directory: Path, persistent: bool = False) -> None:
        self.directory = directory
        self.persistent = persistent
        self.port = free_port()
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        """The store URL of its db 0."""
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the server on its port and wait until it answers PING."""
        self.process = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
             "--dir", str(self.directory), "--save", "",
             "--appendonly", "yes" if self.persistent else "no", "--daemonize", "no"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        client = redis.Redis(port=self.port, socket_connect_timeout=1.0)
        try:
            wait_for(self._answers(client), timeout_s, f"redis-server on port {self.port}")
        finally:
            client.close()

    def _answers(self, client: redis.Redis) -> Callable[[], bool]:
        def answers() -> bool:
            assert self.process is not None
            code = self.process.poll()
            assert code is None, f"redis-server on port {self.port} exited with status {code}"
            try:
                return bool(client.ping())
            except redis.ConnectionError:
                return False

        return answers

    def kill(self) -> None:
        """SIGKILL the server (no shutdown, no save) and reap it."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(timeout=30)

    def freeze(self) -> None:
        """SIGSTOP the server: it keeps its connections open and answers nothing (a hang)."""
        assert self.process is not None
        self.process.send_signal(signal.SIGSTOP)

    def thaw(self) -> None:
        """SIGCONT a frozen server."""
        assert self.process is not None
        self.process.send_signal(signal.SIGCONT)

    def stop(self) -> None:
        """Stop the server (SIGTERM, SIGKILL if it lingers); safe to call twice."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGCONT)  # a frozen server cannot handle SIGTERM
            self.process.terminate()
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()


@dataclass(frozen=True)
class Request:
    """One logical request of a :class:`Load` thread: when, how it ended, what it was served.

    Attributes
    ----------
    start, end : float
        ``time.monotonic()`` at the first send and at the final answer.
    status : int or None
        The final HTTP status; None if every attempt failed at the connection level.
    error : str
        Why the first failed attempt failed ('' if the first attempt was answered 200).
    attempts : int
        1, or 2 when a connection-level failure was retried on a new connection.
    version : str or None
        ``basis_version`` of a 200 answer.
    """

    start: float
    end: float
    status: int | None
    error: str
    attempts: int
    version: str | None

    @property
    def ok(self) -> bool:
        """True for a 200 answer."""
        return self.status == 200


_VERSION = re.compile(rb'"basis_version":"([^"]*)"')


class Load:
    """Client threads posting ``body`` to ``path`` back to back, until stopped.

    Parameters
    ----------
    port : int
        The server's port on 127.0.0.1.
    path : str
        The route, e.g. ``/precoder``.
    body : dict
        The JSON body of every request.
    threads : int
        Concurrent clients, each with one keep-alive connection.
    retry_connection_errors : bool
        Retry once, on a new connection, a request whose connection broke (what a
        controller does for an idempotent request); the first failure is kept in
        :attr:`Request.error`.
    pause_s : float
        Pause of each client between two requests.
    """

    def __init__(
        self,
        port: int,
        path: str,
        body: dict,
        threads: int = 3,
        retry_connection_errors: bool = False,
        pause_s: float = 0.0,
    ) -> None:
        self.port = port
        self.path = path
        self.payload = json.dumps(body).encode()
        self.retry = retry_connection_errors
        self.pause_s = pause_s
        self._stop = threading.Event()
        self._records: list[list[Request]] = [[] for _ in range(threads)]
        self._threads = [
            threading.Thread(target=self._client, args=(i,), daemon=True) for i in range(threads)
        ]

    def __enter__(self) -> Load:
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def stop(self) -> list[Request]:
        """Stop every client (each finishes its request in flight); return all requests."""
        self._stop.set()
        for thread in self._threads:
            if thread.ident is not None:
                thread.join(timeout=60)
        return self.requests()

    def requests(self, start: float = -np.inf, end: float = np.inf) -> list[Request]:
        """Return the finished requests that started in ``[start, end)``, in start order."""
        done = [r for records in self._records for r in list(records)]
        return sorted((r for r in done if start <= r.start < end), key=lambda r: r.start)

    def _connect(self) -> http.client.HTTPConnection:
        return http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)

    def _attempt(self, conn: http.client.HTTPConnection) -> tuple[int, bytes]:
        conn.request("POST", self.path, self.payload, {"Content-Type": "application/json"})
        response = conn.getresponse()
        return response.status, response.read()

    def _client(self, index: int) -> None:
        records = self._records[index]
        conn = self._connect()
        try:
            while not self._stop.is_set():
                start = time.monotonic()
                status: int | None = None
                error = ""
                body = b""
                attempts = 0
                while attempts < (2 if self.retry else 1):
                    attempts += 1
                    try:
                        status, body = self._attempt(conn)
                        break
                    except (OSError, http.client.HTTPException) as exc:
                        error = error or f"{type(exc).__name__}: {exc}"
                        conn.close()
                        conn = self._connect()
                if status is not None and status != 200 and not error:
                    error = f"status {status}: {body[:200].decode(errors='replace')}"
                match = _VERSION.search(body) if status == 200 else None
                version = match.group(1).decode() if match else None
                records.append(Request(start, time.monotonic(), status, error, attempts, version))
                if self.pause_s:
                    time.sleep(self.pause_s)
        finally:
            with contextlib.suppress(OSError):
                conn.close()


def summarize(requests: Sequence[Request]) -> str:
    """Return ``N requests, F failed, R retried, p50/p99 ms`` of some requests, for reports."""
    if not requests:
        return "0 requests"
    ms = np.array([(r.end - r.start) * 1e3 for r in requests])
    failed = sum(not r.ok for r in requests)
    retried = sum(r.attempts > 1 for r in requests)
    return (
        f"{len(requests)} requests, {failed} failed, {retried} retried after a broken "
        f"connection, latency p50 {np.percentile(ms, 50):.1f} ms, p99 {np.percentile(ms, 99):.1f}"
        f" ms, max {ms.max():.0f} ms"
    )
