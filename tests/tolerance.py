"""Floating-point comparisons relative to the scale of the quantity compared.

``numpy.testing.assert_allclose`` with a tight ``rtol`` holds each value to its own size:
a singular value 1e-9 of the largest is then compared to 1e-21, below what another
BLAS path's rounding moves it. Values are compared here to ``rel`` times the scale of
the whole quantity (its largest magnitude unless given: sigma_1, the largest power,
the norm), which is what rounding is relative to.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def assert_close(
    actual: ArrayLike, expected: ArrayLike, rel: float, scale: float | None = None
) -> None:
    """Assert ``max |actual - expected| <= rel * scale``, ``scale`` default ``max |expected|``."""
    got = np.asarray(actual)
    want = np.asarray(expected)
    assert got.shape == want.shape, f"shapes differ: {got.shape} != {want.shape}"
    size = float(np.max(np.abs(want))) if scale is None and want.size else float(scale or 0.0)
    error = float(np.max(np.abs(got - want))) if got.size else 0.0
    assert error <= rel * size, (
        f"max |actual - expected| = {error:.3g} exceeds {rel:g} x scale {size:.3g}"
    )
