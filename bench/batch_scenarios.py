"""A batch against the same users one at a time, on every kind of scenario, per method.

Run: ``python -m bench.batch_scenarios [--users 5 40] [--repeats 5] [--threads 1]``

The scenarios are the test matrix's (tests/service/test_scenarios.py: {ULA 2-D, UPA 3-D}
x {carrier, band} x {phase, spherical}, two with hardware) and the 16 x 16 panel of the
issue that found batches slow (an 800 MHz band at 28 GHz, spherical, a bed's volume at
1 mW/m^2: tests/service/test_operator_page.py), each basis built in-process. For each
scenario and real-time method (``dosp``, ``rzf``, ``auto``) and each batch size, the
users (around the LER, seeded) are solved as the service does (engine.py): one at a
time (``steering_vector`` + ``solve``) and as one batch (``steering_matrix`` +
``solve_many`` with ``--threads``), one BLAS thread. Printed: the medians over
``--repeats`` in ms per user and their ratio (target: batch <= 1x single), and for
``auto`` how far its single compute went past its ``budget_ms`` plus its certificate
(target: <= 0).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from nearfield.basis import LerBasis
from nearfield.solvers import solve, solve_many
from precoder.config import LerSite
from precoder.store import open_store
from tests.launch import build_config
from tests.service.test_operator_page import PANEL_CONFIG
from tests.service.test_scenarios import _config

METHODS = ("dosp", "rzf", "auto")


def built(directory: Path) -> dict[str, tuple[LerSite, LerBasis]]:
    """Return every scenario's site and basis, built into a store under ``directory``."""
    config = _config()
    config["access_points"] |= PANEL_CONFIG["access_points"]
    config["lers"] |= PANEL_CONFIG["lers"]
    _path, store_url, sites = build_config(directory, config)
    store = open_store(store_url)
    try:
        return {name: (site, store.get(name).basis) for name, site in sites.items()}
    finally:
        store.close()


def users_around(site: LerSite, count: int, seed: int) -> np.ndarray:
    """Return ``count`` user positions (wavelengths) beside the LER, towards the array."""
    rng = np.random.default_rng(seed)
    low, high = site.points_wl.min(axis=0), site.points_wl.max(axis=0)
    span = np.maximum(high - low, 1.0)
    users = np.column_stack(
        [
            rng.uniform(low[0] - span[0], high[0], count),
            rng.uniform(low[1] - 2 * span[1], low[1] - 0.2 * span[1], count),
            rng.uniform(low[2], high[2], count) if high[2] > low[2] else np.zeros(count),
        ]
    )
    return users


def timed(site: LerSite, basis: LerBasis, method: str, users: np.ndarray, threads: int) -> tuple:
    """Return (single, batch) seconds per user of one round, and ``auto``'s overruns.

    The overrun of a single ``auto`` solve: its compute (steering vector, solve and
    certificate) less its ``budget_ms`` and its certificate's time, ms (<= 0: honoured).
    """
    t = site.threshold_linear
    overruns = []
    start = time.perf_counter()
    for user in users:
        begin = time.perf_counter()
        answer = solve(method, basis, basis.steering_vector(user), t)
        if method == "auto":
            compute_ms = (time.perf_counter() - begin) * 1e3
            certificate_ms = compute_ms - float(answer.details["elapsed_ms"])
            overruns.append(compute_ms - float(answer.details["budget_ms"]) - certificate_ms)
    single = (time.perf_counter() - start) / len(users)
    start = time.perf_counter()
    a_users = basis.steering_matrix(users, threads=threads, order="F")
    solve_many(method, basis, a_users, t, threads=threads)
    batch = (time.perf_counter() - start) / len(users)
    return single, batch, overruns


def main(argv: list[str] | None = None) -> None:
    """Print each scenario's per-user times and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, nargs="+", default=[5, 40])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="threads sharing a batch")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1):
        scenarios = built(Path(tmp))
        worst, overrun = 0.0, -np.inf
        print(f"{'scenario':24} {'method':6} {'users':>5} {'single':>9} {'batch':>9} ratio")
        for name, (site, basis) in scenarios.items():
            for method in METHODS:
                for count in args.users:
                    users = users_around(site, count, seed=count)
                    timed(site, basis, method, users[:2], args.threads)  # warm-up
                    rounds = [timed(site, basis, method, users, args.threads)
                              for _ in range(args.repeats)]  # fmt: skip
                    single = float(np.median([r[0] for r in rounds]))
                    batch = float(np.median([r[1] for r in rounds]))
                    worst = max(worst, batch / single)
                    over = [o for r in rounds for o in r[2]]
                    note = f"  auto over its budget: {max(over):+.2f} ms" if over else ""
                    overrun = max([overrun, *over])
                    print(f"{name:24} {method:6} {count:5d} {single * 1e3:8.3f}  "
                          f"{batch * 1e3:8.3f}  {batch / single:.2f}x{note}")  # fmt: skip
        print(f"worst batch / single: {worst:.2f}x (target <= 1)")
        print(f"worst auto compute less its budget and certificate: {overrun:+.2f} ms "
              f"(target <= 0)")  # fmt: skip


if __name__ == "__main__":
    main()
