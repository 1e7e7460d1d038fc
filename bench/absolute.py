"""What absolute exposure costs: the paper's scenario with and without the radio model.

Run: ``python -m bench.absolute [--rounds 3] [--users 1000]``

Two access points with the same ULA of 1000 elements at 30 GHz and the same LER (the
paper's: 500 x 500 wavelengths, 2000 wavelengths away, Q = 10201): ``phase``, the
paper's unit-amplitude steering vectors (``config/paper.yaml``), and ``spherical``,
1 W in all with free-space spreading ``1/(sqrt(4 pi) d)`` and cosine elements facing
the room, the LER held below 1e-9 W/m^2 (-90 dBW/m^2). The maths is the same on
scaled columns, so both should cost the same (target: within 10 %):

1. the basis build (``nearfield.decompose.build_basis`` in this process, one BLAS thread
   and all of them, rounds interleaved): the time ratio spherical / phase;
2. DoSP's real-time compute (steering vector, search, weights, certificate: what
   ``POST /precoder`` computes), one BLAS thread, the same user positions for both,
   the two interleaved user by user: medians and their ratio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import user_positions
from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.solvers import solve
from precoder.config import LerSite, parse_config, resolve_lers

_ARRAY = {"kind": "ula", "elements": 1000, "spacing": 0.5, "axis": "y", "center": [0, 0]}
_LER = {"regions": [{"kind": "rectangle", "x": [2000, 2500], "y": [0, 500]}], "sampling_step": 5}


def sites() -> dict[str, LerSite]:
    """Return the two LERs, ``phase`` and ``spherical``, of the comparison."""
    config = parse_config(
        {
            "access_points": {
                "phase": {"unit": "wavelength", "frequency_hz": 30e9, "array": _ARRAY},
                "spherical": {
                    "unit": "wavelength",
                    "frequency_hz": 30e9,
                    "propagation": "spherical",
                    "tx_power_w": 1.0,
                    "element": {"pattern": "cosine", "exponent": 1.0, "normal": [1, 0, 0]},
                    "array": _ARRAY,
                },
            },
            "lers": {
                "phase": {"access_point": "phase", "threshold_db": -80, **_LER},
                "spherical": {"access_point": "spherical", "limit_w_per_m2": 1e-9, **_LER},
            },
        },
        "(bench.absolute)",
    )
    return resolve_lers(config)


def build(site: LerSite) -> tuple[LerBasis, float]:
    """Return ``site``'s basis and its build time, seconds."""
    start = time.perf_counter()
    basis = build_basis(site.radio, site.points_wl)
    return basis, time.perf_counter() - start


def main() -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="builds of each, interleaved")
    parser.add_argument("--users", type=int, default=1000, help="random user positions")
    args = parser.parse_args()

    lers = sites()
    names = ("phase", "spherical")
    bases: dict[str, LerBasis] = {}
    for threads in (1, None):
        seconds: dict[str, list[float]] = {name: [] for name in names}
        with threadpool_limits(threads):
            for _ in range(args.rounds):
                for name in names:
                    bases[name], took = build(lers[name])
                    seconds[name].append(took)
        best = {name: min(values) for name, values in seconds.items()}
        print(
            f"basis build ({threads or 'all'} BLAS threads, best of {args.rounds}): "
            f"phase {best['phase']:.2f} s (rank {bases['phase'].rank}), spherical "
            f"{best['spherical']:.2f} s (rank {bases['spherical'].rank}): ratio "
            f"{best['spherical'] / best['phase']:.3f}"
        )

    users = user_positions(lers["phase"], args.users)
    samples = {name: np.empty(len(users)) for name in names}
    k = {name: np.empty(len(users)) for name in names}
    with threadpool_limits(1):
        for i, user in enumerate(np.concatenate((users[:20], users))):
            for name in names:
                basis, t = bases[name], lers[name].threshold_linear
                start = time.perf_counter()
                answer = solve("dosp", basis, basis.steering_vector(user), t)
                took = time.perf_counter() - start
                if i >= 20:  # after a warm-up
                    samples[name][i - 20] = took * 1e3
                    k[name][i - 20] = answer.k
    median = {name: float(np.median(values)) for name, values in samples.items()}
    for name in names:
        print(
            f"DoSP compute, {name}: median {median[name]:.3f} ms, p99 "
            f"{np.percentile(samples[name], 99):.3f} ms, k median {np.median(k[name]):.0f} "
            f"(n={len(users)})"
        )
    print(f"DoSP compute ratio spherical / phase: {median['spherical'] / median['phase']:.3f}")


if __name__ == "__main__":
    main()
