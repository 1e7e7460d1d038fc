"""A new basis version reaches every worker of a running server, without a restart."""

from __future__ import annotations

import re
import shutil
import time

import httpx

from precoder.store import open_store
from service.launch import ServerProcess
from tests.conftest import PAPER_CONFIG
from tests.service.conftest import run_precompute

PAPER_BODY = {"ler_id": "room-a", "user": [2200.0, -200.0]}
_LOADED = re.compile(r"^precoder_basis_loaded\{(?P<labels>[^}]*)\} 1\.0$", re.MULTILINE)


def workers_serving(url: str) -> dict[str, str]:
    """Return {worker pid: version} of room-a from the multiprocess /metrics."""
    text = httpx.get(f"{url}/metrics", timeout=30).text
    serving = {}
    for match in _LOADED.finditer(text):
        labels = dict(re.findall(r'(\w+)="([^"]*)"', match["labels"]))
        if labels.get("ler_id") == "room-a":
            serving[labels["pid"]] = labels["version"]
    return serving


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
        wait_for(lambda: len(workers_serving(server.url)) == 2, 120, "both workers to load")
        assert set(workers_serving(server.url).values()) == {old}
        assert versions_answered(server.url, 10) == {old}

        run_precompute(store_url, "--force")
        new = open_store(store_url).current("room-a").version
        assert new != old

        took = wait_for(
            lambda: set(workers_serving(server.url).values()) == {new}, 60, "the new version"
        )
        print(f"both workers served {new} {took:.1f} s after the precompute ended")
        assert len(workers_serving(server.url)) == 2
        assert versions_answered(server.url, 30) == {new}
