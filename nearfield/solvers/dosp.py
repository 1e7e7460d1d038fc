"""DoSP: Dominant Subspace Projection (the paper's eqs. 9-12 and decreasing search).

With ``c = B^H a_us`` and ``k`` basis vectors kept,

- ``a_proj = a_us - B[:, :k] c[:k]``, ``w = a_proj / ||a_proj||``;
- ``P_us(k) = ||a_proj||^2 = p_perp + sum_{j >= k} |c_j|^2`` with
  ``p_perp = ||a_us - B c||^2``;
- LER amplitude ``w^H a_q = amp_k[q] / ||a_proj||`` with
  ``amp_k = sum_{j >= k} conj(c_j) S[j, :]``.

``k`` is feasible when ``max_q |amp_k[q]|^2 <= t P_us(k)``. The decreasing
search starts at ``k = r`` (``amp_r = 0``: always feasible) and stops at the
first infeasible ``k``; the last feasible one is ``k_opt``.

Speed. The step-by-step update ``amp_{k-1} = amp_k + conj(c_{k-1}) S[k-1, :]``
costs O(Q) per step. The search (:func:`nearfield.solvers.kernels.decreasing_search`,
compiled) gives the same ``k`` while touching far less of ``S``: the samples
are split into fine blocks ``b`` of 128 and for each the triangle inequality
bounds ``max_{q in b} |amp_k[q]| <= M_b + sum_{k <= j < k_b} |c_j| max_{q in b}
|S[j, q]|`` from the exact maximum ``M_b`` at the last ``k_b`` where ``b``
was evaluated. Steps where every bound is below the limit are feasible for
O(blocks) work; a fine block whose bound is not is brought up to date exactly
(rows ``k..k_b`` only) and checked. A step is declared infeasible only from
an exact evaluation, so ``k_opt`` is the step-by-step search's. On the
paper's scenario the bounds prove ``k >= 134`` feasible outright and a few
blocks at ``k = 133`` show the violation. A batch (:func:`solve_rows`) does
its projections and weights as matrix products over users and runs this same
search user by user.

Vector-matrix products here (and in the certificate and RZF) are written
``np.dot``, not ``@``: both call the same BLAS routine (the same bits), but
``@`` with a 1-D operand keeps the GIL for the whole call, so threads doing
them (a batch shared among threads, a thread-pool request beside the event
loop) were serialised: two threads of 400 such products took 2.6x as long
as one, against 1.6x with ``np.dot``.

``p_perp`` is ``||a_us||^2 - ||c||^2`` when that is above ``1e-4 ||a_us||^2``
(rounding then costs at most 2e-7 relative, the worst case of
:func:`projection_uncertainty`; about 1e-11 seen).
Below it (users inside the LER or in its "shadow", where ``P_us`` can be
1e-12) the search runs with that uncertainty on ``p_perp`` and the exact
``||a_us - B c||^2`` is computed only when it could change ``k``
(:func:`_solve_one`). Nothing assumes ``||a_us|| = 1`` (element
patterns and spherical spreading give other norms): ``P_us(k) = ||a_proj||^2``
because ``a_proj`` is orthogonal to ``B_k c_k``.
"""

from __future__ import annotations

import math
import weakref

import numpy as np
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.points import divide_in_place, vector_norm
from nearfield.solvers import kernels
from nearfield.solvers.base import coordinate_slack, head_column_norms, row_norms_squared
from nearfield.solvers.method import Cost, Method, method_limit
from nearfield.solvers.results import BatchSolution, Coordinates, Solution

_EXHAUSTIVE_BLOCK = 16
_CANCELLATION_FLOOR = 1e-4
#: In the shadow, a user's coordinates are given when their error adds at most this share of
#: the limit's amplitude to the certificate (0.009 dB); else the certificate makes B^H w.
_SHADOW_SLACK = 1e-3


