"""Hostile input over real HTTP: a live ``python -m service`` refuses each with its fitting 4xx.

These extend ``test_app.py`` (whose TestClient cases cover the common bad bodies)
with what only a real server shows or what was not covered there: uvicorn's path
decoding, bodies and heads too large to buffer, wrong content types, odd
encodings, hostile numbers, unknown query parameters, API keys on every route.
Every refusal must be the documented error shape (docs/api.md), and the server must still
answer afterwards (checked when the module's server stops).
"""

from __future__ import annotations

import contextlib
import math
import select
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import orjson
import pytest

from precoder.store import open_store
from tests.conftest import PAPER_CONFIG
from tests.launch import ServerProcess
from tests.service.test_app import USER, assert_error
from tests.service.test_cli import run_service

#: A second user for the multi-user endpoint, away from USER and outside the LER.
OTHER_USER = [10.0, 30.0]
#: Generous bound for "answered quickly" (a refusal must not wait for 20 MB to arrive).
QUICKLY_S = 5.0
TWENTY_MB = 20 * 1024 * 1024
JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def server(tiny_config: Path, tiny_store: str) -> Iterator[ServerProcess]:
    """A live server on the small scenario, default limits; checked alive at the end."""
    with ServerProcess(tiny_config, tiny_store) as live:
        yield live
        assert live.process is not None
        assert live.process.poll() is None, "the server died:\n" + live.log_tail()
        assert httpx.get(f"{live.url}/healthz", timeout=10).status_code == 200


@pytest.fixture(scope="module")
def keyed_server(tiny_config: Path, tiny_store: str) -> Iterator[ServerProcess]:
    """A live server that needs an API key."""
    with ServerProcess(tiny_config, tiny_store, env={"PRECODER_API_KEYS": "key-one"}) as live:
        yield live


@pytest.fixture
def api(server: ServerProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=30) as client:
        yield client


def raw_exchange(port: int, head: bytes, body_chunks: Iterator[bytes] | None = None) -> tuple:
    """Send ``head`` then body chunks until the server answers; return what came back.

    Returns ``(status, response bytes, body bytes sent before the answer, seconds)``.
    The answer is read as soon as it is readable, so a server that refuses early
    is seen refusing early however much the client still meant to send.
    """
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    start = time.perf_counter()
    sent = 0
    answer = b""
    try:
        sock.sendall(head)
        body_chunks = body_chunks if body_chunks is not None else iter(())
        pending = next(body_chunks, None)
        while b"\r\n\r\n" not in answer:
            writable = [sock] if pending is not None else []
            readable, can_write, _ = select.select([sock], writable, [], 30)
            if readable:
                data = sock.recv(65536)
                if not data:
                    break
                answer += data
            elif can_write and pending is not None:
                try:
                    sock.sendall(pending)
                except (BrokenPipeError, ConnectionResetError):
                    pending = None
                    continue
                sent += len(pending)
                pending = next(body_chunks, None)
            elif not readable:
                break
        elapsed = time.perf_counter() - start
        answer = _read_body(sock, answer)
    finally:
        sock.close()
    status = int(answer.split(b" ", 2)[1]) if answer.startswith(b"HTTP/1.1 ") else None
    return status, answer, sent, elapsed


def _read_body(sock: socket.socket, answer: bytes) -> bytes:
    """Return ``answer`` completed up to its Content-Length (the connection may stay open)."""
    head, _, body = answer.partition(b"\r\n\r\n")
    length = 0
    for line in head.lower().split(b"\r\n"):
        if line.startswith(b"content-length:"):
            length = int(line.split(b":", 1)[1])
    sock.settimeout(5)
    try:
        while len(body) < length and (chunk := sock.recv(65536)):
            body += chunk
    except (ConnectionResetError, TimeoutError):
        pass
    return head + b"\r\n\r\n" + body


def error_of(answer: bytes) -> dict:
    """Return the parsed error of a raw HTTP answer (asserting its shape)."""
    head, _, body = answer.partition(b"\r\n\r\n")
    assert b"content-type: application/json" in head.lower(), head
    error = orjson.loads(body)
    assert set(error) == {"error"}
    assert set(error["error"]) == {"code", "message"}
    return error["error"]


