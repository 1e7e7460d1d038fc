"""Builds on many machines: real Redis, real ``python -m precompute worker`` processes, real kills.

Every test has a key prefix of its own on the shared Redis (db 13), under
which the store's keys and the job queue's (Dramatiq's included: its
namespace is ``<prefix>:jobs``) live; all are deleted afterwards. Workers are
real processes started as an operator would; the store URL's ``write_pause_s``
(``tests.faults.paused``) makes a write pause with its record written and the
pointer not switched, so a test can catch a worker there. The LERs are small
(N <= 40, Q = 441): a build takes milliseconds, the pauses and the takeover
time are what take time (the kill tests give the workers ``--takeover-after
3``: the default 15 s is the same code path, five times longer).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
import yaml
from fastapi.testclient import TestClient
from threadpoolctl import threadpool_limits

from nearfield.decompose import build_basis
from precoder.config import load_config, parse_config, resolve_ler, resolve_lers
from precoder.jobs import BuildRequest, JobQueue
from precoder.store import open_store
from precompute.distributed import WorkerBuilder
from precompute.kit import EXIT_BUILD_FAILED, EXIT_STORE
from service.app import create_app
from service.settings import Settings
from tests.conftest import ROOT
from tests.faults import paused, shared_redis_prefix, wait_for
from tests.store_contract import assert_same_bits
from tests.test_precompute import SMALL, run_main, write_config

TAKEOVER_AFTER = ("--takeover-after", "3")
TAKEOVER_LIMIT_S = 20.0  # a killed worker's job must be running elsewhere within this


@pytest.fixture
def queue_url() -> Iterator[tuple[str, redis.Redis]]:
    """Return (store URL under a prefix of this test's own, a client); its keys deleted after."""
    with shared_redis_prefix("test-distributed") as (url, client):
        yield url, client


@pytest.fixture
def config(tmp_path) -> Path:
    return write_config(tmp_path / "small.yaml")


def _precompute(*args: str, env: dict | None = None, **popen) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "precompute", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        text=True,
        **popen,
    )


@contextlib.contextmanager
def running_workers(
    config: Path, url: str, log_dir: Path, count: int = 2, env: dict | None = None, *extra: str
) -> Iterator[list[subprocess.Popen]]:
    """Start ``count`` ``python -m precompute worker`` processes; yield them once all are live."""
    logs = [open(log_dir / f"worker-{i}.log", "w+") for i in range(count)]  # noqa: SIM115
    workers = [
        _precompute("worker", "--config", str(config), "--store", url, "--threads", "1", *extra,
                    env=env, stdout=subprocess.DEVNULL, stderr=log)
        for log in logs
    ]  # fmt: skip
    store = open_store(url)
    queue = JobQueue.for_store(store)
    try:

        def all_live() -> bool:
            for worker, log in zip(workers, logs, strict=True):
                assert worker.poll() is None, f"a worker exited:\n{Path(log.name).read_text()}"
            return {w.pid for w in queue.live_workers()} >= {w.pid for w in workers}

        wait_for(all_live, 60, "the workers to register")
        yield workers
    finally:
        for worker in workers:
            if worker.poll() is None:
                worker.terminate()
        for worker in workers:
            try:
                worker.wait(timeout=30)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait(timeout=30)
        for log in logs:
            log.close()
        store.close()


def _worker_pid(report_worker: str) -> int:
    """Return the pid of a job report's ``host pid N``."""
    return int(report_worker.rsplit(" ", 1)[1])


def _unswitched_record_written(client: redis.Redis, url: str, ler_id: str, known: set[str]):
    prefix = url.split("prefix=", 1)[1]

    def probe() -> bool:
        keys = client.keys(f"{prefix}:ler:{ler_id}:record:*")
        return any(k.decode().rsplit(":", 1)[1] not in known for k in keys)

    return probe


# -- the happy path ------------------------------------------------------------------------------


