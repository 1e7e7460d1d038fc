"""The app through TestClient (real app, lifespan, store and solvers) on a small scenario."""

from __future__ import annotations

import asyncio
import io
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
import orjson
import pytest
import yaml
from fastapi.testclient import TestClient

from nearfield.decompose import build_basis
from nearfield.parallel import default_threads
from nearfield.solvers import auto
from nearfield.solvers.tiles import built_tiles
from nearfield.steering import steering_matrix
from precoder.config import LerSite, load_config, resolve_lers
from precoder.store import open_store
from service.app import create_app
from service.encoding import prefers
from service.schemas import METHODS
from service.settings import Settings
from tests.conftest import ROOT

USER = [30.0, -10.0]  # outside the box [40, 60] x [0, 20], in wavelengths


@contextmanager
def client_for(config: Path, store: str, **settings: object) -> Iterator[TestClient]:
    """Yield a TestClient of the app (lifespan run) with these settings."""
    app = create_app(Settings(config=config, store=store, **settings))
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client


@pytest.fixture(scope="module")
def client(tiny_config: Path, tiny_store: str) -> Iterator[TestClient]:
    with client_for(tiny_config, tiny_store, max_batch=5, max_body_bytes=4096) as c:
        yield c


def assert_error(response, status: int, code: str) -> dict:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"}
    assert set(body["error"]) == {"code", "message"}
    assert body["error"]["code"] == code, body
    assert body["error"]["message"]
    return body


def ler_power(site: LerSite, weights: dict) -> np.ndarray:
    """Return P(r_q) = |w^H a(r_q)|^2 on every LER sample, from first principles."""
    w = np.asarray(weights["re"]) + 1j * np.asarray(weights["im"])
    A = steering_matrix(site.array.positions_wl, site.points_wl)
    return np.abs(w.conj() @ A) ** 2


def test_precoder_is_certified_from_first_principles(client, tiny_site):
    response = client.post("/precoder", json={"ler_id": "box", "user": USER})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["method"] == "dosp"
    assert body["ler_id"] == "box"
    assert len(body["weights"]["re"]) == len(body["weights"]["im"]) == body["elements"] == 32
    power = ler_power(tiny_site, body["weights"])
    assert 10 * np.log10(power.max()) <= -40.0
    assert body["max_ler_power_db"] >= 10 * np.log10(power.max()) - 1e-6
    w = np.asarray(body["weights"]["re"]) + 1j * np.asarray(body["weights"]["im"])
    a_us = steering_matrix(tiny_site.array.positions_wl, [USER])[:, 0]
    assert body["user_power"] == pytest.approx(abs(np.vdot(w, a_us)) ** 2, rel=1e-9)
    assert np.linalg.norm(w) <= 1 + 1e-12
    assert body["threshold_db"] == -40.0
    assert body["warnings"] == []
    assert 0 < body["k"] <= body["rank"]


def test_stricter_threshold_is_met(client, tiny_site):
    response = client.post("/precoder", json={"ler_id": "box", "user": USER, "threshold_db": -60})
    body = response.json()
    assert response.status_code == 200
    assert body["threshold_db"] == -60
    assert 10 * np.log10(ler_power(tiny_site, body["weights"]).max()) <= -60.0


def test_binary_answer_holds_the_json_weights(client):
    body = {"ler_id": "box", "user": USER}
    as_json = client.post("/precoder", json=body).json()
    binary = client.post("/precoder", json=body, headers={"Accept": "application/octet-stream"})
    assert binary.status_code == 200
    assert binary.headers["content-type"] == "application/octet-stream"
    w = np.frombuffer(binary.content, dtype="<c16")
    assert w.shape == (32,)
    assert int(binary.headers["x-precoder-elements"]) == 32
    np.testing.assert_array_equal(w.real, as_json["weights"]["re"])
    np.testing.assert_array_equal(w.imag, as_json["weights"]["im"])
    assert float(binary.headers["x-precoder-user-power"]) == as_json["user_power"]
    assert int(binary.headers["x-precoder-k"]) == as_json["k"]
    assert binary.headers["x-precoder-basis-version"] == as_json["basis_version"]
    assert orjson.loads(binary.headers["x-precoder-warnings"]) == []


