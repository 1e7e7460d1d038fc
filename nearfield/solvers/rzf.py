"""RZF: regularised zero-forcing with the regularisation ``mu`` searched for the threshold.

What is implemented
-------------------
The paper's baseline ([RZF_SOPC] in its bibliography) could not be identified
from its citation key, so this module implements the textbook RZF precoder,
with its one parameter chosen for the LER constraint:

``w(mu) = v(mu) / ||v(mu)||``, ``v(mu) ∝ (A A^H + mu I)^-1 a_us``.

With the thin SVD ``A = B Sigma V^H`` (the basis keeps the ``r`` components
above ``sigma_th``; the rest are numerically nil) and ``c = B^H a_us``, scaling
by ``mu`` gives the closed form

``v(mu) = B (f * c) + a_perp``, ``f_j = mu / (sigma_j^2 + mu)``, ``a_perp = a_us - B c``,

so that

- ``v^H a_us = sum_j f_j |c_j|^2 + p_perp`` (real, ``p_perp = ||a_perp||^2``),
- ``||v||^2 = sum_j f_j^2 |c_j|^2 + p_perp``,
- LER amplitude ``v^H a_q = sum_j conj(f_j c_j) S[j, q]`` (plus ``a_perp^H`` of
  the discarded tail, at most ``||v|| * basis.residual``: the certificate counts it),

``P_us(mu) = (v^H a_us)^2 / ||v||^2``. ``mu -> 0`` is zero-forcing onto the
basis' orthogonal complement (``P_us = p_perp``), ``mu -> inf`` is MRT (``P_us = 1``).

``P_us`` is monotone (non-decreasing) in ``mu``. With ``F = sum f_j x_j + p``
and ``G = sum f_j^2 x_j + p`` (``x_j = |c_j|^2``), ``P_us = F^2 / G`` and the
sign of ``d log P_us / d mu`` is that of
``(1/2) sum_{j,k} x_j x_k (f_k - f_j)(f'_j f_k - f'_k f_j) + p sum_j f'_j x_j (1 - f_j)``;
``f' = sigma^2 / (sigma^2 + mu)^2 >= 0``, ``f <= 1``, and
``f'_j f_k - f'_k f_j = (f_j f_k / mu)(s_j/(s_j+mu) - s_k/(s_k+mu))`` has the
sign of ``s_j - s_k`` (``s = sigma^2``), as has ``f_k - f_j``: every term is
``>= 0``. (``tests/test_rzf.py`` checks it numerically.) The largest feasible
``mu`` therefore gives the largest user power.

The search. The target is ``t' = (sqrt(t) - 1.01 rho)^2 (1 - 1e-5)`` with ``rho``
the basis' tail residual, so that the certificate (which adds ``||w|| rho`` to
every amplitude) finds ``w`` below ``t`` and never has to scale it.
``h(s) = log(max_q P_q(e^s) / t')`` with ``s = log mu`` is, on the paper's
scenario, increasing and close to linear in ``s`` (about 10 dB per decade near
the crossing), so secant steps are accurate:

1. ``s_0 = log(sigma_1^2 sqrt(t))``: one full pass over every sample, from the
   compressed ``S`` of :mod:`nearfield.solvers.tiles` (built once per basis:
   3.5 MB read a pass on the paper's LER instead of ``S``'s 25 MB; each
   amplitude within a rigorous bound, 0.03 dB at -80 dB). Its ``_CANDIDATES``
   (64) strongest samples become the candidates, their columns of ``S``
   gathered.
2. On the candidates only (O(r K) per evaluation, in float64: one compiled
   call, :func:`_candidate_peak`), the bracket ``[s_lo, s_hi]``
   (``h(s_lo) <= 0 < h(s_hi)``) is found from ``s_0`` and the slope-1 step
   ``s_0 - h(s_0)`` by secant extrapolation (steps at least doubling), then
   shrunk by the Illinois variant of regula falsi until ``h(s_lo) >=
   log(1 - 1e-4)`` (the max candidate power is within 1e-4 relative below
   ``t'``) or the bracket is narrower than 1e-9 in ``log mu``.
3. The weights ``w(e^s_lo)`` are made, and a full pass on their own coordinates
   ``conj(B^H w) = f conj(c) / ||v||`` checks the samples outside the candidates:
   any whose bound exceeds ``t' (1 - 1e-3)`` joins the candidates and step 2
   resumes from the bracket. Otherwise ``w`` is returned with those coordinates
   (their distance to the product ``B^H w`` bounded as DoSP's are,
   :func:`_coordinate_error_rzf`: 1e-11 of the amplitude's scale on the paper's LER)
   and the pass's bounds of every sample;
   :func:`nearfield.solvers.base.finalize` then certifies it on every sample
   from them, as for any solver, without a pass of its own
   (:func:`nearfield.solvers.tiles.max_amplitude` evaluates exactly the few
   samples the bounds cannot rule out). In the LER's shadow (``p_perp`` under
   DoSP's cancellation floor) the coordinates are not given, as DoSP's are not.

Limits: if even ``mu -> 0`` violates ``t`` (``P_us = p_perp = 0`` exactly), the
smallest ``mu`` searched is returned with a warning and the certificate scales
it; if the largest ``mu`` searched (``1e8 sigma_1^2``, MRT to 1e-8) meets
``t``, it is returned (``regime = "mrt"``). The max LER power is not proven
monotone in ``mu`` (it was increasing on the paper's scenario over 35
decades), so the result is the best ``mu`` of the bracket found, not a global
guarantee.

Cost on the paper's LER (``details``): 2 full passes over the tiles (~0.1 ms
each), 7-14 candidate evaluations (~5 us each), gathering the 64 candidates'
columns of ``S`` (~0.05 ms), ``c = B^H a_us`` and the weights (two N x r
products); the certificate about 0.03 ms more (docs/performance.md).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.points import vector_norm
from nearfield.solvers.base import Solution
from nearfield.solvers.dosp import _UNIT_ROUNDOFF, _coordinate_error, _projection, _unit
from nearfield.solvers.kernels import gather_columns
from nearfield.solvers.method import Cost, Method, method_limit
from nearfield.solvers.results import Coordinates
from nearfield.solvers.tiles import (
    FASTMATH,
    TileBounds,
    column_bounds,
    max_amplitude,
    sample_tiles,
    strongest_columns,
)

#: Strongest samples of the first full pass kept as candidates of the exact search: few,
#: since each is a column gathered from S's blocks (its entries lie 8 kB apart), which costs
#: more than the further pass a larger set sometimes saves (docs/performance.md).
_CANDIDATES = 16
#: Accept when the max candidate power is within this relative amount below the target.
_POWER_TOLERANCE = 1e-4
#: The target is this much (relative) below t, against the rounding of the candidates' sums.
_TARGET_MARGIN = 1e-5
#: The certificate's tail term ||w|| * residual is subtracted from sqrt(t), inflated by this.
_RESIDUAL_SLACK = 1.01
#: ... or when the bracket in log(mu) is this narrow.
_S_TOLERANCE = 1e-9
#: A non-candidate sample whose bound exceeds target (1 - margin) in the final pass joins.
_VERIFY_MARGIN = 1e-3
#: Search range of mu relative to sigma_r^2 (below) and sigma_1^2 (above).
_MU_FLOOR, _MU_CEIL = 1e-6, 1e8
_MAX_ITERATIONS = 100


def prepare(basis: LerBasis) -> None:
    """Build the compressed ``S`` of RZF's full passes for ``basis`` now, not on the first call.

    And compile (or load from numba's disk cache) the kernels of its passes and of the
    certificate's exact maximum, on the first column's own coordinates: a request's
    compute time, which the cost model learns from, must not include that.
    """
    if basis.rank and basis.n_columns:
        x_conj = np.conj(basis.S_blocks[0, :, 0])
        tiles = sample_tiles(basis)
        max_amplitude(basis, tiles, x_conj)
        strongest_columns(tiles, x_conj, _CANDIDATES)
        sigma2 = basis.singular_values[: basis.rank] ** 2
        row = np.ascontiguousarray(basis.S_blocks[0, :, :1].T)
        _candidate_peak(row.real.copy(), row.imag.copy(), x_conj, sigma2, 1.0, np.abs(x_conj) ** 2,
                        0.0)  # fmt: skip


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def _candidate_peak(
    s_re: NDArray[np.float64],
    s_im: NDArray[np.float64],
    c_conj: NDArray[np.complex128],
    sigma2: NDArray[np.float64],
    decay: float,
    c_power: NDArray[np.float64],
    p_perp: float,
) -> float:
    """Return ``max_k |x^T S_k|^2 / ||v||^2`` over the candidates at ``mu = 1 / decay``.

    ``S_k = s_re[k] + j s_im[k]``, ``x = f conj(c)``, ``f_j = 1 / (1 + sigma_j^2 decay)``,
    ``||v||^2 = sum_j f_j^2 |c_j|^2 + p_perp``. One compiled call: the same sums in numpy
    were ten calls, 26 us an evaluation on the paper's LER (about 5 us here).
    """
    r = c_conj.size
    x_re = np.empty(r)
    x_im = np.empty(r)
    norm2 = p_perp
    for j in range(r):
        f = 1.0 / (1.0 + sigma2[j] * decay)
        x_re[j] = c_conj[j].real * f
        x_im[j] = c_conj[j].imag * f
        norm2 += f * f * c_power[j]
    peak = 0.0
    for k in range(s_re.shape[0]):
        row_re = s_re[k]
        row_im = s_im[k]
        acc_re = 0.0
        acc_im = 0.0
        for j in range(r):
            acc_re += row_re[j] * x_re[j] - row_im[j] * x_im[j]
            acc_im += row_re[j] * x_im[j] + row_im[j] * x_re[j]
        peak = max(peak, acc_re * acc_re + acc_im * acc_im)
    return peak / norm2 if norm2 > 0.0 else math.inf


class _RzfProblem:
    """``h(s)`` and the weights of one user, counting the evaluations."""

    def __init__(self, basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> None:
        self.basis = basis
        self.a_us = a_us
        # The certificate adds ||w|| * residual to every amplitude: aim below it.
        limit = max(math.sqrt(t_linear) - _RESIDUAL_SLACK * basis.residual, 0.0)
        self.t = max(limit * limit * (1.0 - _TARGET_MARGIN), 1e-300)
        self.tiles = sample_tiles(basis)
        c_conj, a_perp, user_power_by_k = _projection(basis, a_us)
        self.c_conj = c_conj
        self.c_power = c_conj.real**2 + c_conj.imag**2
        self.a_perp = a_perp
        self.p_perp = float(user_power_by_k[-1])
        self.sigma2 = basis.singular_values[: basis.rank] ** 2
        self.candidates = np.zeros(0, dtype=np.intp)
        self.is_candidate = np.zeros(basis.n_columns, dtype=bool)
        # The candidates' columns of S, as rows, real and imaginary parts apart (compiled loops
        # over floats vectorise; over complex numbers they did not: 11 us an evaluation, not 5).
        self.S_re = np.zeros((0, basis.rank))
        self.S_im = np.zeros((0, basis.rank))
        self.full_passes = 0
        self.candidate_evaluations = 0

    def _f(self, s: float) -> NDArray[np.float64]:
        """Return ``f_j = mu / (sigma_j^2 + mu)`` at ``mu = e^s``."""
        return 1.0 / (1.0 + self.sigma2 * math.exp(-s))

    def _norm2(self, f: NDArray[np.float64]) -> float:
        return float(np.dot(f * f, self.c_power)) + self.p_perp

    def strongest(self, s: float) -> float:
        """Make the columns of the largest estimates of ``P_q / t`` at ``mu = e^s`` the candidates.

        One pass over the tiles (:func:`nearfield.solvers.tiles.strongest_columns`: the
        computed amplitudes', the middle of their bounds, without writing them).
        Returns the largest estimate.
        """
        self.full_passes += 1
        f = self._f(s)
        positions, powers = strongest_columns(self.tiles, self.c_conj * f, _CANDIDATES)
        self._add(positions)
        return float(powers.max()) / (self._norm2(f) * self.t) if powers.size else 0.0

    def add_candidates(self, power: NDArray[np.float64], above: float) -> int:
        """Add the strongest columns of ``power`` (tile order) above ``above``; return the new."""
        new = np.flatnonzero(power > above)
        if new.size > _CANDIDATES:
            new = new[np.argpartition(power[new], new.size - _CANDIDATES)[-_CANDIDATES:]]
        return self._add(new)

    def _add(self, positions: NDArray[np.intp]) -> int:
        """Add the columns at tile-order ``positions`` not yet candidates; return how many."""
        new = self.tiles.columns[positions]
        new = new[~self.is_candidate[new]]
        if new.size:
            self.is_candidate[new] = True
            self.candidates = np.concatenate([self.candidates, new])
            gathered = gather_columns(self.basis.S_blocks, new)  # (K, r)
            self.S_re = np.concatenate([self.S_re, gathered.real])
            self.S_im = np.concatenate([self.S_im, gathered.imag])
        return int(new.size)

    def h(self, s: float) -> float:
        """Return ``log(max over candidates of P_q / t)`` at ``mu = e^s``."""
        self.candidate_evaluations += 1
        ratio = _candidate_peak(
            self.S_re, self.S_im, self.c_conj, self.sigma2, math.exp(-s), self.c_power, self.p_perp
        )
        peak = ratio / self.t
        return math.log(peak) if peak > 0 else -math.inf

    def weights(self, s: float | None) -> NDArray[np.complex128]:
        """Return ``w(e^s)`` (MRT when ``s`` is None), unit norm."""
        if s is None:
            return self.a_us / np.linalg.norm(self.a_us)
        return self._weights(self._f(s))[0]

    def _weights(self, f: NDArray[np.float64]) -> tuple[NDArray[np.complex128], float, float]:
        """Return ``(w, ||v||, ||d||)`` for ``f``: ``v`` as computed, ``d`` its product's factor.

        Without ``a_perp``, ``v = a_us - B d`` with ``d = c (1 - f)``; with it, ``v = a_perp + B d``
        with ``d = c f``.
        """
        if self.a_perp is None:
            d_conj = self.c_conj * (1.0 - f)
            v = self.a_us - np.dot(self.basis.B, np.conj(d_conj))
        else:
            d_conj = self.c_conj * f
            v = self.a_perp + np.dot(self.basis.B, np.conj(d_conj))
        w, norm = _unit(v)
        return w, norm, vector_norm(d_conj)

    def final_pass(
        self, s: float
    ) -> tuple[NDArray[np.complex128], Coordinates | None, TileBounds, float]:
        """Return ``(w, coordinates, bounds, scale)`` at ``mu = e^s``: the check of every sample.

        ``bounds`` are the tiles' bounds of every column for ``x``, and ``P_q / t' <=
        (upper + slack)^2 scale``. Off the LER's shadow (no ``a_perp``), ``x`` is the
        weights' own coordinates ``conj(B^H w) = f conj(c) / ||v||`` (:func:`_coordinate_error_rzf`:
        the certificate then reads these bounds instead of its own pass); in it, ``x = f
        conj(c)``, and ``coordinates`` is None, as DoSP's there.
        """
        self.full_passes += 1
        f = self._f(s)
        w, norm, d_norm = self._weights(f)
        if self.a_perp is None and norm > 0.0:
            x_conj = self.c_conj * f / norm
            bounds = column_bounds(self.tiles, x_conj)
            error = _coordinate_error_rzf(self, norm, d_norm, w, x_conj)
            return w, Coordinates(x_conj, error, bounds), bounds, 1.0 / self.t
        bounds = column_bounds(self.tiles, self.c_conj * f)
        return w, None, bounds, 1.0 / (self._norm2(f) * self.t)

    def user_power(self, s: float) -> float:
        """Return ``P_us(e^s)`` from the closed form, linear."""
        f = self._f(s)
        gain = float(np.dot(f, self.c_power)) + self.p_perp
        return gain * gain / self._norm2(f)


def _coordinate_error_rzf(
    problem: _RzfProblem,
    norm: float,
    d_norm: float,
    w: NDArray[np.complex128],
    x_conj: NDArray[np.complex128],
) -> float:
    """Return a bound of ``||x_conj - conj(B^H w)||`` for ``x_conj = f conj(c) / ||v||``.

    ``w = fl(a_us - B d) / ||v||``. As DoSP's (:func:`nearfield.solvers.dosp._coordinates`:
    the rounding of ``c``, of the product with all ``r`` columns, of the subtraction and the
    division, and ``B``'s orthonormality), with ``||d||`` for ``||c_k||``; and ``d = c fl(1 -
    f)`` where ``x`` has ``c f``: ``c - d`` is off ``c f`` by at most ``u ||d||``, over
    ``||v||``, times 4 for complex arithmetic.
    """
    a_norm = math.sqrt(float(np.vdot(problem.a_us, problem.a_us).real))
    error = _coordinate_error(problem.basis, a_norm, d_norm, problem.basis.rank, norm,
                              vector_norm(w), vector_norm(x_conj))  # fmt: skip
    return float(error) + 4.0 * _UNIT_ROUNDOFF * d_norm / norm


def _bracket(
    problem: _RzfProblem, points: list[tuple[float, float]], s_min: float, s_max: float
) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
    """Return ``((s_lo, h_lo), (s_hi, h_hi))``: a feasible and an infeasible point.

    Extends ``points`` (known ``(s, h)`` pairs) by secant extrapolation with
    steps at least doubling; either end is None if the range ends first.
    """
    points = sorted(points)
    while True:
        feasible = [p for p in points if p[1] <= 0.0]
        infeasible = [p for p in points if p[1] > 0.0]
        lo = max(feasible) if feasible else None
        hi = min((p for p in infeasible if lo is None or p[0] > lo[0]), default=None)
        if lo is not None and hi is not None:
            return lo, hi
        if lo is None and points[0][0] <= s_min:
            return None, points[0]
        if hi is None and points[-1][0] >= s_max:
            return points[-1], None
        # Extrapolate from the (up to) two points nearest the missing side.
        near = points[:2] if lo is None else points[-2:][::-1]
        (sa, ha), gap, slope = near[0], 0.0, 1.0
        if len(near) == 2 and math.isfinite(near[1][1]) and math.isfinite(ha):
            gap = abs(near[1][0] - sa)
            slope = max((near[1][1] - ha) / (near[1][0] - sa), 0.1) if gap else 1.0
        if lo is None:
            s_new = max(sa - max(ha / slope, 2.0 * gap, 1.0), s_min)
        else:
            s_new = min(sa + max(-ha / slope if math.isfinite(ha) else 1.0, 2.0 * gap, 1.0), s_max)
        points.append((s_new, problem.h(s_new)))
        points.sort()


def _illinois(
    problem: _RzfProblem, lo: tuple[float, float], hi: tuple[float, float]
) -> tuple[float, float]:
    """Return ``(s, h)`` feasible with ``h >= log(1 - tol)``, shrinking ``[lo, hi]``."""
    (s_lo, h_lo), (s_hi, h_hi) = lo, hi
    accept = math.log1p(-_POWER_TOLERANCE)
    side = 0
    for _ in range(_MAX_ITERATIONS):
        if h_lo >= accept or s_hi - s_lo <= _S_TOLERANCE:
            break
        if math.isfinite(h_lo):
            s_new = s_lo - h_lo * (s_hi - s_lo) / (h_hi - h_lo)
        else:
            s_new = 0.5 * (s_lo + s_hi)
        # Keep strictly inside the bracket (guards against a stalled end).
        s_new = min(max(s_new, s_lo + 1e-3 * (s_hi - s_lo)), s_hi - 1e-3 * (s_hi - s_lo))
        h_new = problem.h(s_new)
        if h_new <= 0.0:
            s_lo, h_lo = s_new, h_new
            if side == -1:
                h_hi *= 0.5  # Illinois: halve the stale end's value
            side = -1
        else:
            s_hi, h_hi = s_new, h_new
            if side == 1 and math.isfinite(h_lo):
                h_lo *= 0.5
            side = 1
    # h_lo may have been halved by the Illinois rule: return the true value.
    return s_lo, problem.h(s_lo)


def solve(basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Solution:
    """Return the RZF precoder with the largest ``mu`` meeting ``t_linear`` on the samples.

    As :func:`search`, without the last pass's sample powers.
    """
    return search(basis, a_us, t_linear, with_powers=False)[0]


def search(
    basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float, with_powers: bool = True
) -> tuple[Solution, NDArray[np.float64] | None]:
    """Return the RZF precoder of :func:`solve` and the sample powers of its final pass.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    a_us : ndarray, shape (N,), complex128
        The user's unit-norm steering vector.
    t_linear : float
        Threshold ``t`` on ``|w^H a_q|^2``, linear.
    with_powers : bool
        Whether to return the last pass's sample powers (None otherwise).

    Returns
    -------
    Solution
        The precoder; ``details`` holds ``mu`` (the regularisation, in the units of
        ``sigma^2``: the steering vectors have unit norm), ``log10_mu``,
        ``regime`` (``"rzf"``, ``"mrt"`` or ``"zf-infeasible"``),
        ``full_passes`` (evaluations on all ``Q`` samples),
        ``candidate_evaluations`` (exact evaluations on the candidates),
        ``evaluations`` (their sum) and ``candidates``.
    ndarray, shape (M,), float64, or None
        ``P_q / t'`` of the returned weights on every column of ``S`` (``t'``
        the search's target, a little below ``t``), estimated by the final
        pass over the tiles (within 0.03 dB at the limit); None when there was
        none (regime ``zf-infeasible``, no basis).
    """
    if not np.any(a_us):  # behind every element (a pattern's null): nothing reaches the user
        zero = np.zeros(basis.n_elements, dtype=np.complex128)
        return Solution(weights=zero, details={"regime": "mrt", "mu": 0.0}), None
    problem = _RzfProblem(basis, a_us, t_linear)
    sigma2 = problem.sigma2
    if sigma2.size == 0 or sigma2[0] <= 0:
        return Solution(weights=problem.weights(None), details={"regime": "mrt", "mu": 0.0}), None
    s_min = math.log(_MU_FLOOR * max(float(sigma2[-1]), 1e-300))
    s_max = math.log(_MU_CEIL * float(sigma2[0]))
    s0 = min(max(math.log(float(sigma2[0]) * math.sqrt(t_linear)), s_min), s_max)

    h0 = math.log(max(problem.strongest(s0), 1e-300))
    s1 = min(max(s0 - h0, s_min), s_max)
    points = [(s0, problem.h(s0))]
    if s1 != s0:
        points.append((s1, problem.h(s1)))

    regime = "rzf"
    s_best = s0
    last: tuple[TileBounds, float] | None = None  # the last full check's bounds and scale
    weights: NDArray[np.complex128] | None = None  # and weights
    coordinates: Coordinates | None = None
    for _ in range(_MAX_ITERATIONS):
        lo, hi = _bracket(problem, points, s_min, s_max)
        if lo is None:
            regime, s_best, last = "zf-infeasible", s_min, None
            break
        s_best = lo[0] if hi is None else _illinois(problem, lo, hi)[0]
        # Full check: samples outside the candidates whose bound reaches t' (1 - margin) join
        # them: (upper + slack)^2 scale > 1 - margin, compared on the amplitudes.
        weights, coordinates, bounds, scale = problem.final_pass(s_best)
        last = bounds, scale
        reach = math.sqrt((1.0 - _VERIFY_MARGIN) / scale) - bounds.slack
        if problem.add_candidates(bounds.upper, above=reach) == 0:
            regime = "rzf" if hi is not None else "mrt"
            break
        points = [(s, problem.h(s)) for s, _h in ([lo] if hi is None else [lo, hi])]
    if weights is None or regime == "zf-infeasible":
        weights, coordinates = problem.weights(s_best), None
    final_powers: NDArray[np.float64] | None = None
    if last is not None and with_powers:  # the estimates, in the columns' own order
        bounds, scale = last
        estimate = 0.5 * (bounds.lower + bounds.upper)
        final_powers = np.empty_like(estimate)
        final_powers[problem.tiles.columns] = estimate * estimate * scale
    mu = math.exp(s_best)
    warnings: tuple[str, ...] = ()
    if regime == "zf-infeasible":
        warnings = ("even the smallest regularisation violates the threshold on the LER",)
    solution = Solution(
        weights=weights,
        coordinates=coordinates,
        details={
            "mu": mu,
            "log10_mu": math.log10(mu),
            "regime": regime,
            "full_passes": problem.full_passes,
            "candidate_evaluations": problem.candidate_evaluations,
            "evaluations": problem.full_passes + problem.candidate_evaluations,
            "candidates": int(problem.candidates.size),
        },
        warnings=warnings,
    )
    return solution, final_powers


__all__ = ["search", "solve"]


METHOD = Method(
    name="rzf",
    summary="regularised zero-forcing over the LER's samples, the regularisation searched for "
    "the most user power that meets the threshold",
    solve=solve,
    cost=Cost(lambda n, r, m: r * m, paper_seconds=3e-3, floor_seconds=0.5e-3),
    weak_user=method_limit("no regularisation of zero-forcing does better here"),
)
