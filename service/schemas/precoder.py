"""Requests and answers of the precoder routes: one user, a batch, K users at once.

The precoder answers are encoded by :mod:`service.encoding` straight from the
solver's result; the response models here document their shape.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, create_model

from nearfield.solvers import MULTIUSER_METHODS as SOLVER_MULTIUSER_METHODS
from service.schemas.common import LerId, Method, Position, StrictBody, ThresholdDb, Weights

PRECODER_REQUEST_EXAMPLE = {
    "ler_id": "room-a",
    "user": [2200, -200],
    "threshold_db": -85,
    "method": "dosp",
}


class PrecoderRequest(StrictBody):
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


class BatchRequest(StrictBody):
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


class CodesModel(BaseModel):
    """What a radio with hardware is programmed with (docs/hardware.md)."""

    phase: list[int] = Field(
        description="each element's phase code p_n, 0 .. 2**phase_bits - 1: phase 2 pi p_n / "
        "2**phase_bits"
    )
    gain: list[int] = Field(
        description="each element's attenuation code a_n: gain 10**(-step_db a_n / 20) (all 0 "
        "for `gain: fixed`)"
    )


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
        "< 1: scaled down to meet the threshold); with hardware, the codes' common scale"
    )
    details: dict[str, float | int | str] = Field(
        description="solver-specific figures; `auto`: `chosen` (`dosp`, `rzf` or `refined`), "
        "`gap_db_bound` (dB: how far below the best possible user power the answer can be), "
        "`upper_bound_db`, each candidate's `*_power_db`, `stopped`, `elapsed_ms`; with "
        "hardware: `design_margin_db` (how far below the threshold the ideal answer was "
        "designed), `backoff_db` (the scale's back-off, if any)"
    )
    codes: CodesModel | None = Field(
        None,
        description="only for an access point with `hardware`: the codes the radio is "
        "programmed with; `weights` is exactly scale * g_n * exp(j 2 pi p_n / 2**phase_bits) "
        "and `scale` is their common real scale",
    )
    max_ler_power_hardware_db: float | None = Field(
        None,
        description="only with a `hardware.calibration` model: a bound of the realised power "
        "on every LER sample at once that holds with probability >= `hardware.confidence` "
        "over the calibration errors, dB; this bound stays <= `threshold_db`",
    )
    calibration_floor_db: float | None = Field(
        None,
        description="only with a calibration model: the lowest such bound any full-power "
        "weights reach on this LER, dB (above the threshold, the answer is backed off)",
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


#: The multi-user methods of the API: the multi-user registry's names, in its order.
MULTIUSER_METHODS: tuple[str, ...] = tuple(SOLVER_MULTIUSER_METHODS)
MultiuserMethod = Literal[MULTIUSER_METHODS]  # type: ignore[valid-type]

MULTIUSER_REQUEST_EXAMPLE = {
    "ler_id": "room-a",
    "users": [[2200, -200], [1500, 800]],
    "threshold_db": -80,
    "method": "dosp-zf",
}


class MultiuserRequest(StrictBody):
    """Body of ``POST /precoder/multiuser``: K users of one LER, one stream each."""

    model_config = ConfigDict(json_schema_extra={"examples": [MULTIUSER_REQUEST_EXAMPLE]})

    ler_id: LerId
    users: list[Position] = Field(
        min_length=2,
        description="user positions, each [x, y] in the LER's access-point unit; at least 2, at "
        "most PRECODER_MAX_USERS (default 16; 422 `too_many_users` above), no two at the same "
        "position (422 `duplicate_users`)",
    )
    threshold_db: ThresholdDb | None = None
    method: MultiuserMethod | None = Field(
        None,
        description="`dosp-zf` (default): zero-forcing among the users in the complement of "
        "the LER's dominant subspace, interference cancelled; `dosp-rzf`: regularised, the "
        "interference allowed up to `min_sir_db` below each user's power for more power when "
        "users are close together",
    )
    min_sir_db: Annotated[float, Strict()] | None = Field(
        None,
        ge=0.0,
        le=200.0,
        description="`dosp-rzf` only (with another method: 422): the least ratio of each "
        "user's power to the interference it receives, dB; default 20",
    )


class MultiuserResponse(BaseModel):
    """The certified streams of K users served at once.

    The streams add in power: the summed power ``sum_k |w_k^H a(r_q)|^2`` on
    every LER sample is at or below the threshold (certified from the returned
    weights, as for one user); ``sum_k ||w_k||^2 <= 1``. A user that cannot be
    served (inside the LER, in its shadow, inseparable from another user) gets
    a zero stream (`served` false) and a warning; the others are served.
    """

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "ler_id": "room-a",
                    "method": "dosp-zf",
                    "weights": [
                        {"re": [0.0123, -0.0311], "im": [0.029, 0.0052]},
                        {"re": [-0.0207, 0.0118], "im": [0.0144, -0.0263]},
                    ],
                    "user_power": [0.4961, 0.4961],
                    "user_power_db": [-3.044, -3.044],
                    "interference_db": [-300.0, -300.0],
                    "max_ler_power_db": -80.61,
                    "threshold_db": -80.0,
                    "basis_version": "20250101T120000.000000Z-3f2a1b2c",
                    "compute_ms": 1.1,
                    "warnings": [],
                    "served": [True, True],
                    "k": 133,
                    "rank": 152,
                    "users": 2,
                    "elements": 2,
                    "total_power": 1.0,
                    "scale": 1.0,
                    "details": {"limited_by": "transmit_power"},
                }
            ]
        }
    )

    ler_id: str
    method: str
    weights: list[Weights] = Field(description="w_k of each user, in the order of `users`")
    user_power: list[float] = Field(description="|w_k^H a(u_k)|^2 of each user, linear")
    user_power_db: list[float] = Field(description="each user's power, dB (-300: none)")
    interference_db: list[float] = Field(
        description="sum over j != k of |w_j^H a(u_k)|^2, dB: what the other streams deliver "
        "to user k (-300: none)"
    )
    max_ler_power_db: float = Field(
        description="certified max over the LER's samples of the summed power of all streams, dB"
    )
    threshold_db: float = Field(description="the threshold it was computed for, dB")
    basis_version: str = Field(description="version of the basis used, start to end")
    compute_ms: float = Field(
        description="solver compute time (steering vectors, solve, certificate), ms"
    )
    warnings: list[str] = Field(
        description="users not served and why, users inside the LER, weights scaled, ..."
    )
    served: list[bool] = Field(description="whether each user got a stream")
    k: int | None = Field(description="the common truncation of the DoSP methods")
    rank: int | None = Field(description="basis rank r")
    users: int = Field(description="K, the number of streams")
    elements: int = Field(description="N, the number of weights of each stream")
    total_power: float = Field(description="sum_k ||w_k||^2 (<= 1)")
    scale: float = Field(
        description="factor the exposure certificate applied to every stream (1: none)"
    )
    details: dict[str, float | int | str] = Field(description="solver-specific figures")
