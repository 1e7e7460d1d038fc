"""Steering vectors of near-field positions, vectorised over positions.

``[a(r, f)]_n = g_n(r) exp(-j*2*pi*(f/fc)*||r - x_n||)`` with distances in
centre wavelengths and ``g_n`` the real amplitude of element ``n`` at ``r``:
``1/sqrt(N)`` for the paper's model (docs/api.md, "Conventions"), so each
column of :func:`steering_matrix` has unit norm and MRT towards ``r``
(``w = a(r)``) gives ``P(r) = |w^H a(r)|^2 = 1`` (0 dB). Element patterns and
spherical spreading give other amplitudes through ``gain`` (built by
:meth:`nearfield.radio.Radio.gain`).

Positions are ``(P, 3)`` (``(P, 2)`` means ``z = 0``). When every element and
point lies in ``z = 0`` the distances are computed from ``x`` and ``y`` alone,
so 2-D geometry gives exactly the values it gave before 3-D existed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal, NamedTuple

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from nearfield.parallel import default_threads, executor
from nearfield.points import DIM, FloatArray, all_finite, as_points

_CHUNK_POINTS = 256
"""Points per chunk: keeps each chunk's temporaries in cache (about 4x faster than one pass)."""
_PARALLEL_MIN_CHUNKS = 2
"""Below this many chunks, threads cost more than they save."""


def _points3(values: ArrayLike, name: str) -> NDArray[np.float64]:
    """Return ``values`` as ``(P, 3)`` float64, without a copy when they already are."""
    if (
        isinstance(values, np.ndarray)
        and values.dtype == np.float64
        and values.ndim == 2
        and values.shape[1] == DIM
    ):
        return values
    return as_points(np.asarray(values, dtype=np.float64).reshape(-1, np.shape(values)[-1]), name)


def distances_wl(
    elements_wl: ArrayLike, points_wl: ArrayLike, points_first: bool = False
) -> NDArray[np.float64]:
    """Return ``||r_p - x_n||`` in wavelengths, shape ``(N, P)`` (``(P, N)`` with ``points_first``).

    Both layouts hold the same values bit for bit: every entry comes from the
    same operations. The ``z`` term is left out when every ``z`` is zero (it
    would add exact zeros).
    """
    elements = _points3(elements_wl, "elements")
    pts = _points3(points_wl, "points")
    axes = 3 if np.any(elements[:, 2]) or np.any(pts[:, 2]) else 2
    if points_first:
        deltas = [pts[:, i, None] - elements[None, :, i] for i in range(axes)]
    else:
        deltas = [pts[None, :, i] - elements[:, i, None] for i in range(axes)]
    total = deltas[0]
    total *= total
    for delta in deltas[1:]:
        delta *= delta
        total += delta
    return np.sqrt(total, out=total)


def _phase_fraction(
    distances: NDArray[np.float64], frequency_ratio: float = 1.0
) -> NDArray[np.float64]:
    """Return ``-2*pi*(nu d - round(nu d))`` for the distances ``d`` (in place), ``nu = f/fc``."""
    frac = distances
    if frequency_ratio != 1.0:
        frac *= frequency_ratio
    frac -= np.rint(frac)
    frac *= -2.0 * np.pi
    return frac


# fdlibm's (k_sin.c, k_cos.c, e_rem_pio2.c): pi/2 in two parts (the first of 33 bits, so that
# j * _PIO2_HI is exact for the quadrants j reached here) and the kernels' coefficients on
# [-pi/4, pi/4], each within 1 ulp there.
_PIO2_HI = 1.57079632673412561417e00
_PIO2_LO = 6.07710050650619224932e-11
_TWO_OVER_PI = 6.36619772367581382433e-01
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
#: Phases up to this size (rad) are reduced by the two-part pi/2 to 1e-20; larger ones go to libm.
_PHASE_LIMIT = 1e5


