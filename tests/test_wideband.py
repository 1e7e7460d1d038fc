"""The band: every precoder certified over the whole band, checked by brute force off the nodes."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from nearfield.band import Band, BandBound, chebyshev_tail, choose_band_nodes, lobatto_points
from nearfield.basis import basis_fingerprint, sample_statistics
from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.pattern import band_power
from nearfield.radio import Radio
from nearfield.solvers import solve
from precoder.config import ConfigError, parse_config, resolve_lers
from tests.tolerance import assert_close

RELATIVE_BANDWIDTH = 0.05  # a wide band for a small array, so that off-carrier leakage is large
T = 1e-6  # -60 dB
USER = (115.0, -40.0)


def brute_force_band_max(weights, elements, points, ratios):
    """Return max over points and frequencies of |w^H a(r, f)|^2, from the formula, float64."""
    n = elements.shape[0]
    worst = 0.0
    d = np.sqrt(((points[None, :, :] - elements[:, None, :]) ** 2).sum(axis=2))  # (N, Q)
    for ratio in np.atleast_1d(ratios):
        A = np.exp(-2j * np.pi * ratio * d) / math.sqrt(n)
        worst = max(worst, float(np.max(np.abs(np.conj(weights) @ A) ** 2)))
    return worst


@pytest.fixture(scope="module")
def scenario():
    elements = ArrayGeometry.ula(64, 0.5, "y").positions_wl
    points = Rectangle(100, 130, 0, 30).sample(1.0)
    spread = sample_statistics(Radio(elements), points).spread_wl
    band = Band(RELATIVE_BANDWIDTH, choose_band_nodes(RELATIVE_BANDWIDTH, spread))
    banded = build_basis(Radio(elements, band=band), points)
    narrow = build_basis(elements, points)
    # 121 frequencies: 4 between consecutive nodes and more (the nodes are 7 here)
    dense = np.linspace(1 - RELATIVE_BANDWIDTH / 2, 1 + RELATIVE_BANDWIDTH / 2, 121)
    assert dense.size >= 4 * banded.radio.band.nodes
    return elements, points, banded, narrow, dense


@pytest.mark.parametrize("method", ["dosp", "dosp-exhaustive", "rzf", "optimal"])
def test_every_method_is_certified_over_the_whole_band(scenario, method):
    elements, points, banded, _, dense = scenario
    p = solve(method, banded, banded.steering_vector(USER), T)
    truth = brute_force_band_max(p.weights, elements, points, dense)
    assert truth <= p.max_ler_power * (1 + 1e-9)  # the certificate bounds the whole band
    assert p.max_ler_power <= T * (1 + 1e-9)
    assert p.user_power > 0.5  # a usable beam, not zero weights


def test_the_narrowband_precoder_leaks_off_the_carrier(scenario):
    elements, points, banded, narrow, dense = scenario
    p = solve("dosp", narrow, narrow.steering_vector(USER), T)
    at_carrier = brute_force_band_max(p.weights, elements, points, [1.0])
    over_band = brute_force_band_max(p.weights, elements, points, dense)
    assert at_carrier <= T
    assert over_band > 5 * T  # 7 dB and more over the limit at the band's edges
    # The banded basis spans the other frequencies at the price of a few basis vectors.
    assert banded.rank >= narrow.rank
    assert banded.n_columns == banded.n_samples * banded.radio.band.nodes


def test_carrier_columns_of_a_banded_basis_are_the_narrowband_columns(scenario):
    _, points, banded, _, _ = scenario
    ratios = banded.frequency_ratios()
    centre = int(np.flatnonzero(ratios == 1.0)[0])
    q = banded.n_samples
    A = banded.steering_matrix(points)
    np.testing.assert_allclose(
        banded.B @ banded.S[:, centre * q : (centre + 1) * q], A, atol=10 * banded.residual
    )


def test_lobatto_nodes_norm_polynomials_as_ehlich_and_zeller_say():
    # max over [-1, 1] of a degree-m polynomial <= max over the F nodes / cos(m pi / (2 (F-1)))
    rng = np.random.default_rng(4)
    fine = np.linspace(-1, 1, 20001)
    for nodes, degree in ((9, 4), (17, 10), (29, 11), (29, 20)):
        x = lobatto_points(nodes)
        kappa = 1 / math.cos(degree * math.pi / (2 * (nodes - 1)))
        worst = 0.0
        for _ in range(200):
            coef = rng.standard_normal(degree + 1) + 1j * rng.standard_normal(degree + 1)
            poly = np.polynomial.chebyshev.Chebyshev(coef)
            worst = max(worst, np.abs(poly(fine)).max() / np.abs(poly(x)).max())
        # the Chebyshev polynomial T_m itself comes close to the bound
        t_m = np.polynomial.chebyshev.Chebyshev.basis(degree)
        tight = np.abs(t_m(fine)).max() / np.abs(t_m(x)).max()
        assert worst <= kappa * (1 + 1e-9)
        assert tight <= kappa * (1 + 1e-9)


def test_the_chebyshev_tail_bounds_the_truncation_of_an_exponential():
    fine = np.linspace(-1, 1, 4001)
    for a in (0.3, 2.5, 7.0):
        exact = np.exp(-1j * a * fine)
        for degree in (2, 6, 12):
            fit = np.polynomial.chebyshev.Chebyshev.interpolate(
                lambda x, a=a: np.exp(-1j * a * x).real, 60
            ) + 1j * np.polynomial.chebyshev.Chebyshev.interpolate(
                lambda x, a=a: np.exp(-1j * a * x).imag, 60
            )
            truncated = fit.truncate(degree + 1)
            error = np.abs(exact - truncated(fine)).max()
            assert error <= chebyshev_tail(a, degree) * (1 + 1e-6) + 1e-14


def test_band_bound_is_exact_at_zero_bandwidth_spread_and_grows_with_it():
    band = Band(0.01, 9)
    flat = BandBound.of(band, 0.0, 1.0)
    assert flat.amplitude(1e-4, 1.0) == pytest.approx(1e-4)  # kappa_0 = 1, no tail
    wide = BandBound.of(band, 500.0, 1.0)
    assert wide.amplitude(1e-4, 1.0) > 1e-4
    assert wide.node_limit(wide.amplitude(1e-4, 1.0)) == pytest.approx(1e-4, rel=1e-6)


def test_user_power_over_the_band_by_recurrence_equals_the_definition(scenario):
    elements, _, banded, _, _ = scenario
    w = solve("dosp", banded, banded.steering_vector(USER), T).weights
    ratios = banded.radio.band.dense_ratios(33)
    got = band_power(w, banded.radio, np.array([*USER, 0.0]), ratios)
    d = np.hypot(USER[0] - elements[:, 0], USER[1] - elements[:, 1])
    expected = [abs(np.vdot(w, np.exp(-2j * np.pi * f * d) / 8.0)) ** 2 for f in ratios]
    assert_close(got, expected, rel=1e-10)


# --- configuration --------------------------------------------------------------------

BASE = {
    "access_points": {
        "ap": {
            "unit": "wavelength",
            "frequency_hz": 30e9,
            "array": {"kind": "ula", "elements": 32, "spacing": 0.5},
        }
    },
    "lers": {
        "room": {
            "access_point": "ap",
            "regions": [{"kind": "rectangle", "x": [60, 70], "y": [0, 10]}],
            "sampling_step": 1,
            "threshold_db": -60,
        }
    },
}


def with_band(band, **ap):
    data = copy.deepcopy(BASE)
    data["access_points"]["ap"].update(ap)
    if band is not None:
        data["access_points"]["ap"]["band"] = band
    return data


@pytest.mark.parametrize(
    ("band", "ap", "expected"),
    [
        ({"bandwidth_hz": 0}, {}, "band.bandwidth_hz"),
        ({"bandwidth_hz": -1e6}, {}, "band.bandwidth_hz"),
        ({"bandwidth_hz": 40e9}, {}, "not below the carrier"),
        ({"bandwidth_hz": 1e9, "frequencies": 1}, {}, "band.frequencies"),
        ({"bandwidth_hz": 1e9, "frequencies": 100000}, {}, "band.frequencies"),
        ({"bandwidth_hz": "wide"}, {}, "band.bandwidth_hz"),
        ({"bandwidth_hz": 1e9}, {"frequency_hz": None}, "band needs frequency_hz"),
    ],
)
def test_bad_bands_are_refused_naming_the_key(band, ap, expected):
    data = with_band(band, **ap)
    if data["access_points"]["ap"].get("frequency_hz") is None:
        data["access_points"]["ap"].pop("frequency_hz")
    with pytest.raises(ConfigError, match=expected):
        parse_config(data)


def test_a_band_is_part_of_the_fingerprint_and_no_band_changes_nothing():
    plain = resolve_lers(parse_config(BASE))["room"]
    banded = resolve_lers(parse_config(with_band({"bandwidth_hz": 1e9})))["room"]
    wider = resolve_lers(parse_config(with_band({"bandwidth_hz": 2e9})))["room"]
    assert plain.fingerprint == basis_fingerprint(plain.array.positions_wl[:, :2], plain.points_wl)
    assert len({plain.fingerprint, banded.fingerprint, wider.fingerprint}) == 3
    assert banded.radio.band.nodes >= 3
    fixed = resolve_lers(parse_config(with_band({"bandwidth_hz": 1e9, "frequencies": 7})))
    assert fixed["room"].radio.band.nodes == 7


@pytest.mark.parametrize("method", ["dosp-zf", "dosp-rzf"])
def test_the_summed_power_of_several_streams_is_certified_over_the_whole_band(scenario, method):
    from nearfield.solvers import solve_multiuser

    elements, points, banded, _, dense = scenario
    users = [(115.0, -40.0, 0.0), (110.0, 80.0, 2.0)]
    a_users = banded.steering_matrix(users, order="F")
    p = solve_multiuser(method, banded, a_users, T)
    assert all(p.served)
    n = elements.shape[0]
    d = np.sqrt(((points[None, :, :] - elements[:, None, :]) ** 2).sum(axis=2))
    worst = 0.0
    for ratio in dense:
        A = np.exp(-2j * np.pi * ratio * d) / math.sqrt(n)
        summed = (np.abs(np.conj(p.weights) @ A) ** 2).sum(axis=0)  # sum over the streams
        worst = max(worst, float(summed.max()))
    assert worst <= p.max_ler_power * (1 + 1e-9)
    assert p.max_ler_power <= T * (1 + 1e-9)
    assert min(p.user_power) > 0.2
