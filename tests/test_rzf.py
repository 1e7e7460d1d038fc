"""RZF against first principles: the full-dimension formula, the steering matrix itself."""

from __future__ import annotations

import numpy as np
import pytest

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.solvers import rzf, solve
from nearfield.solvers.base import certified_max_power, coordinate_slack
from nearfield.steering import steering_matrix, steering_vector
from tests.conftest import PAPER_T, PAPER_USER_WL


def rzf_direct(A, a_us, mu):
    """Return ``(A A^H + mu I)^-1 a_us`` normalised, in the full dimension N (no basis)."""
    n = A.shape[0]
    v = np.linalg.solve(A @ A.conj().T + mu * np.eye(n), a_us)
    return v / np.linalg.norm(v)


def max_ler_power(w, A):
    """Return ``max_q |w^H a_q|^2`` evaluated on the steering matrix."""
    return float(np.max(np.abs(w.conj() @ A) ** 2))


@pytest.fixture(scope="module")
def scene():
    elements = ArrayGeometry.ula(48, 0.5, "y").positions_wl
    points = Rectangle(30, 45, -5, 10).sample(1.0)
    return elements, build_basis(elements, points), steering_matrix(elements, points)


USERS = [(60.0, -30.0), (20.0, 5.0), (50.0, 40.0), (90.0, 0.0), (35.0, -20.0)]
THRESHOLDS_DB = [-70.0, -50.0, -30.0]


@pytest.mark.parametrize("user", USERS)
@pytest.mark.parametrize("threshold_db", THRESHOLDS_DB)
def test_rzf_is_the_full_dimension_rzf_at_the_boundary_of_feasibility(scene, user, threshold_db):
    elements, basis, A = scene
    t = 10 ** (threshold_db / 10)
    a_us = steering_vector(elements, user)
    p = solve("rzf", basis, a_us, t)
    mu = p.details["mu"]
    assert p.details["regime"] == "rzf"
    assert p.scale == pytest.approx(1.0, abs=1e-12)  # the solver met t: no scaling
    assert p.warnings == ()
    # The returned w is RZF at the reported mu, computed without the basis.
    np.testing.assert_allclose(p.weights, rzf_direct(A, a_us, mu), rtol=0, atol=1e-7)
    # It meets t on every sample, from first principles ...
    assert max_ler_power(p.weights, A) <= t * (1 + 1e-9)
    # ... and sits on the boundary: 1 % more regularisation violates t.
    assert max_ler_power(rzf_direct(A, a_us, 1.01 * mu), A) > t
    assert p.user_power == pytest.approx(abs(np.vdot(p.weights, a_us)) ** 2, rel=1e-12)


@pytest.mark.parametrize("user", USERS[:3])
def test_no_feasible_mu_on_a_grid_beats_rzf(scene, user):
    elements, basis, A = scene
    t = 1e-5
    a_us = steering_vector(elements, user)
    p = solve("rzf", basis, a_us, t)
    best = 0.0
    for mu in np.logspace(-14, 2, 161):
        w = rzf_direct(A, a_us, mu)
        if max_ler_power(w, A) <= t:
            best = max(best, abs(np.vdot(w, a_us)) ** 2)
    assert best > 0
    assert p.user_power >= best * (1 - 1e-6)


@pytest.mark.parametrize("user", USERS)
def test_user_power_is_monotone_in_mu(scene, user):
    elements, _, A = scene
    a_us = steering_vector(elements, user)
    mus = np.logspace(-12, 3, 61)
    power = [abs(np.vdot(rzf_direct(A, a_us, mu), a_us)) ** 2 for mu in mus]
    assert np.all(np.diff(power) >= -1e-9)
    assert power[-1] == pytest.approx(1.0, abs=1e-3)  # MRT at large mu


def test_user_power_closed_form_is_monotone_for_random_spectra():
    # The proof in nearfield.solvers.rzf holds for any spectrum and any c: check it on random ones.
    rng = np.random.default_rng(7)
    for _ in range(50):
        r = int(rng.integers(1, 30))
        sigma2 = np.sort(10 ** rng.uniform(-12, 3, r))[::-1]
        x = rng.uniform(0, 1, r) ** 4
        p_perp = rng.uniform(0, 1) ** 3 * rng.integers(0, 2)
        mus = np.logspace(-15, 5, 400)
        f = mus[:, None] / (sigma2 + mus[:, None])
        gain = f @ x + p_perp
        power = gain**2 / ((f * f) @ x + p_perp)
        assert np.all(np.diff(power) >= -1e-12 * power[1:])


