"""The radio model: an access point as the maths sees it, and the one formula of its gains.

:class:`Radio` holds the element positions, the element pattern
(:class:`ElementPattern`), the propagation model (:class:`Propagation`: the
paper's unit-amplitude phase model, or spherical spreading in W/m^2) and the
band (:class:`nearfield.band.Band`). It computes steering vectors through
:mod:`nearfield.steering` and names itself in the basis fingerprint.

The real amplitude of an (element, point) pair is computed by one compiled
function, :func:`element_amplitudes`, for a single steering vector (the
real-time path) and for the blocks of a steering matrix alike, so the two agree
bit for bit by construction.

Units: lengths in centre wavelengths (suffix ``_wl``); metres enter through
:attr:`Propagation.metres_per_wavelength` (spherical spreading needs them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from nearfield.band import Band
from nearfield.hardware import Hardware
from nearfield.points import DIM, FloatArray, as_points, frozen
from nearfield.steering import GainFunction, element_columns, steering_matrix, steering_vector

_NO_PROJECTION = np.zeros(0)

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

    @property
    def db_unit(self) -> str:
        """Return the unit of its powers in dB: ``dBW/m^2`` when absolute, else ``dB``."""
        return "dBW/m^2" if self.absolute else "dB"

    def as_dict(self) -> dict[str, Any]:
        """Return the model as JSON-friendly values."""
        if not self.absolute:
            return {"propagation": "phase"}
        return {
            "propagation": "spherical",
            "tx_power_w": self.tx_power_w,
            "metres_per_wavelength": self.metres_per_wavelength,
        }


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
    hardware : Hardware or None
        What the radio can emit (quantised phases and gains, calibration
        errors; docs/hardware.md); None for ideal complex weights. The basis
        does not depend on it: it is not part of the fingerprint, and a served
        basis takes its access point's hardware from the configuration.
    """

    elements_wl: FloatArray
    pattern: ElementPattern = field(default_factory=ElementPattern)
    propagation: Propagation = field(default_factory=Propagation)
    band: Band | None = None
    hardware: Hardware | None = None

    def __post_init__(self) -> None:
        elements = as_points(self.elements_wl, "array positions")
        if elements.shape[0] < 1:
            raise ValueError("an array needs at least one element")
        object.__setattr__(self, "elements_wl", frozen(elements))
        object.__setattr__(self, "_columns", element_columns(self.elements_wl))
        object.__setattr__(self, "_gain", self._make_gain())
        box = frozen(np.stack([self.elements_wl.min(axis=0), self.elements_wl.max(axis=0)]))
        object.__setattr__(self, "_element_box", box)

    @property
    def element_box(self) -> FloatArray:
        """Return the elements' bounding box, ``[[x, y, z] min, [x, y, z] max]``, wavelengths.

        Computed once (the service checks every user against it: two reductions over
        the ``(N, 3)`` positions on every request would be wasted work).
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
        pattern, propagation = self.pattern, self.propagation
        own = (self.elements_wl, self._columns.stacked)  # type: ignore[attr-defined]
        own_offset = None if pattern.isotropic else pattern_offset(pattern, self.elements_wl)
        scale = 1.0 / math.sqrt(self.n_elements)
        if propagation.absolute:
            assert propagation.tx_power_w is not None
            assert propagation.metres_per_wavelength is not None
            scale = math.sqrt(propagation.tx_power_w / (4.0 * math.pi))
            scale /= propagation.metres_per_wavelength
        exponent = float(pattern.exponent)

        def amplitude(
            elements: FloatArray, points: FloatArray, d_wl: FloatArray, points_first: bool
        ) -> FloatArray:
            projection = _NO_PROJECTION
            if not pattern.isotropic:
                along = pattern_offset(pattern, points)  # (P,)
                mine = any(elements is e for e in own)
                offset = own_offset if mine else pattern_offset(pattern, elements)  # (N,)
                assert offset is not None
                if points_first:
                    projection = along[:, None] - offset[None, :]
                else:
                    projection = along[None, :] - offset[:, None]
            out = np.empty(d_wl.shape)
            element_amplitudes(
                np.ravel(d_wl), np.ravel(projection), scale, propagation.absolute, exponent,
                out.reshape(-1),
            )  # fmt: skip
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
        return steering_matrix(
            self._columns,  # type: ignore[attr-defined]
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
        return steering_vector(
            self._columns, point_wl, frequency_ratio=frequency_ratio, gain=self.gain()
        )

    def with_hardware(self, hardware: Hardware | None) -> Radio:
        """Return this radio with ``hardware`` instead of its own (the same positions)."""
        if hardware == self.hardware:
            return self
        return Radio(self.elements_wl, self.pattern, self.propagation, self.band, hardware)

    def fingerprint_token(self) -> str:
        """Return what the basis fingerprint must add for this model ('' for the paper's).

        The hardware is not part of it: the basis does not depend on it.
        """
        if self.is_paper_model:
            return ""
        parts = {**self.pattern.as_dict(), **self.propagation.as_dict()}
        if self.band is not None:
            parts["band"] = self.band.as_dict()
        return "/radio=" + repr(sorted(parts.items()))

    def as_dict(self) -> dict[str, Any]:
        """Return pattern, propagation and band as JSON-friendly values (no positions).

        What a stored basis records of its radio: not the hardware (the
        configuration's is attached to a basis when it is served).
        """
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


@njit(cache=True, nogil=True, error_model="numpy")
def element_amplitudes(
    distances: NDArray[np.float64],
    projections: NDArray[np.float64],
    scale: float,
    spreading: bool,
    exponent: float,
    out: NDArray[np.float64],
) -> None:
    """Write the real amplitude of each (element, point) pair into ``out`` (flat arrays).

    ``scale / d`` with spherical ``spreading`` (0 where ``d = 0``: a point on an
    element radiates nothing defined), else ``scale``; times the pattern
    ``max(0, projection / d)^exponent`` when ``projections`` (each pair's offset
    along the pattern's normal, point minus element, wavelengths) is not empty
    (0 where ``d = 0``). ``distances`` in wavelengths.

    One branch-free loop per case (the cases are decided outside the loops, and a
    zero distance is a select, not a checked division), so the loops vectorise.
    """
    n = distances.size
    if projections.size == 0:
        if spreading:
            for i in range(n):
                d = distances[i]
                out[i] = scale / d if d > 0.0 else 0.0
        else:
            for i in range(n):
                out[i] = scale
        return
    if exponent == 1.0:
        for i in range(n):
            d = distances[i]
            value = (scale / d if d > 0.0 else 0.0) if spreading else scale
            cosine = projections[i] / d if d > 0.0 else 0.0
            out[i] = value * (cosine if cosine > 0.0 else 0.0)
        return
    for i in range(n):
        d = distances[i]
        value = (scale / d if d > 0.0 else 0.0) if spreading else scale
        cosine = projections[i] / d if d > 0.0 else 0.0
        out[i] = value * (cosine if cosine > 0.0 else 0.0) ** exponent


def pattern_offset(pattern: ElementPattern, positions_wl: FloatArray) -> FloatArray:
    """Return ``x . normal`` for each row of ``positions_wl`` (P, 3), in wavelengths.

    Summed axis by axis, not by matmul, whose kernel (and so its last bits) depends on
    the number of rows: one position's steering vector is then the steering matrix's
    column bit for bit.
    """
    nx, ny, nz = pattern.normal
    return positions_wl[:, 0] * nx + positions_wl[:, 1] * ny + positions_wl[:, 2] * nz
