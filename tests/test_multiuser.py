"""Multi-user precoders against first principles, a brute force over k and exact solvers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.solvers import MULTIUSER_SOLVERS, MultiuserOptions, solve_multiuser
from nearfield.solvers.multiuser_base import MultiSolution, finalize_multiuser
from nearfield.solvers.multiuser_exact import solve_zf_optimum
from nearfield.steering import steering_matrix
from tests.conftest import PAPER_T


def s_rtol(basis, t: float) -> float:
    """Return the relative agreement asked of a solver's s with the exact split's at t.

    The solvers aim a hair below t, by the basis' tail residual rho (the
    certificate adds it to every amplitude): s is lower by about 2 rho / sqrt(t).
    """
    return 3.0 * basis.residual / np.sqrt(t) + 1e-8


def random_case(seed: int):
    """Return (elements, LER points, users (K, 2), t) of a random scene, users outside the LER."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(32, 96))
    # A ULA, or positions jittered around one: random positions spread over a few
    # wavelengths in depth see every LER in full rank (no complement left to serve in).
    elements = ArrayGeometry.ula(n, 0.5, "y").positions_wl
    if rng.random() < 0.5:
        elements = elements + rng.uniform(-0.1, 0.1, elements.shape)
    side = rng.uniform(4, 12)
    x0, y0 = rng.uniform(25, 70), rng.uniform(-30, 10)
    points = Rectangle(x0, x0 + side, y0, y0 + side).sample(rng.uniform(0.7, 2.0))
    guard = Rectangle(x0 - 3, x0 + side + 3, y0 - 3, y0 + side + 3)
    users = []
    while len(users) < int(rng.integers(2, 5)):
        u = np.array([rng.uniform(5, 100), rng.uniform(-60, 60)])
        if not guard.contains(u[None])[0]:
            users.append(u)
    return elements, points, np.array(users), 10 ** (rng.uniform(-120, -20) / 10)


