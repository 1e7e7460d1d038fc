"""Answers of the LER routes: the list, one LER's definition and status, its basis."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import LerStatus


class BandInfo(BaseModel):
    """The access point's frequency band and the frequencies the basis is built from."""

    center_hz: float
    bandwidth_hz: float
    frequencies: int = Field(description="F, the band's nodes the basis spans")
    frequencies_hz: list[float] = Field(description="the F node frequencies, Hz, increasing")


class RadioInfo(BaseModel):
    """The access point's model: propagation, element pattern, band, power unit."""

    propagation: Literal["phase", "spherical"]
    element: dict[str, object] = Field(
        description="pattern (isotropic or cosine), exponent, normal"
    )
    power_unit: Literal["relative to MRT", "W/m^2"]
    band: BandInfo | None
    tx_power_w: float | None = Field(None, description="total radiated power, spherical only")
    hardware: dict[str, object] | None = Field(
        None,
        description="what the radio can emit (the configuration's `hardware`: phase_bits, "
        "gain, calibration, confidence); null for ideal complex weights",
    )


class LerInfo(BaseModel):
    """One LER (of the configuration file or defined at runtime) and its basis in this worker."""

    ler_id: str
    source: Literal["config", "runtime"] = Field(
        "config", description="config: from the configuration file; runtime: PUT /lers/{ler_id}"
    )
    access_point: str
    unit: str = Field(description="unit of request coordinates for this LER: wavelength or m")
    elements: int = Field(description="N")
    samples: int = Field(description="Q")
    threshold_db: float = Field(
        description="configured exposure limit, dB (relative to MRT, or to 1 W/m^2: "
        "`radio.power_unit`)"
    )
    limit_w_per_m2: float | None = Field(
        None, description="the same limit in W/m^2 (spherical propagation only)"
    )
    radio: RadioInfo
    warnings: list[str] = Field(
        description="what is suspicious in the LER's configuration, and a calibration floor "
        "above its limit"
    )
    calibration_floor_db: float | None = Field(
        None,
        description="with a hardware calibration model: the lowest bound of the realised power "
        "any full-power weights reach on this LER, dB in its power unit (docs/hardware.md); "
        "null without one or while no basis is loaded",
    )
    status: LerStatus = Field(
        description="ready: served; not_built: run the precompute; stale: the stored basis is "
        "for another configuration, rerun the precompute; unavailable: store unreadable and "
        "nothing loaded"
    )
    basis_version: str | None = None
    created_at: str | None = None
    rank: int | None = None
    message: str = Field("", description="why it is not ready, or the last reload problem")


class LersResponse(BaseModel):
    """Answer of ``GET /lers``."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "lers": [
                        {
                            "ler_id": "room-a",
                            "access_point": "ap-wall",
                            "unit": "wavelength",
                            "elements": 1000,
                            "samples": 10201,
                            "threshold_db": -80.0,
                            "limit_w_per_m2": None,
                            "radio": {
                                "propagation": "phase",
                                "element": {"pattern": "isotropic"},
                                "power_unit": "relative to MRT",
                                "band": None,
                            },
                            "warnings": [],
                            "status": "ready",
                            "basis_version": "20250101T120000.000000Z-3f2a1b2c",
                            "created_at": "2025-01-01T12:00:00.000000Z",
                            "rank": 152,
                            "message": "",
                        }
                    ]
                }
            ]
        }
    )

    lers: list[LerInfo]


class LerDetail(BaseModel):
    """Answer of ``GET /lers/{ler_id}`` (and ``PUT``): an LER's definition and build status."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "ler_id": "ward-1",
                    "source": "runtime",
                    "definition": {
                        "access_point": "ap-wall",
                        "regions": [{"kind": "rectangle", "x": [2000, 2200], "y": [0, 200]}],
                        "sampling_step": 5.0,
                        "threshold_db": -80.0,
                    },
                    "fingerprint": "3f2a1b2c" * 8,
                    "status": "building",
                    "progress": 0.25,
                    "reason": "decompose",
                    "basis_version": None,
                    "updated_at": "2025-01-01T12:00:00.000000Z",
                }
            ]
        }
    )

    ler_id: str
    source: Literal["config", "runtime"] = Field(
        description="config: from the configuration file (read-only); runtime: PUT /lers/{ler_id}"
    )
    definition: dict[str, Any] = Field(
        description="the LER as in the configuration file's `lers` (docs/configuration.md), "
        "with the defaults filled in"
    )
    fingerprint: str = Field(description="the basis fingerprint the definition gives")
    status: Literal["building", "ready", "failed"] = Field(
        description="building: its basis is being built (`progress`); ready: its basis is "
        "current in the store and this worker serves it (the others within a poll); failed: "
        "`reason` says why"
    )
    progress: float = Field(ge=0, le=1, description="share of the build done, 0 to 1")
    reason: str = Field(description="why it failed, or what the build is doing")
    basis_version: str | None = Field(
        description="the basis version this worker serves for it (None: none yet); during "
        "the rebuild of a changed definition, the previous definition's"
    )
    updated_at: str | None = Field(
        description="when the definition or its build status last changed (runtime LERs)"
    )