def test_loose_threshold_gives_mrt(scene):
    elements, basis, _A = scene
    a_us = steering_vector(elements, (45.0, 60.0))
    p = solve("rzf", basis, a_us, 0.5)
    assert p.details["regime"] == "mrt"
    assert p.user_power == pytest.approx(1.0, abs=1e-6)


def test_user_inside_the_ler_gets_a_valid_w(scene):
    elements, basis, A = scene
    t = 1e-6
    p = solve("rzf", basis, steering_vector(elements, (37.0, 2.0)), t)
    assert max_ler_power(p.weights, A) <= t * (1 + 1e-9)
    assert np.linalg.norm(p.weights) <= 1 + 1e-12


def test_paper_rzf(paper_site, paper_basis, paper_A):
    a_us = steering_vector(paper_site.array.positions_wl, PAPER_USER_WL)
    p = solve("rzf", paper_basis, a_us, PAPER_T)
    # Measured independently: 98.92 % of MRT at -80.00 dB.
    assert abs(np.vdot(p.weights, a_us)) ** 2 >= 0.989
    assert max_ler_power(p.weights, paper_A) <= PAPER_T
    assert 10 * np.log10(max_ler_power(p.weights, paper_A)) == pytest.approx(-80.0, abs=1e-3)
    assert p.details["evaluations"] <= 20


def test_rzf_coordinates_bound_the_product_and_give_the_same_certificate(paper_basis, paper_A):
    """RZF's coordinates of w (and its last pass's bounds) against B^H w and the LER itself."""
    rng = np.random.default_rng(8)
    users = [PAPER_USER_WL] + [
        (float(rng.uniform(500, 3000)), float(rng.uniform(-1500, 1500))) for _ in range(8)
    ]
    with_coordinates = 0
    for user in users:
        a_us = paper_basis.steering_vector(user)
        solution = rzf.solve(paper_basis, a_us, PAPER_T)
        coordinates = solution.coordinates
        direct = float(np.max(np.abs(solution.weights.conj() @ paper_A) ** 2))
        if coordinates is None:  # in the LER's shadow, as DoSP's
            continue
        with_coordinates += 1
        product = np.dot(np.conj(solution.weights), paper_basis.B)
        assert np.linalg.norm(coordinates.x_conj - product) <= coordinates.error
        assert coordinates.bounds is not None
        assert coordinates.bounds.x_conj is coordinates.x_conj
        from_solver = certified_max_power(paper_basis, solution.weights, 0, coordinates)
        from_scratch = certified_max_power(paper_basis, solution.weights)
        assert direct <= from_solver <= PAPER_T
        # Both are an exact maximum plus the same tail term. The coordinates add e = error *
        # max ||S_q|| to the amplitude, and their own maximum is within e of the product's.
        e = coordinate_slack(paper_basis, coordinates.error)
        slack = 4.0 * e * np.sqrt(from_scratch) + 4.0 * e * e + 1e-12 * from_scratch
        assert abs(from_solver - from_scratch) <= slack
        certified = solve("rzf", paper_basis, a_us, PAPER_T).max_ler_power
        assert abs(certified - from_solver) <= slack
    assert with_coordinates >= 5


def test_candidate_peak_is_the_closed_form():
    """The compiled candidates' evaluation against the same formula in numpy."""
    rng = np.random.default_rng(9)
    r, k = 37, 11
    s_rows = rng.standard_normal((k, r)) + 1j * rng.standard_normal((k, r))
    c_conj = rng.standard_normal(r) + 1j * rng.standard_normal(r)
    sigma2 = np.sort(rng.uniform(0.1, 50.0, r))[::-1]
    p_perp = 0.3
    for decay in (1e-3, 1.0, 40.0):
        f = 1.0 / (1.0 + sigma2 * decay)
        amp = s_rows @ (c_conj * f)
        expected = np.max(np.abs(amp) ** 2) / (np.sum(f**2 * np.abs(c_conj) ** 2) + p_perp)
        found = rzf._candidate_peak(
            np.ascontiguousarray(s_rows.real), np.ascontiguousarray(s_rows.imag), c_conj,
            sigma2, decay, np.abs(c_conj) ** 2, p_perp,
        )  # fmt: skip
        assert found == pytest.approx(expected, rel=1e-12)
