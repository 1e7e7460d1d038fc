"""The LER basis: the dominant left singular vectors of the LER's steering matrix.

For an LER sampled at ``Q`` points, ``A = [a(r_1) ... a(r_Q)]`` is ``N x Q``
with thin SVD ``A = B Sigma V^H``. For an access point with a frequency band,
``A`` is the ``F`` steering matrices at the band's nodes side by side,
``[A(f_1) ... A(f_F)]`` (``M = F Q`` columns, frequency-major: column
``i Q + q`` is sample ``q`` at node ``i``); otherwise ``M = Q``. The basis keeps
the ``r`` components with ``sigma_j > sigma_rel_threshold * sigma_1`` (the
paper's ``sigma_th = 1e-10 sigma_1``), as

- ``B`` (``N x r``, orthonormal columns, F-ordered so column slices are contiguous),
- ``S = B^H A = Sigma_r V_r^H`` (``r x M``), which is all the real-time path
  needs besides ``B`` and avoids dividing by tiny singular values.

Steering vectors are *internal*: divided by ``sqrt(power_scale)``, the largest
power MRT can put on a sample of the LER (1 for the paper's phase model,
whose columns have unit norm; the W/m^2 of the most exposed sample with
spherical propagation), so every solver sees the same scale whatever the
units. Powers reported to users are internal powers times ``power_scale``.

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

import hashlib
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import InitVar, dataclass, field
from functools import cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import blas
from threadpoolctl import ThreadpoolController

from nearfield.band import BandBound
from nearfield.parallel import default_threads, executor
from nearfield.points import FloatArray, as_points, frozen, is_planar, row_norms_squared
from nearfield.radio import Radio
from nearfield.steering import distances_wl

SIGMA_REL_THRESHOLD = 1e-10
"""Default truncation: keep ``sigma_j > 1e-10 sigma_1`` (the paper's sigma_th)."""

BASIS_ALGORITHM_VERSION = 1
"""Bumped when a change of the maths makes stored bases stale; part of the fingerprint."""

DEFAULT_MEMORY_LIMIT_BYTES = 1 << 30
"""Largest steering matrix (complex128 bytes) a build holds whole; larger ones are streamed."""

BuildMethod = Literal["randomized", "svd"]
ProgressCallback = Callable[[str], None]

_RANDOMIZED_START = 192
_SEARCH_BLOCK = 512
#: Columns per fine block of the compiled search and certificate (nearfield.solvers.kernels).
FINE_BLOCK = 128
_OVERSAMPLING = 24
_RESIDUAL_CHUNK = 2048
#: Columns of A computed at once by the streamed builder (N x 4096 complex128: 64 MB for N = 1000).
_STREAM_BLOCK = 4096
#: Bases with at most this many columns keep the ``(r, M)`` S they were built with.
_KEEP_S_COLUMNS = 1 << 16
#: Random vectors added to the carrier's basis to sketch what a band adds to it.
_BAND_SKETCH = 32


def _as_radio(radio: Radio | ArrayLike) -> Radio:
    """Return ``radio``, or the paper's model of the element positions it is."""
    return radio if isinstance(radio, Radio) else Radio(np.asarray(radio, dtype=np.float64))


def basis_fingerprint(
    radio: Radio | ArrayLike,
    points_wl: ArrayLike,
    sigma_rel_threshold: float = SIGMA_REL_THRESHOLD,
) -> str:
    """Return a hex SHA-256 of everything a basis is built from.

    Two configurations with the same element positions, sample points (both
    in wavelengths, bit for bit), radio model (pattern, propagation, band) and
    truncation have the same fingerprint, so a stored basis can be reused;
    anything else changes it. The threshold ``t`` of an LER is not part of it:
    the basis does not depend on ``t``. Geometry entirely in the plane ``z = 0``
    with the paper's model hashes its ``(x, y)`` exactly as before 3-D existed,
    so stored 2-D bases stay current.
    """
    radio = _as_radio(radio)
    points = as_points(points_wl, "points")
    digest = hashlib.sha256()
    digest.update(
        f"ler-basis/v{BASIS_ALGORITHM_VERSION}/sigma_rel={sigma_rel_threshold!r}/".encode()
    )
    digest.update(radio.fingerprint_token().encode())
    planar = is_planar(radio.elements_wl, points)
    for name, arr in (("elements", radio.elements_wl), ("points", points)):
        contiguous = np.ascontiguousarray(arr[:, :2] if planar else arr, dtype="<f8")
        digest.update(f"{name}{contiguous.shape}".encode())
        digest.update(contiguous.tobytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class SampleStatistics:
    """What the band bound and the reference power need to know of an LER's samples.

    Attributes
    ----------
    spread_wl : float
        ``max_q (max_n d_n(r_q) - min_n d_n(r_q))``: the largest spread of
        element distances over the samples, in wavelengths.
    max_column_power : float
        ``max_q ||a(r_q)||^2`` in the radio's own units (1 for the paper's model).
    """

    spread_wl: float
    max_column_power: float


def sample_statistics(
    radio: Radio, points_wl: FloatArray, *, need_spread: bool = True
) -> SampleStatistics:
    """Return the spread of element distances and the largest column power over the samples.

    Computed in chunks of samples (O(N Q), on all cores); the column power is
    1 without computing for the paper's model, the spread 0 unless asked.
    """
    gain = radio.gain()
    if gain is None and not need_spread:
        return SampleStatistics(0.0, 1.0)

    def chunk(start: int) -> tuple[float, float]:
        pts = points_wl[start : start + _RESIDUAL_CHUNK]
        d = distances_wl(radio.elements_wl, pts)
        spread = float(np.max(d.max(axis=0) - d.min(axis=0))) if need_spread and d.size else 0.0
        if gain is None:
            return spread, 1.0
        amp = gain(radio.elements_wl, pts, d, False)
        return spread, float(np.max(np.sum(amp * amp, axis=0))) if amp.size else 0.0

    starts = range(0, points_wl.shape[0], _RESIDUAL_CHUNK)
    workers = max(min(default_threads(), len(starts)), 1)
    parts = list(executor(workers).map(chunk, starts)) if workers > 1 else list(map(chunk, starts))
    if not parts:
        return SampleStatistics(0.0, 0.0)
    return SampleStatistics(max(p[0] for p in parts), max(p[1] for p in parts))


@dataclass(frozen=True, eq=False)
class LerBasis:
    """Dominant subspace of one LER, everything the solvers need.

    Attributes
    ----------
    radio : Radio
        The access point's model: element positions (N, 3), pattern,
        propagation, band.
    points_wl : ndarray, shape (Q, 3)
        LER sample points, in wavelengths.
    B : ndarray, shape (N, r), complex128
        Orthonormal dominant left singular vectors, by decreasing singular value.
    S : ndarray, shape (r, M), complex128
        ``B^H A``: row ``j`` is ``sigma_j v_j^H`` (M = F Q columns with a band).
        Held as ``S_blocks`` (see below); the ``(r, M)`` array is made on first
        use and kept (the real-time path never asks for it).
    singular_values : ndarray, shape (m,), float64
        Every singular value the builder computed (``m >= r``), decreasing.
    sigma_rel_threshold : float
        Truncation used: ``sigma_j > sigma_rel_threshold * sigma_1`` kept.
    residual : float
        ``max_m ||a_m - B S[:, m]||`` over the columns: how far the discarded
        tail can move any amplitude ``w^H a_m`` for ``||w|| <= 1``. Used by the
        certificate.
    fingerprint : str
        :func:`basis_fingerprint` of the inputs.
    method : str
        Builder that produced it (``"svd"`` or ``"randomized"``).
    power_scale : float
        Internal powers times this are the radio's powers (1: relative to MRT;
        W/m^2 with spherical propagation).
    spread_wl : float
        :attr:`SampleStatistics.spread_wl` (used with a band; 0 otherwise).
    S_blocks : ndarray, shape (G, r, 512), complex128
        ``S`` cut into blocks of 512 columns, each contiguous (the last one
        zero-padded): DoSP's search and the certificate evaluate ``x^H S`` one
        block at a time, and a contiguous block is 5-25x faster to multiply
        than the same columns strided in ``S``.
    block_row_max : ndarray, shape (r, G)
        ``max_{m in g} |S[j, m]|``: the per-block bound of the batched search
        and certificate.
    fine_row_max : ndarray, shape (r, G P)
        The same maximum over each fine block of ``ceil(512 / P)`` columns (``P =
        ceil(512 / FINE_BLOCK)`` per block; fine block ``b`` is part ``b % P`` of
        block ``b // P``): the bound of the one-user search and certificate
        (:mod:`nearfield.solvers.kernels`), tighter, so less of ``S`` is read.
    """

    radio: Radio
    points_wl: NDArray[np.float64]
    B: NDArray[np.complex128]
    S: InitVar[NDArray[np.complex128]]
    singular_values: NDArray[np.float64]
    sigma_rel_threshold: float
    residual: float
    fingerprint: str
    method: str
    power_scale: float = 1.0
    spread_wl: float = 0.0
    S_blocks: NDArray[np.complex128] = field(init=False, repr=False)
    block_row_max: NDArray[np.float64] = field(init=False, repr=False)
    fine_row_max: NDArray[np.float64] = field(init=False, repr=False)
    B_conj: NDArray[np.complex128] = field(init=False, repr=False)
    band_bound: BandBound | None = field(init=False, repr=False)
    _derived: dict[str, NDArray[np.complex128]] = field(init=False, repr=False)

    def __post_init__(self, S: NDArray[np.complex128]) -> None:
        if not isinstance(self.radio, Radio):
            raise TypeError(f"radio must be a nearfield.radio.Radio, got {type(self.radio)}")
        n, r = self.B.shape
        if self.radio.n_elements != n:
            raise ValueError(f"the radio has {self.radio.n_elements} elements, B has {n} rows")
        points = frozen(as_points(self.points_wl, "points_wl"))
        band = self.radio.band
        columns = points.shape[0] * (1 if band is None else int(band.nodes))
        if np.shape(S) != (r, columns):
            raise ValueError(
                f"S has shape {np.shape(S)}, expected ({r}, {columns}) (Q={points.shape[0]} "
                f"samples x {columns // max(points.shape[0], 1)} frequencies)"
            )
        if self.singular_values.shape[0] < r:
            raise ValueError("singular_values must hold at least the r kept values")
        if not (math.isfinite(self.power_scale) and self.power_scale > 0):
            raise ValueError(f"power_scale must be finite and > 0, got {self.power_scale!r}")
        # Copies, never views of a record's bytes: the record can then be freed.
        B = np.array(self.B, dtype=np.complex128, order="F")
        singular_values = np.array(self.singular_values, dtype=np.float64)
        # DoSP's search works on blocks of columns: S_blocks[g] holds the columns of
        # block g (zero-padded, contiguous) and block_row_max[j, g] = max_{m in g}
        # |S[j, m]| is the per-block bound it skips steps with.
        width = min(columns, _SEARCH_BLOCK) or 1
        n_blocks = -(-columns // width)
        S_blocks = np.zeros((n_blocks, r, width), dtype=np.complex128)
        per = -(-width // FINE_BLOCK)
        fine = -(-width // per)
        fine_row_max = np.empty((r, n_blocks * per))
        for g in range(n_blocks):
            part = np.asarray(S[:, g * width : (g + 1) * width], dtype=np.complex128)
            S_blocks[g, :, : part.shape[1]] = part
            block = S_blocks[g]
            magnitude = np.sqrt(block.real**2 + block.imag**2)
            for p in range(per):
                part_max = np.max(magnitude[:, p * fine : (p + 1) * fine], axis=1)
                fine_row_max[:, g * per + p] = part_max
        block_row_max = np.ascontiguousarray(fine_row_max.reshape(r, n_blocks, per).max(axis=2))
        derived: dict[str, NDArray[np.complex128]] = {}
        small = columns <= _KEEP_S_COLUMNS
        if small and isinstance(S, np.ndarray) and S.dtype == np.complex128 and S.flags.owndata:
            derived["S"] = frozen(np.ascontiguousarray(S))  # small and ours: kept as it is
        # conj(B), for the batched products ``rows @ conj(B)`` (= (B^H a_u)^T for the
        # users' rows a_u): conjugating the small basis once spares conjugating every
        # batch of steering vectors or weights (a U x N copy).
        B_conj = np.conj(B)
        for arr in (B, singular_values, S_blocks, block_row_max, fine_row_max, B_conj):
            arr.setflags(write=False)
        bound = None if band is None else BandBound.of(band, self.spread_wl, 1.0)
        for name, value in (
            ("points_wl", points),
            ("B", B),
            ("singular_values", singular_values),
            ("S_blocks", S_blocks),
            ("block_row_max", block_row_max),
            ("fine_row_max", fine_row_max),
            ("B_conj", B_conj),
            ("band_bound", bound),
            ("_derived", derived),
        ):
            object.__setattr__(self, name, value)

    def _rows(self) -> NDArray[np.complex128]:
        """Return ``S`` as one C-ordered ``(r, M)`` array (made from the blocks, then kept)."""
        cached = self._derived.get("S")
        if cached is None:
            g, r, width = self.S_blocks.shape
            full = np.empty((r, g * width), dtype=np.complex128)
            for index in range(g):
                full[:, index * width : (index + 1) * width] = self.S_blocks[index]
            cached = frozen(np.ascontiguousarray(full[:, : self.n_columns]))
            self._derived["S"] = cached
        return cached

    @property
    def elements_wl(self) -> NDArray[np.float64]:
        """Antenna positions, in wavelengths, shape (N, 3)."""
        return self.radio.elements_wl

    @property
    def n_elements(self) -> int:
        """Number of antennas N."""
        return int(self.B.shape[0])

    @property
    def n_samples(self) -> int:
        """Number of LER sample points Q."""
        return int(self.points_wl.shape[0])

    @property
    def n_frequencies(self) -> int:
        """Number F of frequencies the columns of S are at (1 without a band)."""
        return 1 if self.radio.band is None else int(self.radio.band.nodes)

    @property
    def n_columns(self) -> int:
        """Number M = F Q of constraint columns (of S)."""
        return self.n_samples * self.n_frequencies

    @property
    def rank(self) -> int:
        """Number r of basis vectors kept."""
        return int(self.B.shape[1])

    def frequency_ratios(self) -> FloatArray:
        """Return ``f / fc`` of the column groups of S (``[1.0]`` without a band)."""
        band = self.radio.band
        return np.ones(1) if band is None else band.node_ratios()

    def steering_vector(
        self, point_wl: ArrayLike, frequency_ratio: float = 1.0
    ) -> NDArray[np.complex128]:
        """Return the internal steering vector of one position (the radio's, scaled), ``(N,)``."""
        vector = self.radio.steering_vector(point_wl, frequency_ratio)
        if self.power_scale != 1.0:
            vector *= 1.0 / math.sqrt(self.power_scale)
        return vector

    def steering_matrix(
        self,
        points_wl: ArrayLike,
        *,
        frequency_ratio: float = 1.0,
        dtype: type[np.complexfloating] = np.complex128,
        threads: int | None = None,
        order: Literal["C", "F"] = "C",
    ) -> NDArray[np.complexfloating]:
        """Return the internal steering vectors of ``points_wl`` as columns, ``(N, P)``."""
        A = self.radio.steering_matrix(
            points_wl, frequency_ratio=frequency_ratio, dtype=dtype, threads=threads, order=order
        )
        if self.power_scale != 1.0:
            A *= dtype(1.0 / math.sqrt(self.power_scale))
        return A

    def node_threshold(self, t_linear: float) -> float:
        """Return the threshold the band's nodes must meet for ``t_linear`` to hold on the band.

        ``t_linear`` itself without a band; with one, the square of
        :meth:`BandBound.node_limit` of ``sqrt(t)`` (1e-300 if the band cannot be
        certified at all: no power anywhere).
        """
        if self.band_bound is None:
            return t_linear
        return max(self.band_bound.node_limit(math.sqrt(t_linear)) ** 2, 1e-300)

    def band_amplitude(self, node_amplitude: float, w_norm: float) -> float:
        """Return a bound of an amplitude over the whole band from its maximum over the nodes."""
        if self.band_bound is None:
            return node_amplitude
        return self.band_bound.amplitude(node_amplitude, w_norm)


LerBasis.S = property(  # type: ignore[attr-defined]
    LerBasis._rows, doc="``S = B^H A``, ``(r, M)`` complex128 (made from the blocks on first use)."
)


def truncation_rank(singular_values: NDArray[np.float64], sigma_rel_threshold: float) -> int:
    """Return how many singular values exceed ``sigma_rel_threshold * sigma_1``."""
    if singular_values.size == 0 or singular_values[0] <= 0:
        return 0
    return int(np.count_nonzero(singular_values > sigma_rel_threshold * singular_values[0]))


def _column_norms(block: NDArray[np.complex128]) -> FloatArray:
    return np.sqrt(np.sum(block.real**2 + block.imag**2, axis=0))


def _residual(
    A: NDArray[np.complex128], B: NDArray[np.complex128], S: NDArray[np.complex128]
) -> float:
    """Return ``max_m ||A[:, m] - B S[:, m]||``, computed in chunks of columns."""
    worst = 0.0
    for start, stop in _chunks(A.shape[1], _RESIDUAL_CHUNK):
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
            np.cos(phase, out=turn.real)
            np.sin(phase, out=turn.imag)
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
            np.cos(phase, out=out[rows].real)
            np.sin(phase, out=out[rows].imag)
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
    radio = _as_radio(radio)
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
