"""HTTP round-trip latency of POST /precoder on loopback, against GET /healthz and under heavy load.

Run: ``python -m bench.http_latency [--requests 2000] [--url http://127.0.0.1:8000]``

Without ``--url`` it builds the paper's basis into ``--store`` if needed
(``python -m precompute``), starts ``python -m service`` on a free port with
``--workers`` workers, and stops it at the end. Then, with one keep-alive
connection (``http.client``: the client's own overhead stays small):

1. sequential ``POST /precoder`` round trips (random users around the LER,
   JSON answer read in full; 1000 weights, about 40 kB) -> p50, p99, each
   followed by
2. a ``GET /healthz`` round trip on the same server (the two in turns: both see
   the same moments of the shared machine) -> p50, and the ratio of the two p50s;
3. ``POST /precoder/batch`` of ``--batch-users`` users (400), JSON and binary
   answers, in turns with single ``POST /precoder`` round trips -> round trip per
   user (well under 0.25 ms), and its ratio to the single round trip's p50;
4. the same ``POST /precoder`` while ``--optimal-clients`` threads keep
   ``POST /precoder/optimal`` busy (each optimal solve takes seconds in the
   heavy-solver process) -> p99. If the server answers 501 (no ``optimal``
   solver registered), this is said and the step measures nothing more.

Targets (issue 4): p50 <= 2 ms, p99 <= 10 ms, p50 within 4x of /healthz's.
Timings on a shared machine are noisy; the script prints what it measured.
"""

from __future__ import annotations

import argparse
import http.client
import itertools
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from urllib.parse import urlsplit

import numpy as np
import orjson

from bench._common import PAPER_CONFIG, paper_site, user_positions
from precoder.store import DEFAULT_STORE_URL, open_store
from tests.launch import ServerProcess

TARGET_P50_MS = 2.0
TARGET_P99_MS = 10.0
TARGET_RATIO = 4.0
TARGET_BATCH_MS_PER_USER = 0.25
#: Batches per answer format, and the single requests sent after each pair of them.
BATCH_REPEATS = 15
SINGLES_PER_BATCH = 40


class Client:
    """One keep-alive HTTP/1.1 connection, timing each round trip."""

    def __init__(self, url: str) -> None:
        parts = urlsplit(url)
        self.conn = http.client.HTTPConnection(parts.hostname, parts.port or 80, timeout=120)

    def round_trip(
        self, method: str, path: str, body: bytes | None = None
    ) -> tuple[float, int, bytes]:
        """Return ``(seconds, status, body)`` of one request."""
        headers = {"Content-Type": "application/json"} if body is not None else {}
        start = time.perf_counter()
        self.conn.request(method, path, body=body, headers=headers)
        response = self.conn.getresponse()
        data = response.read()
        return time.perf_counter() - start, response.status, data


def _percentiles(seconds: list[float]) -> tuple[float, float]:
    ms = np.asarray(seconds) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 99))


def _bodies(ler_id: str, count: int, seed: int) -> list[bytes]:
    users = user_positions(paper_site(), count, seed=seed)
    return [orjson.dumps({"ler_id": ler_id, "user": u.tolist()}) for u in users]


def measure_precoder(
    client: Client, bodies: list[bytes], until: float | None = None
) -> list[float]:
    """Return the round-trip times of POST /precoder (all must answer 200).

    Each body is sent once, or, with ``until`` (a ``time.monotonic()`` deadline),
    the bodies are cycled through until then.
    """
    times = []
    for body in itertools.cycle(bodies) if until is not None else bodies:
        if until is not None and time.monotonic() >= until:
            break
        elapsed, status, data = client.round_trip("POST", "/precoder", body)
        if status != 200:
            raise RuntimeError(f"POST /precoder answered {status}: {data[:300]!r}")
        times.append(elapsed)
    return times


