"""The operator's view over HTTP: ``GET /ler/{ler_id}/pattern`` and ``GET /methods``.

``GET /ler/{ler_id}/pattern`` draws the received power ``P(r) = |w^H a(r)|^2``
of one user's precoder around the array, the LER and the user: the precoder is
the one ``POST /precoder`` returns for the same LER, user, method and
threshold (computed by the same :class:`~service.engine.Engine` call, so the
same ``w``), the map is evaluated by :mod:`nearfield.mapgrid` (exact FFT rows
for a linear array, the direct evaluation otherwise) and drawn by
:func:`service.render.render_power_map`. PNG by default, the grid as JSON with
``Accept: application/json``.

Decisions (also in the OpenAPI document):

- ``user`` may be omitted: the map is then drawn for a user beside the LER, one
  LER side away from its centre along the array's axis, towards the array's
  centre (on the paper's LER: (2250, -250)). A page can so show an LER before
  anyone has placed a user.
- The default window is the bounding box of the array, the LER and the user,
  grown on every side by 10 % of its longer side. Along the array's axis the
  grid step is rounded up to a multiple of the FFT's lattice (the window grows
  about its centre by at most 25 % for the default window, 5 % for one asked
  for): the answer gives the grid actually computed.
- The map is the horizontal slice through the user (``z`` of ``user``, 0 when it
  has two coordinates; the default user of a 3-D LER is at the LER's mid-height).
  The LER's shapes are outlined by their footprint (x, y).
- Powers are in the LER's unit: dB relative to MRT, or dBW/m^2 with spherical
  propagation (the colour bar says which).
- One map at a time per worker (:func:`_map_limiter`): a map takes a core for a
  few tenths of a second, and operators clicking must not take both cores from
  the real-time path. The map and the PNG are computed in a worker thread, off
  the event loop.
"""

from __future__ import annotations

import math
import time
from functools import partial
from typing import Annotated, Any

import anyio
import anyio.to_thread
import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from pydantic import BaseModel, Field
from starlette.responses import Response

from nearfield.geometry import Polygon, Prism
from nearfield.mapgrid import MAX_STEP_GROWTH, MapPlan, map_power, plan_map
from nearfield.units import linear_to_db_array
from precoder.config import LerSite
from service.deps import EngineDep, JsonRoute, require_api_key
from service.encoding import JSON, json_response, precoder_json, preferred
from service.engine import DEFAULT_METHOD, Computed, Engine
from service.errors import ERROR_DESCRIPTIONS, ApiError, InvalidRequest
from service.render import (
    MAX_HEIGHT,
    MAX_WIDTH,
    MIN_HEIGHT,
    MIN_WIDTH,
    fitted_height,
    render_power_map,
)
from service.schemas import (
    MAX_ABS_COORDINATE,
    MAX_THRESHOLD_DB,
    METHODS,
    MIN_THRESHOLD_DB,
    ErrorResponse,
    Method,
    PrecoderResponse,
)

PNG = "image/png"

#: Grid points per side: default and largest (a 500 x 500 map at most).
DEFAULT_POINTS = 400
MAX_POINTS = 500
#: Default image width, pixels (the height fits the window by default).
DEFAULT_WIDTH = 800
#: Largest direct evaluation, complex exponentials (N x nx x ny): about a second here.
MAX_DIRECT_EXPONENTIALS = 40_000_000
#: Margin of the default window, a fraction of its longer side.
DEFAULT_MARGIN = 0.1
#: Largest growth of the grid step along the array's axis for the default window.
DEFAULT_WINDOW_STEP_GROWTH = 0.25

#: A plain decimal number (no exponent) below MAX_ABS_COORDINATE in magnitude.
_NUMBER = r" *-?[0-9]{1,9}(\.[0-9]{1,12})? *"
USER_PATTERN = rf"^{_NUMBER},{_NUMBER}(,{_NUMBER})?$"
WINDOW_PATTERN = rf"^{_NUMBER},{_NUMBER},{_NUMBER},{_NUMBER}$"

router = APIRouter(route_class=JsonRoute, dependencies=[Depends(require_api_key)])


