"""A fast exposure certificate for any weights, built for quantised (emitted) ones.

:func:`nearfield.solvers.base.certified_max_power` is tight and fast for
weights that, like DoSP's, are orthogonal to most of the basis: only a few
rows of ``S`` are evaluated and its branch and bound reads a few blocks. An
emitted ``w`` is not: its quantisation error has components on every row,
the triangle-inequality bounds of the blocks are 20 dB loose, and the branch
and bound reads all of ``S`` (tens of times the cost of an ideal answer's).
Splitting the rows (bound some by Cauchy-Schwarz, evaluate the rest) fails
too: at the maximum, the parts cancel each other.

What is done instead: every sample is evaluated, from a compressed ``S``.

- The columns of ``S`` are grouped into *tiles* of nearby samples (recursive
  bisection of the LER along the axis spanning the most resolution cells:
  extent times the spread of the direction cosines over the array; with a
  band, a tile holds all the frequencies of its samples). A tile's columns
  are nearly dependent: ``S_b = U_b T_b`` with ``p_b`` of about 22 rows for
  160 columns on the paper's LER (its SVD truncated at 1e-6 of the largest
  column norm).
- The amplitudes are ``x^T S_q`` with ``x = conj(B^H w)``; per tile, ``zeta_b =
  U_b^T x`` (one float32 matrix-vector product over all tiles, ``sum p_b x
  r``) and ``amp_q = zeta_b^T T_b[:, q]`` (``sum p_b n_b``), both in one
  compiled pass: about 0.44 M complex multiply-adds instead of ``r M`` = 1.55
  M, stored in float32 (3.5 MB).

The bound is rigorous (it is the certificate the service returns):

``|w^H a_q| <= (1 + 4u) |amp'_q| + ||x|| res_b + gamma sum_j |x_j| K_j
+ c ||w|| + ||w|| rho``

with ``amp'`` the computed amplitude, ``res_b = max_{q in b} ||S_q - U'_b T'_b[:, q]||``
measured at build time for the stored (complex64) factors ``U'``, ``T'`` in
float64, ``K_j = max_q sum_i |U'_ji| |T'_iq|`` and ``gamma = gamma_(2r+4) +
gamma_(2p+4) (1 + gamma_(2r+4)) + 2u`` the float32 rounding of both products
and of ``x`` (Higham's bounds, valid in any summation order; ``u = 2^-24``),
``c`` the float64 rounding of ``x = conj(B^H w)`` and ``rho`` the basis' tail
residual. On the paper's LER the rounding terms are about 1e-9 of the
amplitude and ``res_b`` about 1e-6 per unit ``||x||``: the bound is the exact
maximum to about 0.03 dB at -80 dB. With a band, the maximum over the nodes
becomes a bound over the band as in ``certified_max_power``.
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

#: Columns per tile, at most (all frequencies of a tile's samples count). On the paper's LER
#: 256 (tiles of 160 samples, 22 rows each) reads 3.5 MB an evaluation, 128 read 4.6 MB.
DEFAULT_TILE_COLUMNS = 256
#: A tile keeps the singular values above this fraction of the largest column norm of S: the
#: residual it leaves is added to the bound (about 1e-6 ||B^H w||: 0.03 dB at -80 dB here).
DEFAULT_TILE_TOLERANCE = 1e-6
_U32 = 2.0**-24
_U64 = 2.0**-53
_UNDERFLOW = 2.0**-126


def _gamma(n: int, unit: float) -> float:
    """Return Higham's ``gamma_n = n u / (1 - n u)``."""
    return n * unit / (1.0 - n * unit)


