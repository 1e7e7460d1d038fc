"""Quantisation designed for the LER: error feedback that shapes the error out of it.

Rounding each element's weight to the nearest code leaves an error ``e`` whose
LER power ``sum_q |e^H a_q|^2`` is that of white noise (-49 dB on the paper's
scenario with 6-bit phases and 0.5 dB steps, 30 dB above its -80 dB limit).
The quantiser here (a time-varying error-feedback quantiser, "noise shaping")
takes the elements one by one along the array and cancels each one's error,
as far as the next ``L`` elements can, inside the LER's weighted subspace:

- metric ``M = G^(1/2) B^H`` (``r x N``) with ``G = S diag(omega) S^H``, so that
  ``||M e||^2 = sum_q omega_q |e^H a_q|^2`` up to the basis' tail;
- element ``n``'s error ``e_n`` moves the targets of elements ``n+1 .. n+L`` by
  ``h_n e_n``, ``h_n = -(M_L^H M_L + lambda ||m_n||^2 I)^-1 M_L^H m_n`` (``M_L`` the
  next ``L`` columns of ``M``, ``m_n`` column ``n``): the regularised
  least-squares change of the next elements that cancels ``m_n e_n``.

The taps ``h_n`` depend only on the basis (:func:`quantiser_taps`, computed
once per basis and cached); the real-time part (:func:`quantise`) is one
compiled pass, O(N L).

Design choices, measured on the paper's scenario (docs/hardware.md gives the
tables):

- Sample weights ``omega_q`` = the sample's leverage ``sum_j |S[j, q]|^2 /
  sigma_j^2``: the samples the LER's subspace controls least (its edges and
  corners) are where the shaped error peaks; weighting them moves the maximum
  down by 3-5 dB against ``omega = 1`` (plain ``M = diag(sigma) B^H``).
- ``L = 8``, ``lambda = 1e-5``: without regularisation ``L >= 4`` diverges;
  larger ``lambda`` leaves more of the error in the LER (1e-4: 2 dB worse).
- The scale puts the largest target 6 dB below attenuation code 0, so that the
  feedback never asks for more than the strongest setting: clipping there fed
  errors back that made the 5- and 4-bit passes diverge. The attenuators' dB
  steps make every other common scale equivalent (up to the range's bottom).
- Each element takes the Euclidean-nearest code: the nearest phase, then the
  attenuation level nearest (in amplitude, not dB) to the target's
  projection on it, which together minimise ``|code - target|``.
- The last elements' errors are fed nowhere (the array ends): after the pass,
  a greedy sweep moves the last ``L`` elements to neighbouring codes while
  ``||M q||^2`` falls. Nothing on the paper's array (its maximum is set well
  inside); 5-10 dB on a 10-element one. Full sweeps over the array did nothing
  on the paper either (the maximum, not the sum, is what matters) and cost an
  ``N r`` pass.

Phase-only hardware (all amplitudes equal) cannot follow a complex feedback;
its pass keeps the feedback tangential: the next elements' phases turn by the
real least-squares rotations that best cancel the error (a small real system
per element, ``L = 4``, regularised by ``1e-2 ||m_n||^2``: the best of 1e-3 to
0.3 and ``L`` 4 or 8, within 2 dB). It cannot cancel what the target's
amplitude variation leaves (12 % rms for DoSP's), which is why phase-only
designs stay near -57 dB, far above the gain-stepped ones.
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from nearfield.basis import LerBasis
from nearfield.hardware import Codes, Hardware

#: Elements whose errors each element's feedback cancels (measured: see the module notes).
DEFAULT_FEEDBACK_LENGTH = 8
#: Tikhonov regularisation of each least-squares step, relative to ``||m_n||^2``.
DEFAULT_REGULARISATION = 1e-5
#: Neighbours the phase-only pass turns (its real system is solved per element).
PHASE_ONLY_FEEDBACK_LENGTH = 4
#: Largest target amplitude sits this far below attenuation code 0, dB.
HEADROOM_DB = 6.0
#: The phase-only pass' extra regulariser of its turns, relative to ``||m_n||^2``.
PHASE_ONLY_REGULARISATION = 1e-2
#: Greedy sweeps over the last elements after the pass, at most.
_END_SWEEPS = 3
_UNIT_LEVEL = np.ones(1)


@dataclass(frozen=True, eq=False)
class QuantiserTaps:
    """The error-feedback filter of one basis (see the module notes).

    Attributes
    ----------
    taps : ndarray, shape (N, L), complex128
        ``h_n``: element ``n``'s error ``e_n`` adds ``taps[n, l] e_n`` to the
        target of element ``n + 1 + l`` (zero past the array's end).
    taps_re, taps_im : ndarray, shape (N, L), float64
        Its real and imaginary parts (what the compiled pass reads).
    gram : ndarray, shape (N, L, L), complex128
        ``M_L^H M_L + lambda ||m_n||^2 I`` of each step (the phase-only pass
        solves its own real system from it).
    cross : ndarray, shape (N, L), complex128
        ``M_L^H m_n`` of each step.
    column_power : ndarray, shape (N,), float64
        ``||m_n||^2``.
    end_gram : ndarray, shape (E, N), complex128
        The last ``E = min(N, L)`` rows of ``M^H M``: the end refinement's
        objective (see :func:`quantise`).
    regularisation : float
        ``lambda``.
    """

    taps: NDArray[np.complex128]
    taps_re: NDArray[np.float64]
    taps_im: NDArray[np.float64]
    gram: NDArray[np.complex128]
    cross: NDArray[np.complex128]
    column_power: NDArray[np.float64]
    end_gram: NDArray[np.complex128]
    regularisation: float

    @property
    def feedback_length(self) -> int:
        """``L``, elements each error is fed to."""
        return int(self.taps.shape[1])


_TAPS: weakref.WeakKeyDictionary[LerBasis, dict[tuple[int, float], QuantiserTaps]] = (
    weakref.WeakKeyDictionary()
)


def leverage_metric(basis: LerBasis) -> NDArray[np.complex128]:
    """Return ``M = G^(1/2) B^H`` (``r x N``) with ``G = S diag(leverage) S^H``.

    ``leverage_q = sum_j |S[j, q]|^2 / sigma_j^2`` (the squared norm of row
    ``q`` of ``V``): ``||M e||^2`` is the LER power of ``e`` summed over the
    samples, each weighted by how little the basis controls it.
    """
    sigma = basis.singular_values[: basis.rank]
    r = basis.rank
    gram = np.zeros((r, r), dtype=np.complex128)
    inverse = np.where(sigma > 0, 1.0 / np.where(sigma > 0, sigma, 1.0), 0.0) ** 2
    for block in basis.S_blocks:  # zero padding has zero leverage: harmless
        power = block.real**2 + block.imag**2
        leverage = inverse @ power
        gram += (block * leverage[None, :]) @ block.conj().T
    values, vectors = np.linalg.eigh(0.5 * (gram + gram.conj().T))
    root = np.sqrt(np.maximum(values, 0.0))
    return (root[:, None] * vectors.conj().T) @ basis.B.conj().T


def quantiser_taps(
    basis: LerBasis,
    feedback_length: int = DEFAULT_FEEDBACK_LENGTH,
    regularisation: float = DEFAULT_REGULARISATION,
) -> QuantiserTaps:
    """Return the error-feedback taps of ``basis`` (computed once per basis and cached).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    feedback_length : int
        ``L``, at least 1.
    regularisation : float
        ``lambda`` > 0, relative to ``||m_n||^2``.

    Notes
    -----
    About 0.2 s on the paper's basis (``r = 152``, ``N = 1000``, ``L = 8``):
    ``G`` is one pass over ``S`` (``r^2 M`` operations), the ``N`` small
    least-squares problems are batched.
    """
    if int(feedback_length) != feedback_length or feedback_length < 1:
        raise ValueError(f"feedback_length must be a positive integer, got {feedback_length!r}")
    if not (math.isfinite(regularisation) and regularisation > 0):
        raise ValueError(f"regularisation must be finite and > 0, got {regularisation!r}")
    key = (int(feedback_length), float(regularisation))
    cached = _TAPS.setdefault(basis, {})
    if key in cached:
        return cached[key]
    metric = leverage_metric(basis)
    r, n = metric.shape
    length = int(feedback_length)
    padded = np.concatenate([metric, np.zeros((r, length), dtype=np.complex128)], axis=1)
    # windows[n] = the L columns after n (zero past the end): (N, r, L).
    windows = np.lib.stride_tricks.sliding_window_view(padded[:, 1:], length, axis=1)
    windows = np.moveaxis(windows[:, :n], 1, 0)
    gram = np.einsum("nrl,nrk->nlk", windows.conj(), windows)
    cross = np.einsum("nrl,rn->nl", windows.conj(), metric)
    column_power = np.sum(metric.real**2 + metric.imag**2, axis=0)
    ridge = regularisation * np.where(column_power > 0, column_power, 1.0)
    gram[:, np.arange(length), np.arange(length)] += ridge[:, None]
    taps = -np.linalg.solve(gram, cross[:, :, None])[:, :, 0]
    end = metric[:, n - min(n, length) :]
    result = QuantiserTaps(
        taps=np.ascontiguousarray(taps),
        taps_re=np.ascontiguousarray(taps.real),
        taps_im=np.ascontiguousarray(taps.imag),
        gram=np.ascontiguousarray(gram),
        cross=np.ascontiguousarray(cross),
        column_power=column_power,
        end_gram=np.ascontiguousarray(end.conj().T @ metric),
        regularisation=float(regularisation),
    )
    cached[key] = result
    return result


@njit(cache=True, nogil=True)
def _angle(re: float, im: float) -> float:
    """Return ``atan2(im, re)`` to 1.2e-5 rad (a polynomial: 4x cheaper than libm's).

    Written with selects, not branches: the quadrant of a target is random
    element to element, and a mispredicted branch costs more than the sum.
    """
    ax = abs(re)
    ay = abs(im)
    large = max(ax, ay)
    t = min(ax, ay) / large if large > 0.0 else 0.0
    s = t * t
    a = t * (0.9998660 + s * (-0.3302995 + s * (0.1801410 + s * (-0.0851330 + s * 0.0208351))))
    a = 0.5 * math.pi - a if ay > ax else a
    a = math.pi - a if re < 0.0 else a
    return -a if im < 0.0 else a


#: Bound of :func:`_angle`'s error, rad (measured 1.15e-5): where the approximate angle is
#: this close to a decision boundary, the neighbouring codes are compared exactly (0.21 code
#: at 16 bits).
_ANGLE_ERROR = 2e-5
#: Phase resolutions decided by comparisons within the first octant (a code per boundary
#: there: 1 to 16); the others by the polynomial angle.
_OCTANT_BITS = range(3, 8)


@functools.cache
def octant_boundaries(phase_bits: int) -> NDArray[np.float64]:
    """Return ``tan((k + 1/2) 2 pi / P)`` for ``k < P / 8`` (``P = 2**phase_bits``), or none.

    The decision boundaries between the phase codes of the first octant, as
    tangents: :func:`_nearest_phase` counts those below ``min(|re|, |im|) /
    max(|re|, |im|)`` without dividing. Empty outside :data:`_OCTANT_BITS`
    (the polynomial angle decides there). Read-only.
    """
    if phase_bits not in _OCTANT_BITS:
        out = np.empty(0)
    else:
        codes = 1 << phase_bits
        out = np.tan((np.arange(codes // 8) + 0.5) * (2.0 * math.pi / codes))
    out.flags.writeable = False
    return out


@njit(cache=True, nogil=True)
def _polynomial_phase(
    re: float, im: float, cos: NDArray[np.float64], sin: NDArray[np.float64]
) -> int:
    """Return the phase code nearest to ``re + j im`` from :func:`_angle` (any resolution).

    The rounded approximate angle, except near a decision boundary, where the
    two codes around it are compared exactly. The number of codes is a power
    of two: the wrap is a mask.
    """
    mask = cos.size - 1
    per_radian = cos.size / (2.0 * math.pi)
    position = _angle(re, im) * per_radian + 0.5
    floor = math.floor(position)
    offset = position - floor
    p = int(floor) & mask
    near = _ANGLE_ERROR * per_radian
    if offset < near or offset > 1.0 - near:
        other = (p - 1) & mask if offset < 0.5 else (p + 1) & mask
        if re * cos[other] + im * sin[other] > re * cos[p] + im * sin[p]:
            p = other
    return p


@njit(cache=True, nogil=True)
def _octant_phase(re: float, im: float, boundaries: NDArray[np.float64], codes: int) -> int:
    """Return the phase code nearest to ``re + j im`` by :func:`octant_boundaries`.

    The point is folded into the first octant (the code grid is symmetric
    about every multiple of 45 degrees when ``codes`` is a multiple of 8) and
    the boundaries below it counted, with selects, not branches (the quadrant
    is random element to element); no angle is computed. The nearest code but
    for points within rounding of a boundary, where both are.
    """
    ax = abs(re)
    ay = abs(im)
    swap = ay > ax
    large = ay if swap else ax
    small = ax if swap else ay
    c = 0
    for k in range(boundaries.size):
        c += small > boundaries[k] * large
    quarter = codes >> 2
    c = quarter - c if swap else c
    c = 2 * quarter - c if re < 0.0 else c
    c = -c if im < 0.0 else c
    return c & (codes - 1)


@njit(cache=True, nogil=True)
def _nearest_phase(
    re: float,
    im: float,
    cos: NDArray[np.float64],
    sin: NDArray[np.float64],
    boundaries: NDArray[np.float64],
) -> int:
    """Return the phase code nearest to ``re + j im`` (largest ``Re(z conj(phasor))``).

    :func:`_octant_phase` where :func:`octant_boundaries` has boundaries,
    :func:`_polynomial_phase` otherwise. (The pass with gain steps makes this
    choice once, outside its loop, and calls the two directly: made in the
    loop, it was a measured share of the pass, docs/performance.md.)
    """
    if boundaries.size:
        return _octant_phase(re, im, boundaries, cos.size)
    return _polynomial_phase(re, im, cos, sin)


@njit(cache=True, nogil=True)
def _shape_with_gain(
    target: NDArray[np.complex128],
    inverse_reference: float,
    taps_re: NDArray[np.float64],
    taps_im: NDArray[np.float64],
    cos: NDArray[np.float64],
    sin: NDArray[np.float64],
    boundaries: NDArray[np.float64],
    levels: NDArray[np.float64],
    midpoints: NDArray[np.float64],
    phase_out: NDArray[np.int64],
    gain_out: NDArray[np.int64],
) -> None:
    """Quantise ``target * inverse_reference`` (relative to code 0) with complex error feedback.

    ``|g unit - z|^2 = g^2 - 2 g along + |z|^2`` is least for the level nearest to
    ``along = Re(z conj(unit))``: found by walking the (decreasing) levels'
    midpoints from the previous element's level (the targets vary slowly
    along the array: a step or two).
    """
    n = target.size
    length = taps_re.shape[1]
    top = levels.size - 1
    u_re = target.real * inverse_reference
    u_im = target.imag * inverse_reference
    octant = boundaries.size > 0
    codes = cos.size
    a = 0
    for i in range(n):
        re = u_re[i]
        im = u_im[i]
        if octant:
            p = _octant_phase(re, im, boundaries, codes)
        else:
            p = _polynomial_phase(re, im, cos, sin)
        along = re * cos[p] + im * sin[p]
        while a > 0 and along >= midpoints[a - 1]:
            a -= 1
        while a < top and along < midpoints[a]:
            a += 1
        phase_out[i] = p
        gain_out[i] = a
        error_re = levels[a] * cos[p] - re
        error_im = levels[a] * sin[p] - im
        for k in range(min(length, n - 1 - i)):
            tr = taps_re[i, k]
            ti = taps_im[i, k]
            u_re[i + 1 + k] += tr * error_re - ti * error_im
            u_im[i + 1 + k] += tr * error_im + ti * error_re


@njit(cache=True, nogil=True)
def _shape_phase_only(
    target: NDArray[np.complex128],
    inverse_reference: float,
    gram: NDArray[np.complex128],
    cross: NDArray[np.complex128],
    length: int,
    ridge_factor: float,
    column_power: NDArray[np.float64],
    cos: NDArray[np.float64],
    sin: NDArray[np.float64],
    boundaries: NDArray[np.float64],
    phase_out: NDArray[np.int64],
) -> None:
    """Quantise ``target * inverse_reference`` (relative to 1) to unit phasors, feedback tangential.

    The next elements can only turn: ``u_k -> u_k exp(j t_k)``, ``t`` real. To
    first order that adds ``j u_k t_k``; ``t`` minimises ``||m_n e + M_L (j u t)||^2
    + ridge_n ||t||^2`` (``ridge_n = ridge_factor ||m_n||^2``, on top of the taps' own
    regulariser), a real ``l x l``
    system, and the turns are applied exactly (moduli stay 1).
    """
    n = target.size
    u = target * inverse_reference
    system = np.empty((length, length))
    rhs = np.empty(length)
    turn = np.empty(length, dtype=np.complex128)
    for i in range(n):
        z = u[i]
        p = _nearest_phase(z.real, z.imag, cos, sin, boundaries)
        phase_out[i] = p
        error = complex(cos[p], sin[p]) - z
        m = min(length, n - 1 - i)
        if m == 0:
            continue
        for k in range(m):
            turn[k] = 1j * u[i + 1 + k]
        for k in range(m):
            rhs[k] = -(np.conj(error) * np.conj(cross[i, k]) * turn[k]).real
            for c in range(m):
                system[k, c] = (np.conj(turn[k]) * gram[i, k, c] * turn[c]).real
            system[k, k] += ridge_factor * column_power[i]
        # Cholesky solve of the (symmetric positive definite) m x m system.
        for k in range(m):
            for c in range(k):
                system[k, k] -= system[k, c] * system[k, c]
            if system[k, k] <= 0.0:
                m = k  # numerically singular from here: turn only the first k
                break
            system[k, k] = math.sqrt(system[k, k])
            for c in range(k + 1, m):
                for s in range(k):
                    system[c, k] -= system[c, s] * system[k, s]
                system[c, k] /= system[k, k]
        for k in range(m):
            for s in range(k):
                rhs[k] -= system[k, s] * rhs[s]
            rhs[k] /= system[k, k]
        for k in range(m - 1, -1, -1):
            for s in range(k + 1, m):
                rhs[k] -= system[s, k] * rhs[s]
            rhs[k] /= system[k, k]
        for k in range(m):
            u[i + 1 + k] *= complex(math.cos(rhs[k]), math.sin(rhs[k]))


@njit(cache=True, nogil=True)
def _refine_end(
    phase: NDArray[np.int64],
    gain: NDArray[np.int64],
    levels: NDArray[np.float64],
    cos: NDArray[np.float64],
    sin: NDArray[np.float64],
    end_gram: NDArray[np.complex128],
    sweeps: int,
) -> None:
    """Move the last ``E`` elements' codes to neighbours while ``||M q||^2`` falls (greedy).

    ``q_n = levels[gain_n] exp(j 2 pi phase_n / P)``; each element in turn takes
    the best of its neighbouring codes (phase +-1, attenuation +-1 and both) if
    it lowers ``||M q||^2 = q^H (M^H M) q``, whose change for ``q_n += d`` is
    ``2 Re(conj(d) (M^H M q)_n) + |d|^2 (M^H M)_nn``; ``(M^H M q)`` is kept for
    the last ``E`` elements only (all that moves).
    """
    e, n = end_gram.shape
    first = n - e
    n_phase = cos.size
    top = levels.size - 1
    q = np.empty(n, dtype=np.complex128)
    for i in range(n):
        q[i] = levels[gain[i]] * complex(cos[phase[i]], sin[phase[i]])
    field = np.empty(e, dtype=np.complex128)
    for j in range(e):
        acc = 0j
        for i in range(n):
            acc += end_gram[j, i] * q[i]
        field[j] = acc
    for _ in range(sweeps):
        moved = False
        for j in range(e):
            i = first + j
            diagonal = end_gram[j, i].real
            best = 0.0
            best_p = phase[i]
            best_a = gain[i]
            for dp in (-1, 0, 1):
                p = (phase[i] + dp + n_phase) % n_phase
                for da in (-1, 0, 1):
                    a = gain[i] + da
                    if (dp == 0 and da == 0) or a < 0 or a > top:
                        continue
                    d = levels[a] * complex(cos[p], sin[p]) - q[i]
                    change = 2.0 * (np.conj(d) * field[j]).real + diagonal * (
                        d.real * d.real + d.imag * d.imag
                    )
                    if change < best:
                        best = change
                        best_p = p
                        best_a = a
            if best < 0.0:
                d = levels[best_a] * complex(cos[best_p], sin[best_p]) - q[i]
                q[i] += d
                phase[i] = best_p
                gain[i] = best_a
                for k in range(e):
                    field[k] += end_gram[k, i] * d
                moved = True
        if not moved:
            break


@njit(cache=True, nogil=True)
def _quantise_codes(
    target: NDArray[np.complex128],
    phase_only: bool,
    range_db: float,
    taps_re: NDArray[np.float64],
    taps_im: NDArray[np.float64],
    gram: NDArray[np.complex128],
    cross: NDArray[np.complex128],
    column_power: NDArray[np.float64],
    cos: NDArray[np.float64],
    sin: NDArray[np.float64],
    boundaries: NDArray[np.float64],
    levels: NDArray[np.float64],
    midpoints: NDArray[np.float64],
    end_gram: NDArray[np.complex128],
    phase_out: NDArray[np.int64],
    gain_out: NDArray[np.int64],
) -> float:
    """Quantise ``target`` into ``phase_out``, ``gain_out``; return ``sum_n g_n^2`` of the codes.

    The whole of :func:`quantise` in one compiled call: the reference
    amplitude, the shaping pass and the end refinement. NaN if the target is
    all zero or not finite (nothing is written then).
    """
    peak = 0.0
    smallest = math.inf
    total = 0.0
    for z in target:
        power = z.real * z.real + z.imag * z.imag
        total += power
        peak = max(peak, power)
        if power > 0.0:
            smallest = min(smallest, power)
    if not (math.isfinite(total) and peak > 0.0):
        return math.nan
    n = target.size
    if phase_only:
        _shape_phase_only(
            target, 1.0 / math.sqrt(total / n), gram, cross,
            min(PHASE_ONLY_FEEDBACK_LENGTH, taps_re.shape[1]), PHASE_ONLY_REGULARISATION,
            column_power, cos, sin, boundaries, phase_out,
        )  # fmt: skip
        gain_out[:] = 0
        _refine_end(phase_out, gain_out, _UNIT_LEVEL, cos, sin, end_gram, _END_SWEEPS)
        return float(n)
    # Less headroom than HEADROOM_DB where the targets' own spread (dB, down to their
    # smallest non-zero amplitude) would otherwise fall off the range's bottom.
    room = range_db - 10.0 * math.log10(peak / smallest)
    headroom_db = min(HEADROOM_DB, max(room, 0.0))
    inverse_reference = 1.0 / (math.sqrt(peak) * 10.0 ** (headroom_db / 20.0))
    _shape_with_gain(
        target, inverse_reference, taps_re, taps_im, cos, sin, boundaries, levels, midpoints,
        phase_out, gain_out,
    )  # fmt: skip
    _refine_end(phase_out, gain_out, levels, cos, sin, end_gram, _END_SWEEPS)
    power = 0.0
    for a in gain_out:
        power += levels[a] * levels[a]
    return power


def quantise(
    basis: LerBasis,
    hardware: Hardware,
    w: ArrayLike,
    taps: QuantiserTaps | None = None,
) -> Codes:
    """Return codes for the target ``w`` whose emitted weights keep the LER dark.

    Parameters
    ----------
    basis : LerBasis
        The LER's basis (its taps are computed on first use if ``taps`` is None).
    hardware : Hardware
        Phase resolution and attenuator steps (calibration is not used here).
    w : array_like, shape (N,)
        The ideal weights of any method (DoSP, RZF, ...), any norm.
    taps : QuantiserTaps, optional
        :func:`quantiser_taps` of ``basis``, if the caller holds them.

    Returns
    -------
    Codes
        With ``scale`` such that the emitted weights have ``||w|| = 1`` (full
        power; a back-off lowers it). The emitted weights' LER power is not
        checked here: certify them (:func:`nearfield.solvers.hardware.certified_emitted_power`).
    """
    target = np.ascontiguousarray(w, dtype=np.complex128)
    if target.shape != (basis.n_elements,):
        raise ValueError(f"w must have shape ({basis.n_elements},), got {target.shape}")
    if taps is None:
        taps = quantiser_taps(basis)
    cos, sin = hardware.phase_tables()
    phase = np.empty(target.size, dtype=np.int64)
    gain = np.empty(target.size, dtype=np.int64)
    power = _quantise_codes(
        target, hardware.phase_only, float(hardware.gain_range_db or 0.0), taps.taps_re,
        taps.taps_im, taps.gram, taps.cross, taps.column_power, cos, sin,
        octant_boundaries(hardware.phase_bits), hardware.gain_levels(), hardware.level_midpoints(),
        taps.end_gram, phase, gain,
    )  # fmt: skip
    if not power > 0.0:
        raise ValueError("cannot quantise weights that are all zero or not finite")
    return Codes(phase, gain, 1.0 / math.sqrt(power))