@njit(cache=True, nogil=True)
def _sincos_rows(phase: NDArray[np.float64], out: NDArray[np.complex128]) -> bool:
    """Write ``exp(1j * phase)`` into ``out`` (same shape, both C-ordered 2-D); False if it cannot.

    One compiled pass of selects and arithmetic (no branch, no libm call), so
    that the compiler vectorises it (its speed and accuracy: docs/design.md).
    False, with ``out`` meaningless, if some ``|phase|`` exceeds
    ``_PHASE_LIMIT``: the caller then uses libm.
    """
    within = True
    rows, columns = phase.shape
    for row in range(rows):
        for i in range(columns):
            x = phase[row, i]
            within &= abs(x) <= _PHASE_LIMIT
            j = np.rint(x * _TWO_OVER_PI)
            y = (x - j * _PIO2_HI) - j * _PIO2_LO  # in [-pi/4, pi/4]
            z = y * y
            w = z * z
            sine = y + z * y * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
            r = z * (_C1 + z * (_C2 + z * _C3)) + w * w * (_C4 + z * (_C5 + z * _C6))
            half = 0.5 * z
            one = 1.0 - half
            cosine = one + (((1.0 - one) - half) + z * r)
            # Quadrant j mod 4, in floats (a conversion to int would stop the vectoriser).
            odd = j - 2.0 * np.floor(0.5 * j)
            quadrant = j - 4.0 * np.floor(0.25 * j)
            re = sine if odd == 1.0 else cosine
            im = cosine if odd == 1.0 else sine
            re = -re if (quadrant == 1.0 or quadrant == 2.0) else re
            im = -im if quadrant >= 2.0 else im
            out[row, i] = complex(re, im)
    return within


def unit_phasors(phase: NDArray[np.floating], out: NDArray[np.complexfloating]) -> None:
    """Write ``exp(1j * phase)`` into ``out`` (the phases' shape, 1-D or 2-D).

    complex128: :func:`_sincos_rows` (into a contiguous copy where ``out`` is a
    strided block of a larger matrix); otherwise, or for phases beyond its
    range, numpy's ``cos`` and ``sin`` of the real phase (SIMD in float32).
    Every caller goes through here, so a steering vector and the matrix's
    column for the same position stay equal bit for bit.
    """
    if not phase.size:
        return
    if out.dtype == np.complex128 and phase.dtype == np.float64 and phase.ndim in (1, 2):
        rows = np.ascontiguousarray(phase).reshape(-1, phase.shape[-1])
        target = out if out.flags.c_contiguous else np.empty(out.shape, dtype=np.complex128)
        if _sincos_rows(rows, target.reshape(rows.shape)):
            if target is not out:
                out[...] = target
            return
    np.cos(phase, out=out.real)
    np.sin(phase, out=out.imag)


_NO_Z = np.zeros(0)

#: ``gain(elements (N, 3), points (P, 3), distances, points_first) -> amplitudes``: the real
#: amplitude of every (element, point) pair, laid out as ``distances`` (``(N, P)``, or
#: ``(P, N)`` when ``points_first``). :meth:`nearfield.radio.Radio.gain` makes them.
GainFunction = Callable[[FloatArray, FloatArray, FloatArray, bool], FloatArray]


@njit(cache=True, nogil=True)
def _point_phase(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    z: NDArray[np.float64],
    px: float,
    py: float,
    pz: float,
    frequency_ratio: float,
    distances: NDArray[np.float64],
    phase: NDArray[np.float64],
) -> None:
    """Write one point's distances to the elements and :func:`_phase_fraction` of them.

    Element by element, the operations of :func:`distances_wl` and
    :func:`_phase_fraction` in their order (IEEE operations, no contraction:
    the same bits), without their numpy temporaries (the real-time path
    computes one such vector a request). ``z`` is empty when every element
    lies in ``z = 0`` (the ``z`` term is then ``pz^2``, left out for ``pz =
    0``, as ``distances_wl`` leaves it).
    """
    with_z = z.size > 0
    for n in range(x.size):
        d = px - x[n]
        d *= d
        dy = py - y[n]
        d += dy * dy
        if with_z:
            dz = pz - z[n]
            d += dz * dz
        elif pz != 0.0:
            d += pz * pz
        d = math.sqrt(d)
        distances[n] = d
        frac = d * frequency_ratio if frequency_ratio != 1.0 else d
        frac -= np.rint(frac)
        phase[n] = frac * (-2.0 * np.pi)


@njit(cache=True, nogil=True)
def _points_phase(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    z: NDArray[np.float64],
    pts: NDArray[np.float64],
    frequency_ratio: float,
    distances: NDArray[np.float64],
    phase: NDArray[np.float64],
) -> None:
    """Write :func:`_point_phase` of every point (rows of ``pts``) into rows of the outputs.

    ``distances`` is ``(P, N)``, or one ``(1, N)`` row reused for every point when
    only the phases are wanted.
    """
    reuse = distances.shape[0] == 1
    for p in range(pts.shape[0]):
        row = distances[0] if reuse else distances[p]
        _point_phase(x, y, z, pts[p, 0], pts[p, 1], pts[p, 2], frequency_ratio, row, phase[p])


