"""Geometry: antenna arrays, low exposure regions (LERs) and their sample grids, in 3-D.

All coordinates are in wavelengths; positions are ``(P, 3)`` float64 arrays
(:func:`nearfield.points.as_points`: a 2-D ``[x, y]`` is ``[x, y, 0]``).

Arrays (:class:`ArrayGeometry`): a uniform linear array along x, y or z
(:meth:`ArrayGeometry.ula`), a uniform planar array (:meth:`ArrayGeometry.upa`,
element ``n = row * C + col``, docs/configuration.md), or arbitrary positions.

Regions: :class:`Rectangle` and :class:`Polygon` (horizontal, at a height
``z``, default 0), :class:`Box`, :class:`Prism` (a polygon extruded between
two heights) and :class:`RegionUnion` of any of them; ``sample(step_wl)``
returns a region's grid points as a ``(Q, 3)`` array.

Sampling rule (docs/configuration.md): a rectangle ``x: [x0, x1], y: [y0, y1]``
sampled with step ``d`` has the points ``x0 + i*d`` (``i = 0 .. floor((x1 -
x0)/d)``) times ``y0 + j*d`` likewise, so its edges at ``x0`` and ``y0`` are
always on the grid and those at ``x1``/``y1`` whenever the side is a multiple
of ``d``; a box adds ``z0 + l*d`` the same way (x-major, then y, then z). A
polygon is sampled on the lattice anchored at the lower-left corner of its
bounding box, keeping the points inside it or on its boundary; a prism takes
those points at every height ``z0 + l*d``. A union keeps each point shared by
two shapes once (points closer than ``1e-6 * d`` are the same point), in order
of first appearance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from nearfield.points import DIM, FloatArray, as_points, frozen

#: A side that is a multiple of the step up to this relative error keeps its far edge.
_EDGE_TOLERANCE = 1e-9
#: Points of a union closer than this fraction of the step are one point.
_DEDUP_FRACTION = 1e-6
#: A point within this fraction of the step of a slice's height is on the slice.
_HEIGHT_TOLERANCE = 1e-9

Axis = Literal["x", "y", "z"]
Plane = Literal["xy", "yx", "xz", "zx", "yz", "zy"]
_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


def _check_step(step_wl: float) -> float:
    step = float(step_wl)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"sampling step must be a finite positive number, got {step_wl!r}")
    return step


def _axis_points(start: float, stop: float, step: float) -> FloatArray:
    """Return ``start + i*step`` for ``i = 0 .. floor((stop - start)/step)``."""
    count = math.floor((stop - start) / step + _EDGE_TOLERANCE) + 1
    return start + step * np.arange(count, dtype=np.float64)


def axis_count(span: float, step_wl: float) -> int:
    """Return how many points ``x0 + i*step`` a side of length ``span`` holds (ends included)."""
    return math.floor(float(span) / _check_step(step_wl) + _EDGE_TOLERANCE) + 1


def lattice_size(spans: Sequence[float], step_wl: float) -> int:
    """Return how many lattice points of step ``step_wl`` a box of the given sides holds."""
    return math.prod(axis_count(span, step_wl) for span in spans)


def _check_finite(values: Sequence[float], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite, got {tuple(values)}")


def _check_interval(lo: float, hi: float, name: str, what: str) -> None:
    if not lo < hi:
        raise ValueError(f"{what} needs {name}0 < {name}1, got {name}0={lo}, {name}1={hi}")


@dataclass(frozen=True, eq=False)
class ArrayGeometry:
    """Positions of the N antenna elements, in wavelengths, shape ``(N, 3)``.

    The element order is the order of the steering vector's entries.
    """

    positions_wl: FloatArray

    def __post_init__(self) -> None:
        positions = as_points(self.positions_wl, "array positions")
        if positions.shape[0] < 1:
            raise ValueError("an array needs at least one element")
        object.__setattr__(self, "positions_wl", frozen(positions))

    @property
    def n_elements(self) -> int:
        """Number of antenna elements N."""
        return int(self.positions_wl.shape[0])

    @classmethod
    def ula(
        cls,
        elements: int,
        spacing_wl: float = 0.5,
        axis: Axis = "y",
        center_wl: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> ArrayGeometry:
        """Return a uniform linear array along ``axis``, centred on ``center_wl``.

        Parameters
        ----------
        elements : int
            Number of elements N >= 1.
        spacing_wl : float
            Element spacing, in wavelengths (the paper: 0.5).
        axis : {"x", "y", "z"}
            The axis the array lies along.
        center_wl : (float, float) or (float, float, float)
            Centre of the array, in wavelengths (``z = 0`` when omitted).

        Notes
        -----
        Elements are ordered along the axis from the most negative coordinate
        to the most positive (docs/configuration.md).
        """
        if int(elements) != elements or elements < 1:
            raise ValueError(f"elements must be a positive integer, got {elements!r}")
        spacing = _positive(spacing_wl, "spacing_wl")
        if axis not in _AXIS_INDEX:
            raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")
        offsets = (np.arange(elements, dtype=np.float64) - (elements - 1) / 2.0) * spacing
        positions = np.zeros((int(elements), DIM))
        positions[:, _AXIS_INDEX[axis]] = offsets
        positions += _center(center_wl)
        return cls(positions)

    @classmethod
    def upa(
        cls,
        rows: int,
        columns: int,
        spacing_wl: float | Sequence[float] = 0.5,
        plane: Plane = "yz",
        center_wl: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> ArrayGeometry:
        """Return a uniform planar array of ``rows x columns`` elements in ``plane``.

        Parameters
        ----------
        rows, columns : int
            R and C, at least 1 each.
        spacing_wl : float or (float, float)
            ``s_A`` and ``s_B`` in wavelengths (one number for both).
        plane : {"xy", "yx", "xz", "zx", "yz", "zy"}
            ``AB``: the columns run along axis A, the rows along axis B.
        center_wl : sequence of 2 or 3 floats
            Centre of the array, in wavelengths.

        Notes
        -----
        Element ``n = row * C + col`` sits at ``center + (col - (C-1)/2) s_A e_A
        + (row - (R-1)/2) s_B e_B``: row 0 at the most negative B, column 0 at
        the most negative A (docs/configuration.md).
        """
        for name, value in (("rows", rows), ("columns", columns)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if plane not in ("xy", "yx", "xz", "zx", "yz", "zy"):
            raise ValueError(f"plane must be one of xy, yx, xz, zx, yz, zy, got {plane!r}")
        if isinstance(spacing_wl, int | float):
            s_a = s_b = _positive(spacing_wl, "spacing_wl")
        else:
            pair = list(spacing_wl)
            if len(pair) != 2:
                raise ValueError(f"spacing_wl must be a number or [s_A, s_B], got {spacing_wl!r}")
            s_a, s_b = _positive(pair[0], "spacing_wl[0]"), _positive(pair[1], "spacing_wl[1]")
        row, col = np.divmod(np.arange(int(rows) * int(columns)), int(columns))
        positions = np.zeros((row.size, DIM))
        positions[:, _AXIS_INDEX[plane[0]]] = (col - (columns - 1) / 2.0) * s_a
        positions[:, _AXIS_INDEX[plane[1]]] = (row - (rows - 1) / 2.0) * s_b
        positions += _center(center_wl)
        return cls(positions)


def _positive(value: float, name: str) -> float:
    number = float(value)
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return number


def _center(center_wl: Sequence[float]) -> FloatArray:
    center = np.asarray(center_wl, dtype=np.float64)
    if center.shape not in ((2,), (DIM,)) or not np.all(np.isfinite(center)):
        raise ValueError(f"center must be 2 or 3 finite numbers, got {center_wl!r}")
    return as_points(center.reshape(1, -1), "center")[0]


class Region(Protocol):
    """A low exposure region, in wavelengths."""

    @property
    def bounds(self) -> FloatArray:
        """``[[x_min, x_max], [y_min, y_max], [z_min, z_max]]``, in wavelengths, shape (3, 2)."""
        ...

    def sample(self, step_wl: float) -> FloatArray:
        """Return the region's grid points of step ``step_wl``, shape ``(Q, 3)``."""
        ...

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which of ``points_wl`` (shape ``(P, 3)`` or ``(P, 2)``) lie in the region."""
        ...

    def lattice_bound(self, step_wl: float) -> int:
        """Return an upper bound of the number of grid points (before sampling them)."""
        ...


def _bounds(x: tuple[float, float], y: tuple[float, float], z: tuple[float, float]) -> FloatArray:
    return frozen(np.array([x, y, z], dtype=np.float64))


def _with_height(points_2d: FloatArray, z: float) -> FloatArray:
    """Return ``(P, 2)`` points as ``(P, 3)`` at height ``z``."""
    out = np.empty((points_2d.shape[0], DIM))
    out[:, :2] = points_2d
    out[:, 2] = z
    return out


def _at_height(pts: FloatArray, z: float, tolerance_wl: float) -> NDArray[np.bool_]:
    """Return which points are within ``tolerance_wl`` (plus rounding) of the height ``z``."""
    slack = float(tolerance_wl) + _HEIGHT_TOLERANCE * max(1.0, abs(z))
    return np.abs(pts[:, 2] - z) <= slack


def _height_levels(z0: float, z1: float, step: float) -> FloatArray:
    return _axis_points(z0, z1, step)


@dataclass(frozen=True)
class Rectangle:
    """Axis-aligned rectangle ``[x0, x1] x [y0, y1]`` at height ``z``, in wavelengths."""

    x0: float
    x1: float
    y0: float
    y1: float
    z: float = 0.0

    def __post_init__(self) -> None:
        _check_finite((self.x0, self.x1, self.y0, self.y1, self.z), "rectangle bounds")
        _check_interval(self.x0, self.x1, "x", "rectangle")
        _check_interval(self.y0, self.y1, "y", "rectangle")

    @property
    def bounds(self) -> FloatArray:
        """``[[x0, x1], [y0, y1], [z, z]]``."""
        return _bounds((self.x0, self.x1), (self.y0, self.y1), (self.z, self.z))

    def sample(self, step_wl: float) -> FloatArray:
        """Return the grid ``x0 + i*d`` times ``y0 + j*d`` at height ``z``, x-major, ``(Q, 3)``."""
        step = _check_step(step_wl)
        xs = _axis_points(self.x0, self.x1, step)
        ys = _axis_points(self.y0, self.y1, step)
        grid = np.empty((xs.size * ys.size, DIM))
        grid[:, 0] = np.repeat(xs, ys.size)
        grid[:, 1] = np.tile(ys, xs.size)
        grid[:, 2] = self.z
        return grid

    def contains_xy(self, pts: FloatArray, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points' ``(x, y)`` lie in the closed rectangle grown by the tolerance."""
        tol = float(tolerance_wl)
        return (
            (pts[:, 0] >= self.x0 - tol)
            & (pts[:, 0] <= self.x1 + tol)
            & (pts[:, 1] >= self.y0 - tol)
            & (pts[:, 1] <= self.y1 + tol)
        )

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie in the rectangle (at its height) grown by the tolerance."""
        pts = as_points(np.reshape(points_wl, (-1, np.shape(points_wl)[-1])), "points")
        return self.contains_xy(pts, tolerance_wl) & _at_height(pts, self.z, tolerance_wl)

    def lattice_bound(self, step_wl: float) -> int:
        """Return its number of grid points."""
        return lattice_size((self.x1 - self.x0, self.y1 - self.y0), step_wl)

    def scaled(self, factor: float) -> Rectangle:
        """Return the rectangle with every coordinate multiplied by ``factor`` > 0."""
        f = factor
        return Rectangle(self.x0 * f, self.x1 * f, self.y0 * f, self.y1 * f, self.z * f)


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``[x0, x1] x [y0, y1] x [z0, z1]``, in wavelengths."""

    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float

    def __post_init__(self) -> None:
        _check_finite((self.x0, self.x1, self.y0, self.y1, self.z0, self.z1), "box bounds")
        _check_interval(self.x0, self.x1, "x", "box")
        _check_interval(self.y0, self.y1, "y", "box")
        _check_interval(self.z0, self.z1, "z", "box")

    @property
    def bounds(self) -> FloatArray:
        """``[[x0, x1], [y0, y1], [z0, z1]]``."""
        return _bounds((self.x0, self.x1), (self.y0, self.y1), (self.z0, self.z1))

    def sample(self, step_wl: float) -> FloatArray:
        """Return ``x0 + i d``, ``y0 + j d``, ``z0 + l d`` (x-major, then y, then z), ``(Q, 3)``."""
        step = _check_step(step_wl)
        xs = _axis_points(self.x0, self.x1, step)
        ys = _axis_points(self.y0, self.y1, step)
        zs = _axis_points(self.z0, self.z1, step)
        grid = np.empty((xs.size, ys.size, zs.size, DIM))
        grid[..., 0] = xs[:, None, None]
        grid[..., 1] = ys[None, :, None]
        grid[..., 2] = zs[None, None, :]
        return grid.reshape(-1, DIM)

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie in the closed box grown by ``tolerance_wl``."""
        pts = as_points(np.reshape(points_wl, (-1, np.shape(points_wl)[-1])), "points")
        tol = float(tolerance_wl)
        lo, hi = self.bounds[:, 0] - tol, self.bounds[:, 1] + tol
        return np.all((pts >= lo) & (pts <= hi), axis=1)

    def lattice_bound(self, step_wl: float) -> int:
        """Return its number of grid points."""
        spans = (self.x1 - self.x0, self.y1 - self.y0, self.z1 - self.z0)
        return lattice_size(spans, step_wl)

    def scaled(self, factor: float) -> Box:
        """Return the box with every coordinate multiplied by ``factor`` > 0."""
        f = factor
        return Box(self.x0 * f, self.x1 * f, self.y0 * f, self.y1 * f, self.z0 * f, self.z1 * f)


def _polygon_area(vertices: FloatArray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def self_intersection(vertices: FloatArray) -> tuple[int, int] | None:
    """Return the first pair of non-adjacent edges of a polygon that touch, or None if simple.

    Edge ``i`` runs from vertex ``i`` to vertex ``i + 1`` (the last back to vertex 0);
    two closed segments touch when they cross or one's end lies on the other. The
    first pair in the order ``(i, j)``, ``i < j``; compiled (``M^2 / 2`` pairs, a
    1000-vertex outline in milliseconds).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    hit = _first_touching_edges(v[:, 0].copy(), v[:, 1].copy())
    return None if hit[0] < 0 else (int(hit[0]), int(hit[1]))


