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
point: O(r) work per point, about 0.1 ms in all. It is the dual of the
problem's uniform-multiplier relaxation (the family RZF belongs to), so it is
tight where the exposure is spread over the LER and loose where a few samples
bind: on the paper's LER at t = -40 dB it is 1.6-10 dB above the exact optimum
for users in the LER's shadow (docs/auto.md) and equal to MRT's power for
users far from it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis

#: Grid of ``rho_E sigma_1^2`` searched for the least bound (1e-4 to 1e14), then refined once.
_GRID = 10.0 ** np.linspace(-4.0, 14.0, 37)
#: Geometric steps of the refinement between the best grid point's neighbours.
_STEPS = np.linspace(0.0, 1.0, 13)


def _amplitude_bounds(
    c_power: NDArray[np.float64],
    sigma2: NDArray[np.float64],
    beta2: float,
    energy: float,
    rho: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Return ``U(rho_E)`` for each ``rho_E`` of ``rho`` (1-D)."""
    inner = np.dot(1.0 / (1.0 + rho[:, None] * sigma2[None, :]), c_power) + beta2
    return np.sqrt(inner * (1.0 + rho * energy))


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
    a_us = np.asarray(a_us, dtype=np.complex128)
    mrt = float(np.vdot(a_us, a_us).real)
    r = basis.rank
    if r == 0 or not (math.isfinite(mrt) and mrt > 0.0):
        return mrt
    c = np.dot(np.conj(a_us), basis.B) if c_conj is None else np.asarray(c_conj)
    c_power = c.real**2 + c.imag**2
    beta2 = max(mrt - float(c_power.sum()), 0.0)
    sigma2 = basis.singular_values[:r] ** 2
    limit = math.sqrt(t_linear) + basis.residual
    energy = basis.n_columns * limit * limit  # M = F Q: every frequency of a band counts
    grid = np.concatenate([[0.0], _GRID / float(sigma2[0])])
    bounds = _amplitude_bounds(c_power, sigma2, beta2, energy, grid)
    best = int(np.argmin(bounds))
    # Refine between the grid neighbours of the best point (geometric steps).
    low = float(grid[best - 1]) if best > 1 else 0.1 * float(grid[1])
    high = float(grid[min(best + 1, grid.size - 1)])
    refined = _amplitude_bounds(c_power, sigma2, beta2, energy, low * (high / low) ** _STEPS)
    amplitude = min(float(bounds.min()), float(refined.min()), math.sqrt(mrt))
    return amplitude * amplitude


__all__ = ["power_upper_bound"]
