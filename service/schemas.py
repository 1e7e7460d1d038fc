"""Request and response bodies of the HTTP API (docs/api.md), with their OpenAPI examples.

Requests are validated strictly: numbers must be finite JSON numbers (no
NaN, Infinity, strings or booleans), positions are ``[x, y]`` or ``[x, y, z]``
in the LER's access-point unit, unknown fields are refused (a misspelt
``threshold_db`` must not silently fall back to a looser default).

The precoder responses are encoded by :mod:`service.encoding` straight from
the solver's result; the response models here document their shape.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, create_model

from nearfield.solvers import SOLVERS

#: Methods of the API. Each is dispatched through ``nearfield.solvers.SOLVERS``;
#: one that is not registered (yet) answers 501.
#: The single-user methods of the API: the solver registry's names, in its order.
METHODS: tuple[str, ...] = tuple(SOLVERS)
Method = Literal[METHODS]  # type: ignore[valid-type]

#: Largest coordinate magnitude accepted, in the AP's unit.
MAX_ABS_COORDINATE = 1e9
#: Lowest threshold accepted, dB (the API's power floor).
MIN_THRESHOLD_DB = -300.0

Coordinate = Annotated[
    float,
    Strict(),
    Field(
        ge=-MAX_ABS_COORDINATE,
        le=MAX_ABS_COORDINATE,
        description="a coordinate in the access point's unit (wavelength or m)",
    ),
]
Position = Annotated[
    list[Coordinate],
    Field(
        min_length=2,
        max_length=3,
        description="[x, y] or [x, y, z] in the access point's unit (the LER's `unit` in GET "
        "/lers); [x, y] means z = 0",
    ),
]
#: Highest threshold accepted, dB (an absolute limit of 1 GW/m^2; relative ones are <= 0).
MAX_THRESHOLD_DB = 90.0

ThresholdDb = Annotated[
    float,
    Strict(),
    Field(
        ge=MIN_THRESHOLD_DB,
        le=MAX_THRESHOLD_DB,
        description="exposure limit in dB: relative to MRT, or to 1 W/m^2 for an LER whose "
        "access point uses spherical propagation (`power_unit` in GET /lers); default the "
        "LER's, which it may only make stricter (lower): a value above the LER's "
        "`threshold_db` (GET /lers) is refused with 422 `threshold_too_loose`, the one value "
        "this schema allows that the server refuses",
    ),
]
LerId = Annotated[str, Strict(), Field(description="an LER id of the configuration")]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


PRECODER_REQUEST_EXAMPLE = {
    "ler_id": "room-a",
    "user": [2200, -200],
    "threshold_db": -85,
    "method": "dosp",
}


class PrecoderRequest(_Request):
    """Body of ``POST /precoder`` (and of ``/precoder/optimal``, ``/precoder/rzf``)."""

    model_config = ConfigDict(json_schema_extra={"examples": [PRECODER_REQUEST_EXAMPLE]})

    ler_id: LerId
    user: Position
    threshold_db: ThresholdDb | None = None
    method: Method | None = Field(
        None,
        description="solver; default `dosp` (on /precoder/optimal and /precoder/rzf the path "
        "implies it, and a different value here is refused)",
    )


def implied_method_request(method: str) -> type[PrecoderRequest]:
    """Return the body model of ``POST /precoder/<method>``: ``method`` omitted or equal to it."""
    example = {k: v for k, v in PRECODER_REQUEST_EXAMPLE.items() if k != "method"}
    model = create_model(
        f"{method.replace('-', '_').title()}PrecoderRequest",
        __base__=PrecoderRequest,
        __doc__=f"Body of ``POST /precoder/{method}``: as POST /precoder's, the method implied.",
        method=(
            Literal[method] | None,  # type: ignore[valid-type]
            Field(None, description=f"may be omitted; if given, must be `{method}`"),
        ),
    )
    model.model_config["json_schema_extra"] = {"examples": [example]}
    model.model_rebuild(force=True)
    return model


BATCH_REQUEST_EXAMPLE = {"ler_id": "room-a", "users": [[2200, -200], [1500, 800]]}


class BatchRequest(_Request):
    """Body of ``POST /precoder/batch``: many users of one LER."""

    model_config = ConfigDict(json_schema_extra={"examples": [BATCH_REQUEST_EXAMPLE]})

    ler_id: LerId
    users: list[Position] = Field(
        min_length=1,
        description="user positions, each [x, y] or [x, y, z]; at most PRECODER_MAX_BATCH "
        "(default 1000)",
    )
    threshold_db: ThresholdDb | None = None
    method: Method | None = Field(None, description="solver; default `dosp`")


class Weights(BaseModel):
    """The paper's ``w`` (not its conjugate), ``||w|| <= 1``: real and imaginary parts."""

    re: list[float] = Field(description="real parts, N floats, in steering-vector order")
    im: list[float] = Field(description="imaginary parts, N floats")


