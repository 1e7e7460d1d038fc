"""LERs managed at runtime: PUT/GET/DELETE /lers/{ler_id}, with the real app, store and builds.

App-level tests go through ``fastapi.testclient.TestClient`` (the real app, lifespan
and spawned build processes included) on the small scenario of conftest.py; the
multi-worker ones run a real ``python -m service --workers 2`` on the real Redis.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from precoder.jobs import JobQueue
from precoder.store import open_store
from precoder.store.common import process_alive
from service.app import create_app
from service.settings import Settings
from tests.faults import paused
from tests.launch import ServerProcess, workers_serving
from tests.service.conftest import REDIS_URL, TINY_CONFIG, run_precompute

WARD = {
    "access_point": "ap-small",
    "regions": [{"kind": "rectangle", "x": [40, 60], "y": [-30, -10]}],
    "sampling_step": 2,
    "threshold_db": -40,
}
SLOW_WARD = {**WARD, "sampling_step": 0.1}
"""WARD sampled 20 times finer (Q = 40,401): a build of a second or more, long enough to act."""
USER = [80.0, 5.0]


def wait_status(client, ler_id: str, want: str, timeout_s: float = 60.0) -> dict:
    """Return GET /lers/{ler_id} once its status is ``want`` (fail on the other end, or timeout)."""
    other = {"ready": "failed", "failed": "ready"}[want]
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(f"/lers/{ler_id}").json()
        assert body.get("status") != other, body
        if body.get("status") == want:
            return body
        assert time.monotonic() < deadline, f"not {want} after {timeout_s} s: {body}"
        time.sleep(0.2)


def wait_ready(client, ler_id: str, timeout_s: float = 60.0) -> dict:
    """Return GET /lers/{ler_id} once its status is ready (fail on failed or timeout)."""
    return wait_status(client, ler_id, "ready", timeout_s)


def wait_stage(client, ler_id: str, stages: tuple[str, ...], timeout_s: float = 60.0) -> dict:
    """Return GET /lers/{ler_id} once it is building in one of ``stages`` (its reason)."""
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(f"/lers/{ler_id}").json()
        assert body.get("status") == "building", body
        if body.get("reason") in stages:
            return body
        assert time.monotonic() < deadline, f"no stage {stages} within {timeout_s} s: {body}"
        time.sleep(0.05)


def children(pid: int) -> dict[int, str]:
    """Return {pid: command line} of the processes whose parent is ``pid`` (from /proc)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue  # it ended meanwhile
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found[int(entry.name)] = cmdline
    return found


def precomputed_answer(tmp_path: Path) -> dict:
    """Return POST /precoder of WARD's user when WARD is built by python -m precompute."""
    config = tmp_path / "with-ward.yaml"
    config.write_text(
        TINY_CONFIG
        + "  ward:\n    access_point: ap-small\n    regions:\n"
        + "      - {kind: rectangle, x: [40, 60], y: [-30, -10]}\n"
        + "    sampling_step: 2\n    threshold_db: -40\n",
        encoding="utf-8",
    )
    other_store = str(tmp_path / "precomputed")
    run_precompute(other_store, config=config)
    with TestClient(create_app(Settings(config=config, store=other_store))) as reference:
        return precoder(reference).json()


def assert_same_answer(served: dict, want: dict) -> None:
    """Fail unless two precoder answers have the same k, rank and weights."""
    assert (served["k"], served["rank"]) == (want["k"], want["rank"])
    for part in ("re", "im"):
        np.testing.assert_allclose(served["weights"][part], want["weights"][part], atol=1e-9)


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


@pytest.fixture
def slow_client(tiny_config: Path, store_url: str):
    """Return a client factory whose store's writes pause midway (the build's window)."""
    with contextlib.ExitStack() as stack:

        def make(seconds: float) -> TestClient:
            app = create_app(Settings(config=tiny_config, store=paused(store_url, seconds)))
            return stack.enter_context(TestClient(app))

        yield make


def test_put_builds_then_serves_what_the_precompute_builds(slow_client, tmp_path):
    app_client = slow_client(1.0)  # the build process' write waits: 409 meanwhile
    answer = app_client.put("/lers/ward", json=WARD)
    assert answer.status_code == 202, answer.text
    body = answer.json()
    assert (body["source"], body["status"]) == ("runtime", "building")
    assert body["definition"]["access_point"] == "ap-small"
    refused = precoder(app_client)
    assert refused.status_code == 409
    assert refused.json()["error"]["code"] == "basis_not_built"
    assert "Retry-After" in refused.headers
    ready = wait_ready(app_client, "ward")
    assert ready["progress"] == 1.0
    # ready means served by the worker that says so, not one poll later.
    served = precoder(app_client).json()
    assert served["basis_version"] == ready["basis_version"], served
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
    assert_same_answer(served, precomputed_answer(tmp_path))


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


