"""The HTTP routes (docs/api.md): thin, they parse, call the engine and encode.

``POST /precoder`` and its method-implying siblings ``/precoder/optimal`` and
``/precoder/rzf`` are one endpoint function, registered once per method
(:data:`IMPLIED_METHOD_PATHS`); the method picks the solver in
``nearfield.solvers.SOLVERS`` (``POST /precoder/multiuser``: in
``nearfield.solvers.MULTIUSER_SOLVERS``, see :mod:`service.multiuser`). Errors
are raised, never built here (:mod:`service.errors` maps them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Awaitable, Callable, Mapping
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Body, Depends, Path, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.deps import EngineDep, JsonRoute, require_admin, require_api_key
from service.encoding import (
    BATCH_BINARY_DESCRIPTION,
    BINARY_HEADERS,
    MULTIUSER_BINARY_HEADERS,
    NPY,
    OCTET_STREAM,
    batch_binary,
    batch_json,
    json_response,
    multiuser_binary,
    multiuser_json,
    npy_response,
    precoder_binary,
    precoder_json,
    prefers,
)
from service.engine import Computed
from service.errors import ERROR_DESCRIPTIONS
from service.metrics import render_metrics
from service.multiuser import MultiuserRequest, MultiuserResponse, run_multiuser
from service.schemas import (
    BasisMetadata,
    BatchRequest,
    BatchResponse,
    ErrorResponse,
    Health,
    LerDetail,
    LerInfo,
    LersResponse,
    PrecoderRequest,
    PrecoderResponse,
    Readiness,
    implied_method_request,
)

#: Endpoints whose path implies the method (same body and response as POST /precoder).
IMPLIED_METHOD_PATHS: dict[str, str] = {"optimal": "/precoder/optimal", "rzf": "/precoder/rzf"}

#: Matrices GET /ler/{ler_id}/basis returns as .npy.
BasisMatrix = Literal["B", "S", "singular_values", "elements", "points"]
MATRICES: tuple[str, ...] = ("B", "S", "singular_values", "elements", "points")


def _errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: {"model": ErrorResponse, "description": ERROR_DESCRIPTIONS[s]} for s in statuses}


_AUTH = (401, 403)
_PRECODER_ERRORS = (*_AUTH, 404, 413, 422, 429, 501, 503, 504)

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

protected = APIRouter(route_class=JsonRoute, dependencies=[Depends(require_api_key)])
admin = APIRouter(route_class=JsonRoute, dependencies=[Depends(require_admin)], tags=["lers"])
health = APIRouter(route_class=JsonRoute, tags=["health"])


def _precoder_response(result: Computed, request: Request) -> Response:
    if prefers(request.headers.get("accept"), OCTET_STREAM):
        return precoder_binary(result)
    return json_response(precoder_json(result))


@protected.post(
    "/precoder",
    response_model=PrecoderResponse,
    responses={200: _BINARY_200, **_errors(*_PRECODER_ERRORS)},
    summary="Precoder for one user (DoSP, the real-time path)",
    operation_id="post_precoder",
    tags=["precoder"],
)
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

    async def endpoint(body: PrecoderRequest, engine: EngineDep, request: Request) -> Response:
        result = await engine.precoder(
            body.ler_id, body.user, body.threshold_db, body.method, implied_method=method
        )
        return _precoder_response(result, request)

    endpoint.__annotations__["body"] = body_model  # the body schema says which method
    endpoint.__doc__ = (
        f"Return the certified `{method}` precoder of one user; same body as POST /precoder "
        f"(`method` may be omitted; another value is refused). 501 while no `{method}` "
        f"solver is registered."
    )
    return endpoint


for _method, _path in IMPLIED_METHOD_PATHS.items():
    protected.add_api_route(
        _path,
        _implied_method_endpoint(_method),
        methods=["POST"],
        response_model=PrecoderResponse,
        responses={200: _BINARY_200, **_errors(*_PRECODER_ERRORS)},
        summary=f"Precoder for one user, method {_method}",
        operation_id=f"post_precoder_{_method.replace('-', '_')}",
        tags=["precoder"],
    )


@protected.post(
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
        **_errors(*_PRECODER_ERRORS),
    },
    summary="Precoders for many users of one LER",
    operation_id="post_precoder_batch",
    tags=["precoder"],
)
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


_MULTIUSER_200: dict[str, Any] = {
    "description": "The certified streams, one per user. JSON by default; with `Accept: "
    "application/octet-stream`, the K x N weights as raw little-endian complex128 (16 bytes "
    "each: real then imaginary float64), row k for user k in the order of `users`, each row "
    "in steering-vector order (numpy: `np.frombuffer(body, '<c16').reshape(K, N)` with K and "
    "N from X-Precoder-Users and X-Precoder-Elements), the metadata in the X-Precoder-* "
    "headers.",
    "content": {OCTET_STREAM: {"schema": {"type": "string", "format": "binary"}}},
    "headers": {
        name: {"description": f"(binary answer only) {text}", "schema": {"type": "string"}}
        for name, text in MULTIUSER_BINARY_HEADERS.items()
    },
}


@protected.post(
    "/precoder/multiuser",
    response_model=MultiuserResponse,
    responses={200: _MULTIUSER_200, **_errors(*_AUTH, 404, 413, 422, 501, 503)},
    summary="Precoders for K users served at once, the summed exposure under the limit",
    operation_id="post_precoder_multiuser",
    tags=["precoder"],
)
async def post_precoder_multiuser(
    body: MultiuserRequest, engine: EngineDep, request: Request
) -> Response:
    """Return one certified stream per user, all served at once by the LER's access point.

    `users` are in the LER's access-point unit, 2 to PRECODER_MAX_USERS (default 16) of
    them, no two at the same position. The streams add in power: the summed power of all
    streams on every LER sample stays at or below the threshold, and the total transmit
    power `sum_k ||w_k||^2` at or below 1. `dosp-zf` (default) cancels the interference
    (each user's `interference_db` at least 60 dB below its `user_power_db`) and gives
    every served user the same power, the largest it can; `dosp-rzf` trades interference
    (down to `min_sir_db` below each user's power) for power. A user that cannot be served
    (inside the LER, in its shadow, inseparable from another) gets a zero stream and a
    warning; the others are served.
    """
    result = await run_multiuser(engine, body)
    if prefers(request.headers.get("accept"), OCTET_STREAM):
        return multiuser_binary(result)
    return json_response(multiuser_json(result))


@protected.get(
    "/ler/{ler_id}/basis",
    response_model=BasisMetadata,
    responses={
        200: {
            "description": "The basis' metadata as JSON; with `Accept: application/x-npy`, "
            "the matrix named by `matrix` as a .npy file (`numpy.load(io.BytesIO(body))`): "
            "B (N x r complex128, orthonormal columns), S = B^H A (r x M complex128, M = F Q: "
            "the samples at each of the band's F frequencies, frequency-major; M = Q without a "
            "band), singular_values (float64), elements (N x 3, wavelengths), points (Q x 3, "
            "wavelengths).",
            "content": {NPY: {"schema": {"type": "string", "format": "binary"}}},
        },
        **_errors(*_AUTH, 404, 422, 503),
    },
    summary="Inspect the basis served for an LER",
    operation_id="get_ler_basis",
    tags=["lers"],
)
async def get_ler_basis(
    ler_id: str,
    engine: EngineDep,
    request: Request,
    matrix: Annotated[
        BasisMatrix, Query(description="matrix of a .npy answer (Accept: application/x-npy)")
    ] = "B",
) -> Response:
    """Return the metadata of the basis being served, or one of its matrices as .npy."""
    served = engine.served(ler_id)
    basis, info, site = served.basis, served.info, served.site
    if prefers(request.headers.get("accept"), NPY):
        arrays: dict[str, np.ndarray] = {
            "B": basis.B,
            "S": basis.S,
            "singular_values": basis.singular_values,
            "elements": basis.elements_wl,
            "points": basis.points_wl,
        }
        filename = f"{ler_id}-{served.version}-{matrix}.npy"
        return await run_in_threadpool(npy_response, arrays[matrix], filename)
    return json_response(
        {
            "ler_id": ler_id,
            "access_point": site.access_point_id,
            "unit": site.unit,
            "elements": basis.n_elements,
            "samples": basis.n_samples,
            "columns": basis.n_columns,
            "rank": basis.rank,
            "radio": site.describe_radio(),
            "power_scale": basis.power_scale,
            "threshold_db": site.threshold_db,
            "singular_values": basis.singular_values,
            "sigma_rel_threshold": basis.sigma_rel_threshold,
            "residual": basis.residual,
            "fingerprint": basis.fingerprint,
            "version": info.version,
            "created_at": info.created_at,
            "build_method": basis.method,
            "build": _build_info(info.metadata),
            "metadata": dict(info.metadata),
            "matrices": list(MATRICES),
        }
    )


def _build_info(metadata: Mapping[str, object]) -> dict[str, object] | None:
    """Return ``{host, pid, seconds}`` of a version: its ``build``, else its older flat keys."""
    build = metadata.get("build")
    if isinstance(build, dict) and {"host", "pid", "seconds"} <= build.keys():
        return {key: build[key] for key in ("host", "pid", "seconds")}
    if {"host", "pid", "build_seconds"} <= metadata.keys():
        return {
            "host": metadata["host"],
            "pid": metadata["pid"],
            "seconds": metadata["build_seconds"],
        }
    return None


@protected.get(
    "/lers",
    response_model=LersResponse,
    responses=_errors(*_AUTH),
    summary="Every LER (configured and runtime) and its basis status",
    operation_id="get_lers",
    tags=["lers"],
)
async def get_lers(engine: EngineDep) -> Response:
    """Return every LER, of the configuration file and defined at runtime (`source`), with
    the status of its basis in this worker."""
    states = engine.cache.states()
    lers = []
    for ler_id, site in engine.sites.items():
        state = states[ler_id]
        served = state.served
        lers.append(
            LerInfo(
                ler_id=ler_id,
                source="config" if ler_id in engine.cache.config_ids else "runtime",
                access_point=site.access_point_id,
                unit=site.unit,
                elements=site.n_elements,
                samples=site.n_samples,
                threshold_db=site.threshold_db,
                limit_w_per_m2=site.threshold_linear if site.absolute else None,
                radio=site.describe_radio(),
                warnings=list(site.warnings),
                status=state.status,
                basis_version=served.version if served else None,
                created_at=served.info.created_at if served else None,
                rank=served.basis.rank if served else None,
                message=state.message,
            ).model_dump()
        )
    return json_response({"lers": lers})


LerId = Annotated[
    str,
    Path(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$",
        description="the LER id: 1-64 letters, digits, '_', '.' or '-', starting with a letter "
        "or digit",
    ),
]

_LER_BODY_EXAMPLE = {
    "access_point": "ap-wall",
    "regions": [{"kind": "rectangle", "x": [2000, 2200], "y": [0, 200]}],
    "sampling_step": 5,
    "threshold_db": -80,
}


def _ler_view(request: Request, ler_id: str) -> dict[str, Any]:
    """Return GET /lers/{ler_id}'s answer (raises 404) with this worker's served version.

    A runtime LER is ``ready`` only once this worker serves its basis: one whose basis
    is in the store is loaded here at once (not at the next poll), so that a client
    polling until ``ready`` is served by the worker that said so; other workers load
    it within a poll.
    """
    cache = request.app.state.engine.cache

    def look() -> Any:
        state = cache.states().get(ler_id)
        served = state.served if state is not None else None
        return served, request.app.state.runtime.view(
            ler_id, served.version if served else None, state.message if state else ""
        )

    served, view = look()
    if (
        view.source == "runtime"
        and view.status == "ready"
        and (served is None or served.info.fingerprint != view.fingerprint)
    ):
        cache.load_now(ler_id)
        served, view = look()
        if served is None or served.info.fingerprint != view.fingerprint:
            view = dataclasses.replace(
                view,
                status="building",
                reason="built; this worker loads it at its next poll of the store",
            )
    return LerDetail(
        ler_id=view.ler_id,
        source=view.source,
        definition=dict(view.definition),
        fingerprint=view.fingerprint,
        status=view.status,
        progress=view.progress,
        reason=view.reason,
        basis_version=view.basis_version,
        updated_at=view.updated_at,
    ).model_dump()


@admin.put(
    "/lers/{ler_id}",
    status_code=202,
    response_model=LerDetail,
    responses=_errors(*_AUTH, 409, 413, 422),
    summary="Define (or redefine) an LER at runtime; its basis builds in the background",
    operation_id="put_ler",
)
def put_ler(
    ler_id: LerId,
    request: Request,
    body: Annotated[
        dict[str, Any],
        Body(
            description="one LER as in the configuration file's `lers` (docs/configuration.md): "
            "`access_point` (one of the configured ones), `regions`, `sampling_step`, "
            "`threshold_db` (or `limit_w_per_m2`), in the access point's unit",
            examples=[_LER_BODY_EXAMPLE],
        ),
    ],
) -> Response:
    """Store the LER in the store and build its basis in the background; answer 202 with
    its status.

    The body is checked as the configuration file's LERs are (422 naming each bad key).
    An LER of the configuration file cannot be replaced (409). The same definition again
    starts no new build. A different one is rebuilt; until its basis is current the
    previous one is served. A new LER answers POST /precoder with 503 `basis_not_built`
    (Retry-After) until its basis is built. Needs an admin key when API keys are set.
    """
    runtime = request.app.state.runtime
    site = runtime.check(ler_id, body)
    runtime.put(site)
    request.app.state.engine.cache.refresh()
    return json_response(_ler_view(request, ler_id), status_code=202)


@admin.get(
    "/lers/{ler_id}",
    response_model=LerDetail,
    responses=_errors(*_AUTH, 404, 422),
    summary="One LER's definition, source and build status",
    operation_id="get_ler",
)
def get_ler(ler_id: LerId, request: Request) -> Response:
    """Return the LER's definition, `source` (`config` or `runtime`) and status: `building`
    with a `progress` from 0 to 1, `ready`, or `failed` with the `reason`. Needs an admin
    key when API keys are set."""
    return json_response(_ler_view(request, ler_id))


@admin.delete(
    "/lers/{ler_id}",
    status_code=204,
    response_class=Response,
    responses={204: {"description": "deleted"}, **_errors(*_AUTH, 404, 409, 422)},
    summary="Delete a runtime LER and its bases",
    operation_id="delete_ler",
)
def delete_ler(ler_id: LerId, request: Request) -> Response:
    """Remove a runtime LER, its definition and every basis version; later requests for it
    get 404 (every worker within a poll). An LER of the configuration file answers 409.
    Needs an admin key when API keys are set."""
    request.app.state.runtime.delete(ler_id)
    request.app.state.engine.cache.refresh()
    return Response(status_code=204)


@protected.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {
            "description": "Prometheus text exposition format",
            "content": {"text/plain": {"schema": {"type": "string"}}},
        },
        **_errors(*_AUTH),
    },
    summary="Prometheus metrics",
    operation_id="get_metrics",
    tags=["health"],
)
async def get_metrics() -> Response:
    """Return the Prometheus metrics (every worker's, aggregated, with several workers)."""
    body, content_type = await run_in_threadpool(render_metrics)
    return Response(body, media_type=content_type)


@health.get(
    "/healthz",
    response_model=Health,
    summary="Liveness",
    operation_id="get_healthz",
)
async def get_healthz() -> Response:
    """Return 200 while the process answers."""
    return json_response({"status": "ok"})


@health.get(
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
    if not cache.store_ok:
        problems.insert(0, cache.store_message)
    body = {
        "status": "ready" if cache.ready else "not_ready",
        "store": "ok" if cache.store_ok else "unreachable",
        "lers": {ler_id: s.status for ler_id, s in states.items()},
        "problems": problems,
    }
    return json_response(body, status_code=200 if cache.ready else 503)