# --- bodies ----------------------------------------------------------------------------

HOSTILE_BODIES = [
    # non-finite and overflowing numbers, in the places test_app.py does not try
    b'{"ler_id": "box", "users": [[1, 2], [NaN, 1]]}',
    b'{"ler_id": "box", "users": [[1, 2], [1, -Infinity]]}',
    b'{"ler_id": "box", "users": [[1e309, 0]]}',
    b'{"ler_id": "box", "users": [[1, 2]], "threshold_db": -Infinity}',
    b'{"ler_id": "box", "users": [[1, 2]], "threshold_db": NaN}',
    b'{"ler_id": "box", "user": [1, 2], "threshold_db": Infinity}',
    b'{"ler_id": "box", "user": [1e999999999, 2]}',
    b'{"ler_id": "box", "user": [1' + b"0" * 400 + b", 2]}",
    b'{"ler_id": "box", "user": [' + b"7" * 500_000 + b", 2]}",
    b'{"ler_id": "box", "user": ["NaN", 2]}',
    b'{"ler_id": "box", "user": ["Infinity", "1e309"]}',
    # nesting deeper than the parser's limit, at the top and inside a field
    b'{"a": ' * 100_000 + b"1" + b"}" * 100_000,
    b'{"ler_id": "box", "user": ' + b"[" * 5000 + b"]" * 5000 + b"}",
    # encodings
    b'\xef\xbb\xbf{"ler_id": "box", "user": [1, 2]}',
    b'{"ler_id": "\xff\xfe", "user": [1, 2]}',
    b'{"ler_id": "\\ud800", "user": [1, 2]}',
    '{"ler_id": "box", "user": [1, 2]}'.encode("utf-16"),
    # empty and scalar bodies
    b"",
    b"   \n\t ",
    b"null",
    b"true",
    b"5",
    # wrong types and shapes
    b'{"ler_id": ["box"], "user": [1, 2]}',
    b'{"ler_id": null, "user": [1, 2]}',
    b'{"ler_id": {"id": "box"}, "user": [1, 2]}',
    b'{"ler_id": "box", "users": {"0": [1, 2]}}',
    b'{"ler_id": "box", "users": [1, 2]}',
    b'{"ler_id": "box", "users": [[1, 2, 3, 4]]}',
    b'{"ler_id": "box", "users": "[[1, 2]]"}',
    b'{"ler_id": "box", "users": null}',
    b'{"ler_id": "box", "user": [1, 2], "method": "DOSP"}',
    b'{"ler_id": "box", "user": [1, 2], "method": "dosp "}',
    b'{"ler_id": "box", "user": [1, 2], "method": ["dosp"]}',
    b'{"ler_id": "box", "user": [1, 2], "weights": {"re": [1], "im": [0]}}',
    b'{"ler_id": "box", "user": [1, 2], "__proto__": {"threshold_db": 0}}',
]


@pytest.mark.parametrize(
    "path", ["/precoder", "/precoder/batch", "/precoder/optimal", "/precoder/multiuser"]
)
@pytest.mark.parametrize("raw", HOSTILE_BODIES, ids=lambda raw: repr(raw[:40]))
def test_hostile_bodies_are_refused_with_422(api, path, raw):
    response = api.post(path, content=raw, headers=JSON)
    assert_error(response, 422, "invalid_request")


def test_duplicate_keys_cannot_smuggle_a_looser_threshold(api):
    looser_last = b'{"ler_id": "box", "user": [30, -10], "threshold_db": -50, "threshold_db": -10}'
    assert_error(api.post("/precoder", content=looser_last, headers=JSON), 422,
                 "threshold_too_loose")  # fmt: skip
    stricter_last = (
        b'{"ler_id": "box", "user": [30, -10], "threshold_db": -10, "threshold_db": -50}'
    )
    answer = api.post("/precoder", content=stricter_last, headers=JSON)
    assert answer.status_code == 200
    assert answer.json()["threshold_db"] == -50.0  # the value served is the value checked