def test_batch_equals_single_requests_in_order(client):
    users = [USER, [10.0, 30.0], [50.0, 10.0]]
    batch = client.post("/precoder/batch", json={"ler_id": "box", "users": users})
    assert batch.status_code == 200, batch.text
    results = batch.json()["results"]
    assert len(results) == 3
    for user, result in zip(users, results, strict=True):
        single = client.post("/precoder", json={"ler_id": "box", "user": user}).json()
        np.testing.assert_allclose(result["weights"]["re"], single["weights"]["re"], atol=1e-12)
        assert result["k"] == single["k"]
        assert result["basis_version"] == single["basis_version"]
    assert results[2]["warnings"]
    assert "inside LER 'box'" in results[2]["warnings"][0]


def test_user_inside_the_ler_gets_a_valid_w_and_a_warning(client, tiny_site):
    response = client.post("/precoder", json={"ler_id": "box", "user": [50, 10]})
    body = response.json()
    assert response.status_code == 200
    assert any("inside LER 'box'" in w for w in body["warnings"])
    assert 10 * np.log10(max(ler_power(tiny_site, body["weights"]).max(), 1e-300)) <= -40.0


def test_a_user_on_the_array_is_warned_and_one_beside_it_is_not(client, tiny_site):
    # Within half a wavelength of an element: the point-source model does not hold there.
    elements = tiny_site.array.positions_wl
    end = elements[np.argmax(elements[:, 1])]  # the last element along the ULA's axis
    for offset, warned in (([0.3, 0.0], True), ([0.0, 0.4], True), ([0.0, 0.6], False)):
        user = [float(end[0] + offset[0]), float(end[1] + offset[1])]
        notes = client.post("/precoder", json={"ler_id": "box", "user": user}).json()["warnings"]
        on_array = [w for w in notes if "from an element, on the array" in w]
        assert bool(on_array) is warned, (user, notes)
        if warned:
            gap = float(np.min(np.linalg.norm(elements[:, :2] - np.asarray(user), axis=1)))
            assert f"the user is {gap:.3g} wavelengths from an element" in on_array[0]


@pytest.mark.parametrize("method", METHODS)
def test_every_method_of_the_api_answers_certified(client, tiny_site, method):
    response = client.post("/precoder", json={"ler_id": "box", "user": USER, "method": method})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["method"] == method
    assert 10 * np.log10(ler_power(tiny_site, body["weights"]).max()) <= -40.0 + 1e-9


@pytest.mark.parametrize("method", ["rzf", "optimal"])
def test_method_endpoints_imply_their_method(client, method):
    response = client.post(f"/precoder/{method}", json={"ler_id": "box", "user": USER})
    assert response.status_code == 200, response.text
    assert response.json()["method"] == method
    conflict = client.post(
        f"/precoder/{method}", json={"ler_id": "box", "user": USER, "method": "dosp"}
    )
    assert_error(conflict, 422, "invalid_request")


BAD_BODIES = [
    ('{"ler_id": "box", "user": [NaN, 1]}', "invalid_request"),
    ('{"ler_id": "box", "user": [Infinity, 1]}', "invalid_request"),
    ('{"ler_id": "box", "user": [-Infinity, 1]}', "invalid_request"),
    ('{"ler_id": "box", "user": [1e309, 1]}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "threshold_db": NaN}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "threshold_db": -1e309}', "invalid_request"),
    ("[" * 1500 + "]" * 1500, "invalid_request"),
    ("not json at all", "invalid_request"),
    ("", "invalid_request"),
    ("[]", "invalid_request"),
    ('"box"', "invalid_request"),
    ('{"ler_id": "box"}', "invalid_request"),
    ('{"ler_id": "box", "user": [1]}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2, 3, 4]}', "invalid_request"),
    ('{"ler_id": "box", "user": [[1, 2]]}', "invalid_request"),
    ('{"ler_id": "box", "user": {"x": 1, "y": 2}}', "invalid_request"),
    ('{"ler_id": "box", "user": ["1", 2]}', "invalid_request"),
    ('{"ler_id": "box", "user": [true, 2]}', "invalid_request"),
    ('{"ler_id": "box", "user": [null, 2]}', "invalid_request"),
    ('{"ler_id": "box", "user": [1e10, 2]}', "invalid_request"),
    ('{"ler_id": 5, "user": [1, 2]}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "threshold_db": "-50"}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "threshold_db": 91}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "threshold_db": -1000}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "threshold_db": -30}', "threshold_too_loose"),
    ('{"ler_id": "box", "user": [1, 2], "method": "magic"}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "method": 1}', "invalid_request"),
    ('{"ler_id": "box", "user": [1, 2], "threshhold_db": -90}', "invalid_request"),
]


