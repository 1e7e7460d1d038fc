"""``auto``: the best certified precoder found within a real-time budget (docs/auto.md).

What it does, in order:

1. DoSP (:mod:`nearfield.solvers.dosp`). Where its user power is within
   0.1 dB of MRT's ``||a_us||^2`` (an upper bound of every method) it is
   returned at once: the well-separated users cost DoSP plus a dot product.
2. RZF (:mod:`nearfield.solvers.rzf`), whatever the budget (DoSP and RZF
   are the floor), and the cheap dual upper bound of
   :mod:`nearfield.solvers.bound`; the better of DoSP and RZF is kept, and
   returned if it is within 0.1 dB of the bound.
3. The refinement, until the deadline: problem P2 reduced to the basis
   (``optimal.py``'s ``maximise Re(c^H x) + beta alpha s.t. |x^H S[:, q]|
   <= L, ||x||^2 + alpha^2 <= 1``) restricted to a subspace of ``m``
   directions of ``(x, alpha)``: the user's ``(c, beta)``, the RZF and DoSP
   answers, ``alpha``'s axis and :data:`SUBSPACE_DIRECTIONS` random
   combinations of the columns ``S[:, q]`` of the :data:`HOT_SAMPLES`
   samples RZF's beam hits hardest. The optimum is ``x* = (c - S_W mu) /
   nu`` for its active samples ``W`` (the weighted-RZF form of the
   optimum), and the columns of nearby samples are nearly parallel: the
   subspace holds a precoder 0.2-1.5 dB below the optimum, at ``m ~ 25``
   instead of ``r = 152`` dimensions. There the problem is ``maximise
   Re(g^H theta) s.t. |a_q^H theta| <= 1 for all M samples, ||theta|| <=
   1``, solved by a barrier method on a smooth version of it: the sample
   limits become one log-sum-exp constraint ``h = T log sum_q exp((|a_q^H
   theta|^2 - 1) / T) <= 0`` (which implies each of them), with ``-log(-h)
   - log(1 - ||theta||^2)`` as barrier and the "temperature" ``T`` lowered
   with the barrier parameter; Newton steps on the ``2m`` real variables.
   It works on a working set of samples (:data:`WORKING_SAMPLES` at first,
   the strongest under the start's beam) and ends each stage with a check
   over all ``M`` samples (:class:`_SubspaceProblem`); the deadline can
   stop it anywhere, and the best checked iterate is taken.
4. The refined ``w = B x + alpha u`` is returned if it beats the better of
   DoSP and RZF; :func:`nearfield.solvers.base.finalize` certifies it like
   any other (the complex64 subspace arithmetic aims 5e-4 below the limit,
   so the certificate does not have to scale it).

``details``: ``chosen`` (``"dosp"``, ``"rzf"`` or ``"refined"``), the user
power of each candidate computed (``dosp_power_db``, ``rzf_power_db``,
``refined_power_db``: in the answer's unit, dB relative to MRT or to 1 W/m^2,
at the carrier, before the certificate; with a band, the certificate over the
whole band can still scale the chosen one down), ``upper_bound_db`` (same
unit) and ``gap_db_bound`` (how far
below the best possible user power the answer can be: from the bound of
step 2, or MRT's power on the fast path), ``stopped`` (``"near_mrt"``,
``"near_bound"``, ``"converged"``, ``"deadline"``, ``"iteration_limit"``),
``newton_steps``, ``subspace_dimension``, ``elapsed_ms`` and ``budget_ms``.

Dead ends, measured (docs/auto.md has the table): Clarabel (100-600 ms),
``optimal.py``'s dense interior point (~2 ms an iteration) and SLSQP (0.3-5
s) on the subspace problem with cutting planes (4-6 rounds: the subspace
optimum's beam moves onto other samples); a plain log barrier over all
samples (80-100 Newton steps); projected Newton on the Lagrangian dual (stalls
1-3 dB short: degenerate); multiplicative re-weighting of the weighted-RZF
form (0.5-1.5 dB short after 16 rounds); growing the subspace with the
Lagrangian's residual (0.02-0.4 dB per direction); RZF-family subspaces
(1.3-2.3 dB short); a full-space dual bound from the subspace's multipliers
(as loose as MRT); line searches started at the nearest sample's limit
(iterates off-centre: worse); threaded BLAS for the small products (10-50x
slower on shared cores).
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass
from functools import cache

import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy.linalg import blas, lapack

from nearfield.basis import LerBasis
from nearfield.points import vector_norm
from nearfield.solvers import dosp, rzf
from nearfield.solvers.base import Solution
from nearfield.solvers.bound import power_upper_bound
from nearfield.solvers.method import Cost, Method
from nearfield.solvers.results import Coordinates
from nearfield.solvers.tiles import SampleTiles, column_bounds, sample_tiles
from nearfield.units import linear_to_db

#: Default time budget of one solve, seconds: with the steering vector and the exposure
#: certificate on top it keeps the answer within the real-time budget docs/auto.md states.
DEFAULT_BUDGET_S = 0.014
#: Where the floor (DoSP, and RZF unless DoSP is near MRT) alone takes longer than the
#: budget (a large LER: 15 frequencies of a 3-D volume take DoSP 4-23 ms), the budget is
#: raised to this many times the floor's time, so that the budget is always honoured.
FLOOR_HEADROOM = 1.5
#: A candidate within this factor of an upper bound (0.1 dB) is returned at once.
NEAR_BOUND = 10.0 ** (-0.1 / 10.0)
#: Samples whose columns seed the subspace: the strongest under RZF's beam.
HOT_SAMPLES = 128
#: Random combinations of the hot samples' columns in the subspace.
SUBSPACE_DIRECTIONS = 20
#: The refinement starts only if this many times RZF's own duration is left (its set-up
#: costs about RZF's time and a few Newton steps as much again: RZF's time measures how fast
#: the machine runs now).
_SETUP_RZF_RATIO = 2.0
#: Seed of those combinations: the same answer for the same request.
_SEED = 20261215
#: Start of the barrier: this far inside the sample limits and the norm ball.
_START_MARGIN = 0.97
#: Barrier schedule: temperature (in units of the normalised power |a_q^H theta|^2),
#: its floor, the factors applied per stage, and the relative gap at which it stops.
_T_START, _T_FLOOR, _T_FACTOR = 0.05, 0.004, 2.5
_TAU_START_GAP, _TAU_FACTOR, _GAP_TOL = 0.1, 8.0, 1e-3
#: Newton steps per stage at most, and the decrement (squared) that ends a stage.
_STEPS_PER_STAGE, _DECREMENT_TOL = 5, 0.1
_MAX_NEWTON = 60
#: Working set of the barrier at the start: the samples strongest under the start's beam.
WORKING_SAMPLES = 2048
#: At each stage's check, samples above this normalised power (3 dB below the limit) join
#: the working set (at most _JOIN_MAX of them, the strongest), and a check that finds a
#: sample above _CHECK_LEVEL scales theta down to it.
_JOIN_LEVEL, _JOIN_MAX, _CHECK_LEVEL = 0.5, 1024, 0.999
#: Samples whose weight enters the Hessian (the rest carry less than e^-30 of it).
_HESSIAN_SAMPLES = 256
_WEIGHT_FLOOR = math.exp(-30.0)
#: Margin of the sample limit below sqrt(t) (relative; 0.004 dB of user power), besides the
#: residual the certificate adds: the subspace's complex64 amplitudes are accurate to about
#: 1e-6 of ||a_q|| ||theta||, and ||a_q|| reaches ~100 limits (measured 1e-5 at worst).
_LIMIT_MARGIN = 5e-4
_PERP_FLOOR = 1e-14


_COLUMNS_CACHE: weakref.WeakKeyDictionary[LerBasis, NDArray[np.complex64]] = (
    weakref.WeakKeyDictionary()
)


def prepare(basis: LerBasis) -> None:
    """Build auto's complex64 copy of ``S`` (sample-major) and the tiles it checks on, now."""
    _columns_complex64(basis)
    sample_tiles(basis)
    # The Newton step's compiled Hessian, for BLAS's (Fortran-ordered) triangles: compiled or
    # loaded from numba's cache now, not inside a request's deadline.
    rows = np.eye(2, 3, dtype=np.complex128)  # 2 x 2 results: Fortran-ordered only
    two = np.ones(2, dtype=np.complex128)
    _barrier_hessian(blas.zherk(1.0, rows), blas.zsyrk(1.0, rows), two, two, two, -1.0, -1.0, 1.0)