@dataclass(frozen=True, eq=False)
class EmissionTiles:
    """The compressed ``S`` of one basis (see the module notes).

    Attributes
    ----------
    columns : ndarray of int, shape (M,)
        Column indices of ``S`` in tile order (tile ``b`` holds
        ``columns[column_start[b]:column_start[b + 1]]``).
    column_start : ndarray of int, shape (G + 1,)
        Where each tile's columns start.
    row_start : ndarray of int, shape (G + 1,)
        Where each tile's rows start in ``projection`` and the ``T`` arrays.
    projection_re, projection_im : ndarray, shape (P, r), float32
        The stacked ``U_b^T`` (real and imaginary parts): ``zeta = projection @ x``.
    t_real, t_imag : ndarray, shape (P, W), float32
        The stacked ``T_b`` (real and imaginary parts, zero-padded to the
        widest tile): row ``row_start[b] + i`` is row ``i`` of ``T_b``.
    residual : ndarray, shape (G,), float64
        ``res_b``, per unit ``||x||``.
    rounding : ndarray, shape (r,), float64
        ``K_j``.
    gamma : float
        The float32 rounding factor of the bound.
    largest_column : float
        ``max_q ||S_q||``.
    basis_error : float
        ``||B - B32||_2``, the spectral norm of that rounding (float64).
    """

    columns: NDArray[np.intp]
    column_start: NDArray[np.intp]
    row_start: NDArray[np.intp]
    projection_re: NDArray[np.float32]
    projection_im: NDArray[np.float32]
    t_real: NDArray[np.float32]
    t_imag: NDArray[np.float32]
    residual: NDArray[np.float64]
    rounding: NDArray[np.float64]
    gamma: float
    largest_column: float
    basis_error: float

    @property
    def n_tiles(self) -> int:
        """Number of tiles G."""
        return int(self.column_start.size - 1)

    @property
    def kernel_arrays(self) -> tuple[NDArray[Any], ...]:
        """Return the arrays :func:`_tile_peak` reads after ``x``, in its order."""
        return (
            self.projection_re, self.projection_im, self.t_real, self.t_imag,
            self.row_start, self.column_start, self.residual, self.rounding,
        )  # fmt: skip

    @property
    def work(self) -> int:
        """Complex multiply-adds of one evaluation (both products)."""
        widths = np.diff(self.column_start)
        ranks = np.diff(self.row_start)
        return int(self.projection_re.size + np.dot(widths, ranks))


_TILES: weakref.WeakKeyDictionary[LerBasis, dict[tuple[int, float], EmissionTiles]] = (
    weakref.WeakKeyDictionary()
)


def _rounding_norm(B: NDArray[np.complex128]) -> float:
    """Return ``||B - complex64(B)||_2`` with a margin for its own float64 evaluation."""
    difference = B - B.astype(np.complex64).astype(np.complex128)
    if not difference.size:
        return 0.0
    return float(np.linalg.norm(difference, 2)) * (1.0 + 1e-6) + 1e-300


def _tile_samples(
    elements_wl: NDArray[np.float64], points_wl: NDArray[np.float64], per_tile: int
) -> list[NDArray[np.intp]]:
    """Return groups of at most ``per_tile`` sample indices, nearby samples together.

    Recursive bisection at the median, along the axis with the most
    resolution cells: the node's extent along the axis times the spread, over
    the elements, of the direction cosine from the node's centre (how much the
    phase of a distant sample varies along that axis, element to element).
    """
    groups: list[NDArray[np.intp]] = []
    stack = [np.arange(points_wl.shape[0], dtype=np.intp)]
    while stack:
        node = stack.pop()
        if node.size <= per_tile:
            groups.append(node)
            continue
        pts = points_wl[node]
        centre = pts.mean(axis=0)
        offsets = centre[None, :] - elements_wl
        distance = np.sqrt(np.sum(offsets**2, axis=1))
        cosines = offsets / np.where(distance > 0, distance, 1.0)[:, None]
        spread = cosines.max(axis=0) - cosines.min(axis=0)
        extent = pts.max(axis=0) - pts.min(axis=0)
        cells = extent * np.maximum(spread, 1e-12)
        axis = int(np.argmax(cells)) if np.any(extent > 0) else 0
        order = np.argsort(pts[:, axis], kind="stable")
        half = node.size // 2
        # Depth first, the lower half first: tiles come out in space order.
        stack.append(node[order[half:]])
        stack.append(node[order[:half]])
    return groups


