"""Multi-user precoding on the paper's LER: power per user, compute time, HTTP round trip.

Run: ``python -m bench.multiuser [--sets 200] [--requests 500] [--exact] [--no-http]``

Paper's scenario (config/paper.yaml), t = -80 dB, one BLAS thread:

1. users (2200, -200) and (1500, 800): each one's power with ``dosp-zf`` and
   ``dosp-rzf``, against the baseline run here, zero-forcing in the complement
   of ``B_k`` evaluated for every ``k`` on every sample (the best common ``k``
   by exhaustive search; an independent implementation of it reached 49.6 %
   each); with ``--exact``, also the optimum over all zero-forcing precoders
   (Clarabel, about 200 s) (target: both >= 49 % of MRT);
2. eight users spread around the room (outside the LER and its shadow): each
   one's power (target: each >= 10 %), and the exhaustive baseline's;
3. two users 14 wavelengths apart in range, the case zero-forcing pays most
   for: ``dosp-zf`` against ``dosp-rzf`` at several ``min_sir_db``;
4. compute time (steering vectors, solve, certificate) of ``dosp-zf`` for
   ``--sets`` random sets of K = 4 and K = 16 users around the room (users in
   the LER's shadow included: they are found and dropped), against one-user
   DoSP in the same process and the exhaustive baseline on a few sets
   (targets: K = 4 median <= 2 ms, K = 16 <= 10 ms);
5. unless ``--no-http``: a one-worker ``python -m service`` (started as
   ``bench.http_latency`` does), ``POST /precoder/multiuser`` with K = 4 against
   ``POST /precoder`` round trips, interleaved on one keep-alive connection
   (target: p50 within 6x).
"""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import ExitStack

import numpy as np
import orjson
from threadpoolctl import threadpool_limits

from bench._common import PAPER_CONFIG, Timing, paper_basis, time_each, user_positions
from bench.http_latency import Client, ensure_basis
from nearfield.basis import LerBasis
from nearfield.solvers import MultiuserOptions, solve, solve_multiuser
from nearfield.solvers.multiuser_base import finalize_multiuser
from nearfield.steering import steering_matrix, steering_vector
from precoder.config import LerSite
from tests.launch import ServerProcess

T_LINEAR = 1e-8  # -80 dB
PAIR = [(2200.0, -200.0), (1500.0, 800.0)]
EIGHT = [
    (2200.0, -200.0), (1500.0, 800.0), (1000.0, -400.0), (1800.0, -700.0),
    (2800.0, -500.0), (3000.0, 1000.0), (2300.0, 900.0), (800.0, 600.0),
]  # fmt: skip
CLOSE_PAIR = [(2200.0, -200.0), (2214.0, -200.0)]
TARGET_PAIR = 0.49
TARGET_EIGHT = 0.10
TARGET_MS = {4: 2.0, 16: 10.0}
TARGET_HTTP_RATIO = 6.0


def exhaustive_zf(basis: LerBasis, a_users: np.ndarray, t: float) -> tuple[int, float]:
    """Return ``(k, s)``: the baseline, every ``k`` evaluated on every sample.

    Zero-forcing in the complement of ``B_k``, ``W = P_k H G^-1`` and the equal
    split ``s(k) = min(1 / trace G^-1, t / max_q ||W^H a_q||^2)`` with the LER
    amplitudes ``W^H B S`` (users all served, unit-norm steering vectors).
    """
    c = basis.B.conj().T @ a_users
    gram = a_users.conj().T @ a_users
    best = (basis.rank, 0.0)
    for k in range(basis.rank + 1):
        E = np.linalg.inv(gram - c[:k].conj().T @ c[:k])
        s = 1.0 / float(np.real(np.trace(E)))
        if k < basis.rank:
            z = E @ (c[k:].conj().T @ basis.S[k:])
            s = min(s, t / float(np.max(np.sum(z.real**2 + z.imag**2, axis=0))))
        if s > best[1]:
            best = (k, s)
    return best


def _percent(values: np.ndarray) -> str:
    return ", ".join(f"{100 * v:.2f} %" for v in values)


