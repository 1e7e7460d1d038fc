"""Health: ``GET /healthz`` (alive), ``GET /readyz`` (store and bases), ``GET /metrics``."""

from __future__ import annotations

from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.deps import EngineDep
from service.encoding import (
    json_response,
)
from service.metrics import render_metrics
from service.routes.common import (
    AUTH,
    errors,
    open_router,
    protected_router,
)
from service.schemas import (
    Health,
    Readiness,
)

router = open_router(tags=["health"])
metrics_router = protected_router(tags=["health"])


@metrics_router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {
            "description": "Prometheus text exposition format",
            "content": {"text/plain": {"schema": {"type": "string"}}},
        },
        **errors(*AUTH),
    },
    summary="Prometheus metrics",
    operation_id="get_metrics",
    tags=["health"],
)
async def get_metrics() -> Response:
    """Return the Prometheus metrics (every worker's, aggregated, with several workers)."""
    body, content_type = await run_in_threadpool(render_metrics)
    return Response(body, media_type=content_type)


@router.get(
    "/healthz",
    response_model=Health,
    summary="Liveness",
    operation_id="get_healthz",
)
async def get_healthz() -> Response:
    """Return 200 while the process answers."""
    return json_response({"status": "ok"})


@router.get(
    "/readyz",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "store unreachable or a basis missing"}},
    summary="Readiness: store reachable and every LER's basis loaded",
    operation_id="get_readyz",
)
async def get_readyz(engine: EngineDep) -> Response:
    """Return 200 when the store answers and every LER's basis is served, else 503."""
    cache = engine.cache
    states = cache.states()
    problems = [f"{ler_id}: {s.message}" for ler_id, s in states.items() if s.status != "ready"]
    problems += [f"{ler_id}: {s.message}" for ler_id, s in states.items() if s.store_lost]
    if not cache.store_ok:
        problems.insert(0, cache.store_message)
    body = {
        "status": "ready" if cache.ready else "not_ready",
        "store": "ok" if cache.store_ok else "unreachable",
        "lers": {ler_id: s.status for ler_id, s in states.items()},
        "problems": problems,
    }
    return json_response(body, status_code=200 if cache.ready else 503)