@pytest.mark.parametrize(("raw", "code"), BAD_BODIES)
def test_bad_bodies_are_refused_with_422(client, raw, code):
    response = client.post(
        "/precoder", content=raw.encode(), headers={"Content-Type": "application/json"}
    )
    assert_error(response, 422, code)


def test_a_body_that_is_not_declared_json_is_refused(client):
    response = client.post(
        "/precoder",
        content=b'{"ler_id": "box", "user": [1, 2]}',
        headers={"Content-Type": "text/plain"},
    )
    assert_error(response, 422, "invalid_request")


def test_unknown_ler_is_404_everywhere(client):
    long_id = "x" * 3000
    assert_error(
        client.post("/precoder", json={"ler_id": "nope", "user": USER}), 404, "unknown_ler"
    )
    body = assert_error(
        client.post("/precoder", json={"ler_id": long_id, "user": USER}), 404, "unknown_ler"
    )
    assert len(body["error"]["message"]) < 300
    batch = client.post("/precoder/batch", json={"ler_id": "nope", "users": [USER]})
    assert_error(batch, 404, "unknown_ler")
    assert_error(client.get("/ler/nope/basis"), 404, "unknown_ler")
    assert_error(client.get(f"/ler/{long_id}/basis"), 404, "unknown_ler")
    assert_error(client.get("/ler/..%2F..%2Fetc%2Fpasswd/basis"), 404, "not_found")
    assert_error(client.get("/ler/../../etc/passwd/basis"), 404, "not_found")


def test_unknown_routes_and_methods_have_the_error_shape(client):
    assert_error(client.get("/nowhere"), 404, "not_found")
    assert_error(client.get("/precoder"), 405, "method_not_allowed")


def test_body_over_the_limit_is_413(client):
    users = [[1.0, 2.0]] * 600  # about 6 kB > max_body_bytes = 4096
    response = client.post("/precoder/batch", json={"ler_id": "box", "users": users})
    assert_error(response, 413, "body_too_large")
    chunked = client.post(
        "/precoder",
        content=iter([b'{"ler_id": "box", ', b" " * 5000, b'"user": [1, 2]}']),
        headers={"Content-Type": "application/json"},
    )
    assert_error(chunked, 413, "body_too_large")


def test_batch_limits(client):
    too_many = client.post("/precoder/batch", json={"ler_id": "box", "users": [USER] * 6})
    assert_error(too_many, 422, "batch_too_large")
    assert_error(client.post("/precoder/batch", json={"ler_id": "box", "users": []}), 422,
                 "invalid_request")  # fmt: skip


def test_basis_metadata_and_matrices(client, tiny_site):
    meta = client.get("/ler/box/basis")
    assert meta.status_code == 200
    info = meta.json()
    assert info["ler_id"] == "box"
    assert info["access_point"] == "ap-small"
    assert info["elements"] == 32
    assert info["samples"] == tiny_site.n_samples == 121
    assert info["fingerprint"] == tiny_site.fingerprint
    assert info["version"]
    assert info["created_at"]
    assert len(info["singular_values"]) >= info["rank"]
    assert info["build"] is None  # stored without saying who built it
    npy = {"Accept": "application/x-npy"}
    B = np.load(io.BytesIO(client.get("/ler/box/basis", headers=npy).content))
    S = np.load(io.BytesIO(client.get("/ler/box/basis?matrix=S", headers=npy).content))
    assert B.shape == (32, info["rank"])
    assert S.shape == (info["rank"], 121)
    np.testing.assert_allclose(B.conj().T @ B, np.eye(info["rank"]), atol=1e-10)
    A = steering_matrix(tiny_site.array.positions_wl, tiny_site.points_wl)
    np.testing.assert_allclose(S, B.conj().T @ A, atol=1e-10)
    assert_error(client.get("/ler/box/basis?matrix=Z", headers=npy), 422, "invalid_request")


