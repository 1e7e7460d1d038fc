"""The basis store interface, shared by the precompute job and the service.

A store holds, per LER, a sequence of immutable *versions* of its basis and a
*current* pointer. Writing a version is atomic: a reader sees the previous
version or the new one, never a mix or a half-written record. Every record
carries what a reader needs to check it (format version, fingerprint, shapes,
dtypes, checksum); a record that fails a check raises :class:`CorruptRecord`
and is never returned.

It also holds the LERs defined at runtime (``PUT /lers/{ler_id}``): per LER
one :class:`RuntimeDefinition` (the LER as in the config file, and the basis
fingerprint it resolves to) and one :class:`BuildStatus` (its background
build), small JSON values replaced whole; :meth:`BasisStore.delete_ler`
removes an LER's definition, status, versions and pointer.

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
from typing import Any, Literal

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


BuildState = Literal["building", "ready", "failed"]
"""A runtime LER's build: running (or queued), done, or failed (with the reason)."""


@dataclass(frozen=True)
class RuntimeDefinition:
    """An LER defined at runtime, as the store holds it.

    Attributes
    ----------
    ler_id : str
        The LER.
    definition : mapping
        The LER as in the config file (``access_point``, ``regions``,
        ``sampling_step``, ``threshold_db`` ...), JSON-ready, validated.
    fingerprint : str
        The basis fingerprint it resolved to when it was written.
    updated_at : str
        ISO 8601 UTC time of the write (set by the store).
    """

    ler_id: str
    definition: Mapping[str, Any]
    fingerprint: str
    updated_at: str = ""


@dataclass(frozen=True)
class BuildStatus:
    """The background build of a runtime LER's basis, as every replica and worker sees it.

    Attributes
    ----------
    ler_id : str
        The LER.
    state : {"building", "ready", "failed"}
        Running or queued; done; failed (``reason`` says why).
    fingerprint : str
        The fingerprint being built (the definition's when it started).
    progress : float
        From 0 to 1 (the share of the build's stages done).
    reason : str
        Why it failed (or a note on what it is doing).
    owner : mapping
        Who builds it: ``{"host", "pid"}`` of a local build process, or
        ``{"job"}`` the id of a job of the build workers' queue; a reader
        uses it to tell a build in progress from one whose builder died.
    updated_at : str
        ISO 8601 UTC time of the write (set by the store; a running local
        build rewrites it every few seconds, its heartbeat).
    """

    ler_id: str
    state: BuildState
    fingerprint: str
    progress: float = 0.0
    reason: str = ""
    owner: Mapping[str, Any] = field(default_factory=dict)
    updated_at: str = ""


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

    # -- runtime LERs ---------------------------------------------------------------------

    @abc.abstractmethod
    def put_definition(self, ler_id: str, definition: Mapping[str, Any], fingerprint: str) -> None:
        """Store ``definition`` (JSON-ready) as runtime LER ``ler_id``'s, replacing any, atomically.

        Raises StoreUnavailable if the store cannot be written.
        """

    @abc.abstractmethod
    def definitions(self) -> dict[str, RuntimeDefinition]:
        """Return every runtime LER's definition, by LER id (damaged ones skipped, logged)."""

    @abc.abstractmethod
    def delete_ler(self, ler_id: str) -> bool:
        """Remove ``ler_id``'s definition, build status, every version and the current pointer.

        The definition goes first (in the same transaction on Redis), so a
        reader that still finds the definition may find the basis gone, never
        the reverse. Returns whether the LER had a definition or a version.
        """

    @abc.abstractmethod
    def put_build_status(
        self, status: BuildStatus, *, if_defined_as: str | None = None
    ) -> BuildStatus | None:
        """Store ``status`` as its LER's (``updated_at`` stamped now), replacing any; return it.

        With ``if_defined_as`` (a fingerprint), only while the LER's runtime
        definition has that fingerprint, atomically with :meth:`delete_ler` and
        :meth:`put_definition`: a build that writes its progress just as its LER
        is deleted or redefined leaves no status behind. Returns None when it
        did not write.
        """

    @abc.abstractmethod
    def build_status(self, ler_id: str) -> BuildStatus | None:
        """Return the build status of ``ler_id``, or None if there is none (or it is damaged)."""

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
