"""Smoke test of the figure and table scripts on a small scenario (seconds, not minutes)."""

from __future__ import annotations

import numpy as np
import pytest

from bench import absolute, auto_gap, distributed, figures, multiuser, table1
from nearfield.decompose import build_basis
from nearfield.solvers import solve, solve_multiuser
from nearfield.steering import steering_matrix, steering_vector
from precoder.config import load_config, parse_config, resolve_lers

SMALL = {
    "access_points": {
        "ap": {"unit": "wavelength", "array": {"kind": "ula", "elements": 64, "spacing": 0.5}}
    },
    "lers": {
        "room": {
            "access_point": "ap",
            "regions": [{"kind": "rectangle", "x": [2000, 2040], "y": [0, 40]}],
            "sampling_step": 4,
            "threshold_db": -60,
        }
    },
}


@pytest.fixture(scope="module")
def small():
    site = resolve_lers(parse_config(SMALL))["room"]
    return site, build_basis(site.array.positions_wl, site.points_wl)


def test_figures_draw_pngs(small, tmp_path):
    site, basis = small
    assert "r = " in figures.fig2_singular_values(site, basis, tmp_path)
    assert "k_opt" in figures.fig3_power_vs_k(site, basis, tmp_path)
    assert "maps" in figures.fig4_beam_patterns(site, basis, tmp_path, step_wl=50.0)
    _summary, table = figures.fig6_fine_grid_vs_t(site, basis, tmp_path, [-70.0, -60.0])
    assert "| -60 |" in table
    for name in (
        "fig2_singular_values",
        "fig3_power_vs_k",
        "fig4_beam_patterns",
        "fig6_fine_grid_vs_t",
    ):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fig5_draws_dosp_rzf_and_auto(small, tmp_path):
    site, basis = small
    summary = figures.fig5_achievable_power(site, basis, tmp_path, n_users=600)
    assert "dosp" in summary
    assert "rzf" in summary
    assert "auto" in summary
    png = tmp_path / "fig5_achievable_power.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_auto_gap_measures_and_reports_a_small_case(small, tmp_path):
    site, _basis = small
    case = auto_gap.Case("small", site, -40.0, (1900.0, 2100.0), (-60.0, 100.0))
    result = auto_gap.measure(case, side=3, repeats=1, cache_dir=tmp_path)
    assert (tmp_path / "optimum.json").exists()  # the optima are cached for a rerun
    n = result.positions.shape[0]
    assert n > 0
    for method in auto_gap.METHODS:
        # Nobody beats the exact optimum (to its tolerance).
        assert np.all(result.power_db[method] <= result.optimum_db + 1e-6)
        assert result.times_ms[method].shape == (n, 1)
    text = "\n".join(auto_gap.report(result))
    assert "| auto |" in text
    assert "auto chose:" in text


def test_table1_markdown_has_both_numbers(small):
    site, basis = small
    a_us = steering_vector(site.array.positions_wl, figures.PAPER_USER_WL)
    precoder = solve("dosp", basis, a_us, site.threshold_linear)
    measured = {"dosp": table1.Measured(precoder, [1e-3, 2e-3, 3e-3], -70.0)}
    text = table1.markdown_table(measured, 1.5, ["a note"])
    assert "98.5 % / **" in text
    assert "0.7 s / **2.00 ms**" in text
    assert "1 h / (not run)" in text
    assert "- a note" in text
    assert np.isfinite(precoder.user_power)


def test_distributed_bench_builds_eight_paper_sized_lers_with_distinct_fingerprints(tmp_path):
    sites = resolve_lers(load_config(distributed.eight_lers_config(tmp_path / "eight.yaml")))
    assert len(sites) == distributed.LERS == 8
    assert {(s.n_elements, s.n_samples) for s in sites.values()} == {(1000, 10201)}
    assert len({s.fingerprint for s in sites.values()}) == 8


def test_absolute_bench_compares_the_same_geometry_under_two_radio_models():
    """bench.absolute's two LERs differ only in their radio: same elements and samples."""
    lers = absolute.sites()
    phase, spherical = lers["phase"], lers["spherical"]
    np.testing.assert_array_equal(phase.points_wl, spherical.points_wl)
    np.testing.assert_array_equal(phase.radio.elements_wl, spherical.radio.elements_wl)
    assert (phase.n_elements, phase.n_samples) == (1000, 10201)
    assert phase.radio.is_paper_model
    assert spherical.radio.propagation.absolute
    assert spherical.threshold_linear == pytest.approx(1e-9)


def test_multiuser_baseline_finds_dosp_zf_power(small):
    """bench.multiuser's baseline (every k on every sample) and dosp-zf agree."""
    site, basis = small
    a_users = steering_matrix(site.array.positions_wl, [(1500.0, -300.0), (1800.0, 400.0)])
    k, s = multiuser.exhaustive_zf(basis, a_users, site.threshold_linear)
    p = solve_multiuser("dosp-zf", basis, a_users, site.threshold_linear)
    assert all(p.served)
    assert p.k == k
    np.testing.assert_allclose(p.user_power, s, rtol=1e-6)
