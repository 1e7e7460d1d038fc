"""The LERs: ``GET /lers``, ``GET /ler/{ler_id}/basis``, ``PUT/GET/DELETE /lers/{ler_id}``."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import Body, Path, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from nearfield.solvers.hardware import floor_report
from service.deps import EngineDep
from service.encoding import (
    NPY,
    json_response,
    npy_response,
    prefers,
)
from service.routes.common import (
    AUTH,
    admin_router,
    errors,
    protected_router,
)
from service.schemas import (
    BasisMetadata,
    LerDetail,
    LerInfo,
    LersResponse,
)

#: Matrices GET /ler/{ler_id}/basis returns as .npy.
BasisMatrix = Literal["B", "S", "singular_values", "elements", "points"]
MATRICES: tuple[str, ...] = ("B", "S", "singular_values", "elements", "points")


router = protected_router(tags=["lers"])
admin = admin_router(tags=["lers"])


@router.get(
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
        **errors(*AUTH, 404, 409, 422, 503),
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
    floor_db, floor_note = floor_report(basis, site.threshold_db)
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
            "calibration_floor_db": floor_db,
            "warnings": [floor_note] if floor_note else [],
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


@router.get(
    "/lers",
    response_model=LersResponse,
    responses=errors(*AUTH),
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
        floor_db, floor_note = (
            floor_report(served.basis, site.threshold_db) if served else (None, None)
        )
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
                warnings=[*site.warnings, *([floor_note] if floor_note else [])],
                calibration_floor_db=floor_db,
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
    responses=errors(*AUTH, 409, 413, 422),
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
            # The keys every LER needs (the configuration's checks do the rest, 422 naming
            # each bad key), so that a client generated from the document knows them.
            json_schema_extra={
                "required": ["access_point", "regions", "sampling_step"],
                "properties": {
                    "access_point": {"type": "string"},
                    "regions": {"type": "array", "minItems": 1, "items": {"type": "object"}},
                    "sampling_step": {"type": "number", "exclusiveMinimum": 0},
                    "threshold_db": {"anyOf": [{"type": "number"}, {"type": "null"}]},
                    "limit_w_per_m2": {
                        "anyOf": [{"type": "number", "exclusiveMinimum": 0}, {"type": "null"}]
                    },
                },
            },
        ),
    ],
) -> Response:
    """Store the LER in the store and build its basis in the background; answer 202 with
    its status.

    The body is checked as the configuration file's LERs are (422 naming each bad key).
    An LER of the configuration file cannot be replaced (409). The same definition again
    starts no new build. A different one is rebuilt; until its basis is current the
    previous one is served. A new LER answers POST /precoder with 409 `basis_not_built`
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
    responses=errors(*AUTH, 404, 422),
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
    responses={204: {"description": "deleted"}, **errors(*AUTH, 404, 409, 422)},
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
