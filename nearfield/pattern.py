"""Received power patterns, power maps for figures, and the fine-grid verifier.

``P(r) = |w^H a(r)|^2`` (CONTRACT.md), relative to MRT (1 = 0 dB), for
positions in wavelengths. Several weight vectors can be evaluated at once:
the steering vectors, which dominate the cost, are then computed once.

Two evaluation paths give the same numbers:

- **direct** (any array, any points): steering vectors in chunks of points,
  then one matrix product per chunk with all the ``w``. The chunks run on a
  thread pool (numpy and BLAS release the GIL), by default in complex64 (see
  :func:`max_power_on_grid` for why that is precise enough). Cost: about
  10-20 ns per (element, point) and core; 4 million points x 1000 elements
  take a minute or more.
- **fft** (a linear array along a coordinate axis, lattice positions, and a
  grid whose rows run along that axis): for a fixed distance ``x`` from the
  array axis, ``||r - x_n||`` depends only on ``(x, y - y_n)``; with the
  element offsets and the grid step multiples of one step ``g``, each grid
  row is a convolution of the (zero-filled) conjugate weights with a kernel
  ``h(x, l g)``, evaluated by FFT in float64. The paper's 4-million-point
  lambda/4 grid takes about a second; entries are as exact as the direct
  complex128 evaluation (FFT rounding ~1e-15 of ``||w||``).

``method="auto"`` picks the FFT path whenever its conditions hold.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import scipy.fft
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from nearfield.geometry import Polygon, Rectangle, RegionUnion, _axis_points
from nearfield.steering import steering_matrix
from nearfield.units import linear_to_db

Shape = Rectangle | Polygon
Region = Shape | RegionUnion
ProgressCallback = Callable[[int], None]

#: Points per chunk of the direct path (N x chunk complex64 per worker: 32 MB for N = 1000).
_DIRECT_CHUNK = 4096
#: Grid rows per FFT batch.
_FFT_ROWS = 64
#: Largest denominator tried when matching the grid step with the element offsets.
_MAX_STEP_RATIO = 16
#: Relative tolerance for "collinear" and "on the lattice".
_LATTICE_TOLERANCE = 1e-9
_EDGE_TOLERANCE = 1e-9


def _default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def _as_weights(weights: ArrayLike, n_elements: int) -> NDArray[np.complex128]:
    """Return ``weights`` as a ``(W, N)`` complex128 array, or raise ValueError."""
    w = np.asarray(weights, dtype=np.complex128)
    w2 = w.reshape(1, -1) if w.ndim == 1 else w
    if w2.ndim != 2 or w2.shape[1] != n_elements:
        raise ValueError(f"weights must have shape (N={n_elements},) or (W, N), got {w.shape}")
    return w2


def received_power(
    weights: ArrayLike,
    elements_wl: NDArray[np.float64],
    points_wl: ArrayLike,
    *,
    dtype: type[np.complexfloating] = np.complex128,
    workers: int | None = None,
) -> NDArray[np.float64]:
    """Return ``P(r) = |w^H a(r)|^2`` at every point, linear (1 = MRT).

    Parameters
    ----------
    weights : array_like, shape (N,) or (W, N)
        One or several weight vectors (the paper's ``w``).
    elements_wl : ndarray, shape (N, 2)
        Antenna positions, in wavelengths.
    points_wl : array_like, shape (P, 2)
        Positions, in wavelengths.
    dtype : {numpy.complex128, numpy.complex64}
        Precision of the steering vectors and the product.
    workers : int, optional
        Threads over chunks of points (default: the number of cores, at most 4).

    Returns
    -------
    ndarray, shape (P,) or (W, P)
        The power of each ``w`` at each point, float64.
    """
    w = _as_weights(weights, elements_wl.shape[0])
    pts = np.asarray(points_wl, dtype=np.float64).reshape(-1, 2)
    out = np.empty((w.shape[0], pts.shape[0]))
    w_conj = np.conj(w).astype(dtype)

    def run(start: int) -> None:
        stop = min(start + _DIRECT_CHUNK, pts.shape[0])
        amp = w_conj @ steering_matrix(elements_wl, pts[start:stop], dtype)
        out[:, start:stop] = amp.real.astype(np.float64) ** 2 + amp.imag.astype(np.float64) ** 2

    _run_chunks(run, range(0, pts.shape[0], _DIRECT_CHUNK), workers)
    return out[0] if np.ndim(weights) == 1 else out


def _run_chunks(run: Callable[[int], None], starts: range, workers: int | None) -> None:
    """Run ``run(start)`` for every start on a thread pool, BLAS single-threaded inside."""
    n_workers = workers or _default_workers()
    with threadpool_limits(1):
        if n_workers == 1:
            for start in starts:
                run(start)
            return
        with ThreadPoolExecutor(n_workers) as pool:
            list(pool.map(run, starts))


@dataclass(frozen=True)
class GridMaximum:
    """The maximum power over a fine grid of a region, for each weight vector.

    Attributes
    ----------
    max_power : ndarray, shape (W,)
        ``max P(r)`` over the grid points, linear (1 = MRT).
    argmax_wl : ndarray, shape (W, 2)
        Where each maximum occurs, in wavelengths.
    n_points : int
        Number of grid points evaluated.
    step_wl : float
        Grid step, in wavelengths.
    method : str
        ``"fft"`` or ``"direct"``.
    dtype : str
        Precision of the evaluation (``"complex128"`` or ``"complex64"``).
    """

    max_power: NDArray[np.float64]
    argmax_wl: NDArray[np.float64]
    n_points: int
    step_wl: float
    method: str
    dtype: str

    @property
    def max_power_db(self) -> NDArray[np.float64]:
        """``max_power`` in dB relative to MRT."""
        return np.array([linear_to_db(float(p)) for p in self.max_power])


def _shapes(region: Region) -> tuple[Shape, ...]:
    return region.shapes if isinstance(region, RegionUnion) else (region,)


@dataclass(frozen=True)
class _Lattice:
    """A ULA-compatible description: elements at ``origin + index * g`` along one axis."""

    axis: int  # 0: the array lies along x, 1: along y
    offset_across: float  # the elements' common coordinate across the axis
    origin: float
    index: NDArray[np.intp]
    g: float
    ratio: int  # grid step = ratio * g


def _lattice(elements_wl: NDArray[np.float64], step_wl: float) -> _Lattice | None:
    """Return the FFT path's description of the array for grid step ``step_wl``, or None."""
    scale = max(float(np.abs(elements_wl).max()), 1.0)
    for axis in (1, 0):
        across = elements_wl[:, 1 - axis]
        if float(np.ptp(across)) > _LATTICE_TOLERANCE * scale:
            continue
        along = elements_wl[:, axis]
        origin = float(along.min())
        for ratio in range(1, _MAX_STEP_RATIO + 1):
            g = step_wl / ratio
            index_float = (along - origin) / g
            index = np.rint(index_float)
            if np.max(np.abs(index_float - index)) <= _LATTICE_TOLERANCE * max(
                1.0, float(index.max())
            ):
                if index.max() > 50_000_000:
                    return None
                return _Lattice(axis, float(across[0]), origin, index.astype(np.intp), g, ratio)
    return None


def _rows(
    shape: Shape, step_wl: float, axis: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return ``(across, along)`` coordinates of the shape's lattice: rows run along ``axis``."""
    x0, x1, y0, y1 = shape.bounds
    xs, ys = _axis_points(x0, x1, step_wl), _axis_points(y0, y1, step_wl)
    return (xs, ys) if axis == 1 else (ys, xs)


def _row_mask(
    shape: Shape, across: NDArray[np.float64], along: NDArray[np.float64], axis: int, step: float
) -> NDArray[np.bool_] | None:
    """Return which lattice points of the rows are inside ``shape`` (None: all, a rectangle)."""
    if isinstance(shape, Rectangle):
        return None
    pts, _ = _points(across, along, axis, None)
    inside = shape.contains(pts, tolerance_wl=step * _EDGE_TOLERANCE)
    return inside.reshape(across.size, along.size)


def _fft_rows(
    w_conj: NDArray[np.complex128],
    lattice: _Lattice,
    n_elements: int,
    across: NDArray[np.float64],
    along: NDArray[np.float64],
    workers: int,
) -> Iterator[tuple[int, NDArray[np.float64]]]:
    """Yield ``(first_row, power)`` with ``power`` of shape ``(W, rows, len(along))``.

    Row ``i`` is the line at ``across[i]``; ``P`` at ``along[m] = along[0] + m * step``.
    """
    g, p = lattice.g, lattice.ratio
    n_along = along.size
    n_index = int(lattice.index.max()) + 1
    length = (n_along - 1) * p + n_index  # kernel taps l = -(n_index - 1) .. (n_along - 1) p
    nfft = scipy.fft.next_fast_len(length)
    u = np.zeros((w_conj.shape[0], nfft), dtype=np.complex128)
    u[:, lattice.index] = w_conj
    u_hat = scipy.fft.fft(u, axis=1, workers=workers)
    taps = along[0] - lattice.origin + g * np.arange(-(n_index - 1), (n_along - 1) * p + 1)
    taps2 = taps * taps
    picks = n_index - 1 + p * np.arange(n_along)
    scale = 1.0 / math.sqrt(n_elements)
    for first in range(0, across.size, _FFT_ROWS):
        d_across = across[first : first + _FFT_ROWS] - lattice.offset_across
        distance = np.sqrt(d_across[:, None] ** 2 + taps2[None, :])
        distance -= np.rint(distance)
        kernel = np.zeros((d_across.size, nfft), dtype=np.complex128)
        kernel[:, :length] = np.exp(-2j * np.pi * distance) * scale
        k_hat = scipy.fft.fft(kernel, axis=1, workers=workers)
        rows = scipy.fft.ifft(u_hat[:, None, :] * k_hat[None, :, :], axis=2, workers=workers)
        rows = rows[:, :, picks]
        yield first, rows.real**2 + rows.imag**2


def max_power_on_grid(
    weights: ArrayLike,
    elements_wl: NDArray[np.float64],
    region: Region,
    step_wl: float,
    *,
    method: str = "auto",
    dtype: type[np.complexfloating] = np.complex64,
    workers: int | None = None,
    progress: ProgressCallback | None = None,
) -> GridMaximum:
    """Return the max of ``P(r)`` over the region's grid of step ``step_wl``, for each ``w``.

    Parameters
    ----------
    weights : array_like, shape (N,) or (W, N)
        One or several weight vectors; the steering computation is shared.
    elements_wl : ndarray, shape (N, 2)
        Antenna positions, in wavelengths.
    region : Rectangle, Polygon or RegionUnion
        The region, in wavelengths. Each shape is gridded as its ``sample``
        does (lattice anchored at the lower-left corner of its bounding box,
        polygon points inside or on the boundary).
    step_wl : float
        Grid step ``Delta_c``, in wavelengths (the paper: 0.25).
    method : {"auto", "fft", "direct"}
        Evaluation path (see the module docstring); ``"fft"`` raises ValueError
        when its conditions do not hold.
    dtype : {numpy.complex64, numpy.complex128}
        Precision of the direct path (the FFT path is always float64).
    workers : int, optional
        Threads of the direct path (default: the cores, at most 4); the FFT
        path uses them for the transforms.
    progress : callable, optional
        Called with the number of grid points just evaluated, as they are.

    Notes
    -----
    Why complex64 is precise enough for the direct path: the phase
    ``2 pi ||r - x_n||`` is reduced to ``d - round(d)`` in float64 before it
    is rounded to float32 (:func:`nearfield.steering.steering_matrix`), so each
    entry of ``a(r)`` is off by at most ~3e-7 / sqrt(N) (phase rounding of a
    value below pi, plus cos/sin and scaling), and by Cauchy-Schwarz the
    amplitude ``w^H a(r)`` by at most ~3e-7 for ``||w|| <= 1``. At the -80 dB
    threshold (amplitude 1e-4) that is 0.3 % of the amplitude, +-0.03 dB of
    power, the worst case; float32 accumulation over the N products adds a
    comparable, random error (``tests/test_pattern.py`` measures both against
    complex128 and checks them against that bound). Powers far below the
    threshold lose relative accuracy, but they never decide a maximum.
    Complex64 halves the memory traffic of the products and makes cos/sin
    SIMD-fast, about twice the speed of complex128.
    """
    w = _as_weights(weights, elements_wl.shape[0])
    step = float(step_wl)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"step_wl must be a finite positive number, got {step_wl!r}")
    if method not in ("auto", "fft", "direct"):
        raise ValueError(f"method must be 'auto', 'fft' or 'direct', got {method!r}")
    lattice = _lattice(elements_wl, step) if method != "direct" else None
    if method == "fft" and lattice is None:
        raise ValueError(
            "the FFT path needs a linear array along x or y whose element offsets are multiples "
            f"of step_wl / k for some k <= {_MAX_STEP_RATIO}"
        )
    use_fft = lattice is not None
    n_w = w.shape[0]
    best = np.full(n_w, -np.inf)
    where = np.zeros((n_w, 2))
    n_points = 0
    for shape in _shapes(region):
        axis = lattice.axis if lattice is not None else 1
        across, along = _rows(shape, step, axis)
        mask = _row_mask(shape, across, along, axis, step)
        if use_fft:
            assert lattice is not None
            blocks = _fft_rows(
                np.conj(w),
                lattice,
                elements_wl.shape[0],
                across,
                along,
                workers or _default_workers(),
            )
            for first, power in blocks:
                if mask is not None:
                    power = np.where(mask[first : first + power.shape[1]][None], power, -np.inf)
                _update(best, where, power, across[first:], along, axis)
                if progress is not None:
                    progress(power.shape[1] * power.shape[2])
        else:
            pts, _ = _points(across, along, axis, mask)
            power = received_power(w, elements_wl, pts, dtype=dtype, workers=workers)
            power = power.reshape(n_w, -1)
            if power.shape[1]:
                i = np.argmax(power, axis=1)
                better = power[np.arange(n_w), i] > best
                best[better] = power[np.arange(n_w), i][better]
                where[better] = pts[i[better]]
            if progress is not None:
                progress(pts.shape[0])
        n_points += int(mask.sum()) if mask is not None else across.size * along.size
    return GridMaximum(
        max_power=np.maximum(best, 0.0),
        argmax_wl=where,
        n_points=n_points,
        step_wl=step,
        method="fft" if use_fft else "direct",
        dtype="complex128" if use_fft else np.dtype(dtype).name,
    )


def _points(
    across: NDArray[np.float64],
    along: NDArray[np.float64],
    axis: int,
    mask: NDArray[np.bool_] | None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_] | None]:
    """Return the lattice points (x, y) row by row, masked."""
    a, b = np.meshgrid(across, along, indexing="ij")
    pts = np.column_stack([a.ravel(), b.ravel()] if axis == 1 else [b.ravel(), a.ravel()])
    if mask is not None:
        pts = pts[mask.ravel()]
    return pts, mask


