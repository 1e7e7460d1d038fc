"""The pieces every request and answer of the HTTP API shares (docs/api.md).

Requests are validated strictly: numbers must be finite JSON numbers (no
NaN, Infinity, strings or booleans), positions are ``[x, y]`` or ``[x, y, z]``
in the LER's access-point unit, unknown fields are refused (a misspelt
``threshold_db`` must not silently fall back to a looser default).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict

from nearfield.solvers import METHODS as SOLVER_METHODS

#: The single-user methods of the API: the solver registry's names, in its order.
METHODS: tuple[str, ...] = tuple(SOLVER_METHODS)
Method = Literal[METHODS]  # type: ignore[valid-type]

#: Largest coordinate magnitude accepted, in the AP's unit.
MAX_ABS_COORDINATE = 1e7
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


class StrictBody(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class Weights(BaseModel):
    """The paper's ``w`` (not its conjugate), ``||w|| <= 1``: real and imaginary parts."""

    re: list[float] = Field(description="real parts, N floats, in steering-vector order")
    im: list[float] = Field(description="imaginary parts, N floats")


LerStatus = Literal["ready", "not_built", "stale", "unavailable"]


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
