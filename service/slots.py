"""Host slots: at most a configured number of builds, or of costly computes, at once on a host.

A slot is an exclusive ``flock`` on one of ``count`` files in a directory of the
host. Build slots (``PRECODER_BUILD_SLOTS``, ``PRECODER_BUILD_SLOTS_DIR``): the
build process itself takes one before it builds and holds it until it exits, so
the kernel frees it whatever ends the process (SIGKILL and the OOM killer
included) and a service worker killed meanwhile cannot free it early. Compute
slots (``PRECODER_COMPUTE_SLOTS``): a request predicted to compute for long holds
one while it computes, and writes into the slot's file when it expects to end, so
that a request finding every slot taken can tell whether it would wait past its
deadline (:meth:`HostSlots.earliest_end`). Every service worker, replica and
restart on the host that is given the same directory shares the same slots.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

BUILD_SLOTS_DIRECTORY = Path(tempfile.gettempdir()) / "precoder-build-slots"
"""Where the build slots' files are when ``PRECODER_BUILD_SLOTS_DIR`` is not set."""
COMPUTE_SLOTS_DIRECTORY = Path(tempfile.gettempdir()) / "precoder-compute-slots"
"""Where the compute slots' files are when ``PRECODER_COMPUTE_SLOTS_DIR`` is not set."""


@dataclass(frozen=True)
class HostSlots:
    """``count`` slots of the host, files ``slot-0.lock`` ... in ``directory``."""

    directory: Path
    count: int

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"host slots must be at least 1, got {self.count}")

    @property
    def waiting_reason(self) -> str:
        """What a build status says while its process waits for a slot."""
        return f"waiting for a build slot ({self.count} at once on this host)"

    def _paths(self) -> list[Path]:
        return [self.directory / f"slot-{i}.lock" for i in range(self.count)]

    def try_acquire(self, expected_end: float | None = None) -> int | None:
        """Take a free slot: return its file descriptor (held until closed or exit), or None.

        ``expected_end`` (Unix time, s) is written into the slot's file for
        :meth:`earliest_end`.
        """
        self.directory.mkdir(parents=True, exist_ok=True)
        for path in self._paths():
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            if expected_end is not None:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{expected_end:.3f}".encode(), 0)
            return fd
        return None

    @staticmethod
    def _probe(path: Path) -> bytes | None:
        """Return what the holder of ``path``'s slot wrote (b"" if nothing), or None if free."""
        if not path.exists():
            return None  # never taken
        fd = os.open(path, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return os.pread(fd, 32, 0)
        finally:
            os.close(fd)  # also releases the probe's own lock when the slot was free
        return None

    def earliest_end(self) -> float | None:
        """Return when the first held slot expects to be free (Unix time, s), or None.

        None when a slot is free now or no holder said when it expects to end.
        """
        ends = []
        for path in self._paths():
            written = self._probe(path)
            if written is None:
                return None
            with contextlib.suppress(ValueError):
                ends.append(float(written))
        return min(ends) if ends else None

    def busy(self) -> int:
        """Return how many slots are held now (by any process of the host)."""
        return sum(self._probe(path) is not None for path in self._paths())
