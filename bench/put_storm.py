"""100 concurrent runtime-LER PUTs against a live server, while an AP controller keeps asking.

Run: ``python -m bench.put_storm [--puts 100] [--lers 10] [--workers 2] [--slots 2]``

``python -m service --workers 2`` on ``config/paper.yaml`` (``room-a`` prebuilt in a store
of its own, build slots in a directory of its own), then:

1. the baseline: ``POST /precoder`` (the paper's user, ``room-a``) back to back from one
   client for 5 s: p50 and p99;
2. the hostile requests (the definitions of :data:`HOSTILE`: the issue's, and one refused
   only once sampled; :data:`COSTLY_BATCH`), one each, the list twice: status and time of
   each (the first sampling of a worker spawns its sampler, service/sampler.py);
3. the storm: ``--puts`` PUTs at once (one thread each), spread over ``--lers`` LER ids,
   every body a different definition (a paper-sized room moved by a few wavelengths, so
   every PUT asks for a build), while the same client goes on posting. Printed: the PUTs'
   answers (status counts, p50 and the slowest), ``POST /precoder`` p50 and p99 during
   the storm against the baseline, the most build slots held and the most build processes
   alive at once (sampled every 50 ms), the largest worker and sampler RSS, and the time
   until every LER is ``ready``.

Targets (issue "nothing one request can take a server down"): no 5xx and no dropped
connection; each hostile request refused within 100 ms; ``POST /precoder`` p99
<= 25 ms during the storm; build processes never more
than the slots (plus one waiting per worker); worker RSS under 1 GB.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil

from bench._common import PAPER_CONFIG, PAPER_USER_WL, measured_run
from bench.runtime import definition
from service.slots import HostSlots
from tests.launch import ServerProcess

BODY = {"ler_id": "room-a", "user": list(PAPER_USER_WL)}


class Controller(threading.Thread):
    """One AP controller posting ``POST /precoder`` back to back; latencies by start time."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.samples: list[tuple[float, float, int]] = []  # (start, seconds, status)
        self.stop = threading.Event()

    def run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as client:
            while not self.stop.is_set():
                start = time.perf_counter()
                try:
                    status = client.post("/precoder", json=BODY).status_code
                except httpx.HTTPError:
                    status = 0
                self.samples.append((start, time.perf_counter() - start, status))

    def window(self, start: float, end: float) -> np.ndarray:
        """Return the latencies (ms) of the requests started in ``[start, end)``."""
        return np.array([s * 1e3 for t, s, _ in self.samples if start <= t < end])


def tree(pid: int) -> list[psutil.Process]:
    """Return ``pid``'s descendants (alive)."""
    with contextlib.suppress(psutil.Error):
        return psutil.Process(pid).children(recursive=True)
    return []


def _circle(cx: float, cy: float, radius: float, vertices: int = 1000) -> list[list[float]]:
    turn = np.linspace(0.0, 2 * np.pi, vertices, endpoint=False)
    return [[cx + radius * float(np.cos(a)), cy + radius * float(np.sin(a))] for a in turn]


def _room(**changes: Any) -> dict[str, Any]:
    return {**definition(0.0), **changes}


#: The hostile definitions of the issue, each to be refused (422) from its geometry.
HOSTILE: dict[str, dict[str, Any]] = {
    "sampling_step 5e-324": _room(sampling_step=5e-324),
    "rectangle x: [-1e308, 1e308]": _room(
        regions=[{"kind": "rectangle", "x": [-1e308, 1e308], "y": [0, 500]}]
    ),
    "box z: [-1e308, 1e308]": _room(
        regions=[{"kind": "box", "x": [2000, 2500], "y": [0, 500], "z": [-1e308, 1e308]}]
    ),
    "polygon with a vertex at 1e200": _room(
        regions=[{"kind": "polygon", "points": [[0, 0], [1e200, 0], [0, 1e200]]}]
    ),
    "rectangle of 49.9 M points": _room(
        regions=[{"kind": "rectangle", "x": [2000, 2706.3], "y": [0, 706.3]}], sampling_step=0.1
    ),
    "1000-vertex polygon at step 0.5": _room(
        regions=[{"kind": "polygon", "points": _circle(2250, 250, 250)}], sampling_step=0.5
    ),
    "rectangle at z: 1e308": _room(
        regions=[{"kind": "rectangle", "x": [2000, 2500], "y": [0, 500], "z": 1e308}]
    ),
    # Over the build memory only once sampled (each rectangle alone is under it): the sampler's.
    "two rectangles of 300 k points each": _room(
        regions=[
            {"kind": "rectangle", "x": [2000, 2054.8], "y": [0, 54.8]},
            {"kind": "rectangle", "x": [3000, 3054.8], "y": [0, 54.8]},
        ],
        sampling_step=0.1,
    ),
}


