"""Soak run: the service under locust for minutes, with latency, failures and memory reported.

Run (from the repository root; not part of CI)::

    python -m loadtest.soak [--minutes 3] [--users 50] [--rate 5] [--store DIR] [--out DIR]
        [--put-every 20]

It builds the paper's basis into ``--store`` unless it is already there
(default: a new temporary directory, so the run starts from nothing), starts
``python -m service --workers 2`` on a free port, records the resident memory
(RSS) of each worker, and runs ``locust --headless`` with ``--users`` users
(``loadtest/locustfile.py``) for ``--minutes`` after they are all spawned
(statistics reset then). Each user is an AP controller asking ``--rate``
times a second at a phase of its own, on a mix of endpoints
(``--mix``, default mostly ``POST /precoder`` DoSP, some batches of 8 users,
some RZF, a little ``optimal``, whose solves take a core for seconds).

It prints, per endpoint: requests, failures, req/s, p50 and p99 (locust's,
whole milliseconds); the p99 of ``POST /precoder`` against the 25 ms target,
and the bucket of the server's own latency histogram that holds its p99
(the time inside the app, without locust's share of the 2 cores);
the RSS of each worker (and heavy-solver process) after startup, after the
warm-up (the first sixth of the run) and at the end; the CPU the server
used; the load average. Memory is called stable when no worker's median RSS
over the last sixth of the run exceeds its median over the sixth after the
warm-up by more than ``--rss-growth-mb``. Exit status 0 when the
real-time path (``POST /precoder``, batch, RZF) had no failure, its p99 met
the target and memory was stable; 1 otherwise. Locust's CSV files and log
stay in ``--out``.

``--put-every S`` also PUTs a runtime LER the size of the paper's
(``bench.runtime``'s, moved by another 10 wavelengths each time, so every PUT
rebuilds it in the background) every S seconds of the run, and reports the
PUTs, the time each took to be ``ready`` and any failure (a PUT not answered
202, a build ``failed`` or not ready before the next PUT), which also make the
exit status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path

import httpx
import psutil

from bench._common import PAPER_CONFIG
from bench.http_latency import ensure_basis
from bench.runtime import definition as runtime_definition
from tests.launch import ROOT, ServerProcess

LOCUSTFILE = ROOT / "loadtest" / "locustfile.py"
DEFAULT_MIX = "dosp=94,batch=4,rzf=2,optimal=0.03"
REAL_TIME = ("POST /precoder", "POST /precoder/batch", "POST /precoder/rzf")
TARGET_P99_MS = 25.0
_MB = 1024 * 1024


@dataclass(frozen=True)
class EndpointStats:
    """One row of locust's ``_stats.csv``: an endpoint's (or the total's) figures."""

    name: str
    requests: int
    failures: int
    rps: float
    p50_ms: float
    p99_ms: float
    max_ms: float


def read_stats(prefix: Path) -> list[EndpointStats]:
    """Return the rows of locust's ``<prefix>_stats.csv`` (the last one is the total)."""
    with open(f"{prefix}_stats.csv", newline="") as handle:
        return [
            EndpointStats(
                name=row["Name"] if row["Type"] else "total",
                requests=int(row["Request Count"]),
                failures=int(row["Failure Count"]),
                rps=float(row["Requests/s"]),
                p50_ms=float(row["50%"]),
                p99_ms=float(row["99%"]),
                max_ms=float(row["Max Response Time"]),
            )
            for row in csv.DictReader(handle)
        ]


def read_failures(prefix: Path) -> list[str]:
    """Return locust's failure lines (``name: occurrences x error``)."""
    with suppress(FileNotFoundError), open(f"{prefix}_failures.csv", newline="") as handle:
        return [
            f"{row['Name']}: {row['Occurrences']} x {row['Error'][:200]}"
            for row in csv.DictReader(handle)
        ]
    return []


def server_p99_bound_ms(metrics_text: str, route: str) -> float | None:
    """Return the histogram bucket holding the p99 of ``POST route`` in the server, in ms.

    From ``precoder_http_request_duration_seconds`` (time inside the app, all
    workers, 200 answers): the smallest bucket bound that 99 % of requests
    stay under; None if there were none.
    """
    pattern = (
        r'^precoder_http_request_duration_seconds_bucket\{le="([^"]+)",method="POST",'
        rf'route="{re.escape(route)}",status="200"\}} (\S+)$'
    )
    buckets = sorted(
        (float(le), float(count)) for le, count in re.findall(pattern, metrics_text, re.MULTILINE)
    )
    if not buckets or buckets[-1][1] == 0:
        return None
    total = buckets[-1][1]
    return next(le * 1e3 for le, count in buckets if count >= 0.99 * total)


def server_processes(server: ServerProcess) -> tuple[list[psutil.Process], list[psutil.Process]]:
    """Return (uvicorn workers, their heavy-solver processes) of a running server."""
    assert server.process is not None
    workers = []
    for child in psutil.Process(server.process.pid).children():
        with suppress(psutil.Error):
            if child.status() != psutil.STATUS_ZOMBIE and "spawn_main" in " ".join(child.cmdline()):
                workers.append(child)
    heavy = []
    for worker in workers:
        with suppress(psutil.Error):
            heavy += [p for p in worker.children() if "spawn_main" in " ".join(p.cmdline())]
    return workers, heavy


def rss_mb(process: psutil.Process) -> float | None:
    """Return the resident memory of ``process`` in MiB (None if it is gone)."""
    try:
        return process.memory_info().rss / _MB
    except psutil.Error:
        return None


class RssSampler:
    """Record the RSS of every server process every ``interval_s`` seconds, in a thread."""

    def __init__(self, server: ServerProcess, interval_s: float = 5.0) -> None:
        self.server = server
        self.interval_s = interval_s
        self.samples: list[tuple[float, dict[int, float]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def take(self) -> dict[int, float]:
        """Return {pid: RSS MiB} of the workers and heavy-solver processes now."""
        workers, heavy = server_processes(self.server)
        out = {p.pid: rss for p in workers + heavy if (rss := rss_mb(p)) is not None}
        self.samples.append((time.monotonic(), out))
        return out

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.take()

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def at(self, when: float) -> dict[int, float]:
        """Return the sample taken closest to ``when`` (a ``time.monotonic()``)."""
        return min(self.samples, key=lambda s: abs(s[0] - when))[1]

    def median(self, pid: int, start: float, stop: float) -> float | None:
        """Return the median RSS (MiB) of ``pid`` over the samples taken in ``[start, stop]``."""
        values = sorted(s[1][pid] for s in self.samples if start <= s[0] <= stop and pid in s[1])
        return values[len(values) // 2] if values else None


class RuntimePutter:
    """A thread that PUTs a runtime LER every ``every_s`` seconds and times its builds."""

    LER_ID = "soak-runtime"

    def __init__(self, url: str, every_s: float) -> None:
        self.url = url
        self.every_s = every_s
        self.ready_s: list[float] = []
        self.failures: list[str] = []
        self.puts = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="runtime-put", daemon=True)

    def _wait_ready(self, client: httpx.Client, started: float) -> None:
        deadline = started + self.every_s
        while time.monotonic() < deadline and not self._stop.is_set():
            body = client.get(f"{self.url}/lers/{self.LER_ID}").json()
            if body["status"] == "ready":
                self.ready_s.append(time.monotonic() - started)
                return
            if body["status"] == "failed":
                self.failures.append(f"build failed: {body.get('reason')}")
                return
            time.sleep(0.1)
        if not self._stop.is_set():
            self.failures.append(f"PUT {self.puts}: not ready within {self.every_s:g} s")

    def _run(self) -> None:
        with httpx.Client(timeout=30) as client:
            while not self._stop.wait(self.every_s if self.puts else 1.0):
                started = time.monotonic()
                self.puts += 1
                body = runtime_definition(10.0 * self.puts)
                try:
                    put = client.put(f"{self.url}/lers/{self.LER_ID}", json=body)
                except httpx.HTTPError as exc:
                    self.failures.append(f"PUT {self.puts}: {exc}")
                    continue
                if put.status_code != 202:
                    self.failures.append(f"PUT {self.puts}: {put.status_code} {put.text[:200]}")
                    continue
                self._wait_ready(client, started)

    def __enter__(self) -> RuntimePutter:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def report(self) -> list[str]:
        """Return the report's lines."""
        times = sorted(self.ready_s)
        line = f"runtime LER PUT every {self.every_s:g} s: {self.puts} PUTs, {len(times)} ready"
        if times:
            line += f", PUT -> ready median {times[len(times) // 2]:.1f} s, max {times[-1]:.1f} s"
        return [line, f"runtime LER failures: {len(self.failures)}"] + [
            f"  {f}" for f in self.failures
        ]


def run_locust(url: str, args: argparse.Namespace, prefix: Path) -> tuple[int, float]:
    """Run locust headless against ``url``; return its exit status and CPU seconds."""
    spawn_s = args.users / args.spawn_rate
    env = {
        **os.environ,
        "PRECODER_LOCUST_MIX": args.mix,
        "PRECODER_LOCUST_RATE": str(args.rate),
        "PRECODER_LOCUST_BATCH_USERS": str(args.batch_users),
    }
    command = [
        sys.executable, "-m", "locust", "-f", str(LOCUSTFILE), "--headless",
        "-u", str(args.users), "-r", str(args.spawn_rate),
        "-t", f"{round(args.minutes * 60 + spawn_s)}s", "--host", url,
        "--csv", str(prefix), "--reset-stats", "--only-summary", "--loglevel", "WARNING",
    ]  # fmt: skip
    with open(f"{prefix}_locust.log", "w") as log:
        locust = subprocess.Popen(command, cwd=ROOT, env=env, stdout=log, stderr=log)
        _, status, usage = os.wait4(locust.pid, 0)
        locust.returncode = os.waitstatus_to_exitcode(status)
    return locust.returncode, usage.ru_utime + usage.ru_stime


def cpu_seconds(processes: list[psutil.Process]) -> float:
    """Return the user + system CPU seconds the processes used so far."""
    total = 0.0
    for process in processes:
        with suppress(psutil.Error):
            times = process.cpu_times()
            total += times.user + times.system
    return total


def _table(rows: list[EndpointStats], minutes: float) -> list[str]:
    lines = [
        f"{'endpoint':<26}{'requests':>9}{'failures':>9}{'req/s':>8}{'p50 ms':>8}{'p99 ms':>8}"
        f"{'max ms':>8}"
    ]
    for r in rows:
        lines.append(
            f"{r.name:<26}{r.requests:>9}{r.failures:>9}{r.rps:>8.1f}{r.p50_ms:>8.0f}"
            f"{r.p99_ms:>8.0f}{r.max_ms:>8.0f}"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    """Run the soak and print its report; return 0 if every target was met."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=3.0, help="measured duration")
    parser.add_argument("--users", type=int, default=50, help="locust users (AP controllers)")
    parser.add_argument("--spawn-rate", type=float, default=10.0, help="users started per second")
    parser.add_argument("--rate", type=float, default=5.0, help="requests per second per user")
    parser.add_argument("--mix", default=DEFAULT_MIX, help="endpoint weights (locustfile)")
    parser.add_argument("--batch-users", type=int, default=8, help="users per batch request")
    parser.add_argument("--workers", type=int, default=2, help="uvicorn workers")
    parser.add_argument("--store", help="store URL (default: a new temporary directory)")
    parser.add_argument("--out", help="directory for locust's CSV files and log")
    parser.add_argument(
        "--rss-growth-mb", type=float, default=20.0, help="largest RSS growth called stable"
    )
    parser.add_argument(
        "--put-every", type=float, help="PUT a paper-sized runtime LER every this many seconds"
    )
    args = parser.parse_args(argv)
    scratch = tempfile.mkdtemp(prefix="precoder-soak-")
    store = args.store or str(Path(scratch) / "store")
    out = Path(args.out or scratch)
    out.mkdir(parents=True, exist_ok=True)
    prefix = out / "soak"

    built = time.monotonic()
    ensure_basis(store)
    print(f"basis ready in {store} ({time.monotonic() - built:.1f} s)")
    load_before = os.getloadavg()
    with ServerProcess(PAPER_CONFIG, store, workers=args.workers) as server:
        workers, _ = server_processes(server)
        print(f"python -m service on {server.url}: workers {[w.pid for w in workers]}")
        with RssSampler(server) as rss:
            at_start = rss.take()
            cpu_start = cpu_seconds(workers)
            started = time.monotonic()
            print(f"locust: {args.users} users x {args.rate:g} req/s, mix {args.mix}, "
                  f"{args.minutes:g} min after spawning ...", flush=True)  # fmt: skip
            putter = RuntimePutter(server.url, args.put_every) if args.put_every else None
            with putter or contextlib.nullcontext():
                code, locust_cpu = run_locust(server.url, args, prefix)
            ended = time.monotonic()
            metrics_text = httpx.get(f"{server.url}/metrics", timeout=60).text
            workers_end, heavy_end = server_processes(server)
            cpu_used = cpu_seconds(workers_end + heavy_end) - cpu_start
            at_end = rss.take()
        spawn_s = args.users / args.spawn_rate
        warm_at = started + spawn_s + args.minutes * 60 / 6
        at_warm = rss.at(warm_at)
        sixth = args.minutes * 60 / 6
    load_after = os.getloadavg()

    rows = read_stats(prefix)
    failures = read_failures(prefix)
    by_name = {r.name: r for r in rows}
    lines = [
        "",
        f"soak: {args.minutes:g} min measured, {args.users} users at {args.rate:g} req/s each, "
        f"{args.workers} workers, locust on the same machine ({os.cpu_count()} CPUs)",
        *_table(rows, args.minutes),
    ]
    precoder = by_name.get("POST /precoder")
    p99_ok = precoder is not None and precoder.p99_ms < TARGET_P99_MS
    lines.append(
        f"p99 of POST /precoder: {precoder.p99_ms:.0f} ms (target < {TARGET_P99_MS:g} ms): "
        f"{'met' if p99_ok else 'MISSED'}"
        if precoder is not None
        else "no POST /precoder request was made"
    )
    bound = server_p99_bound_ms(metrics_text, "/precoder")
    lines.append(
        f"p99 of POST /precoder inside the server (all of the run, histogram bucket): "
        f"<= {bound:g} ms"
        if bound is not None
        else "no server-side figure"
    )
    real_time_failures = sum(by_name[n].failures for n in REAL_TIME if n in by_name)
    lines.append(f"failures on the real-time path: {real_time_failures}")
    lines += [f"  {f}" for f in failures]
    stable = True
    names = {w.pid: "worker" for w in workers_end} | {p.pid: "heavy solver" for p in heavy_end}
    for pid, name in sorted(names.items(), key=lambda kv: kv[1], reverse=True):
        start_mb, warm_mb, end_mb = (s.get(pid) for s in (at_start, at_warm, at_end))
        # A worker's RSS moves by tens of MB for a moment while it loads a basis version (the
        # record and the new caches): the growth compares medians over a sixth of the run
        # each, after the warm-up and at the end, not two single samples.
        early = rss.median(pid, warm_at, warm_at + sixth)
        late = rss.median(pid, ended - sixth, ended + 1.0)
        growth = late - early if late is not None and early is not None else None
        if name == "worker" and (growth is None or growth > args.rss_growth_mb):
            stable = False
        lines.append(
            f"RSS {name} {pid}: after startup {_mb(start_mb)}, after warm-up {_mb(warm_mb)}, "
            f"at the end {_mb(end_mb)}; medians after the warm-up {_mb(early)}, over the last "
            f"sixth {_mb(late)} (growth {_mb(growth)})"
        )
    lines.append(f"memory {'stable' if stable else 'NOT stable'} (limit {args.rss_growth_mb:g} MB)")
    wall = ended - started
    lines.append(
        f"CPU: server {cpu_used:.0f} s in {wall:.0f} s ({cpu_used / wall:.2f} cores), locust "
        f"{locust_cpu:.0f} s ({locust_cpu / wall:.2f} cores); load "
        f"average {load_before[0]:.1f} before, {load_after[0]:.1f} after; locust exit {code}; "
        f"CSV in {out}"
    )
    runtime_ok = True
    if putter is not None:
        lines += putter.report()
        runtime_ok = not putter.failures
    print("\n".join(lines))
    return 0 if real_time_failures == 0 and p99_ok and stable and runtime_ok else 1


def _mb(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f} MB"


if __name__ == "__main__":
    sys.exit(main())
