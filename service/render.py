"""Drawing a received-power map as a PNG (matplotlib, Agg backend, no pyplot).

:func:`render_power_map` is the one plotting function of the service: it takes
a 2-D grid of powers in dB and what to draw over it (the LER's outlines, the
array, the user) in the LER's unit, and returns the PNG bytes with the exact
pixel box of the map inside the image, so that a page can turn a click into a
position: ``x = x_min + (px - left) / width * (x_max - x_min)`` and
``y = y_max - (py - top) / height * (y_max - y_min)`` (pixels from the image's
top-left corner). The axes are laid out by hand (no automatic layout) with
equal scales on x and y (unless one side of the window is more than 50 times
the other), so that box is known before drawing.

Figures are drawn under one lock: matplotlib's object API keeps per-figure
state, but its font and text caches are shared.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import matplotlib

matplotlib.use("Agg")
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as PolygonPatch
from numpy.typing import NDArray

#: Dots per inch of the figure: sizes are asked in pixels, fonts are 10 pt.
_DPI = 100
#: Margins around the map, pixels: left (y labels), right (colour bar), top (a title of up
#: to four lines), bottom.
_LEFT, _RIGHT, _TOP, _BOTTOM = 70, 100, 72, 46
#: Colour bar width and its gap to the map, pixels.
_BAR_WIDTH, _BAR_GAP = 14, 12
#: The limit's contour is drawn within this many times the LER's larger side around it.
_CONTOUR_MARGIN = 0.5
#: Colour range below the threshold shown, dB.
_RANGE_BELOW_THRESHOLD_DB = 30.0
#: Largest ratio of the map box's sides: beyond it the scales of x and y differ.
_MAX_BOX_ASPECT = 50.0
#: Smallest and largest image sides, pixels.
MIN_WIDTH, MAX_WIDTH = 320, 2400
MIN_HEIGHT, MAX_HEIGHT = 200, 2400

_LOCK = threading.Lock()


@dataclass(frozen=True)
class AxesBox:
    """Where the map lies in the PNG, pixels from its top-left corner (floats, exact)."""

    left: float
    top: float
    width: float
    height: float


@dataclass(frozen=True)
class RenderedMap:
    """A PNG of a power map and the pixel box of its axes (``extent`` maps onto it)."""

    png: bytes
    width: int
    height: int
    axes: AxesBox


def _box_aspect(extent: tuple[float, float, float, float]) -> float:
    """Return the map box's height / width: the window's, within [1/50, 50]."""
    x0, x1, y0, y1 = extent
    return min(max((y1 - y0) / (x1 - x0), 1 / _MAX_BOX_ASPECT), _MAX_BOX_ASPECT)


def fitted_height(width: int, extent: tuple[float, float, float, float]) -> int:
    """Return the image height (pixels) at which a map of ``extent`` fills ``width``.

    Clamped to [MIN_HEIGHT, MAX_HEIGHT]; the map keeps equal x and y scales.
    """
    height = _TOP + _BOTTOM + (width - _LEFT - _RIGHT) * _box_aspect(extent)
    return int(min(max(round(height), MIN_HEIGHT), MAX_HEIGHT))


def _axes_box(width: int, height: int, extent: tuple[float, float, float, float]) -> AxesBox:
    """Return the largest box of the data's aspect inside the margins, centred.

    An aspect beyond 1:50 is drawn at 1:50 (x and y then have different scales).
    """
    free_w, free_h = width - _LEFT - _RIGHT, height - _TOP - _BOTTOM
    aspect = _box_aspect(extent)
    box_w = min(free_w, free_h / aspect)
    box_h = box_w * aspect
    return AxesBox(
        left=_LEFT + (free_w - box_w) / 2,
        top=_TOP + (free_h - box_h) / 2,
        width=box_w,
        height=box_h,
    )


def render_power_map(
    power_db: NDArray[np.float64],
    extent: tuple[float, float, float, float],
    *,
    width: int,
    height: int,
    outlines: Sequence[NDArray[np.float64]],
    elements: NDArray[np.float64],
    user: tuple[float, float],
    threshold_db: float,
    title: str,
    unit: str,
    colorbar_label: str = "P(r), dB relative to MRT",
    db_unit: str = "dB",
) -> RenderedMap:
    """Return the PNG of a power map with the LER outlined, the array and the user drawn.

    Parameters
    ----------
    power_db : ndarray, shape (ny, nx)
        Power in dB; row ``i`` is the ``i``-th y from the bottom, column ``j``
        the ``j``-th x from the left (``imshow(origin="lower")``).
    extent : (x_min, x_max, y_min, y_max)
        The edges of the grid's cells, in ``unit``: the axes' data limits.
    width, height : int
        Image size, pixels.
    outlines : sequence of ndarray, shape (M, 2)
        Closed outlines of the LER's shapes (the last vertex joins the first), in ``unit``.
    elements : ndarray, shape (N, 2)
        Antenna positions, in ``unit``.
    user : (x, y)
        The user's position, in ``unit``.
    threshold_db : float
        The threshold, in ``db_unit``: marked on the colour bar, and its contour (where
        the map crosses it) drawn in red around the LER (within half its larger side).
    title : str
        One to four lines above the map.
    unit : str
        Axis unit, for the labels.
    colorbar_label : str
        Label of the colour bar.
    db_unit : str
        The powers' dB unit (``dB`` relative to MRT, or ``dBW/m^2``).
    """
    box = _axes_box(width, height, extent)
    vmin = threshold_db - _RANGE_BELOW_THRESHOLD_DB
    with _LOCK:
        fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI)
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_axes(
            (
                box.left / width,
                1 - (box.top + box.height) / height,
                box.width / width,
                box.height / height,
            )
        )
        image = ax.imshow(
            power_db,
            origin="lower",
            extent=extent,
            cmap="viridis",
            vmin=vmin,
            vmax=0.0,
            aspect="auto",  # the box already has the data's aspect
            interpolation="nearest",
        )
        ny, nx = power_db.shape
        half_x = (extent[1] - extent[0]) / (2 * nx)
        half_y = (extent[3] - extent[2]) / (2 * ny)
        xs = np.linspace(extent[0] + half_x, extent[1] - half_x, nx)
        ys = np.linspace(extent[2] + half_y, extent[3] - half_y, ny)
        near = power_db
        if outlines:
            # Around the LER only: far sidelobes cross the limit in specks that hide nothing.
            corners = np.concatenate(outlines)
            low, high = corners.min(axis=0), corners.max(axis=0)
            grow = _CONTOUR_MARGIN * float(np.max(high - low))
            inside_x = (xs >= low[0] - grow) & (xs <= high[0] + grow)
            inside_y = (ys >= low[1] - grow) & (ys <= high[1] + grow)
            near = np.ma.masked_where(~(inside_y[:, None] & inside_x[None, :]), power_db)
        values = near.compressed() if np.ma.isMaskedArray(near) else near.ravel()
        if values.size and values.min() < threshold_db < values.max():
            ax.contour(
                xs, ys, near, levels=[threshold_db], colors="red", linewidths=0.9,
                linestyles="solid", zorder=2,
            )  # fmt: skip
        for outline in outlines:
            ax.add_patch(
                PolygonPatch(outline, closed=True, fill=False, edgecolor="white", lw=1.6, zorder=3)
            )
        ax.plot(elements[:, 0], elements[:, 1], ".", color="white", ms=2.5, zorder=3)
        ax.plot(
            [user[0]], [user[1]], marker="X", color="red", mec="white", ms=10, ls="none", zorder=4
        )
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_xlabel(f"x ({unit})")
        ax.set_ylabel(f"y ({unit})")
        # A figure text at a known place: an axes title would be placed by measuring the
        # tick labels' boxes on every draw (a fifth of the drawing time).
        fig.text(
            (box.left + box.width / 2) / width,
            1 - (box.top - 6) / height,
            title,
            ha="center",
            va="bottom",
            fontsize=9,
        )
        bar_left = box.left + box.width + _BAR_GAP
        cax = fig.add_axes(
            (
                bar_left / width,
                1 - (box.top + box.height) / height,
                _BAR_WIDTH / width,
                box.height / height,
            )
        )
        bar = fig.colorbar(image, cax=cax, extend="min")
        bar.set_label(f"{colorbar_label}; red: t = {threshold_db:g} {db_unit}", fontsize=8)
        cax.axhline(threshold_db, color="red", lw=2.5)
        buffer = io.BytesIO()
        # Level 1: a third of the encoding time of the default level, 10-30 % larger files.
        canvas.print_png(buffer, pil_kwargs={"compress_level": 1})
    return RenderedMap(buffer.getvalue(), width, height, box)


@dataclass(frozen=True)
class PaintJob:
    """One :func:`render_power_map` call, to run in the painter's process (:mod:`service.painter`).

    ``options`` are the function's keyword arguments. Picklable, and this module
    imports only numpy and matplotlib: the painter's process imports nothing else.
    """

    power_db: NDArray[np.float64]
    extent: tuple[float, float, float, float]
    options: dict[str, Any]

    def run(self) -> RenderedMap:
        """Return the drawn map."""
        return render_power_map(self.power_db, self.extent, **self.options)


#: A map drawn once when the painter's process starts: matplotlib's imports, fonts and caches.
WARM_UP = PaintJob(
    np.zeros((2, 2)),
    (0.0, 1.0, 0.0, 1.0),
    {
        "width": MIN_WIDTH, "height": MIN_HEIGHT, "outlines": [np.zeros((3, 2))],
        "elements": np.zeros((1, 2)), "user": (0.5, 0.5), "threshold_db": -1.0,
        "title": "warm-up", "unit": "m",
    },
)  # fmt: skip


__all__ = ["WARM_UP", "AxesBox", "PaintJob", "RenderedMap", "fitted_height", "render_power_map"]
