"""XL-MIMO scale in 3-D: a planar array and a volume LER of 35,301 samples, end to end.

Run: ``python -m bench.xl [--columns 32] [--rounds 3] [--skip-plain] [--skip-http] [--also 64]``

The scenario (DESIGN of issue 11): a ``C x C`` uniform planar array, half-wavelength
spaced, in the plane ``x = 0``, and a box ``[300, 500] x [-100, 100] x [-50, 50]``
wavelengths sampled every 5 wavelengths (Q = 41 x 41 x 21 = 35,301), t = -80 dB. Measures,
each in a process of its own (wall time and peak resident memory):

1. ``python -m precompute`` of that LER into a new file store (the basis builder
   streams the steering matrix when it exceeds 1 GiB and decomposes it with the
   randomized range finder);
2. a plain script that builds ``A`` whole (``nearfield.steering``) and calls
   ``numpy.linalg.svd(A, full_matrices=False)``, side by side (``--skip-plain`` skips
   it: for C = 64 it takes many minutes); the ratio of the two, over ``--rounds``
   pairs in alternating order;
3. DoSP's real-time compute (steering vector, search, weights, certificate), one BLAS
   thread, for 400 users around the box, three passes over them: median and p99, and
   beside it one read of the basis ``B`` (``conj(a)^T B``), the memory floor; then the
   weak-user ray test of the same users skipping far blocks of samples, against one full
   pass over them, in turns;
4. ``POST /precoder`` round trips on a started ``python -m service`` (one worker, one
   keep-alive connection), taking turns with the same on a server of the paper's LER
   started beside it: p50 and p99 of both, and the ratio of the p50s;
5. DoSP's compute and its two products with ``B`` on both LERs, in turns, back to back
   and after idle gaps of 0.5 ms (a sequential client's requests: what the round trips
   of 4 pay), with the bandwidth ``B`` is read at.

Targets for C = 32: precompute <= 0.6x the plain script, peak <= 6 GiB, DoSP median
<= 1 ms, POST /precoder p50 <= 3 ms and <= 1.3x the paper's LER's. ``--also 64`` then
builds the 64 x 64 array's basis (N = 4096) and reports its time, memory, rank and DoSP
latency.
"""

from __future__ import annotations

import argparse
import http.client
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson
from threadpoolctl import threadpool_limits

from bench._common import (
    PAPER_CONFIG,
    PAPER_USER_WL,
    MeasuredRun,
    measured_run,
    search_and_peak,
    time_each,
    unavoidable_products,
)
from nearfield.basis import LerBasis
from nearfield.cause import _ray_samples, basis_ray_blocks, ray_samples_many
from nearfield.solvers import prepare, solve
from precoder.config import load_config, resolve_lers
from precoder.store import open_store
from tests.launch import ServerProcess

T_DB = -80.0
BOX = {"kind": "box", "x": [300, 500], "y": [-100, 100], "z": [-50, 50]}

PLAIN_SVD_SCRIPT = """
import json, sys, time
start = time.perf_counter()
import numpy as np
from precoder.config import load_config, resolve_lers
site = resolve_lers(load_config(sys.argv[1]))["box"]
from nearfield.steering import steering_matrix
ready = time.perf_counter()
A = steering_matrix(site.array.positions_wl, site.points_wl)
built = time.perf_counter()
sigma = np.linalg.svd(A, full_matrices=False)[1]
done = time.perf_counter()
rank = int(np.count_nonzero(sigma > 1e-10 * sigma[0]))
print(json.dumps({"steering_s": built - ready, "svd_s": done - built, "rank": rank}))
"""


def write_config(directory: Path, columns: int) -> Path:
    """Write the scenario's configuration for a ``columns x columns`` array; return its path."""
    path = directory / f"xl-{columns}.yaml"
    path.write_text(
        "access_points:\n"
        "  ap:\n"
        "    unit: wavelength\n"
        "    frequency_hz: 28.0e9\n"
        f"    array: {{kind: upa, rows: {columns}, columns: {columns}, spacing: 0.5, "
        "plane: yz, center: [0, 0, 0]}\n"
        "lers:\n"
        "  box:\n"
        "    access_point: ap\n"
        f"    regions: [{orjson.dumps(BOX).decode()}]\n"
        "    sampling_step: 5\n"
        f"    threshold_db: {T_DB}\n",
        encoding="utf-8",
    )
    return path


