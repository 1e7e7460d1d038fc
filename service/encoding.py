"""How results leave the service: JSON (default), raw complex128, ``.npy``.

- JSON: :func:`precoder_json` builds the documented object; weights as
  ``{"re": [...], "im": [...]}``. Encoded with orjson (numpy arrays directly);
  the batch answer is streamed in pieces (:func:`batch_json`).
- ``Accept: application/octet-stream`` on the single-user endpoints: the body
  is the ``N`` weights as raw little-endian complex128 (16 bytes each: real
  then imaginary float64, in steering-vector order; numpy:
  ``np.frombuffer(body, "<c16")``), and the metadata is in ``X-Precoder-*``
  headers (:data:`BINARY_HEADERS`).
- ``Accept: application/octet-stream`` on ``POST /precoder/batch``: the
  framed form of :func:`batch_binary` (the JSON answer without the weights,
  then all weights as one raw ``U x N`` complex128 block).
- ``Accept: application/octet-stream`` on ``POST /precoder/multiuser``: the
  ``K x N`` weights as raw little-endian complex128, row ``k`` for user ``k``
  (:func:`multiuser_binary`), the metadata in ``X-Precoder-*`` headers
  (:data:`MULTIUSER_BINARY_HEADERS`; per-user figures as JSON arrays).
- ``Accept: application/x-npy`` on ``GET /ler/{ler_id}/basis``: one matrix
  as a ``.npy`` file (``numpy.load(io.BytesIO(body))``).
"""

from __future__ import annotations

import io
import json
from collections.abc import AsyncIterator, Mapping, Sequence
from typing import Any

import numpy as np
import orjson
from starlette.responses import Response, StreamingResponse

from service.engine import Computed, MultiuserComputed

JSON = "application/json"
OCTET_STREAM = "application/octet-stream"
NPY = "application/x-npy"

#: Headers of a binary precoder response, and what each holds.
BINARY_HEADERS: Mapping[str, str] = {
    "X-Precoder-Ler-Id": "the LER id",
    "X-Precoder-Method": "the method",
    "X-Precoder-Elements": "N, the number of complex128 values in the body",
    "X-Precoder-K": "DoSP's k (empty for other methods)",
    "X-Precoder-Rank": "basis rank r (empty for non-DoSP methods)",
    "X-Precoder-User-Power": "user power at the carrier, linear (relative to MRT, or W/m^2)",
    "X-Precoder-User-Power-Db": "user power at the carrier, dB",
    "X-Precoder-User-Power-Band-Db": "[min, max] of the user power over the band, dB, as JSON "
    "(empty without a band)",
    "X-Precoder-Max-Ler-Power-Db": "certified max LER power, dB",
    "X-Precoder-Threshold-Db": "threshold, dB",
    "X-Precoder-Basis-Version": "basis version",
    "X-Precoder-Compute-Ms": "solver compute time, ms",
    "X-Precoder-Scale": "factor the certificate applied to w; with hardware, the codes' common "
    "scale",
    "X-Precoder-Warnings": "the warnings, as a JSON array (ASCII)",
    "X-Precoder-Codes": "with hardware only: `uint32`: after the N weights the body holds N "
    "little-endian uint32 phase codes, then N uint32 gain codes (empty without hardware)",
    "X-Precoder-Max-Ler-Power-Hardware-Db": "with a calibration model only: the bound of the "
    "realised power on every LER sample at the hardware's confidence, dB (empty otherwise)",
}


def _q_values(accept: str) -> dict[str, float]:
    """Return ``{media range: q}`` of an Accept header (malformed q counts as 0)."""
    out: dict[str, float] = {}
    for part in accept.split(","):
        fields = [f.strip() for f in part.split(";")]
        media = fields[0].lower()
        if not media:
            continue
        q = 1.0
        for param in fields[1:]:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        out[media] = max(out.get(media, 0.0), q)
    return out


