"""On random small scenarios, DoSP gives the same k and w with the randomized builder as with
numpy's full SVD (the paper's scenario is checked in test_paper_scenario.py)."""

from __future__ import annotations

import numpy as np
import pytest

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.solvers import solve
from nearfield.steering import steering_vector


def random_case(seed: int):
    """Return (elements_wl, points_wl, users_wl, t) of a random near-field scenario.

    Arrays of 200-320 elements and LERs of more than 200 samples, so that the
    randomized builder really sketches (its first sketch has 192 columns, less
    than min(N, Q)) instead of falling back to the exact decomposition.
    """
    rng = np.random.default_rng(seed)
    n = int(rng.integers(200, 320))
    if rng.random() < 0.5:
        spacing = float(rng.choice([0.5, 0.4, 0.25]))
        elements = ArrayGeometry.ula(n, spacing, "y").positions_wl
    else:  # an irregular array: sorted random positions along y, a little off the axis
        elements = np.column_stack(
            [rng.normal(0.0, 0.05, n), np.sort(rng.uniform(-n / 4, n / 4, n))]
        )
    aperture = float(np.ptp(elements[:, 1]))
    distance = rng.uniform(aperture / 2, 2 * aperture)
    width, height = rng.uniform(20.0, 50.0, 2)
    y0 = rng.uniform(-aperture / 2, aperture / 2 - height)
    step = rng.uniform(1.2, 2.0)
    points = Rectangle(distance, distance + width, y0, y0 + height).sample(step)
    users = np.column_stack(
        [rng.uniform(distance / 2, distance + width, 6), rng.uniform(y0 - 80, y0 - 10, 6)]
    )
    t = 10 ** (rng.uniform(-90.0, -40.0) / 10)
    return elements, points, users, t


@pytest.mark.parametrize("seed", range(12))
def test_randomized_builder_gives_the_full_svd_dosp(seed):
    elements, points, users, t = random_case(seed)
    fast = build_basis(elements, points, method="randomized", seed=seed)
    full = build_basis(elements, points, method="svd")
    assert len(fast.singular_values) < min(len(elements), len(points))  # it did sketch
    assert fast.rank == full.rank
    for user in users:
        a_us = steering_vector(elements, user)
        p_fast = solve("dosp", fast, a_us, t)
        p_full = solve("dosp", full, a_us, t)
        assert p_fast.k == p_full.k, (seed, user)
        np.testing.assert_allclose(p_fast.weights, p_full.weights, rtol=0, atol=1e-9)
