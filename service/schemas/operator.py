"""Answers of the operator's routes: the methods a server runs, a power map as JSON."""

from __future__ import annotations

from pydantic import BaseModel, Field

from service.schemas.precoder import PrecoderResponse


class MethodsResponse(BaseModel):
    """Answer of ``GET /methods``: the methods this server can run."""

    methods: list[str] = Field(description="methods of POST /precoder and the batch")
    default: str = Field(description="the method used when a request names none")
    heavy: list[str] = Field(
        description="methods run in the heavy-solver processes (seconds, not milliseconds)"
    )
    multiuser: list[str] = Field(description="methods of POST /precoder/multiuser")
    summaries: dict[str, str] = Field(description="what each method computes, one line")


class PatternResponse(BaseModel):
    """Answer of ``GET /ler/{ler_id}/pattern`` with ``Accept: application/json``."""

    ler_id: str
    method: str
    unit: str = Field(description="unit of every coordinate here: the LER's (wavelength or m)")
    user: list[float] = Field(description="the user position used, [x, y] or [x, y, z]")
    window: list[float] = Field(
        description="[x_min, x_max, y_min, y_max] of the grid points (pass it back as `window` "
        "for the same grid)"
    )
    extent: list[float] = Field(
        description="[x_min, x_max, y_min, y_max] of the grid's cells (half a step beyond the "
        "points): the map's axes limits in the PNG"
    )
    x: list[float] = Field(description="the nx grid x coordinates, increasing")
    y: list[float] = Field(description="the ny grid y coordinates, increasing")
    power_db: list[list[float]] = Field(
        description="ny rows of nx values: power_db[i][j] is P at (x[j], y[i]) on the "
        "horizontal slice through the user, dB relative to MRT, or dBW/m^2 with spherical "
        "propagation (>= -300)"
    )
    threshold_db: float = Field(description="the threshold the precoder was computed for, dB")
    z: float = Field(description="height of the slice drawn, in `unit` (the user's z, else 0)")
    frequency_hz: float | None = Field(
        description="the frequency the map is evaluated at, Hz: the carrier (with a band the "
        "limit is held over the whole band; the map shows the carrier); null for an access "
        "point without a frequency"
    )
    path: str = Field(description="how the map was evaluated: `fft` (exact FFT rows) or `direct`")
    map_ms: float = Field(description="time to evaluate the map, ms")
    precoder: PrecoderResponse = Field(description="the precoder drawn, as POST /precoder")
    warnings: list[str] = Field(description="the precoder's warnings and the map's")