def _columns_complex64(basis: LerBasis) -> NDArray[np.complex64]:
    """Return ``S^T`` (``M x r``, C-ordered) as complex64, cached per basis.

    The working set's columns are its rows: gathering them reads contiguous
    memory (``S``'s own blocks would be read with a stride of their width).
    12.5 MB on the paper's LER.
    """
    cached = _COLUMNS_CACHE.get(basis)
    if cached is None:
        blocks = basis.S_blocks
        width = blocks.shape[2]
        cached = np.empty((basis.n_columns, basis.rank), dtype=np.complex64)
        for g in range(blocks.shape[0]):  # block by block: no complex128 (r, M) copy
            part = blocks[g, :, : max(min(width, basis.n_columns - g * width), 0)]
            cached[g * width : g * width + part.shape[1]] = part.T
        cached.setflags(write=False)
        _COLUMNS_CACHE[basis] = cached
    return cached


def _sample_powers(
    tiles: SampleTiles, x_conj: NDArray[np.complex128], scale: float
) -> tuple[NDArray[np.float64], float]:
    """Return ``(power, top)``: ``|x^T S_q|^2 scale^2`` of every column, and a bound of their max.

    One pass over the tiles (:func:`nearfield.solvers.tiles.column_bounds`: 3.5 MB read on
    the paper's LER, where a complex64 copy of ``S`` is 12.5 MB): the powers are the
    estimates (the middle of each column's bounds, within 3e-7 ``||x||`` of the amplitude),
    the maximum is the rigorous upper bound, so that what the refinement keeps and scales up
    to it stays below the limit.
    """
    bounds = column_bounds(tiles, x_conj)
    estimate = 0.5 * (bounds.lower + bounds.upper) * scale
    power = np.empty(estimate.size)
    power[tiles.columns] = estimate * estimate
    top = (float(bounds.upper.max()) + bounds.slack) * scale if estimate.size else 0.0
    return power, top * top


