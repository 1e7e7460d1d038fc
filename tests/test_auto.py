"""``auto``: certified, never worse than DoSP or RZF, close to the exact optimum, on time.

The expectations are independent of auto's own arithmetic: the exact
optimum of P2 (:func:`nearfield.solvers.optimal.solve`, itself checked against
Clarabel in tests/test_optimal.py), DoSP and RZF as registered, and the power
on every LER sample evaluated from first principles with
:func:`nearfield.steering.steering_matrix`.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import blas
from threadpoolctl import threadpool_limits

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.solvers import SOLVERS, auto, solve, solve_many
from nearfield.solvers.base import finalize
from nearfield.solvers.bound import power_upper_bound, power_upper_bounds
from nearfield.solvers.tiles import sample_tiles
from nearfield.steering import steering_matrix, steering_vector
from tests.conftest import random_array

#: Generous budget for the quality checks: the machine may be loaded, the answer must not be.
GENEROUS_S = 10.0


@pytest.fixture(autouse=True, scope="module")
def one_blas_thread():
    """One BLAS thread, as the service runs (PRECODER_BLAS_THREADS): threaded OpenBLAS makes
    the refinement's many small products many times slower on shared cores."""
    with threadpool_limits(1):
        yield


def certified_auto(basis, a_us, t, budget_s=GENEROUS_S):
    """Return auto's certified precoder with the given budget (as the registry would)."""
    return finalize(basis, a_us, auto.solve(basis, a_us, t, budget_s=budget_s), t, "auto")


def direct_max_power(weights, A):
    """Return ``max_q |w^H a_q|^2`` over the LER samples, from the steering matrix."""
    return float(np.max(np.abs(weights.conj() @ A) ** 2))