def _coefficients(
    basis: LerBasis, a_us: NDArray[np.complex128], single: bool = False
) -> tuple[NDArray[np.complex128], NDArray[np.float64], float, float]:
    """Return ``(conj(c), tail, ||a_us||^2, ||a_us||^2 - ||c||^2)``.

    ``tail[k] = sum_{j >= k} |c_j|^2`` for ``k = 0..r-1``. ``single``: ``c`` from
    the complex64 copy of ``B`` in single precision (:func:`design`'s precision).
    """
    if single:
        a32 = np.conj(a_us).astype(np.complex64)
        c_conj = np.dot(a32, basis.complex64_columns()).astype(np.complex128)
    else:
        c_conj = np.dot(np.conj(a_us), basis.B)
    tail = kernels.tail_powers(c_conj)
    norm2 = float(np.vdot(a_us, a_us).real)
    return c_conj, tail, norm2, norm2 - float(tail[0]) if tail.size else norm2


def _powers_by_k(tail: NDArray[np.float64], p_perp: float) -> NDArray[np.float64]:
    """Return ``P_us(k) = p_perp + sum_{j >= k} |c_j|^2`` for ``k = 0..r``."""
    user_power_by_k = np.empty(tail.size + 1)
    user_power_by_k[-1] = p_perp
    user_power_by_k[:-1] = p_perp + tail
    return user_power_by_k


def _exact_perp(
    basis: LerBasis, a_us: NDArray[np.complex128], c_conj: NDArray[np.complex128]
) -> tuple[NDArray[np.complex128], float]:
    """Return ``(a_perp, ||a_perp||^2)`` with ``a_perp = a_us - B c``."""
    a_perp = a_us - np.dot(basis.B, np.conj(c_conj))
    return a_perp, float(np.vdot(a_perp, a_perp).real)


def _projection(
    basis: LerBasis, a_us: NDArray[np.complex128]
) -> tuple[NDArray[np.complex128], NDArray[np.complex128] | None, NDArray[np.float64]]:
    """Return ``(conj(c), a_perp or None, P_us(k) for k = 0..r)``.

    ``a_perp = a_us - B c`` is computed (and returned) whenever ``||a_us||^2 -
    ||c||^2`` is below the cancellation floor, where it is too small to be
    trusted (RZF and the exhaustive search use it; DoSP's :func:`solve` needs
    it less often).
    """
    c_conj, tail, norm2, p_perp = _coefficients(basis, a_us)
    a_perp = None
    if p_perp < _CANCELLATION_FLOOR * norm2:
        a_perp, p_perp = _exact_perp(basis, a_us, c_conj)
    return c_conj, a_perp, _powers_by_k(tail, p_perp)


def _weights(
    basis: LerBasis,
    a_us: NDArray[np.complex128],
    c_conj: NDArray[np.complex128],
    a_perp: NDArray[np.complex128] | None,
    k: int,
) -> tuple[NDArray[np.complex128], float]:
    """Return ``(w, ||a_proj||)``: ``w = a_proj / ||a_proj||`` keeping ``k`` basis vectors.

    ``w`` is zero if ``a_proj`` is.
    """
    if a_perp is None:
        a_proj = a_us - np.dot(basis.B[:, :k], np.conj(c_conj[:k]))
    else:
        a_proj = a_perp + np.dot(basis.B[:, k:], np.conj(c_conj[k:]))
    return _unit(a_proj)


def _unit(a_proj: NDArray[np.complex128]) -> tuple[NDArray[np.complex128], float]:
    """Return ``(a_proj / ||a_proj||, ||a_proj||)``, divided in place (zero if it is zero)."""
    norm = vector_norm(a_proj)
    if norm == 0.0:
        return np.zeros_like(a_proj), 0.0
    divide_in_place(a_proj, norm)
    return a_proj, norm


def decreasing_search(
    basis: LerBasis,
    c_conj: NDArray[np.complex128],
    user_power_by_k: NDArray[np.float64],
    t_linear: float,
) -> int:
    """Return ``k_opt`` of the paper's decreasing search from ``k_init = r``.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    c_conj : ndarray, shape (r,)
        ``conj(B^H a_us)``.
    user_power_by_k : ndarray, shape (r + 1,)
        ``P_us(k)``, linear.
    t_linear : float
        Threshold ``t``, linear.
    """
    k, _certain = kernels.decreasing_search(
        np.ascontiguousarray(c_conj), *_limits(user_power_by_k, t_linear, 0.0),
        basis.S_blocks, basis.fine_row_max,
    )  # fmt: skip
    return int(k)


