"""The LER's steering matrix compressed tile by tile: every sample's amplitude in one pass.

:func:`nearfield.solvers.base.certified_max_power`'s branch and bound is fast for
weights that, like DoSP's, are orthogonal to most of the basis: only a few rows
of ``S`` are evaluated and a few blocks read. Weights that are not (an emitted
``w`` with its quantisation error on every row, RZF's, the exact optimum's)
make its triangle-inequality bounds 20 dB loose, and it reads all of ``S``.
Splitting the rows (bound some by Cauchy-Schwarz, evaluate the rest) fails too:
at the maximum, the parts cancel each other. What is done instead: every sample
is evaluated, from a compressed ``S``.

- The columns of ``S`` are grouped into *tiles* of nearby samples (recursive
  bisection of the LER along the axis spanning the most resolution cells:
  extent times the spread of the direction cosines over the array; with a
  band, a tile holds all the frequencies of its samples). A tile's columns
  are nearly dependent: ``S_b = U_b T_b`` with ``p_b`` of about 22 rows for
  160 columns on the paper's LER (its singular values kept down to 1e-6 of the
  largest column norm, found from a randomized sketch of the tile).
- The amplitudes are ``x^T S_q`` (``x = conj(B^H w)`` for weights ``w``); per
  tile, ``zeta_b = U_b^T x`` (one float32 matrix-vector product over all tiles,
  ``sum p_b x r``) and ``amp_q = zeta_b^T T_b[:, q]`` (``sum p_b n_b``), both in
  one compiled pass: about 0.44 M complex multiply-adds instead of ``r M`` =
  1.55 M, stored in float32 (3.5 MB).

Each computed amplitude ``amp'_q`` is within

``4u |amp'_q| + ||x|| res_b + gamma sum_j |x_j| K_j`` (plus float32 underflow)

of ``|x^T S_q|``, with ``res_b = max_{q in b} ||S_q - U'_b T'_b[:, q]||``
measured at build time for the stored (complex64) factors ``U'``, ``T'`` in
float64, ``K_j = max_q sum_i |U'_ji| |T'_iq|`` and ``gamma = gamma_(2r+4) +
gamma_(2p+4) (1 + gamma_(2r+4)) + 2u`` the float32 rounding of both products
and of ``x`` (Higham's bounds, valid in any summation order; ``u = 2^-24``).
On the paper's LER the rounding terms are about 1e-9 of the amplitude and
``res_b`` about 3e-7 per unit ``||x||``: 0.03 dB at -80 dB. Two uses:

- :func:`tile_peak`: the largest bound, a certificate within 0.03 dB of the
  exact maximum (:mod:`nearfield.solvers.hardware.certificate`: emitted codes);
- :func:`max_amplitude`: the exact maximum, to float64 rounding: the bounds
  rule out every sample that cannot hold it, and the few left are evaluated
  from ``S`` itself (``certified_max_power`` for weights with no orthogonal
  rows, once :func:`sample_tiles` has been built for the basis).

RZF's full passes read every sample's bounds (:func:`tile_bounds`).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from nearfield.basis import LerBasis
from nearfield.solvers.kernels import UNIT_64, gather_columns

#: Columns per tile, at most (all frequencies of a tile's samples count). On the paper's LER
#: 256 (tiles of 160 samples, 22 rows each) reads 3.5 MB an evaluation, 128 read 4.6 MB.
DEFAULT_TILE_COLUMNS = 256
#: A tile keeps the singular values above this fraction of the largest column norm of S: the
#: residual it leaves is added to the bound (about 1e-6 ||B^H w||: 0.03 dB at -80 dB here).
DEFAULT_TILE_TOLERANCE = 1e-6
UNIT_32 = 2.0**-24
UNDERFLOW_32 = 2.0**-126


def gamma(n: int, unit: float) -> float:
    """Return Higham's ``gamma_n = n u / (1 - n u)``."""
    return n * unit / (1.0 - n * unit)


