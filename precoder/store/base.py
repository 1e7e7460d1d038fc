"""The basis store interface, shared by the precompute job and the service.

A store holds, per LER, a sequence of immutable *versions* of its basis and a
*current* pointer. Writing a version is atomic: a reader sees the previous
version or the new one, never a mix or a half-written record. Every record
carries what a reader needs to check it (format version, fingerprint, shapes,
dtypes, checksum); a record that fails a check raises :class:`CorruptRecord`
and is never returned.

Implementations: :mod:`precoder.store.file` (the embedded default, a
directory) and :mod:`precoder.store.redis` (``redis://host:port/db``);
:func:`precoder.store.open_store` picks one from a URL.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Iterator, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass, field

from nearfield.basis import LerBasis


class StoreError(Exception):
    """Base of every store failure; the message says what failed and what to do."""


class StoreUnavailable(StoreError):
    """The store cannot be reached (Redis down, directory not writable, ...)."""


class BasisNotFound(StoreError):
    """No basis (or not the asked version) is stored for the LER."""


class CorruptRecord(StoreError):
    """A stored record fails its checks (checksum, format, shape, dtype, truncation)."""


class StoreLocked(StoreError):
    """Another writer holds the LER's write lock."""


@dataclass(frozen=True)
class VersionInfo:
    """What a store knows of one stored version, without loading its arrays.

    Attributes
    ----------
    ler_id : str
        The LER.
    version : str
        Unique, lexicographically increasing with creation time (so ``max`` is newest).
    created_at : str
        ISO 8601 UTC timestamp of the write.
    fingerprint : str
        :func:`nearfield.basis.basis_fingerprint` of the inputs.
    rank, n_elements, n_samples : int
        r, N and Q.
    metadata : mapping
        JSON-friendly extras written with it (access point, build method, build seconds, ...).
    """

    ler_id: str
    version: str
    created_at: str
    fingerprint: str
    rank: int
    n_elements: int
    n_samples: int
    metadata: Mapping[str, object] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class StoredBasis:
    """A basis read back from a store, with the version it is."""

    info: VersionInfo
    basis: LerBasis


class BasisStore(abc.ABC):
    """Versioned, atomic storage of LER bases."""

    #: URL this store was opened from, for messages.
    url: str

    @abc.abstractmethod
    def put(
        self, ler_id: str, basis: LerBasis, metadata: Mapping[str, object] | None = None
    ) -> VersionInfo:
        """Write ``basis`` as a new version of ``ler_id`` and make it current, atomically.

        Raises StoreUnavailable if the store cannot be written; nothing
        previously stored is lost or altered by a failed write.
        """

    @abc.abstractmethod
    def current(self, ler_id: str) -> VersionInfo | None:
        """Return the current version of ``ler_id`` (cheap: no arrays), or None if none."""

    @abc.abstractmethod
    def get(self, ler_id: str, version: str | None = None) -> StoredBasis:
        """Return version ``version`` (default: the current one) of ``ler_id``.

        Raises BasisNotFound, CorruptRecord or StoreUnavailable.
        """

    @abc.abstractmethod
    def versions(self, ler_id: str) -> list[VersionInfo]:
        """Return the stored versions of ``ler_id``, oldest first."""

    @abc.abstractmethod
    def ler_ids(self) -> list[str]:
        """Return every LER that has at least one stored version, sorted."""

    @abc.abstractmethod
    def ping(self) -> None:
        """Return if the store is reachable; raise StoreUnavailable otherwise."""

    @abc.abstractmethod
    def write_lock(self, ler_id: str, timeout_s: float = 0.0) -> AbstractContextManager[None]:
        """Return a context manager holding ``ler_id``'s exclusive write lock.

        Raises StoreLocked if another writer holds it for longer than ``timeout_s``.
        """

    def watch(self, poll_interval_s: float = 1.0) -> Iterator[tuple[str, str]]:
        """Yield ``(ler_id, version)`` whenever an LER's current version changes (blocking).

        The default polls :meth:`current` for every known LER every
        ``poll_interval_s`` seconds; implementations may push (Redis pub/sub)
        instead. It first yields the current version of every LER that has one,
        so a consumer that loaded versions before watching misses nothing (it
        ignores versions it already has). Store errors propagate.
        """
        seen: dict[str, str] = {}
        while True:
            yield from self._changed_versions(seen)
            time.sleep(poll_interval_s)

    def _changed_versions(self, seen: dict[str, str]) -> Iterator[tuple[str, str]]:
        """Yield ``(ler_id, version)`` for each LER whose current version is not ``seen``'s."""
        for ler_id in self.ler_ids():
            info = self.current(ler_id)
            if info is not None and seen.get(ler_id) != info.version:
                seen[ler_id] = info.version
                yield ler_id, info.version

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release connections and file handles (idempotent)."""
