"""Received power patterns, power maps for figures, and the fine-grid verifier.

``P(r) = |w^H a(r)|^2`` (docs/api.md, "Conventions") for positions in
wavelengths, in the radio's own units: relative to MRT for the paper's model,
W/m^2 with spherical propagation. ``radio`` is a :class:`~nearfield.radio.Radio`
or element positions (the paper's model). Several weight vectors can be
evaluated at once: the steering vectors, which dominate the cost, are then
computed once. ``frequency_ratio`` evaluates at ``f = frequency_ratio fc``.

Two evaluation paths give the same numbers:

- **direct** (any array, any points): steering vectors in chunks of points,
  then one matrix product per chunk with all the ``w``. The chunks run on a
  thread pool (numpy and BLAS release the GIL), by default in complex64 (see
  :func:`max_power_on_grid` for why that is precise enough). Cost: about
  10-20 ns per (element, point) and core; 4 million points x 1000 elements
  take a minute or more.
- **fft** (a linear array along a coordinate axis, lattice positions, and a
  grid whose lines run along that axis): for a point at distance ``rho`` from
  the array's line, ``||r - x_n||`` depends only on ``(rho, u - u_n)`` (``u``
  the coordinate along the line); with the element offsets and the grid step
  multiples of one step ``g``, each grid line is a convolution of the
  (zero-filled) conjugate weights with a kernel ``h(rho, l g)`` (amplitude and
  phase of any model: both depend only on ``r - x_n``), evaluated by FFT in
  float64. The paper's 4-million-point lambda/4 grid takes about a second;
  entries are as exact as the direct complex128 evaluation (FFT rounding
  ~1e-15 of ``||w||``).

``method="auto"`` picks the FFT path whenever its conditions hold. Regions in
3-D (boxes, prisms) are gridded in 3-D; :func:`max_power_on_grid` takes
``slices`` to check them on a few horizontal slices instead (a full fine 3-D
grid of a room is billions of points).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.fft
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

from nearfield.geometry import (
    Polygon,
    Prism,
    Rectangle,
    RegionUnion,
    Shape,
    _axis_points,
)
from nearfield.parallel import default_threads
from nearfield.points import DIM, FloatArray, as_points
from nearfield.radio import Radio
from nearfield.units import linear_to_db

Region = Shape | RegionUnion
ProgressCallback = Callable[[int], None]
Plane = Literal["xy", "xz", "yz"]

#: Points per chunk of the direct path (N x chunk complex64 per worker: 32 MB for N = 1000).
_DIRECT_CHUNK = 4096
#: Grid lines per FFT batch.
_FFT_ROWS = 64
#: Largest denominator tried when matching the grid step with the element offsets.
_MAX_STEP_RATIO = 16
#: Relative tolerance for "collinear" and "on the lattice".
_LATTICE_TOLERANCE = 1e-9
_EDGE_TOLERANCE = 1e-9
_PLANE_AXES: dict[str, tuple[int, int, int]] = {"xy": (0, 1, 2), "xz": (0, 2, 1), "yz": (1, 2, 0)}


def _default_workers() -> int:
    return max(1, min(4, default_threads()))


def _as_radio(radio: Radio | ArrayLike) -> Radio:
    return radio if isinstance(radio, Radio) else Radio(np.asarray(radio, dtype=np.float64))


def _as_weights(weights: ArrayLike, n_elements: int) -> NDArray[np.complex128]:
    """Return ``weights`` as a ``(W, N)`` complex128 array, or raise ValueError."""
    w = np.asarray(weights, dtype=np.complex128)
    w2 = w.reshape(1, -1) if w.ndim == 1 else w
    if w2.ndim != 2 or w2.shape[1] != n_elements:
        raise ValueError(f"weights must have shape (N={n_elements},) or (W, N), got {w.shape}")
    return w2


def received_power(
    weights: ArrayLike,
    radio: Radio | ArrayLike,
    points_wl: ArrayLike,
    *,
    dtype: type[np.complexfloating] = np.complex128,
    workers: int | None = None,
    frequency_ratio: float = 1.0,
) -> NDArray[np.float64]:
    """Return ``P(r) = |w^H a(r)|^2`` at every point, linear, in the radio's units.

    Parameters
    ----------
    weights : array_like, shape (N,) or (W, N)
        One or several weight vectors (the paper's ``w``).
    radio : Radio or array_like, shape (N, 3) or (N, 2)
        The access point's model, or antenna positions in wavelengths.
    points_wl : array_like, shape (P, 3) or (P, 2)
        Positions, in wavelengths.
    dtype : {numpy.complex128, numpy.complex64}
        Precision of the steering vectors and the product.
    workers : int, optional
        Threads over chunks of points (default: the number of cores, at most 4).
    frequency_ratio : float
        ``f / fc`` (1: the carrier).

    Returns
    -------
    ndarray, shape (P,) or (W, P)
        The power of each ``w`` at each point, float64.
    """
    radio = _as_radio(radio)
    w = _as_weights(weights, radio.n_elements)
    pts = as_points(np.reshape(points_wl, (-1, np.shape(points_wl)[-1])), "points")
    out = np.empty((w.shape[0], pts.shape[0]))
    w_conj = np.conj(w).astype(dtype)

    def run(start: int) -> None:
        stop = min(start + _DIRECT_CHUNK, pts.shape[0])
        A = radio.steering_matrix(
            pts[start:stop], dtype=dtype, threads=1, frequency_ratio=frequency_ratio
        )
        amp = w_conj @ A
        out[:, start:stop] = amp.real.astype(np.float64) ** 2 + amp.imag.astype(np.float64) ** 2

    _run_chunks(run, range(0, pts.shape[0], _DIRECT_CHUNK), workers)
    return out[0] if np.ndim(weights) == 1 else out


def band_power(
    weights: ArrayLike, radio: Radio | ArrayLike, point_wl: ArrayLike, ratios: ArrayLike
) -> NDArray[np.float64]:
    """Return ``|w^H a(r, f)|^2`` of one position at each ``f / fc`` of ``ratios`` (evenly spaced).

    One steering vector and one phasor per element, then a recurrence over the
    frequencies (``a(r, f + df) = a(r, f) exp(-j 2 pi (df/fc) d)``): a few
    microseconds per frequency instead of a steering vector each. ``ratios``
    must be evenly spaced (``Band.dense_ratios``).
    """
    radio = _as_radio(radio)
    w = _as_weights(weights, radio.n_elements)[0]
    ratios = np.asarray(ratios, dtype=np.float64)
    if ratios.size == 0:
        return np.zeros(0)
    v = np.conj(w) * radio.steering_vector(point_wl, float(ratios[0]))
    out = np.empty(ratios.size)
    out[0] = abs(v.sum()) ** 2
    if ratios.size > 1:
        step = float(ratios[1] - ratios[0])
        if not np.allclose(np.diff(ratios), step, rtol=1e-9, atol=1e-15):
            raise ValueError("band_power needs evenly spaced frequency ratios")
        from nearfield.steering import distances_wl

        d = distances_wl(radio.elements_wl, np.asarray(point_wl, dtype=np.float64).reshape(1, -1))
        phase = -2.0 * np.pi * step * d[:, 0]
        rotor = np.cos(phase) + 1j * np.sin(phase)
        for i in range(1, ratios.size):
            v *= rotor
            out[i] = abs(v.sum()) ** 2
    return out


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
        ``max P(r)`` over the grid points, linear, in the radio's units.
    argmax_wl : ndarray, shape (W, 3)
        Where each maximum occurs, in wavelengths.
    n_points : int
        Number of grid points evaluated.
    step_wl : float
        Grid step, in wavelengths.
    method : str
        ``"fft"`` or ``"direct"`` (``"fft+direct"`` when the shapes needed both).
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
        """``max_power`` in dB."""
        return np.array([linear_to_db(float(p)) for p in self.max_power])


def _shapes(region: Region) -> tuple[Shape, ...]:
    return region.shapes if isinstance(region, RegionUnion) else (region,)


@dataclass(frozen=True)
class _Lattice:
    """A ULA-compatible description: elements at ``origin + index * g`` along one axis."""

    axis: int  # 0, 1, 2: the coordinate axis the array lies along
    line: FloatArray  # (3,): a point of the array's line (its coordinate along `axis` unused)
    origin: float
    index: NDArray[np.intp]
    g: float
    ratio: int  # grid step = ratio * g


def _lattice(elements_wl: FloatArray, step_wl: float) -> _Lattice | None:
    """Return the FFT path's description of the array for grid step ``step_wl``, or None."""
    scale = max(float(np.abs(elements_wl).max()), 1.0)
    for axis in (1, 0, 2):
        others = [i for i in range(DIM) if i != axis]
        if any(float(np.ptp(elements_wl[:, i])) > _LATTICE_TOLERANCE * scale for i in others):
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
                line = elements_wl[0].copy()
                return _Lattice(axis, line, origin, index.astype(np.intp), g, ratio)
    return None


@dataclass(frozen=True)
class _ShapeGrid:
    """A shape's lattice: the product of three axis vectors, with a mask of the points kept."""

    axes: tuple[FloatArray, FloatArray, FloatArray]
    mask: NDArray[np.bool_] | None  # shape (nx, ny, nz); None: every point

    @property
    def size(self) -> int:
        return (
            int(self.mask.sum()) if self.mask is not None else math.prod(a.size for a in self.axes)
        )


def _shape_grid(shape: Shape, step: float, z_levels: Sequence[float] | None) -> _ShapeGrid:
    """Return the lattice of ``shape`` at step ``step`` (as its ``sample`` grids it).

    With ``z_levels``, a shape with a height range (box, prism) is gridded
    only on the horizontal slices at those heights that it contains.
    """
    bounds = shape.bounds
    xs = _axis_points(bounds[0, 0], bounds[0, 1], step)
    ys = _axis_points(bounds[1, 0], bounds[1, 1], step)
    if isinstance(shape, Rectangle | Polygon):
        zs = np.array([shape.z])
    elif z_levels is not None:
        levels = np.asarray(z_levels, dtype=np.float64)
        zs = levels[(levels >= bounds[2, 0]) & (levels <= bounds[2, 1])]
    else:
        zs = _axis_points(bounds[2, 0], bounds[2, 1], step)
    mask = None
    if isinstance(shape, Polygon | Prism):
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        flat = np.column_stack([gx.ravel(), gy.ravel()])
        inside = shape.contains_xy(flat, tolerance_wl=step * _EDGE_TOLERANCE)
        mask = np.repeat(inside.reshape(xs.size, ys.size, 1), zs.size, axis=2)
    return _ShapeGrid((xs, ys, zs), mask)


def _grid_points(grid: _ShapeGrid) -> FloatArray:
    """Return the kept lattice points, x-major then y then z, ``(P, 3)``."""
    xs, ys, zs = grid.axes
    pts = np.empty((xs.size, ys.size, zs.size, DIM))
    pts[..., 0] = xs[:, None, None]
    pts[..., 1] = ys[None, :, None]
    pts[..., 2] = zs[None, None, :]
    pts = pts.reshape(-1, DIM)
    return pts if grid.mask is None else pts[grid.mask.ravel()]


def _kernel_amplitude(
    radio: Radio, lattice: _Lattice, rel: FloatArray, distance: FloatArray
) -> FloatArray | None:
    """Return the amplitude of the kernel at the relative positions ``rel`` (lines, taps, 3)."""
    gain = radio.gain()
    if gain is None:
        return None
    origin = np.zeros((1, DIM))
    flat = rel.reshape(-1, DIM)
    amp = gain(origin, flat, distance.reshape(1, -1), False)
    return amp.reshape(distance.shape)


def _fft_rows(
    w_conj: NDArray[np.complex128],
    radio: Radio,
    lattice: _Lattice,
    across: FloatArray,
    along: FloatArray,
    workers: int,
    frequency_ratio: float = 1.0,
) -> Iterator[tuple[int, NDArray[np.float64]]]:
    """Yield ``(first_line, power)`` with ``power`` of shape ``(W, lines, len(along))``.

    ``across`` holds, for each grid line, its position across the array's line
    as a ``(lines, 3)`` array whose ``lattice.axis`` coordinate is ignored;
    ``P`` at ``along[m] = along[0] + m * step``.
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
    scale = 1.0 / math.sqrt(radio.n_elements)
    others = [i for i in range(DIM) if i != lattice.axis]
    for first in range(0, across.shape[0], _FFT_ROWS):
        offsets = across[first : first + _FFT_ROWS][:, others] - lattice.line[others]
        rho2 = offsets[:, 0] ** 2
        if np.any(offsets[:, 1]):
            rho2 = rho2 + offsets[:, 1] ** 2
        distance = np.sqrt(rho2[:, None] + taps2[None, :])
        amplitude = None
        if radio.gain() is not None:
            rel = np.zeros((*distance.shape, DIM))
            rel[..., others[0]] = offsets[:, None, 0]
            rel[..., others[1]] = offsets[:, None, 1]
            rel[..., lattice.axis] = taps[None, :]
            amplitude = _kernel_amplitude(radio, lattice, rel, distance)
        phase = distance * frequency_ratio if frequency_ratio != 1.0 else distance
        phase -= np.rint(phase)
        kernel = np.zeros((distance.shape[0], nfft), dtype=np.complex128)
        if amplitude is None:
            kernel[:, :length] = np.exp(-2j * np.pi * phase) * scale
        else:
            kernel[:, :length] = np.exp(-2j * np.pi * phase) * amplitude
        k_hat = scipy.fft.fft(kernel, axis=1, workers=workers)
        rows = scipy.fft.ifft(u_hat[:, None, :] * k_hat[None, :, :], axis=2, workers=workers)
        rows = rows[:, :, picks]
        yield first, rows.real**2 + rows.imag**2


def _lines(grid: _ShapeGrid, axis: int) -> tuple[FloatArray, FloatArray, NDArray[np.bool_] | None]:
    """Return the grid's lines along ``axis``: ``(across (L, 3), along, mask (L, n_along))``."""
    along = grid.axes[axis]
    others = [i for i in range(DIM) if i != axis]
    a, b = np.meshgrid(grid.axes[others[0]], grid.axes[others[1]], indexing="ij")
    across = np.zeros((a.size, DIM))
    across[:, others[0]] = a.ravel()
    across[:, others[1]] = b.ravel()
    mask = None
    if grid.mask is not None:
        mask = np.moveaxis(grid.mask, axis, -1).reshape(a.size, along.size)
    return across, along, mask


def max_power_on_grid(
    weights: ArrayLike,
    radio: Radio | ArrayLike,
    region: Region,
    step_wl: float,
    *,
    method: str = "auto",
    dtype: type[np.complexfloating] = np.complex64,
    workers: int | None = None,
    progress: ProgressCallback | None = None,
    frequency_ratio: float = 1.0,
    z_levels: Sequence[float] | None = None,
) -> GridMaximum:
    """Return the max of ``P(r)`` over the region's grid of step ``step_wl``, for each ``w``.

    Parameters
    ----------
    weights : array_like, shape (N,) or (W, N)
        One or several weight vectors; the steering computation is shared.
    radio : Radio or array_like, shape (N, 3) or (N, 2)
        The access point's model, or antenna positions in wavelengths.
    region : a shape or a RegionUnion
        The region, in wavelengths. Each shape is gridded as its ``sample``
        does (lattice anchored at the lower corner of its bounding box,
        polygon points inside or on the boundary).
    step_wl : float
        Grid step ``Delta_c``, in wavelengths (the paper: 0.25).
    method : {"auto", "fft", "direct"}
        Evaluation path (see the module docstring); ``"fft"`` raises ValueError
        when its conditions do not hold for some shape.
    dtype : {numpy.complex64, numpy.complex128}
        Precision of the direct path (the FFT path is always float64).
    workers : int, optional
        Threads of the direct path (default: the cores, at most 4); the FFT
        path uses them for the transforms.
    progress : callable, optional
        Called with the number of grid points just evaluated, as they are.
    frequency_ratio : float
        ``f / fc`` to evaluate at (1: the carrier).
    z_levels : sequence of float, optional
        Heights (wavelengths) of the horizontal slices a box or prism is
        checked on, instead of its whole 3-D lattice.

    Notes
    -----
    Why complex64 is precise enough for the direct path: the phase
    ``2 pi ||r - x_n||`` is reduced to ``d - round(d)`` in float64 before it
    is rounded to float32 (:func:`nearfield.steering.steering_matrix`), so each
    entry of ``a(r)`` is off by at most ~3e-7 of its amplitude (phase rounding
    of a value below pi, plus cos/sin and scaling), and by Cauchy-Schwarz the
    amplitude ``w^H a(r)`` by at most ~3e-7 ``||a(r)||`` for ``||w|| <= 1``. At
    the -80 dB threshold (amplitude 1e-4) that is 0.3 % of the amplitude,
    +-0.03 dB of power, the worst case; float32 accumulation over the N
    products adds a comparable, random error (``tests/test_pattern.py``
    measures both against complex128 and checks them against that bound).
    Powers far below the threshold lose relative accuracy, but they never
    decide a maximum. Complex64 halves the memory traffic of the products and
    makes cos/sin SIMD-fast, about twice the speed of complex128.
    """
    radio = _as_radio(radio)
    w = _as_weights(weights, radio.n_elements)
    step = float(step_wl)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"step_wl must be a finite positive number, got {step_wl!r}")
    if method not in ("auto", "fft", "direct"):
        raise ValueError(f"method must be 'auto', 'fft' or 'direct', got {method!r}")
    lattice = _lattice(radio.elements_wl, step) if method != "direct" else None
    n_w = w.shape[0]
    best = np.full(n_w, -np.inf)
    where = np.zeros((n_w, DIM))
    n_points = 0
    used: set[str] = set()
    for shape in _shapes(region):
        grid = _shape_grid(shape, step, z_levels)
        use_fft = lattice is not None and grid.axes[lattice.axis].size >= 2
        if method == "fft" and not use_fft:
            raise ValueError(
                "the FFT path needs a linear array along x, y or z whose element offsets are "
                f"multiples of step_wl / k for some k <= {_MAX_STEP_RATIO}, and a grid that "
                "extends along the array's axis"
            )
        if use_fft:
            assert lattice is not None
            used.add("fft")
            across, along, mask = _lines(grid, lattice.axis)
            blocks = _fft_rows(
                np.conj(w), radio, lattice, across, along, workers or _default_workers(),
                frequency_ratio,
            )  # fmt: skip
            for first, power in blocks:
                if mask is not None:
                    power = np.where(mask[first : first + power.shape[1]][None], power, -np.inf)
                _update(best, where, power, across[first:], along, lattice.axis)
                if progress is not None:
                    progress(power.shape[1] * power.shape[2])
        else:
            used.add("direct")
            pts = _grid_points(grid)
            if pts.shape[0]:
                power = received_power(
                    w, radio, pts, dtype=dtype, workers=workers, frequency_ratio=frequency_ratio
                ).reshape(n_w, -1)
                i = np.argmax(power, axis=1)
                better = power[np.arange(n_w), i] > best
                best[better] = power[np.arange(n_w), i][better]
                where[better] = pts[i[better]]
            if progress is not None:
                progress(pts.shape[0])
        n_points += grid.size
    return GridMaximum(
        max_power=np.maximum(best, 0.0),
        argmax_wl=where,
        n_points=n_points,
        step_wl=step,
        method="+".join(sorted(used)) if used else "direct",
        dtype="complex128" if used == {"fft"} else np.dtype(dtype).name,
    )


