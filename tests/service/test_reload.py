"""A new basis version reaches every worker of a running server, without a restart."""

from __future__ import annotations

import functools
import gc
import shutil
import time
import weakref

import httpx

from precoder.store import open_store
from tests.conftest import PAPER_CONFIG
from tests.launch import ServerProcess, workers_serving
from tests.service.conftest import run_precompute
from tests.service.test_app import USER, client_for

PAPER_BODY = {"ler_id": "room-a", "user": [2200.0, -200.0]}


def versions_answered(url: str, count: int) -> set[str]:
    """Return the basis versions of ``count`` POST /precoder, each on a new connection."""
    seen = set()
    for _ in range(count):
        response = httpx.post(f"{url}/precoder", json=PAPER_BODY, timeout=30)
        assert response.status_code == 200, response.text
        seen.add(response.json()["basis_version"])
    return seen


def wait_for(condition, timeout_s: float, what: str) -> float:
    """Poll ``condition()`` until true; return the seconds it took (fail after timeout_s)."""
    start = time.monotonic()
    while not condition():
        assert time.monotonic() - start < timeout_s, f"timed out waiting for {what}"
        time.sleep(0.2)
    return time.monotonic() - start


def test_force_rebuild_is_served_by_every_worker(paper_file_store, tmp_path):
    store_url = str(tmp_path / "store")
    shutil.copytree(paper_file_store, store_url)
    old = open_store(store_url).current("room-a").version
    with ServerProcess(PAPER_CONFIG, store_url, workers=2) as server:
        serving = functools.partial(workers_serving, server.url, "room-a")  # {pid: version}
        wait_for(lambda: len(serving()) == 2, 120, "both workers to load")
        assert set(serving().values()) == {old}
        assert versions_answered(server.url, 10) == {old}

        run_precompute(store_url, "--force")
        new = open_store(store_url).current("room-a").version
        assert new != old

        took = wait_for(lambda: set(serving().values()) == {new}, 60, "the new version")
        print(f"both workers served {new} {took:.1f} s after the precompute ended")
        assert len(serving()) == 2
        assert versions_answered(server.url, 30) == {new}


def test_startup_objects_are_frozen_and_a_replaced_basis_is_still_freed(tiny_config, tmp_path):
    # The lifespan freezes what start-up made (service/app.py); a frozen object is freed by
    # reference counting only, so a basis version replaced by a new one must not sit in a
    # reference cycle: this would keep its tens of megabytes for the worker's life.
    store = str(tmp_path / "store")
    run_precompute(store, config=tiny_config)
    with client_for(tiny_config, store) as client:
        assert gc.get_freeze_count() > 10_000
        engine = client.app.state.engine  # type: ignore[attr-defined]
        served = engine.plan("box", [USER], None, "dosp").served
        old, old_version = weakref.ref(served.basis), served.version
        assert client.post("/precoder", json={"ler_id": "box", "user": USER}).status_code == 200
        del served
        run_precompute(store, "--force", config=tiny_config)
        engine.cache.refresh()
        assert engine.plan("box", [USER], None, "dosp").served.version != old_version
        assert client.post("/precoder", json={"ler_id": "box", "user": USER}).status_code == 200
        gc.collect()
        assert old() is None
    assert gc.get_freeze_count() == 0  # unfrozen at shutdown
