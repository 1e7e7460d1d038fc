"""DoSP against a brute force that evaluates every k from the definition."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.points import divide_in_place
from nearfield.solvers import SOLVERS, solve
from nearfield.solvers import dosp as dosp_module
from nearfield.solvers.base import certified_max_power, finalize, finalize_batch
from nearfield.solvers.results import Coordinates
from nearfield.steering import steering_matrix, steering_vector
from tests.conftest import PAPER_T, random_array

TIE_MARGIN = 1e-6


def brute_force(B, A, a_us, t):
    """Return (k_decreasing, k_exhaustive, weights by k, max power by k) from the definition.

    For every k, w_k = normalise(a_us - B_k B_k^H a_us) and its power is evaluated
    on every sample with the steering matrix A itself (no basis shortcut).
    """
    r = B.shape[1]
    weights, max_power = {}, {}
    for k in range(r + 1):
        Bk = B[:, :k]
        a_proj = a_us - Bk @ (Bk.conj().T @ a_us)
        w = a_proj / np.linalg.norm(a_proj)
        weights[k] = w
        max_power[k] = float(np.max(np.abs(w.conj() @ A) ** 2))
    feasible = {k: max_power[k] <= t for k in max_power}
    k_dec = r
    while k_dec > 0 and feasible[k_dec - 1]:
        k_dec -= 1
    k_exh = min(k for k in feasible if feasible[k])
    return k_dec, k_exh, weights, max_power


def random_case(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(12, 64))
    elements = random_array(rng, n)
    side = rng.uniform(5, 25)
    x0 = rng.uniform(10, 60)
    y0 = rng.uniform(-30, 10)
    points = Rectangle(x0, x0 + side, y0, y0 + side).sample(rng.uniform(0.6, 2.0))
    user = np.array([rng.uniform(5, 100), rng.uniform(-60, 60)])
    while Rectangle(x0 - 2, x0 + side + 2, y0 - 2, y0 + side + 2).contains(user[None])[0]:
        user = np.array([rng.uniform(5, 100), rng.uniform(-60, 60)])
    t = 10 ** (rng.uniform(-60, -15) / 10)
    return elements, points, user, t


@pytest.mark.parametrize("seed", range(12))
def test_dosp_equals_brute_force_on_random_geometries(seed):
    elements, points, user, t = random_case(seed)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    a_us = steering_vector(elements, user)
    k_dec, k_exh, weights, max_power = brute_force(basis.B, A, a_us, t)
    if any(abs(p - t) <= TIE_MARGIN * t for p in max_power.values()):
        pytest.skip("a k sits within 1e-6 of the threshold: not decidable in floating point")
    dosp = solve("dosp", basis, a_us, t)
    exhaustive = solve("dosp-exhaustive", basis, a_us, t)
    assert dosp.k == k_dec
    assert exhaustive.k == k_exh
    np.testing.assert_allclose(dosp.weights, weights[k_dec], rtol=0, atol=1e-12)
    np.testing.assert_allclose(exhaustive.weights, weights[k_exh], rtol=0, atol=1e-12)
    assert dosp.max_ler_power == pytest.approx(max_power[k_dec], rel=1e-6, abs=1e-15)
    # Equal k (the usual case): the same power, to the rounding of two ways of forming w.
    assert exhaustive.user_power >= dosp.user_power * (1 - 1e-12)


def test_every_k_below_k_opt_was_infeasible_or_skipped_by_the_definition():
    # The decreasing search stops at the FIRST violation even if a smaller k is
    # feasible again; the exhaustive variant finds that smaller k.
    for seed in range(40):
        elements, points, user, t = random_case(seed)
        basis = build_basis(elements, points)
        a_us = steering_vector(elements, user)
        A = steering_matrix(elements, points)
        k_dec, k_exh, _, max_power = brute_force(basis.B, A, a_us, t)
        if k_exh < k_dec and all(abs(p - t) > TIE_MARGIN * t for p in max_power.values()):
            assert solve("dosp", basis, a_us, t).k == k_dec
            assert solve("dosp-exhaustive", basis, a_us, t).k == k_exh
            return
    pytest.skip("no non-monotone case among the seeds")


@pytest.fixture(scope="module")
def small_scene():
    elements = ArrayGeometry.ula(40, 0.5, "y").positions_wl
    region = Rectangle(30, 45, -5, 10)
    points = region.sample(1.0)
    return (
        elements,
        region,
        points,
        build_basis(elements, points),
        steering_matrix(elements, points),
    )


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    x=st.floats(1.0, 120.0),
    y=st.floats(-80.0, 80.0),
    threshold_db=st.floats(-100.0, -3.0),
    method=st.sampled_from(sorted(SOLVERS)),
)
def test_every_precoder_is_unit_norm_and_meets_t_on_every_sample(
    small_scene, x, y, threshold_db, method
):
    elements, _, _, basis, A = small_scene
    t = 10 ** (threshold_db / 10)
    a_us = steering_vector(elements, (x, y))
    p = solve(method, basis, a_us, t)
    norm = np.linalg.norm(p.weights)
    if method.startswith("dosp"):
        assert norm == pytest.approx(1.0, abs=1e-12)
    else:
        assert norm <= 1.0 + 1e-12
    direct = np.abs(p.weights.conj() @ A) ** 2
    assert direct.max() <= t * (1 + 1e-9)
    assert direct.max() <= p.max_ler_power * (1 + 1e-9)
    assert p.user_power == pytest.approx(abs(np.vdot(p.weights, a_us)) ** 2, rel=1e-12)


def test_user_inside_the_ler_gets_a_valid_w_and_a_warning(small_scene):
    elements, _, _points, basis, A = small_scene
    a_us = steering_vector(elements, (37.0, 2.0))
    p = solve("dosp", basis, a_us, 1e-6)
    assert np.abs(p.weights.conj() @ A).max() ** 2 <= 1e-6 * (1 + 1e-9)
    assert p.user_power <= 1e-6
    assert any("does not exceed the threshold" in w for w in p.warnings)


def test_loose_threshold_gives_mrt(small_box):
    basis, a_us = small_box
    p = solve("dosp", basis, a_us, 1.0)
    assert p.k == 0
    np.testing.assert_allclose(p.weights, a_us, atol=1e-14)
    assert p.user_power == pytest.approx(1.0)


def test_unknown_method_names_the_known_ones(small_scene):
    elements, _, _, basis, _ = small_scene
    with pytest.raises(KeyError, match="dosp"):
        solve("magic", basis, steering_vector(elements, (50.0, 0.0)), 1e-6)


def shadow_case(seed):
    """A random array and LER, with users inside the LER and behind it (cancelled projections)."""
    rng = np.random.default_rng(300 + seed)
    n = int(rng.integers(24, 64))
    elements = random_array(rng, n)
    side, x0, y0 = rng.uniform(6, 14), rng.uniform(20, 50), rng.uniform(-15, 5)
    region = Rectangle(x0, x0 + side, y0, y0 + side)
    centre = np.array([x0 + side / 2, y0 + side / 2])
    # Inside the LER, and along the array-to-LER direction behind it (its "shadow").
    samples = region.sample(1.0)[:, :2]
    inside = samples[:: max(1, samples.shape[0] // 6)]
    behind = centre[None, :] * rng.uniform(1.3, 2.5, 12)[:, None] + rng.normal(0, 1.0, (12, 2))
    return elements, region.sample(rng.uniform(0.6, 1.2)), np.vstack([inside, behind])


@pytest.mark.parametrize("seed", range(6))
def test_dosp_equals_brute_force_for_users_inside_and_behind_the_ler(seed):
    elements, points, users = shadow_case(seed)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    for t in (1e-3, 1e-6):
        for user in users:
            a_us = steering_vector(elements, user)
            k_dec, _, weights, max_power = brute_force(basis.B, A, a_us, t)
            if any(abs(p - t) <= TIE_MARGIN * t for p in max_power.values()):
                continue
            p = solve("dosp", basis, a_us, t)
            assert p.k == k_dec
            # ||a_proj|| can be 1e-6 here: w is accurate to u ||a|| / ||a_proj||.
            np.testing.assert_allclose(p.weights, weights[k_dec], rtol=0, atol=1e-7)


def test_a_shadowed_users_k_is_the_exact_powers_own_whether_or_not_a_perp_is_computed():
    # At -120 dB, for users inside the LER (p_perp down to 1e-30), the rounding of p_perp
    # decides some searches: those compute a - B c. (A brute force over A itself cannot
    # referee here: its w_k are rounding noise and the basis' 1e-10 tail weighs more.)
    t, certain, undecided = 1e-12, 0, 0
    for seed in range(6):
        elements, points, users = shadow_case(seed)
        basis = build_basis(elements, points)
        for user in users:
            a_us = steering_vector(elements, user)
            c_conj, tail, norm2, p_perp = dosp_module._coefficients(basis, a_us)
            if p_perp >= dosp_module._CANCELLATION_FLOOR * norm2:
                continue
            a_perp = a_us - basis.B @ (basis.B.conj().T @ a_us)
            exact = dosp_module._powers_by_k(tail, float(np.vdot(a_perp, a_perp).real))
            k_exact = dosp_module.decreasing_search(basis, c_conj, exact, t)
            assert solve("dosp", basis, a_us, t).k == k_exact
            uncertainty = dosp_module.projection_uncertainty(basis, norm2)
            decided = dosp_module._search(basis, c_conj, tail, p_perp, t, uncertainty)[1]
            certain += decided
            undecided += not decided
    assert certain > 0  # both paths were taken
    assert undecided > 0


def test_projection_uncertainty_bounds_the_rounding_of_p_perp():
    elements, points, users = shadow_case(0)
    basis = build_basis(elements, points)
    rng = np.random.default_rng(1)
    users = np.vstack([users, np.column_stack([rng.uniform(5, 90, 50), rng.uniform(-50, 50, 50)])])
    for user in users:
        a_us = steering_vector(elements, user) * rng.uniform(0.1, 3.0)  # any norm
        _, _, norm2, p_perp = dosp_module._coefficients(basis, a_us)
        a_perp = a_us - basis.B @ (basis.B.conj().T @ a_us)
        exact = float(np.vdot(a_perp, a_perp).real)
        bound = dosp_module.projection_uncertainty(basis, norm2)
        assert abs(p_perp - exact) <= bound
        assert bound < 1e-11 * norm2 * basis.n_elements  # a bound of rounding, not a blanket


@pytest.mark.parametrize("seed", range(4))
def test_search_with_uncertain_powers_decides_against_the_pessimistic_limits(seed):
    rng = np.random.default_rng(seed)
    elements, points, users = shadow_case(seed)
    basis = build_basis(elements, points)
    for user in users[::3]:
        a_us = steering_vector(elements, user)
        c_conj, tail, _, p_perp = dosp_module._coefficients(basis, a_us)
        p_perp = max(p_perp, 0.0)
        powers = dosp_module._powers_by_k(tail, p_perp)
        amplitude = dosp_module.max_amplitude_by_k(basis, c_conj)  # exhaustive, every k
        t = 10 ** rng.uniform(-8, -2)
        uncertainty = float(rng.uniform(0.0, 2.0) * powers[basis.rank // 2])
        k, certain, _peak = dosp_module._search(basis, c_conj, tail, p_perp, t, uncertainty)
        # Only p_perp (powers[-1]) is uncertain, and it is a norm: never below 0.
        low = np.sqrt(t * (powers - min(uncertainty, powers[-1])))
        high = np.sqrt(t * (powers + uncertainty))
        expected = basis.rank
        while expected > 0 and amplitude[expected - 1] <= low[expected - 1]:
            expected -= 1
        assert k == expected
        assert certain == (k == 0 or bool(amplitude[k - 1] > high[k - 1]))


def test_the_certificate_from_dosp_coordinates_bounds_the_true_power(paper_basis, paper_A):
    """DoSP's coordinates are B^H w to their stated error, and the bound from them holds."""
    rng = np.random.default_rng(21)
    checked = 0
    for x, y in zip(rng.uniform(500, 4000, 30), rng.uniform(-3000, 3000, 30), strict=True):
        a_us = paper_basis.steering_vector((x, y))
        solution = dosp_module.solve(paper_basis, a_us, PAPER_T)
        coordinates = solution.coordinates
        if coordinates is None:  # in the LER's shadow: the product is computed instead
            continue
        checked += 1
        w = solution.weights
        product = np.conj(w) @ paper_basis.B
        distance = float(np.linalg.norm(coordinates.x_conj - product))
        _, _, norm2, p_perp = dosp_module._coefficients(paper_basis, a_us)
        shadowed = p_perp < dosp_module._CANCELLATION_FLOOR * norm2
        # Off the shadow the error is rounding's; in it, at most 1e-3 of the limit's amplitude.
        assert distance <= coordinates.error <= (1e-3 * math.sqrt(PAPER_T) if shadowed else 1e-9)
        assert np.all(coordinates.x_conj[: solution.k] == 0)
        from_coordinates = certified_max_power(paper_basis, w, solution.k, coordinates)
        from_product = certified_max_power(paper_basis, w, solution.k)
        true = float(np.max(np.abs(np.conj(w) @ paper_A) ** 2))
        assert true <= from_coordinates
        # The same bound to its slack (units of ||w|| max ||a_q|| = 1).
        gap = abs(math.sqrt(from_coordinates) - math.sqrt(from_product))
        assert gap <= 2.0 * coordinates.error + 1e-12
    assert checked >= 20


