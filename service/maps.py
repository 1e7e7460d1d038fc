"""The power maps of ``GET /ler/{ler_id}/pattern``: parameters, window, evaluation, drawing.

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
- One map at a time per worker (:func:`map_limiter`): a map takes a core for a
  few tenths of a second, and operators clicking must not take both cores from
  the real-time path. The map is computed in a worker thread, off the event
  loop, and the PNG drawn in the worker's painter process (:mod:`service.painter`:
  matplotlib in the worker itself paused its real-time requests).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import anyio
import anyio.to_thread
import numpy as np
from fastapi import Request
from starlette.responses import Response

from nearfield.geometry import Polygon, Prism
from nearfield.mapgrid import MAX_STEP_GROWTH, MapPlan, map_power, plan_map
from nearfield.units import linear_to_db_array
from precoder.config import LerSite
from service.encoding import json_response, precoder_json
from service.engine import Computed
from service.errors import InvalidRequest
from service.render import PaintJob, RenderedMap, fitted_height
from service.schemas import (
    MAX_ABS_COORDINATE,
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
_NUMBER = r" *-?[0-9]{1,7}(\.[0-9]{1,12})? *"
USER_PATTERN = rf"^{_NUMBER},{_NUMBER}(,{_NUMBER})?$"
WINDOW_PATTERN = rf"^{_NUMBER},{_NUMBER},{_NUMBER},{_NUMBER}$"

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


def plan_for(
    site: LerSite,
    window: tuple[float, float, float, float],
    nx: int | None,
    ny: int | None,
    asked: bool,
) -> MapPlan:
    """Return the map's plan (window in the LER's unit), or raise InvalidRequest if too costly.

    ``nx`` or ``ny`` None: :data:`DEFAULT_POINTS`, or fewer where the map needs the
    direct evaluation (a planar array, positions off a lattice), so that the default map
    always fits :data:`MAX_DIRECT_EXPONENTIALS`.
    """
    scale = site.wavelengths_per_unit
    growth = MAX_STEP_GROWTH if asked else DEFAULT_WINDOW_STEP_GROWTH
    window_wl = (window[0] * scale, window[1] * scale, window[2] * scale, window[3] * scale)
    elements = site.array.positions_wl
    want_x, want_y = nx or DEFAULT_POINTS, ny or DEFAULT_POINTS
    plan = plan_map(elements, window_wl, want_x, want_y, max_step_growth=growth)
    if plan.path == "direct" and (nx is None or ny is None):
        # Keep the asked side, shrink the default one(s) until N nx ny fits the limit.
        budget = MAX_DIRECT_EXPONENTIALS / max(site.n_elements, 1)
        if nx is None and ny is None:
            want_x = want_y = max(2, min(DEFAULT_POINTS, int(math.sqrt(budget))))
        elif nx is None:
            want_x = max(2, min(DEFAULT_POINTS, int(budget / want_y)))
        else:
            want_y = max(2, min(DEFAULT_POINTS, int(budget / want_x)))
        plan = plan_map(elements, window_wl, want_x, want_y, max_step_growth=growth)
    nx, ny = want_x, want_y
    if plan.path == "direct" and plan.direct_cost > MAX_DIRECT_EXPONENTIALS:
        most = int(math.sqrt(MAX_DIRECT_EXPONENTIALS / site.n_elements))
        raise InvalidRequest(
            f"nx, ny: a map of {nx} x {ny} points needs the direct evaluation here (the array is "
            f"not a linear array on a lattice, or the window is too small or too large for the "
            f"FFT rows): N x nx x ny = {plan.direct_cost} exponentials, more than "
            f"{MAX_DIRECT_EXPONENTIALS}; ask for at most about {most} x {most} points"
        )
    return plan


def map_limiter(request: Request) -> anyio.CapacityLimiter:
    """Return this worker's limiter of maps computed at once (one)."""
    state = request.app.state
    limiter = getattr(state, "pattern_limiter", None)
    if limiter is None:  # created on the event loop, on first use
        limiter = state.pattern_limiter = anyio.CapacityLimiter(1)
    return limiter


