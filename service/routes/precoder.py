"""``POST /precoder`` (and ``/precoder/optimal``, ``/precoder/rzf``) and ``POST /precoder/batch``.

``POST /precoder`` and its method-implying siblings are one endpoint function,
registered once per method (:data:`IMPLIED_METHOD_PATHS`); the method picks the
solver in ``nearfield.solvers.METHODS``. Routes parse, call the engine's one
pipeline and encode; errors are raised, never built here (:mod:`service.errors`
maps them).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.deps import EngineDep, direct_call
from service.encoding import (
    BATCH_BINARY_DESCRIPTION,
    BINARY_HEADERS,
    OCTET_STREAM,
    batch_binary,
    batch_json,
    json_response,
    precoder_binary,
    precoder_json,
    prefers,
)
from service.engine import Computed
from service.routes.common import (
    PRECODER_ERRORS,
    errors,
    protected_router,
)
from service.schemas import (
    BatchRequest,
    BatchResponse,
    PrecoderRequest,
    PrecoderResponse,
    implied_method_request,
)

#: Endpoints whose path implies the method (same body and response as POST /precoder).
IMPLIED_METHOD_PATHS: dict[str, str] = {"optimal": "/precoder/optimal", "rzf": "/precoder/rzf"}

_BINARY_200: dict[str, Any] = {
    "description": "The certified precoder. JSON by default; with `Accept: "
    "application/octet-stream`, the N weights as raw little-endian complex128 (16 bytes each: "
    "real then imaginary float64, steering-vector order; numpy: "
    "`np.frombuffer(body, '<c16')`) with the metadata in the X-Precoder-* headers.",
    "content": {OCTET_STREAM: {"schema": {"type": "string", "format": "binary"}}},
    "headers": {
        name: {"description": f"(binary answer only) {text}", "schema": {"type": "string"}}
        for name, text in BINARY_HEADERS.items()
    },
}

router = protected_router(tags=["precoder"])


def _precoder_response(result: Computed, request: Request) -> Response:
    if prefers(request.headers.get("accept"), OCTET_STREAM):
        return precoder_binary(result)
    return json_response(precoder_json(result))


@router.post(
    "/precoder",
    response_model=PrecoderResponse,
    responses={200: _BINARY_200, **errors(*PRECODER_ERRORS)},
    summary="Precoder for one user (DoSP, the real-time path)",
    operation_id="post_precoder",
    tags=["precoder"],
)
@direct_call
async def post_precoder(body: PrecoderRequest, engine: EngineDep, request: Request) -> Response:
    """Return the certified precoder of one user of an LER.

    `user` is in the LER's access-point unit. `method` defaults to `dosp`;
    `dosp-exhaustive` gives the smallest feasible k over all k (never less
    user power); `rzf` and `optimal` are also accepted here, and `auto`: the
    best certified precoder found within the real-time budget (DoSP, RZF and
    a refinement; `details.chosen` says which, `details.gap_db_bound` how far
    below the best possible user power it can be; docs/auto.md). A threshold
    above the LER's configured one is refused (422).
    """
    result = await engine.precoder(body.ler_id, body.user, body.threshold_db, body.method)
    return _precoder_response(result, request)


def _implied_method_endpoint(method: str) -> Callable[..., Awaitable[Response]]:
    body_model = implied_method_request(method)

    @direct_call
    async def endpoint(body: PrecoderRequest, engine: EngineDep, request: Request) -> Response:
        result = await engine.precoder(
            body.ler_id, body.user, body.threshold_db, body.method, implied_method=method
        )
        return _precoder_response(result, request)

    endpoint.__annotations__["body"] = body_model  # the body schema says which method
    endpoint.__doc__ = (
        f"Return the certified `{method}` precoder of one user; same body as POST /precoder "
        f"(`method` may be omitted; another value is refused)."
    )
    return endpoint


for _method, _path in IMPLIED_METHOD_PATHS.items():
    router.add_api_route(
        _path,
        _implied_method_endpoint(_method),
        methods=["POST"],
        response_model=PrecoderResponse,
        responses={200: _BINARY_200, **errors(*PRECODER_ERRORS)},
        summary=f"Precoder for one user, method {_method}",
        operation_id=f"post_precoder_{_method.replace('-', '_')}",
        tags=["precoder"],
    )


@router.post(
    "/precoder/batch",
    response_model=BatchResponse,
    responses={
        200: {
            "description": "One certified precoder per user, in order. JSON by default. "
            + BATCH_BINARY_DESCRIPTION,
            "content": {OCTET_STREAM: {"schema": {"type": "string", "format": "binary"}}},
            "headers": {
                "X-Precoder-Format": {
                    "description": "(binary answer only) `batch-v1`, the framing described here",
                    "schema": {"type": "string"},
                }
            },
        },
        **errors(*PRECODER_ERRORS),
    },
    summary="Precoders for many users of one LER",
    operation_id="post_precoder_batch",
    tags=["precoder"],
)
@direct_call
async def post_precoder_batch(body: BatchRequest, engine: EngineDep, request: Request) -> Response:
    """Return one certified precoder per user, in order, all from one basis version.

    At most PRECODER_MAX_BATCH users (default 1000; 422 above). JSON by default;
    `Accept: application/octet-stream` gives the framed binary form.
    """
    results = await engine.batch(body.ler_id, body.users, body.threshold_db, body.method)
    summary = {
        "ler_id": body.ler_id,
        "method": results[0].precoder.method,
        "basis_version": results[0].served.version,
        "compute_ms": sum(r.compute_ms for r in results),
    }
    if prefers(request.headers.get("accept"), OCTET_STREAM):
        return await run_in_threadpool(batch_binary, summary, results)
    return batch_json(summary, results)  # streamed: encoded piece by piece as it is sent
