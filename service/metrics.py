"""Prometheus metrics of the service, and the ASGI middleware that counts requests.

Metrics (all prefixed ``precoder_``):

- ``http_requests_total{method, route, status}`` and
  ``http_request_duration_seconds{method, route, status}`` (histogram): every
  request, labelled by its route template (``/ler/{ler_id}/basis``, not the
  raw path; ``unmatched`` for unknown paths);
- ``solver_compute_seconds{method}`` (histogram): solver compute time;
- ``basis_loaded{ler_id, version}``: 1 for the version a worker serves, 0 for
  one it served before;
- ``basis_refused_total{ler_id}``: stored versions a worker refused because
  their record failed its checks (each worker counts its own refusal);
- ``multiuser_unserved_users_total{ler_id}``: users of ``POST /precoder/multiuser``
  given no stream (inside the LER, in its shadow, inseparable from another user);
- ``runtime_builds_total{where, outcome}``: builds of runtime LERs started by
  this worker, by where they ran (``local``: a process of the worker;
  ``workers``: the build workers' queue) and how they ended (``built``,
  ``failed``, ``abandoned``: redefined or deleted meanwhile, ``died``);
- ``store_up``: 1 while the last store poll succeeded;
- ``heavy_inflight``: heavy solves running or waiting.

With several uvicorn workers, ``python -m service`` sets
``PROMETHEUS_MULTIPROC_DIR`` so that ``/metrics`` (answered by any one
worker) aggregates every worker's values (prometheus_client's multiprocess
mode; the gauges then carry a ``pid`` label). A worker that is killed runs
no shutdown hook, so each scrape drops the live gauges of worker processes
that no longer exist: ``/metrics`` shows the live workers only.
"""

from __future__ import annotations

import glob
import os
import time

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client import multiprocess as prometheus_multiprocess
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from precoder.store.common import process_alive

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"

_LATENCY_BUCKETS_S = (
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60,
)  # fmt: skip

HTTP_REQUESTS = Counter(
    "precoder_http_requests_total",
    "HTTP requests answered, by method, route template and status",
    ["method", "route", "status"],
)
HTTP_LATENCY = Histogram(
    "precoder_http_request_duration_seconds",
    "HTTP request latency in the server, seconds, by method, route template and status",
    ["method", "route", "status"],
    buckets=_LATENCY_BUCKETS_S,
)
SOLVER_SECONDS = Histogram(
    "precoder_solver_compute_seconds",
    "Solver compute time (steering vector, solve, certificate), seconds, by method",
    ["method"],
    buckets=(0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, *_LATENCY_BUCKETS_S[4:]),
)
BASIS_LOADED = Gauge(
    "precoder_basis_loaded",
    "1 for the basis version a worker serves for an LER, 0 for versions it served before",
    ["ler_id", "version"],
    multiprocess_mode="liveall",
)
BASIS_REFUSED = Counter(
    "precoder_basis_refused_total",
    "Stored basis versions refused by a worker: their record failed its checks, by LER",
    ["ler_id"],
)
MULTIUSER_UNSERVED = Counter(
    "precoder_multiuser_unserved_users_total",
    "Users of POST /precoder/multiuser given no stream (inside the LER, in its shadow, "
    "inseparable from another user), by LER",
    ["ler_id"],
)
RUNTIME_BUILDS = Counter(
    "precoder_runtime_builds_total",
    "Builds of runtime LERs started by a worker, by where they ran (local, workers) and outcome "
    "(built, failed, abandoned, died)",
    ["where", "outcome"],
)
STORE_UP = Gauge(
    "precoder_store_up",
    "1 while the worker's last store poll succeeded, 0 otherwise",
    multiprocess_mode="liveall",
)
HEAVY_INFLIGHT = Gauge(
    "precoder_heavy_inflight",
    "Heavy solves running or waiting for a process, per worker",
    multiprocess_mode="liveall",
)


def render_metrics() -> tuple[bytes, str]:
    """Return ``(body, content_type)`` of the Prometheus text exposition."""
    directory = os.environ.get(MULTIPROC_ENV)
    if directory:
        _forget_dead_workers(directory)
        registry = CollectorRegistry()
        prometheus_multiprocess.MultiProcessCollector(registry)
        return generate_latest(registry), CONTENT_TYPE_LATEST
    return generate_latest(REGISTRY), CONTENT_TYPE_LATEST


def _forget_dead_workers(directory: str) -> None:
    """Drop the live gauges of the processes of ``directory`` that no longer exist (killed)."""
    for path in glob.glob(os.path.join(directory, "gauge_live*_*.db")):
        pid = os.path.basename(path)[: -len(".db")].rsplit("_", 1)[1]
        if pid.isdigit() and not process_alive(int(pid)):
            prometheus_multiprocess.mark_process_dead(int(pid), directory)


def mark_worker_dead() -> None:
    """Drop this process's live gauges from the multiprocess files (at worker shutdown)."""
    if os.environ.get(MULTIPROC_ENV):
        prometheus_multiprocess.mark_process_dead(os.getpid())


def note_basis_swap(ler_id: str, old_version: str | None, new_version: str | None) -> None:
    """Record that the worker serves ``new_version`` of ``ler_id``, not ``old_version``."""
    if old_version is not None:
        BASIS_LOADED.labels(ler_id, old_version).set(0)
    if new_version is not None:
        BASIS_LOADED.labels(ler_id, new_version).set(1)


class MetricsMiddleware:
    """Pure ASGI middleware: count and time every HTTP request by route template and status."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Run the request, then record its count and latency."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_and_note(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            labels = (scope.get("method", ""), template, str(status))
            HTTP_REQUESTS.labels(*labels).inc()
            HTTP_LATENCY.labels(*labels).observe(time.perf_counter() - start)