def test_a_shadowed_users_coordinates_bound_the_product_and_the_true_power():
    """In the shadow, coordinates are given only while their error costs little, and hold."""
    given = withheld = 0
    for seed in range(6):
        elements, points, users = shadow_case(seed)
        basis = build_basis(elements, points)
        A = steering_matrix(elements, points)
        largest = float(np.sqrt(np.max(np.sum(np.abs(basis.S_blocks) ** 2, axis=1))))
        for t in (1e-3, 1e-6, 1e-9):
            for user in users:
                a_us = steering_vector(elements, user)
                _, _, norm2, p_perp = dosp_module._coefficients(basis, a_us)
                if p_perp >= dosp_module._CANCELLATION_FLOOR * norm2:
                    continue
                solution = dosp_module.solve(basis, a_us, t)
                true = float(np.max(np.abs(np.conj(solution.weights) @ A) ** 2))
                assert true <= solve("dosp", basis, a_us, t).max_ler_power
                coordinates = solution.coordinates
                if coordinates is None:
                    withheld += 1
                    continue
                given += 1
                product = np.conj(solution.weights) @ basis.B
                assert np.linalg.norm(coordinates.x_conj - product) <= coordinates.error
                assert coordinates.error * largest <= 1e-3 * np.sqrt(t)
    assert given > 0
    assert withheld > 0


