"""The paper's scenario (Section IV): N = 1000, Q = 10201, t = -80 dB, user (2200, -200).

The exact figures asserted here (rank 152, k 134, -88.49 dB, 98.47 % of MRT) are
regression pins: the values this implementation and an independent one agree on
(the paper reports k_init 156 and 98.5 %), held so that a change of the maths shows.
The properties that make an answer right (the limit held on every sample, from
first principles) are asserted beside them.
"""

from __future__ import annotations

import numpy as np
import pytest

from nearfield.decompose import build_basis
from nearfield.solvers import solve
from nearfield.steering import steering_vector
from tests.conftest import PAPER_T, PAPER_USER_WL


def test_paper_grid_and_rank(paper_site, paper_basis):
    assert paper_site.n_elements == 1000
    assert paper_site.n_samples == 10201
    # Regression pin: r = 152 at sigma_th = 1e-10 sigma_1 (the paper reports k_init = 156).
    assert paper_basis.rank == 152


def test_paper_dosp_from_first_principles(paper_site, paper_basis, paper_A):
    a_us = steering_vector(paper_site.array.positions_wl, PAPER_USER_WL)
    p = solve("dosp", paper_basis, a_us, PAPER_T)
    assert p.k == 134  # regression pin
    # Power at the user and on every LER sample, evaluated directly from P(r) = |w^H a(r)|^2.
    user_power = abs(np.vdot(p.weights, a_us)) ** 2
    assert user_power == pytest.approx(0.9847, abs=1e-4)
    ler_power_db = 10 * np.log10(np.max(np.abs(p.weights.conj() @ paper_A) ** 2))
    assert ler_power_db <= -80.0
    assert ler_power_db == pytest.approx(-88.49, abs=0.01)  # regression pin
    assert p.max_ler_power_db == pytest.approx(ler_power_db, abs=1e-3)
    assert np.linalg.norm(p.weights) == pytest.approx(1.0, abs=1e-12)


def test_paper_fast_basis_gives_the_full_svd_answer(paper_site, paper_basis):
    full = build_basis(paper_site.array.positions_wl, paper_site.points_wl, method="svd")
    assert full.rank == paper_basis.rank == 152
    a_us = steering_vector(paper_site.array.positions_wl, PAPER_USER_WL)
    fast_p = solve("dosp", paper_basis, a_us, PAPER_T)
    full_p = solve("dosp", full, a_us, PAPER_T)
    assert fast_p.k == full_p.k == 134
    np.testing.assert_allclose(fast_p.weights, full_p.weights, rtol=0, atol=1e-9)
