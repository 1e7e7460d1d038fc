"""The configuration file (docs/configuration.md): pydantic models, loading and resolution.

:func:`load_config` reads and validates a YAML file and refuses anything
invalid with a :class:`ConfigError` whose message names each bad key and the
reason (and, where a value cannot be meant, the likely mistake: a frequency
in GHz written as Hz, a polygon whose edges cross). :func:`resolve_lers` turns
a valid config into :class:`LerSite` values in wavelengths, ready for
:func:`nearfield.decompose.build_basis` and the solvers; each site carries the
warnings its configuration deserves (a sampling step above half a
wavelength, a tiny grid, an element spacing that looks like metres, an LER
behind the array).

Size limit: a basis build holds at most about three ``N x M`` complex128
matrices' worth (``48 N M`` bytes, ``M = F Q`` columns: the steering matrix or
the projection and ``S``; docs/performance.md). A config whose build could
need more than ``max_steering_bytes`` (default 16 GiB, env
``PRECODER_MAX_STEERING_BYTES``) is refused at load with the size it would need.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
    field_validator,
    model_validator,
)

from nearfield.band import MAX_BAND_NODES, Band, choose_band_nodes
from nearfield.basis import SIGMA_REL_THRESHOLD, basis_fingerprint, sample_statistics
from nearfield.cause import distance_note, far_distance_wl
from nearfield.geometry import (
    ArrayGeometry,
    Box,
    Polygon,
    Prism,
    Rectangle,
    RegionUnion,
    Shape,
)
from nearfield.hardware import (
    DEFAULT_CONFIDENCE,
    MAX_GAIN_RMS_DB,
    MAX_PHASE_BITS,
    MAX_PHASE_RMS_DEG,
    MIN_CONFIDENCE,
    Hardware,
)
from nearfield.radio import ElementPattern, Propagation, Radio
from nearfield.units import (
    SPEED_OF_LIGHT_M_PER_S,
    Unit,
    db_to_linear,
    linear_to_db,
    wavelengths_per_unit,
)

DEFAULT_MAX_STEERING_BYTES = 16 * 1024**3
#: The most grid points an LER's shapes may span before they are sampled (a polygon's or a
#: prism's bounding box counts whole), and the most sample points an LER may have.
_MAX_LATTICE_POINTS = 20_000_000
MAX_SAMPLES = 2_000_000
#: The most point-in-polygon tests (bounding-box grid points x vertices) a polygon may need.
_MAX_POLYGON_WORK = 400_000_000
#: Smallest sampling step accepted, in the AP's unit.
MIN_SAMPLING_STEP = 1e-6
#: Smallest band accepted, Hz: a bandwidth below a kHz is a unit mistake (MHz written as Hz).
MIN_BANDWIDTH_HZ = 1e3
_BUILD_BYTES_PER_ENTRY = 48  # three complex128 N x M matrices' worth
#: Frequencies below this cannot be meant for a near-field array (a GHz value written as Hz).
MIN_FREQUENCY_HZ = 1e6
#: Largest attenuator step and range accepted, dB (a step beyond 6 dB is no attenuator).
MAX_GAIN_STEP_DB = 6.0
MAX_GAIN_RANGE_DB = 60.0
#: Configured elements at most (a 256 x 256 panel).
MAX_ELEMENTS = 65_536
#: Most points of a polygon or prism outline.
MAX_POLYGON_POINTS = 1000
#: Warnings: grids with fewer samples, element spacings below this (wavelengths).
_FEW_SAMPLES = 16
_TIGHT_SPACING_WL = 0.1
#: Largest absolute limit accepted, W/m^2 (ICNIRP's occupational limits are tens of W/m^2).
MAX_LIMIT_W_PER_M2 = 1e6

Identifier = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
#: Largest coordinate magnitude of a configuration, in the AP's unit (10,000 km in metres):
#: every geometric number is bounded before any work, so no product or area overflows.
MAX_COORDINATE = 1e7
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Interval = tuple[Coordinate, Coordinate]
Position = Annotated[list[Coordinate], Field(min_length=2, max_length=3)]
Point2 = tuple[Coordinate, Coordinate]


class ConfigError(ValueError):
    """An invalid configuration file; the message names every bad key and why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


def _increasing(bounds: Interval) -> Interval:
    if not bounds[0] < bounds[1]:
        raise ValueError(f"lower bound must be < upper bound, got [{bounds[0]}, {bounds[1]}]")
    return bounds


class UlaSpec(_Strict):
    """A uniform linear array; ``spacing`` is in wavelengths, ``center`` in the AP's unit."""

    kind: Literal["ula"]
    elements: int = Field(gt=0, le=MAX_ELEMENTS, description="number of antennas N")
    spacing: float = Field(0.5, gt=0, description="element spacing, in wavelengths (always)")
    axis: Literal["x", "y", "z"] = "y"
    center: Position = Field(default_factory=lambda: [0.0, 0.0])

    def geometry(self, scale: float) -> ArrayGeometry:
        """Return the array in wavelengths (``scale`` wavelengths per unit)."""
        center = [c * scale for c in self.center]
        return ArrayGeometry.ula(self.elements, self.spacing, self.axis, center)

    def spacings(self) -> tuple[float, ...]:
        """Return the spacings along the array's axes, in wavelengths."""
        return (self.spacing,)


