"""The paper's Table I on this machine, side by side with the paper's numbers.

Run: ``python -m bench.table1 [--repeats 20] [--out docs/table1.md]``

One run of the paper's scenario (config/paper.yaml, user (2200, -200), t =
-80 dB): it times the real :func:`nearfield.decompose.build_basis` (the
precompute), then for each method ``solve(method, ...)`` from the user's
position (steering vector, solver and exposure certificate: what the service
computes per request), with one BLAS thread as a service worker has. It
reports the user power in % of MRT, the max LER power on the samples and on
the lambda/4 fine grid (:func:`nearfield.pattern.max_power_on_grid`), prints
the table and writes it as Markdown. A method that is not registered in
:data:`nearfield.solvers.SOLVERS` (the exact optimum, while it is being
written) is skipped with a note.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench._common import PAPER_USER_WL, ROOT, paper_site
from nearfield.basis import LerBasis
from nearfield.decompose import build_basis
from nearfield.pattern import max_power_on_grid
from nearfield.solvers import SOLVERS, Precoder, solve
from nearfield.steering import steering_vector
from nearfield.units import linear_to_db

FINE_STEP_WL = 0.25


@dataclass(frozen=True)
class PaperColumn:
    """One column of the paper's Table I."""

    method: str
    title: str
    user_power_pct: float
    precompute: str
    realtime: str


PAPER = (
    PaperColumn("optimal", "Optimal", 99.2, "0 s", "1 h"),
    PaperColumn("dosp", "DoSP", 98.5, "25 s", "0.7 s"),
    PaperColumn("rzf", "RZF ([RZF_SOPC] / textbook)", 97.5, "0 s", "27 s"),
)


@dataclass(frozen=True)
class Measured:
    """This machine's figures for one method."""

    precoder: Precoder
    realtime_s: list[float]
    fine_grid_db: float


def _format_seconds(seconds: float) -> str:
    if seconds >= 1.0:
        return f"{seconds:.2f} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds * 1e6:.0f} us"


def _timed_solves(method: str, basis, elements, t: float, repeats: int) -> tuple[Precoder, list]:
    """Return the precoder and the wall times of ``repeats`` solves from the user position."""
    times = []
    precoder = None
    for _ in range(repeats):
        start = time.perf_counter()
        precoder = solve(method, basis, steering_vector(elements, PAPER_USER_WL), t)
        times.append(time.perf_counter() - start)
    assert precoder is not None
    return precoder, times


def _interleaved_ratio(basis: LerBasis, elements: np.ndarray, t: float, pairs: int) -> float:
    """Return RZF's median real time over DoSP's, the two solved in turns ``pairs`` times."""
    times: dict[str, list[float]] = {"dosp": [], "rzf": []}
    for _ in range(pairs):
        for method, out in times.items():
            start = time.perf_counter()
            solve(method, basis, steering_vector(elements, PAPER_USER_WL), t)
            out.append(time.perf_counter() - start)
    dosp_s, rzf_s = (float(np.median(v)) for v in times.values())
    print(
        f"interleaved, {pairs} pairs: DoSP median {_format_seconds(dosp_s)}, RZF median "
        f"{_format_seconds(rzf_s)}: RZF / DoSP = {rzf_s / dosp_s:.2f} (target <= 3)"
    )
    return rzf_s / dosp_s


