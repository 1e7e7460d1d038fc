"""The Redis store, against the real Redis server (``PRECODER_TEST_REDIS_URL``, db 10 by default).

Every test works under its own key prefix and deletes its keys afterwards.
"""

from __future__ import annotations

import os
import secrets
import threading
import time

import pytest
import redis

from precoder.store import (
    BuildStatus,
    CorruptRecord,
    InvalidStoreUrl,
    StoreUnavailable,
    open_store,
)
from precoder.store.redis import RedisStore
from tests.store_contract import StoreContract, assert_same_bits, small_basis

REDIS_URL = os.environ.get("PRECODER_TEST_REDIS_URL", "redis://127.0.0.1:6379/10")


@pytest.fixture(scope="module")
def redis_client():
    client = redis.Redis.from_url(REDIS_URL)
    try:
        client.ping()
    except redis.ConnectionError as exc:
        pytest.fail(
            f"these tests need a Redis server at {REDIS_URL} ({exc}); start one with "
            f"redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save '' or set "
            f"PRECODER_TEST_REDIS_URL"
        )
    yield client
    client.close()


class _Factory:
    def __init__(self, prefix: str):
        self.prefix = prefix
        self.count = 0
        self.opened: list[RedisStore] = []

    def __call__(self, retention: int = 3) -> RedisStore:
        self.count += 1
        return self._open(f"{self.prefix}-{self.count}", retention)

    def _open(self, prefix: str, retention: int) -> RedisStore:
        store = RedisStore(REDIS_URL, retention=retention, prefix=prefix)
        self.opened.append(store)
        return store

    def reopen(self, store: RedisStore) -> RedisStore:
        return self._open(store.prefix, store.retention)

    @staticmethod
    def url_of(store: RedisStore) -> str:
        return f"{REDIS_URL}?prefix={store.prefix}&retention={store.retention}"

    @staticmethod
    def damage_pointer(store: RedisStore, ler_id: str) -> None:
        client = redis.Redis.from_url(REDIS_URL)
        client.set(f"{store.prefix}:ler:{ler_id}:current", b'{"ler_id": "room-a", "vers')
        client.close()


@pytest.fixture
def make_store(redis_client):
    factory = _Factory(f"test-precoder-{secrets.token_hex(4)}")
    yield factory
    for store in factory.opened:
        store.close()
    for key in redis_client.scan_iter(match=f"{factory.prefix}-*"):
        redis_client.delete(key)


@pytest.fixture
def read_raw(redis_client):
    def read(store: RedisStore, ler_id: str, version: str) -> bytes | None:
        return redis_client.get(store.record_key(ler_id, version))

    return read


@pytest.fixture
def write_raw(redis_client):
    def write(store: RedisStore, ler_id: str, version: str, data: bytes) -> None:
        redis_client.set(store.record_key(ler_id, version), data)

    return write


class TestRedisStore(StoreContract):
    """The shared contract, on the Redis store."""


def test_keys_are_versioned_and_the_switch_leaves_no_expiry(make_store, redis_client):
    store = make_store(retention=2)
    infos = [store.put("room-a", small_basis()) for _ in range(3)]
    keys = sorted(k.decode() for k in redis_client.scan_iter(match=f"{store.prefix}:*"))
    records = [store.record_key("room-a", i.version) for i in infos[1:]]
    assert keys == sorted(
        [
            *records,
            f"{store.prefix}:ler:room-a:current",
            f"{store.prefix}:ler:room-a:versions",
            f"{store.prefix}:lers",
        ]
    )
    for key in records:
        assert redis_client.ttl(key) == -1  # persisted by the switch