class UpaSpec(_Strict):
    """A uniform planar array of ``rows x columns``; element ``n = row * columns + col``."""

    kind: Literal["upa"]
    rows: int = Field(gt=0, le=MAX_ELEMENTS, description="R, along the plane's second axis")
    columns: int = Field(gt=0, le=MAX_ELEMENTS, description="C, along the plane's first axis")
    spacing: (
        float | Annotated[list[Annotated[float, Field(gt=0)]], Field(min_length=2, max_length=2)]
    ) = Field(0.5, description="in wavelengths: one number, or [s_A, s_B]")
    plane: Literal["xy", "yx", "xz", "zx", "yz", "zy"] = "yz"
    center: Position = Field(default_factory=lambda: [0.0, 0.0, 0.0])

    @field_validator("spacing")
    @classmethod
    def _positive(cls, spacing: float | list[float]) -> float | list[float]:
        if isinstance(spacing, float | int) and not spacing > 0:
            raise ValueError(f"spacing must be > 0, got {spacing}")
        return spacing

    @model_validator(mode="after")
    def _size(self) -> UpaSpec:
        if self.rows * self.columns > MAX_ELEMENTS:
            raise ValueError(
                f"rows x columns = {self.rows * self.columns} elements, more than {MAX_ELEMENTS}"
            )
        return self

    def geometry(self, scale: float) -> ArrayGeometry:
        """Return the array in wavelengths."""
        center = [c * scale for c in self.center]
        return ArrayGeometry.upa(self.rows, self.columns, self.spacing, self.plane, center)

    def spacings(self) -> tuple[float, ...]:
        """Return the spacings along the array's axes, in wavelengths."""
        if isinstance(self.spacing, list):
            return tuple(self.spacing)
        return (self.spacing, self.spacing)


class PositionsSpec(_Strict):
    """Arbitrary element positions ``[x, y]`` or ``[x, y, z]``, in the AP's unit."""

    kind: Literal["positions"]
    positions: list[Position] = Field(min_length=1, max_length=MAX_ELEMENTS)

    @field_validator("positions")
    @classmethod
    def _distinct(cls, positions: list[list[float]]) -> list[list[float]]:
        padded = {tuple(p) + (0.0,) * (3 - len(p)) for p in positions}
        if len(padded) != len(positions):
            raise ValueError("two elements share the same position")
        return positions

    def geometry(self, scale: float) -> ArrayGeometry:
        """Return the array in wavelengths."""
        padded = [list(p) + [0.0] * (3 - len(p)) for p in self.positions]
        return ArrayGeometry(np.asarray(padded, dtype=np.float64) * scale)

    def spacings(self) -> tuple[float, ...]:
        """Return nothing (no regular spacing to check)."""
        return ()


ArraySpec = Annotated[UlaSpec | UpaSpec | PositionsSpec, Field(discriminator="kind")]


class BandSpec(_Strict):
    """The frequency band ``[fc - B/2, fc + B/2]`` the LERs' limits hold on."""

    bandwidth_hz: float = Field(gt=0, description="B, in Hz")

    @field_validator("bandwidth_hz")
    @classmethod
    def _plausible_bandwidth(cls, bandwidth_hz: float) -> float:
        if bandwidth_hz < MIN_BANDWIDTH_HZ:
            raise ValueError(
                f"{bandwidth_hz:g} Hz cannot be meant (below {MIN_BANDWIDTH_HZ:g} Hz); "
                f"bandwidth_hz is in Hz: did you mean {bandwidth_hz:g}e9 (GHz) or "
                f"{bandwidth_hz:g}e6 (MHz)?"
            )
        return bandwidth_hz

    frequencies: int | None = Field(
        None,
        ge=2,
        le=MAX_BAND_NODES,
        description="how many frequencies the basis is built from (default: chosen from the "
        "geometry)",
    )


class ElementSpec(_Strict):
    """The elements' field pattern."""

    pattern: Literal["isotropic", "cosine"] = "isotropic"
    exponent: float = Field(1.0, gt=0, le=100)
    normal: Annotated[list[float], Field(min_length=3, max_length=3)] = Field(
        default_factory=lambda: [1.0, 0.0, 0.0]
    )

    @field_validator("normal")
    @classmethod
    def _non_zero(cls, normal: list[float]) -> list[float]:
        if not any(normal):
            raise ValueError("normal must not be the zero vector")
        return normal

    def pattern_model(self) -> ElementPattern:
        """Return the pattern of the maths layer."""
        normal = (float(self.normal[0]), float(self.normal[1]), float(self.normal[2]))
        return ElementPattern(self.pattern, float(self.exponent), normal)


class GainSpec(_Strict):
    """Per-element attenuators: ``step_db`` steps over ``range_db`` below the strongest."""

    step_db: float = Field(gt=0, le=MAX_GAIN_STEP_DB, description="attenuator step, dB")
    range_db: float = Field(gt=0, le=MAX_GAIN_RANGE_DB, description="attenuator range, dB")

    @model_validator(mode="after")
    def _at_least_one_step(self) -> GainSpec:
        if self.range_db < self.step_db:
            raise ValueError(
                f"range_db {self.range_db:g} dB is smaller than step_db {self.step_db:g} dB"
            )
        return self


class CalibrationSpec(_Strict):
    """The residual error of each element after calibration, rms."""

    phase_rms_deg: float = Field(0.0, ge=0, le=MAX_PHASE_RMS_DEG, description="degrees rms")
    gain_rms_db: float = Field(0.0, ge=0, le=MAX_GAIN_RMS_DB, description="dB rms")


