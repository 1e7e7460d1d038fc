"""The pattern maps are drawn in the worker's painter process, which dies and times out cleanly.

Through TestClient (the app in this process): a PNG map comes from a live process other
than this one; a painter process killed between two maps is replaced, and the fresh
process draws the same pixels;
a drawing that does not answer in time is a 503 with Retry-After, and the next map is
drawn again; a job whose process dies every time gets a 503 after one retry; loading
the operator's page starts the painter before its first map.
"""

from __future__ import annotations

import io
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psutil
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.errors import ServerOverloaded
from service.painter import Painter
from service.render import WARM_UP, PaintJob
from tests.service.test_app import assert_error, client_for

QUERY = "user=30,-10&nx=61&ny=47&width=480"


@pytest.fixture
def client(tiny_config: Path, tiny_store: str) -> Iterator[TestClient]:
    with client_for(tiny_config, tiny_store) as c:
        yield c


def _painter(client: TestClient) -> Painter:
    return client.app.state.painter  # type: ignore[attr-defined,no-any-return]


def _png(client: TestClient) -> bytes:
    response = client.get(f"/ler/box/pattern?{QUERY}")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    return response.content


def test_a_map_is_drawn_in_a_process_of_its_own(client):
    assert _painter(client).pid is None  # nothing drawn yet: no process
    png = _png(client)
    pid = _painter(client).pid
    assert pid is not None
    assert pid != os.getpid()
    assert psutil.Process(pid).is_running()
    assert Image.open(io.BytesIO(png)).size[0] == 480
    _png(client)
    assert _painter(client).pid == pid  # kept for the next map


def test_a_killed_painter_is_replaced_for_the_next_map(client):
    first = _png(client)
    pid = _painter(client).pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    _wait_dead(pid)
    again = _png(client)
    assert _painter(client).pid not in (None, pid)
    assert np.array_equal(_pixels(first), _pixels(again))  # the same map, the same pixels


def test_a_painter_reaped_by_another_waiter_is_still_replaced(client):
    _png(client)
    pid = _painter(client).pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)  # reaped here: multiprocessing cannot see it exit
    _png(client)
    assert _painter(client).pid not in (None, pid)


def _wait_dead(pid: int) -> None:
    """Wait until ``pid`` has exited, without reaping it (its parent's job)."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return
        except psutil.NoSuchProcess:
            return
        time.sleep(0.01)
    raise AssertionError(f"process {pid} still runs")


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)))


def test_a_drawing_past_its_deadline_is_503_with_retry_after(client):
    _png(client)
    painter = _painter(client)
    slow = painter.pid
    painter.timeout_s = 1e-6  # no map is drawn in a microsecond
    try:
        response = client.get(f"/ler/box/pattern?{QUERY}")
    finally:
        painter.timeout_s = 30.0
    assert_error(response, 503, "server_overloaded")
    assert int(response.headers["Retry-After"]) >= 1
    assert "drawing the map failed" in response.json()["error"]["message"]
    assert painter.pid != slow  # the late process was killed
    _png(client)  # and the next map is drawn by a new one


class DyingJob(PaintJob):
    """A job whose process exits before it answers (a crash in native code, the OOM killer)."""

    def run(self):  # type: ignore[override]
        os._exit(3)


def test_a_process_that_dies_twice_is_503_after_one_retry():
    painter = Painter(timeout_s=60.0, retry_after_s=7)
    try:
        with pytest.raises(ServerOverloaded, match="its process died") as raised:
            painter.paint(DyingJob(WARM_UP.power_db, WARM_UP.extent, WARM_UP.options))
        assert raised.value.headers == {"Retry-After": "7"}
        assert painter.paint(WARM_UP).png.startswith(b"\x89PNG")  # a good job still draws
    finally:
        painter.close()
    assert painter.pid is None


def test_the_operators_page_starts_the_painter_before_its_first_map(client):
    assert _painter(client).pid is None
    assert client.get("/").status_code == 200
    deadline = time.monotonic() + 60
    while _painter(client).pid is None and time.monotonic() < deadline:
        time.sleep(0.05)
    pid = _painter(client).pid
    assert pid is not None
    _png(client)
    assert _painter(client).pid == pid  # the warmed process draws the map