def test_record_of_a_writer_that_died_before_the_switch_is_invisible(make_store, redis_client):
    store = make_store()
    first = store.put("room-a", small_basis())
    # A writer dead between its SET and its MULTI/EXEC leaves an expiring record, unlisted.
    orphan = store.record_key("room-a", "29990101T000000.000000Z-0badf00d")
    redis_client.set(orphan, b"partial", ex=3600)
    assert store.current("room-a") == first
    assert [v.version for v in store.versions("room-a")] == [first.version]
    assert store.get("room-a").info == first
    assert 0 < redis_client.ttl(orphan) <= 3600
    # The next writer removes it as soon as it holds the lock, and only it.
    with store.write_lock("room-a"):
        assert not redis_client.exists(orphan)
    assert store.get("room-a").info == first


def test_a_record_gone_before_the_switch_fails_the_write_and_switches_nothing(
    make_store, redis_client, monkeypatch
):
    store = make_store()
    first = store.put("room-a", small_basis())
    store.write_pause_s = 1.5  # the writer pauses between its SETs and its switch
    failures: list[BaseException] = []

    def write() -> None:
        try:
            store.put("room-a", small_basis())
        except StoreUnavailable as exc:
            failures.append(exc)

    writer = threading.Thread(target=write)
    writer.start()
    pattern = f"{store.prefix}:ler:room-a:record:*"
    deadline = time.monotonic() + 30
    while len(keys := list(redis_client.scan_iter(match=pattern))) < 2:
        assert time.monotonic() < deadline, "the writer never wrote its record"
        time.sleep(0.01)
    redis_client.delete(*(k for k in keys if not k.decode().endswith(first.version)))  # "expired"
    writer.join(timeout=30)
    assert len(failures) == 1
    assert "disappeared before the pointer switch" in str(failures[0])
    assert store.current("room-a") == first  # no pointer to a missing record
    assert store.get("room-a").info == first


def test_unreachable_server_is_reported():
    store = open_store("redis://127.0.0.1:1/0")
    with pytest.raises(StoreUnavailable, match=r"cannot reach Redis at redis://127.0.0.1:1/0"):
        store.ping()
    with pytest.raises(StoreUnavailable, match="cannot reach Redis"):
        store.current("room-a")
    runtime_calls = [
        lambda: store.definitions(),
        lambda: store.put_definition("ward-1", {}, "f" * 64),
        lambda: store.build_status("ward-1"),
        lambda: store.put_build_status(BuildStatus("ward-1", "building", "f" * 64)),
        lambda: store.delete_ler("ward-1"),
    ]
    for call in runtime_calls:
        with pytest.raises(StoreUnavailable, match="cannot reach Redis"):
            call()
    store.close()


def test_open_store_redis_urls():
    store = open_store("redis://:secret@127.0.0.1:6379/10?retention=5&prefix=elsewhere")
    assert isinstance(store, RedisStore)
    assert (store.retention, store.prefix) == (5, "elsewhere")
    assert "secret" not in store.url
    assert "secret" not in repr(store)
    store.close()
    with pytest.raises(InvalidStoreUrl, match="unknown parameter"):
        open_store("redis://127.0.0.1:6379/0?colour=red")


def test_a_record_larger_than_one_string_is_stored_in_parts(make_store, redis_client, monkeypatch):
    # Redis refuses strings over 512 MB; a banded basis can be larger: parts of PART_BYTES.
    import precoder.store.redis as redis_store

    monkeypatch.setattr(redis_store, "PART_BYTES", 4096)
    store = make_store(retention=1)
    basis = small_basis()
    first = store.put("room-a", basis)
    parts = sorted(redis_client.keys(f"{store.record_key('room-a', first.version)}:part:*"))
    assert len(parts) >= 2
    assert all(redis_client.ttl(key) == -1 for key in parts)  # persisted by the switch
    assert_same_bits(store.get("room-a").basis, basis)
    second = store.put("room-a", basis)  # retention 1: the first version and its parts go
    assert not redis_client.keys(f"{store.record_key('room-a', first.version)}*")
    assert store.get("room-a").info.version == second.version
    # a part lost (or damaged) is a refused record, never a wrong basis
    part = f"{store.record_key('room-a', second.version)}:part:1"
    redis_client.set(part, redis_client.get(part)[:-1] + b"\x00")
    with pytest.raises(CorruptRecord):
        store.get("room-a")