def emission_tiles(
    basis: LerBasis,
    tile_columns: int = DEFAULT_TILE_COLUMNS,
    tolerance: float = DEFAULT_TILE_TOLERANCE,
) -> EmissionTiles:
    """Return the compressed ``S`` of ``basis`` for :func:`certified_emitted_power` (cached).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    tile_columns : int
        Most columns per tile (all ``F`` frequencies of a tile's samples count).
    tolerance : float
        Singular values of a tile above ``tolerance`` times the largest column
        norm of ``S`` are kept.

    Notes
    -----
    About 0.5 s on the paper's basis (64 SVDs of 152 x 160 and the exact
    residual of every column).
    """
    key = (int(tile_columns), float(tolerance))
    cached = _TILES.setdefault(basis, {})
    if key in cached:
        return cached[key]
    r, q_count, f_count = basis.rank, basis.n_samples, basis.n_frequencies
    per_tile = max(1, int(tile_columns) // f_count)
    groups = _tile_samples(basis.radio.elements_wl, basis.points_wl, per_tile)
    S = basis.S
    largest = float(np.sqrt(np.max(np.sum(S.real**2 + S.imag**2, axis=0)))) if S.size else 0.0
    factors_u: list[NDArray[np.complex64]] = []
    factors_t: list[NDArray[np.complex64]] = []
    columns: list[NDArray[np.intp]] = []
    residual = np.zeros(len(groups))
    rounding = np.zeros(r)
    widest_rank = 1
    for b, samples in enumerate(groups):
        cols = (np.arange(f_count)[:, None] * q_count + samples[None, :]).reshape(-1)
        block = S[:, cols]
        u_full, sv, vh = np.linalg.svd(block, full_matrices=False)
        p = max(1, int(np.count_nonzero(sv > tolerance * largest)))
        u32 = u_full[:, :p].astype(np.complex64)
        t32 = (sv[:p, None] * vh[:p]).astype(np.complex64)
        u64, t64 = u32.astype(np.complex128), t32.astype(np.complex128)
        difference = block - u64 @ t64
        norms = np.sqrt(np.sum(difference.real**2 + difference.imag**2, axis=0))
        chain = np.abs(u64) @ np.abs(t64)  # K for this tile: (r, n)
        # The float64 evaluation of the difference is off by at most gamma_(p+2) K per entry.
        slack = _gamma(2 * p + 4, _U64) * float(np.sqrt(np.max(np.sum(chain**2, axis=0))))
        residual[b] = float(norms.max()) + slack
        np.maximum(rounding, chain.max(axis=1), out=rounding)
        factors_u.append(u32)
        factors_t.append(t32)
        columns.append(cols.astype(np.intp))
        widest_rank = max(widest_rank, p)
    ranks = np.array([u.shape[1] for u in factors_u], dtype=np.intp)
    widths = np.array([c.size for c in columns], dtype=np.intp)
    row_start = np.concatenate([[0], np.cumsum(ranks)]).astype(np.intp)
    column_start = np.concatenate([[0], np.cumsum(widths)]).astype(np.intp)
    projection = np.concatenate([u.T for u in factors_u])
    width = int(widths.max())
    t_real = np.zeros((int(row_start[-1]), width), dtype=np.float32)
    t_imag = np.zeros_like(t_real)
    for b, t32 in enumerate(factors_t):
        t_real[row_start[b] : row_start[b + 1], : t32.shape[1]] = t32.real
        t_imag[row_start[b] : row_start[b + 1], : t32.shape[1]] = t32.imag
    gamma_x = _gamma(2 * r + 4, _U32)
    gamma = gamma_x + _gamma(2 * widest_rank + 4, _U32) * (1.0 + gamma_x) + 2.0 * _U32
    tiles = EmissionTiles(
        columns=np.concatenate(columns),
        column_start=column_start,
        row_start=row_start,
        projection_re=np.ascontiguousarray(projection.real),
        projection_im=np.ascontiguousarray(projection.imag),
        t_real=t_real,
        t_imag=t_imag,
        residual=residual,
        rounding=rounding,
        gamma=gamma,
        largest_column=largest,
        basis_error=_rounding_norm(basis.B),
    )
    cached[key] = tiles
    return tiles


#: Reassociation and contraction only change the order and rounding of the sums, which the
#: rounding bound allows (Higham's bounds hold in any summation order).
_FAST = {"reassoc", "contract", "nsz"}


@njit(cache=True, nogil=True, fastmath=_FAST)
def _tile_peak(
    x_re: NDArray[np.float64],
    x_im: NDArray[np.float64],
    projection_re: NDArray[np.float32],
    projection_im: NDArray[np.float32],
    t_real: NDArray[np.float32],
    t_imag: NDArray[np.float32],
    row_start: NDArray[np.intp],
    column_start: NDArray[np.intp],
    residual: NDArray[np.float64],
    rounding: NDArray[np.float64],
) -> tuple[float, int, float, float]:
    """Return ``(peak, position, ||x||, sum_j |x_j| K_j)`` for ``x = x_re + j x_im``.

    ``x`` is rounded to float32, ``zeta = U^T x`` and ``amp'_q = sum_i zeta_i
    T[i, q]`` are summed in float32, tile by tile; ``peak = max_b (max_{q in b}
    |amp'_q| + ||x|| res_b)`` and ``position`` is its sample's index into the
    tiles' column order. One pass, no allocation but the small vectors.
    """
    r = x_re.size
    x_power = 0.0
    chain = 0.0
    x32_re = np.empty(r, dtype=np.float32)
    x32_im = np.empty(r, dtype=np.float32)
    for j in range(r):
        power = x_re[j] * x_re[j] + x_im[j] * x_im[j]
        x_power += power
        chain += math.sqrt(power) * rounding[j]
        x32_re[j] = np.float32(x_re[j])
        x32_im[j] = np.float32(x_im[j])
    x_norm = math.sqrt(x_power)
    rows = projection_re.shape[0]
    zeta_re = np.empty(rows, dtype=np.float32)
    zeta_im = np.empty(rows, dtype=np.float32)
    for i in range(rows):
        acc_re = np.float32(0.0)
        acc_im = np.float32(0.0)
        row_re = projection_re[i]
        row_im = projection_im[i]
        for j in range(r):
            acc_re += row_re[j] * x32_re[j] - row_im[j] * x32_im[j]
            acc_im += row_re[j] * x32_im[j] + row_im[j] * x32_re[j]
        zeta_re[i] = acc_re
        zeta_im[i] = acc_im
    width = t_real.shape[1]
    amp_re = np.empty(width, dtype=np.float32)
    amp_im = np.empty(width, dtype=np.float32)
    best = -1.0
    where = 0
    for b in range(row_start.size - 1):
        n = column_start[b + 1] - column_start[b]
        for k in range(n):
            amp_re[k] = 0.0
            amp_im[k] = 0.0
        for i in range(row_start[b], row_start[b + 1]):
            zr = zeta_re[i]
            zi = zeta_im[i]
            tr = t_real[i]
            ti = t_imag[i]
            for k in range(n):
                amp_re[k] += zr * tr[k] - zi * ti[k]
                amp_im[k] += zr * ti[k] + zi * tr[k]
        peak = np.float32(0.0)
        at = 0
        for k in range(n):
            power = amp_re[k] * amp_re[k] + amp_im[k] * amp_im[k]
            if power > peak:
                peak = power
                at = k
        value = math.sqrt(float(peak)) + residual[b] * x_norm
        if value > best:
            best = value
            where = column_start[b] + at
    return best, where, x_norm, chain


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
    tiles: EmissionTiles,
    evaluated: tuple[float, int, float, float],
    w_norm: float,
    projection_error: float,
) -> EmittedBound:
    """Return the bound from :func:`_tile_peak`'s figures of ``x``, off by ``projection_error``.

    ``projection_error`` bounds ``max_q |(x_conj - conj(B^H w))^T S_q|``: how far the
    computed ``x`` may move an amplitude.
    """  # fmt: skip
    peak, position, x_norm, chain = evaluated
    if not (math.isfinite(w_norm) and math.isfinite(x_norm)):
        return EmittedBound(math.inf, math.inf, w_norm, 0)
    peak = max(peak, 0.0)
    rounding = tiles.gamma * chain
    node = peak * (1.0 + 4.0 * _U32) + rounding + projection_error + w_norm * basis.residual
    # float32 underflow (flushed or gradual) loses at most 2^-126 an operation.
    node += _UNDERFLOW * (tiles.projection_re.shape[1] + tiles.t_real.shape[0])
    amplitude = basis.band_amplitude(node, w_norm)
    return EmittedBound(node, amplitude, w_norm, int(tiles.columns[position]))