@dataclass(frozen=True, eq=False)
class SampleTiles:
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

    @property
    def n_tiles(self) -> int:
        """Number of tiles G."""
        return int(self.column_start.size - 1)

    @property
    def kernel_arrays(self) -> tuple[NDArray[Any], ...]:
        """Return the arrays :func:`tile_peak` and :func:`tile_bounds` read after ``x``."""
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


_TILES: weakref.WeakKeyDictionary[LerBasis, dict[tuple[int, float], SampleTiles]] = (
    weakref.WeakKeyDictionary()
)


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


#: Columns of the random sketch a tile's range is first found with (its rank is ~22 on the
#: paper's LER); a tile whose kept rank comes within _SKETCH_SLACK of it takes the full SVD.
_SKETCH_COLUMNS = 64
_SKETCH_SLACK = 8


def _sketch() -> NDArray[np.complex128]:
    """Return the fixed complex Gaussian sketch: rows for tiles up to 4x the default width."""
    rng = np.random.default_rng(20261224)
    shape = (4 * DEFAULT_TILE_COLUMNS, _SKETCH_COLUMNS)
    return rng.standard_normal(shape) + 1j * rng.standard_normal(shape)


def _truncated(
    block: NDArray[np.complex128], floor: float, sketch: NDArray[np.complex128]
) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """Return ``(U_p, T_p)``: ``block ~ U_p T_p`` keeping the singular values above ``floor``.

    A randomized range finder first (the block times a Gaussian sketch, its QR, the SVD
    of the block projected on it: 3x faster than the block's SVD here); the full SVD
    when the kept rank comes near the sketch's size or the block is wider than the
    sketch was made for. Either way the caller measures the residual exactly: the bound
    never depends on how good this factorisation is, only its tightness does.
    """
    r, n = block.shape
    columns = min(_SKETCH_COLUMNS, r, n)
    if columns == _SKETCH_COLUMNS and n <= sketch.shape[0]:
        basis_q, _ = np.linalg.qr(block @ sketch[:n])
        u_small, sv, vh = np.linalg.svd(basis_q.conj().T @ block, full_matrices=False)
        p = max(1, int(np.count_nonzero(sv > floor)))
        if p <= columns - _SKETCH_SLACK:
            return basis_q @ u_small[:, :p], sv[:p, None] * vh[:p]
    u_full, sv, vh = np.linalg.svd(block, full_matrices=False)
    p = max(1, int(np.count_nonzero(sv > floor)))
    return u_full[:, :p], sv[:p, None] * vh[:p]


