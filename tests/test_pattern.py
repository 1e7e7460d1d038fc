"""The fine-grid verifier and power maps against a direct float64 evaluation of P(r)."""

from __future__ import annotations

import numpy as np
import pytest

from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Polygon, Rectangle, RegionUnion
from nearfield.pattern import max_power_on_grid, power_map, received_power
from nearfield.solvers import solve
from nearfield.steering import steering_vector
from tests.conftest import PAPER_T, PAPER_USER_WL
from tests.tolerance import assert_close


def direct_power(w, elements, points):
    """Return ``|w^H a(r)|^2`` from the definition, float64, one point at a time."""
    n = elements.shape[0]
    out = np.empty(len(points))
    for i, r in enumerate(points):
        d = np.hypot(r[0] - elements[:, 0], r[1] - elements[:, 1])
        a = np.exp(-2j * np.pi * d) / np.sqrt(n)
        out[i] = abs(np.vdot(w, a)) ** 2
    return out


def grid_of(region, step):
    shapes = region.shapes if isinstance(region, RegionUnion) else (region,)
    return np.concatenate([s.sample(step) for s in shapes])


def random_weights(n, count, seed):
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((count, n)) + 1j * rng.standard_normal((count, n))
    return w / np.linalg.norm(w, axis=1, keepdims=True)


CASES = [
    ("ula-y", ArrayGeometry.ula(24, 0.5, "y").positions_wl, Rectangle(20, 26, -4, 5), 0.25),
    ("ula-y step 0.3", ArrayGeometry.ula(24, 0.5, "y").positions_wl, Rectangle(20, 26, -4, 5), 0.3),
    (
        "ula-y step 1",
        ArrayGeometry.ula(24, 0.5, "y", (3, 7)).positions_wl,
        Rectangle(20, 30, 0, 9),
        1.0,
    ),
    (
        "ula-x",
        ArrayGeometry.ula(20, 0.5, "x", (0, -10)).positions_wl,
        Rectangle(-5, 4, 10, 16),
        0.25,
    ),
    (
        "polygon",
        ArrayGeometry.ula(24, 0.5, "y").positions_wl,
        Polygon(np.array([[20.0, 0.0], [27.0, -4.0], [25.0, 6.0]])),
        0.25,
    ),
    (
        "union",
        ArrayGeometry.ula(24, 0.5, "y").positions_wl,
        RegionUnion((Rectangle(20, 23, 0, 3), Rectangle(22.1, 25, -3, 1))),
        0.5,
    ),
]


@pytest.mark.parametrize(("name", "elements", "region", "step"), CASES, ids=[c[0] for c in CASES])
def test_both_paths_equal_the_definition(name, elements, region, step):
    w = random_weights(elements.shape[0], 3, seed=len(name))
    points = grid_of(region, step)
    expected = np.stack([direct_power(wk, elements, points) for wk in w])
    fft = max_power_on_grid(w, elements, region, step, method="fft")
    direct = max_power_on_grid(w, elements, region, step, method="direct", dtype=np.complex128)
    assert fft.method == "fft"
    assert direct.method == "direct"
    assert fft.n_points == direct.n_points == len(points)
    for result in (fft, direct):
        assert_close(result.max_power, expected.max(axis=1), rel=1e-10)
        # The reported location is where the maximum is.
        at = np.stack(
            [direct_power(wk, elements, p[None]) for wk, p in zip(w, result.argmax_wl, strict=True)]
        )
        assert_close(at[:, 0], expected.max(axis=1), rel=1e-10)


def test_fft_path_resolves_low_powers_exactly():
    # A DoSP w nulls the LER to about -60 dB: the FFT rows must be accurate far below 1.
    elements = ArrayGeometry.ula(48, 0.5, "y").positions_wl
    region = Rectangle(30, 45, -5, 10)
    basis = build_basis(elements, region.sample(1.0))
    w = solve("dosp", basis, steering_vector(elements, (60.0, -30.0)), 1e-6).weights
    fine = region.sample(0.25)
    expected = direct_power(w, elements, fine).max()
    got = max_power_on_grid(w, elements, region, 0.25, method="fft").max_power[0]
    assert 1e-8 < expected < 1e-4
    assert got == pytest.approx(expected, rel=1e-9)


