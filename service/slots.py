"""Host slots: at most a configured number of builds, or of costly computes, at once on a host.

A slot is an exclusive ``flock`` on one of ``count`` files in a directory of the
host. Build slots (``PRECODER_BUILD_SLOTS``, ``PRECODER_BUILD_SLOTS_DIR``): the
build process itself takes one before it builds and holds it until it exits, so
the kernel frees it whatever ends the process (SIGKILL and the OOM killer
included) and a service worker killed meanwhile cannot free it early. Compute
slots (``PRECODER_COMPUTE_SLOTS``): a request predicted to compute for long holds
one while it computes, and writes into the slot's file when it expects to end, so
that a request finding every slot taken can tell whether it would wait past its
deadline (:meth:`BuildSlots.earliest_end`). Every service worker, replica and
restart on the host that is given the same directory shares the same slots.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

DEFAULT_DIRECTORY = Path(tempfile.gettempdir()) / "precoder-build-slots"
"""Where the build slots' files are when ``PRECODER_BUILD_SLOTS_DIR`` is not set."""
COMPUTE_SLOTS_DIRECTORY = Path(tempfile.gettempdir()) / "precoder-compute-slots"
"""Where the compute slots' files are when ``PRECODER_COMPUTE_SLOTS_DIR`` is not set."""


@dataclass(frozen=True)
class BuildSlots:
    """``count`` build slots, files ``slot-0.lock`` ... in ``directory``."""

    directory: Path
    count: int

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"build slots must be at least 1, got {self.count}")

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

    def earliest_end(self) -> float | None:
        """Return when the first held slot expects to be free (Unix time, s), or None.

        None when a slot is free now or no holder said when it expects to end.
        """
        ends = []
        for path in self._paths():
            if not path.exists():
                return None
            fd = os.open(path, os.O_RDWR)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                with contextlib.suppress(ValueError):
                    ends.append(float(os.pread(fd, 32, 0) or b"nan"))
            else:
                fcntl.flock(fd, fcntl.LOCK_UN)
                return None
            finally:
                with contextlib.suppress(OSError):
                    os.close(fd)
        known = [end for end in ends if end == end]
        return min(known) if known else None

    def busy(self) -> int:
        """Return how many slots are held now (by any process of the host)."""
        held = 0
        for path in self._paths():
            if not path.exists():
                continue
            fd = os.open(path, os.O_RDWR)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                held += 1
            else:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                with contextlib.suppress(OSError):
                    os.close(fd)
        return held