class HardwareSpec(_Strict):
    """What the radio can emit: quantised phases and gains, and their calibration."""

    phase_bits: int = Field(ge=1, le=MAX_PHASE_BITS, description="bits of each phase shifter")
    gain: GainSpec | None = Field(
        None, description="attenuators {step_db, range_db}, or `fixed` (phase-only, the default)"
    )
    calibration: CalibrationSpec | None = None
    confidence: float = Field(
        DEFAULT_CONFIDENCE,
        ge=MIN_CONFIDENCE,
        lt=1.0,
        description="probability that the limit holds at every LER sample at once",
    )

    @field_validator("gain", mode="before")
    @classmethod
    def _fixed_or_steps(cls, value: Any) -> Any:
        if value == "fixed" or value is None:
            return None
        if not isinstance(value, dict):
            raise ValueError(f"must be `fixed` or {{step_db, range_db}}, got {value!r}")
        return value

    def model(self) -> Hardware:
        """Return the hardware of the maths layer."""
        gain = self.gain
        calibration = self.calibration
        return Hardware(
            phase_bits=self.phase_bits,
            gain_step_db=None if gain is None else gain.step_db,
            gain_range_db=None if gain is None else gain.range_db,
            phase_rms_deg=None if calibration is None else calibration.phase_rms_deg,
            gain_rms_db=None if calibration is None else calibration.gain_rms_db,
            confidence=self.confidence,
        )


class AccessPointSpec(_Strict):
    """An access point: unit, carrier frequency, array, band, propagation, element, hardware."""

    unit: Unit = "wavelength"
    frequency_hz: float | None = Field(None, gt=0)
    array: ArraySpec
    band: BandSpec | None = None
    propagation: Literal["phase", "spherical"] = "phase"
    tx_power_w: float | None = Field(None, gt=0, le=1e6, description="total radiated power, W")
    element: ElementSpec | None = None
    hardware: HardwareSpec | None = None

    @field_validator("frequency_hz")
    @classmethod
    def _plausible_frequency(cls, frequency_hz: float | None) -> float | None:
        if frequency_hz is not None and frequency_hz < MIN_FREQUENCY_HZ:
            raise ValueError(
                f"{frequency_hz:g} Hz cannot be meant (a wavelength of "
                f"{SPEED_OF_LIGHT_M_PER_S / frequency_hz:.3g} m); frequency_hz is in Hz: did you "
                f"mean {frequency_hz:g}e9 (GHz) or {frequency_hz:g}e6 (MHz)?"
            )
        return frequency_hz

    @model_validator(mode="after")
    def _consistent(self) -> AccessPointSpec:
        if self.unit == "m" and self.frequency_hz is None:
            raise ValueError("unit 'm' needs frequency_hz (lambda = 299792458 / frequency_hz)")
        if self.band is not None:
            if self.frequency_hz is None:
                raise ValueError("band needs frequency_hz, the carrier (centre) frequency")
            if not self.band.bandwidth_hz < self.frequency_hz:
                raise ValueError(
                    f"band.bandwidth_hz {self.band.bandwidth_hz:g} Hz is not below the carrier "
                    f"frequency_hz {self.frequency_hz:g} Hz"
                )
        if self.propagation == "spherical":
            if self.frequency_hz is None:
                raise ValueError("propagation 'spherical' needs frequency_hz (distances in metres)")
            if self.tx_power_w is None:
                raise ValueError(
                    "propagation 'spherical' needs tx_power_w, the radiated power in W"
                )
        elif self.tx_power_w is not None:
            raise ValueError("tx_power_w is only used with propagation: spherical")
        return self

    @property
    def wavelengths_per_unit(self) -> float:
        """How many wavelengths one unit of this AP is."""
        return wavelengths_per_unit(self.unit, self.frequency_hz)

    @property
    def absolute(self) -> bool:
        """True when powers are absolute (W/m^2, spherical propagation)."""
        return self.propagation == "spherical"

    def geometry(self) -> ArrayGeometry:
        """Return the array, in wavelengths."""
        return self.array.geometry(self.wavelengths_per_unit)

    def propagation_model(self) -> Propagation:
        """Return the propagation model of the maths layer."""
        if not self.absolute:
            return Propagation()
        assert self.frequency_hz is not None
        return Propagation("spherical", self.tx_power_w, SPEED_OF_LIGHT_M_PER_S / self.frequency_hz)

    def pattern_model(self) -> ElementPattern:
        """Return the element pattern (isotropic by default)."""
        return ElementPattern() if self.element is None else self.element.pattern_model()

    def hardware_model(self) -> Hardware | None:
        """Return the radio's hardware (None: ideal complex weights)."""
        return None if self.hardware is None else self.hardware.model()


class RectangleSpec(_Strict):
    """``x: [x0, x1], y: [y0, y1]`` in the AP's unit, at height ``z`` (default 0)."""

    kind: Literal["rectangle"]
    x: Interval
    y: Interval
    z: Coordinate = 0.0

    @field_validator("x", "y")
    @classmethod
    def _check(cls, bounds: Interval) -> Interval:
        return _increasing(bounds)

    def shape(self, scale: float) -> Shape:
        """Return the rectangle in wavelengths."""
        return Rectangle(self.x[0], self.x[1], self.y[0], self.y[1], self.z).scaled(scale)


