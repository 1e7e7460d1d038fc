"""A fast exposure certificate for any weights, built for quantised (emitted) ones.

An emitted ``w`` has its quantisation error on every row of the basis, so
:func:`nearfield.solvers.base.certified_max_power`'s branch and bound reads all
of ``S`` (tens of times the cost of an ideal answer's). The certificate here
evaluates every sample from the compressed ``S`` of :mod:`nearfield.solvers.tiles`
and returns the largest of the tiles' rigorous bounds:

``|w^H a_q| <= (1 + 4u) |amp'_q| + ||x|| res_b + gamma sum_j |x_j| K_j
+ c ||w|| + ||w|| rho``

(the tiles' terms, with ``c`` the float64 rounding of ``x = conj(B^H w)`` and
``rho`` the basis' tail residual): the exact maximum to about 0.03 dB at
-80 dB on the paper's LER. With a band, the maximum over the nodes becomes a
bound over the band as in ``certified_max_power``. :func:`codes_certificate`
goes from the codes to the bound in one compiled pass.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from nearfield.basis import LerBasis
from nearfield.hardware import Codes, Hardware, check_codes
from nearfield.solvers.hardware.calibration import WeightNorms
from nearfield.solvers.kernels import float32_rows_product
from nearfield.solvers.tiles import (
    FASTMATH,
    UNIT_32,
    UNIT_64,
    SampleTiles,
    common_slack,
    gamma,
    sample_tiles,
    tile_peak,
)

_ROWS_ERRORS: weakref.WeakKeyDictionary[LerBasis, float] = weakref.WeakKeyDictionary()


def float32_rows_error(basis: LerBasis) -> float:
    """Return ``||B - B32||_2`` for ``basis.float32_rows()`` (computed once per basis).

    The spectral norm of the rounding (about 4.5e-8 on the paper's basis), with a
    margin for its own float64 evaluation; only a radio with hardware needs it
    (:func:`nearfield.solvers.hardware.prepare` computes it).
    """
    cached = _ROWS_ERRORS.get(basis)
    if cached is None:
        b_re, b_im = basis.float32_rows()
        difference = basis.B - (b_re.astype(np.float64) + 1j * b_im.astype(np.float64))
        cached = 0.0
        if difference.size:
            cached = float(np.linalg.norm(difference, 2)) * (1.0 + 1e-6) + 1e-300
        _ROWS_ERRORS[basis] = cached
    return cached


@dataclass(frozen=True)
class EmittedBound:
    """A rigorous bound of the LER amplitude of some weights, and where it peaks.

    Attributes
    ----------
    node_amplitude : float
        Upper bound of ``max_m |w^H a_m|`` over the columns of ``S`` (every
        sample at every node of the band), basis tail included.
    amplitude : float
        The same over the whole band (``node_amplitude`` without a band).
    w_norm : float
        ``||w||``.
    peak_column : int
        Column of ``S`` where the evaluated amplitude peaks.
    """

    node_amplitude: float
    amplitude: float
    w_norm: float
    peak_column: int

    @property
    def power(self) -> float:
        """The bound of ``max |w^H a|^2``, internal linear power."""
        return self.amplitude * self.amplitude


def _bound(
    basis: LerBasis,
    tiles: SampleTiles,
    evaluated: tuple[float, int, float, float],
    w_norm: float,
    projection_error: float,
) -> EmittedBound:
    """Return the bound from :func:`tile_peak`'s figures of ``x``, off by ``projection_error``.

    ``projection_error`` bounds ``max_q |(x_conj - conj(B^H w))^T S_q|``: how far the
    computed ``x`` may move an amplitude.
    """  # fmt: skip
    peak, position, x_norm, chain = evaluated
    if not (math.isfinite(w_norm) and math.isfinite(x_norm)):
        return EmittedBound(math.inf, math.inf, w_norm, 0)
    peak = max(peak, 0.0)
    node = peak * (1.0 + 4.0 * UNIT_32) + common_slack(tiles, chain) + projection_error
    node += w_norm * basis.residual
    amplitude = basis.band_amplitude(node, w_norm)
    return EmittedBound(node, amplitude, w_norm, int(tiles.columns[position]))


def _accumulation_error(basis: LerBasis, tiles: SampleTiles, w_norm: float) -> float:
    """Return how far float64 sums over N elements can move ``x``'s amplitudes.

    Each entry of ``x`` is off by at most ``gamma_N ||w||`` (columns of ``B`` of unit
    norm), so an amplitude by that times ``sqrt(r) max_q ||S_q||``.
    """
    scale = math.sqrt(basis.rank) * tiles.largest_column * w_norm
    return gamma(4 * basis.n_elements + 4, UNIT_64) * scale


def emitted_bound(basis: LerBasis, w: ArrayLike, tiles: SampleTiles | None = None) -> EmittedBound:
    """Return a rigorous bound of the LER amplitude of ``w`` (see the module notes).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    w : array_like, shape (N,)
        Any weights (emitted ones in particular), internal units.
    tiles : SampleTiles, optional
        :func:`sample_tiles` of ``basis``, if the caller holds them.
    """
    w = np.ascontiguousarray(w, dtype=np.complex128)
    if w.shape != (basis.n_elements,):
        raise ValueError(f"w must have shape ({basis.n_elements},), got {w.shape}")
    if tiles is None:
        tiles = sample_tiles(basis)
    x_conj = np.dot(np.conj(w), basis.B)  # conj(B^H w): amplitudes are x_conj^T S
    w_norm = math.sqrt(float(np.vdot(w, w).real))
    x_re, x_im = np.ascontiguousarray(x_conj.real), np.ascontiguousarray(x_conj.imag)
    evaluated = tile_peak(x_re, x_im, *tiles.kernel_arrays)
    return _bound(basis, tiles, evaluated, w_norm, _accumulation_error(basis, tiles, w_norm))


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def _codes_peak(
    phase: NDArray[np.int64],
    gain: NDArray[np.int64],
    scale: float,
    levels: NDArray[np.float64],
    cos: NDArray[np.float64],
    sin: NDArray[np.float64],
    basis_re: NDArray[np.float32],
    basis_im: NDArray[np.float32],
    *tile_arrays: NDArray[Any],
) -> tuple[bool, tuple[float, float, float, float], tuple[float, int, float, float]]:
    """Return ``(in range, norms, tile_peak(scale conj(B32^H q)))`` for the codes' ``q``.

    ``tile_arrays`` is :attr:`SampleTiles.kernel_arrays`.

    ``q_n = levels[gain_n] exp(j 2 pi phase_n / P)``; float32 basis rows, float64
    sums (in any order: the bound allows it). ``norms`` are ``sum g_n``, ``||q||``,
    ``sqrt(sum g_n^4)`` and ``max g_n`` (``|q_n| = g_n``). A code out of range
    stops it: the first figure is then False and the others meaningless.
    """
    n = basis_re.shape[0]
    q = np.empty(n, dtype=np.complex128)
    total = 0.0
    power = 0.0
    fourth = 0.0
    largest = 0.0
    for i in range(n):
        p = phase[i]
        a = gain[i]
        if p < 0 or p >= cos.size or a < 0 or a >= levels.size:
            return False, (0.0, 0.0, 0.0, 0.0), (0.0, 0, 0.0, 0.0)
        g = levels[a]
        q[i] = complex(g * cos[p], g * sin[p])
        total += g
        power += g * g
        fourth += g * g * g * g
        largest = max(largest, g)
    x = float32_rows_product(q, basis_re, basis_im)
    x_re = x.real * scale
    x_im = x.imag * scale
    evaluated = tile_peak(x_re, x_im, *tile_arrays)
    return True, (total, math.sqrt(power), math.sqrt(fourth), largest), evaluated


def codes_bound(
    basis: LerBasis, hardware: Hardware, codes: Codes, tiles: SampleTiles | None = None
) -> EmittedBound:
    """Return :func:`emitted_bound` of the weights ``codes`` emit, from the codes themselves.

    :func:`codes_certificate`'s bound.
    """
    return codes_certificate(basis, hardware, codes, tiles)[0]


def codes_certificate(
    basis: LerBasis, hardware: Hardware, codes: Codes, tiles: SampleTiles | None = None
) -> tuple[EmittedBound, WeightNorms]:
    """Return :func:`emitted_bound` of the weights ``codes`` emit, and their norms.

    The same bound, with ``B^H w`` summed from a complex64 copy of ``B`` (half
    the memory read): its rounding moves an amplitude by at most ``||B -
    B32||_2 ||w|| max_q ||S_q||`` (about 1e-7 of ``||w||`` here), which is added,
    as is the rounding of the tables ``g_a`` and ``exp(j 2 pi p / P)`` (a few
    ulps of each weight). One compiled pass from the codes to the peak.

    Raises
    ------
    ValueError
        If the codes are for another array, or a code is out of ``hardware``'s range.
    """
    if tiles is None:
        tiles = sample_tiles(basis)
    if codes.phase.shape != (basis.n_elements,):
        raise ValueError(f"codes must be for {basis.n_elements} elements, got {codes.phase.shape}")
    cos, sin = hardware.phase_tables()
    b_re, b_im = basis.float32_rows()
    in_range, sums, evaluated = _codes_peak(
        codes.phase, codes.gain, codes.scale, hardware.gain_levels(), cos, sin, b_re, b_im,
        *tiles.kernel_arrays,
    )  # fmt: skip
    if not in_range:
        check_codes(hardware, codes)  # raises, naming the range
    scale = codes.scale
    norms = WeightNorms(sums[0] * scale, sums[1] * scale, sums[2] * scale * scale, sums[3] * scale)
    w_norm = norms.l2
    error = _accumulation_error(basis, tiles, w_norm)
    error += float32_rows_error(basis) * w_norm * tiles.largest_column
    # The tables' values are the formula's to a few ulps: |dw_n| <= 8 u |w_n|.
    error += 8.0 * UNIT_64 * w_norm * (tiles.largest_column + basis.residual)
    return _bound(basis, tiles, evaluated, w_norm, error), norms


def certified_emitted_power(basis: LerBasis, w: ArrayLike) -> float:
    """Return a rigorous upper bound of ``max_q |w^H a_q|^2`` over the LER (and band), linear.

    Equivalent in meaning to :func:`nearfield.solvers.base.certified_max_power`
    with no orthogonal rows, and within about 0.03 dB of it, but an order of
    magnitude faster for weights that are not orthogonal to the basis.
    """
    return emitted_bound(basis, w).power