def _fill(
    elements: NDArray[np.float64],
    pts: NDArray[np.float64],
    block: NDArray[np.complexfloating],
    points_first: bool,
    frequency_ratio: float,
    gain: GainFunction | None,
    columns: ElementColumns | None = None,
) -> None:
    """Write the steering vectors of ``pts`` into ``block`` (layout as :func:`distances_wl`).

    With ``points_first`` and ``columns`` (the elements' :func:`element_columns`), the
    distances and phases come from one compiled pass over the points (the operations of
    :func:`distances_wl` and :func:`_phase_fraction`, the same bits) instead of numpy's
    temporaries.
    """
    if points_first and columns is not None:
        z = _NO_Z if columns.z is None else columns.z
        phase = np.empty((pts.shape[0], elements.shape[0]))
        distances = np.empty((pts.shape[0] if gain is not None else 1, elements.shape[0]))
        _points_phase(columns.x, columns.y, z, pts, frequency_ratio, distances, phase)
        amplitude = None if gain is None else gain(elements, pts, distances, points_first)
    else:
        distances = distances_wl(elements, pts, points_first)
        amplitude = None if gain is None else gain(elements, pts, distances, points_first)
        phase = _phase_fraction(distances, frequency_ratio)  # in place: the gain has them
    unit_phasors(phase.astype(np.float32) if block.dtype == np.complex64 else phase, block)
    if amplitude is not None:
        block *= amplitude


