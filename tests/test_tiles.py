"""The compressed S: its bounds hold every sample's amplitude, its maximum is the exact one."""

from __future__ import annotations

import numpy as np
import pytest

from nearfield.band import Band, choose_band_nodes
from nearfield.basis import sample_statistics
from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.radio import Radio
from nearfield.solvers import kernels, rzf, solve
from nearfield.solvers.base import certified_max_power
from nearfield.solvers.tiles import (
    built_tiles,
    column_bounds,
    common_slack,
    max_amplitude,
    sample_tiles,
    strongest_columns,
    tile_bounds,
)
from nearfield.steering import steering_matrix
from tests.conftest import PAPER_T


@pytest.fixture(scope="module")
def banded():
    """A 64-element ULA over a 5 % band (7 nodes): tiles hold every frequency of their samples."""
    elements = ArrayGeometry.ula(64, 0.5, "y").positions_wl
    points = Rectangle(100, 130, 0, 30).sample(1.0)
    spread = sample_statistics(Radio(elements), points).spread_wl
    band = Band(0.05, choose_band_nodes(0.05, spread))
    return build_basis(Radio(elements, band=band), points)


def exact_amplitudes(basis, x_conj):
    """Return ``|x_conj^T S_m|`` for every column of ``S``, from the basis' own blocks."""
    full = np.concatenate([basis.S_blocks[g] for g in range(basis.S_blocks.shape[0])], axis=1)
    return np.abs(x_conj @ full[:, : basis.n_columns])


def weights_on_every_row(basis, rng):
    """Return unit-norm random weights (components on every row of the basis)."""
    w = rng.standard_normal(basis.n_elements) + 1j * rng.standard_normal(basis.n_elements)
    return w / np.linalg.norm(w)


@pytest.mark.parametrize("which", ["paper", "banded"])
def test_tile_bounds_hold_every_column(which, paper_basis, banded):
    basis = paper_basis if which == "paper" else banded
    tiles = sample_tiles(basis)
    rng = np.random.default_rng(3)
    for _ in range(3):
        x_conj = np.dot(np.conj(weights_on_every_row(basis, rng)), basis.B)
        lower = np.empty(tiles.columns.size)
        upper = np.empty(tiles.columns.size)
        _, chain = tile_bounds(
            np.ascontiguousarray(x_conj.real), np.ascontiguousarray(x_conj.imag),
            *tiles.kernel_arrays, lower, upper,
        )  # fmt: skip
        slack = common_slack(tiles, chain)
        exact = exact_amplitudes(basis, x_conj)
        truth = exact[tiles.columns]  # the tiles' column order
        scale = float(exact.max())
        assert np.all(lower - slack <= truth + 1e-12 * scale)
        assert np.all(truth <= upper + slack + 1e-12 * scale)
        # Tight: within a percent of the largest amplitude (the tiles keep 1e-6 of S).
        assert float(np.max(upper - lower)) <= 1e-2 * scale


@pytest.mark.parametrize("which", ["paper", "banded"])
def test_max_amplitude_is_the_exact_maximum(which, paper_basis, banded):
    """Against a direct evaluation of every column and against the branch and bound."""
    basis = paper_basis if which == "paper" else banded
    tiles = sample_tiles(basis)
    rng = np.random.default_rng(4)
    a_us = basis.steering_vector((2200.0, -200.0) if which == "paper" else (115.0, -40.0))
    rzf_weights = rzf.solve(basis, a_us, PAPER_T if which == "paper" else 1e-6).weights
    for w in [weights_on_every_row(basis, rng), weights_on_every_row(basis, rng), rzf_weights]:
        x_conj = np.dot(np.conj(w), basis.B)
        exact = exact_amplitudes(basis, x_conj)
        found = max_amplitude(basis, tiles, x_conj)
        assert abs(found - float(exact.max())) <= 1e-12 * float(exact.max())
        branch_and_bound = kernels.tail_max(x_conj, 0, basis.S_blocks, basis.fine_row_max)
        assert abs(found - branch_and_bound) <= 1e-12 * float(exact.max())