class BoxSpec(_Strict):
    """``x: [x0, x1], y: [y0, y1], z: [z0, z1]`` in the AP's unit."""

    kind: Literal["box"]
    x: Interval
    y: Interval
    z: Interval

    @field_validator("x", "y", "z")
    @classmethod
    def _check(cls, bounds: Interval) -> Interval:
        return _increasing(bounds)

    def shape(self, scale: float) -> Shape:
        """Return the box in wavelengths."""
        return Box(*self.x, *self.y, *self.z).scaled(scale)


def _simple_outline(points: list[Point2]) -> list[Point2]:
    """Return ``points`` if they outline a simple polygon with an area; raise otherwise."""
    Polygon(np.asarray(points, dtype=np.float64))  # raises ValueError with the reason
    return points


class PolygonSpec(_Strict):
    """A simple polygon of at least 3 points, in the AP's unit, at height ``z`` (default 0)."""

    kind: Literal["polygon"]
    points: list[Point2] = Field(min_length=3, max_length=MAX_POLYGON_POINTS)
    z: Coordinate = 0.0

    @field_validator("points")
    @classmethod
    def _check(cls, points: list[Point2]) -> list[Point2]:
        return _simple_outline(points)

    def shape(self, scale: float) -> Shape:
        """Return the polygon in wavelengths."""
        return Polygon(np.asarray(self.points, dtype=np.float64), self.z).scaled(scale)


class PrismSpec(_Strict):
    """A simple polygon extruded over ``z: [z0, z1]``, in the AP's unit."""

    kind: Literal["prism"]
    points: list[Point2] = Field(min_length=3, max_length=MAX_POLYGON_POINTS)
    z: Interval

    @field_validator("points")
    @classmethod
    def _check_points(cls, points: list[Point2]) -> list[Point2]:
        return _simple_outline(points)

    @field_validator("z")
    @classmethod
    def _check_z(cls, bounds: Interval) -> Interval:
        return _increasing(bounds)

    def shape(self, scale: float) -> Shape:
        """Return the prism in wavelengths."""
        return Prism(np.asarray(self.points, dtype=np.float64), *self.z).scaled(scale)


RegionSpec = Annotated[
    RectangleSpec | PolygonSpec | BoxSpec | PrismSpec, Field(discriminator="kind")
]


class LerSpec(_Strict):
    """A low exposure region: a union of shapes, its sampling step and its limit.

    The limit is ``threshold_db`` (dB relative to MRT with the phase model,
    relative to 1 W/m^2 with spherical propagation) or, with spherical
    propagation, ``limit_w_per_m2``; exactly one of them.
    """

    access_point: Identifier
    regions: list[RegionSpec] = Field(min_length=1, max_length=256)
    sampling_step: float = Field(
        ge=MIN_SAMPLING_STEP, le=MAX_COORDINATE, description="grid step, in the AP's unit"
    )
    threshold_db: float | None = Field(
        None, ge=-300, le=90, description="exposure limit, dB (rel. MRT, or rel. 1 W/m^2)"
    )
    limit_w_per_m2: float | None = Field(
        None, gt=0, le=MAX_LIMIT_W_PER_M2, description="exposure limit, W/m^2 (spherical only)"
    )

    @model_validator(mode="after")
    def _one_limit(self) -> LerSpec:
        if self.threshold_db is None and self.limit_w_per_m2 is None:
            raise ValueError("give threshold_db (or, with spherical propagation, limit_w_per_m2)")
        if self.threshold_db is not None and self.limit_w_per_m2 is not None:
            raise ValueError("give threshold_db or limit_w_per_m2, not both")
        return self

    @property
    def limit_db(self) -> float:
        """The limit in dB (relative to MRT, or to 1 W/m^2)."""
        if self.limit_w_per_m2 is not None:
            return linear_to_db(self.limit_w_per_m2)
        assert self.threshold_db is not None
        return self.threshold_db


