"""Batched DoSP on the paper's LER: cost per user of ``solve_many`` against one-by-one ``solve``.

Run: ``python -m bench.batch_latency [--users 400] [--repeats 7] [--threads 1 2]``

For a batch of random users around the LER (bench._common.user_positions),
times the users' steering vectors plus ``nearfield.solvers.solve_many("dosp",
...)`` (batched projections and weights, the search and certificate user by user:
what ``POST /precoder/batch`` computes, HTTP excluded) with the batch shared
among ``--threads`` threads (``PRECODER_BATCH_THREADS``; one BLAS thread each),
and the same users one by one with ``solve`` in the same process. Reports medians over repeats and
checks that both give the same ``k``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import paper_basis, user_positions
from nearfield.solvers import solve, solve_many
from nearfield.steering import steering_matrix


def main(argv: list[str] | None = None) -> None:
    """Print the per-user costs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=400)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="threads sharing a batch"
    )
    args = parser.parse_args(argv)
    site, basis = paper_basis()
    users = user_positions(site, args.users, seed=1)
    t = site.threshold_linear
    elements = site.array.positions_wl
    with threadpool_limits(1):
        single = []
        for _ in range(max(args.repeats // 3, 1)):
            start = time.perf_counter()
            a_users = steering_matrix(elements, users, threads=1)
            one = [solve("dosp", basis, a_users[:, u], t) for u in range(len(users))]
            single.append((time.perf_counter() - start) / len(users))
        print(f"one by one: {1e3 * np.median(single):.3f} ms/user (median of {len(single)})")
        for threads in args.threads:

            def batch(points: np.ndarray, threads: int = threads) -> list:
                a = steering_matrix(elements, points, threads=threads, order="F")
                return solve_many("dosp", basis, a, t, threads=threads)

            batch(users[:64])  # warm-up
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                many = batch(users)
                times.append((time.perf_counter() - start) / len(users))
            same = all(m.k == o.k for m, o in zip(many, one, strict=True))
            per_user = np.median(times)
            print(
                f"batched, {threads} thread(s), {len(users)} users: {1e3 * per_user:.3f} ms/user "
                f"(median of {len(times)}), {np.median(single) / per_user:.1f}x one by one; "
                f"same k: {same}"
            )


if __name__ == "__main__":
    main()