@cache
def _mixing(hot: int, directions: int) -> NDArray[np.complex128]:
    """Return the fixed complex Gaussian ``hot x directions`` mixing matrix."""
    rng = np.random.default_rng(_SEED)
    shape = (hot, directions)
    out = rng.standard_normal(shape) + 1j * rng.standard_normal(shape)
    out.setflags(write=False)
    return out


@dataclass
class _Candidate:
    """A candidate answer: its name, ``w``, user power and DoSP's ``k`` and ``h`` rows.

    ``powers`` are its sample powers (relative, any scale) when already known.
    """

    name: str
    weights: NDArray[np.complex128]
    power: float
    k: int | None = None
    orthogonal_rows: int = 0
    powers: NDArray[np.float32] | None = None
    coordinates: Coordinates | None = None


def _candidate(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    name: str,
    weights: NDArray[np.complex128],
    k: int | None = None,
    orthogonal_rows: int = 0,
    powers: NDArray[np.float32] | None = None,
    coordinates: Coordinates | None = None,
) -> _Candidate:
    """Return ``weights`` as a candidate (zero if not finite), with its user power.

    No certificate here: the candidates meet ``t`` by construction (DoSP
    exactly, RZF and the refinement with a margin), and
    :func:`nearfield.solvers.base.finalize` certifies the one returned, from
    the solver's ``coordinates`` when it gave them (normalised weights keep
    theirs, scaled).
    """
    w = np.asarray(weights, dtype=np.complex128)
    if w.shape != (basis.n_elements,) or not np.all(np.isfinite(w)):
        return _Candidate(name, np.zeros(basis.n_elements, dtype=np.complex128), 0.0, k)
    norm = vector_norm(w)
    if norm > 1.0:
        w = w / norm
        if coordinates is not None:
            coordinates = coordinates.scaled(1.0 / norm, vector_norm(w))
    power = float(abs(np.vdot(w, a_us)) ** 2)
    return _Candidate(name, w, power, k, orthogonal_rows, powers, coordinates)


#: The clock deadlines are read from (a module attribute, so that tests can drive it).
_now = time.perf_counter


class _Clock:
    """The deadline of one solve."""

    def __init__(self, budget_s: float) -> None:
        self.start = _now()
        self.deadline = self.start + max(float(budget_s), 0.0)

    def expired(self, reserve_s: float = 0.0) -> bool:
        """Return whether less than ``reserve_s`` is left before the deadline."""
        return _now() + reserve_s >= self.deadline

    def elapsed_ms(self) -> float:
        return (_now() - self.start) * 1e3

    def cover_floor(self) -> float:
        """Raise the budget to :data:`FLOOR_HEADROOM` times the time spent so far (the floor's)
        if it is below; return the budget, seconds."""
        spent = _now() - self.start
        self.deadline = max(self.deadline, self.start + FLOOR_HEADROOM * spent)
        return self.deadline - self.start