@pytest.mark.parametrize("which", ["paper", "banded"])
def test_the_strongest_columns_are_the_largest_amplitudes(which, paper_basis, banded):
    """RZF's first pass: the count largest computed amplitudes, against every column's exact one."""
    basis = paper_basis if which == "paper" else banded
    tiles = sample_tiles(basis)
    rng = np.random.default_rng(6)
    for count in (1, 64, tiles.columns.size + 5):
        x_conj = np.dot(np.conj(weights_on_every_row(basis, rng)), basis.B)
        positions, powers = strongest_columns(tiles, x_conj, count)
        kept = min(count, tiles.columns.size)
        assert positions.shape == powers.shape == (kept,)
        assert np.unique(positions).size == kept
        exact = exact_amplitudes(basis, x_conj)[tiles.columns]  # the tiles' column order
        scale = float(exact.max())
        # Each value is its column's amplitude squared, to the tiles' 1e-6 (as the bounds).
        assert np.max(np.abs(np.sqrt(powers) - exact[positions])) <= 1e-5 * scale
        # And no column left out is stronger than the weakest kept, beyond that.
        left = np.setdiff1d(np.arange(exact.size), positions)
        if left.size:
            assert float(exact[left].max()) <= float(exact[positions].min()) + 2e-5 * scale


def test_the_certificate_is_the_same_with_and_without_the_tiles():
    """certified_max_power uses the tiles once built: the same bound, to rounding."""
    elements = ArrayGeometry.ula(48, 0.5, "y").positions_wl
    basis = build_basis(elements, Rectangle(30, 45, -5, 10).sample(1.0))
    rng = np.random.default_rng(5)
    weights = [weights_on_every_row(basis, rng) for _ in range(3)]
    assert built_tiles(basis) is None
    without = [certified_max_power(basis, w) for w in weights]  # the branch and bound
    sample_tiles(basis)
    assert built_tiles(basis) is not None
    for w, before in zip(weights, without, strict=True):
        assert abs(certified_max_power(basis, w) - before) <= 1e-12 * before
    # Weights with orthogonal rows (DoSP's) still take the branch and bound, still certified.
    a_us = basis.steering_vector((60.0, -30.0))
    p = solve("dosp", basis, a_us, 1e-7)
    A = steering_matrix(elements, basis.points_wl)
    assert float(np.max(np.abs(np.conj(p.weights) @ A) ** 2)) <= p.max_ler_power <= 1e-7


def test_rzf_final_powers_are_in_the_columns_order(paper_basis, paper_A):
    """search's last pass, scattered back from the tiles' order, against a direct evaluation."""
    a_us = paper_basis.steering_vector((2200.0, -200.0))
    solution, powers = rzf.search(paper_basis, a_us, PAPER_T)
    assert powers is not None
    assert powers.shape == (paper_basis.n_columns,)
    direct = np.abs(np.conj(solution.weights) @ paper_A) ** 2
    # P_q / t' with t' a little below t; at the limit the tiles' estimate is within 0.03 dB.
    estimate = powers * PAPER_T
    peak = float(direct.max())
    assert np.max(np.abs(estimate - direct)) <= 2e-2 * peak
    assert int(np.argmax(estimate)) in np.flatnonzero(direct >= 0.99 * peak)


def test_scaled_bounds_hold_the_scaled_coordinates(paper_basis):
    """TileBounds.scaled (finalize's normalisation) against a direct evaluation of every column."""
    tiles = sample_tiles(paper_basis)
    rng = np.random.default_rng(6)
    x_conj = np.dot(np.conj(weights_on_every_row(paper_basis, rng)), paper_basis.B)
    bounds = column_bounds(tiles, x_conj)
    for factor in (0.5, 1.0 - 2.0**-52, 1.0 / 3.0):
        scaled_x = x_conj * factor
        scaled = bounds.scaled(factor, scaled_x)
        truth = exact_amplitudes(paper_basis, scaled_x)[tiles.columns]
        scale = float(truth.max())
        assert np.all(scaled.lower - scaled.slack <= truth + 1e-12 * scale)
        assert np.all(truth <= scaled.upper + scaled.slack + 1e-12 * scale)
        assert max_amplitude(paper_basis, tiles, scaled_x, scaled) == pytest.approx(
            scale, rel=1e-12
        )


def test_max_amplitude_does_not_take_the_bounds_of_another_x(paper_basis):
    """Bounds handed over for other coordinates are not used: the maximum is still exact."""
    tiles = sample_tiles(paper_basis)
    rng = np.random.default_rng(7)
    x_conj, other = (
        np.dot(np.conj(weights_on_every_row(paper_basis, rng)), paper_basis.B) for _ in range(2)
    )
    stale = column_bounds(tiles, other * 1e-3)  # bounds far below x's amplitudes
    exact = float(exact_amplitudes(paper_basis, x_conj).max())
    assert max_amplitude(paper_basis, tiles, x_conj, stale) == pytest.approx(exact, rel=1e-12)
