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
from nearfield.solvers import dosp, rzf
from nearfield.solvers.base import Precoder, Solution, SolverFunction, finalize

SOLVERS: MappingProxyType[str, SolverFunction] = MappingProxyType(
    {
        "dosp": dosp.solve,
        "dosp-exhaustive": dosp.solve_exhaustive,
        "rzf": rzf.solve,
    }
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
    try:
        solver = SOLVERS[method]
    except KeyError:
        known = ", ".join(sorted(SOLVERS))
        raise KeyError(f"unknown method {method!r}; expected one of {known}") from None
    return finalize(basis, a_us, solver(basis, a_us, t_linear), t_linear, method)


def solve_many(
    method: str, basis: LerBasis, a_users: NDArray[np.complex128], t_linear: float
) -> list[Precoder]:
    """Return the certified precoders of ``method`` for many users at once, in order.

    Parameters
    ----------
    a_users : ndarray, shape (N, U), complex128
        The users' steering vectors, one per column.

    Other parameters as :func:`solve`. Each result equals ``solve(method, basis,
    a_users[:, u], t_linear)``.
    """
    return [solve(method, basis, a_users[:, u], t_linear) for u in range(a_users.shape[1])]


__all__ = ["SOLVERS", "Precoder", "Solution", "solve", "solve_many"]