@dataclass
class _Refined:
    """What the refinement found: ``w``, the Newton steps taken and how it stopped."""

    weights: NDArray[np.complex128] | None
    newton_steps: int
    subspace_dimension: int
    stopped: str


@njit(cache=True, nogil=True)
def _barrier_hessian(
    P: NDArray[np.complex128],
    T: NDArray[np.complex128],
    gs: NDArray[np.complex128],
    grad_h: NDArray[np.complex128],
    grad_n: NDArray[np.complex128],
    h: float,
    n: float,
    temperature: float,
) -> NDArray[np.float64]:
    """Return the barrier's real ``2m x 2m`` Hessian, ``theta -> P' theta + T' conj(theta)``.

    ``P``, ``T``: the upper triangles of the heavy samples' ``As diag(w1) As^H`` and
    ``As diag(w2) As^T`` (Hermitian and symmetric). ``P' = (P - gs gs^H / 2T) / -h + grad_h
    grad_h^H / 2h^2 + (2 / -n) I + grad_n grad_n^H / 2n^2``, ``T'`` likewise with plain
    transposes and no identity: the smooth limit's covariance, the barrier's rank-one terms
    and the norm ball's, in one compiled pass (fourteen numpy calls before).
    """
    m = gs.size
    out = np.empty((2 * m, 2 * m))
    spread = 1.0 / (2.0 * temperature)
    bh = 1.0 / (2.0 * h * h)
    bn = 1.0 / (2.0 * n * n)
    for i in range(m):
        for j in range(m):
            if j >= i:
                p_ij = P[i, j]
                t_ij = T[i, j]
            else:
                p_ij = np.conj(P[j, i])
                t_ij = T[j, i]
            p_ij = (p_ij - gs[i] * np.conj(gs[j]) * spread) / -h
            p_ij += grad_h[i] * np.conj(grad_h[j]) * bh + grad_n[i] * np.conj(grad_n[j]) * bn
            if i == j:
                p_ij += 2.0 / -n
            t_ij = (t_ij - gs[i] * gs[j] * spread) / -h
            t_ij += grad_h[i] * grad_h[j] * bh + grad_n[i] * grad_n[j] * bn
            out[i, j] = p_ij.real + t_ij.real
            out[i, m + j] = t_ij.imag - p_ij.imag
            out[m + i, j] = p_ij.imag + t_ij.imag
            out[m + i, m + j] = p_ij.real - t_ij.real
    return out


def _log_sum_exp(power: NDArray[np.float32], temperature: float) -> tuple[float, NDArray]:
    """Return ``(h, e)``: ``T log sum exp((power - 1) / T)`` and ``exp((power - 1) / T - max)``."""
    f = (power - 1.0) / temperature
    top = float(f.max())
    e = np.exp(f - top)
    return temperature * (top + math.log(float(e.sum()))), e