def sample_tiles(
    basis: LerBasis,
    tile_columns: int = DEFAULT_TILE_COLUMNS,
    tolerance: float = DEFAULT_TILE_TOLERANCE,
) -> SampleTiles:
    """Return the compressed ``S`` of ``basis`` (cached per basis and parameters).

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
    residual of every column), 10 s over its 400 MHz band (2,048 tiles of 5
    samples at 29 frequencies).
    """
    key = (int(tile_columns), float(tolerance))
    cached = _TILES.setdefault(basis, {})
    if key in cached:
        return cached[key]
    r, q_count, f_count = basis.rank, basis.n_samples, basis.n_frequencies
    per_tile = max(1, int(tile_columns) // f_count)
    groups = _tile_samples(basis.radio.elements_wl, basis.points_wl, per_tile)
    largest = 0.0  # max_q ||S_q||, block by block (no (r, M) copy of S is made)
    for block in basis.S_blocks:
        largest = max(
            largest, float(np.sqrt(np.max(np.sum(block.real**2 + block.imag**2, axis=0))))
        )
    sketch = _sketch()
    factors_u: list[NDArray[np.complex64]] = []
    factors_t: list[NDArray[np.complex64]] = []
    columns: list[NDArray[np.intp]] = []
    residual = np.zeros(len(groups))
    rounding = np.zeros(r)
    widest_rank = 1
    for b, samples in enumerate(groups):
        cols = (np.arange(f_count)[:, None] * q_count + samples[None, :]).reshape(-1)
        block = gather_columns(basis.S_blocks, cols).T  # (r, n)
        u_p, t_p = _truncated(block, tolerance * largest, sketch)
        p = u_p.shape[1]
        u32 = u_p.astype(np.complex64)
        t32 = t_p.astype(np.complex64)
        u64, t64 = u32.astype(np.complex128), t32.astype(np.complex128)
        difference = block - u64 @ t64
        norms = np.sqrt(np.sum(difference.real**2 + difference.imag**2, axis=0))
        chain = np.abs(u64) @ np.abs(t64)  # K for this tile: (r, n)
        # The float64 evaluation of the difference is off by at most gamma_(p+2) K per entry.
        slack = gamma(2 * p + 4, UNIT_64) * float(np.sqrt(np.max(np.sum(chain**2, axis=0))))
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
    gamma_x = gamma(2 * r + 4, UNIT_32)
    factor = gamma_x + gamma(2 * widest_rank + 4, UNIT_32) * (1.0 + gamma_x) + 2.0 * UNIT_32
    tiles = SampleTiles(
        columns=np.concatenate(columns),
        column_start=column_start,
        row_start=row_start,
        projection_re=np.ascontiguousarray(projection.real),
        projection_im=np.ascontiguousarray(projection.imag),
        t_real=t_real,
        t_imag=t_imag,
        residual=residual,
        rounding=rounding,
        gamma=factor,
        largest_column=largest,
    )
    cached[key] = tiles
    return tiles


#: Reassociation and contraction only change the order and rounding of the sums, which the
#: rounding bound allows (Higham's bounds hold in any summation order).
FASTMATH = {"reassoc", "contract", "nsz"}


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def _projected(
    x_re: NDArray[np.float64],
    x_im: NDArray[np.float64],
    projection_re: NDArray[np.float32],
    projection_im: NDArray[np.float32],
    rounding: NDArray[np.float64],
) -> tuple[NDArray[np.float32], NDArray[np.float32], float, float]:
    """Return ``(Re zeta, Im zeta, ||x||, sum_j |x_j| K_j)``, ``zeta = U^T x32``."""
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
    return zeta_re, zeta_im, math.sqrt(x_power), chain


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def _tile_amplitudes(
    b: int,
    zeta_re: NDArray[np.float32],
    zeta_im: NDArray[np.float32],
    t_real: NDArray[np.float32],
    t_imag: NDArray[np.float32],
    row_start: NDArray[np.intp],
    column_start: NDArray[np.intp],
    amp_re: NDArray[np.float32],
    amp_im: NDArray[np.float32],
) -> int:
    """Write tile ``b``'s amplitudes ``zeta_b^T T_b`` into ``amp_re``, ``amp_im``; return n_b."""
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
    return n


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def tile_peak(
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

    ``peak = max_b (max_{q in b} |amp'_q| + ||x|| res_b)`` and ``position`` is
    its sample's index into the tiles' column order. One pass, no allocation
    but the small vectors.
    """
    zeta_re, zeta_im, x_norm, chain = _projected(x_re, x_im, projection_re, projection_im, rounding)
    width = t_real.shape[1]
    amp_re = np.empty(width, dtype=np.float32)
    amp_im = np.empty(width, dtype=np.float32)
    best = -1.0
    where = 0
    for b in range(row_start.size - 1):
        n = _tile_amplitudes(
            b, zeta_re, zeta_im, t_real, t_imag, row_start, column_start, amp_re, amp_im
        )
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


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def tile_bounds(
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
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
) -> tuple[float, float]:
    """Write every sample's amplitude bounds (tile order) into ``lower``, ``upper``.

    ``(1 -+ 4u) |amp'_q| -+ ||x|| res_b``: the bounds of ``|x^T S_q|`` but for the
    term common to all samples, ``gamma sum_j |x_j| K_j`` plus underflow
    (:func:`common_slack`). Returns ``(||x||, sum_j |x_j| K_j)``.
    """
    zeta_re, zeta_im, x_norm, chain = _projected(x_re, x_im, projection_re, projection_im, rounding)
    width = t_real.shape[1]
    amp_re = np.empty(width, dtype=np.float32)
    amp_im = np.empty(width, dtype=np.float32)
    for b in range(row_start.size - 1):
        n = _tile_amplitudes(
            b, zeta_re, zeta_im, t_real, t_imag, row_start, column_start, amp_re, amp_im
        )
        spread = residual[b] * x_norm
        start = column_start[b]
        for k in range(n):
            value = math.sqrt(float(amp_re[k] * amp_re[k] + amp_im[k] * amp_im[k]))
            lower[start + k] = value * (1.0 - 4.0 * UNIT_32) - spread
            upper[start + k] = value * (1.0 + 4.0 * UNIT_32) + spread
    return x_norm, chain


@njit(cache=True, nogil=True, fastmath=FASTMATH)
def tile_strongest(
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
    count: int,
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Return the tile-order positions of the ``count`` largest ``|amp'_q|^2``, and those values.

    The computed amplitudes of :func:`tile_bounds` (the middle of its bounds),
    without the bounds: a min-heap of ``count`` entries is kept while the tiles
    are evaluated, so no per-sample array is written (RZF's first pass, which
    only picks its candidates). Fewer entries if there are fewer samples; the
    values are in heap order, not sorted.
    """
    zeta_re, zeta_im, _, _ = _projected(x_re, x_im, projection_re, projection_im, rounding)
    width = t_real.shape[1]
    amp_re = np.empty(width, dtype=np.float32)
    amp_im = np.empty(width, dtype=np.float32)
    size = min(count, column_start[-1])
    heap = np.full(size, -1.0)
    where = np.zeros(size, dtype=np.intp)
    if size == 0:
        return where, heap
    for b in range(row_start.size - 1):
        n = _tile_amplitudes(
            b, zeta_re, zeta_im, t_real, t_imag, row_start, column_start, amp_re, amp_im
        )
        start = column_start[b]
        for k in range(n):
            power = float(amp_re[k] * amp_re[k] + amp_im[k] * amp_im[k])
            if power <= heap[0]:
                continue
            # Replace the heap's least and sift it down.
            i = 0
            while True:
                child = 2 * i + 1
                if child >= size:
                    break
                if child + 1 < size and heap[child + 1] < heap[child]:
                    child += 1
                if heap[child] >= power:
                    break
                heap[i] = heap[child]
                where[i] = where[child]
                i = child
            heap[i] = power
            where[i] = start + k
    return where, heap


def common_slack(tiles: SampleTiles, chain: float) -> float:
    """Return the bound's term common to every sample, from the kernels' ``chain``.

    The rounding ``gamma sum_j |x_j| K_j`` and float32 underflow (flushed or
    gradual: at most 2^-126 an operation).
    """
    return tiles.gamma * chain + UNDERFLOW_32 * (
        tiles.projection_re.shape[1] + tiles.t_real.shape[0]
    )


@dataclass(frozen=True, eq=False)
class TileBounds:
    """Every column's amplitude bounds for one ``x`` (:func:`column_bounds`), in tile order.

    ``lower - slack <= |x^T S_q| <= upper + slack`` for the column ``columns[i]`` of
    entry ``i``; ``tiles`` and ``x_conj`` (its own array) are what they were computed from.
    """

    tiles: SampleTiles
    x_conj: NDArray[np.complex128]
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    slack: float

    def scaled(self, factor: float, x_conj: NDArray[np.complex128]) -> TileBounds:
        """Return the bounds for ``x_conj = fl(factor * self.x_conj)``, ``factor > 0``.

        ``|x'^T S_q|`` is within ``||x' - factor x|| ||S_q||`` of ``factor |x^T S_q|``, and
        ``||x' - factor x|| <= 2u factor ||x||`` (each part rounded once); the products
        ``factor * lower`` and ``factor * upper`` are off by at most ``u`` of the largest
        upper bound each. Both go into the new slack (``u = 2^-53``): a product of
        ``M`` numbers instead of a pass (finalize's normalisation of a ``w`` whose norm
        rounds above 1).
        """
        top = float(self.upper.max()) if self.upper.size else 0.0
        x_norm = float(np.linalg.norm(self.x_conj))
        rounding = 2.0 * UNIT_64 * (x_norm * self.tiles.largest_column + 2.0 * top)
        slack = factor * (self.slack + rounding) * (1.0 + 4.0 * UNIT_64)
        return TileBounds(self.tiles, x_conj, self.lower * factor, self.upper * factor, slack)


def column_bounds(tiles: SampleTiles, x_conj: NDArray[np.complex128]) -> TileBounds:
    """Return every column's bounds of ``|x_conj^T S_q|`` (one :func:`tile_bounds` pass)."""
    x_conj = np.ascontiguousarray(x_conj, dtype=np.complex128)
    lower = np.empty(tiles.columns.size)
    upper = np.empty(tiles.columns.size)
    _, chain = tile_bounds(
        np.ascontiguousarray(x_conj.real), np.ascontiguousarray(x_conj.imag),
        *tiles.kernel_arrays, lower, upper,
    )  # fmt: skip
    return TileBounds(tiles, x_conj, lower, upper, common_slack(tiles, chain))


def strongest_columns(
    tiles: SampleTiles, x_conj: NDArray[np.complex128], count: int
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Return the tile-order positions of the ``count`` largest ``|x_conj^T S_q|^2``, and those.

    The computed amplitudes, squared (one :func:`tile_strongest` pass, in heap order).
    """
    x_conj = np.ascontiguousarray(x_conj, dtype=np.complex128)
    return tile_strongest(
        np.ascontiguousarray(x_conj.real), np.ascontiguousarray(x_conj.imag),
        *tiles.kernel_arrays, count,
    )  # fmt: skip


def max_amplitude(
    basis: LerBasis,
    tiles: SampleTiles,
    x_conj: NDArray[np.complex128],
    known: TileBounds | None = None,
) -> float:
    """Return ``max_m |x_conj^T S_m|`` over every column of ``S``, to float64 rounding.

    The tiles' bounds of every column (:func:`column_bounds`; ``known`` when the
    caller has them for this very ``x_conj``, as RZF's last pass does), then the
    exact amplitude, from ``S`` itself, of the columns whose upper bound reaches
    the largest lower bound: any other column is below that column's amplitude,
    which is at least that lower bound. On RZF's and auto's answers for 40 users
    of the paper's LER, 1 column (the median) to 27 are evaluated, ``r``
    multiply-adds each.
    """
    if tiles.columns.size == 0:
        return 0.0
    x_conj = np.ascontiguousarray(x_conj, dtype=np.complex128)
    if known is None or known.tiles is not tiles or not np.array_equal(known.x_conj, x_conj):
        known = column_bounds(tiles, x_conj)
    lower, upper, slack = known.lower, known.upper, known.slack
    if not np.all(np.isfinite(upper)):
        return math.inf
    flagged = tiles.columns[upper + slack >= lower.max() - slack]
    return float(np.abs(gather_columns(basis.S_blocks, flagged) @ x_conj).max())


def built_tiles(basis: LerBasis) -> SampleTiles | None:
    """Return :func:`sample_tiles` of ``basis`` with the default parameters if built, else None."""
    cached = _TILES.get(basis)
    if cached is None:
        return None
    return cached.get((DEFAULT_TILE_COLUMNS, DEFAULT_TILE_TOLERANCE))
