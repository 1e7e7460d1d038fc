"""Steering vectors of near-field positions, vectorised over positions.

``[a(r)]_n = exp(-j*2*pi*||r - x_n||) / sqrt(N)`` with distances in wavelengths
(CONTRACT.md). Each column of :func:`steering_matrix` has unit norm, so MRT
towards ``r`` (``w = a(r)``) gives ``P(r) = |w^H a(r)|^2 = 1`` (0 dB).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nearfield.parallel import default_threads, executor

_CHUNK_POINTS = 256
"""Points per chunk: keeps each chunk's temporaries in cache (about 4x faster than one pass)."""
_PARALLEL_MIN_CHUNKS = 2
"""Below this many chunks, threads cost more than they save."""


def distances_wl(
    elements_wl: NDArray[np.float64], points_wl: ArrayLike, points_first: bool = False
) -> NDArray[np.float64]:
    """Return ``||r_p - x_n||`` in wavelengths, shape ``(N, P)`` (``(P, N)`` with ``points_first``).

    Both layouts hold the same values bit for bit: every entry comes from the
    same operations.
    """
    pts = np.asarray(points_wl, dtype=np.float64).reshape(-1, 2)
    if points_first:
        dx = pts[:, 0, None] - elements_wl[None, :, 0]
        dy = pts[:, 1, None] - elements_wl[None, :, 1]
    else:
        dx = pts[None, :, 0] - elements_wl[:, 0, None]
        dy = pts[None, :, 1] - elements_wl[:, 1, None]
    dx *= dx
    dy *= dy
    dx += dy
    return np.sqrt(dx, out=dx)


def _phase_fraction(
    elements_wl: NDArray[np.float64], points_wl: NDArray[np.float64], points_first: bool = False
) -> NDArray[np.float64]:
    """Return ``-2*pi*(d - round(d))`` for the distances ``d`` (float64, laid out as
    :func:`distances_wl`'s)."""
    frac = distances_wl(elements_wl, points_wl, points_first)
    frac -= np.rint(frac)
    frac *= -2.0 * np.pi
    return frac


def _unit_phasors(phase: NDArray[np.floating], out: NDArray[np.complexfloating]) -> None:
    """Write ``exp(1j * phase)`` into ``out`` as ``cos`` and ``sin`` of the real phase.

    Twice as fast as ``np.exp(1j * phase)`` (no complex temporary, no complex
    exponential), and equal to it bit for bit on the phases tried (the same
    libm cosine and sine).
    """
    np.cos(phase, out=out.real)
    np.sin(phase, out=out.imag)


def steering_matrix(
    elements_wl: NDArray[np.float64],
    points_wl: ArrayLike,
    dtype: type[np.complexfloating] = np.complex128,
    threads: int | None = None,
    order: Literal["C", "F"] = "C",
) -> NDArray[np.complexfloating]:
    """Return the steering vectors of ``points_wl`` as the columns of an ``(N, P)`` matrix.

    Parameters
    ----------
    elements_wl : ndarray, shape (N, 2)
        Antenna positions, in wavelengths.
    points_wl : array_like, shape (P, 2)
        Positions, in wavelengths.
    dtype : {numpy.complex128, numpy.complex64}
        Output precision.
    threads : int, optional
        Threads computing chunks of 256 points at once (numpy releases the GIL
        in its ufuncs: 2 threads make the paper's A 1.9x faster). Default
        :func:`default_threads`; a server running one process per core passes 1.
        The result does not depend on it.
    order : {"C", "F"}
        Memory layout of the result, the values being the same: "C" (rows
        contiguous) suits products with the sample points (``w^H A``); "F"
        keeps each steering vector contiguous, as the batched solvers want
        (``A.T`` is then a C-ordered ``(P, N)`` array, no copy).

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
    pts = np.asarray(points_wl, dtype=np.float64).reshape(-1, 2)
    n_elements = elements_wl.shape[0]
    rows = order == "F"  # fill the (P, N) C-ordered array whose transpose is returned
    shape = (pts.shape[0], n_elements) if rows else (n_elements, pts.shape[0])
    buffer = np.empty(shape, dtype=dtype)
    out = buffer.T if rows else buffer

    def fill(start: int) -> None:
        stop = min(start + _CHUNK_POINTS, pts.shape[0])
        if rows:
            block = buffer[start:stop]
            phase = _phase_fraction(elements_wl, pts[start:stop], points_first=True)
        else:
            block = buffer[:, start:stop]
            phase = _phase_fraction(elements_wl, pts[start:stop])
        _unit_phasors(phase.astype(np.float32) if dtype == np.complex64 else phase, block)

    starts = range(0, pts.shape[0], _CHUNK_POINTS)
    workers = min(default_threads() if threads is None else max(int(threads), 1), len(starts))
    if workers > 1 and len(starts) >= _PARALLEL_MIN_CHUNKS:
        list(executor(workers).map(fill, starts))
    else:
        for start in starts:
            fill(start)
    out *= dtype(1.0 / np.sqrt(n_elements))
    return out


def steering_vector(
    elements_wl: NDArray[np.float64], point_wl: ArrayLike
) -> NDArray[np.complex128]:
    """Return the unit-norm steering vector ``a(r)`` of one position, shape ``(N,)``.

    Bit for bit the column :func:`steering_matrix` gives for the same position.
    """
    phase = _phase_fraction(elements_wl, np.asarray(point_wl, dtype=np.float64).reshape(1, 2))
    out = np.empty(elements_wl.shape[0], dtype=np.complex128)
    _unit_phasors(phase[:, 0], out)
    out *= 1.0 / np.sqrt(elements_wl.shape[0])
    return out