def _limits(
    user_power_by_k: NDArray[np.float64], t_linear: float, uncertainty: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return the search's pessimistic and optimistic amplitude limits (see :func:`_search`)."""
    if uncertainty:
        # P_us(k) = p_perp + tail[k], and the exact p_perp is a norm: at least 0 and at least
        # the computed one less the uncertainty. Only the p_perp part is lowered, so that the
        # steps near r, where tail[k] is tiny too, are not all refused for a tiny p_perp.
        p_perp = float(user_power_by_k[-1])
        low = user_power_by_k - min(uncertainty, p_perp)
        limit = np.sqrt(t_linear * low)
        high = np.sqrt(t_linear * np.maximum(user_power_by_k + uncertainty, 0.0))
        return limit, high
    limit = np.sqrt(t_linear * user_power_by_k)
    return limit, limit


def _search(
    basis: LerBasis,
    c_conj: NDArray[np.complex128],
    tail: NDArray[np.float64],
    p_perp: float,
    t_linear: float,
    uncertainty: float = 0.0,
) -> tuple[int, bool, float]:
    """Return ``(k_opt, certain, peak)``: the search with ``p_perp`` known to ``+- uncertainty``.

    ``P_us(k) = p_perp + tail[k]`` (:func:`_coefficients`' ``tail``), the limits made
    in the search's own compiled call (:func:`kernels.search_user`: those of
    :func:`_limits`, bit for bit). Feasibility is decided against the pessimistic
    ``P_us(k) - min(uncertainty,
    p_perp)`` (the exact ``p_perp`` is a norm, at least 0), so every step above
    ``k_opt`` is feasible for the exact powers too; ``certain``
    says the step that stopped the search is infeasible for the optimistic
    ``P_us(k) + uncertainty`` as well, i.e. ``k_opt`` is the exact powers' own.
    ``peak`` is ``max_q |sum_{j >= k_opt} conj(c_j) S[j, q]|`` (-1 when not ``certain``),
    found from where the search stopped, for the certificate of the weights.
    """
    k, certain, peak = kernels.search_user(
        np.ascontiguousarray(c_conj), tail, p_perp, t_linear, uncertainty,
        basis.S_blocks, basis.fine_row_max,
    )  # fmt: skip
    return k, certain, peak


def max_amplitude_by_k(basis: LerBasis, c_conj: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``max_q |amp_k[q]|`` for every ``k = 0..r`` (O(r M), block by block)."""
    r = basis.rank
    out = np.zeros(r + 1)
    for block in basis.S_blocks:  # zero padding adds |0| = 0: harmless for a maximum
        carry = np.zeros(block.shape[1], dtype=np.complex128)
        for hi in range(r, 0, -_EXHAUSTIVE_BLOCK):
            lo = max(hi - _EXHAUSTIVE_BLOCK, 0)
            # Rows hi-1, hi-2, ..., lo accumulated onto the running sum.
            terms = c_conj[lo:hi, None] * block[lo:hi]
            partial = np.cumsum(terms[::-1], axis=0)
            partial += carry
            peak = np.sqrt(np.max(partial.real**2 + partial.imag**2, axis=1))[::-1]
            np.maximum(out[lo:hi], peak, out=out[lo:hi])
            carry = partial[-1]
    return out


def max_ler_power_by_k(basis: LerBasis, a_us: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``max_q |w_k^H a_q|^2`` for every ``k = 0..r`` (the paper's Fig. 3), linear."""
    c_conj, _, user_power_by_k = _projection(basis, a_us)
    amp = max_amplitude_by_k(basis, c_conj)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(user_power_by_k > 0, amp**2 / user_power_by_k, np.inf)


def solve(basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Solution:
    """Return DoSP's precoder for the user steering vector ``a_us`` and threshold ``t_linear``.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis (``k_init = r``).
    a_us : ndarray, shape (N,), complex128
        The user's unit-norm steering vector.
    t_linear : float
        Threshold ``t`` on ``|w^H a_q|^2``, linear (``10**(threshold_db/10)``).
    """
    weights, k, c_conj, coordinates = _solve_one(basis, a_us, t_linear)
    return Solution(
        weights=weights,
        k=k,
        orthogonal_rows=k,
        details={"k_init": basis.rank},
        coefficients=c_conj,
        coordinates=coordinates,
    )


def _solve_one(
    basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float
) -> tuple[NDArray[np.complex128], int, NDArray[np.complex128], Coordinates | None]:
    """Return ``(w, k, conj(c), coordinates)`` of DoSP for one user (see the module notes).

    ``p_perp = ||a_us||^2 - ||c||^2`` is used as it is when it is above the
    cancellation floor. Below it (users in the LER's shadow) the search is run
    with ``p_perp`` known to :func:`projection_uncertainty`, and the exact
    ``a_perp = a_us - B c`` (one more product with ``B``) is computed only
    when that uncertainty could decide ``k``: the search is then run again
    with the exact powers (on the 32 x 32 array's box: for 42 of 400 users
    around it, all of whom DoSP cannot serve above ``t``; lowering the whole
    ``P_us(k)`` by the uncertainty instead of its ``p_perp`` part sent 179
    there). ``w`` is ``a_perp + B[:, k:] c[k:]`` when ``a_perp`` is known,
    ``a_us - B[:, :k] c[:k]`` otherwise: both have rounding errors of the order
    of ``u ||a_us||``, whatever ``||a_proj||`` (the certificate bounds their
    leak into the LER exactly, through ``B^H w``). ``coordinates`` is ``conj(B^H
    w)`` without the product (:func:`_coordinates`); in the shadow only when
    ``a_perp`` was not needed and their error bound, which grows as ``||a_proj||``
    shrinks, adds at most ``_SHADOW_SLACK`` of the limit's amplitude (None
    otherwise: the certificate makes the product).
    """
    c_conj, tail, norm2, p_perp = _coefficients(basis, a_us)
    floor = _CANCELLATION_FLOOR * norm2
    if p_perp >= floor:
        k, _, peak = _search(basis, c_conj, tail, p_perp, t_linear)
        w, projected_norm = _weights(basis, a_us, c_conj, None, k)
        coordinates = _coordinates(basis, c_conj, k, norm2, projected_norm, vector_norm(w), peak)
        return w, k, c_conj, coordinates
    uncertainty = projection_uncertainty(basis, norm2)
    k, certain, peak = _search(basis, c_conj, tail, p_perp, t_linear, uncertainty)
    if not certain:
        a_perp, p_perp = _exact_perp(basis, a_us, c_conj)
        k = decreasing_search(basis, c_conj, _powers_by_k(tail, p_perp), t_linear)
        return _weights(basis, a_us, c_conj, a_perp, k)[0], k, c_conj, None
    w, projected_norm = _weights(basis, a_us, c_conj, None, k)
    coordinates = _coordinates(basis, c_conj, k, norm2, projected_norm, vector_norm(w), peak)
    # Their error grows as ||a_proj|| shrinks; they serve while the certificate's share of it
    # (times max_q ||S_q||) stays below _SHADOW_SLACK of the limit's amplitude.
    allowed = _SHADOW_SLACK * math.sqrt(t_linear)
    if coordinates is not None and not coordinate_slack(basis, coordinates.error) <= allowed:
        coordinates = None
    return w, k, c_conj, coordinates


FloatLike = float | NDArray[np.float64]
IntLike = int | NDArray[np.intp]


def _gamma(n: IntLike) -> FloatLike:
    """Return Higham's ``gamma_n = n u / (1 - n u)`` in float64 (``u = 2^-53``)."""
    return n * _UNIT_ROUNDOFF / (1.0 - n * _UNIT_ROUNDOFF)


def _coordinates(
    basis: LerBasis,
    c_conj: NDArray[np.complex128],
    k: int,
    norm2: float,
    projected_norm: float,
    w_norm: float,
    peak: float | None = None,
) -> Coordinates | None:
    """Return ``conj(B^H w)`` of ``w = fl(a_us - B_k c_k) / n`` (``n = projected_norm``), bounded.

    In exact arithmetic it is ``conj(c)`` with its first ``k`` entries 0, over
    ``n``: ``B^H B = I``. As computed, ``B^H w`` differs from that by the
    rounding of ``c`` (``gamma_N ||a||`` an entry), of ``B_k c_k`` and the
    subtraction (``gamma_(k+1) sqrt(k) ||c_k|| + u (||a|| + ||c_k||)`` in norm), ``B``'s
    orthonormality ``eta ||c_k||`` (:func:`orthonormality_error`), all over
    ``n``, then the division's ``u ||w||`` and the quotient's own ``u ||x||``;
    times 4 for complex arithmetic and ``1 + eta`` for ``||B||``. On the paper's
    basis 1.4e-11 of ``||a||`` (4e-16 seen): 4e-7 of the amplitude at -88 dB.
    None when ``n`` is 0. ``peak``: the search's maximum amplitude at ``k``
    (:func:`_search`), whose quotient by ``n`` is kept as theirs for the certificate:
    it is of ``c / n``, not of the rounded quotients, and the two differ by at most
    ``u ||x|| ||S_q||``, which the error's ``u ||x||`` term covers.
    """
    if not projected_norm > 0.0:
        return None
    x_conj, head, x_norm = kernels.projected_coordinates(c_conj, k, projected_norm)
    error = _coordinate_error(basis, math.sqrt(norm2), head, k, projected_norm, w_norm, x_norm)
    scaled_peak = None if peak is None or peak < 0.0 else peak / projected_norm
    return Coordinates(x_conj, float(error), peak=scaled_peak, w_norm=w_norm)


def _coordinate_error(
    basis: LerBasis,
    a_norm: FloatLike,
    head: FloatLike,
    k: IntLike,
    projected_norm: FloatLike,
    w_norm: FloatLike,
    x_norm: FloatLike,
) -> FloatLike:
    """Return :func:`_coordinates`' error bound, for one user or (arrays) many at once.

    ``head = ||c_k||``; the other figures as there (``x_norm`` that of the coordinates).
    The products of a batch are sums of the same terms (in another order), so the
    same bound holds for them.
    """
    eta, product_rounding = _coordinate_constants(basis)
    # One user's figures are Python floats: math.sqrt keeps them so (numpy scalars cost more).
    root_k = np.sqrt(k) if isinstance(k, np.ndarray) else math.sqrt(k)
    rounding = (
        product_rounding * a_norm
        + eta * head
        + (root_k * _gamma(k + 1) + _UNIT_ROUNDOFF) * head
        + _UNIT_ROUNDOFF * a_norm
    )
    error = 4.0 * (1.0 + eta) * rounding / projected_norm
    return error + 4.0 * _UNIT_ROUNDOFF * (w_norm + x_norm)


# --- Design precision, for a radio with hardware: the weights are the quantiser's target. ---


def design(basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Solution:
    """Return DoSP's weights for a radio with hardware: :func:`solve` at design precision.

    On such a radio the weights are only the quantiser's target: what is
    certified is the emitted codes, from scratch
    (:mod:`nearfield.solvers.hardware.certificate`). So ``B^H a_us`` and the
    projection are single-precision BLAS products with ``B`` rounded to complex64
    (:meth:`nearfield.basis.LerBasis.complex64_columns`: half the bytes of ``B``
    read, twice, and twice the lanes: 0.55-0.6x the time of the double products
    here), whose error (about 1e-6 of ``||a_us||`` in ``c``) moves the target's
    LER power far below the quantisation error's. The search is DoSP's own, on
    those coefficients. Users whose projection cancels (``p_perp`` under the
    cancellation floor: inside the LER or in its shadow) get :func:`solve`
    itself, whose exact ``p_perp`` they need. ``coefficients`` is not set: the
    weak-user bound computes its own exact ones.
    """
    a_us = np.ascontiguousarray(a_us, dtype=np.complex128)
    c_conj, tail, norm2, p_perp = _coefficients(basis, a_us, single=True)
    if p_perp < _CANCELLATION_FLOOR * norm2:
        return solve(basis, a_us, t_linear)
    k = decreasing_search(basis, c_conj, _powers_by_k(tail, p_perp), t_linear)
    kept = np.conj(c_conj[:k]).astype(np.complex64)
    weights, _ = _unit(a_us - np.dot(basis.complex64_columns()[:, :k], kept))
    return Solution(weights=weights, k=k, orthogonal_rows=k, details={"k_init": basis.rank})


#: :func:`orthonormality_error` of each basis (computed once).
_ORTHONORMALITY: weakref.WeakKeyDictionary[LerBasis, float] = weakref.WeakKeyDictionary()
_UNIT_ROUNDOFF = 2.0**-53


#: :func:`_coordinate_constants` of each basis (computed once).
_COORDINATE_CONSTANTS: weakref.WeakKeyDictionary[LerBasis, tuple[float, float]] = (
    weakref.WeakKeyDictionary()
)


def _coordinate_constants(basis: LerBasis) -> tuple[float, float]:
    """Return ``(eta, sqrt(r) gamma_N)``: :func:`_coordinate_error`'s figures of the basis."""
    constants = _COORDINATE_CONSTANTS.get(basis)
    if constants is None:
        constants = (
            orthonormality_error(basis),
            math.sqrt(basis.rank) * _gamma(basis.n_elements),
        )
        _COORDINATE_CONSTANTS[basis] = constants
    return constants


def projection_uncertainty(basis: LerBasis, norm2: float) -> float:
    """Return a bound of the error of ``p_perp = ||a||^2 - ||B^H a||^2`` as computed, linear.

    For ``||a||^2 = norm2``: each entry of ``c = B^H a`` is off by at most
    ``gamma_N ||a||`` (``gamma_n = n u / (1 - n u)``, ``u = 2^-53``; unit
    columns of ``B``), so ``||c||^2`` by ``2 sqrt(r) gamma_N norm2`` and the
    two sums by ``gamma_(N + r) norm2``; ``B``'s columns are orthonormal only to
    ``eta = ||B^H B - I||_F``, which moves ``||a - B c||^2`` from ``||a||^2 -
    ||c||^2`` by at most ``eta norm2``. The sum, times 4 for complex
    arithmetic, is about ``2e-11 norm2`` on a 1024-element basis: 1e4 times the
    errors seen, and 2e-7 of the least ``p_perp`` the floor takes as it is.
    """
    n, r = basis.B.shape
    eta = orthonormality_error(basis)
    return 4.0 * (2.0 * math.sqrt(r) * _gamma(n) + _gamma(n + r) + eta) * norm2


def orthonormality_error(basis: LerBasis) -> float:
    """Return ``eta = ||B^H B - I||_F`` of ``basis`` (one ``r x r`` Gram matrix, computed once).

    Its own float64 evaluation, off by at most ``gamma_N`` an entry, is added (``r gamma_N``).
    """
    eta = _ORTHONORMALITY.get(basis)
    if eta is None:
        gram = np.dot(basis.B_conj.T, basis.B)
        gram[np.diag_indices_from(gram)] -= 1.0
        n, r = basis.B.shape
        eta = float(np.linalg.norm(gram)) + r * _gamma(n)
        _ORTHONORMALITY[basis] = eta
    return eta


def prepare(basis: LerBasis) -> None:
    """Compile the search's kernel, measure ``B``'s orthonormality and ``S``'s columns now."""
    kernels.warm_up(basis.S_blocks, basis.fine_row_max)
    orthonormality_error(basis)
    head_column_norms(basis)


def solve_exhaustive(basis: LerBasis, a_us: NDArray[np.complex128], t_linear: float) -> Solution:
    """Return DoSP with the smallest feasible ``k`` over all ``k = 0..r`` (never worse).

    Same parameters as :func:`solve`. Costs O(r Q) instead of the search's
    O((r - k_opt) Q), about 10 ms on the paper's LER.
    """
    c_conj, a_perp, user_power_by_k = _projection(basis, a_us)
    feasible = max_amplitude_by_k(basis, c_conj) ** 2 <= t_linear * user_power_by_k
    k = int(np.argmax(feasible))  # k = r is always feasible, so some entry is True
    return Solution(
        weights=_weights(basis, a_us, c_conj, a_perp, k)[0],
        k=k,
        orthogonal_rows=k,
        details={"k_init": basis.rank},
    )


# --- Batched DoSP: many users at once, the same k and w as solve() one by one. ---

#: Users projected together (their ``B^H a`` and weights: one matrix product each).
BATCH_USERS = 512


def _projection_batch(
    basis: LerBasis, rows: NDArray[np.complex128]
) -> tuple[NDArray[np.complex128], NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    """Return ``(conj(c), cancelled, P_us(k), ||a_u||^2)`` for the steering vectors ``rows`` (U, N).

    ``conj(c)`` and ``P_us(k)`` have one column per user (shapes ``(r, U)`` and
    ``(r + 1, U)``). ``cancelled`` flags the users whose ``1 - ||c||^2`` is below
    the cancellation floor: :func:`solve_rows` solves them with
    :func:`_solve_one` itself, since their ``w`` is so sensitive to rounding
    (``||a_proj||`` can be 1e-12) that it must come from the very same
    operations as one-by-one DoSP's.
    """
    c = rows @ basis.B_conj  # (U, r): row u is (B^H a_u)^T
    c_power = c.real**2 + c.imag**2
    tail = np.cumsum(c_power[:, ::-1], axis=1)[:, ::-1]
    norms = row_norms_squared(rows)
    p_perp = norms - tail[:, 0] if tail.shape[1] else norms
    user_power_by_k = np.empty((basis.rank + 1, rows.shape[0]))
    user_power_by_k[-1] = p_perp
    user_power_by_k[:-1] = (tail + p_perp[:, None]).T
    return np.conj(c.T), p_perp < _CANCELLATION_FLOOR * norms, user_power_by_k, norms


def solve_rows(basis: LerBasis, rows: NDArray[np.complex128], t_linear: float) -> BatchSolution:
    """Return DoSP's raw precoders for many users at once (vectorised over users).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis (``k_init = r``).
    rows : ndarray, shape (U, N), complex128
        The users' unit-norm steering vectors, one per row (C-ordered is
        fastest: ``steering_matrix(..., order="F").T``).
    t_linear : float
        Threshold ``t``, linear.

    Returns
    -------
    BatchSolution
        Row ``u`` of its weights has the ``k`` of ``solve(basis, rows[u],
        t_linear)`` and its ``w`` to rounding (~1e-15): the projections and
        the weights are the same computations, done as matrix products over
        users (:data:`BATCH_USERS` at a time) instead of vector products, and
        the search is the same compiled search, user by user. The users whose
        projection cancels (inside the LER or in its shadow) are solved one by
        one, by the very code of :func:`solve`.
    """
    rows = np.asarray(rows, dtype=np.complex128)
    if rows.ndim != 2 or rows.shape[1] != basis.n_elements:
        raise ValueError(f"rows must have shape (U, N={basis.n_elements}), got {rows.shape}")
    rows = np.ascontiguousarray(rows)
    n_users = rows.shape[0]
    weights = np.empty((n_users, basis.n_elements), dtype=np.complex128)
    k = np.zeros(n_users, dtype=np.intp)
    coordinates = np.empty((n_users, basis.rank), dtype=np.complex128)
    coefficients = np.empty((n_users, basis.rank), dtype=np.complex128)
    errors = np.empty(n_users)
    peaks = np.full(n_users, np.nan)  # the search's maxima, as _coordinates keeps them
    chunk = BATCH_USERS
    for start in range(0, n_users, chunk):
        stop = min(start + chunk, n_users)
        part, out = rows[start:stop], weights[start:stop]
        c_conj, cancelled, user_power_by_k, row_norms = _projection_batch(basis, part)
        coefficients[start:stop] = c_conj.T
        # The compiled search, user by user, in one call over the users (their rows of
        # coefficients contiguous): a lock-step search over users with matrix products is
        # slower on every LER measured (docs/design.md), and the one call holds no GIL.
        k_found, peak_part = kernels.search_many(
            coefficients[start:stop], user_power_by_k, t_linear, ~cancelled,
            basis.S_blocks, basis.fine_row_max,
        )  # fmt: skip
        k_part = k_found.astype(np.intp)
        # w = (a - B c_kept) / ||.||, written straight into the output rows; the product
        # stops at the part's largest k (the columns past it are kept by no user).
        kept = np.arange(basis.rank)[None, :] < k_part[:, None]
        widest = int(k_part.max(initial=0))
        np.matmul(
            np.where(kept[:, :widest], -np.conj(c_conj.T[:, :widest]), 0.0),
            basis.B.T[:widest], out=out,
        )  # fmt: skip
        out += part
        norms = np.sqrt(row_norms_squared(out))
        divisors = np.where(norms > 0, norms, 1.0)[:, None]  # a zero row stays zero
        divide_in_place(out, divisors)
        # The coordinates of B^H w, as _coordinates makes them one user at a time.
        x_part = np.where(kept, 0.0, c_conj.T) / divisors
        heads = np.sqrt(np.sum(np.where(kept, np.abs(c_conj.T) ** 2, 0.0), axis=1))
        errors[start:stop] = _coordinate_error(
            basis, np.sqrt(row_norms), heads, k_part, norms,
            np.sqrt(row_norms_squared(out)), np.sqrt(row_norms_squared(x_part)),
        )  # fmt: skip
        errors[start:stop][(norms == 0) | cancelled] = np.nan
        coordinates[start:stop] = x_part
        peaks[start:stop] = peak_part / np.where(norms > 0, norms, np.nan)
        for u in np.flatnonzero(cancelled):
            out[u], k_part[u], coefficients[start + u], known = _solve_one(basis, part[u], t_linear)
            if known is not None:  # as solve() gives them, so the certificate is the same
                coordinates[start + u], errors[start + u] = known.x_conj, known.error
                peaks[start + u] = np.nan if known.peak is None else known.peak
        k[start:stop] = k_part
    return BatchSolution(
        weights=weights, k=k, orthogonal_rows=k, details={"k_init": basis.rank},
        coordinates=coordinates, coordinate_errors=errors, coordinate_peaks=peaks,
        coefficients=coefficients,
    )  # fmt: skip


def solve_batch(
    basis: LerBasis, a_users: NDArray[np.complex128], t_linear: float
) -> list[Solution]:
    """Return DoSP's precoders for many users at once, in order (see :func:`solve_rows`).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis (``k_init = r``).
    a_users : ndarray, shape (N, U), complex128
        The users' unit-norm steering vectors, one per column.
    t_linear : float
        Threshold ``t``, linear.
    """
    a_users = np.asarray(a_users, dtype=np.complex128)
    if a_users.ndim != 2 or a_users.shape[0] != basis.n_elements:
        raise ValueError(f"a_users must have shape (N={basis.n_elements}, U), got {a_users.shape}")
    return solve_rows(basis, a_users.T, t_linear).solutions()


def _dosp_units(n: int, r: int, m: int) -> float:
    # Two N x r products, then a search and a certificate touching a few blocks of S.
    return n * r + m


def _pass_units(n: int, r: int, m: int) -> float:
    # Passes over the whole of S (r x M).
    return r * m


METHOD = Method(
    name="dosp",
    summary="DoSP, the paper's real-time path: the user's steering vector projected off the "
    "k dominant basis vectors, k by the decreasing search",
    solve=solve,
    solve_rows=solve_rows,
    design=design,
    cost=Cost(_dosp_units, paper_seconds=0.3e-3, floor_seconds=50e-6),
    inline=True,
    weak_user=method_limit(
        "DoSP's projection out of the LER's dominant subspace removes (almost) all of the "
        "user's steering vector here"
    ),
)

EXHAUSTIVE = Method(
    name="dosp-exhaustive",
    summary="DoSP with the smallest feasible k over every k (never less user power than dosp)",
    solve=solve_exhaustive,
    cost=Cost(_pass_units, paper_seconds=10e-3, floor_seconds=0.5e-3),
    weak_user=method_limit(
        "DoSP's projection out of the LER's dominant subspace removes (almost) all of the "
        "user's steering vector here, for every number of basis vectors kept"
    ),
)
