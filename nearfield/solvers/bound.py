"""A cheap upper bound of the user power any certified precoder can reach (the "energy" bound).

Every ``w`` with ``||w|| <= 1`` that meets ``t`` on every LER sample has
``x = B^H w`` with ``|x^H S[:, q]| <= L = sqrt(t) + rho`` on every constraint
column ``q`` (``rho``: the basis' tail residual), hence the total exposure
``sum_q |x^H S[:, q]|^2 = x^H Sigma^2 x <= M L^2`` (``S S^H = Sigma^2``, the
squared singular values, ``M`` columns). Relaxing the ``M`` per-sample limits
to that one energy limit leaves

    maximise  Re(c^H x) + beta alpha   s.t.  x^H Sigma^2 x <= M L^2,  ||x||^2 + alpha^2 <= 1

(``c = B^H a_us``, ``beta = ||a_us - B c||``), whose Lagrangian dual, with
the ratio ``rho_E >= 0`` of the two multipliers and the norm's multiplier
eliminated in closed form, is

    U(rho_E) = sqrt( [sum_j |c_j|^2 / (1 + rho_E sigma_j^2) + beta^2] [1 + rho_E M L^2] ).

Every ``rho_E`` gives an upper bound of the user amplitude ``|w^H a_us|``
(weak duality); ``rho_E = 0`` is MRT's ``||a_us||``. :func:`power_upper_bound`
minimises ``U`` over a log grid of ``rho_E`` and refines around the best
point: O(r) work per point, in one compiled call for one user or many
(:func:`power_upper_bounds`). It is the dual of the
problem's uniform-multiplier relaxation (the family RZF belongs to), so it is
tight where the exposure is spread over the LER and loose where a few samples
bind: on the paper's LER at t = -40 dB it is 1.6-10 dB above the exact optimum
for users in the LER's shadow (docs/auto.md) and equal to MRT's power for
users far from it.
"""

from __future__ import annotations

import math
import weakref

import numpy as np
from numba import njit
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.points import frozen, row_norms_squared

#: Grid of ``rho_E sigma_1^2`` searched for the least bound (1e-4 to 1e14), then refined once.
_GRID = 10.0 ** np.linspace(-4.0, 14.0, 37)
#: Geometric steps of the refinement between the best grid point's neighbours.
_STEPS = np.linspace(0.0, 1.0, 13)


@njit(cache=True, nogil=True)
def _least_bounds(
    c_power: NDArray[np.float64],
    beta2: NDArray[np.float64],
    sigma2: NDArray[np.float64],
    energy: float,
    grid: NDArray[np.float64],
    shrink: NDArray[np.float64],
    steps: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Return each user's least ``U(rho_E)`` over ``grid``, refined between its neighbours.

    ``c_power`` ``(W, r)``: the users' ``|c_j|^2``; ``beta2`` ``(W,)``; ``shrink``
    the grid's ``1 / (1 + rho_E sigma_j^2)`` (:func:`_grid`). The same loops for
    one user as for many: from the same coefficients, a batch's bounds are the
    single answers' to the bit.
    """
    n_users, r = c_power.shape
    out = np.empty(n_users)
    for u in range(n_users):
        best, least = 0, math.inf
        for g in range(grid.size):
            inner = 0.0
            for j in range(r):
                inner += shrink[g, j] * c_power[u, j]
            bound = math.sqrt((inner + beta2[u]) * (1.0 + grid[g] * energy))
            if bound < least:
                best, least = g, bound
        # Refine between the grid neighbours of the best point (geometric steps).
        low = grid[best - 1] if best > 1 else 0.1 * grid[1]
        high = grid[min(best + 1, grid.size - 1)]
        for step in steps:
            rho = low * (high / low) ** step
            inner = 0.0
            for j in range(r):
                inner += c_power[u, j] / (1.0 + rho * sigma2[j])
            least = min(least, math.sqrt((inner + beta2[u]) * (1.0 + rho * energy)))
        out[u] = least
    return out


_GRIDS: weakref.WeakKeyDictionary[
    LerBasis, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
] = weakref.WeakKeyDictionary()


def _grid(
    basis: LerBasis,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Return ``(sigma^2, the grid of rho_E, 1 / (1 + rho_E sigma_j^2) on it)`` (cached per basis).

    They depend on the basis alone (not on the user or the threshold): made once, not
    ``len(grid) x r`` divisions a call.
    """
    cached = _GRIDS.get(basis)
    if cached is None:
        sigma2 = np.ascontiguousarray(basis.singular_values[: basis.rank] ** 2)
        grid = np.concatenate([[0.0], _GRID / float(sigma2[0])])
        shrink = np.ascontiguousarray(1.0 / (1.0 + grid[:, None] * sigma2[None, :]))
        cached = (frozen(sigma2), frozen(grid), frozen(shrink))
        _GRIDS[basis] = cached
    return cached


def power_upper_bounds(
    basis: LerBasis,
    a_rows: NDArray[np.complex128],
    t_linear: float,
    c_conj_rows: NDArray[np.complex128] | None = None,
) -> NDArray[np.float64]:
    """Return :func:`power_upper_bound` of every user, ``a_rows`` ``(W, N)``, linear.

    ``c_conj_rows`` ``(W, r)``: the users' ``conj(B^H a_us)`` if already computed.
    The minimisation over ``rho_E`` of every user is one compiled call.
    """
    a_rows = np.asarray(a_rows, dtype=np.complex128).reshape(-1, basis.n_elements)
    mrt = row_norms_squared(a_rows)
    r = basis.rank
    served = np.isfinite(mrt) & (mrt > 0.0)
    if r == 0 or not served.any():
        return mrt
    c = np.conj(a_rows[served]) @ basis.B if c_conj_rows is None else c_conj_rows[served]
    c_power = np.ascontiguousarray(c.real**2 + c.imag**2)
    beta2 = np.maximum(mrt[served] - c_power.sum(axis=1), 0.0)
    sigma2, grid, shrink = _grid(basis)
    limit = math.sqrt(t_linear) + basis.residual
    energy = basis.n_columns * limit * limit  # M = F Q: every frequency of a band counts
    amplitude = np.minimum(
        _least_bounds(c_power, beta2, sigma2, energy, grid, shrink, _STEPS), np.sqrt(mrt[served])
    )
    out = mrt.copy()
    out[served] = amplitude * amplitude
    return out


def power_upper_bound(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    t_linear: float,
    c_conj: NDArray[np.complex128] | None = None,
) -> float:
    """Return an upper bound of ``|w^H a_us|^2`` over every ``w`` meeting ``t_linear``, linear.

    The bound holds for every ``w`` with ``||w|| <= 1`` whose power stays
    below ``t_linear`` on every LER sample (every method's certified answer,
    the exact optimum included); it never exceeds MRT's ``||a_us||^2``.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    a_us : ndarray, shape (N,), complex128
        The user's steering vector (any norm).
    t_linear : float
        Threshold ``t``, linear, > 0.
    c_conj : ndarray, shape (r,), optional
        ``conj(B^H a_us)`` if already computed (spares a product with ``B``;
        only its magnitudes are used).
    """
    rows = None if c_conj is None else np.asarray(c_conj).reshape(1, -1)
    return float(power_upper_bounds(basis, a_us, t_linear, rows)[0])


__all__ = ["power_upper_bound", "power_upper_bounds"]
