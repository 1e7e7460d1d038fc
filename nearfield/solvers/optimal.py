"""The exact optimum of problem P2, solved in the basis subspace.

P2 (the paper's convex form of P1): maximise ``Re(w^H a_us)`` subject to
``|w^H a_q| <= sqrt(t)`` on every LER sample ``q`` and ``||w|| <= 1``.

The reduced problem
-------------------
Every constraint sees ``w`` only through ``B^H w`` (the tail of ``A`` below
``sigma_th`` is numerically nil: ``basis.residual``), so the optimum is
``w = B x + alpha u`` with ``c = B^H a_us``, ``u`` the unit vector along
``a_us - B c``, ``beta = ||a_us - B c||`` and ``alpha >= 0``:

    maximise    Re(c^H x) + beta alpha
    subject to  |x^H S[:, q]| <= L      for q = 1..Q,
                ||x||^2 + alpha^2 <= 1,

an SOCP in the ``n = 2r + 1`` real variables ``z = (Re x, Im x, alpha)`` with
``Q`` second-order cones of dimension 3, ``(1, Re(x^H s_q) / L, Im(x^H s_q) /
L)``, and one of dimension ``n + 1``, ``(1, z)``. The amplitude limit is ``L =
sqrt(t) - rho`` (less 1e-12, relative and absolute) with ``rho`` the basis'
tail residual: the exposure certificate adds ``||w|| rho`` to every sample's
amplitude, so with this ``L`` the certified ``w`` needs no scaling (on the
paper's LER ``rho / sqrt(t) = 1.7e-6``: the same loss the certificate's
scaling would cost). P2's ``Im(w^H a_us) = 0`` is not imposed: the
maximisation makes ``w^H a_us = c^H x + beta alpha`` real by itself.

Two solvers of it:

- :func:`solve` (registered as ``"optimal"``): a dense primal-dual
  interior-point method with Nesterov-Todd scaling and Mehrotra's
  predictor-corrector. ``z = 0`` is strictly feasible (every cone interior),
  so it starts there and every primal iterate stays feasible; the dual
  starts feasible too, ``y = (1e-5 e, (10, -g))``; primal and dual steps are
  taken separately (0.99 of the way to the boundary). Each iteration factors
  the Schur complement ``H = G^T W^-2 G`` (``n x n``) once. A 3-cone's first
  row of ``G`` is zero, so its ``W^-2`` enters only through the 2 x 2 block
  ``(I + kappa v v^T) / eta^2`` and ``H`` is the real form of two complex
  rank-Q products, ``S D S^H`` (``herk``) and ``S E S^T`` (``syrk``), about 2
  GFLOP. They are formed in mixed precision: the cones of large weight (near
  active; at most a few thousand, usually a few hundred) in complex128, the
  bulk in complex64, half the cost. That ``H`` is only the preconditioner:
  each Newton system is solved by conjugate gradients on the exact float64
  operator (two O(rQ) products per step; one step usually suffices), and a
  factorisation that leaves CG short of its tolerance is redone in double
  precision for the remaining iterations.
- :func:`solve_clarabel`: the same reduced problem handed to Clarabel's
  direct Python API (sparse CSC data, the same cones): the reference.

On the paper's scenario (r = 152, Q = 10201) :func:`solve` takes 21
iterations, 1.2-1.5 s on one core of a shared 2-core machine, about 20x
faster than Clarabel (faer) on the same problem, 28 s (``python -m
bench.optimal``), and reaches 99.295 % of MRT, the same to 5e-11.

Stopping rule and feasibility tolerance
---------------------------------------
Primal iterates
are feasible and dual iterates give a certified upper bound on the user
amplitude; the solver stops at a relative gap of ``gap_tol`` (1e-9) and
returns a ``w`` that meets the limit on all Q samples exactly (no tolerance).
Degenerate problems (a user in the LER or its shadow, achievable power near
``t``) can stall on rounding at a gap of about 1e-7; the result is then
returned with a warning giving the gap.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
from numpy.typing import NDArray
from scipy.linalg import blas

from nearfield.basis import LerBasis
from nearfield.solvers.base import Solution
from nearfield.solvers.method import Cost, Method

#: Default bound on the relative suboptimality of the user amplitude at which :func:`solve` stops.
GAP_TOL = 1e-9
#: Default iteration limit of :func:`solve`.
MAX_ITERATIONS = 60
#: The dual start (any interior point with G^T y = f would do; these took the fewest
#: iterations over thresholds and users on the paper's LER).
_DUAL_START_LER = 1e-5
_DUAL_START_NORM = 10.0
#: Fraction of the distance to the cone boundary an interior-point step may cover.
_STEP_FRACTION = 0.99
#: Steps shorter than this mean the method has stalled (rounding), so it stops ...
_MIN_STEP = 1e-10
#: ... as does a gap that has not fallen below _PROGRESS times its value for
#: _STALL_ITERATIONS iterations in a row.
_PROGRESS = 0.9
_STALL_ITERATIONS = 5
#: Conjugate gradients on a Newton system stop at this relative residual ...
_PCG_TOL = 1e-12
#: ... or after this many iterations.
_MAX_PCG = 10
#: The Schur complement takes a cone in double precision when its weight is at least
#: _SPLIT times the largest and _BULK times the median (the rest, in single precision,
#: is then small enough that the preconditioner stays within ~1e-5 of exact).
_SPLIT = 1e-6
_BULK = 10.0
#: Margin (relative, and absolute in amplitude) of the amplitude limit below sqrt(t),
#: against the rounding of the certificate's own evaluation (about 1e-14 here).
_LIMIT_MARGIN = 1e-12
#: Below this ``||a_us - B c||`` the user's steering vector lies in the basis span.
_PERP_FLOOR = 1e-14


@dataclass(frozen=True, eq=False)
class ReducedProblem:
    """P2 in the basis subspace for one user and threshold.

    Attributes
    ----------
    c : ndarray, shape (r,), complex128
        ``B^H a_us``: the user's steering vector in the basis.
    perp_direction : ndarray, shape (N,), complex128
        ``u``: the unit vector along ``a_us - B c`` (zero when that is nil).
    perp_norm : float
        ``beta = ||a_us - B c||``, the user amplitude ``alpha`` buys.
    amplitude_limit : float
        The limit on ``|x^H S[:, q]|`` for every sample ``q``: ``sqrt(t) (1 -
        1e-12) - rho - 1e-12`` with ``rho`` the basis' tail residual, so that the
        certificate of :func:`nearfield.solvers.base.finalize` (which adds
        ``||w|| rho``) holds without scaling ``w``; ``sqrt(t)`` when ``rho``
        exceeds ``sqrt(t) / 2`` (the certificate then scales, with a warning).
    """

    c: NDArray[np.complex128]
    perp_direction: NDArray[np.complex128]
    perp_norm: float
    amplitude_limit: float

    @property
    def rank(self) -> int:
        """Number r of basis vectors."""
        return int(self.c.shape[0])

    @property
    def objective(self) -> NDArray[np.float64]:
        """``g = (Re c, Im c, beta)``: the user amplitude is ``g^T z``, shape (2r + 1,)."""
        return np.concatenate([self.c.real, self.c.imag, [self.perp_norm]])


def reduce_problem(
    basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float
) -> ReducedProblem:
    """Return P2 reduced to the basis subspace for the user ``a_us`` and threshold ``t_linear``.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    a_us : ndarray, shape (N,), complex128
        The user's unit-norm steering vector.
    t_linear : float
        Threshold ``t`` on ``|w^H a_q|^2``, linear, in (0, 1].

    Raises
    ------
    ValueError
        If ``t_linear`` is not in (0, 1] or ``a_us`` has the wrong shape or
        non-finite entries.
    """
    if not (math.isfinite(t_linear) and t_linear > 0.0):
        raise ValueError(f"t_linear must be finite and > 0, got {t_linear!r}")
    a_us = np.asarray(a_us, dtype=np.complex128)
    if a_us.shape != (basis.n_elements,):
        raise ValueError(
            f"a_us has shape {a_us.shape}, expected ({basis.n_elements},) like the basis"
        )
    if not np.all(np.isfinite(a_us)):
        raise ValueError("a_us has non-finite entries")
    c = basis.B.conj().T @ a_us
    perp = a_us - basis.B @ c
    # Twice is enough (Gram-Schmidt): u must be orthogonal to the basis to
    # rounding relative to ||perp||, which can be 1e-11 for a user in the LER.
    correction = basis.B.conj().T @ perp
    perp -= basis.B @ correction
    c += correction
    beta = float(np.linalg.norm(perp))
    if beta > _PERP_FLOOR * float(np.linalg.norm(a_us)):
        u = perp / beta
    else:
        u, beta = np.zeros_like(perp), 0.0
    sqrt_t = math.sqrt(t_linear)
    limit = sqrt_t * (1.0 - _LIMIT_MARGIN) - basis.residual - _LIMIT_MARGIN
    if basis.residual > 0.5 * sqrt_t:
        limit = sqrt_t
    return ReducedProblem(c=c, perp_direction=u, perp_norm=beta, amplitude_limit=limit)


def weights_of(
    basis: LerBasis, problem: ReducedProblem, z: NDArray[np.float64]
) -> NDArray[np.complex128]:
    """Return ``w = B x + alpha u`` for the reduced variables ``z = (Re x, Im x, alpha)``."""
    r = problem.rank
    x = z[:r] + 1j * z[r : 2 * r]
    return basis.B @ x + z[2 * r] * problem.perp_direction


def polish(
    S: NDArray[np.complex128], problem: ReducedProblem, z: NDArray[np.float64]
) -> tuple[NDArray[np.float64], float]:
    """Return ``(z', x_scale)``: ``z`` moved to the boundary of the feasible set.

    First ``x`` is scaled down by ``x_scale < 1`` if ``max_q |x^H S[:, q]|``
    (over all Q samples) exceeds the amplitude limit or ``||x|| > 1``
    (rounding in the solver). Then the slack the interior-point iterate
    leaves is used up, which can only raise the user amplitude: with ``beta >
    0``, ``alpha = sqrt(1 - ||x||^2)`` fills the norm ball, unseen by every
    sample constraint (``u`` is orthogonal to the basis); with ``beta = 0``
    (``u`` undefined, ``alpha = 0``), ``x`` is scaled up until a sample
    constraint or ``||x|| = 1`` binds, the amplitude being linear in ``x``.
    """
    r = problem.rank
    x = z[:r] + 1j * z[r : 2 * r]
    amp = x.conj() @ S
    worst = math.sqrt(float(np.max(amp.real**2 + amp.imag**2))) if amp.size else 0.0
    norm_x = float(np.linalg.norm(x))
    to_boundary = min(
        problem.amplitude_limit / worst if worst > 0 else math.inf,
        1.0 / norm_x if norm_x > 0 else math.inf,
    )
    if not math.isfinite(to_boundary):
        to_boundary = 1.0
    scale = to_boundary if problem.perp_norm == 0 else min(1.0, to_boundary)
    norm_x = min(norm_x * scale, 1.0)
    out = np.empty_like(z)
    out[: 2 * r] = z[: 2 * r] * scale
    out[2 * r] = math.sqrt(1.0 - norm_x**2) if problem.perp_norm > 0 else 0.0
    return out, scale


# --------------------------------------------------------------------------------------
# The reference: Clarabel on the reduced problem.


def _clarabel_data(
    S: NDArray[np.complex128], problem: ReducedProblem
) -> tuple[scipy.sparse.csc_matrix, NDArray[np.float64], list[object]]:
    """Return Clarabel's ``(A, b, cones)`` for the reduced problem, ``s = b - A z``."""
    import clarabel  # only the reference needs it

    r, q = S.shape
    n = 2 * r + 1
    # Column j < 2r of A holds -(coefficient of z_j in Re, Im of x^H s_q) on rows
    # 3q+1, 3q+2 and -1 on the norm cone's row 3Q+1+j; column 2r (alpha) only the latter.
    re_rows = np.concatenate([S.real, S.imag])  # Re(x^H s_q) = re_rows[:, q] . z[:2r]
    im_rows = np.concatenate([S.imag, -S.real])
    per_col = 2 * q + 1
    data = np.empty((2 * r, per_col))
    data[:, 0 : 2 * q : 2] = -re_rows
    data[:, 1 : 2 * q : 2] = -im_rows
    data[:, -1] = -1.0
    rows = np.empty((2 * r, per_col), dtype=np.int64)
    ler_rows = np.empty(2 * q, dtype=np.int64)
    ler_rows[0::2] = 3 * np.arange(q) + 1
    ler_rows[1::2] = 3 * np.arange(q) + 2
    rows[:, :-1] = ler_rows
    rows[:, -1] = 3 * q + 1 + np.arange(2 * r)
    indptr = np.concatenate([np.arange(2 * r + 1) * per_col, [2 * r * per_col + 1]])
    A = scipy.sparse.csc_matrix(
        (
            np.concatenate([data.ravel(), [-1.0]]),
            np.concatenate([rows.ravel(), [3 * q + 1 + 2 * r]]),
            indptr,
        ),
        shape=(3 * q + n + 1, n),
    )
    b = np.zeros(3 * q + n + 1)
    b[0 : 3 * q : 3] = problem.amplitude_limit
    b[3 * q] = 1.0
    cones = [clarabel.SecondOrderConeT(3)] * q + [clarabel.SecondOrderConeT(n + 1)]
    return A, b, cones


def solve_clarabel(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    t_linear: float,
    *,
    direct_solve_method: str = "faer",
    tol: float = 1e-8,
    max_threads: int = 0,
    verbose: bool = False,
) -> Solution:
    """Return the optimum of the reduced P2 from Clarabel's direct Python API (the reference).

    Parameters
    ----------
    basis, a_us, t_linear
        As :func:`solve`.
    direct_solve_method : {"faer", "qdldl", "auto"}
        Clarabel's sparse LDL backend (``mkl``/``panua`` need libraries not bundled).
    tol : float
        Clarabel's ``tol_gap_abs``, ``tol_gap_rel`` and ``tol_feas``.
    max_threads : int
        Clarabel's thread limit (0: its own choice).
    verbose : bool
        Print Clarabel's iteration log.

    Returns
    -------
    Solution
        ``details``: ``iterations``, ``status``, ``solve_time_s`` (Clarabel's own,
        setup excluded) and ``setup_time_s`` (building the data and the solver).
    """
    import clarabel

    start = time.perf_counter()
    problem = reduce_problem(basis, a_us, t_linear)
    A, b, cones = _clarabel_data(basis.S, problem)
    n = A.shape[1]
    settings = clarabel.DefaultSettings()
    settings.verbose = verbose
    settings.direct_solve_method = direct_solve_method
    settings.max_threads = max_threads
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    P = scipy.sparse.csc_matrix((n, n))
    solver = clarabel.DefaultSolver(P, -problem.objective, A, b, cones, settings)
    setup_s = time.perf_counter() - start
    result = solver.solve()
    z = np.asarray(result.x, dtype=np.float64)
    status = str(result.status)
    warnings: tuple[str, ...] = ()
    if status != "Solved":
        warnings = (f"Clarabel stopped with status {status}",)
    return Solution(
        weights=weights_of(basis, problem, z),
        details={
            "iterations": int(result.iterations),
            "status": status,
            "solve_time_s": float(result.solve_time),
            "setup_time_s": setup_s,
        },
        warnings=warnings,
    )


# --------------------------------------------------------------------------------------
# Second-order cone algebra on batches of cones of one dimension: arrays (K, d),
# one cone per row, the cone {v : v[0] >= ||v[1:]||}, identity e = (1, 0, ..., 0).


def _det(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``v0^2 - ||v1||^2`` per cone, factored against cancellation."""
    tail = np.linalg.norm(v[:, 1:], axis=1)
    return (v[:, 0] - tail) * (v[:, 0] + tail)


def _jordan(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return the Jordan product ``u o v = (u . v, u0 v1 + v0 u1)`` per cone."""
    out = u[:, :1] * v + v[:, :1] * u
    out[:, 0] = np.einsum("kd,kd->k", u, v)
    return out


def _jordan_solve(lam: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``x`` with ``lam o x = d`` per cone (``lam`` interior)."""
    x0 = (lam[:, 0] * d[:, 0] - np.einsum("kd,kd->k", lam[:, 1:], d[:, 1:])) / _det(lam)
    out = np.empty_like(d)
    out[:, 0] = x0
    out[:, 1:] = (d[:, 1:] - x0[:, None] * lam[:, 1:]) / lam[:, :1]
    return out


def _max_step(lam: NDArray[np.float64], delta: NDArray[np.float64]) -> float:
    """Return the largest ``a`` with ``lam + a delta`` in every cone (inf if unbounded).

    ``lam`` interior. The formula (ECOS's line search) works in the frame
    where ``lam`` is the identity, so it does not lose digits near the boundary.
    """
    det = _det(lam)
    if not np.all(det > 0):
        return 0.0  # rounding put lam on the boundary: no step is safe
    norm = np.sqrt(det)
    bar = lam / norm[:, None]
    along = bar[:, 0] * delta[:, 0] - np.einsum("kd,kd->k", bar[:, 1:], delta[:, 1:])
    factor = (along + delta[:, 0]) / (bar[:, 0] + 1.0)
    rho0 = along / norm
    rho1 = (delta[:, 1:] - factor[:, None] * bar[:, 1:]) / norm[:, None]
    worst = float(np.max(np.linalg.norm(rho1, axis=1) - rho0))
    return 1.0 / worst if worst > 0 else math.inf


@dataclass(frozen=True)
class _NtScaling:
    """Nesterov-Todd scaling ``W = eta (2 w w^T - J)`` of a batch of cones.

    ``W y = W^-1 s = lam``, the scaled point, which :meth:`of` also returns in
    closed form (Vandenberghe, "The CVXOPT linear and quadratic cone program
    solvers", 2010, section 4): computing it as ``W y`` would lose digits
    through the large entries of ``W`` near the end.
    """

    w: NDArray[np.float64]
    eta: NDArray[np.float64]
    lam: NDArray[np.float64]

    @classmethod
    def of(cls, s: NDArray[np.float64], y: NDArray[np.float64]) -> _NtScaling:
        """Return the scaling of the interior pair ``(s, y)``."""
        s_root, y_root = np.sqrt(_det(s)), np.sqrt(_det(y))
        s_bar = s / s_root[:, None]
        y_bar = y / y_root[:, None]
        gamma = np.sqrt((1.0 + np.einsum("kd,kd->k", s_bar, y_bar)) / 2.0)
        w = s_bar.copy()
        w[:, 0] += y_bar[:, 0]
        w[:, 1:] -= y_bar[:, 1:]
        w /= 2.0 * gamma[:, None]
        lam = np.empty_like(s)
        lam[:, 0] = gamma
        lam[:, 1:] = (
            (gamma + y_bar[:, 0])[:, None] * s_bar[:, 1:]
            + (gamma + s_bar[:, 0])[:, None] * y_bar[:, 1:]
        ) / (2.0 * gamma + s_bar[:, 0] + y_bar[:, 0])[:, None]
        lam *= np.sqrt(s_root * y_root)[:, None]
        # w is the NT point (P(w) y_bar = s_bar, P(w) = 2 w w^T - J); W is eta times
        # the square root of P(w): the hyperbolic reflection through (w + e) normalised.
        w[:, 0] += 1.0
        w /= np.sqrt(2.0 * w[:, :1])
        return cls(w=w, eta=np.sqrt(s_root / y_root), lam=lam)

    def apply(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return ``W v`` per cone."""
        out = 2.0 * self.w * np.einsum("kd,kd->k", self.w, v)[:, None]
        out[:, 0] -= v[:, 0]
        out[:, 1:] += v[:, 1:]
        return out * self.eta[:, None]

    def apply_inverse(self, v: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return ``W^-1 v = (2 J w w^T J - J) v / eta`` per cone."""
        jw = self.w.copy()
        jw[:, 1:] *= -1.0
        out = 2.0 * jw * np.einsum("kd,kd->k", jw, v)[:, None]
        out[:, 0] -= v[:, 0]
        out[:, 1:] += v[:, 1:]
        return out / self.eta[:, None]

    def tail_block(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return ``(1 / eta^2, kappa / eta^2)``: ``W^-2[1:, 1:] = (I + kappa w1 w1^T) / eta^2``."""
        inv_eta2 = 1.0 / self.eta**2
        kappa = 4.0 * (1.0 + np.einsum("kd,kd->k", self.w, self.w))
        return inv_eta2, kappa * inv_eta2


# --------------------------------------------------------------------------------------
# The dense interior-point method. Cones: Q LER cones (Q, 3) and the norm cone (1, n + 1).
# Problem: minimise f^T z subject to s = h + G z in the cones, with h = e, f = -g, and
# G z = ((0, Re xi_q, Im xi_q) for each q, (0, z)) where xi = x^H S / amplitude_limit.

Cones = tuple[NDArray[np.float64], NDArray[np.float64]]


def _identity(q: int, n: int) -> Cones:
    """Return ``e`` for the Q LER cones and the norm cone."""
    ler = np.zeros((q, 3))
    ler[:, 0] = 1.0
    norm = np.zeros((1, n + 1))
    norm[0, 0] = 1.0
    return ler, norm


class _Constraints:
    """The linear map ``G`` of the reduced problem, its adjoint and its Schur complement."""

    def __init__(self, S: NDArray[np.complex128], amplitude_limit: float) -> None:
        self.S = S
        self.inv_limit = 1.0 / amplitude_limit
        # The Schur complement is only a preconditioner (see _newton), so its bulk
        # is formed from a complex64 copy, in half the time of complex128.
        self.S32 = S.astype(np.complex64)

    @property
    def rank(self) -> int:
        return int(self.S.shape[0])

    def forward(self, z: NDArray[np.float64]) -> Cones:
        """Return ``G z`` (first components zero)."""
        r, q = self.S.shape
        xi = ((z[:r] - 1j * z[r : 2 * r]) @ self.S) * self.inv_limit
        ler = np.zeros((q, 3))
        ler[:, 1] = xi.real
        ler[:, 2] = xi.imag
        norm = np.zeros((1, z.size + 1))
        norm[0, 1:] = z
        return ler, norm

    def adjoint(self, v: Cones) -> NDArray[np.float64]:
        """Return ``G^T v`` (first components ignored)."""
        ler, norm = v
        r = self.rank
        gx = (self.S @ (ler[:, 1] - 1j * ler[:, 2])) * self.inv_limit
        out = norm[0, 1:].copy()
        out[:r] += gx.real
        out[r : 2 * r] += gx.imag
        return out

    def schur(
        self, W: tuple[_NtScaling, _NtScaling], split: float = 0.0, bulk: float = 0.0
    ) -> NDArray[np.float64]:
        """Return ``H = G^T W^-2 G`` (n x n), the LER cones of small weight in single precision.

        Per LER cone, ``(G z)^T W^-2 (G z) = d |xi|^2 + e Re(zeta xi)^2`` with
        ``(d, e)`` from :meth:`_NtScaling.tail_block` and ``zeta = v1 - i v2``,
        that is ``(d + e |zeta|^2 / 2) |xi|^2 + (e / 2) Re(zeta^2 xi^2)``:
        ``x^H P x + Re(x^H T conj(x))`` with ``P = S diag(.) S^H`` (``herk``)
        and ``T = S diag(.) S^T`` (``syrk``). A cone goes in complex128 when
        its weight ``d + e |zeta|^2`` is at least ``split`` times the largest
        and ``bulk`` times the median, the rest in complex64 (half the time):
        ``split = bulk = 0`` is all double, ``split = inf`` all single. On
        the paper's LER, with ``(1e-6, 10)``, the eigenvalues of ``H`` relative
        to the exact one stay within 2e-5 of 1 at every iteration, while
        fewer than 2,500 of the 10,201 cones (usually a few hundred) go in
        double; all in single, they drift to 1e-2 and beyond near the end.
        """
        ler, norm = W
        r = self.rank
        d, e = ler.tail_block()
        d, e = d * self.inv_limit**2, e * self.inv_limit**2
        zeta = ler.w[:, 1] - 1j * ler.w[:, 2]
        zeta2 = zeta.real**2 + zeta.imag**2
        x_weight = np.sqrt(d + 0.5 * e * zeta2)
        y_weight = np.sqrt(0.5 * e) * zeta
        weight = d + e * zeta2
        strong = weight >= max(split * float(np.max(weight)), bulk * float(np.median(weight)))
        P = np.zeros((r, r), dtype=np.complex128)
        T = np.zeros((r, r), dtype=np.complex128)
        if np.any(strong):
            S64 = self.S[:, strong]
            # X.T, Y.T are Fortran-ordered (K, r): herk gives X^T^H X^T = conj(P), syrk
            # Y^T^T Y^T = T (upper triangles).
            P += blas.zherk(1.0, (S64 * x_weight[strong]).T, trans=2).conj()
            T += blas.zsyrk(1.0, (S64 * y_weight[strong]).T, trans=1)
        if not np.all(strong):
            weak = ~strong
            X = self.S32 * np.where(weak, x_weight, 0.0).astype(np.float32)
            Y = self.S32 * np.where(weak, y_weight, 0.0).astype(np.complex64)
            P += blas.cherk(1.0, X.T, trans=2).conj()
            T += blas.csyrk(1.0, Y.T, trans=1)
        P = np.triu(P) + np.triu(P, 1).conj().T
        T = np.triu(T) + np.triu(T, 1).T
        n = 2 * r + 1
        H = np.zeros((n, n))
        H[:r, :r] = P.real + T.real
        H[:r, r : 2 * r] = T.imag - P.imag
        H[r : 2 * r, :r] = P.imag + T.imag
        H[r : 2 * r, r : 2 * r] = P.real - T.real
        d_n, e_n = norm.tail_block()
        w1 = norm.w[0, 1:]
        H += e_n[0] * np.outer(w1, w1)
        H[np.diag_indices(n)] += d_n[0]
        return H


def _tail_inverse_square(W: _NtScaling, v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``W^-2 v`` for ``v`` with zero first components (only the tail block acts)."""
    d, e = W.tail_block()
    tail = v[:, 1:]
    out = np.zeros_like(v)
    out[:, 1:] = (
        d[:, None] * tail + (e * np.einsum("kd,kd->k", W.w[:, 1:], tail))[:, None] * W.w[:, 1:]
    )
    return out


@dataclass(frozen=True)
class _IpmResult:
    """Where the interior-point method stopped."""

    z: NDArray[np.float64]
    iterations: int
    gap: float
    status: str
    cg_steps: int


@dataclass(frozen=True)
class _Direction:
    """A Newton direction: ``dz``, ``ds`` and the scaled ``W^-1 ds``, ``W dy``."""

    dz: NDArray[np.float64]
    ds: Cones
    ds_scaled: Cones
    dy_scaled: Cones
    cg_steps: int
    converged: bool


def _newton(
    G: _Constraints,
    W: tuple[_NtScaling, _NtScaling],
    lam: Cones,
    chol: tuple[NDArray[np.float64], bool],
    rd: NDArray[np.float64],
    target: Cones,
) -> _Direction:
    """Return the solution of the linearised KKT system with complementarity target ``target``.

    ``G^T dy = rd``, ``ds = G dz`` (the primal iterate is feasible and stays
    so), ``lam o (W dy + W^-1 ds) = target``; eliminating ``dy`` and ``ds``
    leaves ``H dz = G^T W^-1 (lam \\ target) - rd``. ``chol`` factors the
    mixed-precision ``H``; preconditioned conjugate gradients on the exact
    float64 operator recover the digits it lacks.
    """
    t1 = (_jordan_solve(lam[0], target[0]), _jordan_solve(lam[1], target[1]))
    rhs = G.adjoint((W[0].apply_inverse(t1[0]), W[1].apply_inverse(t1[1]))) - rd
    dz, ds, iterations, converged = _pcg(G, W, chol, rhs)
    ds_scaled = (W[0].apply_inverse(ds[0]), W[1].apply_inverse(ds[1]))
    dy_scaled = (t1[0] - ds_scaled[0], t1[1] - ds_scaled[1])
    return _Direction(dz, ds, ds_scaled, dy_scaled, iterations, converged)


def _factor_schur(
    G: _Constraints, W: tuple[_NtScaling, _NtScaling], double: bool = False
) -> tuple[NDArray[np.float64], bool]:
    """Return the Cholesky factor of the Schur complement (the preconditioner).

    Mixed precision unless ``double``; falls back to double precision, then
    to a tiny diagonal shift, if rounding made it indefinite.
    """
    for split, bulk in ((0.0, 0.0),) if double else ((_SPLIT, _BULK), (0.0, 0.0)):
        H = G.schur(W, split, bulk)
        try:
            return scipy.linalg.cho_factor(H, check_finite=False)
        except np.linalg.LinAlgError:
            pass
    H[np.diag_indices_from(H)] += 1e-13 * float(np.max(np.diag(H)))
    return scipy.linalg.cho_factor(H, check_finite=False)


def _pcg(
    G: _Constraints,
    W: tuple[_NtScaling, _NtScaling],
    chol: tuple[NDArray[np.float64], bool],
    rhs: NDArray[np.float64],
) -> tuple[NDArray[np.float64], Cones, int, bool]:
    """Return ``(x, G x, iterations, converged)``: preconditioned CG on ``H x = rhs``.

    ``H = G^T W^-2 G`` exactly (float64, every cone); ``chol`` is the
    preconditioner. Starts from its solution; stops at a relative residual of
    ``_PCG_TOL`` or after ``_MAX_PCG`` iterations. ``G x`` is accumulated
    from the products CG forms anyway.
    """

    def normal(v: NDArray[np.float64]) -> tuple[NDArray[np.float64], Cones]:
        Gv = G.forward(v)
        Hv = G.adjoint(tuple(_tail_inverse_square(Wk, Gk) for Wk, Gk in zip(W, Gv, strict=True)))
        return Hv, Gv

    x = scipy.linalg.cho_solve(chol, rhs, check_finite=False)
    Hx, Gx = normal(x)
    residual = rhs - Hx
    limit = _PCG_TOL * float(np.linalg.norm(rhs))
    z = scipy.linalg.cho_solve(chol, residual, check_finite=False)
    p = z
    rz = float(residual @ z)
    for iteration in range(_MAX_PCG):
        if float(np.linalg.norm(residual)) <= limit or rz <= 0.0:
            return x, Gx, iteration, True
        Hp, Gp = normal(p)
        step = rz / float(p @ Hp)
        x = x + step * p
        Gx = (Gx[0] + step * Gp[0], Gx[1] + step * Gp[1])
        residual = residual - step * Hp
        z = scipy.linalg.cho_solve(chol, residual, check_finite=False)
        rz_next = float(residual @ z)
        p = z + (rz_next / rz) * p
        rz = rz_next
    return x, Gx, _MAX_PCG, float(np.linalg.norm(residual)) <= limit


def _step_to_boundary(lam: Cones, direction: Cones) -> float:
    """Return the largest step along ``direction`` from ``lam`` that stays in the cones."""
    return min(_max_step(lk, dk) for lk, dk in zip(lam, direction, strict=True))


def _predictor_corrector(
    G: _Constraints,
    W: tuple[_NtScaling, _NtScaling],
    lam: Cones,
    chol: tuple[NDArray[np.float64], bool],
    rd: NDArray[np.float64],
    mu: float,
) -> tuple[_Direction, float, float]:
    """Return Mehrotra's combined direction, the affine step and the centring ``sigma``."""
    lam_sq = (-_jordan(lam[0], lam[0]), -_jordan(lam[1], lam[1]))
    affine = _newton(G, W, lam, chol, rd, lam_sq)
    step_affine = min(
        1.0,
        _step_to_boundary(lam, affine.ds_scaled),
        _step_to_boundary(lam, affine.dy_scaled),
    )
    sigma = (1.0 - step_affine) ** 3
    target = (
        lam_sq[0] - _jordan(affine.ds_scaled[0], affine.dy_scaled[0]),
        lam_sq[1] - _jordan(affine.ds_scaled[1], affine.dy_scaled[1]),
    )
    target[0][:, 0] += sigma * mu
    target[1][:, 0] += sigma * mu
    combined = _newton(G, W, lam, chol, rd, target)
    combined = _Direction(
        combined.dz,
        combined.ds,
        combined.ds_scaled,
        combined.dy_scaled,
        affine.cg_steps + combined.cg_steps,
        affine.converged and combined.converged,
    )
    return combined, step_affine, sigma


def _interior_point(
    G: _Constraints,
    g: NDArray[np.float64],
    gap_tol: float,
    max_iterations: int,
    *,
    verbose: bool = False,
) -> _IpmResult:
    """Return the maximiser of ``g^T z`` over the reduced feasible set (module notes).

    Every primal iterate is feasible and every dual iterate gives an upper
    bound, so the result is the best primal iterate and its gap is measured
    against the least upper bound seen: both only improve.
    """
    q = G.S.shape[1]
    n = g.size
    f = -g
    z = np.zeros(n)
    s = _identity(q, n)
    # Dual start: y = (_DUAL_START_LER e, (_DUAL_START_NORM, f)) satisfies G^T y = f.
    y = _identity(q, n)
    y[0][:, 0] = _DUAL_START_LER
    y[1][0, 0] = _DUAL_START_NORM
    y[1][0, 1:] = f
    best_z, best_amplitude, best_upper = z, 0.0, math.inf
    status, gap, cg_steps, double, since_progress = "max_iterations", math.inf, 0, False, 0
    iterations = 0
    for iterations in range(max_iterations + 1):
        rd = f - G.adjoint(y)
        amplitude = float(g @ z)
        if amplitude > best_amplitude:
            best_z, best_amplitude = z, amplitude
        upper = float(y[0][:, 0].sum() + y[1][0, 0]) + float(np.linalg.norm(rd))
        best_upper = min(best_upper, upper)
        previous_gap = gap
        if best_amplitude > 0:
            gap = (best_upper - best_amplitude) / best_amplitude
        since_progress = since_progress + 1 if gap > _PROGRESS * previous_gap else 0
        if verbose:
            print(f"{iterations:3d} amplitude {amplitude:.12f} upper {upper:.12f} gap {gap:.2e}")
        if gap <= gap_tol:
            status = "solved"
            break
        if iterations == max_iterations:
            break
        if since_progress >= _STALL_ITERATIONS:
            status = "stalled"
            break
        if not all(np.all(_det(v) > 0) for v in (*s, *y)):
            status = "stalled"  # rounding put an iterate on a cone boundary
            break
        mu = (float(np.sum(s[0] * y[0])) + float(np.sum(s[1] * y[1]))) / (q + 1)
        W = (_NtScaling.of(s[0], y[0]), _NtScaling.of(s[1], y[1]))
        lam = (W[0].lam, W[1].lam)
        d, step_affine, sigma = _predictor_corrector(G, W, lam, _factor_schur(G, W, double), rd, mu)
        cg_steps += d.cg_steps
        if not d.converged and not double:
            # The mixed-precision preconditioner lost too many digits (a
            # degenerate optimum): use double precision from now on.
            double = True
            d, step_affine, sigma = _predictor_corrector(
                G, W, lam, _factor_schur(G, W, double), rd, mu
            )
            cg_steps += d.cg_steps
        # Separate primal and dual steps: the primal iterate stays feasible for any
        # step, and the dual residual shrinks by (1 - dual step) either way.
        step_p = min(1.0, _STEP_FRACTION * _step_to_boundary(lam, d.ds_scaled))
        step_d = min(1.0, _STEP_FRACTION * _step_to_boundary(lam, d.dy_scaled))
        if verbose:
            print(
                f"    affine {step_affine:.3f} sigma {sigma:.1e} steps {step_p:.3f} {step_d:.3f}"
                f" cg_steps {d.cg_steps} double {double}"
            )
        if not (min(step_p, step_d) >= _MIN_STEP and np.all(np.isfinite(d.dz))):
            status = "stalled"
            break
        z = z + step_p * d.dz
        s = (s[0] + step_p * d.ds[0], s[1] + step_p * d.ds[1])
        y = (
            y[0] + step_d * W[0].apply_inverse(d.dy_scaled[0]),
            y[1] + step_d * W[1].apply_inverse(d.dy_scaled[1]),
        )
    return _IpmResult(z=best_z, iterations=iterations, gap=gap, status=status, cg_steps=cg_steps)


def solve(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    t_linear: float,
    *,
    gap_tol: float = GAP_TOL,
    max_iterations: int = MAX_ITERATIONS,
) -> Solution:
    """Return the exact optimum of P2 for the user ``a_us`` and the threshold ``t_linear``.

    Stopping rule: the interior-point method stops when the duality bound
    proves the user amplitude ``|w^H a_us|`` within a relative ``gap_tol``
    (default 1e-9) of the optimum of the sampled problem, so the user power
    is within ``2 gap_tol``; or, with a warning giving the gap reached, after
    ``max_iterations`` (default 60), a step below 1e-10, or 5 iterations in
    which the gap fell by less than 10 % (rounding in degenerate problems).
    Feasibility tolerance: none. The result is checked on all Q samples and
    scaled onto the amplitude limit ``sqrt(t) - rho`` if rounding left it
    above (:func:`polish`), so the certificate of
    :func:`nearfield.solvers.base.finalize` holds without scaling.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    a_us : ndarray, shape (N,), complex128
        The user's unit-norm steering vector.
    t_linear : float
        Threshold ``t`` on ``|w^H a_q|^2``, linear (``10**(threshold_db/10)``), in (0, 1].
    gap_tol : float
        Relative bound on the user amplitude's suboptimality at which to stop, in (0, 1).
    max_iterations : int
        Interior-point iteration limit, at least 1.

    Returns
    -------
    Solution
        ``details``: ``iterations``, ``gap`` (relative bound reached),
        ``solve_time_s``, ``status`` (``solved``, ``max_iterations`` or
        ``stalled``), ``cg_steps`` (conjugate-gradient steps, in total),
        ``x_scale`` (factor :func:`polish` applied to ``x``, 1 if none).

    Raises
    ------
    ValueError
        If ``t_linear``, ``a_us``, ``gap_tol`` or ``max_iterations`` is invalid.
    """
    if not 0.0 < gap_tol < 1.0:
        raise ValueError(f"gap_tol must be in (0, 1), got {gap_tol!r}")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be at least 1, got {max_iterations!r}")
    start = time.perf_counter()
    problem = reduce_problem(basis, a_us, t_linear)
    if basis.rank == 0:  # no element reaches the LER: no constraint binds, MRT is optimal
        return Solution(
            weights=problem.perp_direction,
            details={"iterations": 0, "gap": 0.0, "status": "solved", "cg_steps": 0,
                     "solve_time_s": time.perf_counter() - start, "x_scale": 1.0},
        )  # fmt: skip
    G = _Constraints(basis.S, problem.amplitude_limit)
    result = _interior_point(G, problem.objective, gap_tol, max_iterations)
    z, x_scale = polish(basis.S, problem, result.z)
    warnings: tuple[str, ...] = ()
    if result.status != "solved":
        warnings = (
            f"the optimum solver stopped ({result.status}) after {result.iterations} iterations "
            f"with a relative gap of {result.gap:.2e} (tolerance {gap_tol:.1e})",
        )
    return Solution(
        weights=weights_of(basis, problem, z),
        details={
            "iterations": result.iterations,
            "gap": result.gap,
            "solve_time_s": time.perf_counter() - start,
            "status": result.status,
            "cg_steps": result.cg_steps,
            "x_scale": x_scale,
        },
        warnings=warnings,
    )


METHOD = Method(
    name="optimal",
    summary="the exact optimum of the sampled problem (an interior-point method in the LER's "
    "subspace; seconds)",
    solve=solve,
    # The Schur complements of the interior-point method: r^2 M a step.
    cost=Cost(lambda n, r, m: r * r * m, paper_seconds=1.3, floor_seconds=30e-3),
    heavy=True,
    weak_user=" with the exact optimum: no precoder serves this user here",
)