def test_complex64_error_is_within_the_documented_bound():
    n = 256
    elements = ArrayGeometry.ula(n, 0.5, "y").positions_wl
    region = Rectangle(150, 170, -10, 10)
    basis = build_basis(elements, region.sample(2.0))
    w = solve("dosp", basis, steering_vector(elements, (200.0, -60.0)), 1e-8).weights
    points = region.sample(0.5)
    exact = received_power(w, elements, points, dtype=np.complex128)
    approx = received_power(w, elements, points, dtype=np.complex64)
    # |delta amplitude| <= ~3e-7 (entries) plus float32 accumulation: assert 1e-6.
    delta_amplitude = np.abs(np.sqrt(approx) - np.sqrt(exact))
    assert delta_amplitude.max() <= 1e-6
    # So at the -80 dB level (amplitude 1e-4) the power is right to 0.1 dB.
    peak = exact.max()
    assert abs(10 * np.log10(approx.max() / peak)) <= 0.1


def test_auto_falls_back_to_direct_for_an_arbitrary_array():
    rng = np.random.default_rng(2)
    elements = np.column_stack([rng.uniform(-2, 2, 16), rng.uniform(-4, 4, 16)])
    region = Rectangle(20, 24, -2, 2)
    w = random_weights(16, 1, seed=4)[0]
    result = max_power_on_grid(w, elements, region, 0.25, dtype=np.complex128)
    assert result.method == "direct"
    expected = direct_power(w, elements, region.sample(0.25)).max()
    assert result.max_power[0] == pytest.approx(expected, rel=1e-10)
    with pytest.raises(ValueError, match="FFT path"):
        max_power_on_grid(w, elements, region, 0.25, method="fft")


def test_received_power_and_power_map_shapes():
    elements = ArrayGeometry.ula(8, 0.5, "y").positions_wl
    w = random_weights(8, 2, seed=1)
    xs, ys = np.linspace(5, 9, 5), np.linspace(-2, 2, 3)
    maps = power_map(w, elements, xs, ys)
    assert maps.shape == (2, 3, 5)
    assert power_map(w[0], elements, xs, ys).shape == (3, 5)
    # Row i is y = ys[i], column j is x = xs[j].
    # Powers of ||w|| <= 1 and unit-norm steering vectors are at most 1: rounding is absolute.
    direct = direct_power(w[1], elements, [(9.0, 2.0)])[0]
    assert maps[1, 2, 4] == pytest.approx(direct, abs=1e-12)
    # MRT towards a point gives exactly 1 there.
    a = steering_vector(elements, (7.0, 1.0))
    assert received_power(a, elements, [(7.0, 1.0)])[0] == pytest.approx(1.0, rel=1e-12)
    with pytest.raises(ValueError, match="shape"):
        received_power(np.ones(3), elements, [(1.0, 1.0)])


@pytest.mark.parametrize("axis", ["x", "y"])
def test_power_map_fft_rows_equal_the_definition(axis):
    elements = ArrayGeometry.ula(16, 0.5, axis, (0.0, 0.0)).positions_wl
    w = random_weights(16, 2, seed=9)
    xs, ys = np.linspace(3.0, 12.0, 19), np.linspace(-4.0, 6.0, 21)  # steps 0.5 and 0.5
    maps = power_map(w, elements, xs, ys)
    for i in (0, 7, 20):
        for j in (0, 5, 18):
            expected = direct_power(w[0], elements, [(xs[j], ys[i])])[0]
            assert maps[0, i, j] == pytest.approx(expected, rel=1e-10, abs=1e-15)


def test_paper_dosp_stays_below_t_on_the_quarter_wavelength_grid(paper_site, paper_basis):
    # Issue 5: at lambda/4 over the 25 m^2 LER, DoSP about -87.7 dB, RZF about -80.0 dB.
    elements = paper_site.array.positions_wl
    a_us = steering_vector(elements, PAPER_USER_WL)
    weights = [solve(m, paper_basis, a_us, PAPER_T).weights for m in ("dosp", "rzf")]
    result = max_power_on_grid(np.stack(weights), elements, paper_site.region, 0.25)
    assert result.n_points == 2001 * 2001
    dosp_db, rzf_db = result.max_power_db
    assert dosp_db < -80.0
    assert dosp_db == pytest.approx(-87.7, abs=0.1)
    assert rzf_db == pytest.approx(-80.0, abs=0.05)
