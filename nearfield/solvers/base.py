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
from collections.abc import Callable, Mapping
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
    bound = certified_max_power(basis, w, solution.orthogonal_rows)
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