def prefers(accept: str | None, media_type: str) -> bool:
    """Return True if ``accept`` names ``media_type`` explicitly and ranks it above JSON.

    JSON stays the answer for a missing header, wildcards only (``*/*``) and
    ties with an explicit ``application/json``; an explicit media type beats
    a wildcard (RFC 9110 precedence).
    """
    if not accept or media_type not in accept.lower():
        return False
    q = _q_values(accept)
    wanted = q.get(media_type, 0.0)
    if wanted <= 0.0:
        return False
    json_q = q.get(JSON)
    return json_q is None or wanted > json_q


def preferred(accept: str | None, offered: Sequence[str]) -> str:
    """Return the type of ``offered`` that ``accept`` ranks highest; ties and no match: the first.

    A type named in the header takes its own q; one named only through a
    wildcard (``image/*``, ``*/*``) takes the wildcard's. ``offered[0]`` is the
    default: a missing header, one matching none of ``offered``, or a tie gives it.
    """
    if not accept:
        return offered[0]
    q = _q_values(accept)

    def rank(media_type: str) -> float:
        if media_type in q:
            return q[media_type]
        return q.get(media_type.split("/")[0] + "/*", q.get("*/*", 0.0))

    best = max(offered, key=rank)  # the first of equals
    return best if rank(best) > 0.0 else offered[0]


def json_response(content: Any, status_code: int = 200) -> Response:
    """Return ``content`` as a JSON response (orjson; numpy arrays allowed)."""
    body = orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)
    return Response(body, status_code=status_code, media_type=JSON)


def precoder_json(result: Computed, weights: bool = True) -> dict[str, Any]:
    """Return the precoder object (docs/api.md) of ``result`` (without ``weights`` if False)."""
    p = result.precoder
    w = p.weights
    # One dict, no merges: a batch makes hundreds of these on the event loop.
    item: dict[str, Any] = {"ler_id": result.served.site.ler_id, "method": p.method}
    if weights:
        item["weights"] = {"re": np.ascontiguousarray(w.real), "im": np.ascontiguousarray(w.imag)}
    item.update(
        k=p.k,
        rank=p.rank,
        user_power=result.user_power,
        user_power_db=result.user_power_db,
        user_power_band_db=result.user_power_band_db,
        max_ler_power_db=result.max_ler_power_db,
        threshold_db=result.threshold_db,
        basis_version=result.served.version,
        compute_ms=result.compute_ms,
        warnings=list(result.warnings),
        elements=w.shape[0],
        scale=p.scale,
        details=dict(p.details),
    )
    if p.codes is not None:
        item.update(_hardware_json(result))
    return item


def _hardware_json(result: Computed) -> dict[str, Any]:
    """Return the fields of an answer for a radio with hardware (docs/hardware.md)."""
    p = result.precoder
    assert p.codes is not None
    item: dict[str, Any] = {"codes": {"phase": p.codes.phase, "gain": p.codes.gain}}
    if p.max_ler_power_hardware is not None:
        item["max_ler_power_hardware_db"] = result.max_ler_power_hardware_db
        item["calibration_floor_db"] = result.calibration_floor_db
    return item


def _answer_headers(result: Computed | MultiuserComputed) -> dict[str, str]:
    """Return the ``X-Precoder-*`` headers every binary precoder answer carries."""
    return {
        "X-Precoder-Ler-Id": result.served.site.ler_id,
        "X-Precoder-Method": result.precoder.method,
        "X-Precoder-Threshold-Db": repr(result.threshold_db),
        "X-Precoder-Basis-Version": result.served.version,
        "X-Precoder-Compute-Ms": repr(result.compute_ms),
        "X-Precoder-Scale": repr(result.precoder.scale),
        "X-Precoder-Warnings": json.dumps(list(result.warnings), ensure_ascii=True),
    }