class MethodsResponse(BaseModel):
    """Answer of ``GET /methods``: the methods this server can run."""

    methods: list[str] = Field(description="methods of the API with a registered solver")
    default: str = Field(description="the method used when a request names none")
    heavy: list[str] = Field(
        description="methods run in the heavy-solver processes (seconds, not milliseconds)"
    )


class PatternResponse(BaseModel):
    """Answer of ``GET /ler/{ler_id}/pattern`` with ``Accept: application/json``."""

    ler_id: str
    method: str
    unit: str = Field(description="unit of every coordinate here: the LER's (wavelength or m)")
    user: list[float] = Field(description="the user position used, [x, y] or [x, y, z]")
    window: list[float] = Field(
        description="[x_min, x_max, y_min, y_max] of the grid points (pass it back as `window` "
        "for the same grid)"
    )
    extent: list[float] = Field(
        description="[x_min, x_max, y_min, y_max] of the grid's cells (half a step beyond the "
        "points): the map's axes limits in the PNG"
    )
    x: list[float] = Field(description="the nx grid x coordinates, increasing")
    y: list[float] = Field(description="the ny grid y coordinates, increasing")
    power_db: list[list[float]] = Field(
        description="ny rows of nx values: power_db[i][j] is P at (x[j], y[i]) on the "
        "horizontal slice through the user, dB relative to MRT, or dBW/m^2 with spherical "
        "propagation (>= -300)"
    )
    threshold_db: float = Field(description="the threshold the precoder was computed for, dB")
    path: str = Field(description="how the map was evaluated: `fft` (exact FFT rows) or `direct`")
    map_ms: float = Field(description="time to evaluate the map, ms")
    precoder: PrecoderResponse = Field(description="the precoder drawn, as POST /precoder")
    warnings: list[str] = Field(description="the precoder's warnings and the map's")


# --- parameters ----------------------------------------------------------------------------


def parse_numbers(name: str, text: str, counts: tuple[int, ...], form: str) -> tuple[float, ...]:
    """Return the comma-separated numbers of query parameter ``name``, or raise InvalidRequest."""
    shown = text[:64]
    parts = text.split(",", max(counts))  # a long list is refused without reading it all
    try:
        values = tuple(float(part) for part in parts) if len(parts) in counts else ()
    except ValueError:
        values = ()
    if len(values) != len(parts):
        raise InvalidRequest(f"{name} must be {form}, numbers separated by commas; got {shown!r}")
    if not all(math.isfinite(v) and abs(v) <= MAX_ABS_COORDINATE for v in values):
        raise InvalidRequest(
            f"{name}: every number must be finite and at most {MAX_ABS_COORDINATE:g} in "
            f"magnitude; got {shown!r}"
        )
    return values


def parse_window(text: str) -> tuple[float, float, float, float]:
    """Return ``(x_min, x_max, y_min, y_max)`` of ``window``, or raise InvalidRequest."""
    x0, x1, y0, y1 = parse_numbers("window", text, (4,), "x_min,x_max,y_min,y_max")
    if not (x0 < x1 and y0 < y1):
        raise InvalidRequest(f"window must have x_min < x_max and y_min < y_max; got {text[:64]!r}")
    return x0, x1, y0, y1


def default_user(site: LerSite) -> tuple[float, ...]:
    """Return a user beside the LER: one LER side from its centre along the array, towards it.

    In the LER's unit: ``(x, y)`` for an LER in the plane ``z = 0``, else ``(x, y, z)``
    at the LER's mid-height.
    """
    scale = site.wavelengths_per_unit
    bounds = site.region.bounds / scale
    (x0, x1), (y0, y1) = bounds[:2]
    elements = site.array.positions_wl[:, :2] / scale
    axis = int(np.argmax(np.ptp(elements, axis=0)))  # the array's longer direction
    centre = [(x0 + x1) / 2, (y0 + y1) / 2]
    side = (x1 - x0, y1 - y0)[axis]
    towards = float(np.sign(elements[:, axis].mean() - centre[axis])) or -1.0
    centre[axis] += towards * side
    if not bounds[2].any():
        return centre[0], centre[1]
    return centre[0], centre[1], float(bounds[2].mean())


