"""The exact optimum of P2 against a full-dimension Clarabel solve of P2 itself.

The independent reference is :func:`full_p2`: the paper's P2 in all 2N real
variables of ``w``, every sample constraint on the steering matrix ``A`` (no
basis), ``||w|| <= 1``, ``Re(w^H a_us) >= 0`` and ``Im(w^H a_us) = 0``.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.solvers import optimal, solve
from nearfield.solvers.base import finalize
from nearfield.steering import steering_matrix, steering_vector
from tests.conftest import PAPER_USER_WL, random_array
from tests.tolerance import assert_close

POWER_RTOL = 1e-6
WEIGHTS_ATOL = 1e-4


def full_p2(A: np.ndarray, a_us: np.ndarray, t: float) -> np.ndarray:
    """Return the optimal ``w`` of P2 from Clarabel in the 2N real variables ``(Re w, Im w)``."""
    import clarabel

    n, q = A.shape

    def re_im_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # w^H a = (wr - i wi)^T (ar + i ai): Re = wr.ar + wi.ai, Im = wr.ai - wi.ar
        return np.concatenate([a.real, a.imag], axis=0), np.concatenate([a.imag, -a.real], axis=0)

    re_a, im_a = re_im_rows(A)
    re_u, im_u = re_im_rows(a_us[:, None])
    blocks = [im_u.T, -re_u.T]  # zero cone: Im = 0; nonnegative cone: Re >= 0
    b = [0.0, 0.0]
    ler = np.zeros((3 * q, 2 * n))
    ler[1::3] = -re_a.T
    ler[2::3] = -im_a.T
    blocks.append(ler)
    b += [np.sqrt(t), 0.0, 0.0] * q
    blocks.append(np.vstack([np.zeros((1, 2 * n)), -np.eye(2 * n)]))
    b += [1.0] + [0.0] * (2 * n)
    cones = [
        clarabel.ZeroConeT(1),
        clarabel.NonnegativeConeT(1),
        *[clarabel.SecondOrderConeT(3)] * q,
        clarabel.SecondOrderConeT(2 * n + 1),
    ]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(
        scipy.sparse.csc_matrix((2 * n, 2 * n)),
        -re_u[:, 0],
        scipy.sparse.csc_matrix(np.vstack(blocks)),
        np.array(b),
        cones,
        settings,
    )
    result = solver.solve()
    # At 1e-10 Clarabel often ends "AlmostSolved" (reduced tolerances) on these
    # rank-deficient problems; the comparisons below check the accuracy itself.
    assert str(result.status) in {"Solved", "AlmostSolved"}, result.status
    x = np.asarray(result.x)
    return x[:n] + 1j * x[n:]


def real_positive(w: np.ndarray, a_us: np.ndarray) -> np.ndarray:
    """Return ``w`` rotated so that ``w^H a_us`` is real and non-negative (P2's phase)."""
    inner = np.vdot(w, a_us)
    return w * (inner / abs(inner)) if abs(inner) > 0 else w


def small_case(seed: int):
    """Return ``(elements, points, user, t)``: N in 16..40, Q in 49..289, random geometry."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(16, 41))
    elements = random_array(rng, n)
    nx, ny = (int(k) for k in rng.integers(7, 18, size=2))
    step = rng.uniform(0.5, 1.5)
    x0, y0 = rng.uniform(8, 40), rng.uniform(-20, 10)
    region = Rectangle(x0, x0 + (nx - 1) * step, y0, y0 + (ny - 1) * step)
    grown = Rectangle(x0 - 3, x0 + nx * step + 3, y0 - 3, y0 + ny * step + 3)
    user = np.array([rng.uniform(5, 80), rng.uniform(-50, 50)])
    while grown.contains(user[None])[0]:
        user = np.array([rng.uniform(5, 80), rng.uniform(-50, 50)])
    t = 10 ** (rng.uniform(-50, -20) / 10)
    return elements, region.sample(step), user, t


@pytest.fixture(scope="module", params=range(8), ids=lambda s: f"seed{s}")
def case(request):
    elements, points, user, t = small_case(request.param)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    a_us = steering_vector(elements, user)
    return basis, A, a_us, t


def test_reduced_optimum_equals_the_full_dimension_p2(case):
    basis, A, a_us, t = case
    reference = full_p2(A, a_us, t)
    ours = solve("optimal", basis, a_us, t)
    assert ours.details["status"] == "solved"
    assert ours.user_power == pytest.approx(abs(np.vdot(reference, a_us)) ** 2, rel=POWER_RTOL)
    np.testing.assert_allclose(real_positive(ours.weights, a_us), reference, atol=WEIGHTS_ATOL)


def test_fast_solver_equals_the_reduced_clarabel_solve(case):
    basis, _, a_us, t = case
    clarabel_w = optimal.solve_clarabel(basis, a_us, t, tol=1e-11).weights
    ours = solve("optimal", basis, a_us, t).weights
    assert abs(np.vdot(ours, a_us)) ** 2 == pytest.approx(
        abs(np.vdot(clarabel_w, a_us)) ** 2, rel=POWER_RTOL
    )
    np.testing.assert_allclose(
        real_positive(ours, a_us), real_positive(clarabel_w, a_us), atol=WEIGHTS_ATOL
    )


def test_every_returned_w_meets_t_on_every_sample_and_has_norm_at_most_one(case):
    basis, A, a_us, t = case
    p = solve("optimal", basis, a_us, t)
    assert np.linalg.norm(p.weights) <= 1 + 1e-12
    direct = np.abs(p.weights.conj() @ A) ** 2
    assert direct.max() <= t * (1 + 1e-9)
    assert direct.max() <= p.max_ler_power * (1 + 1e-9)
    # The solver's own answer, before the certificate, already meets t in the basis.
    raw = optimal.solve(basis, a_us, t).weights
    assert np.max(np.abs(raw.conj() @ basis.B @ basis.S) ** 2) <= t * (1 + 1e-12)


def test_the_optimum_is_at_least_as_good_as_dosp(case):
    basis, _, a_us, t = case
    best = solve("optimal", basis, a_us, t)
    for method in ("dosp", "dosp-exhaustive"):
        assert best.user_power >= solve(method, basis, a_us, t).user_power * (1 - 1e-9)


def test_reported_gap_bounds_the_distance_to_the_optimum(case):
    basis, A, a_us, t = case
    coarse = solve("optimal", basis, a_us, t)  # default tolerance
    reference = abs(np.vdot(full_p2(A, a_us, t), a_us))
    amplitude = np.sqrt(coarse.user_power)
    # The solver's sample limit is sqrt(t) - rho (rho: the basis' tail residual, so
    # that the certificate needs no scaling); P2's optimum scaled by that ratio is
    # feasible for it, so the gap bounds the distance to that.
    limit_ratio = 1 - basis.residual / np.sqrt(t) - 1e-12
    assert amplitude >= reference * limit_ratio * (1 - coarse.details["gap"]) * (1 - 1e-12)
    assert amplitude <= reference * (1 + 1e-9)
    assert coarse.details["iterations"] < optimal.MAX_ITERATIONS


def test_loose_threshold_gives_mrt(small_box):
    basis, a_us = small_box
    p = solve("optimal", basis, a_us, 1.0)
    assert p.user_power == pytest.approx(1.0, abs=1e-8)
    np.testing.assert_allclose(real_positive(p.weights, a_us), a_us, atol=1e-4)


def test_user_inside_the_ler_gets_at_most_t_and_a_warning():
    elements = ArrayGeometry.ula(32, 0.5, "y").positions_wl
    points = Rectangle(30, 40, -5, 5).sample(1.0)
    basis = build_basis(elements, points)
    a_us = steering_vector(elements, (35.0, 0.0))  # a sample point
    p = solve("optimal", basis, a_us, 1e-4)
    assert p.user_power <= 1e-4 * (1 + 1e-9)
    assert p.user_power == pytest.approx(1e-4, rel=1e-6)
    assert any("does not exceed the threshold" in w for w in p.warnings)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"t_linear": 0.0}, "t_linear must be finite and > 0, got 0.0"),
        ({"t_linear": float("nan")}, "nan"),
        ({"gap_tol": 2.0}, "gap_tol must be in"),
        ({"max_iterations": 0}, "max_iterations must be at least 1, got 0"),
    ],
)
def test_invalid_arguments_are_refused_with_the_value(kwargs, message):
    elements = ArrayGeometry.ula(16, 0.5, "y").positions_wl
    basis = build_basis(elements, Rectangle(40, 44, 30, 34).sample(1.0))
    args = {"t_linear": 1e-4, **kwargs}
    t = args.pop("t_linear")
    with pytest.raises(ValueError, match=message):
        optimal.solve(basis, steering_vector(elements, (40.0, -30.0)), t, **args)


def test_wrong_steering_vector_shape_is_refused():
    elements = ArrayGeometry.ula(16, 0.5, "y").positions_wl
    basis = build_basis(elements, Rectangle(40, 44, 30, 34).sample(1.0))
    with pytest.raises(ValueError, match=r"\(15,\)"):
        optimal.solve(basis, np.ones(15, dtype=complex) / 4, 1e-4)


# ------------------------------------------------------------------------------------
# The cone algebra the interior-point method rests on.


def interior(rng, k, d):
    v = rng.standard_normal((k, d))
    v[:, 0] = np.linalg.norm(v[:, 1:], axis=1) + rng.uniform(0.01, 1.0, k)
    return v


@pytest.mark.parametrize("dim", [3, 7])
def test_nesterov_todd_scaling_maps_y_and_s_to_the_same_point(dim):
    rng = np.random.default_rng(dim)
    s, y = interior(rng, 20, dim), interior(rng, 20, dim)
    W = optimal._NtScaling.of(s, y)
    np.testing.assert_allclose(W.apply(y), W.apply_inverse(s), atol=1e-12)
    np.testing.assert_allclose(W.lam, W.apply(y), atol=1e-12)
    np.testing.assert_allclose(W.apply(W.apply_inverse(s)), s, atol=1e-12)
    # The closed-form tail block of W^-2 used by the Schur complement.
    d, e = W.tail_block()
    for k in range(20):
        eye = np.eye(dim)
        W2 = np.stack(
            [W.apply_inverse(W.apply_inverse(np.tile(eye[j], (20, 1))))[k] for j in range(dim)]
        )
        expected = d[k] * np.eye(dim - 1) + e[k] * np.outer(W.w[k, 1:], W.w[k, 1:])
        assert_close(W2.T[1:, 1:], expected, rel=1e-12)


def test_max_step_is_the_distance_to_the_cone_boundary():
    rng = np.random.default_rng(1)
    lam, delta = interior(rng, 30, 3), rng.standard_normal((30, 3))

    def inside(v):
        return v[0] >= np.linalg.norm(v[1:])

    for k in range(30):
        step = optimal._max_step(lam[k : k + 1], delta[k : k + 1])
        if np.isinf(step):
            assert inside(lam[k] + 1e6 * delta[k])
        else:
            assert inside(lam[k] + step * (1 - 1e-9) * delta[k])
            assert not inside(lam[k] + step * (1 + 1e-6) * delta[k])


def test_jordan_solve_inverts_the_jordan_product():
    rng = np.random.default_rng(2)
    lam, d = interior(rng, 10, 4), rng.standard_normal((10, 4))
    np.testing.assert_allclose(optimal._jordan(lam, optimal._jordan_solve(lam, d)), d, atol=1e-12)


def random_constraints(seed, r=5, q=40):
    rng = np.random.default_rng(seed)
    S = rng.standard_normal((r, q)) + 1j * rng.standard_normal((r, q))
    G = optimal._Constraints(np.ascontiguousarray(S), 0.5)
    n = 2 * r + 1
    W = (
        optimal._NtScaling.of(interior(rng, q, 3), interior(rng, q, 3)),
        optimal._NtScaling.of(interior(rng, 1, n + 1), interior(rng, 1, n + 1)),
    )
    return rng, G, W, n


def test_adjoint_is_the_transpose_of_the_constraint_map():
    rng, G, _, n = random_constraints(4)
    z = rng.standard_normal(n)
    v = (rng.standard_normal((40, 3)), rng.standard_normal((1, n + 1)))
    Gz = G.forward(z)
    assert np.sum(Gz[0][:, 1:] * v[0][:, 1:]) + np.sum(Gz[1][:, 1:] * v[1][:, 1:]) == (
        pytest.approx(z @ G.adjoint(v), rel=1e-12)
    )
    # The LER part is x^H S / limit, as Re and Im.
    x = z[:5] + 1j * z[5:10]
    assert_close(Gz[0][:, 1] + 1j * Gz[0][:, 2], x.conj() @ G.S / 0.5, rel=1e-12)


def test_schur_complement_equals_the_explicit_product():
    _, G, W, n = random_constraints(3)

    def explicit_column(j):
        ler, norm = G.forward(np.eye(n)[j])
        return G.adjoint(
            (
                W[0].apply_inverse(W[0].apply_inverse(ler)),
                W[1].apply_inverse(W[1].apply_inverse(norm)),
            )
        )

    explicit = np.column_stack([explicit_column(j) for j in range(n)])
    assert_close(G.schur(W), explicit, rel=1e-12)
    # Single precision is only a preconditioner: close, not exact; CG recovers the rest.
    single = G.schur(W, np.inf, 0.0)
    np.testing.assert_allclose(single, explicit, rtol=1e-4, atol=1e-3)
    rhs = np.arange(1.0, n + 1)
    x, Gx, _, converged = optimal._pcg(G, W, scipy.linalg.cho_factor(single), rhs)
    assert converged
    assert_close(explicit @ x, rhs, rel=1e-10)
    assert_close(Gx[0], G.forward(x)[0], rel=1e-10)


# ------------------------------------------------------------------------------------
# The paper's scenario.


@pytest.mark.slow
def test_paper_scenario_reaches_the_full_grid_optimum(paper_site, paper_basis, paper_A):
    t = paper_site.threshold_linear
    a_us = steering_vector(paper_site.array.positions_wl, PAPER_USER_WL)
    raw = optimal.solve(paper_basis, a_us, t)
    assert raw.details["status"] == "solved"
    # Before the certificate: power on the samples from A itself, not the basis.
    assert (np.abs(raw.weights.conj() @ paper_A) ** 2).max() <= t * (1 + 1e-3)
    assert abs(np.vdot(raw.weights, a_us)) ** 2 >= 0.9928  # full grid: 99.30 %, paper 99.2 %
    p = finalize(paper_basis, a_us, raw, t, "optimal")  # what solve("optimal", ...) does
    assert p.scale == pytest.approx(1.0, abs=1e-15)  # the limit leaves room for the tail
    assert p.user_power >= 0.9928
    assert p.max_ler_power <= t
    assert (np.abs(p.weights.conj() @ paper_A) ** 2).max() <= t
