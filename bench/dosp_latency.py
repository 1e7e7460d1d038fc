"""DoSP real-time compute time on the paper's scenario, against the paper and a plain search.

Run: ``python -m bench.dosp_latency [--users 2000]``

Times ``steering_vector`` + ``nearfield.solvers.solve("dosp", ...)`` (search,
weights and the exposure certificate: everything ``POST /precoder`` computes)
for many random user positions around the LER, with the basis prebuilt. The
baseline, run in the same process on the same users, is the plain incremental
search of DESIGN.md (one O(Q) row update and one max per step, no bound).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import PAPER_USER_WL, paper_site, time_each, user_positions
from nearfield.basis import LerBasis, build_basis
from nearfield.solvers import solve
from nearfield.steering import steering_vector

PAPER_REALTIME_MS = 700.0  # Table I: DoSP real-time compute 0.7 s


def plain_incremental_dosp(basis: LerBasis, a_us: np.ndarray, t: float) -> int:
    """Return k_opt by DESIGN.md's step-by-step search (the baseline)."""
    c = basis.B.conj().T @ a_us
    user_power = 1.0 - np.concatenate(([0.0], np.cumsum(np.abs(c) ** 2)))
    amp = np.zeros(basis.n_samples, dtype=complex)
    for k in range(basis.rank - 1, -1, -1):
        amp += np.conj(c[k]) * basis.S[k]
        if np.max(np.abs(amp) ** 2) > t * user_power[k]:
            return k + 1
    return 0


def main() -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=2000, help="number of random user positions")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads (the service uses 1)")
    args = parser.parse_args()

    site = paper_site()
    start = time.perf_counter()
    basis = build_basis(site.array.positions_wl, site.points_wl)
    print(
        f"basis built in {time.perf_counter() - start:.2f} s: N={basis.n_elements}, "
        f"Q={basis.n_samples}, rank={basis.rank}"
    )
    t = site.threshold_linear
    elements = site.array.positions_wl
    users = user_positions(site, args.users)

    with threadpool_limits(args.threads):
        p = solve("dosp", basis, steering_vector(elements, PAPER_USER_WL), t)
        print(
            f"paper user {PAPER_USER_WL}: k={p.k}, user power {100 * p.user_power:.3f} % of MRT, "
            f"max LER power {p.max_ler_power_db:.2f} dB"
        )
        ours = time_each(lambda u: solve("dosp", basis, steering_vector(elements, u), t), users)
        plain = time_each(
            lambda u: plain_incremental_dosp(basis, steering_vector(elements, u), t), users
        )
        agree = sum(
            solve("dosp", basis, steering_vector(elements, u), t).k
            == plain_incremental_dosp(basis, steering_vector(elements, u), t)
            for u in users[:200]
        )

    print(f"DoSP real-time (steering + search + weights + certificate): {ours}")
    print(f"plain incremental search (baseline, same users):          {plain}")
    print(
        f"speed-up over the plain search (median): {plain.median_ms / ours.median_ms:.2f}x; "
        f"same k on {agree}/200 users"
    )
    print(f"ratio to the paper's 0.7 s (median): {PAPER_REALTIME_MS / ours.median_ms:,.0f}x faster")


if __name__ == "__main__":
    main()
