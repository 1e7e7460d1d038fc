"""``python -m precompute``: builds, skips, exit codes and messages, locks, and a crash mid-write.

Small configurations in tmp_path keep every run fast; the stores are real
(a directory, the Redis server of test_store_redis.py).
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import redis
import yaml

from precoder.build import BuildTask, Status, build_one
from precoder.config import load_config, resolve_lers
from precoder.store import open_store
from precoder.store.file import FileStore
from precompute.cli import main
from precompute.kit import EXIT_LOCKED, EXIT_STORE, EXIT_USAGE
from tests.conftest import ROOT
from tests.faults import paused
from tests.store_contract import assert_same_bits
from tests.test_store_redis import REDIS_URL

SMALL = {
    "access_points": {
        "ap-wall": {
            "unit": "wavelength",
            "array": {"kind": "ula", "elements": 40, "spacing": 0.5, "axis": "y"},
        },
        "ap-roof": {
            "unit": "m",
            "frequency_hz": 30.0e9,
            "array": {"kind": "positions", "positions": [[0.0, y / 100] for y in range(-15, 16)]},
        },
    },
    "lers": {
        "room-a": {
            "access_point": "ap-wall",
            "regions": [{"kind": "rectangle", "x": [60, 80], "y": [-10, 10]}],
            "sampling_step": 1.0,
            "threshold_db": -60,
        },
        "room-b": {
            "access_point": "ap-roof",
            "regions": [{"kind": "rectangle", "x": [0.5, 0.7], "y": [-0.1, 0.1]}],
            "sampling_step": 0.01,
            "threshold_db": -50,
        },
    },
}


def write_config(path: Path, data: dict = SMALL) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def config(tmp_path) -> Path:
    return write_config(tmp_path / "small.yaml")


def run_main(*args: str) -> tuple[int, str, str]:
    """Run the CLI in this process; return (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    code = main(list(args), stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def run_process(*args: str, env: dict | None = None, timeout: float = 120):
    """Run ``python -m precompute`` as a process; return the CompletedProcess."""
    return subprocess.run(
        [sys.executable, "-m", "precompute", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def start_process(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "precompute", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for(condition, timeout: float = 60.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


# -- builds and skips ---------------------------------------------------------------------------


def test_builds_every_ler_then_skips_unchanged_then_force_writes_new(tmp_path, config):
    store_dir = tmp_path / "store"
    code, out, err = run_main("--config", str(config), "--store", str(store_dir))
    assert code == 0, err
    lines = out.splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("room-a: built N=40 Q=441 rank=")
    assert lines[1].startswith("room-b: built N=31 Q=441 rank=")
    store = FileStore(store_dir)
    first = {ler: store.current(ler) for ler in ("room-a", "room-b")}
    assert " s (steering " in out
    for info in first.values():
        assert f"version {info.version}" in out
        assert f"rank={info.rank} " in out
    meta = first["room-b"].metadata
    assert meta["access_point"] == "ap-roof"
    assert meta["method"] == "randomized"
    assert meta["build_seconds"] > 0
    assert set(meta["stage_seconds"]) == {"steering", "decompose", "residual"}
    assert meta["sigma_rel_threshold"] == 1e-10
    assert meta["unit"] == "m"
    assert first["room-b"].created_at.endswith("Z")
    # Progress went to stderr as plain lines (not a terminal), one per LER and stage.
    for stage in ("steering", "decompose", "residual", "write"):
        assert f"room-a: {stage}" in err

    code, out, _ = run_main("--config", str(config), "--store", str(store_dir))
    assert code == 0
    assert "room-a: unchanged N=40 Q=441" in out
    assert f"version {first['room-a'].version} kept" in out
    assert [store.current(ler) for ler in first] == list(first.values())

    code, out, _ = run_main("--config", str(config), "--store", str(store_dir), "--force")
    assert code == 0
    assert out.count(": built ") == 2
    for ler, info in first.items():
        assert store.current(ler).version > info.version
        assert len(store.versions(ler)) == 2


def test_threshold_change_keeps_the_basis_but_a_new_grid_rebuilds(tmp_path, config):
    store_dir = str(tmp_path / "store")
    assert run_main("--config", str(config), "--store", store_dir)[0] == 0
    changed = yaml.safe_load(config.read_text())
    changed["lers"]["room-a"]["threshold_db"] = -70  # not part of the basis
    changed["lers"]["room-b"]["sampling_step"] = 0.02
    code, out, _ = run_main("--config", str(write_config(config, changed)), "--store", store_dir)
    assert code == 0
    assert "room-a: unchanged" in out
    assert "room-b: built N=31 Q=121" in out


def test_stored_basis_is_the_one_the_config_gives(tmp_path, config):
    from nearfield.decompose import build_basis

    store_dir = str(tmp_path / "store")
    assert run_main("--config", str(config), "--store", store_dir, "--ler", "room-a")[0] == 0
    site = resolve_lers(load_config(config))["room-a"]
    stored = open_store(store_dir).get("room-a")
    assert stored.info.fingerprint == site.fingerprint
    assert_same_bits(stored.basis, build_basis(site.array.positions_wl, site.points_wl))


def test_only_the_named_lers_are_built(tmp_path, config):
    store_dir = tmp_path / "store"
    code, out, _ = run_main("--config", str(config), "--store", str(store_dir), "--ler", "room-b")
    assert code == 0
    assert out.startswith("room-b: built")
    assert "room-a" not in out
    assert FileStore(store_dir).ler_ids() == ["room-b"]


def test_damaged_stored_record_is_rebuilt_not_skipped(tmp_path, config):
    store_dir = tmp_path / "store"
    assert run_main("--config", str(config), "--store", str(store_dir), "--ler", "room-a")[0] == 0
    store = FileStore(store_dir)
    path = store.record_path("room-a", store.current("room-a").version)
    path.write_bytes(path.read_bytes()[:-10])
    code, out, _ = run_main("--config", str(config), "--store", str(store_dir), "--ler", "room-a")
    assert code == 0
    assert "room-a: built" in out
    store.get("room-a")  # intact again


def test_damaged_current_pointer_is_rebuilt_and_repaired(tmp_path, config):
    store_dir = tmp_path / "store"
    assert run_main("--config", str(config), "--store", str(store_dir), "--ler", "room-a")[0] == 0
    (store_dir / "room-a" / "current.json").write_text("{")
    code, out, err = run_main("--config", str(config), "--store", str(store_dir), "--ler", "room-a")
    assert code == 0, err
    assert "room-a: built" in out
    assert FileStore(store_dir).get("room-a").info.fingerprint


def test_jobs_build_in_parallel_processes(tmp_path, config):
    process = start_process("--config", str(config), "--store", str(tmp_path / "s"), "--jobs", "2")
    out, err = process.communicate(timeout=120)
    assert process.returncode == 0, err
    assert out.count(": built ") == 2
    store = FileStore(tmp_path / "s")
    assert store.ler_ids() == ["room-a", "room-b"]
    for ler in ("room-a", "room-b"):
        assert store.current(ler).metadata["pid"] != process.pid  # built by a worker process


def test_env_variables_give_the_config_and_the_store(tmp_path, config):
    store_dir = tmp_path / "from-env"
    result = run_process(
        "--ler", "room-a", env={"PRECODER_CONFIG": str(config), "PRECODER_STORE": str(store_dir)}
    )
    assert result.returncode == 0, result.stderr
    assert FileStore(store_dir).ler_ids() == ["room-a"]


def test_progress_bars_on_a_terminal(tmp_path, config):
    import pty

    leader, follower = pty.openpty()
    process = subprocess.Popen(
        [sys.executable, "-m", "precompute", "--config", str(config), "--store", str(tmp_path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=follower,
        text=True,
    )
    os.close(follower)
    chunks = []
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the terminal closes with the process
            break
        if not chunk:
            break
        chunks.append(chunk)
    out, _ = process.communicate(timeout=60)
    os.close(leader)
    terminal = b"".join(chunks).decode(errors="replace")
    assert process.returncode == 0
    assert "room-a (N=40, Q=441)" in terminal
    assert "4/4" in terminal
    assert "built" in terminal
    assert "[  " not in terminal  # no plain log lines on a terminal
    assert out.count(": built ") == 2


# -- refusals -----------------------------------------------------------------------------------


def _assert_clean_failure(result: subprocess.CompletedProcess, code: int, *phrases: str):
    assert result.returncode == code, (result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    assert result.stderr.startswith("precompute: error: ")
    for phrase in phrases:
        assert phrase in result.stderr


def test_bad_config_is_refused_with_the_key_and_reason(tmp_path):
    bad = yaml.safe_load(yaml.safe_dump(SMALL))
    bad["access_points"]["ap-wall"]["array"]["elements"] = -3
    result = run_process("--config", str(write_config(tmp_path / "bad.yaml", bad)))
    _assert_clean_failure(result, EXIT_USAGE, "access_points.ap-wall.array.elements")


@pytest.mark.parametrize(
    ("args", "phrase"),
    [
        (["--config", "/nonexistent/x.yaml"], "does not exist"),
        ([], "no configuration: pass --config FILE or set PRECODER_CONFIG"),
    ],
)
def test_missing_config_is_refused(args, phrase):
    env_without = {k: v for k, v in os.environ.items() if k != "PRECODER_CONFIG"}
    result = subprocess.run(
        [sys.executable, "-m", "precompute", *args],
        cwd=ROOT,
        env=env_without,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    _assert_clean_failure(result, EXIT_USAGE, phrase)


def test_unknown_ler_is_refused(config):
    code, out, err = run_main("--config", str(config), "--ler", "room-z")
    assert code == EXIT_USAGE
    assert "unknown LER 'room-z' (configured: room-a, room-b)" in err
    assert out == ""


def test_unreachable_redis_is_reported_before_building(config):
    result = run_process("--config", str(config), "--store", "redis://127.0.0.1:1/0")
    _assert_clean_failure(
        result, EXIT_STORE, "cannot reach Redis at redis://127.0.0.1:1/0", "nothing was built"
    )
    assert result.stdout == ""


def test_unwritable_store_directory_is_reported(tmp_path, config):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    code, _, err = run_main("--config", str(config), "--store", str(blocker / "store"))
    assert code == EXIT_STORE
    assert "not a directory" in err


def test_unsupported_store_url_is_refused(config):
    code, _, err = run_main("--config", str(config), "--store", "s3://bucket/bases")
    assert code == EXIT_USAGE
    assert "unsupported store URL 's3://bucket/bases'" in err


def test_a_failed_build_is_an_outcome_with_a_message(tmp_path, config):
    site = resolve_lers(load_config(config))["room-a"]
    task = BuildTask.from_site(site)
    empty = BuildTask(
        task.ler_id,
        task.access_point_id,
        task.radio,
        task.points_wl[:0],
        task.fingerprint,
        task.metadata,
    )
    store = FileStore(tmp_path)
    outcome = build_one(store, empty)
    assert outcome.status is Status.FAILED
    assert "the basis build failed: the LER has no sample points" in outcome.message
    assert store.current("room-a") is None


# -- concurrency and crashes ----------------------------------------------------------------------


def test_two_runs_at_once_one_wins_the_other_reports_the_lock(config, crash_store):
    url, store, _ = crash_store
    args = ("--config", str(config), "--store", url, "--ler", "room-a")
    assert run_main(*args)[0] == 0
    before = store.get("room-a")
    slow = ("--config", str(config), "--store", paused(url, 4), "--ler", "room-a")
    # Both start at the same moment; whichever takes the lock pauses half-way through its
    # write, so the other surely finds the lock taken.
    runs = [start_process(*slow, "--force") for _ in range(2)]
    done = [(run.pid, *run.communicate(timeout=120), run.returncode) for run in runs]
    (winner, won, _, won_code), (_, lost, lost_err, lost_code) = sorted(done, key=lambda d: d[3])
    assert (won_code, lost_code) == (0, EXIT_LOCKED), done
    assert "room-a: built" in won
    assert lost.startswith(
        f"room-a: LOCKED N=40 Q=441: LER 'room-a' is being written by another precompute "
        f"(pid {winner} on"
    )
    assert "Traceback" not in lost_err
    assert lost_err.count("precompute: error: room-a: locked: ") == 1

    # No mixed record: exactly one new version, the winner's, whole and bit for bit the build.
    new = store.current("room-a")
    assert [v.version for v in store.versions("room-a")] == [before.info.version, new.version]
    assert new.metadata["pid"] == winner
    assert_same_bits(store.get("room-a").basis, before.basis)


@pytest.fixture(params=["file", "redis"])
def crash_store(request, tmp_path):
    """Return (store URL, store, a probe that says when a new record is partly written)."""
    if request.param == "file":
        store = FileStore(tmp_path / "store")

        def partly_written(known: str) -> bool:
            ler_dir = store.root / "room-a"
            return any(
                ".tmp-" in n and (ler_dir / n).stat().st_size > 0 for n in os.listdir(ler_dir)
            )

        yield str(store.root), store, partly_written
        return
    prefix = f"test-precompute-{os.getpid()}-{time.monotonic_ns()}"
    url = f"{REDIS_URL}?prefix={prefix}"
    store = open_store(url)
    client = redis.Redis.from_url(REDIS_URL)

    def record_written(known: str) -> bool:
        keys = client.keys(f"{prefix}:ler:room-a:record:*")
        return any(not k.decode().endswith(known) for k in keys)

    yield url, store, record_written
    store.close()
    for key in client.scan_iter(match=f"{prefix}:*"):
        client.delete(key)
    client.close()


def test_kill_mid_write_keeps_the_previous_version_and_a_rerun_completes(config, crash_store):
    url, store, partly_written = crash_store
    args = ("--config", str(config), "--store", url, "--ler", "room-a")
    assert run_main(*args)[0] == 0
    before = store.get("room-a")

    slow = ("--config", str(config), "--store", paused(url, 60), "--ler", "room-a")
    victim = start_process(*slow, "--force")
    try:
        wait_for(lambda: partly_written(before.info.version), what="a partly written record")
    finally:
        victim.send_signal(signal.SIGKILL)
        victim.communicate(timeout=30)
    assert victim.returncode == -signal.SIGKILL

    # The previous version is still the one served, intact bit for bit.
    assert store.current("room-a") == before.info
    after_crash = store.get("room-a")
    assert after_crash.info == before.info
    assert_same_bits(after_crash.basis, before.basis)
    assert [v.version for v in store.versions("room-a")] == [before.info.version]

    # A rerun is not blocked by the dead writer's lock, and completes.
    code, out, err = run_main(*args, "--force")
    assert code == 0, err
    assert "room-a: built" in out
    new = store.current("room-a")
    assert new.version > before.info.version
    assert_same_bits(store.get("room-a").basis, before.basis)  # same config, same basis
    assert [v.version for v in store.versions("room-a")] == [before.info.version, new.version]
    if isinstance(store, FileStore):
        assert not any(".tmp-" in n for n in os.listdir(store.root / "room-a"))
