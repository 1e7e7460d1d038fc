"""The compiled search and certificate kernels against direct evaluation on S itself."""

from __future__ import annotations

import numpy as np
import pytest

from nearfield.basis import FINE_BLOCK
from nearfield.decompose import build_basis
from nearfield.geometry import ArrayGeometry, Rectangle
from nearfield.solvers import kernels
from nearfield.solvers.base import certified_max_power
from nearfield.steering import steering_matrix, steering_vector
from tests.tolerance import assert_close


def basis_with_samples(step: float):
    """A 48-element ULA's basis for a square LER sampled every ``step`` wavelengths."""
    elements = ArrayGeometry.ula(48, 0.5, "y").positions_wl
    points = Rectangle(30, 52, -8, 14).sample(step)
    return elements, points, build_basis(elements, points)


# Q = 2116, 529, 144 and 64: several blocks of 512 with a zero-padded last one, one
# block cut into fine blocks of uneven widths, and blocks narrower than a fine block.
STEPS = (0.47, 0.95, 2.0, 3.0)


@pytest.mark.parametrize("step", STEPS)
def test_row_maxima_are_those_of_the_columns_of_each_block(step):
    _, points, basis = basis_with_samples(step)
    S = basis.S
    n_blocks, r, width = basis.S_blocks.shape
    per = basis.fine_row_max.shape[1] // n_blocks
    fine = -(-width // per)
    assert fine <= FINE_BLOCK
    for g in range(n_blocks):
        columns = np.arange(g * width, min((g + 1) * width, points.shape[0]))
        assert_close(basis.block_row_max[:, g], np.abs(S[:, columns]).max(axis=1), rel=1e-15)
        for p in range(per):
            start = g * width + p * fine
            part = columns[(columns >= start) & (columns < start + fine)]
            expected = np.abs(S[:, part]).max(axis=1) if part.size else np.zeros(r)
            assert_close(basis.fine_row_max[:, g * per + p], expected, rel=1e-15)


@pytest.mark.parametrize("step", STEPS)
def test_tail_max_is_the_maximum_over_every_sample(step):
    basis = basis_with_samples(step)[2]
    rng = np.random.default_rng(int(step * 100))
    S = basis.S
    for h in (0, 1, basis.rank // 3, basis.rank - 1, basis.rank):
        for _ in range(5):
            x = rng.standard_normal(basis.rank) + 1j * rng.standard_normal(basis.rank)
            got = kernels.tail_max(x, h, basis.S_blocks, basis.fine_row_max)
            direct = float(np.abs(x[h:] @ S[h:]).max()) if h < basis.rank else 0.0
            assert got == pytest.approx(direct, rel=1e-13, abs=1e-300)


def _largest_column_norm(S: np.ndarray) -> float:
    """Return ``max_q ||S_q||``, the scale of an amplitude's rounding error."""
    return float(np.sqrt(np.max(np.sum(np.abs(S) ** 2, axis=0))))


@pytest.mark.parametrize("step", STEPS)
def test_the_search_ends_with_the_maximum_amplitude_at_its_k(step):
    """``search_with_peak``: ``decreasing_search``'s ``k``, and the direct maximum at that ``k``."""
    elements, _, basis = basis_with_samples(step)
    S = basis.S
    scale = _largest_column_norm(S)
    rng = np.random.default_rng(int(step * 1000))
    kinds = set()
    for _ in range(40):
        user = [rng.uniform(5.0, 80.0), rng.uniform(-40.0, 50.0)]
        a = steering_vector(elements, user)
        c_conj = np.dot(np.conj(a), basis.B)
        tail = np.cumsum(np.abs(c_conj[::-1]) ** 2)[::-1]
        p_perp = max(float(np.vdot(a, a).real) - float(tail[0]), 0.0)
        limit = np.sqrt(10 ** rng.uniform(-9, 0) * np.append(tail + p_perp, p_perp))
        args = (c_conj, limit, limit, basis.S_blocks, basis.fine_row_max)
        k, certain, peak = kernels.search_with_peak(*args)
        assert (k, certain) == kernels.decreasing_search(*args)
        direct = float(np.abs(c_conj[k:] @ S[k:]).max()) if k < basis.rank else 0.0
        assert abs(peak - direct) <= 1e-13 * np.linalg.norm(c_conj) * scale
        kinds.add("0" if k == 0 else "r" if k == basis.rank else "inside")
        # With an optimistic limit above it, the search may be uncertain: no maximum then.
        loose = (c_conj, limit, 2.0 * limit, basis.S_blocks, basis.fine_row_max)
        k_loose, certain_loose, peak_loose = kernels.search_with_peak(*loose)
        assert (k_loose, certain_loose) == kernels.decreasing_search(*loose)
        assert k_loose == k
        assert peak_loose == (peak if certain_loose else -1.0)
        kinds.add("certain" if certain_loose else "uncertain")
    # Searches stopped inside and run through to k = 0, certain and not.
    assert {"inside", "0", "certain", "uncertain"} <= kinds


@pytest.mark.parametrize("step", STEPS)
def test_one_users_search_makes_numpys_limits_of_its_powers(step):
    """``search_user``: ``search_with_peak`` at the limits numpy makes of ``p_perp + tail[k]``."""
    elements, _, basis = basis_with_samples(step)
    rng = np.random.default_rng(int(step * 55))
    for _ in range(30):
        a = steering_vector(elements, [rng.uniform(5.0, 80.0), rng.uniform(-40.0, 50.0)])
        c_conj = np.dot(np.conj(a), basis.B)
        tail = kernels.tail_powers(c_conj)
        p_perp = max(float(np.vdot(a, a).real) - float(tail[0]), 0.0) * rng.uniform(0.5, 2.0)
        powers = np.append(p_perp + tail, p_perp)
        t = 10 ** rng.uniform(-9, 0)
        blocks = (basis.S_blocks, basis.fine_row_max)
        limit = np.sqrt(t * powers)
        assert kernels.search_user(c_conj, tail, p_perp, t, 0.0, *blocks) == (
            kernels.search_with_peak(c_conj, limit, limit, *blocks)
        )
        uncertainty = float(rng.uniform(0.0, 2.0) * p_perp)
        low = np.sqrt(t * (powers - min(uncertainty, p_perp)))
        high = np.sqrt(t * np.maximum(powers + uncertainty, 0.0))
        assert kernels.search_user(c_conj, tail, p_perp, t, uncertainty, *blocks) == (
            kernels.search_with_peak(c_conj, low, high, *blocks)
        )


@pytest.mark.parametrize("step", STEPS)
def test_one_call_over_many_users_searches_as_one_call_each(step):
    """``search_many``: every active user's ``search_with_peak`` at ``sqrt(t P_us(k))``, bitwise."""
    elements, _, basis = basis_with_samples(step)
    S = basis.S
    scale = _largest_column_norm(S)
    rng = np.random.default_rng(int(step * 77))
    users = np.column_stack([rng.uniform(5.0, 80.0, 30), rng.uniform(-40.0, 50.0, 30)])
    rows = np.array([np.dot(np.conj(steering_vector(elements, u)), basis.B) for u in users])
    tails = np.cumsum(np.abs(rows[:, ::-1]) ** 2, axis=1)[:, ::-1]
    p_perp = np.maximum(1.0 - tails[:, 0], 0.0)
    powers = np.vstack([tails.T + p_perp, p_perp])  # (r + 1, U)
    active = np.ones(len(users), dtype=bool)
    active[[3, 17]] = False
    for t in (1e-9, 1e-4, 1e-2):
        k, peaks = kernels.search_many(rows, powers, t, active, basis.S_blocks, basis.fine_row_max)
        for u in range(len(users)):
            if not active[u]:
                assert (k[u], np.isnan(peaks[u])) == (0, True)
                continue
            limit = np.sqrt(t * powers[:, u])
            one = kernels.search_with_peak(
                rows[u], limit, limit, basis.S_blocks, basis.fine_row_max
            )
            assert (k[u], True, peaks[u]) == one
            direct = float(np.abs(rows[u, k[u] :] @ S[k[u] :]).max()) if k[u] < basis.rank else 0
            assert abs(peaks[u] - direct) <= 1e-13 * np.linalg.norm(rows[u]) * scale
    assert len(set(k[active].tolist())) > 1  # the users stop at different steps


@pytest.mark.parametrize("step", STEPS)
def test_certificate_bounds_the_power_on_every_sample(step):
    elements, points, basis = basis_with_samples(step)
    A = steering_matrix(elements, points)
    rng = np.random.default_rng(7)
    for _ in range(10):
        w = rng.standard_normal(basis.n_elements) + 1j * rng.standard_normal(basis.n_elements)
        w /= np.linalg.norm(w)
        direct = float(np.max(np.abs(w.conj() @ A) ** 2))
        bound = certified_max_power(basis, w)
        assert direct <= bound
        # h = 0: the bound is the exact maximum plus the residual's share only.
        slack = (np.sqrt(direct) + basis.residual) ** 2
        assert bound <= slack * (1 + 1e-9)


def test_strided_coefficients_are_refused_not_misread():
    # BLAS reads the coefficients with unit stride: a strided view would be read wrongly.
    basis = basis_with_samples(2.0)[2]
    strided = np.ones(2 * basis.rank, dtype=np.complex128)[::2]
    limit = np.ones(basis.rank + 1)
    with pytest.raises(ValueError, match="x_conj must be contiguous"):
        kernels.tail_max(strided, 0, basis.S_blocks, basis.fine_row_max)
    with pytest.raises(ValueError, match="c_conj must be contiguous"):
        kernels.decreasing_search(strided, limit, limit, basis.S_blocks, basis.fine_row_max)


def test_tail_powers_are_the_suffix_sums_of_the_powers():
    """``tail[k] = sum_{j >= k} |c_j|^2``: numpy's reversed cumsum, bit for bit; the definition."""
    rng = np.random.default_rng(21)
    for size in (0, 1, 7, 152):
        c = rng.standard_normal(size) + 1j * rng.standard_normal(size)
        tail = kernels.tail_powers(c)
        assert np.array_equal(tail, np.cumsum((c.real**2 + c.imag**2)[::-1])[::-1])
        for k in range(size):
            assert abs(tail[k] - sum(abs(z) ** 2 for z in c[k:])) <= 1e-12 * tail[0]


def test_projected_coordinates_are_numpys_quotients_and_their_norms():
    """``conj(c)`` without its first ``k`` entries, over ``n``: numpy's bits; norms as defined."""
    rng = np.random.default_rng(22)
    cases = ((1, 0, 0.5), (1, 1, 0.5), (152, 0, 1.0), (152, 134, 0.9846), (152, 152, 3e-7),
             (369, 188, 1e-11))  # fmt: skip
    for size, k, n in cases:
        c = (rng.standard_normal(size) + 1j * rng.standard_normal(size)) * 1e-3
        x, head, x_norm = kernels.projected_coordinates(c, k, n)
        expected = np.zeros(size, dtype=np.complex128)
        expected[k:] = c[k:] / n
        assert np.array_equal(x.view(np.float64), expected.view(np.float64))
        scale = np.sqrt(np.sum(np.abs(c) ** 2))
        assert abs(head - np.sqrt(sum(abs(z) ** 2 for z in c[:k]))) <= 1e-14 * scale
        assert abs(x_norm - np.sqrt(sum(abs(z) ** 2 for z in expected))) <= 1e-14 * scale / n
