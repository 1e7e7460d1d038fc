"""Batched DoSP on the paper's LER: cost per user of ``solve_many`` against one-by-one ``solve``.

Run: ``python -m bench.batch_latency [--users 400] [--repeats 7] [--threads 1 2]``

For a batch of random users around the LER (bench._common.user_positions),
times the users' steering vectors plus ``nearfield.solvers.solve_many("dosp",
...)`` (batched search, weights and certificate: what ``POST /precoder/batch``
computes, HTTP excluded), and the same users one by one with ``solve``.
Reports medians over repeats and checks that both give the same ``k``.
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
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="BLAS threads")
    args = parser.parse_args(argv)
    site, basis = paper_basis()
    users = user_positions(site, args.users, seed=1)
    t = site.threshold_linear
    elements = site.array.positions_wl
    for threads in args.threads:
        with threadpool_limits(threads):
            solve_many("dosp", basis, steering_matrix(elements, users[:8]), t)  # warm-up
            batch = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                many = solve_many("dosp", basis, steering_matrix(elements, users), t)
                batch.append((time.perf_counter() - start) / len(users))
            single = []
            for _ in range(max(args.repeats // 3, 1)):
                start = time.perf_counter()
                a_users = steering_matrix(elements, users)
                one = [solve("dosp", basis, a_users[:, u], t) for u in range(len(users))]
                single.append((time.perf_counter() - start) / len(users))
        same = all(m.k == o.k for m, o in zip(many, one, strict=True))
        print(
            f"{threads} BLAS thread(s), {len(users)} users: batched {1e3 * np.median(batch):.3f} "
            f"ms/user (median of {len(batch)}), one by one {1e3 * np.median(single):.3f} ms/user; "
            f"same k: {same}"
        )


if __name__ == "__main__":
    main()