def _update(
    best: NDArray[np.float64],
    where: NDArray[np.float64],
    power: NDArray[np.float64],
    across: NDArray[np.float64],
    along: NDArray[np.float64],
    axis: int,
) -> None:
    """Fold a ``(W, rows, along)`` block of powers into the running maxima."""
    n_w = power.shape[0]
    flat = power.reshape(n_w, -1)
    i = np.argmax(flat, axis=1)
    value = flat[np.arange(n_w), i]
    better = value > best
    row, col = np.divmod(i, power.shape[2])
    for k in np.flatnonzero(better):
        best[k] = value[k]
        point = (across[row[k]], along[col[k]])
        where[k] = point if axis == 1 else point[::-1]


def power_map(
    weights: ArrayLike,
    elements_wl: NDArray[np.float64],
    x_wl: ArrayLike,
    y_wl: ArrayLike,
    *,
    workers: int | None = None,
) -> NDArray[np.float64]:
    """Return ``P(x, y)`` on the grid ``x_wl`` x ``y_wl``, linear, shape ``([W,] ny, nx)``.

    For figures (``imshow(..., origin="lower")``): row ``i`` is ``y_wl[i]``,
    column ``j`` is ``x_wl[j]``. Uses the FFT rows of :func:`max_power_on_grid`
    when the array is linear along an axis whose grid coordinates are
    uniformly spaced and commensurate with the elements (float64, exact to
    rounding), the direct complex128 evaluation otherwise.
    """
    w = _as_weights(weights, elements_wl.shape[0])
    xs, ys = np.asarray(x_wl, dtype=np.float64), np.asarray(y_wl, dtype=np.float64)
    out: NDArray[np.float64] | None = None
    for axis, along, across in ((1, ys, xs), (0, xs, ys)):
        if along.size < 2 or not np.allclose(np.diff(along), along[1] - along[0], rtol=1e-9):
            continue
        lattice = _lattice(elements_wl, float(along[1] - along[0]))
        if lattice is None or lattice.axis != axis:
            continue
        power = np.empty((w.shape[0], across.size, along.size))
        rows = _fft_rows(
            np.conj(w), lattice, elements_wl.shape[0], across, along, workers or _default_workers()
        )
        for first, block in rows:
            power[:, first : first + block.shape[1]] = block
        out = np.swapaxes(power, 1, 2) if axis == 1 else power
        break
    if out is None:
        grid_x, grid_y = np.meshgrid(xs, ys)
        pts = np.column_stack([grid_x.ravel(), grid_y.ravel()])
        out = received_power(w, elements_wl, pts, workers=workers).reshape(-1, ys.size, xs.size)
    return out[0] if np.ndim(weights) == 1 else out


__all__ = ["GridMaximum", "max_power_on_grid", "power_map", "received_power"]
