"""Grids for received-power maps, chosen so that the exact FFT evaluation applies.

:func:`nearfield.pattern.power_map` evaluates ``P(r) = |w^H a(r)|^2`` on a grid
exactly, by FFT rows, when the array lies on a line along x or y with its
elements at multiples of one pitch and the grid step along that line is a
multiple of the lattice the FFT uses; otherwise every point costs N complex
exponentials (a 400 x 400 map of 1000 elements: seconds, not a tenth of one).

:func:`plan_map` turns a window and a number of points into such a grid: along
the array's axis it rounds the step **up** to ``K * pitch / m`` (the smallest
``m`` in 1..16 whose rounding grows the step by at most ``max_step_growth``),
keeping the window's centre, so the window only grows (by at most that
fraction along the array's axis) and everything the caller wanted in it stays
in it. The map is then evaluated on the lattice of step ``pitch / m`` along the
axis and every ``K``-th point kept (:func:`map_power`), in blocks of rows that
bound the FFT's memory. Arrays that are not on such a line, windows too small
for the lattice and rows longer than ``max_fft_length`` taps use the direct
evaluation on the grid as asked; :attr:`MapPlan.direct_cost` tells what that
costs so that a caller can refuse it.

All coordinates are in wavelengths; a map is a horizontal slice (the plane
``z = z_wl``, ``z = 0`` for 2-D geometry). The array's line must lie along x or
y for the FFT path (a vertical array, or a planar one, uses the direct path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nearfield.pattern import power_map, received_power
from nearfield.radio import Radio

#: Largest lattice refinement tried: the FFT lattice's step is the element pitch / m.
_MAX_REFINEMENT = 16
#: Relative tolerance of "the elements lie on one line at multiples of the pitch".
_LATTICE_TOLERANCE = 1e-9
#: Budget of one block of rows: rows x FFT length (about 16 bytes x 4 arrays each).
_BLOCK_TAPS = 1 << 20

#: Default largest FFT length per row (taps): 2**16, about 1 MB per row in complex128.
MAX_FFT_LENGTH = 1 << 16
#: Default largest growth of the step along the array's axis (5 %).
MAX_STEP_GROWTH = 0.05


@dataclass(frozen=True)
class ArrayLine:
    """A linear array: elements at ``origin + index * pitch`` along one coordinate axis.

    Attributes
    ----------
    axis : int
        0 if the array lies along x, 1 along y.
    origin_wl : float
        The smallest coordinate of an element along the axis, wavelengths.
    pitch_wl : float
        The smallest distance between two elements, wavelengths; every
        element's offset from ``origin_wl`` is a multiple of it.
    extent : int
        ``(max - min) / pitch``: the array spans ``extent + 1`` lattice points.
    """

    axis: int
    origin_wl: float
    pitch_wl: float
    extent: int


def array_line(elements_wl: ArrayLike) -> ArrayLine | None:
    """Return the array as an :class:`ArrayLine`, or None if it is not one.

    Parameters
    ----------
    elements_wl : array_like, shape (N, 2)
        Antenna positions, in wavelengths.

    Returns
    -------
    ArrayLine or None
        None when the elements do not lie on a line along x or y at integer
        multiples of their smallest spacing (or N < 2).
    """
    pts = np.asarray(elements_wl, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 2:
        return None
    scale = max(float(np.abs(pts).max()), 1.0)
    for axis in (1, 0):
        others = np.delete(pts, axis, axis=1)
        if float(np.ptp(others, axis=0).max(initial=0.0)) > _LATTICE_TOLERANCE * scale:
            continue
        along = np.unique(pts[:, axis])
        if along.size < 2:
            return None
        pitch = float(np.diff(along).min())
        index = (along - along[0]) / pitch
        if np.max(np.abs(index - np.rint(index))) > _LATTICE_TOLERANCE * max(index[-1], 1.0):
            return None
        return ArrayLine(axis, float(along[0]), pitch, int(np.rint(index[-1])))
    return None


@dataclass(frozen=True, eq=False)
class MapPlan:
    """How a map is evaluated: its grid and the evaluation path.

    Attributes
    ----------
    x_wl, y_wl : ndarray
        The grid's coordinates (``nx`` and ``ny`` values, increasing),
        wavelengths: the map's column ``j`` is ``x_wl[j]``, row ``i`` is ``y_wl[i]``.
    path : {"fft", "direct"}
        Exact FFT rows or the direct evaluation.
    line : ArrayLine or None
        The array's line (the FFT path's axis and lattice).
    lattice_wl : float
        The FFT lattice's step along the array's axis, ``line.pitch_wl / m``
        for an integer ``m`` (0 on the direct path), wavelengths.
    stride : int
        ``K``: the grid step along the array's axis is ``K`` lattice steps.
    fft_length : int
        Taps of one row's convolution (0 on the direct path).
    direct_cost : int
        ``N * nx * ny``: the complex exponentials of the direct evaluation.
    """

    x_wl: NDArray[np.float64]
    y_wl: NDArray[np.float64]
    path: Literal["fft", "direct"]
    line: ArrayLine | None
    lattice_wl: float
    stride: int
    fft_length: int
    direct_cost: int

    @property
    def window_wl(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the grid points, wavelengths."""
        return (
            float(self.x_wl[0]),
            float(self.x_wl[-1]),
            float(self.y_wl[0]),
            float(self.y_wl[-1]),
        )


