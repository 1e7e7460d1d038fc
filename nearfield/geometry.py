"""Geometry: antenna arrays, low exposure regions (LERs) and their sample grids.

All coordinates are 2-D, in wavelengths. An LER is a :class:`Rectangle`, a
:class:`Polygon` or a :class:`RegionUnion` of them; ``sample(step_wl)`` returns
its grid points as a ``(Q, 2)`` float64 array.

Sampling rule (CONTRACT.md): a rectangle ``x: [x0, x1], y: [y0, y1]`` sampled
with step ``d`` has the points ``x0 + i*d`` (``i = 0 .. floor((x1 - x0)/d)``)
times ``y0 + j*d`` likewise, so its edges at ``x0`` and ``y0`` are always on
the grid and those at ``x1``/``y1`` whenever the side is a multiple of ``d``.
A polygon is sampled on the lattice anchored at the lower-left corner of its
bounding box, keeping the points inside it or on its boundary. A union keeps
each point shared by two shapes once (points closer than ``1e-6 * d`` are the
same point), in order of first appearance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: A side that is a multiple of the step up to this relative error keeps its far edge.
_EDGE_TOLERANCE = 1e-9
#: Points of a union closer than this fraction of the step are one point.
_DEDUP_FRACTION = 1e-6


def _as_points(points: ArrayLike, name: str) -> FloatArray:
    """Return ``points`` as a read-only ``(P, 2)`` float64 array, or raise ValueError."""
    arr = np.array(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (P, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got non-finite values")
    arr.setflags(write=False)
    return arr


def _check_step(step_wl: float) -> float:
    step = float(step_wl)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"sampling step must be a finite positive number, got {step_wl!r}")
    return step


def _axis_points(start: float, stop: float, step: float) -> FloatArray:
    """Return ``start + i*step`` for ``i = 0 .. floor((stop - start)/step)``."""
    count = math.floor((stop - start) / step + _EDGE_TOLERANCE) + 1
    return start + step * np.arange(count, dtype=np.float64)


def lattice_size(x_span: float, y_span: float, step_wl: float) -> int:
    """Return how many lattice points of step ``step_wl`` a box of the given sides holds."""
    step = _check_step(step_wl)
    nx = math.floor(x_span / step + _EDGE_TOLERANCE) + 1
    ny = math.floor(y_span / step + _EDGE_TOLERANCE) + 1
    return nx * ny


@dataclass(frozen=True, eq=False)
class ArrayGeometry:
    """Positions of the N antenna elements, in wavelengths, shape ``(N, 2)``.

    The element order is the order of the steering vector's entries.
    """

    positions_wl: FloatArray

    def __post_init__(self) -> None:
        positions = _as_points(self.positions_wl, "array positions")
        if positions.shape[0] < 1:
            raise ValueError("an array needs at least one element")
        object.__setattr__(self, "positions_wl", positions)

    @property
    def n_elements(self) -> int:
        """Number of antenna elements N."""
        return int(self.positions_wl.shape[0])

    @classmethod
    def ula(
        cls,
        elements: int,
        spacing_wl: float = 0.5,
        axis: Literal["x", "y"] = "y",
        center_wl: Sequence[float] = (0.0, 0.0),
    ) -> ArrayGeometry:
        """Return a uniform linear array along ``axis``, centred on ``center_wl``.

        Parameters
        ----------
        elements : int
            Number of elements N >= 1.
        spacing_wl : float
            Element spacing, in wavelengths (the paper: 0.5).
        axis : {"x", "y"}
            The axis the array lies along.
        center_wl : (float, float)
            Centre of the array, in wavelengths.

        Notes
        -----
        Elements are ordered along the axis from the most negative coordinate
        to the most positive, as CONTRACT.md requires.
        """
        if int(elements) != elements or elements < 1:
            raise ValueError(f"elements must be a positive integer, got {elements!r}")
        spacing = float(spacing_wl)
        if not (math.isfinite(spacing) and spacing > 0):
            raise ValueError(f"spacing_wl must be a finite positive number, got {spacing_wl!r}")
        if axis not in ("x", "y"):
            raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
        offsets = (np.arange(elements, dtype=np.float64) - (elements - 1) / 2.0) * spacing
        positions = np.zeros((int(elements), 2))
        positions[:, 0 if axis == "x" else 1] = offsets
        positions += np.asarray(center_wl, dtype=np.float64)
        return cls(positions)


class Region(Protocol):
    """A 2-D low exposure region, in wavelengths."""

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the region, in wavelengths."""
        ...

    def sample(self, step_wl: float) -> FloatArray:
        """Return the region's grid points of step ``step_wl``, shape ``(Q, 2)``."""
        ...

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which of ``points_wl`` (shape ``(P, 2)``) lie in the region or on its edge."""
        ...


@dataclass(frozen=True)
class Rectangle:
    """Axis-aligned rectangle ``[x0, x1] x [y0, y1]``, in wavelengths."""

    x0: float
    x1: float
    y0: float
    y1: float

    def __post_init__(self) -> None:
        values = (self.x0, self.x1, self.y0, self.y1)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"rectangle bounds must be finite, got {values}")
        if not self.x0 < self.x1:
            raise ValueError(f"rectangle needs x0 < x1, got x0={self.x0}, x1={self.x1}")
        if not self.y0 < self.y1:
            raise ValueError(f"rectangle needs y0 < y1, got y0={self.y0}, y1={self.y1}")

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)``."""
        return (self.x0, self.x1, self.y0, self.y1)

    def sample(self, step_wl: float) -> FloatArray:
        """Return the grid ``x0 + i*d`` times ``y0 + j*d``, x-major, shape ``(Q, 2)``."""
        step = _check_step(step_wl)
        xs = _axis_points(self.x0, self.x1, step)
        ys = _axis_points(self.y0, self.y1, step)
        grid = np.empty((xs.size * ys.size, 2))
        grid[:, 0] = np.repeat(xs, ys.size)
        grid[:, 1] = np.tile(ys, xs.size)
        return grid

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie in the closed rectangle grown by ``tolerance_wl``."""
        pts = np.asarray(points_wl, dtype=np.float64).reshape(-1, 2)
        tol = float(tolerance_wl)
        return (
            (pts[:, 0] >= self.x0 - tol)
            & (pts[:, 0] <= self.x1 + tol)
            & (pts[:, 1] >= self.y0 - tol)
            & (pts[:, 1] <= self.y1 + tol)
        )

    def scaled(self, factor: float) -> Rectangle:
        """Return the rectangle with every coordinate multiplied by ``factor`` > 0."""
        return Rectangle(self.x0 * factor, self.x1 * factor, self.y0 * factor, self.y1 * factor)


def _polygon_area(vertices: FloatArray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


@dataclass(frozen=True, eq=False)
class Polygon:
    """Simple polygon given by its vertices ``(M, 2)``, M >= 3, in wavelengths.

    Inside is decided by the even-odd rule; points on an edge are inside.
    """

    vertices_wl: FloatArray

    def __post_init__(self) -> None:
        vertices = _as_points(self.vertices_wl, "polygon points")
        if vertices.shape[0] < 3:
            raise ValueError(f"a polygon needs at least 3 points, got {vertices.shape[0]}")
        span = float(np.ptp(vertices, axis=0).max())
        if abs(_polygon_area(vertices)) <= 1e-12 * max(span, 1.0) ** 2:
            raise ValueError("polygon has zero area (its points are collinear or repeated)")
        object.__setattr__(self, "vertices_wl", vertices)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Bounding box ``(x_min, x_max, y_min, y_max)``."""
        lo = self.vertices_wl.min(axis=0)
        hi = self.vertices_wl.max(axis=0)
        return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))

    def sample(self, step_wl: float) -> FloatArray:
        """Return the lattice points (anchored at the bounding box's lower-left corner) inside."""
        step = _check_step(step_wl)
        x0, x1, y0, y1 = self.bounds
        ys = _axis_points(y0, y1, step)
        xs = _axis_points(x0, x1, step)
        # Row by row, so a large bounding box never builds one huge candidate array.
        kept = []
        for x in xs:
            row = np.column_stack([np.full(ys.size, x), ys])
            kept.append(row[self.contains(row, tolerance_wl=step * _EDGE_TOLERANCE)])
        return np.concatenate(kept) if kept else np.empty((0, 2))

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie inside (even-odd rule) or within ``tolerance_wl`` of an edge."""
        pts = np.asarray(points_wl, dtype=np.float64).reshape(-1, 2)
        px, py = pts[:, 0], pts[:, 1]
        inside = np.zeros(pts.shape[0], dtype=bool)
        on_edge = np.zeros(pts.shape[0], dtype=bool)
        tol = max(float(tolerance_wl), 0.0)
        v = self.vertices_wl
        for (ax, ay), (bx, by) in zip(v, np.roll(v, -1, axis=0), strict=True):
            crosses = (ay > py) != (by > py)
            with np.errstate(divide="ignore", invalid="ignore"):
                x_at = ax + (py - ay) * (bx - ax) / (by - ay)
            inside ^= crosses & (px < x_at)
            ex, ey = bx - ax, by - ay
            length2 = ex * ex + ey * ey
            u = np.clip(((px - ax) * ex + (py - ay) * ey) / length2, 0.0, 1.0)
            dist2 = (px - ax - u * ex) ** 2 + (py - ay - u * ey) ** 2
            on_edge |= dist2 <= tol * tol + 1e-24 * length2
        return inside | on_edge

    def scaled(self, factor: float) -> Polygon:
        """Return the polygon with every coordinate multiplied by ``factor`` > 0."""
        return Polygon(self.vertices_wl * factor)


@dataclass(frozen=True)
class RegionUnion:
    """Union of rectangles and polygons; shared grid points count once."""

    shapes: tuple[Rectangle | Polygon, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if len(self.shapes) == 0:
            raise ValueError("a region union needs at least one shape")

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Bounding box of all shapes."""
        boxes = np.array([s.bounds for s in self.shapes])
        return (
            float(boxes[:, 0].min()),
            float(boxes[:, 1].max()),
            float(boxes[:, 2].min()),
            float(boxes[:, 3].max()),
        )

    def sample(self, step_wl: float) -> FloatArray:
        """Return the union of the shapes' grids, each point once, in first-appearance order."""
        step = _check_step(step_wl)
        points = np.concatenate([s.sample(step) for s in self.shapes])
        return unique_points(points, step * _DEDUP_FRACTION)

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie in at least one shape."""
        pts = np.asarray(points_wl, dtype=np.float64).reshape(-1, 2)
        result = np.zeros(pts.shape[0], dtype=bool)
        for shape in self.shapes:
            result |= shape.contains(pts, tolerance_wl)
        return result

    def scaled(self, factor: float) -> RegionUnion:
        """Return the union with every shape scaled by ``factor`` > 0."""
        return RegionUnion(tuple(s.scaled(factor) for s in self.shapes))


def unique_points(points_wl: FloatArray, resolution_wl: float) -> FloatArray:
    """Return ``points_wl`` without repeats (closer than ``resolution_wl``), first occurrences kept.

    Parameters
    ----------
    points_wl : ndarray, shape (P, 2)
        Points, in wavelengths.
    resolution_wl : float
        Two points whose coordinates round to the same multiple of this are one point.
    """
    if points_wl.shape[0] == 0:
        return points_wl.reshape(0, 2)
    keys = np.round(points_wl / resolution_wl).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points_wl[np.sort(first)]