PRECODER_RESPONSE_EXAMPLE = {
    "ler_id": "room-a",
    "method": "dosp",
    "weights": {"re": [0.0123, -0.0311, 0.0275], "im": [0.029, 0.0052, -0.0187]},
    "k": 134,
    "rank": 152,
    "user_power": 0.98471,
    "user_power_db": -0.0668,
    "user_power_band_db": None,
    "max_ler_power_db": -88.49,
    "threshold_db": -80.0,
    "basis_version": "20250101T120000.000000Z-3f2a1b2c",
    "compute_ms": 0.41,
    "warnings": [],
    "elements": 3,
    "scale": 1.0,
    "details": {},
}


class PrecoderResponse(BaseModel):
    """A certified precoder: weights, powers, the basis version it was computed with.

    Every ``w`` is checked against the LER's sample points before it leaves: the
    power ``|w^H a(r_q)|^2`` on every sample is at or below the threshold. A
    solver's ``w`` that would exceed it is never returned: it is scaled down by
    ``sqrt(t / max)`` (direction kept; ``scale`` < 1 and a warning say by how
    much); non-finite weights are replaced by zeros (a warning says so).
    """

    model_config = ConfigDict(json_schema_extra={"examples": [PRECODER_RESPONSE_EXAMPLE]})

    ler_id: str
    method: str
    weights: Weights = Field(description="N values each (the example is abridged to 3)")
    k: int | None = Field(
        description="DoSP's basis vectors kept (null for other methods, and for `auto` unless it "
        "returned DoSP's answer)"
    )
    rank: int | None = Field(description="basis rank r (null where `k` is)")
    user_power: float = Field(
        description="|w^H a(r_user)|^2 at the carrier, linear: relative to MRT, or W/m^2 with "
        "spherical propagation"
    )
    user_power_db: float = Field(description="user power at the carrier, dB (same reference)")
    user_power_band_db: list[float] | None = Field(
        description="[min, max] of the user power over the access point's band, dB, evaluated "
        "on an even grid of frequencies (null without a band)"
    )
    max_ler_power_db: float = Field(
        description="certified max of |w^H a(r_q, f)|^2 over the LER's samples (and every "
        "frequency of the band, if any), dB (>= -300)"
    )
    threshold_db: float = Field(description="the threshold it was computed for, dB")
    basis_version: str = Field(description="version of the basis used, start to end")
    compute_ms: float = Field(
        description="solver compute time (steering vector, solve, certificate), ms"
    )
    warnings: list[str] = Field(
        description="user inside the LER, weights scaled to meet the threshold, invalid "
        "weights replaced by zeros, ..."
    )
    elements: int = Field(description="N, the number of weights")
    scale: float = Field(
        description="factor the exposure certificate applied to the solver's w (1: none; "
        "< 1: scaled down to meet the threshold)"
    )
    details: dict[str, float | int | str] = Field(
        description="solver-specific figures; `auto`: `chosen` (`dosp`, `rzf` or `refined`), "
        "`gap_db_bound` (dB: how far below the best possible user power the answer can be), "
        "`upper_bound_db`, each candidate's `*_power_db`, `stopped`, `elapsed_ms`"
    )


class BatchResponse(BaseModel):
    """Answer of ``POST /precoder/batch``: one result per user, in order."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "ler_id": "room-a",
                    "method": "dosp",
                    "basis_version": "20250101T120000.000000Z-3f2a1b2c",
                    "compute_ms": 0.9,
                    "results": [PRECODER_RESPONSE_EXAMPLE],
                }
            ]
        }
    )

    ler_id: str
    method: str
    basis_version: str
    compute_ms: float = Field(description="solver compute time of the whole batch, ms")
    results: list[PrecoderResponse]


LerStatus = Literal["ready", "not_built", "stale", "unavailable"]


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
    warnings: list[str] = Field(description="what is suspicious in the LER's configuration")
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


class Health(BaseModel):
    """Answer of ``GET /healthz``."""

    model_config = ConfigDict(json_schema_extra={"examples": [{"status": "ok"}]})

    status: Literal["ok"]


class Readiness(BaseModel):
    """Answer of ``GET /readyz`` (200 when ready, 503 otherwise, same shape)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"status": "ready", "store": "ok", "lers": {"room-a": "ready"}, "problems": []}
            ]
        }
    )

    status: Literal["ready", "not_ready"]
    store: Literal["ok", "unreachable"]
    lers: dict[str, LerStatus]
    problems: list[str]


class ErrorDetail(BaseModel):
    """The error itself: a stable machine code and a message a user can act on."""

    code: str = Field(description="e.g. unknown_ler, invalid_request, basis_not_built")
    message: str


class ErrorResponse(BaseModel):
    """Every error answer (docs/api.md, "Errors")."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "error": {
                        "code": "unknown_ler",
                        "message": "unknown LER 'room-z' (configured: room-a)",
                    }
                }
            ]
        }
    )

    error: ErrorDetail