def test_distributed_run_builds_on_the_workers_and_prints_as_a_local_run(
    config, queue_url, tmp_path
):
    url, _ = queue_url
    store = open_store(url)
    sites = resolve_lers(load_config(config))
    with running_workers(config, url, tmp_path) as workers:
        client = _precompute("--config", str(config), "--store", url, "--distributed",
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
        out, err = client.communicate(timeout=120)
        assert client.returncode == 0, err
        lines = out.splitlines()
        assert lines[0].startswith("room-a: built N=40 Q=441 rank=")
        assert lines[1].startswith("room-b: built N=31 Q=441 rank=")
        assert "room-a: queued job " in err
        assert "room-a: started on " in err
        worker_pids = {w.pid for w in workers}
        for ler_id, site in sites.items():
            info = store.current(ler_id)
            assert f"version {info.version}" in out
            build = info.metadata["build"]
            assert build["pid"] in worker_pids  # a worker wrote it, not the client
            assert build["pid"] != client.pid
            assert build["seconds"] > 0
            assert (info.metadata["host"], info.metadata["pid"]) == (build["host"], build["pid"])
            # The very basis a local build of that LER gives (with the workers' one BLAS thread,
            # so that the products round alike).
            assert info.fingerprint == site.fingerprint
            with threadpool_limits(1):
                local = build_basis(site.array.positions_wl, site.points_wl)
            assert_same_bits(store.get(ler_id).basis, local)

        # Up to date: the same lines as a local run, and no job handed out.
        queue = JobQueue.for_store(store)
        last_job = queue.latest("room-a").job_id
        code, out, _ = run_main("--config", str(config), "--store", url, "--distributed")
        assert code == 0
        assert out.count(": unchanged ") == 2
        assert queue.latest("room-a").job_id == last_job

        # A runtime LER (the service's kind): its definition travels, the worker resolves it
        # against its own configuration's access points.
        definition = {
            "access_point": "ap-wall",
            "regions": [{"kind": "rectangle", "x": [70, 90], "y": [-5, 5]}],
            "sampling_step": 1.0,
            "threshold_db": -60,
        }
        runtime = parse_config({"access_points": SMALL["access_points"],
                                "lers": {"room-c": definition}})  # fmt: skip
        site_c = resolve_ler(runtime, "room-c")
        store.put_definition("room-c", definition, site_c.fingerprint)  # as the service does
        good, _ = queue.submit(BuildRequest("room-c", site_c.fingerprint, definition=definition))
        bad_definition = {**definition, "access_point": "ap-nowhere"}
        bad, _ = queue.submit(BuildRequest("room-d", site_c.fingerprint, definition=bad_definition))
        reports = queue.wait([good, bad])
        assert reports[good].state == "succeeded", reports[good]
        assert store.current("room-c").fingerprint == site_c.fingerprint
        assert reports[good].result["status"] == "built"
        assert reports[bad].state == "failed"
        assert "invalid definition of LER 'room-d'" in reports[bad].message
        assert "- access_point: unknown access point 'ap-nowhere'" in reports[bad].message
        assert store.current("room-d") is None

    # GET /ler/{id}/basis shows who built the version it serves.
    app = create_app(Settings(config=config, store=url))
    with TestClient(app, raise_server_exceptions=False) as http:
        answer = http.get("/ler/room-a/basis").json()
    assert answer["build"] == store.current("room-a").metadata["build"]
    assert answer["build"]["pid"] in worker_pids
    store.close()


# -- faults --------------------------------------------------------------------------------------


def test_a_worker_killed_mid_build_loses_no_job_and_leaves_no_partial_version(
    config, queue_url, tmp_path
):
    url, client = queue_url
    store = open_store(url)
    with threadpool_limits(1):  # as the workers, so that a rebuild gives the same bits
        assert run_main("--config", str(config), "--store", url, "--ler", "room-a")[0] == 0
    before = store.get("room-a")
    queue = JobQueue.for_store(store)
    with running_workers(config, paused(url, 2), tmp_path, 2, {}, *TAKEOVER_AFTER) as workers:
        submitter = _precompute(
            "--config", str(config), "--store", url, "--distributed", "--force", "--ler", "room-a",
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        # Catch the worker with its record written and the pointer not yet switched.
        wait_for(
            _unswitched_record_written(client, url, "room-a", {before.info.version}),
            60,
            "a worker to write its record",
            poll_s=0.01,
        )
        first = queue.latest("room-a")
        victim = next(w for w in workers if w.pid == _worker_pid(first.worker))
        victim.send_signal(signal.SIGKILL)
        killed_at = time.time()
        victim.wait(timeout=30)
        # The previous version is still the one served, whole.
        assert store.current("room-a") == before.info
        assert_same_bits(store.get("room-a").basis, before.basis)

        out, err = submitter.communicate(timeout=TAKEOVER_LIMIT_S + 60)
        assert submitter.returncode == 0, err
        final = queue.latest("room-a")
        assert final.job_id == first.job_id  # the same job, taken by the other worker
        assert final.state == "succeeded"
        assert final.attempts == 2
        survivor = next(w for w in workers if w is not victim)
        assert _worker_pid(final.worker) == survivor.pid
        assert final.started_at - killed_at < TAKEOVER_LIMIT_S
        assert "attempt 2" in err
        takeover_s = final.started_at - killed_at
        print(f"\nthe killed worker's job started on the other {takeover_s:.1f} s after the kill")

    new = store.current("room-a")
    assert new.version > before.info.version
    assert new.metadata["build"]["pid"] == survivor.pid
    assert f"room-a: built N=40 Q=441 rank={new.rank} " in out
    assert f"version {new.version}" in out
    # No partial version: the versions are the two whole builds, and the dead worker's
    # unswitched record was removed by the survivor (it held the LER's lock).
    assert [v.version for v in store.versions("room-a")] == [before.info.version, new.version]
    records = client.keys(f"{store.prefix}:ler:room-a:record:*")
    assert len(records) == 2
    assert_same_bits(store.get("room-a").basis, before.basis)  # same config, same basis
    store.close()


def test_a_duplicate_job_is_joined_not_built_twice(config, queue_url, tmp_path):
    url, _ = queue_url
    store = open_store(url)
    queue = JobQueue.for_store(store)
    assert run_main("--config", str(config), "--store", url, "--ler", "room-a")[0] == 0
    before = store.current("room-a")
    args = ("--config", str(config), "--store", url, "--distributed", "--force", "--ler", "room-a")
    with running_workers(config, paused(url, 2), tmp_path):
        first = _precompute(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        # Caught at a stage (the paused write): the joining client's first poll sees a stage,
        # not the start, and must still say which worker runs the job.
        running = wait_for(
            lambda: (
                (r := queue.latest("room-a")) is not None and r.state == "running" and r.stage and r
            ),
            60,
            "the first job to reach a stage",
        )
        second = _precompute(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        site = resolve_lers(load_config(config))["room-a"]
        joined_id, joined = queue.submit(BuildRequest("room-a", site.fingerprint, force=True))
        assert (joined_id, joined) == (running.job_id, True)
        (out1, err1), (out2, err2) = first.communicate(timeout=60), second.communicate(timeout=60)
        assert (first.returncode, second.returncode) == (0, 0), (err1, err2)
        assert f"room-a: joined job {running.job_id[:8]}" in err2
        assert f"room-a: started on {running.worker}\n" in err2
        assert out1 == out2  # the same build, the same version
        assert queue.report(running.job_id).attempts == 1

        # Exactly one new version; once that job is over, a new submission is a new job.
        versions = [v.version for v in store.versions("room-a")]
        assert versions[0] == before.version
        assert len(versions) == 2
        assert f"version {versions[1]}" in out1
        again, joined = queue.submit(BuildRequest("room-a", site.fingerprint, force=True))
        assert again != running.job_id
        assert not joined
        assert queue.wait([again])[again].state == "succeeded"
    assert len(store.versions("room-a")) == 3
    store.close()


def test_a_failed_build_is_reported_with_exit_1_naming_the_ler(config, queue_url, tmp_path):
    url, _ = queue_url
    # room-a's build may need 48 x 40 x 441 B = 847 kB, room-b's 656 kB: this worker's
    # limit refuses room-a only; the client (no limit set) sees a valid configuration.
    with running_workers(config, url, tmp_path, 1, {"PRECODER_MAX_STEERING_BYTES": "750000"}):
        code, out, err = run_main("--config", str(config), "--store", url, "--distributed")
    assert code == EXIT_BUILD_FAILED
    lines = out.splitlines()
    assert lines[0].startswith("room-a: FAILED N=40 Q=441: the worker cannot resolve the LER: ")
    assert "PRECODER_MAX_STEERING_BYTES" in lines[0]
    assert lines[1].startswith("room-b: built N=31 Q=441")
    problems = [line for line in err.splitlines() if line.startswith("precompute: error: ")]
    assert len(problems) == 1
    assert problems[0].startswith("precompute: error: room-a: failed: the worker cannot resolve")
    assert "Traceback" not in err
    store = open_store(url)
    assert store.current("room-a") is None
    report = JobQueue.for_store(store).latest("room-a")
    assert report.state == "failed"
    assert "PRECODER_MAX_STEERING_BYTES" in report.message
    store.close()


def test_a_runtime_lers_last_definition_wins(config, queue_url, tmp_path):
    url, _ = queue_url
    store = open_store(url)
    queue = JobQueue.for_store(store)
    ids, sites = [], []
    for x0 in (70, 75):  # two definitions of room-c, submitted in this order before any worker
        definition = {
            "access_point": "ap-wall",
            "regions": [{"kind": "rectangle", "x": [x0, x0 + 20], "y": [-5, 5]}],
            "sampling_step": 1.0,
            "threshold_db": -60,
        }
        data = {"access_points": SMALL["access_points"], "lers": {"room-c": definition}}
        sites.append(resolve_ler(parse_config(data), "room-c"))
        ids.append(queue.submit(BuildRequest("room-c", sites[-1].fingerprint,
                                             definition=definition))[0])  # fmt: skip
    # As the service does: the last definition is in the store (a runtime job whose LER is not
    # defined there any more is abandoned).
    store.put_definition("room-c", definition, sites[-1].fingerprint)
    with running_workers(config, url, tmp_path, 1):
        reports = queue.wait(ids)
    older, newer = (reports[i] for i in ids)
    assert older.state == "failed"
    assert older.message == f"superseded: LER 'room-c' was redefined (job {ids[1]})"
    assert newer.state == "succeeded"
    assert store.current("room-c").fingerprint == sites[1].fingerprint
    assert len(store.versions("room-c")) == 1
    store.close()


def test_a_worker_refuses_a_job_its_configuration_does_not_give(config, queue_url):
    url, _ = queue_url
    store = open_store(url)
    builder = WorkerBuilder(config, store)
    site = resolve_lers(load_config(config))["room-a"]
    wrong = builder(BuildRequest("room-a", "0" * 64))
    assert not wrong.succeeded
    assert "gives LER 'room-a' the fingerprint" in wrong.message
    assert "give the workers the submitter's configuration" in wrong.message
    assert store.current("room-a") is None

    # The worker reads its configuration again when the file changes.
    changed = yaml.safe_load(config.read_text())
    changed["lers"]["room-a"]["sampling_step"] = 2.0
    time.sleep(0.01)  # a new modification time
    write_config(config, changed)
    new_site = resolve_lers(load_config(config))["room-a"]
    assert new_site.fingerprint != site.fingerprint
    built = builder(BuildRequest("room-a", new_site.fingerprint))
    assert built.succeeded, built.message
    assert built.result["status"] == "built"
    assert store.current("room-a").fingerprint == new_site.fingerprint
    store.close()


def test_sigterm_lets_the_current_build_finish(config, queue_url, tmp_path):
    url, client = queue_url
    store = open_store(url)
    queue = JobQueue.for_store(store)
    with running_workers(config, paused(url, 2), tmp_path, 1) as (worker,):
        submitter = _precompute(
            "--config", str(config), "--store", url, "--distributed", "--ler", "room-a",
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        wait_for(_unswitched_record_written(client, url, "room-a", set()), 60, "the record write")
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(timeout=60) == 0
        stopped_at = time.time()
        out, err = submitter.communicate(timeout=60)
        assert submitter.returncode == 0, err
        log = (tmp_path / "worker-0.log").read_text()
    assert "SIGTERM: finishing the current build, then stopping" in log
    assert log.rstrip().endswith("stopped")
    report = queue.latest("room-a")
    assert report.state == "succeeded"
    assert report.ended_at < stopped_at  # it finished the build, then exited
    assert store.current("room-a").metadata["build"]["pid"] == worker.pid
    assert "room-a: built N=40 Q=441" in out
    assert queue.live_workers() == []
    store.close()


def test_sigterm_past_the_shutdown_timeout_hands_the_build_back(config, queue_url, tmp_path):
    url, client = queue_url
    store = open_store(url)
    queue = JobQueue.for_store(store)
    slow = paused(url, 2)
    with running_workers(
        config, slow, tmp_path, 2, {}, "--shutdown-timeout", "0.5", *TAKEOVER_AFTER
    ) as workers:
        submitter = _precompute(
            "--config", str(config), "--store", url, "--distributed", "--ler", "room-a",
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        wait_for(_unswitched_record_written(client, url, "room-a", set()), 60, "the record write")
        first = queue.latest("room-a")
        leaving = next(w for w in workers if w.pid == _worker_pid(first.worker))
        leaving.send_signal(signal.SIGTERM)
        assert leaving.wait(timeout=30) == 0
        left_at = time.time()
        assert store.current("room-a") is None  # its build did not finish
        out, err = submitter.communicate(timeout=TAKEOVER_LIMIT_S + 60)
        assert submitter.returncode == 0, err
        log = (tmp_path / f"worker-{workers.index(leaving)}.log").read_text()
    assert f"job {first.job_id} did not finish within the shutdown timeout" in log
    final = queue.latest("room-a")
    assert (final.job_id, final.state, final.attempts) == (first.job_id, "succeeded", 2)
    assert final.started_at - left_at < TAKEOVER_LIMIT_S
    stayed = next(w for w in workers if w is not leaving)
    assert store.current("room-a").metadata["build"]["pid"] == stayed.pid
    assert len(store.versions("room-a")) == 1
    assert f"version {store.current('room-a').version}" in out
    store.close()


def test_distributed_needs_a_redis_store_and_a_live_worker(config, queue_url, tmp_path):
    url, _ = queue_url
    code, out, err = run_main("--config", str(config), "--store", url, "--distributed")
    assert code == EXIT_STORE
    assert out == ""
    assert err.startswith(f"precompute: error: no build worker is alive on {url}: start one")
    assert "python -m precompute worker --config FILE --store" in err
    assert err.rstrip().endswith("(nothing was built)")
    assert open_store(url).ler_ids() == []
    code, _, err = run_main("--config", str(config), "--store", url, "--distributed",
                            "--wait-for-workers", "0.5")  # fmt: skip
    assert code == EXIT_STORE
    assert f"no build worker is alive on {url} within 0.5 s" in err

    file_store = str(tmp_path / "store")
    code, out, err = run_main("--config", str(config), "--store", file_store, "--distributed")
    assert code == EXIT_STORE
    assert "builds on many machines go through Redis: use a store URL redis://" in err
    assert out == ""

    worker = subprocess.run(
        [sys.executable, "-m", "precompute", "worker", "--config", str(config), "--store",
         file_store],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert worker.returncode == EXIT_STORE
    assert worker.stderr.startswith("precompute: error: builds on many machines go through Redis")