def test_basis_metadata_says_who_built_it(tmp_path, tiny_config, tiny_site):
    store = open_store(str(tmp_path / "store"))
    basis = build_basis(tiny_site.array.positions_wl, tiny_site.points_wl)
    # A version from before the build object: its flat host, pid and build_seconds.
    store.put("box", basis, {"host": "old-builder", "pid": 7, "build_seconds": 1.5})
    with client_for(tiny_config, str(tmp_path / "store")) as client:
        assert client.get("/ler/box/basis").json()["build"] == {
            "host": "old-builder",
            "pid": 7,
            "seconds": 1.5,
        }
        build = {"host": "builder-2", "pid": 42, "seconds": 0.25}
        version = store.put("box", basis, {"build": build, "host": "builder-2", "pid": 42}).version
        client.app.state.engine.cache.refresh()  # what the reloader thread does every second
        answer = client.get("/ler/box/basis").json()
        assert (answer["version"], answer["build"]) == (version, build)
    store.close()


def test_lers_health_readiness_and_metrics(client):
    lers = client.get("/lers").json()["lers"]
    assert [(x["ler_id"], x["status"], x["unit"]) for x in lers] == [("box", "ready", "wavelength")]
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["status"] == "ready"
    client.post("/precoder", json={"ler_id": "box", "user": USER})
    client.post("/precoder", json={"ler_id": "nope", "user": USER})
    text = client.get("/metrics").text
    assert 'precoder_http_requests_total{method="POST",route="/precoder",status="200"}' in text
    assert 'precoder_http_requests_total{method="POST",route="/precoder",status="404"}' in text
    assert 'precoder_solver_compute_seconds_count{method="dosp"}' in text
    version = lers[0]["basis_version"]
    assert f'precoder_basis_loaded{{ler_id="box",version="{version}"}} 1.0' in text
    assert "precoder_store_up 1.0" in text


def test_not_built_is_409_with_retry_after_until_the_basis_is_written(
    tiny_config, tiny_site, tmp_path
):
    store_url = str(tmp_path / "empty-store")
    with client_for(tiny_config, store_url, retry_after_s=7) as client:
        response = client.post("/precoder", json={"ler_id": "box", "user": USER})
        assert_error(response, 409, "basis_not_built")
        assert response.headers["retry-after"] == "7"
        assert "python -m precompute" in response.json()["error"]["message"]
        assert client.get("/readyz").status_code == 503
        assert client.get("/lers").json()["lers"][0]["status"] == "not_built"
        store = open_store(store_url)
        store.put("box", build_basis(tiny_site.array.positions_wl, tiny_site.points_wl))
        client.app.state.engine.cache.refresh()  # what the reloader thread does every second
        assert client.post("/precoder", json={"ler_id": "box", "user": USER}).status_code == 200
        assert client.get("/readyz").status_code == 200


def test_a_basis_built_for_another_configuration_is_not_served(tiny_config, tiny_site, tmp_path):
    store_url = str(tmp_path / "stale-store")
    moved = tiny_site.points_wl + np.array([5.0, 0.0, 0.0])  # the LER moved: other samples
    store = open_store(store_url)
    store.put("box", build_basis(tiny_site.array.positions_wl, moved))
    with client_for(tiny_config, store_url) as client:
        response = client.post("/precoder", json={"ler_id": "box", "user": USER})
        body = assert_error(response, 409, "basis_stale")
        assert "rerun" in body["error"]["message"]
        assert "retry-after" in response.headers
        assert_error(client.get("/ler/box/basis"), 409, "basis_stale")
        assert client.get("/readyz").status_code == 503
        assert client.get("/lers").json()["lers"][0]["status"] == "stale"
        store.put("box", build_basis(tiny_site.array.positions_wl, tiny_site.points_wl))
        client.app.state.engine.cache.refresh()
        assert client.post("/precoder", json={"ler_id": "box", "user": USER}).status_code == 200


