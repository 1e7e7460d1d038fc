"""Faults under a running ``python -m service``: corrupt new versions, a worker SIGKILLed.

- A corrupted record (flipped bytes, truncated, wrong dtype in its header) and
  then a damaged current pointer are made the store's NEW current version
  while the service runs and a client posts ``POST /precoder`` back to back,
  on both stores: each is refused, reported (one log line, the LER's message
  in ``GET /lers``, ``precoder_basis_refused_total``) and the previous good
  version keeps being served with zero failed requests; a good version
  written afterwards is served.
- A heavy-solver process SIGKILLed in the middle of an ``optimal`` solve: that
  request gets 503 ``solver_failed`` within a second (not the 504 of the
  deadline it would otherwise wait for), the next one is solved by a new
  process; SIGKILLed while idle: the next solve just takes a new process.
- One uvicorn worker of ``--workers 2`` SIGKILLed under load, then the other:
  the service keeps answering (the listening socket is shared, so new
  connections go to the live worker), uvicorn starts a replacement within
  about a second, ``/metrics`` shows the two live workers only. What a client
  sees is counted: the requests on the connections the dead worker held fail
  at the connection level (reset or closed, never an HTTP error), at most
  one per connection; sent again on a new connection, none fails.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest

from nearfield.basis import LerBasis
from precoder.store import BasisStore, codec, open_store
from precoder.store.common import new_version_info
from precoder.store.file import CURRENT_FILE, FileStore
from precoder.store.redis import RedisStore
from service.listen import per_worker_sockets
from tests.conftest import PAPER_CONFIG, ROOT
from tests.faults import Load, shared_redis_prefix, summarize, wait_for
from tests.launch import ServerProcess, get_status
from tests.store_contract import rewrite_header

TINY_BODY = {"ler_id": "box", "user": [30.0, -10.0]}
PAPER_BODY = {"ler_id": "room-a", "user": [2200.0, -200.0]}
FAST_POLL = {"PRECODER_POLL_INTERVAL_S": "0.25"}


# -- corrupt new versions -----------------------------------------------------------------------


def _flip_bytes(record: bytes) -> bytes:
    data = bytearray(record)
    for at in (len(data) // 3, len(data) // 2, len(data) - 100):
        data[at] ^= 0x5A
    return bytes(data)


def _truncate(record: bytes) -> bytes:
    return record[: len(record) * 2 // 3]


def _wrong_dtype(record: bytes) -> bytes:
    def to_complex64(header: dict) -> None:
        next(e for e in header["arrays"] if e["name"] == "B")["dtype"] = "<c8"

    return rewrite_header(record, to_complex64)  # checksums fixed: only the format check fails


CORRUPTIONS: dict[str, Callable[[bytes], bytes]] = {
    "flipped bytes": _flip_bytes,
    "truncated": _truncate,
    "wrong dtype in the header": _wrong_dtype,
}


def _replace_file(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.test-tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def install_as_current(
    store: BasisStore, ler_id: str, record: bytes | None, pointer: bytes
) -> None:
    """Make ``pointer`` the current pointer of ``ler_id``, its record ``record``, as a writer would.

    The record goes in first and the pointer switches after it (so the service
    can only ever read the damaged bytes, never a good copy of the version).
    """
    info = codec.info_from_json(pointer) if record is not None else None
    if isinstance(store, FileStore):
        if info is not None and record is not None:
            _replace_file(store.record_path(ler_id, info.version), record)
        _replace_file(store.root / ler_id / CURRENT_FILE, pointer)
        return
    assert isinstance(store, RedisStore)
    pipe = store._client.pipeline(transaction=True)
    if info is not None and record is not None:
        pipe.set(store.record_key(ler_id, info.version), record)
        pipe.hset(f"{store.prefix}:ler:{ler_id}:versions", info.version, pointer)
    pipe.set(f"{store.prefix}:ler:{ler_id}:current", pointer)
    pipe.execute()


def corrupt_new_version(
    store: BasisStore, ler_id: str, basis: LerBasis, corrupt: Callable[[bytes], bytes]
) -> str:
    """Write a new version of ``ler_id`` whose record is damaged by ``corrupt``; return it."""
    current = store.current(ler_id)
    info = new_version_info(ler_id, basis, None, current.version if current else None)
    install_as_current(store, ler_id, corrupt(codec.encode(info, basis)), codec.info_to_json(info))
    return info.version


@pytest.fixture(params=["file", "redis"])
def tiny_store_url(request, tmp_path: Path, tiny_store: str) -> Iterator[str]:
    """A store of each kind holding the tiny LER's basis (a copy: the test damages it)."""
    if request.param == "file":
        url = str(tmp_path / "store")
        shutil.copytree(tiny_store, url)
        yield url
        return
    with shared_redis_prefix("test-faults") as (url, _client):
        stored = open_store(tiny_store).get("box")
        open_store(url).put("box", stored.basis, stored.info.metadata)
        yield url


