"""The domain layer: space (3-D points), frequencies (the band), the radio model, results.

Every capability that changes what a steering vector is or where it is
evaluated changes this module rather than the dozen that use it:

- **Space.** Positions are 3-D, in centre wavelengths, as ``(P, 3)`` float64
  arrays (:data:`DIM`); :func:`as_points` accepts ``[x, y]`` rows too and
  reads them as ``[x, y, 0]``, so every 2-D input keeps its old meaning.
- **Frequencies.** A :class:`Band` is ``fc (1 +- beta)``; the basis of a banded
  LER spans its samples' steering vectors at the band's nodes, and
  :class:`BandBound` turns the maximum over those nodes into a bound over the
  whole interval (docs/wideband.md).
- **The radio model.** :class:`Radio` is an access point as the maths sees it:
  element positions, the element pattern (:class:`ElementPattern`), the
  propagation model (:class:`Propagation`: the paper's unit-amplitude phase
  model, or spherical spreading in W/m^2) and the band. It computes steering
  vectors (through :mod:`nearfield.steering`) and names itself in the basis
  fingerprint.
- **Results.** :class:`Solution` (a solver's raw answer), :class:`BatchSolution`
  and :class:`Precoder` (a certified answer), shared by every solver.

Units. Lengths are in centre wavelengths ``lc = c / fc`` (suffix ``_wl``),
frequencies as ratios ``f / fc``; metres enter through
:attr:`Propagation.metres_per_wavelength` (spherical spreading needs them) and
:class:`nearfield.units.Units` at the edge. Powers inside :mod:`nearfield` are
*internal*: relative to a per-basis reference power (1 for the phase model, so
relative to MRT as in the paper; see :attr:`nearfield.basis.LerBasis.power_scale`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nearfield.units import linear_to_db

FloatArray = NDArray[np.float64]

DIM = 3
"""Coordinates of a position: x, y, z. A 2-D ``[x, y]`` means ``[x, y, 0]``."""


# --- space -------------------------------------------------------------------------------


def as_points(values: ArrayLike, name: str = "points") -> FloatArray:
    """Return ``values`` as a new ``(P, 3)`` float64 array; ``[x, y]`` rows get ``z = 0``.

    Parameters
    ----------
    values : array_like, shape (P, 2) or (P, 3)
        Positions, in wavelengths.
    name : str
        What they are, for the error message.

    Raises
    ------
    ValueError
        If the shape is not ``(P, 2)`` or ``(P, 3)`` or a value is not finite.
    """
    arr = np.array(values, dtype=np.float64)
    if arr.ndim == 2 and arr.shape[0] == 0 and arr.shape[1] in (0, 2, 3):
        return np.zeros((0, DIM))
    if arr.ndim != 2 or arr.shape[1] not in (2, DIM):
        raise ValueError(f"{name} must have shape (P, 2) or (P, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got non-finite values")
    if arr.shape[1] == 2:
        arr = np.column_stack([arr, np.zeros(arr.shape[0])])
    return np.ascontiguousarray(arr)


def as_point(value: ArrayLike, name: str = "position") -> FloatArray:
    """Return one position ``[x, y]`` or ``[x, y, z]`` as a ``(3,)`` float64 array."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape not in ((2,), (DIM,)):
        raise ValueError(f"{name} must be [x, y] or [x, y, z], got shape {arr.shape}")
    return as_points(arr.reshape(1, -1), name)[0]