def _check_window(window_wl: tuple[float, float, float, float], nx: int, ny: int) -> None:
    x0, x1, y0, y1 = (float(v) for v in window_wl)
    if not all(math.isfinite(v) for v in (x0, x1, y0, y1)):
        raise ValueError(f"the window must be finite, got {window_wl!r}")
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"the window needs x_min < x_max and y_min < y_max, got {window_wl!r}")
    if int(nx) != nx or int(ny) != ny or nx < 2 or ny < 2:
        raise ValueError(f"a map needs at least 2 x 2 points, got {nx!r} x {ny!r}")


def _snapped_step(
    step_wl: float, pitch_wl: float, max_growth: float
) -> tuple[int, int, float] | None:
    """Return ``(m, K, K * pitch / m)``, the coarsest lattice step rounding ``step_wl`` up."""
    for m in range(1, _MAX_REFINEMENT + 1):
        lattice = pitch_wl / m
        stride = max(math.ceil(step_wl / lattice * (1 - 1e-12)), 1)
        snapped = stride * lattice
        if snapped - step_wl <= max_growth * step_wl:
            return m, stride, snapped
    return None


def plan_map(
    elements_wl: ArrayLike,
    window_wl: tuple[float, float, float, float],
    nx: int,
    ny: int,
    *,
    max_fft_length: int = MAX_FFT_LENGTH,
    max_step_growth: float = MAX_STEP_GROWTH,
) -> MapPlan:
    """Return the grid of ``nx`` x ``ny`` points over ``window_wl`` and how to evaluate it.

    Parameters
    ----------
    elements_wl : array_like, shape (N, 2)
        Antenna positions, in wavelengths.
    window_wl : (x_min, x_max, y_min, y_max)
        The window, in wavelengths; the grid's first and last points lie on its
        edges (along the array's axis, on its edges grown symmetrically by at
        most ``max_step_growth`` of the span, on the FFT path).
    nx, ny : int
        Grid points along x and y, at least 2 each.
    max_fft_length : int
        Longest row convolution (taps) of the FFT path; longer rows use the
        direct path.
    max_step_growth : float
        Largest relative growth of the step along the array's axis.

    Raises
    ------
    ValueError
        If the window is not finite or empty, or a side has fewer than 2 points.
    """
    _check_window(window_wl, nx, ny)
    elements = np.asarray(elements_wl, dtype=np.float64)
    x0, x1, y0, y1 = (float(v) for v in window_wl)
    xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    direct = MapPlan(xs, ys, "direct", None, 0.0, 1, 0, int(elements.shape[0]) * nx * ny)
    line = array_line(elements)
    if line is None:
        return direct
    lo, hi, count = (y0, y1, ny) if line.axis == 1 else (x0, x1, nx)
    snapped = _snapped_step((hi - lo) / (count - 1), line.pitch_wl, max_step_growth)
    if snapped is None:
        return direct
    refinement, stride, step = snapped
    fft_length = (count - 1) * stride + line.extent * refinement + 1
    if fft_length > max_fft_length:
        return direct
    lattice = line.pitch_wl / refinement
    # Grid point j is lattice point j * K of the row, bit for bit (map_power relies on it).
    along = (0.5 * (lo + hi) - 0.5 * (count - 1) * step) + lattice * (stride * np.arange(count))
    if line.axis == 1:
        ys = along
    else:
        xs = along
    return MapPlan(xs, ys, "fft", line, lattice, stride, fft_length, direct.direct_cost)


def map_power(
    weights: ArrayLike,
    radio: Radio | ArrayLike,
    plan: MapPlan,
    *,
    z_wl: float = 0.0,
    workers: int | None = None,
) -> NDArray[np.float64]:
    """Return ``P(x, y) = |w^H a(r)|^2`` on the plan's grid at height ``z_wl``, shape ``(ny, nx)``.

    Parameters
    ----------
    weights : array_like, shape (N,)
        The weight vector (the paper's ``w``).
    radio : Radio or array_like, shape (N, 3) or (N, 2)
        The access point's model, or antenna positions in wavelengths (those the
        plan was made for). Powers are in its units (relative to MRT, or W/m^2).
    plan : MapPlan
        From :func:`plan_map`.
    z_wl : float
        Height of the horizontal slice, wavelengths (0: the plane of a 2-D geometry).
    workers : int, optional
        Threads of the FFTs or of the direct evaluation.
    """
    elements = radio if isinstance(radio, Radio) else Radio(np.asarray(radio, dtype=np.float64))
    w = np.asarray(weights, dtype=np.complex128)
    xs, ys = plan.x_wl, plan.y_wl
    if plan.path == "direct" or plan.line is None:
        gx, gy = np.meshgrid(xs, ys)
        points = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(z_wl))])
        return received_power(w, elements, points, workers=workers).reshape(ys.size, xs.size)
    along, across = (ys, xs) if plan.line.axis == 1 else (xs, ys)
    fine = along[0] + plan.lattice_wl * np.arange((along.size - 1) * plan.stride + 1)
    rows = max(_BLOCK_TAPS // plan.fft_length, 1)
    # (across, along) blocks; power_map returns (ny, nx): rows of y.
    out = np.empty((across.size, along.size))
    for first in range(0, across.size, rows):
        block = across[first : first + rows]
        if plan.line.axis == 1:
            power = power_map(w, elements, block, fine, offset_wl=z_wl, workers=workers).T
        else:
            power = power_map(w, elements, fine, block, offset_wl=z_wl, workers=workers)
        out[first : first + block.size] = power[:, :: plan.stride]
    return np.ascontiguousarray(out.T) if plan.line.axis == 1 else out


__all__ = [
    "MAX_FFT_LENGTH",
    "MAX_STEP_GROWTH",
    "ArrayLine",
    "MapPlan",
    "array_line",
    "map_power",
    "plan_map",
]
