"""The paper's scenario over a 400 MHz band: precompute, guarantee and real-time cost.

Run: ``python -m bench.wideband [--frequencies 129] [--skip-http]``

Builds ``config/paper-wideband.yaml`` (the paper's LER, a 400 MHz band at 30 GHz) and
``config/paper.yaml`` (the carrier only) each in a process of its own, then:

1. the precompute of the banded LER: wall time and peak resident memory (targets
   <= 30 s, <= 4 GiB);
2. the paper's user (2200, -200): for dosp, dosp-exhaustive and rzf on the banded basis,
   the max power over the LER's samples at ``--frequencies`` evenly spaced frequencies
   over the whole band (by the exact FFT rows, not the certificate), against t; the user
   power at fc (target >= 98.0 % for DoSP); and the narrowband DoSP ``w``'s leak;
3. DoSP's real-time compute on both bases, one BLAS thread, same users (target: banded
   median <= 1 ms), and the ratio;
4. ``POST /precoder`` round trips on two started servers, one per configuration, asked
   in turn on one keep-alive connection each (target: banded p50 <= 2.5x narrowband's).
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

from bench._common import ROOT, measured_run, time_each, user_positions
from nearfield.pattern import max_power_on_grid
from nearfield.solvers import solve
from precoder.config import load_config, resolve_lers
from precoder.store import open_store
from tests.launch import ServerProcess

WIDEBAND = ROOT / "config" / "paper-wideband.yaml"
NARROWBAND = ROOT / "config" / "paper.yaml"
USER = (2200.0, -200.0)


def _post(conn: http.client.HTTPConnection, body: bytes) -> float:
    start = time.perf_counter()
    conn.request("POST", "/precoder", body=body, headers={"Content-Type": "application/json"})
    response = conn.getresponse()
    response.read()
    if response.status != 200:
        raise RuntimeError(f"POST /precoder answered {response.status}")
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frequencies", type=int, default=129, help="frequencies checked")
    parser.add_argument("--skip-http", action="store_true")
    parser.add_argument("--requests", type=int, default=1500)
    args = parser.parse_args(argv)
    print(f"cpus {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="bench-wideband-") as tmp:
        stores = {}
        for name, config in (("wideband", WIDEBAND), ("narrowband", NARROWBAND)):
            store = str(Path(tmp) / name)
            run = measured_run(
                [sys.executable, "-m", "precompute", "--config", str(config), "--store", store]
            )
            print(f"{name} precompute: {run.seconds:.1f} s, peak {run.peak_gib:.2f} GiB")
            print(f"  {run.stdout.strip()}")
            stores[name] = store
        site = resolve_lers(load_config(WIDEBAND))["room-a"]
        wide = open_store(stores["wideband"]).get("room-a").basis
        narrow = open_store(stores["narrowband"]).get("room-a").basis
        band = wide.radio.band
        assert band is not None
        ratios = band.dense_ratios(args.frequencies)
        t = site.threshold_linear

        def band_max(weights: np.ndarray) -> float:
            peaks = [
                max_power_on_grid(
                    weights, wide.radio, site.region, site.sampling_step_wl,
                    frequency_ratio=float(f),
                ).max_power[0]
                for f in ratios
            ]  # fmt: skip
            return float(max(peaks))

        print(
            f"banded basis: rank {wide.rank} (carrier only: {narrow.rank}), F = {band.nodes} "
            f"frequencies, M = {wide.n_columns:,} columns, node threshold "
            f"{10 * np.log10(wide.node_threshold(t)):.2f} dB for t = {10 * np.log10(t):g} dB"
        )
        with threadpool_limits(1):
            for method in ("dosp", "dosp-exhaustive", "rzf"):
                start = time.perf_counter()
                p = solve(method, wide, wide.steering_vector(USER), t)
                ms = (time.perf_counter() - start) * 1e3
                print(
                    f"{method:>16}: k {p.k}, user power at fc {100 * p.user_power:.2f} %, "
                    f"certified {10 * np.log10(p.max_ler_power):.2f} dB, max over {ratios.size} "
                    f"frequencies {10 * np.log10(band_max(p.weights)):.2f} dB ({ms:.1f} ms)"
                )
            p = solve("dosp", narrow, narrow.steering_vector(USER), t)
            print(
                f"narrowband dosp: k {p.k}, user power {100 * p.user_power:.2f} %, certified at "
                f"fc {10 * np.log10(p.max_ler_power):.2f} dB, max over the band "
                f"{10 * np.log10(band_max(p.weights)):.2f} dB"
            )
            users = user_positions(site, 400, seed=3)
            timings = {}
            for name, basis in (("narrowband", narrow), ("wideband", wide)):
                timings[name] = time_each(
                    lambda u, b=basis: solve("dosp", b, b.steering_vector(u), t), users
                )
                print(f"DoSP compute, {name}: {timings[name]}")
            print(
                f"DoSP median wideband / narrowband: "
                f"{timings['wideband'].median_ms / timings['narrowband'].median_ms:.2f}"
            )
        if not args.skip_http:
            bodies = [orjson.dumps({"ler_id": "room-a", "user": u.tolist()}) for u in users]
            with (
                ServerProcess(WIDEBAND, stores["wideband"]) as w_server,
                ServerProcess(NARROWBAND, stores["narrowband"]) as n_server,
            ):
                conns = {
                    name: http.client.HTTPConnection("127.0.0.1", server.port, timeout=60)
                    for name, server in (("wideband", w_server), ("narrowband", n_server))
                }
                times: dict[str, list[float]] = {name: [] for name in conns}
                for i in range(args.requests + 100):
                    body = bodies[i % len(bodies)]
                    for name, conn in conns.items():
                        elapsed = _post(conn, body)
                        if i >= 100:
                            times[name].append(elapsed)
            p50 = {name: float(np.median(v)) * 1e3 for name, v in times.items()}
            for name, values in times.items():
                print(
                    f"POST /precoder {name}: p50 {p50[name]:.2f} ms, p99 "
                    f"{np.percentile(values, 99) * 1e3:.2f} ms"
                )
            print(f"p50 wideband / narrowband: {p50['wideband'] / p50['narrowband']:.2f} (<= 2.5)")
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