def test_a_corrupt_new_version_is_refused_and_the_loaded_one_kept(tiny_config, tiny_site, tmp_path):
    store_url = str(tmp_path / "store")
    store = open_store(store_url)
    basis = build_basis(tiny_site.array.positions_wl, tiny_site.points_wl)
    good = store.put("box", basis).version
    with client_for(tiny_config, store_url) as client:
        bad = store.put("box", basis).version
        record = store.record_path("box", bad)
        data = bytearray(record.read_bytes())
        data[len(data) // 2] ^= 0xFF  # one flipped byte in the middle of the arrays
        record.write_bytes(bytes(data))
        client.app.state.engine.cache.refresh()
        answer = client.post("/precoder", json={"ler_id": "box", "user": USER})
        assert answer.status_code == 200
        assert answer.json()["basis_version"] == good
        (ler,) = client.get("/lers").json()["lers"]
        assert ler["status"] == "ready"
        assert ler["basis_version"] == good
        assert f"version {bad} refused" in ler["message"]


def test_api_keys_guard_every_route_but_health(tiny_config, tiny_store):
    with client_for(tiny_config, tiny_store, api_keys="key-one, key-two") as client:
        body = {"ler_id": "box", "user": USER}
        assert_error(client.post("/precoder", json=body), 401, "missing_api_key")
        wrong = client.post("/precoder", json=body, headers={"X-API-Key": "key-three"})
        assert_error(wrong, 403, "invalid_api_key")
        for key in ("key-one", "key-two"):
            ok = client.post("/precoder", json=body, headers={"X-API-Key": key})
            assert ok.status_code == 200
        for path in ("/lers", "/metrics", "/ler/box/basis"):
            assert_error(client.get(path), 401, "missing_api_key")
        assert client.get("/lers", headers={"X-API-Key": "key-two"}).status_code == 200
        assert client.get("/healthz").status_code == 200
        assert client.get("/readyz").status_code == 200


def test_heavy_methods_run_in_the_process_pool_and_give_the_inline_result(tiny_config, tiny_store):
    body = {"ler_id": "box", "user": USER}
    with client_for(tiny_config, tiny_store) as client:
        inline = client.post("/precoder", json=body).json()
    with client_for(tiny_config, tiny_store, heavy_methods="dosp") as client:
        pooled = client.post("/precoder", json=body)
        assert pooled.status_code == 200, pooled.text
        for part in ("re", "im"):
            np.testing.assert_allclose(
                pooled.json()["weights"][part], inline["weights"][part], rtol=0, atol=1e-12
            )
        assert pooled.json()["basis_version"] == inline["basis_version"]


def test_heavy_solve_past_its_deadline_is_504(tiny_config, tiny_store):
    # Spawning the worker process alone takes far longer than a millisecond.
    with client_for(tiny_config, tiny_store, heavy_methods="dosp", heavy_timeout_s=0.001) as c:
        response = c.post("/precoder", json={"ler_id": "box", "user": USER})
        body = assert_error(response, 504, "solver_timeout")
        assert "PRECODER_HEAVY_TIMEOUT_S" in body["error"]["message"]
        assert c.get("/healthz").status_code == 200


def test_heavy_requests_beyond_the_queue_get_429(tiny_config, tiny_store):
    settings = Settings(config=tiny_config, store=tiny_store, heavy_methods="dosp", heavy_queue=0)
    app = create_app(settings)
    body = {"ler_id": "box", "user": USER}

    async def two_at_once() -> tuple[httpx.Response, httpx.Response]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
                first = asyncio.create_task(client.post("/precoder", json=body))
                heavy = app.state.engine.heavy
                for _ in range(60_000):  # until the first holds the only process (spawning)
                    if heavy.saturated:
                        break
                    await asyncio.sleep(0.001)
                second = await client.post("/precoder", json=body)
                return await first, second

    first, second = asyncio.run(two_at_once())
    assert first.status_code == 200, first.text
    assert_error(second, 429, "solver_busy")
    assert int(second.headers["retry-after"]) >= 1


METRE_CONFIG = """\
access_points:
  ap-m:
    unit: m
    frequency_hz: 30.0e9
    array: {kind: ula, elements: 32, spacing: 0.5, axis: y, center: [0, 0]}
lers:
  box:
    access_point: ap-m
    regions:
      - {kind: rectangle, x: [0.4, 0.6], y: [0, 0.2]}
    sampling_step: 0.02
    threshold_db: -40
"""


#: The wavelength of METRE_CONFIG's access point, metres.
METRE_WAVELENGTH_M = 299792458 / 30e9


def metre_scene(tmp_path: Path) -> tuple[Path, LerSite, str]:
    """Return (config, LER ``box``, store URL holding its basis) of METRE_CONFIG."""
    config = tmp_path / "metres.yaml"
    config.write_text(METRE_CONFIG, encoding="utf-8")
    site = resolve_lers(load_config(config))["box"]
    store_url = str(tmp_path / "store")
    open_store(store_url).put("box", build_basis(site.array.positions_wl, site.points_wl))
    return config, site, store_url


def test_coordinates_in_metres_are_converted_with_the_wavelength(tmp_path):
    config, site, store_url = metre_scene(tmp_path)
    wavelength_m = METRE_WAVELENGTH_M
    user_m = [0.3, -0.1]
    with client_for(config, store_url) as client:
        body = client.post("/precoder", json={"ler_id": "box", "user": user_m}).json()
    assert client is not None
    assert body["warnings"] == []
    w = np.asarray(body["weights"]["re"]) + 1j * np.asarray(body["weights"]["im"])
    a_us = steering_matrix(site.array.positions_wl, [np.asarray(user_m) / wavelength_m])[:, 0]
    assert body["user_power"] == pytest.approx(abs(np.vdot(w, a_us)) ** 2, rel=1e-9)
    assert body["user_power"] > 0.5
    assert 10 * np.log10(ler_power(site, body["weights"]).max()) <= -40.0


def test_served_openapi_equals_openapi_yaml(client):
    served = client.get("/openapi.json").json()
    on_disk = yaml.safe_load((ROOT / "openapi.yaml").read_text(encoding="utf-8"))
    assert served == on_disk, "openapi.yaml is stale: python -m service.openapi > openapi.yaml"
    for path in ("/precoder", "/precoder/batch"):
        request_schema = served["paths"][path]["post"]["requestBody"]["content"]
        ref = request_schema["application/json"]["schema"]["$ref"].rsplit("/", 1)[1]
        assert served["components"]["schemas"][ref]["examples"]
    assert served["components"]["schemas"]["PrecoderResponse"]["examples"]
    assert (
        "application/octet-stream"
        in served["paths"]["/precoder"]["post"]["responses"]["200"]["content"]
    )


def test_settings_come_from_precoder_env_vars(monkeypatch, tiny_config):
    monkeypatch.setenv("PRECODER_CONFIG", str(tiny_config))
    monkeypatch.setenv("PRECODER_STORE", "redis://127.0.0.1:6379/3")
    monkeypatch.setenv("PRECODER_MAX_BATCH", "17")
    monkeypatch.setenv("PRECODER_API_KEYS", "a,b")
    settings = Settings()
    assert settings.config == tiny_config
    assert settings.store == "redis://127.0.0.1:6379/3"
    assert settings.max_batch == 17
    assert settings.api_key_set == {"a", "b"}
    assert "a,b" not in repr(settings)


def test_batch_threads_default_to_the_cores_per_worker(tiny_config):
    cores = default_threads()
    assert Settings(config=tiny_config).batch_thread_count == cores
    assert Settings(config=tiny_config, workers=2 * cores).batch_thread_count == 1
    assert Settings(config=tiny_config, batch_threads=3).batch_thread_count == 3
    with pytest.raises(ValueError, match="batch_threads"):
        Settings(config=tiny_config, batch_threads=0)


def test_a_loaded_basis_has_the_solvers_copies_built_before_any_request(tiny_config, tiny_store):
    with client_for(tiny_config, tiny_store) as c:
        assert c.get("/readyz").status_code == 200
        served = c.app.state.engine.cache.state("box").served
        assert served is not None
        assert built_tiles(served.basis) is not None  # RZF's and auto's passes, certificate
        assert served.basis in auto._COLUMNS_CACHE


@pytest.mark.parametrize(
    ("accept", "binary"),
    [
        (None, False),
        ("*/*", False),
        ("application/json", False),
        ("application/octet-stream", True),
        ("application/json, application/octet-stream", False),
        ("application/octet-stream, application/json;q=0.5", True),
        ("application/json;q=0.9, application/octet-stream", True),
        ("application/octet-stream;q=0", False),
        ("*/*, application/octet-stream", True),
        ("application/octet-stream;q=oops", False),
    ],
)
def test_accept_negotiation(accept, binary):
    assert prefers(accept, "application/octet-stream") is binary