@pytest.mark.parametrize(
    "content_type",
    [
        None,
        "text/plain",
        "application/x-www-form-urlencoded",
        "multipart/form-data; boundary=xyz",
        "application/xml",
        "application/octet-stream",
    ],
)
@pytest.mark.parametrize(
    "path", ["/precoder", "/precoder/rzf", "/precoder/batch", "/precoder/multiuser"]
)
def test_a_body_not_sent_as_json_is_refused_saying_so(server, path, content_type):
    body = '{"ler_id": "box", "user": [30, -10], "users": [[30, -10]]}'
    headers = {"Content-Type": content_type} if content_type else {}
    response = httpx.post(f"{server.url}{path}", content=body, headers=headers, timeout=30)
    error = assert_error(response, 422, "invalid_request")["error"]
    assert "Content-Type: application/json" in error["message"]


@pytest.mark.parametrize("content_type", ["application/json; charset=utf-8", "application/x+json"])
def test_json_media_types_are_accepted(api, content_type):
    body = b'{"ler_id": "box", "user": [30, -10]}'
    assert api.post("/precoder", content=body, headers={"Content-Type": content_type}).is_success


@pytest.mark.parametrize(
    "path",
    ["/precoder", "/precoder/optimal", "/precoder/rzf", "/precoder/batch", "/precoder/multiuser"],
)
def test_an_empty_body_is_refused_on_every_post(api, path):
    assert_error(api.post(path, headers=JSON), 422, "invalid_request")
    assert_error(api.post(path), 422, "invalid_request")


def test_errors_stay_json_whatever_the_accept_header_asks(api):
    for accept in ("application/octet-stream", "application/x-npy", "text/html", "*/*"):
        headers = {**JSON, "Accept": accept}
        bad = api.post("/precoder", content=b"{", headers=headers)
        assert_error(bad, 422, "invalid_request")
        assert bad.headers["content-type"] == "application/json"


# --- sizes -----------------------------------------------------------------------------


def test_a_declared_20_mb_body_is_refused_before_it_is_sent(server):
    head = (
        f"POST /precoder/batch HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        f"Content-Length: {TWENTY_MB}\r\n\r\n"
    ).encode()
    status, answer, sent, elapsed = raw_exchange(server.port, head)  # no body sent at all
    assert status == 413
    assert sent == 0
    assert elapsed < QUICKLY_S
    error = error_of(answer)
    assert error["code"] == "body_too_large"
    assert "PRECODER_MAX_BODY_BYTES" in error["message"]