def refused_count(url: str) -> float:
    """Return ``precoder_basis_refused_total{ler_id="box"}`` (0 before the first refusal)."""
    text = httpx.get(f"{url}/metrics", timeout=30).text
    match = re.search(r'^precoder_basis_refused_total\{ler_id="box"\} (\S+)$', text, re.MULTILINE)
    return float(match[1]) if match else 0.0


def box_status(url: str) -> dict:
    """Return the ``GET /lers`` entry of the tiny LER."""
    (ler,) = httpx.get(f"{url}/lers", timeout=30).json()["lers"]
    return ler


def reason(ler: dict) -> str:
    """Return the check named in an LER's message ('... refused: WHERE: reason; serving ...')."""
    return ler["message"].split(": ", 2)[-1]


def test_corrupt_new_versions_are_refused_and_the_good_one_kept(tiny_config, tiny_store_url):
    store = open_store(tiny_store_url)
    good = store.get("box")
    report = []
    with (
        ServerProcess(tiny_config, tiny_store_url, env=FAST_POLL) as server,
        Load(server.port, "/precoder", TINY_BODY, threads=2) as load,
    ):
        for count, (name, corrupt) in enumerate(CORRUPTIONS.items(), start=1):
            written = time.monotonic()
            bad = corrupt_new_version(store, "box", good.basis, corrupt)
            ler = wait_for(
                lambda bad=bad: bad in (s := box_status(server.url))["message"] and s,
                what=f"the {name} record to be refused",
            )
            took = time.monotonic() - written
            assert (ler["status"], ler["basis_version"]) == ("ready", good.info.version)
            assert f"version {bad} refused" in ler["message"]
            assert refused_count(server.url) == count
            assert f"LER box: version {bad} refused" in server.log_tail(20000)
            assert httpx.get(f"{server.url}/readyz", timeout=30).status_code == 200
            report.append(f"{name}: refused {took:.2f} s after the write: {reason(ler)}")

        garbage = b'{"ler_id": "box", "vers'
        install_as_current(store, "box", None, garbage)
        ler = wait_for(
            lambda: "damaged current pointer" in (s := box_status(server.url))["message"] and s,
            what="the damaged pointer to be reported",
        )
        assert (ler["status"], ler["basis_version"]) == ("ready", good.info.version)
        report.append(f"damaged current pointer: reported: {reason(ler)}")
        time.sleep(1.0)  # a few polls: logged once, not at every poll
        assert server.log_tail(20000).count("damaged current pointer") == 1, server.log_tail()

        served_good = load.requests()
        fixed = store.put("box", good.basis).version  # a real write repairs the pointer
        wait_for(
            lambda: box_status(server.url)["basis_version"] == fixed, what="the repaired version"
        )
        assert box_status(server.url)["message"] == ""
        wait_for(lambda: any(r.version == fixed for r in load.requests()), what="the new version")
    requests = load.stop()
    print(
        f"\n{type(store).__name__}: corrupt new versions while serving: {summarize(requests)}\n  "
        + "\n  ".join(report)
    )
    assert all(r.ok for r in requests), [r for r in requests if not r.ok][:3]
    assert {r.version for r in served_good} == {good.info.version}


