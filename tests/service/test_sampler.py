"""Runtime definitions are sampled outside the server process (service/sampler.py).

The sampler is a real spawned process; its answers are compared with
:func:`precoder.config.resolve_runtime_ler` run here, and its failures (killed
mid-job, past its deadline) are provoked for real.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from precoder.config import ConfigError, load_config, resolve_runtime_ler
from service.app import create_app
from service.errors import ServerOverloaded
from service.sampler import Sampler
from service.settings import Settings

SMALL = {
    "access_point": "ap-small",
    "regions": [{"kind": "rectangle", "x": [40, 60], "y": [-30, -10]}],
    "sampling_step": 2,
    "threshold_db": -40,
}


def circles(count: int, radius: float = 50.0, vertices: int = 1000) -> dict:
    """A definition of ``count`` disjoint 1000-vertex polygons at step 0.2: about 0.4 s each."""
    turn = np.linspace(0.0, 2 * np.pi, vertices, endpoint=False)
    regions = [
        {
            "kind": "polygon",
            "points": [
                [300.0 + 3 * radius * i + radius * np.cos(a), radius * np.sin(a)] for a in turn
            ],
        }
        for i in range(count)
    ]
    return {"access_point": "ap-small", "regions": regions, "sampling_step": 0.2,
            "threshold_db": -40}  # fmt: skip


@pytest.fixture
def sampler():
    sampler = Sampler()
    yield sampler
    sampler.close()


@pytest.fixture(scope="module")
def access_points(tiny_config: Path):
    return load_config(tiny_config).access_points


def test_the_sampler_resolves_what_the_library_resolves_in_another_process(sampler, access_points):
    here = resolve_runtime_ler(access_points, "ward", SMALL)
    there = sampler.resolve(access_points, "ward", SMALL)
    assert sampler.pid is not None
    assert sampler.pid != os.getpid()
    assert np.array_equal(there.points_wl, here.points_wl)
    assert there.fingerprint == here.fingerprint
    assert there.warnings == here.warnings
    # The definition's own errors come back as they are.
    with pytest.raises(ConfigError, match="regions"):
        sampler.resolve(access_points, "ward", {**SMALL, "regions": []})


def test_a_sampling_past_its_deadline_is_killed_and_the_next_one_served(sampler, access_points):
    sampler.resolve(access_points, "ward", SMALL)  # spawned and warm
    first = sampler.pid
    sampler.timeout_s = 0.05
    start = time.perf_counter()
    with pytest.raises(ServerOverloaded, match=r"no answer within 0\.05 s") as caught:
        sampler.resolve(access_points, "big", circles(1))
    assert time.perf_counter() - start < 5.0  # killed, not waited for
    assert caught.value.headers["Retry-After"] == "1"
    assert sampler.pid is None
    sampler.timeout_s = 60.0
    site = sampler.resolve(access_points, "ward", SMALL)
    assert site.n_samples == resolve_runtime_ler(access_points, "ward", SMALL).n_samples
    assert sampler.pid not in (None, first)


def test_a_sampler_killed_mid_job_answers_503_and_a_fresh_one_serves_the_next(
    sampler, access_points
):
    sampler.resolve(access_points, "ward", SMALL)
    victim = sampler.pid
    assert victim is not None
    outcome: list[BaseException] = []

    def big() -> None:
        try:
            sampler.resolve(access_points, "big", circles(4))  # about 1.6 s of sampling
        except BaseException as exc:
            outcome.append(exc)

    worker = threading.Thread(target=big)
    worker.start()
    time.sleep(0.3)
    os.kill(victim, signal.SIGKILL)
    worker.join(30)
    assert len(outcome) == 1, outcome
    assert isinstance(outcome[0], ServerOverloaded), outcome
    assert "exit status -9" in str(outcome[0])
    assert sampler.resolve(access_points, "ward", SMALL).n_samples > 0
    assert sampler.pid not in (None, victim)


def test_a_put_is_sampled_by_the_workers_sampler_not_in_the_worker(tiny_config, tiny_store):
    settings = Settings(config=tiny_config, store=tiny_store, poll_interval_s=60)
    with TestClient(create_app(settings)) as client:
        runtime = client.app.state.runtime
        assert runtime.sampler.pid is None  # nothing defined yet: nothing spawned
        assert client.put("/lers/ward", json=SMALL).status_code == 202
        pid = runtime.sampler.pid
        assert pid is not None
        assert pid != os.getpid()
        # A definition over a limit is refused from its geometry: the sampler is not asked.
        os.kill(pid, signal.SIGSTOP)
        try:
            start = time.perf_counter()
            over = {**SMALL, "sampling_step": 1e-3}
            answer = client.put("/lers/over", json=over)
            assert time.perf_counter() - start < 10.0
        finally:
            os.kill(pid, signal.SIGCONT)
        assert answer.status_code == 422, answer.text
        assert "sampling_step" in answer.json()["error"]["message"]
    # The app's shutdown kills its sampler.
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _alive(pid):
        time.sleep(0.05)
    assert not _alive(pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie not yet reaped is dead too.
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat.split(")")[-1].split()[0] != "Z"


def test_a_poll_whose_sampler_fails_keeps_serving_the_previous_definition(
    tiny_config, tiny_store, tmp_path
):
    from tests.service.test_runtime import wait_ready

    store_url = str(tmp_path / "store")
    settings = Settings(config=tiny_config, store=store_url, poll_interval_s=60)
    with TestClient(create_app(settings)) as client:
        assert client.put("/lers/ward", json=SMALL).status_code == 202
        version = wait_ready(client, "ward")["basis_version"]
        runtime = client.app.state.runtime
        # Another worker redefines it while this worker's sampler hangs.
        moved = {**SMALL, "regions": [{"kind": "rectangle", "x": [40, 60], "y": [10, 30]}]}
        other = resolve_runtime_ler(load_config(tiny_config).access_points, "ward", moved)
        runtime.store.put_definition("ward", other.spec.model_dump(mode="json",
                                     exclude_none=True), other.fingerprint)  # fmt: skip
        runtime.sampler.timeout_s = 0.5
        pid = runtime.sampler.pid
        os.kill(pid, signal.SIGSTOP)
        try:
            client.app.state.engine.cache.refresh()
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        # Still served, from the version it had; the sampler was replaced.
        answer = client.post("/precoder", json={"ler_id": "ward", "user": [80.0, 5.0]})
        assert answer.status_code == 200, answer.text
        assert answer.json()["basis_version"] == version
        assert runtime.sampler.pid is None
        # The next poll resolves the new definition (a fresh sampler) and builds it.
        runtime.sampler.timeout_s = 60.0
        client.app.state.engine.cache.refresh()
        deadline = time.monotonic() + 60
        while client.get("/lers/ward").json()["fingerprint"] != other.fingerprint:
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert wait_ready(client, "ward")["basis_version"] != version