def random_case(seed):
    """A small random array, an LER rectangle in front of it, its A, and random users."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(10, 22))
    elements = random_array(rng, n)
    x0 = float(rng.uniform(15, 30))
    y0 = float(rng.uniform(-12, 4))
    region = Rectangle(x0, x0 + float(rng.uniform(3, 8)), y0, y0 + float(rng.uniform(3, 8)))
    points = region.sample(float(rng.uniform(0.6, 1.2)))
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    users = np.column_stack([rng.uniform(3, 45, 4), rng.uniform(-25, 25, 4)])
    users = users[~region.contains(users)]
    t = 10 ** (float(rng.uniform(-60, -15)) / 10)
    return elements, basis, A, users, t


@pytest.fixture(scope="module")
def shadow_scene():
    """A 96-element ULA and an LER 60-84 wavelengths away (rank 39, Q = 625).

    At t = -40 dB a user at (50, 6), between the array and the LER, gets -60 dB
    from DoSP where the exact optimum gives -29 dB; (70, -60) is well separated.
    """
    elements = ArrayGeometry.ula(96, 0.5, "y").positions_wl
    region = Rectangle(60, 84, -6, 18)
    points = region.sample(1.0)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    return elements, region, basis, A


@pytest.mark.parametrize("seed", range(8))
def test_auto_on_small_random_cases_meets_t_and_reaches_the_optimum(seed):
    elements, basis, A, users, t = random_case(seed)
    for user in users:
        a_us = steering_vector(elements, user)
        p = certified_auto(basis, a_us, t)
        exact = solve("optimal", basis, a_us, t)
        best_baseline = max(solve(m, basis, a_us, t).user_power for m in ("dosp", "rzf"))
        # Every sample, from first principles; the norm; the reported figures.
        assert direct_max_power(p.weights, A) <= t * (1 + 1e-9)
        assert np.linalg.norm(p.weights) <= 1 + 1e-12
        assert p.user_power == pytest.approx(abs(np.vdot(p.weights, a_us)) ** 2, rel=1e-12)
        assert p.method == "auto"
        # Never worse than DoSP or RZF (on the fast path, DoSP within 0.1 dB of MRT, by
        # less than that 0.1 dB); never above the exact optimum (its certificate holds on
        # the same samples).
        tolerance = auto.NEAR_BOUND if p.details["stopped"] == "near_mrt" else 1 - 1e-9
        assert p.user_power >= best_baseline * tolerance
        assert p.user_power <= exact.user_power * (1 + 1e-6) + 1e-18
        # Here r + 1 <= the subspace's dimension, so the refinement works in the whole
        # reduced space: it must land on the optimum (0.2 dB: the barrier's tolerance).
        assert p.details["subspace_dimension"] in (0, basis.rank, basis.rank + 1)
        assert 10 * np.log10(exact.user_power / p.user_power) <= 0.2
        # The bound the answer reports holds: the optimum is below it.
        optimum_db = exact.user_power_db
        assert optimum_db <= p.user_power_db + p.details["gap_db_bound"] + 1e-6
        assert optimum_db <= p.details["upper_bound_db"] + 1e-6


@pytest.mark.parametrize("seed", range(10, 14))
def test_the_energy_bound_holds_for_every_method(seed):
    elements, basis, _A, users, t = random_case(seed)
    for user in users:
        a_us = steering_vector(elements, user)
        bound = power_upper_bound(basis, a_us, t)
        assert bound <= float(np.vdot(a_us, a_us).real) * (1 + 1e-12)  # at most MRT
        for method in ("dosp", "rzf", "optimal"):
            assert solve(method, basis, a_us, t).user_power <= bound * (1 + 1e-9)
        # Each rho_E of the dual is a bound (its formula, in numpy); the least is at most any.
        c_power = np.abs(np.conj(a_us) @ basis.B) ** 2
        beta2 = max(float(np.vdot(a_us, a_us).real) - c_power.sum(), 0.0)  # ||a - B c||^2
        sigma2 = basis.singular_values[: basis.rank] ** 2
        energy = basis.n_columns * (np.sqrt(t) + basis.residual) ** 2
        for rho in 10.0 ** np.linspace(-6, 16, 23) / sigma2[0]:
            dual = (np.sum(c_power / (1 + rho * sigma2)) + beta2) * (1 + rho * energy)
            assert bound <= dual * (1 + 1e-12)
    # All the users in one call, from the same coefficients: the single answers, to the bit.
    rows = np.array([steering_vector(elements, user) for user in users])
    coefficients = np.array([np.dot(np.conj(row), basis.B) for row in rows])
    singles = [power_upper_bound(basis, a, t, c) for a, c in zip(rows, coefficients, strict=True)]
    assert power_upper_bounds(basis, rows, t, coefficients).tolist() == singles
    from_products = power_upper_bounds(basis, rows, t)  # c from one product over the users
    mrt = np.sum(np.abs(rows) ** 2, axis=1)  # the bounds' scale: they are at most MRT's
    assert np.all(np.abs(from_products - np.array(singles)) <= 1e-12 * mrt)


def test_auto_in_the_shadow_beats_dosp_and_rzf_by_far(shadow_scene):
    elements, _region, basis, A = shadow_scene
    t = 1e-4  # -40 dB
    a_us = steering_vector(elements, (50.0, 6.0))  # between the array and the LER
    p = certified_auto(basis, a_us, t)
    dosp_p = solve("dosp", basis, a_us, t)
    rzf_p = solve("rzf", basis, a_us, t)
    exact = solve("optimal", basis, a_us, t)
    assert direct_max_power(p.weights, A) <= t * (1 + 1e-9)
    assert dosp_p.user_power_db < exact.user_power_db - 20.0  # the cliff this is about
    assert p.details["chosen"] == "refined"
    assert p.user_power_db >= max(dosp_p.user_power_db, rzf_p.user_power_db)
    assert p.user_power_db >= exact.user_power_db - 1.0
    assert p.details["stopped"] in ("converged", "iteration_limit")


def test_well_separated_user_takes_the_fast_path(shadow_scene):
    elements, _region, basis, _A = shadow_scene
    t = 1e-5
    a_us = steering_vector(elements, (70.0, -60.0))  # beside the LER, far from it in angle
    dosp_p = solve("dosp", basis, a_us, t)
    assert dosp_p.user_power >= 10 ** (-0.01)  # DoSP within 0.1 dB of MRT here
    p = certified_auto(basis, a_us, t)
    assert p.details["chosen"] == "dosp"
    assert p.details["stopped"] == "near_mrt"
    assert p.k == dosp_p.k
    assert p.rank == basis.rank
    np.testing.assert_array_equal(p.weights, dosp_p.weights)
    assert p.details["gap_db_bound"] == pytest.approx(-dosp_p.user_power_db, abs=1e-9)


@pytest.mark.parametrize("budget_s", [0.0, 1e-4, 2e-3])
def test_a_tiny_budget_still_returns_a_certified_answer(shadow_scene, budget_s):
    elements, _region, basis, A = shadow_scene
    t = 1e-4
    for user in [(50.0, 6.0), (45.0, 7.0), (100.0, 6.0)]:
        a_us = steering_vector(elements, user)
        p = certified_auto(basis, a_us, t, budget_s=budget_s)
        floor = max(solve(m, basis, a_us, t).user_power for m in ("dosp", "rzf"))
        assert direct_max_power(p.weights, A) <= t * (1 + 1e-9)
        assert p.user_power >= floor * (1 - 1e-9)  # DoSP and RZF are computed whatever the budget
        if budget_s == 0.0:
            assert p.details["chosen"] in ("dosp", "rzf")
            assert p.details["stopped"] in ("near_mrt", "near_bound", "deadline")
            assert p.details["newton_steps"] == 0


def test_the_deadline_stops_the_refinement(shadow_scene, monkeypatch):
    elements, _region, basis, A = shadow_scene
    a_us = steering_vector(elements, (50.0, 6.0))
    full = auto.solve(basis, a_us, 1e-4, budget_s=GENEROUS_S)
    assert full.details["newton_steps"] >= 6
    # A clock that advances 1 ms each time it is read: the budget runs out after a few reads,
    # inside the refinement.
    ticks = iter(range(10**6))
    monkeypatch.setattr(auto, "_now", lambda: next(ticks) * 1e-3)
    short = auto.solve(basis, a_us, 1e-4, budget_s=7e-3)
    assert short.details["stopped"] == "deadline"
    assert 0 < short.details["newton_steps"] < full.details["newton_steps"]
    p = finalize(basis, a_us, short, 1e-4, "auto")
    assert direct_max_power(p.weights, A) <= 1e-4 * (1 + 1e-9)
    assert p.user_power >= solve("rzf", basis, a_us, 1e-4).user_power * (1 - 1e-9)


def test_auto_is_registered_and_batches_are_certified(shadow_scene):
    elements, _region, basis, A = shadow_scene
    assert SOLVERS["auto"] is auto.solve
    t = 1e-3
    rng = np.random.default_rng(7)
    users = np.column_stack([rng.uniform(5, 110, 12), rng.uniform(-40, 50, 12)])
    a_users = steering_matrix(elements, users, order="F")
    many = solve_many("auto", basis, a_users, t, threads=2)
    for u, p in enumerate(many):
        a_us = a_users[:, u].copy()
        assert p.method == "auto"
        assert direct_max_power(p.weights, A) <= t * (1 + 1e-9)
        assert p.user_power >= solve("dosp", basis, a_us, t).user_power * (1 - 1e-9)
        assert p.details["chosen"] in ("dosp", "rzf", "refined")


def test_weak_dosp_user_is_told_whose_limit_it_is(shadow_scene):
    elements, _region, basis, _A = shadow_scene
    t = 1e-4
    a_us = steering_vector(elements, (50.0, 6.0))
    p = solve("dosp", basis, a_us, t)
    assert p.user_power <= t
    (note,) = [w for w in p.warnings if "does not exceed the threshold" in w]
    assert "DoSP's projection" in note
    assert "`auto`" in note
    assert "not necessarily the geometry's" in note
    # The bound it quotes is an upper bound of the optimum, and above t here.
    quoted = float(note.split("may reach up to ")[1].split(" dB")[0])
    exact = solve("optimal", basis, a_us, t)
    assert exact.user_power_db <= quoted + 0.01
    assert exact.user_power_db > 10 * np.log10(t)


def test_user_inside_the_ler_is_told_nobody_can_serve_it_when_the_bound_says_so(shadow_scene):
    elements, _region, basis, _A = shadow_scene
    t = 1e-4
    a_us = steering_vector(elements, (72.0, 6.0))  # a sample point of the LER
    for method in ("dosp", "auto", "optimal"):
        p = solve(method, basis, a_us, t)
        assert p.user_power <= t * (1 + 1e-9)
        (note,) = [w for w in p.warnings if "does not exceed the threshold" in w]
        bound = power_upper_bound(basis, a_us, t)
        if bound <= t:
            assert "no precoder can exceed it here" in note
        elif method == "optimal":
            assert "exact optimum" in note
        else:
            assert "`optimal`" in note


@pytest.mark.slow
def test_paper_shadow_users_get_within_1_5_db_of_the_optimum(paper_site, paper_basis, paper_A):
    """The issue's users at t = -40 dB: DoSP -75 and -62 dB, the exact optimum -23.3 and -20.4."""
    t = 1e-4
    for user, optimum_db in [((1500.0, 250.0), -23.28), ((1200.0, 180.0), -20.35)]:
        a_us = steering_vector(paper_site.array.positions_wl, user)
        p = certified_auto(paper_basis, a_us, t)
        assert direct_max_power(p.weights, paper_A) <= t * (1 + 1e-9)
        assert p.user_power_db >= optimum_db - 1.5
        assert p.user_power_db <= optimum_db + 1e-3