def row_norms_squared(rows: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Return ``||row||^2`` of every row of a complex ``(U, N)`` array (one pass, no temporary)."""
    flat = np.ascontiguousarray(rows).view(np.float64)
    return np.einsum("ij,ij->i", flat, flat)


def vector_norm(vector: NDArray[np.complex128]) -> float:
    """Return ``||vector||`` of a 1-D array, from one BLAS dot.

    ``numpy.linalg.norm`` of a complex vector costs 5-10 us more (copies of its
    real and imaginary parts), which the real-time path pays several times.
    """
    return math.sqrt(np.vdot(vector, vector).real)


def frozen(arr: NDArray[Any]) -> NDArray[Any]:
    """Return ``arr`` marked read-only (values that travel must not change under a reader)."""
    arr.setflags(write=False)
    return arr


def is_planar(*point_sets: FloatArray) -> bool:
    """Return whether every point of the ``(P, 3)`` sets lies in the plane ``z = 0``."""
    return all(not np.any(points[:, 2]) for points in point_sets)


# --- frequencies -------------------------------------------------------------------------

#: Band nodes accepted (a count below 2 has no interval; above this the stored S is absurd).
MAX_BAND_NODES = 257


@dataclass(frozen=True)
class Band:
    """The frequency band ``[fc (1 - beta), fc (1 + beta)]``, ``beta = B / (2 fc)``.

    Attributes
    ----------
    relative_bandwidth : float
        ``B / fc``, in (0, 1).
    nodes : int
        ``F``: the frequencies a banded basis is built from and certified at
        (Chebyshev-Lobatto points of the band, both edges included; the carrier
        too when ``F`` is odd).
    """

    relative_bandwidth: float
    nodes: int

    def __post_init__(self) -> None:
        rel = float(self.relative_bandwidth)
        if not (math.isfinite(rel) and 0.0 < rel < 1.0):
            raise ValueError(f"relative bandwidth B/fc must be in (0, 1), got {rel!r}")
        if int(self.nodes) != self.nodes or not 2 <= self.nodes <= MAX_BAND_NODES:
            raise ValueError(
                f"a band needs 2 to {MAX_BAND_NODES} frequency nodes, got {self.nodes!r}"
            )

    @property
    def half_width(self) -> float:
        """``beta = B / (2 fc)``."""
        return 0.5 * float(self.relative_bandwidth)

    def node_ratios(self) -> FloatArray:
        """Return ``f / fc`` at the nodes, increasing: ``1 + beta x_i``, ``x_i = -cos(pi i/(F-1))``.

        The points are made exactly symmetric and the middle one (odd ``F``)
        exactly the carrier, 1.0, so the carrier's columns are the narrowband ones.
        """
        return 1.0 + self.half_width * lobatto_points(int(self.nodes))

    def dense_ratios(self, count: int) -> FloatArray:
        """Return ``count`` evenly spaced ``f / fc`` over the band, edges included."""
        return np.linspace(1.0 - self.half_width, 1.0 + self.half_width, int(count))

    def as_dict(self) -> dict[str, float | int]:
        """Return the band as JSON-friendly values (store header, API)."""
        return {"relative_bandwidth": float(self.relative_bandwidth), "nodes": int(self.nodes)}


def lobatto_points(count: int) -> FloatArray:
    """Return the Chebyshev-Lobatto points ``-cos(pi i / (count - 1))`` of [-1, 1], symmetric."""
    if count < 2:
        raise ValueError(f"need at least 2 Chebyshev-Lobatto points, got {count}")
    x = -np.cos(np.pi * np.arange(count) / (count - 1))
    half = count // 2
    x[count - half :] = -x[:half][::-1]
    if count % 2:
        x[half] = 0.0
    return x


def chebyshev_tail(c: float, degree: int) -> float:
    """Return a bound of ``max_{|x|<=1} |e^{-i a x} - p_m(x)|`` over ``|a| <= c``, degree ``m``.

    ``p_m`` is the degree-``m`` truncation of the Chebyshev series
    ``e^{-i a x} = sum_k eps_k (-i)^k J_k(a) T_k(x)``; with ``|T_k| <= 1`` and
    ``|J_k(a)| <= (|a|/2)^k / k!`` the tail is at most
    ``2 (c/2)^(m+1) / (m+1)! / (1 - (c/2)/(m+2))`` (infinite when ``c/2 >= m+2``).
    """
    half = 0.5 * float(c)
    if half >= degree + 2:
        return math.inf
    log_term = (degree + 1) * math.log(half) - math.lgamma(degree + 2) if half > 0 else -math.inf
    return 2.0 * math.exp(log_term) / (1.0 - half / (degree + 2))


@dataclass(frozen=True)
class BandBound:
    """How a maximum over the band's nodes bounds the maximum over the whole band.

    For one sample ``r``, ``g(f) = w^H a(r, f)``. Removing a reference phase,
    ``g`` is ``sum_n conj(w_n) alpha_n e^{-i a_n x}`` with ``x`` the position in
    the band (``f = fc (1 + beta x)``) and ``|a_n| <= c = pi beta D`` where ``D``
    is the largest spread ``max_n d_n - min_n d_n`` of element distances over
    the LER's samples (``spread_wl``). Truncating each exponential's Chebyshev
    series at degree ``m`` moves ``g`` by at most ``||w|| E_m`` with
    ``E_m = chebyshev_tail(c, m) max_q ||a(r_q)||``, leaving a polynomial of
    degree ``m``, whose maximum over [-1, 1] is at most ``kappa_m = 1 /
    cos(m pi / (2 (F - 1)))`` times its maximum over the ``F`` Chebyshev-Lobatto
    nodes (Ehlich and Zeller 1964; a complex polynomial through the real parts
    of its rotations). Hence, for every ``m < F - 1``,

    ``max_band |g| <= kappa_m (max_nodes |g| + ||w|| E_m) + ||w|| E_m``,

    and :meth:`amplitude` takes the best ``m``. Rigorous, and exact at the nodes.

    Attributes
    ----------
    kappa : ndarray, shape (F - 1,)
        ``kappa_m`` for ``m = 0 .. F - 2``.
    tail : ndarray, shape (F - 1,)
        ``E_m`` for the same ``m`` (absolute, in internal amplitude units).
    """

    kappa: FloatArray
    tail: FloatArray

    @classmethod
    def of(cls, band: Band, spread_wl: float, max_column_norm: float) -> BandBound:
        """Return the bound of ``band`` for an LER whose distance spread is ``spread_wl``."""
        n = int(band.nodes) - 1
        degrees = np.arange(n)
        kappa = 1.0 / np.cos(degrees * np.pi / (2.0 * n))
        c = math.pi * band.half_width * max(float(spread_wl), 0.0)
        tail = np.array([chebyshev_tail(c, int(m)) for m in degrees]) * float(max_column_norm)
        return cls(frozen(kappa), frozen(tail))

    def amplitude(self, node_amplitude: float, w_norm: float) -> float:
        """Return a bound of the band's max amplitude from the nodes' max ``node_amplitude``."""
        return float(self.amplitudes(np.array([node_amplitude]), np.array([w_norm]))[0])

    def amplitudes(self, node_amplitude: FloatArray, w_norm: FloatArray) -> FloatArray:
        """Return :meth:`amplitude` of many weight vectors at once, elementwise."""
        tail = np.asarray(w_norm, dtype=np.float64)[:, None] * self.tail[None, :]
        bounds = self.kappa[None, :] * (np.asarray(node_amplitude)[:, None] + tail) + tail
        return bounds.min(axis=1)

    def node_limit(self, amplitude_limit: float) -> float:
        """Return the largest node amplitude whose band bound stays within ``amplitude_limit``.

        Assumes ``||w|| <= 1``; 0 when no degree leaves room (the band cannot be certified).
        """
        limits = (amplitude_limit - self.tail) / self.kappa - self.tail
        return max(float(np.max(limits)), 0.0)

    def loss_db(self, amplitude_limit: float) -> float:
        """Return how much lower (dB) the node limit is than ``amplitude_limit`` (inf if nil)."""
        node = self.node_limit(amplitude_limit)
        return math.inf if node <= 0 else 20.0 * math.log10(amplitude_limit / node)


#: Largest Chebyshev tail the band's nodes are chosen for (internal amplitude: columns have
#: norm <= 1): 1e-7, 1 % of the amplitude of a -100 dB limit.
BAND_TAIL_TOLERANCE = 1e-7
#: Largest factor ``kappa`` the nodes are chosen for: 1.25, the nodes held 1.94 dB below the limit.
BAND_KAPPA_TARGET = 1.25


def choose_band_nodes(relative_bandwidth: float, spread_wl: float) -> int:
    """Return the fewest (odd) band nodes whose certificate is tight enough, from the geometry.

    The degree ``m`` is the smallest whose Chebyshev tail is below
    :data:`BAND_TAIL_TOLERANCE` for ``c = pi beta D`` (:class:`BandBound`); the
    nodes are then the fewest odd ``F`` with ``kappa_m <= BAND_KAPPA_TARGET``,
    ``F - 1 >= m pi / (2 arccos(1 / 1.25))``: about ``2.4 m``. The rule does not
    depend on the threshold, so neither does the basis. At most :data:`MAX_BAND_NODES`.
    """
    c = math.pi * 0.5 * float(relative_bandwidth) * max(float(spread_wl), 0.0)
    degree = 0
    while chebyshev_tail(c, degree) > BAND_TAIL_TOLERANCE:
        degree += 1
    intervals = math.ceil(degree * math.pi / (2.0 * math.acos(1.0 / BAND_KAPPA_TARGET)) - 1e-9)
    intervals = max(intervals + intervals % 2, 2, degree + 1 + (degree + 1) % 2)
    return min(intervals + 1, MAX_BAND_NODES)


# --- the radio model ---------------------------------------------------------------------

PatternKind = Literal["isotropic", "cosine"]
PropagationKind = Literal["phase", "spherical"]


@dataclass(frozen=True)
class ElementPattern:
    """The field pattern ``g_n(r)`` of every element (amplitude, not power).

    ``isotropic``: 1. ``cosine``: ``max(0, cos theta_n)^exponent``, ``theta_n``
    the angle between ``normal`` and ``r - x_n``: zero behind the array.
    """

    kind: PatternKind = "isotropic"
    exponent: float = 1.0
    normal: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in ("isotropic", "cosine"):
            raise ValueError(f"element pattern must be 'isotropic' or 'cosine', got {self.kind!r}")
        if not (math.isfinite(self.exponent) and self.exponent > 0):
            raise ValueError(f"pattern exponent must be finite and > 0, got {self.exponent!r}")
        normal = np.asarray(self.normal, dtype=np.float64)
        if normal.shape != (DIM,) or not np.all(np.isfinite(normal)):
            raise ValueError(f"pattern normal must be 3 finite numbers, got {self.normal!r}")
        length = float(np.linalg.norm(normal))
        if length == 0.0:
            raise ValueError("pattern normal must not be the zero vector")
        object.__setattr__(self, "normal", tuple(float(v) for v in normal / length))

    @property
    def isotropic(self) -> bool:
        """True for the isotropic pattern (g = 1 everywhere)."""
        return self.kind == "isotropic"

    def as_dict(self) -> dict[str, Any]:
        """Return the pattern as JSON-friendly values."""
        if self.isotropic:
            return {"pattern": "isotropic"}
        return {"pattern": "cosine", "exponent": self.exponent, "normal": list(self.normal)}


@dataclass(frozen=True)
class Propagation:
    """How amplitude falls with distance.

    ``phase`` (the paper's): every element reaches every point with amplitude
    ``1/sqrt(N)`` (times the pattern). ``spherical``: ``sqrt(tx_power_w) /
    (sqrt(4 pi) d_n)`` with ``d_n`` in metres (times the pattern), so that
    ``|w^H a(r)|^2`` is the power density at ``r`` in W/m^2 for ``||w|| <= 1``
    (Friis for one isotropic element).
    """

    kind: PropagationKind = "phase"
    tx_power_w: float | None = None
    metres_per_wavelength: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("phase", "spherical"):
            raise ValueError(f"propagation must be 'phase' or 'spherical', got {self.kind!r}")
        if self.kind == "spherical":
            for name in ("tx_power_w", "metres_per_wavelength"):
                value = getattr(self, name)
                if value is None or not (math.isfinite(value) and value > 0):
                    raise ValueError(f"spherical propagation needs a positive {name}, got {value}")

    @property
    def absolute(self) -> bool:
        """True when powers are absolute (W/m^2), False when relative to MRT."""
        return self.kind == "spherical"

    def as_dict(self) -> dict[str, Any]:
        """Return the model as JSON-friendly values."""
        if not self.absolute:
            return {"propagation": "phase"}
        return {
            "propagation": "spherical",
            "tx_power_w": self.tx_power_w,
            "metres_per_wavelength": self.metres_per_wavelength,
        }


#: ``gain(elements (N, 3), points (P, 3), distances, points_first) -> amplitudes``: the real
#: amplitude of every (element, point) pair, laid out as ``distances`` (``(N, P)``, or
#: ``(P, N)`` when ``points_first``).
GainFunction = Callable[[FloatArray, FloatArray, FloatArray, bool], FloatArray]


@dataclass(frozen=True, eq=False)
class Radio:
    """An access point as the maths sees it: elements, pattern, propagation and band.

    Attributes
    ----------
    elements_wl : ndarray, shape (N, 3)
        Element positions, in centre wavelengths, in steering-vector order.
    pattern : ElementPattern
        The elements' field pattern (isotropic by default).
    propagation : Propagation
        The paper's phase model by default.
    band : Band or None
        The frequency band; None for one frequency (the paper's).
    """

    elements_wl: FloatArray
    pattern: ElementPattern = field(default_factory=ElementPattern)
    propagation: Propagation = field(default_factory=Propagation)
    band: Band | None = None

    def __post_init__(self) -> None:
        elements = as_points(self.elements_wl, "array positions")
        if elements.shape[0] < 1:
            raise ValueError("an array needs at least one element")
        object.__setattr__(self, "elements_wl", frozen(elements))
        from nearfield.steering import element_columns

        object.__setattr__(self, "_columns", element_columns(self.elements_wl))
        object.__setattr__(self, "_gain", self._make_gain())
        box = frozen(np.stack([self.elements_wl.min(axis=0), self.elements_wl.max(axis=0)]))
        object.__setattr__(self, "_element_box", box)

    @property
    def element_box(self) -> FloatArray:
        """Return the elements' bounding box, ``[[x, y, z] min, [x, y, z] max]``, wavelengths.

        Computed once (the service checks every user against it: two reductions over
        the ``(N, 3)`` positions cost 50 us a request).
        """
        return self._element_box  # type: ignore[attr-defined, no-any-return]

    @property
    def n_elements(self) -> int:
        """Number of elements N."""
        return int(self.elements_wl.shape[0])

    @property
    def is_paper_model(self) -> bool:
        """True for the paper's model: unit-amplitude phases, isotropic, one frequency."""
        return self.pattern.isotropic and not self.propagation.absolute and self.band is None

    def gain(self) -> GainFunction | None:
        """Return the real amplitude of each (element, point) pair; None for ``1/sqrt(N)``.

        Made once per radio (the real-time path asks for it on every steering vector).
        """
        return self._gain  # type: ignore[attr-defined, no-any-return]

    def __getstate__(self) -> dict[str, Any]:
        """Return the pickled state: everything but the gain closure (made again on load)."""
        state = dict(self.__dict__)
        state.pop("_gain", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore a pickled radio and make its gain closure again."""
        self.__dict__.update(state)
        object.__setattr__(self, "_gain", self._make_gain())

    def _make_gain(self) -> GainFunction | None:
        if self.pattern.isotropic and not self.propagation.absolute:
            return None
        from nearfield.steering import one_point_gain

        pattern, propagation, n = self.pattern, self.propagation, self.n_elements
        own = (self.elements_wl, self._columns.stacked)  # type: ignore[attr-defined]
        own_offset = None if pattern.isotropic else pattern_offset(pattern, self.elements_wl)
        scale = 1.0 / math.sqrt(n)
        if propagation.absolute:
            assert propagation.tx_power_w is not None
            assert propagation.metres_per_wavelength is not None
            scale = math.sqrt(propagation.tx_power_w / (4.0 * math.pi))
            scale /= propagation.metres_per_wavelength
        # One position of this radio's own array (the real-time steering vector): one compiled
        # pass with the operations below, in their order (the same bits): 33 -> 25 us for a
        # spherical steering vector at N = 1000.
        # A pattern's power (exponent other than 1) stays numpy's, whose bits it must match.
        compiled = pattern.isotropic or pattern.exponent == 1.0
        offsets = np.zeros(0) if own_offset is None else own_offset

        def amplitude(
            elements: FloatArray, points: FloatArray, d_wl: FloatArray, points_first: bool
        ) -> FloatArray:
            if compiled and points.shape[0] == 1 and any(elements is e for e in own):
                along = 0.0 if own_offset is None else float(pattern_offset(pattern, points)[0])
                out = np.empty(d_wl.shape)
                one_point_gain(
                    d_wl.reshape(-1), offsets, along, scale, propagation.absolute,
                    out.reshape(-1),
                )  # fmt: skip
                return out
            if propagation.absolute:
                # A point on an element (d = 0) radiates nothing defined: 0 there. The
                # masked division only then (it is 3x the plain one: 6 us of a steering vector).
                if d_wl.size and d_wl.min() > 0:
                    out = scale / d_wl
                else:
                    out = np.divide(scale, d_wl, out=np.zeros_like(d_wl), where=d_wl > 0)
            else:
                out = np.full(d_wl.shape, scale)
            if not pattern.isotropic:
                # The elements' offsets along the normal, computed once for this radio's own
                # array (the same bits as computing them again).
                offset = own_offset if any(elements is e for e in own) else None
                out *= pattern_gain(pattern, elements, points, d_wl, points_first, offset)
            return out

        return amplitude

    def steering_matrix(
        self,
        points_wl: ArrayLike,
        *,
        frequency_ratio: float = 1.0,
        dtype: type[np.complexfloating] = np.complex128,
        threads: int | None = None,
        order: Literal["C", "F"] = "C",
    ) -> NDArray[np.complexfloating]:
        """Return the steering vectors of ``points_wl`` at ``f = frequency_ratio fc``, (N, P)."""
        from nearfield.steering import steering_matrix

        return steering_matrix(
            self.elements_wl,
            points_wl,
            dtype=dtype,
            threads=threads,
            order=order,
            frequency_ratio=frequency_ratio,
            gain=self.gain(),
        )

    def steering_vector(
        self, point_wl: ArrayLike, frequency_ratio: float = 1.0
    ) -> NDArray[np.complex128]:
        """Return the steering vector of one position, shape ``(N,)``."""
        from nearfield.steering import steering_vector

        return steering_vector(
            self._columns, point_wl, frequency_ratio=frequency_ratio, gain=self.gain()
        )

    def fingerprint_token(self) -> str:
        """Return what the basis fingerprint must add for this model ('' for the paper's)."""
        if self.is_paper_model:
            return ""
        parts = {**self.pattern.as_dict(), **self.propagation.as_dict()}
        if self.band is not None:
            parts["band"] = self.band.as_dict()
        return "/radio=" + repr(sorted(parts.items()))

    def as_dict(self) -> dict[str, Any]:
        """Return pattern, propagation and band as JSON-friendly values (no positions)."""
        return {
            "element": self.pattern.as_dict(),
            **self.propagation.as_dict(),
            "band": None if self.band is None else self.band.as_dict(),
        }

    @classmethod
    def from_dict(cls, elements_wl: ArrayLike, values: Mapping[str, Any]) -> Radio:
        """Return the radio of :meth:`as_dict`'s ``values`` with ``elements_wl``."""
        element = dict(values.get("element") or {"pattern": "isotropic"})
        pattern = ElementPattern(
            kind=element.get("pattern", "isotropic"),
            exponent=float(element.get("exponent", 1.0)),
            normal=tuple(element.get("normal", (1.0, 0.0, 0.0))),
        )
        propagation = Propagation(
            kind=values.get("propagation", "phase"),
            tx_power_w=values.get("tx_power_w"),
            metres_per_wavelength=values.get("metres_per_wavelength"),
        )
        band_values = values.get("band")
        band = None if band_values is None else Band(**band_values)
        return cls(elements_wl, pattern, propagation, band)


def pattern_offset(pattern: ElementPattern, positions_wl: FloatArray) -> FloatArray:
    """Return ``x . normal`` for each row of ``positions_wl`` (P, 3), in wavelengths.

    Summed axis by axis, not by matmul, whose kernel (and so its last bits) depends on
    the number of rows: one position's steering vector is then the steering matrix's
    column bit for bit.
    """
    nx, ny, nz = pattern.normal
    return positions_wl[:, 0] * nx + positions_wl[:, 1] * ny + positions_wl[:, 2] * nz


def pattern_gain(
    pattern: ElementPattern,
    elements_wl: FloatArray,
    points_wl: FloatArray,
    d_wl: FloatArray,
    points_first: bool = False,
    offset: FloatArray | None = None,
) -> FloatArray:
    """Return ``max(0, cos theta)^exponent`` per (element, point), laid out as ``d_wl``.

    ``d_wl`` holds the distances, ``(N, P)``, or ``(P, N)`` when ``points_first``;
    ``offset``, if given, is :func:`pattern_offset` of ``elements_wl``.
    """
    along = pattern_offset(pattern, points_wl)  # (P,)
    if offset is None:
        offset = pattern_offset(pattern, elements_wl)  # (N,)
    if points_first:
        projection = along[:, None] - offset[None, :]
    else:
        projection = along[None, :] - offset[:, None]
    if d_wl.size and d_wl.min() > 0:  # the same quotients as the masked division's, faster
        cosine = np.divide(projection, d_wl, out=projection)
    else:
        cosine = np.divide(projection, d_wl, out=np.zeros_like(projection), where=d_wl > 0)
    np.maximum(cosine, 0.0, out=cosine)
    if pattern.exponent != 1.0:
        np.power(cosine, pattern.exponent, out=cosine)
    return cosine


# --- results -----------------------------------------------------------------------------

Details = Mapping[str, Any]


@dataclass(frozen=True, eq=False)
class Solution:
    """A solver's raw answer, before the exposure certificate.

    Attributes
    ----------
    weights : ndarray, shape (N,), complex128
        The paper's ``w`` (not its conjugate).
    k : int or None
        DoSP's number of basis vectors kept; None for other methods.
    orthogonal_rows : int
        ``h`` such that ``w`` is orthogonal to ``B[:, :h]`` by construction
        (0 when nothing is known); only makes the certificate cheaper.
    details : mapping
        Solver-specific figures (iterations, mu, ...), JSON-friendly.
    warnings : tuple of str
        Solver-specific warnings.
    coefficients : ndarray, shape (r,), complex128, or None
        ``conj(B^H a_us)`` if the solver computed it: the weak-user bound of
        :func:`nearfield.solvers.base.finalize` reuses it (the certificate
        never does: it works from ``weights`` alone).
    """

    weights: NDArray[np.complex128]
    k: int | None = None
    orthogonal_rows: int = 0
    details: Details = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    coefficients: NDArray[np.complex128] | None = None


@dataclass(frozen=True, eq=False)
class BatchSolution:
    """A batch solver's raw answers for ``U`` users, one row per user.

    Attributes
    ----------
    weights : ndarray, shape (U, N), complex128
        Row ``u`` is user ``u``'s ``w``.
    k : ndarray of int, shape (U,), or None
        DoSP's basis vectors kept per user; None for other methods.
    orthogonal_rows : ndarray of int, shape (U,)
        ``h`` of each row (see :class:`Solution`).
    details : mapping
        Solver-specific figures, the same for every user.
    warnings : sequence of tuple of str, optional
        Each user's warnings (None: no warnings).
    """

    weights: NDArray[np.complex128]
    k: NDArray[np.intp] | None
    orthogonal_rows: NDArray[np.intp]
    details: Details = field(default_factory=dict)
    warnings: Sequence[tuple[str, ...]] | None = None

    def solutions(self) -> list[Solution]:
        """Return one :class:`Solution` per user (its weights a view of the row)."""
        n_users = self.weights.shape[0]
        notes = self.warnings if self.warnings is not None else [()] * n_users
        ks = [None] * n_users if self.k is None else self.k.tolist()
        rows = self.orthogonal_rows.tolist()
        return [
            Solution(weights=w, k=k, orthogonal_rows=h, details=self.details, warnings=n)
            for w, k, h, n in zip(self.weights, ks, rows, notes, strict=True)
        ]


@dataclass(frozen=True, eq=False)
class Precoder:
    """A certified precoder.

    Powers are internal (relative to the basis' reference power: MRT for the
    paper's model); :attr:`nearfield.basis.LerBasis.power_scale` converts them.

    Attributes
    ----------
    weights : ndarray, shape (N,), complex128
        The paper's ``w``, ``||w|| <= 1``.
    method : str
        Registry name of the solver.
    user_power : float
        ``|w^H a_us|^2`` at the carrier, internal, linear.
    max_ler_power : float
        Certified upper bound of ``|w^H a(r_q, f)|^2`` over the LER samples
        (and, with a band, over every frequency of it), internal, linear.
    threshold : float
        The threshold ``t`` it was computed for, internal, linear.
    k, rank : int or None
        DoSP's basis vectors kept and the basis rank (None for other methods).
    scale : float
        Factor the certificate applied to the solver's ``w`` (1 if none).
    details : mapping
        Solver-specific figures.
    warnings : tuple of str
        Human-readable warnings (user inside the LER, weights scaled, ...).
    """

    weights: NDArray[np.complex128]
    method: str
    user_power: float
    max_ler_power: float
    threshold: float
    k: int | None = None
    rank: int | None = None
    scale: float = 1.0
    details: Details = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def user_power_db(self) -> float:
        """User power in dB, internal."""
        return linear_to_db(self.user_power)

    @property
    def max_ler_power_db(self) -> float:
        """Certified max LER power in dB, internal."""
        return linear_to_db(self.max_ler_power)

    @property
    def threshold_db(self) -> float:
        """Threshold in dB, internal."""
        return linear_to_db(self.threshold)
