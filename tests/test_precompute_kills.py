"""The precompute SIGKILLed at random points while it writes, many times, on both stores.

Each round starts a real ``python -m precompute --force`` on a medium LER
(N = 256, Q = 3721, a 4.8 MB record: a write of about 10 ms) and SIGKILLs it
at a random delay after it announces its ``write`` stage (a few rounds at a
random delay from its start instead, anywhere in startup, locking or
building). After every kill the test checks that the store holds a complete,
checksum-valid current version, never older than before, whose fingerprint
and arrays are bit for bit those of a known good build; that every version
the store lists reads back intact; and that what the dead writer left behind
cannot be served (file store: temporary files; Redis: expiring, unlisted
record keys). A final rerun completes and cleans up. It prints where each
kill landed (before the write; in it: no trace, record part-written, record
complete but not switched, pointer being written, switched) so a reader sees
the write was cut at its different steps (a Redis SET is one command: cut
part-way, the server drops it, so it leaves no trace).
Kills are random but reproducible: the seed is printed.
"""

from __future__ import annotations

import collections
import os
import random
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import redis

from nearfield.basis import LerBasis
from precoder.config import load_config, resolve_lers
from precoder.store import BasisStore, StoredBasis, codec, open_store
from precoder.store.file import RECORD_SUFFIX, FileStore
from precoder.store.redis import RedisStore
from tests.conftest import ROOT
from tests.faults import paused, shared_redis_prefix
from tests.store_contract import assert_same_bits

KILLS_PER_STORE = 8
ANYWHERE_EVERY = 4  # every 4th kill lands anywhere in the run, not only in the write

MEDIUM = """\
access_points:
  ap-wall:
    unit: wavelength
    array: {kind: ula, elements: 256, spacing: 0.5, axis: y}
lers:
  room-a:
    access_point: ap-wall
    regions:
      - {kind: rectangle, x: [150, 210], y: [-30, 30]}
    sampling_step: 1.0
    threshold_db: -60
"""

Inspector = Callable[[str, int], str]
"""``inspect(version current before the kill, victim pid)`` -> where the kill landed."""


def _file_inspector(store: FileStore) -> Inspector:
    def inspect(before: str, pid: int) -> str:
        ler_dir = store.root / "room-a"
        current = store.current("room-a")
        if current is not None and current.version != before:
            return "after the pointer switch"
        names = os.listdir(ler_dir)
        if any(n.endswith(f"-{pid}") and n.startswith(".current.json") for n in names):
            return "writing the new pointer"
        records = [n for n in names if n.endswith(RECORD_SUFFIX) and n > f"{before}{RECORD_SUFFIX}"]
        if records:
            return "record complete, pointer not switched"
        if any(n.endswith(f"-{pid}") and RECORD_SUFFIX in n for n in names):
            return "record part-written (temporary file)"
        return "no trace"

    return inspect


def _redis_inspector(store: RedisStore, client: redis.Redis) -> Inspector:
    def inspect(before: str, _pid: int) -> str:
        current = store.current("room-a")
        if current is not None and current.version != before:
            return "after the pointer switch"
        keys = client.keys(f"{store.prefix}:ler:room-a:record:*".encode())
        if any(k.decode().rsplit(":", 1)[1] > before for k in keys):
            return "record complete, pointer not switched"
        return "no trace (before or during the record's SET)"

    return inspect


@pytest.fixture(params=["file", "redis"])
def kill_store(request, tmp_path) -> Iterator[tuple[str, BasisStore, Inspector, BasisStore]]:
    """Return (URL, store, inspector, scratch store of the same kind): file or Redis (db 13)."""
    if request.param == "file":
        store = FileStore(tmp_path / "store")
        yield str(store.root), store, _file_inspector(store), FileStore(tmp_path / "scratch")
        return
    with shared_redis_prefix("test-kills") as (url, client):
        store = open_store(url)
        assert isinstance(store, RedisStore)
        scratch = open_store(f"{url}-scratch")  # under the same prefix: deleted with it
        yield url, store, _redis_inspector(store, client), scratch
        store.close()
        scratch.close()


