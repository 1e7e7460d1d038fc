"""The app factory: :func:`create_app` builds the FastAPI app; its lifespan opens the store.

At startup the lifespan loads the configuration, opens the store, loads the
current basis of every configured and runtime LER (:mod:`service.runtime`; the
first poll starts the builds a runtime LER needs; an LER without one answers 409
``basis_not_built`` until it is written), starts the reloader thread and prepares the
heavy-solver pool, the sampler of runtime definitions (:mod:`service.sampler`) and the
painter of the pattern maps (:mod:`service.painter`), whose processes start on first use; at
shutdown it stops and closes them. The OpenAPI
document does not depend on the settings, so ``openapi.yaml`` is the same
for every deployment.
"""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool
from threadpoolctl import threadpool_limits

from precoder.config import load_config, resolve_lers
from precoder.store import open_store
from service import limits, metrics
from service.cache import BasisCache
from service.engine import Engine
from service.errors import install_error_handlers
from service.heavy import HeavyPool
from service.limits import BodySizeLimitMiddleware
from service.painter import Painter
from service.routes import install_routes
from service.runtime import RuntimeLers
from service.sampler import Sampler
from service.settings import Settings

log = logging.getLogger("service")

API_VERSION = "1.0.0"

DESCRIPTION = """\
Real-time near-field precoder with low exposure regions (DoSP), after Defraigne et al.

Every weight vector returned is certified against the LER's sample points before it
leaves: the power on every sample stays at or below the threshold. A solver's `w` that
would exceed it is never returned: it is scaled down by sqrt(t / max) (direction kept;
`scale` < 1 and a warning say so); non-finite weights are replaced by zeros (a warning).
No request can loosen an LER's threshold: a `threshold_db` above the LER's is refused
(422 `threshold_too_loose`).

* Positions are `[x, y]` or `[x, y, z]` in the access point's unit of the LER (`unit` in
  `GET /lers`); `[x, y]` means z = 0. Powers are dB relative to MRT, or dBW/m^2 for an LER
  whose access point uses spherical propagation (`radio.power_unit` in `GET /lers`).
* The examples (`ler_id` `room-a`, user `[2200, -200]`) are for `config/paper.yaml`, the
  paper's scenario; with another configuration use its LER ids and positions.
* Weights are JSON `{"re": [...], "im": [...]}` by default; `Accept: application/octet-stream`
  gives raw little-endian complex128 with the metadata in `X-Precoder-*` headers.
* Errors are `{"error": {"code": "...", "message": "..."}}`. Bodies must be JSON
  (`Content-Type: application/json`); unknown body fields and query parameters are refused
  (422).
* When the server sets `PRECODER_API_KEYS`, every route but `/healthz` and `/readyz` needs
  a valid `X-API-Key` header (401 missing, 403 wrong).
* Limits (server settings): `PRECODER_MAX_BODY_BYTES` (default 1 MiB, 413),
  `PRECODER_MAX_HEADER_BYTES` (request line and headers, default 32 KiB, 431, answered by the
  HTTP layer), `PRECODER_MAX_BATCH` (default 1000 users, 422), `PRECODER_HEAVY_TIMEOUT_S`
  (default 60 s, 504), `PRECODER_HEAVY_CONCURRENCY` (default 1 heavy solve at a time per
  worker) and `PRECODER_HEAVY_QUEUE` (default 8 waiting, 429).
"""


def _document_optional_api_key(app: FastAPI) -> None:
    """Make the X-API-Key requirement optional in the OpenAPI document.

    Keys are needed only when PRECODER_API_KEYS is set, so each protected
    operation lists "no security" (``{}``) as an alternative, as OpenAPI
    spells an optional requirement.
    """
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = generate()
            for path_item in schema.get("paths", {}).values():
                for operation in path_item.values():
                    if operation.get("security"):
                        operation["security"] = [{}, *operation["security"]]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def create_app(settings: Settings | None = None) -> FastAPI:
    """Return the service's FastAPI app (settings from ``PRECODER_*`` env vars by default)."""
    settings = settings if settings is not None else Settings()  # type: ignore[call-arg]

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Undone at shutdown: an app built in a test process must not change its BLAS threads.
        blas_limits = threadpool_limits(settings.blas_threads)
        config = load_config(settings.config)
        sites = resolve_lers(config)
        store = open_store(settings.store)
        sampler = Sampler(retry_after_s=settings.retry_after_s)
        painter = Painter(retry_after_s=settings.retry_after_s)
        runtime = RuntimeLers(
            config,
            sites,
            str(settings.config),
            store,
            settings.store,
            settings.build_host_slots,
            sampler,
            max_lers=settings.max_runtime_lers,
            max_columns=settings.max_runtime_columns,
        )
        cache = BasisCache(sites, store, settings.poll_interval_s, runtime)
        heavy = HeavyPool(
            settings.heavy_concurrency,
            settings.heavy_timeout_s,
            settings.heavy_queue,
            settings.blas_threads,
        )
        await run_in_threadpool(cache.refresh)
        cache.start()
        app.state.engine = Engine(settings, cache, heavy)
        app.state.runtime = runtime
        app.state.painter = painter
        states = ", ".join(f"{k}: {s.status}" for k, s in cache.states().items())
        log.info("serving %s from %s (%s)", settings.config, settings.store, states)
        # What start-up made (modules, routes, compiled kernels, the first bases: about 230,000
        # objects) lives as long as the worker: frozen, the garbage collector's full
        # collections no longer go through it, and they stop pausing every request of the
        # worker (they come every hundred batches or so; docs/performance.md). Objects frozen
        # are still freed by reference counting (a replaced basis is); unfrozen at shutdown.
        # No collection first: it would cost a test process a fifth of a second an app, and
        # start-up's own cyclic garbage is small and kept only until then.
        gc.freeze()
        try:
            yield
        finally:
            gc.unfreeze()
            cache.stop()
            await run_in_threadpool(heavy.close)
            await run_in_threadpool(sampler.close)
            await run_in_threadpool(painter.close)
            store.close()
            metrics.mark_worker_dead()
            blas_limits.restore_original_limits()

    app = FastAPI(
        title="ler-precoder",
        version=API_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served offline by install_ui, as the operator's page
        redoc_url=None,  # ReDoc loads from a CDN: not served
    )
    app.state.settings = settings
    app.state.api_keys = frozenset(k.encode() for k in settings.api_key_set)
    app.state.admin_keys = frozenset(k.encode() for k in settings.admin_key_set)
    _document_optional_api_key(app)
    install_error_handlers(app)
    install_routes(app)
    # The last added middleware runs first: metrics see every answer, 413s included.
    app.add_middleware(
        BodySizeLimitMiddleware,
        max_body_bytes=settings.max_body_bytes,
        read_timeout_s=settings.read_timeout_s,
    )
    limits.configure(settings.read_timeout_s)  # the heads this worker's server reads
    app.add_middleware(metrics.MetricsMiddleware)
    return app
