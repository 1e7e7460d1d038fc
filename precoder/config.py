"""The configuration file (CONTRACT.md): pydantic models, loading and resolution.

:func:`load_config` reads and validates a YAML file and refuses anything
invalid with a :class:`ConfigError` whose message names each bad key and the
reason. :func:`resolve_lers` turns a valid config into :class:`LerSite` values
in wavelengths, ready for :func:`nearfield.basis.build_basis` and the solvers.

Size limit: building an LER's basis holds its steering matrix ``A`` (N x Q
complex128, 16 bytes per entry) plus about as much again for the
decomposition. A config whose ``A`` would exceed ``max_steering_bytes``
(default 4 GiB, env ``PRECODER_MAX_STEERING_BYTES``) is refused at load with
the size it would need.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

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

from nearfield.basis import SIGMA_REL_THRESHOLD, basis_fingerprint
from nearfield.geometry import ArrayGeometry, Polygon, Rectangle, RegionUnion, lattice_size
from nearfield.units import Unit, db_to_linear, wavelengths_per_unit

DEFAULT_MAX_STEERING_BYTES = 4 * 1024**3
_MAX_LATTICE_POINTS = 50_000_000
_COMPLEX128_BYTES = 16

Identifier = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
Point = tuple[float, float]


class ConfigError(ValueError):
    """An invalid configuration file; the message names every bad key and why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class UlaSpec(_Strict):
    """A uniform linear array; ``spacing`` is in wavelengths, ``center`` in the AP's unit."""

    kind: Literal["ula"]
    elements: int = Field(gt=0, description="number of antennas N")
    spacing: float = Field(0.5, gt=0, description="element spacing, in wavelengths (always)")
    axis: Literal["x", "y"] = "y"
    center: Point = (0.0, 0.0)


class PositionsSpec(_Strict):
    """Arbitrary element positions, in the AP's unit, in steering-vector order."""

    kind: Literal["positions"]
    positions: list[Point] = Field(min_length=1)

    @field_validator("positions")
    @classmethod
    def _distinct(cls, positions: list[Point]) -> list[Point]:
        if len(set(positions)) != len(positions):
            raise ValueError("two elements share the same position")
        return positions


ArraySpec = Annotated[UlaSpec | PositionsSpec, Field(discriminator="kind")]


class AccessPointSpec(_Strict):
    """An access point: its unit, carrier frequency and antenna array."""

    unit: Unit = "wavelength"
    frequency_hz: float | None = Field(None, gt=0)
    array: ArraySpec

    @model_validator(mode="after")
    def _metres_need_frequency(self) -> AccessPointSpec:
        if self.unit == "m" and self.frequency_hz is None:
            raise ValueError("unit 'm' needs frequency_hz (lambda = 299792458 / frequency_hz)")
        return self

    @property
    def wavelengths_per_unit(self) -> float:
        """How many wavelengths one unit of this AP is."""
        return wavelengths_per_unit(self.unit, self.frequency_hz)

    def geometry(self) -> ArrayGeometry:
        """Return the array, in wavelengths."""
        scale = self.wavelengths_per_unit
        spec = self.array
        if isinstance(spec, UlaSpec):
            center = (spec.center[0] * scale, spec.center[1] * scale)
            return ArrayGeometry.ula(spec.elements, spec.spacing, spec.axis, center)
        return ArrayGeometry(np.asarray(spec.positions, dtype=np.float64) * scale)


class RectangleSpec(_Strict):
    """``x: [x0, x1], y: [y0, y1]`` in the AP's unit, ``x0 < x1`` and ``y0 < y1``."""

    kind: Literal["rectangle"]
    x: Point
    y: Point

    @field_validator("x", "y")
    @classmethod
    def _increasing(cls, bounds: Point) -> Point:
        if not bounds[0] < bounds[1]:
            raise ValueError(f"lower bound must be < upper bound, got [{bounds[0]}, {bounds[1]}]")
        return bounds

    def shape(self, scale: float) -> Rectangle:
        """Return the rectangle in wavelengths."""
        return Rectangle(self.x[0], self.x[1], self.y[0], self.y[1]).scaled(scale)

    def lattice_bound(self, step: float) -> int:
        """Return its number of grid points."""
        return lattice_size(self.x[1] - self.x[0], self.y[1] - self.y[0], step)


class PolygonSpec(_Strict):
    """A polygon of at least 3 points, in the AP's unit."""

    kind: Literal["polygon"]
    points: list[Point] = Field(min_length=3)

    @field_validator("points")
    @classmethod
    def _non_degenerate(cls, points: list[Point]) -> list[Point]:
        Polygon(np.asarray(points))  # raises ValueError with the reason
        return points

    def shape(self, scale: float) -> Polygon:
        """Return the polygon in wavelengths."""
        return Polygon(np.asarray(self.points, dtype=np.float64) * scale)

    def lattice_bound(self, step: float) -> int:
        """Return the number of grid points of its bounding box (an upper bound)."""
        pts = np.asarray(self.points)
        span = np.ptp(pts, axis=0)
        return lattice_size(float(span[0]), float(span[1]), step)


RegionSpec = Annotated[RectangleSpec | PolygonSpec, Field(discriminator="kind")]


class LerSpec(_Strict):
    """A low exposure region: a union of shapes, its sampling step and threshold."""

    access_point: Identifier
    regions: list[RegionSpec] = Field(min_length=1)
    sampling_step: float = Field(gt=0, description="grid step, in the AP's unit")
    threshold_db: float = Field(le=0, description="exposure limit, dB relative to MRT")