def _precompute(config: Path, url: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "precompute", "--config", str(config), "--store", url,
         "--ler", "room-a", "--force"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


_STAMP = re.compile(r"^\[\s*([0-9.]+) s\] room-a: (\w+)")


def _put_seconds(scratch: BasisStore, basis: LerBasis) -> float:
    """Return how long one write of ``basis`` takes in this store kind (median of 3, seconds)."""
    times = []
    for _ in range(3):
        start = time.perf_counter()
        scratch.put("room-a", basis)
        times.append(time.perf_counter() - start)
    return sorted(times)[1]


def _kill_during_write(victim: subprocess.Popen, delay_s: float) -> str:
    """SIGKILL ``victim`` ``delay_s`` after it announces its write stage; return what it printed."""
    assert victim.stderr is not None
    seen = []
    for line in victim.stderr:
        seen.append(line)
        if line.rstrip().endswith("room-a: write"):
            time.sleep(delay_s)
            victim.send_signal(signal.SIGKILL)
            return "".join(seen)
    raise AssertionError(f"the precompute ended before writing:\n{''.join(seen)}")


def assert_intact(store: BasisStore, good: StoredBasis, floor: str, url: str) -> str:
    """Assert the store serves a complete version >= ``floor``, bit for bit ``good``; return it."""
    info = store.current("room-a")
    assert info is not None, "the current pointer is gone"
    assert info.version >= floor, f"the pointer moved back from {floor} to {info.version}"
    stored = store.get("room-a")  # every check of the codec: CRC, SHA-256, shapes, dtypes
    assert stored.info == info
    assert stored.info.fingerprint == good.info.fingerprint
    assert_same_bits(stored.basis, good.basis)
    for listed in store.versions("room-a"):
        assert_same_bits(store.get("room-a", listed.version).basis, good.basis)
    if isinstance(store, FileStore):
        # Every record file (not temporary) is complete: a reader can never open a partial one.
        for path in (store.root / "room-a").glob(f"*{RECORD_SUFFIX}"):
            codec.decode(path.read_bytes(), str(path))
    else:
        assert isinstance(store, RedisStore)
        client = store._client
        listed = {v.version for v in store.versions("room-a")}
        for key in client.keys(f"{store.prefix}:ler:room-a:record:*".encode()):
            version = key.decode().rsplit(":", 1)[1]
            if version not in listed:
                assert client.ttl(key) > 0, f"{key!r}: a dead writer's record that never expires"
    return info.version


def test_precompute_killed_at_random_points_leaves_a_valid_version(kill_store, tmp_path):
    url, store, inspect, scratch = kill_store
    config = tmp_path / "medium.yaml"
    config.write_text(MEDIUM)
    site = resolve_lers(load_config(config))["room-a"]

    first = _precompute(config, url)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    good = store.get("room-a")  # the known good build every later state is compared with
    assert good.info.fingerprint == site.fingerprint
    write_s = _put_seconds(scratch, good.basis)

    seed = random.randrange(2**32)
    rng = random.Random(seed)
    landed: collections.Counter[str] = collections.Counter()
    floor = good.info.version
    cut_in_write = 0  # kills inside the write stage that left the previous version current
    for round_ in range(KILLS_PER_STORE):
        # The first round's writer pauses 1 s midway through its record, so that at least one
        # kill cuts a write before its switch whatever the machine's load (a loaded CI host
        # delivered all six random write-stage kills after the switch once); the others'
        # writes run at full speed.
        victim = _precompute(config, paused(url, 1.0) if round_ == 0 else url)
        progress = ""
        try:
            if round_ % ANYWHERE_EVERY == ANYWHERE_EVERY - 1:
                time.sleep(rng.uniform(0.0, 1.5))  # startup, lock, build or write
                victim.send_signal(signal.SIGKILL)
            elif round_ == 0:
                progress = _kill_during_write(victim, rng.uniform(0.1, 0.5))
            else:
                progress = _kill_during_write(victim, rng.uniform(0.0, 1.5 * write_s))
        finally:
            progress += victim.communicate(timeout=60)[1]
        stages = [m[2] for m in map(_STAMP.match, progress.splitlines()) if m]
        if victim.returncode == 0:
            landed["finished before the kill"] += 1
        elif "write" not in stages:
            assert victim.returncode == -signal.SIGKILL, f"round {round_}: {progress}"
            landed[f"before the write ({stages[-1] if stages else 'starting up'})"] += 1
        else:
            assert victim.returncode == -signal.SIGKILL, f"round {round_}: {progress}"
            where = inspect(floor, victim.pid)
            landed[f"in the write, {where}"] += 1
            cut_in_write += where != "after the pointer switch"
        floor = assert_intact(store, good, floor, url)

    final = _precompute(config, url)
    out, err = final.communicate(timeout=300)
    assert final.returncode == 0, err  # not blocked by a dead writer's lock
    assert "room-a: built" in out
    assert_intact(store, good, floor, url)
    assert store.current("room-a").version > floor
    if isinstance(store, FileStore):
        names = os.listdir(store.root / "room-a")
        assert not [n for n in names if ".tmp-" in n], names  # the dead writers' leftovers
        assert len([n for n in names if n.endswith(RECORD_SUFFIX)]) <= store.retention
    else:
        # The rerun removed the dead writers' unswitched records (they would expire in 1 h).
        assert isinstance(store, RedisStore)
        records = store._client.keys(f"{store.prefix}:ler:room-a:record:*".encode())
        assert len(records) == len(store.versions("room-a")) <= store.retention
    print(
        f"\n{type(store).__name__}: {KILLS_PER_STORE} SIGKILLs (seed {seed}, write stage "
        f"{write_s * 1e3:.1f} ms), each followed by a complete, checksum-valid current "
        f"version: " + ", ".join(f"{n} {where}" for where, n in landed.most_common())
    )
    assert cut_in_write >= 1, f"no kill cut a write before its switch: {dict(landed)}"
