"""The framed binary answer of POST /precoder/batch equals its JSON answer."""

from __future__ import annotations

import json

import numpy as np

from tests.service.test_app import USER, client  # noqa: F401 - the module's client fixture


def decode(body: bytes) -> tuple[dict, np.ndarray]:
    """Decode the batch-v1 framing exactly as the OpenAPI description tells a client to."""
    length = int.from_bytes(body[:8], "little")
    meta = json.loads(body[8 : 8 + length])
    weights = np.frombuffer(body, "<c16", offset=8 + length).reshape(
        len(meta["results"]), meta["elements"]
    )
    return meta, weights


def test_binary_batch_carries_the_json_answer_bit_for_bit(client):  # noqa: F811
    request = {"ler_id": "box", "users": [USER, [10.0, 30.0], [50.0, 10.0]], "threshold_db": -45}
    as_json = client.post("/precoder/batch", json=request).json()
    binary = client.post(
        "/precoder/batch", json=request, headers={"Accept": "application/octet-stream"}
    )
    assert binary.status_code == 200, binary.text
    assert binary.headers["content-type"] == "application/octet-stream"
    assert binary.headers["x-precoder-format"] == "batch-v1"
    meta, weights = decode(binary.content)
    assert (8 + int.from_bytes(binary.content[:8], "little")) % 16 == 0
    assert (
        len(binary.content)
        == 8 + int.from_bytes(binary.content[:8], "little") + 3 * 16 * meta["elements"]
    )
    assert meta["ler_id"] == "box"
    for row, result, described in zip(weights, as_json["results"], meta["results"], strict=True):
        np.testing.assert_array_equal(row.real, result["weights"]["re"])
        np.testing.assert_array_equal(row.imag, result["weights"]["im"])
        assert "weights" not in described
        timing = {"weights", "compute_ms"}  # compute_ms is measured anew by each request
        assert {k: v for k, v in described.items() if k not in timing} == {
            k: v for k, v in result.items() if k not in timing
        }