class BuildInfo(BaseModel):
    """Who built a stored basis version."""

    host: str = Field(description="host name of the process that built it")
    pid: int = Field(description="its process id on that host")
    seconds: float = Field(description="build time (steering, decomposition, residual), seconds")


class BasisMetadata(BaseModel):
    """Answer of ``GET /ler/{ler_id}/basis`` as JSON."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "ler_id": "room-a",
                    "access_point": "ap-wall",
                    "unit": "wavelength",
                    "elements": 1000,
                    "samples": 10201,
                    "columns": 10201,
                    "rank": 152,
                    "radio": {
                        "propagation": "phase",
                        "element": {"pattern": "isotropic"},
                        "power_unit": "relative to MRT",
                        "band": None,
                    },
                    "power_scale": 1.0,
                    "threshold_db": -80.0,
                    "singular_values": [58.1, 57.9, 57.2],
                    "sigma_rel_threshold": 1e-10,
                    "residual": 3.1e-11,
                    "fingerprint": "9c1d...",
                    "version": "20250101T120000.000000Z-3f2a1b2c",
                    "created_at": "2025-01-01T12:00:00.000000Z",
                    "build_method": "randomized",
                    "build": {"host": "builder-1", "pid": 4242, "seconds": 2.1},
                    "metadata": {},
                    "matrices": ["B", "S", "singular_values", "elements", "points"],
                }
            ]
        }
    )

    ler_id: str
    access_point: str
    unit: str
    elements: int = Field(description="N")
    samples: int = Field(description="Q")
    columns: int = Field(description="M = F Q: the samples at each of the band's F frequencies")
    rank: int = Field(description="r, basis vectors kept")
    radio: RadioInfo
    power_scale: float = Field(
        description="the basis' reference power (its S is of steering vectors divided by its "
        "square root): 1 relative to MRT, or the W/m^2 MRT puts on the LER's most exposed sample"
    )
    threshold_db: float = Field(description="configured exposure limit, dB")
    singular_values: list[float] = Field(description="every singular value computed, decreasing")
    sigma_rel_threshold: float = Field(description="kept: sigma_j > this * sigma_1")
    residual: float = Field(description="max_q ||a_q - B S[:, q]||")
    fingerprint: str
    version: str
    created_at: str
    build_method: str
    build: BuildInfo | None = Field(
        description="who built this version (null for a version stored without it)"
    )
    metadata: dict[str, object] = Field(description="what the precompute stored with it")
    matrices: list[str] = Field(
        description="values of the `matrix` query parameter for Accept: application/x-npy"
    )
    calibration_floor_db: float | None = Field(
        None, description="as in GET /lers: the LER's calibration floor, dB (null without one)"
    )
    warnings: list[str] = Field(
        default_factory=list, description="a calibration floor above the LER's limit"
    )