def test_a_chunked_20_mb_body_is_cut_off_at_the_limit(server):
    piece = b"[" + b"1," * 32767 + b"1"  # 64 kB of a never-ending array

    def chunks() -> Iterator[bytes]:
        for _ in range(TWENTY_MB // len(piece)):
            yield f"{len(piece):x}\r\n".encode() + piece + b"\r\n"

    head = (
        b"POST /precoder/batch HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Transfer-Encoding: chunked\r\n\r\n"
    )
    status, answer, sent, elapsed = raw_exchange(server.port, head, chunks())
    assert status == 413
    assert error_of(answer)["code"] == "body_too_large"
    assert sent < TWENTY_MB // 2  # answered long before the client was done
    assert elapsed < QUICKLY_S


def test_batch_size_limit_is_exact(api):
    full = api.post("/precoder/batch", json={"ler_id": "box", "users": [USER] * 1000})
    assert full.status_code == 200
    assert len(full.json()["results"]) == 1000
    body = assert_error(
        api.post("/precoder/batch", json={"ler_id": "box", "users": [USER] * 1001}),
        422,
        "batch_too_large",
    )
    assert "PRECODER_MAX_BATCH" in body["error"]["message"]
    huge = api.post("/precoder/batch", json={"ler_id": "box", "users": [USER] * 100_000})
    assert_error(huge, 413, "body_too_large")  # 1.3 MB: the body limit comes first


def test_a_configuration_too_large_for_memory_is_refused_at_start():
    result = run_service(
        "--config", str(PAPER_CONFIG), env={"PRECODER_MAX_STEERING_BYTES": str(100 * 1024**2)}
    )
    assert result.returncode == 2
    assert "N=1000 elements x Q=10201 samples" in result.stderr
    assert "467.0 MiB" in result.stderr  # the memory it would need
    assert "PRECODER_MAX_STEERING_BYTES" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_head_over_the_limit_is_431_even_streamed_slowly(server):
    small = raw_exchange(server.port, b"GET /lers HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"y" * 20_000
                         + b"\r\n\r\n")  # fmt: skip
    assert small[0] == 200
    big = raw_exchange(server.port, b"GET /lers HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"y" * 40_000
                       + b"\r\n\r\n")  # fmt: skip
    assert big[0] == 431
    error = error_of(big[1])
    assert error["code"] == "headers_too_large"
    assert "PRECODER_MAX_HEADER_BYTES" in error["message"]

    def endless_header() -> Iterator[bytes]:
        for _ in range(TWENTY_MB // 65536):
            yield b"y" * 65536

    head = b"GET /lers HTTP/1.1\r\nHost: x\r\nX-Pad: "
    status, answer, sent, elapsed = raw_exchange(server.port, head, endless_header())
    assert status == 431
    assert error_of(answer)["code"] == "headers_too_large"
    assert sent < TWENTY_MB // 2
    assert elapsed < QUICKLY_S


# --- paths and query -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("target", "code"),
    [
        ("/ler/../../etc/passwd/basis", "not_found"),
        ("/ler/..%2F..%2Fetc%2Fpasswd/basis", "not_found"),
        ("/ler/..%252F..%252Fetc%252Fpasswd/basis", "unknown_ler"),
        ("/ler/%2e%2e/basis", "unknown_ler"),
        ("/ler/box%00/basis", "unknown_ler"),
        ("/ler/%ff%fe/basis", "unknown_ler"),
        ("/ler/box%2Fbasis/basis", "not_found"),
        ("/ler/" + "x" * 10_000 + "/basis", "unknown_ler"),
        ("/ler/" + "x" * 30_000 + "/basis", "unknown_ler"),
    ],
    ids=lambda value: value[:40],
)
def test_hostile_basis_paths_are_404(server, target, code):
    status, answer, _sent, _elapsed = raw_exchange(
        server.port, f"GET {target} HTTP/1.1\r\nHost: x\r\n\r\n".encode()
    )
    assert status == 404
    error = error_of(answer)
    assert error["code"] == code
    assert len(error["message"]) < 300
    assert b"root:" not in answer


def test_a_basis_id_beyond_the_head_limit_is_431(server):
    target = "/ler/" + "x" * 100_000 + "/basis"
    status, answer, _sent, _elapsed = raw_exchange(
        server.port, f"GET {target} HTTP/1.1\r\nHost: x\r\n\r\n".encode()
    )
    assert status == 431
    assert error_of(answer)["code"] == "headers_too_large"


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("POST", "/precoder"),
        ("POST", "/precoder/batch"),
        ("POST", "/precoder/optimal"),
        ("POST", "/precoder/rzf"),
        ("POST", "/precoder/multiuser"),
        ("GET", "/ler/box/basis"),
        ("GET", "/lers"),
        ("GET", "/metrics"),
        ("GET", "/healthz"),
        ("GET", "/readyz"),
    ],
)
def test_unknown_query_parameters_are_refused(api, method, path):
    body: dict | None = None
    if method == "POST":
        body = {"ler_id": "box", "user": USER}
        if path == "/precoder/batch":
            body = {"ler_id": "box", "users": [USER]}
        elif path == "/precoder/multiuser":
            body = {"ler_id": "box", "users": [USER, OTHER_USER]}
    response = api.request(method, f"{path}?threshold_db=-100", json=body)
    error = assert_error(response, 422, "invalid_request")["error"]
    assert "'threshold_db'" in error["message"]


def test_declared_query_parameters_still_work(api):
    npy = api.get("/ler/box/basis?matrix=S", headers={"Accept": "application/x-npy"})
    assert npy.status_code == 200
    assert npy.headers["content-type"] == "application/x-npy"
    assert_error(api.get("/ler/box/basis?matrix=S&matrix=../../etc/passwd"), 422,
                 "invalid_request")  # fmt: skip


# --- API keys --------------------------------------------------------------------------

