"""The Redis store (``redis://host:port/db``): versioned keys, one atomic pointer switch.

Keys, under a prefix ``P`` (default ``precoder``; URL parameter ``prefix``)::

    P:ler:<ler_id>:record:<version>   string: the record (precoder.store.codec), binary; a
                                      record over 256 MiB continues in
    P:ler:<ler_id>:record:<version>:part:<i>   (i = 1, 2, ...: Redis refuses strings over
                                      512 MB; a banded or 3-D basis can be larger)
    P:ler:<ler_id>:versions           hash: version -> VersionInfo JSON, one field per version
    P:ler:<ler_id>:current            string: the current version's VersionInfo JSON
    P:ler:<ler_id>:lock               string: the write lock's holder, with an expiry
    P:lers                            set: every LER with a current version
    P:runtime:definitions             hash: ler_id -> RuntimeDefinition JSON (runtime LERs)
    P:runtime:status                  hash: ler_id -> BuildStatus JSON (their builds)
    P:events                          pub/sub channel: "<ler_id> <version>" on each switch

Atomicity: ``put`` first writes the record key (and its parts, if any: one
SET each, with a one-hour expiry so that a writer dying before the switch
leaves no permanent orphan), then switches in one MULTI/EXEC (under WATCH of
the pointer): PERSIST the record and its parts, add it to ``versions``, SET
``current``, SADD ``lers``, PUBLISH. A reader GETs ``current`` then the record
it names (its parts too, whose number the record's header implies) and checks
the record whole, so it sees the old version or the new one, never a mix.

Retention: after the switch, the versions beyond ``retention`` (oldest first,
never the current one) are deleted in one MULTI/EXEC; a reader that loses the
race with a deletion re-reads the pointer.

A writer killed between its SET and its switch leaves an unlisted record key
that expires within an hour; the next writer of that LER deletes such keys as
soon as it holds the write lock (no writer that respects the lock can be
between its SET and its switch then), so a crash-looping precompute does not
fill Redis. The switch checks, under WATCH, that its record key still exists:
a record that expired or was deleted meanwhile fails the write instead of
leaving a pointer to nothing.

Runtime LERs: one HSET per definition or status write (atomic). ``delete_ler``
removes the definition, the status, the pointer, the versions hash, the LER
from ``P:lers`` and every record key of the LER (listed or not, parts
included) in one MULTI/EXEC: a reader sees the LER whole or gone.

Write lock: ``SET lock <holder> NX PX 30000``, renewed every 10 s by a daemon
thread while held, released by a compare-and-delete script. The holder
(host, pid, token) is in the value: a lock whose holder ran on this host and
no longer exists (killed) is taken over at once; one held from another host
expires 30 s after its holder stopped renewing it.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import redis
from redis.backoff import ExponentialBackoff
from redis.retry import Retry

from nearfield.basis import LerBasis
from precoder.store import codec
from precoder.store.base import (
    BuildStatus,
    CorruptRecord,
    RuntimeDefinition,
    StoreLocked,
    StoreUnavailable,
    VersionInfo,
)
from precoder.store.common import (
    DEFAULT_RETENTION,
    RecordStore,
    check_ler_id,
    definition_to_json,
    definitions_from,
    describe_lock_holder,
    is_ler_id,
    lock_holder_is_dead,
    lock_holder_value,
    new_version_info,
    pointer_is_older,
    status_from_json,
    status_to_json,
)

DEFAULT_PREFIX = "precoder"
LOCK_TTL_S = 30.0
"""Expiry of the write lock; its holder renews it every third of this."""
ORPHAN_TTL_S = 3600
"""Expiry of a record key until its version is switched in (a dead writer's leftover)."""
_LOCK_POLL_S = 0.05
PART_BYTES = 256 * 1024**2
"""Largest string one record key holds (Redis' own limit is 512 MB)."""

log = logging.getLogger(__name__)

# KEYS[1] the lock; ARGV[1] the holder's value. Delete the lock only if it is still ours.
_RELEASE = (
    "if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end return 0"
)
# Renew (ARGV[2] ms) only if still ours.
_RENEW = (
    "if redis.call('GET', KEYS[1]) == ARGV[1] then "
    "return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end return 0"
)
# Replace a dead holder's value ARGV[1] by ours ARGV[2] (ms ARGV[3]) if it is still there.
_TAKE_OVER = (
    "if redis.call('GET', KEYS[1]) == ARGV[1] then "
    "return redis.call('SET', KEYS[1], ARGV[2], 'PX', ARGV[3]) end return false"
)


def _redact(url: str) -> str:
    """Return ``url`` without its password, for messages."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.rsplit("@", 1)[1]
    user = f"{parts.username}:***@" if parts.username else ":***@"
    return urlunsplit(parts._replace(netloc=user + netloc))


@contextlib.contextmanager
def redis_errors(url: str, action: str) -> Iterator[None]:
    """Translate redis-py's errors into StoreUnavailable, naming ``action`` and the server."""
    try:
        yield
    except (redis.ConnectionError, redis.TimeoutError) as exc:
        raise StoreUnavailable(
            f"cannot reach Redis at {url} to {action}: {str(exc).rstrip('.')}; check "
            f"that the server is running and that the URL's host, port and db are right"
        ) from None
    except redis.RedisError as exc:
        raise StoreUnavailable(f"Redis at {url} refused to {action}: {exc}") from None


#: Writes a build status only while the LER's definition has the given fingerprint
#: (KEYS: definitions, statuses; ARGV: LER id, fingerprint, status JSON).
_PUT_STATUS_IF_DEFINED = """
local raw = redis.call('HGET', KEYS[1], ARGV[1])
if not raw then return 0 end
local ok, record = pcall(cjson.decode, raw)
if not ok or type(record) ~= 'table' or record['fingerprint'] ~= ARGV[2] then return 0 end
redis.call('HSET', KEYS[2], ARGV[1], ARGV[3])
return 1
"""


class RedisStore(RecordStore):
    """A :class:`BasisStore` on a Redis server (redis-py, binary-safe).

    Parameters
    ----------
    url : str
        ``redis://[user:password@]host:port/db`` or ``rediss://...`` (TLS), no query.
    retention : int
        Versions kept per LER, at least 1 (the current one is always kept).
    prefix : str, optional
        Prefix of every key (default ``precoder``), so several deployments can share a db.
    """

    def __init__(
        self,
        url: str,
        retention: int = DEFAULT_RETENTION,
        prefix: str | None = None,
        write_pause_s: float = 0.0,
    ) -> None:
        if retention < 1:
            raise ValueError(f"retention must be >= 1, got {retention}")
        self.write_pause_s = write_pause_s
        self.url = _redact(url)
        self.retention = retention
        self.prefix = prefix or DEFAULT_PREFIX
        self._client = redis.Redis.from_url(
            url,
            decode_responses=False,
            socket_connect_timeout=5.0,
            socket_timeout=60.0,
            health_check_interval=30,
            retry=Retry(ExponentialBackoff(cap=0.5, base=0.05), retries=2),
        )
        self._release = self._client.register_script(_RELEASE)
        self._renew = self._client.register_script(_RENEW)
        self._take_over = self._client.register_script(_TAKE_OVER)

    def __repr__(self) -> str:
        return f"RedisStore({self.url!r}, retention={self.retention}, prefix={self.prefix!r})"

    # -- keys --------------------------------------------------------------------------------

    def _key(self, ler_id: str, *parts: str) -> str:
        return ":".join((self.prefix, "ler", ler_id, *parts))

    def record_key(self, ler_id: str, version: str) -> str:
        """Return the key that holds version ``version`` of ``ler_id``."""
        return self._key(check_ler_id(ler_id), "record", version)

    @property
    def _lers_key(self) -> str:
        return f"{self.prefix}:lers"

    @property
    def events_channel(self) -> str:
        """Return the pub/sub channel on which each pointer switch is published."""
        return f"{self.prefix}:events"

    @property
    def client(self) -> redis.Redis:
        """Return the redis-py client (binary replies), for the job queue on this Redis."""
        return self._client

    def _errors(self, action: str) -> contextlib.AbstractContextManager[None]:
        return redis_errors(self.url, action)

    # -- reads -------------------------------------------------------------------------------

    def _read_pointer(self, ler_id: str) -> tuple[bytes | None, str]:
        key = self._key(ler_id, "current")
        with self._errors(f"read {key}"):
            return self._client.get(key), key

    def _read_record(self, ler_id: str, version: str) -> tuple[bytes | None, str]:
        key = self.record_key(ler_id, version)
        with self._errors(f"read {key}"):
            first = self._client.get(key)
            if first is None or len(first) < codec.PREFIX_BYTES:
                return first, key
            total = codec.record_length(first, key)
            if total is None or total <= len(first):
                return first, key
            parts = [first]
            for index in range(1, -(-total // PART_BYTES)):
                part = self._client.get(f"{key}:part:{index}")
                if part is None:  # retention removed it meanwhile: the record is incomplete
                    return None, key
                parts.append(part)
        return b"".join(parts), key

    def _version_table(self, ler_id: str) -> dict[str, bytes]:
        key = self._key(ler_id, "versions")
        with self._errors(f"read {key}"):
            table = self._client.hgetall(key)
        return {k.decode(): v for k, v in table.items()}

    def versions(self, ler_id: str) -> list[VersionInfo]:
        """Return the stored versions of ``ler_id``, oldest first (damaged entries skipped)."""
        if not is_ler_id(ler_id):
            return []
        out: list[VersionInfo] = []
        for version, raw in sorted(self._version_table(ler_id).items()):
            try:
                out.append(codec.info_from_json(raw, f"{self._key(ler_id, 'versions')}[{version}]"))
            except CorruptRecord as exc:
                log.warning("skipping a damaged version entry: %s", exc)
        return out

    def ler_ids(self) -> list[str]:
        """Return every LER with a current version in this store, sorted."""
        with self._errors(f"read {self._lers_key}"):
            members = self._client.smembers(self._lers_key)
        return sorted(m.decode() for m in members)

    def ping(self) -> None:
        """Return if Redis answers; raise StoreUnavailable otherwise."""
        with self._errors("ping"):
            self._client.ping()

    # -- writes ------------------------------------------------------------------------------

    def put(
        self, ler_id: str, basis: LerBasis, metadata: Mapping[str, object] | None = None
    ) -> VersionInfo:
        """Write ``basis`` as a new version of ``ler_id`` and make it current, atomically.

        Writers should hold :meth:`write_lock`; without it, concurrent puts are
        still safe (the pointer only ever moves to a newer version).

        Raises
        ------
        StoreUnavailable
            If Redis cannot be reached or refuses the write (e.g. maxmemory);
            what was stored stays intact.
        """
        check_ler_id(ler_id)
        table = self._version_table(ler_id)
        info = new_version_info(ler_id, basis, metadata, max(table) if table else None)
        record_key = self.record_key(ler_id, info.version)
        record = codec.encode_streamed(info, basis)  # written part by part, never whole
        keys = [record_key] + [
            f"{record_key}:part:{index}" for index in range(1, -(-record.total_bytes // PART_BYTES))
        ]
        with self._errors(f"write {record_key}"):
            for key, part in zip(keys, record.chunks(PART_BYTES), strict=True):
                self._client.set(key, part, ex=ORPHAN_TTL_S)
        if self.write_pause_s:
            time.sleep(self.write_pause_s)
        current_key = self._key(ler_id, "current")
        versions_key = self._key(ler_id, "versions")
        info_json = codec.info_to_json(info)

        def switch(pipe: redis.client.Pipeline) -> None:
            if not pipe.exists(record_key):
                raise StoreUnavailable(
                    f"the record {record_key} disappeared before the pointer switch (it expires "
                    f"{ORPHAN_TTL_S} s after its write, and a writer holding the LER's lock "
                    f"removes unswitched records); nothing was switched, write it again"
                )
            newer = pointer_is_older(pipe.get(current_key), current_key, info.version)
            pipe.multi()
            for key in keys:
                pipe.persist(key)
            pipe.hset(versions_key, info.version, info_json)
            if newer:
                pipe.set(current_key, info_json)
                pipe.sadd(self._lers_key, ler_id)
                pipe.publish(self.events_channel, f"{ler_id} {info.version}")

        with self._errors(f"switch {current_key}"):
            self._client.transaction(switch, current_key, record_key)
            self._prune(ler_id)
        return info

    def _prune(self, ler_id: str) -> None:
        """Delete the versions of ``ler_id`` beyond the retention count (never the current)."""
        current = self.current(ler_id)
        stored = sorted(self._version_table(ler_id))
        doomed = [v for v in stored[: -self.retention] if current is None or v != current.version]
        if doomed:
            pipe = self._client.pipeline(transaction=True)
            pipe.delete(*(self.record_key(ler_id, v) for v in doomed))
            for version in doomed:
                parts = self._client.keys(f"{self.record_key(ler_id, version)}:part:*")
                if parts:
                    pipe.delete(*parts)
            pipe.hdel(self._key(ler_id, "versions"), *doomed)
            pipe.execute()

    # -- runtime LERs ------------------------------------------------------------------------

    @property
    def _definitions_key(self) -> str:
        return f"{self.prefix}:runtime:definitions"

    @property
    def _status_key(self) -> str:
        return f"{self.prefix}:runtime:status"

    def put_definition(self, ler_id: str, definition: Mapping[str, Any], fingerprint: str) -> None:
        """Write runtime LER ``ler_id``'s definition (one HSET)."""
        data = definition_to_json(ler_id, definition, fingerprint)
        with self._errors(f"write {self._definitions_key}[{ler_id}]"):
            self._client.hset(self._definitions_key, ler_id, data)

    def definitions(self) -> dict[str, RuntimeDefinition]:
        """Return every runtime LER's definition (damaged entries skipped and logged)."""
        with self._errors(f"read {self._definitions_key}"):
            table = self._client.hgetall(self._definitions_key)
        return definitions_from(
            (f"{self._definitions_key}[{name.decode(errors='replace')}]", raw)
            for name, raw in sorted(table.items())
        )

    def delete_ler(self, ler_id: str) -> bool:
        """Remove ``ler_id``'s definition, status, pointer, versions and records (one MULTI)."""
        check_ler_id(ler_id)
        with self._errors(f"delete LER {ler_id!r}"):
            _start, records = self._record_keys(ler_id)
            pipe = self._client.pipeline(transaction=True)
            pipe.hdel(self._definitions_key, ler_id)
            pipe.hdel(self._status_key, ler_id)
            pipe.delete(self._key(ler_id, "current"), self._key(ler_id, "versions"), *records)
            pipe.srem(self._lers_key, ler_id)
            removed_definition, _status, removed_keys, _member = pipe.execute()
        return bool(removed_definition or removed_keys)

    def put_build_status(
        self, status: BuildStatus, *, if_defined_as: str | None = None
    ) -> BuildStatus | None:
        """Write the build status of its LER (one HSET); return it, stamped.

        With ``if_defined_as``, one Lua script checks the definition's
        fingerprint and writes: atomic with :meth:`delete_ler`'s MULTI and
        :meth:`put_definition`'s HSET.
        """
        stamped, data = status_to_json(status)
        with self._errors(f"write {self._status_key}[{status.ler_id}]"):
            if if_defined_as is None:
                self._client.hset(self._status_key, status.ler_id, data)
                return stamped
            written = self._client.eval(
                _PUT_STATUS_IF_DEFINED, 2, self._definitions_key, self._status_key,
                status.ler_id, str(if_defined_as), data,
            )  # fmt: skip
        return stamped if written == 1 else None

    def build_status(self, ler_id: str) -> BuildStatus | None:
        """Return the build status of ``ler_id`` (None if none or damaged, logged)."""
        if not is_ler_id(ler_id):
            return None
        with self._errors(f"read {self._status_key}[{ler_id}]"):
            raw = self._client.hget(self._status_key, ler_id)
        if raw is None:
            return None
        try:
            return status_from_json(raw, f"{self._status_key}[{ler_id}]")
        except CorruptRecord as exc:
            log.warning("ignoring a damaged build status: %s", exc)
            return None

    # -- locks -------------------------------------------------------------------------------

    @contextlib.contextmanager
    def write_lock(self, ler_id: str, timeout_s: float = 0.0) -> Iterator[None]:
        """Hold ``ler_id``'s exclusive write lock (a Redis key with an expiry, renewed).

        Raises
        ------
        StoreLocked
            If another writer holds it for longer than ``timeout_s``.
        StoreUnavailable
            If Redis cannot be reached.
        """
        key = self._key(check_ler_id(ler_id), "lock")
        value = lock_holder_value()
        ttl_ms = int(LOCK_TTL_S * 1000)
        with self._errors(f"lock {key}"):
            self._acquire(key, value, ttl_ms, timeout_s, ler_id)
        stop = threading.Event()
        renewer = threading.Thread(
            target=self._keep_renewing, args=(key, value, ttl_ms, stop), daemon=True
        )
        renewer.start()
        try:
            with self._errors(f"remove the unswitched records of {ler_id!r}"):
                self._drop_unswitched_records(ler_id)
            yield
        finally:
            stop.set()
            renewer.join()
            with contextlib.suppress(redis.RedisError):
                self._release(keys=[key], args=[value])

    def _record_keys(self, ler_id: str) -> tuple[str, list[bytes]]:
        """Return the record keys' common start and every record (and part) key of ``ler_id``."""
        start = self.record_key(ler_id, "")
        pattern = re.sub(r"([*?\[\]\\])", r"\\\1", start) + "*"
        return start, list(self._client.scan_iter(match=pattern, count=1000))

    def _drop_unswitched_records(self, ler_id: str) -> None:
        """Delete the record keys of ``ler_id`` that no version lists (writers killed mid-write).

        Call it holding the LER's write lock: then no writer that respects the
        lock is between its SET and its switch.
        """
        listed = set(self._version_table(ler_id))
        start, keys = self._record_keys(ler_id)
        unswitched = [
            key
            for key in keys
            if key.decode()[len(start) :].split(":", 1)[0] not in listed  # a record or its parts
        ]
        if unswitched:
            self._client.delete(*unswitched)
            log.info("removed %d unswitched record(s) of %s", len(unswitched), ler_id)

    def _acquire(self, key: str, value: bytes, ttl_ms: int, timeout_s: float, ler_id: str) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._client.set(key, value, nx=True, px=ttl_ms):
                return
            holder = self._client.get(key)
            if holder is not None and lock_holder_is_dead(holder):
                if self._take_over(keys=[key], args=[holder, value, ttl_ms]):
                    log.warning("took over the write lock of a dead writer: %s", holder.decode())
                    return
                continue
            if time.monotonic() >= deadline:
                ttl = self._client.pttl(key)
                raise StoreLocked(
                    f"LER {ler_id!r} is being written by another precompute "
                    f"({describe_lock_holder(holder)}; the lock expires {max(ttl, 0) / 1000:.0f} s "
                    f"after its holder stops renewing it); wait for it to finish, or run again "
                    f"later"
                )
            time.sleep(_LOCK_POLL_S)

    def _keep_renewing(self, key: str, value: bytes, ttl_ms: int, stop: threading.Event) -> None:
        while not stop.wait(LOCK_TTL_S / 3):
            try:
                if not self._renew(keys=[key], args=[value, ttl_ms]):
                    log.error("lost the write lock %s (expired while held)", key)
                    return
            except redis.RedisError as exc:
                log.warning("could not renew the write lock %s: %s", key, exc)

    def watch(self, poll_interval_s: float = 1.0) -> Iterator[tuple[str, str]]:
        """Yield ``(ler_id, version)`` whenever an LER's current version changes (blocking).

        Woken by the pub/sub channel :attr:`events_channel` as soon as a switch
        is published, and also polls every ``poll_interval_s`` (nothing is
        missed while disconnected). First yields every LER's current version.
        """
        seen: dict[str, str] = {}
        pubsub = self._client.pubsub(ignore_subscribe_messages=True)
        try:
            with self._errors(f"subscribe to {self.events_channel}"):
                pubsub.subscribe(self.events_channel)
            while True:
                yield from self._changed_versions(seen)
                with self._errors(f"listen on {self.events_channel}"):
                    pubsub.get_message(timeout=poll_interval_s)
        finally:
            pubsub.close()

    def close(self) -> None:
        """Close the connection pool (idempotent)."""
        self._client.close()