def ensure_basis(store_url: str) -> None:
    """Run the precompute for config/paper.yaml into ``store_url`` unless already current."""
    site = paper_site()
    store = open_store(store_url)
    try:
        info = store.current(site.ler_id)
    finally:
        store.close()
    if info is not None and info.fingerprint == site.fingerprint:
        return
    print(f"building the paper's basis into {store_url} (python -m precompute) ...")
    subprocess.run(
        [sys.executable, "-m", "precompute", "--config", str(PAPER_CONFIG), "--store", store_url],
        check=True,
    )


def optimal_load(url: str, ler_id: str, stop: threading.Event, outcome: dict[str, list]) -> None:
    """Keep POSTing /precoder/optimal until ``stop``; record statuses and compute times."""
    client = Client(url)
    users = user_positions(paper_site(), 50, seed=7)
    i = 0
    while not stop.is_set():
        body = orjson.dumps({"ler_id": ler_id, "user": users[i % len(users)].tolist()})
        i += 1
        _, status, data = client.round_trip("POST", "/precoder/optimal", body)
        outcome["status"].append(status)
        if status == 200:
            outcome["compute_ms"].append(orjson.loads(data)["compute_ms"])
        elif status == 501:
            return


def measure_batch(
    client: Client, ler_id: str, users: int, repeats: int
) -> tuple[dict[str, float], float]:
    """Return the median round trip per user of POST /precoder/batch by answer format (ms),
    and the p50 of the single POST /precoder round trips made in turns with them (ms).

    Each repeat sends the batch once per format, then :data:`SINGLES_PER_BATCH` single
    requests: the ratio of the two sees the same moments of the shared machine (measured
    one after the other, the single p50 moved by 0.78-1.19 ms between runs of minutes).
    """
    body = orjson.dumps({"ler_id": ler_id, "users": user_positions(paper_site(), users).tolist()})
    singles = _bodies(ler_id, repeats * SINGLES_PER_BATCH, seed=4)
    times: dict[str, list[float]] = {}
    single_times: list[float] = []
    for repeat in range(repeats):
        for accept in ("application/json", "application/octet-stream"):
            start = time.perf_counter()
            client.conn.request(
                "POST", "/precoder/batch", body=body,
                headers={"Content-Type": "application/json", "Accept": accept},
            )  # fmt: skip
            response = client.conn.getresponse()
            data = response.read()
            times.setdefault(accept, []).append(time.perf_counter() - start)
            if response.status != 200:
                raise RuntimeError(f"POST /precoder/batch: {response.status} {data[:300]!r}")
        chunk = singles[repeat * SINGLES_PER_BATCH : (repeat + 1) * SINGLES_PER_BATCH]
        single_times.extend(measure_precoder(client, chunk))
    per_user = {accept: float(np.median(t)) * 1e3 / users for accept, t in times.items()}
    return per_user, float(np.median(single_times)) * 1e3


