"""Throughput of one server: ``GET /healthz`` against ``POST /precoder``, closed loop, same run.

Run: ``python -m bench.throughput [--workers 2] [--connections 16] [--seconds 5]``

Starts ``python -m service`` on ``config/paper.yaml`` (the paper's basis prebuilt in a store
of its own), then drives it with ``--connections`` keep-alive connections, each sending its
next request as soon as its answer is read (a closed loop, as wrk does), for ``--seconds``
per measure, the measures taking turns in 1-second slices (a shared machine's slow moments
then weigh on all of them alike): ``/healthz`` (the framework's floor), ``POST /precoder``
for the paper's user (JSON), and the same with ``Accept: application/octet-stream``. Prints
requests per second, p50 and p99, and each one's ratio to ``/healthz``.

The client is a small asyncio one over raw sockets (``asyncio.open_connection``, HTTP/1.1,
answers framed by Content-Length), not locust or httpx: on 2 cores the client shares the
machine with the server, so it must spend as little CPU per request as it can (no header
objects, no JSON parsing of the answer), and the same client drives every measure, so its
cost weighs on the floor and on the ratio alike.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

from bench._common import PAPER_CONFIG, PAPER_USER_WL, measured_run
from tests.launch import ServerProcess

BODY = orjson.dumps({"ler_id": "room-a", "user": list(PAPER_USER_WL)})


def request(method: str, path: str, body: bytes = b"", accept: str = "application/json") -> bytes:
    """Return one HTTP/1.1 keep-alive request's bytes."""
    head = f"{method} {path} HTTP/1.1\r\nHost: bench\r\nAccept: {accept}\r\n"
    if body:
        head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
    return head.encode() + b"\r\n" + body


async def connection(port: int, payload: bytes, until: float, latencies: list[float]) -> int:
    """Send ``payload`` back to back on one connection until ``until``; return the non-200s."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    bad = 0
    try:
        while time.perf_counter() < until:
            start = time.perf_counter()
            writer.write(payload)
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n"):
                if line[:15].lower() == b"content-length:":
                    length = int(line[15:])
            await reader.readexactly(length)
            latencies.append(time.perf_counter() - start)
            bad += not head.startswith(b"HTTP/1.1 200")
    finally:
        writer.close()
    return bad


async def closed_loop(
    port: int, payload: bytes, connections: int, seconds: float, latencies: list[float]
) -> tuple[float, int]:
    """Run one closed loop for ``seconds``, latencies appended; return (elapsed s, non-200s)."""
    until = time.perf_counter() + seconds
    start = time.perf_counter()
    bad = await asyncio.gather(
        *(connection(port, payload, until, latencies) for _ in range(connections))
    )
    return time.perf_counter() - start, sum(bad)


def measure(
    port: int, payloads: dict[str, bytes], connections: int, seconds: float, slice_s: float = 1.0
) -> dict[str, dict]:
    """Return each payload's requests per second, p50 and p99 (ms) and non-200 count.

    The payloads take turns in slices of ``slice_s`` until each had ``seconds``: a
    shared machine's slow moments weigh on every measure alike, not on one.
    """
    latencies: dict[str, list[float]] = {name: [] for name in payloads}
    elapsed = dict.fromkeys(payloads, 0.0)
    bad = dict.fromkeys(payloads, 0)
    for _ in range(max(1, round(seconds / slice_s))):
        for name, payload in payloads.items():
            spent, failed = asyncio.run(
                closed_loop(port, payload, connections, slice_s, latencies[name])
            )
            elapsed[name] += spent
            bad[name] += failed
    out = {}
    for name, times in latencies.items():
        ms = np.array(times) * 1e3
        out[name] = {
            "rate": len(times) / elapsed[name],
            "p50": float(np.median(ms)),
            "p99": float(np.percentile(ms, 99)),
            "bad": bad[name],
        }
    return out


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="uvicorn workers")
    parser.add_argument("--connections", type=int, default=16, help="keep-alive connections")
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds per measure")
    args = parser.parse_args(argv)
    payloads = {
        "GET /healthz": request("GET", "/healthz"),
        "POST /precoder (JSON)": request("POST", "/precoder", BODY),
        "POST /precoder (binary)": request("POST", "/precoder", BODY, "application/octet-stream"),
    }
    with tempfile.TemporaryDirectory() as directory:
        store = str(Path(directory) / "store")
        measured_run([sys.executable, "-m", "precompute", "--config", str(PAPER_CONFIG),
                      "--store", store])  # fmt: skip
        with ServerProcess(PAPER_CONFIG, store, workers=args.workers) as server:
            measure(server.port, payloads, args.connections, 1.0)  # warm every worker's path
            figures = measure(server.port, payloads, args.connections, args.seconds)
    floor = figures["GET /healthz"]["rate"]
    print(f"--workers {args.workers}, {args.connections} keep-alive connections, closed loop, "
          f"{args.seconds:g} s each in turns of 1 s")  # fmt: skip
    for name, f in figures.items():
        print(f"  {name}: {f['rate']:,.0f} req/s ({f['rate'] / floor:.2f}x /healthz), "
              f"p50 {f['p50']:.2f} ms, p99 {f['p99']:.2f} ms, not 200: {f['bad']}")  # fmt: skip


if __name__ == "__main__":
    main()
