"""Shared fixtures: the paper's scenario, built once per test session."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.steering import steering_matrix, steering_vector
from precoder.config import LerSite, load_config, resolve_lers

ROOT = Path(__file__).resolve().parents[1]
PAPER_CONFIG = ROOT / "config" / "paper.yaml"
PAPER_USER_WL = (2200.0, -200.0)
PAPER_T = 1e-8  # -80 dB


def random_array(rng: np.random.Generator, n: int) -> np.ndarray:
    """Return N element positions (wavelengths): a half-wavelength ULA or, as often, random ones."""
    if rng.random() < 0.5:
        return ArrayGeometry.ula(n, 0.5, "y").positions_wl
    return np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-n / 4, n / 4, n)])


@pytest.fixture(scope="session")
def small_box() -> tuple[LerBasis, np.ndarray]:
    """A 16-element ULA's basis for a 4 x 4 wavelength box, and a user's steering vector."""
    elements = ArrayGeometry.ula(16, 0.5, "y").positions_wl
    basis = build_basis(elements, Rectangle(40, 44, 30, 34).sample(1.0))
    return basis, steering_vector(elements, (40.0, -30.0))


@pytest.fixture(scope="session")
def paper_site() -> LerSite:
    """The paper's LER ``room-a``, resolved from config/paper.yaml."""
    return resolve_lers(load_config(PAPER_CONFIG))["room-a"]


@pytest.fixture(scope="session")
def paper_basis(paper_site: LerSite) -> LerBasis:
    """The paper's basis, built with the default (randomized) builder."""
    return build_basis(paper_site.array.positions_wl, paper_site.points_wl)


@pytest.fixture(scope="session")
def paper_A(paper_site: LerSite) -> np.ndarray:
    """The paper's steering matrix A (1000 x 10201), built independently of any basis."""
    return steering_matrix(paper_site.array.positions_wl, paper_site.points_wl)
