"""Eight paper-sized LERs built ``--distributed`` over 2 workers, against one local process.

Run: ``python -m bench.distributed [--rounds 2] [--redis redis://127.0.0.1:6379/14]``

The configuration has 8 LERs the size of the paper's (N = 1000, Q = 101 x 101
= 10,201 each), the paper's region shifted by 10 wavelengths per LER so that
every fingerprint differs. Each round times, as whole processes started from
this one (interpreter start-up and imports included) and alternating so that
both see the same machine load:

- one local ``python -m precompute --config FILE --store REDIS --force``
  (every LER in turn, the BLAS library's default threads);
- ``python -m precompute ... --distributed --force`` handing the 8 builds to 2
  ``python -m precompute worker`` processes on this same machine, started
  before the rounds (a deployment's workers run all the time), each with
  ``--threads cores // 2``.

Both write to Redis (the workers need it), each under a key prefix of its own
with ``retention=1``, deleted at the end. The 2 workers share this machine's
cores with the local run's one process, so the ratio measures what the job
queue costs, not a speed-up from more hardware (target <= 0.65). Prints every
round, which worker built what, the medians, their ratio and the load average,
and the wall time beyond the builds themselves (start-up; for --distributed,
the queue's submission, pick-up and results beyond its busiest worker's
builds), which the machine's load moves less than the ratio.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import secrets
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import redis
import yaml

from bench._common import PAPER_CONFIG, ROOT
from precoder.jobs import JobQueue
from precoder.store import open_store

TARGET_RATIO = 0.65
LERS = 8
SHIFT_WL = 10.0


def eight_lers_config(path: Path) -> Path:
    """Write the paper's configuration with 8 LERs, each the paper's region shifted; return it."""
    paper = yaml.safe_load(PAPER_CONFIG.read_text(encoding="utf-8"))
    (ler,) = paper["lers"].values()
    (region,) = ler["regions"]
    lers = {}
    for i in range(LERS):
        x0, x1 = region["x"]
        shifted = {**region, "x": [x0 + i * SHIFT_WL, x1 + i * SHIFT_WL]}
        lers[f"room-{i}"] = {**ler, "regions": [shifted]}
    path.write_text(yaml.safe_dump({**paper, "lers": lers}), encoding="utf-8")
    return path


def _timed(command: list[str]) -> tuple[float, str]:
    """Return the wall time (s) of a process and its stdout; raise if it fails."""
    start = time.perf_counter()
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({result.returncode}):\n{result.stderr}")
    return seconds, result.stdout


def _ler_seconds(out: str) -> dict[str, float]:
    """Return each LER's build time (s, its write included) as a precompute printed it."""
    seconds = {
        m[1]: float(m[2]) for m in re.finditer(r"^(\S+): built .* in ([0-9.]+) s \(", out, re.M)
    }
    if len(seconds) != LERS:
        raise RuntimeError(f"expected {LERS} built LERs, got:\n{out}")
    return seconds


def _per_builder(url: str, seconds: dict[str, float]) -> dict[int, list[float]]:
    """Return the build times of the current versions grouped by the pid that built them."""
    store = open_store(url)
    try:
        builders: dict[int, list[float]] = collections.defaultdict(list)
        for ler_id, built_s in seconds.items():
            builders[store.current(ler_id).metadata["build"]["pid"]].append(built_s)
    finally:
        store.close()
    return builders


def main() -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds (default 2)")
    parser.add_argument(
        "--redis", default="redis://127.0.0.1:6379/14", help="Redis db for both stores"
    )
    args = parser.parse_args()

    cpus = len(os.sched_getaffinity(0))
    threads = max(1, cpus // 2)
    run_id = secrets.token_hex(4)
    local_url = f"{args.redis}?prefix=bench-distributed-{run_id}-local&retention=1"
    dist_url = f"{args.redis}?prefix=bench-distributed-{run_id}-dist&retention=1"
    print(
        f"cpus {cpus}, {LERS} LERs of N=1000 x Q=10201, 2 workers x {threads} BLAS thread(s), "
        f"load average {os.getloadavg()[0]:.2f} at start"
    )
    local: list[float] = []
    distributed: list[float] = []
    # Wall time beyond the builds themselves: process start-up, and for --distributed the
    # queue (submission, pick-up, progress, results), beyond its busiest worker's builds.
    overhead: dict[str, list[float]] = {"local": [], "distributed": []}
    workers: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="bench-distributed-") as tmp:
        config = str(eight_lers_config(Path(tmp) / "eight.yaml"))
        precompute = [sys.executable, "-m", "precompute", "--config", config, "--force"]
        worker = [sys.executable, "-m", "precompute", "worker", "--config", config,
                  "--store", dist_url, "--threads", str(threads)]  # fmt: skip
        try:
            for _ in range(2):
                workers.append(
                    subprocess.Popen(
                        worker, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
                    )
                )
            store = open_store(dist_url)
            queue = JobQueue.for_store(store)
            deadline = time.monotonic() + 60
            while len(queue.live_workers()) < len(workers):
                if time.monotonic() > deadline or any(w.poll() is not None for w in workers):
                    raise RuntimeError("the workers did not start")
                time.sleep(0.2)
            store.close()
            for round_ in range(1, args.rounds + 1):
                seconds, out = _timed([*precompute, "--store", local_url])
                local.append(seconds)
                builds = sum(_ler_seconds(out).values())
                overhead["local"].append(seconds - builds)
                print(
                    f"round {round_}: one local process        {seconds:6.2f} s (its 8 builds "
                    f"{builds:.1f} s)"
                )
                seconds, out = _timed([*precompute, "--store", dist_url, "--distributed"])
                distributed.append(seconds)
                builders = _per_builder(dist_url, _ler_seconds(out))
                overhead["distributed"].append(seconds - max(sum(s) for s in builders.values()))
                shares = ", ".join(
                    f"pid {pid}: {len(s)} in {sum(s):.1f} s" for pid, s in sorted(builders.items())
                )
                print(
                    f"round {round_}: --distributed, 2 workers {seconds:6.2f} s (builds {shares})"
                )
        finally:
            for process in workers:
                process.terminate()
            for process in workers:
                process.wait(timeout=120)
            client = redis.Redis.from_url(args.redis)
            for key in client.scan_iter(match=f"bench-distributed-{run_id}-*", count=1000):
                client.delete(key)
            client.close()
    local_s, dist_s = statistics.median(local), statistics.median(distributed)
    ratio = dist_s / local_s
    paired = [d / lo for d, lo in zip(distributed, local, strict=True)]
    print(
        f"median: one local process {local_s:.2f} s, --distributed over 2 workers {dist_s:.2f} s, "
        f"ratio {ratio:.2f} (target <= {TARGET_RATIO}: "
        f"{'met' if ratio <= TARGET_RATIO else 'NOT met'}); per-round ratios "
        f"{', '.join(f'{r:.2f}' for r in paired)}; load average {os.getloadavg()[0]:.2f} at end"
    )
    print(
        f"overhead beyond the builds (median): local {statistics.median(overhead['local']):.2f} s, "
        f"--distributed {statistics.median(overhead['distributed']):.2f} s beyond its busiest "
        f"worker's builds"
    )


if __name__ == "__main__":
    main()
