"""Why a user is weak: the geometry of the ray from the array to the user and the LER."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from nearfield.cause import ray_blocks, ray_samples, ray_samples_many, weak_user_cause
from nearfield.geometry import ArrayGeometry, Box, Rectangle
from tests.conftest import ROOT

ELEMENTS = ArrayGeometry.ula(16, 0.5, "y").positions_wl
LER = Rectangle(40, 60, -10, 10).sample(1.0)  # straight ahead of the array, 40-60 out


@pytest.mark.parametrize(
    ("user", "shadow", "in_front"),
    [
        ((80.0, 0.0, 0.0), True, False),  # the LER between the array and the user
        ((20.0, 2.0, 0.0), False, True),  # between the array and the LER, in its direction
        ((20.0, 30.0, 0.0), False, False),  # off to the side: neither
        ((-30.0, 0.0, 0.0), False, False),  # behind the array, away from the LER
    ],
)
def test_the_ray_from_the_array_to_the_user_crosses_the_ler_or_not(user, shadow, in_front):
    u = np.array(user)
    between, beyond = ray_samples(ELEMENTS, LER, u, 1.0)
    assert between is shadow
    assert beyond is in_front


def _direct(points: np.ndarray, user: np.ndarray, tolerance: float) -> tuple[bool, bool]:
    """Return ``(between, beyond)`` from every sample's distance to the ray, in numpy."""
    centre = ELEMENTS.mean(axis=0)
    ray = user - centre
    along = (points - centre) @ ray / (ray @ ray)
    distance = np.linalg.norm(points - centre - along[:, None] * ray, axis=1)
    close = distance <= tolerance
    return bool(np.any(close & (along > 0) & (along < 1))), bool(np.any(close & (along > 1)))


def test_ray_samples_agrees_with_a_direct_evaluation():
    """The compiled pass against the distance of every sample to the segment, in numpy."""
    rng = np.random.default_rng(4)
    box = rng.uniform([30, -20, -5], [70, 20, 5], size=(3000, 3))
    users = rng.uniform([-40, -60, -10], [120, 60, 10], size=(200, 3))
    every = [_direct(box, user, 1.5) for user in users]
    for user, expected in zip(users, every, strict=True):
        assert ray_samples(ELEMENTS, box, user, 1.5) == expected
    assert len(set(every)) >= 3  # shadowed, in front, neither (and both) all met
    # All the users in one compiled call: the same answers, in order.
    between, beyond = ray_samples_many(ELEMENTS, box, users, 1.5)
    assert list(zip(between.tolist(), beyond.tolist(), strict=True)) == every


def test_the_ray_test_skips_far_blocks_of_samples_and_answers_as_the_full_pass():
    """Grid-ordered samples (compact blocks, most skipped) against the numpy evaluation."""
    rng = np.random.default_rng(9)
    box = Box(30, 70, -20, 20, -5, 5).sample(1.0)  # x-major: consecutive samples close
    blocks = ray_blocks(box)
    assert float(np.median(blocks.radii)) < 8.0  # compact: a fifth of the box, skippable alone
    users = rng.uniform([-40, -60, -10], [120, 60, 10], size=(300, 3))
    expected = [_direct(box, user, 1.0) for user in users]
    between, beyond = ray_samples_many(ELEMENTS, box, users, 1.0, blocks)
    assert list(zip(between.tolist(), beyond.tolist(), strict=True)) == expected
    assert len(set(expected)) >= 3


def test_users_inside_behind_and_in_front_of_the_ler_answer_as_the_full_pass():
    """Blocks that can only repeat a found answer are skipped: users whose rays end inside
    the box (blocks on both sides of the user), behind it and in front of it."""
    rng = np.random.default_rng(11)
    box = Box(30, 70, -20, 20, -5, 5).sample(1.0)
    blocks = ray_blocks(box)
    inside = rng.uniform([30, -20, -5], [70, 20, 5], size=(150, 3))
    behind = rng.uniform([70, -25, -6], [160, 25, 6], size=(100, 3))
    in_front = rng.uniform([2, -8, -3], [30, 8, 3], size=(100, 3))
    users = np.vstack([inside, behind, in_front])
    expected = [_direct(box, user, 1.0) for user in users]
    between, beyond = ray_samples_many(ELEMENTS, box, users, 1.0, blocks)
    assert list(zip(between.tolist(), beyond.tolist(), strict=True)) == expected
    assert {(True, True), (True, False), (False, True)} <= set(expected)


def test_causes_in_their_order():
    base = {"inside": False, "behind": False, "shadow": False, "in_front": False}
    assert weak_user_cause(**base, mrt_power=1.0, threshold=1e-8) == "near"
    assert weak_user_cause(**{**base, "in_front": True}, mrt_power=1.0, threshold=1e-8) == (
        "in_front"
    )
    shadowed = {**base, "shadow": True, "in_front": True}
    assert weak_user_cause(**shadowed, mrt_power=1.0, threshold=1e-8) == "shadow"
    # Too far for the limit whatever the LER: even MRT does not exceed it.
    assert weak_user_cause(**shadowed, mrt_power=1e-9, threshold=1e-8) == "too_far"
    assert weak_user_cause(**{**shadowed, "behind": True}, mrt_power=1.0, threshold=1e-8) == (
        "behind"
    )
    assert weak_user_cause(**{**base, "inside": True}, mrt_power=1e-9, threshold=1e-8) == ("inside")


def test_prepare_compiles_the_ray_test_before_any_answer(tmp_path):
    """A server's prepare() leaves the weak-user cause's and the tiles' kernels ready.

    No compile in a request (its compute time teaches the cost model): in a fresh
    process (nothing compiled yet in it), prepare() alone must leave each kernel
    with a signature.
    """
    script = (
        "from nearfield.cause import _ray_samples, _ray_samples_many\n"
        "from nearfield.solvers.kernels import gather_columns, projected_coordinates, search_user\n"
        "from nearfield.solvers.kernels import tail_powers\n"
        "from nearfield.solvers.tiles import tile_bounds, tile_strongest\n"
        "from nearfield.solvers.rzf import _candidate_peak\n"
        "from nearfield.solvers.auto import _barrier_hessian\n"
        "from nearfield.solvers.bound import _least_bounds\n"
        "from nearfield.decompose import build_basis\n"
        "from nearfield.geometry import ArrayGeometry, Rectangle\n"
        "from nearfield.solvers import prepare, solve\n"
        "elements = ArrayGeometry.ula(16, 0.5, 'y').positions_wl\n"
        "basis = build_basis(elements, Rectangle(40, 60, -10, 10).sample(1.0))\n"
        "kernels = (_ray_samples, _ray_samples_many, tile_bounds, tile_strongest,\n"
        "           gather_columns, tail_powers, _candidate_peak, _barrier_hessian,\n"
        "           _least_bounds, projected_coordinates, search_user)\n"
        "assert not any(k.signatures for k in kernels)\n"
        "prepare(basis)\n"
        "ready = [len(k.signatures) for k in kernels]\n"
        "for method in ('dosp', 'rzf', 'auto'):\n"
        "    solve(method, basis, basis.steering_vector((120.0, 35.0)), 1e-6)\n"
        "assert [len(k.signatures) for k in kernels] == ready, 'compiled in a request'\n"
        "print(min(ready))\n"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.strip()) >= 1
