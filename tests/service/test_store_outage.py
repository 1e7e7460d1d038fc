"""Redis killed and restarted under load: loaded bases keep being served, nothing is lost.

A redis-server of the test's own (a free port, never the shared one) serves a
running ``python -m service`` while client threads post ``POST /precoder``
back to back. Redis is SIGKILLed while a precompute is half-way through its
write, and restarted empty (no persistence: the harshest restart). The test
shows, and prints, that:

- every real-time request is answered 200 from the loaded basis, before,
  during and after the outage (zero failures), and so is an ``optimal`` one
  during the outage (its process reads nothing from the store it cannot reach);
- ``/readyz`` answers 503 during the outage and 200 again after it, by itself;
- the precompute caught mid-write and one started during the outage both exit
  3 with one ``precompute: error:`` line and no traceback, and leave nothing
  served half-written;
- a precompute rerun after the restart writes a new version that the service
  picks up without a restart (the store reconnected by itself).

And a Redis that hangs (SIGSTOP) instead of dying: requests go on, ``/readyz``
turns 503 after a few seconds although the poll is still waiting, and 200
again once Redis answers.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis

from precoder.store import open_store
from precompute.kit import EXIT_STORE
from tests.conftest import PAPER_CONFIG, ROOT
from tests.faults import Load, RedisServer, paused, summarize, wait_for
from tests.launch import ServerProcess
from tests.store_contract import assert_same_bits

PAPER_BODY = {"ler_id": "room-a", "user": [2200.0, -200.0]}


@pytest.fixture
def own_redis(tmp_path: Path) -> Iterator[RedisServer]:
    """A redis-server of this test only (restarts empty), stopped at the end."""
    if shutil.which("redis-server") is None:
        pytest.fail("this test needs redis-server on the PATH")
    server = RedisServer(tmp_path, persistent=False)
    server.start()
    yield server
    server.stop()


def readiness(url: str) -> int:
    """Return the status of GET /readyz."""
    return httpx.get(f"{url}/readyz", timeout=30).status_code


def precompute(store_url: str, *extra: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``python -m precompute`` on the paper's configuration; return the process."""
    return subprocess.Popen(
        [sys.executable, "-m", "precompute", "--config", str(PAPER_CONFIG), "--store", store_url,
         *extra],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


def finished(process: subprocess.Popen, timeout_s: float = 300) -> tuple[int, str, str]:
    """Return (exit status, stdout, stderr) of a process once it ends."""
    out, err = process.communicate(timeout=timeout_s)
    return process.returncode, out, err


def assert_one_clear_error(code: int, err: str, *phrases: str) -> None:
    """Assert a precompute failed with exit 3 and one ``precompute: error:`` line, no traceback."""
    assert code == EXIT_STORE, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("precompute: error: ")]
    assert len(errors) == 1, err
    for phrase in phrases:
        assert phrase in errors[0], err


def test_redis_killed_and_restarted_under_load(own_redis, paper_file_store):
    built = open_store(paper_file_store).get("room-a")  # built by the precompute CLI
    store = open_store(own_redis.url)
    first = store.put("room-a", built.basis, built.info.metadata).version
    probe = redis.Redis(port=own_redis.port)
    marks: dict[str, float] = {}
    with (
        ServerProcess(PAPER_CONFIG, own_redis.url) as server,
        Load(server.port, "/precoder", PAPER_BODY, threads=3) as load,
    ):
        wait_for(lambda: len(load.requests()) > 20, what="the load to start")

        # A precompute that pauses between writing its record and switching the pointer.
        # The pause outlasts any lag of the probe under load: the kill must land inside it.
        writer = precompute(paused(own_redis.url, 8), "--force")
        wait_for(
            lambda: [k for k in probe.keys(b"precoder:ler:room-a:record:*") if first not in str(k)],
            timeout_s=300,
            what="the precompute to write its record",
        )
        marks["kill"] = time.monotonic()
        own_redis.kill()
        wait_for(lambda: readiness(server.url) == 503, what="/readyz 503")
        marks["503"] = time.monotonic()
        ready = httpx.get(f"{server.url}/readyz", timeout=30).json()
        assert ready["store"] == "unreachable", ready
        (ler,) = httpx.get(f"{server.url}/lers", timeout=30).json()["lers"]
        assert (ler["status"], ler["basis_version"]) == ("ready", first)

        code, _, err = finished(precompute(own_redis.url, "--force"))
        assert_one_clear_error(code, err, "cannot reach Redis at", "nothing was built")
        code, out, err = finished(writer)
        assert_one_clear_error(code, err, "room-a", "cannot reach Redis at")
        assert "room-a: STORE ERROR" in out

        optimal = httpx.post(f"{server.url}/precoder/optimal", json=PAPER_BODY, timeout=120)
        assert optimal.status_code == 200, optimal.text
        assert optimal.json()["basis_version"] == first
        wait_for(lambda: time.monotonic() - marks["kill"] > 3, what="3 s of outage")

        marks["restart"] = time.monotonic()
        own_redis.start()
        wait_for(lambda: readiness(server.url) == 200, what="/readyz 200 after the restart")
        marks["200"] = time.monotonic()
        # Restarted empty: the loaded basis is kept, and written back to the store.
        (ler,) = httpx.get(f"{server.url}/lers", timeout=30).json()["lers"]
        assert ler["status"] == "ready"
        assert ler["basis_version"] is not None
        restored_store = open_store(own_redis.url)
        wait_for(lambda: restored_store.current("room-a") is not None, what="the write-back")
        restored = restored_store.get("room-a")
        assert restored.info.metadata["restored_from"] == first
        assert_same_bits(restored.basis, built.basis)
        restored_store.close()

        code, out, err = finished(precompute(own_redis.url, "--force"))
        assert code == 0, err
        marks["written"] = time.monotonic()
        second = open_store(own_redis.url).current("room-a").version
        assert second != first
        assert f"version {second}" in out
        wait_for(
            lambda: any(r.version == second for r in load.requests(start=marks["written"])),
            what="the new version to be served",
        )
        marks["served"] = time.monotonic()
        wait_for(lambda: len(load.requests(start=marks["served"] + 1.0)) > 20, what="more load")
    probe.close()
    requests = load.stop()

    windows = {
        "before the kill": load.requests(end=marks["kill"]),
        "Redis down": load.requests(marks["kill"], marks["restart"]),
        "after the restart": load.requests(marks["restart"]),
    }
    print(
        f"\nRedis killed under load: {summarize(requests)}\n"
        + "".join(f"  {name}: {summarize(rs)}\n" for name, rs in windows.items())
        + f"  /readyz 503 {marks['503'] - marks['kill']:.1f} s after the kill; Redis down "
        f"{marks['restart'] - marks['kill']:.1f} s; /readyz 200 "
        f"{marks['200'] - marks['restart']:.1f} s after the restart; new version served "
        f"{marks['served'] - marks['written']:.1f} s after the precompute rerun ended"
    )
    failed = [r for r in requests if not r.ok]
    assert not failed, f"{len(failed)} real-time requests failed, first: {failed[0]}"
    assert len(windows["Redis down"]) > 50, "too little load during the outage to show anything"
    # The rerun's version can be served between its pointer switch and its process' exit.
    before_rerun = {r.version for r in load.requests(end=marks["written"])}
    assert before_rerun <= {first, restored.info.version, second}
    assert {r.version for r in load.requests(start=marks["served"] + 0.5)} == {second}


