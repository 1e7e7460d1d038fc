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

The builders are :mod:`nearfield.decompose`'s.
"""

from __future__ import annotations

import copy
import hashlib
import math
from dataclasses import InitVar, dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nearfield.band import BandBound
from nearfield.hardware import Hardware
from nearfield.parallel import default_threads, executor
from nearfield.points import FloatArray, as_points, frozen, is_planar
from nearfield.radio import Radio
from nearfield.steering import distances_wl

SIGMA_REL_THRESHOLD = 1e-10
"""Default truncation: keep ``sigma_j > 1e-10 sigma_1`` (the paper's sigma_th)."""

BASIS_ALGORITHM_VERSION = 1
"""Bumped when a change of the maths makes stored bases stale; part of the fingerprint."""

_SEARCH_BLOCK = 512
#: Columns per fine block of the compiled search and certificate (nearfield.solvers.kernels).
FINE_BLOCK = 128
#: Columns per chunk of the per-sample statistics and residuals (N x 2048 complex128).
RESIDUAL_CHUNK = 2048
#: Bases with at most this many columns keep the ``(r, M)`` S they were built with.
_KEEP_S_COLUMNS = 1 << 16


def as_radio(radio: Radio | ArrayLike) -> Radio:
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
    radio = as_radio(radio)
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
        pts = points_wl[start : start + RESIDUAL_CHUNK]
        d = distances_wl(radio.elements_wl, pts)
        spread = float(np.max(d.max(axis=0) - d.min(axis=0))) if need_spread and d.size else 0.0
        if gain is None:
            return spread, 1.0
        amp = gain(radio.elements_wl, pts, d, False)
        return spread, float(np.max(np.sum(amp * amp, axis=0))) if amp.size else 0.0

    starts = range(0, points_wl.shape[0], RESIDUAL_CHUNK)
    workers = max(min(default_threads(), len(starts)), 1)
    parts = list(executor(workers).map(chunk, starts)) if workers > 1 else list(map(chunk, starts))
    if not parts:
        return SampleStatistics(0.0, 0.0)
    return SampleStatistics(max(p[0] for p in parts), max(p[1] for p in parts))


#: The basis' arrays, read-only (numba's kernels are compiled for read-only arrays).
_READ_ONLY_FIELDS = ("B", "singular_values", "S_blocks", "block_row_max", "fine_row_max", "B_conj")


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
        ``max_{m in g} |S[j, m]|``: the per-block bound of the multi-user
        solvers.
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
    _derived: dict[str, Any] = field(init=False, repr=False)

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
        derived: dict[str, Any] = {}
        small = columns <= _KEEP_S_COLUMNS
        if small and isinstance(S, np.ndarray) and S.dtype == np.complex128 and S.flags.owndata:
            derived["S"] = frozen(np.ascontiguousarray(S))  # small and ours: kept as it is
        # conj(B), for the batched products ``rows @ conj(B)`` (= (B^H a_u)^T for the
        # users' rows a_u): conjugating the small basis once spares conjugating every
        # batch of steering vectors or weights (a U x N copy).
        B_conj = np.conj(B)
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
        for name in _READ_ONLY_FIELDS:
            getattr(self, name).setflags(write=False)

    def __getstate__(self) -> dict[str, Any]:
        """Return the pickled state: the fields, not the derived copies (made again on use)."""
        state = dict(self.__dict__)
        state["_derived"] = {}
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore a pickled basis, its arrays read-only again.

        Unpickled arrays come back writable: a new type to numba, whose kernels would
        compile again in the process that received the basis (a heavy-solver process,
        within a request's deadline).
        """
        self.__dict__.update(state)
        for name in _READ_ONLY_FIELDS:
            value = state.get(name)
            if isinstance(value, np.ndarray):
                value.setflags(write=False)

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

    def float32_rows(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Return ``B`` rounded to float32: its real and imaginary parts, ``(N, r)`` C-ordered.

        One element's row is contiguous: what a compiled pass element by element
        reads (a radio with hardware: the certificate of its codes' ``B^H q``). Made
        on first use and kept (``8 N r`` bytes, 1.2 MB on the paper's basis), shared
        by every copy of the basis.
        """
        cached = self._derived.get("float32_rows")
        if cached is None:
            cached = (
                frozen(np.ascontiguousarray(self.B.real, dtype=np.float32)),
                frozen(np.ascontiguousarray(self.B.imag, dtype=np.float32)),
            )
            self._derived["float32_rows"] = cached
        return cached

    def complex64_columns(self) -> NDArray[np.complex64]:
        """Return ``B`` rounded to complex64, ``(N, r)`` Fortran-ordered (each column contiguous).

        What BLAS' single-precision products read fastest, both ``B^H a`` and
        ``B[:, :k] c``: a radio with hardware designs its quantiser's target with
        them (:func:`nearfield.solvers.dosp.design`). Made on first use and kept
        (``8 N r`` bytes, 1.2 MB on the paper's basis), shared by every copy of the basis.
        """
        cached = self._derived.get("complex64_columns")
        if cached is None:
            cached = frozen(np.asfortranarray(self.B, dtype=np.complex64))
            self._derived["complex64_columns"] = cached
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


def with_hardware(basis: LerBasis, hardware: Hardware | None) -> LerBasis:
    """Return ``basis`` whose radio has ``hardware`` (the same arrays, shared, not copied).

    A stored basis records no hardware (it does not depend on it): the service
    attaches its access point's from the configuration when it serves it.
    """
    if basis.radio.hardware == hardware:
        return basis
    twin = copy.copy(basis)  # shallow: the arrays and the derived cache are shared
    object.__setattr__(twin, "radio", basis.radio.with_hardware(hardware))
    return twin


LerBasis.S = property(  # type: ignore[attr-defined]
    LerBasis._rows, doc="``S = B^H A``, ``(r, M)`` complex128 (made from the blocks on first use)."
)


def truncation_rank(singular_values: NDArray[np.float64], sigma_rel_threshold: float) -> int:
    """Return how many singular values exceed ``sigma_rel_threshold * sigma_1``."""
    if singular_values.size == 0 or singular_values[0] <= 0:
        return 0
    return int(np.count_nonzero(singular_values > sigma_rel_threshold * singular_values[0]))