def precoder_binary(result: Computed) -> Response:
    """Return ``result`` as raw little-endian complex128 weights, metadata in headers."""
    p = result.precoder
    headers = {
        "X-Precoder-Elements": str(p.weights.shape[0]),
        "X-Precoder-K": "" if p.k is None else str(p.k),
        "X-Precoder-Rank": "" if p.rank is None else str(p.rank),
        "X-Precoder-User-Power": repr(result.user_power),
        "X-Precoder-User-Power-Db": repr(result.user_power_db),
        "X-Precoder-User-Power-Band-Db": (
            "" if result.user_power_band_db is None else json.dumps(result.user_power_band_db)
        ),
        "X-Precoder-Max-Ler-Power-Db": repr(result.max_ler_power_db),
        **_answer_headers(result),
        "X-Precoder-Codes": "" if p.codes is None else "uint32",
        "X-Precoder-Max-Ler-Power-Hardware-Db": (
            "" if p.max_ler_power_hardware is None else repr(result.max_ler_power_hardware_db)
        ),
    }
    body = np.ascontiguousarray(p.weights, dtype="<c16").tobytes()
    if p.codes is not None:
        body += np.asarray(p.codes.phase, dtype="<u4").tobytes()
        body += np.asarray(p.codes.gain, dtype="<u4").tobytes()
    return Response(body, media_type=OCTET_STREAM, headers=headers)


#: Describes the framed binary batch answer (OpenAPI and the docstring below).
BATCH_BINARY_DESCRIPTION = (
    "With `Accept: application/octet-stream`: bytes 0-7 hold L, a little-endian uint64; the "
    "next L bytes are the JSON answer without the `weights` of each result (space-padded so "
    "that 8 + L is a multiple of 16); the rest is the U x N weights as raw little-endian "
    "complex128, row u for user u, in steering-vector order. numpy: `L = int.from_bytes(body[:8], "
    "'little'); meta = json.loads(body[8:8 + L]); W = np.frombuffer(body, '<c16', offset=8 + "
    "L).reshape(len(meta['results']), meta['elements'])`. 40 % of the JSON's size, and no "
    "float formatting or parsing on either side."
)


#: Results encoded per piece of a streamed JSON batch answer.
_JSON_PIECE = 50


def batch_json(summary: Mapping[str, Any], results: list[Computed]) -> Response:
    """Return the JSON batch answer: ``summary`` plus one precoder object per result.

    Streamed (chunked transfer encoding) in pieces of :data:`_JSON_PIECE`
    results, encoded on the event loop: sending a piece overlaps encoding the
    next (a batch of the paper's array is tens of megabytes), and other
    requests are served between pieces.
    """
    # The summary with an empty "results" last, cut before its "[]}": ends with '"results":['.
    head = orjson.dumps({**summary, "results": []}, option=orjson.OPT_SERIALIZE_NUMPY)[:-2]

    async def pieces() -> AsyncIterator[bytes]:
        yield head
        for start in range(0, len(results), _JSON_PIECE):
            encoded = orjson.dumps(
                [precoder_json(r) for r in results[start : start + _JSON_PIECE]],
                option=orjson.OPT_SERIALIZE_NUMPY,
            )
            yield (b"," if start else b"") + encoded[1:-1]
        yield b"]}"

    return StreamingResponse(pieces(), media_type=JSON)


def batch_binary(summary: Mapping[str, Any], results: list[Computed]) -> Response:
    """Return the framed binary batch answer (see :data:`BATCH_BINARY_DESCRIPTION`)."""
    described = [precoder_json(result, weights=False) for result in results]
    n = int(results[0].precoder.weights.shape[0]) if results else 0
    meta = orjson.dumps(
        {**summary, "elements": n, "results": described}, option=orjson.OPT_SERIALIZE_NUMPY
    )
    meta += b" " * (-(8 + len(meta)) % 16)
    # One buffer, written in place: the weights are copied once, straight into the body.
    body = bytearray(8 + len(meta) + 16 * n * len(results))
    body[:8] = len(meta).to_bytes(8, "little")
    body[8 : 8 + len(meta)] = meta
    weights = np.frombuffer(body, dtype="<c16", offset=8 + len(meta)).reshape(len(results), n)
    for row, result in zip(weights, results, strict=True):
        row[:] = result.precoder.weights
    return Response(
        memoryview(body), media_type=OCTET_STREAM, headers={"X-Precoder-Format": "batch-v1"}
    )