# -- a worker SIGKILLed under load ------------------------------------------------------------


def live_workers(server: ServerProcess) -> list[psutil.Process]:
    """Return the live uvicorn worker processes of ``server`` (children of its supervisor)."""
    assert server.process is not None
    workers = []
    for child in psutil.Process(server.process.pid).children():
        with contextlib.suppress(psutil.Error):
            if child.status() != psutil.STATUS_ZOMBIE and "spawn_main" in " ".join(child.cmdline()):
                workers.append(child)
    return workers


def metrics_workers(url: str) -> dict[str, str]:
    """Return {pid: version} of room-a's ``precoder_basis_loaded`` gauges in ``/metrics``."""
    text = httpx.get(f"{url}/metrics", timeout=30).text
    loaded = re.findall(
        r'^precoder_basis_loaded\{ler_id="room-a",pid="(\d+)",version="([^"]+)"\} 1\.0$',
        text,
        re.MULTILINE,
    )
    return dict(loaded)


def test_a_worker_killed_under_load_costs_at_most_its_connections(paper_file_store):
    version = open_store(paper_file_store).current("room-a").version
    threads = 4
    marks: list[tuple[int, float, float]] = []  # (victim pid, killed at, replaced at)
    with ServerProcess(PAPER_CONFIG, paper_file_store, workers=2) as server:
        wait_for(lambda: len(metrics_workers(server.url)) == 2, 120, "both workers to load")
        # Optimal solves give the workers heavy-solver processes, which must not outlive them.
        for _ in range(2):
            response = httpx.post(f"{server.url}/precoder/optimal", json=PAPER_BODY, timeout=120)
            assert response.status_code == 200, response.text
        originals = live_workers(server)
        assert len(originals) == 2
        heavy = [p for w in originals for p in w.children(recursive=True)]
        with Load(
            server.port, "/precoder", PAPER_BODY, threads=threads, retry_connection_errors=True
        ) as load:
            for victim in originals:
                calm = marks[-1][2] + 2.0 if marks else 0.0  # 2 s of load since the last recovery
                wait_for(lambda c=calm: len(load.requests(start=c)) > 100, what="steady load")
                killed = time.monotonic()
                victim.send_signal(signal.SIGKILL)
                wait_for(
                    lambda v=victim: (
                        len(ws := live_workers(server)) == 2 and v.pid not in {w.pid for w in ws}
                    ),
                    what="uvicorn to start a replacement worker",
                )
                wait_for(
                    lambda v=victim: (
                        len(m := metrics_workers(server.url)) == 2 and str(v.pid) not in m
                    ),
                    what="the replacement to serve (and /metrics to forget the dead worker)",
                )
                marks.append((victim.pid, killed, time.monotonic()))
            wait_for(lambda: len(load.requests(start=marks[-1][2] + 2.0)) > 100, what="load")
        requests = load.stop()
        assert set(metrics_workers(server.url).values()) == {version}
        assert not {w.pid for w in live_workers(server)} & {w.pid for w in originals}
        wait_for(lambda: not any(p.is_running() for p in heavy), what="the dead workers' helpers")

    lines = [f"\n--workers 2, {threads} keep-alive clients, each worker SIGKILLed in turn: "
             f"{summarize(requests)}"]  # fmt: skip
    for (pid, killed, replaced), after in zip(marks, [*marks[1:], (0, np.inf, 0)], strict=True):
        around = load.requests(killed - 1.0, after[1] - 1.0)  # this kill's, not the next one's
        first_failed = [r for r in around if r.attempts > 1]
        lines.append(
            f"  worker {pid} killed: replacement serving {replaced - killed:.1f} s later; "
            f"{summarize(around)}; first-attempt failures: "
            + (", ".join(sorted({r.error.split(":")[0] for r in first_failed})) or "none")
        )
        assert len(first_failed) <= threads, first_failed  # at most one per connection
    lines.append(f"  heavy-solver processes of the killed workers: {len(heavy)}, none left")
    print("\n".join(lines))
    assert all(r.ok for r in requests), [r for r in requests if not r.ok][:3]  # after one retry
    assert {r.status for r in requests} == {200}
    assert {r.version for r in requests} == {version}