class _SubspaceProblem:
    """``maximise Re(g^H theta) s.t. |a_q^H theta| <= 1 for all q, ||theta|| <= 1``.

    ``a_q = Qm^H (S[:, q], 0) / L`` for the subspace basis ``Qm`` (``(r + 1) x
    m``, orthonormal). The barrier works on a working set of columns, ``A``
    (``m x K``, complex64): at first the :data:`WORKING_SAMPLES` strongest
    under the start's beam. Each stage ends with a pass over all ``M``
    columns in the full space (``x^H S`` for ``x = Qm theta``, from the tiles:
    :func:`_sample_powers`): the columns within 3 dB of their limit join the
    working set, ``theta`` is scaled down if any column's bound is above it, and
    only such checked iterates are kept as answers. ``eta = theta^H A`` are the
    (conjugated) normalised amplitudes on the working set.
    """

    def __init__(
        self,
        Qm: NDArray[np.complex128],
        basis: LerBasis,
        limit: float,
        g: NDArray[np.complex128],
        working: NDArray[np.intp],
    ) -> None:
        r = basis.rank
        self.Qx128 = np.conj(Qm[:r].T)  # (m, r): the checks' x, as the answer's weights have it
        self.Qx = self.Qx128.astype(np.complex64)  # the working set's products
        self.tiles = sample_tiles(basis)  # the full passes
        self.S64T = _columns_complex64(basis)  # (M, r): the working set's columns
        self.scale = 1.0 / limit
        self.g = g
        self.m = g.size
        self.in_working = np.zeros(basis.n_columns, dtype=bool)  # of S: F Q with a band
        self.A = np.zeros((self.m, 0), dtype=np.complex64)
        self.add_columns(working)
        #: (Newton steps so far, best objective, temperature) at the end of each stage.
        self.trace: list[tuple[int, float, float]] = []

    def add_columns(self, columns: NDArray[np.intp]) -> None:
        """Add ``columns`` (sample indices, not yet in the working set) to the working set."""
        block = np.dot(self.S64T[columns], self.Qx.T)  # (K, m): row k is a_k^T
        block *= np.float32(self.scale)
        self.A = np.concatenate([self.A, block.T], axis=1)
        self.in_working[columns] = True

    def all_powers(self, theta: NDArray[np.complex128]) -> tuple[NDArray[np.float64], float]:
        """Return ``|a_q^H theta|^2`` for every column and a bound of their max (one pass).

        In the full space, from the basis' tiles (:func:`_sample_powers`).
        """
        return _sample_powers(self.tiles, np.dot(np.conj(theta), self.Qx128), self.scale)

    def newton_direction(
        self,
        theta: NDArray[np.complex128],
        eta: NDArray[np.complex64],
        h: float,
        e: NDArray,
        tau: float,
        temperature: float,
    ) -> tuple[NDArray[np.complex128], float]:
        """Return the Newton step of the barrier at ``theta`` and its decrement squared."""
        m, A = self.m, self.A
        n = float(np.vdot(theta, theta).real) - 1.0
        p = e / float(e.sum())
        grad_h = 2.0 * np.dot(A, (p * np.conj(eta)).astype(np.complex64)).astype(np.complex128)
        grad_n = 2.0 * theta
        grad = -tau * self.g + grad_h / (-h) + grad_n / (-n)
        # Hessian of h over the columns that carry weight (renormalised: a covariance).
        heavy = np.flatnonzero(e > _WEIGHT_FLOOR)
        if heavy.size > _HESSIAN_SAMPLES:
            cut = heavy.size - _HESSIAN_SAMPLES
            heavy = heavy[np.argpartition(e[heavy], cut)[cut:]]
        As = A[:, heavy].astype(np.complex128)
        ps = p[heavy].astype(np.float64)
        ps /= ps.sum()
        xs = np.conj(eta[heavy]).astype(np.complex128)  # xi_q = a_q^H theta
        gs = 2.0 * (As @ (ps * xs))
        # P = As diag(w1) As^H and T = As diag(w2) As^T, w1 = ps (2 + (2 / T) |xs|^2) and
        # w2 = ps (2 / T) xs^2: one triangle each, from As scaled by their square roots (BLAS
        # herk and syrk: half the multiply-adds of the full products).
        root = np.sqrt(ps * (2.0 / temperature))
        P = blas.zherk(1.0, As * np.sqrt(ps * 2.0 + (root * np.abs(xs)) ** 2))
        T = blas.zsyrk(1.0, As * (root * xs))
        g_real = np.concatenate([grad.real, grad.imag])
        hessian = _barrier_hessian(P, T, gs, grad_h, grad_n, h, n, temperature)
        # LAPACK's Cholesky itself (scipy.linalg's wrappers were 15 of its 25 us a step).
        factor, info = lapack.dpotrf(hessian, overwrite_a=True)
        d = -lapack.dpotrs(factor, g_real)[0] if info == 0 else None
        if d is None or not np.all(np.isfinite(d)):
            d = -g_real  # not positive definite to rounding: a gradient step
        return d[:m] + 1j * d[m:], float(-(g_real @ d))

    def _checked(
        self, theta: NDArray[np.complex128], temperature: float
    ) -> tuple[NDArray[np.complex128], NDArray[np.complex64], NDArray[np.float32], float]:
        """Return ``theta`` checked on every column, its working-set ``eta`` and power, and
        its largest power over all columns.

        Columns within 3 dB of their limit join the working set; ``theta`` is
        then scaled down until every column meets its limit and the working
        set meets the smooth one.
        """
        power_all, top = self.all_powers(theta)
        join = np.flatnonzero((power_all > _JOIN_LEVEL) & ~self.in_working)
        if join.size > _JOIN_MAX:
            cut = join.size - _JOIN_MAX
            join = join[np.argpartition(power_all[join], cut)[cut:]]
        if join.size:
            self.add_columns(join)
        if top >= _CHECK_LEVEL:
            theta = theta * math.sqrt(_CHECK_LEVEL / top)
            top = _CHECK_LEVEL
        eta = np.dot(np.conj(theta).astype(np.complex64), self.A)
        power = eta.real**2 + eta.imag**2
        scaled, eta, power = self._feasible(theta, eta, power, temperature)
        shrink = float(np.vdot(scaled, scaled).real) / max(
            float(np.vdot(theta, theta).real), 1e-300
        )
        return scaled, eta, power, top * shrink

    def _feasible(
        self,
        theta: NDArray[np.complex128],
        eta: NDArray[np.complex64],
        power: NDArray[np.float32],
        temperature: float,
    ) -> tuple[NDArray[np.complex128], NDArray[np.complex64], NDArray[np.float32]]:
        """Return ``(theta, eta, power)`` scaled down until the smooth limit holds."""
        h, _ = _log_sum_exp(power, temperature)
        while h >= 0.0:
            # Scaling by s multiplies every power by s^2: aim a little inside from the top one.
            top = float(power.max())
            s2 = min(max((1.0 - temperature * (0.25 + math.log(power.size))) / top, 0.25), 0.999)
            theta, eta = theta * math.sqrt(s2), eta * np.float32(math.sqrt(s2))
            power = power * np.float32(s2)
            h, _ = _log_sum_exp(power, temperature)
        return theta, eta, power

    def solve(
        self, theta: NDArray[np.complex128], clock: _Clock
    ) -> tuple[NDArray[np.complex128], int, str, float]:
        """Return ``(best checked theta, Newton steps, how it stopped, its largest power)``.

        ``theta`` is a start inside the norm ball and every column's limit (the
        start candidate scaled down). Every other iterate returned or kept has
        been checked on every column (:meth:`_checked`).
        """
        g = self.g
        temperature, steps = _T_START, 0
        eta = np.dot(np.conj(theta).astype(np.complex64), self.A)
        theta, eta, power = self._feasible(theta, eta, eta.real**2 + eta.imag**2, temperature)
        best, best_peak = theta, None
        best_objective = float(np.vdot(g, theta).real)
        tau = 2.0 / (_TAU_START_GAP * max(best_objective, 1e-300))
        stopped = None
        # Stop stepping while there is still time for a step, the closing check and the
        # certificate that follows the solve (about two checks: complex128, all samples).
        step_s = check_s = 0.0
        while stopped is None:
            h, e = _log_sum_exp(power, temperature)
            objective = float(np.vdot(g, theta).real)
            for _ in range(_STEPS_PER_STAGE):
                if clock.expired(step_s + 3.0 * check_s) or steps >= _MAX_NEWTON:
                    break
                step_start = _now()
                steps += 1
                step_theta, decrement = self.newton_direction(theta, eta, h, e, tau, temperature)
                step_eta = np.dot(np.conj(step_theta).astype(np.complex64), self.A)
                n = float(np.vdot(theta, theta).real) - 1.0
                current = -tau * objective - math.log(-h) - math.log(-n)
                size, accepted = 1.0, None
                while size > 1e-10:
                    theta_new = theta + size * step_theta
                    n_new = float(np.vdot(theta_new, theta_new).real) - 1.0
                    if n_new < 0.0:
                        eta_new = eta + np.complex64(size) * step_eta
                        power_new = eta_new.real**2 + eta_new.imag**2
                        h_new, e_new = _log_sum_exp(power_new, temperature)
                        if h_new < 0.0:
                            objective_new = float(np.vdot(g, theta_new).real)
                            value = -tau * objective_new - math.log(-h_new) - math.log(-n_new)
                            if value <= current - 0.25 * size * decrement:
                                accepted = (theta_new, eta_new, power_new, h_new, e_new)
                                break
                    size *= 0.5
                step_s = max(step_s, _now() - step_start)
                if accepted is None:
                    break
                theta, eta, power, h, e = accepted
                objective = float(np.vdot(g, theta).real)
                if decrement < _DECREMENT_TOL:
                    break
            if clock.expired(step_s + 3.0 * check_s):
                stopped = "deadline"
            elif steps >= _MAX_NEWTON:
                stopped = "iteration_limit"
            elif 2.0 / tau <= _GAP_TOL * best_objective and temperature <= _T_FLOOR:
                stopped = "converged"
            else:
                tau *= _TAU_FACTOR
                temperature = max(temperature / _T_FACTOR, _T_FLOOR)
            check_start = _now()
            theta, eta, power, peak = self._checked(theta, temperature)
            check_s = max(check_s, _now() - check_start)
            objective = float(np.vdot(g, theta).real)
            if objective > best_objective:
                best, best_objective, best_peak = theta, objective, peak
            self.trace.append((steps, best_objective, temperature))
        if best_peak is None:
            best_peak = self.all_powers(best)[1]
        return best, steps, stopped, best_peak