def _update(
    best: NDArray[np.float64],
    where: NDArray[np.float64],
    power: NDArray[np.float64],
    across: FloatArray,
    along: FloatArray,
    axis: int,
) -> None:
    """Fold a ``(W, lines, along)`` block of powers into the running maxima."""
    n_w = power.shape[0]
    flat = power.reshape(n_w, -1)
    i = np.argmax(flat, axis=1)
    value = flat[np.arange(n_w), i]
    better = value > best
    line, col = np.divmod(i, power.shape[2])
    for k in np.flatnonzero(better):
        best[k] = value[k]
        point = across[line[k]].copy()
        point[axis] = along[col[k]]
        where[k] = point


def power_map(
    weights: ArrayLike,
    radio: Radio | ArrayLike,
    u_wl: ArrayLike,
    v_wl: ArrayLike,
    *,
    plane: Plane = "xy",
    offset_wl: float = 0.0,
    workers: int | None = None,
    frequency_ratio: float = 1.0,
) -> NDArray[np.float64]:
    """Return ``P`` on the grid ``u_wl`` x ``v_wl`` of a plane, linear, shape ``([W,] nv, nu)``.

    ``plane`` ``"xy"`` (u = x, v = y, at ``z = offset_wl``: the default, the
    paper's maps), ``"xz"`` (at ``y = offset_wl``) or ``"yz"`` (at ``x =
    offset_wl``). For figures (``imshow(..., origin="lower")``): row ``i`` is
    ``v_wl[i]``, column ``j`` is ``u_wl[j]``. Uses the FFT lines of
    :func:`max_power_on_grid` when the array is linear along ``u`` or ``v``,
    the grid along it is uniform and commensurate with the elements (float64,
    exact to rounding), the direct complex128 evaluation otherwise.
    """
    radio = _as_radio(radio)
    w = _as_weights(weights, radio.n_elements)
    us, vs = np.asarray(u_wl, dtype=np.float64), np.asarray(v_wl, dtype=np.float64)
    u_axis, v_axis, w_axis = _PLANE_AXES[plane]
    out: NDArray[np.float64] | None = None
    for along_axis, along, across in ((v_axis, vs, us), (u_axis, us, vs)):
        if along.size < 2 or not np.allclose(np.diff(along), along[1] - along[0], rtol=1e-9):
            continue
        lattice = _lattice(radio.elements_wl, float(along[1] - along[0]))
        if lattice is None or lattice.axis != along_axis:
            continue
        lines = np.zeros((across.size, DIM))
        lines[:, u_axis if along_axis == v_axis else v_axis] = across
        lines[:, w_axis] = offset_wl
        power = np.empty((w.shape[0], across.size, along.size))
        rows = _fft_rows(
            np.conj(w), radio, lattice, lines, along, workers or _default_workers(), frequency_ratio
        )
        for first, block in rows:
            power[:, first : first + block.shape[1]] = block
        out = np.swapaxes(power, 1, 2) if along_axis == v_axis else power
        break
    if out is None:
        grid_u, grid_v = np.meshgrid(us, vs)
        pts = np.zeros((grid_u.size, DIM))
        pts[:, u_axis] = grid_u.ravel()
        pts[:, v_axis] = grid_v.ravel()
        pts[:, w_axis] = offset_wl
        out = received_power(
            w, radio, pts, workers=workers, frequency_ratio=frequency_ratio
        ).reshape(-1, vs.size, us.size)
    return out[0] if np.ndim(weights) == 1 else out


__all__ = ["GridMaximum", "band_power", "max_power_on_grid", "power_map", "received_power"]