def users_around(count: int, seed: int = 0) -> np.ndarray:
    """Return user positions (wavelengths) around the box, outside it, in front of the array."""
    rng = np.random.default_rng(seed)
    users = np.column_stack(
        [
            rng.uniform(100, 700, 4 * count),
            rng.uniform(-300, 300, 4 * count),
            rng.uniform(-80, 80, 4 * count),
        ]
    )
    inside = (np.abs(users[:, 1]) <= 105) & (users[:, 0] >= 295) & (users[:, 0] <= 505)
    return users[~inside][:count]


def precompute(config: Path, store: str) -> MeasuredRun:
    """Build the LER's basis in a measured process, print its figures and return them."""
    run = measured_run(
        [sys.executable, "-m", "precompute", "--config", str(config), "--store", store, "--force"]
    )
    summary = run.stdout.strip()
    print(f"precompute process: {run.seconds:.1f} s, peak {run.peak_gib:.2f} GiB | {summary}")
    return run


def plain_svd(config: Path) -> MeasuredRun:
    """Run the plain script (``steering_matrix`` + ``numpy.linalg.svd``); print its figures."""
    plain = measured_run([sys.executable, "-c", PLAIN_SVD_SCRIPT, str(config)])
    parts = orjson.loads(plain.stdout)
    print(
        f"plain numpy.linalg.svd process: {plain.seconds:.1f} s, peak {plain.peak_gib:.2f} GiB "
        f"(steering {parts['steering_s']:.1f} s, svd {parts['svd_s']:.1f} s, rank {parts['rank']})"
    )
    return plain


def side_by_side(config: Path, store: str, rounds: int) -> None:
    """Print precompute / plain over ``rounds`` pairs, each pair in the other order than the last.

    The first large allocation after a while costs more (the kernel finds and
    clears the pages: 1.2 s instead of 0.7 for the steering matrix of the
    first of three builds in a row), so whichever runs first pays it; pairs
    alternate, and the ratio is that of the medians.
    """
    fast, plain = [], []
    for index in range(max(rounds, 1)):
        if index % 2 == 0:
            fast.append(precompute(config, store).seconds)
            plain.append(plain_svd(config).seconds)
        else:
            plain.append(plain_svd(config).seconds)
            fast.append(precompute(config, store).seconds)
    ratios = ", ".join(f"{f / p:.2f}" for f, p in zip(fast, plain, strict=True))
    print(
        f"precompute / plain = {np.median(fast) / np.median(plain):.2f} (medians "
        f"{np.median(fast):.1f} vs {np.median(plain):.1f} s; per pair {ratios}; target <= 0.6)"
    )


