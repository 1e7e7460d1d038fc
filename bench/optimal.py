"""The exact optimum of P2 on the paper's scenario: plain Clarabel against the dense solver.

Run: ``python -m bench.optimal [--repeats 3] [--threads 1] [--clarabel-method faer]``

Both solve the same reduced problem (P2 of nearfield/solvers/optimal.py: 2r + 1
real variables, Q three-dimensional cones and one norm cone), in the same process, back to
back, ``--repeats`` times, with the same BLAS/solver thread limit:

- :func:`nearfield.solvers.optimal.solve_clarabel`: Clarabel's direct Python
  API, sparse KKT factorised by its ``faer`` (or ``qdldl``) backend; its time
  includes building the sparse data (``setup``) and Clarabel's own solve;
- :func:`nearfield.solvers.optimal.solve` (``"optimal"``): the dense
  interior-point method of that module.

For each it prints the wall time, the interior-point iterations, the user
power in % of MRT, the max power on the LER samples in the basis before the
certificate (in dB and as ``max / t - 1``), and the certified bound after
:func:`nearfield.solvers.base.finalize` (which scales ``w`` if the bound
exceeds t). The speed-up is the ratio of the
median wall times. The machine's load average is printed with the figures:
timings on shared cores are noisy, medians over several runs are what to quote.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import PAPER_USER_WL, paper_basis
from nearfield.basis import LerBasis
from nearfield.solvers import optimal
from nearfield.solvers.base import Solution, finalize
from nearfield.steering import steering_vector
from nearfield.units import linear_to_db

PAPER_OPTIMAL_S = 3600.0  # Table I: the optimal solver's real-time compute, 1 h


@dataclass(frozen=True)
class Run:
    """One timed solve and what it returned."""

    name: str
    wall_s: float
    iterations: int
    user_power: float
    sample_max_db: float
    sample_excess: float
    certified_db: float
    certificate_scale: float


def measure(
    name: str,
    solver: object,
    basis: LerBasis,
    a_us: np.ndarray,
    t: float,
) -> Run:
    """Return the :class:`Run` of ``solver(basis, a_us, t)``, timed around the call."""
    start = time.perf_counter()
    raw: Solution = solver(basis, a_us, t)  # type: ignore[operator]
    wall = time.perf_counter() - start
    x = basis.B.conj().T @ raw.weights
    sample_max = float(np.max(np.abs(x.conj() @ basis.S) ** 2))
    certified = finalize(basis, a_us, raw, t, name)
    return Run(
        name=name,
        wall_s=wall,
        iterations=int(raw.details["iterations"]),
        user_power=float(abs(np.vdot(raw.weights, a_us)) ** 2),
        sample_max_db=linear_to_db(sample_max),
        sample_excess=sample_max / t - 1.0,
        certified_db=certified.max_ler_power_db,
        certificate_scale=certified.scale,
    )


def main() -> None:
    """Print the benchmark's figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="back-to-back runs of each solver")
    parser.add_argument("--threads", type=int, default=1, help="BLAS and Clarabel threads")
    parser.add_argument(
        "--clarabel-method", default="faer", choices=["faer", "qdldl"], help="Clarabel's LDL"
    )
    args = parser.parse_args()

    site, basis = paper_basis()
    t = site.threshold_linear
    a_us = steering_vector(site.array.positions_wl, PAPER_USER_WL)
    print(
        f"user {PAPER_USER_WL} wavelengths, t = {linear_to_db(t):.1f} dB, {args.threads} thread(s)"
    )
    print(f"load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")

    def clarabel(basis: LerBasis, a_us: np.ndarray, t: float) -> Solution:
        return optimal.solve_clarabel(
            basis, a_us, t, direct_solve_method=args.clarabel_method, max_threads=args.threads
        )

    runs: dict[str, list[Run]] = {"clarabel": [], "optimal": []}
    with threadpool_limits(args.threads):
        for _ in range(args.repeats):
            runs["clarabel"].append(measure("clarabel", clarabel, basis, a_us, t))
            runs["optimal"].append(measure("optimal", optimal.solve, basis, a_us, t))
    print(f"load average after:  {' '.join(f'{v:.2f}' for v in os.getloadavg())}")

    header = (
        f"{'solver':<22}{'wall s (median)':>16}{'runs':>24}{'iter':>6}{'user % MRT':>12}"
        f"{'samples dB':>12}{'samples/t-1':>13}{'certified dB':>14}{'scale':>12}"
    )
    print(header)
    titles = {
        "clarabel": f"Clarabel ({args.clarabel_method})",
        "optimal": "dense IPM (optimal)",
    }
    medians = {}
    for name, results in runs.items():
        medians[name] = statistics.median(r.wall_s for r in results)
        last = results[-1]
        spread = ", ".join(f"{r.wall_s:.2f}" for r in results)
        print(
            f"{titles[name]:<22}{medians[name]:>16.2f}{spread:>24}{last.iterations:>6}"
            f"{100 * last.user_power:>12.4f}{last.sample_max_db:>12.4f}{last.sample_excess:>+13.1e}"
            f"{last.certified_db:>14.4f}{last.certificate_scale:>12.8f}"
        )
    ratio = medians["clarabel"] / medians["optimal"]
    print(f"speed-up of the dense IPM over plain Clarabel (median wall): {ratio:.1f}x")
    print(f"against the paper's 1 h: {PAPER_OPTIMAL_S / medians['optimal']:,.0f}x faster")


if __name__ == "__main__":
    main()
