"""The command-line kit of ``python -m precompute`` and its build worker.

Exit codes, the environment variables, argparse types, the ``--config`` and
``--store`` options and the one-line outputs, shared by :mod:`precompute.cli`
and :mod:`precompute.distributed`.
"""

from __future__ import annotations

import argparse
import os
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:  # imported when used: --help and usage errors answer without numpy
    from precoder.build import Outcome

EXIT_OK = 0
EXIT_BUILD_FAILED = 1
EXIT_USAGE = 2
EXIT_STORE = 3
EXIT_LOCKED = 4
EXIT_INTERRUPTED = 130

CONFIG_ENV = "PRECODER_CONFIG"
STORE_ENV = "PRECODER_STORE"


def positive_int(text: str) -> int:
    """Return ``text`` as an integer >= 1 (an argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def add_config_and_store(
    parser: argparse.ArgumentParser, config_help: str, store_help: str, store_default: str = ""
) -> None:
    """Add ``--config FILE`` and ``--store URL``, defaulting to their environment variables."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=os.environ.get(CONFIG_ENV) or None,
        help=f"{config_help} (default: ${CONFIG_ENV})",
    )
    otherwise = f", else {store_default}" if store_default else ""
    parser.add_argument(
        "--store",
        metavar="URL",
        default=os.environ.get(STORE_ENV) or None,
        help=f"{store_help} (default: ${STORE_ENV}{otherwise})",
    )


def seconds(text: str) -> float:
    """Return ``text`` as a finite number of seconds >= 0 (an argparse type)."""
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0, got {text!r}")
    return value


def fail(stderr: TextIO, code: int, message: str) -> int:
    """Write the one ``precompute: error: ...`` line to ``stderr``; return ``code``."""
    stderr.write(f"precompute: error: {message}\n")
    stderr.flush()
    return code


def summary_line(outcome: Outcome) -> str:
    """Return the one-line summary of an LER's outcome (N, Q, rank, time, version)."""
    from precoder.build import Status

    sizes = f"N={outcome.n_elements} Q={outcome.n_samples}"
    if outcome.calibration_floor_db is not None:
        sizes += f" calibration floor {outcome.calibration_floor_db:.2f} {outcome.power_unit}"
    if outcome.status is Status.BUILT:
        stages = ", ".join(f"{k} {v:.2f}" for k, v in outcome.stage_seconds.items())
        return (
            f"{outcome.ler_id}: built {sizes} rank={outcome.rank} in {outcome.seconds:.2f} s "
            f"({stages}), version {outcome.version}"
        )
    if outcome.status is Status.UNCHANGED:
        return (
            f"{outcome.ler_id}: unchanged {sizes} rank={outcome.rank}, version "
            f"{outcome.version} kept ({outcome.message}; --force rebuilds)"
        )
    return f"{outcome.ler_id}: {outcome.status.value.upper()} {sizes}: {outcome.message}"
