"""DoSP: Dominant Subspace Projection (the paper's eqs. 9-12 and decreasing search).

With ``c = B^H a_us`` and ``k`` basis vectors kept,

- ``a_proj = a_us - B[:, :k] c[:k]``, ``w = a_proj / ||a_proj||``;
- ``P_us(k) = ||a_proj||^2 = p_perp + sum_{j >= k} |c_j|^2`` with
  ``p_perp = ||a_us - B c||^2``;
- LER amplitude ``w^H a_q = amp_k[q] / ||a_proj||`` with
  ``amp_k = sum_{j >= k} conj(c_j) S[j, :]``.

``k`` is feasible when ``max_q |amp_k[q]|^2 <= t P_us(k)``. The decreasing
search starts at ``k = r`` (``amp_r = 0``: always feasible) and stops at the
first infeasible ``k``; the last feasible one is ``k_opt``.

Speed. DESIGN.md's update ``amp_{k-1} = amp_k + conj(c_{k-1}) S[k-1, :]``
costs O(Q) per step. This implementation gives the same ``k`` while touching
far less of ``S``: the samples are split into blocks ``g`` of 512, and for
each block the triangle inequality bounds
``max_{q in g} |amp_k[q]| <= M_g + sum_{k <= j < k_g} |c_j| max_{q in g} |S[j, q]|``
from the exact maximum ``M_g`` at the last ``k_g`` where block ``g`` was
evaluated. Steps where every block's bound is below the limit are feasible
for O(blocks) work; at the first step where some block's bound is not, only
those blocks are brought up to date exactly (one BLAS call each) and checked.
A step is declared infeasible only from an exact evaluation, so ``k_opt`` is
the step-by-step search's. On the paper's scenario the bounds prove ``k >=
134`` feasible outright and a few blocks at ``k = 133`` show the violation.

``p_perp`` is ``1 - ||c||^2`` when that is above 1e-4 (rounding then costs
less than 1e-12 relative) and ``||a_us - B c||^2``, exact, otherwise (users
inside the LER or in its "shadow", where ``P_us`` can be 1e-12).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.solvers.base import Solution, max_abs

_EXHAUSTIVE_BLOCK = 16
_CANCELLATION_FLOOR = 1e-4
#: Bounds are inflated by this much so that their own rounding never makes them unsafe.
_BOUND_SLACK = 1.0 + 1e-12


def _projection(
    basis: LerBasis, a_us: NDArray[np.complex128]
) -> tuple[NDArray[np.complex128], NDArray[np.complex128] | None, NDArray[np.float64]]:
    """Return ``(conj(c), a_perp or None, P_us(k) for k = 0..r)``.

    ``a_perp = a_us - B c`` is computed (and returned) only when ``1 - ||c||^2``
    is too small to be trusted.
    """
    c_conj = np.conj(a_us) @ basis.B
    c_power = c_conj.real**2 + c_conj.imag**2
    tail = np.cumsum(c_power[::-1])[::-1]
    p_perp = float(np.vdot(a_us, a_us).real) - float(tail[0]) if tail.size else 1.0
    a_perp = None
    if p_perp < _CANCELLATION_FLOOR:
        a_perp = a_us - basis.B @ np.conj(c_conj)
        p_perp = float(np.vdot(a_perp, a_perp).real)
    user_power_by_k = np.empty(basis.rank + 1)
    user_power_by_k[-1] = p_perp
    user_power_by_k[:-1] = p_perp + tail
    return c_conj, a_perp, user_power_by_k


def _weights(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    c_conj: NDArray[np.complex128],
    a_perp: NDArray[np.complex128] | None,
    k: int,
) -> NDArray[np.complex128]:
    """Return ``w = a_proj / ||a_proj||`` keeping ``k`` basis vectors (zero if ``a_proj = 0``)."""
    if a_perp is None:
        a_proj = a_us - basis.B[:, :k] @ np.conj(c_conj[:k])
    else:
        a_proj = a_perp + basis.B[:, k:] @ np.conj(c_conj[k:])
    norm = float(np.linalg.norm(a_proj))
    if norm == 0.0:
        return np.zeros_like(a_proj)
    a_proj /= norm
    return a_proj


def decreasing_search(
    basis: LerBasis,
    c_conj: NDArray[np.complex128],
    user_power_by_k: NDArray[np.float64],
    t_linear: float,
) -> int:
    """Return ``k_opt`` of the paper's decreasing search from ``k_init = r``.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    c_conj : ndarray, shape (r,)
        ``conj(B^H a_us)``.
    user_power_by_k : ndarray, shape (r + 1,)
        ``P_us(k)``, linear.
    t_linear : float
        Threshold ``t``, linear.
    """
    r = basis.rank
    n_blocks = basis.S_blocks.shape[0]
    limit = np.sqrt(t_linear * user_power_by_k)
    # tail_bound[k, g] = sum_{j >= k} |c_j| max_{q in g} |S[j, q]|
    tail_bound = np.zeros((r + 1, n_blocks))
    tail_bound[:r] = np.cumsum((np.abs(c_conj)[:, None] * basis.block_row_max)[::-1], axis=0)[::-1]
    tail_bound *= _BOUND_SLACK
    blocks = np.arange(n_blocks)
    evaluated_at = np.full(n_blocks, r)  # k_g: where block g's amplitudes are exact
    exact_max = np.zeros(n_blocks)  # M_g
    amplitudes: list[NDArray[np.complex128] | None] = [None] * n_blocks
    k = r  # every k' >= k is feasible
    while k > 0:
        # Bounds of every block for the candidate steps k' = 0 .. k-1.
        offset = exact_max - tail_bound[evaluated_at, blocks]
        bounds = tail_bound[:k] + offset
        undecided = np.flatnonzero((bounds > limit[:k, None]).any(axis=1))
        if undecided.size == 0:
            return 0
        step = int(undecided[-1])  # the highest step the bounds cannot prove feasible
        for g in np.flatnonzero(bounds[step] > limit[step]):
            rows = slice(step, int(evaluated_at[g]))
            update = c_conj[rows] @ basis.S_blocks[g, rows]
            previous = amplitudes[g]
            amplitudes[g] = update if previous is None else np.add(previous, update, out=previous)
            evaluated_at[g] = step
            exact_max[g] = max_abs(amplitudes[g])
            if exact_max[g] > limit[step]:
                return step + 1
        k = step
    return 0


def max_amplitude_by_k(basis: LerBasis, c_conj: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``max_q |amp_k[q]|`` for every ``k = 0..r`` (O(r Q), blocked)."""
    r = basis.rank
    out = np.zeros(r + 1)
    carry = np.zeros(basis.n_samples, dtype=np.complex128)
    for hi in range(r, 0, -_EXHAUSTIVE_BLOCK):
        lo = max(hi - _EXHAUSTIVE_BLOCK, 0)
        # Rows hi-1, hi-2, ..., lo accumulated onto the running sum.
        terms = c_conj[lo:hi, None] * basis.S[lo:hi]
        partial = np.cumsum(terms[::-1], axis=0)
        partial += carry
        out[lo:hi] = np.sqrt(np.max(partial.real**2 + partial.imag**2, axis=1))[::-1]
        carry = partial[-1]
    return out


