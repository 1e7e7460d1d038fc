"""Solvers of problem P1, by name, each certified before it is returned.

``SOLVERS`` maps a method name to ``solve(basis, a_us, t_linear) -> Solution``;
:func:`solve` is the only way the rest of the product gets a precoder, and it
always passes the result through :func:`nearfield.solvers.base.finalize`.
"""

from __future__ import annotations

from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.solvers import dosp, optimal, rzf
from nearfield.solvers.base import (
    BatchSolverFunction,
    Precoder,
    Solution,
    SolverFunction,
    finalize,
    finalize_many,
)

SOLVERS: MappingProxyType[str, SolverFunction] = MappingProxyType(
    {
        "dosp": dosp.solve,
        "dosp-exhaustive": dosp.solve_exhaustive,
        "rzf": rzf.solve,
        "optimal": optimal.solve,
    }
)

#: Methods with a vectorised-over-users solver, used by :func:`solve_many`.
BATCH_SOLVERS: MappingProxyType[str, BatchSolverFunction] = MappingProxyType(
    {"dosp": dosp.solve_batch}
)


def solve(method: str, basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Precoder:
    """Return the certified precoder of ``method`` for the user steering vector ``a_us``.

    Parameters
    ----------
    method : str
        A key of :data:`SOLVERS`.
    basis : LerBasis
        The LER's basis.
    a_us : ndarray, shape (N,), complex128
        The user's unit-norm steering vector.
    t_linear : float
        Threshold ``t``, linear, in (0, 1].

    Raises
    ------
    KeyError
        If ``method`` is not a registered solver.
    """
    solver = _solver(method)
    return finalize(basis, a_us, solver(basis, a_us, t_linear), t_linear, method)


def _solver(method: str) -> SolverFunction:
    """Return ``SOLVERS[method]``, or raise KeyError naming the known methods."""
    try:
        return SOLVERS[method]
    except KeyError:
        known = ", ".join(sorted(SOLVERS))
        raise KeyError(f"unknown method {method!r}; expected one of {known}") from None


def solve_many(
    method: str, basis: LerBasis, a_users: NDArray[np.complex128], t_linear: float
) -> list[Precoder]:
    """Return the certified precoders of ``method`` for many users at once, in order.

    Parameters
    ----------
    a_users : ndarray, shape (N, U), complex128
        The users' steering vectors, one per column.

    Other parameters as :func:`solve`. Each result equals ``solve(method, basis,
    a_users[:, u], t_linear)``: methods in :data:`BATCH_SOLVERS` (DoSP) solve
    all users at once with the same ``k`` and ``w`` to rounding, and the
    certificate runs vectorised over users
    (:func:`nearfield.solvers.base.finalize_many`, same semantics).
    """
    solver = _solver(method)
    batch = BATCH_SOLVERS.get(method)
    if batch is not None:
        solutions = batch(basis, a_users, t_linear)
    else:
        solutions = [solver(basis, a_users[:, u], t_linear) for u in range(a_users.shape[1])]
    return finalize_many(basis, a_users, solutions, t_linear, method)


__all__ = ["BATCH_SOLVERS", "SOLVERS", "Precoder", "Solution", "solve", "solve_many"]
