"""The builders of an LER basis: the SVD of its steering matrix, whole or streamed.

Builders:

- ``"svd"``: ``numpy.linalg.svd`` of ``A`` (about 5 s on the paper's LER);
- ``"randomized"`` (default): a randomized range finder with one step of
  subspace iteration (Halko, Martinsson & Tropp 2011, algorithms 4.4 and 5.1),
  which sketches ``A`` with ``l`` random vectors and takes the exact SVD of
  the ``l x M`` projection ``Q_l^H A``. It works on ``A`` itself, not on the
  Gram matrix ``A A^H``, so it resolves singular values down to the same
  floor as the full SVD (about ``1e-13 sigma_1`` here) and keeps the same
  truncation ``sigma_th``. The sketch grows (by new vectors only: the
  factors computed so far are extended, not redone) until at least
  ``oversampling`` of its values fall below ``sigma_th``; at ``l = N`` it is
  exact. On the paper's LER it keeps rank 152, like the full SVD.

Memory. When ``A`` fits in ``memory_limit_bytes`` (complex128, default 1 GiB)
it is built once and decomposed as above. Otherwise (3-D volumes, bands) it
is never materialised: its columns are computed block by block, on all
cores, at each pass over them (sketch, subspace iteration, projection), and
the SVD of the projection is taken through a blocked QR; what is held is
``l x M`` (the projection) and ``r x M`` (``S``) complex128 besides blocks of
``A``. With a band the carrier's own basis (``Q`` columns, built first)
starts the sketch, so a few random vectors find what the other frequencies
add (the rank hardly grows: 152 -> 153 on the paper's LER over 400 MHz).
docs/performance.md gives the sizes: ``16 N M`` bytes for ``A``, ``16 r M``
for ``S``, ``16 l M`` for the projection.

Both run their LAPACK factorisations (QR, SVD) with one BLAS thread and their
matrix products with all of them (tall-skinny QRs share their pieces between
the cores, each factored on one thread): OpenBLAS's threaded factorisations
synchronise their threads at every panel, and when the cores are shared with
other processes (the 2-core machines this runs on) each synchronisation can
wait for a time slice, many times slower than one thread, while the
products keep their speed-up.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from functools import cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import blas
from threadpoolctl import ThreadpoolController

from nearfield.basis import (
    RESIDUAL_CHUNK,
    SIGMA_REL_THRESHOLD,
    LerBasis,
    as_radio,
    basis_fingerprint,
    sample_statistics,
    truncation_rank,
)
from nearfield.parallel import default_threads, executor
from nearfield.points import FloatArray, as_points, row_norms_squared
from nearfield.radio import Radio
from nearfield.steering import distances_wl, unit_phasors

DEFAULT_MEMORY_LIMIT_BYTES = 1 << 30
"""Largest steering matrix (complex128 bytes) a build holds whole; larger ones are streamed."""

BuildMethod = Literal["randomized", "svd"]
ProgressCallback = Callable[[str], None]

_RANDOMIZED_START = 192
_OVERSAMPLING = 24
#: Columns of A computed at once by the streamed builder (N x 4096 complex128: 64 MB for N = 1000).
_STREAM_BLOCK = 4096
#: Random vectors added to the carrier's basis to sketch what a band adds to it.
_BAND_SKETCH = 32


def _column_norms(block: NDArray[np.complex128]) -> FloatArray:
    return np.sqrt(np.sum(block.real**2 + block.imag**2, axis=0))


def _residual(
    A: NDArray[np.complex128], B: NDArray[np.complex128], S: NDArray[np.complex128]
) -> float:
    """Return ``max_m ||A[:, m] - B S[:, m]||``, computed in chunks of columns."""
    worst = 0.0
    for start, stop in _chunks(A.shape[1], RESIDUAL_CHUNK):
        diff = B @ S[:, start:stop]
        diff -= A[:, start:stop]
        worst = max(worst, float(np.max(_column_norms(diff))))
    return worst


class ColumnSource:
    """The columns of an LER's (stacked, internal) steering matrix, computed block by block.

    Column ``i Q + q`` is sample ``q`` at the ``i``-th frequency ratio. A block
    is a range of samples at one frequency; the element distances and the
    amplitudes of a range of samples are computed once for all its frequencies.
    """

    def __init__(
        self, radio: Radio, points_wl: FloatArray, ratios: FloatArray, power_scale: float
    ) -> None:
        self.radio = radio
        self.points_wl = points_wl
        self.ratios = ratios
        self.scale = 1.0 / math.sqrt(power_scale)
        self.n_rows = radio.n_elements
        self.n_samples = points_wl.shape[0]
        self.n_columns = self.n_samples * ratios.size
        self._gain = radio.gain()

    def blocks(
        self, nodes: Sequence[int] | None = None, block: int = _STREAM_BLOCK
    ) -> Iterator[tuple[int, int, NDArray[np.complex128]]]:
        """Yield ``(start, stop, A[:, start:stop])`` over the columns of the frequencies ``nodes``.

        Default every frequency; at most ``block`` samples a block. Sample
        ranges are computed on all cores, their frequencies in turn.
        """
        indices = list(range(self.ratios.size) if nodes is None else nodes)
        groups = self._mirror_groups(indices)
        q = self.n_samples
        for first in range(0, q, block):
            last = min(first + block, q)
            pts = self.points_wl[first:last]
            d = _parallel_distances(self.radio.elements_wl, pts)
            amplitude = None
            if self._gain is not None:
                amplitude = self._gain(self.radio.elements_wl, pts, d, False) * self.scale
            carrier = None
            for group in groups:
                if len(group) == 1:
                    i = group[0]
                    yield (
                        i * q + first,
                        i * q + last,
                        self._phasors(d, float(self.ratios[i]), amplitude),
                    )
                    continue
                if carrier is None:
                    carrier = self._phasors(d, 1.0, amplitude)
                low, high = group
                for i, block_i in zip(group, self._mirrored(d, carrier, low, high), strict=True):
                    yield i * q + first, i * q + last, block_i

    def _mirror_groups(self, indices: Sequence[int]) -> list[tuple[int, ...]]:
        """Return ``indices`` grouped into pairs ``(below, above)`` mirrored about the carrier.

        A pair's columns cost one complex exponential instead of two (see
        :meth:`_mirrored`); the others, the carrier among them, stay alone.
        """
        offsets = {i: float(self.ratios[i]) - 1.0 for i in indices}
        groups: list[tuple[int, ...]] = []
        left = list(indices)
        while left:
            i = left.pop(0)
            partner = next(
                (j for j in left if offsets[i] != 0.0 and abs(offsets[i] + offsets[j]) <= 1e-15),
                None,
            )
            if partner is None:
                groups.append((i,))
            else:
                left.remove(partner)
                groups.append((i, partner) if offsets[i] < 0 else (partner, i))
        return groups

    def _mirrored(
        self, d: FloatArray, carrier: NDArray[np.complex128], low: int, high: int
    ) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
        """Return the columns of the frequencies ``low`` and ``high`` (``1 -+ delta``), in order.

        ``exp(-j 2 pi (1 +- delta) d) = e0 exp(-+j 2 pi delta d)``, ``e0`` the carrier's
        columns (amplitudes included). The two offsets, taken from the ratios as
        stored, may differ in their last bit: ``eps = delta_low + delta_high``
        (exact, at most 1e-15) is applied to ``low``'s columns as ``1 - j 2 pi eps d``
        (a phase below 1e-9 rad for ``d <= 10^5``; the next term below 1e-18). The
        products are more accurate than the direct ``exp(-j 2 pi ratio d)``, whose
        ``ratio d`` is rounded: 6e-15 against 1.4e-12 on the paper's 400 MHz band,
        against extended precision.
        """
        delta = float(self.ratios[high]) - 1.0
        eps = (float(self.ratios[low]) - 1.0) + delta
        out_high = np.empty(d.shape, dtype=np.complex128)
        out_low = np.empty(d.shape, dtype=np.complex128)

        def fill(rows: slice) -> None:
            phase = d[rows] * delta
            phase -= np.rint(phase)
            phase *= -2.0 * np.pi
            turn = out_high[rows]
            unit_phasors(phase, turn)
            np.multiply(carrier[rows], np.conj(turn), out=out_low[rows])
            turn *= carrier[rows]
            if eps != 0.0:
                out_low[rows] *= 1.0 - 2j * np.pi * eps * d[rows]

        _on_threads(fill, d.shape[0])
        return out_low, out_high

    def _phasors(
        self, d: FloatArray, ratio: float, amplitude: FloatArray | None
    ) -> NDArray[np.complex128]:
        """Return ``amplitude exp(-j 2 pi ratio d)`` (``scale / sqrt(N)`` without amplitudes)."""
        out = np.empty(d.shape, dtype=np.complex128)

        def fill(rows: slice) -> None:
            phase = d[rows] * ratio if ratio != 1.0 else d[rows].copy()
            phase -= np.rint(phase)
            phase *= -2.0 * np.pi
            unit_phasors(phase, out[rows])
            if amplitude is None:
                out[rows] *= self.scale / math.sqrt(self.n_rows)
            else:
                out[rows] *= amplitude[rows]

        _on_threads(fill, d.shape[0])
        return out

    def materialise(self) -> NDArray[np.complex128]:
        """Return the whole ``N x M`` matrix (the radio's own steering vectors, scaled)."""
        if self.ratios.size == 1:  # one frequency: the matrix itself, not a copy of it
            A = self.radio.steering_matrix(self.points_wl, frequency_ratio=float(self.ratios[0]))
        else:
            A = np.empty((self.n_rows, self.n_columns), dtype=np.complex128)
            q = self.n_samples
            for i, ratio in enumerate(self.ratios):
                A[:, i * q : (i + 1) * q] = self.radio.steering_matrix(
                    self.points_wl, frequency_ratio=float(ratio)
                )
        if self.scale != 1.0:
            A *= self.scale
        return A


def _on_threads(fill: Callable[[slice], None], rows: int) -> None:
    """Run ``fill`` on row ranges of about 64 rows, on all cores (numpy releases the GIL)."""
    step = 64
    slices = [slice(start, min(start + step, rows)) for start in range(0, rows, step)]
    workers = min(default_threads(), len(slices))
    if workers > 1:
        list(executor(workers).map(fill, slices))
    else:
        for part in slices:
            fill(part)


def _parallel_distances(elements_wl: FloatArray, points_wl: FloatArray) -> FloatArray:
    """Return the ``(N, P)`` element-to-point distances, rows computed on all cores."""
    out = np.empty((elements_wl.shape[0], points_wl.shape[0]))

    def fill(rows: slice) -> None:
        out[rows] = distances_wl(elements_wl[rows], points_wl)

    _on_threads(fill, elements_wl.shape[0])
    return out


def build_basis(
    radio: Radio | ArrayLike,
    points_wl: ArrayLike,
    *,
    method: BuildMethod = "randomized",
    sigma_rel_threshold: float = SIGMA_REL_THRESHOLD,
    seed: int = 0,
    progress: ProgressCallback | None = None,
    memory_limit_bytes: int = DEFAULT_MEMORY_LIMIT_BYTES,
) -> LerBasis:
    """Return the LER basis of the access point ``radio`` and the samples ``points_wl``.

    Parameters
    ----------
    radio : Radio or array_like of shape (N, 3) or (N, 2)
        The access point's model, or element positions in wavelengths (the
        paper's model).
    points_wl : array_like, shape (Q, 3) or (Q, 2)
        LER sample points, in wavelengths.
    method : {"randomized", "svd"}
        Builder; both keep ``sigma_j > sigma_rel_threshold * sigma_1``. ``svd``
        needs the whole steering matrix.
    sigma_rel_threshold : float
        Relative truncation threshold (the paper's ``sigma_th / sigma_1``).
    seed : int
        Seed of the randomized sketch, so builds are reproducible.
    progress : callable, optional
        Called with a stage name (``"steering"``, ``"decompose"``, ``"residual"``)
        as each stage starts.
    memory_limit_bytes : int
        Largest steering matrix held whole (complex128 bytes); beyond it the
        columns are streamed (see the module notes).
    """
    if not 0.0 < sigma_rel_threshold < 1.0:
        raise ValueError(f"sigma_rel_threshold must be in (0, 1), got {sigma_rel_threshold!r}")
    radio = as_radio(radio)
    points = as_points(points_wl, "points_wl")
    if points.shape[0] == 0:
        raise ValueError("the LER has no sample points")
    notify = progress or (lambda _stage: None)
    notify("steering")
    ratios = np.ones(1) if radio.band is None else radio.band.node_ratios()
    whole = 16 * radio.n_elements * points.shape[0] * ratios.size <= memory_limit_bytes
    power_scale, spread = 1.0, 0.0
    held_whole = radio.band is None and (method == "svd" or whole)
    if held_whole:
        # One frequency, held whole: the largest column power is read off A itself (a pass
        # over the samples of its own cost 0.28 s of a 2 s build with spherical spreading).
        A = ColumnSource(radio, points, ratios, 1.0).materialise()
        if radio.propagation.absolute:
            peak = max(
                (float(np.max(_column_norms(A[:, a:b]))) for a, b in _chunks(A.shape[1], 4096)),
                default=0.0,
            )
            if peak > 0:
                power_scale = peak * peak
                A *= 1.0 / peak
    else:
        stats = sample_statistics(radio, points, need_spread=radio.band is not None)
        if radio.propagation.absolute and stats.max_column_power > 0:
            power_scale = stats.max_column_power
        spread = stats.spread_wl
        source = ColumnSource(radio, points, ratios, power_scale)
    if held_whole or method == "svd":
        if not held_whole:
            A = source.materialise()
        notify("decompose")
        if method == "svd":
            with _one_blas_thread():
                U, sigma, Vh = np.linalg.svd(A, full_matrices=False)
            r = truncation_rank(sigma, sigma_rel_threshold)
            B = U[:, :r]
            S = sigma[:r, None] * Vh[:r]
        elif method == "randomized":
            B, S, sigma = _randomized_basis(A, sigma_rel_threshold, np.random.default_rng(seed))
        else:
            raise ValueError(f"unknown basis method {method!r}; expected 'randomized' or 'svd'")
        notify("residual")
        residual = _residual(A, B, S)
    elif method == "randomized":
        initial = None
        if radio.band is not None:
            carrier = ColumnSource(radio, points, np.ones(1), power_scale)
            if 16 * carrier.n_rows * carrier.n_columns <= memory_limit_bytes:
                initial, _, _ = _randomized_basis(
                    carrier.materialise(), sigma_rel_threshold, np.random.default_rng(seed)
                )
            else:
                initial = _streamed_basis(
                    carrier, sigma_rel_threshold, np.random.default_rng(seed), None, notify
                )[0]
        notify("decompose")
        B, S, sigma, residual = _streamed_basis(
            source, sigma_rel_threshold, np.random.default_rng(seed + 1), initial, notify
        )
    else:
        raise ValueError(f"unknown basis method {method!r}; expected 'randomized' or 'svd'")
    return LerBasis(
        radio=radio,
        points_wl=points,
        B=B,
        S=S,
        singular_values=np.array(sigma, dtype=np.float64),
        sigma_rel_threshold=sigma_rel_threshold,
        residual=residual,
        fingerprint=basis_fingerprint(radio, points, sigma_rel_threshold),
        method=method,
        power_scale=power_scale,
        spread_wl=spread,
    )


@cache
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()


def _one_blas_thread() -> AbstractContextManager[object]:
    """Return a context in which BLAS/LAPACK calls use one thread (see the module notes)."""
    return _blas_controller().limit(limits=1, user_api="blas")


def _orthonormal(Y: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """Return an orthonormal basis of the columns of ``Y`` (Householder QR, one thread)."""
    with _one_blas_thread():
        return np.linalg.qr(Y, mode="reduced")[0]


#: Columns at least this many times their width are orthonormalised by a tall-skinny QR.
_TALL = 32
#: ... whose R factor's diagonal spans at most this ratio (else the Householder QR itself).
_TALL_CONDITION = 1e12


def _hermitian(upper: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """Return the Hermitian matrix whose upper triangle ``zherk`` wrote into ``upper``."""
    return np.triu(upper) + np.triu(upper, 1).conj().T


def _orthonormal_columns(Y: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """Return an F-ordered orthonormal basis of the columns of ``Y`` (``M x l``).

    For a tall ``Y`` (``M >= 32 l``): ``R`` from a tall-skinny QR on all cores
    (:func:`_tsqr`), ``Y R^-1`` (orthonormal to about ``u cond(Y)``, spanning
    what the Householder ``Q`` would, to the same backward error), then one
    CholeskyQR step, which brings its orthogonality to rounding; the
    triangular solves and the Gram matrix are BLAS-3 calls on F-ordered
    arrays (no copies when ``Y`` is F-ordered), faster than a one-thread
    Householder QR forming ``Q`` for the tall shapes of the streamed builder. Other
    shapes, and columns too close to dependent (the diagonal of ``R`` over
    :data:`_TALL_CONDITION`, or a Cholesky factorisation that fails), get the
    Householder QR.
    """
    m, width = Y.shape
    if m >= _TALL * width and width:
        R = _tsqr(lambda start, stop: Y[start:stop], m, width, 8 * _STREAM_BLOCK)
        diagonal = np.abs(np.diag(R))
        if diagonal.min() * _TALL_CONDITION > diagonal.max():
            Q = blas.ztrsm(1.0, R, Y, side=1)  # X R = Y
            upper = blas.zherk(1.0, Q, trans=2)  # the upper triangle of Q^H Q
            try:
                L = np.linalg.cholesky(_hermitian(upper))
            except np.linalg.LinAlgError:
                pass
            else:
                return blas.ztrsm(1.0, L.conj().T, Q, side=1, overwrite_b=1)  # Q L^-H
    return np.asfortranarray(_orthonormal(Y))


def _orthonormal_extension(
    blocks: Sequence[NDArray[np.complex128]], Y: NDArray[np.complex128]
) -> NDArray[np.complex128]:
    """Return orthonormal columns spanning what ``Y`` adds to ``blocks`` (orthonormal, F-ordered).

    Block Gram-Schmidt against each block, done twice (the second pass removes
    what rounding left of their span after the first), as BLAS calls (``Q^H Y``
    with a conjugate-transposed operand, ``Y -= Q H`` in place: numpy's
    products would copy ``Q`` conjugated at every pass), then
    :func:`_orthonormal_columns` of the remainder.
    """
    for _ in range(2):
        for Q in blocks:
            H = blas.zgemm(1.0, Q, Y, trans_a=2)
            Y = blas.zgemm(-1.0, Q, H, beta=1.0, c=Y, overwrite_c=1)
    return _orthonormal_columns(Y)


def _randomized_basis(
    A: NDArray[np.complex128], sigma_rel_threshold: float, rng: np.random.Generator
) -> tuple[NDArray[np.complex128], NDArray[np.complex128], NDArray[np.float64]]:
    """Return ``(B, S, sigma)`` from a growing randomized range finder of ``A``.

    The range finder with one step of subspace iteration (Halko et al., alg.
    4.4): ``Q1 = orth(A Omega)``, ``Q2 = orth(A^H Q1)``, ``Q3 = orth(A Q2)``,
    ``P = Q3^H A``, re-orthonormalised at each step so that small singular
    values are not lost to rounding. When the sketch proves too small, it
    grows by new random columns only: each of ``Q1``, ``Q2``, ``Q3`` is
    extended by the orthonormal part of the new columns' products
    (:func:`_orthonormal_extension`) and ``P`` by their rows, which spans
    exactly the subspace a single sketch of all the columns would (the XL
    box, rank 369, in 2 rounds instead of 3 whole ones). The SVD of ``P``
    comes from :func:`_rotate_to_singular_rows`; ``Q3`` is rotated with it, so
    that the next round appends to ``[Q3 U, U^H P]``, the same subspace.

    Each factor is kept as its F-ordered blocks, one a round, and the tall one
    (``M x l``) conjugated: ``conj(A^H Q1) = A^T conj(Q1)`` and ``A Q2 =
    (conj(Q2)^H A^T)^T`` are then BLAS products on ``A``'s transposed view, and
    nothing of size ``M x l`` is ever conjugated or copied (``conj`` commutes
    with the orthonormalisation).
    """
    A = np.ascontiguousarray(A)
    n, q = A.shape
    cap = min(n, q)
    size = min(cap, _RANDOMIZED_START)
    # Each factor as its F-ordered blocks, one a round (Q2 conjugated).
    Q1: list[NDArray[np.complex128]] = []
    Q2_conj: list[NDArray[np.complex128]] = []
    Q3: list[NDArray[np.complex128]] = []
    projected = np.empty((0, q), dtype=np.complex128)
    while True:
        old = projected.shape[0]
        # Complex Gaussian sketch: pairs of standard normals viewed as (re, im).
        omega = rng.standard_normal((q, 2 * (size - old))).view(np.complex128)
        Q1.append(_orthonormal_extension(Q1, A @ omega))
        Q2_conj.append(_orthonormal_extension(Q2_conj, blas.zgemm(1.0, A.T, np.conj(Q1[-1]))))
        Q3.append(_orthonormal_extension(Q3, blas.zgemm(1.0, Q2_conj[-1], A.T, trans_a=2).T))
        grown = np.empty((size, q), dtype=np.complex128)
        grown[:old] = projected
        np.matmul(Q3[-1].conj().T, A, out=grown[old:])
        projected = grown
        eigen = _gram_eigen(projected)
        values = eigen[0]
        if size < cap and values[-1] >= _GRAM_TRUSTED * values[0] > 0.0:
            # Every singular value is well above the truncation (and accurate from the Gram
            # matrix): the sketch must grow; no need to rotate to the singular rows yet.
            size = _next_size(np.sqrt(values), sigma_rel_threshold, size, cap)
            continue
        U_small, sigma = _rotate_to_singular_rows(projected, eigen)
        Q3 = [np.asfortranarray(np.concatenate(Q3, axis=1) @ U_small)]
        r = truncation_rank(sigma, sigma_rel_threshold)
        if r + _OVERSAMPLING <= size or size >= cap:
            break
        size = _next_size(sigma, sigma_rel_threshold, size, cap)
    return np.ascontiguousarray(Q3[0][:, :r]), np.ascontiguousarray(projected[:r]), sigma


def _next_size(sigma: FloatArray, sigma_rel_threshold: float, size: int, cap: int) -> int:
    """Return the next sketch size after one too small: twice, or what the decay tells.

    The sketch's singular values estimate the leading ones. When the truncation
    falls inside the sketch (only the oversampling was short), it grows to the
    rank plus twice the oversampling. Otherwise, where their log decays
    steadily over the last quarter, the index where it would cross the
    truncation is extrapolated, and the sketch grows to it plus twice the
    oversampling (at least 1.25x, at most 3x: the XL box's 192 values
    extrapolate to 418 for a rank of 369), else twice; at most ``cap``.
    """
    r = truncation_rank(sigma, sigma_rel_threshold)
    if r < size:  # the truncation is inside the sketch already: grow to it plus the margin
        return min(cap, max(size + 1, r + 2 * _OVERSAMPLING))
    grown = 2 * size
    tail = sigma[size - size // 4 :]
    if tail.size >= 8 and np.all(tail > 0) and sigma[0] > 0:
        slope = float(np.polyfit(np.arange(tail.size), np.log(tail), 1)[0])
        if slope < 0:
            steps = math.log(sigma_rel_threshold * sigma[0] / tail[-1]) / slope
            guess = size + math.ceil(steps) + 2 * _OVERSAMPLING
            grown = min(3 * size, max(guess, int(1.25 * size)))
    return min(cap, grown)


def _tsqr_r(projected: NDArray[np.complex128], chunk: int) -> NDArray[np.complex128]:
    """Return the R factor (``width x width``) of ``projected^H`` (``projected`` is ``width x M``).

    Tall-skinny QR: each chunk of ``chunk`` columns is conjugate-transposed, stacked
    onto a running R and factored again, so only ``2 width`` rows are held per
    core. The chunks are shared out between the cores, each reducing its own
    with one BLAS thread (see the module notes), and their R factors are
    reduced last; R is unique up to the signs of its rows, which ``R^H R``
    (all the caller uses: its singular values and right vectors) does not see.
    """
    width, m = projected.shape
    return _tsqr(lambda start, stop: projected[:, start:stop].conj().T, m, width, chunk)


def _tsqr(
    piece: Callable[[int, int], NDArray[np.complex128]], m: int, width: int, chunk: int
) -> NDArray[np.complex128]:
    """Return the R factor of the ``m x width`` matrix whose rows ``start:stop`` are ``piece``'s.

    See :func:`_tsqr_r`; at most ``chunk`` rows a piece, as many pieces per core.
    """
    # As many pieces per core: one piece nearly as tall as the matrix leaves a core idle.
    threads = max(default_threads(), 1)
    per_core = -(-m // threads)
    spans = list(_chunks(m, -(-per_core // -(-per_core // chunk))))
    workers = max(min(threads, len(spans)), 1)

    def reduce(part: Sequence[tuple[int, int]]) -> NDArray[np.complex128]:
        R = np.zeros((0, width), dtype=np.complex128)
        for start, stop in part:
            R = np.linalg.qr(np.concatenate([R, piece(start, stop)]), mode="r")[:width]
        return R

    with _one_blas_thread():
        parts = [spans[i::workers] for i in range(workers)]
        if workers > 1:
            factors = list(executor(workers).map(reduce, parts))
            R = np.linalg.qr(np.concatenate(factors), mode="r")[:width]
        else:
            R = reduce(spans)
    if R.shape[0] < width:
        R = np.concatenate([R, np.zeros((width - R.shape[0], width), dtype=np.complex128)])
    return R


#: Eigenvalues of the Gram matrix ``P P^H`` at least this fraction of the largest are
#: trusted: rounding (about 1e-16 of the largest) turns their vectors by at most about
#: 1e-7, which leaks at most about 3e-12 of the largest singular value into the other
#: rows, well below the truncation's 1e-10. The rest go through a QR.
_GRAM_TRUSTED = 1e-9


def _gram_eigen(
    projected: NDArray[np.complex128],
) -> tuple[NDArray[np.float64], NDArray[np.complex128]]:
    """Return the eigenvalues (descending) and eigenvectors of ``P P^H`` (``P``: ``width x M``)."""
    # P P^H = conj(a^H a) for a = P^T, an F-ordered view of the C-ordered P both builders
    # hold: one Hermitian rank-k update (half a product's work), no conjugated copy of P.
    upper = blas.zherk(1.0, np.ascontiguousarray(projected).T, trans=2)
    gram = _hermitian(upper).conj()
    values, vectors = np.linalg.eigh(gram)
    return values[::-1], np.ascontiguousarray(vectors[:, ::-1])


def _rotate_to_singular_rows(
    projected: NDArray[np.complex128],
    eigen: tuple[NDArray[np.float64], NDArray[np.complex128]] | None = None,
) -> tuple[NDArray[np.complex128], NDArray[np.float64]]:
    """Return ``(U, sigma)`` of ``projected`` (``width x M``) and rotate it to ``U^H projected``.

    ``U`` (``width x width``, unitary) holds its left singular vectors, ``sigma`` its
    singular values, descending; on return row ``i`` of ``projected`` is ``u_i^H P``
    (norm ``sigma_i``). The dominant directions come from the eigenvectors of the
    Gram matrix ``P P^H`` (one product over the columns, far cheaper than a QR of the
    ``M x width`` matrix), where
    they are accurate: eigenvalues above :data:`_GRAM_TRUSTED` of the largest. The
    others, whose Gram eigenvectors rounding mixes up, are the SVD of their rotated
    rows, from a tall-skinny QR of those few rows only. Whatever the accuracy of
    ``U``, the rotated rows are exact products, so the caller's residual (the norm of
    the discarded rows) is exact too. ``eigen`` is :func:`_gram_eigen` of
    ``projected`` if the caller has it already.
    """
    width, m = projected.shape
    spans = list(_chunks(m, 8 * _STREAM_BLOCK))
    values, vectors = _gram_eigen(projected) if eigen is None else eigen
    trusted = int(np.count_nonzero(values >= _GRAM_TRUSTED * max(values[0], 0.0)))
    rotation = vectors.conj().T
    for start, stop in spans:
        projected[:, start:stop] = rotation @ projected[:, start:stop]
    U = vectors
    norms = np.sqrt(sum(row_norms_squared(projected[:trusted, a:b]) for a, b in spans))
    if trusted < width:
        rest = projected[trusted:]
        R = _tsqr_r(rest, 8 * _STREAM_BLOCK)
        with _one_blas_thread():
            U_rest, sigma_rest, _ = np.linalg.svd(R.conj().T)
        turn = U_rest.conj().T
        for start, stop in spans:
            rest[:, start:stop] = turn @ rest[:, start:stop]
        U = np.concatenate([vectors[:, :trusted], vectors[:, trusted:] @ U_rest], axis=1)
        sigma = np.concatenate([norms, sigma_rest])
    else:
        sigma = norms
    order = np.argsort(-sigma, kind="stable")
    moved = np.flatnonzero(order != np.arange(width))
    if moved.size:  # only about the trusted / QR boundary: permute that range alone
        lo, hi = int(moved[0]), int(moved[-1]) + 1
        projected[lo:hi] = projected[order[lo:hi]]
        U, sigma = U[:, order], sigma[order]
    return U, sigma


#: Frequencies whose columns sketch what a band adds to the carrier's basis (both edges, the
#: quarter points): the rank hardly grows over a band, and the tail residual of every column
#: is measured afterwards, so a sketch that missed something is seen, and redone in full.
_BAND_SKETCH_NODES = 5
#: A tail residual above this after a partial sketch makes the build sketch every column.
_RESIDUAL_TOLERANCE = 1e-8


def _sketch_nodes(n_nodes: int) -> list[int]:
    """Return up to :data:`_BAND_SKETCH_NODES` node indices spread over ``n_nodes``."""
    if n_nodes <= _BAND_SKETCH_NODES:
        return list(range(n_nodes))
    return sorted({round(i * (n_nodes - 1) / (_BAND_SKETCH_NODES - 1)) for i in range(5)})


def _streamed_basis(
    source: ColumnSource,
    sigma_rel_threshold: float,
    rng: np.random.Generator,
    initial: NDArray[np.complex128] | None,
    notify: ProgressCallback,
) -> tuple[NDArray[np.complex128], NDArray[np.complex128], NDArray[np.float64], float]:
    """Return ``(B, S, sigma, residual)`` of a matrix seen only through its column blocks.

    The randomized range finder of :func:`_randomized_basis`, written for
    columns computed on the fly: a sketch ``Y = A Omega`` accumulated over the
    blocks (each block's random vectors seeded by its position, so the result
    does not depend on the blocking); then, without ``initial``, one step of
    subspace iteration (``Z = A^H Q`` held, ``M x l``, orthonormalised, and ``A
    Z``); with ``initial`` (the carrier's basis, for a band) the sketch only
    looks for what ``initial`` misses, from the columns of a few frequencies,
    and ``Q = [initial, orth(Y - initial initial^H Y)]``. Then one pass forms
    the projection ``P = Q^H A`` and each column's distance to ``span Q``; the
    SVD of ``P`` comes from the eigenvectors of ``P P^H`` for its dominant
    directions and a tall-skinny QR of the rest (:func:`_rotate_to_singular_rows`),
    and the residual of every column is at most its distance to ``span Q`` plus
    ``||P_m - U_r S_m||``.
    """
    n, m = source.n_rows, source.n_columns
    cap = min(n, m)
    extra = _BAND_SKETCH if initial is not None else _RANDOMIZED_START
    size = min(cap, extra if initial is None else initial.shape[1] + extra)
    seed = int(rng.integers(2**31))
    partial = initial is not None and source.ratios.size > _BAND_SKETCH_NODES
    while True:
        nodes = _sketch_nodes(source.ratios.size) if partial else None
        sketch_width = size if initial is None else max(size - initial.shape[1], 1)
        Y = np.zeros((n, sketch_width), dtype=np.complex128)
        for start, stop, block in source.blocks(nodes):
            block_rng = np.random.default_rng([seed, sketch_width, start])
            omega = block_rng.standard_normal((stop - start, 2 * sketch_width)).view(np.complex128)
            Y += block @ omega
        if initial is None:
            basis = _orthonormal(Y)
            Z = np.empty((m, basis.shape[1]), dtype=np.complex128)
            for start, stop, block in source.blocks():
                Z[start:stop] = (basis.conj().T @ block).conj().T
            Z = _orthonormal_columns(Z)
            Y = np.zeros((n, basis.shape[1]), dtype=np.complex128)
            for start, stop, block in source.blocks():
                Y += block @ Z[start:stop]
            del Z
            basis = _orthonormal(Y)
        else:
            Y -= initial @ (initial.conj().T @ Y)
            basis = _orthonormal(np.concatenate([initial, _orthonormal(Y)], axis=1))
        width = basis.shape[1]
        projected = np.empty((width, m), dtype=np.complex128)
        distance = np.empty(m)
        basis_h = np.ascontiguousarray(basis.conj().T)
        for start, stop, block in source.blocks():
            projected[:, start:stop] = basis_h @ block
            block -= basis @ projected[:, start:stop]
            distance[start:stop] = _column_norms(block)
        U_small, sigma = _rotate_to_singular_rows(projected)
        r = truncation_rank(sigma, sigma_rel_threshold)
        if (r + _OVERSAMPLING > width and width < cap) or (
            partial and float(distance.max()) > _RESIDUAL_TOLERANCE
        ):
            del projected
            if r + _OVERSAMPLING > width and width < cap:
                size = _next_size(sigma, sigma_rel_threshold, size, cap)
            else:
                partial = False
            continue
        break
    notify("residual")
    B = basis @ U_small[:, :r]
    S = np.ascontiguousarray(projected[:r])  # = U_r^H P: the rows are rotated already
    # The residual of column m is at most its distance to span Q plus ||U_perp^H P_m||, the
    # norm of its discarded rows (exact products, whatever the accuracy of U_small).
    worst = 0.0
    for start, stop in _chunks(m, 8 * _STREAM_BLOCK):
        inner = distance[start:stop]
        if r < width:
            inner = inner + _column_norms(projected[r:, start:stop])
        worst = max(worst, float(np.max(inner)))
    return B, S, sigma, worst


def _chunks(total: int, size: int) -> Iterator[tuple[int, int]]:
    for start in range(0, total, size):
        yield start, min(start + size, total)
