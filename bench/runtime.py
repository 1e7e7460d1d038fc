"""A runtime LER the size of the paper's: PUT to ready, and to served by every worker.

Run: ``python -m bench.runtime [--rounds 2] [--store URL] [--workers 2]``

The LER is the paper's room shifted by 10 wavelengths (N = 1000, Q = 10,201; another
fingerprint than ``room-a``'s), on the access point of ``config/paper.yaml``. Measures:

1. the baseline: ``python -m precompute`` of the same LER written in a configuration
   file, as a whole process (start-up and imports included), into a store of its own;
2. ``python -m service --workers 2`` on ``config/paper.yaml`` (``room-a`` prebuilt), then
   per round ``PUT /lers/bench-runtime`` with the definition (each round moves the room
   by another 10 wavelengths, so each PUT rebuilds) and polls ``GET /lers/bench-runtime``
   every 20 ms: the time from the PUT to ``ready`` and its ratio to the baseline (target
   <= 2), then ``/metrics`` until every worker reports the new version loaded: the time
   from ``ready`` to served by all (target <= 2 s), and one ``POST /precoder`` answer.

With a Redis store that has live build workers the service hands them the build; without
(the default, a file store), it builds in a process of its own at lower priority.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import yaml

from bench._common import PAPER_CONFIG, measured_run
from tests.launch import ServerProcess, workers_serving

LER_ID = "bench-runtime"


def definition(shift_wl: float) -> dict[str, Any]:
    """Return the paper's LER moved by ``shift_wl`` wavelengths along x, as PUT takes it."""
    return {
        "access_point": "ap-wall",
        "regions": [{"kind": "rectangle", "x": [2000 + shift_wl, 2500 + shift_wl], "y": [0, 500]}],
        "sampling_step": 5,
        "threshold_db": -80,
    }


def state_of(body: dict[str, Any]) -> tuple[str, str]:
    """Return ``(status, reason)`` of a ``GET /lers/{id}`` answer."""
    return str(body["status"]), str(body.get("reason") or "")


def baseline(directory: Path, shift_wl: float) -> float:
    """Return the seconds ``python -m precompute`` takes for the LER (a process of its own)."""
    config = yaml.safe_load(PAPER_CONFIG.read_text())
    config["lers"] = {LER_ID: definition(shift_wl)}
    path = directory / "runtime-baseline.yaml"
    path.write_text(yaml.safe_dump(config))
    run = measured_run(
        [sys.executable, "-m", "precompute", "--config", str(path), "--store",
         str(directory / "baseline-store"), "--force"]
    )  # fmt: skip
    print(f"python -m precompute of the same LER: {run.seconds:.2f} s | {run.stdout.strip()}")
    return run.seconds


def one_round(server: ServerProcess, shift_wl: float, baseline_s: float, workers: int) -> None:
    """PUT the LER moved by ``shift_wl``; print the time to ready and to served by all."""
    before = set(workers_serving(server.url, LER_ID).values())
    start = time.monotonic()
    put = httpx.put(f"{server.url}/lers/{LER_ID}", json=definition(shift_wl), timeout=30)
    if put.status_code != 202:
        raise SystemExit(f"PUT /lers/{LER_ID} answered {put.status_code}: {put.text[:300]}")
    while True:
        state, reason = state_of(httpx.get(f"{server.url}/lers/{LER_ID}", timeout=30).json())
        if state == "failed":
            raise SystemExit(f"the build failed: {reason}")
        if state == "ready":
            break
        if time.monotonic() - start > 600:
            raise SystemExit("not ready after 600 s")
        time.sleep(0.02)
    ready = time.monotonic()
    while True:
        serving = workers_serving(server.url, LER_ID)
        versions = set(serving.values())
        if len(serving) >= workers and len(versions) == 1 and not versions & before:
            break
        if time.monotonic() - ready > 60:
            raise SystemExit(f"not served by {workers} workers 60 s after ready: {serving}")
        time.sleep(0.02)
    served = time.monotonic()
    answer = httpx.post(
        f"{server.url}/precoder", json={"ler_id": LER_ID, "user": [2200, -200]}, timeout=30
    )
    body = answer.json()
    print(
        f"shift {shift_wl:g}: PUT -> ready {ready - start:.2f} s "
        f"({(ready - start) / baseline_s:.2f}x the precompute; target <= 2); ready -> served by "
        f"{len(serving)} workers {served - ready:.2f} s (target <= 2 s); POST /precoder "
        f"{answer.status_code}: k {body.get('k')}, max LER power "
        f"{body.get('max_ler_power_db', float('nan')):.2f} dB, version {versions.pop()}"
    )


def main(argv: list[str] | None = None) -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2, help="PUTs, each a new definition")
    parser.add_argument("--store", help="store URL (default: a new directory)")
    parser.add_argument("--workers", type=int, default=2, help="uvicorn workers")
    args = parser.parse_args(argv)
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="bench-runtime-") as tmp:
        directory = Path(tmp)
        baseline_s = baseline(directory, 10.0)
        store = args.store or str(directory / "store")
        measured_run([sys.executable, "-m", "precompute", "--config", str(PAPER_CONFIG),
                      "--store", store])  # fmt: skip
        with ServerProcess(PAPER_CONFIG, store, workers=args.workers) as server:
            for i in range(args.rounds):
                one_round(server, 10.0 * (i + 1), baseline_s, args.workers)
            httpx.delete(f"{server.url}/lers/{LER_ID}", timeout=30)
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