def _accumulation_error(basis: LerBasis, tiles: EmissionTiles, w_norm: float) -> float:
    """Return how far float64 sums over N elements can move ``x``'s amplitudes.

    Each entry of ``x`` is off by at most ``gamma_N ||w||`` (columns of ``B`` of unit
    norm), so an amplitude by that times ``sqrt(r) max_q ||S_q||``.
    """
    scale = math.sqrt(basis.rank) * tiles.largest_column * w_norm
    return _gamma(4 * basis.n_elements + 4, _U64) * scale


def emitted_bound(
    basis: LerBasis, w: ArrayLike, tiles: EmissionTiles | None = None
) -> EmittedBound:
    """Return a rigorous bound of the LER amplitude of ``w`` (see the module notes).

    Parameters
    ----------
    basis : LerBasis
        The LER's basis.
    w : array_like, shape (N,)
        Any weights (emitted ones in particular), internal units.
    tiles : EmissionTiles, optional
        :func:`emission_tiles` of ``basis``, if the caller holds them.
    """
    w = np.ascontiguousarray(w, dtype=np.complex128)
    if w.shape != (basis.n_elements,):
        raise ValueError(f"w must have shape ({basis.n_elements},), got {w.shape}")
    if tiles is None:
        tiles = emission_tiles(basis)
    x_conj = np.dot(np.conj(w), basis.B)  # conj(B^H w): amplitudes are x_conj^T S
    w_norm = math.sqrt(float(np.vdot(w, w).real))
    x_re, x_im = np.ascontiguousarray(x_conj.real), np.ascontiguousarray(x_conj.imag)
    evaluated = _tile_peak(x_re, x_im, *tiles.kernel_arrays)
    return _bound(basis, tiles, evaluated, w_norm, _accumulation_error(basis, tiles, w_norm))