def dosp_latency(config: Path, store: str, passes: int = 3) -> None:
    """Print DoSP's real-time compute (one BLAS thread) for users around the box.

    Each of the 400 users is timed ``passes`` times, in passes over all of them
    (this machine's speed drifts by 10 % over minutes: one pass is a sample of
    one moment). Beside it, in the same loop, one product ``conj(a)^T B``:
    one read of the basis, the memory floor the answer's 2.5 reads of ``B``
    stand on (``B^H a``, the weights' first ``k`` columns, ``B^H w``).
    """
    site = resolve_lers(load_config(config))["box"]
    basis = open_store(store).get("box").basis
    t = 10 ** (T_DB / 10)
    users = users_around(400)
    with threadpool_limits(1):
        prepare(basis)  # as the service does when it loads a basis (compiled kernels and all)
        every = np.concatenate([users] * passes)
        timing = time_each(lambda u: solve("dosp", basis, basis.steering_vector(u), t), every)
        vectors = [basis.steering_vector(u) for u in users]
        one_read = time_each(lambda a: np.dot(np.conj(a), basis.B), np.array(vectors * passes))
        powers = [solve("dosp", basis, basis.steering_vector(u), t).user_power for u in users[:200]]
    with threadpool_limits(2):  # PRECODER_BLAS_THREADS=2: both cores on one answer
        two = time_each(lambda u: solve("dosp", basis, basis.steering_vector(u), t), users)
    print(
        f"DoSP compute N={site.n_elements} Q={site.n_samples} rank={basis.rank}: {timing}; "
        f"user power median {100 * np.median(powers):.1f} % of MRT"
    )
    reads = timing.median_ms / one_read.median_ms
    print(
        f"one read of B ({basis.B.nbytes / 2**20:.1f} MiB, conj(a)^T B): median "
        f"{one_read.median_ms:.3f} ms; DoSP median = {reads:.2f} reads"
    )
    print(f"DoSP compute with two BLAS threads (one pass): {two}")
    with threadpool_limits(1):
        one, two = search_and_peak(basis, vectors, t)
    print(
        f"the search with its certificate's maximum: {one:.4f} ms median in one pass, "
        f"{two:.4f} ms as the search then the maximum from scratch, in turns "
        f"({one / two:.2f}x)"
    )
    blocked, full = ray_test_in_turns(basis, users, site.sampling_step_wl)
    print(
        f"a weak user's ray test over the {site.n_samples:,} samples: {blocked:.4f} ms a user "
        f"skipping far blocks (cause.RayBlocks), {full:.4f} ms as one full pass, in turns "
        f"({blocked / full:.2f}x)"
    )


def ray_test_in_turns(
    basis: LerBasis, users: np.ndarray, tolerance_wl: float
) -> tuple[float, float]:
    """Return the ray test's ms a user, skipping far blocks and as a full pass, in turns.

    Both answers are checked equal, user by user.
    """
    points = np.ascontiguousarray(basis.points_wl)
    elements = basis.elements_wl
    centre = np.ascontiguousarray(elements.mean(axis=0))
    blocks = basis_ray_blocks(basis)
    rays = [np.ascontiguousarray(u - centre) for u in users]
    ray_samples_many(elements, points, users[:1], tolerance_wl, blocks)  # compiled
    _ray_samples(points, centre, rays[0], tolerance_wl)
    times = np.empty((2, 3))
    for turn in range(3):
        start = time.perf_counter()
        between, beyond = ray_samples_many(elements, points, users, tolerance_wl, blocks)
        times[0, turn] = time.perf_counter() - start
        start = time.perf_counter()
        full = [_ray_samples(points, centre, ray, tolerance_wl) for ray in rays]
        times[1, turn] = time.perf_counter() - start
        if list(zip(between.tolist(), beyond.tolist(), strict=True)) != full:
            raise RuntimeError("the ray test skipping blocks disagrees with the full pass")
    per_user = np.median(times, axis=1) * 1e3 / len(users)
    return float(per_user[0]), float(per_user[1])


def http_latency(config: Path, store: str, paper_store: str, requests: int = 1000) -> None:
    """Print POST /precoder round trips on the XL server and on the paper's, taking turns.

    Two one-worker servers started side by side, one keep-alive connection each; the
    requests alternate between them, so both see the same load: p50, p99 and the ratio
    of the p50s.
    """
    xl_bodies = [
        orjson.dumps({"ler_id": "box", "user": u.tolist()}) for u in users_around(requests, 1)
    ]
    paper_body = orjson.dumps({"ler_id": "room-a", "user": list(PAPER_USER_WL)})
    with ServerProcess(config, store) as xl, ServerProcess(PAPER_CONFIG, paper_store) as paper:
        connections = [
            http.client.HTTPConnection("127.0.0.1", server.port, timeout=60)
            for server in (xl, paper)
        ]
        times: list[list[float]] = [[], []]
        for i, body in enumerate(xl_bodies + xl_bodies[:100]):
            for side, payload in enumerate((body, paper_body)):
                conn = connections[side]
                start = time.perf_counter()
                conn.request(
                    "POST", "/precoder", body=payload, headers={"Content-Type": "application/json"}
                )
                response = conn.getresponse()
                response.read()
                if response.status != 200:
                    raise RuntimeError(f"POST /precoder answered {response.status}")
                if i >= 100:  # warm-up first
                    times[side].append(time.perf_counter() - start)
    (xl_p50, xl_p99), (paper_p50, paper_p99) = (
        (float(np.median(t) * 1e3), float(np.percentile(t, 99) * 1e3)) for t in times
    )
    print(f"POST /precoder: p50 {xl_p50:.2f} ms, p99 {xl_p99:.2f} ms (n={len(times[0])}); the "
          f"paper's LER in turns, same run: p50 {paper_p50:.2f} ms, p99 {paper_p99:.2f} ms; "
          f"p50 ratio {xl_p50 / paper_p50:.2f}x")  # fmt: skip


