"""Fixtures of the service tests: stores built by the real precompute CLI, live servers.

- ``paper_file_store`` / ``paper_redis_store`` (session): the paper's basis built once by
  ``python -m precompute`` into a temporary file store and into Redis (db 11 by default,
  ``PRECODER_TEST_SERVICE_REDIS_URL``, under a key prefix of its own, deleted at the end).
- ``paper_server`` (session, parametrised over both stores): ``python -m service`` on a free
  port serving that store.
- ``tiny_*``: a 32-element scenario whose basis builds in milliseconds, for app-level tests
  through ``fastapi.testclient.TestClient`` (the real app, lifespan included).
"""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis

from nearfield.decompose import build_basis
from precoder.config import LerSite, load_config, resolve_lers
from precoder.store import open_store
from tests.conftest import PAPER_CONFIG, ROOT
from tests.launch import ServerProcess

REDIS_URL = os.environ.get("PRECODER_TEST_SERVICE_REDIS_URL", "redis://127.0.0.1:6379/11")

TINY_CONFIG = """\
access_points:
  ap-small:
    unit: wavelength
    array: {kind: ula, elements: 32, spacing: 0.5, axis: y, center: [0, 0]}
lers:
  box:
    access_point: ap-small
    regions:
      - {kind: rectangle, x: [40, 60], y: [0, 20]}
    sampling_step: 2
    threshold_db: -40
"""


def run_precompute(store_url: str, *extra: str, config: Path = PAPER_CONFIG) -> str:
    """Run ``python -m precompute`` into ``store_url``; return its output (fail on error)."""
    result = subprocess.run(
        [sys.executable, "-m", "precompute", "--config", str(config), "--store", store_url,
         *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )  # fmt: skip
    assert result.returncode == 0, f"precompute failed:\n{result.stdout}\n{result.stderr}"
    return result.stdout + result.stderr


@pytest.fixture(scope="session")
def redis_client() -> Iterator[redis.Redis]:
    """A client of the test Redis database (the tests fail clearly without a server)."""
    client = redis.Redis.from_url(REDIS_URL)
    try:
        client.ping()
    except redis.ConnectionError as exc:
        pytest.fail(f"the service tests need Redis at {REDIS_URL} ({exc}); see .ci/run")
    yield client
    client.close()


@pytest.fixture(scope="session")
def redis_prefix(redis_client: redis.Redis) -> Iterator[str]:
    """A key prefix of this session's own; every key under it is deleted at the end."""
    prefix = f"test-service-{secrets.token_hex(4)}"
    yield prefix
    keys = list(redis_client.scan_iter(match=f"{prefix}*", count=1000))  # -paper too
    if keys:
        redis_client.delete(*keys)


@pytest.fixture(scope="session")
def paper_file_store(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A file store holding the paper's basis, built by the precompute CLI."""
    url = str(tmp_path_factory.mktemp("paper-store") / "store")
    run_precompute(url)
    return url


@pytest.fixture(scope="session")
def paper_redis_store(redis_client: redis.Redis, redis_prefix: str) -> str:
    """A Redis store URL holding the paper's basis, built by the precompute CLI."""
    url = f"{REDIS_URL}?prefix={redis_prefix}-paper"
    run_precompute(url)
    return url


@pytest.fixture(scope="session", params=["file", "redis"])
def paper_server(request: pytest.FixtureRequest) -> Iterator[ServerProcess]:
    """A live ``python -m service`` on the paper's scenario, once per store kind."""
    store = request.getfixturevalue(f"paper_{request.param}_store")
    with ServerProcess(PAPER_CONFIG, store) as server:
        yield server


@pytest.fixture(scope="session")
def paper_site() -> LerSite:
    """The paper's LER, resolved from config/paper.yaml."""
    return resolve_lers(load_config(PAPER_CONFIG))["room-a"]


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small configuration (N = 32, Q = 121) whose basis builds in milliseconds."""
    path = tmp_path_factory.mktemp("tiny") / "tiny.yaml"
    path.write_text(TINY_CONFIG, encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def tiny_site(tiny_config: Path) -> LerSite:
    """The small configuration's LER ``box``."""
    return resolve_lers(load_config(tiny_config))["box"]


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory: pytest.TempPathFactory, tiny_site: LerSite) -> str:
    """A file store holding the small LER's basis."""
    url = str(tmp_path_factory.mktemp("tiny-store") / "store")
    store = open_store(url)
    store.put("box", build_basis(tiny_site.array.positions_wl, tiny_site.points_wl))
    store.close()
    return url
