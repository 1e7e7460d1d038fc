"""One worker process and the pipe to it, for work that must not run in a server worker.

:class:`ProcessSlot` is what the heavy-solver pool (:mod:`service.heavy`), the
runtime LERs' sampler (:mod:`service.sampler`) and the pattern maps' painter
(:mod:`service.painter`) each run their jobs in: a process spawned on first use,
at a lower CPU priority, that runs any picklable job's ``run()`` and sends back
its result or its error; a process that dies is noticed at once, and one that
does not answer in time is killed. This module imports nothing heavy: a slot's
process imports only what its jobs need.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import multiprocessing.process
import os
import threading
from typing import Any

KILL_GRACE_S = 10.0
"""How long to wait for a killed worker process to be reaped, seconds."""


class ProcessDied(Exception):
    """The worker process exited before answering a job."""


def _serve(conn: multiprocessing.connection.Connection, blas_threads: int, niceness: int) -> None:
    """Run the jobs received on ``conn`` (``job.run()``) until it closes (the server went)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(blas_threads)
    if niceness:
        os.nice(niceness)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        try:
            reply: tuple[object, BaseException | None] = (job.run(), None)
        except Exception as exc:  # the server turns it into the request's error
            reply = (None, exc)
        try:
            conn.send(reply)
        except (EOFError, OSError):
            return
        except Exception as exc:  # an error that does not pickle: send its text
            conn.send((None, RuntimeError(f"{type(exc).__name__}: {exc}")))


class ProcessSlot:
    """One worker process and the pipe to it: started on first use, killed on timeout.

    A job is any picklable object with a ``run()`` method (a
    :class:`service.heavy.HeavyJob`, :class:`service.sampler.SampleJob`,
    :class:`service.render.PaintJob`); the process runs at niceness ``niceness``
    with ``blas_threads`` BLAS threads.
    """

    def __init__(self, blas_threads: int, niceness: int) -> None:
        self._blas_threads = blas_threads
        self._niceness = niceness
        self._process: multiprocessing.process.BaseProcess | None = None
        self._conn: multiprocessing.connection.Connection | None = None
        self._lock = threading.Lock()

    def _started(
        self,
    ) -> tuple[multiprocessing.process.BaseProcess, multiprocessing.connection.Connection]:
        """Return the live process and its pipe, spawning a new one if there is none."""
        with self._lock:
            if self._process is None or not self._process.is_alive():
                self._drop()
                context = multiprocessing.get_context("spawn")
                ours, theirs = context.Pipe()
                process = context.Process(
                    target=_serve, args=(theirs, self._blas_threads, self._niceness), daemon=True
                )
                process.start()
                theirs.close()
                self._process, self._conn = process, ours
            assert self._conn is not None
            return self._process, self._conn

    def run(self, job: Any, timeout_s: float | None = None) -> Any:
        """Return ``job.run()`` from the slot's process (blocking; call it in a thread).

        Raises the job's own error, ProcessDied if the process exits first, or
        TimeoutError past ``timeout_s`` seconds (the process killed: it stops at once).
        """
        process, conn = self._started()
        try:
            conn.send(job)
            answered = multiprocessing.connection.wait([conn, process.sentinel], timeout_s)
            if answered:
                result, error = conn.recv()  # an answer, or EOF if the process died
        except (EOFError, OSError):
            process.join(KILL_GRACE_S)
            exitcode = process.exitcode
            with self._lock:  # forgotten even if it cannot be reaped: the next job spawns anew
                if self._process is process:
                    self._drop()
            raise ProcessDied(f"exit status {exitcode}") from None
        if not answered:
            self.kill()
            raise TimeoutError(f"no answer within {timeout_s:g} s")
        if error is not None:
            raise error
        assert result is not None
        return result

    def _drop(self) -> None:
        """Kill and forget the process (the caller holds the lock)."""
        process, conn = self._process, self._conn
        self._process = self._conn = None
        if process is not None:
            process.kill()
            process.join(KILL_GRACE_S)
        if conn is not None:
            conn.close()

    @property
    def pid(self) -> int | None:
        """The live process' id, or None before its first job and after a kill."""
        process = self._process
        return process.pid if process is not None and process.is_alive() else None

    def kill(self) -> None:
        """Kill the process (a solve waiting on it returns at once); the next use spawns anew."""
        with self._lock:
            self._drop()
