"""The exact max-min zero-forcing precoder of K users, by Clarabel: the multi-user reference.

Problem (no truncation, no fixed directions): over all ``w_1 .. w_K`` with
``w_j^H a_k = 0`` for ``j != k``,

    maximise    min_k Re(w_k^H a_k)
    subject to  sum_k |w_k^H a_q|^2 <= L^2   on every constraint column q,
                sum_k ||w_k||^2 <= 1,

``L = sqrt(t) - rho`` (less 1e-9 relative) with ``rho`` the basis' tail
residual, so that the exposure certificate holds without scaling. Its
optimum bounds what any zero-forcing method (``dosp-zf`` among them) can give
the weakest served user.

Reduction. Every constraint sees ``w_k`` only through ``B^H w_k`` (the LER
columns, to the tail residual) and ``w_k^H a_j``: the part of ``w_k`` outside
``span(B) + span((I - B B^H) H)`` only costs power. So ``w_k = B x_k + U
y_k`` with ``U`` an orthonormal basis of ``(I - B B^H) H`` (``N x m``, ``m <=
K``): ``K (r + m)`` complex unknowns, one second-order cone of dimension
``2K + 1`` per sample, a power cone, ``K`` linear inequalities and ``2K (K - 1)``
real equalities. Clarabel (interior point, sparse LDL) solves it; on the
paper's LER two users take about 200 s (21 iterations) and reach 49.80 % of
MRT each, against 49.61 % for ``dosp-zf`` in about a millisecond: this is a
reference for tests and benchmarks, not a real-time method.

The users are those :func:`nearfield.solvers.multiuser.served_users` keeps
(the others get a zero stream), so its figures compare with ``dosp-zf``'s.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.solvers.multiuser import _gram_outside, _users, served_users
from nearfield.solvers.multiuser_base import MultiSolution, MultiuserOptions

#: The amplitude limit is this much (relative) below sqrt(t) - rho, against rounding.
_LIMIT_MARGIN = 1e-9
#: Singular values of (I - B B^H) H below this (relative) add no direction to the reduction.
_RANK_FLOOR = 1e-12


def _clarabel_data(
    S: NDArray[np.complex128], F: NDArray[np.complex128], r: int, limit: float
) -> tuple[scipy.sparse.csc_matrix, NDArray[np.float64], list[object]]:
    """Return Clarabel's ``(A, b, cones)``, slack ``b - A z`` in the cones.

    ``z = (Re z_1, Im z_1, ..., Re z_K, Im z_K, s)`` with ``z_k = (x_k, y_k)``
    (``d = r + m`` complex entries each) and ``F = (c; U^H H)`` (``d x K``),
    so that ``w_k^H a_j = z_k^H F[:, j]``.
    """
    import clarabel  # only the reference needs it

    d, n_users = F.shape
    n_q = S.shape[1]
    n = 2 * d * n_users + 1
    blocks = []
    b: list[NDArray[np.float64]] = []
    cones: list[object] = []

    def gain_rows(f: NDArray[np.complex128], k: int) -> tuple[NDArray, NDArray]:
        """Rows giving ``Re`` and ``Im`` of ``z_k^H f``."""
        re, im = np.zeros(n), np.zeros(n)
        base = 2 * d * k
        re[base : base + d], re[base + d : base + 2 * d] = f.real, f.imag
        im[base : base + d], im[base + d : base + 2 * d] = f.imag, -f.real
        return re, im

    # s - Re(z_k^H f_k) <= 0: slack = Re(.) - s >= 0.
    user = np.zeros((n_users, n))
    for k in range(n_users):
        user[k] = -gain_rows(F[:, k], k)[0]
        user[k, -1] = 1.0
    blocks.append(scipy.sparse.csr_matrix(user))
    b.append(np.zeros(n_users))
    cones.append(clarabel.NonnegativeConeT(n_users))
    # Zero forcing: z_k^H f_j = 0, j != k (real and imaginary parts).
    if n_users > 1:
        zf = [row for k in range(n_users) for j in range(n_users) if j != k
              for row in gain_rows(F[:, j], k)]  # fmt: skip
        blocks.append(scipy.sparse.csr_matrix(np.array(zf)))
        b.append(np.zeros(len(zf)))
        cones.append(clarabel.ZeroConeT(len(zf)))
    # One cone per sample: (L, Re(x_k^H s_q), Im(x_k^H s_q) for each k).
    width = 2 * n_users + 1
    s_re, s_im = S.real.T, S.imag.T  # (Q, r)
    rows, cols, data = [], [], []
    sample_rows = np.arange(n_q)[:, None] * width
    for k in range(n_users):
        base = 2 * d * k
        x_re = base + np.arange(r)[None, :]
        x_im = base + d + np.arange(r)[None, :]
        for part, (with_re, with_im) in enumerate(((s_re, s_im), (s_im, -s_re))):
            row = np.broadcast_to(sample_rows + 1 + 2 * k + part, (n_q, r))
            rows += [row.ravel(), row.ravel()]
            cols += [
                np.broadcast_to(x_re, (n_q, r)).ravel(),
                np.broadcast_to(x_im, (n_q, r)).ravel(),
            ]
            data += [-with_re.ravel(), -with_im.ravel()]
    blocks.append(
        scipy.sparse.csr_matrix(
            (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
            shape=(n_q * width, n),
        )
    )
    b_ler = np.zeros(n_q * width)
    b_ler[::width] = limit
    b.append(b_ler)
    cones += [clarabel.SecondOrderConeT(width)] * n_q
    # Total power: (1, z without s) in the cone of dimension n.
    power = scipy.sparse.vstack(
        [scipy.sparse.csr_matrix((1, n)),
         scipy.sparse.hstack([-scipy.sparse.identity(n - 1), scipy.sparse.csr_matrix((n - 1, 1))])]
    )  # fmt: skip
    blocks.append(power)
    b_power = np.zeros(n)
    b_power[0] = 1.0
    b.append(b_power)
    cones.append(clarabel.SecondOrderConeT(n))
    return scipy.sparse.vstack(blocks).tocsc(), np.concatenate(b), cones


def solve_zf_optimum(
    basis: LerBasis,
    a_users: NDArray[np.complex128],
    t_linear: float,
    options: MultiuserOptions | None = None,
    *,
    tol: float = 1e-8,
    verbose: bool = False,
) -> MultiSolution:
    """Return the max-min optimum over all zero-forcing precoders of the served users.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    a_users : ndarray, shape (N, K), complex128
        The users' steering vectors, one per column.
    t_linear : float
        Threshold on the summed LER power, linear, in (0, 1].
    options : MultiuserOptions, optional
        ``min_zf_gain`` (which users are served, as for ``dosp-zf``).
    tol : float
        Clarabel's ``tol_gap_abs``, ``tol_gap_rel`` and ``tol_feas``.
    verbose : bool
        Print Clarabel's iteration log.

    Returns
    -------
    MultiSolution
        ``details``: ``iterations``, ``status``, ``solve_time_s`` (Clarabel's),
        ``setup_time_s``, ``reduced_unknowns`` (complex).
    """
    import clarabel

    start = time.perf_counter()
    options = options or MultiuserOptions()
    users = _users(basis, a_users)
    n_users = users.H.shape[1]
    gram_perp = _gram_outside(basis, users)
    served, warnings = served_users(gram_perp, users.power_mrt, options.min_zf_gain)
    idx = np.flatnonzero(served)
    weights = np.zeros((n_users, basis.n_elements), dtype=np.complex128)
    if not idx.size:
        return MultiSolution(weights, tuple(served.tolist()), warnings=tuple(warnings))
    H, c = users.H[:, idx], users.c[:, idx]
    outside = H - basis.B @ c
    U, sigma, _ = np.linalg.svd(outside, full_matrices=False)
    m = int(np.count_nonzero(sigma > _RANK_FLOOR * max(float(sigma[0]), 1e-300)))
    U = U[:, :m]
    F = np.vstack([c, np.conj(U.T) @ H])  # (d, K): w_k^H a_j = z_k^H F[:, j]
    r, d = basis.rank, basis.rank + m
    root = math.sqrt(t_linear) * (1.0 - _LIMIT_MARGIN)
    limit = max(root - basis.residual, 0.5 * root)
    A, b, cones = _clarabel_data(basis.S, F, r, limit)
    n = A.shape[1]
    q = np.zeros(n)
    q[-1] = -1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = verbose
    settings.direct_solve_method = "faer"
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    solver = clarabel.DefaultSolver(scipy.sparse.csc_matrix((n, n)), q, A, b, cones, settings)
    setup_s = time.perf_counter() - start
    result = solver.solve()
    z = np.asarray(result.x, dtype=np.float64)
    X = np.empty((idx.size, r), dtype=np.complex128)
    Y = np.empty((idx.size, m), dtype=np.complex128)
    for k in range(idx.size):
        zk = z[2 * d * k : 2 * d * k + d] + 1j * z[2 * d * k + d : 2 * d * (k + 1)]
        X[k], Y[k] = zk[:r], zk[r:]
    # Solver tolerances: scale onto the limits, checked on every sample.
    amplitudes = np.conj(X) @ basis.S
    leak = float(np.max(np.sum(amplitudes.real**2 + amplitudes.imag**2, axis=0)))
    total = float(np.sum(np.abs(X) ** 2) + np.sum(np.abs(Y) ** 2))
    factor = min(1.0, limit / math.sqrt(leak) if leak > 0 else 1.0, 1.0 / math.sqrt(total))
    weights[idx] = factor * (X @ basis.B.T + Y @ U.T)
    status = str(result.status)
    if status != "Solved":
        warnings.append(f"Clarabel stopped with status {status}")
    return MultiSolution(
        weights=weights,
        served=tuple(served.tolist()),
        details={
            "iterations": int(result.iterations),
            "status": status,
            "solve_time_s": float(result.solve_time),
            "setup_time_s": setup_s,
            "reduced_unknowns": int(idx.size * d),
        },
        warnings=tuple(warnings),
    )