def markdown_table(measured: dict[str, Measured], precompute_s: float, notes: list[str]) -> str:
    """Return Table I as Markdown: the paper's value / this machine's value per cell."""
    columns = [c for c in PAPER]
    header = "| | " + " | ".join(c.title for c in columns) + " |"
    rule = "|---|" + "---|" * len(columns)

    def cell(c: PaperColumn, paper: str, ours: str | None) -> str:
        return f"{paper} / **{ours}**" if ours is not None else f"{paper} / (not run)"

    def ours(c: PaperColumn, fmt) -> str | None:
        return fmt(measured[c.method]) if c.method in measured else None

    rows = [
        "| $P_{us}$ compared to MRT (paper / here) | "
        + " | ".join(
            cell(
                c,
                f"{c.user_power_pct:.1f} %",
                ours(c, lambda m: f"{100 * m.precoder.user_power:.2f} %"),
            )
            for c in columns
        )
        + " |",
        "| Precompute time | "
        + " | ".join(
            cell(c, c.precompute, _format_seconds(precompute_s) if c.method in measured else None)
            for c in columns
        )
        + " |",
        "| Real-time compute time (median) | "
        + " | ".join(
            cell(c, c.realtime, ours(c, lambda m: _format_seconds(float(np.median(m.realtime_s)))))
            for c in columns
        )
        + " |",
        "| Max LER power on the samples | "
        + " | ".join(
            cell(c, "≤ -80 dB", ours(c, lambda m: f"{m.precoder.max_ler_power_db:.2f} dB"))
            for c in columns
        )
        + " |",
        "| Max LER power on the λ/4 grid (Fig. 6 at t = -80 dB) | "
        + " | ".join(
            cell(c, "see Fig. 6", ours(c, lambda m: f"{m.fine_grid_db:.2f} dB")) for c in columns
        )
        + " |",
    ]
    body = "\n".join([header, rule, *rows])
    return body + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Measure, print and write Table I."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed solves per fast method")
    parser.add_argument("--optimal-repeats", type=int, default=3, help="timed optimal solves")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "table1.md")
    args = parser.parse_args(argv)

    site = paper_site()
    elements = site.array.positions_wl
    t = site.threshold_linear
    start = time.perf_counter()
    basis = build_basis(elements, site.points_wl)
    precompute_s = time.perf_counter() - start
    print(
        f"precompute: build_basis (randomized) in {precompute_s:.2f} s, "
        f"N={basis.n_elements}, Q={basis.n_samples}, rank={basis.rank}"
    )
    notes = [
        f"Measured {datetime.date.today().isoformat()} on {platform.machine()}, "
        f"{os.cpu_count()} cores shared with other jobs: timings are noisy; "
        "real-time times are medians of repeated solves with one BLAS thread, each including the "
        "user's steering vector and the exposure certificate on all Q samples.",
        f"Precompute is one timed `build_basis` (randomized range finder, rank {basis.rank}). "
        "Here RZF and the optimum also use the basis (they are solved in its r-dimensional "
        "subspace), so they share that precompute; the paper's RZF and IP solver need none.",
        "RZF is the textbook regularised zero-forcing with mu searched for t "
        "(nearfield/solvers/rzf.py); the paper's [RZF_SOPC] could not be identified.",
        "Max LER power on the samples is the certified bound returned with w; on the fine grid it "
        "is evaluated on all 2001 x 2001 points of the 25 m² LER at λ/4.",
    ]
    measured: dict[str, Measured] = {}
    with threadpool_limits(1):
        for column in PAPER:
            if column.method not in SOLVERS:
                notes.append(
                    f"{column.title}: not registered in nearfield.solvers.SOLVERS when this ran; "
                    "its column shows only the paper's numbers."
                )
                print(f"{column.method}: not registered, skipped")
                continue
            solve(column.method, basis, steering_vector(elements, PAPER_USER_WL), t)  # warm-up
            repeats = args.optimal_repeats if column.method == "optimal" else args.repeats
            precoder, times = _timed_solves(column.method, basis, elements, t, repeats)
            measured[column.method] = Measured(precoder, times, float("nan"))
            print(
                f"{column.method}: user power {100 * precoder.user_power:.3f} % of MRT, "
                f"max LER power {precoder.max_ler_power_db:.2f} dB, "
                f"real-time median {_format_seconds(float(np.median(times)))} (n={repeats})"
            )
        if {"dosp", "rzf"} <= measured.keys():
            ratio = _interleaved_ratio(basis, elements, t, 10 * args.repeats)
            notes.append(
                f"RZF's real time is {ratio:.2f}x DoSP's, the two timed call by call in turns "
                f"({10 * args.repeats} pairs: the host's drift between the columns' own runs "
                "cancels)."
            )
    start = time.perf_counter()
    grid = max_power_on_grid(
        np.stack([m.precoder.weights for m in measured.values()]),
        elements,
        site.region,
        FINE_STEP_WL,
    )
    print(
        f"fine grid: {grid.n_points:,} points, {len(measured)} w, {grid.method} path, "
        f"{time.perf_counter() - start:.2f} s"
    )
    for (method, m), peak in zip(list(measured.items()), grid.max_power, strict=True):
        measured[method] = Measured(m.precoder, m.realtime_s, linear_to_db(float(peak)))
    table = markdown_table(measured, precompute_s, notes)
    print()
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        "# Table I of the paper, reproduced\n\n"
        "Scenario: config/paper.yaml (N = 1000, Q = 10201, t = -80 dB), user (2200, -200) λ. "
        "Each cell: the paper's value / **this machine's**. "
        "Produced by `python -m bench.table1`.\n\n" + table,
        encoding="utf-8",
    )
    print(f"written {args.out}")


if __name__ == "__main__":
    main()
