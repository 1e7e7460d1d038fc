"""Redis goes away under a running server: loaded bases keep being served, /readyz says so.

Uses a redis-server of its own on a free port (never the shared one), with an
append-only file so that its data comes back when it restarts.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis

from precoder.store import open_store
from service.launch import ServerProcess, free_port
from tests.conftest import PAPER_CONFIG

PAPER_BODY = {"ler_id": "room-a", "user": [2200.0, -200.0]}


class RedisServer:
    """A redis-server process on 127.0.0.1:port, data in ``directory``."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.port = free_port()
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.process = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
             "--dir", str(self.directory), "--appendonly", "yes", "--save", ""],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        client = redis.Redis(port=self.port)
        deadline = time.monotonic() + 30
        while True:
            try:
                client.ping()
                return
            except redis.ConnectionError:
                assert time.monotonic() < deadline, "redis-server did not start"
                time.sleep(0.1)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)


@pytest.fixture
def own_redis(tmp_path: Path) -> Iterator[RedisServer]:
    if shutil.which("redis-server") is None:
        pytest.fail("this test needs redis-server on the PATH")
    server = RedisServer(tmp_path)
    server.start()
    yield server
    server.stop()


def readiness(url: str) -> int:
    return httpx.get(f"{url}/readyz", timeout=30).status_code


def wait_for_readiness(url: str, status: int, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while readiness(url) != status:
        assert time.monotonic() < deadline, f"/readyz never answered {status}"
        time.sleep(0.2)


def precoder_version(url: str) -> str:
    response = httpx.post(f"{url}/precoder", json=PAPER_BODY, timeout=30)
    assert response.status_code == 200, response.text
    return response.json()["basis_version"]


def test_bases_are_served_while_redis_is_down(own_redis, paper_file_store):
    built = open_store(paper_file_store).get("room-a")  # built by the precompute CLI
    version = open_store(own_redis.url).put("room-a", built.basis, built.info.metadata).version
    with ServerProcess(PAPER_CONFIG, own_redis.url) as server:
        assert precoder_version(server.url) == version

        own_redis.stop()
        wait_for_readiness(server.url, 503)
        body = httpx.get(f"{server.url}/readyz", timeout=30).json()
        assert body["store"] == "unreachable"
        for _ in range(5):
            assert precoder_version(server.url) == version
        assert httpx.get(f"{server.url}/lers", timeout=30).json()["lers"][0]["status"] == "ready"

        own_redis.start()
        wait_for_readiness(server.url, 200)
        assert precoder_version(server.url) == version
        assert httpx.get(f"{server.url}/readyz", timeout=30).json()["problems"] == []