def _refine(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    t_linear: float,
    start: _Candidate,
    others: list[_Candidate],
    clock: _Clock,
) -> _Refined:
    """Return the refinement of step 3 (module notes), started from ``start``."""
    r = basis.rank
    c = np.conj(np.dot(np.conj(a_us), basis.B))
    perp = a_us - np.dot(basis.B, c)
    beta = float(np.linalg.norm(perp))
    u = perp / beta if beta > _PERP_FLOOR else None

    def reduced(w: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """Return ``(B^H w, u^H w)``: ``w`` in the reduced coordinates (x, alpha)."""
        z = np.zeros(r + 1, dtype=np.complex128)
        z[:r] = np.conj(np.dot(np.conj(w), basis.B))
        if u is not None:
            z[r] = np.vdot(u, w)
        return z

    z_start = reduced(start.weights)
    power = start.powers
    if power is None:
        power = _sample_powers(sample_tiles(basis), np.conj(z_start[:r]), 1.0)[0]
    hot_count = min(HOT_SAMPLES, power.size)
    hot = np.argpartition(power, power.size - hot_count)[power.size - hot_count :]
    columns = [np.concatenate([c, [beta]]), z_start, *(reduced(o.weights) for o in others)]
    mixing = _mixing(HOT_SAMPLES, SUBSPACE_DIRECTIONS)[:hot_count].astype(np.complex64)
    mix = (_columns_complex64(basis)[hot].T @ mixing).astype(np.complex128)
    X = np.zeros((r + 1, len(columns) + mix.shape[1] + (u is not None)), dtype=np.complex128)
    for j, col in enumerate(columns):
        X[:, j] = col
    X[:r, len(columns) : len(columns) + mix.shape[1]] = mix
    if u is not None:
        X[r, -1] = 1.0
    Qm, R = np.linalg.qr(X)
    keep = np.abs(np.diag(R)) > 1e-12 * np.abs(np.diag(R)).max()
    Qm = Qm[:, keep]
    m = Qm.shape[1]
    limit = math.sqrt(t_linear) * (1.0 - _LIMIT_MARGIN) - basis.residual
    if limit <= 0.0 or clock.expired():
        return _Refined(None, 0, m, "deadline" if limit > 0.0 else "residual")
    working_count = min(WORKING_SAMPLES, power.size)
    working = np.argpartition(power, power.size - working_count)[power.size - working_count :]
    g = np.conj(Qm.T) @ np.concatenate([c, [beta]])
    problem = _SubspaceProblem(Qm, basis, limit, g, working)
    theta = np.conj(Qm.T) @ z_start
    norm = float(np.linalg.norm(theta))
    if not norm > 0.0 or not float(np.vdot(g, theta).real) > 0.0:
        return _Refined(None, 0, m, "degenerate")
    theta = theta * (_START_MARGIN / max(norm, 1.0))
    theta, steps, stopped, peak_power = problem.solve(theta, clock)
    # Use up the slack the barrier leaves (the smooth limit is a little strict).
    peak = math.sqrt(peak_power)
    norm = float(np.linalg.norm(theta))
    theta = theta * min(1.0 / peak if peak > 0 else 1.0, 1.0 / norm if norm > 0 else 1.0)
    z = Qm @ theta
    w = np.dot(basis.B, z[:r])
    if u is not None:
        w = w + z[r] * u
    return _Refined(w, steps, m, stopped)


def solve(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    t_linear: float,
    *,
    budget_s: float = DEFAULT_BUDGET_S,
) -> Solution:
    """Return the best certified precoder found within ``budget_s`` (module notes).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    a_us : ndarray, shape (N,), complex128
        The user's steering vector (any norm; ``||a_us||^2`` is MRT's power).
    t_linear : float
        Threshold ``t`` on ``|w^H a_q|^2``, linear.
    budget_s : float
        Time budget of the solve, seconds (the certificate of
        :func:`nearfield.solvers.base.finalize` comes on top, ~0.2 ms).
        DoSP and (unless DoSP is within 0.1 dB of MRT) RZF are always
        computed: they are the floor; where they alone take longer than
        ``budget_s``, the budget is raised to :data:`FLOOR_HEADROOM` times
        their time (``details.budget_ms`` is the budget applied). The refinement
        starts only if time is left and stops at the deadline with its best
        checked iterate. It starts only with twice RZF's duration left, and
        stops stepping with time left for a step and the closing check, but
        its set-up (~2 ms on the paper's LER) and the closing check can
        still overrun the deadline a little on a loaded machine. Where the
        deadline cuts the refinement, the answer depends on how fast the
        machine ran (``details.stopped`` is then ``"deadline"``).

    Returns
    -------
    Solution
        The chosen candidate's weights (``k`` and ``orthogonal_rows`` are
        DoSP's when DoSP is chosen) and ``details`` as in the module notes.
    """
    clock = _Clock(budget_s)

    def in_unit_db(power: float) -> float:
        """Return an internal power in dB of the answer's unit (times the power scale)."""
        return linear_to_db(power * basis.power_scale)

    first = dosp.solve(basis, a_us, t_linear)
    mrt = float(np.vdot(a_us, a_us).real)
    dosp_power = float(abs(np.vdot(first.weights, a_us)) ** 2)
    details: dict[str, float | int | str] = {}
    if not (mrt > 0.0 and math.isfinite(mrt)) or dosp_power >= NEAR_BOUND * mrt:
        details.update(
            budget_ms=1e3 * clock.cover_floor(),
            chosen="dosp",
            stopped="near_mrt",
            dosp_power_db=in_unit_db(dosp_power),
            upper_bound_db=in_unit_db(mrt),
            gap_db_bound=_gap_db(mrt, dosp_power),
            newton_steps=0,
            subspace_dimension=0,
            elapsed_ms=clock.elapsed_ms(),
        )
        return Solution(
            weights=first.weights,
            k=first.k,
            orthogonal_rows=first.orthogonal_rows,
            details=details,
            coordinates=first.coordinates,
        )
    # DoSP and RZF are the floor, whatever the budget: the deadline bounds the refinement.
    rzf_start = _now()
    second, powers = rzf.search(basis, a_us, t_linear)
    rzf_s = _now() - rzf_start
    details["budget_ms"] = 1e3 * clock.cover_floor()
    candidates = [
        _candidate(
            basis,
            a_us,
            "dosp",
            first.weights,
            first.k,
            first.orthogonal_rows,
            coordinates=first.coordinates,
        ),
        _candidate(
            basis, a_us, "rzf", second.weights, powers=powers, coordinates=second.coordinates
        ),
    ]
    upper = min(mrt, power_upper_bound(basis, a_us, t_linear))
    best = max(candidates, key=lambda cand: cand.power)
    newton_steps, dimension = 0, 0
    if best.power >= NEAR_BOUND * upper:
        stopped = "near_bound"
    elif clock.expired(_SETUP_RZF_RATIO * rzf_s):
        stopped = "deadline"  # not even time to set the refinement up
    else:
        others = [cand for cand in candidates if cand is not best and cand.power > 0.0]
        refined = _refine(basis, a_us, t_linear, best, others, clock)
        newton_steps, dimension, stopped = (
            refined.newton_steps,
            refined.subspace_dimension,
            refined.stopped,
        )
        if refined.weights is not None:
            candidates.append(_candidate(basis, a_us, "refined", refined.weights))
    best = max(candidates, key=lambda cand: cand.power)
    for cand in candidates:
        details[f"{cand.name}_power_db"] = in_unit_db(cand.power)
    details.update(
        chosen=best.name,
        stopped=stopped,
        upper_bound_db=in_unit_db(upper),
        gap_db_bound=_gap_db(upper, best.power),
        newton_steps=newton_steps,
        subspace_dimension=dimension,
        elapsed_ms=clock.elapsed_ms(),
    )
    return Solution(
        weights=best.weights,
        k=best.k if best.name == "dosp" else None,
        orthogonal_rows=best.orthogonal_rows,
        details=details,
        coordinates=best.coordinates,
    )


def _gap_db(upper: float, power: float) -> float:
    """Return ``10 log10(upper / power)`` in dB, at least 0 (powers floored at -300 dB)."""
    return max(linear_to_db(upper) - linear_to_db(power), 0.0)


__all__ = ["DEFAULT_BUDGET_S", "solve"]


METHOD = Method(
    name="auto",
    summary="the best certified precoder found within the real-time budget (DoSP, RZF and a "
    "refinement; details.chosen says which)",
    solve=solve,
    # Its worst case: RZF's passes over S plus its refinement's budget.
    cost=Cost(lambda n, r, m: r * m, paper_seconds=17e-3, floor_seconds=5e-3),
    weak_user=" with the best certified precoder found in real time (details.chosen){bound}; "
    "method `optimal` gives the exact optimum",
)