def test_the_refinements_checks_bound_every_sample(paper_basis, paper_A):
    """The checks' powers (from the tiles) against w^H a_q itself; their maximum bounds it."""
    rng = np.random.default_rng(12)
    tiles = sample_tiles(paper_basis)
    for _ in range(3):
        w = rng.standard_normal(paper_basis.n_elements) + 1j * rng.standard_normal(
            paper_basis.n_elements
        )
        w /= np.linalg.norm(w)
        x_conj = np.dot(np.conj(w), paper_basis.B)
        scale = 1.0 / 3e-4
        power, top = auto._sample_powers(tiles, x_conj, scale)
        # The basis' own amplitudes (what the tiles compress), and the LER's true ones.
        in_basis = np.abs(x_conj @ np.concatenate(list(paper_basis.S_blocks), axis=1))
        in_basis = in_basis[: paper_basis.n_columns] ** 2 * scale**2
        true = np.abs(np.conj(w) @ paper_A) ** 2 * scale**2
        assert np.max(np.abs(power - in_basis)) <= 1e-3 * in_basis.max()
        assert in_basis.max() <= top <= in_basis.max() * (1 + 1e-2)
        assert np.max(true) <= (np.sqrt(top) + paper_basis.residual * scale) ** 2


def test_the_newton_hessian_is_the_barriers_formula():
    """The compiled Hessian from BLAS's triangles against the formula with full products."""
    rng = np.random.default_rng(13)
    m, heavy = 7, 40
    As = rng.standard_normal((m, heavy)) + 1j * rng.standard_normal((m, heavy))
    ps = rng.uniform(0.0, 1.0, heavy)
    ps /= ps.sum()
    xs = rng.standard_normal(heavy) + 1j * rng.standard_normal(heavy)
    temperature, h, n = 0.02, -0.3, -0.4
    gs = 2.0 * (As @ (ps * xs))
    grad_h, grad_n = (rng.standard_normal(m) + 1j * rng.standard_normal(m) for _ in range(2))
    w1 = ps * (2.0 + (2.0 / temperature) * np.abs(xs) ** 2)
    w2 = ps * (2.0 / temperature) * xs * xs
    P = (As * w1) @ As.conj().T - np.outer(gs, gs.conj()) / (2.0 * temperature)
    T = (As * w2) @ As.T - np.outer(gs, gs) / (2.0 * temperature)
    P = P / -h + np.outer(grad_h, grad_h.conj()) / (2 * h * h) + np.eye(m) * 2.0 / -n
    P += np.outer(grad_n, grad_n.conj()) / (2 * n * n)
    T = T / -h + np.outer(grad_h, grad_h) / (2 * h * h) + np.outer(grad_n, grad_n) / (2 * n * n)
    expected = np.block([[P.real + T.real, T.imag - P.imag], [P.imag + T.imag, P.real - T.real]])
    root = np.sqrt(ps * 2.0 / temperature)
    upper_p = blas.zherk(1.0, As * np.sqrt(ps * 2.0 + (root * np.abs(xs)) ** 2))
    upper_t = blas.zsyrk(1.0, As * (root * xs))
    found = auto._barrier_hessian(upper_p, upper_t, gs, grad_h, grad_n, h, n, temperature)
    scale = float(np.abs(expected).max())
    assert np.max(np.abs(found - expected)) <= 1e-12 * scale
    # The real form of a Hermitian P and symmetric T is symmetric: Cholesky can take it.
    assert np.max(np.abs(found - found.T)) <= 1e-12 * scale