def powers(basis: LerBasis, users: list[tuple[float, float]], exact: bool) -> bool:
    """Print the power figures of a set of users; return whether its target was met."""
    a_users = steering_matrix(basis.elements_wl, users)
    start = time.perf_counter()
    k_base, s_base = exhaustive_zf(basis, a_users, T_LINEAR)
    base_s = time.perf_counter() - start
    target = TARGET_PAIR if len(users) == 2 else TARGET_EIGHT
    print(f"{len(users)} users {users[:2]}{' ...' if len(users) > 2 else ''}:")
    print(f"  baseline, every k on every sample: k = {k_base}, {100 * s_base:.2f} % each "
          f"({base_s:.2f} s)")  # fmt: skip
    ok = True
    for method in ("dosp-zf", "dosp-rzf"):
        p = solve_multiuser(method, basis, a_users, T_LINEAR)
        met = bool(np.all(p.user_power >= target))
        ok = ok and (met or method != "dosp-zf")
        sir = np.asarray(p.user_power_db) - np.asarray(p.interference_db)
        print(f"  {method}: k = {p.k}, user power {_percent(p.user_power)} "
              f"({p.user_power.min() / s_base:.4f} x baseline; target >= {100 * target:.0f} %: "
              f"{'met' if met else 'MISSED'}), min SIR {sir.min():.1f} dB, max summed LER power "
              f"{p.max_ler_power_db:.2f} dB, total power {p.total_power:.12f}")  # fmt: skip
    if exact:
        from nearfield.solvers.multiuser_exact import solve_zf_optimum

        raw = solve_zf_optimum(basis, a_users, T_LINEAR)
        p = finalize_multiuser(basis, a_users, raw, T_LINEAR, "zf-optimum")
        d = raw.details
        print(f"  exact zero-forcing optimum (Clarabel, {d['iterations']} iterations, "
              f"{d['solve_time_s']:.0f} s, {d['status']}): {_percent(p.user_power)}, "
              f"max summed LER power {p.max_ler_power_db:.2f} dB")  # fmt: skip
    return ok


def close_users(basis: LerBasis) -> None:
    """Print dosp-zf against dosp-rzf for two users close together in range."""
    a_users = steering_matrix(basis.elements_wl, CLOSE_PAIR)
    zf = solve_multiuser("dosp-zf", basis, a_users, T_LINEAR)
    print(f"users {CLOSE_PAIR} (14 wavelengths apart in range): dosp-zf "
          f"{_percent(zf.user_power)}")  # fmt: skip
    for sir_db in (30.0, 20.0, 10.0):
        options = MultiuserOptions(min_sir_db=sir_db)
        p = solve_multiuser("dosp-rzf", basis, a_users, T_LINEAR, options)
        sir = np.asarray(p.user_power_db) - np.asarray(p.interference_db)
        print(
            f"  dosp-rzf, min_sir_db {sir_db:.0f}: {_percent(p.user_power)} "
            f"({p.user_power.min() / zf.user_power.min():.2f} x dosp-zf), SIR {sir.min():.1f} dB"
        )


#: Calls of one kind in a row in :func:`_interleaved` (a kind's own data stays in the caches,
#: as it does for a server answering one kind; the rounds follow the machine's drift).
_ROUND = 25


def _interleaved(calls: dict[str, tuple], sets: int) -> dict[str, Timing]:
    """Return the latency of each kind of call, the kinds taking turns by rounds.

    On a shared machine the speed drifts within seconds; taking turns makes the
    ratios between kinds compare the same moments.
    """
    times: dict[str, list[float]] = {name: [] for name in calls}
    for func, inputs in calls.values():  # warm-up
        for x in inputs[: min(20, sets)]:
            func(x)
    for first in range(0, sets, _ROUND):
        for name, (func, inputs) in calls.items():
            for x in inputs[first : first + _ROUND]:
                start = time.perf_counter()
                func(x)
                times[name].append(time.perf_counter() - start)
    return {name: Timing.of(seconds) for name, seconds in times.items()}


