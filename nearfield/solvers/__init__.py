"""Solvers of problem P1, by name, each certified before it is returned.

``METHODS`` maps a method name to its :class:`~nearfield.solvers.method.Method`
(the solver and its facts, declared beside it); ``SOLVERS`` to its
``solve(basis, a_us, t_linear) -> Solution``;
:func:`solve` is the only way the rest of the product gets a precoder, and it
always passes the result through :func:`nearfield.solvers.base.finalize`.
``MULTIUSER_SOLVERS`` and :func:`solve_multiuser` do the same for K users served
at once (:mod:`nearfield.solvers.multiuser`), certified by
:func:`nearfield.solvers.multiuser_base.finalize_multiuser`.
"""

from __future__ import annotations

import itertools
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.cause import basis_ray_blocks, ray_samples
from nearfield.parallel import executor
from nearfield.solvers import auto, dosp, hardware, multiuser_base, optimal, rzf
from nearfield.solvers.base import (
    BatchSolution,
    BatchSolverFunction,
    Precoder,
    Solution,
    SolverFunction,
    finalize,
    finalize_batch,
    finalize_many,
)
from nearfield.solvers.bound import power_upper_bound
from nearfield.solvers.emitted import solve_emitted
from nearfield.solvers.method import Cost, Method
from nearfield.solvers.multiuser import MULTIUSER_METHODS, MULTIUSER_SOLVERS, solve_multiuser
from nearfield.solvers.multiuser_base import (
    MIN_SIR_DB,
    MultiPrecoder,
    MultiuserOptions,
)

#: The single-user methods by name, in the API's order: each one's facts beside its solver.
METHODS: MappingProxyType[str, Method] = MappingProxyType(
    {m.name: m for m in (dosp.METHOD, dosp.EXHAUSTIVE, rzf.METHOD, optimal.METHOD, auto.METHOD)}
)
SOLVERS: MappingProxyType[str, SolverFunction] = MappingProxyType(
    {name: m.solve for name, m in METHODS.items()}
)
#: Methods with a vectorised-over-users solver (rows in, :class:`BatchSolution` out).
BATCH_SOLVERS: MappingProxyType[str, BatchSolverFunction] = MappingProxyType(
    {name: m.solve_rows for name, m in METHODS.items() if m.solve_rows is not None}
)

#: Fewest users per thread worth a thread of their own in :func:`solve_many`: smaller parts
#: lose more to contention for the GIL than they gain (docs/performance.md, batches).
_MIN_USERS_PER_THREAD = 150
#: Fewest users solved together (matrix products over users); fewer are solved one by one.
MIN_BATCH_USERS = 8


def prepare(basis: LerBasis) -> None:
    """Build now what the solvers would otherwise build on their first call for ``basis``.

    The compiled kernels of the steering vector, DoSP and the certificate
    (compiled once per process, or loaded from numba's disk cache: one steering
    vector is computed; with hardware, one emitted answer) and ``B``'s orthonormality error (one
    ``r x r`` Gram matrix), the compressed ``S`` of RZF's passes and of the certificate of
    weights on every row (:mod:`nearfield.solvers.tiles`: 0.5 s and 3.5 MB on the paper's
    LER), auto's sample-major complex64 copy of ``S`` (12.5 MB) and the multi-user
    certificate's column norms of ``S`` (r + 1 floats), and the answers'
    compiled ray test of a weak user's cause: a server calls this when it loads
    a basis, so that no request pays for it.
    """
    basis.steering_vector(np.ones(3))
    # The answers' weak-user cause (nearfield.cause): its compiled ray test, and the blocks
    # of samples it skips by, once.
    ray_samples(basis.elements_wl, basis.points_wl, basis.points_wl[0] + 1.0, 1.0,
                basis_ray_blocks(basis))  # fmt: skip
    # And the weak user's bound (nearfield.solvers.bound): its compiled minimisation.
    power_upper_bound(basis, basis.steering_vector(basis.points_wl[0]), 1e-8)
    if basis.radio.hardware is not None:
        hardware.prepare(basis)
        # The hardware path's compiled kernels (DoSP's design, the quantiser, the codes'
        # certificate), compiled or loaded from numba's cache now: a request's compute time
        # (which the cost model learns from) must not include it. The user is the LER's
        # first sample, whose steering vector the basis was built from (finite).
        a_us = basis.steering_vector(basis.points_wl[0])
        solve_emitted(dosp.design, basis, a_us, 1e-8, "dosp")
    dosp.prepare(basis)
    rzf.prepare(basis)
    auto.prepare(basis)
    multiuser_base.head_column_norms(basis)