def summed_power(W: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Return sum_k |w_k^H a_q|^2 on every column a_q of A, from first principles."""
    return np.sum(np.abs(np.conj(W) @ A) ** 2, axis=0)


def brute_force_best_k(B, A, H, t):
    """Return (best k, best s, s by k) of zero-forcing in the complement of B_k, every k.

    For every k: H_p = (I - B_k B_k^H) H, W = H_p (H_p^H H_p)^-1, and the equal
    power split s(k) = min(1 / trace (H_p^H H_p)^-1, t / max_q ||W^H a_q||^2),
    the exposure evaluated on every sample with the steering matrix A itself.
    """
    s_by_k = []
    for k in range(B.shape[1] + 1):
        Bk = B[:, :k]
        Hp = H - Bk @ (Bk.conj().T @ H)
        E = np.linalg.inv(Hp.conj().T @ Hp)
        W = Hp @ E
        leak = float(np.max(np.sum(np.abs(W.conj().T @ A) ** 2, axis=0)))
        s_by_k.append(min(1.0 / float(np.real(np.trace(E))), t / leak))
    best = int(np.argmax(s_by_k))
    return best, s_by_k[best], s_by_k


@pytest.mark.parametrize("seed", range(10))
def test_dosp_zf_power_is_the_best_common_k_from_first_principles(seed):
    elements, points, users, t = random_case(seed)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    H = steering_matrix(elements, users)
    p = solve_multiuser("dosp-zf", basis, H, t)
    served = np.asarray(p.served)
    if served.sum() < 1:
        pytest.skip("no servable user in this scene")
    _, best_s, s_by_k = brute_force_best_k(basis.B, A, H[:, served], t)
    powers = p.user_power[served]
    np.testing.assert_allclose(powers, powers[0], rtol=1e-9)  # max-min: all equal
    assert powers[0] == pytest.approx(best_s, rel=s_rtol(basis, t))
    assert powers[0] == pytest.approx(s_by_k[p.k], rel=s_rtol(basis, t))


@pytest.mark.parametrize("method", sorted(MULTIUSER_SOLVERS))
@pytest.mark.parametrize("seed", range(10))
def test_every_answer_meets_the_summed_limit_and_the_power_budget(seed, method):
    elements, points, users, t = random_case(seed)
    basis = build_basis(elements, points)
    A = steering_matrix(elements, points)
    H = steering_matrix(elements, users)
    p = solve_multiuser(method, basis, H, t)
    W = p.weights
    truth = float(np.max(summed_power(W, A)))
    assert truth <= t * (1 + 1e-9)
    assert p.max_ler_power >= truth * (1 - 1e-9)  # the certificate bounds the truth
    assert p.max_ler_power <= t
    assert float(np.sum(np.abs(W) ** 2)) <= 1 + 1e-12
    received = np.abs(np.conj(W) @ H) ** 2  # [j, k]: stream j at user k
    np.testing.assert_allclose(p.user_power, np.diag(received), rtol=1e-9, atol=1e-300)
    interference = received.sum(axis=0) - np.diag(received)
    np.testing.assert_allclose(p.interference, interference, rtol=1e-6, atol=1e-15)
    served = np.asarray(p.served)
    assert np.all(W[~served] == 0)
    sir_db = 60.0 if method == "dosp-zf" else MultiuserOptions().min_sir_db - 1e-6
    own = p.user_power[served]
    assert np.all(p.interference[served] <= own * 10 ** (-sir_db / 10) + 1e-300)


#: Users of the small box scene: three well apart (the total power limits them), and two
#: of which the second sits near the LER's shadow (served only with a lower min_zf_gain;
#: then the LER limits them at the strictest threshold).
APART = [(40.0, -30.0), (50.0, -5.0), (25.0, -10.0)]
NEAR_SHADOW = [(40.0, -30.0), (35.0, 20.0)]
CLOSE_TO_SHADOW = MultiuserOptions(min_zf_gain=1e-12)


@pytest.mark.parametrize(("users", "options"), [(APART, None), (NEAR_SHADOW, CLOSE_TO_SHADOW)])
def test_small_scene_equals_the_brute_force_over_k_in_both_regimes(small_box, users, options):
    basis, _ = small_box
    A = steering_matrix(basis.elements_wl, basis.points_wl)
    H = steering_matrix(basis.elements_wl, users)
    limits = set()
    for t in (1e-3, 1e-5, 1e-7):
        p = solve_multiuser("dosp-zf", basis, H, t, options)
        assert all(p.served)
        _, best_s, _ = brute_force_best_k(basis.B, A, H, t)
        np.testing.assert_allclose(p.user_power, best_s, rtol=s_rtol(basis, t))
        limits.add(p.details["limited_by"])
    assert limits == ({"transmit_power"} if options is None else {"transmit_power", "ler"})


@pytest.mark.parametrize(("users", "options"), [(APART, None), (NEAR_SHADOW, CLOSE_TO_SHADOW)])
def test_power_split_is_the_max_min_of_the_linear_program(small_box, users, options):
    """With dosp-zf's directions fixed, the LP over the powers finds the same split."""
    basis, _ = small_box
    elements = basis.elements_wl
    A = steering_matrix(elements, basis.points_wl)
    H = steering_matrix(elements, users)
    for t in (1e-3, 1e-5, 1e-7):
        p = solve_multiuser("dosp-zf", basis, H, t, options)
        served = np.flatnonzero(p.served)
        V = p.weights[served] / np.linalg.norm(p.weights[served], axis=1)[:, None]
        gain = np.abs(np.sum(np.conj(V) * H[:, served].T, axis=1)) ** 2
        ler = np.abs(np.conj(V) @ A) ** 2  # (K, Q): unit stream k's power at sample q
        k = served.size
        # Variables (p_1..p_K, s): maximise s; s - p_k g_k <= 0; sum p <= 1; ler^T p / t <= 1
        # (the LER rows divided by t, so that the LP's absolute tolerances are relative).
        A_ub = np.zeros((k + 1 + ler.shape[1], k + 1))
        A_ub[:k, :k] = -np.diag(gain)
        A_ub[:k, k] = 1.0
        A_ub[k, :k] = 1.0
        A_ub[k + 1 :, :k] = ler.T / t
        b_ub = np.concatenate([np.zeros(k), [1.0], np.ones(ler.shape[1])])
        lp = linprog(np.r_[np.zeros(k), -1.0], A_ub=A_ub, b_ub=b_ub, bounds=(0, None))
        assert lp.status == 0
        np.testing.assert_allclose(p.user_power[served], -lp.fun, rtol=s_rtol(basis, t))


@pytest.mark.parametrize(
    ("users", "options", "fraction"), [(APART, None, 0.95), (NEAR_SHADOW, CLOSE_TO_SHADOW, 0.2)]
)
def test_exact_zero_forcing_optimum_bounds_dosp_zf(small_box, users, options, fraction):
    """Clarabel's max-min over all zero-forcing precoders is at least dosp-zf's.

    Close to it with users well apart; near the LER's shadow, as for one user,
    nulling the LER's dominant subspace costs much more than the optimum pays
    (up to 4x less power here).
    """
    basis, _ = small_box
    elements = basis.elements_wl
    A = steering_matrix(elements, basis.points_wl)
    H = steering_matrix(elements, users)
    for t in (1e-3, 1e-5, 1e-7):
        fast = solve_multiuser("dosp-zf", basis, H, t, options)
        exact_raw = solve_zf_optimum(basis, H, t, options)
        exact = finalize_multiuser(basis, H, exact_raw, t, "zf-optimum")
        assert exact.served == fast.served
        served = np.asarray(exact.served)
        assert exact.details["status"] == "Solved"
        assert exact.warnings == fast.warnings  # no scaling by the certificate
        best = float(np.min(exact.user_power[served]))
        assert float(np.min(fast.user_power[served])) <= best * (1 + 1e-6)
        assert float(np.min(fast.user_power[served])) >= fraction * best
        assert float(np.max(summed_power(exact.weights, A))) <= t
        assert np.all(exact.interference[served] <= 1e-8 * exact.user_power[served])


def test_users_in_the_ler_its_shadow_or_at_one_spot_get_zero_streams(small_box):
    basis, _ = small_box
    elements = basis.elements_wl
    good = [(40.0, -30.0), (50.0, -5.0)]
    inside = (42.0, 32.0)  # in the LER [40, 44] x [30, 34]
    twin = (40.0, -30.0 + 1e-7)  # user 0, all but
    H = steering_matrix(elements, [good[0], inside, good[1], twin])
    alone = solve_multiuser("dosp-zf", basis, steering_matrix(elements, good), PAPER_T)
    for method in sorted(MULTIUSER_SOLVERS):
        p = solve_multiuser(method, basis, H, PAPER_T)
        assert p.served == (True, False, True, False)
        assert np.all(p.weights[[1, 3]] == 0)
        assert any("user 1 is not served" in w and "shadow" in w for w in p.warnings)
        assert any("user 3 is not served" in w and "user 0" in w for w in p.warnings)
        if method == "dosp-zf":  # the others are served as if the two were not there
            np.testing.assert_allclose(p.weights[[0, 2]], alone.weights, atol=1e-12)
    nobody = solve_multiuser("dosp-zf", basis, steering_matrix(elements, [inside]), PAPER_T)
    assert nobody.served == (False,)
    assert np.all(nobody.weights == 0)
    assert nobody.max_ler_power <= PAPER_T


def test_dosp_rzf_trades_interference_for_power_when_users_are_close(paper_basis):
    elements = paper_basis.elements_wl
    H = steering_matrix(elements, [(2200.0, -200.0), (2214.0, -200.0)])  # 14 wavelengths in range
    zf = solve_multiuser("dosp-zf", paper_basis, H, PAPER_T)
    for sir_db in (30.0, 20.0, 10.0):
        rzf = solve_multiuser(
            "dosp-rzf", paper_basis, H, PAPER_T, MultiuserOptions(min_sir_db=sir_db)
        )
        assert np.all(rzf.user_power > 1.04 * zf.user_power)
        sir = 10 * np.log10(rzf.user_power / rzf.interference)
        assert np.all(sir >= sir_db - 1e-6)
        assert np.all(sir <= sir_db + 0.5)  # the floor is used, not wasted


def test_any_norm_of_the_steering_vectors(small_box):
    """MRT's power is ||a_k||^2: scaled vectors give proportionally scaled powers."""
    basis, _ = small_box
    H = steering_matrix(basis.elements_wl, [(40.0, -30.0), (50.0, -5.0)])
    unit = solve_multiuser("dosp-zf", basis, H, 1e-6)
    scaled = solve_multiuser("dosp-zf", basis, H * np.array([3.0, 0.5]), 1e-6)
    assert unit.served == scaled.served == (True, True)
    # Each user gets the same power s in both; with scaled vectors the split is
    # the max-min over the scaled problem, checked on the first principles.
    received = np.abs(np.conj(scaled.weights) @ (H * np.array([3.0, 0.5]))) ** 2
    np.testing.assert_allclose(np.diag(received), scaled.user_power, rtol=1e-9)
    np.testing.assert_allclose(scaled.user_power, scaled.user_power[0], rtol=1e-9)
    assert scaled.user_power[0] > 0.2


def test_certificate_scales_streams_above_the_threshold_and_zeroes_invalid_ones(small_box):
    basis, _ = small_box
    elements = basis.elements_wl
    A = steering_matrix(elements, basis.points_wl)
    H = steering_matrix(elements, [(40.0, -30.0), (42.0, 20.0)])
    mrt = MultiSolution(weights=H.T / np.sqrt(2.0), served=(True, True))
    p = finalize_multiuser(basis, H, mrt, 1e-6, "mrt")
    assert p.scale < 1.0
    assert any("weights scaled" in w for w in p.warnings)
    assert float(np.max(summed_power(p.weights, A))) <= 1e-6
    too_big = finalize_multiuser(basis, H, MultiSolution(weights=H.T * 5, served=(True, True)),
                                 1.0, "big")  # fmt: skip
    assert too_big.total_power == pytest.approx(1.0)
    bad = H.T.copy()
    bad[0, 0] = np.nan
    zeroed = finalize_multiuser(
        basis, H, MultiSolution(weights=bad, served=(True, True)), 1e-6, "x"
    )
    assert np.all(zeroed.weights == 0)
    assert zeroed.served == (False, False)
    assert any("invalid weights" in w for w in zeroed.warnings)


@pytest.mark.parametrize(
    ("call", "error", "text"),
    [
        (lambda b, H: solve_multiuser("magic", b, H, 1e-6), KeyError, "dosp-zf"),
        (lambda b, H: solve_multiuser("dosp-zf", b, H[:-1], 1e-6), ValueError, "shape"),
        (lambda b, H: solve_multiuser("dosp-zf", b, H * np.nan, 1e-6), ValueError, "non-finite"),
        (lambda b, H: solve_multiuser("dosp-zf", b, H, 0.0), ValueError, "t_linear"),
        (lambda b, H: solve_multiuser("dosp-zf", b, H, 2.0), ValueError, "t_linear"),
        (lambda b, H: MultiuserOptions(min_zf_gain=0.0), ValueError, "min_zf_gain"),
        (lambda b, H: MultiuserOptions(min_sir_db=float("nan")), ValueError, "min_sir_db"),
    ],
)
def test_invalid_arguments_are_refused_naming_them(small_box, call, error, text):
    basis, _ = small_box
    H = steering_matrix(basis.elements_wl, [(40.0, -30.0), (50.0, -5.0)])
    with pytest.raises(error, match=text):
        call(basis, H)


@pytest.mark.slow
def test_paper_scenario_two_and_eight_users(paper_basis):
    """Paper's LER at -80 dB: 49.6 % each for the pair (an independent implementation's figure)."""
    elements = paper_basis.elements_wl
    two = solve_multiuser("dosp-zf", paper_basis, steering_matrix(elements, PAPER_PAIR), PAPER_T)
    assert two.k == 133
    np.testing.assert_allclose(two.user_power, 0.4961, atol=5e-5)
    eight = solve_multiuser("dosp-zf", paper_basis, steering_matrix(elements, EIGHT_USERS), PAPER_T)
    assert all(eight.served)
    assert np.all(eight.user_power >= 0.10)
    assert np.all(eight.interference <= 1e-6 * eight.user_power)
    # The search's k is the best of every k, evaluated through the basis (S) for all k.
    H = steering_matrix(elements, EIGHT_USERS)
    c = paper_basis.B.conj().T @ H
    gram = H.conj().T @ H
    s_by_k = []
    for k in range(paper_basis.rank + 1):
        E = np.linalg.inv(gram - c[:k].conj().T @ c[:k])
        z = c[k:].conj().T @ paper_basis.S[k:]
        leak = float(np.max(np.sum(np.abs(E @ z) ** 2, axis=0))) if k < paper_basis.rank else 0.0
        s_by_k.append(min(1 / float(np.real(np.trace(E))), PAPER_T / leak if leak else np.inf))
    assert eight.k == int(np.argmax(s_by_k))


PAPER_PAIR = [(2200.0, -200.0), (1500.0, 800.0)]
#: Eight users spread around the paper's room, none inside the LER or its shadow.
EIGHT_USERS = [
    (2200.0, -200.0), (1500.0, 800.0), (1000.0, -400.0), (1800.0, -700.0),
    (2800.0, -500.0), (3000.0, 1000.0), (2300.0, 900.0), (800.0, 600.0),
]  # fmt: skip


def test_users_that_single_user_dosp_serves_are_not_dropped_on_a_banded_panel():
    """A 16 x 16 panel at 28 GHz over an 800 MHz band, 0.5 W, a bed held at 1 mW/m^2.

    The user at [2, 0, 1.5] m, beside the bed, has almost nothing outside the LER's whole
    dominant subspace (-78 dB), yet single-user DoSP serves it at -1 dBW/m^2 (k = 22 of
    124): it was dropped for that, and another user for a gain measured the same way.
    """
    from nearfield.solvers import dosp
    from precoder.config import parse_config, resolve_lers

    config = {
        "access_points": {"ap": {
            "unit": "m", "frequency_hz": 28e9, "band": {"bandwidth_hz": 800e6},
            "propagation": "spherical", "tx_power_w": 0.5,
            "element": {"pattern": "cosine", "exponent": 1.0, "normal": [1, 0, 0]},
            "array": {"kind": "upa", "rows": 16, "columns": 16, "spacing": 0.5,
                      "plane": "yz", "center": [0, 0, 2.5]},
        }},
        "lers": {"bed": {
            "access_point": "ap", "sampling_step": 0.1, "limit_w_per_m2": 0.001,
            "regions": [{"kind": "box", "x": [2.5, 4.5], "y": [0.6, 1.5], "z": [0.5, 1.1]}],
        }},
    }  # fmt: skip
    site = resolve_lers(parse_config(config))["bed"]
    basis = build_basis(site.radio, site.points_wl)
    users = np.array([[3.0, -2.0, 1.2], [2.0, 0.0, 1.5], [3.5, -1.0, 1.0]]) * 28e9 / 299792458
    t = site.threshold_linear / basis.power_scale
    A = basis.steering_matrix(users, threads=1, order="F")
    alone = [dosp.solve(basis, A[:, u].copy(), t) for u in range(3)]
    alone_power = [abs(np.vdot(s.weights, A[:, u])) ** 2 for u, s in enumerate(alone)]
    assert min(alone_power) > 0.1 * min(np.real(np.sum(np.conj(A) * A, axis=0)))
    for method in ("dosp-zf", "dosp-rzf"):
        p = solve_multiuser(method, basis, A, t)
        assert p.served == (True, True, True), p.warnings
        assert p.max_ler_power <= t * (1 + 1e-9)
        # Three streams share the power: each user gets at most about its third of alone.
        assert np.all(p.user_power > 0.01 * np.array(alone_power))