def _tcp(worker: psutil.Process, port: int, status: str) -> int:
    """Return how many of ``worker``'s TCP sockets on local ``port`` are in ``status``."""
    return sum(
        1 for c in worker.net_connections(kind="tcp") if c.laddr.port == port and c.status == status
    )


#: Where the workers listen on sockets of their own (the kernel migrates a closed one's queue).
needs_migrating_listeners = pytest.mark.skipif(
    not per_worker_sockets(),
    reason="net.ipv4.tcp_migrate_req is not 1 here: the workers share uvicorn's socket "
    "(test_the_workers_own_sockets_in_a_namespace_that_migrates_listeners runs these)",
)


def _listening_socket(worker: psutil.Process, port: int) -> str:
    """Return the ``socket:[inode]`` of ``worker``'s listening socket on ``port``."""
    (fd,) = [c.fd for c in worker.net_connections(kind="tcp")
             if c.laddr.port == port and c.status == psutil.CONN_LISTEN]  # fmt: skip
    return os.readlink(f"/proc/{worker.pid}/fd/{fd}")


@needs_migrating_listeners
def test_connections_opened_at_once_are_shared_by_the_workers(paper_file_store):
    """64 keep-alive connections opened in one burst: each worker takes a fair share.

    On one shared listening socket the first worker awake accepted nearly all of a
    burst (9-16 of 16, docs/operations.md); with a socket each (service.listen) the
    kernel hashes them over the workers: at most 48 of 64 on one (a fair split exceeds
    that with a probability of 4e-5).
    """
    connections = 64
    with ServerProcess(PAPER_CONFIG, paper_file_store, workers=2) as server:
        wait_for(lambda: len(metrics_workers(server.url)) == 2, 120, "both workers to load")
        workers = live_workers(server)
        wait_for(
            lambda: all(_tcp(w, server.port, psutil.CONN_LISTEN) == 1 for w in workers),
            60,
            "both workers to listen",
        )
        # Each on a socket of its own: two sockets (inodes), not one shared.
        assert len({_listening_socket(w, server.port) for w in workers}) == 2
        clients = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(connections)]
        try:
            for client in clients:
                client.sendall(b"GET /healthz HTTP/1.1\r\nHost: test\r\n\r\n")
            for client in clients:
                assert client.recv(4096).startswith(b"HTTP/1.1 200")
            shares = [_tcp(w, server.port, psutil.CONN_ESTABLISHED) for w in workers]
        finally:
            for client in clients:
                client.close()
    print(f"\n{connections} connections opened at once over 2 workers: {shares}")
    assert sum(shares) == connections
    assert max(shares) <= 48, shares


