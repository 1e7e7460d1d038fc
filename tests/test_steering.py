import cmath
import math

import numpy as np
import pytest

from nearfield.geometry import ArrayGeometry
from nearfield.steering import steering_matrix, steering_vector


def _per_element(elements, point):
    """The CONTRACT.md formula, one element at a time, in plain Python."""
    n = len(elements)
    return [cmath.exp(-2j * math.pi * math.dist(point, e)) / math.sqrt(n) for e in elements]


@pytest.fixture(scope="module")
def geometry():
    rng = np.random.default_rng(3)
    elements = ArrayGeometry.ula(37, 0.5, "y").positions_wl
    points = np.column_stack([rng.uniform(50, 3000, 20), rng.uniform(-800, 800, 20)])
    return elements, points


def test_steering_matrix_matches_the_per_element_formula(geometry):
    elements, points = geometry
    A = steering_matrix(elements, points)
    expected = np.array([_per_element(elements.tolist(), p) for p in points.tolist()]).T
    np.testing.assert_allclose(A, expected, rtol=0, atol=1e-12)


def test_steering_vector_is_the_matrix_column_and_unit_norm(geometry):
    elements, points = geometry
    A = steering_matrix(elements, points)
    for j in (0, 7, 19):
        a = steering_vector(elements, points[j])
        np.testing.assert_array_equal(a, A[:, j])
    np.testing.assert_allclose(np.linalg.norm(A, axis=0), 1.0, rtol=1e-13)


def test_complex64_steering_is_accurate_to_float32_rounding(geometry):
    elements, points = geometry
    exact = steering_matrix(elements, points)
    single = steering_matrix(elements, points, dtype=np.complex64)
    assert single.dtype == np.complex64
    assert np.max(np.abs(single - exact)) * math.sqrt(len(elements)) < 1e-6


def test_mrt_gives_zero_db_at_the_user(geometry):
    elements, points = geometry
    a = steering_vector(elements, points[0])
    assert abs(np.vdot(a, a)) ** 2 == pytest.approx(1.0, rel=1e-14)


def test_column_major_steering_holds_the_same_values(geometry):
    elements, points = geometry
    rows_first = steering_matrix(elements, points, order="F")
    assert rows_first.flags.f_contiguous
    np.testing.assert_array_equal(rows_first, steering_matrix(elements, points))
    with pytest.raises(ValueError, match="order"):
        steering_matrix(elements, points, order="K")
