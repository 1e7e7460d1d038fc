"""Progress of a precompute run: a tqdm bar per LER on a terminal, plain log lines otherwise."""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any, TextIO

from precoder.build import STAGES, Outcome, Status


class PlainProgress:
    """Writes one line per LER and stage, ``[elapsed s] ler_id: stage``, for logs and pipes."""

    def __init__(self, stream: TextIO = sys.stderr) -> None:
        self._stream = stream
        self._start = time.perf_counter()
        self._lock = threading.Lock()

    def _line(self, text: str) -> None:
        with self._lock:
            elapsed = time.perf_counter() - self._start
            self._stream.write(f"[{elapsed:7.2f} s] {text}\n")
            self._stream.flush()

    def begin(self, ler_id: str, n_elements: int, n_samples: int) -> None:
        """Announce an LER that is about to be considered."""
        self._line(f"{ler_id}: N={n_elements}, Q={n_samples}")

    def stage(self, ler_id: str, stage: str) -> None:
        """Report that ``ler_id`` entered ``stage``."""
        self._line(f"{ler_id}: {stage}")

    def done(self, outcome: Outcome) -> None:
        """Report an LER's end."""
        self._line(f"{outcome.ler_id}: {outcome.status.value}")

    def close(self) -> None:
        """Nothing to release."""


class BarProgress:
    """One tqdm bar per LER (its stages as steps), on a terminal."""

    def __init__(self, stream: TextIO = sys.stderr) -> None:
        from tqdm import tqdm  # only on a terminal: tqdm costs 0.1 s of import

        self._tqdm = tqdm
        self._stream = stream
        self._ncols, self._nrows = _terminal_size(stream)
        self._bars: dict[str, Any] = {}
        self._lock = threading.Lock()

    def begin(self, ler_id: str, n_elements: int, n_samples: int) -> None:
        """Open the bar of an LER."""
        with self._lock:
            self._bars[ler_id] = self._tqdm(
                total=len(STAGES),
                desc=f"{ler_id} (N={n_elements}, Q={n_samples})",
                unit="stage",
                position=len(self._bars),
                file=self._stream,
                ncols=self._ncols,
                nrows=self._nrows,
                leave=True,
                bar_format="{desc}: {bar:20} {n_fmt}/{total_fmt} [{elapsed}]{postfix}",
            )
            self._bars[ler_id].set_postfix_str("waiting")

    def stage(self, ler_id: str, stage: str) -> None:
        """Advance ``ler_id``'s bar to ``stage``."""
        with self._lock:
            bar = self._bars[ler_id]
            bar.update(STAGES.index(stage) - bar.n if stage in STAGES else 0)
            bar.set_postfix_str(stage)

    def done(self, outcome: Outcome) -> None:
        """Complete ``outcome``'s bar with its status."""
        with self._lock:
            bar = self._bars[outcome.ler_id]
            if outcome.status in (Status.BUILT, Status.UNCHANGED):
                bar.update(bar.total - bar.n)
            bar.set_postfix_str(outcome.status.value)
            bar.refresh()

    def close(self) -> None:
        """Close every bar."""
        with self._lock:
            for bar in self._bars.values():
                bar.close()


def _terminal_size(stream: TextIO, fallback: tuple[int, int] = (100, 24)) -> tuple[int, int]:
    """Return the terminal's (columns, lines), each ``fallback``'s if it reports none.

    A bare pty reports 0 x 0, with which tqdm would draw nothing.
    """
    try:
        size = os.get_terminal_size(stream.fileno())
    except (OSError, ValueError, AttributeError):
        return fallback
    return size.columns or fallback[0], size.lines or fallback[1]


def make_progress(stream: TextIO = sys.stderr) -> PlainProgress | BarProgress:
    """Return bars if ``stream`` is a terminal, plain lines otherwise."""
    return BarProgress(stream) if stream.isatty() else PlainProgress(stream)