def solve(method: str, basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Precoder:
    """Return the certified precoder of ``method`` for the user steering vector ``a_us``.

    Parameters
    ----------
    method : str
        A key of :data:`SOLVERS`.
    basis : LerBasis
        The LER's basis.
    a_us : ndarray, shape (N,), complex128
        The user's steering vector (internal: ``basis.steering_vector``).
    t_linear : float
        Threshold ``t``, internal, linear, > 0 (with a band, on the whole band:
        the solver is given :meth:`~nearfield.basis.LerBasis.node_threshold`).

    Raises
    ------
    KeyError
        If ``method`` is not a registered solver.
    """
    info = _method(method)
    if basis.radio.hardware is not None:
        design = info.design or info.solve
        return solve_emitted(design, basis, a_us, t_linear, method, info.weak_user)
    solution = info.solve(basis, a_us, basis.node_threshold(t_linear))
    return finalize(basis, a_us, solution, t_linear, method, info.weak_user)


def _method(method: str) -> Method:
    """Return ``METHODS[method]``, or raise KeyError naming the known methods."""
    try:
        return METHODS[method]
    except KeyError:
        known = ", ".join(sorted(METHODS))
        raise KeyError(f"unknown method {method!r}; expected one of {known}") from None


def solve_many(
    method: str,
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    t_linear: float,
    threads: int = 1,
) -> list[Precoder]:
    """Return the certified precoders of ``method`` for many users at once, in order.

    Parameters
    ----------
    a_users : ndarray, shape (N, U), complex128
        The users' steering vectors, one per column (F-ordered is fastest:
        ``steering_matrix(..., order="F")``).
    threads : int
        Threads sharing the users: for a batch method each solves and certifies
        a contiguous part, for the others each solves users one at a time
        (numpy releases the GIL in the heavy loops). Meant for one BLAS thread
        per thread; the result does not depend on it.

    Other parameters as :func:`solve`. Each result equals ``solve(method, basis,
    a_users[:, u], t_linear)``: methods in :data:`BATCH_SOLVERS` (DoSP) solve
    all users at once (from :data:`MIN_BATCH_USERS`) with the same ``k`` and ``w``
    to rounding, and the certificate runs over users
    (:func:`nearfield.solvers.base.finalize_batch`, same semantics).
    """
    info = _method(method)
    if a_users.ndim != 2 or a_users.shape[0] != basis.n_elements:
        raise ValueError(f"a_users must have shape (N={basis.n_elements}, U), got {a_users.shape}")
    # Hardware: each user's codes are designed on their own. A few users: the products over
    # users do not pay for their set-up (1.0-1.2x one by one for 5 users on the test
    # scenarios' small LERs, 0.4-0.9x from 40; bench.batch_scenarios).
    if basis.radio.hardware is not None or a_users.shape[1] < MIN_BATCH_USERS:
        return [solve(method, basis, a_users[:, u], t_linear) for u in range(a_users.shape[1])]
    solver, batch = info.solve, info.solve_rows
    t_nodes = basis.node_threshold(t_linear)
    if batch is None:

        def one(u: int) -> Solution:
            return solver(basis, a_users[:, u], t_nodes)

        users = range(a_users.shape[1])
        workers = max(min(int(threads), len(users)), 1)
        solutions = list(executor(workers).map(one, users) if workers > 1 else map(one, users))
        return finalize_many(basis, a_users, solutions, t_linear, method, info.weak_user)
    rows = np.ascontiguousarray(np.asarray(a_users, dtype=np.complex128).T)

    def run(part: NDArray[np.complex128]) -> list[Precoder]:
        raw = batch(basis, part, t_nodes)
        return finalize_batch(
            basis, part, raw, t_linear, method, overwrite=True, weak_user=info.weak_user
        )

    parts = max(min(int(threads), rows.shape[0] // _MIN_USERS_PER_THREAD), 1)
    if parts == 1:
        return run(rows)
    bounds = np.linspace(0, rows.shape[0], parts + 1).astype(int)
    pieces = [rows[lo:hi] for lo, hi in itertools.pairwise(bounds)]
    return [p for done in executor(parts).map(run, pieces) for p in done]


__all__ = [
    "BATCH_SOLVERS",
    "METHODS",
    "MIN_SIR_DB",
    "MULTIUSER_METHODS",
    "MULTIUSER_SOLVERS",
    "SOLVERS",
    "BatchSolution",
    "Cost",
    "Method",
    "MultiPrecoder",
    "MultiuserOptions",
    "Precoder",
    "Solution",
    "prepare",
    "solve",
    "solve_many",
    "solve_multiuser",
]