PROTECTED = [
    ("POST", "/precoder", {"ler_id": "box", "user": USER}),
    ("POST", "/precoder/optimal", {"ler_id": "box", "user": USER}),
    ("POST", "/precoder/rzf", {"ler_id": "box", "user": USER}),
    ("POST", "/precoder/batch", {"ler_id": "box", "users": [USER]}),
    ("POST", "/precoder/multiuser", {"ler_id": "box", "users": [USER, OTHER_USER]}),
    ("GET", "/ler/box/basis", None),
    ("GET", "/lers", None),
    ("GET", "/metrics", None),
]


@pytest.mark.parametrize(("method", "path", "body"), PROTECTED)
def test_every_protected_route_needs_the_right_key(keyed_server, method, path, body):
    url = f"{keyed_server.url}{path}"

    def call(headers: dict[str, str] | list[tuple[str, bytes]]) -> httpx.Response:
        return httpx.request(method, url, json=body, headers=headers, timeout=30)

    assert_error(call({}), 401, "missing_api_key")
    assert_error(call({"X-API-Key": ""}), 401, "missing_api_key")
    for wrong in ("key-two", "key-on", "key-one-", "KEY-ONE", "k" * 10_000):
        assert_error(call({"X-API-Key": wrong}), 403, "invalid_api_key")
    assert_error(call([("X-API-Key", "kéy-öne".encode("latin-1"))]), 403, "invalid_api_key")
    assert call({"X-API-Key": "key-one"}).status_code == 200


def test_the_key_is_checked_before_the_body_is_validated(keyed_server):
    url = f"{keyed_server.url}/precoder"
    no_key = httpx.post(url, json={"ler_id": "box", "user": [1, 2, 3, 4]}, timeout=30)
    assert_error(no_key, 401, "missing_api_key")
    keyed = httpx.post(
        url, json={"ler_id": "box", "user": [1, 2, 3, 4]}, headers={"X-API-Key": "key-one"}
    )
    assert_error(keyed, 422, "invalid_request")
    # Before the body is even parsed: no key, no word on its JSON either.
    for path, body in (("/precoder", b"{not json"), ("/lers/ward", b"\xff\xfe")):
        method = "PUT" if path.startswith("/lers") else "POST"
        raw = httpx.request(method, f"{keyed_server.url}{path}", content=body, headers=JSON)
        assert_error(raw, 401, "missing_api_key")
    assert httpx.get(f"{keyed_server.url}/healthz", timeout=30).status_code == 200


_CIRCLE = [
    [100.0 * math.cos(2 * math.pi * i / 1000), 100.0 * math.sin(2 * math.pi * i / 1000)]
    for i in range(1000)
]
_RECT = {"kind": "rectangle", "x": [40, 60], "y": [0, 20]}


@pytest.mark.parametrize(
    ("body", "key"),
    [
        ({"regions": [_RECT], "sampling_step": 5e-324}, "sampling_step"),
        ({"regions": [{**_RECT, "x": [-1e308, 1e308]}]}, "regions.0.x"),
        ({"regions": [{"kind": "box", "x": [40, 60], "y": [0, 20], "z": [-1e308, 1e308]}]},
         "regions.0.z"),
        ({"regions": [{"kind": "polygon", "points": [[0, 0], [1e200, 0], [0, 1e200]]}]},
         "regions.0.points"),
        ({"regions": [{**_RECT, "z": 1e308}]}, "regions.0.z"),
        ({"regions": [{"kind": "rectangle", "x": [0, 7000], "y": [0, 7000]}]}, "sampling_step"),
        ({"regions": [{"kind": "polygon", "points": _CIRCLE}], "sampling_step": 0.1},
         "regions.0"),
    ],
    ids=["tiny-step", "huge-x", "huge-z", "huge-polygon", "far-height", "many-points",
         "costly-polygon"],
)  # fmt: skip
def test_runtime_lers_too_large_or_overflowing_are_refused_at_once(api, body, key):
    definition = {"access_point": "ap-small", "sampling_step": 1, "threshold_db": -40, **body}
    start = time.perf_counter()
    answer = api.put("/lers/hostile", json=definition)
    elapsed = time.perf_counter() - start
    error = assert_error(answer, 422, "invalid_request")["error"]
    assert f"{key}" in error["message"]
    assert elapsed < 1.0, f"refused after {elapsed:.2f} s"


