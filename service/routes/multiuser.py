"""``POST /precoder/multiuser``: K users served at once, the summed exposure under the limit."""

from __future__ import annotations

from typing import Any

from fastapi import Request
from starlette.responses import Response

from service.deps import EngineDep
from service.encoding import (
    MULTIUSER_BINARY_HEADERS,
    OCTET_STREAM,
    json_response,
    multiuser_binary,
    multiuser_json,
    prefers,
)
from service.routes.common import AUTH, errors, protected_router
from service.schemas import MultiuserRequest, MultiuserResponse

_MULTIUSER_200: dict[str, Any] = {
    "description": "The certified streams, one per user. JSON by default; with `Accept: "
    "application/octet-stream`, the K x N weights as raw little-endian complex128 (16 bytes "
    "each: real then imaginary float64), row k for user k in the order of `users`, each row "
    "in steering-vector order (numpy: `np.frombuffer(body, '<c16').reshape(K, N)` with K and "
    "N from X-Precoder-Users and X-Precoder-Elements), the metadata in the X-Precoder-* "
    "headers.",
    "content": {OCTET_STREAM: {"schema": {"type": "string", "format": "binary"}}},
    "headers": {
        name: {"description": f"(binary answer only) {text}", "schema": {"type": "string"}}
        for name, text in MULTIUSER_BINARY_HEADERS.items()
    },
}


router = protected_router(tags=["precoder"])


@router.post(
    "/precoder/multiuser",
    response_model=MultiuserResponse,
    responses={200: _MULTIUSER_200, **errors(*AUTH, 404, 409, 413, 422, 503)},
    summary="Precoders for K users served at once, the summed exposure under the limit",
    operation_id="post_precoder_multiuser",
    tags=["precoder"],
)
async def post_precoder_multiuser(
    body: MultiuserRequest, engine: EngineDep, request: Request
) -> Response:
    """Return one certified stream per user, all served at once by the LER's access point.

    `users` are in the LER's access-point unit, 2 to PRECODER_MAX_USERS (default 16) of
    them, no two at the same position. The streams add in power: the summed power of all
    streams on every LER sample stays at or below the threshold, and the total transmit
    power `sum_k ||w_k||^2` at or below 1. `dosp-zf` (default) cancels the interference
    (each user's `interference_db` at least 60 dB below its `user_power_db`) and gives
    every served user the same power, the largest it can; `dosp-rzf` trades interference
    (down to `min_sir_db` below each user's power) for power. A user that cannot be served
    (inside the LER, in its shadow, inseparable from another) gets a zero stream and a
    warning; the others are served.
    """
    result = await engine.multiuser(
        body.ler_id, body.users, body.threshold_db, body.method, body.min_sir_db
    )
    if prefers(request.headers.get("accept"), OCTET_STREAM):
        return multiuser_binary(result)
    return json_response(multiuser_json(result))
