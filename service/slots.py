"""Build slots: at most a configured number of runtime-LER builds at once on one host.

A slot is an exclusive ``flock`` on one of ``count`` files in a directory of the
host (``PRECODER_BUILD_SLOTS``, ``PRECODER_BUILD_SLOTS_DIR``). The build process
itself takes it before it builds and holds it until it exits, so the kernel frees
it whatever ends the process (SIGKILL and the OOM killer included) and a service
worker killed meanwhile cannot free it early. Every service worker, replica and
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
"""Where the slot files are when ``PRECODER_BUILD_SLOTS_DIR`` is not set."""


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

    def try_acquire(self) -> int | None:
        """Take a free slot: return its file descriptor (held until closed or exit), or None."""
        self.directory.mkdir(parents=True, exist_ok=True)
        for path in self._paths():
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            return fd
        return None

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