def test_runtime_lers_past_their_quotas_are_refused_naming_the_quota(
    tiny_config, tiny_store, tmp_path
):
    # 21 x 21 grid points at step 1 on a 20 x 20 rectangle (edges included): 441 columns each.
    url = str(tmp_path / "store")
    shutil.copytree(tiny_store, url)
    quotas = {"PRECODER_MAX_RUNTIME_LERS": "2", "PRECODER_MAX_RUNTIME_COLUMNS": "1000"}
    ward = {"access_point": "ap-small", "sampling_step": 1, "threshold_db": -40,
            "regions": [_RECT]}  # fmt: skip
    wider = {**ward, "regions": [{**_RECT, "x": [40, 80]}]}  # 41 x 21 = 861 columns
    with (
        ServerProcess(tiny_config, url, env=quotas) as live,
        httpx.Client(base_url=live.url, timeout=30) as api,
    ):
        assert api.put("/lers/ward-1", json=ward).status_code == 202
        assert api.put("/lers/ward-2", json=ward).status_code == 202
        start = time.perf_counter()
        third = api.put("/lers/ward-3", json=ward)
        elapsed = time.perf_counter() - start
        message = assert_error(third, 409, "quota_exceeded")["error"]["message"]
        assert "holds 2 runtime LERs" in message
        assert "PRECODER_MAX_RUNTIME_LERS" in message
        assert elapsed < 1.0, f"refused after {elapsed:.2f} s"
        assert api.get("/lers/ward-3").status_code == 404  # nothing of it was stored
        # A redefinition is no new LER; its columns replace its old ones: 441 + 861 > 1000.
        assert api.put("/lers/ward-1", json={**ward, "threshold_db": -45}).status_code == 202
        message = assert_error(api.put("/lers/ward-2", json=wider), 409, "quota_exceeded")["error"][
            "message"
        ]
        assert "861 constraint columns" in message
        assert "makes 1302" in message
        assert "PRECODER_MAX_RUNTIME_COLUMNS" in message
        assert api.get("/lers/ward-2").json()["definition"]["regions"] == [
            {"kind": "rectangle", "x": [40.0, 60.0], "y": [0.0, 20.0], "z": 0.0}
        ]  # the refused one changed nothing
        assert api.delete("/lers/ward-2").status_code == 204
        assert api.put("/lers/ward-3", json=ward).status_code == 202  # 441 + 441: fits


@pytest.fixture(scope="module")
def impatient_server(tiny_config: Path, tiny_store: str) -> Iterator[ServerProcess]:
    """A live server that gives a request's head, and its body, 1 s each; 4 connections."""
    env = {"PRECODER_READ_TIMEOUT_S": "1", "PRECODER_LIMIT_CONCURRENCY": "4"}
    with ServerProcess(tiny_config, tiny_store, env=env) as live:
        yield live


def _trickle(chunk: bytes, every_s: float, count: int) -> Iterator[bytes]:
    for _ in range(count):
        time.sleep(every_s)
        yield chunk


def test_a_head_or_body_sent_too_slowly_gets_408_and_the_connection_closed(impatient_server):
    port = impatient_server.port
    # A header byte every 0.2 s: under every size limit, never finished (slowloris).
    head = b"POST /precoder HTTP/1.1\r\nHost: x\r\nX-Slow: "
    status, answer, sent, elapsed = raw_exchange(port, head, _trickle(b"y", 0.2, 50))
    assert status == 408
    error = error_of(answer)
    assert error["code"] == "request_timeout"
    assert "PRECODER_READ_TIMEOUT_S" in error["message"]
    assert b"connection: close" in answer.lower()
    assert 0.9 <= elapsed < 1.0 + QUICKLY_S
    assert sent < 20
    # A body that stops halfway.
    body = orjson.dumps({"ler_id": "box", "user": USER})
    head = (
        f"POST /precoder HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(body)}\r\n\r\n"
    ).encode()
    status, answer, sent, elapsed = raw_exchange(port, head + body[:10], _trickle(b"", 3.0, 1))
    assert status == 408
    assert error_of(answer)["code"] == "request_timeout"
    assert "body did not arrive" in error_of(answer)["message"]
    assert 0.9 <= elapsed < 1.0 + QUICKLY_S
    # A connection that sends nothing is closed, without an answer.
    with socket.create_connection(("127.0.0.1", port), timeout=30) as idle:
        start = time.perf_counter()
        assert idle.recv(100) == b""
        # asyncio fires a timer up to its clock resolution early: 0.9, not 1.0.
        assert 0.9 <= time.perf_counter() - start < 1.0 + QUICKLY_S
    # Requests sent at a normal pace, on one kept-alive connection, are served.
    with httpx.Client(base_url=impatient_server.url, timeout=30) as client:
        for _ in range(3):
            assert client.post("/precoder", json={"ler_id": "box", "user": USER}).status_code == 200
            time.sleep(0.6)


