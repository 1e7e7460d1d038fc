"""The embedded store: a directory, one immutable file per basis version.

Layout under the root directory (default ``./.precoder-store``)::

    <ler_id>/
        <version>.lerb     one record per version (format: precoder.store.codec)
        current.json       the current version's VersionInfo (small JSON)
        .write.lock        flock()ed by the writer holding the LER's write lock
        .pointer.lock      flock()ed for the instant the current pointer is switched
    .runtime/              the LERs defined at runtime (not an LER id: it starts with a dot)
        <ler_id>.definition.json   its RuntimeDefinition (small JSON)
        <ler_id>.status.json       its BuildStatus (small JSON)
        <ler_id>.lock              flock()ed while its definition or status is written or
                                   deleted (a conditional status write reads under it)

Atomicity: a record is written to a temporary name in the same directory,
fsynced, renamed to ``<version>.lerb`` and the directory fsynced; only then is
``current.json`` replaced the same way (write, fsync, rename, fsync). A crash
at any point leaves the previous ``current.json`` and its record intact (and
at worst a temporary file, removed by the next write). Readers open the file
``current.json`` names and check its whole content (codec), so they see the
old version or the new one, never a mix. :meth:`FileStore.current` reads only
``current.json``.

The runtime files are written to a temporary name, fsynced and renamed
(``os.replace``), so a reader sees the previous content or the new one.
:meth:`FileStore.delete_ler` removes the definition first, then the current
pointer (under the pointer lock), the records and the status: a reader that
finds no definition serves nothing, one that still finds it may find no basis.
The LER directory and its lock files stay (``ler_ids`` needs ``current.json``).

Retention: after each write the oldest versions beyond ``retention`` are
deleted (never the current one). A reader that has opened a file keeps reading
it even if it is deleted meanwhile (POSIX), and :meth:`FileStore.get` retries
if the pointer moved between reading it and opening the record.

Locks use ``fcntl.flock``: released by the kernel when the holder dies, even
by SIGKILL, so a crashed writer never blocks the next one. (flock is not
reliable on some network file systems; use Redis for several hosts.)
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import socket
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from nearfield.basis import LerBasis
from precoder.store import codec
from precoder.store.base import (
    BasisNotFound,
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
    definition_from_json,
    definition_to_json,
    definitions_from,
    describe_lock_holder,
    is_ler_id,
    is_version,
    lock_holder_value,
    new_version_info,
    pointer_is_older,
    process_alive,
    status_from_json,
    status_to_json,
)

"""The default store: this directory, relative to the working directory."""

RECORD_SUFFIX = ".lerb"
CURRENT_FILE = "current.json"
RUNTIME_DIR = ".runtime"
DEFINITION_SUFFIX = ".definition.json"
STATUS_SUFFIX = ".status.json"
RUNTIME_LOCK_SUFFIX = ".lock"
_TMP_MARK = ".tmp-"
_STALE_TMP_AGE_S = 24 * 3600.0
_LOCK_POLL_S = 0.05

log = logging.getLogger(__name__)


def _tmp_name(name: str) -> str:
    """Return the temporary name of a write of ``name``: ``.<name>.tmp-<host>-<pid>+<thread>``.

    The thread makes it unique within the process too (two threads writing one status
    file at once each rename their own); :meth:`FileStore._prune` reads the host and pid.
    """
    return f".{name}{_TMP_MARK}{socket.gethostname()}-{os.getpid()}+{threading.get_ident()}"


def _fsync_directory(path: Path) -> None:
    """Make a rename in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(
    path: Path,
    chunks: Iterable[memoryview],
    pause_midway_s: float = 0.0,
    total: int | None = None,
) -> None:
    """Write ``chunks`` to a new file ``path`` (must not exist) and fsync it.

    ``chunks`` may be an iterator whose pieces reuse one buffer (each is written
    before the next is asked for); ``total`` is then their size in bytes.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        if total is None:
            chunks = list(chunks)
            total = sum(len(c) for c in chunks)
        written = 0
        for chunk in chunks:
            view = chunk
            while view:
                n = os.write(fd, view[: 1 << 24])
                view = view[n:]
                written += n
                if pause_midway_s and written >= total // 2:
                    time.sleep(pause_midway_s)
                    pause_midway_s = 0.0
        os.fsync(fd)
    finally:
        os.close(fd)


class FileStore(RecordStore):
    """A :class:`BasisStore` in a local directory.

    Parameters
    ----------
    root : str or path
        The store's directory; created (with parents) by the first write.
    retention : int
        Versions kept per LER, at least 1 (the current one is always kept).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        retention: int = DEFAULT_RETENTION,
        write_pause_s: float = 0.0,
    ) -> None:
        if retention < 1:
            raise ValueError(f"retention must be >= 1, got {retention}")
        self.write_pause_s = write_pause_s
        self.root = Path(root)
        self.retention = retention
        self.url = f"file://{self.root}"

    def __repr__(self) -> str:
        return f"FileStore({str(self.root)!r}, retention={self.retention})"

    # -- paths -------------------------------------------------------------------------------

    def _ler_dir(self, ler_id: str) -> Path:
        return self.root / check_ler_id(ler_id)

    def record_path(self, ler_id: str, version: str) -> Path:
        """Return the file that holds version ``version`` of ``ler_id``."""
        if not is_version(version):
            raise BasisNotFound(f"LER {ler_id!r} has no version {version!r} (not a version id)")
        return self._ler_dir(ler_id) / f"{version}{RECORD_SUFFIX}"

    def _stored_versions(self, ler_dir: Path) -> list[str]:
        """Return the version ids with a record file in ``ler_dir``, oldest first."""
        try:
            names = os.listdir(ler_dir)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise StoreUnavailable(f"cannot list the store directory {ler_dir}: {exc}") from None
        found = (n[: -len(RECORD_SUFFIX)] for n in names if n.endswith(RECORD_SUFFIX))
        return sorted(v for v in found if is_version(v))

    # -- reads -------------------------------------------------------------------------------

    def _read_pointer(self, ler_id: str) -> tuple[bytes | None, str]:
        path = self.root / ler_id / CURRENT_FILE
        try:
            return path.read_bytes(), str(path)
        except FileNotFoundError:
            return None, str(path)
        except OSError as exc:
            raise StoreUnavailable(f"cannot read {path}: {exc}") from None

    def _read_record(self, ler_id: str, version: str) -> tuple[bytearray | None, str]:
        path = self.record_path(ler_id, version)
        try:
            with open(path, "rb") as handle:
                size = os.fstat(handle.fileno()).st_size
                buffer = bytearray(size)
                got = handle.readinto(buffer)
        except FileNotFoundError:
            return None, str(path)
        except OSError as exc:
            raise StoreUnavailable(f"cannot read {path}: {exc}") from None
        if got != size:
            raise CorruptRecord(f"{path}: read {got} of its {size} bytes (changed while read?)")
        return buffer, str(path)

    def versions(self, ler_id: str) -> list[VersionInfo]:
        """Return the stored versions of ``ler_id``, oldest first (damaged records skipped)."""
        if not is_ler_id(ler_id):
            return []
        ler_dir = self.root / ler_id
        out: list[VersionInfo] = []
        for version in self._stored_versions(ler_dir):
            path = ler_dir / f"{version}{RECORD_SUFFIX}"
            try:
                with open(path, "rb") as handle:
                    head = handle.read(codec.PREFIX_BYTES)
                    head += handle.read(max(0, codec.header_length(head) - len(head)))
                out.append(codec.decode_info(head, str(path)))
            except FileNotFoundError:
                continue  # deleted by retention meanwhile
            except CorruptRecord as exc:
                log.warning("skipping a damaged record: %s", exc)
            except OSError as exc:
                raise StoreUnavailable(f"cannot read {path}: {exc}") from None
        return out

    def ler_ids(self) -> list[str]:
        """Return every LER with a current version in this store, sorted."""
        try:
            names = os.listdir(self.root)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise StoreUnavailable(f"cannot list the store directory {self.root}: {exc}") from None
        return sorted(n for n in names if is_ler_id(n) and (self.root / n / CURRENT_FILE).exists())

    def ping(self) -> None:
        """Return if the directory is usable (or can be created); raise StoreUnavailable if not."""
        probe = self.root
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if not probe.is_dir():
            raise StoreUnavailable(
                f"the store path {self.root} is not a directory ({probe} is a file); pass a "
                f"directory with --store or PRECODER_STORE"
            )
        mode = os.R_OK | os.X_OK | (os.W_OK if probe != self.root else 0)
        if not os.access(probe, mode):
            raise StoreUnavailable(
                f"the store directory {probe} is not accessible (permissions); pass another "
                f"directory with --store or PRECODER_STORE"
            )

    # -- writes ------------------------------------------------------------------------------

    def _make_ler_dir(self, ler_id: str) -> Path:
        ler_dir = self._ler_dir(ler_id)
        try:
            ler_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreUnavailable(
                f"cannot create the store directory {ler_dir}: {exc}; pass a writable directory "
                f"with --store or PRECODER_STORE"
            ) from None
        return ler_dir

    def put(
        self, ler_id: str, basis: LerBasis, metadata: Mapping[str, object] | None = None
    ) -> VersionInfo:
        """Write ``basis`` as a new version of ``ler_id`` and make it current, atomically.

        Writers should hold :meth:`write_lock`; without it, concurrent puts are
        still safe (the pointer only ever moves to a newer version).

        Raises
        ------
        StoreUnavailable
            If the directory cannot be written; what was stored stays intact.
        """
        ler_dir = self._make_ler_dir(ler_id)
        existing = self._stored_versions(ler_dir)
        info = new_version_info(ler_id, basis, metadata, existing[-1] if existing else None)
        record = codec.encode_streamed(info, basis)
        final = ler_dir / f"{info.version}{RECORD_SUFFIX}"
        tmp = ler_dir / _tmp_name(final.name)
        try:
            _write_durably(
                tmp, record.pieces(), pause_midway_s=self.write_pause_s, total=record.total_bytes
            )
            os.replace(tmp, final)
            _fsync_directory(ler_dir)
            with _pointer_lock(ler_dir):
                if pointer_is_older(*self._read_pointer(ler_id), info.version):
                    self._write_pointer(ler_dir, info)
                self._prune(ler_dir)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise StoreUnavailable(f"cannot write {final}: {exc}") from None
        return info

    def _write_pointer(self, ler_dir: Path, info: VersionInfo) -> None:
        path = ler_dir / CURRENT_FILE
        tmp = ler_dir / _tmp_name(CURRENT_FILE)
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        _write_durably(tmp, [memoryview(codec.info_to_json(info))])
        os.replace(tmp, path)
        _fsync_directory(ler_dir)

    def _prune(self, ler_dir: Path) -> None:
        """Delete versions beyond the retention count and temporary files of dead writers."""
        pointer = self.current(ler_dir.name)
        keep = set(self._stored_versions(ler_dir)[-self.retention :])
        if pointer is not None:
            keep.add(pointer.version)
        for version in self._stored_versions(ler_dir):
            if version not in keep:
                with contextlib.suppress(FileNotFoundError):
                    (ler_dir / f"{version}{RECORD_SUFFIX}").unlink()
        host = socket.gethostname()
        for name in os.listdir(ler_dir):
            if _TMP_MARK not in name:
                continue
            writer = name.rsplit(_TMP_MARK, 1)[1].split("+", 1)[0]
            writer_host, _, pid = writer.rpartition("-")
            path = ler_dir / name
            with contextlib.suppress(FileNotFoundError, ValueError):
                dead = writer_host == host and not process_alive(int(pid))
                if dead or time.time() - path.stat().st_mtime > _STALE_TMP_AGE_S:
                    path.unlink()

    # -- runtime LERs ------------------------------------------------------------------------

    def _runtime_path(self, ler_id: str, suffix: str) -> Path:
        return self.root / RUNTIME_DIR / f"{check_ler_id(ler_id)}{suffix}"

    def _replace_small_file(self, path: Path, data: bytes) -> None:
        """Write ``data`` to ``path`` atomically (temporary file, fsync, rename, fsync)."""
        tmp = path.with_name(_tmp_name(path.name))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            _write_durably(tmp, [memoryview(data)])
            os.replace(tmp, path)
            _fsync_directory(path.parent)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise StoreUnavailable(f"cannot write {path}: {exc}") from None

    def _read_small_file(self, path: Path) -> bytes | None:
        try:
            return path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise StoreUnavailable(f"cannot read {path}: {exc}") from None

    @contextlib.contextmanager
    def _runtime_lock(self, ler_id: str) -> Iterator[None]:
        """Hold the flock that orders ``ler_id``'s definition and status writes (an instant)."""
        path = self._runtime_path(ler_id, RUNTIME_LOCK_SUFFIX)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = _acquire_flock(path, timeout_s=None)
        except OSError as exc:
            raise StoreUnavailable(f"cannot lock {path}: {exc}") from None
        try:
            yield
        finally:
            os.close(fd)

    def put_definition(self, ler_id: str, definition: Mapping[str, Any], fingerprint: str) -> None:
        """Write runtime LER ``ler_id``'s definition (``.runtime/<ler_id>.definition.json``)."""
        data = definition_to_json(ler_id, definition, fingerprint)
        with self._runtime_lock(ler_id):
            self._replace_small_file(self._runtime_path(ler_id, DEFINITION_SUFFIX), data)

    def definitions(self) -> dict[str, RuntimeDefinition]:
        """Return every runtime LER's definition (damaged files skipped and logged)."""
        directory = self.root / RUNTIME_DIR
        try:
            names = sorted(os.listdir(directory))
        except FileNotFoundError:
            return {}
        except OSError as exc:
            raise StoreUnavailable(f"cannot list {directory}: {exc}") from None
        entries = []
        for name in names:
            ler_id = name.removesuffix(DEFINITION_SUFFIX)
            if not name.endswith(DEFINITION_SUFFIX) or not is_ler_id(ler_id):
                continue
            path = directory / name
            raw = self._read_small_file(path)
            if raw is not None:  # else deleted meanwhile
                entries.append((str(path), raw))
        return definitions_from(entries)

    def delete_ler(self, ler_id: str) -> bool:
        """Remove ``ler_id``'s definition, pointer, records and status (in that order)."""
        check_ler_id(ler_id)
        with self._runtime_lock(ler_id):
            return self._delete_ler_locked(ler_id)

    def _delete_ler_locked(self, ler_id: str) -> bool:
        found = False
        try:
            with contextlib.suppress(FileNotFoundError):
                self._runtime_path(ler_id, DEFINITION_SUFFIX).unlink()
                found = True
            ler_dir = self.root / ler_id
            if ler_dir.is_dir():
                with _pointer_lock(ler_dir):
                    with contextlib.suppress(FileNotFoundError):
                        (ler_dir / CURRENT_FILE).unlink()
                        found = True
                    for version in self._stored_versions(ler_dir):
                        with contextlib.suppress(FileNotFoundError):
                            (ler_dir / f"{version}{RECORD_SUFFIX}").unlink()
                            found = True
                _fsync_directory(ler_dir)
            with contextlib.suppress(FileNotFoundError):
                self._runtime_path(ler_id, STATUS_SUFFIX).unlink()
        except OSError as exc:
            raise StoreUnavailable(
                f"cannot delete LER {ler_id!r} from {self.root}: {exc}"
            ) from None
        return found

    def put_build_status(
        self, status: BuildStatus, *, if_defined_as: str | None = None
    ) -> BuildStatus | None:
        """Write the build status of its LER (``.runtime/<ler_id>.status.json``); return it.

        With ``if_defined_as``, the definition is read and the status written
        under the LER's runtime flock, which :meth:`delete_ler` and
        :meth:`put_definition` hold too.
        """
        stamped, data = status_to_json(status)
        path = self._runtime_path(status.ler_id, STATUS_SUFFIX)
        if if_defined_as is None:
            self._replace_small_file(path, data)
            return stamped
        with self._runtime_lock(status.ler_id):
            raw = self._read_small_file(self._runtime_path(status.ler_id, DEFINITION_SUFFIX))
            try:
                record = None if raw is None else definition_from_json(raw, str(path))
            except CorruptRecord:
                record = None
            if record is None or record.fingerprint != if_defined_as:
                return None
            self._replace_small_file(path, data)
        return stamped

    def build_status(self, ler_id: str) -> BuildStatus | None:
        """Return the build status of ``ler_id`` (None if none or damaged, logged)."""
        if not is_ler_id(ler_id):
            return None
        path = self._runtime_path(ler_id, STATUS_SUFFIX)
        raw = self._read_small_file(path)
        if raw is None:
            return None
        try:
            return status_from_json(raw, str(path))
        except CorruptRecord as exc:
            log.warning("ignoring a damaged build status: %s", exc)
            return None

    # -- locks -------------------------------------------------------------------------------

    @contextlib.contextmanager
    def write_lock(self, ler_id: str, timeout_s: float = 0.0) -> Iterator[None]:
        """Hold ``ler_id``'s exclusive write lock (a flock, released if the holder dies).

        Raises
        ------
        StoreLocked
            If another writer (process or thread) holds it for longer than ``timeout_s``.
        StoreUnavailable
            If the directory cannot be created.
        """
        ler_dir = self._make_ler_dir(ler_id)
        path = ler_dir / ".write.lock"
        try:
            fd = _acquire_flock(path, timeout_s)
        except BlockingIOError:
            raise StoreLocked(
                f"LER {ler_id!r} is being written by another precompute "
                f"({_lock_holder_of(path)}); wait for it to finish, or run again later"
            ) from None
        except OSError as exc:
            raise StoreUnavailable(f"cannot lock {path}: {exc}") from None
        try:
            # Written, then cut to its length: a contender reads this holder's name, or none
            # (and waits for it); the name is cleared at release.
            value = lock_holder_value()
            os.pwrite(fd, value, 0)
            os.ftruncate(fd, len(value))
            yield
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)  # no name left behind for the next contender to read
            os.close(fd)  # releases the flock


