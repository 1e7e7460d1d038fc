"""DoSP real-time compute time on the paper's scenario, against the paper and a plain search.

Run: ``python -m bench.dosp_latency [--users 2000]``

Times ``steering_vector`` + ``nearfield.solvers.solve("dosp", ...)`` (search,
weights and the exposure certificate: everything ``POST /precoder`` computes)
for many random user positions around the LER, with the basis prebuilt. The
baseline, run in the same process on the same users, is the plain incremental
step-by-step search (one O(Q) row update and one max per step, no bound).

The exposure certificate's share of the real-time path is measured too: the
same DoSP without ``finalize`` (the raw solver, whose ``w`` is never returned
by the service), ``finalize`` alone on those raw solutions, a brute-force
check of ``max_q |w^H a_q|^2`` over the full steering matrix for comparison, and
the products no DoSP can avoid (the steering vector, ``c = B^H a``, ``w = a -
B_k c_k`` with DoSP's ``k``) as the floor DoSP's compute is compared with (DoSP with
and without the certificate and the products timed user by user in turns); then the
search with its certificate's maximum in one pass against the search then the maximum
from scratch, in turns (``bench._common.search_and_peak``).
"""

from __future__ import annotations

import argparse

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import (
    PAPER_USER_WL,
    paper_basis,
    search_and_peak,
    time_each,
    time_in_turns,
    unavoidable_products,
    user_positions,
)
from nearfield.basis import LerBasis
from nearfield.solvers import dosp, solve
from nearfield.solvers.base import finalize
from nearfield.steering import steering_matrix, steering_vector
from precoder.config import LerSite

PAPER_REALTIME_MS = 700.0  # Table I: DoSP real-time compute 0.7 s


def plain_incremental_dosp(basis: LerBasis, a_us: np.ndarray, t: float) -> int:
    """Return k_opt by the step-by-step search (the baseline).

    ``P_us(k)`` is summed from ``||a_us - B c||^2`` up, as in nearfield: the textbook
    ``1 - sum_{j<k} |c_j|^2`` cancels to rounding noise for users in the LER's
    "shadow" (``P_us`` ~ 1e-12) and would give those a different k.
    """
    c = basis.B.conj().T @ a_us
    p_perp = float(np.linalg.norm(a_us - basis.B @ c) ** 2)
    tail = np.cumsum((np.abs(c) ** 2)[::-1])[::-1]
    user_power = p_perp + np.concatenate((tail, [0.0]))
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

    site, basis = paper_basis()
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
    with threadpool_limits(args.threads):
        certificate_cost(basis, site, users, t)


def certificate_cost(basis: LerBasis, site: LerSite, users: np.ndarray, t: float) -> None:
    """Print DoSP's real-time compute with and without the exposure certificate."""
    elements = site.array.positions_wl
    a_users = {tuple(u): steering_vector(elements, u) for u in users}
    raw = {key: dosp.solve(basis, a_us, t) for key, a_us in a_users.items()}
    alone = time_each(lambda u: finalize(basis, a_users[tuple(u)], raw[tuple(u)], t, "dosp"), users)
    A = steering_matrix(elements, site.points_wl)
    brute = time_each(
        lambda u: np.max(np.abs(raw[tuple(u)].weights.conj() @ A) ** 2), users[:200], warmup=5
    )
    # The products no DoSP can avoid: the steering vector, c = B^H a, w = a - B_k c_k.
    kept = {key: solution.k for key, solution in raw.items()}

    def products(u: np.ndarray) -> np.ndarray:
        return unavoidable_products(basis, steering_vector(elements, u), kept[tuple(u)])

    # DoSP with and without its certificate and the products, user by user in turns.
    turns = time_in_turns(
        {
            "with": lambda u: solve("dosp", basis, steering_vector(elements, u), t),
            "without": lambda u: dosp.solve(basis, steering_vector(elements, u), t),
            "floor": products,
        },
        users,
    )
    with_it, without, floor = turns["with"], turns["without"], turns["floor"]
    share = 100 * alone.median_ms / with_it.median_ms
    print(f"DoSP without the certificate (raw solver):                 {without}")
    print(f"DoSP with it (what POST /precoder runs):                   {with_it}")
    print(f"the certificate alone (finalize on the raw solutions):     {alone}")
    print(f"brute-force max over all Q samples (w^H A), for scale:     {brute}")
    print(f"the unavoidable products (steering, B^H a, B_k c_k):       {floor}")
    print(
        f"DoSP with its certificate / the unavoidable products (median): "
        f"{with_it.median_ms / floor.median_ms:.2f}x; without it: "
        f"{without.median_ms / floor.median_ms:.2f}x (the steering vector on top)"
    )
    print(
        f"certificate cost: {alone.median_ms:.3f} ms median, {share:.0f} % of DoSP's "
        f"{with_it.median_ms:.3f} ms; {brute.median_ms / alone.median_ms:.0f}x cheaper than "
        f"the brute-force check"
    )
    one, two = search_and_peak(basis, list(a_users.values())[:400], t)
    print(
        f"the search with its certificate's maximum: {one:.4f} ms median in one pass, "
        f"{two:.4f} ms as the search then the maximum from scratch, in turns "
        f"({one / two:.2f}x)"
    )


if __name__ == "__main__":
    main()
