"""Points in space and small shared helpers of the maths: a leaf (it imports nothing of ours).

Positions are 3-D, in centre wavelengths, as ``(P, 3)`` float64 arrays
(:data:`DIM`); :func:`as_points` accepts ``[x, y]`` rows too and reads them as
``[x, y, 0]``, so every 2-D input keeps its meaning (a 2-D configuration gives
exactly what it gave before 3-D existed).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

DIM = 3
"""Coordinates of a position: x, y, z. A 2-D ``[x, y]`` means ``[x, y, 0]``."""


def as_points(values: ArrayLike, name: str = "points") -> FloatArray:
    """Return ``values`` as a new ``(P, 3)`` float64 array; ``[x, y]`` rows get ``z = 0``.

    Parameters
    ----------
    values : array_like, shape (P, 2) or (P, 3)
        Positions, in wavelengths.
    name : str
        What they are, for the error message.

    Raises
    ------
    ValueError
        If the shape is not ``(P, 2)`` or ``(P, 3)`` or a value is not finite.
    """
    arr = np.array(values, dtype=np.float64)
    if arr.ndim == 2 and arr.shape[0] == 0 and arr.shape[1] in (0, 2, 3):
        return np.zeros((0, DIM))
    if arr.ndim != 2 or arr.shape[1] not in (2, DIM):
        raise ValueError(f"{name} must have shape (P, 2) or (P, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got non-finite values")
    if arr.shape[1] == 2:
        arr = np.column_stack([arr, np.zeros(arr.shape[0])])
    return np.ascontiguousarray(arr)


#: Up to this many values, :func:`all_finite` checks them one by one in Python.
_FEW_VALUES = 8


def all_finite(values: NDArray[np.float64]) -> bool:
    """Return whether every entry of the float array ``values`` is finite.

    A few values (a position) are checked one by one: a numpy reduction's call
    costs several times more than that (the real-time path checks every request's).
    """
    if values.size <= _FEW_VALUES:
        return all(map(math.isfinite, values.ravel().tolist()))
    return bool(np.isfinite(values).all())


def row_norms_squared(rows: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``||row||^2`` of every row of a complex ``(U, N)`` array (one pass, no temporary)."""
    flat = np.ascontiguousarray(rows).view(np.float64)
    return np.einsum("ij,ij->i", flat, flat)


def divide_in_place(values: NDArray[np.complex128], divisors: float | FloatArray) -> None:
    """Divide a contiguous complex array in place by real ``divisors`` (a scalar, or ``(U, 1)``).

    Numpy's ``values /= divisors`` divides a complex by a real as ``(re, im) * (1 /
    d)``: this is the same product, bit for bit (but for the sign of a zero), made on
    the float64 view, without numpy's complex division (docs/performance.md).
    """
    flat = values.view(np.float64)
    if isinstance(divisors, float):  # one user's: no 0-d array to make
        flat *= 1.0 / divisors
    else:
        flat *= 1.0 / np.asarray(divisors, dtype=np.float64)


def vector_norm(vector: NDArray[np.complex128]) -> float:
    """Return ``||vector||`` of a 1-D array, from one BLAS dot.

    ``numpy.linalg.norm`` of a complex vector costs 5-10 us more (copies of its
    real and imaginary parts), which the real-time path pays several times.
    """
    return math.sqrt(np.vdot(vector, vector).real)


def frozen(arr: NDArray[Any]) -> NDArray[Any]:
    """Return ``arr`` marked read-only (values that travel must not change under a reader)."""
    arr.setflags(write=False)
    return arr


def is_planar(*point_sets: FloatArray) -> bool:
    """Return whether every point of the ``(P, 3)`` sets lies in the plane ``z = 0``."""
    return all(not np.any(points[:, 2]) for points in point_sets)
