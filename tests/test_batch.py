"""Batched DoSP and the batched certificate equal their one-by-one versions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.solvers import dosp, solve, solve_many
from nearfield.solvers.base import (
    BatchSolution,
    Solution,
    certified_max_power,
    finalize,
    finalize_batch,
    finalize_many,
)
from nearfield.steering import steering_matrix
from tests.conftest import PAPER_T, random_array


def assert_same_precoders(many, one_by_one):
    assert len(many) == len(one_by_one)
    for m, r in zip(many, one_by_one, strict=True):
        assert m.k == r.k
        assert m.rank == r.rank
        np.testing.assert_allclose(m.weights, r.weights, rtol=0, atol=1e-12)
        assert m.user_power == pytest.approx(r.user_power, rel=1e-9, abs=1e-18)
        # Amplitudes, internal units (||w|| <= 1, LER columns of norm about 1): one-by-one DoSP
        # certifies from its coordinates, with their rounding bound (1e-11 to 1e-10) added.
        assert abs(math.sqrt(m.max_ler_power) - math.sqrt(r.max_ler_power)) <= 1e-9
        assert m.scale == pytest.approx(r.scale, rel=1e-12)
        assert m.warnings == r.warnings


@pytest.fixture(scope="module")
def scene():
    elements = ArrayGeometry.ula(64, 0.5, "y").positions_wl
    region = Rectangle(40, 60, -10, 10)
    points = region.sample(0.8)
    return elements, region, build_basis(elements, points)


def grid_users(region, count, seed):
    """Users all around the LER, including inside it and in its shadow behind it."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(2, 120, count), rng.uniform(-70, 70, count)])


@pytest.mark.parametrize(
    ("threshold_db", "threads"), [(-90.0, 1), (-60.0, 3), (-30.0, 1), (-5.0, 2)]
)
def test_batched_dosp_equals_one_by_one(scene, threshold_db, threads):
    elements, region, basis = scene
    t = 10 ** (threshold_db / 10)
    users = grid_users(region, 2 * dosp.BATCH_USERS + 44, seed=int(-threshold_db))
    a_users = steering_matrix(elements, users, order="F")
    # The users span three chunks of dosp.BATCH_USERS (with one thread).
    many = solve_many("dosp", basis, a_users, t, threads=threads)
    one_by_one = [solve("dosp", basis, a_users[:, u].copy(), t) for u in range(a_users.shape[1])]
    assert_same_precoders(many, one_by_one)
    # The users inside the LER (handed to solve() one by one) are covered too.
    assert any(region.contains(users)[u] for u in range(len(users)))


@pytest.mark.parametrize("seed", range(8))
def test_batched_dosp_equals_one_by_one_on_random_geometries(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(64, 160))
    elements = random_array(rng, n)
    side, x0, y0 = rng.uniform(6, 16), rng.uniform(30, 90), rng.uniform(-30, 20)
    region = Rectangle(x0, x0 + side, y0, y0 + side)
    # Q from about 200 to 1800 samples: one to four blocks of the search.
    basis = build_basis(elements, region.sample(rng.uniform(0.3, 0.6)))
    # Users all around the LER, some inside it and some in its shadow (cancelled projections).
    users = np.column_stack([rng.uniform(2, 150, 320), rng.uniform(-90, 90, 320)])
    t = 10 ** (rng.uniform(-70, -10) / 10)
    a_users = steering_matrix(elements, users, order="F")
    one_by_one = [solve("dosp", basis, a_users[:, u].copy(), t) for u in range(len(users))]
    for threads in (1, 2):
        assert_same_precoders(solve_many("dosp", basis, a_users, t, threads=threads), one_by_one)


def test_batched_dosp_equals_one_by_one_on_the_paper_scenario(paper_site, paper_basis):
    rng = np.random.default_rng(5)
    users = np.column_stack([rng.uniform(100, 4000, 200), rng.uniform(-1500, 2000, 200)])
    a_users = steering_matrix(paper_site.array.positions_wl, users)
    many = solve_many("dosp", paper_basis, a_users, PAPER_T)
    one_by_one = [solve("dosp", paper_basis, a_users[:, u].copy(), PAPER_T) for u in range(200)]
    assert_same_precoders(many, one_by_one)
    assert len({p.k for p in many}) > 5  # a spread of k, not one easy case


@pytest.mark.parametrize("threads", [1, 2])
def test_solve_many_of_other_methods_equals_solve(scene, threads):
    elements, region, basis = scene
    a_users = steering_matrix(elements, grid_users(region, 20, seed=3))
    many = solve_many("rzf", basis, a_users, 1e-6, threads=threads)
    one_by_one = [solve("rzf", basis, a_users[:, u].copy(), 1e-6) for u in range(20)]
    assert_same_precoders(many, one_by_one)