def compute_times(site: LerSite, basis: LerBasis, sets: int) -> bool:
    """Print the compute-time figures; return whether the targets were met."""
    served: dict[int, list[int]] = {4: [], 16: []}

    def dosp_zf(k_users: int):
        def one(users: np.ndarray) -> None:
            a_users = steering_matrix(basis.elements_wl, users, threads=1, order="F")
            served[k_users].append(sum(solve_multiuser("dosp-zf", basis, a_users, T_LINEAR).served))

        return one

    def dosp_rzf(users: np.ndarray) -> None:
        a_users = steering_matrix(basis.elements_wl, users, threads=1, order="F")
        solve_multiuser("dosp-rzf", basis, a_users, T_LINEAR)

    groups = {k: user_positions(site, sets * k, seed=k).reshape(sets, k, 2) for k in (4, 16)}
    calls = {
        "one-user DoSP": (
            lambda u: solve("dosp", basis, steering_vector(basis.elements_wl, u), T_LINEAR),
            user_positions(site, sets, seed=11),
        ),
        "dosp-zf K = 4": (dosp_zf(4), groups[4]),
        "dosp-zf K = 16": (dosp_zf(16), groups[16]),
    }
    timing = _interleaved(calls, sets)
    dosp = timing["one-user DoSP"]
    print(f"one-user DoSP (steering vector, search, weights, certificate), n={sets}: {dosp}")
    ok = True
    for k_users in (4, 16):
        t = timing[f"dosp-zf K = {k_users}"]
        met = t.median_ms <= TARGET_MS[k_users]
        ok = ok and met
        base = time_each(
            lambda u: exhaustive_zf(basis, steering_matrix(basis.elements_wl, u), T_LINEAR),
            groups[k_users][:3], warmup=0,
        )  # fmt: skip
        print(f"dosp-zf, K = {k_users}, taking turns with it: {t} (target median <= "
              f"{TARGET_MS[k_users]:g} ms: {'met' if met else 'MISSED'}); "
              f"{t.median_ms / dosp.median_ms:.1f}x one-user DoSP; the exhaustive "
              f"baseline {base.median_ms:.0f} ms ({base.median_ms / t.median_ms:.0f}x); "
              f"{np.mean(served[k_users][-sets:]):.2f} users served on average")  # fmt: skip
    rzf_sets = max(sets // 4, 1)
    rzf = _interleaved(
        {"zf": (dosp_zf(4), groups[4]), "rzf": (dosp_rzf, groups[4]),
         "zf16": (dosp_zf(16), groups[16]), "rzf16": (dosp_rzf, groups[16])},
        rzf_sets,
    )  # fmt: skip
    for k_users, zf, rz in ((4, "zf", "rzf"), (16, "zf16", "rzf16")):
        print(f"dosp-rzf, K = {k_users}, taking turns with dosp-zf: {rzf[rz]} (no target; "
              f"{rzf[rz].median_ms / rzf[zf].median_ms:.1f}x dosp-zf)")  # fmt: skip
    return ok


def http(store: str, site: LerSite, requests: int) -> bool:
    """Print POST /precoder/multiuser (K = 4) against POST /precoder round trips."""
    ensure_basis(store)
    with ExitStack() as stack:
        server = stack.enter_context(ServerProcess(PAPER_CONFIG, store, workers=1))
        print(f"started python -m service on {server.url} with 1 worker")
        client = Client(server.url)
        singles = [orjson.dumps({"ler_id": site.ler_id, "user": u.tolist()})
                   for u in user_positions(site, requests, seed=21)]  # fmt: skip
        groups = user_positions(site, 4 * requests, seed=22).reshape(requests, 4, 2)
        multis = [orjson.dumps({"ler_id": site.ler_id, "users": g.tolist()}) for g in groups]
        times: dict[str, list[float]] = {"/precoder": [], "/precoder/multiuser": []}
        for round_ in range(2):  # the first round warms up
            for single, multi in zip(singles, multis, strict=True):
                for path, body in (("/precoder", single), ("/precoder/multiuser", multi)):
                    elapsed, status, data = client.round_trip("POST", path, body)
                    if status != 200:
                        raise RuntimeError(f"POST {path}: {status} {data[:300]!r}")
                    if round_:
                        times[path].append(elapsed)
        p50 = {path: float(np.median(t)) * 1e3 for path, t in times.items()}
        p99 = {path: float(np.percentile(t, 99)) * 1e3 for path, t in times.items()}
        ratio = p50["/precoder/multiuser"] / p50["/precoder"]
        for path in times:
            print(f"POST {path}, interleaved, n={len(times[path])}: p50 {p50[path]:.3f} ms, "
                  f"p99 {p99[path]:.3f} ms")  # fmt: skip
        met = ratio <= TARGET_HTTP_RATIO
        print(f"p50 ratio /precoder/multiuser (K = 4) : /precoder = {ratio:.2f} "
              f"(target <= {TARGET_HTTP_RATIO:g}: {'met' if met else 'MISSED'})")  # fmt: skip
        return met


def main() -> int:
    """Run the measures; return 0 if every target was met."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=200, help="user sets per compute measure")
    parser.add_argument("--requests", type=int, default=500, help="round trips per endpoint")
    parser.add_argument("--store", default=".precoder-store", help="store of the started server")
    parser.add_argument("--exact", action="store_true", help="also the Clarabel optimum (~200 s)")
    parser.add_argument("--no-http", action="store_true", help="skip the HTTP measure")
    args = parser.parse_args()
    with threadpool_limits(1):
        site, basis = paper_basis()
        ok = powers(basis, PAIR, args.exact)
        ok = powers(basis, EIGHT, False) and ok
        close_users(basis)
        ok = compute_times(site, basis, args.sets) and ok
    if not args.no_http:
        ok = http(args.store, site, args.requests) and ok
    print("all targets met" if ok else "some target missed (see above; shared machines are noisy)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