def test_a_changed_definition_keeps_serving_the_previous_basis_until_ready(slow_client):
    app_client = slow_client(3.0)  # every build's write waits: the rebuild takes a while
    assert app_client.put("/lers/ward", json=WARD).status_code == 202
    wait_ready(app_client, "ward")
    wait_for(lambda: precoder(app_client).status_code == 200, 10, "the first basis")
    first = precoder(app_client).json()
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
            assert client.get("/ler/ward/basis").json()["build"]["pid"] == worker.pid
            status = open_store(url).build_status("ward")
            assert "job" in status.owner


# -- builds killed, deleted or failing -----------------------------------------------------------


def assert_built_again(client, store, owner: dict) -> dict:
    """Return the answer served once the build that replaced the killed one (``owner``) ends.

    Meanwhile the LER is still building (never failed, never ready) and nothing
    half-built is current; afterwards the second attempt's version is the only one.
    """
    meanwhile = client.get("/lers/ward").json()
    assert meanwhile["status"] == "building", meanwhile
    assert store.current("ward") is None
    assert precoder(client).json()["error"]["code"] == "basis_not_built"
    wait_ready(client, "ward", timeout_s=60)
    again = store.build_status("ward").owner
    assert (again["attempt"], again["pid"] != owner["pid"]) == (2, True)
    wait_for(lambda: precoder(client).status_code == 200, 10, "the basis to be served")
    served = precoder(client).json()
    assert served["basis_version"] == store.current("ward").version
    assert [info.version for info in store.versions("ward")] == [served["basis_version"]]
    return served


def test_a_build_process_killed_mid_write_is_built_again_and_serves_a_normal_build(
    tiny_config, tmp_path
):
    store_dir = tmp_path / "store"
    # Every write of the build process pauses halfway (half the record on disk): the kill is
    # certain to land in the middle of it.
    server = ServerProcess(tiny_config, paused(str(store_dir), 1.5), wait_ready=False)
    with server:  # not ready: the configuration's LER box is not built in this store
        assert server.process is not None
        with httpx.Client(base_url=server.url, timeout=30) as client:
            assert client.put("/lers/ward", json=WARD).status_code == 202
            wait_stage(client, "ward", ("write",))
            store = open_store(str(store_dir))
            owner = store.build_status("ward").owner
            builds = {
                pid: cmd for pid, cmd in children(server.process.pid).items() if "spawn" in cmd
            }
            assert owner["pid"] in builds, (owner, builds)  # the server's own child
            assert owner["attempt"] == 1
            os.kill(owner["pid"], signal.SIGKILL)
            wait_for(lambda: not process_alive(owner["pid"]), 10, "the kill")
            assert list((store_dir / "ward").glob(".*.lerb.tmp-*"))  # the half-written record
            served = assert_built_again(client, store, owner)
            assert not list((store_dir / "ward").glob(".*.tmp-*"))  # the leftover was removed
    assert_same_answer(served, precomputed_answer(tmp_path))


def test_a_build_process_killed_before_its_redis_switch_is_built_again_and_leaves_no_orphan(
    tiny_config, redis_client, redis_prefix, tmp_path
):
    url = f"{REDIS_URL}?prefix={redis_prefix}-runtime-kill"
    store = open_store(url)
    # Every write of the build process pauses between its record's SETs (with a TTL: an
    # orphan until switched) and the pointer switch: the kill lands between the two.
    server = ServerProcess(tiny_config, paused(url, 1.5), wait_ready=False)
    with server, httpx.Client(base_url=server.url, timeout=30) as client:
        assert server.process is not None
        assert client.put("/lers/ward", json=WARD).status_code == 202
        pattern = f"{store.prefix}:ler:ward:record:*"
        wait_for(lambda: any(redis_client.scan_iter(match=pattern)), 60, "the record's SET")
        owner = store.build_status("ward").owner
        assert owner["pid"] in children(server.process.pid)
        assert owner["attempt"] == 1
        os.kill(owner["pid"], signal.SIGKILL)
        wait_for(lambda: not process_alive(owner["pid"]), 10, "the kill")
        orphans = list(redis_client.scan_iter(match=pattern))
        assert orphans
        assert all(0 < redis_client.ttl(key) <= 3600 for key in orphans)
        served = assert_built_again(client, store, owner)
        # The orphan went with the next write under the LER's lock; what is left is persisted.
        assert not any(redis_client.exists(key) for key in orphans)
        assert all(redis_client.ttl(key) == -1 for key in redis_client.scan_iter(match=pattern))
    store.close()
    assert_same_answer(served, precomputed_answer(tmp_path))