@njit(cache=True, nogil=True, fastmath=_FAST)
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
    """Return ``(in range, norms, _tile_peak(scale conj(B32^H q)))`` for the codes' ``q``.

    ``tile_arrays`` is :attr:`EmissionTiles.kernel_arrays`.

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
    evaluated = _tile_peak(x_re, x_im, *tile_arrays)
    return True, (total, math.sqrt(power), math.sqrt(fourth), largest), evaluated


def codes_bound(
    basis: LerBasis, hardware: Hardware, codes: Codes, tiles: EmissionTiles | None = None
) -> EmittedBound:
    """Return :func:`emitted_bound` of the weights ``codes`` emit, from the codes themselves.

    :func:`codes_certificate`'s bound.
    """
    return codes_certificate(basis, hardware, codes, tiles)[0]


def codes_certificate(
    basis: LerBasis, hardware: Hardware, codes: Codes, tiles: EmissionTiles | None = None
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
        tiles = emission_tiles(basis)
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
    error += tiles.basis_error * w_norm * tiles.largest_column
    # The tables' values are the formula's to a few ulps: |dw_n| <= 8 u |w_n|.
    error += 8.0 * _U64 * w_norm * (tiles.largest_column + basis.residual)
    return _bound(basis, tiles, evaluated, w_norm, error), norms


def certified_emitted_power(basis: LerBasis, w: ArrayLike) -> float:
    """Return a rigorous upper bound of ``max_q |w^H a_q|^2`` over the LER (and band), linear.

    Equivalent in meaning to :func:`nearfield.solvers.base.certified_max_power`
    with no orthogonal rows, and within about 0.03 dB of it, but an order of
    magnitude faster for weights that are not orthogonal to the basis.
    """
    return emitted_bound(basis, w).power
