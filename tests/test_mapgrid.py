"""Map grids (nearfield.mapgrid): FFT-friendly steps, and maps against P(r) from the definition."""

from __future__ import annotations

import numpy as np
import pytest

from nearfield.geometry import ArrayGeometry
from nearfield.mapgrid import array_line, map_power, plan_map
from tests.test_pattern import direct_power, random_weights
from tests.tolerance import assert_close


def test_array_line_of_ulas_and_sparse_lines():
    line = array_line(ArrayGeometry.ula(8, 0.5, "y", (3.0, 1.0)).positions_wl)
    assert line is not None
    assert (line.axis, line.origin_wl, line.pitch_wl, line.extent) == (1, -0.75, 0.5, 7)
    line = array_line(ArrayGeometry.ula(5, 0.75, "x").positions_wl)
    assert line is not None
    assert (line.axis, line.pitch_wl, line.extent) == (0, 0.75, 4)
    sparse = np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 2.0], [0.0, 3.5]])  # gaps of 1, 3, 3 pitches
    line = array_line(sparse)
    assert line is not None
    assert (line.pitch_wl, line.extent) == (0.5, 7)


@pytest.mark.parametrize(
    "elements",
    [
        np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 1.3]]),  # offsets not on one lattice
        np.array([[0.0, 0.0], [0.1, 0.5], [0.0, 1.0]]),  # not on a line
        np.array([[0.0, 0.0], [0.5, 0.5], [1.0, 1.0]]),  # a diagonal line
        np.array([[1.0, 2.0]]),  # one element
    ],
)
def test_array_line_refuses_what_is_not_a_lattice_line(elements):
    assert array_line(elements) is None


def _direct(plan, w, elements, rows, cols):
    points = np.column_stack([plan.x_wl[cols], plan.y_wl[rows]])
    return direct_power(w, elements, points)


CASES = [
    # name, elements, window (wavelengths), nx, ny
    ("ula-y, near field", ArrayGeometry.ula(24, 0.5, "y").positions_wl, (2, 40, -15, 15), 60, 70),
    ("ula-y, step of 7.3 pitches", ArrayGeometry.ula(32, 0.5, "y").positions_wl,
     (5, 400, -150, 150), 40, 83),
    ("ula-y, stride > 16", ArrayGeometry.ula(16, 0.5, "y").positions_wl,
     (10, 2000, -500, 500), 30, 60),
    ("ula-x, off centre", ArrayGeometry.ula(20, 0.5, "x", (3.0, -10.0)).positions_wl,
     (-20, 20, 5, 60), 50, 31),
    ("ula spacing 0.7", ArrayGeometry.ula(12, 0.7, "y", (0.0, 4.0)).positions_wl,
     (1, 50, -20, 30), 45, 52),
]  # fmt: skip


@pytest.mark.parametrize(
    ("name", "elements", "window", "nx", "ny"), CASES, ids=[c[0] for c in CASES]
)
def test_fft_maps_equal_the_definition(name, elements, window, nx, ny):
    plan = plan_map(elements, window, nx, ny)
    assert plan.path == "fft", name
    assert (plan.x_wl.size, plan.y_wl.size) == (nx, ny)
    w = random_weights(elements.shape[0], 1, seed=nx * ny)[0]
    power = map_power(w, elements, plan)
    assert power.shape == (ny, nx)
    rng = np.random.default_rng(7)
    rows, cols = rng.integers(0, ny, 40), rng.integers(0, nx, 40)
    rows[:2], cols[:2] = (0, ny - 1), (0, nx - 1)  # the corners too
    expected = _direct(plan, w, elements, rows, cols)
    np.testing.assert_allclose(power[rows, cols], expected, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize(
    ("name", "elements", "window", "nx", "ny"), CASES, ids=[c[0] for c in CASES]
)
def test_fft_grids_cover_the_window_on_the_lattice(name, elements, window, nx, ny):
    plan = plan_map(elements, window, nx, ny, max_step_growth=0.05)
    line = plan.line
    assert line is not None, name
    along, lo, hi = (plan.y_wl, *window[2:]) if line.axis == 1 else (plan.x_wl, *window[:2])
    across, alo, ahi = (plan.x_wl, *window[:2]) if line.axis == 1 else (plan.y_wl, *window[2:])
    # Across the array: the window as asked.
    np.testing.assert_allclose(across, np.linspace(alo, ahi, across.size))
    # Along it: evenly spaced, K lattice steps of pitch / m apart, centred, grown by <= 5 %.
    step = np.diff(along)
    assert_close(step, np.full(step.shape, plan.stride * plan.lattice_wl), rel=1e-12)
    m = line.pitch_wl / plan.lattice_wl
    assert abs(m - round(m)) < 1e-9
    assert 1 <= round(m) <= 16
    assert along[0] <= lo + 1e-9
    assert along[-1] >= hi - 1e-9
    assert (along[-1] - along[0]) <= 1.05 * (hi - lo) + 1e-9
    assert abs((along[0] + along[-1]) / 2 - (lo + hi) / 2) < 1e-9


def test_direct_maps_where_the_fft_does_not_apply():
    rng = np.random.default_rng(3)
    random_array = np.column_stack([rng.uniform(-2, 2, 16), rng.uniform(-6, 6, 16)])
    ula = ArrayGeometry.ula(16, 0.5, "y").positions_wl
    cases = [
        (random_array, (5, 30, -10, 10)),  # no lattice
        (ula, (20.0, 20.01, 3.0, 3.01)),  # a step far below pitch / 16
        (ula, (10, 1e5, -5e4, 5e4)),  # rows longer than the FFT limit
    ]
    for elements, window in cases:
        plan = plan_map(elements, window, 23, 19)
        assert plan.path == "direct"
        assert plan.direct_cost == 16 * 23 * 19
        np.testing.assert_allclose(plan.x_wl, np.linspace(*window[:2], 23))
        np.testing.assert_allclose(plan.y_wl, np.linspace(*window[2:], 19))
        w = random_weights(16, 1, seed=5)[0]
        power = map_power(w, elements, plan)
        rows, cols = np.arange(19), np.arange(19) % 23
        np.testing.assert_allclose(
            power[rows, cols], _direct(plan, w, elements, rows, cols), rtol=1e-9, atol=1e-14
        )


def test_long_rows_are_evaluated_in_blocks(monkeypatch):
    """Blocks of rows bound the FFT's memory; the map is the same as in one block."""
    import nearfield.mapgrid as mapgrid

    elements = ArrayGeometry.ula(16, 0.5, "y").positions_wl
    plan = plan_map(elements, (5, 60, -20, 20), 37, 41)
    w = random_weights(16, 1, seed=9)[0]
    whole = map_power(w, elements, plan)
    monkeypatch.setattr(mapgrid, "_BLOCK_TAPS", plan.fft_length * 5)  # 5 rows a block
    assert_close(map_power(w, elements, plan), whole, rel=1e-12)


@pytest.mark.parametrize(
    ("window", "nx", "ny"),
    [
        ((0, 0, 0, 1), 10, 10),
        ((0, 1, 2, 1), 10, 10),
        ((0, np.inf, 0, 1), 10, 10),
        ((0, 1, 0, 1), 1, 10),
        ((0, 1, 0, 1), 10, 2.5),
    ],
)
def test_plan_map_refuses_empty_windows_and_grids(window, nx, ny):
    with pytest.raises(ValueError, match=r"window|points"):
        plan_map(ArrayGeometry.ula(4, 0.5, "y").positions_wl, window, nx, ny)