class PrecoderConfig(_Strict):
    """The whole configuration file."""

    access_points: dict[Identifier, AccessPointSpec] = Field(min_length=1)
    lers: dict[Identifier, LerSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _known_access_points(self) -> PrecoderConfig:
        problems = []
        for ler_id, ler in self.lers.items():
            problem = check_ler_against(ler, self.access_points, f"lers.{ler_id}")
            if problem:
                problems.append(problem)
        if problems:
            raise ValueError("; ".join(problems))
        return self


def _key_prefixes(key: str) -> tuple[str, str]:
    """Return the prefixes of a message about a sub-key of ``key`` and about ``key`` itself."""
    return (f"{key}.", f"{key}: ") if key else ("", "")


def check_ler_against(
    ler: LerSpec, access_points: dict[str, AccessPointSpec], key: str
) -> str | None:
    """Return why ``ler`` does not fit the configured access points (None if it does).

    ``key`` is where the LER is (``lers.room-a`` in a config file, ``""`` for a
    request body): the message names ``<key>.access_point`` and so on.
    """
    at, _here = _key_prefixes(key)
    ap = access_points.get(ler.access_point)
    if ap is None:
        known = ", ".join(sorted(access_points))
        return f"{at}access_point: unknown access point {ler.access_point!r} (configured: {known})"
    if ler.limit_w_per_m2 is not None and not ap.absolute:
        return (
            f"{at}limit_w_per_m2: access point {ler.access_point!r} uses the phase model "
            f"(powers relative to MRT); give threshold_db, or set propagation: spherical"
        )
    if not ap.absolute and ler.threshold_db is not None and ler.threshold_db > 0:
        return (
            f"{at}threshold_db: {ler.threshold_db:g} dB is above MRT's power (0 dB) with the "
            f"phase model; give a value <= 0"
        )
    return None


@dataclass(frozen=True, eq=False)
class LerSite:
    """One LER resolved into wavelengths: everything to build and serve its basis.

    Attributes
    ----------
    ler_id, access_point_id : str
        Identifiers from the config.
    unit : str
        The AP's unit; requests for this LER use it.
    wavelengths_per_unit : float
        Multiply request coordinates by this to get wavelengths.
    frequency_hz : float or None
        The carrier (centre) frequency.
    array : ArrayGeometry
        Antenna positions, in wavelengths.
    radio : Radio
        The access point's model (positions, pattern, propagation, band).
    region : RegionUnion
        The LER's shapes, in wavelengths.
    sampling_step_wl : float
        Grid step, in wavelengths.
    points_wl : ndarray, shape (Q, 3)
        The LER's sample points, in wavelengths.
    threshold_db : float
        Configured exposure limit, dB (relative to MRT; to 1 W/m^2 when ``absolute``).
    absolute : bool
        True when powers are absolute (W/m^2).
    fingerprint : str
        :func:`nearfield.basis.basis_fingerprint` of radio and samples.
    warnings : tuple of str
        What in its configuration is suspicious (shown by the precompute, GET /lers
        and every answer for this LER).
    spec : LerSpec
        The LER as configured.
    """

    ler_id: str
    access_point_id: str
    unit: str
    wavelengths_per_unit: float
    frequency_hz: float | None
    array: ArrayGeometry
    radio: Radio
    region: RegionUnion
    sampling_step_wl: float
    points_wl: np.ndarray
    threshold_db: float
    absolute: bool
    fingerprint: str
    warnings: tuple[str, ...]
    spec: LerSpec

    @property
    def threshold_linear(self) -> float:
        """Configured threshold, linear (relative to MRT, or W/m^2)."""
        return db_to_linear(self.threshold_db)

    @property
    def n_elements(self) -> int:
        """Number of antennas N."""
        return self.array.n_elements

    @property
    def n_samples(self) -> int:
        """Number of sample points Q."""
        return int(self.points_wl.shape[0])

    @property
    def n_columns(self) -> int:
        """Number of constraint columns M = F Q (F frequencies of the band, 1 without)."""
        band = self.radio.band
        return self.n_samples * (1 if band is None else int(band.nodes))

    def describe_radio(self) -> dict[str, Any]:
        """Return the model as GET /lers and GET /ler/{id}/basis show it."""
        band = self.radio.band
        described: dict[str, Any] = {
            "propagation": self.radio.propagation.kind,
            "element": self.radio.pattern.as_dict(),
            "power_unit": "W/m^2" if self.absolute else "relative to MRT",
            "band": None,
        }
        if self.radio.propagation.absolute:
            described["tx_power_w"] = self.radio.propagation.tx_power_w
        hardware = self.radio.hardware
        described["hardware"] = None if hardware is None else hardware.as_dict()
        if band is not None and self.frequency_hz is not None:
            described["band"] = {
                "center_hz": self.frequency_hz,
                "bandwidth_hz": band.relative_bandwidth * self.frequency_hz,
                "frequencies": int(band.nodes),
                "frequencies_hz": (band.node_ratios() * self.frequency_hz).tolist(),
            }
        return described


_UNION_TAGS = frozenset(
    {"rectangle", "polygon", "box", "prism", "ula", "upa", "positions", "float", "list[float]"}
)


def _format_location(loc: tuple[Any, ...]) -> str:
    """Return a pydantic error location as ``lers.room-a.regions.0.x``."""
    parts: list[str] = []
    for index, part in enumerate(loc):
        # pydantic puts a discriminated union's tag in the path: it is not a key of the file.
        after_list_index = index > 0 and (
            isinstance(loc[index - 1], int) or loc[index - 1] in ("array", "spacing")
        )
        if part in _UNION_TAGS and after_list_index and index < len(loc) - 1:
            continue
        if isinstance(part, str) and part.startswith(("list[", "float")):
            continue
        parts.append(str(part))
    return ".".join(parts) if parts else "(top level)"


def format_validation_errors(error: ValidationError, heading: str, prefix: str = "") -> str:
    """Return ``heading`` and one line per error: the key (after ``prefix``) and the reason."""
    lines = [heading]
    for item in error.errors(include_url=False):
        message = item["msg"].removeprefix("Value error, ")
        where = _format_location(tuple(item["loc"]))
        if prefix:
            where = prefix if where == "(top level)" else f"{prefix}.{where}"
        lines.append(f"  - {where}: {message}")
    return "\n".join(lines)


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def max_steering_bytes_from_env() -> int:
    """Return ``PRECODER_MAX_STEERING_BYTES`` (bytes), or the 16 GiB default."""
    raw = os.environ.get("PRECODER_MAX_STEERING_BYTES")
    if raw is None:
        return DEFAULT_MAX_STEERING_BYTES
    try:
        value = int(float(raw))
    except ValueError:
        raise ConfigError(
            f"PRECODER_MAX_STEERING_BYTES must be a number of bytes, got {raw!r}"
        ) from None
    if value <= 0:
        raise ConfigError(f"PRECODER_MAX_STEERING_BYTES must be positive, got {raw!r}")
    return value


def parse_config(data: Any, source: str = "<data>") -> PrecoderConfig:
    """Return the validated config of already-parsed YAML ``data``, or raise ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"invalid configuration {source}: expected a mapping with 'access_points' and "
            f"'lers', got {type(data).__name__}"
        )
    try:
        return PrecoderConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(
            format_validation_errors(exc, f"invalid configuration {source}:")
        ) from None


def load_config(
    path: str | os.PathLike[str], max_steering_bytes: int | None = None
) -> PrecoderConfig:
    """Return the validated config of the YAML file at ``path``, or raise ConfigError.

    Besides the schema, every LER is resolved once (see :func:`resolve_lers`)
    so that empty regions and oversized builds are refused here.
    """
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"configuration file {str(file)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read configuration file {str(file)!r}: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"configuration file {str(file)!r} is not valid YAML: {exc}") from None
    config = parse_config(data, repr(str(file)))
    resolve_lers(config, max_steering_bytes=max_steering_bytes, source=repr(str(file)))
    return config


def _radio(ap: AccessPointSpec, array: ArrayGeometry) -> Radio:
    """Return the access point's radio model, without its band."""
    return Radio(
        array.positions_wl, ap.pattern_model(), ap.propagation_model(), None, ap.hardware_model()
    )


def resolve_ler(
    config: PrecoderConfig,
    ler_id: str,
    max_steering_bytes: int | None = None,
) -> LerSite:
    """Return LER ``ler_id`` of ``config`` in wavelengths, or raise ConfigError.

    Raises
    ------
    ConfigError
        If the LER is unknown, its grid is empty, or its build could need more
        than ``max_steering_bytes``.
    """
    if ler_id not in config.lers:
        known = ", ".join(sorted(config.lers))
        raise ConfigError(f"unknown LER {ler_id!r} (configured: {known})")
    return resolve_spec(config.access_points, ler_id, config.lers[ler_id], max_steering_bytes)


class _Plan(NamedTuple):
    """An LER checked but not yet sampled (see :func:`_plan`)."""

    at: str
    here: str
    limit: int
    ap: AccessPointSpec
    scale: float
    array: ArrayGeometry
    shapes: tuple[Shape, ...]
    step_wl: float


def _plan(
    access_points: dict[str, AccessPointSpec],
    ler: LerSpec,
    max_steering_bytes: int | None,
    key: str,
) -> _Plan:
    """Return what sampling ``ler`` needs, after every check that needs no sampling.

    Raises ConfigError where the geometry alone says the LER cannot be built here:
    its sample count, its point-in-polygon work or its build's memory, predicted
    from the shapes (see :func:`check_runtime_ler`).
    """
    at, here = _key_prefixes(key)
    problem = check_ler_against(ler, access_points, key)
    if problem:
        raise ConfigError(problem)
    limit = max_steering_bytes if max_steering_bytes is not None else max_steering_bytes_from_env()
    ap = access_points[ler.access_point]
    scale = ap.wavelengths_per_unit
    array = ap.geometry()

    try:
        shapes = tuple(r.shape(scale) for r in ler.regions)
    except ValueError as exc:  # e.g. a polygon that scaling made degenerate
        raise ConfigError(f"{at}regions: {exc}") from None
    step_wl = ler.sampling_step * scale
    _check_sampling_cost(shapes, step_wl, at)
    # Refused before sampling where the geometry alone says so (a lone rectangle or box: its
    # exact count; a union: at least its largest one's), with F >= 1 for the memory.
    exact = len(shapes) == 1 and isinstance(shapes[0], (Rectangle, Box))
    least = shapes[0].lattice_bound(step_wl) if exact else _least_samples(shapes, step_wl)
    count = f"{least}" if exact else f"at least {least}"
    if least > MAX_SAMPLES:
        raise ConfigError(
            f"{at}sampling_step: the LER has {count} sample points (more than "
            f"{MAX_SAMPLES}); use a larger sampling_step or a smaller region"
        )
    if array.n_elements * least * _BUILD_BYTES_PER_ENTRY > limit and ap.band is None:
        need = array.n_elements * least * _BUILD_BYTES_PER_ENTRY
        raise ConfigError(
            f"{here}building the basis of N={array.n_elements} elements x Q={count} samples "
            f"x 1 frequencies could need {'' if exact else 'at least '}{_human_bytes(need)} "
            f"(three N x M complex128 matrices), more than the limit of {_human_bytes(limit)} "
            f"(PRECODER_MAX_STEERING_BYTES); use a larger sampling_step or a smaller region"
        )
    return _Plan(at, here, limit, ap, scale, array, shapes, step_wl)


def resolve_spec(
    access_points: dict[str, AccessPointSpec],
    ler_id: str,
    ler: LerSpec,
    max_steering_bytes: int | None = None,
    key: str | None = None,
) -> LerSite:
    """Return the LER ``ler`` (named ``ler_id``) of the given access points, resolved.

    Used for the config file's LERs and for LERs defined at runtime alike;
    messages name keys under ``key`` (default ``lers.<ler_id>``; ``""`` for a
    runtime LER's body).
    """
    key = f"lers.{ler_id}" if key is None else key
    at, here, limit, ap, scale, array, shapes, step_wl = _plan(
        access_points, ler, max_steering_bytes, key
    )
    region = RegionUnion(shapes)
    points = region.sample(step_wl)
    if points.shape[0] > MAX_SAMPLES:
        raise ConfigError(
            f"{at}sampling_step: the LER has {points.shape[0]} sample points (more than "
            f"{MAX_SAMPLES}); use a larger sampling_step or a smaller region"
        )
    if points.shape[0] == 0:
        raise ConfigError(
            f"{at}regions: the region holds no sample point at sampling_step "
            f"{ler.sampling_step}; use a smaller step"
        )
    radio = _radio(ap, array)
    if ap.band is not None:
        assert ap.frequency_hz is not None
        relative = ap.band.bandwidth_hz / ap.frequency_hz
        nodes = ap.band.frequencies
        if nodes is None:
            spread = sample_statistics(radio, points).spread_wl
            nodes = choose_band_nodes(relative, spread)
        band = Band(relative, nodes)
        radio = Radio(radio.elements_wl, radio.pattern, radio.propagation, band, radio.hardware)
    columns = points.shape[0] * (1 if radio.band is None else int(radio.band.nodes))
    need = array.n_elements * columns * _BUILD_BYTES_PER_ENTRY
    if need > limit:
        raise ConfigError(
            f"{here}building the basis of N={array.n_elements} elements x Q={points.shape[0]} "
            f"samples x {columns // points.shape[0]} frequencies could need {_human_bytes(need)} "
            f"(three N x M complex128 matrices), more than the limit of {_human_bytes(limit)} "
            f"(PRECODER_MAX_STEERING_BYTES); use a larger sampling_step or a smaller region"
        )
    points.setflags(write=False)
    return LerSite(
        ler_id=ler_id,
        access_point_id=ler.access_point,
        unit=ap.unit,
        wavelengths_per_unit=scale,
        frequency_hz=ap.frequency_hz,
        array=array,
        radio=radio,
        region=region,
        sampling_step_wl=step_wl,
        points_wl=points,
        threshold_db=ler.limit_db,
        absolute=ap.absolute,
        fingerprint=basis_fingerprint(radio, points, SIGMA_REL_THRESHOLD),
        warnings=_site_warnings(ap, ler, key, array, points, step_wl, radio),
        spec=ler,
    )


def resolve_runtime_ler(
    access_points: dict[str, AccessPointSpec],
    ler_id: str,
    definition: Any,
    max_steering_bytes: int | None = None,
) -> LerSite:
    """Return a runtime LER (``PUT /lers/{ler_id}``'s body, a build job's definition) resolved.

    ``definition`` is one LER as in the config file's ``lers`` (parsed JSON),
    checked by the same models and against the configured ``access_points``
    exactly as a config file's LER is; the service and the build workers
    both resolve runtime LERs with this function.

    Raises
    ------
    ConfigError
        Naming each bad key relative to the definition (``regions.0.x: ...``),
        one ``key: reason`` per line after the first.
    """
    spec, heading = _runtime_spec(ler_id, definition)
    with _under(heading):
        return resolve_spec(access_points, ler_id, spec, max_steering_bytes, key="")


def check_runtime_ler(
    access_points: dict[str, AccessPointSpec],
    ler_id: str,
    definition: Any,
    max_steering_bytes: int | None = None,
) -> None:
    """Raise ConfigError as :func:`resolve_runtime_ler` would, without sampling the LER.

    Every check whose answer the geometry gives (the models' ranges, the sample
    count, a polygon's point-in-polygon work, the build's memory) runs here in
    microseconds to milliseconds, so that a server can refuse a definition before
    it pays for sampling it; the checks that need the samples (a union's exact
    count, an empty region, a band's memory) are left to the resolution.
    """
    spec, heading = _runtime_spec(ler_id, definition)
    with _under(heading):
        _plan(access_points, spec, max_steering_bytes, key="")


@contextlib.contextmanager
def _under(heading: str) -> Iterator[None]:
    """Re-raise a ConfigError of the block as one line under a runtime LER's ``heading``."""
    try:
        yield
    except ConfigError as exc:
        raise ConfigError(f"{heading}\n  - {exc}") from None


def _runtime_spec(ler_id: str, definition: Any) -> tuple[LerSpec, str]:
    """Return a runtime LER's definition validated, and the heading of its errors."""
    heading = f"invalid definition of LER {ler_id!r}:"
    if not isinstance(definition, dict):
        raise ConfigError(f"{heading}\n  - (top level): expected an object (one LER as in lers)")
    try:
        return LerSpec.model_validate(definition), heading
    except ValidationError as exc:
        raise ConfigError(format_validation_errors(exc, heading)) from None


def _least_samples(shapes: tuple[Shape, ...], step_wl: float) -> int:
    """Return a lower bound of the LER's sample count, from the geometry alone.

    The union holds at least its largest rectangle's or box's points, and an
    interval of length ``L`` holds at least ``floor(L / step)`` points of any grid
    of that step: the bound holds whatever grid the union samples on (one point
    less per axis, against rounding at the edges).
    """
    least = 0
    for shape in shapes:
        if isinstance(shape, Rectangle):
            spans = (shape.x1 - shape.x0, shape.y1 - shape.y0)
        elif isinstance(shape, Box):
            spans = (shape.x1 - shape.x0, shape.y1 - shape.y0, shape.z1 - shape.z0)
        else:
            continue
        count = 1
        for span in spans:
            count *= max(math.floor(span / step_wl) - 1, 0)
        least = max(least, count)
    return least


def _check_sampling_cost(shapes: tuple[Shape, ...], step_wl: float, at: str) -> None:
    """Raise ConfigError when sampling ``shapes`` would cost too much: before any sampling.

    The grid points each shape spans (a polygon's bounding box) are counted from the
    geometry alone, and a polygon's point-in-polygon work (those points times its
    vertices) too; both are refused above documented limits (docs/configuration.md).
    """
    candidates = sum(s.lattice_bound(step_wl) for s in shapes)
    if candidates > _MAX_LATTICE_POINTS:
        raise ConfigError(
            f"{at}sampling_step: the grid would span up to {candidates} points (more than "
            f"{_MAX_LATTICE_POINTS}); use a larger sampling_step or a smaller region"
        )
    for index, shape in enumerate(shapes):
        vertices = getattr(shape, "vertices_wl", None)
        if vertices is None:
            continue
        work = shape.lattice_bound(step_wl) * int(vertices.shape[0])
        if work > _MAX_POLYGON_WORK:
            raise ConfigError(
                f"{at}regions.{index}: sampling this polygon of {vertices.shape[0]} vertices at "
                f"this step needs {work:.3g} point-in-polygon tests (more than "
                f"{_MAX_POLYGON_WORK:.3g}); use a larger sampling_step or fewer vertices"
            )


def _site_warnings(
    ap: AccessPointSpec,
    ler: LerSpec,
    key: str,
    array: ArrayGeometry,
    points: np.ndarray,
    step_wl: float,
    radio: Radio,
) -> tuple[str, ...]:
    """Return what is merely suspicious in an LER's configuration (not refused)."""
    at, here = _key_prefixes(key)
    notes: list[str] = []
    unit = "wavelengths" if ap.unit == "wavelength" else ap.unit
    if step_wl > 0.5 + 1e-12:
        size = f"{ler.sampling_step:g} {unit}"
        if ap.unit != "wavelength":
            size += f" ({step_wl:.3g} wavelengths)"
        notes.append(
            f"{at}sampling_step: {size} is above half a wavelength: the power between samples "
            f"can exceed the threshold (check it with python -m bench.verify)"
        )
    if points.shape[0] < _FEW_SAMPLES:
        hint = ""
        if ap.unit == "m":
            lam = SPEED_OF_LIGHT_M_PER_S / float(ap.frequency_hz or 1.0)
            hint = (
                f"; sampling_step is in metres here: {ler.sampling_step:g} wavelengths would be "
                f"{ler.sampling_step * lam:.4g} m"
            )
        notes.append(
            f"{here}only Q={points.shape[0]} sample point(s) at sampling_step "
            f"{ler.sampling_step:g} {unit}; the limit is checked nowhere else{hint}"
        )
    for spacing in ap.array.spacings():
        if spacing < _TIGHT_SPACING_WL:
            hint = ""
            if ap.frequency_hz is not None:
                lam = SPEED_OF_LIGHT_M_PER_S / ap.frequency_hz
                hint = (
                    f" ({spacing:g} m would be {spacing / lam:.3g} wavelengths at "
                    f"{ap.frequency_hz / 1e9:g} GHz: spacing is always in wavelengths)"
                )
            notes.append(
                f"access_points.{ler.access_point}.array.spacing: {spacing:g} wavelengths is "
                f"below 0.1 wavelength{hint}"
            )
    centre = array.positions_wl.mean(axis=0)
    nearest_wl = float(np.sqrt(((points - centre) ** 2).sum(axis=1)).min())
    wavelength_m = SPEED_OF_LIGHT_M_PER_S / ap.frequency_hz if ap.frequency_hz else None
    far_wl, fraunhofer_wl = far_distance_wl(radio.element_box, wavelength_m)
    if nearest_wl > far_wl:
        far = distance_note("the LER's nearest sample", nearest_wl, fraunhofer_wl, wavelength_m)
        notes.append(f"{here}{far} ({unit} here)")
    if not radio.pattern.isotropic:
        normal = np.asarray(radio.pattern.normal)
        facing = (points - array.positions_wl.mean(axis=0)) @ normal
        behind = int(np.count_nonzero(facing <= 0))
        if behind == points.shape[0]:
            notes.append(
                f"{here}the whole LER lies behind the array's radiating half-space (element "
                f"normal {list(radio.pattern.normal)}): it receives nothing and needs no "
                f"protection"
            )
        elif behind:
            notes.append(
                f"{here}{behind} of {points.shape[0]} samples lie behind the array's radiating "
                f"half-space"
            )
    return tuple(notes)


def resolve_lers(
    config: PrecoderConfig,
    ler_ids: list[str] | None = None,
    max_steering_bytes: int | None = None,
    source: str = "",
) -> dict[str, LerSite]:
    """Return every (or each named) LER of ``config`` resolved, keyed by id.

    Raises
    ------
    ConfigError
        Listing every LER that cannot be resolved, with the reason.
    """
    ids = list(config.lers) if ler_ids is None else list(ler_ids)
    sites: dict[str, LerSite] = {}
    problems: list[str] = []
    for ler_id in ids:
        try:
            sites[ler_id] = resolve_ler(config, ler_id, max_steering_bytes)
        except ConfigError as exc:
            problems.append(str(exc))
    if problems:
        where = f" {source}" if source else ""
        raise ConfigError(
            f"invalid configuration{where}:\n" + "\n".join(f"  - {p}" for p in problems)
        )
    return sites