#: A batch the issue saw run 35 s past its budget: refused from its predicted cost.
COSTLY_BATCH = {
    "ler_id": "room-a",
    "method": "dosp-exhaustive",
    "users": [[2000.0 - 1.0 * i, 250.0 + 0.5 * i] for i in range(1000)],
}


def refusals(url: str) -> list[tuple[str, int, float]]:
    """Return (name, status, seconds) of each :data:`HOSTILE` PUT and the costly batch."""
    answers = []
    with httpx.Client(base_url=url, timeout=120) as client:
        sends = [
            (name, "PUT", f"/lers/hostile-{index}", body)
            for index, (name, body) in enumerate(HOSTILE.items())
        ]
        sends.append(("1000-user dosp-exhaustive batch", "POST", "/precoder/batch", COSTLY_BATCH))
        for name, method, path, body in sends:
            start = time.perf_counter()
            try:
                status = client.request(method, path, json=body).status_code
            except httpx.HTTPError:
                status = 0
            answers.append((name, status, time.perf_counter() - start))
    return answers


def spawned(workers: list[psutil.Process], existing: set[int]) -> tuple[int, list[psutil.Process]]:
    """Return the build processes the workers spawned since ``existing``, and their samplers.

    Each worker's first spawned child is its sampler (service/sampler.py): every
    build needs its definition sampled first. Resource trackers are not spawned.
    """
    builds, samplers = 0, []
    for worker in workers:
        direct: list[psutil.Process] = []
        children = []
        with contextlib.suppress(psutil.Error):
            direct = worker.children()
        for child in direct:
            with contextlib.suppress(psutil.Error):
                if child.pid not in existing and "spawn_main" in " ".join(child.cmdline()):
                    children.append((child.create_time(), child.pid, child))
        children.sort()
        samplers += [c for _, _, c in children[:1]]
        builds += max(len(children) - 1, 0)
    return builds, samplers


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--puts", type=int, default=100, help="PUTs sent at once")
    parser.add_argument("--lers", type=int, default=10, help="LER ids they are spread over")
    parser.add_argument("--workers", type=int, default=2, help="uvicorn workers")
    parser.add_argument("--slots", type=int, default=2, help="PRECODER_BUILD_SLOTS")
    parser.add_argument("--timeout", type=float, default=600, help="seconds to wait for ready")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as directory:
        store = str(Path(directory) / "store")
        slots_dir = Path(directory) / "slots"
        run = measured_run([sys.executable, "-m", "precompute", "--config", str(PAPER_CONFIG),
                            "--store", store])  # fmt: skip
        print(f"room-a prebuilt: {run.stdout.strip()}")
        env = {"PRECODER_BUILD_SLOTS": str(args.slots), "PRECODER_BUILD_SLOTS_DIR": str(slots_dir)}
        with ServerProcess(PAPER_CONFIG, store, workers=args.workers, env=env) as server:
            assert server.process is not None
            controller = Controller(server.url)
            controller.start()
            time.sleep(1.0)  # warm up
            base_start = time.perf_counter()
            time.sleep(5.0)
            base_end = time.perf_counter()
            existing = {p.pid for p in tree(server.process.pid)}
            # Twice: the first sampling a worker needs spawns its sampler (about 0.5 s).
            refused = list(zip(refusals(server.url), refusals(server.url), strict=True))

            answers: list[tuple[int, float]] = []
            lock = threading.Lock()

            def put(i: int) -> None:
                ler_id = f"storm-{i % args.lers}"
                start = time.perf_counter()
                try:
                    with httpx.Client(base_url=server.url, timeout=120) as client:
                        status = client.put(f"/lers/{ler_id}", json=definition(5.0 * i)).status_code
                except httpx.HTTPError:
                    status = 0
                with lock:
                    answers.append((status, time.perf_counter() - start))

            threads = [threading.Thread(target=put, args=(i,)) for i in range(args.puts)]
            storm_start = time.perf_counter()
            for thread in threads:
                thread.start()
            slots = HostSlots(slots_dir, args.slots)
            most_slots = most_processes = 0
            most_rss = most_sampler_rss = 0.0
            ids = [f"storm-{i}" for i in range(min(args.lers, args.puts))]
            ready_at = None
            with httpx.Client(base_url=server.url, timeout=60) as probe:
                while time.perf_counter() - storm_start < args.timeout:
                    most_slots = max(most_slots, slots.busy())
                    workers = [p for p in tree(server.process.pid) if p.pid in existing]
                    builds, samplers = spawned(workers, existing)
                    most_processes = max(most_processes, builds)
                    for proc in workers + samplers:
                        with contextlib.suppress(psutil.Error):
                            rss = proc.memory_info().rss / 2**20
                            if proc in samplers:
                                most_sampler_rss = max(most_sampler_rss, rss)
                            else:
                                most_rss = max(most_rss, rss)
                    if all(not t.is_alive() for t in threads):
                        states = [probe.get(f"/lers/{i}").json().get("status") for i in ids]
                        if all(s == "ready" for s in states):
                            ready_at = time.perf_counter()
                            break
                    time.sleep(0.05)
                final = {i: probe.get(f"/lers/{i}").json() for i in ids}
            storm_end = ready_at or time.perf_counter()
            controller.stop.set()
            controller.join()

    base = controller.window(base_start, base_end)
    storm = controller.window(storm_start, storm_end)
    statuses = Counter(s for s, _ in answers)
    put_ms = np.array([d * 1e3 for _, d in answers])
    failed = sum(1 for _, _, s in controller.samples if s != 200)
    print("hostile requests, one each, twice (target: refused within 100 ms):")
    for (name, status, seconds), (_, again, later) in refused:
        print(f"  {name}: {status} in {seconds * 1e3:.1f} ms, then {again} in "
              f"{later * 1e3:.1f} ms")  # fmt: skip
    print(f"{args.puts} PUTs at once over {args.lers} LERs, --workers {args.workers}, "
          f"{args.slots} build slots")  # fmt: skip
    print(f"  PUT answers: {dict(statuses)}; p50 {np.median(put_ms):.0f} ms, "
          f"slowest {put_ms.max():.0f} ms")  # fmt: skip
    print(f"  POST /precoder before: n={base.size}, p50 {np.median(base):.2f} ms, "
          f"p99 {np.percentile(base, 99):.2f} ms")  # fmt: skip
    print(f"  POST /precoder during: n={storm.size}, p50 {np.median(storm):.2f} ms, "
          f"p99 {np.percentile(storm, 99):.2f} ms (target <= 25), not 200: {failed}")  # fmt: skip
    print(f"  build slots held at most {most_slots} of {args.slots}; processes beyond the "
          f"workers' own at most {most_processes} (slots + one waiting per worker: "
          f"{args.slots + args.workers})")  # fmt: skip
    print(f"  largest worker RSS {most_rss:.0f} MB (target < 1024); largest sampler RSS "
          f"{most_sampler_rss:.0f} MB")  # fmt: skip
    took = f"{storm_end - storm_start:.1f} s" if ready_at else f"not within {args.timeout:g} s"
    print(f"  every LER ready after {took}")
    for ler_id, view in final.items():
        if view.get("status") != "ready":
            print(f"    {ler_id}: {view.get('status')} {view.get('reason')!r}")


if __name__ == "__main__":
    main()