def test_a_loose_coordinate_error_never_scales_an_answer(paper_basis):
    """Where the coordinates' bound is over t but the product's is not, nothing is scaled."""
    a_us = paper_basis.steering_vector((2200.0, -200.0))
    solution = dosp_module.solve(paper_basis, a_us, PAPER_T)
    exact = certified_max_power(paper_basis, solution.weights, solution.k)
    t = exact * (1.0 + 1e-6)  # the weights meet this threshold, with no room to spare
    # Still a true bound of the distance to B^H w, only far looser than the real one.
    loose = Coordinates(solution.coordinates.x_conj, 1e-3 * math.sqrt(t))
    single = finalize(paper_basis, a_us, dataclasses.replace(solution, coordinates=loose), t,
                      "dosp")  # fmt: skip
    batch = dosp_module.solve_rows(paper_basis, a_us[None, :], PAPER_T)
    loose_batch = dataclasses.replace(batch, coordinate_errors=np.array([loose.error]))
    (many,) = finalize_batch(paper_basis, a_us[None, :], loose_batch, t, "dosp")
    # Against the same answers certified with their true coordinates: not scaled either.
    reference = finalize(paper_basis, a_us, solution, t, "dosp")
    (reference_many,) = finalize_batch(paper_basis, a_us[None, :], batch, t, "dosp")
    for precoder, expected in ((single, reference), (many, reference_many)):
        assert precoder.max_ler_power == pytest.approx(exact, rel=1e-12)
        np.testing.assert_array_equal(precoder.weights, expected.weights)
        assert np.linalg.norm(precoder.weights) == pytest.approx(1.0, abs=1e-12)
        assert precoder.warnings == ()


def test_the_weights_are_divided_by_their_norm_as_numpy_divides_them():
    """``divide_in_place``: numpy's complex ``/=`` by real divisors, bit for bit, rows or one."""
    rng = np.random.default_rng(12)
    rows = rng.standard_normal((40, 300)) + 1j * rng.standard_normal((40, 300))
    rows *= 10.0 ** rng.uniform(-150, 150, (40, 1))  # every scale the weights can take
    divisors = np.sqrt(np.sum(np.abs(rows) ** 2, axis=1))[:, None] * rng.uniform(0.5, 2, (40, 1))
    expected = rows / divisors
    got = rows.copy()
    divide_in_place(got, divisors)
    assert np.array_equal(got.view(np.uint64), expected.view(np.uint64))
    one = rows[7].copy()
    divide_in_place(one, float(divisors[7, 0]))
    assert np.array_equal(one.view(np.uint64), expected[7].view(np.uint64))