def test_connections_past_the_limit_are_shed_with_503_until_the_idle_ones_are_closed(
    impatient_server,
):
    port = impatient_server.port
    idle = [socket.create_connection(("127.0.0.1", port), timeout=30) for _ in range(4)]
    try:
        status, answer, _, elapsed = raw_exchange(port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        assert status == 503
        assert error_of(answer)["code"] == "server_overloaded"
        assert "PRECODER_LIMIT_CONCURRENCY" in error_of(answer)["message"]
        assert b"retry-after: 1" in answer.lower()
        assert elapsed < QUICKLY_S
        # The idle connections are closed at the read timeout; the server is whole again.
        for sock in idle:
            assert sock.recv(100) == b""
    finally:
        for sock in idle:
            sock.close()
    time.sleep(0.2)
    assert httpx.get(f"{impatient_server.url}/healthz", timeout=30).status_code == 200


@pytest.mark.parametrize("kind", ["file", "redis"])
def test_put_and_delete_interleaved_leave_no_status_behind(kind, tiny_config, tiny_store,
                                                           tmp_path):  # fmt: skip
    import random
    import threading

    from tests.faults import shared_redis_prefix

    with contextlib.ExitStack() as stack:
        if kind == "file":
            url = str(tmp_path / "store")
            shutil.copytree(tiny_store, url)
        else:
            url, _client = stack.enter_context(shared_redis_prefix("test-interleave"))
            stored = open_store(tiny_store).get("box")
            open_store(url).put("box", stored.basis, stored.info.metadata)
        live = stack.enter_context(ServerProcess(tiny_config, url, workers=2))
        ids = [f"ward-{i}" for i in range(4)]
        answers: list[int] = []
        lock = threading.Lock()

        def churn(seed: int) -> None:
            rng = random.Random(seed)
            with httpx.Client(base_url=live.url, timeout=30) as api:
                for step in range(25):
                    ler_id = rng.choice(ids)
                    if rng.random() < 0.5:
                        y = rng.choice([0, 5, 10, 15])  # different bodies: new builds
                        body = {"access_point": "ap-small", "sampling_step": 2,
                                "threshold_db": -40,
                                "regions": [{"kind": "rectangle", "x": [40, 60],
                                             "y": [y, y + 20 + step % 3]}]}  # fmt: skip
                        status = api.put(f"/lers/{ler_id}", json=body).status_code
                    else:
                        status = api.delete(f"/lers/{ler_id}").status_code
                    with lock:
                        answers.append(status)
                    time.sleep(rng.uniform(0, 0.02))

        threads = [threading.Thread(target=churn, args=(seed,)) for seed in range(6)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert set(answers) <= {202, 204, 404}, sorted(set(answers))
        with httpx.Client(base_url=live.url, timeout=30) as api:
            for ler_id in ids:
                assert api.delete(f"/lers/{ler_id}").status_code in (204, 404)
        store = open_store(url)
        time.sleep(3.0)  # builds still running end, and find their LER deleted
        assert store.definitions() == {}
        for ler_id in ids:
            assert store.build_status(ler_id) is None, store.build_status(ler_id)
            assert store.current(ler_id) is None
            assert store.versions(ler_id) == []
        if kind == "file":
            assert not list((Path(url) / ".runtime").glob("*.status.json"))
        store.close()