# --- the map ---------------------------------------------------------------------------------


def _csv(values: Any) -> str:
    return ",".join(repr(float(v)) for v in values)


def _map_line(site: LerSite, user: tuple[float, ...]) -> str:
    """Return what the map is a slice of, where that is not obvious ("" for a 2-D carrier).

    The height of the slice (and the LER's heights, when it has several), and with a band
    the map's frequency: the carrier, while the limit is held over the whole band.
    """
    parts = []
    heights = site.points_wl[:, 2] / site.wavelengths_per_unit
    low, high = float(heights.min()), float(heights.max())
    if len(user) == 3 or high > low:
        z = user[2] if len(user) == 3 else 0.0
        spans = f"z = {low:.3g}" if high == low else f"z from {low:.3g} to {high:.3g}"
        parts.append(f"slice z = {z:.3g} {site.unit} (the LER: {spans} {site.unit})")
    band = site.radio.band
    if band is not None and site.frequency_hz is not None:
        fc = site.frequency_hz / 1e9
        half = band.relative_bandwidth * fc / 2
        parts.append(
            f"at the carrier {fc:.4g} GHz (the limit holds over {fc - half:.4g}-"
            f"{fc + half:.4g} GHz)"
        )
    return "; ".join(parts)


def draw_map(
    result: Computed,
    plan: MapPlan,
    user: tuple[float, ...],
    want_json: bool,
    width: int,
    height: int | None,
    workers: int,
    precoder_ms: float,
    paint: Callable[[PaintJob], RenderedMap],
) -> Response:
    """Evaluate the map of ``result``'s ``w`` and return it as PNG or JSON (a worker thread).

    The PNG is drawn by ``paint`` (:meth:`service.painter.Painter.paint`: in the
    painter's process, not in this one).
    """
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
                "z": float(user[2]) if len(user) == 3 else 0.0,
                "frequency_hz": site.frequency_hz,
                "path": plan.path,
                "map_ms": map_ms,
                "precoder": precoder_json(result),
                "warnings": warnings,
            }
        )
    start = time.perf_counter()
    height = height if height is not None else fitted_height(width, extent)
    k = "" if precoder.k is None else f", k = {precoder.k}"
    db = site.radio.propagation.db_unit
    where = ", ".join(f"{v:g}" for v in user)
    title = (
        f"{site.ler_id}: {precoder.method} for the user at ({where}) {site.unit}\nuser "
        f"{result.user_power_db:.2f} {db}, max LER {result.max_ler_power_db:.2f} {db} "
        f"(t = {result.threshold_db:g} {db}){k}"
    )
    if precoder.codes is not None:  # the emitted pattern: say what emits it
        hardware = site.radio.hardware
        assert hardware is not None
        steps = "phase-only" if hardware.phase_only else f"{hardware.gain_step_db:g} dB steps"
        title += f"\nemitted by {hardware.phase_bits}-bit phases, {steps}"
        if result.max_ler_power_hardware_db is not None:
            title += (
                f"; with calibration errors <= {result.max_ler_power_hardware_db:.2f} {db} "
                f"(floor {result.calibration_floor_db:.2f} {db})"
            )
    where_map = _map_line(site, user)
    if where_map:
        title += f"\n{where_map}"
    options = {
        "width": width,
        "height": height,
        "outlines": _outlines(site),
        "elements": site.array.positions_wl[:, :2] / scale,
        "user": (user[0], user[1]),
        "threshold_db": result.threshold_db,
        "title": title,
        "unit": site.unit,
        "colorbar_label": (
            "power density, dBW/m^2" if site.absolute else "P(r), dB relative to MRT"
        ),
        "db_unit": db,
    }
    rendered = paint(PaintJob(power_db, extent, options))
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
