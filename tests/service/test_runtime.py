"""LERs managed at runtime: PUT/GET/DELETE /lers/{ler_id}, with the real app, store and builds.

App-level tests go through ``fastapi.testclient.TestClient`` (the real app, lifespan
and spawned build processes included) on the small scenario of conftest.py; the
multi-worker ones run a real ``python -m service --workers 2`` on the real Redis.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from precoder.store import open_store
from precoder.store.common import PAUSE_ENV
from service.app import create_app
from service.launch import ServerProcess
from service.settings import Settings
from tests.service.conftest import REDIS_URL, TINY_CONFIG, run_precompute

WARD = {
    "access_point": "ap-small",
    "regions": [{"kind": "rectangle", "x": [40, 60], "y": [-30, -10]}],
    "sampling_step": 2,
    "threshold_db": -40,
}
USER = [80.0, 5.0]
_LOADED = re.compile(r"^precoder_basis_loaded\{(?P<labels>[^}]*)\} 1\.0$", re.MULTILINE)


def wait_ready(client, ler_id: str, timeout_s: float = 60.0) -> dict:
    """Return GET /lers/{ler_id} once its status is ready (fail on failed or timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(f"/lers/{ler_id}").json()
        assert body.get("status") != "failed", body
        if body.get("status") == "ready":
            return body
        assert time.monotonic() < deadline, f"not ready after {timeout_s} s: {body}"
        time.sleep(0.2)


def wait_for(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def precoder(client, ler_id: str = "ward") -> httpx.Response:
    return client.post("/precoder", json={"ler_id": ler_id, "user": USER})


@pytest.fixture
def store_url(tmp_path: Path) -> str:
    return str(tmp_path / "store")


@pytest.fixture
def app_client(tiny_config: Path, store_url: str):
    with TestClient(create_app(Settings(config=tiny_config, store=store_url))) as client:
        yield client


def test_put_builds_then_serves_what_the_precompute_builds(
    app_client, tiny_config, tmp_path, monkeypatch
):
    monkeypatch.setenv(PAUSE_ENV, "1.0")  # the build process' write waits: 503 meanwhile
    answer = app_client.put("/lers/ward", json=WARD)
    assert answer.status_code == 202, answer.text
    body = answer.json()
    assert (body["source"], body["status"]) == ("runtime", "building")
    assert body["definition"]["access_point"] == "ap-small"
    refused = precoder(app_client)
    assert refused.status_code == 503
    assert refused.json()["error"]["code"] == "basis_not_built"
    assert "Retry-After" in refused.headers
    ready = wait_ready(app_client, "ward")
    assert ready["progress"] == 1.0
    wait_for(lambda: precoder(app_client).status_code == 200, 10, "the basis to be served")
    served = precoder(app_client).json()
    assert app_client.get("/lers/ward").json()["basis_version"] == served["basis_version"]
    lers = {ler["ler_id"]: ler for ler in app_client.get("/lers").json()["lers"]}
    assert (lers["box"]["source"], lers["ward"]["source"]) == ("config", "runtime")
    assert lers["ward"]["status"] == "ready"

    # The same PUT again builds nothing.
    version = served["basis_version"]
    again = app_client.put("/lers/ward", json=WARD)
    assert (again.status_code, again.json()["status"]) == (202, "ready")
    assert open_store(app_client.app.state.settings.store).current("ward").version == version

    # The same LER in a configuration file, built by python -m precompute: the same answer.
    config = tmp_path / "with-ward.yaml"
    config.write_text(
        TINY_CONFIG
        + "  ward:\n    access_point: ap-small\n    regions:\n"
        + "      - {kind: rectangle, x: [40, 60], y: [-30, -10]}\n"
        + "    sampling_step: 2\n    threshold_db: -40\n",
        encoding="utf-8",
    )
    monkeypatch.delenv(PAUSE_ENV)
    other_store = str(tmp_path / "precomputed")
    run_precompute(other_store, config=config)
    with TestClient(create_app(Settings(config=config, store=other_store))) as reference:
        want = precoder(reference).json()
    assert served["k"] == want["k"]
    assert served["rank"] == want["rank"]
    for part in ("re", "im"):
        np.testing.assert_allclose(served["weights"][part], want["weights"][part], atol=1e-9)


def test_bad_bodies_conflicts_and_unknown_lers(app_client):
    bad = {**WARD, "sampling_step": -1, "colour": "red", "regions": [{"kind": "rectangle"}]}
    answer = app_client.put("/lers/ward", json=bad)
    assert answer.status_code == 422
    error = answer.json()["error"]
    assert error["code"] == "invalid_request"
    for key in ("sampling_step", "colour", "regions.0.x", "regions.0.y"):
        assert f"{key}: " in error["message"], (key, error["message"])
    elsewhere = app_client.put("/lers/ward", json={**WARD, "access_point": "ap-moon"})
    assert elsewhere.status_code == 422
    assert "access_point: unknown access point 'ap-moon'" in elsewhere.json()["error"]["message"]
    assert app_client.put("/lers/ward", json=[1, 2]).status_code == 422
    assert app_client.put("/lers/-bad", json=WARD).status_code == 422

    for answer in (app_client.put("/lers/box", json=WARD), app_client.delete("/lers/box")):
        assert answer.status_code == 409
        assert answer.json()["error"]["code"] == "ler_from_config"
    for answer in (app_client.get("/lers/nowhere"), app_client.delete("/lers/nowhere")):
        assert answer.status_code == 404
        assert answer.json()["error"]["code"] == "unknown_ler"
    box = app_client.get("/lers/box").json()
    assert (box["source"], box["status"]) == ("config", "failed")  # not built in this store
    assert "python -m precompute" in box["reason"]
    assert box["definition"]["threshold_db"] == -40.0
    assert open_store(app_client.app.state.settings.store).definitions() == {}


def test_delete_then_404_everywhere(app_client):
    assert app_client.put("/lers/ward", json=WARD).status_code == 202
    wait_ready(app_client, "ward")
    wait_for(lambda: precoder(app_client).status_code == 200, 10, "the basis to be served")
    assert app_client.get("/ler/ward/basis").status_code == 200
    answer = app_client.delete("/lers/ward")
    assert (answer.status_code, answer.content) == (204, b"")
    for gone in (
        precoder(app_client),
        app_client.get("/ler/ward/basis"),
        app_client.get("/ler/ward/pattern", params={"user": "80,5"}),
        app_client.get("/lers/ward"),
        app_client.delete("/lers/ward"),
    ):
        assert gone.status_code == 404, gone.text
    assert "ward" not in {ler["ler_id"] for ler in app_client.get("/lers").json()["lers"]}
    store = open_store(app_client.app.state.settings.store)
    assert (store.current("ward"), store.versions("ward"), store.definitions()) == (None, [], {})


def test_a_changed_definition_keeps_serving_the_previous_basis_until_ready(app_client, monkeypatch):
    assert app_client.put("/lers/ward", json=WARD).status_code == 202
    wait_ready(app_client, "ward")
    wait_for(lambda: precoder(app_client).status_code == 200, 10, "the first basis")
    first = precoder(app_client).json()
    monkeypatch.setenv(PAUSE_ENV, "3.0")
    moved = {**WARD, "regions": [{"kind": "rectangle", "x": [40, 60], "y": [-34, -14]}]}
    answer = app_client.put("/lers/ward", json=moved)
    assert answer.json()["status"] == "building"
    assert answer.json()["basis_version"] == first["basis_version"]
    for _ in range(5):  # meanwhile: the previous basis, never none
        meanwhile = precoder(app_client)
        assert meanwhile.status_code == 200
        assert meanwhile.json()["basis_version"] == first["basis_version"]
        time.sleep(0.2)
    wait_ready(app_client, "ward")
    wait_for(
        lambda: precoder(app_client).json()["basis_version"] != first["basis_version"],
        10,
        "the new basis",
    )
    assert app_client.get("/lers/ward").json()["definition"]["regions"][0]["y"] == [-34.0, -14.0]


def test_the_runtime_routes_need_the_admin_role(tiny_config, tiny_store):
    settings = Settings(config=tiny_config, store=tiny_store, api_keys="plain, boss:admin")
    with TestClient(create_app(settings)) as client:
        assert client.get("/lers/box").status_code == 401
        user = client.get("/lers/box", headers={"X-API-Key": "plain"})
        assert (user.status_code, user.json()["error"]["code"]) == (403, "admin_role_required")
        assert client.get("/lers/box", headers={"X-API-Key": "boss:admin"}).status_code == 403
        assert client.delete("/lers/x", headers={"X-API-Key": "plain"}).status_code == 403
        assert client.put("/lers/x", json=WARD, headers={"X-API-Key": "nope"}).status_code == 403
        boss = client.get("/lers/box", headers={"X-API-Key": "boss"})
        assert (boss.status_code, boss.json()["status"]) == (200, "ready")
        for key in ("plain", "boss"):  # both keys keep the precoder routes
            answer = client.post(
                "/precoder", json={"ler_id": "box", "user": USER}, headers={"X-API-Key": key}
            )
            assert answer.status_code == 200, answer.text


# -- a real server, two workers, on Redis ------------------------------------------------------


def workers_serving(url: str, ler_id: str) -> dict[str, str]:
    """Return {worker pid: version} of ``ler_id`` from the multiprocess /metrics."""
    text = httpx.get(f"{url}/metrics", timeout=30).text
    serving = {}
    for match in _LOADED.finditer(text):
        labels = dict(re.findall(r'(\w+)="([^"]*)"', match["labels"]))
        if labels.get("ler_id") == ler_id:
            serving[labels["pid"]] = labels["version"]
    return serving


def runtime_builds(url: str) -> float:
    """Return how many runtime builds the server's workers started (every outcome)."""
    text = httpx.get(f"{url}/metrics", timeout=30).text
    return sum(
        float(value)
        for value in re.findall(r"^precoder_runtime_builds_total\{[^}]*\} (\S+)$", text, re.M)
    )


def test_two_workers_on_redis_serve_it_once_built_and_after_a_restart(
    tiny_config, tiny_store, redis_client, redis_prefix
):
    url = f"{REDIS_URL}?prefix={redis_prefix}-runtime"
    store = open_store(url)
    stored = open_store(tiny_store).get("box")
    store.put("box", stored.basis)
    with ServerProcess(tiny_config, url, workers=2) as server:
        wait_for(lambda: len(workers_serving(server.url, "box")) == 2, 60, "both workers")
        with httpx.Client(base_url=server.url, timeout=30) as client:
            assert client.put("/lers/ward", json=WARD).status_code == 202
            wait_ready(client, "ward")
            wait_for(lambda: len(workers_serving(server.url, "ward")) == 2, 10, "both workers")
            versions = {precoder(client).json()["basis_version"] for _ in range(20)}
            assert versions == {store.current("ward").version}
            assert runtime_builds(server.url) == 1  # one build for one PUT, not one per worker
    with ServerProcess(tiny_config, url, workers=2) as server:
        wait_for(lambda: len(workers_serving(server.url, "ward")) == 2, 60, "the restart")
        with httpx.Client(base_url=server.url, timeout=30) as client:
            assert client.get("/lers/ward").json()["status"] == "ready"
            assert precoder(client).json()["basis_version"] in versions  # not rebuilt
            assert runtime_builds(server.url) == 0
            assert client.delete("/lers/ward").status_code == 204
            wait_for(lambda: not workers_serving(server.url, "ward"), 10, "both to drop it")
            assert {precoder(client).status_code for _ in range(10)} == {404}
    store.close()


def test_with_live_build_workers_the_build_goes_to_them(tiny_config, redis_prefix, tmp_path):
    from tests.test_distributed import running_workers

    url = f"{REDIS_URL}?prefix={redis_prefix}-runtime-queue"
    with running_workers(tiny_config, url, tmp_path, count=1) as (worker,):
        settings = Settings(config=tiny_config, store=url)
        with TestClient(create_app(settings)) as client:
            assert client.put("/lers/ward", json=WARD).status_code == 202
            wait_ready(client, "ward")
            wait_for(lambda: client.get("/ler/ward/basis").status_code == 200, 10, "serving")
            assert client.get("/ler/ward/basis").json()["build"]["pid"] == worker.pid
            status = open_store(url).build_status("ward")
            assert "job" in status.owner