def npy_response(array: np.ndarray, filename: str) -> Response:
    """Return ``array`` as a ``.npy`` file."""
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return Response(
        buffer.getvalue(),
        media_type=NPY,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


#: Headers of a binary multi-user answer, and what each holds.
MULTIUSER_BINARY_HEADERS: Mapping[str, str] = {
    "X-Precoder-Ler-Id": "the LER id",
    "X-Precoder-Method": "the method",
    "X-Precoder-Users": "K, the number of rows (streams) in the body",
    "X-Precoder-Elements": "N, the number of complex128 values in each row",
    "X-Precoder-K": "the common truncation k (empty for methods without one)",
    "X-Precoder-Rank": "basis rank r (empty for methods without a truncation)",
    "X-Precoder-Served": "whether each user got a stream, a JSON array",
    "X-Precoder-User-Power": "each user's power, linear, a JSON array",
    "X-Precoder-User-Power-Db": "each user's power, dB, a JSON array",
    "X-Precoder-Interference-Db": "the interference each user receives, dB, a JSON array",
    "X-Precoder-Max-Ler-Power-Db": "certified max summed LER power, dB",
    "X-Precoder-Threshold-Db": "threshold, dB",
    "X-Precoder-Total-Power": "sum_k ||w_k||^2",
    "X-Precoder-Basis-Version": "basis version",
    "X-Precoder-Compute-Ms": "solver compute time, ms",
    "X-Precoder-Scale": "factor the certificate applied to every stream",
    "X-Precoder-Warnings": "the warnings, as a JSON array (ASCII)",
}


def multiuser_json(result: MultiuserComputed) -> dict[str, Any]:
    """Return the multi-user answer object of ``result`` (openapi.yaml, MultiuserResponse)."""
    p = result.precoder
    w = p.weights
    return {
        "ler_id": result.served.site.ler_id,
        "method": p.method,
        "weights": [
            {"re": np.ascontiguousarray(row.real), "im": np.ascontiguousarray(row.imag)}
            for row in w
        ],
        "user_power": result.user_power,
        "user_power_db": result.user_power_db,
        "interference_db": result.interference_db,
        "max_ler_power_db": result.max_ler_power_db,
        "threshold_db": result.threshold_db,
        "basis_version": result.served.version,
        "compute_ms": result.compute_ms,
        "warnings": list(result.warnings),
        "served": list(p.served),
        "k": p.k,
        "rank": p.rank,
        "users": int(w.shape[0]),
        "elements": int(w.shape[1]),
        "total_power": p.total_power,
        "scale": p.scale,
        "details": dict(p.details),
    }


def multiuser_binary(result: MultiuserComputed) -> Response:
    """Return ``result`` as raw little-endian complex128 rows (K x N), metadata in headers."""
    p = result.precoder
    headers = {
        "X-Precoder-Users": str(p.weights.shape[0]),
        "X-Precoder-Elements": str(p.weights.shape[1]),
        "X-Precoder-K": "" if p.k is None else str(p.k),
        "X-Precoder-Rank": "" if p.rank is None else str(p.rank),
        "X-Precoder-Served": json.dumps(list(p.served)),
        "X-Precoder-User-Power": json.dumps(result.user_power.tolist()),
        "X-Precoder-User-Power-Db": json.dumps(result.user_power_db),
        "X-Precoder-Interference-Db": json.dumps(result.interference_db),
        "X-Precoder-Max-Ler-Power-Db": repr(result.max_ler_power_db),
        "X-Precoder-Total-Power": repr(p.total_power),
        **_answer_headers(result),
    }
    body = np.ascontiguousarray(p.weights, dtype="<c16").tobytes()
    return Response(body, media_type=OCTET_STREAM, headers=headers)
