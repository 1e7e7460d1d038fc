"""What every multi-user solver returns, and the exposure certificate of K streams at once.

A multi-user solver is a function ``solve(basis, a_users, t_linear, options)
-> MultiSolution`` for ``K`` users whose steering vectors are the columns of
``a_users``. The registry (:mod:`nearfield.solvers.multiuser`) hands out only
:class:`MultiPrecoder`\\ s, made by :func:`finalize_multiuser` from the
returned weights themselves.

The streams add in power: the exposure at LER sample ``q`` is
``P(q) = sum_k |w_k^H a_q|^2``. The certificate (:func:`certified_max_power_sum`)
bounds it from the basis exactly as the single-user one does
(:func:`nearfield.solvers.base.certified_max_power`), stream by stream:
``|w_k^H a_q| <= |x_k[h:]^H S[h:, q]| + beta_k`` with ``x_k = B^H w_k`` and
``beta_k = ||x_k[:h]|| max_q ||S[:h, q]|| + ||w_k|| rho`` (``rho`` the basis'
tail residual), so that by Minkowski's inequality

``P(q) <= (||amp_q|| + ||beta||)^2``, ``amp_q = (x_k[h:]^H S[h:, q])_k``.

The maximum of ``||amp_q||`` over the samples is exact, found by branch and
bound over the basis' blocks of samples (the bound of block ``g`` is
``sqrt(sum_k (sum_j |x_kj| max_{q in g} |S[j, q]|)^2)``). With a band, the columns
are every sample at every node of the band and the bound on ``sqrt(P)`` is
carried to the whole band as for one user (docs/wideband.md), with
``sqrt(sum_k ||w_k||^2)`` in place of ``||w||``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.solvers.base import head_column_norms, max_abs, row_norms_squared
from nearfield.solvers.kernels import BOUND_SLACK
from nearfield.units import linear_to_db

#: Weights are scaled this little further below the threshold, against rounding
#: (as the single-user certificate does).
SCALE_MARGIN = 1.0 - 1e-9
#: Default ``min_zf_gain``: a user keeps less than this fraction of its MRT power once the
#: LER's whole dominant subspace and the other users are nulled -> not served.
MIN_ZF_GAIN = 1e-2
#: Default ``min_sir_db`` of ``dosp-rzf``.
MIN_SIR_DB = 20.0


@dataclass(frozen=True)
class MultiuserOptions:
    """Options of the multi-user solvers.

    Attributes
    ----------
    min_zf_gain : float
        A user is served only if its zero-forcing gain with the LER's whole
        dominant subspace nulled (the power it would get, as a fraction of
        ``||a_k||^2``, MRT's, from a unit-norm ``w`` orthogonal to ``B`` and to
        the other served users' steering vectors) is at least this, linear
        (default 1e-2, -20 dB). Below it the user lies (almost) in the
        LER's subspace (inside the LER or in its shadow) or in the span of
        the other users (at the same spot, or too close to be separated by
        the array): serving it would bring every user's power down to at
        most its gain.
    min_sir_db : float
        ``dosp-rzf`` only: every served user's power is at least this much
        above the interference it receives, dB (default 20).
    """

    min_zf_gain: float = MIN_ZF_GAIN
    min_sir_db: float = MIN_SIR_DB

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_zf_gain) and 0.0 < self.min_zf_gain <= 1.0):
            raise ValueError(f"min_zf_gain must be in (0, 1], got {self.min_zf_gain!r}")
        if not (math.isfinite(self.min_sir_db) and self.min_sir_db >= 0.0):
            raise ValueError(f"min_sir_db must be finite and >= 0, got {self.min_sir_db!r}")


@dataclass(frozen=True, eq=False)
class MultiSolution:
    """A multi-user solver's raw answer, before the exposure certificate.

    Attributes
    ----------
    weights : ndarray, shape (K, N), complex128
        Row ``k`` is user ``k``'s ``w_k`` (the paper's ``w``, not its
        conjugate); a zero row for a user that is not served.
    served : tuple of bool
        Whether each user got a stream.
    k : int or None
        The common truncation (basis vectors nulled) of the DoSP methods;
        None for other methods.
    orthogonal_rows : int
        ``h`` such that every ``w_k`` is orthogonal to ``B[:, :h]`` by
        construction (0 when nothing is known); only makes the certificate cheaper.
    details : mapping
        Solver-specific figures, JSON-friendly.
    warnings : tuple of str
        Solver-specific warnings (users not served, and why).
    """

    weights: NDArray[np.complex128]
    served: tuple[bool, ...]
    k: int | None = None
    orthogonal_rows: int = 0
    details: Mapping[str, float | int | str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class MultiPrecoder:
    """Certified precoders of K users served at once.

    Attributes
    ----------
    weights : ndarray, shape (K, N), complex128
        Row ``k`` is user ``k``'s ``w_k``; ``sum_k ||w_k||^2 <= 1``.
    method : str
        Registry name of the solver.
    user_power : ndarray, shape (K,)
        ``|w_k^H a_k|^2``, linear (relative to MRT for the paper's model).
    interference : ndarray, shape (K,)
        ``sum_{j != k} |w_j^H a_k|^2``: what the other streams deliver to user ``k``, linear.
    max_ler_power : float
        Certified upper bound of ``max_q sum_k |w_k^H a_q|^2`` over the LER samples, linear.
    threshold : float
        The threshold ``t`` it was computed for, linear.
    served : tuple of bool
        Whether each user got a stream.
    k, rank : int or None
        The common truncation of the DoSP methods and the basis rank (None otherwise).
    scale : float
        Factor the certificate applied to every stream (1 if none).
    details : mapping
        Solver-specific figures.
    warnings : tuple of str
        Human-readable warnings.
    """

    weights: NDArray[np.complex128]
    method: str
    user_power: NDArray[np.float64]
    interference: NDArray[np.float64]
    max_ler_power: float
    threshold: float
    served: tuple[bool, ...]
    k: int | None = None
    rank: int | None = None
    scale: float = 1.0
    details: Mapping[str, float | int | str] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def user_power_db(self) -> list[float]:
        """Each user's power, dB (relative to MRT; -300 for no power)."""
        return [linear_to_db(float(p)) for p in self.user_power]

    @property
    def interference_db(self) -> list[float]:
        """The interference each user receives, dB (-300 for none)."""
        return [linear_to_db(float(p)) for p in self.interference]

    @property
    def max_ler_power_db(self) -> float:
        """Certified max summed LER power, dB."""
        return linear_to_db(self.max_ler_power)

    @property
    def threshold_db(self) -> float:
        """Threshold, dB."""
        return linear_to_db(self.threshold)

    @property
    def total_power(self) -> float:
        """``sum_k ||w_k||^2``, the total transmit power (<= 1)."""
        return float(np.sum(row_norms_squared(self.weights)))


#: ``solve(basis, a_users (N, K), t_linear, options) -> MultiSolution``.
MultiSolverFunction = Callable[
    [LerBasis, NDArray[np.complex128], float, MultiuserOptions], MultiSolution
]


def certified_max_power_sum(
    basis: LerBasis, weights: NDArray[np.complex128], orthogonal_rows: int = 0
) -> float:
    """Return an upper bound of ``max_q sum_k |w_k^H a_q|^2`` over the LER samples, linear.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    weights : ndarray, shape (K, N), complex128
        One ``w_k`` per row.
    orthogonal_rows : int
        ``h``: rows ``< h`` of every ``B^H w_k`` are bounded instead of evaluated.
    """
    r = basis.rank
    h = min(max(int(orthogonal_rows), 0), r)
    x_conj = np.conj(weights @ basis.B_conj)  # (K, r): row k is (B^H w_k)^*
    tail = x_conj[:, h:]
    tail_max = 0.0
    if tail.size:
        per_user = np.abs(tail) @ basis.block_row_max[h:]  # (K, G)
        upper = np.sqrt(np.sum(per_user**2, axis=0)) * BOUND_SLACK
        for g in np.argsort(-upper):
            if upper[g] <= tail_max:
                break
            amp = tail @ basis.S_blocks[g, h:]  # (K, block)
            tail_max = max(tail_max, math.sqrt(max_abs(np.sum(amp.real**2 + amp.imag**2, 0))))
    head = np.sqrt(np.sum(x_conj[:, :h].real ** 2 + x_conj[:, :h].imag ** 2, axis=1))
    norms2 = row_norms_squared(weights)
    beta = head * head_column_norms(basis)[h] + np.sqrt(norms2) * basis.residual
    # With a band: the amplitude vector (w_k^H a(q, f))_k is, frequency by frequency, within
    # ||(w_k)|| E_m of a vector polynomial, bounded by kappa_m times its norm at the nodes (each
    # unit direction's real part is a real polynomial): the single-user bound on the norm.
    bound = basis.band_amplitude(tail_max + float(np.linalg.norm(beta)), math.sqrt(norms2.sum()))
    return bound * bound


def finalize_multiuser(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    solution: MultiSolution,
    t_linear: float,
    method: str,
) -> MultiPrecoder:
    """Return the certified :class:`MultiPrecoder` of a raw multi-user solution.

    What is returned when the solver's weights fail the checks:

    - wrong shape or non-finite entries: zero weights for every user, with a warning;
    - ``sum_k ||w_k||^2 > 1``: every ``w_k`` scaled by the same factor to make it 1;
    - certified summed LER power above ``t``: every ``w_k`` scaled by
      ``sqrt(t / bound)`` (directions kept, every power and the interference
      lowered by the same factor), with a warning giving the factor.

    Parameters
    ----------
    a_users : ndarray, shape (N, K), complex128
        The users' steering vectors, one per column, in the order of the weights' rows.

    Other parameters as :func:`nearfield.solvers.base.finalize`.
    """
    n_users = a_users.shape[1]
    w = np.asarray(solution.weights, dtype=np.complex128)
    warnings = list(solution.warnings)
    served = tuple(bool(s) for s in solution.served)
    scale = 1.0
    if w.shape != (n_users, basis.n_elements) or not np.all(np.isfinite(w)):
        warnings.append(f"{method} produced invalid weights; returning zero weights (no power)")
        w = np.zeros((n_users, basis.n_elements), dtype=np.complex128)
        served = (False,) * n_users
    total = float(np.sum(row_norms_squared(w)))
    if total > 1.0:
        scale = 1.0 / math.sqrt(total)
        w = w * scale
    bound = certified_max_power_sum(basis, w, solution.orthogonal_rows)
    if bound > t_linear:
        factor = math.sqrt(t_linear / bound) * SCALE_MARGIN
        w = w * factor
        scale *= factor
        bound *= factor * factor
        warnings.append(
            f"weights scaled by {factor:.6g} ({linear_to_db(factor * factor):.3f} dB) so that "
            f"the summed power on every LER sample stays below the threshold"
        )
    received = np.abs(np.conj(w) @ a_users) ** 2  # [j, k] = |w_j^H a_k|^2
    user_power = np.diag(received).copy()
    np.fill_diagonal(received, 0.0)
    interference = received.sum(axis=0)  # summed without the user's own power: no cancellation
    for u in np.flatnonzero(np.asarray(served) & (user_power <= t_linear)).tolist():
        warnings.append(
            f"user {u}: power {linear_to_db(float(user_power[u])):.2f} dB does not exceed the "
            f"threshold {linear_to_db(t_linear):.2f} dB"
        )
    return MultiPrecoder(
        weights=w,
        method=method,
        user_power=user_power,
        interference=interference,
        max_ler_power=bound,
        threshold=t_linear,
        served=served,
        k=solution.k,
        rank=basis.rank if solution.k is not None else None,
        scale=scale,
        details=dict(solution.details),
        warnings=tuple(warnings),
    )
