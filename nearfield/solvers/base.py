"""What every solver returns, and the exposure certificate every result passes.

A solver is a function ``solve(basis, a_us, t_linear) -> Solution``. The
registry (:mod:`nearfield.solvers`) never hands a raw :class:`Solution` out:
:func:`finalize` turns it into a :class:`Precoder` only after checking, from
``w`` itself, that the power on every LER sample stays below ``t``.

The certificate (:func:`certified_max_power`) is an upper bound of
``max_q |w^H a_q|^2`` over the LER samples, from the basis:

``|w^H a_q| <= |x[h:]^H S[h:, q]| + ||x[:h]|| + ||w|| * rho``

with ``x = B^H w``, ``rho = max_q ||a_q - B S[:, q]||`` (the stored tail
residual) and ``||S[:h, q]|| <= ||a_q|| = 1``. A solver whose ``w`` is
orthogonal to the first ``h`` basis vectors by construction (DoSP, with
``h = k``) declares ``h`` so that only rows ``h..r`` are evaluated; ``x[:h]``
is then rounding noise and the bound is tight to ~1e-15.

The maximum over ``q`` of the evaluated part is exact, found by branch and
bound over the basis' blocks of samples: blocks are evaluated in decreasing
order of their triangle-inequality bound until no remaining bound exceeds the
maximum found (on the paper's LER, 2 blocks of 20 for a typical DoSP ``w``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.units import linear_to_db

#: Weights are scaled this little further below the threshold, against rounding.
_SCALE_MARGIN = 1.0 - 1e-9
#: Block bounds are inflated by this much so that their rounding never prunes a maximum.
_BOUND_SLACK = 1.0 + 1e-12


def max_abs(values: NDArray[np.complex128]) -> float:
    """Return ``max |values|`` (0 for an empty array)."""
    if values.size == 0:
        return 0.0
    return float(np.sqrt(np.max(values.real**2 + values.imag**2)))


@dataclass(frozen=True, eq=False)
class Solution:
    """A solver's raw answer, before the exposure certificate.

    Attributes
    ----------
    weights : ndarray, shape (N,), complex128
        The paper's ``w`` (not its conjugate).
    k : int or None
        DoSP's number of basis vectors kept; None for other methods.
    orthogonal_rows : int
        ``h`` such that ``w`` is orthogonal to ``B[:, :h]`` by construction
        (0 when nothing is known); only makes the certificate cheaper.
    details : mapping
        Solver-specific figures (iterations, mu, ...), JSON-friendly.
    warnings : tuple of str
        Solver-specific warnings.
    """

    weights: NDArray[np.complex128]
    k: int | None = None
    orthogonal_rows: int = 0
    details: Mapping[str, float | int | str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Precoder:
    """A certified precoder.

    Attributes
    ----------
    weights : ndarray, shape (N,), complex128
        The paper's ``w``, ``||w|| <= 1``.
    method : str
        Registry name of the solver.
    user_power : float
        ``|w^H a_us|^2``, linear, relative to MRT (1 = 0 dB).
    max_ler_power : float
        Certified upper bound of ``max_q |w^H a_q|^2`` over the LER samples, linear.
    threshold : float
        The threshold ``t`` it was computed for, linear.
    k, rank : int or None
        DoSP's basis vectors kept and the basis rank (None for other methods).
    scale : float
        Factor the certificate applied to the solver's ``w`` (1 if none).
    details : mapping
        Solver-specific figures.
    warnings : tuple of str
        Human-readable warnings (user inside the LER, weights scaled, ...).
    """

    weights: NDArray[np.complex128]
    method: str
    user_power: float
    max_ler_power: float
    threshold: float
    k: int | None = None
    rank: int | None = None
    scale: float = 1.0
    details: Mapping[str, float | int | str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def user_power_db(self) -> float:
        """User power in dB relative to MRT."""
        return linear_to_db(self.user_power)

    @property
    def max_ler_power_db(self) -> float:
        """Certified max LER power in dB relative to MRT."""
        return linear_to_db(self.max_ler_power)

    @property
    def threshold_db(self) -> float:
        """Threshold in dB relative to MRT."""
        return linear_to_db(self.threshold)


SolverFunction = Callable[[LerBasis, NDArray[np.complex128], float], Solution]
#: ``solve_batch(basis, a_users (N, U), t_linear) -> list of U Solutions``.
BatchSolverFunction = Callable[[LerBasis, NDArray[np.complex128], float], list[Solution]]


def certified_max_power(
    basis: LerBasis, w: NDArray[np.complex128], orthogonal_rows: int = 0
) -> float:
    """Return an upper bound of ``max_q |w^H a_q|^2`` over the LER samples, linear.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    w : ndarray, shape (N,)
        Weights.
    orthogonal_rows : int
        ``h``: rows ``< h`` are bounded by ``||x[:h]||`` instead of evaluated.
    """
    h = min(max(int(orthogonal_rows), 0), basis.rank)
    x_conj = np.conj(w) @ basis.B  # (B^H w)^*, without copying B
    tail = x_conj[h:]
    tail_max = 0.0
    if tail.size:
        upper = (np.abs(tail) @ basis.block_row_max[h:]) * _BOUND_SLACK
        for g in np.argsort(-upper):
            if upper[g] <= tail_max:
                break
            tail_max = max(tail_max, max_abs(tail @ basis.S_blocks[g, h:]))
    head = float(np.linalg.norm(x_conj[:h])) if h else 0.0
    bound = tail_max + head + float(np.linalg.norm(w)) * basis.residual
    return bound * bound


def finalize(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    solution: Solution,
    t_linear: float,
    method: str,
) -> Precoder:
    """Return the certified :class:`Precoder` of a raw solution.

    What is returned when the solver's ``w`` fails the checks:

    - non-finite entries: the zero vector (no power anywhere), with a warning;
    - ``||w|| > 1``: ``w`` normalised to 1;
    - certified LER power above ``t``: ``w`` scaled by ``sqrt(t / bound)`` (the
      direction is kept, every power drops by the same factor), with a warning
      giving the factor. A returned ``w`` therefore always meets ``t`` on every
      sample, whatever the solver did.
    """
    w, warnings, scale = _checked_weights(basis, solution, method)
    bound = certified_max_power(basis, w, solution.orthogonal_rows)
    return _certified(basis, a_us, solution, w, warnings, scale, bound, t_linear, method)


def _checked_weights(
    basis: LerBasis, solution: Solution, method: str
) -> tuple[NDArray[np.complex128], list[str], float]:
    """Return ``(w, warnings, scale)``: the solver's ``w`` made finite and ``||w|| <= 1``."""
    w = np.asarray(solution.weights, dtype=np.complex128)
    warnings = list(solution.warnings)
    scale = 1.0
    if w.shape != (basis.n_elements,) or not np.all(np.isfinite(w)):
        warnings.append(f"{method} produced invalid weights; returning zero weights (no power)")
        w = np.zeros(basis.n_elements, dtype=np.complex128)
    norm = float(np.linalg.norm(w))
    if norm > 1.0:
        scale /= norm
        w = w / norm
    return w, warnings, scale


