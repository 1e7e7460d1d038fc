"""Batched DoSP on the paper's LER: cost per user of ``solve_many`` against one-by-one ``solve``.

Run: ``python -m bench.batch_latency [--users 400] [--repeats 7] [--threads 1 2]``

For a batch of random users around the LER (bench._common.user_positions),
times the users' steering vectors plus ``nearfield.solvers.solve_many("dosp",
...)`` (batched projections and weights, the search and certificate user by user:
what ``POST /precoder/batch`` computes, HTTP excluded) with the batch shared
among ``--threads`` threads (``PRECODER_BATCH_THREADS``; one BLAS thread each),
and the same users one by one with ``solve`` in the same process. Reports medians over repeats and
checks that both give the same ``k``. In turns with each batch, its unavoidable products
on the same threads: the steering vectors, ``B^H a`` and ``B_k c_k`` of every user (two
matrix products of ``r x N`` per user, with each user's own ``k``): the floor of a
batch's compute. Then, in turns: the batch's steering vectors rows first, by the
compiled pass over the points (``steering_matrix(..., order="F")``) and by numpy's
distances and phases in chunks of 256 points, on the same threads;
the division of the weights by their norms, on the float64 view
(``points.divide_in_place``) and as numpy's complex division.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import paper_basis, user_positions
from nearfield.basis import LerBasis
from nearfield.parallel import executor
from nearfield.points import divide_in_place, row_norms_squared
from nearfield.solvers import _MIN_USERS_PER_THREAD, solve, solve_many
from nearfield.steering import _fill, steering_matrix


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
            k = np.array([o.k for o in one])
            times, floor = [], []
            for _ in range(args.repeats):
                start = time.perf_counter()
                many = batch(users)
                times.append((time.perf_counter() - start) / len(users))
                start = time.perf_counter()
                _products(basis, elements, users, k, threads)
                floor.append((time.perf_counter() - start) / len(users))
            same = all(m.k == o.k for m, o in zip(many, one, strict=True))
            per_user, products = np.median(times), np.median(floor)
            print(
                f"batched, {threads} thread(s), {len(users)} users: {1e3 * per_user:.3f} ms/user "
                f"(median of {len(times)}), {np.median(single) / per_user:.1f}x one by one; "
                f"same k: {same}; its products in turns {1e3 * products:.3f} ms/user "
                f"({per_user / products:.2f}x)"
            )
            compiled, numpy_rows = _in_turns(
                lambda th=threads: steering_matrix(elements, users, threads=th, order="F"),
                lambda th=threads: _numpy_rows(elements, users, th),
                lambda: None,
                rounds=100,
            )
            same_bits = np.array_equal(
                steering_matrix(elements, users, threads=threads, order="F"),
                _numpy_rows(elements, users, threads),
            )
            print(f"the batch's steering vectors rows first, {threads} thread(s): "
                  f"{1e3 * compiled:.3f} ms by the compiled pass, {1e3 * numpy_rows:.3f} ms by "
                  f"numpy in chunks of 256, in turns ({compiled / numpy_rows:.2f}x; the same "
                  f"bits: {same_bits})")  # fmt: skip
        weights = np.array([p.weights for p in one])
        divisors = np.sqrt(row_norms_squared(weights))[:, None]
        for name, values, by in (("a batch's", weights, divisors), ("one user's", weights[0], 1.0)):
            view, numpy_div = _in_turns(
                lambda v=values, d=by: divide_in_place(v.copy(), d),
                lambda v=values, d=by: _numpy_divide(v.copy(), d),
                lambda v=values: v.copy(),
            )
            print(f"the division of {name} weights by their norms ({values.size:,} entries): "
                  f"{1e3 * view:.4f} ms on the float64 view (points.divide_in_place), "
                  f"{1e3 * numpy_div:.4f} ms as numpy's complex division, in turns "
                  f"({view / numpy_div:.2f}x)")  # fmt: skip


def _products(
    basis: LerBasis, elements: np.ndarray, users: np.ndarray, k: np.ndarray, threads: int
) -> np.ndarray:
    """Return ``B_k c_k`` of each user (rows), after the steering vectors and ``B^H a``.

    The users shared among ``threads`` threads as ``solve_many`` shares them.
    """
    rows = steering_matrix(elements, users, threads=threads, order="F").T
    kept = np.arange(basis.rank)[None, :] < k[:, None]

    def run(lo: int, hi: int) -> np.ndarray:
        c = rows[lo:hi] @ basis.B_conj
        return np.where(kept[lo:hi], c, 0.0) @ basis.B.T

    parts = max(min(threads, len(users) // _MIN_USERS_PER_THREAD), 1)
    bounds = np.linspace(0, len(users), parts + 1).astype(int)
    return np.concatenate(list(executor(parts).map(run, bounds[:-1], bounds[1:])))


def _numpy_rows(elements: np.ndarray, points: np.ndarray, threads: int) -> np.ndarray:
    """Return the steering vectors of ``points`` rows first (``(N, P)``, F-ordered) by numpy.

    ``steering._fill`` without the element columns (``distances_wl``'s and
    ``_phase_fraction``'s array operations) in chunks of 256 points, shared among
    ``threads`` threads from two chunks on.
    """
    out = np.empty((points.shape[0], elements.shape[0]), dtype=np.complex128)

    def fill(lo: int) -> None:
        hi = min(lo + 256, points.shape[0])
        _fill(elements, points[lo:hi], out[lo:hi], True, 1.0, None)

    starts = range(0, points.shape[0], 256)
    if threads > 1 and len(starts) >= 2:
        list(executor(min(threads, len(starts))).map(fill, starts))
    else:
        for lo in starts:
            fill(lo)
    out *= 1.0 / np.sqrt(elements.shape[0])
    return out.T


def _numpy_divide(values: np.ndarray, divisors: float | np.ndarray) -> None:
    """Divide ``values`` in place by ``divisors`` with numpy's complex division."""
    values /= divisors


def _in_turns(
    first: Callable[[], object],
    second: Callable[[], object],
    overhead: Callable[[], object],
    rounds: int = 400,
) -> tuple[float, float]:
    """Return the median seconds of ``first()`` and ``second()`` in turns, less ``overhead()``'s."""
    times = np.empty((3, rounds))
    for i in range(rounds):
        for j, func in enumerate((first, second, overhead)):
            start = time.perf_counter()
            func()
            times[j, i] = time.perf_counter() - start
    base = float(np.median(times[2]))
    return float(np.median(times[0])) - base, float(np.median(times[1])) - base


if __name__ == "__main__":
    main()
