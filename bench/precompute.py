"""The whole precompute process on the paper's LER, against a plain numpy.linalg.svd script.

Run: ``python -m bench.precompute [--rounds 3] [--config config/paper.yaml]``

Times, as whole processes started from this one (interpreter start-up and
imports included, as a user would see them), alternating so that both see
the same machine load:

- ``python -m precompute --config FILE --store <tmpdir> --force``: config,
  steering matrix, randomized basis, residual, record written (fsynced) to the
  file store;
- a plain script that builds the same ``A`` (``nearfield.steering``, numpy
  only) and calls ``numpy.linalg.svd(A, full_matrices=False)``.

Prints every round, the medians and their ratio (target <= 0.6), and the
load average: on a shared machine the figures move with what else runs.
Threaded OpenBLAS factorisations slow down a lot when the cores are shared
(see nearfield.basis), which hurts the plain SVD most; ``--threads 1`` runs
both processes with one BLAS thread, a comparison that load moves less.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench._common import PAPER_CONFIG, ROOT

TARGET_RATIO = 0.6

PLAIN_SVD_SCRIPT = """
import json, sys, time
start = time.perf_counter()
import numpy as np
from precoder.config import load_config, resolve_lers
site = resolve_lers(load_config(sys.argv[1]))[sys.argv[2]]
from nearfield.steering import steering_matrix
ready = time.perf_counter()
A = steering_matrix(site.array.positions_wl, site.points_wl)
built = time.perf_counter()
U, sigma, Vh = np.linalg.svd(A, full_matrices=False)
done = time.perf_counter()
print(json.dumps({"imports_s": ready - start, "steering_s": built - ready,
                  "svd_s": done - built, "shape": list(A.shape)}))
"""


def _timed(command: list[str], env: dict[str, str]) -> tuple[float, str]:
    """Return the wall time (s) of a process and its stdout; raise if it fails."""
    start = time.perf_counter()
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({result.returncode}):\n{result.stderr}")
    return seconds, result.stdout


def main() -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    parser.add_argument("--config", default=str(PAPER_CONFIG), help="configuration file")
    parser.add_argument("--ler", default="room-a", help="the LER the plain script decomposes")
    parser.add_argument(
        "--threads", type=int, default=None, help="BLAS threads of both processes (default: all)"
    )
    args = parser.parse_args()

    env = dict(os.environ)
    if args.threads is not None:
        for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[name] = str(args.threads)
    print(
        f"cpus {os.cpu_count()}, OPENBLAS_NUM_THREADS={env.get('OPENBLAS_NUM_THREADS')}, "
        f"load average {os.getloadavg()[0]:.2f} at start"
    )
    fast: list[float] = []
    plain: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench-precompute-") as tmp:
        precompute = [
            sys.executable,
            "-m",
            "precompute",
            "--config",
            args.config,
            "--store",
            str(Path(tmp) / "store"),
            "--ler",
            args.ler,
            "--force",
        ]
        svd = [sys.executable, "-c", PLAIN_SVD_SCRIPT, args.config, args.ler]
        for round_ in range(1, args.rounds + 1):
            seconds, out = _timed(precompute, env)
            fast.append(seconds)
            print(f"round {round_}: precompute process {seconds:6.2f} s | {out.strip()}")
            seconds, out = _timed(svd, env)
            plain.append(seconds)
            parts = json.loads(out)
            print(
                f"round {round_}: plain svd process  {seconds:6.2f} s | imports "
                f"{parts['imports_s']:.2f} s, steering {parts['steering_s']:.2f} s, "
                f"numpy.linalg.svd {parts['svd_s']:.2f} s of A {tuple(parts['shape'])}"
            )
    fast_s, plain_s = statistics.median(fast), statistics.median(plain)
    ratio = fast_s / plain_s
    paired = [f / p for f, p in zip(fast, plain, strict=True)]
    print(
        f"median: precompute {fast_s:.2f} s, plain svd {plain_s:.2f} s, ratio {ratio:.2f} "
        f"(target <= {TARGET_RATIO}: {'met' if ratio <= TARGET_RATIO else 'NOT met'}); "
        f"per-round ratios {', '.join(f'{r:.2f}' for r in paired)}; "
        f"load average {os.getloadavg()[0]:.2f} at end"
    )


if __name__ == "__main__":
    main()