class PrecoderConfig(_Strict):
    """The whole configuration file."""

    access_points: dict[Identifier, AccessPointSpec] = Field(min_length=1)
    lers: dict[Identifier, LerSpec] = Field(min_length=1)

    @model_validator(mode="after")
    def _known_access_points(self) -> PrecoderConfig:
        for ler_id, ler in self.lers.items():
            if ler.access_point not in self.access_points:
                known = ", ".join(sorted(self.access_points))
                raise ValueError(
                    f"lers.{ler_id}.access_point: unknown access point {ler.access_point!r} "
                    f"(configured: {known})"
                )
        return self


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
    array : ArrayGeometry
        Antenna positions, in wavelengths.
    region : RegionUnion
        The LER's shapes, in wavelengths.
    sampling_step_wl : float
        Grid step, in wavelengths.
    points_wl : ndarray, shape (Q, 2)
        The LER's sample points, in wavelengths.
    threshold_db : float
        Configured exposure limit, dB relative to MRT.
    fingerprint : str
        :func:`nearfield.basis.basis_fingerprint` of array and samples.
    """

    ler_id: str
    access_point_id: str
    unit: str
    wavelengths_per_unit: float
    array: ArrayGeometry
    region: RegionUnion
    sampling_step_wl: float
    points_wl: np.ndarray
    threshold_db: float
    fingerprint: str

    @property
    def threshold_linear(self) -> float:
        """Configured threshold ``t``, linear."""
        return db_to_linear(self.threshold_db)

    @property
    def n_elements(self) -> int:
        """Number of antennas N."""
        return self.array.n_elements

    @property
    def n_samples(self) -> int:
        """Number of sample points Q."""
        return int(self.points_wl.shape[0])


_UNION_TAGS = frozenset({"rectangle", "polygon", "ula", "positions"})


def _format_location(loc: tuple[Any, ...]) -> str:
    """Return a pydantic error location as ``lers.room-a.regions.0.x``."""
    parts: list[str] = []
    for index, part in enumerate(loc):
        # pydantic puts a discriminated union's tag in the path: it is not a key of the file.
        after_list_index = index > 0 and (
            isinstance(loc[index - 1], int) or loc[index - 1] == "array"
        )
        if part in _UNION_TAGS and after_list_index and index < len(loc) - 1:
            continue
        parts.append(str(part))
    return ".".join(parts) if parts else "(top level)"


def _format_errors(error: ValidationError, source: str) -> str:
    lines = [f"invalid configuration {source}:"]
    for item in error.errors(include_url=False):
        message = item["msg"].removeprefix("Value error, ")
        lines.append(f"  - {_format_location(tuple(item['loc']))}: {message}")
    return "\n".join(lines)


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def max_steering_bytes_from_env() -> int:
    """Return ``PRECODER_MAX_STEERING_BYTES`` (bytes), or the 4 GiB default."""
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
        raise ConfigError(_format_errors(exc, source)) from None


def load_config(
    path: str | os.PathLike[str], max_steering_bytes: int | None = None
) -> PrecoderConfig:
    """Return the validated config of the YAML file at ``path``, or raise ConfigError.

    Besides the schema, every LER is resolved once (see :func:`resolve_lers`)
    so that empty regions and oversized steering matrices are refused here.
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


def resolve_ler(
    config: PrecoderConfig,
    ler_id: str,
    max_steering_bytes: int | None = None,
) -> LerSite:
    """Return LER ``ler_id`` of ``config`` in wavelengths, or raise ConfigError.

    Raises
    ------
    ConfigError
        If the LER is unknown, its grid is empty, or its steering matrix would
        exceed ``max_steering_bytes``.
    """
    if ler_id not in config.lers:
        known = ", ".join(sorted(config.lers))
        raise ConfigError(f"unknown LER {ler_id!r} (configured: {known})")
    limit = max_steering_bytes if max_steering_bytes is not None else max_steering_bytes_from_env()
    ler = config.lers[ler_id]
    ap = config.access_points[ler.access_point]
    scale = ap.wavelengths_per_unit
    array = ap.geometry()
    key = f"lers.{ler_id}"

    candidates = sum(r.lattice_bound(ler.sampling_step) for r in ler.regions)
    if candidates > _MAX_LATTICE_POINTS:
        raise ConfigError(
            f"{key}.sampling_step: the grid would have up to {candidates} points (more than "
            f"{_MAX_LATTICE_POINTS}); use a larger sampling_step or a smaller region"
        )
    region = RegionUnion(tuple(r.shape(scale) for r in ler.regions))
    step_wl = ler.sampling_step * scale
    points = region.sample(step_wl)
    if points.shape[0] == 0:
        raise ConfigError(
            f"{key}.regions: the region holds no sample point at sampling_step "
            f"{ler.sampling_step}; use a smaller step"
        )
    need = array.n_elements * points.shape[0] * _COMPLEX128_BYTES
    if need > limit:
        raise ConfigError(
            f"{key}: the steering matrix A would be N={array.n_elements} x Q={points.shape[0]} "
            f"complex128 = {_human_bytes(need)} (about twice that to decompose), more than the "
            f"limit of {_human_bytes(limit)} (PRECODER_MAX_STEERING_BYTES); use a larger "
            f"sampling_step or a smaller region"
        )
    points.setflags(write=False)
    return LerSite(
        ler_id=ler_id,
        access_point_id=ler.access_point,
        unit=ap.unit,
        wavelengths_per_unit=scale,
        array=array,
        region=region,
        sampling_step_wl=step_wl,
        points_wl=points,
        threshold_db=ler.threshold_db,
        fingerprint=basis_fingerprint(array.positions_wl, points, SIGMA_REL_THRESHOLD),
    )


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