def default_window(site: LerSite, user: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Return the bounding box of array, LER and user grown by 10 % of its longer side, unit."""
    scale = site.wavelengths_per_unit
    (x0, x1), (y0, y1) = site.region.bounds[:2] / scale
    points = np.vstack([site.array.positions_wl[:, :2] / scale, [[x0, y0], [x1, y1]], [user[:2]]])
    lo, hi = points.min(axis=0), points.max(axis=0)
    margin = DEFAULT_MARGIN * float(np.max(hi - lo))
    return (
        float(lo[0] - margin),
        float(hi[0] + margin),
        float(lo[1] - margin),
        float(hi[1] + margin),
    )


def _outlines(site: LerSite) -> list[np.ndarray]:
    """Return each shape of the LER as a closed outline (M, 2), in the LER's unit."""
    scale = site.wavelengths_per_unit
    outlines = []
    for shape in site.region.shapes:
        if isinstance(shape, Polygon | Prism):
            vertices = shape.vertices_wl[:, :2]
        else:  # a rectangle or a box, by its footprint
            (x0, x1), (y0, y1) = shape.bounds[:2]
            vertices = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        outlines.append(vertices / scale)
    return outlines


def _plan(
    site: LerSite, window: tuple[float, float, float, float], nx: int, ny: int, asked: bool
) -> MapPlan:
    """Return the map's plan (window in the LER's unit), or raise InvalidRequest if too costly."""
    scale = site.wavelengths_per_unit
    growth = MAX_STEP_GROWTH if asked else DEFAULT_WINDOW_STEP_GROWTH
    window_wl = (window[0] * scale, window[1] * scale, window[2] * scale, window[3] * scale)
    plan = plan_map(site.array.positions_wl, window_wl, nx, ny, max_step_growth=growth)
    if plan.path == "direct" and plan.direct_cost > MAX_DIRECT_EXPONENTIALS:
        most = int(math.sqrt(MAX_DIRECT_EXPONENTIALS / site.n_elements))
        raise InvalidRequest(
            f"nx, ny: a map of {nx} x {ny} points needs the direct evaluation here (the array is "
            f"not a linear array on a lattice, or the window is too small or too large for the "
            f"FFT rows): N x nx x ny = {plan.direct_cost} exponentials, more than "
            f"{MAX_DIRECT_EXPONENTIALS}; ask for at most about {most} x {most} points"
        )
    return plan


def _map_limiter(request: Request) -> anyio.CapacityLimiter:
    """Return this worker's limiter of maps computed at once (one)."""
    state = request.app.state
    limiter = getattr(state, "pattern_limiter", None)
    if limiter is None:  # created on the event loop, on first use
        limiter = state.pattern_limiter = anyio.CapacityLimiter(1)
    return limiter


# --- the map ---------------------------------------------------------------------------------


def _csv(values: Any) -> str:
    return ",".join(repr(float(v)) for v in values)


def _draw(
    result: Computed,
    plan: MapPlan,
    user: tuple[float, ...],
    want_json: bool,
    width: int,
    height: int | None,
    workers: int,
    precoder_ms: float,
) -> Response:
    """Evaluate the map of ``result``'s ``w`` and return it as PNG or JSON (a worker thread)."""
    site = result.served.site
    scale = site.wavelengths_per_unit
    precoder = result.precoder
    start = time.perf_counter()
    z_wl = (user[2] if len(user) == 3 else 0.0) * scale
    power = map_power(precoder.weights, site.radio, plan, z_wl=z_wl, workers=workers)
    power_db = linear_to_db_array(power)
    map_ms = (time.perf_counter() - start) * 1e3
    xs, ys = plan.x_wl / scale, plan.y_wl / scale
    half_x, half_y = (xs[1] - xs[0]) / 2, (ys[1] - ys[0]) / 2
    extent = (xs[0] - half_x, xs[-1] + half_x, ys[0] - half_y, ys[-1] + half_y)
    window = (xs[0], xs[-1], ys[0], ys[-1])
    warnings = list(result.warnings)
    if want_json:
        return json_response(
            {
                "ler_id": site.ler_id,
                "method": precoder.method,
                "unit": site.unit,
                "user": list(user),
                "window": [float(v) for v in window],
                "extent": [float(v) for v in extent],
                "x": xs,
                "y": ys,
                "power_db": power_db,
                "threshold_db": result.threshold_db,
                "path": plan.path,
                "map_ms": map_ms,
                "precoder": precoder_json(result),
                "warnings": warnings,
            }
        )
    start = time.perf_counter()
    height = height if height is not None else fitted_height(width, extent)
    k = "" if precoder.k is None else f", k = {precoder.k}"
    db = "dBW/m^2" if site.absolute else "dB"
    where = ", ".join(f"{v:g}" for v in user)
    title = (
        f"{site.ler_id}: {precoder.method} for the user at ({where}) {site.unit}\nuser "
        f"{result.user_power_db:.2f} {db}, max LER {result.max_ler_power_db:.2f} {db} "
        f"(t = {result.threshold_db:g} {db}){k}"
    )
    rendered = render_power_map(
        power_db,
        extent,
        width=width,
        height=height,
        outlines=_outlines(site),
        elements=site.array.positions_wl[:, :2] / scale,
        user=(user[0], user[1]),
        threshold_db=result.threshold_db,
        title=title,
        unit=site.unit,
        colorbar_label="power density, dBW/m^2" if site.absolute else "P(r), dB relative to MRT",
    )
    render_ms = (time.perf_counter() - start) * 1e3
    box = rendered.axes
    headers = {
        "X-Pattern-Extent": _csv(extent),
        "X-Pattern-Axes": _csv((box.left, box.top, box.width, box.height)),
        "X-Pattern-Window": _csv(window),
        "X-Pattern-User": _csv(user),
        "X-Pattern-Path": plan.path,
        "Server-Timing": f"precoder;dur={precoder_ms:.3f}, map;dur={map_ms:.3f}, "
        f"render;dur={render_ms:.3f}",
        "Cache-Control": "no-store",
    }
    return Response(rendered.png, media_type=PNG, headers=headers)


def _errors(*statuses: int) -> dict[int | str, dict[str, Any]]:
    return {s: {"model": ErrorResponse, "description": ERROR_DESCRIPTIONS[s]} for s in statuses}


_PNG_HEADERS: dict[str, str] = {
    "X-Pattern-Extent": "x_min,x_max,y_min,y_max of the map's axes (its cells' edges), in the "
    "LER's unit",
    "X-Pattern-Axes": "left,top,width,height of the map's axes in the PNG, pixels from its "
    "top-left corner: a pixel (px, py) is x = x_min + (px - left) / width * (x_max - x_min), "
    "y = y_max - (py - top) / height * (y_max - y_min)",
    "X-Pattern-Window": "x_min,x_max,y_min,y_max of the grid points (pass it back as `window`)",
    "X-Pattern-User": "the user position drawn, x,y or x,y,z",
    "X-Pattern-Path": "fft or direct: how the map was evaluated",
    "Server-Timing": "precoder, map and render durations, ms",
}

PATTERN_DESCRIPTION = f"""\
Return the received power map P(r) = |w^H a(r)|^2 of one user's precoder.

The precoder is the one POST /precoder returns for the same LER, user, `method` and
`threshold_db`. The map covers `window` (default: the bounding box of the array, the LER
and the user, grown by 10 % of its longer side on every side) with `nx` x `ny` points. Along
the array's axis the step is rounded up so that the exact FFT evaluation applies (the window
then grows about its centre by at most 5 % when asked for, 25 % by default); the answer
gives the grid computed. At most {MAX_POINTS} x {MAX_POINTS} points; where the exact FFT rows do
not apply (an array that is not a linear array on a lattice), N x nx x ny must stay within
{MAX_DIRECT_EXPONENTIALS} (422 otherwise).

The map is the horizontal slice through the user (z of `user`, 0 with two coordinates).
PNG by default: the map in dB relative to MRT (dBW/m^2 with spherical propagation) with
the LER outlined by its footprint, the array (white dots)
and the user (red cross) drawn, the threshold marked in red on the colour bar; the headers
give the axes' box and its extent, to turn a pixel into a position. `Accept:
application/json` gives the grid itself and the precoder. Without `user`, the map is drawn
for a user beside the LER: one LER side from its centre along the array's axis, towards the
array's centre. Schema-valid queries refused: a `window` whose minimum is not below its
maximum and a direct map over its limit (422 `invalid_request`), a looser `threshold_db`
(422 `threshold_too_loose`).
"""


@router.get(
    "/ler/{ler_id}/pattern",
    response_model=PatternResponse,
    responses={
        200: {
            "description": "The map: PNG by default, JSON with `Accept: application/json`.",
            "content": {PNG: {"schema": {"type": "string", "format": "binary"}}},
            "headers": {
                name: {"description": f"(PNG answer only) {text}", "schema": {"type": "string"}}
                for name, text in _PNG_HEADERS.items()
            },
        },
        **_errors(401, 403, 404, 422, 429, 501, 503, 504),
    },
    summary="Received power map of one user's precoder (PNG or JSON)",
    description=PATTERN_DESCRIPTION,
    operation_id="get_ler_pattern",
    tags=["operator"],
)
async def get_ler_pattern(
    ler_id: str,
    engine: EngineDep,
    request: Request,
    user: Annotated[
        str | None,
        Query(
            description="x,y or x,y,z in the LER's unit (the map is the horizontal slice "
            "through it); default: a user beside the LER (see above)",
            json_schema_extra={"pattern": USER_PATTERN},
            examples=["2200,-200"],
        ),
    ] = None,
    method: Annotated[
        Method | None, Query(description=f"solver; default `{DEFAULT_METHOD}`")
    ] = None,
    threshold_db: Annotated[
        float | None,
        Query(
            ge=MIN_THRESHOLD_DB,
            le=MAX_THRESHOLD_DB,
            allow_inf_nan=False,
            description="dB relative to MRT (or to 1 W/m^2 with spherical propagation); "
            "default the LER's, which it may only make stricter",
        ),
    ] = None,
    window: Annotated[
        str | None,
        Query(
            description="x_min,x_max,y_min,y_max in the LER's unit, x_min < x_max and "
            "y_min < y_max; default: around the array, the LER and the user",
            json_schema_extra={"pattern": WINDOW_PATTERN},
            examples=["-250,2750,-550,800"],
        ),
    ] = None,
    nx: Annotated[int, Query(ge=2, le=MAX_POINTS, description="grid points along x")] = (
        DEFAULT_POINTS
    ),
    ny: Annotated[int, Query(ge=2, le=MAX_POINTS, description="grid points along y")] = (
        DEFAULT_POINTS
    ),
    width: Annotated[
        int, Query(ge=MIN_WIDTH, le=MAX_WIDTH, description="PNG width, pixels")
    ] = DEFAULT_WIDTH,
    height: Annotated[
        int | None,
        Query(
            ge=MIN_HEIGHT,
            le=MAX_HEIGHT,
            description="PNG height, pixels; default: the map fills the width at equal x and y "
            "scales",
        ),
    ] = None,
) -> Response:
    """Return the received power map of one user's precoder (PNG, or JSON on request)."""
    site = engine.site(ler_id)
    position = parse_numbers("user", user, (2, 3), "x,y or x,y,z") if user is not None else None
    position = position if position is not None else default_user(site)
    asked = window is not None
    bounds = parse_window(window) if window is not None else default_window(site, position)
    plan = _plan(site, bounds, nx, ny, asked)
    start = time.perf_counter()
    result = await engine.precoder(ler_id, list(position), threshold_db, method)
    precoder_ms = (time.perf_counter() - start) * 1e3
    want_json = preferred(request.headers.get("accept"), (PNG, JSON)) == JSON
    draw = partial(
        _draw,
        result,
        plan,
        position,
        want_json,
        width,
        height,
        engine.batch_threads,
        precoder_ms,
    )
    return await anyio.to_thread.run_sync(draw, limiter=_map_limiter(request))


def _runs(engine: Engine, method: str) -> bool:
    """Return whether ``engine`` runs ``method`` (the precoder endpoints' own check)."""
    try:
        engine.method(None, method)
    except ApiError:
        return False
    return True


@router.get(
    "/methods",
    response_model=MethodsResponse,
    responses=_errors(401, 403),
    summary="The methods this server can run",
    operation_id="get_methods",
    tags=["operator"],
)
async def get_methods(engine: EngineDep) -> Response:
    """Return the methods of the API that have a solver here, the default and the heavy ones."""
    methods = [m for m in METHODS if _runs(engine, m)]
    heavy = [m for m in methods if m in engine.heavy_methods]
    return json_response({"methods": methods, "default": DEFAULT_METHOD, "heavy": heavy})
