"""Start and stop a real ``python -m service`` server in a subprocess (benchmarks and tests).

:func:`build_config` writes a configuration and builds every LER's basis into a file
store beside it (in-process, as ``python -m precompute`` does), for a server to serve.

:class:`ServerProcess` runs the server on a free loopback port, waits until it
answers (``/readyz`` 200, or just ``/healthz`` when asked), and stops it with
SIGTERM (SIGKILL after a grace period). Its output goes to a log file whose
tail is included in any startup error, so a failing start says why.
"""

from __future__ import annotations

import contextlib
import http.client
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

import yaml

from precoder.build import BuildTask, Status, run
from precoder.config import LerSite, load_config, resolve_lers
from precoder.store import open_store

ROOT = Path(__file__).resolve().parents[1]


def build_config(
    directory: Path, config: Mapping[str, Any]
) -> tuple[Path, str, dict[str, LerSite]]:
    """Write ``config`` to ``directory`` and build all its LERs into a file store there.

    Returns the configuration's path, the store's URL and the resolved LERs.
    """
    path = directory / "config.yaml"
    path.write_text(yaml.safe_dump(dict(config)), encoding="utf-8")
    sites = resolve_lers(load_config(path))
    store_url = str(directory / "store")
    store = open_store(store_url)
    try:
        outcomes = run(store, store_url, [BuildTask.from_site(site) for site in sites.values()])
    finally:
        store.close()
    failed = [f"{o.ler_id}: {o.message}" for o in outcomes
              if o.status not in (Status.BUILT, Status.UNCHANGED)]  # fmt: skip
    if failed:
        raise RuntimeError(f"building the bases failed: {failed}")
    return path, store_url, sites


def free_port() -> int:
    """Return a TCP port that was free on 127.0.0.1 a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def get_status(port: int, path: str, timeout_s: float = 5.0) -> int | None:
    """Return the HTTP status of ``GET path`` on 127.0.0.1:port, or None if it does not answer."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
    try:
        conn.request("GET", path)
        response = conn.getresponse()
        response.read()
        return response.status
    except OSError:
        return None
    finally:
        conn.close()


_LOADED = re.compile(r"^precoder_basis_loaded\{(?P<labels>[^}]*)\} 1\.0$", re.MULTILINE)
_LABEL = re.compile(r'(\w+)="([^"]*)"')


def workers_serving(url: str, ler_id: str, timeout_s: float = 30.0) -> dict[str, str]:
    """Return ``{worker pid: basis version}`` of ``ler_id`` from a server's ``/metrics``.

    ``url`` is the server's ``http://host:port``; its multiprocess metrics name every
    worker's loaded version (``precoder_basis_loaded``).
    """
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname or "127.0.0.1", parts.port, timeout=timeout_s)
    try:
        conn.request("GET", "/metrics")
        text = conn.getresponse().read().decode()
    finally:
        conn.close()
    serving = {}
    for match in _LOADED.finditer(text):
        labels = dict(_LABEL.findall(match["labels"]))
        if labels.get("ler_id") == ler_id:
            serving[labels["pid"]] = labels["version"]
    return serving


class ServerProcess:
    """A ``python -m service`` subprocess on a free port of 127.0.0.1.

    Parameters
    ----------
    config : path
        The YAML configuration.
    store : str
        Store URL.
    workers : int
        uvicorn workers.
    env : mapping, optional
        Extra environment variables (``PRECODER_*`` settings, ...).
    wait_ready : bool
        Wait for ``/readyz`` 200 (default) or only for ``/healthz`` 200.
    startup_timeout_s : float
        How long to wait for the server to answer.
    extra_args : sequence of str
        More command-line flags.
    """

    def __init__(
        self,
        config: str | os.PathLike[str],
        store: str,
        workers: int = 1,
        env: Mapping[str, str] | None = None,
        wait_ready: bool = True,
        startup_timeout_s: float = 120.0,
        extra_args: Sequence[str] = (),
    ) -> None:
        self.config = str(config)
        self.store = store
        self.workers = workers
        self.env = dict(env or {})
        self.wait_ready = wait_ready
        self.startup_timeout_s = startup_timeout_s
        self.extra_args = list(extra_args)
        self.port = free_port()
        self.process: subprocess.Popen[bytes] | None = None
        self._log = tempfile.NamedTemporaryFile(prefix="precoder-server-", suffix=".log")  # noqa: SIM115

    @property
    def url(self) -> str:
        """Base URL, e.g. ``http://127.0.0.1:41234``."""
        return f"http://127.0.0.1:{self.port}"

    def log_tail(self, max_bytes: int = 4000) -> str:
        """Return the end of the server's output."""
        self._log.flush()
        data = Path(self._log.name).read_bytes()
        return data[-max_bytes:].decode("utf-8", "replace")

    def start(self) -> ServerProcess:
        """Start the server and wait until it answers; return self."""
        command = [
            sys.executable, "-m", "service",
            "--config", self.config,
            "--store", self.store,
            "--port", str(self.port),
            "--workers", str(self.workers),
            *self.extra_args,
        ]  # fmt: skip
        env = {**os.environ, **self.env}
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
        self.process = subprocess.Popen(
            command,
            cwd=ROOT,
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: workers can be killed with it
        )
        path = "/readyz" if self.wait_ready else "/healthz"
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    f"server exited with status {self.process.returncode}:\n{self.log_tail()}"
                )
            if get_status(self.port, path, timeout_s=2.0) == 200:
                return self
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(
            f"server did not answer {path} with 200 within {self.startup_timeout_s} s:\n"
            f"{self.log_tail()}"
        )

    def stop(self, grace_s: float = 15.0) -> None:
        """Stop the server (SIGTERM, then SIGKILL of its process group after ``grace_s``)."""
        if self.process is None:
            return
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=grace_s)
        # Whatever the server started (uvicorn workers, heavy-solver processes) goes too.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=grace_s)

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
        self._log.close()