def test_a_hung_redis_turns_readiness_off_and_requests_go_on(own_redis, tiny_config, tiny_store):
    # SIGSTOP: Redis keeps its sockets open and answers nothing, like a partition that drops
    # packets; a poll then waits for its socket timeout (minutes, with retries).
    stored = open_store(tiny_store).get("box")
    open_store(own_redis.url).put("box", stored.basis, stored.info.metadata)
    body = {"ler_id": "box", "user": [30.0, -10.0]}
    with (
        ServerProcess(tiny_config, own_redis.url) as server,
        Load(server.port, "/precoder", body, threads=2) as load,
    ):
        wait_for(lambda: len(load.requests()) > 20, what="the load to start")
        frozen = time.monotonic()
        own_redis.freeze()
        wait_for(lambda: readiness(server.url) == 503, what="/readyz 503 while Redis hangs")
        noticed = time.monotonic() - frozen
        ready = httpx.get(f"{server.url}/readyz", timeout=30).json()
        assert ready["store"] == "unreachable"
        assert "has not answered a poll" in ready["problems"][0]
        own_redis.thaw()
        thawed = time.monotonic()
        wait_for(lambda: readiness(server.url) == 200, what="/readyz 200 after the thaw")
        back = time.monotonic() - thawed
    requests = load.stop()
    print(
        f"\nRedis frozen (SIGSTOP) under load: /readyz 503 {noticed:.1f} s after the freeze, 200 "
        f"{back:.1f} s after the thaw; {summarize(load.requests(frozen, thawed))} while frozen; "
        f"in all {summarize(requests)}"
    )
    assert all(r.ok for r in requests), [r for r in requests if not r.ok][:3]
    assert len(load.requests(frozen, thawed)) > 20


def test_a_basis_the_store_lost_is_served_reported_and_written_back(
    tiny_config, tiny_store, tmp_path
):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from tests.service.test_app import USER

    url = str(tmp_path / "store")
    shutil.copytree(tiny_store, url)
    original = open_store(tiny_store).get("box")
    body = {"ler_id": "box", "user": USER}
    # Polls by hand (a long interval): each step below is one poll.
    app = create_app(Settings(config=tiny_config, store=url, poll_interval_s=60))
    with TestClient(app) as client:
        first = client.post("/precoder", json=body).json()["basis_version"]
        shutil.rmtree(Path(url) / "box")  # the store loses the LER's every version
        app.state.engine.cache.refresh()
        ready = client.get("/readyz")
        assert ready.status_code == 200  # what is served is still certified
        (problem,) = ready.json()["problems"]
        assert problem.startswith("box: the store holds no basis for 'box' any more")
        assert f"serving the loaded version {first}, written back to the store" in problem
        assert client.post("/precoder", json=body).json()["basis_version"] == first
        restored = open_store(url).get("box")
        assert restored.info.metadata["restored_from"] == first
        assert_same_bits(restored.basis, original.basis)
        app.state.engine.cache.refresh()
        assert client.get("/readyz").json()["problems"] == []
        again = client.post("/precoder", json=body).json()
        assert again["basis_version"] == restored.info.version