def _certified(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    solution: Solution,
    w: NDArray[np.complex128],
    warnings: list[str],
    scale: float,
    bound: float,
    t_linear: float,
    method: str,
) -> Precoder:
    """Return the :class:`Precoder` of checked weights ``w`` whose certified bound is ``bound``."""
    if bound > t_linear:
        factor = math.sqrt(t_linear / bound) * _SCALE_MARGIN
        w = w * factor
        scale *= factor
        bound *= factor * factor
        warnings.append(
            f"weights scaled by {factor:.6g} ({linear_to_db(factor * factor):.3f} dB) so that "
            f"the power on every LER sample stays below the threshold"
        )
    user_power = float(abs(np.vdot(w, a_us)) ** 2)
    if user_power <= t_linear:
        warnings.append(
            f"user power {linear_to_db(user_power):.2f} dB does not exceed the threshold "
            f"{linear_to_db(t_linear):.2f} dB: the user is inside the LER or where its steering "
            f"vector lies (almost) in the LER's dominant subspace"
        )
    return Precoder(
        weights=w,
        method=method,
        user_power=user_power,
        max_ler_power=bound,
        threshold=t_linear,
        k=solution.k,
        rank=basis.rank if solution.k is not None else None,
        scale=scale,
        details=dict(solution.details),
        warnings=tuple(warnings),
    )


def sorted_groups(keys: NDArray[np.intp], size: int) -> list[NDArray[np.intp]]:
    """Return the indices of ``keys`` sorted by key, cut into groups of ``size``.

    Batched code evaluates users with similar row ranges in one BLAS call:
    grouping them by their first row keeps the zero-padded rows few.
    """
    order = np.argsort(keys, kind="stable")
    return [order[start : start + size] for start in range(0, order.size, size)]


#: Users whose certificate blocks share one BLAS call.
_CERTIFICATE_GROUP = 32