def steering_matrix(
    elements_wl: ArrayLike | ElementColumns,
    points_wl: ArrayLike,
    dtype: type[np.complexfloating] = np.complex128,
    threads: int | None = None,
    order: Literal["C", "F"] = "C",
    *,
    frequency_ratio: float = 1.0,
    gain: GainFunction | None = None,
) -> NDArray[np.complexfloating]:
    """Return the steering vectors of ``points_wl`` as the columns of an ``(N, P)`` matrix.

    Parameters
    ----------
    elements_wl : array_like, shape (N, 3) or (N, 2), or ElementColumns
        Antenna positions, in wavelengths (or :func:`element_columns`' result, as
        :func:`steering_vector` takes it: not made again for the "F" layout).
    points_wl : array_like, shape (P, 3) or (P, 2)
        Positions, in wavelengths.
    dtype : {numpy.complex128, numpy.complex64}
        Output precision.
    threads : int, optional
        Threads computing chunks of at most 256 points at once (numpy releases
        the GIL in its ufuncs, the compiled pass of the "F" layout too: 2
        threads make the paper's A 1.9x faster). Default :func:`default_threads`;
        a server running one process per core passes 1. The result does not
        depend on it.
    order : {"C", "F"}
        Memory layout of the result, the values being the same: "C" (rows
        contiguous) suits products with the sample points (``w^H A``); "F"
        keeps each steering vector contiguous, as the batched solvers want
        (``A.T`` is then a C-ordered ``(P, N)`` array, no copy), and is made
        by one compiled pass over the points (:func:`_points_phase`).
    frequency_ratio : float
        ``f / fc``: the frequency, relative to the centre frequency whose
        wavelength the positions are in (1: the carrier).
    gain : callable, optional
        Real amplitude of each (element, point) pair
        (:meth:`nearfield.radio.Radio.gain`); default ``1/sqrt(N)``.

    Notes
    -----
    The phase is reduced to ``d - round(d)`` (a fraction of a wavelength) in
    float64 before the complex exponential, so that the complex64 variant
    loses nothing to the size of ``d``: its entries are then accurate to about
    3e-7 (float32 rounding of a phase below pi), which is what the fine-grid
    verifier relies on.
    """
    if dtype not in (np.complex128, np.complex64):
        raise ValueError(f"dtype must be numpy.complex128 or numpy.complex64, got {dtype!r}")
    if order not in ("C", "F"):
        raise ValueError(f"order must be 'C' or 'F', got {order!r}")
    if not (math.isfinite(frequency_ratio) and frequency_ratio > 0):
        raise ValueError(f"frequency_ratio must be finite and > 0, got {frequency_ratio!r}")
    known = elements_wl if isinstance(elements_wl, ElementColumns) else None
    elements = known.stacked if known is not None else _points3(elements_wl, "elements")
    pts = _points3(points_wl, "points")
    n_elements = elements.shape[0]
    rows = order == "F"  # fill the (P, N) C-ordered array whose transpose is returned
    shape = (pts.shape[0], n_elements) if rows else (n_elements, pts.shape[0])
    buffer = np.empty(shape, dtype=dtype)
    out = buffer.T if rows else buffer

    columns = (known if known is not None else element_columns(elements)) if rows else None
    wanted = default_threads() if threads is None else max(int(threads), 1)
    # Chunks of at most _CHUNK_POINTS, as even as the threads want: 400 points on two
    # threads are two chunks of 200, not 256 and 144.
    chunk = min(_CHUNK_POINTS, -(-pts.shape[0] // wanted)) if pts.shape[0] else _CHUNK_POINTS

    def fill(start: int) -> None:
        stop = min(start + chunk, pts.shape[0])
        block = buffer[start:stop] if rows else buffer[:, start:stop]
        _fill(elements, pts[start:stop], block, rows, frequency_ratio, gain, columns)

    starts = range(0, pts.shape[0], chunk)
    workers = min(wanted, len(starts))
    if workers > 1 and len(starts) >= _PARALLEL_MIN_CHUNKS:
        list(executor(workers).map(fill, starts))
    else:
        for start in starts:
            fill(start)
    if gain is None:
        out *= dtype(1.0 / np.sqrt(n_elements))
    return out


def element_columns(elements_wl: ArrayLike) -> ElementColumns:
    """Return the elements' coordinates as contiguous columns, for :func:`steering_vector`.

    ``z`` is None when every element lies in ``z = 0``. A caller steering many
    positions from one array (the real-time path) computes this once.
    """
    elements = _points3(elements_wl, "elements")
    x = np.ascontiguousarray(elements[:, 0])
    y = np.ascontiguousarray(elements[:, 1])
    z = np.ascontiguousarray(elements[:, 2]) if np.any(elements[:, 2]) else None
    return ElementColumns(x, y, z, elements)


class ElementColumns(NamedTuple):
    """Element coordinates in wavelengths, one contiguous ``(N,)`` array per axis.

    ``stacked`` is the ``(N, 3)`` array they come from, as a gain function takes it.
    """

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    z: NDArray[np.float64] | None
    stacked: NDArray[np.float64]


def steering_vector(
    elements_wl: ArrayLike | ElementColumns,
    point_wl: ArrayLike,
    *,
    frequency_ratio: float = 1.0,
    gain: GainFunction | None = None,
) -> NDArray[np.complex128]:
    """Return the steering vector ``a(r)`` of one position, shape ``(N,)``.

    Bit for bit the column :func:`steering_matrix` gives for the same position;
    unit-norm for the paper's model (``gain`` None). ``elements_wl`` may be
    :func:`element_columns`' result, which saves re-reading the array's layout
    on every call.
    """
    columns = elements_wl if isinstance(elements_wl, ElementColumns) else None
    point = np.asarray(point_wl, dtype=np.float64).reshape(-1)
    if point.shape not in ((2,), (DIM,)) or not all_finite(point):
        raise ValueError(f"position must be 2 or 3 finite numbers, got {point_wl!r}")
    if columns is None:
        columns = element_columns(elements_wl)
    # The real-time path: the distances and phases of one point with the operations
    # distances_wl and _phase_fraction use, in one compiled pass (the same bits as
    # steering_matrix's column); a gain function (element pattern, spherical spreading)
    # sees the distances as the matrix's (N, 1) block.
    pz = point[2] if point.size == DIM else 0.0
    d = np.empty(columns.x.shape[0])
    phase = np.empty_like(d)
    z = _NO_Z if columns.z is None else columns.z
    _point_phase(columns.x, columns.y, z, point[0], point[1], pz, frequency_ratio, d, phase)
    amplitude = None
    if gain is not None:
        point_row = np.zeros((1, DIM))
        point_row[0, : point.size] = point
        amplitude = gain(columns.stacked, point_row, d[:, None], False)[:, 0]
    vector = np.empty(d.shape[0], dtype=np.complex128)
    unit_phasors(phase, vector)
    if amplitude is None:
        vector *= 1.0 / math.sqrt(d.shape[0])
    else:
        vector *= amplitude
    return vector
