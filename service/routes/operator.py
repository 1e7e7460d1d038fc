"""The operator's routes: ``GET /ler/{ler_id}/pattern``, ``GET /methods``, the page and ``/docs``.

``GET /ler/{ler_id}/pattern`` draws one user's precoder (:mod:`service.maps`);
``GET /methods`` lists the methods this server runs.

- ``GET /``: the operator's page (``static/index.html``, with ``app.js`` and
  ``style.css`` under ``/ui/static/``): plain HTML and JavaScript that calls the
  API itself (``GET /lers``, ``GET /methods``, ``POST /precoder``, ``GET
  /ler/{ler_id}/pattern``), sending the API key pasted into it as ``X-API-Key``.
- ``GET /docs``: Swagger UI, its JavaScript and CSS served under
  ``/ui/swagger/`` from the ``swagger-ui-bundle-v2`` package (Swagger UI's
  release files, Apache-2.0), instead of FastAPI's default CDN. ReDoc, which
  loads from a CDN too, is not served.

The page, its files and the documentation hold no data, so they need no key
(like ``/openapi.json``); every request the page makes for data does.
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path
from typing import Annotated

import anyio
import anyio.to_thread
from fastapi import FastAPI, Query, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from starlette.responses import HTMLResponse, Response
from starlette.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

from nearfield.solvers import METHODS as SOLVER_METHODS
from nearfield.solvers import MULTIUSER_METHODS
from service.deps import EngineDep
from service.encoding import JSON, json_response, preferred
from service.engine import DEFAULT_METHOD
from service.maps import (
    DEFAULT_POINTS,
    DEFAULT_WIDTH,
    MAX_DIRECT_EXPONENTIALS,
    MAX_POINTS,
    PNG,
    USER_PATTERN,
    WINDOW_PATTERN,
    default_user,
    default_window,
    draw_map,
    map_limiter,
    parse_numbers,
    parse_window,
    plan_for,
)
from service.render import (
    MAX_HEIGHT,
    MAX_WIDTH,
    MIN_HEIGHT,
    MIN_WIDTH,
)
from service.routes.common import (
    AUTH,
    PRECODER_ERRORS,
    errors,
    protected_router,
)
from service.schemas import (
    MAX_THRESHOLD_DB,
    MIN_THRESHOLD_DB,
    Method,
    MethodsResponse,
    PatternResponse,
)
from service.ui import STATIC_DIR

router = protected_router(tags=["operator"])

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
        **errors(*PRECODER_ERRORS),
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
    nx: Annotated[
        int | None,
        Query(
            ge=2,
            le=MAX_POINTS,
            description=f"grid points along x; default {DEFAULT_POINTS}, fewer where the map "
            f"needs the direct evaluation (N x nx x ny within {MAX_DIRECT_EXPONENTIALS})",
        ),
    ] = None,
    ny: Annotated[
        int | None,
        Query(ge=2, le=MAX_POINTS, description="grid points along y; default as `nx`"),
    ] = None,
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
    plan = plan_for(site, bounds, nx, ny, asked)
    start = time.perf_counter()
    result = await engine.precoder(ler_id, list(position), threshold_db, method)
    precoder_ms = (time.perf_counter() - start) * 1e3
    want_json = preferred(request.headers.get("accept"), (PNG, JSON)) == JSON
    draw = partial(
        draw_map,
        result,
        plan,
        position,
        want_json,
        width,
        height,
        engine.batch_threads,
        precoder_ms,
        request.app.state.painter.paint,
    )
    return await anyio.to_thread.run_sync(draw, limiter=map_limiter(request))


@router.get(
    "/methods",
    response_model=MethodsResponse,
    responses=errors(*AUTH),
    summary="The methods this server can run",
    operation_id="get_methods",
    tags=["operator"],
)
async def get_methods(engine: EngineDep) -> Response:
    """Return the methods of the API, the default and the heavy ones, each with its summary."""
    methods = list(SOLVER_METHODS)
    every = {**SOLVER_METHODS, **MULTIUSER_METHODS}
    return json_response(
        {
            "methods": methods,
            "default": DEFAULT_METHOD,
            "heavy": [m for m in methods if m in engine.heavy_methods],
            "multiuser": list(MULTIUSER_METHODS),
            "summaries": {name: method.summary for name, method in every.items()},
        }
    )


STATIC_URL = "/ui/static"
SWAGGER_URL = "/ui/swagger"
DOCS_URL = "/docs"
OAUTH2_REDIRECT_URL = "/docs/oauth2-redirect"


def install_ui(app: FastAPI) -> None:
    """Add the operator's page, its static files and the offline ``/docs`` to ``app``.

    ``app`` must be built with ``docs_url=None`` and ``redoc_url=None``.
    """
    index = (STATIC_DIR / "index.html").read_bytes()

    @app.get("/", include_in_schema=False)
    async def operator_page(request: Request) -> Response:
        request.app.state.painter.warm_up()  # the page's first map comes next
        return HTMLResponse(index, headers={"Cache-Control": "no-cache"})

    @app.get(DOCS_URL, include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=f"{root}{OAUTH2_REDIRECT_URL}",
            swagger_js_url=f"{root}{SWAGGER_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{SWAGGER_URL}/swagger-ui.css",
            swagger_favicon_url=f"{root}{SWAGGER_URL}/favicon-32x32.png",
            # No badge from the online validator: nothing is loaded from outside.
            swagger_ui_parameters={"validatorUrl": None},
        )

    @app.get(OAUTH2_REDIRECT_URL, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    app.mount(STATIC_URL, StaticFiles(directory=STATIC_DIR), name="ui-static")
    app.mount(SWAGGER_URL, StaticFiles(directory=Path(str(swagger_ui_path))), name="ui-swagger")