def assert_gone(client, store, ler_id: str) -> None:
    """Fail if anything of runtime LER ``ler_id`` is left in the store or served."""
    assert (store.current(ler_id), store.versions(ler_id)) == (None, [])
    assert ler_id not in store.definitions()
    assert store.build_status(ler_id) is None
    for _ in range(3):  # a few polls of the service's cache later: still unknown
        assert client.get(f"/lers/{ler_id}").status_code == 404
        assert precoder(client, ler_id).status_code == 404
        time.sleep(0.5)


def test_a_local_build_that_ends_after_its_delete_leaves_nothing(app_client):
    assert app_client.put("/lers/ward", json=SLOW_WARD).status_code == 202
    wait_stage(app_client, "ward", ("steering", "decompose"))
    store = open_store(app_client.app.state.settings.store)
    pid = store.build_status("ward").owner["pid"]
    assert app_client.delete("/lers/ward").status_code == 204
    wait_for(lambda: not process_alive(pid), 60, "the build process to end")
    assert_gone(app_client, store, "ward")


def test_a_build_worker_job_that_ends_after_its_delete_leaves_nothing(
    tiny_config, redis_prefix, tmp_path
):
    from tests.test_distributed import running_workers

    url = f"{REDIS_URL}?prefix={redis_prefix}-runtime-delete"
    store = open_store(url)
    queue = JobQueue.for_store(store)
    app = create_app(Settings(config=tiny_config, store=url))
    # The worker's writes pause 2 s: a build this small can otherwise end between two polls.
    with running_workers(tiny_config, paused(url, 2), tmp_path, count=1), TestClient(app) as client:
        # Deleted while the worker builds: its write comes after the DELETE.
        assert client.put("/lers/ward", json=SLOW_WARD).status_code == 202
        wait_stage(client, "ward", ("steering", "decompose", "residual", "write"))
        job = queue.latest("ward")
        assert client.delete("/lers/ward").status_code == 204
        wait_for(lambda: queue.report(job.job_id).finished, 60, "the job to end")
        report = queue.report(job.job_id)
        assert "was deleted while it built" in report.message, report
        assert_gone(client, store, "ward")

        # Deleted while the worker waits for the LER's write lock: it never builds.
        with store.write_lock("ward"):
            assert client.put("/lers/ward", json=WARD).status_code == 202
            wait_stage(client, "ward", ("waiting for the LER's write lock",))
            job = queue.latest("ward")
            assert client.delete("/lers/ward").status_code == 204
            wait_for(lambda: queue.report(job.job_id).finished, 30, "the job to end")
        assert "before its build started" in queue.report(job.job_id).message
        assert_gone(client, store, "ward")

        # The same id defined again afterwards builds and is served.
        assert client.put("/lers/ward", json=WARD).status_code == 202
        wait_ready(client, "ward")
        wait_for(lambda: precoder(client).status_code == 200, 10, "the basis to be served")
    store.close()