def after_idle(store: str, paper_store: str, count: int = 300, idle_s: float = 5e-4) -> None:
    """Print DoSP's compute and its two products with ``B``, back to back and after idle gaps.

    The XL basis (users around the box) and the paper's (its user) take turns call by
    call; each call follows an idle gap of ``idle_s`` (as a server's between a
    sequential client's requests) or none. One BLAS thread. The products are ``B^H
    a`` and ``B_k c_k`` at DoSP's ``k``: their bytes of ``B`` over their time is
    the bandwidth ``B`` is read at.
    """
    cases = {
        "XL": (open_store(store).get("box").basis, users_around(count, 1)),
        "paper's": (open_store(paper_store).get("room-a").basis, np.array([PAPER_USER_WL] * count)),
    }
    t = 10 ** (T_DB / 10)

    with threadpool_limits(1):
        kept = {}
        for name, (basis, users) in cases.items():
            prepare(basis)
            kept[name] = [solve("dosp", basis, basis.steering_vector(u), t).k for u in users]
        for gap in (0.0, idle_s):
            times: dict[tuple[str, str], list[float]] = {}
            for i in range(count):
                for name, (basis, users) in cases.items():
                    for what in ("dosp", "products"):
                        if gap:
                            time.sleep(gap)
                        a_us = basis.steering_vector(users[i])
                        start = time.perf_counter()
                        if what == "dosp":
                            solve("dosp", basis, a_us, t)
                        else:
                            unavoidable_products(basis, a_us, kept[name][i])
                        times.setdefault((name, what), []).append(time.perf_counter() - start)
            parts = []
            for name, (basis, _) in cases.items():
                dosp_ms = float(np.median(times[(name, "dosp")])) * 1e3
                products_ms = float(np.median(times[(name, "products")])) * 1e3
                read = basis.B.nbytes * (1 + float(np.median(kept[name])) / basis.rank)
                parts.append(
                    f"{name} DoSP {dosp_ms:.3f} ms, its products {products_ms:.3f} ms "
                    f"({read / 2**20:.1f} MiB of B at {read / 2**30 / products_ms * 1e3:.0f} GiB/s)"
                )
            when = f"after {gap * 1e3:g} ms idle" if gap else "back to back"
            print(f"{when}: " + "; ".join(parts))


def main(argv: list[str] | None = None) -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--columns", type=int, default=32, help="the array is C x C (default 32)")
    parser.add_argument("--skip-plain", action="store_true", help="skip the plain SVD script")
    parser.add_argument("--skip-http", action="store_true", help="skip the HTTP round trips")
    parser.add_argument("--also", type=int, nargs="*", default=[], help="more C to build (64)")
    parser.add_argument(
        "--rounds", type=int, default=1, help="precompute / plain pairs, order alternating"
    )
    args = parser.parse_args(argv)
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="bench-xl-") as tmp:
        for columns in [args.columns, *args.also]:
            config = write_config(Path(tmp), columns)
            store = str(Path(tmp) / f"store-{columns}")
            print(f"--- UPA {columns} x {columns} (N = {columns * columns}), box of 35,301 samples")
            if args.skip_plain or columns != args.columns:
                precompute(config, store)
            else:
                side_by_side(config, store, args.rounds)
            dosp_latency(config, store)
            if not args.skip_http and columns == args.columns:
                paper_store = str(Path(tmp) / "store-paper")
                measured_run([sys.executable, "-m", "precompute", "--config", str(PAPER_CONFIG),
                              "--store", paper_store])  # fmt: skip
                http_latency(config, store, paper_store)
                after_idle(store, paper_store)
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