def run(url: str, args: argparse.Namespace) -> int:
    """Measure against the server at ``url``; return 0 if every target was met."""
    client = Client(url)
    warm = _bodies(args.ler, args.warmup, seed=1)
    bodies = _bodies(args.ler, args.requests, seed=2)
    measure_precoder(client, warm)
    for _ in range(args.warmup):
        client.round_trip("GET", "/healthz")

    # One POST, then one GET /healthz, in turns: both see the same moments of the host (run
    # one after the other, a drift of the shared machine moved their ratio by 1.9-3.2x).
    posts, health = [], []
    for body in bodies:
        posts.extend(measure_precoder(client, [body]))
        health.append(client.round_trip("GET", "/healthz")[0])
    p50, p99 = _percentiles(posts)
    h50, h99 = _percentiles(health)
    ratio = p50 / h50
    ok = p50 <= TARGET_P50_MS and p99 <= TARGET_P99_MS and ratio <= TARGET_RATIO
    print(f"POST /precoder, sequential, n={len(bodies)}: p50 {p50:.3f} ms, p99 {p99:.3f} ms "
          f"(targets {TARGET_P50_MS} / {TARGET_P99_MS} ms)")  # fmt: skip
    print(f"GET /healthz, sequential, n={len(health)}:   p50 {h50:.3f} ms, p99 {h99:.3f} ms")
    print(f"p50 ratio /precoder : /healthz = {ratio:.2f} (target <= {TARGET_RATIO})")

    if args.batch_users:
        per_user, single = measure_batch(client, args.ler, args.batch_users, BATCH_REPEATS)
        for accept, ms in per_user.items():
            print(f"POST /precoder/batch of {args.batch_users} users, {accept} answer: "
                  f"{ms:.3f} ms per user, round trip (median of {BATCH_REPEATS}; target "
                  f"< {TARGET_BATCH_MS_PER_USER}); {ms / single:.3f}x the p50 of single "
                  f"POST /precoder in turns with the batches, {single:.3f} ms")  # fmt: skip
        ok = ok and min(per_user.values()) < TARGET_BATCH_MS_PER_USER

    if args.optimal_clients <= 0 or args.optimal_seconds <= 0:
        print("POST /precoder beside optimal solves: skipped (--optimal-clients 0 or "
              "--optimal-seconds 0)")  # fmt: skip
        print("all targets met" if ok else "some target missed (see above)")
        return 0 if ok else 1
    stop = threading.Event()
    outcome: dict[str, list] = {"status": [], "compute_ms": []}
    threads = [
        threading.Thread(target=optimal_load, args=(url, args.ler, stop, outcome), daemon=True)
        for _ in range(args.optimal_clients)
    ]
    for t in threads:
        t.start()
    time.sleep(1.0)  # the optimal requests reach the heavy-solver processes
    if outcome["status"] and all(s == 501 for s in outcome["status"]):
        print("POST /precoder/optimal answers 501 (no 'optimal' solver registered): "
              "the p99 under concurrent optimal solves was not measured")  # fmt: skip
        stop.set()
        return 0 if ok else 1
    until = time.monotonic() + args.optimal_seconds
    loaded = measure_precoder(client, _bodies(args.ler, args.requests, seed=3), until)
    stop.set()
    l50, l99 = _percentiles(loaded)
    statuses = {s: outcome["status"].count(s) for s in sorted(set(outcome["status"]))}
    solves = outcome["compute_ms"]
    solve_text = f", median solve {np.median(solves) / 1e3:.1f} s" if solves else ""
    print(f"POST /precoder while {args.optimal_clients} client(s) keep POST /precoder/optimal "
          f"busy for {args.optimal_seconds:.0f} s, n={len(loaded)}: p50 {l50:.3f} ms, "
          f"p99 {l99:.3f} ms; optimal answers {statuses}{solve_text}")  # fmt: skip
    ok = ok and l99 <= TARGET_P99_MS
    print("all targets met" if ok else "some target missed (see above; shared machines are noisy)")
    return 0 if ok else 1


def main() -> int:
    """Parse the arguments, start a server unless --url is given, measure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", help="measure this running server instead of starting one")
    parser.add_argument("--store", default=DEFAULT_STORE_URL, help="store for a started server")
    parser.add_argument("--workers", type=int, default=1, help="workers of a started server")
    parser.add_argument("--ler", default="room-a", help="LER id")
    parser.add_argument("--requests", type=int, default=2000, help="round trips per measure")
    parser.add_argument("--warmup", type=int, default=200, help="round trips before measuring")
    parser.add_argument(
        "--batch-users", type=int, default=400, help="users of the batch measure (0: skip it)"
    )
    parser.add_argument("--optimal-clients", type=int, default=1, help="concurrent optimal loops")
    parser.add_argument(
        "--optimal-seconds", type=float, default=20.0, help="how long /precoder is measured "
        "while optimal solves run"
    )  # fmt: skip
    args = parser.parse_args()
    with ExitStack() as stack:
        url = args.url
        if url is None:
            ensure_basis(args.store)
            server = stack.enter_context(
                ServerProcess(PAPER_CONFIG, args.store, workers=args.workers)
            )
            url = server.url
            print(f"started python -m service on {url} with {args.workers} worker(s)")
        return run(url, args)


if __name__ == "__main__":
    sys.exit(main())