#: How long a writer that found the lock taken waits for its holder to write its name.
_HOLDER_WAIT_S = 0.5


def _lock_holder_of(path: Path) -> str:
    """Return who holds the write lock at ``path``, for messages.

    A holder writes its name just after taking the lock: one found in between (no
    name yet, or half of one) is read again for up to :data:`_HOLDER_WAIT_S`.
    """
    deadline = time.monotonic() + _HOLDER_WAIT_S
    while True:
        described = describe_lock_holder(_read_quietly(path))
        if described != "holder unknown" or time.monotonic() >= deadline:
            return described
        time.sleep(0.01)


@contextlib.contextmanager
def _pointer_lock(ler_dir: Path) -> Iterator[None]:
    """Hold the (briefly held) lock that serialises switches of ``ler_dir``'s pointer."""
    fd = _acquire_flock(ler_dir / ".pointer.lock", timeout_s=None)
    try:
        yield
    finally:
        os.close(fd)


def _acquire_flock(path: Path, timeout_s: float | None) -> int:
    """Return an fd of ``path`` holding its exclusive flock (close it to release).

    ``timeout_s`` None waits as long as it takes; otherwise BlockingIOError after it.
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if timeout_s is None:
            fcntl.flock(fd, fcntl.LOCK_EX)
            return fd
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return fd
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(_LOCK_POLL_S)
    except BaseException:
        os.close(fd)
        raise


def _read_quietly(path: Path) -> bytes | None:
    """Return the content of ``path``, or None if it cannot be read."""
    try:
        return path.read_bytes()
    except OSError:
        return None