def test_a_failed_build_says_why_and_a_later_good_put_builds(tiny_config, redis_prefix, tmp_path):
    from tests.test_distributed import running_workers

    # The service knows an access point the build worker does not, and the worker's size
    # limit is lower than the service's.
    service_config = tmp_path / "service.yaml"
    service_config.write_text(
        TINY_CONFIG.replace(
            "access_points:\n",
            "access_points:\n  ap-other:\n    unit: wavelength\n"
            "    array: {kind: ula, elements: 16, spacing: 0.5, axis: y, center: [0, 0]}\n",
        ),
        encoding="utf-8",
    )
    url = f"{REDIS_URL}?prefix={redis_prefix}-runtime-failed"
    limit = {"PRECODER_MAX_STEERING_BYTES": "1000000"}  # WARD needs 0.19 MB; step 0.5: 2.6 MB
    app = create_app(Settings(config=service_config, store=url))
    with running_workers(tiny_config, url, tmp_path, count=1, env=limit), TestClient(app) as client:
        elsewhere = {**WARD, "access_point": "ap-other"}
        assert client.put("/lers/ward", json=elsewhere).status_code == 202
        failed = wait_status(client, "ward", "failed")
        assert "unknown access point 'ap-other'" in failed["reason"], failed
        assert failed["progress"] == 1.0
        refused = precoder(client)
        assert refused.status_code == 409
        # A failed build says so, and why, wherever it is asked about.
        assert refused.json()["error"]["code"] == "basis_build_failed"
        assert "unknown access point 'ap-other'" in refused.json()["error"]["message"]

        too_large = {**WARD, "sampling_step": 0.5}
        assert client.put("/lers/ward", json=too_large).status_code == 202
        failed = wait_status(client, "ward", "failed")
        assert "PRECODER_MAX_STEERING_BYTES" in failed["reason"], failed
        assert failed["definition"]["sampling_step"] == 0.5
        refused = precoder(client).json()["error"]
        assert refused["code"] == "basis_build_failed"
        assert "PRECODER_MAX_STEERING_BYTES" in refused["message"]

        answer = client.put("/lers/ward", json=WARD)
        assert (answer.status_code, answer.json()["status"]) == (202, "building")
        ready = wait_ready(client, "ward")
        assert (ready["reason"], ready["definition"]["sampling_step"]) == ("", 2.0)
        wait_for(lambda: precoder(client).status_code == 200, 10, "the basis to be served")
        served = client.get("/lers/ward").json()["basis_version"]
        assert precoder(client).json()["basis_version"] == served
    open_store(url).close()


def test_builds_queue_for_the_hosts_slots_and_a_redefinition_keeps_its_place(
    tiny_config, store_url, tmp_path
):
    import psutil

    settings = Settings(
        config=tiny_config,
        store=paused(store_url, 1.0),  # every build's write takes a second
        build_slots=1,
        build_slots_dir=tmp_path / "slots",
    )
    wards = {
        name: {**WARD, "regions": [{"kind": "rectangle", "x": [40, 60], "y": [y, y + 20]}]}
        for name, y in (("ward-a", -30), ("ward-b", -10), ("ward-c", 10), ("ward-d", 30))
    }
    me = psutil.Process()

    def build_processes() -> int:
        """Spawned children but the sampler (and the resource tracker): the build processes."""
        count = 0
        sampler = client.app.state.runtime.sampler.pid
        for child in me.children():
            with contextlib.suppress(psutil.Error):
                count += child.pid != sampler and "spawn_main" in " ".join(child.cmdline())
        return count

    with TestClient(create_app(settings)) as client:
        for name, body in wards.items():
            assert client.put(f"/lers/{name}", json=body).status_code == 202
        last = client.get("/lers/ward-d").json()
        assert last["status"] == "building"
        assert re.fullmatch(r"queued: position [23] of [23] on .*", last["reason"]), last
        # Redefined while queued: the new definition takes the old one's place.
        moved = {**wards["ward-d"], "regions": [{"kind": "rectangle", "x": [40, 60],
                                                 "y": [50, 70]}]}  # fmt: skip
        assert client.put("/lers/ward-d", json=moved).status_code == 202
        again = client.get("/lers/ward-d").json()
        assert again["reason"] == last["reason"]
        most_children = most_building = 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            views = [client.get(f"/lers/{name}").json() for name in wards]
            if all(v["status"] == "ready" for v in views):
                break
            assert not [v for v in views if v["status"] == "failed"], views
            waiting = ("queued", "waiting for a build slot")
            building = [
                v for v in views
                if v["status"] == "building" and not v["reason"].startswith(waiting)
            ]  # fmt: skip
            most_building = max(most_building, len(building))
            most_children = max(most_children, build_processes())
            time.sleep(0.05)
        else:
            pytest.fail(f"not all built within 60 s: {views}")
    assert most_building == 1
    # One building, one waiting for the slot: never a process per queued build.
    assert 1 <= most_children <= 2
    store = open_store(store_url)
    assert len(store.versions("ward-d")) == 1  # the replaced definition was never built
    assert store.current("ward-d").fingerprint == store.definitions()["ward-d"].fingerprint
    made = [store.current(name).created_at for name in wards]
    assert made == sorted(made)  # first in, first out