def max_ler_power_by_k(basis: LerBasis, a_us: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``max_q |w_k^H a_q|^2`` for every ``k = 0..r`` (the paper's Fig. 3), linear."""
    c_conj, _, user_power_by_k = _projection(basis, a_us)
    amp = max_amplitude_by_k(basis, c_conj)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(user_power_by_k > 0, amp**2 / user_power_by_k, np.inf)


def solve(basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Solution:
    """Return DoSP's precoder for the user steering vector ``a_us`` and threshold ``t_linear``.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis (``k_init = r``).
    a_us : ndarray, shape (N,), complex128
        The user's unit-norm steering vector.
    t_linear : float
        Threshold ``t`` on ``|w^H a_q|^2``, linear (``10**(threshold_db/10)``).
    """
    c_conj, a_perp, user_power_by_k = _projection(basis, a_us)
    k = decreasing_search(basis, c_conj, user_power_by_k, t_linear)
    return Solution(
        weights=_weights(basis, a_us, c_conj, a_perp, k),
        k=k,
        orthogonal_rows=k,
        details={"k_init": basis.rank},
    )


def solve_exhaustive(basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Solution:
    """Return DoSP with the smallest feasible ``k`` over all ``k = 0..r`` (never worse).

    Same parameters as :func:`solve`. Costs O(r Q) instead of the search's
    O((r - k_opt) Q), about 10 ms on the paper's LER.
    """
    c_conj, a_perp, user_power_by_k = _projection(basis, a_us)
    feasible = max_amplitude_by_k(basis, c_conj) ** 2 <= t_linear * user_power_by_k
    k = int(np.argmax(feasible))  # k = r is always feasible, so some entry is True
    return Solution(
        weights=_weights(basis, a_us, c_conj, a_perp, k),
        k=k,
        orthogonal_rows=k,
        details={"k_init": basis.rank},
    )