@needs_migrating_listeners
@pytest.mark.parametrize("workers", [1, 2])
def test_a_second_server_on_the_port_of_a_running_one_fails_to_start(paper_file_store, workers):
    """The workers' SO_REUSEPORT sockets must not let a second server join their group."""
    with ServerProcess(PAPER_CONFIG, paper_file_store, workers=2) as server:
        second = subprocess.run(
            [sys.executable, "-m", "service", "--config", str(PAPER_CONFIG), "--store",
             paper_file_store, "--port", str(server.port), "--workers", str(workers)],
            cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip
        assert second.returncode != 0
        assert "address already in use" in second.stderr.lower(), second.stderr[-2000:]
        assert get_status(server.port, "/healthz") == 200  # the first one serves on


def test_the_workers_own_sockets_in_a_namespace_that_migrates_listeners(tmp_path):
    """The per-worker sockets' tests, and the killed worker's, where the kernel migrates.

    Run in a network namespace of their own (``unshare --net``: loopback only, its own
    ``net.ipv4.tcp_migrate_req = 1``), as a pytest of those tests alone: the balance, a
    second server on the port, and a worker SIGKILLed under load costing at most its
    connections with a retry that succeeds (the connections queued at its socket move to
    the other worker's).
    """
    if per_worker_sockets():
        pytest.skip("this host migrates listeners: the tests ran as they are")
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.fail("needs util-linux's unshare and iproute2's ip (a machine of this class)")
    tests = ("shared_by_the_workers or second_server_on_the_port or "
             "worker_killed_under_load")  # fmt: skip
    inner = (
        "ip link set lo up && sysctl -qw net.ipv4.tcp_migrate_req=1 && "
        f"{shlex.quote(sys.executable)} -m pytest -q -s -p no:cacheprovider -rs "
        f"--basetemp={shlex.quote(str(tmp_path / 'inner'))} "
        f"tests/service/test_faults.py -k {shlex.quote(tests)}"
    )
    done = subprocess.run(
        ["unshare", "--net", "sh", "-c", inner], cwd=ROOT, capture_output=True, text=True,
        timeout=900, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert re.search(r"\b4 passed\b", done.stdout), done.stdout[-2000:]
    assert "skipped" not in done.stdout, done.stdout[-2000:]
    print("\n" + "\n".join(line for line in done.stdout.splitlines() if "connection" in line))


def solver_processes(server: ServerProcess) -> list[psutil.Process]:
    """Return the heavy-solver processes of a one-worker server (its spawned children)."""
    assert server.process is not None
    children = psutil.Process(server.process.pid).children()
    return [p for p in children if "spawn_main" in " ".join(p.cmdline())]


def _dead(process: psutil.Process) -> bool:
    """Return whether ``process`` is gone or a zombie (dead, not yet reaped by its parent)."""
    try:
        return process.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_a_heavy_solver_process_killed_mid_solve_or_idle(paper_file_store):
    with (
        ServerProcess(PAPER_CONFIG, paper_file_store) as server,
        httpx.Client(base_url=server.url, timeout=120) as client,
    ):
        warm = client.post("/precoder/optimal", json=PAPER_BODY)
        assert warm.status_code == 200, warm.text
        (solver,) = solver_processes(server)  # one slot

        started = time.monotonic()
        killer = threading.Timer(0.3, solver.send_signal, (signal.SIGKILL,))
        killer.start()
        response = client.post("/precoder/optimal", json=PAPER_BODY)
        mid_solve = time.monotonic() - started
        killer.join()
        assert response.status_code == 503, response.text
        assert response.json()["error"]["code"] == "solver_failed"
        assert "died while solving" in response.json()["error"]["message"]
        assert client.post("/precoder", json=PAPER_BODY).status_code == 200
        again = client.post("/precoder/optimal", json=PAPER_BODY)
        assert again.status_code == 200, again.text  # a new process took it

        # Killed while idle (the OOM killer's favourite: it holds a basis): the next solve
        # is simply run by a new process.
        (solver,) = solver_processes(server)
        solver.send_signal(signal.SIGKILL)
        wait_for(lambda: _dead(solver), what="the idle solver process to die")
        started = time.monotonic()
        after_idle = client.post("/precoder/optimal", json=PAPER_BODY)
        idle_took = time.monotonic() - started
        assert after_idle.status_code == 200, after_idle.text
    print(
        f"\nheavy-solver process SIGKILLed 0.3 s into a solve: 503 solver_failed {mid_solve:.2f} s "
        f"after the request (not the 60 s deadline), the next optimal request answered 200; "
        f"killed while idle: the next one answered 200 in {idle_took:.1f} s (a new process)"
    )
    assert mid_solve < 10