def certified_max_power_many(
    basis: LerBasis, weights: NDArray[np.complex128], orthogonal_rows: NDArray[np.intp]
) -> NDArray[np.float64]:
    """Return :func:`certified_max_power` of every row of ``weights``, vectorised, linear.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    weights : ndarray, shape (U, N), complex128
        One ``w`` per row.
    orthogonal_rows : array_like of int, shape (U,)
        ``h`` of each ``w``.

    Notes
    -----
    The same bound, computed with matrix products over users: ``x = B^H w``
    for all rows at once, then the same branch and bound over blocks in
    lock-step rounds (round ``i`` evaluates each user's ``i``-th strongest
    block if its bound still exceeds the maximum found). Equal to the
    one-by-one value to rounding (~1e-15 relative).
    """
    r = basis.rank
    h = np.clip(np.asarray(orthogonal_rows, dtype=np.intp), 0, r)
    x_conj = np.conj(weights) @ basis.B  # (U, r)
    in_tail = np.arange(r)[None, :] >= h[:, None]
    tail = np.where(in_tail, x_conj, 0.0)
    head = np.sqrt(np.sum(np.where(in_tail, 0.0, x_conj.real**2 + x_conj.imag**2), axis=1))
    n_users = weights.shape[0]
    tail_max = np.zeros(n_users)
    if r:
        upper = (np.abs(tail) @ basis.block_row_max) * _BOUND_SLACK  # (U, G)
        order = np.argsort(-upper, axis=1)
        active = np.arange(n_users)
        for position in range(upper.shape[1]):
            block = order[active, position]
            go = upper[active, block] > tail_max[active]
            active, block = active[go], block[go]
            if not active.size:
                break
            for g in np.unique(block):
                users = active[block == g]
                for group in sorted_groups(h[users], _CERTIFICATE_GROUP):
                    members = users[group]
                    j0 = int(h[members].min())
                    amp = tail[members, j0:] @ basis.S_blocks[g, j0:]
                    peak = np.sqrt(np.max(amp.real**2 + amp.imag**2, axis=1))
                    tail_max[members] = np.maximum(tail_max[members], peak)
    norms = np.sqrt(np.sum(weights.real**2 + weights.imag**2, axis=1))
    bound = tail_max + head + norms * basis.residual
    return bound * bound


def finalize_many(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    solutions: Sequence[Solution],
    t_linear: float,
    method: str,
) -> list[Precoder]:
    """Return :func:`finalize` of every solution, with the certificate vectorised over users.

    Parameters
    ----------
    a_users : ndarray, shape (N, U), complex128
        The users' steering vectors, one per column, in the order of ``solutions``.

    Other parameters as :func:`finalize`; the semantics are its own, user by user.
    """
    if a_users.shape[1] != len(solutions):
        raise ValueError(f"{a_users.shape[1]} users but {len(solutions)} solutions")
    precoders: list[Precoder] = []
    for start in range(0, len(solutions), _FINALIZE_CHUNK):
        stop = start + _FINALIZE_CHUNK
        precoders.extend(
            _finalize_chunk(basis, a_users[:, start:stop], solutions[start:stop], t_linear, method)
        )
    return precoders


#: Users certified together by :func:`finalize_many` (bounds the memory of its copies).
_FINALIZE_CHUNK = 256


def _finalize_chunk(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    solutions: Sequence[Solution],
    t_linear: float,
    method: str,
) -> list[Precoder]:
    """Return :func:`finalize_many` of one chunk of users."""
    n = basis.n_elements
    shaped = [np.asarray(solution.weights) for solution in solutions]
    weights = np.zeros((len(solutions), n), dtype=np.complex128)
    fine = np.array([w.shape == (n,) for w in shaped])
    if fine.any():
        weights[fine] = np.stack([w for w, ok in zip(shaped, fine, strict=True) if ok])
    fine &= np.isfinite(weights).all(axis=1)
    # Finite rows of the right shape get finalize's normalisation here, vectorised; the
    # others (zero weights and a warning) go through _checked_weights itself.
    norms = np.sqrt(np.sum(weights.real**2 + weights.imag**2, axis=1))
    scales = np.where(fine & (norms > 1.0), 1.0 / np.where(norms > 0, norms, 1.0), 1.0)
    with np.errstate(invalid="ignore"):  # inf * 1 in a non-finite row, replaced just below
        weights *= scales[:, None]
    checked = [
        (weights[u], list(solution.warnings), float(scales[u]))
        if fine[u]
        else _checked_weights(basis, solution, method)
        for u, solution in enumerate(solutions)
    ]
    for u in np.flatnonzero(~fine):
        weights[u] = checked[u][0]
    rows = np.array([solution.orthogonal_rows for solution in solutions], dtype=np.intp)
    bounds = certified_max_power_many(basis, weights, rows)
    users = np.ascontiguousarray(a_users.T)
    return [
        _certified(basis, users[u], solution, w, notes, scale, float(bounds[u]), t_linear, method)
        for u, (solution, (w, notes, scale)) in enumerate(zip(solutions, checked, strict=True))
    ]