def test_batched_certificate_equals_one_by_one_and_keeps_finalize_semantics(scene):
    elements, region, basis = scene
    rng = np.random.default_rng(11)
    n = basis.n_elements
    a_users = steering_matrix(elements, grid_users(region, 6, seed=4))
    bad = np.full(n, np.nan, dtype=complex)
    solutions = [
        Solution(weights=rng.standard_normal(n) + 1j * rng.standard_normal(n)),  # norm >> 1
        Solution(weights=bad),  # non-finite
        Solution(weights=np.ones(3)),  # wrong shape
        Solution(weights=a_users[:, 3] * 0.5, orthogonal_rows=0),
        Solution(weights=np.zeros(n)),
        Solution(weights=a_users[:, 5], orthogonal_rows=0, warnings=("kept",)),
    ]
    many = finalize_many(basis, a_users, solutions, 1e-4, "test")
    one_by_one = [finalize(basis, a_users[:, u], s, 1e-4, "test") for u, s in enumerate(solutions)]
    assert_same_precoders(many, one_by_one)
    assert "invalid weights" in many[1].warnings[0]
    assert many[5].warnings[0] == "kept"


def test_batched_certificate_bounds_match_direct_evaluation(scene):
    elements, region, basis = scene
    A = steering_matrix(elements, region.sample(0.8))
    a_users = steering_matrix(elements, grid_users(region, 50, seed=8))
    solutions = dosp.solve_batch(basis, a_users, 1e-7)
    precoders = finalize_many(basis, a_users, solutions, 1e-7, "dosp")
    for s, p in zip(solutions, precoders, strict=True):
        direct = float(np.max(np.abs(p.weights.conj() @ A) ** 2))
        assert direct <= p.max_ler_power * (1 + 1e-9) + 1e-24
        assert p.max_ler_power == pytest.approx(
            certified_max_power(basis, p.weights, s.orthogonal_rows), rel=1e-9, abs=1e-24
        )


def test_batch_coordinates_are_the_products_to_their_error_and_certify(scene):
    """Each row's coordinates are B^H w to its stated error; the bound from them holds."""
    elements, region, basis = scene
    A = steering_matrix(elements, region.sample(0.8))
    rows = steering_matrix(elements, grid_users(region, 60, seed=9)).T
    batch = dosp.solve_rows(basis, rows, 1e-7)
    product = np.conj(batch.weights @ basis.B_conj)
    known = np.isfinite(batch.coordinate_errors)
    assert known.sum() >= 20
    distance = np.linalg.norm(batch.coordinates - product, axis=1)
    assert np.all(distance[known] <= batch.coordinate_errors[known])
    # Rounding's error off the shadow; in it (inside the LER too), at most 1e-3 of the
    # limit's amplitude (dosp._SHADOW_SLACK), or no coordinates at all.
    cancelled = np.array([p < dosp._CANCELLATION_FLOOR * n for _, _, n, p in
                          (dosp._coefficients(basis, row) for row in rows)])  # fmt: skip
    assert cancelled.any()
    assert np.all(batch.coordinate_errors[known & ~cancelled] <= 1e-9)
    assert np.all(batch.coordinate_errors[known & cancelled] <= 1e-3 * np.sqrt(1e-7))
    precoders = finalize_batch(basis, rows, batch, 1e-7, "dosp")
    for u, p in enumerate(precoders):
        direct = float(np.max(np.abs(p.weights.conj() @ A) ** 2))
        assert direct <= p.max_ler_power * (1 + 1e-9) + 1e-24, u


def test_solve_batch_rejects_a_wrong_shape(scene):
    _, _, basis = scene
    with pytest.raises(ValueError, match="shape"):
        dosp.solve_batch(basis, np.zeros((3, 2), dtype=complex), 1e-6)


def test_empty_batch(scene):
    _, _, basis = scene
    assert solve_many("dosp", basis, np.zeros((basis.n_elements, 0), dtype=complex), 1e-6) == []


def test_finalize_batch_checks_every_row_and_leaves_the_raw_weights_alone(scene):
    elements, region, basis = scene
    rng = np.random.default_rng(12)
    n = basis.n_elements
    a_users = steering_matrix(elements, grid_users(region, 5, seed=6), order="F")
    raw = np.stack(
        [
            3.0 * a_users[:, 0],  # ||w|| = 3: normalised
            np.full(n, np.inf + 0j),  # non-finite: zeros and a warning
            a_users[:, 2],  # MRT: above t near the LER, so scaled
            np.zeros(n),
            0.1 * (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / np.sqrt(n),
        ]
    )
    before = raw.copy()
    batch = BatchSolution(
        weights=raw, k=None, orthogonal_rows=np.zeros(5, dtype=np.intp), warnings=[("w",)] * 5
    )
    many = finalize_batch(basis, a_users.T, batch, 1e-4, "test")
    np.testing.assert_array_equal(raw, before)
    one_by_one = [
        finalize(basis, a_users[:, u], Solution(weights=raw[u], warnings=("w",)), 1e-4, "test")
        for u in range(5)
    ]
    assert_same_precoders(many, one_by_one)
    assert "invalid weights" in many[1].warnings[1]
    assert many[0].scale < 1 / 3 + 1e-12
    assert many[2].scale < 1
    assert "weights scaled" in many[2].warnings[-1]
    A = steering_matrix(elements, region.sample(0.8))
    for p in many:
        assert np.linalg.norm(p.weights) <= 1 + 1e-12
        assert float(np.max(np.abs(p.weights.conj() @ A) ** 2)) <= 1e-4 * (1 + 1e-9)