@njit(cache=True, nogil=True)
def _orient(px: float, py: float, qx: float, qy: float, rx: float, ry: float) -> float:
    return (qx - px) * (ry - py) - (qy - py) * (rx - px)


@njit(cache=True, nogil=True)
def _within(px: float, py: float, qx: float, qy: float, rx: float, ry: float) -> bool:
    return min(px, qx) <= rx <= max(px, qx) and min(py, qy) <= ry <= max(py, qy)


@njit(cache=True, nogil=True)
def _first_touching_edges(x: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[int, int]:
    """Return ``(i, j)`` of the first non-adjacent edges that touch, ``(-1, -1)`` if none."""
    m = x.size
    for i in range(m):
        i1 = i + 1 if i + 1 < m else 0
        ax, ay, bx, by = x[i], y[i], x[i1], y[i1]
        for j in range(i + 1, m):
            j1 = j + 1 if j + 1 < m else 0
            if j == i1 or i == j1:
                continue
            cx, cy, dx, dy = x[j], y[j], x[j1], y[j1]
            d1 = _orient(cx, cy, dx, dy, ax, ay)
            d2 = _orient(cx, cy, dx, dy, bx, by)
            d3 = _orient(ax, ay, bx, by, cx, cy)
            d4 = _orient(ax, ay, bx, by, dx, dy)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return i, j
            if (
                (d1 == 0 and _within(cx, cy, dx, dy, ax, ay))
                or (d2 == 0 and _within(cx, cy, dx, dy, bx, by))
                or (d3 == 0 and _within(ax, ay, bx, by, cx, cy))
                or (d4 == 0 and _within(ax, ay, bx, by, dx, dy))
            ):
                return i, j
    return -1, -1


def _as_vertices(vertices: ArrayLike) -> FloatArray:
    arr = np.array(vertices, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"polygon points must have shape (M, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("polygon points must be finite, got non-finite values")
    if arr.shape[0] < 3:
        raise ValueError(f"a polygon needs at least 3 points, got {arr.shape[0]}")
    span = float(np.ptp(arr, axis=0).max())
    if abs(_polygon_area(arr)) <= 1e-12 * max(span, 1.0) ** 2 and _collinear(arr):
        raise ValueError("polygon has zero area (its points are collinear or repeated)")
    crossing = self_intersection(arr)
    if crossing is not None:
        i, j = crossing
        raise ValueError(
            f"polygon is self-intersecting: edge {i} ({arr[i].tolist()} -> "
            f"{arr[(i + 1) % len(arr)].tolist()}) meets edge {j}; list the points in order "
            f"around the outline"
        )
    if abs(_polygon_area(arr)) <= 1e-12 * max(span, 1.0) ** 2:
        raise ValueError("polygon has zero area (its points are collinear or repeated)")
    return frozen(arr)


def _collinear(vertices: FloatArray) -> bool:
    """Return whether every vertex lies on one line (or all coincide)."""
    centred = vertices - vertices.mean(axis=0)
    return bool(np.linalg.matrix_rank(centred, tol=1e-12 * max(np.abs(centred).max(), 1e-300)) < 2)


class _Outline:
    """The 2-D part shared by :class:`Polygon` and :class:`Prism`: a simple polygon's outline."""

    vertices_wl: FloatArray

    def _xy_bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        lo = self.vertices_wl.min(axis=0)
        hi = self.vertices_wl.max(axis=0)
        return (float(lo[0]), float(hi[0])), (float(lo[1]), float(hi[1]))

    def contains_xy(self, pts: FloatArray, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points' ``(x, y)`` lie inside (even-odd) or within tolerance of an edge."""
        px = np.ascontiguousarray(pts[:, 0], dtype=np.float64)
        py = np.ascontiguousarray(pts[:, 1], dtype=np.float64)
        v = np.ascontiguousarray(self.vertices_wl, dtype=np.float64)
        out = np.empty(px.size, dtype=np.bool_)
        tol = max(float(tolerance_wl), 0.0)
        _inside_or_on_edge(px, py, v[:, 0].copy(), v[:, 1].copy(), tol * tol, out)
        return out

    def sample_xy(self, step: float) -> FloatArray:
        """Return the lattice points (anchored at the bounding box's lower-left corner) inside."""
        (x0, x1), (y0, y1) = self._xy_bounds()
        ys = _axis_points(y0, y1, step)
        xs = _axis_points(x0, x1, step)
        # Row by row, so a large bounding box never builds one huge candidate array.
        kept = []
        for x in xs:
            row = np.column_stack([np.full(ys.size, x), ys])
            kept.append(row[self.contains_xy(row, tolerance_wl=step * _EDGE_TOLERANCE)])
        return np.concatenate(kept) if kept else np.empty((0, 2))

    def lattice_bound_xy(self, step_wl: float) -> int:
        """Return the number of grid points of its bounding box (an upper bound)."""
        (x0, x1), (y0, y1) = self._xy_bounds()
        return lattice_size((x1 - x0, y1 - y0), step_wl)


@dataclass(frozen=True, eq=False)
class Polygon(_Outline):
    """Simple polygon given by its vertices ``(M, 2)``, M >= 3, at height ``z``, in wavelengths.

    Inside is decided by the even-odd rule; points on an edge are inside.
    A polygon whose edges cross is refused.
    """

    vertices_wl: FloatArray
    z: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertices_wl", _as_vertices(self.vertices_wl))
        _check_finite((self.z,), "polygon height z")

    @property
    def bounds(self) -> FloatArray:
        """Bounding box, shape (3, 2)."""
        x, y = self._xy_bounds()
        return _bounds(x, y, (self.z, self.z))

    def sample(self, step_wl: float) -> FloatArray:
        """Return the lattice points inside, at height ``z``, shape ``(Q, 3)``."""
        return _with_height(self.sample_xy(_check_step(step_wl)), self.z)

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie inside (at its height) or within ``tolerance_wl`` of an edge."""
        pts = as_points(np.reshape(points_wl, (-1, np.shape(points_wl)[-1])), "points")
        return self.contains_xy(pts, tolerance_wl) & _at_height(pts, self.z, tolerance_wl)

    def lattice_bound(self, step_wl: float) -> int:
        """Return the number of grid points of its bounding box (an upper bound)."""
        return self.lattice_bound_xy(step_wl)

    def scaled(self, factor: float) -> Polygon:
        """Return the polygon with every coordinate multiplied by ``factor`` > 0."""
        return Polygon(self.vertices_wl * factor, self.z * factor)


@dataclass(frozen=True, eq=False)
class Prism(_Outline):
    """A simple polygon ``(M, 2)`` extruded from height ``z0`` to ``z1``, in wavelengths."""

    vertices_wl: FloatArray
    z0: float
    z1: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertices_wl", _as_vertices(self.vertices_wl))
        _check_finite((self.z0, self.z1), "prism heights")
        _check_interval(self.z0, self.z1, "z", "prism")

    @property
    def bounds(self) -> FloatArray:
        """Bounding box, shape (3, 2)."""
        x, y = self._xy_bounds()
        return _bounds(x, y, (self.z0, self.z1))

    def sample(self, step_wl: float) -> FloatArray:
        """Return the polygon's lattice points at every height ``z0 + l d`` (z innermost)."""
        step = _check_step(step_wl)
        flat = self.sample_xy(step)
        zs = _height_levels(self.z0, self.z1, step)
        grid = np.empty((flat.shape[0], zs.size, DIM))
        grid[..., :2] = flat[:, None, :]
        grid[..., 2] = zs[None, :]
        return grid.reshape(-1, DIM)

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie in the closed prism grown by ``tolerance_wl``."""
        pts = as_points(np.reshape(points_wl, (-1, np.shape(points_wl)[-1])), "points")
        tol = float(tolerance_wl)
        heights = (pts[:, 2] >= self.z0 - tol) & (pts[:, 2] <= self.z1 + tol)
        return self.contains_xy(pts, tolerance_wl) & heights

    def lattice_bound(self, step_wl: float) -> int:
        """Return the number of grid points of its bounding box (an upper bound)."""
        return self.lattice_bound_xy(step_wl) * axis_count(self.z1 - self.z0, step_wl)

    def scaled(self, factor: float) -> Prism:
        """Return the prism with every coordinate multiplied by ``factor`` > 0."""
        return Prism(self.vertices_wl * factor, self.z0 * factor, self.z1 * factor)


Shape = Rectangle | Polygon | Box | Prism


@dataclass(frozen=True)
class RegionUnion:
    """Union of shapes; shared grid points count once."""

    shapes: tuple[Shape, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if len(self.shapes) == 0:
            raise ValueError("a region union needs at least one shape")

    @property
    def bounds(self) -> FloatArray:
        """Bounding box of all shapes, shape (3, 2)."""
        boxes = np.array([s.bounds for s in self.shapes])
        return frozen(np.column_stack([boxes[:, :, 0].min(axis=0), boxes[:, :, 1].max(axis=0)]))

    def sample(self, step_wl: float) -> FloatArray:
        """Return the union of the shapes' grids, each point once, in first-appearance order."""
        step = _check_step(step_wl)
        points = np.concatenate([s.sample(step) for s in self.shapes])
        return unique_points(points, step * _DEDUP_FRACTION)

    def contains(self, points_wl: ArrayLike, tolerance_wl: float = 0.0) -> NDArray[np.bool_]:
        """Return which points lie in at least one shape."""
        pts = as_points(np.reshape(points_wl, (-1, np.shape(points_wl)[-1])), "points")
        result = np.zeros(pts.shape[0], dtype=bool)
        for shape in self.shapes:
            result |= shape.contains(pts, tolerance_wl)
        return result

    def lattice_bound(self, step_wl: float) -> int:
        """Return an upper bound of the number of grid points."""
        return sum(s.lattice_bound(step_wl) for s in self.shapes)

    def scaled(self, factor: float) -> RegionUnion:
        """Return the union with every shape scaled by ``factor`` > 0."""
        return RegionUnion(tuple(s.scaled(factor) for s in self.shapes))


def unique_points(points_wl: FloatArray, resolution_wl: float) -> FloatArray:
    """Return ``points_wl`` without repeats (closer than ``resolution_wl``), first occurrences kept.

    Parameters
    ----------
    points_wl : ndarray, shape (P, 3)
        Points, in wavelengths.
    resolution_wl : float
        Two points whose coordinates round to the same multiple of this are one point.
    """
    if points_wl.shape[0] == 0:
        return points_wl.reshape(0, points_wl.shape[1] if points_wl.ndim == 2 else DIM)
    keys = np.round(points_wl / resolution_wl).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points_wl[np.sort(first)]


@njit(cache=True, nogil=True, error_model="numpy")
def _inside_or_on_edge(
    px: NDArray[np.float64],
    py: NDArray[np.float64],
    vx: NDArray[np.float64],
    vy: NDArray[np.float64],
    tol2: float,
    out: NDArray[np.bool_],
) -> None:
    """Write whether each point is inside the polygon ``(vx, vy)`` (even-odd) or on an edge.

    A point is on an edge when its squared distance to it is at most ``tol2`` (plus
    ``1e-24`` of the edge's squared length). Compiled, point by point over the edges:
    the cost of a polygon of many vertices is its bounding box's grid points times its
    vertices, with no per-edge array operations.
    """
    m = vx.size
    for i in range(px.size):
        x = px[i]
        y = py[i]
        inside = False
        on_edge = False
        for j in range(m):
            ax, ay = vx[j], vy[j]
            k = j + 1 if j + 1 < m else 0
            bx, by = vx[k], vy[k]
            if (ay > y) != (by > y):
                x_at = ax + (y - ay) * (bx - ax) / (by - ay)
                if x < x_at:
                    inside = not inside
            ex = bx - ax
            ey = by - ay
            length2 = ex * ex + ey * ey
            u = ((x - ax) * ex + (y - ay) * ey) / length2
            if u < 0.0:
                u = 0.0
            elif u > 1.0:
                u = 1.0
            dx = x - ax - u * ex
            dy = y - ay - u * ey
            if dx * dx + dy * dy <= tol2 + 1e-24 * length2:
                on_edge = True
        out[i] = inside or on_edge
