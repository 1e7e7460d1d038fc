"""What both stores share besides the record format.

LER ids, version ids, retention, write-lock holders, the crash-test hook, the
JSON form of the runtime LERs' records, and :class:`RecordStore`: ``current``
and ``get`` written once on top of two primitive reads each store provides.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import logging
import math
import os
import re
import secrets
import socket
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime, timedelta
from typing import Any

from nearfield.basis import LerBasis
from precoder.store import codec
from precoder.store.base import (
    BasisNotFound,
    BasisStore,
    BuildStatus,
    CorruptRecord,
    RuntimeDefinition,
    StoredBasis,
    VersionInfo,
)

DEFAULT_RETENTION = 3
"""Versions kept per LER (the current one always among them); older ones are deleted."""

WRITE_PAUSE_PARAM = "write_pause_s"
"""Store URL parameter: seconds each ``put`` sleeps in the middle of writing a record.

For fault injection (0, the default, in production): it opens a window in
which a writer killed leaves a record partly written (file store: half of the
temporary file on disk; Redis: the record's parts written, the pointer not yet
switched), so that crash recovery can be tested. A URL carries it to every
process that opens the store (the precompute, build workers, the service's
build processes).
"""

_GET_ATTEMPTS = 5
log = logging.getLogger(__name__)
_LER_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_VERSION = re.compile(r"^\d{8}T\d{6}\.\d{6}Z-[0-9a-f]{8}$")
_STAMP = "%Y%m%dT%H%M%S.%fZ"


def check_ler_id(ler_id: str) -> str:
    """Return ``ler_id`` if it is a valid LER identifier (the config's pattern), else raise.

    Raises
    ------
    ValueError
        If it is not 1-64 characters of letters, digits, ``_.-`` starting with a
        letter or digit (stores use it in file names and keys).
    """
    if not isinstance(ler_id, str) or not _LER_ID.match(ler_id):
        raise ValueError(
            f"invalid LER id {ler_id!r}: expected 1-64 letters, digits, '_', '.' or '-', "
            f"starting with a letter or digit"
        )
    return ler_id


def is_ler_id(ler_id: str) -> bool:
    """Return whether ``ler_id`` is a valid LER identifier."""
    return isinstance(ler_id, str) and bool(_LER_ID.match(ler_id))


def is_version(version: str) -> bool:
    """Return whether ``version`` has the form :func:`new_version_info` gives."""
    return isinstance(version, str) and bool(_VERSION.match(version))


def new_version_info(
    ler_id: str,
    basis: LerBasis,
    metadata: Mapping[str, object] | None,
    after: str | None = None,
) -> VersionInfo:
    """Return the identity of a new version of ``ler_id``, newer than ``after``.

    The version is ``YYYYmmddTHHMMSS.ffffffZ-<8 hex>`` (UTC creation time, then
    random bits), so versions sort by creation time; if the clock says a time
    not after ``after``'s, the new one is ``after``'s time plus 1 microsecond.
    The metadata is the caller's, plus the basis' ``method``,
    ``sigma_rel_threshold`` and ``residual``.
    """
    now = datetime.now(UTC)
    if after is not None and is_version(after):
        last = datetime.strptime(after[:23], _STAMP).replace(tzinfo=UTC)
        now = max(now, last + timedelta(microseconds=1))
    version = f"{now.strftime(_STAMP)}-{secrets.token_hex(4)}"
    extras = dict(metadata or {})
    extras.update(
        method=basis.method,
        sigma_rel_threshold=basis.sigma_rel_threshold,
        residual=basis.residual,
    )
    return VersionInfo(
        ler_id=ler_id,
        version=version,
        created_at=iso_utc(now),
        fingerprint=basis.fingerprint,
        rank=basis.rank,
        n_elements=basis.n_elements,
        n_samples=basis.n_samples,
        metadata=extras,
    )


def iso_utc(moment: datetime) -> str:
    """Return a UTC time as ISO 8601 with microseconds (``...Z``), as records carry it."""
    return moment.isoformat(timespec="microseconds").replace("+00:00", "Z")


def now_iso() -> str:
    """Return the time now as :func:`iso_utc` writes it."""
    return iso_utc(datetime.now(UTC))


def definition_to_json(ler_id: str, definition: Mapping[str, Any], fingerprint: str) -> bytes:
    """Return the stored JSON of a runtime LER's definition, stamped now."""
    check_ler_id(ler_id)
    record = RuntimeDefinition(ler_id, dict(definition), str(fingerprint), now_iso())
    return json.dumps(dataclasses.asdict(record), sort_keys=True).encode()


def definition_from_json(raw: bytes | str, where: str) -> RuntimeDefinition:
    """Return the definition :func:`definition_to_json` wrote, or raise CorruptRecord."""
    try:
        data = json.loads(raw)
        record = RuntimeDefinition(
            ler_id=check_ler_id(data["ler_id"]),
            definition=dict(data["definition"]),
            fingerprint=str(data["fingerprint"]),
            updated_at=str(data["updated_at"]),
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise CorruptRecord(f"{where}: not a runtime LER definition ({exc})") from None
    return record


def definitions_from(entries: Iterable[tuple[str, bytes | str]]) -> dict[str, RuntimeDefinition]:
    """Return the runtime definitions of stored ``(where, raw JSON)`` entries, by LER id.

    A damaged entry is skipped and logged (one bad definition must not hide the others).
    """
    out: dict[str, RuntimeDefinition] = {}
    for where, raw in entries:
        try:
            record = definition_from_json(raw, where)
        except CorruptRecord as exc:
            log.warning("skipping a damaged runtime LER definition: %s", exc)
            continue
        out[record.ler_id] = record
    return out


def status_to_json(status: BuildStatus) -> tuple[BuildStatus, bytes]:
    """Return ``status`` stamped now and its stored JSON."""
    check_ler_id(status.ler_id)
    stamped = dataclasses.replace(
        status, progress=min(max(float(status.progress), 0.0), 1.0), updated_at=now_iso()
    )
    data = {**dataclasses.asdict(stamped), "owner": dict(stamped.owner)}
    return stamped, json.dumps(data, sort_keys=True).encode()


def status_from_json(raw: bytes | str, where: str) -> BuildStatus:
    """Return the status :func:`status_to_json` wrote, or raise CorruptRecord."""
    try:
        data = json.loads(raw)
        if data["state"] not in ("building", "ready", "failed"):
            raise ValueError(f"unknown state {data['state']!r}")
        return BuildStatus(
            ler_id=check_ler_id(data["ler_id"]),
            state=data["state"],
            fingerprint=str(data["fingerprint"]),
            progress=float(data["progress"]),
            reason=str(data["reason"]),
            owner=dict(data["owner"]),
            updated_at=str(data["updated_at"]),
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise CorruptRecord(f"{where}: not a build status ({exc})") from None


def parse_retention(raw: str | int | None) -> int:
    """Return a retention count (versions kept per LER, >= 1), default :data:`DEFAULT_RETENTION`.

    Raises
    ------
    ValueError
        If ``raw`` is not an integer >= 1.
    """
    if raw is None or raw == "":
        return DEFAULT_RETENTION
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"retention must be an integer >= 1, got {raw!r}") from None
    if value < 1:
        raise ValueError(f"retention must be an integer >= 1, got {raw!r}")
    return value


def parse_write_pause(raw: str | None) -> float:
    """Return the :data:`WRITE_PAUSE_PARAM` seconds of a store URL (0 when absent)."""
    if raw is None:
        return 0.0
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 3600.0:
        raise ValueError(f"{WRITE_PAUSE_PARAM} must be seconds from 0 to 3600, got {raw!r}")
    return value


def process_alive(pid: int) -> bool:
    """Return whether a process ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def lock_holder_value() -> bytes:
    """Return what a write-lock holder records of itself: host, pid, start time, a token (JSON)."""
    return json.dumps(
        {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "since": datetime.now(UTC).isoformat(timespec="seconds"),
            "token": secrets.token_hex(8),
        }
    ).encode()


def _holder(value: bytes | str | None) -> dict[str, object] | None:
    try:
        holder = json.loads(value or b"")
        int(holder["pid"])
        return holder if isinstance(holder["host"], str) else None
    except (ValueError, KeyError, TypeError):
        return None


def describe_lock_holder(value: bytes | str | None) -> str:
    """Return who holds a write lock, from :func:`lock_holder_value`'s output, for messages."""
    holder = _holder(value)
    if holder is None:
        return "holder unknown"
    return f"pid {holder['pid']} on {holder['host']}, since {holder.get('since', '?')}"


def lock_holder_is_dead(value: bytes | str | None) -> bool:
    """Return whether a lock value names a process of this host that no longer exists."""
    holder = _holder(value)
    return (
        holder is not None
        and holder["host"] == socket.gethostname()
        and not process_alive(int(holder["pid"]))  # type: ignore[call-overload]
    )


def pointer_is_older(raw: bytes | None, where: str, version: str) -> bool:
    """Return whether a raw current pointer names a version older than ``version``.

    An absent pointer is older; so is a damaged one (logged), which the new
    version then replaces: a write repairs the pointer instead of failing on it.
    """
    if raw is None:
        return True
    try:
        return codec.info_from_json(raw, where).version < version
    except CorruptRecord as exc:
        log.warning("replacing a damaged current pointer: %s", exc)
        return True


class RecordStore(BasisStore):
    """A :class:`BasisStore` of codec records and JSON pointers: ``current`` and ``get`` for it.

    Subclasses provide :meth:`_read_pointer` and :meth:`_read_record` (one
    read of one immutable value each) plus the writes.
    """

    @abc.abstractmethod
    def _read_pointer(self, ler_id: str) -> tuple[bytes | None, str]:
        """Return the raw current pointer of ``ler_id`` (None if none) and where it is."""

    @abc.abstractmethod
    def _read_record(self, ler_id: str, version: str) -> tuple[bytes | bytearray | None, str]:
        """Return the raw record of a version (None if absent) and where it is."""

    def current(self, ler_id: str) -> VersionInfo | None:
        """Return the current version of ``ler_id`` (one small read, no arrays), or None."""
        if not is_ler_id(ler_id):
            return None
        raw, where = self._read_pointer(ler_id)
        if raw is None:
            return None
        info = codec.info_from_json(raw, where)
        if info.ler_id != ler_id:
            raise CorruptRecord(f"{where}: names LER {info.ler_id!r}, expected {ler_id!r}")
        return info

    def get(self, ler_id: str, version: str | None = None) -> StoredBasis:
        """Return version ``version`` (default: the current one) of ``ler_id``, checked.

        Raises
        ------
        BasisNotFound
            If the LER has no basis, or not that version (deleted by retention?).
        CorruptRecord
            If the record fails any check of :func:`precoder.store.codec.decode`.
        StoreUnavailable
            If the store cannot be read.
        """
        if not is_ler_id(ler_id):
            raise BasisNotFound(f"no basis stored for LER {ler_id!r} in {self.url}")
        for _attempt in range(_GET_ATTEMPTS):
            wanted = version
            if wanted is None:
                info = self.current(ler_id)
                if info is None:
                    raise BasisNotFound(
                        f"no basis stored for LER {ler_id!r} in {self.url}; build it with "
                        f"python -m precompute --store {self.url}"
                    )
                wanted = info.version
            raw, where = self._read_record(ler_id, wanted) if is_version(wanted) else (None, "")
            if raw is None:
                if version is None:
                    continue  # the pointer moved and retention removed what it named: re-read
                raise BasisNotFound(
                    f"LER {ler_id!r} has no stored version {version!r} in {self.url}"
                )
            info, basis = codec.decode(raw, where)
            if info.ler_id != ler_id or info.version != wanted:
                raise CorruptRecord(
                    f"{where}: holds {info.ler_id!r} version {info.version!r}, not {wanted!r}"
                )
            return StoredBasis(info=info, basis=basis)
        raise CorruptRecord(
            f"the current pointer of LER {ler_id!r} in {self.url} names a version whose record "
            f"is missing; rebuild it with python -m precompute --force --ler {ler_id}"
        )
